"""Teach odometry: LiDAR odometry with kiss-icp, or an external odometry topic.

The teach graph's edges are relative poses between LiDAR frames (paper Sec. III-C). Two
sources, selected by ``TeachOdometryConfig.source``:

- ``kiss-icp``: the maintained KISS-ICP pipeline (Vizzo et al., RA-L 2023) on the LiDAR
  stream; it deskews every sweep with its constant-velocity model from the per-point
  timestamps. We keep its poses (``T_odom_lidar`` at each frame) and re-deskew the frame
  to its header stamp with those poses so the stored node scans are motion-free.
- ``topic:/name``: any ``nav_msgs/Odometry`` (LIO-SAM, FAST-LIO, wheel-inertial) in the
  bag; its base poses are interpolated at the LiDAR stamps and moved to the LiDAR frame
  with the extrinsic ``T_base_lidar``.

Either way the result is ``T_route_lidar`` per LiDAR frame, with the first frame at the
origin of the ``route`` frame.

Doppler scale (:func:`doppler_scale_correction`, beyond the paper): wheel odometry is long
or short by its slip (the simulator's 1 %, more on grass or gravel), and LiDAR odometry
loses its scale along a featureless corridor. The teach radar's Doppler measures the
forward speed metrically whatever the geometry, so the odometry's forward speed is
compared with it over a sliding window of path length and each increment's translation is
rescaled by the window's least-squares ratio. Rotations are kept: the Doppler's yaw rate
from a 0.3 m lever arm is far noisier than the odometry's.

Plausibility (:func:`odometry_plausibility`, beyond the paper): the scale correction only
uses samples within 20 % of the Doppler, so an odometry that is wrong by more (a stalled
kiss-icp, a wrong wheel radius) is left as it is. The teach compares the final track's
forward speed with the Doppler's at every radar frame, counting frames where the odometry
stands still while the Doppler says the robot moves as disagreement, and refuses the route
(or warns and marks it) when too many frames, or the drive's length, disagree.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ltr2_cmr.lidar_attitude import LidarAttitudeConfig
from ltr2_core.frames import FrameError, LidarFrame
from ltr2_core.se3 import invert

__all__ = ["OdometryError", "TeachOdometryConfig", "KissOdometry", "OdometryTrack", "odometry_from_topic",
           "doppler_scale_correction", "odometry_forward_speed", "base_increments", "odometry_plausibility",
           "PLAUSIBILITY_MODES"]

#: what the teach does with an implausible odometry: refuse the route, or build it with a warning
PLAUSIBILITY_MODES = ("refuse", "warn")


class OdometryError(FrameError):
    """The teach odometry cannot be computed (no frames, a gap, a lost track)."""


class TeachOdometryConfig(BaseModel):
    """``teach.odometry`` section of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    source: str = "kiss-icp"  #: "kiss-icp" or "topic:/odom_topic"
    max_range_m: float = Field(80.0, gt=0.0)
    min_range_m: float = Field(1.0, ge=0.0)  #: the robot's own body and the mount
    voxel_size_m: float = Field(0.5, gt=0.0)  #: kiss-icp's map voxel (its auto value is max_range / 100)
    deskew: bool = True
    max_points_per_voxel: int = Field(20, ge=1)
    max_threads: int = Field(1, ge=0)  #: kiss-icp registration threads (0 = all cores)
    #: drop points lower than this in the LiDAR frame before kiss-icp (None: keep all). On
    #: smooth ground a 32-beam LiDAR samples concentric rings that move with the sensor and
    #: pull point-to-point ICP toward zero motion (measured: benchmarks/teach_odometry.py).
    min_height_m: float | None = None
    max_frame_translation_m: float = Field(1.0, gt=0.0)  #: a larger jump between 10 Hz frames is a lost track
    max_gap_s: float = Field(0.5, gt=0.0)  #: a larger gap between LiDAR frames is a dropped sensor
    #: rescale the odometry's translations to the teach radar's Doppler forward speed (beyond the
    #: paper; :func:`doppler_scale_correction`): wheel slip makes the Scout's odometry long (the
    #: simulator's 1 %), and a featureless corridor leaves nothing else to fix it
    doppler_scale: bool = True
    doppler_scale_window_m: float = Field(40.0, gt=0.0)  #: path length over which one scale is fitted
    doppler_scale_min_speed_mps: float = Field(0.3, ge=0.0)  #: slower samples carry no scale
    #: a sample whose Doppler/odometry speed ratio is farther than this from 1 is an outlier
    doppler_scale_max_ratio_error: float = Field(0.2, gt=0.0, lt=1.0)
    #: fewer valid samples in a window: the whole route's scale; fewer on the route: no correction
    doppler_scale_min_samples: int = Field(100, ge=1)
    #: odometry that disagrees with the Doppler (odometry_plausibility): "refuse" the route, or
    #: "warn" (build it, warn on stderr, mark the route's metadata)
    plausibility: str = "refuse"
    #: a radar frame is moving when either speed exceeds this; the odometry below it while the
    #: Doppler is above counts as disagreement (stopped odometry)
    plausibility_min_speed_mps: float = Field(0.3, gt=0.0, le=5.0, allow_inf_nan=False)
    #: a moving frame disagrees when the speeds differ by more than this fraction of the larger
    plausibility_speed_tolerance: float = Field(0.3, gt=0.0, lt=1.0, allow_inf_nan=False)
    #: the route is refused when more than this fraction of the moving frames disagree. Measured on
    #: 10 m simulated teach drives (docs/measured.md): at most 0.10 for a working odometry, 0.70-1.0
    #: for a stalled kiss-icp
    plausibility_max_disagreeing_fraction: float = Field(0.3, gt=0.0, lt=1.0, allow_inf_nan=False)
    #: ... or when the odometry's length differs from the Doppler-integrated one by more than this
    #: fraction (measured: at most 0.013 for a working odometry; 0.13 and 0.19 for one 15 % and
    #: 20 % short, which the scale correction's outlier gate leaves as they are)
    plausibility_max_length_error: float = Field(0.1, gt=0.0, lt=1.0, allow_inf_nan=False)
    #: fewer valid radar frames (or a drive shorter than 1 m by both): no verdict, the route is built
    plausibility_min_samples: int = Field(20, ge=1)
    #: roll, pitch and z of a planar (wheel) odometry from LiDAR key-frame registrations (beyond
    #: the paper; ltr2_cmr.lidar_attitude): without them a route over ramps has flat nodes whose
    #: scans are pitched by the terrain (median 4 deg, up to 23 deg between nodes on slopes)
    lidar_attitude: LidarAttitudeConfig = Field(default_factory=LidarAttitudeConfig)

    @field_validator("source")
    @classmethod
    def _check_source(cls, v: str) -> str:
        if v != "kiss-icp" and not (v.startswith("topic:") and len(v) > len("topic:")):
            raise ValueError(f"odometry source must be 'kiss-icp' or 'topic:/name', got {v!r}")
        return v

    @model_validator(mode="after")
    def _check_ranges(self) -> TeachOdometryConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m:g}) must be below max_range_m ({self.max_range_m:g})")
        return self

    @field_validator("plausibility")
    @classmethod
    def _check_plausibility(cls, v: str) -> str:
        if v not in PLAUSIBILITY_MODES:
            raise ValueError(f"odometry.plausibility must be one of {', '.join(PLAUSIBILITY_MODES)}, got {v!r}")
        return v

    @property
    def topic(self) -> str | None:
        return self.source[len("topic:"):] if self.source.startswith("topic:") else None


