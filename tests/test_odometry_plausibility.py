"""Teach odometry against the radar's Doppler (ltr2_cmr.odometry.odometry_plausibility, ``ltr2 teach``).

Analytic cases check the statistic: a matching odometry passes, one 8x too short fails with
every moving frame counted as stopped odometry, an odometry that stalls half the time fails
on the stopped frames alone, a standstill or a dead radar gives no verdict. The CLI cases
run ``ltr2 teach`` in-process (so a test can shrink the odometry's track) on one 10 m
simulated teach drive (smoke, seed 7): the wheel odometry and kiss-icp with its ground
points dropped pass; kiss-icp scaled to 1/8 (what the scale correction's outlier gate let
through before the check) is refused with exit status 1 and one line, leaving an earlier
route byte for byte; ``odometry.plausibility=warn`` builds it and marks the metadata.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from ltr2_cmr.odometry import OdometryTrack, TeachOdometryConfig, odometry_plausibility
from ltr2_core.se3 import from_xyz_yaw, invert

T_BASE_LIDAR = from_xyz_yaw(0.2, 0.0, 0.5, 0.0)
FIXED = "fixed:1.0,10"
LENGTH_M = 10.0


def straight_drive(speed_of_t, duration_s: float = 30.0) -> OdometryTrack:
    """A straight 10 Hz odometry track whose base moves at ``speed_of_t(t)``."""
    t = np.arange(0.0, duration_s, 0.1)
    x = np.concatenate([[0.0], np.cumsum(speed_of_t(t[:-1]) * 0.1)])
    B = np.array([from_xyz_yaw(xi, 0.0, 0.0, 0.0) for xi in x])
    T = B @ T_BASE_LIDAR
    return OdometryTrack(t, np.einsum("ij,njk->nik", invert(T[0]), T), "topic:/odom")


def true_speed(t: np.ndarray) -> np.ndarray:
    """1 m/s after a 2 s ramp from standstill."""
    return np.minimum(np.asarray(t, float) / 2.0, 1.0)


def doppler(duration_s: float = 30.0, noise: float = 0.03, seed: int = 0):
    """14 Hz Doppler forward speeds of the true drive with noise: (stamps, speeds, valid)."""
    t_r = np.arange(0.03, duration_s - 0.1, 1 / 14)
    v = true_speed(t_r) + np.random.default_rng(seed).normal(0.0, noise, len(t_r))
    return t_r, v, np.ones(len(t_r), bool)


# ----------------------------------------------------------------------------- the statistic


def test_a_matching_odometry_passes():
    rep = odometry_plausibility(straight_drive(true_speed), T_BASE_LIDAR, *doppler())
    assert rep["verdict"] == "pass" and rep["reasons"] == []
    assert rep["samples"] > 400 and rep["moving_samples"] > 0.95 * rep["samples"]
    assert rep["disagreeing_fraction"] < 0.02
    # ~29 m driven between the first and the last radar frame; zero-mean noise integrates out
    t_r = doppler()[0]
    fine = np.linspace(t_r[0], t_r[-1], 10001)
    assert rep["doppler_length_m"] == pytest.approx(np.trapezoid(true_speed(fine), fine), abs=0.05)
    assert abs(rep["length_error"]) < 0.005


def test_an_eight_times_short_odometry_fails_with_its_frames_stopped():
    rep = odometry_plausibility(straight_drive(lambda t: true_speed(t) / 8), T_BASE_LIDAR, *doppler())
    assert rep["verdict"] == "fail" and len(rep["reasons"]) == 2
    # 1/8 m/s is below the 0.3 m/s moving threshold: every moving frame is stopped odometry
    assert rep["stopped_odometry_samples"] >= 0.95 * rep["moving_samples"]
    assert rep["disagreeing_fraction"] > 0.99
    assert rep["length_error"] == pytest.approx(1 / 8 - 1, abs=0.01)
    assert "moving radar frames disagree" in rep["reasons"][0]
    assert "m of odometry for" in rep["reasons"][1]


def test_stopped_odometry_frames_count_as_disagreement():
    """The odometry stalls on every other second (a kiss-icp dragged to zero motion) and
    jumps twice as fast on the others: the length is right, a speed ratio over the moving
    frames would not see the stall, the stopped frames fail it."""
    def stalling(t: np.ndarray) -> np.ndarray:
        return np.where(np.floor(t) % 2 == 0, 0.0, 2.0 * true_speed(t))

    rep = odometry_plausibility(straight_drive(stalling), T_BASE_LIDAR, *doppler())
    assert rep["verdict"] == "fail"
    assert abs(rep["length_error"]) < 0.1
    assert rep["stopped_odometry_samples"] == pytest.approx(0.5 * rep["moving_samples"], rel=0.1)
    assert rep["disagreeing_fraction"] > 0.9  # the doubled half disagrees too
    assert len(rep["reasons"]) == 1 and "with the odometry stopped" in rep["reasons"][0]


def test_a_twenty_percent_short_odometry_fails_on_its_length_alone():
    """Each frame is within the 30 % speed tolerance; the drive's length is not."""
    rep = odometry_plausibility(straight_drive(lambda t: 0.8 * true_speed(t)), T_BASE_LIDAR, *doppler())
    assert rep["verdict"] == "fail"
    assert rep["disagreeing_fraction"] < 0.1
    assert rep["length_error"] == pytest.approx(-0.2, abs=0.01)
    assert len(rep["reasons"]) == 1 and "m of Doppler travel" in rep["reasons"][0]


