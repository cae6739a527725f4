"""Registration interface and classical baselines (ltr2_cmr.registration).

A structured synthetic scene (ground, walls, boxes, poles) sampled as a LiDAR-like cloud in the
LiDAR frame; the radar frame is a sparse noisy subset of it seen through a known T_l_r; every
method must recover T_l_r from a prior 0.25 m / 2-5 deg off, fail cleanly on bad input, and give
the same answer from a cached target.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ltr2_cmr.registration import (
    METHODS,
    PreparedTarget,
    RegistrationConfig,
    RegistrationResult,
    build_registration,
    default_config_dir,
    load_registration_config,
    radar_covariances,
)
from ltr2_core.frames import LidarFrame, RadarFrame
from ltr2_core.metrics import relative_pose_error

ALL = sorted(METHODS)
ORDER = ["icp", "gicp", "ndt", "gicp_sg", "vgicp", "adpgicp"]

# translation (m) / yaw (deg) tolerances on the clean synthetic pair
DEFAULT_TOL = (0.05, 0.5)
TOL = {
    # open3d's single-resolution NDT fits 1 m voxel Gaussians to ~300 radar points: a voxel-model
    # bias of 1-4.5 cm remains on these scenes (16 seeds), where the point-based methods get 1-3 cm.
    "ndt": (0.08, 0.5),
}


# --------------------------------------------------------------------------- the scene


def _T(xyz, rpy_deg) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def _rect(rng, origin, u, v, density):
    origin, u, v = (np.asarray(a, dtype=float) for a in (origin, u, v))
    n = max(int(np.linalg.norm(np.cross(u, v)) * density), 10)
    a, b = rng.random((2, n))
    return origin + a[:, None] * u + b[:, None] * v


def _box(rng, centre, size, z0, density):
    (cx, cy), (sx, sy, sz) = centre, size
    x0, y0 = cx - sx / 2, cy - sy / 2
    return np.vstack([
        _rect(rng, (x0, y0, z0), (sx, 0, 0), (0, 0, sz), density),
        _rect(rng, (x0, y0 + sy, z0), (sx, 0, 0), (0, 0, sz), density),
        _rect(rng, (x0, y0, z0), (0, sy, 0), (0, 0, sz), density),
        _rect(rng, (x0 + sx, y0, z0), (0, sy, 0), (0, 0, sz), density),
        _rect(rng, (x0, y0, z0 + sz), (sx, 0, 0), (0, sy, 0), density),
    ])


def _pole(rng, centre, radius, z0, height, density):
    n = int(2 * np.pi * radius * height * density)
    th = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([centre[0] + radius * np.cos(th), centre[1] + radius * np.sin(th),
                            rng.uniform(z0, z0 + height, n)])


def make_scene(seed: int = 3, density: float = 25.0):
    """LiDAR cloud (LiDAR frame, ground 1.5 m below the sensor), radar frame, truth, prior."""
    rng = np.random.default_rng(seed)
    g = -1.5
    parts = [
        _rect(rng, (-5, -14, g), (35, 0, 0), (0, 26, 0), density),  # ground
        _rect(rng, (0, 9, g), (26, 0, 0), (0, 0, 4), density),  # wall along x (left)
        _rect(rng, (26, -12, g), (0, 21, 0), (0, 0, 5), density),  # wall across the end
        _rect(rng, (4, -12, g), (12, 0, 0), (0, 0, 3), density),  # shorter wall (right)
        _box(rng, (10, -3), (2.0, 1.5, 1.2), g, density),
        _box(rng, (15, 4), (3.0, 2.0, 1.8), g, density),
        _box(rng, (21, -6), (1.5, 3.0, 2.5), g, density),
    ]
    parts += [_pole(rng, c, 0.15, g, 3.5, 4 * density) for c in [(6, 3), (12, -7), (18, 1), (20, 5), (8, -9)]]
    lidar_pts = np.vstack(parts)
    lidar_pts += rng.normal(0.0, 0.01, lidar_pts.shape)

    T_true = _T((1.2, -0.4, -0.3), (1.0, -2.0, 8.0))
    T_r_l = np.linalg.inv(T_true)
    in_radar = lidar_pts @ T_r_l[:3, :3].T + T_r_l[:3, 3]
    az = np.degrees(np.arctan2(in_radar[:, 1], in_radar[:, 0]))
    cand = np.flatnonzero((np.abs(az) < 56.5) & (np.linalg.norm(in_radar, axis=1) > 1.0) & (in_radar[:, 0] > 0))
    sel = rng.choice(cand, 300, replace=False)
    radar_pts = in_radar[sel] + rng.normal(0.0, 0.02, (300, 3))

    prior = T_true @ _T((0.2, -0.15, 0.0), (1.0, -1.0, 3.0))  # 0.25 m, 3 deg yaw, 1 deg roll/pitch
    lidar = LidarFrame(stamp=10.0, points=lidar_pts, intensity=np.full(len(lidar_pts), 50.0))
    radar = RadarFrame(stamp=10.02, points=radar_pts, doppler=np.zeros(300), power_db=np.full(300, 20.0))
    return lidar, radar, T_true, prior


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def cfg():
    return load_registration_config()


@pytest.fixture(scope="module")
def regs(cfg):
    return {name: build_registration(name, cfg) for name in ALL}


@pytest.fixture(scope="module")
def targets(scene, regs):
    lidar = scene[0]
    return {name: reg.prepare_target(lidar) for name, reg in regs.items()}


# --------------------------------------------------------------------------- registry and config


def test_registry_names():
    assert sorted(METHODS) == sorted(ORDER)
    for name, cls in METHODS.items():
        assert cls.name == name
        assert cls.score_doc


def test_unknown_method_lists_known_names():
    with pytest.raises(ValueError) as err:
        build_registration("no_such_method", RegistrationConfig())
    for name in ORDER:
        assert name in str(err.value)


def test_config_loads_defaults_and_overrides(tmp_path, monkeypatch):
    assert (default_config_dir() / "ltr2.yaml").is_file()
    cfg = load_registration_config()
    assert cfg.max_correspondence_m == pytest.approx(1.5)
    assert cfg.adpgicp.range_sigma_m == pytest.approx(0.86 / 12**0.5, abs=1e-3)  # resolution / sqrt(12)
    assert cfg.ndt.resolution_m == pytest.approx(1.0)

    cfg2 = load_registration_config(overrides={"adpgicp.range_sigma_m": 0.4, "registration.voxel_m": 0.2})
    assert cfg2.adpgicp.range_sigma_m == pytest.approx(0.4) and cfg2.voxel_m == pytest.approx(0.2)
    with pytest.raises(KeyError):
        load_registration_config(overrides={"adpgicp.nope": 1})

    (tmp_path / "ltr2.yaml").write_text("registration:\n  voxel_m: 0.5\n  icp: {}\n")
    monkeypatch.setenv("LTR2_CONFIG_DIR", str(tmp_path))
    assert load_registration_config().voxel_m == pytest.approx(0.5)
    assert load_registration_config(tmp_path / "ltr2.yaml").voxel_m == pytest.approx(0.5)
    (tmp_path / "ltr2.yaml").write_text("registration:\n  typo_key: 1\n")
    with pytest.raises(ValueError):  # pydantic ValidationError: extra="forbid"
        load_registration_config()


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("name", ALL)
def test_recovers_known_transform(name, scene, regs, targets):
    lidar, radar, T_true, prior = scene
    res = regs[name].register(targets[name], radar, prior)
    assert isinstance(res, RegistrationResult)
    assert res.success, res.message
    assert res.T_l_r.shape == (4, 4) and res.T_l_r.dtype == np.float64 and np.all(np.isfinite(res.T_l_r))
    trans, yaw = relative_pose_error(T_true, res.T_l_r)
    max_t, max_yaw = TOL.get(name, DEFAULT_TOL)
    assert trans < max_t, f"{name}: translation error {trans:.4f} m"
    assert yaw < max_yaw, f"{name}: yaw error {yaw:.3f} deg"
    assert 0.9 <= res.fitness <= 1.0
    assert 0.5 < res.score <= 1.0
    assert np.isfinite(res.rmse) and res.rmse < 0.3
    assert res.time_ms > 0.0 and res.prepare_ms == 0.0
    assert res.num_radar_points == 300 and res.num_target_points == len(targets[name])
    assert 0.15 < res.correction_m < 0.4 and res.correction_deg > 2.0
    assert res.method == name and "ok" in res.message


@pytest.mark.parametrize("name", ALL)
def test_nan_radar_rows_are_dropped(name, scene, regs, targets):
    lidar, radar, T_true, prior = scene
    pts = np.vstack([radar.points, np.full((5, 3), np.nan), [[np.inf, 0.0, 1.0]]])
    noisy = RadarFrame(radar.stamp, pts, np.zeros(len(pts)), np.zeros(len(pts)))
    res = regs[name].register(targets[name], noisy, prior)
    assert res.success, res.message
    assert res.num_radar_points == 300
    assert relative_pose_error(T_true, res.T_l_r)[0] < TOL.get(name, DEFAULT_TOL)[0]


@pytest.mark.parametrize("name", ALL)
def test_prepared_target_reuse_matches_frame(name, scene, regs, targets):
    lidar, radar, _, prior = scene
    cached = regs[name].register(targets[name], radar, prior)
    direct = regs[name].register(lidar, radar, prior)
    assert isinstance(targets[name], PreparedTarget) and targets[name].ok and targets[name].prepare_ms > 0
    assert direct.success and cached.success
    np.testing.assert_allclose(direct.T_l_r, cached.T_l_r, atol=1e-6)
    assert direct.fitness == pytest.approx(cached.fitness)
    assert direct.prepare_ms > 0.0 and cached.prepare_ms == 0.0
    assert direct.time_ms >= direct.prepare_ms


def test_target_from_another_method_is_refused(regs, targets, scene):
    _, radar, _, prior = scene
    res = regs["icp"].register(targets["gicp_sg"], radar, prior)
    assert not res.success and "gicp_sg" in res.message
    np.testing.assert_array_equal(res.T_l_r, prior)


# --------------------------------------------------------------------------- bad input


def _radar(points) -> RadarFrame:
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    return RadarFrame(0.0, pts, np.zeros(len(pts)), np.zeros(len(pts)))


NON_RIGID = np.diag([1.2, 1.0, 1.0, 1.0])
NAN_PRIOR = np.full((4, 4), np.nan)

BAD_CASES = {
    # case: (lidar, radar, prior, expected message fragment, expected fallback pose ("prior"/"identity"))
    "empty_lidar": ("empty", "good", "good", "empty lidar", "prior"),
    "empty_radar": ("good", np.zeros((0, 3)), "good", "empty radar", "prior"),
    "nan_radar": ("good", np.full((300, 3), np.nan), "good", "no finite points", "prior"),
    "two_radar_points": ("good", [[5.0, 0.0, 0.0], [8.0, 1.0, 0.5]], "good", "too few radar points", "prior"),
    "nan_prior": ("good", "good", NAN_PRIOR, "not finite", "identity"),
    "non_rigid_prior": ("good", "good", NON_RIGID, "not rigid", "prior"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
@pytest.mark.parametrize("name", ALL)
def test_bad_input_fails_cleanly(name, case, scene, regs):
    lidar, radar, _, prior = scene
    lid_in, rad_in, prior_in, fragment, fallback = BAD_CASES[case]
    lid = LidarFrame(0.0, np.zeros((0, 3)), np.zeros(0)) if lid_in == "empty" else lidar
    rad = radar if isinstance(rad_in, str) else _radar(rad_in)
    pri = prior if isinstance(prior_in, str) else prior_in
    res = regs[name].register(lid, rad, pri)  # never raises
    assert res.success is False
    assert np.all(np.isfinite(res.T_l_r)) and res.T_l_r.shape == (4, 4)
    assert fragment in res.message.lower(), res.message
    expected = np.eye(4) if fallback == "identity" else pri
    np.testing.assert_array_equal(res.T_l_r, expected)
    assert res.time_ms > 0.0


@pytest.mark.parametrize("name", ALL)
def test_garbage_inputs_never_raise(name, scene, regs):
    lidar, radar, _, prior = scene
    reg = regs[name]
    for lid, rad, pri in [
        (None, radar, prior),
        (lidar, None, prior),
        (lidar, radar, np.eye(3)),
        (lidar, radar, "not a pose"),
        (LidarFrame(0.0, np.full((100, 3), np.nan), np.zeros(100)), radar, prior),
        (LidarFrame(0.0, np.zeros((5, 3)), np.zeros(5)), radar, prior),  # 5 identical points
    ]:
        res = reg.register(lid, rad, pri)
        assert res.success is False and res.message
        assert np.all(np.isfinite(res.T_l_r))
    bad = reg.prepare_target(LidarFrame(0.0, np.zeros((0, 3)), np.zeros(0)))
    assert not bad.ok and "empty" in bad.error.lower()
    res = reg.register(bad, radar, prior)
    assert not res.success and "empty lidar" in res.message.lower()


# --------------------------------------------------------------------------- acceptance gates


@pytest.mark.parametrize("name", ALL)
def test_large_correction_is_rejected(name, scene, targets):
    _, radar, T_true, prior = scene
    reg = build_registration(name, load_registration_config(overrides={"max_correction_m": 0.1}))
    target = reg.prepare_target(scene[0])
    res = reg.register(target, radar, prior)
    assert not res.success and "max_correction_m" in res.message
    assert relative_pose_error(T_true, res.T_l_r)[0] < TOL.get(name, DEFAULT_TOL)[0]  # the estimate is kept


def test_low_fitness_is_rejected(scene):
    lidar, radar, _, prior = scene
    rng = np.random.default_rng(1)
    far = rng.uniform(-200, 200, (300, 3)) + np.array([400.0, 0.0, 0.0])  # half the points match nothing
    mixed = _radar(np.vstack([radar.points, far]))
    reg = build_registration("gicp_sg", load_registration_config(overrides={"min_fitness": 0.8}))
    res = reg.register(lidar, mixed, prior)
    assert not res.success and "min_fitness" in res.message
    assert 0.4 < res.fitness < 0.6


# --------------------------------------------------------------------------- ADPGICP covariances


def test_radar_covariances_follow_line_of_sight():
    s_r, s_a, s_e = 0.26, np.radians(0.5), np.radians(1.0)
    pts = np.array([[10.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 5.0], [3.0, 4.0, 2.0]])
    C = radar_covariances(pts, s_r, s_a, s_e)
    np.testing.assert_allclose(C[0], np.diag([s_r**2, (10 * s_a) ** 2, (10 * s_e) ** 2]), atol=1e-12)
    np.testing.assert_allclose(C[1], np.diag([(20 * s_a) ** 2, s_r**2, (20 * s_e) ** 2]), atol=1e-12)
    # straight up (elevation 90 deg): the range sigma is vertical
    assert C[2][2, 2] == pytest.approx(s_r**2)
    # general point: the line of sight is an eigenvector with eigenvalue sigma_r^2
    u = pts[3] / np.linalg.norm(pts[3])
    np.testing.assert_allclose(C[3] @ u, s_r**2 * u, atol=1e-12)
    assert np.allclose(C, np.swapaxes(C, 1, 2)) and np.all(np.linalg.eigvalsh(C) > 0)


def test_adpgicp_driver_accuracy(scene, cfg):
    _, radar, _, _ = scene
    n = len(radar)
    extras = {"rangeAccu": np.full(n, 0.5), "aziAccu": np.full(n, 0.2), "eleAccu": np.full(n, np.nan)}
    frame = RadarFrame(0.0, radar.points, radar.doppler, radar.power_db, extras=extras)
    idx = np.arange(n)
    reg = build_registration("adpgicp", load_registration_config(overrides={"adpgicp.use_driver_accuracy": True}))
    C = reg.source_covariances(radar.points, frame, idx)
    u = radar.points / np.linalg.norm(radar.points, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("ni,nij,nj->n", u, C, u), 0.25, rtol=1e-9)  # range sigma 0.5 m
    base = build_registration("adpgicp", cfg).source_covariances(radar.points, frame, idx)
    off_by_default = cfg.adpgicp.range_sigma_m**2
    np.testing.assert_allclose(np.einsum("ni,nij,nj->n", u, base, u), off_by_default, rtol=1e-9)
