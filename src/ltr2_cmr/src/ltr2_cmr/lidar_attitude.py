"""Roll, pitch and height for a planar teach odometry, from LiDAR registrations (beyond the paper).

A wheel odometry (the Scout's ``/odom``, our default teach source) is 2-D: every pose has
z = 0 and no roll or pitch. On level ground that costs nothing, but on ramps (the ``slopes``
scenario: grades up to ~21°) the route's nodes then disagree with their own LiDAR scans by
the terrain's relative pitch and roll, a median 4° and up to 23° between neighbouring nodes
of a 300 m route. The repeat composes its priors from those node poses (eq. 9/12) and the
CMR, trained for 1° of roll/pitch prior error, is then confidently wrong on every ramp.

The paper teaches on LiDAR odometry, which is 6-DoF. Ours keeps the odometry's x, y and yaw
(the Doppler-rescaled wheels are better along a smooth ramp than a LiDAR scan matcher, see
``benchmarks/teach_odometry.py``) and takes roll, pitch and z from GICP between LiDAR key
frames about a metre apart, where the ground plane makes those three well conditioned:

1. key frames every ``keyframe_spacing_m`` of odometry path (or ``keyframe_yaw_deg`` of turn);
2. open3d's generalized ICP between consecutive key frames, seeded with the odometry
   increment, coarse to fine (:func:`register_pair`); a result that moves far from the
   odometry horizontally, or matches too few points, is dropped;
3. a GTSAM pose graph over the key frames' base poses (:class:`ltr2_gtsam.teach_graph.TeachGraph`):
   odometry between factors, loose in roll, pitch and z when the odometry is planar, and the
   LiDAR between factors, tight in roll, pitch and z and loose in x, y and yaw;
4. every frame's pose follows its key frames: the correction of each key-frame interval
   is interpolated along it in the interval's own frame (:func:`propagate_corrections`).

Pure numpy/open3d/GTSAM; the bag side (reading and deskewing the key frames) is
``ltr2_ros.teach.lidar_attitude_refined``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ltr2_core.se3 import interpolate, invert

__all__ = ["LidarAttitudeConfig", "is_planar", "keyframe_indices", "register_pair", "propagate_corrections",
           "fuse_lidar_attitude", "TeachAttitude"]


class LidarAttitudeConfig(BaseModel):
    """``teach.odometry.lidar_attitude`` of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    #: auto: only when the odometry is planar (z, roll and pitch all zero); on: always; off: never
    mode: Literal["auto", "on", "off"] = "auto"
    #: register, fuse, and again with the key frames deskewed by the fused 3-D track: a planar
    #: track leaves a sweep's pitch motion in it (0.57 deg median error on a ramp, 0.02 deg deskewed)
    passes: int = Field(2, ge=1)
    keyframe_spacing_m: float = Field(1.0, gt=0.0)
    keyframe_yaw_deg: float = Field(10.0, gt=0.0)
    min_range_m: float = Field(1.0, ge=0.0)
    max_range_m: float = Field(40.0, gt=0.0)
    #: coarse-to-fine GICP: one voxel size and correspondence distance per round
    voxel_m: list[float] = Field(default_factory=lambda: [0.6, 0.3])
    max_correspondence_m: list[float] = Field(default_factory=lambda: [1.5, 0.6])
    max_iterations: int = Field(30, ge=1)
    #: a registration matching a smaller fraction of the key frame's points is dropped (a crest
    #: hides most of the next scan: 0.10-0.20 seen with a right match)
    min_fitness: float = Field(0.08, ge=0.0, le=1.0)
    #: ... and one that moves this far from the odometry increment in x/y or yaw
    max_horizontal_deviation_m: float = Field(0.5, gt=0.0)
    max_yaw_deviation_deg: float = Field(5.0, gt=0.0)
    #: LiDAR between factor sigmas in the later key frame's base frame: roll, pitch, yaw (rad)
    #: and x, y, z (m). Tight where the ground constrains a scan match, loose where the wheels
    #: are better (x, y, yaw), so a degenerate match along a smooth corridor cannot pull the route.
    lidar_sigma_rot_rad: list[float] = Field(default_factory=lambda: [0.0035, 0.0035, 0.05])
    lidar_sigma_trans_m: list[float] = Field(default_factory=lambda: [0.3, 0.3, 0.02])
    #: a planar odometry's between factors in roll, pitch (rad) and z (m): it does not measure them
    planar_sigma_roll_pitch_rad: float = Field(0.3, gt=0.0)
    planar_sigma_z_m: float = Field(0.5, gt=0.0)

    @field_validator("mode", mode="before")
    @classmethod
    def _yaml_bool(cls, v: object) -> object:
        """YAML 1.1 (and so ``--set mode=off``) reads on/off as booleans."""
        return {True: "on", False: "off"}.get(v, v) if isinstance(v, bool) else v

    @model_validator(mode="after")
    def _check(self) -> LidarAttitudeConfig:
        if len(self.voxel_m) != len(self.max_correspondence_m) or not self.voxel_m:
            raise ValueError("voxel_m and max_correspondence_m need one value per GICP round (at least one)")
        if len(self.lidar_sigma_rot_rad) != 3 or len(self.lidar_sigma_trans_m) != 3:
            raise ValueError("lidar_sigma_rot_rad and lidar_sigma_trans_m take three values each")
        if min(self.voxel_m + self.max_correspondence_m + self.lidar_sigma_rot_rad + self.lidar_sigma_trans_m) <= 0:
            raise ValueError("voxel sizes, correspondence distances and sigmas must be positive")
        if self.max_range_m <= self.min_range_m:
            raise ValueError("max_range_m must exceed min_range_m")
        return self


