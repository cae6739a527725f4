"""Shared pytest fixtures: the simulated frames several CMR test modules register, and a tiny
route. The packages are imported as installed (editable, ``make setup``)."""

from __future__ import annotations

import gc
from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _unfreeze_the_collector():
    """A repeat freezes the garbage collector's view at its first localization (``repeat.
    freeze_gc_at_start``), which suits a process that runs one repeat. A test session runs
    hundreds: hand the frozen objects back after each test, so the session's cycles are
    collected as usual."""
    yield
    if gc.get_freeze_count():
        gc.unfreeze()


@pytest.fixture(scope="session")
def campus_sim_frames():
    """A simulated ``campus-long`` (seed 4) LiDAR sweep after 1 s, the next radar frame, and the
    nominal radar pose in the LiDAR frame: (LidarFrame, RadarFrame, T_l_r)."""
    import numpy as np

    from ltr2_core.frames import LidarFrame, RadarFrame
    from ltr2_sim.simulator import Simulator
    from ltr2_sim.types import LidarScan, RadarScan

    sim = Simulator("campus-long", 4, 30, "teach")
    lidar = radar = None
    while lidar is None or radar is None:
        for e in sim.advance(0.1):
            if isinstance(e, LidarScan) and sim.time > 1.0:
                ring = np.broadcast_to(np.arange(e.num_rings), e.points.shape[:2])
                ok = np.isfinite(e.points[..., 0])
                lidar = LidarFrame(e.stamp, e.points[ok].astype(float), e.intensity[ok].astype(float),
                                   ring=ring[ok], num_rings=e.num_rings)
            elif isinstance(e, RadarScan) and lidar is not None:
                radar = RadarFrame(e.stamp, e.xyz.astype(float), e.doppler.astype(float), e.power_db.astype(float))
    return lidar, radar, np.linalg.inv(sim.extrinsics.T_base_lidar) @ sim.extrinsics.T_base_radar


@pytest.fixture
def tiny_route():
    """Writes a complete two-node route (scans, an edge, odometry) at the path it is given."""
    import numpy as np

    from ltr2_gtsam.route_db import CompactScan, RouteWriter

    def write(path: Path) -> Path:
        T1 = np.eye(4)
        T1[0, 3] = 1.0
        scan = CompactScan.from_pixels((4, 8), np.array([0, 1]), np.array([2, 3]),
                                       np.array([[1.0, 2.0, 0.5], [3.0, -1.0, 0.2]]), np.array([10.0, 20.0]))
        with RouteWriter.create(path, {}) as w:
            w.add_node(0, frame_index=0, stamp=1.0, T_route_node=np.eye(4), scan=scan, kind="start")
            w.add_node(1, frame_index=5, stamp=2.0, T_route_node=T1, scan=scan, kind="end")
            w.add_edge(0, 1, T1, np.eye(6) * 1e-4)
            w.set_odometry(np.array([1.0, 2.0]), np.stack([np.eye(4), T1]))
            w.finalize()
        return path

    return write
