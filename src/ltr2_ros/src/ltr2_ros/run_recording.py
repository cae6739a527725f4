"""Recording a repeat for fine-tuning: one :class:`ltr2_gtsam.route_db.RunRecorder` row per
radar frame, filled from the pipeline's :class:`~ltr2_ros.repeat.FrameResult`.

The CLI's closed loop, the repeat node (with the registration in process or through the CMR
service) and the tests all record through :func:`record_frame`, so a run recorded anywhere
has the same content: the radar points as they arrived, the stamp, the target node, the
prior handed to the registration, the pose the method started from, its output ``T_l_r``, its
score, whether the pipeline accepted it, the pipeline's estimate, and (simulator only) the
truth.
"""

from __future__ import annotations

import platform
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.frames import RadarFrame


def radar_rows(frame: RadarFrame) -> np.ndarray:
    """(N, 5) x y z doppler power_db of a frame (power NaN where the driver has none)."""
    pts = np.asarray(frame.points, float).reshape(-1, 3)
    n = len(pts)
    dop = np.asarray(frame.doppler, float).reshape(-1) if frame.doppler is not None else np.full(n, np.nan)
    power = np.asarray(frame.power_db, float).reshape(-1) if frame.power_db is not None else np.full(n, np.nan)
    if len(dop) != n or len(power) != n:  # a malformed frame is recorded by its points only
        dop, power = np.full(n, np.nan), np.full(n, np.nan)
    return np.column_stack([pts, dop, power])


def run_metadata(kind: str, route_path: str | Path, checkpoint: dict[str, Any] | None, settings: dict[str, Any],
                 T_base_lidar: np.ndarray, T_base_radar: np.ndarray, config_hash: str = "",
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``runs.meta`` of a repeat: date, checkpoint and its config hash, git revision, settings."""
    from ltr2_cmr.finetune.pipeline import route_digest
    from ltr2_core.provenance import git_revision
    from ltr2_gtsam.route_db import Route

    with Route.open(route_path) as route:
        digest = route_digest(route.metadata)
    return {
        "kind": kind,  # 'closed-loop' (simulator CLI), 'node' (a robot or a bag), ...
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "route": str(route_path),
        "route_digest": digest,  # fine-tuning refuses a run recorded on another route
        "checkpoint": checkpoint or {},
        "config_hash": config_hash,
        "git_revision": git_revision(),
        "host": platform.node(),
        "extrinsics": {"T_base_lidar": np.asarray(T_base_lidar, float).tolist(),
                       "T_base_radar": np.asarray(T_base_radar, float).tolist()},
        "settings": settings,
        **(extra or {}),
    }


def record_frame(recorder: Any, frame: RadarFrame, res: Any, truth: np.ndarray | None = None) -> None:
    """Add the frame and what the pipeline made of it (``res``: a FrameResult) to ``recorder``."""
    T_out = getattr(res, "T_node_radar_output", None)
    recorder.add_frame(
        stamp=float(res.stamp), target=int(res.target_node) if res.T_route_radar is not None else -1,
        reg_node=int(res.registration_node), accepted=bool(res.registration_ok),
        success=res.T_node_radar_registered is not None, score=res.registration_score,
        radar=radar_rows(frame), state=str(res.status.state),
        prior=res.T_node_radar_prior, start=res.T_node_radar_start,
        T_l_r=res.T_node_radar_registered if res.T_node_radar_registered is not None else T_out,
        T_route_radar=res.T_route_radar, truth=truth)