@dataclass
class OdometryTrack:
    """Poses of the LiDAR frames in the ``route`` frame (first frame = origin)."""

    stamps: np.ndarray  #: (N,) LiDAR header stamps, s
    T_route_lidar: np.ndarray  #: (N, 4, 4)
    source: str
    #: what :func:`doppler_scale_correction` did (None: not run)
    scale_correction: dict | None = None
    #: what :func:`ltr2_cmr.lidar_attitude.fuse_lidar_attitude` did (None: not run)
    attitude_correction: dict | None = None
    #: :func:`odometry_plausibility`'s report (None: not run)
    plausibility: dict | None = None

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """Poses interpolated (linear in translation, slerp in rotation) at times ``t``."""
        from ltr2_cmr.bagio import interpolate_pose

        return interpolate_pose(self.stamps, self.T_route_lidar, np.atleast_1d(t))

    def path_length_m(self) -> float:
        p = self.T_route_lidar[:, :3, 3]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _kiss_config(cfg: TeachOdometryConfig):
    from kiss_icp.config import KISSConfig

    kc = KISSConfig()
    kc.data.max_range = cfg.max_range_m
    kc.data.min_range = cfg.min_range_m
    kc.data.deskew = cfg.deskew
    kc.mapping.voxel_size = cfg.voxel_size_m
    kc.mapping.max_points_per_voxel = cfg.max_points_per_voxel
    kc.registration.max_num_threads = cfg.max_threads
    return kc