def is_planar(T: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether every pose (N, 4, 4) lies in the z = 0 plane with no roll or pitch (a 2-D odometry)."""
    T = np.asarray(T, dtype=float)
    return bool(np.abs(T[:, 2, :3] - np.array([0.0, 0.0, 1.0])).max() < tol and np.abs(T[:, 2, 3]).max() < tol)


def keyframe_indices(T: np.ndarray, spacing_m: float, yaw_deg: float) -> np.ndarray:
    """Frames of a track (N, 4, 4) at least ``spacing_m`` of path or ``yaw_deg`` of heading
    apart; always the first and the last frame. A standstill adds none."""
    T = np.asarray(T, dtype=float)
    n = len(T)
    if n == 0:
        return np.zeros(0, dtype=int)
    step = np.r_[0.0, np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)]
    s = np.cumsum(step)
    heading = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    keys = [0]
    limit = np.radians(yaw_deg)
    for i in range(1, n - 1):
        k = keys[-1]
        if s[i] - s[k] >= spacing_m - 1e-9 or abs(heading[i] - heading[k]) >= limit - 1e-12:
            keys.append(i)
    if n > 1:
        keys.append(n - 1)
    return np.asarray(keys, dtype=int)


def _cloud(points: np.ndarray, cfg: LidarAttitudeConfig):
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    p = p[np.isfinite(r) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)]
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))


def register_pair(source_points: np.ndarray, target_points: np.ndarray, T_init: np.ndarray,
                  cfg: LidarAttitudeConfig) -> tuple[np.ndarray, float, float]:
    """``T_target_source`` by open3d generalized ICP from ``T_init``, coarse to fine.

    Returns (T, fitness, inlier RMSE in m) of the finest round. A library does this (open3d's
    GICP with its own covariance estimation); nothing here is a hand-written matcher.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    src_full, tgt_full = _cloud(source_points, cfg), _cloud(target_points, cfg)
    T = np.asarray(T_init, dtype=np.float64).copy()
    fitness, rmse = 0.0, float("inf")
    for voxel, dist in zip(cfg.voxel_m, cfg.max_correspondence_m, strict=True):
        src, tgt = src_full.voxel_down_sample(voxel), tgt_full.voxel_down_sample(voxel)
        if len(src.points) < 20 or len(tgt.points) < 20:
            return T, 0.0, float("inf")
        res = reg.registration_generalized_icp(
            src, tgt, dist, T, reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations))
        T, fitness, rmse = np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)
    return T, fitness, rmse


