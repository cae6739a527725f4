"""SE(3) helpers on 4x4 float64 matrices (``T_a_b`` maps points in frame b into frame a).

Rotation maths is delegated to ``scipy.spatial.transform.Rotation``; this module only
packs and unpacks homogeneous matrices so every package speaks the same convention.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_transform(rotation: np.ndarray | None = None, translation=None) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a translation (either optional)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """Transform from a translation and roll/pitch/yaw in radians (extrinsic x-y-z)."""
    return make_transform(Rotation.from_euler("xyz", rpy).as_matrix(), xyz)


def from_xyz_yaw(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """Planar pose lifted to 3D: translation plus a rotation about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4x4) to points (N, 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_of(T: np.ndarray) -> float:
    """Heading (rotation about z) of a transform, radians in (-pi, pi]."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def quaternion_xyzw(T: np.ndarray) -> np.ndarray:
    """Rotation of T as a unit quaternion in ROS order (x, y, z, w)."""
    return Rotation.from_matrix(T[:3, :3]).as_quat()


def from_quaternion_xyzw(q, translation) -> np.ndarray:
    """Transform from a ROS-order quaternion (x, y, z, w) and a translation."""
    return make_transform(Rotation.from_quat(q).as_matrix(), translation)


def interpolate(T0: np.ndarray, T1: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """Poses between T0 (alpha 0) and T1 (alpha 1): slerp on rotation, lerp on translation.

    Returns (len(alphas), 4, 4).
    """
    alphas = np.atleast_1d(np.asarray(alphas, dtype=float))
    R0 = Rotation.from_matrix(T0[:3, :3])
    dR = (R0.inv() * Rotation.from_matrix(T1[:3, :3])).as_rotvec()
    Rs = R0 * Rotation.from_rotvec(alphas[:, None] * dR[None, :])
    out = np.tile(np.eye(4), (len(alphas), 1, 1))
    out[:, :3, :3] = Rs.as_matrix()
    out[:, :3, 3] = (1.0 - alphas)[:, None] * T0[:3, 3] + alphas[:, None] * T1[:3, 3]
    return out
