"""Checks at the door: every flag, ``--set`` value, node parameter and checkpoint is refused
before any work starts, with one line that names it and what is allowed.

The CLI cases run ``ltr2_ros.cli.main`` in this process (a usage error is argparse's
``SystemExit(2)``, a refused value ``ltr2: error: ...`` and exit status 2) and check that the
refusal is one stderr line without a traceback and that nothing was written; two of them run
the real ``ltr2`` entry point in a subprocess.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ltr2_cmr.registration import DEFAULT_CHECKPOINT
from ltr2_core.validate import (
    ConfigError,
    OneLineParser,
    as_bool,
    check_config,
    number,
    override,
    param_number,
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = DEFAULT_CHECKPOINT


def ltr2(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """Run the CLI in this process: (exit status, the one stderr line)."""
    from ltr2_ros.cli import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return rc, lines[0]


def refused(capsys: pytest.CaptureFixture[str], *argv: str, needles: tuple[str, ...]) -> str:
    """The CLI refused ``argv`` with exit status 2 and one line holding every needle."""
    rc, line = ltr2(capsys, *argv)
    assert rc == 2, line
    assert line.startswith("ltr2: error: "), line
    for needle in needles:
        assert needle in line, line
    return line


def nothing_in(folder: Path) -> bool:
    return not folder.exists() or not any(folder.iterdir())


@pytest.fixture(scope="module")
def bad_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Files a user may pass as a checkpoint by mistake: text, random bytes, a truncated copy of
    the shipped one, a torch file that pickles a Python object, and one without model weights."""
    import torch

    d = tmp_path_factory.mktemp("checkpoints")
    (d / "text.pt").write_text("this is not a checkpoint\n")
    (d / "garbage.pt").write_bytes(bytes(range(256)) * 8)
    (d / "truncated.pt").write_bytes(SHIPPED.read_bytes()[:4000])
    torch.save({"model": argparse.Namespace(x=1)}, d / "pickled.pt")
    torch.save({"x": torch.zeros(3)}, d / "tensors.pt")
    return {p.stem: p for p in d.iterdir()}


# ----------------------------------------------------------------------------- --selection


def test_fixed_selection_thresholds_must_be_finite_and_positive(capsys, tmp_path):
    from ltr2_ros.teach import TeachError, parse_selection

    for spec in ("fixed:nan,10", "fixed:10,nan", "fixed:inf,10", "fixed:-1,10", "fixed:1,0", "fixed:1,200"):
        with pytest.raises(TeachError, match="must be a finite number > 0"):
            parse_selection(spec)
    assert parse_selection("fixed:1.0,10") == ("fixed", 1.0, 10.0)
    bag = tmp_path / "teach.bag"
    bag.write_text("not read: the flags are refused first\n")
    out = tmp_path / "r.db"
    refused(capsys, "teach", "--bag", bag, "--out", out, "--selection", "fixed:nan,10",
            needles=("argument --selection", "'fixed:nan,10'", "DIST_M must be a finite number > 0"))
    refused(capsys, "teach", "--bag", bag, "--out", out, "--set", "selection=fixed:nan,10",
            needles=("--set selection=fixed:nan,10", "DIST_M must be a finite number > 0"))
    assert not out.exists()


# ----------------------------------------------------------------------------- --method


def test_unknown_method_is_refused_at_parse_time(capsys, tmp_path):
    bag = tmp_path / "teach.bag"
    bag.write_text("not read\n")
    refused(capsys, "teach", "--bag", bag, "--out", tmp_path / "r.db", "--method", "magic",
            needles=("argument --method", "invalid choice: 'magic'", "cmr"))
    refused(capsys, "repeat", "--route", bag, "--out", tmp_path / "rep", "--method", "magic",
            needles=("argument --method", "invalid choice: 'magic'", "lidar-gicp"))
    refused(capsys, "bench", "openloop", "--scenario", "smoke", "--methods", "icp,magic", "--out", tmp_path / "ol",
            needles=("argument --methods", "unknown method(s) magic"))
    # the config keys are checked the same way, from the file or an override
    refused(capsys, "teach", "--bag", bag, "--out", tmp_path / "r.db", "--set", "registration_method=magic",
            needles=("--set registration_method=magic", "unknown registration method 'magic'"))
    assert nothing_in(tmp_path / "rep") and nothing_in(tmp_path / "ol") and not (tmp_path / "r.db").exists()


