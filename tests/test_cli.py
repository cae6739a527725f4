"""The ``ltr2`` command line: help, listings, one-line errors, interrupted recordings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ltr2_core.atomic import partial_path
from ltr2_sim.scenarios import SCENARIOS

LTR2 = [sys.executable, "-m", "ltr2_ros.cli"]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*LTR2, *args], capture_output=True, text=True, timeout=timeout)


def test_help_explains_the_subcommands():
    out = run("--help")
    assert out.returncode == 0
    for word in ("sim scenarios", "sim record", "demo"):
        assert word in out.stdout
    rec = run("sim", "record", "--help")
    assert rec.returncode == 0 and "--scenario" in rec.stdout and "--phase" in rec.stdout


def test_scenarios_lists_one_line_each():
    out = run("sim", "scenarios")
    assert out.returncode == 0
    lines = out.stdout.strip().splitlines()
    assert len(lines) == len(SCENARIOS) == 11
    for line, name in zip(lines, SCENARIOS, strict=True):
        assert line.split()[0] == name


def _one_line_error(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("ltr2: error:")
    for needle in needles:
        assert needle in lines[0]


def test_unknown_scenario_is_one_line(tmp_path):
    _one_line_error(run("sim", "record", "--scenario", "moon", "--out", str(tmp_path / "x.bag")),
                    "unknown scenario 'moon'")


def test_negative_length_is_one_line(tmp_path):
    _one_line_error(run("sim", "record", "--scenario", "smoke", "--length", "-5", "--out",
                        str(tmp_path / "x.bag")), "argument --length: -5 must be >=")


def test_unwritable_output_is_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    _one_line_error(run("sim", "record", "--scenario", "smoke", "--out", str(blocker / "x.bag")),
                    "cannot write")
    _one_line_error(run("sim", "record", "--scenario", "smoke", "--out", "/proc/ltr2/x.bag"), "cannot write")


def test_bad_override_is_one_line(tmp_path):
    _one_line_error(run("sim", "record", "--scenario", "smoke", "--set", "radar.nonsense=1",
                        "--out", str(tmp_path / "x.bag")), "unknown config key")


def _start_recording(bag: Path) -> subprocess.Popen:
    """Start a long recording to ``bag``; returns once its staging file holds a few chunks."""
    staged = partial_path(bag)
    proc = subprocess.Popen([*LTR2, "sim", "record", "--scenario", "smoke", "--length", "100", "--quiet",
                             "--out", str(bag)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline:  # wait until a few chunks have reached the disk
        if staged.exists() and staged.stat().st_size > 20e6:
            return proc
        if proc.poll() is not None:
            raise AssertionError(f"recording ended early: {proc.stderr.read()}")
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("recording wrote nothing within 120 s")


@pytest.mark.integration
def test_sigint_closes_the_bag_cleanly(tmp_path):
    """Ctrl-C closes the bag with its index under its staging name; the destination stays free."""
    rosbag = pytest.importorskip("rosbag")
    bag = tmp_path / "int.bag"
    proc = _start_recording(bag)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "interrupted" in err and len(err.strip().splitlines()) == 1
    assert not bag.exists()
    staged = partial_path(bag)
    with rosbag.Bag(str(staged)) as b:  # indexed: opens without reindex
        assert b.get_message_count("/rslidar_points") > 0
        assert b.get_message_count("/radar_enhanced_pcl") > 0
    meta = json.loads(staged.with_name(staged.name + ".meta.json").read_text())
    assert meta["interrupted"] is True and meta["complete"] is False


@pytest.mark.integration
def test_sigkill_leaves_a_bag_rosbag_reindex_repairs(tmp_path):
    rosbag = pytest.importorskip("rosbag")
    bag = tmp_path / "kill.bag"
    proc = _start_recording(bag)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    assert not bag.exists()
    staged = partial_path(bag)
    with pytest.raises(rosbag.ROSBagUnindexedException):
        rosbag.Bag(str(staged))
    (tmp_path / "fixed").mkdir()
    fix = subprocess.run(["rosbag", "reindex", "--output-dir", str(tmp_path / "fixed"), str(staged)],
                         capture_output=True, text=True, timeout=120)
    assert fix.returncode == 0, fix.stderr
    with rosbag.Bag(str(tmp_path / "fixed" / staged.name)) as b:
        assert b.get_message_count("/rslidar_points") > 0
        assert b.get_message_count("/ground_truth/odom") > 0
