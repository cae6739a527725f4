"""Repeat graph: a synthetic repeat along a curve with CMR priors to fixed teach nodes."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from ltr2_core.se3 import from_xyz_yaw, invert
from ltr2_gtsam.repeat_graph import (
    RepeatGraph,
    RepeatGraphConfig,
    batch_smooth,
    doppler_motion_covariance,
    repeat_key,
)
from ltr2_gtsam.teach_graph import chain

RATE_HZ = 14.0
SPEED = 1.2  # m/s
NODE_SPACING_M = 2.0
# Noise actually drawn (per axis) and the covariances reported to the graph.
MOTION_NOISE_ROT = np.radians(0.1)
MOTION_NOISE_T = 0.005
MOTION_COV = np.diag([MOTION_NOISE_ROT**2] * 3 + [MOTION_NOISE_T**2] * 3)
CMR_NOISE_T = 0.05
CMR_NOISE_ROT = np.radians(0.5)


def perturb(T: np.ndarray, rng: np.random.Generator, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    """Right-multiply by Exp of a Gaussian tangent sample (GTSAM order: rotation first)."""
    xi = np.concatenate([rng.normal(0.0, rot_sigma, 3), rng.normal(0.0, trans_sigma, 3)])
    return T @ gtsam.Pose3.Expmap(xi).matrix()


@dataclass
class Repeat:
    stamps: np.ndarray  # (M,)
    truth: np.ndarray  # (M, 4, 4) T_route_rm
    motions: list  # (D_prev_m, cov) or None for m = 0
    registrations: list  # (T_route_ln, T_ln_rm, None)
    nodes: np.ndarray  # (N, 4, 4) T_route_ln


def make_repeat(seed: int = 0, duration_s: float = 25.0) -> Repeat:
    """Robot on an S-curve at 1.2 m/s, radar at 14 Hz; teach nodes every 2 m, offset 0.15 m / 2 deg.

    The CMR output of frame m is its truth relative to the nearest teach node, perturbed by
    5 cm per axis and 0.5 deg per axis; the Doppler motion is the true relative motion perturbed
    by 5 mm and 0.1 deg per axis.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    M = int(duration_s * RATE_HZ)
    stamps = 1000.0 + dt * np.arange(M)
    x = y = yaw = 0.0
    truth = []
    for m in range(M):
        truth.append(from_xyz_yaw(x, y, 0.0, yaw))
        yaw_rate = 0.35 * np.sin(2 * np.pi * stamps[m] / 12.0)
        x += SPEED * dt * np.cos(yaw)
        y += SPEED * dt * np.sin(yaw)
        yaw += yaw_rate * dt
    truth = np.stack(truth)
    # Teach nodes: every 2 m of path, laterally offset (the repeat never drives the teach path exactly).
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))])
    idx = np.searchsorted(arc, np.arange(0.0, arc[-1] + 1e-9, NODE_SPACING_M))
    nodes = np.stack([truth[i] @ from_xyz_yaw(0.0, 0.15, 0.0, np.radians(2.0)) for i in idx])
    motions: list = [None]
    registrations = []
    for m in range(M):
        if m > 0:
            D = perturb(invert(truth[m - 1]) @ truth[m], rng, MOTION_NOISE_ROT, MOTION_NOISE_T)
            motions.append((D, MOTION_COV))
        n = int(np.argmin(np.linalg.norm(nodes[:, :3, 3] - truth[m, :3, 3], axis=1)))
        T_ln_rm = perturb(invert(nodes[n]) @ truth[m], rng, CMR_NOISE_ROT, CMR_NOISE_T)
        registrations.append((nodes[n], T_ln_rm, None))
    return Repeat(stamps, truth, motions, registrations, nodes)


def run_online(rep: Repeat, cfg: RepeatGraphConfig | None = None, registrations=None, motions=None):
    g = RepeatGraph(cfg)
    regs = rep.registrations if registrations is None else registrations
    mots = rep.motions if motions is None else motions
    est = []
    for m in range(len(rep.stamps)):
        mo = mots[m]
        D, cov = (None, None) if mo is None else mo
        est.append(g.add_frame(m, rep.stamps[m], D, cov, regs[m]))
    return g, np.stack(est)


def pos_err(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)


def yaw_err_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    E = invert(A) @ B
    return np.degrees(np.abs(np.arctan2(E[..., 1, 0], E[..., 0, 0])))