# ----------------------------------------------------------------------------- --checkpoint


@pytest.mark.parametrize("kind, why", [("text", "not a PyTorch archive"), ("garbage", "not a PyTorch archive"),
                                       ("truncated", "truncated or damaged"), ("pickled", "Python objects"),
                                       ("tensors", "no model weights")])
def test_a_file_that_is_not_a_checkpoint_is_refused_before_any_recording(capsys, tmp_path, bad_checkpoints,
                                                                        kind, why):
    out = tmp_path / "ol"
    ck = bad_checkpoints[kind]
    line = refused(capsys, "bench", "openloop", "--scenario", "smoke", "--methods", "icp,cmr", "--checkpoint", ck,
                   "--out", out, needles=(f"--checkpoint {ck}: not a CMR checkpoint", why))
    assert "weights_only" not in line  # never the advice to unpickle an untrusted file
    assert nothing_in(out)  # no bag recorded, no result


def test_checkpoint_loader_errors_are_one_safe_line(bad_checkpoints):
    from ltr2_cmr.cmr.checkpoint import CheckpointError, check_checkpoint, load_checkpoint

    for path in bad_checkpoints.values():
        with pytest.raises(CheckpointError) as exc:
            load_checkpoint(path) if path.stem != "tensors" else check_checkpoint(path)
        msg = str(exc.value)
        assert "\n" not in msg and "weights_only" not in msg and msg.startswith(f"{path}: not a CMR checkpoint")
    summary = check_checkpoint(SHIPPED)
    assert summary["use_intensity"] is True and len(summary["config_hash"]) == 64
    with pytest.raises(CheckpointError, match="without them"):  # the no-intensity method wants the other network
        check_checkpoint(SHIPPED, use_intensity=False)


def test_teach_and_repeat_check_their_checkpoint_before_any_work(capsys, tmp_path, bad_checkpoints):
    bag = tmp_path / "teach.bag"
    bag.write_text("not read\n")
    ck = bad_checkpoints["truncated"]
    refused(capsys, "teach", "--bag", bag, "--out", tmp_path / "r.db", "--checkpoint", ck,
            needles=(f"--checkpoint {ck}: not a CMR checkpoint",))
    refused(capsys, "repeat", "--route", bag, "--out", tmp_path / "rep", "--checkpoint", ck,
            needles=(f"--checkpoint {ck}: not a CMR checkpoint",))
    refused(capsys, "bench", "openloop", "--scenario", "smoke", "--methods", "cmr-no-intensity",
            "--checkpoint-no-intensity", SHIPPED, "--out", tmp_path / "ol",
            needles=("--checkpoint-no-intensity", "needs one without them"))
    assert not (tmp_path / "r.db").exists() and nothing_in(tmp_path / "rep") and nothing_in(tmp_path / "ol")


# ----------------------------------------------------------------------------- --set


@pytest.mark.parametrize("setting, needles", [
    ("radar.fading_sigma_db=abc", ("--set radar.fading_sigma_db=abc: not a number", "allowed: a finite number >= 0")),
    ("radar.fading_sigma_db=-6", ("--set radar.fading_sigma_db=-6: must be >= 0",)),
    ("radar.fading_sigma_db=nan", ("--set radar.fading_sigma_db=nan: must be finite",)),
    ("radar.fading_sigma_db=.inf", ("--set radar.fading_sigma_db=.inf: must be finite",)),
    ("lidar.dropout_probability=2", ("--set lidar.dropout_probability=2: must be <= 1",)),
    ("lidar.min_range_m=500", ("--set lidar.min_range_m=500", "must be below max_range_m")),
    ("radar.nonsense=1", ("--set radar.nonsense=1: unknown key",)),
])
def test_sim_record_checks_the_whole_config_before_recording(capsys, tmp_path, setting, needles):
    bag = tmp_path / "x.bag"
    refused(capsys, "sim", "record", "--scenario", "smoke", "--length", "10", "--set", setting, "--out", bag,
            needles=needles)
    assert list(tmp_path.iterdir()) == []  # no bag, no meta file, no partial file


