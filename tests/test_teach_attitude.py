"""``ltr2 teach`` over a ramp with the planar wheel odometry: the route's nodes get the
terrain's roll, pitch and height from the LiDAR (ltr2_cmr.lidar_attitude), end to end.

One 15 m drive of the ``slopes`` scenario (seed 7: pitch -14 to +16 deg, roll -7 to +8 deg)
is recorded once for the module; the CLI runs in a subprocess as in tests/test_teach_cli.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

#: every test here teaches from a recorded bag
pytestmark = pytest.mark.integration

LTR2 = [sys.executable, "-m", "ltr2_ros.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*LTR2, *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def ramp_bag(tmp_path_factory) -> Path:
    from ltr2_sim.record import record

    out = tmp_path_factory.mktemp("ramp") / "slopes_teach.bag"
    assert record("slopes", 7, out, "teach", 15.0, progress=False).reached_end
    return out


def node_truth(route_path: Path, bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """The route's node poses and the ground truth's at the same stamps (both T_*_lidar)."""
    from ltr2_cmr import bagio
    from ltr2_gtsam.route_db import Route

    with Route.open(route_path, require_complete=True) as route:
        poses, stamps = route.poses.copy(), route.stamps.copy()
        T_bl = np.asarray(route.metadata["extrinsics"]["T_base_lidar"])
    with bagio.Bag(bag) as b:
        t, T, _ = bagio.read_odometry(b, "/ground_truth/odom")
    return poses, bagio.interpolate_pose(t, T, np.clip(stamps, t[0], t[-1])) @ T_bl


def node_tilt_errors_deg(route_path: Path, bag: Path) -> np.ndarray:
    """Roll/pitch error (the larger, deg) of each node's pose relative to the previous node,
    against the ground truth of the bag."""
    from ltr2_core.se3 import invert

    poses, truth = node_truth(route_path, bag)
    out = []
    for k in range(1, len(poses)):
        E = invert(invert(truth[k - 1]) @ truth[k]) @ (invert(poses[k - 1]) @ poses[k])
        out.append(np.abs(Rotation.from_matrix(E[:3, :3]).as_euler("ZYX", degrees=True)[1:]).max())
    return np.asarray(out)


def test_wheel_odometry_route_gets_the_terrain_attitude(ramp_bag, tmp_path):
    def teach(name: str, *extra: str) -> Path:
        path = tmp_path / name
        proc = run("teach", "--bag", str(ramp_bag), "--out", str(path), "--selection", "fixed:1.0,10",
                   "--odometry", "topic:/odom", "--set", "odometry.doppler_scale_min_samples=50", *extra, "--quiet")
        assert proc.returncode == 0, proc.stderr
        return path

    flat = teach("flat.db", "--set", "odometry.lidar_attitude.mode=off")
    fitted = teach("fitted.db")
    err_flat = node_tilt_errors_deg(flat, ramp_bag)
    err_fit = node_tilt_errors_deg(fitted, ramp_bag)
    assert len(err_fit) >= 12
    assert np.median(err_flat) > 2.0  # the planar odometry: nodes 1 m apart differ by the terrain
    assert np.median(err_fit) < 0.5 and err_fit.max() < 1.5
    info = json.loads(run("route", "info", "--json", str(fitted)).stdout)
    at = info["odometry_attitude_correction"]
    assert at["status"] == "applied" and at["planar_odometry"] is True
    assert at["registrations_used"] >= at["keyframes"] - 2
    # heights in the route frame (the first pose's, pitched by the ramp): the truth's, not 0
    from ltr2_core.se3 import invert

    poses, truth = node_truth(fitted, ramp_bag)
    z_true = (invert(truth[0]) @ truth)[:, 2, 3]
    z_route = (invert(poses[0]) @ poses)[:, 2, 3]
    assert np.ptp(z_true) > 0.3
    assert np.abs(z_route - z_true).max() < 0.1
    assert "LiDAR attitude" in run("route", "info", str(fitted)).stdout
    off = json.loads(run("route", "info", "--json", str(flat)).stdout)["odometry_attitude_correction"]
    assert off == {"status": "off", "planar_odometry": True}


def test_a_3d_odometry_is_left_alone(ramp_bag, tmp_path):
    path = tmp_path / "gt.db"
    proc = run("teach", "--bag", str(ramp_bag), "--out", str(path), "--selection", "fixed:1.0,10",
               "--odometry", "topic:/ground_truth/odom", "--set", "odometry.doppler_scale=false", "--quiet")
    assert proc.returncode == 0, proc.stderr
    at = json.loads(run("route", "info", "--json", str(path)).stdout)["odometry_attitude_correction"]
    assert at == {"status": "not_planar", "planar_odometry": False}
    assert np.abs(node_tilt_errors_deg(path, ramp_bag)).max() < 0.05
