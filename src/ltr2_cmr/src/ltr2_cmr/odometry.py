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
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator

from ltr2_cmr.frames import FrameError, LidarFrame
from ltr2_gtsam.se3 import invert

__all__ = ["OdometryError", "TeachOdometryConfig", "KissOdometry", "OdometryTrack", "odometry_from_topic"]


class OdometryError(FrameError):
    """The teach odometry cannot be computed (no frames, a gap, a lost track)."""


class TeachOdometryConfig(BaseModel):
    """``teach.odometry`` section of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid")

    source: str = "kiss-icp"  #: "kiss-icp" or "topic:/odom_topic"
    max_range_m: float = 80.0
    min_range_m: float = 1.0  #: the robot's own body and the mount
    voxel_size_m: float = 0.5  #: kiss-icp's map voxel (its auto value is max_range / 100)
    deskew: bool = True
    max_points_per_voxel: int = 20
    max_threads: int = 1  #: kiss-icp registration threads (0 = all cores)
    #: drop points lower than this in the LiDAR frame before kiss-icp (None: keep all). On
    #: smooth ground a 32-beam LiDAR samples concentric rings that move with the sensor and
    #: pull point-to-point ICP toward zero motion (measured: benchmarks/teach_odometry.py).
    min_height_m: float | None = None
    max_frame_translation_m: float = 1.0  #: a larger jump between 10 Hz frames is a lost track
    max_gap_s: float = 0.5  #: a larger gap between LiDAR frames is a dropped sensor

    @field_validator("source")
    @classmethod
    def _check_source(cls, v: str) -> str:
        if v != "kiss-icp" and not (v.startswith("topic:") and len(v) > len("topic:")):
            raise ValueError(f"odometry source must be 'kiss-icp' or 'topic:/name', got {v!r}")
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
