"""Doppler ego-velocity (paper Sec. III-D, eq. 10-11): analytic cases and the simulator.

Synthetic frames follow the Oculii Eagle's field of view (±56.5° azimuth, ±22.5°
elevation) and the project's sign (doppler = -r̂·v for a static point, DESIGN.md §4).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ltr2_cmr.doppler import (
    UNOBSERVED_VARIANCE,
    DopplerConfig,
    EgoVelocity,
    _required_iterations,
    base_twist_from_radar_velocity,
    estimate_ego_velocity,
    frame_motion,
    load_doppler_config,
    motion_prior,
    radar_velocity_from_base_twist,
)
from ltr2_core.frames import RadarFrame

CFG = DopplerConfig()
NOISE = 0.03  # m/s, the simulated Oculii's Doppler noise


def _directions(rng, n, az_deg=56.5, el_deg=22.5):
    a = np.deg2rad(rng.uniform(-az_deg, az_deg, n))
    e = np.deg2rad(rng.uniform(-el_deg, el_deg, n))
    return np.column_stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _scene(rng, v, n=300, outlier_frac=0.3, noise=NOISE):
    """Static points seen from velocity v plus points on movers with random velocities.

    Returns points, doppler, the outlier mask and each point's true deviation from the
    static model (the radial velocity of its mover).
    """
    u = _directions(rng, n)
    points = u * rng.uniform(2.0, 60.0, n)[:, None]
    doppler = -(u @ np.asarray(v)) + rng.normal(0.0, noise, n)
    out = np.zeros(n, dtype=bool)
    idx = rng.choice(n, int(round(outlier_frac * n)), replace=False)
    out[idx] = True
    v_obj = rng.normal(size=(len(idx), 3))
    v_obj *= rng.uniform(0.5, 4.0, (len(idx), 1)) / np.linalg.norm(v_obj, axis=1, keepdims=True)
    dev = np.zeros(n)
    dev[idx] = np.sum(u[idx] * v_obj, axis=1)  # the mover's own radial velocity
    doppler = doppler + dev
    return points, doppler, out, dev


def _predicted_sigma(points, mask, noise=NOISE):
    u = points[mask] / np.linalg.norm(points[mask], axis=1, keepdims=True)
    return np.sqrt(np.diag(noise**2 * np.linalg.inv(u.T @ u)))


def _finite(est: EgoVelocity) -> bool:
    return bool(np.all(np.isfinite(est.velocity)) and np.all(np.isfinite(est.covariance)))


# -- configuration ----------------------------------------------------------------------------


def test_config_defaults_are_the_papers_and_the_yaml_keeps_them():
    cfg = load_doppler_config()
    assert (cfg.min_sample, cfg.confidence, cfg.inlier_ratio, cfg.max_iterations) == (3, 0.99, 0.7, 120)
    assert cfg.inlier_threshold_mps == pytest.approx(0.10)
    assert cfg == DopplerConfig()  # config/ltr2.yaml changes none of the schema's defaults


def test_config_overrides_env_dir_and_unknown_keys(tmp_path, monkeypatch):
    cfg = load_doppler_config(overrides={"doppler.max_iterations": 50, "inlier_threshold_mps": 0.2})
    assert cfg.max_iterations == 50 and cfg.inlier_threshold_mps == 0.2
    with pytest.raises(KeyError):
        load_doppler_config(overrides={"no_such_key": 1})
    with pytest.raises(ValueError):  # pydantic: extra="forbid"
        DopplerConfig.from_yaml_dict({"doppler": {"bogus": 1}})
    (tmp_path / "ltr2.yaml").write_text("doppler:\n  max_iterations: 7\n")
    monkeypatch.setenv("LTR2_CONFIG_DIR", str(tmp_path))
    assert load_doppler_config().max_iterations == 7
    assert load_doppler_config(tmp_path / "ltr2.yaml").max_iterations == 7


def test_adaptive_iteration_count_formula():
    # log(1 - 0.99) / log(1 - 0.7^3) = 10.96 -> 11 hypotheses for the paper's values
    assert _required_iterations(0.7, CFG) == 11
    assert _required_iterations(0.3, CFG) == 120  # 168 needed, capped at N_iter
    assert _required_iterations(1.0, CFG) == 1


# -- accuracy and outliers ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_recovers_velocity_with_30_percent_moving_outliers(seed):
    rng = np.random.default_rng(100 + seed)
    v = np.array([1.2, 0.1, -0.05])
    points, doppler, out, dev = _scene(rng, v)
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "ok" and est.valid and _finite(est)
    err = est.velocity - v
    sigma = _predicted_sigma(points, ~out)  # ~(0.003, 0.005, 0.011) m/s for 210 static points
    assert np.all(np.abs(err) < 4 * sigma), (err, sigma)
    assert np.linalg.norm(err[:2]) < 0.02
    assert est.residual_rms == pytest.approx(NOISE, rel=0.25)
    # Movers whose radial velocity differs from the static world's by more than 2γ are
    # caught; those below γ are indistinguishable from static points by construction.
    detectable = out & (np.abs(dev) > 2 * CFG.inlier_threshold_mps)
    assert (~est.inliers[detectable]).mean() >= 0.95
    assert est.inliers[~out].mean() >= 0.98
    assert est.num_inliers == int(est.inliers.sum())
    assert np.array_equal(est.outliers, ~est.inliers)


def test_forward_only_and_full_3d_motion():
    rng = np.random.default_rng(7)
    fwd = np.array([1.0, 0.0, 0.0])
    points, doppler, out, _ = _scene(rng, fwd)
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "ok"
    assert abs(est.velocity[0] - 1.0) < 0.01
    assert np.all(np.abs(est.velocity[1:]) < 4 * _predicted_sigma(points, ~out)[1:])

    v3 = np.array([-0.8, 0.5, 0.3])  # reversing, sideways and climbing
    points, doppler, out, _ = _scene(rng, v3)
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "ok"
    assert np.all(np.abs(est.velocity - v3) < 4 * _predicted_sigma(points, ~out))


def test_zero_velocity_is_explicit():
    rng = np.random.default_rng(3)
    points, doppler, out, _ = _scene(rng, np.zeros(3))
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "zero_velocity" and est.valid
    assert np.array_equal(est.velocity, np.zeros(3))
    assert _finite(est) and np.all(np.linalg.eigvalsh(est.covariance) > 0)
    # covariance from the Doppler noise: close to σ²(HᵀH)⁻¹ of the static points
    assert np.sqrt(np.diag(est.covariance)) == pytest.approx(_predicted_sigma(points, ~out), rel=0.3)
    assert est.inliers[~out].mean() > 0.98
    # a slow but real motion is not mistaken for a standstill
    points, doppler, _, _ = _scene(rng, np.array([0.2, 0.0, 0.0]))
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "ok" and abs(est.velocity[0] - 0.2) < 0.01


# -- failures: never a NaN -----------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 2, 4])
def test_too_few_points(n):
    rng = np.random.default_rng(0)
    points, doppler, _, _ = _scene(rng, np.array([1.0, 0, 0]), n=max(n, 1), outlier_frac=0.0)
    est = estimate_ego_velocity((points[:n], doppler[:n]), CFG)
    assert est.status == "too_few_points" and not est.valid
    assert _finite(est) and est.inliers.shape == (n,) and not est.inliers.any()


def test_single_line_of_sight_is_ill_conditioned_without_nan():
    d = np.array([0.9, 0.3, 0.1]) / np.linalg.norm([0.9, 0.3, 0.1])
    points = d[None, :] * np.linspace(2.0, 40.0, 50)[:, None]
    doppler = -(points / np.linalg.norm(points, axis=1, keepdims=True)) @ np.array([1.0, 0, 0])
    est = estimate_ego_velocity((points, doppler), CFG)
    assert est.status == "ill_conditioned" and not est.valid
    assert _finite(est) and np.isfinite(est.residual_rms)
    assert np.max(np.linalg.eigvalsh(est.covariance)) >= UNOBSERVED_VARIANCE


def test_planar_scan_is_ill_conditioned_but_keeps_the_observed_part():
    """A radar with no elevation spread cannot see v_z; v_x and v_y are still fitted."""
    rng = np.random.default_rng(5)
    u = _directions(rng, 200, el_deg=0.0)
    v = np.array([1.0, 0.2, 0.0])
    doppler = -(u @ v) + rng.normal(0, NOISE, 200)
    est = estimate_ego_velocity((u * 10.0, doppler), CFG)
    assert est.status == "ill_conditioned" and _finite(est)
    assert np.abs(est.velocity[:2] - v[:2]).max() < 0.02 and est.velocity[2] == 0.0
    assert est.covariance[2, 2] >= UNOBSERVED_VARIANCE and est.covariance[0, 0] < 1e-3


def test_pure_clutter_gives_no_consensus():
    rng = np.random.default_rng(11)
    u = _directions(rng, 300)
    est = estimate_ego_velocity((u * 20.0, rng.normal(0.0, 2.0, 300)), CFG)
    assert est.status == "no_consensus" and not est.valid and _finite(est)
    assert est.iterations == CFG.max_iterations


def test_non_finite_and_near_points_are_dropped_with_the_mask_aligned():
    rng = np.random.default_rng(21)
    v = np.array([1.1, -0.1, 0.0])
    points, doppler, _, _ = _scene(rng, v)
    clean = estimate_ego_velocity((points, doppler), CFG)
    bad_p = points.copy()
    bad_d = doppler.copy()
    insert = [0, 10, 50, 51, 299]
    rows_p = np.array([[np.nan, 1, 1], [1, np.inf, 1], [5, 0, 0], [0.3, 0.2, 0.1], [3, 1, -np.inf]])
    rows_d = np.array([0.5, 0.5, np.nan, -1.0, 0.2])  # [5,0,0] has NaN Doppler; [0.3,...] is too near
    bad_p = np.insert(bad_p, insert, rows_p, axis=0)
    bad_d = np.insert(bad_d, insert, rows_d)
    est = estimate_ego_velocity((bad_p, bad_d), CFG)
    assert est.status == "ok" and est.inliers.shape == (len(bad_d),)
    dropped = np.zeros(len(bad_d), bool)
    dropped[np.array(insert) + np.arange(len(insert))] = True
    assert not est.inliers[dropped].any() and not est.usable[dropped].any()
    assert est.num_points == len(doppler)
    # the same points in the same order: the same samples, the same estimate
    np.testing.assert_allclose(est.velocity, clean.velocity, atol=1e-12)
    assert np.array_equal(est.inliers[~dropped], clean.inliers)


def test_deterministic_and_accepts_frames():
    rng = np.random.default_rng(2)
    points, doppler, _, _ = _scene(rng, np.array([0.7, 0.0, 0.0]))
    a = estimate_ego_velocity((points, doppler), CFG)
    b = estimate_ego_velocity((points, doppler), CFG)
    assert np.array_equal(a.velocity, b.velocity) and a.iterations == b.iterations
    frame = RadarFrame(stamp=12.5, points=points, doppler=doppler, power_db=np.zeros(len(doppler)))
    c = estimate_ego_velocity(frame, CFG, rng=np.random.default_rng(CFG.seed))
    assert np.array_equal(a.velocity, c.velocity) and c.stamp == 12.5
    with pytest.raises(ValueError):
        estimate_ego_velocity((points, doppler[:-1]), CFG)


def test_covariance_matches_the_empirical_error():
    """Over many frames the predicted covariance agrees with the error spread (factor 2)."""
    v = np.array([1.0, 0.05, 0.0])
    errs, covs = [], []
    for seed in range(150):
        rng = np.random.default_rng(1000 + seed)
        points, doppler, _, _ = _scene(rng, v, n=200)
        est = estimate_ego_velocity((points, doppler), CFG)
        assert est.status == "ok"
        errs.append(est.velocity - v)
        covs.append(est.covariance)
    errs, covs = np.array(errs), np.array(covs)
    ratio = (errs**2).mean(axis=0) / covs[:, [0, 1, 2], [0, 1, 2]].mean(axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    nees = np.einsum("ki,kij,kj->k", errs, np.linalg.inv(covs), errs).mean()
    assert 1.5 < nees < 6.0, nees  # 3 for a consistent 3-dof estimate


def test_velocity_prior_rejects_a_dominant_crowd():
    """60 % of the points on one crowd walking together outvote the static world."""
    rng = np.random.default_rng(9)
    n = 300
    u = _directions(rng, n)
    v = np.array([1.2, 0.0, 0.0])
    crowd = np.arange(n) < 180
    v_rel = np.where(crowd[:, None], v - np.array([0.0, -1.3, 0.0]), v)  # the crowd walks right
    doppler = -np.sum(u * v_rel, axis=1) + rng.normal(0, NOISE, n)
    fooled = estimate_ego_velocity((u * 15.0, doppler), CFG)
    assert np.linalg.norm(fooled.velocity - v) > 1.0  # inlier count alone picks the crowd
    est = estimate_ego_velocity((u * 15.0, doppler), CFG, prior=v + np.array([0.05, 0.05, 0.0]))
    assert est.status == "ok" and np.linalg.norm(est.velocity - v) < 0.03
    distinct = crowd & (np.abs(1.3 * u[:, 1]) > 2 * CFG.inlier_threshold_mps)  # crowd points off the static model
    assert not est.inliers[distinct].any() and est.inliers[~crowd].mean() > 0.97
    far = estimate_ego_velocity((u * 15.0, doppler), CFG, prior=np.array([-1.0, 0.0, 0.0]))
    assert far.status == "no_consensus" and _finite(far)


# -- motion prior ----------------------------------------------------------------------------------


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _base_on_arc(t, v, w):
    """World pose of a base driving a circle of radius v/w from the origin, heading +x."""
    yaw = w * t
    return _pose(_rz(yaw), [v / w * math.sin(yaw), v / w * (1 - math.cos(yaw)), 0.0])


def test_motion_prior_translation_is_v_over_f():
    v, f = np.array([1.2, -0.1, 0.02]), 14.0
    D = motion_prior(v, f)
    np.testing.assert_allclose(D[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(D[:3, 3], -v / f, atol=1e-15)  # a static point moves back by v/f
    np.testing.assert_allclose(frame_motion(v, f), np.linalg.inv(D), atol=1e-15)
    with pytest.raises(ValueError):
        motion_prior(v, 0.0)


@pytest.mark.parametrize("mount_yaw_deg", [0.0, 12.0])
def test_motion_prior_composes_on_a_turning_base(mount_yaw_deg):
    v_b, w_b, f = 1.0, 0.3, 14.0
    T_br = _pose(_rz(math.radians(mount_yaw_deg)), [0.36, 0.0, 0.3])
    t0 = 2.0
    T_w_rm = _base_on_arc(t0, v_b, w_b) @ T_br
    T_w_rn = _base_on_arc(t0 + 1 / f, v_b, w_b) @ T_br
    truth = np.linalg.inv(T_w_rm) @ T_w_rn  # T_rm_r(m+1)
    v_r = radar_velocity_from_base_twist([v_b, 0, 0], [0, 0, w_b], T_br)
    np.testing.assert_allclose(frame_motion(v_r, f, yaw_rate=w_b), truth, atol=1e-12)
    D = motion_prior(v_r, f, yaw_rate=w_b)
    # eq. 12: T'_ln_r(m+1) = T_ln_rm D⁻¹, for any teach LiDAR frame ln
    T_w_ln = _pose(_rz(0.4), [1.0, 2.0, 0.5])
    T_ln_rm = np.linalg.inv(T_w_ln) @ T_w_rm
    np.testing.assert_allclose(T_ln_rm @ np.linalg.inv(D), np.linalg.inv(T_w_ln) @ T_w_rn, atol=1e-12)
    # D maps a static point of frame m into frame m+1
    p_w = np.array([8.0, 3.0, 1.0, 1.0])
    np.testing.assert_allclose(D @ (np.linalg.inv(T_w_rm) @ p_w), np.linalg.inv(T_w_rn) @ p_w, atol=1e-12)
    # translation-only prior (the paper's) is off by the arc only at second order
    err = np.linalg.norm((np.linalg.inv(motion_prior(v_r, f)) - truth)[:3, 3])
    assert err < 0.5 * w_b / f * np.linalg.norm(v_r) / f + 1e-9


# -- yaw rate on a non-holonomic base -----------------------------------------------------------------


def test_base_twist_exact_round_trip_and_axle_line():
    for yaw_deg in (0.0, 15.0, -30.0):
        T_br = _pose(_rz(math.radians(yaw_deg)), [0.36, 0.05, 0.3])
        v_r = radar_velocity_from_base_twist([1.0, 0, 0], [0, 0, 0.3], T_br)
        tw = base_twist_from_radar_velocity(v_r, T_br)
        assert tw.yaw_observable
        assert tw.v_forward == pytest.approx(1.0, abs=1e-12) and tw.yaw_rate == pytest.approx(0.3, abs=1e-12)
        assert abs(tw.vertical_residual) < 1e-12 and tw.lateral_residual == 0.0
    T_axle = _pose(np.eye(3), [0.0, 0.0, 0.3])
    v_r = radar_velocity_from_base_twist([1.0, 0, 0], [0, 0, 0.3], T_axle)
    tw = base_twist_from_radar_velocity(v_r, T_axle, np.eye(3) * 1e-4)
    assert tw.yaw_rate is None and not tw.yaw_observable and math.isinf(tw.yaw_rate_var)
    assert tw.v_forward == pytest.approx(1.0) and tw.v_forward_var == pytest.approx(1e-4)


@pytest.mark.parametrize("mount_yaw_deg", [0.0, 10.0])
def test_yaw_rate_recovered_on_a_turning_base(mount_yaw_deg):
    v_b, w_b = 1.0, 0.3
    T_br = _pose(_rz(math.radians(mount_yaw_deg)), [0.36, 0.0, 0.3])
    v_r = radar_velocity_from_base_twist([v_b, 0, 0], [0, 0, w_b], T_br)
    errs_w, sig_w = [], []
    for seed in range(20):
        rng = np.random.default_rng(500 + seed)
        points, doppler, _, _ = _scene(rng, v_r)
        est = estimate_ego_velocity((points, doppler), CFG)
        tw = base_twist_from_radar_velocity(est.velocity, T_br, est.covariance)
        assert est.status == "ok" and tw.yaw_observable
        assert abs(tw.v_forward - v_b) < 0.02
        errs_w.append(tw.yaw_rate - w_b)
        sig_w.append(math.sqrt(tw.yaw_rate_var))
    errs_w, sig_w = np.array(errs_w), np.array(sig_w)
    # σ_ω = σ(u_y) / r_x ≈ 0.005 / 0.36 ≈ 0.014 rad/s for 210 static points
    assert np.all(np.abs(errs_w) < 4 * sig_w) and np.abs(errs_w).max() < 0.06
    assert 0.5 < np.sqrt(np.mean(errs_w**2)) / np.sqrt(np.mean(sig_w**2)) < 2.0


# -- against the simulator -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_frames():
    from ltr2_sim.simulator import Simulator
    from ltr2_sim.types import GroundTruthSample, RadarScan

    sim = Simulator("smoke", 0, 30, "teach")
    events = sim.advance(3.0)
    radar = [e for e in events if isinstance(e, RadarScan)]
    gt = [e for e in events if isinstance(e, GroundTruthSample)]
    return radar, gt, sim.extrinsics.T_base_radar


def test_against_the_simulator(sim_frames):
    radar, gt, T_br = sim_frames
    assert len(radar) >= 40
    cfg = load_doppler_config()
    gt_t = np.array([g.stamp for g in gt])
    speed_err, vec_err, yaw_err = [], [], []
    clutter_flagged = clutter_total = static_rejected = static_total = 0
    for scan in radar:
        g = gt[int(np.argmin(np.abs(gt_t - scan.stamp)))]
        v_true = radar_velocity_from_base_twist(g.linear, g.angular, T_br)
        est = estimate_ego_velocity(scan, cfg)
        assert est.valid and _finite(est), est.status
        speed_err.append(abs(est.speed - np.linalg.norm(v_true)))
        vec_err.append(np.linalg.norm(est.velocity - v_true))
        tw = base_twist_from_radar_velocity(est.velocity, T_br, est.covariance)
        yaw_err.append(abs(tw.yaw_rate - g.angular[2]))
        clutter = scan.label_clutter & est.usable
        clutter_flagged += int((~est.inliers[clutter]).sum())
        clutter_total += int(clutter.sum())
        static = ~(scan.label_clutter | scan.label_ghost | scan.label_moving) & est.usable
        static_rejected += int((~est.inliers[static]).sum())
        static_total += int(static.sum())
    # measured: median speed error ~0.006 m/s, vector ~0.010 m/s, yaw ~0.005 rad/s
    assert np.median(speed_err) < 0.05
    assert np.median(vec_err) < 0.05 and np.percentile(vec_err, 90) < 0.08
    assert np.median(yaw_err) < 0.03
    assert clutter_flagged / clutter_total > 0.8  # the rest falls within γ by chance (N(0, 1) Doppler)
    assert static_rejected / static_total < 0.02
