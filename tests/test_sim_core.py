"""Unit tests of the simulator's pieces on analytic cases (no bags, no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from ltr2_core.se3 import from_xyz_rpy, interpolate, invert, transform_points
from ltr2_sim.config import load_sim_config
from ltr2_sim.lidar import LidarModel
from ltr2_sim.radar import RadarModel
from ltr2_sim.robot import ScoutBase, terrain_pose
from ltr2_sim.scenarios import SCENARIOS, ScenarioError, build_world, validate
from ltr2_sim.simulator import Simulator
from ltr2_sim.types import GroundTruthSample, LidarScan, OdomSample, RadarScan
from ltr2_sim.world import Actor, Material, MeshBuilder, Part, RoutePath, SmokeVolume, Terrain, World

CFG = load_sim_config()


def _flat_world(parts: list[Part], smoke: list[SmokeVolume] | None = None, actors=None) -> World:
    terrain = Terrain()
    path = RoutePath(np.column_stack([np.linspace(0, 50, 501), np.zeros(501)]), terrain)
    builder = MeshBuilder()
    builder.add_part(Part("box", (200.0, 200.0, 1.0), (0.0, 0.0, -0.5), 0.0, Material.ASPHALT))
    for p in parts:
        builder.add_part(p)
    return World(terrain, path, builder, actors or [], smoke or [])


def test_se3_inverse_and_interpolation():
    T = from_xyz_rpy([1.0, -2.0, 0.5], [0.1, -0.2, 1.0])
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-12)
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)
    mid = interpolate(np.eye(4), from_xyz_rpy([2, 0, 0], [0, 0, 1.0]), np.array([0.5]))[0]
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0], atol=1e-12)
    assert np.arctan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.5)


def test_terrain_gradient_and_normal_are_consistent():
    terrain = Terrain(np.array([0.5, 0.2]), np.array([[0.3, 0.1], [-0.2, 0.4]]), np.array([0.1, 1.0]),
                      slope=(0.02, -0.01))
    x, y, h = 3.0, -7.0, 1e-6
    numeric = [(terrain.height(x + h, y) - terrain.height(x - h, y)) / (2 * h),
               (terrain.height(x, y + h) - terrain.height(x, y - h)) / (2 * h)]
    np.testing.assert_allclose(terrain.gradient(x, y), numeric, rtol=1e-6)
    n = terrain.normal(x, y)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert np.dot(n, [1.0, 0.0, numeric[0]]) == pytest.approx(0.0, abs=1e-9)  # orthogonal to the slope


def test_terrain_pose_sits_on_the_ground_and_pitches_with_it():
    terrain = Terrain(slope=(0.2, 0.0))  # 11.3 degrees up along x
    T = terrain_pose(terrain, 2.0, 1.0, 0.0, height=0.35)
    pitch = -np.arcsin(T[2, 0])
    assert pitch == pytest.approx(-np.arctan(0.2))  # nose up is negative pitch about y
    assert T[2, 3] == pytest.approx(terrain.height(2.0, 1.0) + 0.35 * np.cos(np.arctan(0.2)))


def test_base_respects_limits_and_watchdog():
    base = ScoutBase(CFG.base, Terrain(), 0.0, 0.0, 0.0, np.random.default_rng(0))
    base.command(5.0, 3.0, 0.0)  # beyond both limits
    dt = 0.01
    for k in range(450):
        if k % 10 == 0 and k * dt < 2.0:
            base.command(5.0, 3.0, k * dt)
        base.step(dt, k * dt)
        if k == 50:  # 0.5 s in: still accelerating at the limit
            assert base.state.v_wheel == pytest.approx(CFG.base.max_linear_accel_mps2 * 0.51, abs=0.02)
        if k == 190:
            assert base.state.v_wheel == pytest.approx(CFG.base.max_linear_mps)
            assert base.state.w_wheel == pytest.approx(CFG.base.max_angular_radps)
            assert base.state.w_true < base.state.w_wheel  # skid-steer yaw slip
        if k == 235:  # last command at 1.9 s, timeout 0.5 s: still at full speed
            assert base.state.v_wheel == pytest.approx(CFG.base.max_linear_mps)
    # Timeout at 2.4 s, then 1.5 s of deceleration at 1 m/s^2: stopped by 3.9 s.
    assert base.state.v_wheel == pytest.approx(0.0, abs=1e-9)


def test_actor_walks_back_and_forth():
    actor = Actor([], np.array([[0.0, 0.0], [10.0, 0.0]]), speed=1.0)
    p, yaw, v = actor.state(4.0)
    np.testing.assert_allclose(p, [4.0, 0.0])
    np.testing.assert_allclose(v, [1.0, 0.0])
    p, yaw, v = actor.state(13.0)  # reached the end at 10 s, walking back
    np.testing.assert_allclose(p, [7.0, 0.0])
    np.testing.assert_allclose(v, [-1.0, 0.0])


def test_lidar_sees_a_wall_at_the_right_range():
    world = _flat_world([Part("box", (0.2, 40.0, 10.0), (10.1, 0.0, 5.0), 0.0, Material.CONCRETE)])
    model = LidarModel(CFG.lidar)
    T = np.tile(from_xyz_rpy([0, 0, 1.0], [0, 0, 0]), (CFG.lidar.columns, 1, 1))
    scan = model.render(world, T, np.linspace(0.0, 0.1, CFG.lidar.columns), np.random.default_rng(1))
    assert scan.points.shape == (1800, 32, 3)
    horizontal = int(np.argmin(np.abs(np.asarray(CFG.lidar.ring_elevations_deg))))
    forward = int(np.argmin(np.abs(model.azimuths)))
    x = scan.points[forward, horizontal, 0]
    assert x == pytest.approx(10.0, abs=0.1)  # 2 cm noise
    assert scan.intensity[forward, horizontal] > 0


def test_smoke_blocks_lidar_beams():
    wall = Part("box", (0.2, 40.0, 10.0), (10.1, 0.0, 5.0), 0.0, Material.CONCRETE)
    smoke = SmokeVolume(np.array([-10.0, -10.0, -1.0]), np.array([10.0, 10.0, 6.0]))
    model = LidarModel(CFG.lidar)
    T = np.tile(from_xyz_rpy([0, 0, 1.0], [0, 0, 0]), (CFG.lidar.columns, 1, 1))
    times = np.linspace(0.0, 0.1, CFG.lidar.columns)
    clear = model.render(_flat_world([wall]), T, times, np.random.default_rng(1))
    smoky = model.render(_flat_world([wall], [smoke]), T, times, np.random.default_rng(1))
    r_clear = np.linalg.norm(clear.points, axis=-1)
    r_smoky = np.linalg.norm(smoky.points, axis=-1)
    far = np.isfinite(r_clear) & (r_clear > 5.0)
    blocked = ~np.isfinite(r_smoky[far]) | (r_smoky[far] < r_clear[far] - 1.0)
    assert blocked.mean() > 0.9  # 9+ m of extinction 0.6/m


def test_radar_doppler_of_static_world_is_minus_r_dot_v():
    world = _flat_world([Part("box", (0.5, 60.0, 8.0), (25.0, 0.0, 4.0), 0.0, Material.CONCRETE),
                         Part("cylinder", (0.1, 0.1, 3.0), (12.0, 4.0, 0.0), 0.0, Material.METAL)])
    model = RadarModel(CFG.radar)
    T = from_xyz_rpy([0, 0, 0.4], [0, 0, 0.3])
    v = np.array([1.0, 0.4, 0.0])
    scan = model.render(world, T, v, 0.0, np.random.default_rng(2))
    keep = ~scan.label_clutter
    unit = scan.xyz[keep] / np.linalg.norm(scan.xyz[keep], axis=1, keepdims=True)
    expected = -unit @ (T[:3, :3].T @ v)
    res = scan.doppler[keep] - expected
    # Noise: 0.03 m/s Doppler plus the direction error of the position noise.
    assert np.median(np.abs(res)) < 0.04
    assert len(scan) > 50


def test_radar_sees_pedestrians_moving_and_partly_through_them():
    wall = Part("box", (0.5, 60.0, 8.0), (20.0, 0.0, 4.0), 0.0, Material.CONCRETE)
    body = [Part("cylinder", (0.3, 0.3, 1.8), (0.0, 0.0, 0.0), 0.0, Material.HUMAN)]
    crowd = [Actor(body, np.array([[8.0, y], [8.0, y + 20.0]]), speed=1.2) for y in np.arange(-3, 3.1, 0.7)]
    world = _flat_world([wall], actors=crowd)
    scan = RadarModel(CFG.radar).render(world, from_xyz_rpy([0, 0, 0.5], [0, 0, 0]), np.zeros(3), 0.0,
                                        np.random.default_rng(3))
    moving = scan.label_moving
    assert moving.sum() > 5
    assert np.median(np.abs(scan.doppler[moving])) > 0.05  # they walk across: small radial part
    behind = (~moving) & (np.abs(scan.xyz[:, 0] - 19.75) < 1.0) & (np.abs(scan.xyz[:, 1]) < 2.0)
    assert behind.sum() > 0, "the radar must see the wall behind the people"


def test_scenarios_are_deterministic_and_share_layout_between_phases():
    a = build_world("parked-cars", 5, 120, "teach")
    b = build_world("parked-cars", 5, 120, "teach")
    r = build_world("parked-cars", 5, 120, "repeat")
    assert [(o.kind, o.x, o.y) for o in a.objects] == [(o.kind, o.x, o.y) for o in b.objects]
    np.testing.assert_array_equal(a.world.path.xy, r.world.path.xy)
    trees = lambda w: sorted((o.x, o.y) for o in w.objects if o.kind == "tree")  # noqa: E731
    assert trees(a) == trees(r)
    cars = lambda w: sorted((round(o.x, 3), round(o.y, 3)) for o in w.objects if o.kind == "car")  # noqa: E731
    assert cars(a) != cars(r) and r.changes
    assert a.world.path.length == pytest.approx(120.0, abs=0.2)
    d, _ = a.world.path.nearest(np.array([[o.x, o.y] for o in a.objects if o.kind == "building"]))
    assert np.all(d > 4.0)  # nothing blocks the route


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_builds_short(name):
    sw = build_world(name, 1, 60, "repeat")
    assert sw.world.num_triangles > 1000
    assert sw.world.path.length == pytest.approx(60.0, abs=0.2)
    if name == "smoke":
        assert sw.world.smoke
    if name == "pedestrians":
        assert len(sw.world.actors) >= 3


def test_validate_rejects_bad_input():
    with pytest.raises(ScenarioError, match="unknown scenario"):
        validate("moon", None, "teach")
    with pytest.raises(ScenarioError, match="positive"):
        validate("smoke", -3, "teach")
    with pytest.raises(ScenarioError, match="phase"):
        validate("smoke", 50, "later")
    assert validate("smoke", None, "teach")[1] == pytest.approx(105.1)


def test_config_overrides_apply_and_unknown_keys_fail():
    cfg = load_sim_config(overrides={"radar.fading_sigma_db": 6.5, "pilot.cruise_speed_mps": 1.0})
    assert cfg.radar.fading_sigma_db == 6.5 and cfg.pilot.cruise_speed_mps == 1.0
    with pytest.raises(KeyError, match="unknown config key"):
        load_sim_config(overrides={"radar.nope": 1})


def test_simulator_rates_and_determinism():
    def run():
        sim = Simulator("smoke", 2, 30, "teach")
        events = []
        while sim.time < 3.0 - 1e-9:
            events += sim.advance(0.1)
        return sim, events

    sim, events = run()
    kinds = [type(e) for e in events]
    assert kinds.count(LidarScan) == 30
    assert kinds.count(RadarScan) == 42
    assert kinds.count(OdomSample) == 150 and kinds.count(GroundTruthSample) == 150
    stamps = [e.stamp for e in events]
    assert stamps == sorted(stamps)
    _, again = run()
    last = [e for e in events if isinstance(e, GroundTruthSample)][-1]
    last2 = [e for e in again if isinstance(e, GroundTruthSample)][-1]
    np.testing.assert_array_equal(last.T_world_base, last2.T_world_base)
    assert last.T_world_base[0, 3] > 1.0  # the pilot drove off


def test_external_driver_follows_commands():
    sim = Simulator("smoke", 2, 30, "teach", driver="external")
    for _ in range(30):
        sim.set_command(0.8, 0.0)
        sim.advance(0.1)
    assert sim.base.state.v_wheel == pytest.approx(0.8, abs=1e-6)
    start = sim.T_world_odom[:3, 3]
    assert np.linalg.norm(sim.T_world_base[:2, 3] - start[:2]) > 1.0
