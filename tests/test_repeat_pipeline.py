"""The repeat pipeline on synthetic geometry: priors (eq. 9, eq. 12), the node switch, a
closed loop with a registration that knows the truth, and bad input (NaN points, dropouts,
time jumps, stale radar, another sensor setup, a missing checkpoint)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from ltr2_cmr.degeneracy import Degeneracy
from ltr2_cmr.registration.base import RegistrationResult
from ltr2_core.frames import RadarFrame
from ltr2_core.se3 import from_xyz_rpy, from_xyz_yaw, invert
from ltr2_gtsam.route_db import CompactScan, Route, RouteWriter
from ltr2_ros.health import HealthState
from ltr2_ros.repeat import RepeatPipeline, check_route_sensors
from ltr2_ros.repeat_config import RepeatConfig, RepeatError, WheelNoiseConfig

T_BL = from_xyz_yaw(0.05, 0.0, 0.62, 0.0)  # LiDAR on the base (as config/sensors/scout2.yaml)
T_BR = from_xyz_yaw(0.32, 0.0, 0.30, 0.0)  # radar ahead of and below the LiDAR
RATE = 14.0


# ----------------------------------------------------------------------------- synthetic route


def _route_poses(n_straight: int = 12, spacing: float = 2.0) -> np.ndarray:
    """Base poses along a straight then a 90-degree left arc of radius 8 m, as LiDAR poses."""
    poses = [from_xyz_yaw(i * spacing, 0.0, 0.0, 0.0) for i in range(n_straight)]
    x0 = (n_straight - 1) * spacing
    R = 8.0
    for k in range(1, 8):
        a = k * (math.pi / 2) / 7
        poses.append(from_xyz_yaw(x0 + R * math.sin(a), R * (1 - math.cos(a)), 0.0, a))
    return np.array([T @ T_BL for T in poses])


def _write_route(path, T_route_l: np.ndarray, extrinsics: tuple[np.ndarray, np.ndarray] = (T_BL, T_BR),
                 scan: CompactScan | None = None) -> None:
    if scan is None:
        scan = CompactScan.from_pixels((32, 675), np.array([0, 1, 2]), np.array([0, 1, 2]),
                                       np.array([[5.0, 0, 0], [0, 5.0, 0], [-5.0, 0, 1.0]]), np.array([10.0, 20, 30]))
    meta = {"extrinsics": {"T_base_lidar": extrinsics[0].tolist(), "T_base_radar": extrinsics[1].tolist()},
            "selection_method": "synthetic"}
    with RouteWriter.create(path, meta) as w:
        stamps = np.arange(len(T_route_l), dtype=float)
        for k, T in enumerate(T_route_l):
            w.add_node(k, k, float(stamps[k]), T, scan, "node")
            if k:
                w.add_edge(k - 1, k, invert(T_route_l[k - 1]) @ T, np.eye(6) * 1e-4)
        # dense teach odometry: interpolate the node poses
        dense = []
        for k in range(len(T_route_l) - 1):
            for a in np.linspace(0, 1, 10, endpoint=False):
                p = (1 - a) * T_route_l[k][:3, 3] + a * T_route_l[k + 1][:3, 3]
                yaw0 = math.atan2(T_route_l[k][1, 0], T_route_l[k][0, 0])
                yaw1 = math.atan2(T_route_l[k + 1][1, 0], T_route_l[k + 1][0, 0])
                dense.append(from_xyz_yaw(p[0], p[1], p[2], yaw0 + a * (yaw1 - yaw0)))
        dense.append(T_route_l[-1])
        w.set_odometry(np.linspace(0, len(T_route_l) - 1, len(dense)), np.array(dense))
        w.finalize({})


class TruthRegistration:
    """A registration that returns the true ``T_l_r`` (plus optional noise); it reads the node
    from the frame's stamp (the route stores stamp = node index) and the robot's true pose
    from ``world.T_route_base``."""

    name = "truth"

    def __init__(self, T_route_l: np.ndarray, world: SimpleNamespace, noise_m: float = 0.0, seed: int = 0) -> None:
        self.T_route_l = T_route_l
        self.world = world
        self.noise_m = noise_m
        self.rng = np.random.default_rng(seed)
        self.fail = False
        self.yaw_bias_deg = None  #: optional callable: registration count -> yaw error (deg)
        self.calls = 0
        self.prior_sigmas: list[float | None] = []  #: what each call was told of its prior's error

    def prepare_target(self, frame):
        return SimpleNamespace(node=int(round(frame.stamp)), ok=True)

    def register(self, target, radar, prior, prior_sigma_m=None):
        self.prior_sigmas.append(prior_sigma_m)
        T_true = invert(self.T_route_l[target.node]) @ self.world.T_route_base @ T_BR
        if self.noise_m:
            T_true = T_true @ from_xyz_yaw(*self.rng.normal(0, self.noise_m, 2), 0.0, 0.0)
        if self.yaw_bias_deg is not None:
            T_true = T_true @ from_xyz_yaw(0.0, 0.0, 0.0, math.radians(self.yaw_bias_deg(self.calls)))
        self.calls += 1
        ok = not self.fail and len(radar) >= 8
        return RegistrationResult(T_l_r=T_true if ok else prior, score=0.8 if ok else 0.0, success=ok, time_ms=1.0,
                                  method=self.name)


def _radar_frame(stamp: float, v_base: float, w_base: float, rng: np.random.Generator, n: int = 150) -> RadarFrame:
    """Static points ahead of the radar with the Doppler of the base's twist (doppler = -r̂ · v)."""
    pts = np.column_stack([rng.uniform(4, 30, n), rng.uniform(-12, 12, n), rng.uniform(-1.5, 3, n)])
    lever = T_BR[:3, 3]
    v_r = T_BR[:3, :3].T @ (np.array([v_base, 0, 0]) + np.cross([0, 0, w_base], lever))
    r_hat = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    dop = -(r_hat @ v_r) + rng.normal(0, 0.02, n)
    return RadarFrame(stamp=stamp, points=pts, doppler=dop, power_db=rng.uniform(10, 40, n))


