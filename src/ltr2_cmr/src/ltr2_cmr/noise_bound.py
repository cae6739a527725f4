"""How well one radar frame *could* be registered: the Cramér-Rao bound of the planar pose.

Beyond the paper; an analysis tool of the open-loop benchmark (``ltr2 bench openloop
--bound``). A registration method's error has two sources: the radar's measurement noise
(range, azimuth and elevation; the simulator's, or a datasheet's) and everything else
(which teach surface each radar point belongs to, ghosts, clutter, moving people, the
method's own optimiser and its start). This module computes the first alone: at the *true*
pose each radar point is matched to the plane of its nearest teach LiDAR points, points
farther than ``inlier_sigmas`` of their own noise from that plane are left out (an oracle
association: it uses the truth), and the Fisher information of (t_x, t_y, yaw) is

    F = Σ_i J_i J_iᵀ / σ_i²,   J_i = (n_x, n_y, n_y p_x − n_x p_y),

with ``σ_i²`` the point's noise along its plane normal n (the range, azimuth × range and
elevation × range sigmas projected on n, plus ``floor_m`` for the LiDAR plane itself). No
unbiased estimator does better than ``F⁻¹``; the expected |error| of an efficient one is
reported so that it reads like the benchmark's RTE (planar: x and y) and RYE.

The normals are PCA planes of the ``k`` nearest LiDAR points within ``radius_m`` (scipy's
KD-tree), kept only where the neighbourhood spreads in two directions (``min_spread_m``):
a single LiDAR ring's points are collinear, and the "normal" of a line is arbitrary. Written
with numpy rather than open3d's ``estimate_normals`` because the bound needs each
neighbourhood's planarity and spread, not only its normal. Pure numpy/scipy: no ROS, no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree
from scipy.special import ellipe


class RadarNoise(BaseModel):
    """One detection's position noise (1 σ) in the radar's spherical coordinates."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    range_m: float = Field(gt=0.0)
    azimuth_deg: float = Field(ge=0.0)
    elevation_deg: float = Field(ge=0.0)

    @classmethod
    def from_resolution(cls, fraction: float, range_resolution_m: float, azimuth_resolution_deg: float,
                        elevation_resolution_deg: float) -> RadarNoise:
        """The simulator's model (``ltr2_sim.radar``): σ = fraction × the cell's resolution."""
        return cls(range_m=fraction * range_resolution_m, azimuth_deg=fraction * azimuth_resolution_deg,
                   elevation_deg=fraction * elevation_resolution_deg)


class BoundConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    k: int = Field(20, ge=3)  #: LiDAR neighbours per radar point for its plane
    radius_m: float = Field(1.5, gt=0.0)  #: all k within this, or the point has no plane
    max_planarity: float = Field(0.1, gt=0.0, le=1.0)  #: smallest / middle eigenvalue above: not a plane
    min_spread_m: float = Field(0.05, ge=0.0)  #: RMS spread along the plane's second axis below: a line
    inlier_sigmas: float = Field(3.0, gt=0.0)  #: |residual| at the truth above this many σ_i: not on it
    floor_m: float = Field(0.02, gt=0.0)  #: the LiDAR plane's own noise, added to every σ_i
    min_range_m: float = Field(1.0, ge=0.0)


@dataclass(frozen=True)
class PlanarBound:
    """The bound of one radar frame against one LiDAR frame."""

    #: (3, 3) over the radar origin's planar position error (m, LiDAR axes) and the yaw error
    #: (rad): what the benchmark's RTE (its x-y part) and RYE measure; inf where unobserved
    covariance: np.ndarray
    points: int  #: radar points used (inliers on a plane)
    matched: int  #: radar points with a LiDAR plane at all

    @property
    def observable(self) -> bool:
        return bool(np.all(np.isfinite(self.covariance)))

    @property
    def expected_translation_m(self) -> float:
        """E|e_xy| of a zero-mean Gaussian with the bound's x-y covariance (an efficient estimator)."""
        return expected_norm_2d(self.covariance[:2, :2])

    @property
    def expected_yaw_deg(self) -> float:
        """E|e_yaw| (degrees) of the same estimator: sqrt(2/π) σ_yaw."""
        var = float(self.covariance[2, 2])
        return math.degrees(math.sqrt(2.0 / math.pi) * math.sqrt(var)) if np.isfinite(var) else float("inf")


def expected_norm_2d(cov: np.ndarray) -> float:
    """E|e| for e ~ N(0, cov) in 2-D. With eigenvalues λ_max ≥ λ_min, |e| is a Rayleigh radius
    (mean sqrt(π/2)) times the ellipse's mean radius, which is the complete elliptic integral of
    the second kind: E|e| = sqrt(2/π) sqrt(λ_max) E(1 − λ_min/λ_max) (scipy's ``ellipe``, the
    parameter convention). inf when cov is not finite."""
    cov = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(cov)):
        return float("inf")
    lam_min, lam_max = np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 0.0, None)
    if lam_max <= 0.0:
        return 0.0
    return float(math.sqrt(2.0 / math.pi) * math.sqrt(lam_max) * ellipe(1.0 - lam_min / lam_max))


