"""Geometric degeneracy of a teach node: which horizontal directions its LiDAR scan constrains.

Beyond the paper. Between two long walls (the ``corridor`` scenario) a scan constrains the
cross-track position but hardly the along-track one. The CMR network does not say so: it
returns an along-track offset with a good score, and in the corridor that offset was biased
by ~1 m, frame after frame (measured against ground truth), so the repeat graph, which takes
registrations as independent measurements, followed the bias instead of the Doppler motion,
which is accurate to 0.03 m over 60 m there.

The test is the classical one for point-to-plane alignment (Zhang, Kaess and Singh, "On
degeneracy of optimization-based state estimation problems", ICRA 2016): the translational
information of a scan is ``H = Σ n nᵀ`` over its surface normals; an eigenvalue of the
horizontal block far below the other marks a direction the scan does not observe. Two
remedies follow, both from that paper's reading: the registration's translation along a
degenerate direction is replaced by the prior's ("solution remapping", so a biased network
cannot pull the estimate), and the registration's covariance in that direction is inflated
(so the graph takes it from the motion instead).

Normals come from open3d (``estimate_normals`` on a voxel-downsampled cloud); no ROS here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DegeneracyConfig", "Degeneracy", "analyse_scan", "remap_translation", "registration_covariance"]


class DegeneracyConfig(BaseModel):
    """``repeat.degeneracy`` of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    voxel_m: float = Field(0.3, gt=0)  #: downsampling before the normals (even weight per surface area)
    normal_radius_m: float = Field(1.0, gt=0)
    normal_max_nn: int = Field(20, ge=3)
    min_range_m: float = Field(1.0, ge=0)  #: the robot's own returns
    max_range_m: float = Field(40.0, gt=0)  #: the radar's useful range over structure
    max_normal_z: float = Field(0.7, gt=0, le=1)  #: steeper normals are ground: no horizontal information
    #: fewer structure normals than this: no verdict (``observed`` 1); the registration's own
    #: score judges a scan with hardly any structure
    min_normals: int = Field(50, ge=1)
    #: eigenvalue ratio (weak / strong horizontal direction) at or below which the weak direction
    #: is unobserved; measured on the simulated routes: corridor nodes 0.03-0.12 (median 0.05),
    #: campus and the other scenarios 0.10-0.99 (medians 0.36-0.72)
    ratio_degenerate: float = Field(0.05, gt=0)
    ratio_observed: float = Field(0.10, gt=0)  #: at or above: fully observed; log-linear in between
    #: registration sigma along a fully degenerate direction. The remapped translation there is
    #: the prior's, so the factor adds no information of its own, but it must still hold the
    #: estimate: at 10 m the axis was so free that millimetre residuals across it (e.g. the height
    #: against the terrain prior, through the Pose3 chart's rotation-translation coupling) slid
    #: the corridor's estimate 0.36-0.67 m along it within 500 frames; at 1 m, 0.08 m (docs/repeat.md, degeneracy)
    sigma_degenerate_m: float = Field(1.0, gt=0)
    #: a registration against a node with ``observed`` at or above this fixes the position along
    #: the node's weak direction; below, the repeat counts the distance as dead reckoning along
    #: it (``health.max_weak_axis_dead_reckoning_m`` bounds it)
    min_observed_fix: float = Field(0.5, ge=0, le=1)


@dataclass(frozen=True)
class Degeneracy:
    """Horizontal translational information of one scan, in the scan's (LiDAR) frame."""

    information: np.ndarray  #: (2, 2) Σ n_xy n_xyᵀ over the non-ground normals
    weak_direction: np.ndarray  #: (2,) unit eigenvector of the smaller eigenvalue (x, y of the LiDAR frame)
    ratio: float  #: smaller / larger eigenvalue; 1: isotropic, → 0: a corridor
    observed: float  #: weight in [0, 1] of the registration along ``weak_direction`` (1: trust it)
    num_normals: int

    @property
    def degenerate(self) -> bool:
        return self.observed < 1.0


