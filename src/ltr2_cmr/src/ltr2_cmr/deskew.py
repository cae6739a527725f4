"""Motion compensation of a spinning-LiDAR sweep from per-point timestamps.

A sweep's points are measured in the sensor frame at their own firing times; with a pose
source ``T_world_lidar(t)`` every point is moved into the sensor frame at one reference
time: ``p_ref = inv(T(t_ref)) @ T(t_i) @ p_i``. Teach frames are deskewed with the teach
odometry (kiss-icp deskews the same way internally); benchmarks use ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ltr2_core.frames import FrameError, LidarFrame
from ltr2_core.se3 import invert


def deskew(frame: LidarFrame, pose_at: Callable[[np.ndarray], np.ndarray], t_ref: float | None = None,
           time_bins: int = 64) -> LidarFrame:
    """The frame with every point expressed at ``t_ref`` (default: the header stamp).

    ``pose_at(times) -> (K, 4, 4)`` gives T_world_lidar. Points are grouped into
    ``time_bins`` bins of firing time (a column group) so only K poses are evaluated.
    Points whose time is not finite cannot be placed in time and are left out of the
    result (the driver adapter drops them already, counted); a reference time that is not
    finite raises :class:`~ltr2_core.frames.FrameError`, before any pose is asked for.
    """
    if frame.timestamps is None or len(frame) == 0:
        return frame
    t_ref = frame.stamp if t_ref is None else t_ref
    if t_ref is None or not math.isfinite(float(t_ref)):
        raise FrameError(f"deskew: reference time {t_ref} is not finite (the frame's stamp)")
    if int(time_bins) < 1:
        raise FrameError(f"deskew: time_bins must be >= 1, got {time_bins}")
    ts = np.asarray(frame.timestamps, dtype=np.float64).reshape(-1)
    if ts.shape[0] != len(frame):
        raise FrameError(f"deskew: {ts.shape[0]} timestamps for {len(frame)} points")
    timed = np.isfinite(ts)
    if not timed.all():
        frame = _subset(frame, timed)
        ts = ts[timed]
        if len(frame) == 0:
            return frame
    edges = np.linspace(ts.min(), ts.max() + 1e-9, time_bins + 1)
    bins = np.clip(np.digitize(ts, edges) - 1, 0, time_bins - 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    poses = pose_at(np.concatenate([[t_ref], centres]))
    T_ref_inv = invert(poses[0])
    rel = np.einsum("ij,kjl->kil", T_ref_inv, poses[1:])  # (K, 4, 4): T_ref_ti
    R = rel[bins, :3, :3]
    t = rel[bins, :3, 3]
    pts = np.einsum("nij,nj->ni", R, frame.points) + t
    return LidarFrame(stamp=t_ref, points=pts, intensity=frame.intensity, frame_id=frame.frame_id,
                      ring=frame.ring, timestamps=np.full(len(pts), t_ref), num_rings=frame.num_rings)


def _subset(frame: LidarFrame, keep: np.ndarray) -> LidarFrame:
    """The frame's points where ``keep`` (every per-point array cut the same way)."""
    def cut(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else np.asarray(a)[keep]

    return LidarFrame(stamp=frame.stamp, points=np.asarray(frame.points)[keep], intensity=cut(frame.intensity),
                      frame_id=frame.frame_id, ring=cut(frame.ring), timestamps=cut(frame.timestamps),
                      num_rings=frame.num_rings)