def _pipeline(tmp_path, cfg: RepeatConfig | None = None, noise_m: float = 0.0):
    T_route_l = _route_poses()
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "route.db"
    _write_route(path, T_route_l)
    route = Route.open(path, require_complete=True)
    world = SimpleNamespace(T_route_base=T_route_l[0] @ invert(T_BL) @ from_xyz_yaw(-0.5, 0.3, 0.0, 0.1))
    method = TruthRegistration(T_route_l, world, noise_m)
    pipe = RepeatPipeline(route, cfg or RepeatConfig(), method, T_BL, T_BR)
    return pipe, world, method, T_route_l


FIXED_WHEEL_COV = WheelNoiseConfig(mode="fixed").covariance(np.eye(4))  # the config's fixed sigmas


def _drive(pipe, world, rng, steps: int, t0: float = 0.0, hook=None, wheel: bool = False, v0: float = 0.0,
           wheel_cov: np.ndarray | None = FIXED_WHEEL_COV):
    """Unicycle integration of the pipeline's commands at the radar rate; ``wheel``: each frame
    also gets the base's true motion since the previous frame as its wheel odometry (carried
    over from the previous call through ``world.last_step``) with ``wheel_cov`` (None: the
    pipeline's ``wheel_noise`` model)."""
    v, w = v0, 0.0
    results = []
    step_T = getattr(world, "last_step", np.eye(4))
    for k in range(steps):
        t = t0 + k / RATE
        frame = _radar_frame(t, v, w, rng)
        if hook:
            frame = hook(k, frame)
        res = pipe.process(frame, wheel=(step_T, wheel_cov) if wheel else None)
        results.append(res)
        if res.command is not None:
            v, w = res.command.v, res.command.omega
        dt = 1.0 / RATE
        step_T = from_xyz_yaw(v * dt * math.cos(w * dt / 2), v * dt * math.sin(w * dt / 2), 0.0, w * dt)
        world.T_route_base = world.T_route_base @ step_T
        world.last_step = step_T
        if pipe.state.finished and abs(v) < 1e-3:
            break
    return results


# ----------------------------------------------------------------------------- switch and closed loop


class RecordingRegistration(TruthRegistration):
    """A true registration that records what it is asked: (node, prior, prior_sigma_m) per call."""

    def __init__(self, T_route_l: np.ndarray, world: SimpleNamespace) -> None:
        super().__init__(T_route_l, world)
        self.asked: list[tuple[int, np.ndarray, float | None]] = []

    def register(self, target, radar, prior, prior_sigma_m=None):
        self.asked.append((target.node, np.array(prior, copy=True), prior_sigma_m))
        return super().register(target, radar, prior, prior_sigma_m)


def test_the_registration_prior_is_eq12_on_the_same_node_and_eq9_after_a_switch(tmp_path):
    """The prior a tracked frame's registration is handed: the last estimate in its node's frame
    ``T_ln_rm`` moved by the frame motion ``D⁻¹ = T_rm_r(m+1)`` (eq. 12), and after a target switch
    taken through the teach edge into the next node, ``T_l(n+1)_ln T_ln_rm D⁻¹`` (eq. 9). The motion
    is given (the LiDAR-repeat path), so the test knows it exactly; the route is planar, so the
    teach attitude leaves the prediction alone."""
    T_route_l = _route_poses()
    _write_route(tmp_path / "route.db", T_route_l)
    route = Route.open(tmp_path / "route.db", require_complete=True)
    world = SimpleNamespace(T_route_base=T_route_l[0] @ invert(T_BL) @ from_xyz_yaw(-0.5, 0.3, 0.0, 0.1))
    method = RecordingRegistration(T_route_l, world)
    pipe = RepeatPipeline(route, RepeatConfig(), method, T_BL, T_BR)
    assert pipe.attitude is None
    rng = np.random.default_rng(2)
    v = w = 0.0
    step_T = np.eye(4)
    prev = None
    same_node = after_switch = 0
    for k in range(400):
        D = invert(T_BR) @ step_T @ T_BR  # the radar's true motion T_r(m-1)_rm since the last frame
        asked = len(method.asked)
        res = pipe.process(_radar_frame(k / RATE, v, w, rng), motion=(D, np.eye(6) * 1e-4))
        tracked = [a for a in method.asked[asked:] if a[2] == pipe.cfg.tracking_prior_sigma_m]
        if prev is not None and prev.registration_node >= 0 and not res.relocalized:
            assert len(tracked) == 1, "one tracked registration a frame"
            n, prior, _ = tracked[0]
            assert n == res.registration_node
            n_prev = prev.registration_node
            T_ln_rm = invert(T_route_l[n_prev]) @ prev.T_route_radar
            if n == n_prev:
                expected = T_ln_rm @ D  # eq. 12
                same_node += 1
            else:
                edge = invert(T_route_l[n_prev]) @ T_route_l[n]  # the teach edge T_ln_l(n+1)
                expected = invert(edge) @ T_ln_rm @ D  # eq. 9
                after_switch += 1
            np.testing.assert_allclose(prior, expected, atol=1e-9)
            np.testing.assert_array_equal(res.T_node_radar_prior, prior)
        if res.command is not None:
            v, w = res.command.v, res.command.omega
        dt = 1.0 / RATE
        step_T = from_xyz_yaw(v * dt * math.cos(w * dt / 2), v * dt * math.sin(w * dt / 2), 0.0, w * dt)
        world.T_route_base = world.T_route_base @ step_T
        prev = res
        if pipe.state.finished and abs(v) < 1e-3:
            break
    pipe.close()
    assert same_node > 100 and after_switch >= 10, (same_node, after_switch)


@pytest.mark.integration
def test_closed_loop_with_true_registrations_reaches_the_end_and_switches_in_order(tmp_path):
    pipe, world, _, T_route_l = _pipeline(tmp_path)
    rng = np.random.default_rng(1)
    results = _drive(pipe, world, rng, steps=1400)
    assert results[0].relocalized, "the first frame localizes by place recognition"
    assert pipe.state.finished, f"did not reach the end: state {results[-1].status.state} {results[-1].status.reason}"
    targets = [r.target_node for r in results]
    assert all(b >= a for a, b in zip(targets, targets[1:], strict=False)), "the target node never goes back"
    assert targets[-1] == len(T_route_l) - 1
    # the robot stayed on the taught path (positions of the teach base poses, densely)
    path_xy = pipe.path.positions[:, :2]
    xy = world.T_route_base[:2, 3]
    assert np.min(np.linalg.norm(path_xy - xy, axis=1)) < 0.3
    assert results[-1].command.v == pytest.approx(0.0, abs=1e-6)


