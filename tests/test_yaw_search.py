"""The correlative yaw search in front of the registrations (registration/yaw_search.py)."""

from __future__ import annotations

import numpy as np
import pytest

from ltr2_cmr.registration import build_registration, load_registration_config
from ltr2_cmr.registration.yaw_search import YawSearchConfig, build_field, yaw_search
from ltr2_core.frames import LidarFrame, RadarFrame

GROUND_Z = -1.0  # the LiDAR 1 m above the ground


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:2, 3] = x, y
    return T


def _scene(rng: np.random.Generator, n: int) -> np.ndarray:
    """An irregular yard in the LiDAR frame: three walls at different distances and a few
    pillars (so no heading but the true one lines it all up), 0.5-2.5 m above the ground."""
    parts = []
    for (x0, y0), (x1, y1) in [((-5, 6), (18, 9)), ((-5, -4), (12, -4)), ((18, 9), (14, -10))]:
        u = rng.uniform(0, 1, n)
        parts.append(np.c_[x0 + u * (x1 - x0), y0 + u * (y1 - y0)])
    for cx, cy in [(6.0, 2.0), (9.0, -1.5), (3.0, -2.0)]:
        a = rng.uniform(0, 2 * np.pi, n // 4)
        parts.append(np.c_[cx + 0.3 * np.cos(a), cy + 0.3 * np.sin(a)])
    xy = np.vstack(parts)
    return np.c_[xy, GROUND_Z + rng.uniform(0.5, 2.5, len(xy))]


def _ground(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    r, a = rng.uniform(1, 15, n), rng.uniform(-np.pi, np.pi, n)
    return np.c_[r * np.cos(a), r * np.sin(a), np.full(n, GROUND_Z)]


@pytest.fixture
def yard():
    rng = np.random.default_rng(0)
    lidar = np.vstack([_scene(rng, 2000), _ground(rng)])
    T_true = _pose(1.0, 0.5, 0.0)  # the radar in the LiDAR frame
    world = _scene(rng, 80)  # sparse radar returns off the same structures
    world = world[world[:, 0] > T_true[0, 3]]  # a forward-looking sensor
    radar = (world - T_true[:3, 3]) @ T_true[:3, :3]  # into the radar frame (identity rotation)
    radar += rng.normal(0, 0.05, radar.shape)
    return lidar, radar, T_true


def test_field_marks_structures_and_finds_the_ground(yard):
    lidar, _, _ = yard
    field = build_field(lidar, YawSearchConfig())
    assert field.ground_z == pytest.approx(GROUND_Z, abs=1e-6)
    on_wall, open_space = field.lookup(np.array([[-5.0, -4.0], [2.0, 0.0]]))
    assert on_wall > 0.9 and open_space < 0.01


@pytest.mark.parametrize("yaw_err", [-35.0, -18.0, 12.0, 30.0])
def test_recovers_a_far_off_heading(yard, yaw_err):
    lidar, radar, T_true = yard
    cfg = YawSearchConfig(enabled=True)
    prior = T_true @ _pose(0.2, -0.15, yaw_err)  # the benchmark's perturbation: about the radar
    found = yaw_search(build_field(lidar, cfg), radar, prior, cfg)
    assert found.moved and found.score > found.prior_score + cfg.min_gain
    err = np.linalg.inv(T_true) @ found.T_start
    yaw_left = np.degrees(np.arctan2(err[1, 0], err[0, 0]))
    assert abs(yaw_left) <= 2.0 * cfg.step_deg  # within the network's capture range, not just better
    assert np.hypot(*found.T_start[:2, 3] - T_true[:2, 3]) < 0.5


def test_keeps_a_good_prior_and_a_flat_field(yard):
    lidar, radar, T_true = yard
    cfg = YawSearchConfig(enabled=True)
    found = yaw_search(build_field(lidar, cfg), radar, T_true, cfg)
    assert not found.moved and np.array_equal(found.T_start, T_true)
    # a field with one wall only along x: every heading near the prior scores alike
    rng = np.random.default_rng(1)
    wall = np.c_[rng.uniform(-40, 40, 4000), np.full(4000, 5.0), GROUND_Z + rng.uniform(0.5, 2.5, 4000)]
    flat = build_field(np.vstack([wall, _ground(rng)]), cfg)
    pts = np.c_[rng.uniform(5, 20, 50), np.full(50, 5.0), np.full(50, 0.0)]
    found = yaw_search(flat, pts, np.eye(4), cfg)
    assert not found.moved


def test_no_band_points_or_no_structure_says_why(yard):
    lidar, radar, T_true = yard
    cfg = YawSearchConfig(enabled=True)
    below_band = np.c_[radar[:, :2], np.full(len(radar), GROUND_Z)]  # every radar point on the ground
    ground_only = yaw_search(build_field(lidar, cfg), below_band, T_true, cfg)
    assert not ground_only.moved and "height band" in ground_only.why
    assert build_field(_ground(np.random.default_rng(2)), cfg) is None
    none = yaw_search(None, radar, T_true, cfg)
    assert not none.moved and "no structure" in none.why


def test_registration_starts_from_the_search(yard):
    """ICP behind the search recovers a 30° heading error that it cannot alone; the 20° limit
    on the correction bounds ICP's own move from the search's start, while the reported
    correction stays the one from the prior."""
    lidar, radar, T_true = yard
    prior = T_true @ _pose(0.0, 0.0, 30.0)
    frame_l = LidarFrame(0.0, lidar, np.zeros(len(lidar)))
    frame_r = RadarFrame(0.0, radar, np.zeros(len(radar)), np.zeros(len(radar)))
    results = {}
    for on in (False, True):
        cfg = load_registration_config(overrides={"yaw_search.enabled": on})
        assert cfg.max_correction_deg < 30.0
        results[on] = build_registration("icp", cfg).register(frame_l, frame_r, prior)
    err = {on: np.degrees(np.arccos(np.clip((np.trace((np.linalg.inv(T_true) @ r.T_l_r)[:3, :3]) - 1) / 2, -1, 1)))
           for on, r in results.items()}
    assert err[True] < 1.0 < err[False]
    assert results[True].success and abs(results[True].search_yaw_deg + 30.0) <= 2.0, results[True].message
    assert results[True].correction_deg == pytest.approx(30.0, abs=1.0) and "yaw search" in results[True].message
    assert results[False].search_yaw_deg == 0.0


def test_a_far_heading_must_win_by_a_margin_that_grows_with_the_turn():
    """A structure seen whole 40° off and 85 % at the prior: without the per-degree margin
    the far heading wins; with it (0.05 + 0.005/deg: 0.25 at 40°) the prior's 0.15 less is kept."""
    rng = np.random.default_rng(3)
    radar = np.c_[rng.uniform(4, 25, 200), rng.uniform(-8, 8, 200), np.full(200, 0.0)]
    a = np.radians(40.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    lidar = np.vstack([radar[:170], radar @ rot.T, _ground(rng)])
    for per_deg, moves in ((0.0, True), (0.005, False)):
        cfg = YawSearchConfig(enabled=True, gain_per_deg=per_deg, max_points=200)
        found = yaw_search(build_field(lidar, cfg), radar, np.eye(4), cfg)
        assert found.moved == moves, (per_deg, found)
        if moves:
            assert found.yaw_deg == pytest.approx(40.0, abs=1.0)


def test_config_refuses_an_empty_band_and_an_unknown_key():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="low < high"):
        YawSearchConfig(band_m=(3.0, 0.4))
    with pytest.raises(ValidationError, match="low < high"):
        YawSearchConfig(ground_ring_m=(12.0, 12.0))
    with pytest.raises(KeyError):
        load_registration_config(overrides={"yaw_search.range": 30})
    with pytest.raises(ValidationError, match="whole number of fine_cell_m"):
        YawSearchConfig(fine_step_m=0.15, fine_cell_m=0.1)
    assert YawSearchConfig(fine_step_m=0.2, fine_cell_m=0.1).fine_step_m == 0.2


def test_fine_scores_on_cells_equal_the_general_lookup(yard):
    """The fine stage's integer-shift scoring gives what the general lookup gives for the
    same whole-cell offsets, points off the grid included."""
    from ltr2_cmr.registration.yaw_search import _grid, _offsets, _scores, _scores_on_cells

    lidar, radar, T_true = yard
    field = build_field(lidar, _fine_cfg()).fine
    pts = np.vstack([radar[:, :2], [[60.0, 0.0], [-39.5, 39.5]]]).astype(np.float32)  # two at or off the edge
    cells = _offsets(8, 1).astype(np.int64)
    yaws = _grid(2.0, 0.5)
    general = _scores(field, pts, T_true @ _pose(0.3, -0.2, 0.7), yaws, (cells * field.cell).astype(np.float32))
    on_cells = _scores_on_cells(field, pts, T_true @ _pose(0.3, -0.2, 0.7), yaws, cells)
    assert general.max() > 0.5
    np.testing.assert_allclose(on_cells, general, atol=2.0 / 255 / len(pts))


def _fine_cfg(**kw) -> YawSearchConfig:
    return YawSearchConfig(enabled=True, fine_shift_m=0.8, **kw)


def test_fine_stage_recovers_a_position_error(yard):
    """The heading is right, the position 0.57 m off: the fine stage's posterior mean brings it
    within 0.1 m (the field is 0.2 m wide, the radar points 0.05 m noisy)."""
    lidar, radar, T_true = yard
    cfg = _fine_cfg()
    prior = T_true @ _pose(0.45, -0.35, 1.0)
    field = build_field(lidar, cfg)
    found = yaw_search(field, radar, prior, cfg)
    assert found.moved
    err = np.linalg.inv(T_true) @ found.T_start
    assert np.hypot(*err[:2, 3]) < 0.1, err[:2, 3]
    assert abs(np.degrees(np.arctan2(err[1, 0], err[0, 0]))) < 0.5
    assert found.shift_m == pytest.approx(tuple(found.T_start[:2, 3] - prior[:2, 3]), abs=1e-9)
    # without the fine stage the start keeps the prior's position
    coarse_only = yaw_search(field, radar, prior, YawSearchConfig(enabled=True))
    assert np.allclose(coarse_only.T_start[:2, 3], prior[:2, 3])


def test_fine_stage_holds_the_start_along_a_corridor():
    """Two walls along x: the across-track error is corrected, the along-track one (which no
    offset can tell) is left where the start had it, not thrown to the grid's edge."""
    rng = np.random.default_rng(4)
    walls = [np.c_[rng.uniform(-40, 40, 4000), np.full(4000, y), GROUND_Z + rng.uniform(0.5, 2.5, 4000)]
             for y in (-4.0, 4.0)]
    lidar = np.vstack(walls + [_ground(rng)])
    radar = np.vstack([np.c_[rng.uniform(3, 30, 40), np.full(40, y), np.zeros(40)] for y in (-4.0, 4.0)])
    radar += rng.normal(0, 0.05, radar.shape)
    cfg = _fine_cfg()
    prior = _pose(0.5, 0.3, 0.0)  # the truth is the identity
    found = yaw_search(build_field(lidar, cfg), radar, prior, cfg)
    # across the corridor: to the walls, within a cell of the sharp field (the walls sit on cell
    # edges here, the worst case of the cells' quantisation)
    assert abs(found.T_start[1, 3]) < cfg.fine_cell_m
    assert found.T_start[0, 3] == pytest.approx(0.5, abs=0.05)  # along it: the start's own


def test_fields_are_uint8_and_sized_by_their_cells(yard):
    lidar, _, _ = yard
    field = build_field(lidar, _fine_cfg())
    assert field.field.dtype == np.uint8 and field.field.shape == (320, 320)  # 2 x 40 m / 0.25 m
    assert field.fine.field.dtype == np.uint8 and field.fine.field.shape == (800, 800)
    assert field.fine.ground_z == field.ground_z
    assert build_field(lidar, YawSearchConfig()).fine is None  # no sharp field when the stage is off
    values = field.lookup(np.array([[-5.0, -4.0], [2.0, 0.0]]))
    assert values.dtype == np.float32 and values[0] > 0.9 and values[1] < 0.01


def test_a_skipped_search_says_why_in_the_result(yard):
    lidar, radar, T_true = yard
    frame_l = LidarFrame(0.0, lidar, np.zeros(len(lidar)))
    flat = np.c_[radar[:, :2], np.full(len(radar), GROUND_Z - T_true[2, 3])]  # every radar point on the ground
    frame_r = RadarFrame(0.0, flat, np.zeros(len(flat)), np.zeros(len(flat)))
    res = build_registration("icp", load_registration_config(overrides={"yaw_search.enabled": True})).register(
        frame_l, frame_r, T_true)
    assert "yaw search skipped" in res.message and "height band" in res.message, res.message
    assert res.search_yaw_deg == 0.0 and res.search_shift_m == 0.0


def test_the_callers_prior_sigma_weighs_the_fine_stage(yard):
    """The caller's prior error weighs the start against the scan: told the prior is 0.01 m
    off, the fine stage moves a 0.3 m-off start by little; with the default 0.25 m it goes to
    the truth. A non-positive sigma is refused."""
    lidar, radar, T_true = yard
    cfg = _fine_cfg()
    field = build_field(lidar, cfg)
    prior = T_true @ _pose(0.3, 0.0, 0.0)
    loose = yaw_search(field, radar, prior, cfg)
    tight = yaw_search(field, radar, prior, cfg, prior_sigma_m=0.01)
    assert np.hypot(*(loose.T_start[:2, 3] - T_true[:2, 3])) < 0.1
    assert np.hypot(*(tight.T_start[:2, 3] - prior[:2, 3])) < 0.05
    with pytest.raises(ValueError, match="prior_sigma_m"):
        yaw_search(field, radar, prior, cfg, prior_sigma_m=0.0)