def normal_sigmas(points_r: np.ndarray, normals_r: np.ndarray, noise: RadarNoise) -> np.ndarray:
    """Each radar point's noise (1 σ, m) along its unit normal, both in the radar frame: the
    range noise along the ray and the angular noises times the range across it."""
    rho = np.linalg.norm(points_r, axis=1)
    az = np.arctan2(points_r[:, 1], points_r[:, 0])
    el = np.arcsin(np.clip(points_r[:, 2] / np.maximum(rho, 1e-9), -1.0, 1.0))
    u_range = points_r / np.maximum(rho, 1e-9)[:, None]
    u_az = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], 1)
    u_el = np.stack([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], 1)
    s_az, s_el = math.radians(noise.azimuth_deg), math.radians(noise.elevation_deg)
    var = ((normals_r * u_range).sum(1) * noise.range_m) ** 2 + ((normals_r * u_az).sum(1) * rho * s_az) ** 2 \
        + ((normals_r * u_el).sum(1) * rho * s_el) ** 2
    return np.sqrt(var)


def planar_information(points_l: np.ndarray, normals_l: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """Fisher information (3, 3) of (t_x, t_y, yaw about the LiDAR z axis) from point-to-plane
    residuals of points ``points_l`` (LiDAR frame) on planes with unit ``normals_l``."""
    n, p = normals_l, points_l
    J = np.stack([n[:, 0], n[:, 1], n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1]], 1)
    return (J / np.asarray(sigmas, float)[:, None] ** 2).T @ J


def _inverse(F: np.ndarray, rcond: float = 1e-9) -> np.ndarray:
    """F⁻¹, with inf in every entry when a direction carries no information."""
    w = np.linalg.eigvalsh(F)
    if w[0] <= rcond * max(w[-1], 1e-300):
        return np.full((3, 3), np.inf)
    return np.linalg.inv(F)


def planar_bound(lidar_points: np.ndarray, radar_points: np.ndarray, T_l_r: np.ndarray, noise: RadarNoise,
                 cfg: BoundConfig | None = None, tree: cKDTree | None = None) -> PlanarBound:
    """The bound of a radar frame (N, 3, radar frame) against a LiDAR frame (M, 3) at the true
    pose ``T_l_r``. ``tree``: a KD-tree over ``lidar_points`` to reuse."""
    cfg = cfg or BoundConfig()
    L = np.asarray(lidar_points, float)
    q = np.asarray(radar_points, float)
    q = q[np.all(np.isfinite(q), 1)]
    q = q[np.linalg.norm(q, axis=1) >= max(cfg.min_range_m, 1e-6)]
    empty = PlanarBound(np.full((3, 3), np.inf), 0, 0)
    if len(q) == 0 or len(L) < cfg.k:
        return empty
    tree = tree if tree is not None else cKDTree(L)
    R, t = np.asarray(T_l_r, float)[:3, :3], np.asarray(T_l_r, float)[:3, 3]
    p = q @ R.T + t
    dist, idx = tree.query(p, k=cfg.k, distance_upper_bound=cfg.radius_m)
    has = np.all(np.isfinite(dist), 1)
    if not has.any():
        return empty
    q, p, idx = q[has], p[has], idx[has]
    nb = L[idx]
    centroid = nb.mean(1)
    d = nb - centroid[:, None]
    eigval, eigvec = np.linalg.eigh(np.einsum("mki,mkj->mij", d, d) / cfg.k)
    normal = eigvec[:, :, 0]
    plane = (eigval[:, 0] <= cfg.max_planarity * eigval[:, 1]) & (eigval[:, 1] >= cfg.min_spread_m ** 2)
    sig = np.sqrt(normal_sigmas(q, normal @ R, noise) ** 2 + cfg.floor_m ** 2)
    residual = ((p - centroid) * normal).sum(1)
    inlier = plane & (np.abs(residual) <= cfg.inlier_sigmas * sig)
    if inlier.sum() < 3:
        return PlanarBound(np.full((3, 3), np.inf), int(inlier.sum()), int(plane.sum()))
    C = _inverse(planar_information(p[inlier], normal[inlier], sig[inlier]))
    if np.all(np.isfinite(C)):
        # From the perturbation about the LiDAR origin to the radar origin's error: a yaw error
        # also moves the radar origin by yaw × (−t_y, t_x).
        A = np.array([[1.0, 0.0, -t[1]], [0.0, 1.0, t[0]], [0.0, 0.0, 1.0]])
        C = A @ C @ A.T
    return PlanarBound(C, int(inlier.sum()), int(plane.sum()))
