"""Outputs appear whole or not at all and never replace a file by accident.

Routes (``ltr2 teach``), simulated bags with their meta files (``ltr2 sim record``), training
runs (``ltr2 train``), the repeat's teach ground-truth cache and the node benchmark's bag reuse.
The commands run in subprocesses where exit statuses, signals and stderr matter. One 10 m
teach bag (smoke, seed 7) is recorded for the module; teaches use ground-truth odometry,
fixed selection and no node check, a second or two each.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from cli_assert import one_line_error

from ltr2_core.atomic import partial_path

LTR2 = [sys.executable, "-m", "ltr2_ros.cli"]
SEED, LENGTH_M = 7, 10.0
#: what keeps a teach on the tiny bag to a second or two
TEACH_FAST = ("--odometry", "topic:/ground_truth/odom", "--quiet", "--set", "node_target_search_frames=0",
              "--set", "odometry.lidar_attitude.mode=off")


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*LTR2, *args], capture_output=True, text=True, timeout=timeout)




def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def bag_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("atomic_bags")


@pytest.fixture(scope="module")
def teach_bag(bag_dir) -> Path:
    """The teach bag, named as ``ltr2 bench nodes`` names a smoke seed-7 10 m teach."""
    from ltr2_sim.record import record

    out = bag_dir / f"smoke_s{SEED}_l{LENGTH_M:g}_teach.bag"
    assert record("smoke", SEED, out, "teach", LENGTH_M, progress=False).reached_end
    return out


@pytest.fixture(scope="module")
def good_route(teach_bag, tmp_path_factory) -> tuple[Path, int, str]:
    """A complete route built by ``ltr2 teach`` (node every metre): path, node count, SHA-256."""
    from ltr2_gtsam.route_db import Route

    out = tmp_path_factory.mktemp("atomic_route") / "route.db"
    proc = run("teach", "--bag", str(teach_bag), "--out", str(out), "--selection", "fixed:1.0,10", *TEACH_FAST)
    assert proc.returncode == 0, proc.stderr
    with Route.open(out, require_complete=True) as route:
        nodes = len(route.node_ids)
    assert nodes >= 8
    return out, nodes, sha(out)


def _copy_route(good_route, tmp_path: Path) -> Path:
    src, _, digest = good_route
    dst = tmp_path / "route.db"
    dst.write_bytes(src.read_bytes())
    assert sha(dst) == digest
    return dst


# ----------------------------------------------------------------------------- routes


_TEACH_KILLED_AT_NODE = textwrap.dedent("""
    import os, signal, sys
    from ltr2_gtsam import route_db
    from ltr2_ros import cli

    real_add_node = route_db.RouteWriter.add_node
    written = [0]

    def add_node(self, *args, **kwargs):
        real_add_node(self, *args, **kwargs)
        written[0] += 1
        if written[0] == 3:  # three nodes committed, the rest still to come
            os.kill(os.getpid(), getattr(signal, sys.argv[1]))

    route_db.RouteWriter.add_node = add_node
    sys.exit(cli.main(sys.argv[2:]))