def _weight(ratio: float, cfg: DegeneracyConfig) -> float:
    lo, hi = cfg.ratio_degenerate, max(cfg.ratio_observed, cfg.ratio_degenerate * (1 + 1e-9))
    if not math.isfinite(ratio) or ratio <= lo:
        return 0.0
    if ratio >= hi:
        return 1.0
    return float((math.log(ratio) - math.log(lo)) / (math.log(hi) - math.log(lo)))


def analyse_scan(points: np.ndarray, cfg: DegeneracyConfig | None = None) -> Degeneracy:
    """Degeneracy of a LiDAR scan ``(N, 3)`` in its own frame (NaN rows ignored).

    A scan with fewer than ``min_normals`` structure normals (empty, all ground) gets no
    verdict (``observed`` 1): it has no direction that is weaker than another, and an
    isotropically poor scan is the registration score's business, not this test's.
    """
    cfg = cfg or DegeneracyConfig()
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    r = np.linalg.norm(p[:, :2], axis=1)
    p = p[(r >= cfg.min_range_m) & (r <= cfg.max_range_m)]
    H = np.zeros((2, 2))
    count = 0
    if len(p) >= cfg.normal_max_nn:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(cfg.voxel_m)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_m,
                                                                    max_nn=cfg.normal_max_nn))
        normals = np.asarray(cloud.normals)
        normals = normals[np.abs(normals[:, 2]) < cfg.max_normal_z]
        count = len(normals)
        if count:
            nxy = normals[:, :2]
            H = nxy.T @ nxy
    w, V = np.linalg.eigh(H)  # ascending
    ratio = float(w[0] / w[1]) if w[1] > 1e-9 else 0.0
    weak = V[:, 0] if w[1] > 1e-9 else np.array([1.0, 0.0])
    observed = _weight(ratio, cfg) if count >= cfg.min_normals else 1.0
    return Degeneracy(H, weak / np.linalg.norm(weak), ratio, observed, count)


def _weak_axis_l(deg: Degeneracy) -> np.ndarray:
    return np.array([deg.weak_direction[0], deg.weak_direction[1], 0.0])


def remap_translation(T_l_r: np.ndarray, prior_l_r: np.ndarray, deg: Degeneracy) -> np.ndarray:
    """``T_l_r`` with its translation along the weak direction moved to the prior's (weight ``observed``).

    Rotation and the observed directions are the registration's; only the component of
    ``t - t_prior`` along the weak axis is scaled by ``deg.observed``.
    """
    out = np.array(T_l_r, dtype=float, copy=True)
    if deg.observed >= 1.0:
        return out
    v = _weak_axis_l(deg)
    d = out[:3, 3] - np.asarray(prior_l_r, float)[:3, 3]
    out[:3, 3] -= (1.0 - deg.observed) * float(d @ v) * v
    return out


def registration_covariance(T_l_r: np.ndarray, deg: Degeneracy, sigma_rot_rad: float, sigma_t_m: float,
                            cfg: DegeneracyConfig | None = None) -> np.ndarray:
    """6x6 covariance (GTSAM Pose3 order: rotation, translation; in the radar frame) of a
    registration ``T_l_r`` whose target has degeneracy ``deg``: ``sigma_t_m`` in every
    direction but the weak one, which is interpolated log-linearly to ``sigma_degenerate_m``."""
    cfg = cfg or DegeneracyConfig()
    s_weak = math.exp((1.0 - deg.observed) * math.log(cfg.sigma_degenerate_m) + deg.observed * math.log(sigma_t_m))
    v = _weak_axis_l(deg)
    cov_t_l = sigma_t_m**2 * np.eye(3) + (s_weak**2 - sigma_t_m**2) * np.outer(v, v)
    R = np.asarray(T_l_r, float)[:3, :3]
    cov = np.zeros((6, 6))
    cov[:3, :3] = sigma_rot_rad**2 * np.eye(3)
    cov[3:, 3:] = R.T @ cov_t_l @ R  # a Pose3 prior's translation error is in the pose's (radar) frame
    return cov