@pytest.mark.integration
def test_tracking_tells_the_registration_its_prediction_error_and_place_recognition_does_not(tmp_path):
    """The yaw search's fine stage weighs the start by the caller's prior error: the tracking
    frames hand over ``tracking_prior_sigma_m``, the place recognition (metres off) nothing,
    so the search's own, looser default applies there."""
    pipe, world, _, _ = _pipeline(tmp_path)
    results = _drive(pipe, world, np.random.default_rng(1), steps=60)
    assert results[0].relocalized
    sigmas = pipe.method.prior_sigmas
    assert sigmas[0] is None  # the first frame: place recognition over the nodes
    assert sigmas[-1] == pipe.cfg.tracking_prior_sigma_m == pytest.approx(0.05)
    assert sum(s is None for s in sigmas) >= 1 and sum(s == 0.05 for s in sigmas) >= 40


@pytest.mark.integration
@pytest.mark.parametrize("freeze", [True, False])
def test_the_first_localization_freezes_the_start_up_objects_out_of_the_collector(tmp_path, freeze):
    """Full collections walk every tracked object (35-120 ms inside a frame with torch and a
    route loaded); the start-up's objects are frozen once the robot is localized, still standing."""
    import gc

    gc.unfreeze()
    pipe, world, _, _ = _pipeline(tmp_path, RepeatConfig(freeze_gc_at_start=freeze))
    _drive(pipe, world, np.random.default_rng(1), steps=1)
    assert pipe.state.initialized
    assert (gc.get_freeze_count() > 0) == freeze


def test_switch_with_lateral_offset_larger_than_delta_uses_the_behind_rule(tmp_path):
    pipe, world, _, T_route_l = _pipeline(tmp_path)
    # put the robot 0.5 m to the side of node 3 (offset > δ = 0.12 m: the δ rule alone never fires)
    T_route_base_node3 = T_route_l[3] @ invert(T_BL)
    world.T_route_base = T_route_base_node3 @ from_xyz_yaw(-1.0, 0.5, 0.0, 0.0)
    pipe.state.initialized = True
    pipe.state.target = 3
    pipe.state.last_T_route_s = world.T_route_base @ T_BR
    assert not pipe._switch(), "node 3 is still ahead (1 m) of the robot"
    world.T_route_base = T_route_base_node3 @ from_xyz_yaw(0.05, 0.5, 0.0, 0.0)  # just past it, still 0.5 m aside
    pipe.state.last_T_route_s = world.T_route_base @ T_BR
    assert pipe._switch() and pipe.state.target == 4
    # without the behind rule the paper's δ rule alone stalls at a lateral offset > δ
    pipe2, world2, _, _ = _pipeline(tmp_path / "b", RepeatConfig(switch_when_behind=False))
    pipe2.state.initialized, pipe2.state.target = True, 3
    pipe2.state.last_T_route_s = world.T_route_base @ T_BR
    assert not pipe2._switch() and pipe2.state.target == 3


def test_switch_by_delta_rule_when_on_the_node(tmp_path):
    pipe, world, _, T_route_l = _pipeline(tmp_path, RepeatConfig(switch_when_behind=False))
    pipe.state.initialized, pipe.state.target = True, 5
    world.T_route_base = T_route_l[5] @ invert(T_BL) @ from_xyz_yaw(-0.05, 0.05, 0.0, 0.0)  # 7 cm from node 5
    pipe.state.last_T_route_s = world.T_route_base @ T_BR
    assert pipe._switch() and pipe.state.target == 6


# ----------------------------------------------------------------------------- bad input


@pytest.mark.integration
def test_nan_points_are_dropped_and_the_frame_still_localizes(tmp_path):
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(2)

    def with_nans(k, f):
        pts = f.points.copy()
        pts[::7] = np.nan
        return RadarFrame(f.stamp, pts, f.doppler, f.power_db)

    results = _drive(pipe, world, rng, steps=40, hook=with_nans)
    assert all(r.T_route_base is None or np.all(np.isfinite(r.T_route_base)) for r in results)
    assert results[-1].status.state in (HealthState.OK, HealthState.DEGRADED)
    assert results[-1].command.v > 0.1


@pytest.mark.integration
def test_radar_dropout_goes_lost_and_stops_then_relocalizes(tmp_path):
    pipe, world, method, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(3)
    _drive(pipe, world, rng, steps=60)
    assert pipe.health.status().may_drive

    def empty(k, f):  # the radar returns nothing useful
        return RadarFrame(f.stamp, f.points[:3], f.doppler[:3], f.power_db[:3])

    res = _drive(pipe, world, rng, steps=12, t0=60 / RATE, hook=empty)
    assert res[-1].status.state == HealthState.LOST
    assert res[-1].command.v == 0.0 and res[-1].command.omega == 0.0
    res = _drive(pipe, world, rng, steps=10, t0=72 / RATE)
    assert any(r.relocalized for r in res), "good frames again: relocalization"
    assert res[-1].status.may_drive


def _sparse(k, f):  # a ramp's crest: the radar sees 12 points, all of them finite
    return RadarFrame(f.stamp, f.points[:12], f.doppler[:12], f.power_db[:12])


