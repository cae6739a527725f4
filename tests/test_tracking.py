"""Pure-pursuit path tracking (paper Sec. III-D eq. 13) on a simulated unicycle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from ltr2_ros.tracking import Command, PurePursuit, TeachPath, TrackingConfig, arc_curvature

CFG = TrackingConfig()
DT = 0.05  # s, a 20 Hz control loop
EPS = 1e-9


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def simulate_unicycle(path: TeachPath, start_pose: tuple[float, float, float], controller: PurePursuit,
                      dt: float = DT, steps: int = 3000) -> tuple[np.ndarray, list[Command]]:
    """Drive an ideal unicycle with the controller's commands (exact arcs per step).

    Returns the poses (x, y, yaw) at which each command was computed and the commands; stops
    a few steps after the controller reports finished with v = 0.
    """
    assert controller.path is path
    x, y, yaw = start_pose
    poses, cmds = [], []
    for _ in range(steps):
        cmd = controller.command(_pose(x, y, yaw), dt)
        poses.append((x, y, yaw))
        cmds.append(cmd)
        v, w = cmd.v, cmd.omega
        if abs(w) > 1e-9:
            x += v / w * (math.sin(yaw + w * dt) - math.sin(yaw))
            y -= v / w * (math.cos(yaw + w * dt) - math.cos(yaw))
        else:
            x += v * dt * math.cos(yaw)
            y += v * dt * math.sin(yaw)
        yaw = (yaw + w * dt + math.pi) % (2 * math.pi) - math.pi
        if len(cmds) > 5 and all(c.finished and c.v == 0.0 for c in cmds[-5:]):
            break
    return np.asarray(poses), cmds


def _travelled(poses: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])


def _circle(radius: float, spacing: float, turns: float = 0.9) -> np.ndarray:
    a = np.arange(0.0, turns * 2 * math.pi, spacing / radius)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def _straight(length: float, spacing: float = 0.5) -> np.ndarray:
    x = np.arange(0.0, length + EPS, spacing)
    return np.column_stack([x, np.zeros_like(x)])


def _tight_curve_path() -> np.ndarray:
    """8 m straight, then 3/4 of a circle of radius 2 m turning left, points every 0.5 m."""
    a = np.arange(0.0, 1.5 * math.pi, 0.25)
    curve = np.column_stack([8.0 + 2.0 * np.sin(a), 2.0 - 2.0 * np.cos(a)])
    return np.vstack([_straight(7.5), curve])


def _assert_limits(cmds: list[Command], cfg: TrackingConfig = CFG, dt: float = DT) -> None:
    v = np.array([c.v for c in cmds])
    w = np.array([c.omega for c in cmds])
    assert np.all(v >= -EPS) and np.all(v <= cfg.max_linear_mps + EPS)
    assert np.all(np.abs(w) <= cfg.max_angular_rps + EPS)
    dv = np.abs(np.diff(np.concatenate([[0.0], v]))) / dt  # from standstill
    dw = np.abs(np.diff(np.concatenate([[0.0], w]))) / dt
    assert dv.max() <= cfg.max_linear_accel + 1e-6
    assert dw.max() <= cfg.max_angular_accel + 1e-6


# ----------------------------------------------------------------------------- geometry
def test_eq13_arc_curvature_analytic():
    # t = (2, 2): θ = 45°, R = ‖t‖ / (2 sin θ) = 2√2 / √2 = 2, κ = 0.5
    assert arc_curvature(2.0, 2.0) == pytest.approx(2 * math.sin(math.radians(45)) / math.hypot(2, 2))
    assert arc_curvature(2.0, 2.0) == pytest.approx(0.5)
    assert arc_curvature(2.0, -2.0) == pytest.approx(-0.5)
    assert arc_curvature(3.0, 0.0) == 0.0
    assert arc_curvature(0.0, 0.0) == 0.0


def test_eq13_through_the_controller():
    # Path y = 2 along +x; robot at the origin facing +x; fixed lookahead 2 m: t = (2, 2).
    path = TeachPath(np.column_stack([np.arange(-5.0, 20.5, 0.5), np.full(51, 2.0)]))
    cfg = TrackingConfig(lookahead_m=2.0, min_lookahead_m=2.0, kp_heading=0.0, kd_heading=0.0)
    cmd = PurePursuit(path, cfg).command(_pose(0, 0, 0), DT, hint_index=10)  # vertex 10 is x = 0
    np.testing.assert_allclose(cmd.lookahead_point, [2.0, 2.0], atol=1e-12)
    assert cmd.bearing_rad == pytest.approx(math.radians(45))
    assert cmd.curvature == pytest.approx(0.5)
    assert cmd.lateral_error_m == pytest.approx(-2.0)  # right of the path
    assert cmd.v == pytest.approx(cfg.max_linear_accel * DT)  # first step from standstill
    assert cmd.omega / cmd.v == pytest.approx(0.5)  # ω = v κ: the arc is kept


def test_teach_path_geometry_from_poses():
    R = 10.0
    pts = _circle(R, 0.5, turns=0.5)
    yaws = np.arctan2(pts[:, 1], pts[:, 0]) + math.pi / 2
    nodes = np.stack([_pose(x, y, a) for (x, y), a in zip(pts[::6], yaws[::6], strict=True)])
    dense = np.stack([_pose(x, y, a) for (x, y), a in zip(pts, yaws, strict=True)])
    coarse = TeachPath.from_poses(nodes)
    fine = TeachPath.from_poses(nodes, dense)
    assert fine.length == pytest.approx((len(pts) - 1) * 2 * R * math.sin(0.025))  # chords of 0.05 rad
    assert fine.goal_s < fine.length  # the last node lies before the end of the dense poses
    # curvature away from the ends is 1/R, yaw is the tangent
    mid = fine.length / 2
    assert fine.curvature_at(mid) == pytest.approx(1 / R, rel=1e-3)
    assert coarse.curvature_at(coarse.length / 2) == pytest.approx(1 / R, rel=2e-2)
    assert fine.yaw_at(0.0) == pytest.approx(math.pi / 2, abs=0.03)
    np.testing.assert_allclose(fine.node_s, fine.s[::6], atol=1e-9)  # nodes lie on the dense path
    assert fine.goal_s == pytest.approx(fine.node_s[-1])
    np.testing.assert_allclose(fine.point_at(fine.node_s[2]), nodes[2, :2, 3], atol=1e-9)
    # beyond the end: clamped, or along the end tangent
    end = fine.positions[-1]
    np.testing.assert_allclose(fine.point_at(fine.length + 1.0), end)
    ext = fine.point_at(fine.length + 1.0, extrapolate=True)
    assert np.hypot(*(ext - end)) == pytest.approx(1.0)
    # projection: signed lateral error (left positive) and heading error
    x, y = fine.point_at(mid) * (1 + 0.3 / R)  # 0.3 m outside = right of a left-turning path
    proj = fine.project(x, y, 0, yaw=fine.yaw_at(mid) + 0.1, search_ahead_m=100.0)
    assert proj.s == pytest.approx(mid, abs=0.01)
    assert proj.lateral_error == pytest.approx(-0.3, abs=0.01)
    assert proj.heading_error == pytest.approx(0.1, abs=0.01)
    assert fine.curvature_ahead(0.0, 5.0) == pytest.approx(1 / R, rel=1e-2)


def test_project_keeps_monotone_progress_on_a_figure_eight():
    # Lemniscate of Gerono from (10, 0), crossing itself at the origin twice; points every ~0.5 m.
    u = np.linspace(0.5 * math.pi, 2.4 * math.pi, 4000)
    curve = np.column_stack([10 * np.sin(u), 10 * np.sin(u) * np.cos(u)])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(curve, axis=0).T))])
    pts = np.column_stack([np.interp(np.arange(0, arc[-1], 0.5), arc, curve[:, k]) for k in (0, 1)])
    path = TeachPath(pts)
    rng = np.random.default_rng(3)
    hint, s_true = 0, np.arange(0.1, path.length - 0.1, 0.07)
    s_found = []
    for s in s_true:
        x, y = path.point_at(s) + rng.normal(0.0, 0.05, 2)
        proj = path.project(x, y, hint, search_ahead_m=CFG.search_ahead_m)
        assert proj.index >= hint and proj.s >= path.s[hint]  # monotone: never behind the hint
        hint = proj.index
        s_found.append(proj.s)
    err = np.abs(np.array(s_found) - s_true)
    assert err.max() < 0.3  # never jumped to the other branch (≈ half the route away)
    # A robot passing the crossing the second time, 0.2 m off its branch, sits on the first
    # branch: a search over the whole route snaps to the first pass, the hint keeps the second.
    near = np.hypot(*path.positions.T)
    s_cross1 = path.s[np.argmin(np.where(path.s < path.length / 2, near, np.inf))]
    s_cross2 = path.s[np.argmin(np.where(path.s > path.length / 2, near, np.inf))]
    assert s_cross2 - s_cross1 > 25.0
    x, y = path.point_at(s_cross1 + 0.2)
    assert path.project(x, y, 0, search_ahead_m=1e6).s == pytest.approx(s_cross1 + 0.2, abs=1e-6)
    hint2 = int(np.searchsorted(path.s, s_cross2 - 1.0))
    proj = path.project(x, y, hint2, search_ahead_m=CFG.search_ahead_m)
    assert proj.s == pytest.approx(s_cross2, abs=0.3) and abs(proj.lateral_error) < 0.3


# ----------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("heading_error_deg", [20.0, -20.0])
def test_circle_convergence_and_steady_state_omega(heading_error_deg):
    R = 10.0
    path = TeachPath(_circle(R, 0.5))
    start = (R + 0.5, 0.0, math.pi / 2 + math.radians(heading_error_deg))  # 0.5 m outside
    poses, cmds = simulate_unicycle(path, start, PurePursuit(path))
    d = _travelled(poses)
    radial = np.hypot(poses[:, 0], poses[:, 1]) - R
    after = d > 15.0
    assert after.sum() > 400  # ≥ 20 m of the route measured
    assert np.abs(radial[after]).max() < 0.05
    v = np.array([c.v for c in cmds])
    w = np.array([c.omega for c in cmds])
    steady = after & (v > CFG.speed_mps - 1e-6)  # cruising, before the end ramp
    assert steady.sum() > 300
    np.testing.assert_allclose(w[steady], v[steady] / R, rtol=0.10)
    assert np.mean(w[steady]) == pytest.approx(CFG.speed_mps / R, rel=0.01)
    assert cmds[-1].finished
    _assert_limits(cmds)


def test_straight_path_from_lateral_offset_converges_without_overshoot():
    path = TeachPath(_straight(30.0))
    poses, cmds = simulate_unicycle(path, (0.0, 1.0, 0.0), PurePursuit(path))
    e = poses[:, 1]
    assert np.allclose(e, [c.lateral_error_m for c in cmds])
    k = int(np.argmin(e))
    assert np.all(np.diff(e[: k + 1]) <= 1e-9)  # monotone approach
    assert e.min() > -0.1  # overshoot below 0.1 m
    d = _travelled(poses)
    assert np.abs(e[d > 10.0]).max() < 0.02
    _assert_limits(cmds)


def test_speed_slows_on_a_tight_curve_per_lateral_acceleration_cap():
    path = TeachPath(_tight_curve_path())
    on_curve = {}
    for a_lat in (0.6, 0.3):
        cfg = TrackingConfig(max_lateral_accel=a_lat)
        poses, cmds = simulate_unicycle(path, (0.0, 0.0, 0.0), PurePursuit(path, cfg))
        v = np.array([c.v for c in cmds])
        w = np.array([c.omega for c in cmds])
        d = _travelled(poses)
        straight = (d > 1.5) & (d < 4.0)
        assert np.allclose(v[straight], cfg.speed_mps)
        curve = (poses[:, 0] > 9.5) & (poses[:, 1] > 1.0) & (d < path.length - 3.0)  # on the arc, not the end
        assert curve.sum() > 20
        cap = math.sqrt(a_lat * 2.0)
        assert np.all(v[curve] <= cap * 1.01)
        assert np.all(v[curve] < cfg.speed_mps - 0.1)
        assert np.all(np.abs(w[curve]) <= cfg.max_angular_rps + EPS)
        on_curve[a_lat] = v[curve]
        _assert_limits(cmds, cfg)
    # with 0.3 m/s² the cap (0.77 m/s) binds alone: the speed follows it
    np.testing.assert_allclose(on_curve[0.3], math.sqrt(0.3 * 2.0), rtol=0.03)


def test_finished_at_route_end_and_v_goes_to_zero():
    path = TeachPath(_straight(10.0))
    ctl = PurePursuit(path)
    poses, cmds = simulate_unicycle(path, (0.0, 0.2, 0.0), ctl)
    first = next(i for i, c in enumerate(cmds) if c.finished)
    end = path.positions[-1]
    assert np.hypot(*(poses[first, :2] - end)) <= CFG.goal_tolerance_m
    assert all(c.finished for c in cmds[first:])
    assert cmds[-1].v == 0.0 and cmds[-1].omega == 0.0
    assert cmds[first].v < 0.25  # already slow: the ramp over slow_down_distance_m
    assert np.hypot(*(poses[-1, :2] - end)) <= CFG.goal_tolerance_m  # stopped within the tolerance
    ramp = [c.v for c, p in zip(cmds, poses, strict=True) if 10.0 - p[0] < 1.5 and not c.finished]
    assert np.all(np.diff(ramp) <= 1e-9)
    _assert_limits(cmds)
    # latched: further commands stay finished and at zero
    again = ctl.command(_pose(*poses[-1]), DT)
    assert again.finished and again.v == 0.0 and again.reason.startswith("finished")


def test_finished_when_passing_the_end_off_track():
    # 0.5 m left of the path's end (beyond goal_tolerance): finished once past the end.
    path = TeachPath(_straight(5.0))
    cmd = PurePursuit(path).command(_pose(5.2, 0.5, 0.0), DT, hint_index=len(path.s) - 3)
    assert cmd.finished and cmd.v == 0.0


def test_closed_loop_does_not_finish_at_its_start():
    R = 5.0
    loop = _circle(R, 0.5, turns=1.0)
    path = TeachPath(np.vstack([loop, loop[:1]]))  # ends where it starts
    ctl = PurePursuit(path)
    first = ctl.command(_pose(R, 0.0, math.pi / 2), DT)
    assert not first.finished and first.s == pytest.approx(0.0)
    ctl.reset()
    poses, cmds = simulate_unicycle(path, (R, 0.0, math.pi / 2), ctl)
    assert cmds[-1].finished and _travelled(poses)[-1] > path.length - 1.0


def test_bearing_beyond_rotate_in_place_gives_v_zero():
    path = TeachPath(_straight(20.0))
    ctl = PurePursuit(path)
    cmd = ctl.command(_pose(0.0, 0.0, math.radians(100.0)), DT)  # path to the right
    assert cmd.v == 0.0 and cmd.omega < 0.0
    assert abs(cmd.bearing_rad) > math.radians(CFG.rotate_in_place_deg)
    assert cmd.reason.startswith("rotate in place")
    poses, cmds = simulate_unicycle(path, (0.0, 0.0, math.radians(100.0)), PurePursuit(path))
    rot = [abs(c.bearing_rad) > math.radians(CFG.rotate_in_place_deg) for c in cmds]
    k = rot.index(False)
    assert k > 5 and all(c.v == 0.0 for c in cmds[:k])  # turned on the spot first
    np.testing.assert_allclose(poses[:k, :2], 0.0, atol=1e-12)
    assert cmds[-1].finished
    assert np.abs(poses[_travelled(poses) > 8.0, 1]).max() < 0.05
    _assert_limits(cmds)


def test_stop_is_immediate_and_resumes_within_limits():
    path = TeachPath(_straight(30.0))
    ctl = PurePursuit(path)
    poses, cmds = simulate_unicycle(path, (0.0, 0.0, 0.0), ctl, steps=60)
    assert cmds[-1].v == pytest.approx(CFG.speed_mps)
    stop = ctl.stop("health: lost")
    assert stop.v == 0.0 and stop.omega == 0.0 and stop.reason == "health: lost" and not stop.finished
    resume = ctl.command(_pose(*poses[-1]), DT)
    assert resume.v == pytest.approx(CFG.max_linear_accel * DT)
    assert ctl.command(np.full((4, 4), np.nan), DT).v == 0.0  # a non-finite pose stops at once


def test_config_is_strict():
    with pytest.raises(ValidationError):
        TrackingConfig(lookahead=2.0)
    with pytest.raises(ValidationError):
        TrackingConfig(lookahead_m=0.5, min_lookahead_m=0.6)
    assert TrackingConfig.from_yaml_dict({"tracking": {"speed_mps": 1.0}}).speed_mps == 1.0
    with pytest.raises(ValueError):
        PurePursuit(TeachPath(_straight(5.0))).command(np.eye(4), 0.0)