def propagate_corrections(T_dense: np.ndarray, keys: np.ndarray, T_keys_new: np.ndarray) -> np.ndarray:
    """Move every pose of a dense track (N, 4, 4) with its key frames' new poses (K, 4, 4).

    A frame f between key frames a and b becomes ``T_new_a · inv(T_a) T_f · C(u)``: the old
    odometry increment from a, then the part u (path fraction, else index fraction) of the
    interval's right correction ``C = inv(E_old) E_new`` (small and local, so slerp/lerp of
    it is well behaved). Key frames land on their new poses exactly; frames before the first
    or after the last key frame take its correction rigidly.
    """
    T_dense = np.asarray(T_dense, dtype=float)
    keys = np.asarray(keys, dtype=int)
    T_new = np.asarray(T_keys_new, dtype=float)
    out = T_dense.copy()
    if len(keys) == 0:
        return out
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(T_dense[:, :3, 3], axis=0), axis=1))]
    out[:keys[0] + 1] = T_new[0] @ invert(T_dense[keys[0]]) @ T_dense[:keys[0] + 1]
    for a, b, Ta, Tb in zip(keys[:-1], keys[1:], T_new[:-1], T_new[1:], strict=True):
        E_old = invert(T_dense[a]) @ T_dense[b]
        C = invert(E_old) @ invert(Ta) @ Tb
        idx = np.arange(a, b + 1)
        span = s[b] - s[a]
        u = (s[idx] - s[a]) / span if span > 1e-9 else (idx - a) / max(b - a, 1)
        D = invert(T_dense[a]) @ T_dense[idx]
        out[idx] = Ta @ D @ interpolate(np.eye(4), C, u)
    out[keys[-1]:] = T_new[-1] @ invert(T_dense[keys[-1]]) @ T_dense[keys[-1]:]
    return out