@pytest.mark.integration
def test_a_short_sparse_stretch_is_crossed_on_the_wheels_at_degraded_speed(tmp_path):
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(13)
    res = _drive(pipe, world, rng, steps=60, wheel=True)
    assert res[-1].status.state == HealthState.OK
    v_ok = res[-1].command.v
    # ~1 m without a registration: 18 frames at the degraded speed, well inside the 2 m blind budget
    blind = _drive(pipe, world, rng, steps=18, t0=60 / RATE, hook=_sparse, wheel=True, v0=v_ok)
    assert all(r.status.state == HealthState.DEGRADED for r in blind), [r.status.reason for r in blind]
    assert "blind on the wheels" in blind[-1].status.reason
    assert all(0.0 < r.command.v <= 0.5 * v_ok + 1e-6 for r in blind[1:])
    assert 0.3 < pipe.state.blind_m < pipe.cfg.blind_dead_reckoning_m
    # the wheels carried the pose: the estimate is still where the robot is
    est, true = blind[-1].T_route_base, world.T_route_base @ invert(world.last_step)  # at the last frame
    assert np.linalg.norm(est[:2, 3] - true[:2, 3]) < 0.03
    after = _drive(pipe, world, rng, steps=10, t0=78 / RATE, wheel=True, v0=blind[-1].command.v)
    assert pipe.state.blind_m == 0.0 and after[-1].status.may_drive and after[-1].command.v > 0.1
    assert not any(r.relocalized for r in after), "tracking went on; no relocalization was needed"


@pytest.mark.integration
def test_a_long_sparse_stretch_stops_the_robot_at_the_blind_budget(tmp_path):
    cfg = RepeatConfig()
    cfg.blind_dead_reckoning_m = 0.3
    pipe, world, _, _ = _pipeline(tmp_path, cfg)
    rng = np.random.default_rng(14)
    res = _drive(pipe, world, rng, steps=60, wheel=True)
    blind = _drive(pipe, world, rng, steps=40, t0=60 / RATE, hook=_sparse, wheel=True, v0=res[-1].command.v)
    assert blind[-1].status.state == HealthState.LOST
    assert blind[-1].command.v == 0.0 and blind[-1].command.omega == 0.0
    assert pipe.state.blind_m == pytest.approx(0.3, abs=0.1)  # it stopped counting where the budget ran out


def _corridor_nodes(pipe, degenerate) -> None:
    """Nodes for which ``degenerate(n)`` holds get a scan that does not observe its x axis."""
    deg = Degeneracy(information=np.diag([0.01, 1.0]), weak_direction=np.array([1.0, 0.0]), ratio=0.01,
                     observed=0.0, num_normals=500)
    pipe.targets.degeneracy = lambda n: deg if degenerate(n) else None


@pytest.mark.integration
def test_dead_reckoning_along_a_corridor_stops_the_robot_at_its_bound(tmp_path):
    cfg = RepeatConfig()
    cfg.health.max_weak_axis_dead_reckoning_m = 6.0
    pipe, world, _, _ = _pipeline(tmp_path, cfg)
    _corridor_nodes(pipe, lambda n: True)
    start = world.T_route_base[:2, 3].copy()
    res = _drive(pipe, world, np.random.default_rng(21), steps=300)
    assert all(r.registration_ok for r in res[:40]), "the corridor's registrations are accepted ..."
    assert res[40].weak_axis_m > 1.0  # ... and the distance still grows
    assert all(r.status.state != HealthState.LOST for r in res[1:41])  # the 3 m bound never trips
    last = res[-1]
    assert last.status.state == HealthState.LOST and "degenerate" in last.status.reason
    assert last.command.v == 0.0 and last.command.omega == 0.0
    assert not pipe.state.finished  # relocalizations against corridor nodes did not let it go on
    assert pipe.state.dead_reckoning_m == 0.0  # they were accepted: it is the weak-axis bound that holds it
    travelled = float(np.linalg.norm(world.T_route_base[:2, 3] - start))
    assert 6.0 <= pipe.state.weak_axis_m < 7.0 and travelled < 7.5, (pipe.state.weak_axis_m, travelled)


@pytest.mark.integration
def test_a_registration_that_observes_the_axis_ends_the_corridor_dead_reckoning(tmp_path):
    cfg = RepeatConfig()
    cfg.health.max_weak_axis_dead_reckoning_m = 6.0
    pipe, world, _, T_route_l = _pipeline(tmp_path, cfg)
    _corridor_nodes(pipe, lambda n: n < 3)  # the first 4 m of nodes, then observed structure
    res = _drive(pipe, world, np.random.default_rng(22), steps=1400)
    assert pipe.state.finished, res[-1].status.reason
    peak = max(r.weak_axis_m for r in res)
    assert 2.0 < peak < 6.0 and res[-1].weak_axis_m == 0.0
    assert not any(r.status.state == HealthState.LOST for r in res[1:])


@pytest.mark.integration
def test_sparse_frames_without_wheels_or_with_nan_points_are_failures(tmp_path):
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(15)
    res = _drive(pipe, world, rng, steps=60, wheel=True)

    def nan_frame(k, f):  # a faulty sensor: most points non-finite
        pts = f.points.copy()
        pts[12:] = np.nan
        return RadarFrame(f.stamp, pts, f.doppler, f.power_db)

    bad = _drive(pipe, world, rng, steps=8, t0=60 / RATE, hook=nan_frame, wheel=True, v0=res[-1].command.v)
    assert bad[-1].status.state == HealthState.LOST and bad[-1].command.v == 0.0
    pipe2, world2, _, _ = _pipeline(tmp_path / "nowheel")
    res = _drive(pipe2, world2, rng, steps=60)
    bad = _drive(pipe2, world2, rng, steps=8, t0=60 / RATE, hook=_sparse, v0=res[-1].command.v)
    assert bad[-1].status.state == HealthState.LOST and bad[-1].command.v == 0.0


@pytest.mark.integration
def test_a_frame_back_in_time_is_rejected_and_the_next_one_drives_on(tmp_path):
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(4)
    _drive(pipe, world, rng, steps=30)
    res = pipe.process(_radar_frame(0.5, 1.0, 0.0, rng))  # 1.6 s back in time
    assert res.rejected == "out_of_order" and res.command is None and "not after" in res.message
    assert res.status.may_drive and not res.status.reset_required  # nothing latched
    res = pipe.process(_radar_frame(30 / RATE, 1.0, 0.0, rng))  # the next frame
    assert not res.rejected and res.status.may_drive and res.command.v > 0.0
    assert pipe.rejected == {"out_of_order": 1} and pipe.resets == 0


@pytest.mark.integration
def test_stale_radar_stops(tmp_path):
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(5)
    _drive(pipe, world, rng, steps=20)
    status = pipe.check_stale(20 / RATE + 1.0)
    assert status.state == HealthState.STOPPED and "stale" in status.reason and not status.may_drive