def test_a_standstill_or_a_dead_radar_gives_no_verdict():
    still = straight_drive(lambda t: np.zeros_like(t))
    t_r = np.arange(0.03, 29.9, 1 / 14)
    rep = odometry_plausibility(still, T_BASE_LIDAR, t_r, np.zeros(len(t_r)), np.ones(len(t_r), bool))
    assert rep["verdict"] == "insufficient" and rep["moving_samples"] == 0 and rep["samples"] == len(t_r)
    t_r, v, ok = doppler()
    ok[:] = False
    ok[:10] = True  # the radar fitted 10 frames, fewer than plausibility_min_samples (20)
    rep = odometry_plausibility(straight_drive(lambda t: true_speed(t) / 8), T_BASE_LIDAR, t_r, v, ok)
    assert rep["verdict"] == "insufficient" and rep["samples"] == 10
    v[:] = np.nan  # invalid fits are NaN in the teach
    ok[:] = True
    rep = odometry_plausibility(straight_drive(true_speed), T_BASE_LIDAR, t_r, v, ok)
    assert rep["verdict"] == "insufficient" and rep["samples"] == 0


@pytest.mark.parametrize("field, value", [
    ("plausibility_max_disagreeing_fraction", float("nan")), ("plausibility_max_disagreeing_fraction", 1.0),
    ("plausibility_max_length_error", float("inf")), ("plausibility_max_length_error", 0.0),
    ("plausibility_speed_tolerance", -0.1), ("plausibility_min_speed_mps", float("inf")),
    ("plausibility_min_samples", 0), ("plausibility", "maybe")])
def test_the_bounds_are_finite_and_ranged(field, value):
    with pytest.raises(ValidationError, match=field if field != "plausibility" else "refuse, warn"):
        TeachOdometryConfig(**{field: value})


# ----------------------------------------------------------------------------- ltr2 teach


@pytest.fixture(scope="module")
def teach_bag(tmp_path_factory) -> tuple[Path, float]:
    from ltr2_sim.record import record

    out = tmp_path_factory.mktemp("plausibility") / "teach.bag"
    summary = record("smoke", 7, out, "teach", LENGTH_M, progress=False)
    assert summary.reached_end
    return out, summary.distance_m


def teach(bag: Path, out: Path, *extra: str) -> int:
    """``ltr2 teach`` in-process with a fixed selection and no target check (no CMR)."""
    from ltr2_ros.cli import main

    return main(["teach", "--bag", str(bag), "--out", str(out), "--selection", FIXED, "--quiet",
                 "--set", "node_target_search_frames=0", "--set", "odometry.lidar_attitude.mode=off", *extra])


def shrink_kiss_icp(monkeypatch, factor: float) -> None:
    """kiss-icp's track with every position times ``factor`` (a uniformly short odometry)."""
    from ltr2_cmr import odometry

    track = odometry.KissOdometry.track

    def short(self) -> OdometryTrack:
        tr = track(self)
        T = tr.T_route_lidar.copy()
        T[:, :3, 3] *= factor
        return replace(tr, T_route_lidar=T)

    monkeypatch.setattr(odometry.KissOdometry, "track", short)


def metadata(path: Path) -> dict:
    from ltr2_gtsam.route_db import Route

    with Route.open(path, require_complete=True) as route:
        return route.metadata


@pytest.mark.integration
def test_the_wheel_odometry_passes_with_its_report_in_the_metadata(teach_bag, tmp_path, capsys):
    bag, distance = teach_bag
    assert teach(bag, tmp_path / "wheel.db", "--odometry", "topic:/odom") == 0
    assert capsys.readouterr().err == ""
    rep = metadata(tmp_path / "wheel.db")["odometry_plausibility"]
    assert rep["verdict"] == "pass" and rep["mode"] == "refuse"
    assert rep["disagreeing_fraction"] < 0.05  # measured 0.009
    assert abs(rep["length_error"]) < 0.02  # measured -0.0001 after the Doppler scale
    assert rep["doppler_length_m"] == pytest.approx(distance, rel=0.03)


