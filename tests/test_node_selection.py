"""Teach-node selection (paper Sec. III-C, Alg. 1; Sec. V-E EWA): geometry, both stages, baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from ltr2_core.se3 import from_xyz_yaw
from ltr2_gtsam.node_selection import (
    FIXED_THRESHOLDS,
    NodeSelectionConfig,
    curvature_3d,
    ewa,
    hermite_interpolate,
    hermite_position_spline,
    interpolation_errors,
    refine_nodes,
    replace_unusable_nodes,
    select_fixed,
    select_stage1,
    select_two_stage,
)

SPEED = 1.2  # m/s, the teach speed of the synthetic routes
STEP = 0.12  # m between LiDAR frames (10 Hz at 1.2 m/s)


def _poses(positions: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(yaw, [0.0, 0.0, 1.0])).as_matrix()
    T[:, :3, 3] = positions
    return T


def _turn_route(radius: float = 5.0, straight: float = 50.0):
    """Straight, a 90° left turn of the given radius, straight; frames every STEP m at SPEED.

    Returns stamps, poses, arc length of every frame, and the arc's (start, end) arc length.
    """
    arc = radius * np.pi / 2
    s = np.arange(0.0, 2 * straight + arc, STEP)
    pos = np.zeros((len(s), 3))
    yaw = np.zeros(len(s))
    first, turn, last = s <= straight, (s > straight) & (s <= straight + arc), s > straight + arc
    pos[first, 0] = s[first]
    th = (s[turn] - straight) / radius
    pos[turn, 0] = straight + radius * np.sin(th)
    pos[turn, 1] = radius * (1 - np.cos(th))
    yaw[turn] = th
    pos[last, 0] = straight + radius
    pos[last, 1] = radius + (s[last] - straight - arc)
    yaw[last] = np.pi / 2
    return s / SPEED, _poses(pos, yaw), s, (straight, straight + arc)


def _straight_route(length: float = 60.0):
    s = np.arange(0.0, length, STEP)
    pos = np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])
    return s / SPEED, _poses(pos, np.zeros_like(s))


def _every(s: np.ndarray, spacing: float) -> list[int]:
    """Frame 0, the last frame and the frames nearest every ``spacing`` m of arc length."""
    marks = np.arange(spacing, s[-1], spacing)
    return sorted({0, len(s) - 1, *(int(np.argmin(np.abs(s - m))) for m in marks)})


# --------------------------------------------------------------------------- config


def test_config_defaults_are_the_papers_values():
    cfg = NodeSelectionConfig()
    assert cfg.hermite_speed_mps == 1.2
    assert cfg.w_pos == 1.0 and cfg.w_rot_m_per_rad == 1.15
    assert cfg.epsilon_global_m == 0.16 and cfg.epsilon_segment_m == 0.04
    assert cfg.max_refinement_rounds == 50
    assert (cfg.stage1_max_error_m, cfg.stage1_max_error_deg) == (0.3, 3.0)
    assert (cfg.stage1_stride, cfg.stage1_min_gap_frames) == (1, 1)
    with pytest.raises(ValidationError):
        NodeSelectionConfig(epsilon=0.1)
    with pytest.raises(ValidationError):
        NodeSelectionConfig(stage1_stride=0)


# --------------------------------------------------------------------------- curvature


@pytest.mark.parametrize("radius", [2.0, 5.0, 20.0])
def test_curvature_on_a_circle_is_one_over_radius(radius):
    rng = np.random.default_rng(int(radius))
    theta = np.cumsum(rng.uniform(0.02, 0.3, 40))  # uneven spacing
    circle = radius * np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    tilt = Rotation.from_rotvec([0.4, -0.3, 0.2]).as_matrix()  # a circle in a tilted plane
    p = circle @ tilt.T + [3.0, -7.0, 1.5]
    c = curvature_3d(p)
    np.testing.assert_allclose(c[1:-1], 1.0 / radius, atol=1e-6)
    assert c[0] == 0.0 and c[-1] == 0.0


def test_curvature_is_twice_the_papers_expression():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(30, 3))
    a, b, ab = p[1:-1] - p[:-2], p[2:] - p[1:-1], p[2:] - p[:-2]
    paper = np.linalg.norm(np.cross(a, b), axis=1) / (
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(ab, axis=1)
    )
    np.testing.assert_allclose(curvature_3d(p)[1:-1], 2.0 * paper, rtol=1e-12)


def test_curvature_of_a_line_and_of_degenerate_triples_is_zero():
    s = np.cumsum(np.random.default_rng(1).uniform(0.05, 0.5, 50))
    line = np.outer(s, [0.6, 0.0, 0.8]) + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(curvature_3d(line), 0.0, atol=1e-9)

    stops = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0], [0, 1, 0]], float)
    back = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0]], float)  # reversal onto the previous point
    for p in (stops, back, np.zeros((5, 3))):
        c = curvature_3d(p)
        assert np.all(np.isfinite(c))
    c = curvature_3d(stops)
    assert np.all(c[[1, 2, 3, 4, 5]] == 0.0)
    assert curvature_3d(back)[1] == 0.0
    assert curvature_3d(np.zeros((2, 3))).tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------- Hermite


def _random_nodes(k: int = 6, seed: int = 3):
    rng = np.random.default_rng(seed)
    stamps = np.cumsum(rng.uniform(0.5, 2.0, k))
    rot = Rotation.from_euler("zyx", np.column_stack([rng.uniform(-3, 3, k), rng.normal(0, 0.1, (k, 2))]))
    T = np.tile(np.eye(4), (k, 1, 1))
    T[:, :3, :3] = rot.as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0.0, 1.0, (k, 3)), axis=0)
    return stamps, T


def test_hermite_meets_its_node_constraints():
    stamps, T = _random_nodes()
    out = hermite_interpolate(stamps, T, stamps, SPEED)
    np.testing.assert_allclose(out[:, :3, 3], T[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(out[:, :3, :3], T[:, :3, :3], atol=1e-9)

    d = T[:, :3, 0]
    spline = hermite_position_spline(stamps, T, SPEED)
    np.testing.assert_allclose(spline.derivative()(stamps), SPEED * d, atol=1e-9)

    # Finite differences of the returned poses, second-order one-sided into each segment.
    h = 1e-5
    for k, t in enumerate(stamps):
        sign = 1.0 if k < len(stamps) - 1 else -1.0
        p = hermite_interpolate(stamps, T, t + sign * h * np.arange(3), SPEED)[:, :3, 3]
        deriv = sign * (-3 * p[0] + 4 * p[1] - p[2]) / (2 * h)
        np.testing.assert_allclose(deriv, SPEED * d[k], atol=1e-6)


def test_hermite_clamps_and_stays_rigid():
    stamps, T = _random_nodes()
    out = hermite_interpolate(stamps, T, [stamps[0] - 5.0, stamps[-1] + 5.0], SPEED)
    np.testing.assert_allclose(out[0], T[0], atol=1e-9)
    np.testing.assert_allclose(out[1], T[-1], atol=1e-9)
    mid = hermite_interpolate(stamps, T, np.linspace(stamps[0], stamps[-1], 200), SPEED)
    R = mid[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(mid[:, 3], np.broadcast_to([0, 0, 0, 1.0], (200, 4)))
    single = hermite_interpolate(stamps[:1], T[:1], [0.0, 10.0], SPEED)
    np.testing.assert_allclose(single, np.stack([T[0], T[0]]))
    with pytest.raises(ValueError):
        hermite_interpolate(stamps[::-1], T, stamps, SPEED)


def test_hermite_reproduces_a_straight_constant_speed_drive():
    stamps, T = _straight_route(30.0)
    nodes = [0, 80, len(stamps) - 1]
    out = hermite_interpolate(stamps[nodes], T[nodes], stamps, SPEED)
    np.testing.assert_allclose(out, T, atol=1e-9)


def test_interpolation_errors_weights_position_and_rotation():
    stamps, T = _straight_route(20.0)
    nodes = [0, len(stamps) - 1]
    odom = T.copy()
    odom[:, 1, 3] += 0.1  # 0.1 m to the left of the interpolated path
    odom[:, :3, :3] = odom[:, :3, :3] @ Rotation.from_euler("z", 0.05).as_matrix()
    cfg = NodeSelectionConfig()
    E, e_pos, e_rot = interpolation_errors(stamps[nodes], T[nodes], stamps, odom, cfg)
    np.testing.assert_allclose(e_pos, 0.1, atol=1e-9)
    np.testing.assert_allclose(e_rot, 0.05, atol=1e-9)
    np.testing.assert_allclose(E, 0.1 + 1.15 * 0.05, atol=1e-9)
    E0, _, _ = interpolation_errors(stamps[nodes], T[nodes], stamps, T, cfg)
    np.testing.assert_allclose(E0, 0.0, atol=1e-9)


# --------------------------------------------------------------------------- stage 2


def test_refine_adds_nodes_in_the_turn_with_the_papers_thresholds():
    stamps, T, s, (arc0, arc1) = _turn_route()
    initial = _every(s, 20.0)
    nodes, report = refine_nodes(initial, stamps, T, NodeSelectionConfig())
    before, after = report["global_error_m"][0], report["global_error_m"][-1]
    assert before > 0.16 >= after  # measured: 0.185 m -> 0.140 m
    assert report["converged"] and report["stop_reason"] == "converged"
    added = sorted(set(nodes) - set(initial))
    assert report["inserted"] == len(added) >= 1
    assert all(arc0 <= s[i] <= arc1 for i in added)
    assert len(report["global_error_m"]) == report["rounds"] + 1
    assert len(report["final_segment_errors_m"]) == len(nodes) - 1
    assert set(initial) <= set(nodes)


def test_refine_to_the_segment_threshold_concentrates_nodes_in_the_turn():
    stamps, T, s, (arc0, arc1) = _turn_route()
    initial = _every(s, 20.0)
    cfg = NodeSelectionConfig(epsilon_global_m=1e-4)  # unreachable: runs until no segment exceeds ε_seg
    nodes, report = refine_nodes(initial, stamps, T, cfg)
    added = np.array(sorted(set(nodes) - set(initial)))
    in_arc = (s[added] >= arc0) & (s[added] <= arc1)
    assert len(added) >= 4
    assert in_arc.mean() >= 0.8  # measured: 9 of 9 in the 7.9 m arc
    assert np.count_nonzero(~in_arc) <= 2  # few on the 100 m of straights
    assert report["stop_reason"] == "nothing_to_insert"
    assert max(report["final_segment_errors_m"]) <= cfg.epsilon_segment_m
    errors = report["global_error_m"]
    assert errors[-1] < 0.01 < errors[0] and np.all(np.diff(errors) < 0)


def test_refine_leaves_a_straight_route_alone():
    stamps, T = _straight_route(60.0)
    s = stamps * SPEED
    initial = _every(s, 20.0)
    nodes, report = refine_nodes(initial, stamps, T, NodeSelectionConfig(epsilon_global_m=1e-6))
    assert nodes == initial
    assert report["inserted"] == 0 and report["rounds"] == 0
    assert report["global_error_m"][0] < 1e-9


def test_refine_terminates_where_curvature_gives_no_peak():
    # Hermite speed twice the drive's: along-track errors on a straight, curvature 0 everywhere.
    stamps, T = _straight_route(12.0)
    cfg = NodeSelectionConfig(hermite_speed_mps=2.4, epsilon_global_m=1e-6)
    nodes, report = refine_nodes([0, len(stamps) - 1], stamps, T, cfg)
    assert report["inserted"] > 0
    assert report["global_error_m"][-1] < report["global_error_m"][0]
    assert report["stop_reason"] == "nothing_to_insert"  # measured: 28 nodes in 12 rounds, 0.73 m -> 0.023 m
    assert max(report["final_segment_errors_m"]) <= cfg.epsilon_segment_m
    capped, rep0 = refine_nodes([0, len(stamps) - 1], stamps, T, cfg.model_copy(update={"max_refinement_rounds": 0}))
    assert capped == [0, len(stamps) - 1] and rep0["stop_reason"] == "max_rounds"


def test_refine_rejects_bad_nodes():
    stamps, T = _straight_route(5.0)
    n = len(stamps)
    for bad in ([1, n - 1], [0, n - 2], [0, 5, 3, n - 1], [0, 3, 3, n - 1]):
        with pytest.raises(ValueError):
            refine_nodes(bad, stamps, T)


# --------------------------------------------------------------------------- stage 1


def _radar_at(i: int) -> int:
    return round(1.3 * i)  # radar at 13 Hz, LiDAR at 10 Hz


def _node_of(j: int) -> int:
    return round(j / 1.3)


def test_stage1_places_a_node_where_registration_breaks():
    calls: list[tuple[int, int]] = []

    def ok(i: int, j: int) -> bool:
        calls.append((i, j))
        return abs(i - _node_of(j)) <= 15

    tested: list[int] = []
    nodes = select_stage1(200, _radar_at, ok, NodeSelectionConfig(), progress=tested.append)
    assert nodes[0] == 0 and nodes[-1] == 199
    assert nodes == sorted(set(nodes))
    assert np.all(np.diff(nodes[:-1]) == 15)  # 0, 15, 30, ..., 195, then the end
    assert nodes[:-1] == list(range(0, 199, 15))
    assert tested == [i for i, _ in calls] and max(tested) < 199


def test_stage1_stride_and_min_gap():
    def ok(i: int, j: int) -> bool:
        return abs(i - _node_of(j)) <= 15

    nodes = select_stage1(200, _radar_at, ok, NodeSelectionConfig(stage1_stride=4))
    assert nodes[:-1] == list(range(0, 199, 12))  # the last frame tested before 16 is 12
    never = select_stage1(50, _radar_at, lambda i, j: False, NodeSelectionConfig(stage1_min_gap_frames=5))
    assert never == list(range(0, 50, 5)) + [49]


def test_stage1_terminates_at_both_extremes():
    assert select_stage1(100, _radar_at, lambda i, j: False) == list(range(100))
    assert select_stage1(100, _radar_at, lambda i, j: True) == [0, 99]
    assert select_stage1(100, _radar_at, lambda i, j: False, NodeSelectionConfig(stage1_stride=7)) == sorted(
        set(range(0, 99, 7)) | {99}
    )
    assert select_stage1(1, _radar_at, lambda i, j: True) == [0]


def test_two_stage_reports_both_counts():
    stamps, T, s, _ = _turn_route()
    nodes, report = select_two_stage(stamps, T, _radar_at, lambda i, j: abs(i - _node_of(j)) <= 160)
    assert report["stage1_nodes"] == len(report["stage1_node_idx"]) <= report["stage2_nodes"] == len(nodes)
    assert set(report["stage1_node_idx"]) <= set(nodes)
    assert report["refinement"]["global_error_m"][-1] <= 0.16


# --------------------------------------------------------------------------- baselines and EWA


def test_fixed_distance_threshold_on_a_straight_line():
    x = np.arange(1001) * 0.1  # 100 m at 0.1 m
    T = _poses(np.column_stack([x, np.zeros_like(x), np.zeros_like(x)]), np.zeros_like(x))
    nodes = select_fixed(T, 2.0, 15.0)
    assert len(nodes) == 51
    assert nodes[0] == 0 and nodes[-1] == 1000
    assert np.all(np.diff(nodes) == 20)


def test_fixed_yaw_threshold_on_a_turn_in_place():
    yaw = np.deg2rad(np.arange(0, 361, 1.0))  # a full turn in place, 1° a frame
    T = _poses(np.zeros((len(yaw), 3)), yaw)
    nodes = select_fixed(T, 0.5, 15.0)
    assert nodes == list(range(0, 361, 15))  # yaw wraps through ±180° without a spurious node
    assert FIXED_THRESHOLDS == [(0.5, 5), (1, 10), (2, 15), (3, 30), (5, 45), (8, 60)]
    assert select_fixed(T[:1], 1.0, 10.0) == [0]


@pytest.mark.parametrize(
    ("error", "n_nodes", "expected"),
    [
        (0.073, 492, 2.210),  # Ours, ATE
        (1.481, 492, 0.109),  # Ours, YAE
        (0.065, 2816, 1.937),  # 0.5 m / 5°, ATE
        (1.163, 2816, 0.108),  # 0.5 m / 5°, YAE
        (0.076, 1436, 1.810),  # 1 m / 10°
        (0.102, 487, 1.584),  # 3 m / 30°
        (0.158, 299, 1.110),  # 5 m / 45°
    ],
)
def test_ewa_reproduces_the_papers_table(error, n_nodes, expected):
    assert round(ewa(error, n_nodes), 3) == pytest.approx(expected, abs=1e-9)


def test_ewa_is_nan_where_undefined():
    for args in ((0.0, 100), (-1.0, 100), (0.1, 1), (0.1, 0), (math.nan, 100), (math.inf, 100), (0.1, 100, 0.0)):
        assert math.isnan(ewa(*args))
    assert ewa(0.1, 100, e0=0.5) == pytest.approx(0.5 * ewa(0.1, 100), rel=1e-12)  # error in units of e0


def test_stage1_gap_cap_places_nodes_where_registration_would_still_pass():
    """A registration that never fails (a network regressing to an exact prior) still gets a
    node every max_node_gap_m along a straight line and every max_node_gap_deg of a turn."""
    straight = np.array([from_xyz_yaw(0.125 * i, 0.0, 0.0, 0.0) for i in range(100)])  # 12.4 m
    cfg = NodeSelectionConfig(max_node_gap_m=3.0, max_node_gap_deg=20.0)
    nodes = select_stage1(100, _radar_at, lambda i, j: True, cfg, poses=straight)
    assert nodes == [0, 24, 48, 72, 96, 99]  # frame 25 is 3.125 m from node 0: the node is 24 (3.0 m)
    turn = np.array([from_xyz_yaw(0.0, 0.0, 0.0, np.radians(3.0 * i)) for i in range(50)])  # in place
    nodes = select_stage1(50, _radar_at, lambda i, j: True, cfg, poses=turn)
    assert nodes == [*range(0, 43, 6), 49]  # 18 deg passes, 21 deg does not; 49 is the end
    uncapped = NodeSelectionConfig(max_node_gap_m=None, max_node_gap_deg=None)
    assert select_stage1(100, _radar_at, lambda i, j: True, uncapped, poses=straight) == [0, 99]
    assert select_stage1(100, _radar_at, lambda i, j: True, cfg) == [0, 99]  # no poses: no cap


def test_stage1_gap_cap_checks_the_poses():
    with pytest.raises(ValueError):
        select_stage1(10, _radar_at, lambda i, j: True, NodeSelectionConfig(), poses=np.zeros((9, 4, 4)))


def test_an_unusable_node_moves_to_the_nearest_usable_frame_between_its_neighbours():
    bad = {40, 41, 39, 42}  # frames the registration cannot use as a target
    asked: list[int] = []

    def why(i: int) -> str | None:
        asked.append(i)
        return "no LiDAR points inside the radar's field of view" if i in bad else None

    nodes, records = replace_unusable_nodes([0, 20, 40, 60, 99], why, search_frames=5, n_frames=100)
    assert nodes == [0, 20, 38, 60, 99]  # 38 and 43 are both 2 frames from 40 away: the earlier wins
    assert records == [{"frame": 40, "reason": "no LiDAR points inside the radar's field of view",
                        "moved_to": 38, "action": "moved"}]
    assert all(0 <= i < 100 for i in asked)


def test_an_unusable_node_with_no_usable_frame_in_reach_is_dropped_but_the_ends_stay():
    def why(i: int) -> str | None:
        return "too few points" if i in range(15, 28) or i in (0, 1, 2) or i >= 97 else None

    nodes, records = replace_unusable_nodes([0, 20, 22, 40, 99], why, search_frames=5, n_frames=100)
    # 0 moves inwards to 3; 20 and 22 have nothing usable in reach (frames 15-27) and are dropped;
    # 99 has nothing usable within 5 frames below it (97, 98 bad; 94-96 are 3-5 away and usable)
    assert nodes == [3, 40, 96]
    assert [r["action"] for r in records] == ["moved", "dropped", "dropped", "moved"]
    # frame 10 is a node already: node 12 moves up to 14, not down onto or past it
    nodes, records = replace_unusable_nodes([0, 10, 12, 30], lambda i: "x" if i in (11, 12, 13) else None,
                                            search_frames=4, n_frames=31)
    assert nodes == [0, 10, 14, 30] and records[0]["moved_to"] == 14
    # an end node with nothing in reach stays, and says so
    nodes, records = replace_unusable_nodes([0, 10], lambda i: "x" if i == 10 else None,
                                            search_frames=0, n_frames=11)
    assert nodes == [0, 10] and records[0]["action"] == "kept"
    with pytest.raises(ValueError, match="search_frames"):
        replace_unusable_nodes([0, 10], lambda i: None, search_frames=-1, n_frames=11)