@pytest.mark.integration
def test_gross_registration_outlier_does_not_move_the_estimate(tmp_path):
    pipe, world, method, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(6)
    _drive(pipe, world, rng, steps=40)
    true = world.T_route_base.copy()
    good = method.register

    def bad(target, radar, prior, prior_sigma_m=None):  # 2 m off: the correction gate and the robust graph reject it
        r = good(target, radar, prior)
        r.T_l_r = r.T_l_r @ from_xyz_yaw(2.0, 1.0, 0.0, 0.3)
        return r

    method.register = bad
    res = pipe.process(_radar_frame(40 / RATE, 1.0, 0.0, rng))
    method.register = good
    assert not res.registration_ok
    assert np.linalg.norm(res.T_route_base[:2, 3] - true[:2, 3]) < 0.3


def test_route_of_another_sensor_setup_is_refused(tmp_path):
    T_route_l = _route_poses()
    path = tmp_path / "other.db"
    _write_route(path, T_route_l, extrinsics=(T_BL, from_xyz_yaw(0.0, 0.4, 0.3, math.pi / 2)))
    with Route.open(path) as route, pytest.raises(RepeatError, match="another sensor setup: T_base_radar"):
        check_route_sensors(route, T_BL, T_BR)


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    from ltr2_cmr.registration import build_registration

    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        build_registration("cmr", None, checkpoint=str(tmp_path / "nope.pt"))


@pytest.mark.integration
def test_local_relocalization_refuses_a_large_rotation(tmp_path):
    """After a loss, a registration that turns the dead-reckoned pose by more than
    max_local_correction_deg is not a fix (a 40-degree "fix" once drove the robot off the path)."""
    pipe, world, method, T_route_l = _pipeline(tmp_path)
    rng = np.random.default_rng(11)
    _drive(pipe, world, rng, steps=30)
    frame = _radar_frame(30 / RATE, 0.0, 0.0, rng)
    truth = world.T_route_base @ T_BR
    assert pipe.relocalize_local(frame, truth) is not None  # from the true pose: found
    turned = truth @ from_xyz_yaw(0.0, 0.0, 0.0, math.radians(15.0))
    assert pipe.relocalize_local(frame, turned) is None  # the fix would turn it by 15 deg > 10
    pipe.cfg.place_recognition.max_local_correction_deg = 20.0
    pipe.cfg.place_recognition.relocalization_budget_deg = 40.0
    assert pipe.relocalize_local(frame, turned) is not None


@pytest.mark.integration
def test_successive_local_relocalizations_share_one_budget(tmp_path):
    """Each relocalization inside max_local_correction_m, but together they may not walk the
    estimate away (parked-cars: five of them moved it 6.5 m down the track); tracking
    relocalization_memory_m again restores the budget."""
    pipe, world, method, T_route_l = _pipeline(tmp_path)
    rng = np.random.default_rng(12)
    _drive(pipe, world, rng, steps=30)
    frame = _radar_frame(30 / RATE, 0.0, 0.0, rng)
    truth = world.T_route_base @ T_BR
    behind = truth @ from_xyz_yaw(-0.6, 0.0, 0.0, 0.0)  # dead-reckoned 0.6 m short
    assert pipe.relocalize_local(frame, behind) is not None  # a 0.6 m fix: inside 1 m
    assert pipe.state.relocalization_used[0] == pytest.approx(0.6, abs=1e-6)
    assert pipe.relocalize_local(frame, behind) is None  # another 0.6 m: over the 1 m budget
    assert pipe.relocalize_local(frame, truth @ from_xyz_yaw(-0.3, 0.0, 0.0, 0.0)) is not None  # 0.3 m fits
    results = _drive(pipe, world, rng, steps=200, t0=31 / RATE)  # tracking well again
    assert sum(r.registration_ok for r in results) > 150
    assert pipe.state.relocalization_used == (0.0, 0.0)


@pytest.mark.integration
def test_a_stopped_robot_whose_local_relocalizations_fail_gets_its_budget_back(tmp_path):
    """Standing still, the robot neither dead-reckons nor tracks; after
    local_attempts_before_reset failed local attempts the budget is whole again."""
    pipe, world, method, T_route_l = _pipeline(tmp_path)
    rng = np.random.default_rng(13)
    _drive(pipe, world, rng, steps=40)
    method.fail = True  # registrations fail: lost, stopped
    t = 40 / RATE
    for k in range(12):
        res = pipe.process(_radar_frame(t + k / RATE, 0.0, 0.0, rng))
    assert res.command.v == 0.0 and pipe.health.status().request_relocalization
    pipe.state.relocalization_used = (1.0, 10.0)  # spent: no local fix can be accepted
    method.fail = False
    n = pipe.cfg.place_recognition.local_attempts_before_reset - pipe.state.local_failures  # attempts left
    assert n > 0
    relocalized = []
    for k in range(12, 12 + n + 3):
        relocalized.append(pipe.process(_radar_frame(t + k / RATE, 0.0, 0.0, rng)).relocalized)
    assert not any(relocalized[:n]), "the spent budget refuses every local fix"
    assert any(relocalized[n:]), "then the whole budget lets the fix in"
    assert pipe.state.relocalization_used[0] < 1.0


class _CountingMethod:
    """prepare_target records the thread it ran on and is slow enough to overlap."""

    name = "counting"

    def __init__(self) -> None:
        import threading

        self.threads: list[str] = []
        self.lock = threading.Lock()

    def prepare_target(self, frame):
        import threading
        import time

        time.sleep(0.02)
        with self.lock:
            self.threads.append(threading.current_thread().name)
        return SimpleNamespace(node=int(round(frame.stamp)), ok=True)