@pytest.mark.integration
def test_kiss_icp_that_tracks_passes(teach_bag, tmp_path, capsys):
    """kiss-icp with the ground rings dropped (docs/teach.md: the smooth ground stalls it otherwise)."""
    bag, distance = teach_bag
    assert teach(bag, tmp_path / "kiss.db", "--odometry", "kiss-icp", "--set", "odometry.min_height_m=-0.4") == 0
    assert capsys.readouterr().err == ""
    rep = metadata(tmp_path / "kiss.db")["odometry_plausibility"]
    assert rep["verdict"] == "pass"
    assert rep["disagreeing_fraction"] < 0.2  # measured 0.10
    assert rep["odometry_length_m"] == pytest.approx(distance, rel=0.05)


@pytest.mark.integration
def test_an_eight_times_short_kiss_icp_is_refused_and_the_earlier_route_kept(teach_bag, tmp_path, capsys,
                                                                             monkeypatch, tiny_route):
    bag, _ = teach_bag
    out = tiny_route(tmp_path / "route.db")
    before = out.read_bytes()
    shrink_kiss_icp(monkeypatch, 1 / 8)
    args = ("--odometry", "kiss-icp", "--set", "odometry.min_height_m=-0.4")
    assert teach(bag, out, *args, "--overwrite") == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("ltr2: error: teach odometry (kiss-icp) disagrees with the radar's Doppler: ")
    assert "moving radar frames disagree" in lines[0] and "m of Doppler travel" in lines[0]
    assert "--set odometry.plausibility=warn" in lines[0]
    assert out.read_bytes() == before  # the earlier route, byte for byte
    fresh = tmp_path / "fresh.db"
    assert teach(bag, fresh, *args) == 1
    assert not fresh.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["route.db"]  # no partial file either


@pytest.mark.integration
def test_a_stalled_kiss_icp_is_refused(teach_bag, tmp_path, capsys):
    """kiss-icp on the simulator's smooth ground without ground removal (docs/teach.md: it stalls):
    half the drive's length, most frames stopped; nothing shrunk by the test."""
    bag, _ = teach_bag
    out = tmp_path / "stalled.db"
    assert teach(bag, out, "--odometry", "kiss-icp") == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "teach odometry (kiss-icp) disagrees with the radar's Doppler" in lines[0], lines
    assert not out.exists()


@pytest.mark.integration
def test_warn_builds_the_implausible_route_and_marks_it(teach_bag, tmp_path, caplog, monkeypatch):
    """The same refusal with ``plausibility=warn``: the route is what the teach built before
    the check (its scale correction had too few samples inside its 20 % gate and left it
    alone), with a warning and the failed report in the metadata."""
    bag, distance = teach_bag
    from ltr2_cmr import odometry

    topic = odometry.odometry_from_topic

    def short(*args, **kwargs) -> OdometryTrack:
        tr = topic(*args, **kwargs)
        T = tr.T_route_lidar.copy()
        T[:, :3, 3] /= 8
        return replace(tr, T_route_lidar=T)

    monkeypatch.setattr(odometry, "odometry_from_topic", short)
    with caplog.at_level(logging.WARNING, logger="ltr2_ros.teach"):
        assert teach(bag, tmp_path / "warned.db", "--odometry", "topic:/odom",
                     "--set", "odometry.plausibility=warn") == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "WARNING" in warnings[0] and "disagrees with the radar's Doppler" in warnings[0]
    meta = metadata(tmp_path / "warned.db")
    rep = meta["odometry_plausibility"]
    assert rep["verdict"] == "fail" and rep["mode"] == "warn"
    assert meta["odometry_scale_correction"]["status"] == "insufficient"
    assert rep["odometry_length_m"] == pytest.approx(distance / 8, rel=0.05)
    assert rep["stopped_odometry_samples"] >= 0.9 * rep["moving_samples"]


@pytest.mark.integration
def test_a_bound_out_of_range_is_one_line(teach_bag, tmp_path, capsys):
    bag, _ = teach_bag
    assert teach(bag, tmp_path / "x.db", "--set", "odometry.plausibility_max_length_error=nan") == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ltr2: error: ")
    assert "plausibility_max_length_error" in lines[0] and "finite" in lines[0]
    assert not (tmp_path / "x.db").exists()