def test_set_values_of_teach_repeat_train_and_finetune(capsys, tmp_path, tiny_route):
    bag = tmp_path / "teach.bag"
    bag.write_text("not read\n")
    route = tiny_route(tmp_path / "route.db")
    refused(capsys, "teach", "--bag", bag, "--out", tmp_path / "r.db", "--set", "odometry.voxel_size_m=-0.5",
            needles=("--set odometry.voxel_size_m=-0.5: must be > 0",))
    refused(capsys, "repeat", "--route", route, "--out", tmp_path / "rep", "--set", "tracking.speed_mps=inf",
            needles=("--set tracking.speed_mps=inf: must be finite",))
    refused(capsys, "repeat", "--route", route, "--out", tmp_path / "rep", "--set",
            "registration.max_correction_m=-1", needles=("--set registration.max_correction_m=-1: must be > 0",))
    refused(capsys, "repeat", "--route", route, "--out", tmp_path / "rep", "--set",
            "place_recognition.max_dead_reckoning_m=-5",
            needles=("--set place_recognition.max_dead_reckoning_m=-5: must be > 0",))
    refused(capsys, "train", "--data", bag, "--out", tmp_path / "tr", "--set", "train.lr=nan",
            needles=("--set train.lr=nan: must be finite",))
    refused(capsys, "finetune", "--route", route, "--out", tmp_path / "ft", "--set", "train.lr=-1",
            needles=("--set train.lr=-1: must be > 0",))
    for out in ("r.db", "rep", "tr", "ft"):
        assert not (tmp_path / out).exists(), out


# ----------------------------------------------------------------------------- numeric flags


def test_numeric_flags_are_finite_and_in_range(capsys, tmp_path, tiny_route):
    route = tiny_route(tmp_path / "route.db")
    for flag, value, why in (("--torch-threads", "-2", "-2 must be >= 0"), ("--max-wall", "-1", "-1 must be > 0"),
                             ("--max-wall", "inf", "'inf' must be finite"), ("--seed", "-1", "-1 must be >= 0"),
                             ("--length", "nan", "'nan' must be finite"),
                             ("--lidar-voxel", "-0.1", "-0.1 must be >= 0")):
        refused(capsys, "repeat", "--route", route, "--out", tmp_path / "rep", flag, value,
                needles=(f"argument {flag}: {why}", "(see ltr2 repeat --help)"))
    refused(capsys, "sim", "record", "--scenario", "smoke", "--length", "1e7", "--out", tmp_path / "x.bag",
            needles=("argument --length: 1e7 must be <= 100000",))
    refused(capsys, "bench", "openloop", "--scenario", "smoke", "--prior-sigma-yaw", "nan", "--out", tmp_path / "ol",
            needles=("argument --prior-sigma-yaw", "must be finite"))
    refused(capsys, "bench", "openloop", "--scenario", "smoke", "--stride", "0", "--out", tmp_path / "ol",
            needles=("argument --stride: 0 must be >= 1",))
    refused(capsys, "train", "--data", route, "--out", tmp_path / "tr", "--epochs", "0",
            needles=("argument --epochs: 0 must be >= 1",))
    refused(capsys, "demo", "--seed", "1.5", "--out", tmp_path / "demo", needles=("argument --seed", "not an integer"))
    for out in ("rep", "x.bag", "ol", "tr", "demo"):
        assert not (tmp_path / out).exists(), out


def test_a_recording_that_cannot_fit_on_the_disk_is_refused(capsys, tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from ltr2_sim.cli import estimated_bag_bytes
    from ltr2_sim.config import load_sim_config

    cfg = load_sim_config()
    # measured: 10 m of campus-long with the LiDAR wrote 135 MB (9.7 m driven in 8.7 s)
    assert 120e6 < estimated_bag_bytes(cfg, 10.0) < 150e6
    assert estimated_bag_bytes(cfg, 10.0, lidar=False) < 0.05 * estimated_bag_bytes(cfg, 10.0)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 50 * 10**6, 50 * 10**6))
    refused(capsys, "sim", "record", "--scenario", "smoke", "--length", "50", "--out", tmp_path / "x.bag",
            needles=("--length 50: the bag would take about 0.7 GB", "0.1 GB free"))
    assert list(tmp_path.iterdir()) == []