class KissOdometry:
    """kiss-icp over a stream of LiDAR frames; ``T_route_lidar`` at every frame's header stamp.

    The pose is the one kiss-icp reports after registering the frame (its deskewing
    reference); the LiDAR header stamp is the time of the sweep's last column (rslidar_sdk's
    default and the simulator's). Drift against ground truth: benchmarks/teach_odometry.py.
    """

    def __init__(self, cfg: TeachOdometryConfig | None = None) -> None:
        from kiss_icp.kiss_icp import KissICP

        self.cfg = cfg or TeachOdometryConfig()
        self._kiss = KissICP(_kiss_config(self.cfg))
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []

    def process(self, frame: LidarFrame) -> np.ndarray:
        """Register one frame; returns ``T_route_lidar`` at its header stamp.

        Raises ``OdometryError`` on an empty frame, a time jump backwards, a gap longer
        than ``max_gap_s`` or an implausible jump (a lost track).
        """
        if len(frame) == 0:
            raise OdometryError(f"empty LiDAR frame at t={frame.stamp:.3f}")
        if self.stamps:
            dt = frame.stamp - self.stamps[-1]
            if dt <= 0:
                raise OdometryError(f"LiDAR time jumped backwards by {-dt:.3f} s at t={frame.stamp:.3f}")
            if dt > self.cfg.max_gap_s:
                raise OdometryError(f"LiDAR gap of {dt:.2f} s at t={frame.stamp:.3f} (max {self.cfg.max_gap_s} s)")
        if frame.timestamps is not None and self.cfg.deskew:
            ts = frame.timestamps - frame.stamp  # kiss-icp normalises them per sweep
        else:
            ts = np.zeros(len(frame))
        pts = frame.points
        if self.cfg.min_height_m is not None:
            keep = pts[:, 2] >= self.cfg.min_height_m
            if keep.sum() < 100:
                raise OdometryError(f"only {int(keep.sum())} LiDAR points above {self.cfg.min_height_m} m "
                                    f"at t={frame.stamp:.3f}")
            pts, ts = pts[keep], ts[keep]
        self._kiss.register_frame(np.ascontiguousarray(pts, dtype=np.float64), np.ascontiguousarray(ts))
        T = np.array(self._kiss.last_pose, dtype=np.float64)
        if self.poses:
            jump = float(np.linalg.norm(T[:3, 3] - self.poses[-1][:3, 3]))
            if jump > self.cfg.max_frame_translation_m:
                raise OdometryError(f"kiss-icp jumped {jump:.2f} m between frames at t={frame.stamp:.3f}: track lost")
        self.stamps.append(float(frame.stamp))
        self.poses.append(T)
        return T

    def track(self) -> OdometryTrack:
        if not self.poses:
            raise OdometryError("no LiDAR frames were registered")
        P = np.asarray(self.poses)
        P = np.einsum("ij,njk->nik", invert(P[0]), P)
        return OdometryTrack(np.asarray(self.stamps), P, "kiss-icp")


def run_kiss_icp(frames: Iterable[LidarFrame], cfg: TeachOdometryConfig | None = None,
                 progress: Callable[[int], None] | None = None) -> OdometryTrack:
    """kiss-icp over all frames (the offline teach build)."""
    odo = KissOdometry(cfg)
    for k, frame in enumerate(frames):
        odo.process(frame)
        if progress:
            progress(k)
    return odo.track()