""")


@pytest.mark.integration
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGINT"])
def test_teach_overwrite_killed_while_writing_nodes_keeps_the_earlier_route(good_route, teach_bag, tmp_path, sig):
    from ltr2_gtsam.route_db import Route

    route = _copy_route(good_route, tmp_path)
    _, nodes, digest = good_route
    killed = subprocess.run([sys.executable, "-c", _TEACH_KILLED_AT_NODE, sig, "teach", "--bag", str(teach_bag),
                             "--out", str(route), "--selection", "fixed:0.5,5", "--overwrite", *TEACH_FAST],
                            capture_output=True, text=True, timeout=300)
    if sig == "SIGKILL":
        assert killed.returncode == -signal.SIGKILL, killed.stderr
    else:
        assert killed.returncode == 130, killed.stderr
        assert killed.stderr.strip().splitlines()[-1] == "ltr2: interrupted"
    assert sha(route) == digest  # the earlier route, byte for byte
    with Route.open(route, require_complete=True) as r:
        assert len(r.node_ids) == nodes
    with Route.open(partial_path(route)) as partial:  # what the killed teach wrote, readable
        assert partial.complete is False and len(partial.node_ids) == 3

    rebuilt = run("teach", "--bag", str(teach_bag), "--out", str(route), "--selection", "fixed:0.5,5",
                  "--overwrite", *TEACH_FAST)
    assert rebuilt.returncode == 0, rebuilt.stderr
    with Route.open(route, require_complete=True) as r:
        assert len(r.node_ids) > nodes  # a node every half metre: the new route replaced the old one
    assert not partial_path(route).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["route.db"]  # no -wal, -shm or staging left


@pytest.mark.integration
def test_teach_refuses_its_out_before_reading_the_bag(good_route, tmp_path):
    """The --out checks come first: a bag that is not one would fail later, when read."""
    route = _copy_route(good_route, tmp_path)
    not_a_bag = tmp_path / "notes.bag"
    not_a_bag.write_text("this is not a bag\n")

    def teach(out: Path, *extra: str) -> subprocess.CompletedProcess:
        return run("teach", "--bag", str(not_a_bag), "--out", str(out), "--selection", "fixed:1.0,10", *TEACH_FAST,
                   *extra, timeout=120)

    start = time.perf_counter()
    line = one_line_error(teach(route), str(route), "already exists", "--overwrite")
    assert "overwrite=True" not in line
    one_line_error(teach(tmp_path), "is a folder")
    one_line_error(teach(not_a_bag / "route.db"), "is not a folder")
    one_line_error(teach(not_a_bag, "--overwrite"), "not an LTR2 route", "refusing")
    assert time.perf_counter() - start < 60  # four interpreter starts, no work
    assert sha(route) == good_route[2]
    assert not_a_bag.read_text() == "this is not a bag\n"
    one_line_error(teach(tmp_path / "new.db"), "cannot read bag")  # the same bag, a free --out: read now
    assert not (tmp_path / "new.db").exists()


def test_route_writer_leaves_the_destination_alone_until_finalize(tmp_path, tiny_route):
    from ltr2_gtsam.route_db import Route, RouteError, RouteWriter

    path = tiny_route(tmp_path / "r.db")
    before = sha(path)
    w = RouteWriter.create(path, {"source_bag": "other.bag"}, overwrite=True)
    assert w.path == partial_path(path) and w.target == path
    w.add_node(0, 0, 0.0, np.eye(4), None, "start")
    assert sha(path) == before  # the earlier route is not touched while the new one is written
    w.close()
    assert sha(path) == before
    with Route.open(w.path) as partial:
        assert not partial.complete and list(partial.node_ids) == [0]

    with RouteWriter.create(path, {"source_bag": "other.bag"}, overwrite=True) as w:
        w.add_node(0, 0, 0.0, np.eye(4), None, "start")
        w.finalize({})
        assert w.path == path
        w.add_sample("pair", b"xyz")  # the writer goes on writing at the destination
    with Route.open(path, require_complete=True) as route:
        assert route.metadata["source_bag"] == "other.bag" and len(route.samples()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.db"]

    # a file that appeared at the destination while the route was written is not replaced
    late = tmp_path / "late.db"
    with RouteWriter.create(late, {}) as w:
        late.write_text("written by someone else\n")
        with pytest.raises(RouteError, match="already exists.*stays at"):
            w.finalize({})
    assert late.read_text() == "written by someone else\n"
    with Route.open(partial_path(late), require_complete=True):
        pass


# ----------------------------------------------------------------------------- bags


@pytest.mark.integration
def test_sim_record_refuses_an_existing_out(good_route, tmp_path):
    route = _copy_route(good_route, tmp_path)
    rec = ("sim", "record", "--scenario", "smoke", "--length", "10", "--no-lidar", "--quiet", "--out")
    one_line_error(run(*rec, str(route), timeout=120), str(route), "already exists", "--overwrite")
    one_line_error(run(*rec, str(route), "--overwrite", timeout=120), "SQLite", "refusing to replace it")
    assert sha(route) == good_route[2]
    assert not (tmp_path / "route.db.meta.json").exists()
    one_line_error(run(*rec, str(tmp_path), timeout=120), "is a directory")

    from ltr2_sim.record import recorded_bag_problem

    bag = tmp_path / "r.bag"
    first = run(*rec, str(bag), timeout=120)
    assert first.returncode == 0, first.stderr
    assert recorded_bag_problem(bag, {"scenario": "smoke", "phase": "teach", "lidar": False}) is None
    before = sha(bag), sha(bag.with_name("r.bag.meta.json"))
    one_line_error(run(*rec, str(bag), "--seed", "3", timeout=120), "already exists", "--overwrite")
    assert (sha(bag), sha(bag.with_name("r.bag.meta.json"))) == before
    again = run(*rec, str(bag), "--seed", "3", "--overwrite", timeout=120)
    assert again.returncode == 0, again.stderr
    assert recorded_bag_problem(bag, {"seed": 3}) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.bag", "r.bag.meta.json", "route.db"]


@pytest.mark.integration
def test_sim_record_interrupted_keeps_the_earlier_bag(tmp_path):
    from ltr2_cmr import bagio

    bag = tmp_path / "r.bag"
    meta = bag.with_name("r.bag.meta.json")
    rec = ["sim", "record", "--scenario", "smoke", "--no-lidar", "--quiet", "--out", str(bag)]
    assert run(*rec, "--length", "10", timeout=120).returncode == 0
    before = sha(bag), sha(meta)
    proc = subprocess.Popen([*LTR2, *rec, "--length", "100", "--overwrite"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    tmp = partial_path(bag)
    deadline = time.time() + 120
    while not (tmp.exists() and tmp.stat().st_size > 2e6):  # a few chunks of the new drive on disk
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline, "the recording wrote nothing within 120 s"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and tmp.name in lines[0], err
    assert (sha(bag), sha(meta)) == before  # the earlier recording, bag and meta, as it was
    with bagio.Bag(tmp) as b:  # the interrupted one: closed, indexed, readable under its temporary name
        assert b.index()["/radar_enhanced_pcl"].count > 0
    partial_meta = json.loads(tmp.with_name(tmp.name + ".meta.json").read_text())
    assert partial_meta["complete"] is False and partial_meta["interrupted"] is True


@pytest.mark.integration
def test_bag_writer_publishes_only_a_finished_bag(tmp_path, good_route):
    from ltr2_core.atomic import OutputError
    from ltr2_sim.bagwriter import SimBagWriter
    from ltr2_sim.types import Extrinsics, OdomSample

    def odom(t: float) -> OdomSample:
        return OdomSample(t, np.eye(4), np.zeros(3), np.zeros(3))

    bag = tmp_path / "x.bag"
    with SimBagWriter(bag, Extrinsics(np.eye(4), np.eye(4)), atomic=True) as w:
        w.write(odom(0.1))
        assert w.path == partial_path(bag) and not bag.exists()
    assert bag.exists() and not partial_path(bag).exists() and w.path == bag
    before = sha(bag)
    with pytest.raises(RuntimeError, match="boom"), SimBagWriter(bag, Extrinsics(np.eye(4), np.eye(4)),
                                                                 overwrite=True, atomic=True) as w:
        w.write(odom(0.2))
        raise RuntimeError("boom")
    assert sha(bag) == before and partial_path(bag).stat().st_size > 0  # the failed one kept aside
    route = _copy_route(good_route, tmp_path)
    for atomic in (False, True):
        with pytest.raises(OutputError, match="SQLite.*refusing to replace it"):
            SimBagWriter(route, Extrinsics(np.eye(4), np.eye(4)), overwrite=True, atomic=atomic)
    assert sha(route) == good_route[2]


@pytest.mark.integration
def test_bench_nodes_reuses_only_complete_bags(teach_bag, bag_dir, tmp_path, monkeypatch):
    import ltr2_sim.record as record_module
    from ltr2_ros.bench_nodes import NodeBenchConfig, _bags

    repeat = tmp_path / f"smoke_s{SEED}_l{LENGTH_M:g}_repeat.bag"
    assert record_module.record("smoke", SEED, repeat, "repeat", LENGTH_M, progress=False, lidar=False).reached_end
    for name in (teach_bag.name, teach_bag.name + ".meta.json"):  # the module's teach bag, shared read-only
        (tmp_path / name).symlink_to(bag_dir / name)
    calls: list[tuple[Path, str, bool]] = []
    monkeypatch.setattr(record_module, "record",
                        lambda scenario, seed, out, phase, *a, **kw: calls.append((out, phase, kw["overwrite"])))
    cfg = NodeBenchConfig(scenario="smoke", seed=SEED, length_m=LENGTH_M)
    meta_file = repeat.with_name(repeat.name + ".meta.json")
    meta = json.loads(meta_file.read_text())
    pristine = repeat.read_bytes()

    assert _bags(cfg, tmp_path, progress=False) == {"teach": tmp_path / teach_bag.name, "repeat": repeat}
    assert calls == []  # both complete: reused

    def rerecorded() -> bool:
        calls.clear()
        _bags(cfg, tmp_path, progress=False)
        assert all(c == (repeat, "repeat", True) for c in calls), calls
        return len(calls) == 1

    # what an interrupted recording left before: a closed bag and a meta file saying so
    meta_file.write_text(json.dumps({k: v for k, v in meta.items() if k not in ("complete", "bag_sha256")}
                                    | {"interrupted": True}))
    assert rerecorded()
    meta_file.write_text(json.dumps(meta))
    repeat.write_bytes(pristine[: len(pristine) // 2])  # a bag cut short under a complete meta
    assert rerecorded()
    flipped = bytearray(pristine)
    flipped[len(flipped) // 2] ^= 0xFF  # same size, other bytes
    repeat.write_bytes(bytes(flipped))
    assert rerecorded()
    repeat.write_bytes(pristine)
    meta_file.write_text(json.dumps(meta | {"seed": SEED + 1}))  # another recording's
    assert rerecorded()
    meta_file.unlink()
    assert rerecorded()
    meta_file.write_text(json.dumps(meta))
    assert not rerecorded()


# ----------------------------------------------------------------------------- training


def _train_cli(argv: list[str]) -> int:
    from ltr2_ros.cli_train import add_train_parser

    parser = argparse.ArgumentParser(prog="ltr2")
    add_train_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_train_refuses_the_out_of_an_existing_run_before_loading_data(tmp_path):
    from ltr2_ros.cli_tools import ToolError

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    files = {"last.pt": b"last weights", "best.pt": b"best weights", "history.json": b"[]\n",
             "config.json": b"{}\n"}
    for name, data in files.items():
        (run_dir / name).write_bytes(data)
    no_bags = tmp_path / "no_bags"  # data is read after the checks, and would fail: no bag in it
    no_bags.mkdir()
    config = str(Path(__file__).resolve().parents[1] / "config" / "cmr" / "small.yaml")

    def refused(out: Path, *extra: str) -> str:
        with pytest.raises(ToolError) as exc:
            _train_cli(["train", "--config", config, "--data", str(no_bags), "--out", str(out), "--quiet", *extra])
        assert "\n" not in str(exc.value)
        return str(exc.value)

    msg = refused(run_dir)
    assert "already holds a training run" in msg and "--resume" in msg and "--overwrite" in msg
    assert "last.pt" in msg
    assert "give one of them" in refused(run_dir, "--resume", "--overwrite")
    assert "exists and is not a folder" in refused(run_dir / "last.pt")
    assert "is not a folder" in refused(run_dir / "last.pt" / "sub")
    # --overwrite passes the door; the run then fails on its data, and nothing was lost
    assert "no .bag file" in refused(run_dir, "--overwrite")
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.name != "train.log"} == files


# ----------------------------------------------------------------------------- the teach truth cache


@pytest.mark.integration
def test_teach_ground_truth_cache_follows_the_route(tmp_path):
    from ltr2_cmr import bagio
    from ltr2_gtsam.route_db import Route, RouteWriter
    from ltr2_ros.closed_loop import ClosedLoopError, teach_ground_truth
    from ltr2_sim.record import record

    bags = [tmp_path / f"teach_{seed}.bag" for seed in (1, 2)]
    for seed, bag in zip((1, 2), bags, strict=True):
        record("smoke", seed, bag, "teach", LENGTH_M, progress=False, lidar=False)
    truth = [bagio.read_odometry(bag, "/ground_truth/odom")[:2] for bag in bags]
    assert len(truth[0][0]) != len(truth[1][0]) or not np.allclose(truth[0][1], truth[1][1])

    route = tmp_path / "route.db"
    builds = [0]

    def teach(bag: Path) -> None:
        """A route from ``bag``; each build differs (as two builds a second apart would)."""
        builds[0] += 1
        with RouteWriter.create(route, {"source_bag": str(bag), "build": builds[0]}, overwrite=True) as w:
            w.add_node(0, 0, 0.0, np.eye(4), None, "start")
            w.finalize({})

    cache = route.with_name("route.db.teach_gt.npz")
    teach(bags[0])
    t, T = teach_ground_truth(route, bags[0])
    assert np.array_equal(t, truth[0][0]) and np.array_equal(T, truth[0][1]) and cache.is_file()

    teach(bags[1])  # rebuilt from another drive: the cache is the old drive's
    t, T = teach_ground_truth(route, bags[1])
    assert np.array_equal(t, truth[1][0]) and np.array_equal(T, truth[1][1])
    with Route.open(route) as r, np.load(cache) as d:
        assert str(d["route_digest"]) == r.content_digest

    bags[1].rename(tmp_path / "gone.bag")  # unchanged route: the cache stands in for its bag
    t, T = teach_ground_truth(route, bags[1])
    assert np.array_equal(T, truth[1][1])
    teach(bags[1])  # a rebuild (a new digest) without its bag cannot use the cache
    with pytest.raises(ClosedLoopError, match="holds another build of the route"):
        teach_ground_truth(route, bags[1])

    # a cache from before digests were recorded is not trusted either
    teach(bags[0])
    with open(cache, "wb") as f:
        np.savez_compressed(f, stamps=truth[1][0], T_world_base=truth[1][1])
    t, T = teach_ground_truth(route, bags[0])
    assert np.array_equal(T, truth[0][1])
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
