"""The open-loop benchmark: pairing and priors on analytic cases, then a short real run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ltr2_cmr.pairing import pair_ahead, pair_at_offsets, perturb_prior
from ltr2_core.metrics import relative_pose_error, summarize_errors
from ltr2_core.se3 import from_xyz_yaw
from ltr2_ros.openloop import OpenLoopConfig, run_openloop


def test_relative_pose_error_of_a_known_offset():
    T = from_xyz_yaw(1.0, 2.0, 0.0, 0.3)
    E = from_xyz_yaw(0.3, -0.4, 0.0, np.deg2rad(2.0))
    t, y = relative_pose_error(T, T @ E)
    assert t == pytest.approx(0.5) and y == pytest.approx(2.0)
    s = summarize_errors(np.array([0.1, 0.3]), np.array([1.0, 3.0]))
    assert (s.rte_m, s.rye_deg, s.count) == (pytest.approx(0.2), pytest.approx(2.0), 2)


def test_pair_ahead_takes_the_nearest_frame_ahead_facing_the_same_way():
    lidar = np.stack([from_xyz_yaw(x, 0.0, 0.0, 0.0) for x in np.arange(0.0, 20.0, 1.0)]
                     + [from_xyz_yaw(5.5, 0.2, 0.0, np.pi)])  # a pass the other way
    radar = np.stack([from_xyz_yaw(4.6, 0.1, 0.0, 0.0), from_xyz_yaw(30.0, 0.0, 0.0, 0.0)])
    pairs = pair_ahead(radar, lidar, 3.0)
    assert pairs == [(0, 5)]  # x = 5 is ahead and nearest; x = 4 is behind; 5.5 faces back


def _poses_along_x(xs: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xs), 1, 1))
    T[:, 0, 3] = xs
    return T


@pytest.mark.parametrize("offsets", [(0.0, 5.0), (-2.0, 5.0), (-3.0, -1.0)])
def test_pair_at_offsets_puts_the_lidar_frame_at_the_drawn_offset_ahead_or_behind(offsets):
    """Radar frames every 0.5 m and LiDAR frames every 0.1 m on one straight line: each pair's
    LiDAR frame lies within the 0.3 m tolerance of LO..HI ahead (negative: behind), and the
    drawn offsets cover the range, not only one end of it."""
    radar = _poses_along_x(np.arange(10.0, 40.0, 0.5))
    lidar = _poses_along_x(np.arange(0.0, 50.0, 0.1))
    pairs = pair_at_offsets(radar, lidar, offsets, seed=3)
    assert len(pairs) == len(radar)  # every radar frame has LiDAR frames all around it
    ahead = np.array([lidar[j, 0, 3] - radar[i, 0, 3] for i, j in pairs])
    lo, hi = offsets
    assert ahead.min() >= lo - 0.3 and ahead.max() <= hi + 0.3
    assert ahead.min() < lo + 0.25 * (hi - lo) and ahead.max() > hi - 0.25 * (hi - lo)
    facing_away = radar.copy()
    facing_away[:, :2, :2] = -np.eye(2)  # driving the other way: no frame faces the same way
    assert pair_at_offsets(facing_away, lidar, offsets, seed=3) == []


def test_priors_have_the_configured_spread():
    rng = np.random.default_rng(0)
    T = from_xyz_yaw(2.0, 0.0, 0.0, 0.0)
    errs = np.array([relative_pose_error(T, perturb_prior(T, rng, 0.25, 2.0, 15.0)) for _ in range(4000)])
    # Horizontal error of two N(0, 0.25) axes is Rayleigh: mean 0.25 * sqrt(pi / 2) = 0.313.
    assert errs[:, 0].mean() == pytest.approx(0.25 * np.sqrt(np.pi / 2), rel=0.05)
    # |N(0, sqrt(2^2 + 15^2))| has mean sigma * sqrt(2 / pi).
    assert errs[:, 1].mean() == pytest.approx(np.hypot(2.0, 15.0) * np.sqrt(2 / np.pi), rel=0.05)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("openloop")
    cfg = OpenLoopConfig("smoke", seed=7, length_m=30.0, methods=["icp", "vgicp"], yaw_noise_deg=[0.0, 15.0],
                         stride=3, max_pairs=40)
    return out, run_openloop(cfg, out, progress=False)


@pytest.mark.integration
def test_short_openloop_run_measures_what_it_says(short_run):
    out, result = short_run
    data = json.loads((out / "results.json").read_text())
    assert (out / "tables.md").exists() and (out / "errors.png").stat().st_size > 10_000
    assert data["pairs"] == 40
    fields = {"rte_m", "rte_std_m", "rye_deg", "rye_std_deg", "success_rate", "ms_per_frame_median",
              "ms_per_frame_p95"}
    for method in ("icp", "vgicp"):
        for level in ("0", "15"):
            r = data["results"][method][level]
            assert fields <= set(r)
            assert all(np.isfinite(r[k]) for k in fields)
            assert 0.0 <= r["success_rate"] <= 1.0
            assert r["pairs"] == 40
    # Every method saw the same priors.
    assert data["results"]["icp"]["0"]["prior_rte_m"] == data["results"]["vgicp"]["0"]["prior_rte_m"]
    # Registration improves on the nominal prior (mean 0.31 m horizontal error).
    nominal = data["results"]["icp"]["0"]
    assert nominal["rte_m"] < nominal["prior_rte_m"]
    # More prior yaw noise cannot make the priors better.
    assert data["results"]["icp"]["15"]["prior_rye_deg"] > data["results"]["icp"]["0"]["prior_rye_deg"]
    dop = data["doppler"]
    assert dop["valid_fraction"] > 0.9 and dop["speed_error_median_mps"] < 0.05
    assert data["config"]["openloop"]["stride"] == 3 and data["git_revision"]
    # every pair's numbers beside the summary; the per-axis errors are those of the same pairs
    pairs = np.load(out / "pairs.npz")
    assert pairs["T_true"].shape == (40, 4, 4)
    err = pairs["icp/0/err_xyz"]
    assert err.shape == (40, 3)
    np.testing.assert_allclose(np.linalg.norm(err, axis=1), pairs["icp/0/trans"], atol=1e-9)
    np.testing.assert_allclose(nominal["err_mean_xyz_m"], err.mean(0), atol=1e-4)
    np.testing.assert_allclose(nominal["err_rms_xyz_m"], np.sqrt((err ** 2).mean(0)), atol=1e-4)
    assert np.sqrt(np.sum(np.square(nominal["err_rms_xyz_m"]))) >= nominal["rte_m"] - 1e-4  # RMS >= mean


@pytest.mark.integration
def test_pair_ahead_option_pairs_at_the_drawn_offsets_on_the_same_bags(short_run, tmp_path):
    """``pair_ahead_m`` (the CMR's training pairing) instead of the nearest frame ahead: the
    pairs' LiDAR frames lie from behind to ahead of the radar; the option and a registration
    override are saved with the results."""
    out, _ = short_run
    cfg = OpenLoopConfig("smoke", seed=7, length_m=30.0, methods=["icp"], yaw_noise_deg=[0.0], stride=3,
                         max_pairs=12, pair_ahead_m=(-2.0, 3.0), bag_dir=str(out / "bags"),
                         registration_overrides={"max_iterations": 7})
    run_openloop(cfg, tmp_path, progress=False)
    ahead = -np.load(tmp_path / "pairs.npz")["T_true"][:, 0, 3]  # the radar at -x in the LiDAR frame
    assert len(ahead) == 12 and ahead.min() < -0.5 and ahead.max() > 0.5
    assert ahead.min() >= -2.0 - 0.35 and ahead.max() <= 3.0 + 0.35  # the pairing's 0.3 m, and the heading
    saved = json.loads((tmp_path / "results.json").read_text())["config"]
    assert saved["openloop"]["pair_ahead_m"] == [-2.0, 3.0]
    assert saved["registration"]["max_iterations"] == 7  # the overridden registration config is the one saved


@pytest.mark.integration
def test_bound_option_puts_the_radar_noise_floor_beside_the_methods(short_run, tmp_path):
    """``bound``: each pair's Cramér-Rao bound of x, y and yaw from the radar's noise (oracle
    association), summarised beside the methods and kept per pair. A real method on the same
    pairs cannot beat it on average, and the floor is far from zero and from the prior."""
    import torch

    out, _ = short_run
    cfg = OpenLoopConfig("smoke", seed=7, length_m=30.0, methods=["icp"], yaw_noise_deg=[0.0], stride=3,
                         max_pairs=12, bag_dir=str(out / "bags"), bound=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        run_openloop(cfg, tmp_path, progress=False)
        assert torch.get_num_threads() == 1  # torch_threads: 1 by default, as the repeat node runs the CMR
    finally:
        torch.set_num_threads(threads)
    data = json.loads((tmp_path / "results.json").read_text())
    b, icp = data["bound"], data["results"]["icp"]["0"]
    assert b["observable_fraction"] == 1.0 and b["points_median"] > 50
    assert 0.003 < b["rte_xy_m"] < icp["rte_xy_m"] < icp["prior_rte_m"]
    assert 0.01 < b["rye_deg"] < icp["rye_deg"]
    assert data["config"]["openloop"]["bound"] is True
    # the noise and plane settings it used are saved with it: the sensor config's, 0.3 x its cells
    assert data["config"]["bound"]["radar_noise"]["range_m"] == pytest.approx(0.3 * 0.86)
    assert data["config"]["bound"]["planes"]["k"] == 20
    pairs = np.load(tmp_path / "pairs.npz")
    assert pairs["bound/trans_xy"].shape == (12,)
    assert pairs["bound/trans_xy"].mean() == pytest.approx(b["rte_xy_m"])
    np.testing.assert_allclose(np.linalg.norm(pairs["icp/0/err_xyz"][:, :2], axis=1).mean(), icp["rte_xy_m"])
    assert "Radar-noise bound" in (tmp_path / "tables.md").read_text()


def test_exact_prior_is_the_true_pose():
    rng = np.random.default_rng(0)
    T = from_xyz_yaw(2.0, 0.5, 0.1, 0.4)
    np.testing.assert_allclose(perturb_prior(T, rng, 0.0, 0.0, 0.0), T, atol=1e-12)


def test_bench_cli_rejects_negative_prior_sigmas(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "bench", "openloop", "--scenario", "smoke",
                          "--prior-sigma-t", "-0.1", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and "argument --prior-sigma-t: -0.1 must be >= 0" in out.stderr


def test_bench_cli_rejects_negative_torch_threads(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "bench", "openloop", "--scenario", "smoke",
                          "--torch-threads", "-1", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and "argument --torch-threads: -1 must be >= 0" in out.stderr
    assert not (tmp_path / "results.json").exists()


def test_bench_cli_rejects_an_empty_pair_offset_range(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "bench", "openloop", "--scenario", "smoke",
                          "--pair-ahead", "2", "1", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and "--pair-ahead: LO (2) must be below HI (1)" in out.stderr


def test_bench_cli_rejects_a_registration_override_it_does_not_know(tmp_path):
    for setting, why in (("cmr_plane.nope=1", "unknown config key 'registration.cmr_plane.nope'"),
                         ("cmr_plane.window=[4,15]", "window must be two odd sizes")):
        out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "bench", "openloop", "--scenario", "smoke",
                              "--set", setting, "--out", str(tmp_path)], capture_output=True, text=True)
        assert out.returncode == 2 and why in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_bench_cli_rejects_unknown_methods(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "bench", "openloop", "--scenario", "smoke",
                          "--methods", "icp,magic", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().startswith("ltr2: error: argument --methods: unknown method(s) magic")


@pytest.mark.integration
def test_viz_frame_cli_draws_both_figures(short_run, tmp_path):
    out, result = short_run
    bag = result.bags["teach"]
    proc = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "viz", "frame", "--bag", bag, "--index", "5",
                           "--out", str(tmp_path / "f.png")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert (tmp_path / "f_intensity.png").stat().st_size > 10_000
    bad = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", "viz", "frame", "--bag", bag, "--index", "100000",
                          "--out", str(tmp_path / "g.png")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "out of range" in bad.stderr


def test_openloop_bias_recovers_a_known_slope_and_shift(tmp_path):
    """benchmarks/openloop_bias.py on a synthetic run: a forward error of 0.03 m + 0.02 per
    metre of offset (plus noise) is fitted back, and the bins hold the pairs they should."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "openloop_bias", Path(__file__).resolve().parents[1] / "benchmarks" / "openloop_bias.py")
    bias = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bias)
    rng = np.random.default_rng(1)
    ahead = rng.uniform(-3.0, 5.0, 400)
    T_true = np.stack([from_xyz_yaw(-a, 0.0, 0.0, 0.0) for a in ahead])
    err = np.column_stack([0.03 + 0.02 * ahead + rng.normal(0, 0.01, 400), np.full(400, -0.01), np.zeros(400)])
    np.savez(tmp_path / "pairs.npz", T_true=T_true, **{"cmr/0/err_xyz": err})
    (tmp_path / "results.json").write_text(json.dumps({"config": {"openloop": {
        "scenario": "smoke", "seed": 1, "pair_ahead_m": [-3.0, 5.0], "checkpoints": {}, "sigma_t_m": 0.0,
        "sigma_yaw_deg": 0.0}}}))
    tab = bias.analyse(tmp_path)["methods"]["cmr"]["0"]
    fit = tab["forward_fit"]
    assert fit["bias_at_0_m"] == pytest.approx(0.03, abs=0.003)
    assert fit["slope_m_per_m"] == pytest.approx(0.02, abs=0.001) and fit["slope_stderr"] < 0.001
    assert sum(b["pairs"] for b in tab["bins"]) == 400 and len(tab["bins"]) == 8
    first = tab["bins"][0]  # -3..-2 m: 0.03 + 0.02 * -2.5
    assert first["offset_m"] == [-3.0, -2.0] and first["bias_x_m"] == pytest.approx(-0.02, abs=0.004)
    assert all(b["bias_y_m"] == pytest.approx(-0.01) for b in tab["bins"])