@pytest.fixture(scope="module")
def repeat() -> Repeat:
    return make_repeat(seed=0)


@pytest.fixture(scope="module")
def online_batch(repeat):
    return run_online(repeat, RepeatGraphConfig(smoother="batch"))


# -- accuracy --------------------------------------------------------------------------------------


@pytest.mark.parametrize("smoother", ["batch", "incremental"])
def test_online_accuracy(repeat, online_batch, smoother):
    g, est = online_batch if smoother == "batch" else run_online(repeat, RepeatGraphConfig(smoother=smoother))
    err = pos_err(est, repeat.truth)
    raw = pos_err(np.stack([a @ b for a, b, _ in repeat.registrations]), repeat.truth)
    print(f"{smoother}: online mean {err.mean():.4f} max {err.max():.4f} m; raw CMR mean {raw.mean():.4f} m")
    assert err.mean() < 0.05
    assert err.mean() < 0.6 * raw.mean()  # fusing the motion chain beats the CMR alone
    assert np.percentile(err, 95) < 0.10
    assert yaw_err_deg(est, repeat.truth).mean() < 0.5
    # Inliers are not flagged: chi2 at the (final) estimate of every frame stays under the 99.9 %
    # threshold (measured: mean 1.3, max 4.4 against 22.5).
    chi2 = np.array([g.registration_chi2(m) for m in range(len(repeat.stamps))])
    assert chi2.max() < g.cfg.outlier_chi2
    assert not any(g.is_registration_outlier(m) for m in range(len(repeat.stamps)))


def test_batch_smooth_at_least_as_accurate(repeat, online_batch):
    g, est = online_batch
    smoothed = batch_smooth(repeat.stamps, repeat.motions, repeat.registrations, g.cfg)
    assert smoothed.shape == est.shape
    e_online = pos_err(est, repeat.truth).mean()
    e_batch = pos_err(smoothed, repeat.truth).mean()
    print(f"online {e_online:.4f} m, batch {e_batch:.4f} m")
    assert e_batch <= e_online
    # The graph's own history gives the same answer (it was initialised at the online estimates).
    np.testing.assert_allclose(g.batch_smooth(), smoothed, atol=1e-4)
    # The fixed-lag estimates (each refined while in the window) improve on the causal ones too;
    # with a 3 s lag they come close to the full batch (measured 0.0205 m for both).
    lagged = np.stack([g.estimate(m) for m in range(len(repeat.stamps))])
    e_lagged = pos_err(lagged, repeat.truth).mean()
    assert e_lagged <= e_online
    assert abs(e_batch - e_lagged) < 0.005


# -- robustness ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("smoother", ["batch", "incremental"])
def test_gross_outlier_is_rejected_and_flagged(repeat, smoother):
    bad = 150
    regs = list(repeat.registrations)
    T_route_ln, T_ln_rm, _ = regs[bad]
    gross = T_ln_rm @ from_xyz_yaw(2.0 * np.cos(0.5), 2.0 * np.sin(0.5), 0.0, np.radians(20.0))
    regs[bad] = (T_route_ln, gross, None)
    cfg = RepeatGraphConfig(smoother=smoother)
    g = RepeatGraph(cfg)
    for m in range(bad + 20):
        mo = repeat.motions[m]
        D, cov = (None, None) if mo is None else mo
        T = g.add_frame(m, repeat.stamps[m], D, cov, regs[m])
        if m == bad:
            at_insert = T
            chi2_at_insert = g.registration_chi2()
            assert g.whitened_error_of_last_registration() == pytest.approx(np.sqrt(chi2_at_insert))
    err_insert = pos_err(at_insert, repeat.truth[bad])
    err_smoothed = pos_err(g.estimate(bad), repeat.truth[bad])
    print(f"{smoother}: outlier frame error at insert {err_insert:.4f} m, smoothed {err_smoothed:.4f} m, "
          f"chi2 {chi2_at_insert:.0f}")
    assert err_insert < 0.15
    assert err_smoothed < 0.15
    assert yaw_err_deg(g.estimate(bad), repeat.truth[bad]) < 1.0
    assert chi2_at_insert > 10 * cfg.outlier_chi2
    assert g.is_registration_outlier(bad)
    # Its neighbours are inliers and are not flagged.
    assert not g.is_registration_outlier(bad - 1) and not g.is_registration_outlier(bad + 1)
    # A Gaussian model would have been dragged far off: the kernel is what rejects it.
    g_gauss, est_gauss = run_online(
        Repeat(repeat.stamps[: bad + 1], repeat.truth[: bad + 1], repeat.motions[: bad + 1], regs[: bad + 1],
               repeat.nodes),
        RepeatGraphConfig(smoother=smoother, robust_kernel="none"),
    )
    assert pos_err(est_gauss[bad], repeat.truth[bad]) > 3 * err_insert