def fuse_lidar_attitude(T_route_base: np.ndarray, keys: np.ndarray,
                        registrations: Sequence[tuple[np.ndarray, float, float] | None],
                        cfg: LidarAttitudeConfig, planar: bool) -> tuple[np.ndarray, dict]:
    """The dense base track (N, 4, 4) with roll, pitch and z from the key-frame registrations.

    ``registrations[k]`` is ``(T_key_k_key_k+1 in base frames, fitness, rmse)`` or None
    (not registered). Returns the corrected track and a report (also for the route metadata).
    """
    from ltr2_gtsam.noise import covariance_from_sigmas
    from ltr2_gtsam.teach_graph import TeachGraph

    t0 = time.perf_counter()
    T_route_base = np.asarray(T_route_base, dtype=float)
    keys = np.asarray(keys, dtype=int)
    if len(registrations) != max(len(keys) - 1, 0):
        raise ValueError(f"{len(keys)} key frames need {max(len(keys) - 1, 0)} registrations, "
                         f"got {len(registrations)}")
    T_keys = T_route_base[keys]
    lengths = TeachGraph(T_keys)  # for its length-scaled default edge covariance
    odo_edges = invert(T_keys[:-1]) @ T_keys[1:] if len(keys) > 1 else np.zeros((0, 4, 4))
    covs = []
    for E in odo_edges:
        C = lengths.default_edge_covariance(E)
        if planar:  # the odometry says nothing about roll, pitch and z: GTSAM order rx ry rz tx ty tz
            C[0, 0] = C[1, 1] = cfg.planar_sigma_roll_pitch_rad ** 2
            C[5, 5] = cfg.planar_sigma_z_m ** 2
        covs.append(C)
    graph = TeachGraph.from_odometry(T_keys, np.asarray(covs) if covs else None)
    C_lidar = covariance_from_sigmas(cfg.lidar_sigma_rot_rad, cfg.lidar_sigma_trans_m)
    max_yaw = np.radians(cfg.max_yaw_deviation_deg)
    used, rejected = 0, {"unregistered": 0, "fitness": 0, "deviation": 0}
    rejected_at: list[list[float]] = []  #: [key frame, fitness] of the first few low-fitness ones
    pitch_roll = []
    for k, reg in enumerate(registrations):
        if reg is None:
            rejected["unregistered"] += 1
            continue
        T_ab, fitness, _ = reg
        if fitness < cfg.min_fitness or not np.all(np.isfinite(T_ab)):
            rejected["fitness"] += 1
            rejected_at.append([int(keys[k]), round(float(fitness), 3)])
            continue
        dev = invert(odo_edges[k]) @ T_ab
        if (np.hypot(dev[0, 3], dev[1, 3]) > cfg.max_horizontal_deviation_m
                or abs(np.arctan2(dev[1, 0], dev[0, 0])) > max_yaw):
            rejected["deviation"] += 1
            continue
        graph.add_loop(k, k + 1, T_ab, C_lidar)
        used += 1
        pitch_roll.append(np.degrees(np.arccos(np.clip(T_ab[2, 2], -1.0, 1.0))))  # tilt between key frames
    opt = graph.optimize()
    out = propagate_corrections(T_route_base, keys, opt.poses)
    z = out[:, 2, 3]
    report = {
        "status": "applied" if used else "no_registrations",
        "planar_odometry": bool(planar),
        "keyframes": int(len(keys)),
        "registrations_used": int(used),
        "rejected": rejected,
        "low_fitness_at": rejected_at[:20],
        "tilt_between_keyframes_deg_median": round(float(np.median(pitch_roll)), 3) if pitch_roll else None,
        "tilt_between_keyframes_deg_max": round(float(np.max(pitch_roll)), 3) if pitch_roll else None,
        # in the route frame, the first pose's: tilted where the route starts on a ramp
        "height_range_m": round(float(z.max() - z.min()), 3) if len(z) else 0.0,
        "graph_error": [round(opt.initial_error, 3), round(opt.final_error, 3)],
        "fuse_s": round(time.perf_counter() - t0, 3),
    }
    return out, report



class TeachAttitude:
    """Roll, pitch and height of the teach track where a repeat pose is (the repeat side).

    A robot repeating a route stands on the ground the teach drove over, so at the same place
    it has the teach's roll, pitch and height to within its lateral offset times the cross
    slope; the Doppler measures none of them and a registration from a prior pitched wrong
    by a ramp's change goes wrong. :meth:`on_terrain` keeps a pose's x, y and yaw and takes
    the rest from the nearest teach pose in 3-D (so a route that passes over itself picks
    the right level), within ``max_distance_m``; farther, the pose is returned unchanged.
    """

    def __init__(self, T_route_base: np.ndarray, max_distance_m: float = 3.0) -> None:
        from scipy.spatial import cKDTree

        T = np.asarray(T_route_base, dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
            raise ValueError(f"teach track must be (N, 4, 4) with N > 0, got {T.shape}")
        self._T = T
        self._tree = cKDTree(T[:, :3, 3])
        self.max_distance_m = float(max_distance_m)

    def on_terrain(self, T_route_base: np.ndarray) -> np.ndarray:
        """``T_route_base`` with the roll, pitch (ZYX Euler) and z of the nearest teach pose."""
        T = self.terrain_pose(T_route_base)
        return np.asarray(T_route_base, dtype=float).copy() if T is None else T

    def terrain_pose(self, T_route_base: np.ndarray) -> np.ndarray | None:
        """As :meth:`on_terrain`, but None where no teach pose is within ``max_distance_m``."""
        from scipy.spatial.transform import Rotation

        T = np.asarray(T_route_base, dtype=float)
        d, i = self._tree.query(T[:3, 3])
        if not np.isfinite(d) or d > self.max_distance_m:
            return None
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        _, pitch, roll = Rotation.from_matrix(self._T[i, :3, :3]).as_euler("ZYX")
        out = T.copy()
        out[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        out[2, 3] = self._T[i, 2, 3]
        return out
