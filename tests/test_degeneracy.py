"""Scan degeneracy (ltr2_cmr.degeneracy) on analytic scenes, and the repeat pipeline in a
corridor with a registration biased along the track (the failure it fixes)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_repeat_pipeline import T_BL, T_BR, TruthRegistration, _drive, _route_poses, _write_route

from ltr2_cmr.degeneracy import DegeneracyConfig, analyse_scan, registration_covariance, remap_translation
from ltr2_core.se3 import from_xyz_rpy, from_xyz_yaw, invert, make_transform
from ltr2_gtsam.noise import gaussian_from_covariance
from ltr2_gtsam.route_db import Route
from ltr2_ros.repeat import RepeatPipeline
from ltr2_ros.repeat_config import RepeatConfig


def _wall(x0, y0, x1, y1, z1=2.5, step=0.1):
    n = max(int(math.hypot(x1 - x0, y1 - y0) / step), 2)
    s = np.linspace(0, 1, n)
    xy = np.column_stack([x0 + s * (x1 - x0), y0 + s * (y1 - y0)])
    z = np.arange(-0.5, z1, step)
    return np.column_stack([np.repeat(xy, len(z), axis=0), np.tile(z, len(xy))])


def _ground(half=20.0, step=0.25):
    g = np.arange(-half, half, step)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, -0.6)])


def _corridor(half_width=2.0, half_length=30.0):
    return np.vstack([_wall(-half_length, -half_width, half_length, -half_width),
                      _wall(-half_length, half_width, half_length, half_width), _ground()])


def _room(half=8.0):
    return np.vstack([_wall(-half, -half, half, -half), _wall(half, -half, half, half),
                      _wall(half, half, -half, half), _wall(-half, half, -half, -half), _ground()])


def _rotz(points, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def test_corridor_is_degenerate_along_its_axis():
    deg = analyse_scan(_corridor())
    assert deg.ratio < 0.02
    assert deg.observed == 0.0 and deg.degenerate
    assert abs(deg.weak_direction[0]) > 0.99  # along x, the corridor's axis


def test_rotated_corridor_reports_the_rotated_axis():
    yaw = math.radians(30)
    deg = analyse_scan(_rotz(_corridor(), yaw))
    assert abs(abs(deg.weak_direction @ [math.cos(yaw), math.sin(yaw)]) - 1.0) < 1e-3


def test_room_is_observed_in_every_direction():
    deg = analyse_scan(_room())
    assert deg.ratio > 0.8
    assert deg.observed == 1.0 and not deg.degenerate


def test_corridor_with_a_cross_wall_inside_range_is_observed():
    scan = np.vstack([_corridor(half_length=12.0), _wall(12.0, -2.0, 12.0, 2.0), _wall(-12.0, -2.0, -12.0, 2.0)])
    deg = analyse_scan(scan)
    assert deg.ratio > DegeneracyConfig().ratio_degenerate  # the end walls constrain the axis
    assert deg.observed > 0.0


def test_scan_without_structure_gets_no_verdict():
    for scan in (np.empty((0, 3)), _ground(), np.full((100, 3), np.nan)):
        deg = analyse_scan(scan)
        assert deg.observed == 1.0 and deg.num_normals < DegeneracyConfig().min_normals


def test_partial_ratio_interpolates_between_the_thresholds():
    cfg = DegeneracyConfig(ratio_degenerate=0.02, ratio_observed=0.2)
    # a corridor closed at one end: some information along the axis
    scan = np.vstack([_corridor(half_length=20.0), _wall(15.0, -2.0, 15.0, 2.0)])
    deg = analyse_scan(scan, cfg)
    assert cfg.ratio_degenerate < deg.ratio < cfg.ratio_observed
    assert 0.0 < deg.observed < 1.0


def test_remap_keeps_the_prior_along_the_weak_axis_only():
    deg = analyse_scan(_corridor())
    prior = from_xyz_yaw(1.0, 0.2, -0.3, 0.0)
    est = from_xyz_yaw(0.1, 0.35, -0.28, 0.05)  # 0.9 m behind the prior along x
    out = remap_translation(est, prior, deg)
    assert out[0, 3] == pytest.approx(1.0, abs=5e-3)  # the prior's x (the axis from normals: ~0.1 deg off)
    assert out[1, 3] == pytest.approx(0.35, abs=5e-3)  # the registration's y and z
    assert out[2, 3] == pytest.approx(-0.28, abs=1e-9)
    np.testing.assert_allclose(out[:3, :3], est[:3, :3])  # and its rotation
    room = analyse_scan(_room())
    np.testing.assert_allclose(remap_translation(est, prior, room), est)


def test_covariance_is_inflated_along_the_weak_axis_in_the_radar_frame():
    cfg = DegeneracyConfig(sigma_degenerate_m=10.0)
    deg = analyse_scan(_corridor(), cfg)
    # radar turned 90 deg in the node frame: the node's x axis is the radar's -y
    T_l_r = from_xyz_yaw(0.5, 0.0, -0.3, math.pi / 2)
    cov = registration_covariance(T_l_r, deg, math.radians(2.0), 0.2, cfg)
    assert cov[4, 4] == pytest.approx(10.0**2, rel=1e-3)  # radar y
    assert cov[3, 3] == pytest.approx(0.2**2, abs=1e-3)  # 10 m leak in by the axis's ~0.1 deg
    assert cov[5, 5] == pytest.approx(0.2**2, rel=1e-6)
    np.testing.assert_allclose(np.diag(cov)[:3], math.radians(2.0) ** 2)
    np.testing.assert_allclose(cov, cov.T)


def _slide_along_track(sigma_degenerate_m):
    """One pose under a degenerate registration (the node's LiDAR frame pitched 0.25 deg) and a
    prior that holds only its height, 1.4 cm below the registration's, with its own axes level
    (the terrain prior); returns how far the estimate moved along the corridor."""
    import gtsam

    cfg = DegeneracyConfig(sigma_degenerate_m=sigma_degenerate_m)
    deg = analyse_scan(_corridor(), cfg)
    T_route_l = from_xyz_rpy([0.0, 0.0, 0.0], [0.0, math.radians(0.25), 0.0])
    T_l_r = from_xyz_yaw(0.3, 0.0, -0.3, 0.0)
    cov = registration_covariance(T_l_r, deg, math.radians(2.0), 0.2, cfg)
    T_reg = T_route_l @ T_l_r
    T_height = make_transform(translation=T_reg[:3, 3] - [0.0, 0.0, 0.014])
    key = gtsam.symbol("x", 0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(T_reg), gaussian_from_covariance(cov)))
    height_cov = np.diag([1e6, 1e6, 1e6, 1e6, 1e6, 0.05**2])
    graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(T_height), gaussian_from_covariance(height_cov)))
    values = gtsam.Values()
    values.insert(key, gtsam.Pose3(T_reg))
    out = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atPose3(key).matrix()
    return float(out[0, 3] - T_reg[0, 3])


def test_a_height_difference_does_not_slide_the_estimate_along_the_corridor():
    # The height prior's error lives in its own (level) axes, the estimate's in the tilted
    # ones: Pose3's chart couples a slide s along the track into the height error by about
    # s * tilt / 2, so a nearly free axis buys back the millimetres left of the 1.4 cm by
    # sliding. At the old 10 m that is 7 cm from one frame, and it accumulates frame by frame
    # (each prior starts from the last estimate); at the default 1 m, under a millimetre.
    assert abs(_slide_along_track(DegeneracyConfig().sigma_degenerate_m)) < 0.002
    assert abs(_slide_along_track(10.0)) > 0.05


# ----------------------------------------------------------------------------- pipeline


class _AlongTrackBiased(TruthRegistration):
    """True registrations shifted 0.8 m back along the node's x: what the CMR did in the corridor."""

    def register(self, target, radar, prior, prior_sigma_m=None):
        res = super().register(target, radar, prior)
        if res.success:
            res.T_l_r = from_xyz_yaw(-0.8, 0.0, 0.0, 0.0) @ res.T_l_r
        return res


def _corridor_route(tmp_path):
    from ltr2_gtsam.route_db import CompactScan

    pts = _corridor()
    pts = pts[np.linalg.norm(pts[:, :2], axis=1) < 30][:21600]
    idx = np.arange(len(pts))
    scan = CompactScan.from_pixels((32, 675), idx // 675, idx % 675, pts, np.full(len(pts), 50.0))
    T_route_l = _route_poses(n_straight=20)[:20]  # a straight 38 m corridor
    path = tmp_path / "route.db"
    _write_route(path, T_route_l, scan=scan)
    return Route.open(path, require_complete=True), T_route_l


@pytest.mark.integration
@pytest.mark.parametrize("enabled", [True, False])
def test_corridor_repeat_follows_the_motion_not_a_biased_registration(tmp_path, enabled):
    route, T_route_l = _corridor_route(tmp_path)
    world = SimpleNamespace(T_route_base=T_route_l[0] @ invert(T_BL) @ from_xyz_yaw(0.0, 0.2, 0.0, 0.0))
    cfg = RepeatConfig()
    cfg.degeneracy.enabled = enabled
    pipe = RepeatPipeline(route, cfg, _AlongTrackBiased(T_route_l, world), T_BL, T_BR)
    truth = []

    def record(k, frame):  # called before each frame is processed: the world is at its pose
        truth.append(world.T_route_base.copy())
        return frame

    results = _drive(pipe, world, np.random.default_rng(3), steps=300, hook=record)
    pipe.close()
    assert len(results) == 300 and results[-1].T_route_base is not None
    travelled = float(np.linalg.norm(truth[-1][:3, 3] - truth[0][:3, 3]))
    assert travelled > 12.0
    along = abs((invert(truth[-1]) @ results[-1].T_route_base)[0, 3])
    if enabled:
        assert along < 0.15, along  # the Doppler carries the along-track position
    else:
        assert along > 0.5, along  # the biased registrations win