def odometry_from_topic(stamps_odom: np.ndarray, T_odom_base: np.ndarray, lidar_stamps: np.ndarray,
                        T_base_lidar: np.ndarray, source: str, max_gap_s: float = 0.5) -> OdometryTrack:
    """An external odometry (base poses) at the LiDAR stamps, as ``T_route_lidar``."""
    from ltr2_cmr.bagio import interpolate_pose

    stamps_odom = np.asarray(stamps_odom, float)
    lidar_stamps = np.asarray(lidar_stamps, float)
    if len(stamps_odom) < 2:
        raise OdometryError(f"{source}: fewer than 2 odometry messages")
    if np.any(np.diff(stamps_odom) <= 0):
        raise OdometryError(f"{source}: odometry stamps are not increasing")
    gaps = np.diff(stamps_odom)
    if gaps.max() > max_gap_s:
        k = int(gaps.argmax())
        raise OdometryError(f"{source}: odometry gap of {gaps[k]:.2f} s at t={stamps_odom[k]:.3f}")
    # a LiDAR frame up to max_gap_s before the first (after the last) odometry message takes
    # the end pose (the recorder catches the topics in any order); farther ones are an error
    inside = (lidar_stamps >= stamps_odom[0] - max_gap_s) & (lidar_stamps <= stamps_odom[-1] + max_gap_s)
    if not inside.all():
        raise OdometryError(f"{source}: {int((~inside).sum())} LiDAR frames lie more than {max_gap_s} s outside "
                            f"the odometry's time span")
    T_odom_lidar = interpolate_pose(stamps_odom, T_odom_base, lidar_stamps, clamp_s=max_gap_s) @ T_base_lidar
    T = np.einsum("ij,njk->nik", invert(T_odom_lidar[0]), T_odom_lidar)
    return OdometryTrack(lidar_stamps.copy(), T, source)


# ----------------------------------------------------------------------------- Doppler scale