@pytest.mark.parametrize("background", [False, True])
def test_route_targets_prefetch_gives_the_same_targets(tmp_path, background):
    from ltr2_ros.route_targets import RouteTargets

    T_route_l = _route_poses()
    _write_route(tmp_path / "route.db", T_route_l)
    method = _CountingMethod()
    targets = RouteTargets(Route.open(tmp_path / "route.db", require_complete=True), method, cache_nodes=4,
                           background=background)
    assert targets.prefetch(1) and targets.prefetch(2)
    assert not targets.prefetch(1), "already cached or pending"
    assert not targets.prefetch(len(targets)), "past the route's end"
    assert [targets.target(n).node for n in (1, 2, 0, 3)] == [1, 2, 0, 3]
    targets.close()
    assert len(method.threads) == 4, "every node prepared exactly once"
    on_thread = [t.startswith("ltr2-prefetch") for t in method.threads]
    assert any(on_thread) == background  # prefetches ran on the worker only in background mode
    for n in (4, 5, 6, 7):
        targets.target(n)
    assert not targets.cached(0) and targets.cached(7), "LRU keeps the 4 latest"


class _AliasedRegistration(TruthRegistration):
    """Every node "registers" with the prior unchanged (a corridor: no along-track
    information) and a score that grows down the route."""

    def register(self, target, radar, prior, prior_sigma_m=None):
        return RegistrationResult(T_l_r=prior, score=0.6 + 0.01 * target.node, success=True, time_ms=1.0,
                                  method=self.name)


def test_first_localization_in_an_aliased_corridor_takes_the_route_start(tmp_path):
    pipe, world, _, T_route_l = _pipeline(tmp_path)
    pipe.method = pipe.targets.method = _AliasedRegistration(T_route_l, world)
    frame = _radar_frame(0.0, 0.0, 0.0, np.random.default_rng(12))
    n, _ = pipe.place_recognition(frame, 0, window=8, prefer_first=True)
    assert n == 0  # node 7 scores 0.07 higher; the operator put the robot at the start
    n, _ = pipe.place_recognition(frame, 0, window=8)
    assert n == 8  # without the start rule, the best score wins
    res = pipe.process(frame)
    assert res.relocalized and res.target_node in (0, 1)  # node 0, then the switch rule


def test_repeat_config_overrides_reach_keys_the_yaml_leaves_out(tmp_path):
    from ltr2_ros.repeat_config import load_repeat_config

    (tmp_path / "ltr2.yaml").write_text("repeat:\n  switch_delta_m: 0.2\n")
    cfg = load_repeat_config(tmp_path / "ltr2.yaml", {"repeat.doppler_roll_pitch_sigma_deg": 1.5,
                                                      "graph.lag_s": 2.0})
    assert cfg.switch_delta_m == 0.2 and cfg.doppler_roll_pitch_sigma_deg == 1.5 and cfg.graph.lag_s == 2.0
    with pytest.raises(KeyError, match="unknown config key 'repeat.nonsense'"):
        load_repeat_config(tmp_path / "ltr2.yaml", {"nonsense": 1})


@pytest.mark.integration
@pytest.mark.parametrize("drop", [True, False])
def test_moving_points_are_kept_out_of_the_registration(tmp_path, drop):
    """A walking person's returns (Doppler off the ego-motion's by 1.5 m/s) are the consensus's
    outliers: counted in every frame, and left out of the registration with drop_moving_points."""
    pipe, world, method, _ = _pipeline(tmp_path, RepeatConfig(drop_moving_points=drop))
    rng = np.random.default_rng(5)
    seen: list[np.ndarray] = []
    register = method.register

    def recording(target, radar, prior, prior_sigma_m=None):
        seen.append(np.asarray(radar.power_db))
        return register(target, radar, prior)

    method.register = recording
    n_person = 25

    def with_person(k, f):
        p = np.column_stack([rng.uniform(3, 4, n_person), rng.uniform(-0.5, 0.5, n_person),
                             rng.uniform(-0.3, 1.2, n_person)])
        dop = np.full(n_person, 1.5)  # receding at 1.5 m/s more than any static point can
        return RadarFrame(f.stamp, np.vstack([f.points, p]), np.concatenate([f.doppler, dop]),
                          np.concatenate([f.power_db, np.full(n_person, 99.0)]))  # 99 dB marks the person

    results = _drive(pipe, world, rng, steps=60, hook=with_person)
    moving = [r.moving_points for r in results[1:]]
    assert {r.radar_points for r in results} == {150 + n_person}  # every point is finite and counted
    assert min(moving) >= n_person, f"the person's {n_person} returns are outliers of every fit: {moving[:10]}"
    assert max(moving) < n_person + 15, "the static points stay inliers"
    person_seen = [int(np.count_nonzero(p == 99.0)) for p in seen[1:]]
    if drop:
        assert max(person_seen) == 0, "no returns of the person reach the registration"
    else:
        assert min(person_seen) == n_person
    assert results[-1].status.state is HealthState.OK and results[-1].command.v > 0.1


@pytest.mark.integration
@pytest.mark.parametrize("gate", [True, False])
def test_wheel_velocity_keeps_the_doppler_fit_off_a_crowd(tmp_path, gate):
    """A crowd walking beside the robot outnumbers the static points (250 against 150), so the
    inlier count alone fits the crowd's velocity; gated by the wheels' velocity the fit keeps
    the static world's."""
    pipe, world, _, _ = _pipeline(tmp_path, RepeatConfig(doppler_wheel_gate=gate))
    rng = np.random.default_rng(6)
    lever = T_BR[:3, 3]
    v = w = 0.0
    errors = []
    wheel = None
    for k in range(80):
        frame = _radar_frame(k / RATE, v, w, rng)
        crowd = np.column_stack([rng.uniform(2, 6, 250), rng.uniform(-3, 3, 250), rng.uniform(-0.3, 1.5, 250)])
        v_r = T_BR[:3, :3].T @ (np.array([v, 0, 0]) + np.cross([0, 0, w], lever))
        r_hat = crowd / np.linalg.norm(crowd, axis=1, keepdims=True)
        # the crowd's returns move as if the radar went 0.8 m/s faster: -r̂ · (v_r - v_crowd)
        crowd_dop = -(r_hat @ (v_r + np.array([0.8, 0.0, 0.0]))) + rng.normal(0, 0.02, 250)
        frame = RadarFrame(frame.stamp, np.vstack([frame.points, crowd]), np.concatenate([frame.doppler, crowd_dop]),
                           np.concatenate([frame.power_db, np.full(250, 20.0)]))
        res = pipe.process(frame, wheel=wheel)
        if k > 20 and v > 0.3:
            errors.append(abs(res.speed_mps - np.linalg.norm(v_r)))
        if res.command is not None:
            v, w = res.command.v, res.command.omega
        dt = 1.0 / RATE
        step = from_xyz_yaw(v * dt * math.cos(w * dt / 2), v * dt * math.sin(w * dt / 2), 0.0, w * dt)
        world.T_route_base = world.T_route_base @ step
        wheel = (step, np.diag([0.02, 0.02, 0.005, 0.01, 0.01, 0.02]) ** 2)  # the next frame's wheel motion
    assert len(errors) > 30, "the robot drove"
    if gate:
        assert np.median(errors) < 0.03, f"gated by the wheels the Doppler speed is the robot's: {np.median(errors)}"
    else:
        assert np.median(errors) > 0.5, "without the gate the crowd wins the consensus (what the gate is for)"


