"""Teach graph and noise helpers: a synthetic square loop with known node poses."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from ltr2_core.se3 import from_xyz_yaw, invert
from ltr2_gtsam.noise import (
    add_floors,
    covariance_from_sigmas,
    covariance_of,
    gaussian_from_covariance,
    gaussian_from_sigmas,
    gtsam_to_ros_covariance,
    robust,
    ros_to_gtsam_covariance,
)
from ltr2_gtsam.teach_graph import (
    TeachGraph,
    TeachGraphConfig,
    chain,
    node_key,
    relative_transforms,
)

SIDE_M = 10.0
PER_SIDE = 10


def square_loop() -> np.ndarray:
    """40 nodes, 1 m apart, counter-clockwise round a 10 m square; heading along the side."""
    poses = []
    x, y, yaw = 0.0, 0.0, 0.0
    step = SIDE_M / PER_SIDE
    for _side in range(4):
        for _k in range(PER_SIDE):
            poses.append(from_xyz_yaw(x, y, 0.0, yaw))
            x += step * np.cos(yaw)
            y += step * np.sin(yaw)
        yaw += np.pi / 2
    return np.stack(poses)


def perturb(T: np.ndarray, rng: np.random.Generator, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    """Right-multiply by Exp of a Gaussian tangent sample (GTSAM order: rotation first)."""
    xi = np.concatenate([rng.normal(0.0, rot_sigma, 3), rng.normal(0.0, trans_sigma, 3)])
    return T @ gtsam.Pose3.Expmap(xi).matrix()


def position_errors(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.linalg.norm(A[:, :3, 3] - B[:, :3, 3], axis=1)


# -- covariance permutation and noise models --------------------------------------------------


def test_covariance_permutation_round_trip():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    C = A @ A.T + 1e-3 * np.eye(6)
    np.testing.assert_array_equal(ros_to_gtsam_covariance(gtsam_to_ros_covariance(C)), C)
    np.testing.assert_array_equal(gtsam_to_ros_covariance(ros_to_gtsam_covariance(C)), C)


def test_covariance_permutation_known_diagonal():
    # ROS: x y z roll pitch yaw variances 1..6; GTSAM must put the rotation block first.
    ros = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_array_equal(np.diag(ros_to_gtsam_covariance(ros)), [4.0, 5.0, 6.0, 1.0, 2.0, 3.0])
    # A cross term between x and yaw stays a cross term between the same two quantities.
    ros[0, 5] = ros[5, 0] = 0.5
    g = ros_to_gtsam_covariance(ros.ravel().tolist())  # the flat 36-list of a ROS message
    assert g[3, 2] == g[2, 3] == 0.5
    assert np.count_nonzero(g - np.diag(np.diag(g))) == 2


def test_noise_models():
    n = gaussian_from_sigmas([0.01, 0.02, 0.03], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(n.sigmas(), [0.01, 0.02, 0.03, 0.1, 0.2, 0.3])
    C = covariance_from_sigmas(0.01, 0.1)
    np.testing.assert_allclose(covariance_of(gaussian_from_covariance(C)), C)
    r = robust(gaussian_from_covariance(C), "cauchy", 1.0)
    assert isinstance(r, gtsam.noiseModel.Robust)
    np.testing.assert_allclose(covariance_of(r), C)
    assert robust(n, "none", 1.0) is n
    np.testing.assert_allclose(np.diag(add_floors(None, 0.5, 0.02)), [0.25] * 3 + [0.0004] * 3)
    with pytest.raises(ValueError):
        gaussian_from_covariance(np.diag([1.0, 1, 1, 1, 1, -1]))
    with pytest.raises(ValueError):
        robust(n, "tukey", 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        gaussian_from_sigmas(0.0, 0.1)


def test_robust_kernel_downweights_large_residual():
    """Cauchy with k = 1 sigma: weight 1/(1 + e^2) of the whitened residual norm e."""
    r = robust(gaussian_from_sigmas(0.01, 0.1), "cauchy", 1.0)
    prior = gtsam.PriorFactorPose3(node_key(0), gtsam.Pose3(), r)
    values = gtsam.Values()
    values.insert(node_key(0), gtsam.Pose3(from_xyz_yaw(1.0, 0.0, 0.0, 0.0)))  # 10 sigmas
    # Robust loss rho(e) = k^2/2 log(1 + e^2/k^2); a Gaussian would give e^2/2 = 50.
    assert prior.error(values) == pytest.approx(0.5 * np.log1p(100.0), rel=1e-9)


# -- teach graph ---------------------------------------------------------------------------------


def test_edges_round_trip():
    truth = square_loop()
    g = TeachGraph.from_odometry(truth)
    E = g.edges()
    assert E.shape == (39, 4, 4)
    np.testing.assert_allclose(E, relative_transforms(truth), atol=1e-12)
    np.testing.assert_allclose(E[0], invert(truth[0]) @ truth[1], atol=1e-12)
    np.testing.assert_allclose(chain(truth[0], E), truth, atol=1e-9)


def test_default_edge_sigmas_scale_with_length():
    g = TeachGraph.from_odometry(square_loop())
    sig = np.sqrt(np.diag(g.edge_covariances()[0]))  # 1 m edge
    np.testing.assert_allclose(sig, [0.002] * 3 + [0.01] * 3)
    sig0 = np.sqrt(np.diag(g.default_edge_covariance(np.eye(4))))  # zero-length edge: floors
    np.testing.assert_allclose(sig0, [1e-3] * 6)


def test_noiseless_loop_is_recovered_exactly():
    truth = square_loop()
    g = TeachGraph.from_odometry(truth)
    g.add_loop(39, 0, invert(truth[39]) @ truth[0])
    report = g.optimize()
    assert report.final_error < 1e-12
    np.testing.assert_allclose(report.poses, truth, atol=1e-6)


def _noisy_square(seed: int):
    truth = square_loop()
    rng = np.random.default_rng(seed)
    cfg = TeachGraphConfig()
    g0 = TeachGraph.from_odometry(truth, cfg=cfg)
    sig = np.sqrt(np.diag(g0.edge_covariances()[0]))  # odometry noise drawn at the modelled sigmas
    noisy_edges = [perturb(E, rng, sig[0], sig[3]) for E in relative_transforms(truth)]
    dead_reckoning = chain(truth[0], np.stack(noisy_edges))
    g = TeachGraph.from_odometry(dead_reckoning, cfg=cfg)
    # Loop closure from a registration of the last node against the first: 5 mm, 0.05 deg.
    T_39_0 = perturb(invert(truth[39]) @ truth[0], rng, np.radians(0.05), 0.005)
    g.add_loop(39, 0, T_39_0, covariance_from_sigmas(np.radians(0.05), 0.005))
    return truth, dead_reckoning, g


def test_noisy_loop_closure_beats_dead_reckoning():
    """Over 20 noise draws the loop closure halves the mean position error of dead reckoning.

    One draw can happen to drift little (the optimum spreads the loop residual and may then be
    slightly worse than a lucky dead reckoning), so the claim is made on the average: measured
    0.099 m (dead reckoning) against 0.051 m (optimised) over 30 draws; bound 0.65x.
    """
    dr, opt, end_dr, end_opt, better = [], [], [], [], 0
    for seed in range(20):
        truth, dead_reckoning, g = _noisy_square(seed)
        report = g.optimize()
        assert report.final_error < report.initial_error
        assert report.iterations >= 1
        e_dr = position_errors(dead_reckoning, truth)
        e_opt = position_errors(report.poses, truth)
        dr.append(e_dr.mean())
        opt.append(e_opt.mean())
        end_dr.append(e_dr[39])
        end_opt.append(e_opt[39])
        better += e_opt.mean() < e_dr.mean()
    assert np.mean(opt) < 0.65 * np.mean(dr)
    assert better >= 16
    # The last node is tied to node 0 by a 5 mm loop closure: its error collapses.
    assert np.mean(end_opt) < 0.02 < np.mean(end_dr)


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_errors_consistent_with_marginals(seed):
    """Tolerance from the graph itself: with odometry noise drawn at the modelled sigmas, each
    node's position error must be consistent with its marginal covariance; 4 sigma of the 3D
    translation (sqrt of the trace) bounds a chi-3 variable with > 99.8 % probability
    (measured worst ratio over 30 draws: 2.5)."""
    truth, dead_reckoning, g = _noisy_square(seed)
    poses = g.optimize().poses
    err = position_errors(poses, truth)
    cov = g.marginal_covariances()
    sigma_pos = np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2))
    assert np.all(err < 4.0 * sigma_pos + 1e-9), (err - 4.0 * sigma_pos).max()
    # Node 0 is pinned by the tight prior.
    np.testing.assert_allclose(poses[0], truth[0], atol=1e-5)
    # The loop closure shrinks the uncertainty far from node 0 (node 20 is opposite).
    cov_open = TeachGraph.from_odometry(dead_reckoning).marginal_covariances()
    assert np.trace(cov[20, 3:, 3:]) < np.trace(cov_open[20, 3:, 3:])
    assert np.trace(cov[39, 3:, 3:]) < 0.1 * np.trace(cov_open[39, 3:, 3:])


def test_marginal_covariances_shape_and_order():
    truth = square_loop()
    g = TeachGraph.from_odometry(truth)
    cov = g.marginal_covariances()
    assert cov.shape == (40, 6, 6)
    # Node 1 is one 1 m edge from the pinned node 0: its marginal is that edge's covariance,
    # rotation first (0.002 rad) then translation (0.01 m).
    np.testing.assert_allclose(np.sqrt(np.diag(cov[1])), [0.002] * 3 + [0.01] * 3, rtol=1e-3)


def test_g2o_round_trip(tmp_path):
    truth, _, g = _noisy_square(seed=5)
    g.optimize()
    path = tmp_path / "teach.g2o"
    g.write_g2o(path)
    h = TeachGraph.read_g2o(path)
    assert h.num_nodes == 40 and h.num_loops == 1
    np.testing.assert_allclose(h.poses(), g.poses(), atol=1e-6)
    np.testing.assert_allclose(h.edges(), g.edges(), atol=1e-9)
    np.testing.assert_allclose(h.edge_covariances(), g.edge_covariances(), rtol=1e-9, atol=1e-15)
    i, j, T, C = h.loops()[0]
    assert (i, j) == (39, 0)
    np.testing.assert_allclose(T, g.loops()[0][2], atol=1e-9)
    np.testing.assert_allclose(C, g.loops()[0][3], rtol=1e-9)
    # The read graph is at its optimum already: re-optimising does not move it.
    np.testing.assert_allclose(h.optimize().poses, g.poses(), atol=1e-6)


def test_reads_gtsam_written_g2o(tmp_path):
    """Files from gtsam.writeG2o (6 significant digits) read back to that precision."""
    truth, _, g = _noisy_square(seed=6)
    g.optimize()
    values = gtsam.Values()
    for i, T in enumerate(g.poses()):
        values.insert(node_key(i), gtsam.Pose3(T))
    path = tmp_path / "gtsam.g2o"
    gtsam.writeG2o(g.factor_graph(), values, str(path))
    h = TeachGraph.read_g2o(path)
    assert h.num_nodes == 40 and h.num_loops == 1
    np.testing.assert_allclose(h.poses(), g.poses(), atol=1e-4)


def test_input_validation():
    with pytest.raises(ValueError):
        TeachGraph.from_odometry(np.eye(4))
    truth = square_loop()
    with pytest.raises(ValueError):
        TeachGraph.from_odometry(truth, np.zeros((3, 6, 6)))
    g = TeachGraph.from_odometry(truth)
    with pytest.raises(ValueError):
        g.add_loop(0, 40, np.eye(4))
    with pytest.raises(ValueError):
        TeachGraphConfig(unknown=1)
