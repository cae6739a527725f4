"""A route node's compact scan back as a LiDAR frame (the repeat's and fine-tuning's targets).

The route stores each node's LiDAR frame as its cylindrical image (``route_db.CompactScan``);
the network's LiDAR branch and the classical methods take a :class:`LidarFrame`. Image rows are
ordered by elevation, rings by the driver (the Helios's are not monotonic), so each point's
ring is the projector's ``row_to_ring`` of its row: the frame projects back onto exactly the
pixels it came from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ltr2_core.frames import LidarFrame

_PROJECTOR: Any = None


class ScanShapeError(ValueError):
    """A route's scans were made with another LiDAR or preprocessing config than this one."""


def default_projector() -> Any:
    """The cylindrical projector of config/ltr2.yaml's preprocessing (cached)."""
    global _PROJECTOR
    if _PROJECTOR is None:
        from ltr2_cmr.preprocess import CylindricalProjector, load_preprocess_config

        _PROJECTOR = CylindricalProjector.from_config(load_preprocess_config())
    return _PROJECTOR


def scan_to_frame(scan: Any, stamp: float, frame_id: str = "rslidar", projector: Any = None) -> LidarFrame:
    """The LiDAR frame of a route node's compact scan (see the module docstring)."""
    pts, inten, rows = scan.to_points()
    projector = projector or default_projector()
    if tuple(projector.shape) != tuple(scan.shape):
        raise ScanShapeError(f"route scans are {scan.shape[0]} x {scan.shape[1]}, the projector is "
                             f"{projector.shape[0]} x {projector.shape[1]}: another LiDAR or preprocessing config")
    ring = projector.row_to_ring[rows].astype(np.int64)
    return LidarFrame(stamp=float(stamp), points=pts, intensity=inten, frame_id=frame_id,
                      ring=ring, timestamps=None, num_rings=int(scan.shape[0]))