def test_the_real_entry_point_refuses_in_one_line(tmp_path):
    """The ``ltr2`` process itself: exit status 2, one stderr line, nothing written."""
    for argv in (["sim", "record", "--scenario", "smoke", "--set", "radar.fading_sigma_db=-6"],
                 ["sim", "record", "--scenario", "smoke", "--length", "1e7"]):
        out = subprocess.run([sys.executable, "-m", "ltr2_ros.cli", *argv, "--out", str(tmp_path / "x.bag")],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- schemas


def _schema_loaders():
    from ltr2_cmr.cmr.config import CMRModelConfig
    from ltr2_cmr.cmr.train import TrainConfig
    from ltr2_cmr.doppler import DopplerConfig
    from ltr2_cmr.finetune.config import load_finetune_config
    from ltr2_cmr.preprocess import load_preprocess_config
    from ltr2_cmr.registration import load_registration_config
    from ltr2_gtsam.node_selection import NodeSelectionConfig
    from ltr2_gtsam.repeat_graph import RepeatGraphConfig
    from ltr2_gtsam.teach_graph import TeachGraphConfig
    from ltr2_ros.repeat_config import load_repeat_config
    from ltr2_ros.teach import load_teach_config
    from ltr2_ros.tracking import TrackingConfig
    from ltr2_sim.config import load_sim_config

    def model(cls):
        return lambda o: cls(**o)

    return {
        "sim": lambda o: load_sim_config(None, o),
        "teach": lambda o: load_teach_config(None, o),
        "repeat": lambda o: load_repeat_config(None, o),
        "registration": lambda o: load_registration_config(overrides=o),
        "preprocess": lambda o: load_preprocess_config(overrides=o),
        "finetune": lambda o: load_finetune_config(None, o),
        "train": model(TrainConfig), "model": model(CMRModelConfig), "doppler": model(DopplerConfig),
        "tracking": model(TrackingConfig), "node_selection": model(NodeSelectionConfig),
        "repeat_graph": model(RepeatGraphConfig), "teach_graph": model(TeachGraphConfig),
    }


#: (schema, key): a float that bounds or scales something; NaN, inf and a negative value are refused
BOUNDED = [("sim", "radar.fading_sigma_db"), ("sim", "lidar.range_noise_m"), ("sim", "base.max_linear_mps"),
           ("sim", "pilot.cruise_speed_mps"), ("sim", "physics_dt_s"),
           ("teach", "odometry.voxel_size_m"), ("teach", "odometry.max_gap_s"), ("teach", "stage1_prior.sigma_t_m"),
           ("teach", "node_selection.max_node_gap_m"), ("teach", "odometry.lidar_attitude.keyframe_spacing_m"),
           ("repeat", "max_correction_m"), ("repeat", "place_recognition.max_dead_reckoning_m"),
           ("repeat", "place_recognition.max_local_correction_m"), ("repeat", "tracking.speed_mps"),
           ("repeat", "degeneracy.voxel_m"), ("repeat", "graph.lag_s"), ("repeat", "wheel_noise.floor_m"),
           ("registration", "max_correction_m"), ("registration", "voxel_m"), ("registration", "yaw_search.sigma_m"),
           ("registration", "cmr_plane.huber_m"), ("preprocess", "max_range_m"), ("finetune", "train.lr"),
           ("finetune", "window_m"), ("train", "lr"), ("train", "augment.sigma_t_m"), ("model", "mlp_ratio"),
           ("doppler", "inlier_threshold_mps"), ("tracking", "max_linear_mps"),
           ("node_selection", "hermite_speed_mps"), ("repeat_graph", "registration_sigma_t_m"),
           ("teach_graph", "loop_sigma_trans_m")]


def _nested(key: str, value):
    """``{"a.b": v}`` as a nested mapping, for the schemas built straight from a dict."""
    out: dict = {}
    node = out
    *parents, leaf = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value
    return out


@pytest.mark.parametrize("schema, key", BOUNDED)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, -1.0])
def test_schemas_refuse_non_finite_and_negative_values(schema, key, value):
    load = _schema_loaders()[schema]
    overrides = {key: value} if schema in ("sim", "teach", "repeat", "registration", "preprocess", "finetune") \
        else _nested(key, value)
    with pytest.raises(ValueError):  # pydantic's ValidationError is a ValueError
        load(overrides)