def test_batch_smooth_rejects_outlier(repeat):
    bad = 150
    regs = list(repeat.registrations)
    T_route_ln, T_ln_rm, _ = regs[bad]
    regs[bad] = (T_route_ln, T_ln_rm @ from_xyz_yaw(1.5, -1.3, 0.0, np.radians(-20.0)), None)
    smoothed = batch_smooth(repeat.stamps, repeat.motions, regs)
    assert pos_err(smoothed[bad], repeat.truth[bad]) < 0.15


@pytest.mark.parametrize("smoother", ["batch", "incremental"])
def test_dead_reckoning_without_registrations(repeat, smoother):
    """20 frames without CMR: each new estimate is the previous one composed with the motion."""
    start, gap = 100, 20
    regs = [None if start <= m < start + gap else r for m, r in enumerate(repeat.registrations)]
    g = RepeatGraph(RepeatGraphConfig(smoother=smoother))
    est = {}
    for m in range(start + gap):
        D, cov = (None, None) if repeat.motions[m] is None else repeat.motions[m]
        est[m] = g.add_frame(m, repeat.stamps[m], D, cov, regs[m])
        if m == start - 1:
            anchor = est[m]
        if m >= start:  # the motion factor is the only constraint on the new frame: exact
            np.testing.assert_allclose(est[m], g.estimate(m - 1) @ D, atol=1e-9)
    # Over the whole gap the estimates are the motion chain from the last registered frame. The
    # window before the gap gains no information, but the batch smoother keeps iterating LM on it
    # (its stopping tolerance is relative, 1e-5), which moves the chain's origin by ~0.2 mm.
    chained = chain(anchor, np.stack([repeat.motions[m][0] for m in range(start, start + gap)]))[1:]
    online = np.stack([est[m] for m in range(start, start + gap)])
    np.testing.assert_allclose(online, chained, atol=1e-3)
    assert g.registration_chi2(start + 5) is None
    # ... and drifts slowly off the truth, as a motion chain does (5 mm, 0.1 deg per frame).
    err = pos_err(online, repeat.truth[start:start + gap])
    print(f"dead reckoning errors {err[0]:.4f} .. {err[-1]:.4f} m")
    assert err.max() < 0.1
    # The covariance grows along the gap.
    g2 = RepeatGraph()
    traces = []
    for m in range(start + gap):
        D, cov = (None, None) if repeat.motions[m] is None else repeat.motions[m]
        g2.add_frame(m, repeat.stamps[m], D, cov, regs[m])
        if m >= start:
            traces.append(np.trace(g2.covariance(m)[3:, 3:]))
    assert np.all(np.diff(traces) > 0)


def test_motion_failure_is_bridged_by_registration(repeat):
    """A frame with no Doppler motion is held by the loose between plus its registration."""
    motions = list(repeat.motions)
    for m in (60, 61, 62):
        motions[m] = None
    g, est = run_online(repeat, motions=motions)
    assert g.num_variables > 0
    assert pos_err(est[60:63], repeat.truth[60:63]).max() < 0.15
    # Both missing: the frame is still constrained (constant velocity), nothing goes singular.
    regs = list(repeat.registrations)
    regs[61] = None
    g, est = run_online(repeat, motions=motions, registrations=regs)
    assert pos_err(est[61], repeat.truth[61]) < 0.3
    assert np.all(np.isfinite(g.covariance(g.window_frames()[-1])))


