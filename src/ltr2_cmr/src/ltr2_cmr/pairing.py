"""Pairing of radar and LiDAR frames by ground truth, and perturbed priors.

Shared by the CMR's training data (:mod:`ltr2_cmr.cmr.data`) and the open-loop benchmark
(``ltr2_ros.openloop``), which must pair and perturb exactly alike so that a benchmark
measures the network on the pairs and priors it was trained on. Here, on the floor both
stand on, rather than in the benchmark, so the training data needs nothing from above.
Pure numpy (scipy's KD-tree inside the pairing functions).
"""

from __future__ import annotations

import numpy as np

from ltr2_core.se3 import from_xyz_yaw

__all__ = ["pair_ahead", "pair_at_offsets", "perturb_prior"]


def perturb_prior(T_true: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_yaw_deg: float,
                  extra_yaw_deg: float) -> np.ndarray:
    """The prior: the radar pose moved in its own (level) frame by N(0, σ_t) in x and y and
    rotated about itself by N(0, σ_yaw) (+ N(0, extra)) in yaw: ``T_true @ Δ``, so the prior's
    error is exactly the drawn perturbation, whatever the radar's distance from the LiDAR."""
    dx, dy = rng.normal(0.0, sigma_t, 2)
    dyaw_deg = rng.normal(0.0, sigma_yaw_deg) + (rng.normal(0.0, extra_yaw_deg) if extra_yaw_deg > 0 else 0.0)
    dyaw = np.deg2rad(dyaw_deg)
    return T_true @ from_xyz_yaw(dx, dy, 0.0, dyaw)


def pair_ahead(radar_poses: np.ndarray, lidar_poses: np.ndarray, max_distance: float) -> list[tuple[int, int]]:
    """(radar i, lidar j): the LiDAR pose nearest ahead of each radar pose within max_distance.

    "Ahead" is along the radar's heading; poses facing the other way (a route passing
    itself in the opposite direction) are ignored.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(lidar_poses[:, :2, 3])
    heading_l = lidar_poses[:, :2, 0]
    out = []
    for i, T in enumerate(radar_poses):
        cand = tree.query_ball_point(T[:2, 3], max_distance)
        if not cand:
            continue
        cand = np.asarray(cand)
        d = lidar_poses[cand, :2, 3] - T[:2, 3]
        ahead = (d @ T[:2, 0] > 0) & (heading_l[cand] @ T[:2, 0] > 0)
        if not np.any(ahead):
            continue
        c, dd = cand[ahead], np.linalg.norm(d[ahead], axis=1)
        out.append((i, int(c[np.argmin(dd)])))
    return out


def pair_at_offsets(radar_poses: np.ndarray, lidar_poses: np.ndarray, ahead_m: tuple[float, float], seed: int = 0,
                    max_lateral_m: float = 1.5, tolerance_m: float = 0.3) -> list[tuple[int, int]]:
    """(radar i, lidar j) with LiDAR j about d ahead of radar i along its heading, d ~ U(ahead_m).

    Facing the same way (cos > 0.7), within ``max_lateral_m`` of the radar's line of travel
    and within ``tolerance_m`` of the drawn distance; radar frames without such a frame are
    skipped."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    lo, hi = float(ahead_m[0]), float(ahead_m[1])
    tree = cKDTree(lidar_poses[:, :2, 3])
    out = []
    for i, T in enumerate(radar_poses):
        d = rng.uniform(lo, hi)
        heading = T[:2, 0] / max(np.linalg.norm(T[:2, 0]), 1e-9)
        cand = tree.query_ball_point(T[:2, 3] + d * heading, max_lateral_m + tolerance_m)
        if not cand:
            continue
        cand = np.asarray(cand)
        rel = lidar_poses[cand, :2, 3] - T[:2, 3]
        fwd = rel @ heading
        lat = np.abs(rel @ np.array([-heading[1], heading[0]]))
        same = lidar_poses[cand, :2, 0] @ heading > 0.7
        ok = same & (lat <= max_lateral_m) & (np.abs(fwd - d) <= tolerance_m)
        if ok.any():
            k = np.flatnonzero(ok)[np.argmin(np.abs(fwd[ok] - d))]
            out.append((i, int(cand[k])))
    return out