def base_increments(track: OdometryTrack, T_base_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base poses ``T_route_base`` (N, 4, 4) and the base's motion between consecutive
    LiDAR frames ``T_b(k)_b(k+1)`` (N-1, 4, 4)."""
    B = track.T_route_lidar @ invert(T_base_lidar)
    return B, invert(B[:-1]) @ B[1:]


def odometry_forward_speed(track: OdometryTrack, T_base_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed forward speed of the base on each LiDAR-to-LiDAR segment: (mid-times, m/s)."""
    _, D = base_increments(track, T_base_lidar)
    dt = np.diff(track.stamps)
    return 0.5 * (track.stamps[1:] + track.stamps[:-1]), D[:, 0, 3] / dt


def doppler_scale_correction(track: OdometryTrack, T_base_lidar: np.ndarray, radar_stamps: np.ndarray,
                             doppler_forward_mps: np.ndarray, doppler_valid: np.ndarray,
                             cfg: TeachOdometryConfig | None = None) -> OdometryTrack:
    """The track with each increment's translation rescaled to the Doppler's forward speed.

    ``doppler_forward_mps`` is the base's forward speed from the radar's ego-velocity at each
    ``radar_stamps`` (``ltr2_cmr.doppler.base_twist_from_radar_velocity``), ``doppler_valid``
    its fit status. A sample counts where both speeds exceed ``doppler_scale_min_speed_mps``
    and their ratio is within ``doppler_scale_max_ratio_error`` of 1. For each segment the
    scale is ``Σ v_d v_o / Σ v_o²`` (least squares of ``v_d = s v_o``) over the samples within
    half a window of path length; a window with too few samples takes the route's scale, a
    route with too few leaves the track as it is (``status: insufficient``). The returned
    track's ``scale_correction`` says what was done.
    """
    cfg = cfg or TeachOdometryConfig()
    n = len(track)
    report: dict = {"status": "insufficient", "window_m": cfg.doppler_scale_window_m, "samples": 0}
    if n < 2:
        return OdometryTrack(track.stamps, track.T_route_lidar, track.source, report)
    mid, v_seg = odometry_forward_speed(track, T_base_lidar)
    step = np.linalg.norm(np.diff(track.T_route_lidar[:, :3, 3], axis=0), axis=1)
    s_mid = np.cumsum(step) - 0.5 * step  # path length at each segment's middle
    t_r = np.asarray(radar_stamps, float)
    v_d = np.asarray(doppler_forward_mps, float)
    ok = np.asarray(doppler_valid, bool) & np.isfinite(v_d) & (t_r >= mid[0]) & (t_r <= mid[-1])
    v_o = np.interp(t_r, mid, v_seg)
    s_r = np.interp(t_r, mid, s_mid)
    vmin = cfg.doppler_scale_min_speed_mps
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = v_d / v_o
    ok &= (np.abs(v_o) > vmin) & (np.abs(v_d) > vmin) & (np.abs(ratio - 1.0) <= cfg.doppler_scale_max_ratio_error)
    report["samples"] = int(ok.sum())
    report["rejected_samples"] = int((np.asarray(doppler_valid, bool) & (np.abs(v_o) > vmin)).sum() - ok.sum())
    if ok.sum() < cfg.doppler_scale_min_samples:
        return OdometryTrack(track.stamps, track.T_route_lidar, track.source, report)
    order = np.argsort(s_r[ok], kind="stable")
    s_k, vd_k, vo_k = s_r[ok][order], v_d[ok][order], v_o[ok][order]
    global_scale = float(np.dot(vd_k, vo_k) / np.dot(vo_k, vo_k))
    # windowed sums by prefix sums: O(N log N) for routes of any length
    c_dv = np.concatenate([[0.0], np.cumsum(vd_k * vo_k)])
    c_vv = np.concatenate([[0.0], np.cumsum(vo_k * vo_k)])
    half = 0.5 * cfg.doppler_scale_window_m
    lo = np.searchsorted(s_k, s_mid - half, side="left")
    hi = np.searchsorted(s_k, s_mid + half, side="right")
    count = hi - lo
    with np.errstate(divide="ignore", invalid="ignore"):
        windowed = (c_dv[hi] - c_dv[lo]) / (c_vv[hi] - c_vv[lo])
    scale = np.where(count >= cfg.doppler_scale_min_samples, windowed, global_scale)
    B, D = base_increments(track, T_base_lidar)
    D[:, :3, 3] *= scale[:, None]
    B_new = np.empty_like(B)
    B_new[0] = B[0]
    for k in range(n - 1):  # sequential composition; 10 Hz over 10 km is 10^5 products
        B_new[k + 1] = B_new[k] @ D[k]
    T_new = B_new @ T_base_lidar
    new_len = float(np.linalg.norm(np.diff(T_new[:, :3, 3], axis=0), axis=1).sum())
    report.update(status="applied", global_scale=round(global_scale, 5),
                  scale_min=round(float(scale.min()), 5), scale_max=round(float(scale.max()), 5),
                  windows_on_global=int((count < cfg.doppler_scale_min_samples).sum()),
                  length_before_m=round(float(step.sum()), 3), length_after_m=round(new_len, 3))
    return OdometryTrack(track.stamps.copy(), T_new, track.source, report)


# ----------------------------------------------------------------------------- plausibility


def odometry_plausibility(track: OdometryTrack, T_base_lidar: np.ndarray, radar_stamps: np.ndarray,
                          doppler_forward_mps: np.ndarray, doppler_valid: np.ndarray,
                          cfg: TeachOdometryConfig | None = None) -> dict:
    """Does the track's forward speed agree with the radar's Doppler over the whole drive?

    Pure: returns a report and raises nothing. At every valid radar frame inside the track's
    time span the odometry's forward speed ``v_o`` (interpolated between LiDAR frames) is
    compared with the Doppler's ``v_d``. A frame is *moving* when either ``|v|`` exceeds
    ``plausibility_min_speed_mps``; a moving frame *disagrees* when only one of the two
    exceeds it (the odometry standing still while the Doppler moves is the failure a
    stalled kiss-icp shows, and a speed ratio cannot see it) or when ``|v_o - v_d|`` exceeds
    ``plausibility_speed_tolerance`` of the larger speed. The path lengths are ``∫|v| dt``
    of both over the same radar stamps (trapezoid), so gaps in the Doppler count alike.

    Verdict ``fail`` when the disagreeing fraction of moving frames exceeds
    ``plausibility_max_disagreeing_fraction`` or the length error ``L_o / L_d - 1`` exceeds
    ``plausibility_max_length_error`` in magnitude; ``insufficient`` (no verdict) with fewer
    than ``plausibility_min_samples`` valid frames or when neither length reaches 1 m (a
    standstill teach); ``pass`` otherwise. ``reasons`` says which bound failed, in words.
    """
    cfg = cfg or TeachOdometryConfig()
    vmin, tol = cfg.plausibility_min_speed_mps, cfg.plausibility_speed_tolerance
    report: dict = {"verdict": "insufficient", "mode": cfg.plausibility, "samples": 0, "moving_samples": 0,
                    "disagreeing_samples": 0, "stopped_odometry_samples": 0, "disagreeing_fraction": None,
                    "odometry_length_m": None, "doppler_length_m": None, "length_error": None,
                    "max_disagreeing_fraction": cfg.plausibility_max_disagreeing_fraction,
                    "max_length_error": cfg.plausibility_max_length_error, "speed_tolerance": tol,
                    "min_speed_mps": vmin, "reasons": []}
    if len(track) < 2:
        return report
    mid, v_seg = odometry_forward_speed(track, T_base_lidar)
    t_r = np.asarray(radar_stamps, float)
    v_d = np.asarray(doppler_forward_mps, float)
    ok = np.asarray(doppler_valid, bool) & np.isfinite(v_d) & np.isfinite(t_r)
    ok &= (t_r >= track.stamps[0]) & (t_r <= track.stamps[-1])
    order = np.argsort(t_r[ok], kind="stable")
    t_k, vd_k = t_r[ok][order], v_d[ok][order]
    vo_k = np.interp(t_k, mid, v_seg)
    report["samples"] = int(len(t_k))
    if len(t_k) < max(cfg.plausibility_min_samples, 2):
        return report
    o_moving, d_moving = np.abs(vo_k) > vmin, np.abs(vd_k) > vmin
    moving = o_moving | d_moving
    mismatch = np.abs(vo_k - vd_k) > tol * np.maximum(np.abs(vo_k), np.abs(vd_k))
    disagree = moving & ((o_moving != d_moving) | mismatch)
    stopped = d_moving & ~o_moving
    L_o = float(np.trapezoid(np.abs(vo_k), t_k))
    L_d = float(np.trapezoid(np.abs(vd_k), t_k))
    n_moving = int(moving.sum())
    fraction = float(disagree.sum() / n_moving) if n_moving else 0.0
    report.update(moving_samples=n_moving, disagreeing_samples=int(disagree.sum()),
                  stopped_odometry_samples=int(stopped.sum()), disagreeing_fraction=round(fraction, 4),
                  odometry_length_m=round(L_o, 3), doppler_length_m=round(L_d, 3),
                  track_length_m=round(track.path_length_m(), 3))
    if max(L_o, L_d) < 1.0:
        return report
    length_error = L_o / L_d - 1.0 if L_d > 0 else float("inf")
    report["length_error"] = round(length_error, 4) if np.isfinite(length_error) else None
    reasons = []
    if fraction > cfg.plausibility_max_disagreeing_fraction:
        reasons.append(f"{100 * fraction:.0f} % of {n_moving} moving radar frames disagree "
                       f"(max {100 * cfg.plausibility_max_disagreeing_fraction:.0f} %, "
                       f"{int(stopped.sum())} with the odometry stopped)")
    if not abs(length_error) <= cfg.plausibility_max_length_error:
        reasons.append(f"{L_o:.1f} m of odometry for {L_d:.1f} m of Doppler travel "
                       f"(max {100 * cfg.plausibility_max_length_error:.0f} % apart)")
    report.update(verdict="fail" if reasons else "pass", reasons=reasons)
    return report