def test_first_frame_without_registration_needs_a_guess(repeat):
    g = RepeatGraph()
    with pytest.raises(ValueError):
        g.add_frame(0, 0.0, None, None, None)
    T = g.add_frame(0, 0.0, None, None, None, initial_guess=repeat.truth[0])
    np.testing.assert_allclose(T, repeat.truth[0], atol=1e-9)
    np.testing.assert_allclose(np.sqrt(np.diag(g.covariance(0))), [np.radians(10.0)] * 3 + [1.0] * 3, rtol=1e-6)
    with pytest.raises(ValueError):
        g.add_frame(0, 0.1, None, None, None)  # frames must come in order


# -- fixed lag --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("smoother", ["batch", "incremental"])
def test_smoother_stays_bounded(repeat, online_batch, smoother):
    g = online_batch[0] if smoother == "batch" else run_online(repeat, RepeatGraphConfig(smoother=smoother))[0]
    bound = int(np.ceil(g.cfg.lag_s * RATE_HZ)) + 2
    assert g.num_variables <= bound
    assert g.num_factors <= 3 * bound  # motion + registration per frame, plus marginal priors
    window = g.window_frames()
    assert window[-1] == len(repeat.stamps) - 1
    assert repeat.stamps[window[-1]] - repeat.stamps[window[0]] <= g.cfg.lag_s + 1e-9
    assert 0 not in window  # frame 0 long marginalised
    with pytest.raises(KeyError):
        g.covariance(0)
    # Marginal covariance of the newest frame: finite, positive definite, GTSAM order
    # (translation sigmas a few cm, rotation sigmas well under a degree).
    C = g.covariance(window[-1])
    np.linalg.cholesky(C)
    sig = np.sqrt(np.diag(C))
    assert np.all(sig[3:] < 0.1) and np.all(sig[:3] < np.radians(1.0))


def test_batch_covariance_reads_the_smoothers_graph_with_its_empty_slots(online_batch):
    """covariance() hands the batch smoother's factor graph to Marginals as it is, with the
    empty slots marginalisation leaves; it must equal Marginals over the non-empty factors."""
    g = online_batch[0]
    factors = g._smoother.getFactors()
    assert any(factors.at(i) is None for i in range(factors.size()))  # the case under test
    dense = gtsam.NonlinearFactorGraph()
    for i in range(factors.size()):
        if factors.at(i) is not None:
            dense.add(factors.at(i))
    est = g._smoother.calculateEstimate()
    for m in g.window_frames()[::7]:
        want = gtsam.Marginals(dense, est).marginalCovariance(repeat_key(m))
        np.testing.assert_allclose(g.covariance(m), want, rtol=1e-9, atol=1e-15)


def test_marginals_agree_between_smoothers(repeat, online_batch):
    """Batch (Marginals over the smoother's factors) and iSAM2 marginals describe the same window."""
    gb = online_batch[0]
    gi = run_online(repeat, RepeatGraphConfig(smoother="incremental"))[0]
    assert gb.window_frames() == gi.window_frames()
    for m in gb.window_frames()[::10]:
        np.testing.assert_allclose(np.sqrt(np.diag(gb.covariance(m))), np.sqrt(np.diag(gi.covariance(m))), rtol=0.15)


def test_window_bounded_during_run(repeat):
    g = RepeatGraph(RepeatGraphConfig(keep_history=False))
    sizes = []
    for m in range(200):
        D, cov = (None, None) if repeat.motions[m] is None else repeat.motions[m]
        g.add_frame(m, repeat.stamps[m], D, cov, repeat.registrations[m])
        sizes.append(g.num_variables)
    assert max(sizes) <= int(np.ceil(3.0 * RATE_HZ)) + 2
    assert sizes[-1] == max(sizes)  # the window filled and then stayed full
    assert len(g.history()) <= max(sizes) + 1  # keep_history=False trims the records as well


def test_rebuild_keeps_the_estimate(repeat):
    g = RepeatGraph()
    for m in range(120):
        D, cov = (None, None) if repeat.motions[m] is None else repeat.motions[m]
        g.add_frame(m, repeat.stamps[m], D, cov, repeat.registrations[m])
    before = {m: g.estimate(m) for m in g.window_frames()}
    g.rebuild()
    assert sorted(before) == g.window_frames()
    for m, T in before.items():
        assert pos_err(g.estimate(m), T) < 0.01
    D, cov = repeat.motions[120]
    T = g.add_frame(120, repeat.stamps[120], D, cov, repeat.registrations[120])
    assert pos_err(T, repeat.truth[120]) < 0.15


# -- helpers and config --------------------------------------------------------------------------------------


