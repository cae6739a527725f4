"""Noise models and the one covariance permutation every graph uses.

GTSAM orders a Pose3 tangent vector ROTATION FIRST ``(rx, ry, rz, tx, ty, tz)``; ROS
(``nav_msgs/Odometry``, ``geometry_msgs/PoseWithCovariance``) and the g2o file format order
it TRANSLATION FIRST ``(tx, ty, tz, rx, ry, rz)``. The two orders differ by swapping the
3x3 blocks, so one permutation converts in both directions; every covariance that crosses
into or out of a graph goes through :func:`ros_to_gtsam_covariance` /
:func:`gtsam_to_ros_covariance`, and every other function here takes GTSAM order.

Both Pose3 factors used here (prior and between) express their error in the tangent space
of the *later* pose's own frame (right perturbation), so a covariance of ``T_a_b`` is the
covariance of a small motion of frame b, expressed in b.
"""

from __future__ import annotations

from typing import Literal

import gtsam
import numpy as np

RobustKind = Literal["none", "huber", "cauchy"]

# Index i of a GTSAM-ordered vector is index _SWAP[i] of a ROS-ordered one (and vice versa).
_SWAP = np.array([3, 4, 5, 0, 1, 2])


def _as_cov6(cov6) -> np.ndarray:
    C = np.asarray(cov6, dtype=float)
    if C.size != 36:
        raise ValueError(f"expected a 6x6 covariance (or 36 values), got shape {C.shape}")
    C = C.reshape(6, 6)
    if not np.all(np.isfinite(C)):
        raise ValueError("covariance has non-finite entries")
    return C


def ros_to_gtsam_covariance(cov6) -> np.ndarray:
    """6x6 covariance from ROS order (translation first; a flat 36-list is accepted) to GTSAM order."""
    C = _as_cov6(cov6)
    return C[np.ix_(_SWAP, _SWAP)].copy()


def gtsam_to_ros_covariance(cov6) -> np.ndarray:
    """6x6 covariance from GTSAM order (rotation first) to ROS order (translation first).

    The block swap is its own inverse; this exists so call sites say which way they convert.
    """
    C = _as_cov6(cov6)
    return C[np.ix_(_SWAP, _SWAP)].copy()


def covariance_from_sigmas(rot_rad, trans_m) -> np.ndarray:
    """Diagonal 6x6 covariance (GTSAM order) from rotation sigmas (rad) and translation sigmas (m).

    A scalar is broadcast to the three axes.
    """
    r = np.broadcast_to(np.asarray(rot_rad, dtype=float), (3,))
    t = np.broadcast_to(np.asarray(trans_m, dtype=float), (3,))
    s = np.concatenate([r, t])
    if np.any(~np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"sigmas must be positive and finite, got {s}")
    return np.diag(s**2)


def add_floors(cov6_gtsam, rot_floor_rad: float, trans_floor_m: float) -> np.ndarray:
    """Covariance plus ``diag(floor^2)``: no axis can end up more certain than its floor.

    Adding (rather than clamping the diagonal) keeps the matrix positive definite whatever
    the off-diagonal terms are. ``None`` gives the floors alone.
    """
    F = covariance_from_sigmas(rot_floor_rad, trans_floor_m)
    if cov6_gtsam is None:
        return F
    return _as_cov6(cov6_gtsam) + F


def gaussian_from_sigmas(rot_rad, trans_m) -> gtsam.noiseModel.Diagonal:
    """Diagonal Pose3 noise model from rotation sigmas (rad, (3,) or scalar) and translation sigmas (m)."""
    r = np.broadcast_to(np.asarray(rot_rad, dtype=float), (3,))
    t = np.broadcast_to(np.asarray(trans_m, dtype=float), (3,))
    s = np.concatenate([r, t])
    if np.any(~np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"sigmas must be positive and finite, got {s}")
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def gaussian_from_covariance(cov6_gtsam) -> gtsam.noiseModel.Gaussian:
    """Full Gaussian Pose3 noise model from a 6x6 covariance in GTSAM order.

    The matrix is symmetrised; a covariance that is not positive definite raises ValueError
    (a singular model would make the graph indeterminate far from where the bad input came in).
    """
    C = _as_cov6(cov6_gtsam)
    C = 0.5 * (C + C.T)
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"covariance is not positive definite: eigenvalues {np.linalg.eigvalsh(C)}") from exc
    return gtsam.noiseModel.Gaussian.Covariance(C)


def robust(noise: gtsam.noiseModel.Base, kind: RobustKind = "huber", k: float = 1.345) -> gtsam.noiseModel.Base:
    """Wrap a Gaussian model in an M-estimator (``k`` in whitened units, i.e. sigmas).

    ``kind="none"`` returns ``noise`` unchanged so a config switch can turn robustness off.
    """
    if kind == "none":
        return noise
    if not np.isfinite(k) or k <= 0.0:
        raise ValueError(f"robust kernel parameter must be positive, got {k}")
    if kind == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(float(k))
    elif kind == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(float(k))
    else:
        raise ValueError(f"unknown robust kernel {kind!r} (expected 'none', 'huber' or 'cauchy')")
    return gtsam.noiseModel.Robust.Create(est, noise)


def base_gaussian(noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """The Gaussian inside a robust model (or the model itself): used for chi2 and covariances."""
    if isinstance(noise, gtsam.noiseModel.Robust):
        return noise.noise()
    return noise


def covariance_of(noise: gtsam.noiseModel.Base) -> np.ndarray:
    """6x6 covariance (GTSAM order) of a Gaussian or robust-wrapped Gaussian model."""
    return np.asarray(base_gaussian(noise).covariance(), dtype=float)