def _ramp_route(path, pitch_deg: float = -10.0) -> np.ndarray:
    """4 m level, then a straight ramp (base poses climbing at ``pitch_deg``) to 20 m; nodes
    every 2 m and a dense teach track every 0.1 m, as a 3-D teach with the LiDAR attitude
    writes it. (A ramp from the start would be planar in the route frame, the first pose's.)"""
    def base(s: float) -> np.ndarray:
        p = math.radians(pitch_deg)
        if s <= 4.0:
            return from_xyz_rpy([s, 0.0, 0.0], [0.0, 0.0, 0.0])
        d = s - 4.0
        return from_xyz_rpy([4.0 + d * math.cos(p), 0.0, -d * math.sin(p)], [0.0, p, 0.0])

    nodes = np.array([base(s) @ T_BL for s in np.arange(0.0, 20.1, 2.0)])
    dense = np.array([base(s) @ T_BL for s in np.arange(0.0, 20.01, 0.1)])
    scan = CompactScan.from_pixels((32, 675), np.array([0, 1, 2]), np.array([0, 1, 2]),
                                   np.array([[5.0, 0, 0], [0, 5.0, 0], [-5.0, 0, 1.0]]), np.array([10.0, 20, 30]))
    meta = {"extrinsics": {"T_base_lidar": T_BL.tolist(), "T_base_radar": T_BR.tolist()},
            "selection_method": "synthetic"}
    with RouteWriter.create(path, meta) as w:
        for k, T in enumerate(nodes):
            w.add_node(k, k, float(k), T, scan, "node")
            if k:
                w.add_edge(k - 1, k, invert(nodes[k - 1]) @ T, np.eye(6) * 1e-4)
        w.set_odometry(np.linspace(0, len(nodes) - 1, len(dense)), dense)
        w.finalize({})
    return nodes


def test_the_prediction_takes_the_teach_terrain_on_a_3d_route_only(tmp_path):
    _ramp_route(tmp_path / "ramp.db", pitch_deg=-10.0)
    route = Route.open(tmp_path / "ramp.db", require_complete=True)
    world = SimpleNamespace(T_route_base=np.eye(4))
    pipe = RepeatPipeline(route, RepeatConfig(), TruthRegistration(route.poses, world), T_BL, T_BR)
    assert pipe.attitude is not None
    # a dead-reckoned radar pose 6 m up the ramp but level and 0.4 m too low, yawed 3 deg
    climb = 6.0 * math.sin(math.radians(10.0))
    level = from_xyz_rpy([4.0 + 6.0 * math.cos(math.radians(10.0)), 0.2, climb - 0.4], [0.0, 0.0, math.radians(3.0)])
    out = pipe._on_terrain(level @ T_BR) @ invert(T_BR)
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = Rotation.from_matrix(out[:3, :3]).as_euler("ZYX", degrees=True)
    assert (yaw, pitch, roll) == pytest.approx((3.0, -10.0, 0.0), abs=1e-6)
    assert out[2, 3] == pytest.approx(climb, abs=0.02) and np.allclose(out[:2, 3], level[:2, 3])
    off = RepeatPipeline(route, RepeatConfig(teach_attitude=False), TruthRegistration(route.poses, world), T_BL, T_BR)
    assert off.attitude is None and np.allclose(off._on_terrain(level @ T_BR), level @ T_BR)
    flat, *_ = _pipeline(tmp_path / "flat")  # a planar teach: left as before
    assert flat.attitude is None


def test_on_a_3d_route_frames_get_the_ground_as_a_prior(tmp_path):
    """The terrain prior's mean is the teach's pitch and height where the robot is; in the base
    frame it is tight in roll, pitch and z and free in x, y and yaw; registrations are left as
    they were. Off, or on a planar route: no prior."""
    import gtsam

    from ltr2_ros.repeat_config import TerrainPriorConfig

    _ramp_route(tmp_path / "ramp.db", pitch_deg=-10.0)
    route = Route.open(tmp_path / "ramp.db", require_complete=True)
    world = SimpleNamespace(T_route_base=np.eye(4))
    pipe = RepeatPipeline(route, RepeatConfig(), TruthRegistration(route.poses, world), T_BL, T_BR)
    climb = 6.0 * math.sin(math.radians(10.0))
    level = from_xyz_rpy([4.0 + 6.0 * math.cos(math.radians(10.0)), 0.2, climb - 0.2], [0.0, 0.0, math.radians(3.0)])
    T_prior, cov_s = pipe._terrain_prior(level @ T_BR)
    T_b = T_prior @ invert(T_BR)
    assert math.degrees(gtsam.Rot3(T_b[:3, :3]).pitch()) == pytest.approx(-10.0, abs=1e-6)
    assert T_b[2, 3] == pytest.approx(climb, abs=0.02)
    A = gtsam.Pose3(T_BR).AdjointMap()  # sensor tangent -> base tangent
    sig_b = np.sqrt(np.diag(A @ cov_s @ A.T))
    tp = TerrainPriorConfig()
    assert sig_b[[0, 1]] == pytest.approx([math.radians(tp.sigma_roll_pitch_deg)] * 2, rel=1e-6)
    assert sig_b[5] == pytest.approx(tp.sigma_z_m, rel=1e-6)
    assert np.all(sig_b[[2, 3, 4]] > 100.0), "x, y and yaw are left to the registrations"
    assert pipe._registration_factor(3, np.eye(4))[2] is None, "registrations keep their six axes"
    off = RepeatPipeline(route, RepeatConfig(terrain_prior=TerrainPriorConfig(enabled=False)),
                         TruthRegistration(route.poses, world), T_BL, T_BR)
    assert off._terrain_prior(level @ T_BR) is None
    flat, *_ = _pipeline(tmp_path / "flat")
    assert flat._terrain_prior(np.eye(4)) is None