#: documented values that mean "off", "none" or "no cap": accepted
OFF_VALUES = [("teach", "odometry.max_threads", 0), ("teach", "node_target_search_frames", 0),
              ("teach", "node_selection.max_node_gap_m", None), ("teach", "odometry.min_height_m", None),
              ("registration", "voxel_m", 0.0), ("registration", "cmr_plane.iterations", 0),
              ("registration", "yaw_search.fine_shift_m", 0.0), ("repeat", "stand_in_nodes", 0),
              ("repeat", "blind_dead_reckoning_m", 0.0), ("repeat", "place_recognition.start_window", None),
              ("repeat", "prefetch_nodes", 0), ("finetune", "train.torch_threads", 0),
              ("finetune", "train.anchor_weight", 0.0), ("sim", "radar.fading_sigma_db", 0.0),
              ("sim", "lidar.range_noise_m", 0.0), ("sim", "radar.doppler_sign", -1.0),
              ("sim", "base.yaw_slip_fraction", -0.02)]


@pytest.mark.parametrize("schema, key, value", OFF_VALUES)
def test_schemas_accept_the_documented_off_values(schema, key, value):
    cfg = _schema_loaders()[schema]({key: value})
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    assert node == value


def test_config_files_shipped_with_the_repository_still_load():
    from ltr2_cmr.cmr.config import load_cmr_config

    loaders = _schema_loaders()
    for schema in ("sim", "teach", "repeat", "registration", "preprocess", "finetune"):
        loaders[schema]({})
    for path in sorted((REPO / "config" / "cmr").glob("*.yaml")):
        load_cmr_config(path)


# ----------------------------------------------------------------------------- the helpers


def test_check_config_blames_the_override_and_says_what_is_allowed():
    from ltr2_sim.config import SimConfig, load_sim_config

    def load(o):
        return load_sim_config(None, o)

    with pytest.raises(ConfigError) as exc:
        check_config(load, [override("radar.points_budget=1.5")], model=SimConfig)
    assert str(exc.value) == "--set radar.points_budget=1.5: not an integer (allowed: an integer >= 1)"
    with pytest.raises(ConfigError, match=r"^--set radar=3: a section of settings"):
        check_config(load, [override("radar=3")], model=SimConfig)
    with pytest.raises(ConfigError, match=r"^--set lidar.layout=XYZ: must be 'XYZIRT' or 'XYZI'$"):
        check_config(load, [override("lidar.layout=XYZ")], model=SimConfig)
    assert check_config(load, [override("radar.fading_sigma_db=6")], model=SimConfig).radar.fading_sigma_db == 6.0


def test_number_param_number_and_as_bool():
    t = number(int, ge=1, off=0, off_means="all cores")
    assert t("0") == 0 and t("4") == 4
    for text, why in (("-1", "(0 means all cores)"), ("1.5", "not an integer"), ("x", "not an integer")):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            t(text)
    assert param_number("~n", "3", int, ge=1) == 3 and param_number("~s", 2, gt=0.0) == 2.0
    for value in (True, None, "abc", math.nan, math.inf, 0.0, 1.5):
        with pytest.raises(ValueError, match=r"^~s "):
            param_number("~s", value, int, gt=0.0)
    assert as_bool("on") is True and as_bool(0) is False and as_bool(" False ") is False
    for value in ("maybe", 2, 0.5, None):
        with pytest.raises(ValueError, match="~flag must be true or false"):
            as_bool(value, "~flag")


def test_one_line_parser_prints_no_usage_block(capsys):
    p = OneLineParser(prog="tool sub")
    p.add_argument("--n", type=number(int, ge=1), required=True)
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["--n", "0"])
    assert exc.value.code == 2
    assert capsys.readouterr().err == "tool: error: argument --n: 0 must be >= 1 (see tool sub --help)\n"