def test_doppler_motion_covariance():
    C = doppler_motion_covariance(np.diag([0.01, 0.04, 0.09]), 0.1, yaw_rate_var=0.25)
    np.testing.assert_allclose(np.diag(C), [0, 0, 0.0025, 1e-4, 4e-4, 9e-4])


def test_wheel_odometry_factor_tightens_the_motion(repeat):
    """With registrations absent, a second (wheel) between factor lowers the covariance."""
    g1, g2 = RepeatGraph(), RepeatGraph()
    for m in range(30):
        D, cov = (None, None) if repeat.motions[m] is None else repeat.motions[m]
        reg = repeat.registrations[m] if m < 10 else None
        wheel = None if m == 0 else (invert(repeat.truth[m - 1]) @ repeat.truth[m], None)
        g1.add_frame(m, repeat.stamps[m], D, cov, reg)
        g2.add_frame(m, repeat.stamps[m], D, cov, reg, wheel=wheel)
    assert np.trace(g2.covariance(29)) < np.trace(g1.covariance(29))


def test_config_forbids_unknown_keys():
    with pytest.raises(ValueError):
        RepeatGraphConfig(lag=3.0)
    with pytest.raises(ValueError):
        RepeatGraphConfig(smoother="isam")


def _pitched(T: np.ndarray, pitch_rad: float, dz: float) -> np.ndarray:
    """``T`` pitched about its own y axis and raised along its own z: what the radar barely sees."""
    return T @ gtsam.Pose3(gtsam.Rot3.Ry(pitch_rad), gtsam.Point3(0.0, 0.0, dz)).matrix()


def test_a_terrain_prior_fixes_pitch_and_height_and_leaves_the_rest_to_the_registrations():
    """Registrations 5 deg / 0.3 m wrong in pitch and height (a small CMR on a ramp): without the
    ground the estimate follows them; with a terrain prior tight in roll, pitch and z it does
    not, and the prior's free axes do not move x, y or yaw even when its mean is 1 m / 10 deg off."""
    rep = make_repeat(seed=3, duration_s=10.0)
    bias = np.radians(5.0)
    regs = [(T_ln, _pitched(T_ln_rm, bias, 0.3), None) for T_ln, T_ln_rm, _ in rep.registrations]
    free = np.diag(np.r_[np.radians([0.5, 0.5]) ** 2, 1e6, 1e6, 1e6, 0.05**2])
    terrains = [(T @ from_xyz_yaw(1.0, 1.0, 0.0, np.radians(10.0)), free) for T in rep.truth]

    def errors(est: np.ndarray) -> tuple[float, float, float]:
        E = [invert(t) @ e for t, e in zip(rep.truth, est, strict=True)]
        pitch = max(abs(gtsam.Rot3(e[:3, :3]).pitch()) for e in E)
        dz = max(abs(e[2, 3]) for e in E)
        dxy = max(np.linalg.norm(e[:2, 3]) for e in E)
        return np.degrees(pitch), dz, dxy

    def run(registrations, terrain):
        g = RepeatGraph(RepeatGraphConfig(registration_sigma_t_m=0.1, registration_sigma_rot_deg=1.0))
        est = []
        for m in range(len(rep.stamps)):
            D, cov = rep.motions[m] if m else (None, None)
            est.append(g.add_frame(m, rep.stamps[m], D, cov, registrations[m],
                                   terrain=terrains[m] if terrain else None))
        return np.stack(est), g

    pitch, dz, _ = errors(run(regs, terrain=False)[0])
    assert pitch > 3.0 and dz > 0.2, "without the ground the registrations' vertical error stays"
    est, g = run(regs, terrain=True)
    pitch, dz, dxy = errors(est)
    assert pitch < 0.5 and dz < 0.05, (pitch, dz)
    assert dxy < 0.15, f"the terrain prior's free axes moved x/y: {dxy}"
    yaw = max(abs(np.degrees(gtsam.Rot3((invert(t) @ e)[:3, :3]).yaw())) for t, e in zip(rep.truth, est, strict=True))
    assert yaw < 1.5, f"the terrain prior's free yaw moved the estimate: {yaw}"
    # the batch smoother sees the same factors
    batch = g.batch_smooth()
    assert errors(batch)[0] < 0.5 and errors(batch)[1] < 0.05