# ----------------------------------------------------------------------------- wheel noise model


def test_wheel_noise_model_sigmas_follow_the_motion():
    """``fixed``: the same sigmas for any motion; ``motion``: yaw from the floor, the distance
    and the angle turned, x and y from the distance; roll, pitch and z the fixed ones."""
    fixed = WheelNoiseConfig(mode="fixed")
    straight, turn = from_xyz_yaw(0.1, 0.0, 0.0, 0.0), from_xyz_yaw(0.1, 0.0, 0.0, 0.05)
    for T in (np.eye(4), straight, turn):
        np.testing.assert_allclose(fixed.covariance(T), np.diag(np.square(fixed.fixed_sigmas)))
    m = WheelNoiseConfig(mode="motion")
    sig = np.sqrt(np.diag(m.covariance(straight)))
    assert sig[2] == pytest.approx(math.radians(0.02 + 0.2 * 0.1))
    assert sig[3] == sig[4] == pytest.approx(0.002 + 0.1 * 0.1)
    np.testing.assert_allclose(sig[[0, 1, 5]], np.array(m.fixed_sigmas)[[0, 1, 5]])
    assert np.sqrt(m.covariance(turn)[2, 2]) == pytest.approx(sig[2] + 0.08 * 0.05)
    assert np.sqrt(m.covariance(np.eye(4))[2, 2]) == pytest.approx(math.radians(0.02))  # at rest: the floor
    assert sig[2] < 0.2 * fixed.fixed_sigmas[2]  # a straight frame: far tighter than the fixed 0.005 rad


@pytest.mark.integration
def test_wheels_hold_the_heading_against_a_drifting_registration(tmp_path):
    """Registrations whose heading drifts 6 deg over 100 frames (~8 m; the small network on
    `riverbank`'s last nodes), true wheel odometry, its covariance left to the pipeline
    (``wheel=(T, None)``). With the fixed 0.005 rad a frame (and the 0.1 deg floor it had
    from the motion factors) the estimate follows most of the drift; with the motion model
    and the wheel factor's own small floor, the wheels hold the heading: well under the
    fixed model's error."""

    def final_heading_error(mode: str, wheel_floor_deg: float) -> float:
        cfg = RepeatConfig()
        cfg.wheel_noise.mode = mode
        cfg.graph.motion_sigma_floor_rot_deg, cfg.graph.motion_sigma_floor_t_m = 0.1, 0.005  # config/ltr2.yaml
        cfg.graph.wheel_sigma_floor_rot_deg, cfg.graph.wheel_sigma_floor_t_m = wheel_floor_deg, 0.001
        pipe, world, method, _ = _pipeline(tmp_path / mode, cfg)
        rng = np.random.default_rng(21)
        _drive(pipe, world, rng, steps=40, wheel=True, wheel_cov=None)
        start = method.calls
        method.yaw_bias_deg = lambda k: min(6.0, 0.06 * (k - start))
        res = _drive(pipe, world, rng, steps=100, t0=40 / RATE, wheel=True, wheel_cov=None, v0=1.0)
        assert all(r.registration_ok for r in res)  # a slow drift passes every gate
        E = invert(world.T_route_base @ invert(world.last_step)) @ res[-1].T_route_base
        return abs(math.degrees(math.atan2(E[1, 0], E[0, 0])))

    fixed, motion = final_heading_error("fixed", 0.1), final_heading_error("motion", 0.01)
    assert fixed > 4.5, fixed
    assert motion < 0.6 * fixed, (motion, fixed)


class _NodeWithoutTarget(TruthRegistration):
    """Node ``bad``'s scan gives no target (a ramp's crest: no LiDAR point in the radar's view);
    registering against it fails, as ``Registration.register`` does for a target that is not ok."""

    bad = 5

    def prepare_target(self, frame):
        tgt = super().prepare_target(frame)
        return SimpleNamespace(node=tgt.node, ok=tgt.node != self.bad)

    def register(self, target, radar, prior, prior_sigma_m=None):
        if not target.ok:
            return RegistrationResult(T_l_r=prior, score=0.0, success=False, time_ms=1.0, method=self.name,
                                      message="no LiDAR points inside the radar's widened field of view")
        return super().register(target, radar, prior)


@pytest.mark.integration
@pytest.mark.parametrize("stand_in", [2, 0])
def test_a_node_without_a_usable_target_is_stood_in_for_by_the_next(tmp_path, stand_in):
    T_route_l = _route_poses()
    path = tmp_path / "route.db"
    _write_route(path, T_route_l)
    world = SimpleNamespace(T_route_base=T_route_l[0] @ invert(T_BL) @ from_xyz_yaw(-0.5, 0.3, 0.0, 0.1))
    method = _NodeWithoutTarget(T_route_l, world)
    pipe = RepeatPipeline(Route.open(path, require_complete=True), RepeatConfig(stand_in_nodes=stand_in), method,
                          T_BL, T_BR)
    results = _drive(pipe, world, np.random.default_rng(1), steps=1400)
    on_bad = [r for r in results if r.registration_node == method.bad]
    if stand_in:
        assert pipe.state.finished
        assert not on_bad, "no frame registered against the node without a target"
        assert any(r.registration_node == method.bad + 1 for r in results)
        assert all(r.status.state != HealthState.LOST for r in results)
    else:  # the old behaviour: every frame against that node fails
        assert on_bad and not any(r.registration_ok for r in on_bad)


def test_a_negative_stand_in_count_is_refused():
    with pytest.raises(ValueError, match="stand_in_nodes"):
        RepeatConfig(stand_in_nodes=-1)