# ----------------------------------------------------------------------------- node parameters


def test_teach_node_parameters_are_named_when_refused(bad_checkpoints):
    from ltr2_ros.teach_node import TeachNodeParams, checked_teach_config

    base = {"route": "/tmp/r.db", "bag": "/tmp/t.bag"}
    for kw, why in (({"idle_finish_s": "nan"}, "~idle_finish_s must be finite"),
                    ({"startup_timeout_s": math.inf}, "~startup_timeout_s must be finite"),
                    ({"stop_timeout_s": -1}, "~stop_timeout_s must be > 0"),
                    ({"min_frames": "many"}, "~min_frames must be an integer"),
                    ({"overwrite": "maybe"}, "~overwrite must be true or false")):
        with pytest.raises(ValueError, match=why):
            TeachNodeParams(**base, **kw)
    p = TeachNodeParams(**base, idle_finish_s="2.5", overwrite="true")  # launch arguments arrive as text
    assert p.idle_finish_s == 2.5 and p.overwrite is True
    for kw, why in (({"selection": "fixed:nan,10"}, "~selection fixed:nan,10"),
                    ({"odometry": "wheels"}, "~odometry wheels"),
                    ({"overrides": {"odometry.voxel_size_m": -0.5}}, "~overrides odometry.voxel_size_m=-0.5"),
                    ({"checkpoint": str(bad_checkpoints["garbage"])}, "~checkpoint .*: not a CMR checkpoint")):
        with pytest.raises(ValueError, match=why):
            checked_teach_config(TeachNodeParams(**base, **kw))
    assert checked_teach_config(TeachNodeParams(**base, selection="fixed:1,10")).selection == "fixed:1,10"


def test_cmr_server_and_finetune_node_parameters_are_named_when_refused(bad_checkpoints):
    from ltr2_ros.cmr_server_node import CmrServerParams
    from ltr2_ros.finetune_node import FinetuneNodeParams

    for kw, why in (({"method": "magic"}, "~method must be one of"), ({"device": "gpu"}, "~device"),
                    ({"torch_threads": -2}, "~torch_threads must be >= 0"),
                    ({"wait_for_route_s": "nan"}, "~wait_for_route_s must be finite"),
                    ({"cache_nodes": -3}, r"~cache_nodes must be >= 1 \(0 means repeat.target_cache_nodes\)"),
                    ({"prefetch_nodes": 1.5}, "~prefetch_nodes must be an integer")):
        with pytest.raises(ValueError, match=why):
            CmrServerParams(**kw)
    ok = CmrServerParams(cache_nodes=0, prefetch_nodes=-1, torch_threads=0)  # the documented defaults
    assert (ok.cache_nodes, ok.prefetch_nodes, ok.torch_threads) == (0, -1, 0)
    with pytest.raises(ValueError, match="~checkpoint .*truncated"):
        CmrServerParams(checkpoint=str(bad_checkpoints["truncated"])).check_checkpoint()
    for kw, why in (({"wait_for_route_s": math.inf}, "~wait_for_route_s must be finite"),
                    ({"epochs": "two"}, "~epochs must be an integer"), ({"force": "perhaps"}, "~force")):
        with pytest.raises(ValueError, match=why):
            FinetuneNodeParams(route="/r.db", **kw)


def test_sim_node_parameters_are_named_when_refused():
    """The simulator node's numbers and booleans are checked at start, each refusal naming its parameter."""
    pytest.importorskip("rospy")
    from ltr2_sim.sim_node import SimNodeParams

    assert SimNodeParams(seed="3", rate="2", length_m=0.0).length_m is None  # 0: the scenario's own length
    cases = (({"rate": "abc"}, "~rate must be a number"), ({"clock_hz": float("inf")}, "~clock_hz must be finite"),
             ({"seed": -1}, "~seed must be >= 0"), ({"lockstep_timeout_s": 0}, "~lockstep_timeout_s must be > 0"),
             ({"length_m": float("nan")}, "~length must be finite"))
    for kw, needle in cases:
        with pytest.raises(ValueError, match=needle):
            SimNodeParams(**kw)
