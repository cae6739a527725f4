"""``ltr2 teach`` and ``ltr2 route info|export`` on a tiny simulated teach bag (no ROS master).

The CLI runs in a subprocess, as in tests/test_cli.py, so exit statuses and stderr are the
real ones. One 10 m teach drive (smoke, seed 7) is recorded once for the module; the fixed
selection route with ground-truth odometry is built once and inspected by several tests;
the adaptive run (stage 1 with the shipped CMR) is the slow one.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from cli_assert import one_line_error

LTR2 = [sys.executable, "-m", "ltr2_ros.cli"]
LIDAR = "/rslidar_points"
FIXED = "fixed:1.0,10"
GT_ODOM = "topic:/ground_truth/odom"
LENGTH_M = 10.0


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*LTR2, *args], capture_output=True, text=True, timeout=timeout)




@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> tuple[Path, object]:
    from ltr2_sim.record import record

    out = tmp_path_factory.mktemp("teach_cli") / "tiny_teach.bag"
    summary = record("smoke", 7, out, "teach", LENGTH_M, progress=False)
    assert summary.reached_end
    return out, summary


@pytest.fixture(scope="module")
def fixed_route(tiny_bag, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    bag, _ = tiny_bag
    out = tmp_path_factory.mktemp("fixed") / "fixed.db"
    proc = run("teach", "--bag", str(bag), "--out", str(out), "--selection", FIXED, "--odometry", GT_ODOM, "--quiet")
    assert proc.returncode == 0, proc.stderr
    return out, proc


def _lidar_frames(summary) -> int:
    return int(summary.counts[LIDAR])


# ----------------------------------------------------------------------------- teach, fixed


@pytest.mark.integration
def test_teach_fixed_selection_writes_a_complete_route(tiny_bag, fixed_route):
    from ltr2_gtsam.route_db import Route

    bag, summary = tiny_bag
    route_path, proc = fixed_route
    assert "complete      True" in proc.stdout
    assert proc.stderr == ""  # --quiet: no progress bars, no log lines
    n = _lidar_frames(summary)
    with Route.open(route_path, require_complete=True) as route:
        info = route.info()
        meta = route.metadata
        frames = route.frame_indices.copy()
        scans = [route.scan(int(i)) for i in route.node_ids]
        edges = route.edges
    # one node per metre (or 10 deg) along ~10 m, the first and the last frame always
    assert 5 <= info["nodes"] <= 20, info
    assert len(edges) == info["nodes"] - 1
    assert frames[0] == 0 and frames[-1] == n - 1
    assert np.all(np.diff(frames) > 0)
    assert info["odometry_samples"] == n
    # ground-truth odometry: the LiDAR's path is the drive (the sensor sits near the base centre)
    assert info["odometry_length_m"] == pytest.approx(summary.distance_m, rel=0.1)
    assert info["length_m"] == pytest.approx(summary.distance_m, rel=0.15)
    assert meta["source_bag"] == str(bag.resolve())
    assert meta["selection_method"] == FIXED
    assert meta["odometry_source"] == GT_ODOM
    assert meta["registration_method"] is None  # fixed selection registers nothing
    assert meta["parameters"]["teach"]["selection"] == FIXED
    assert all(s is not None and s.n_points > 1000 for s in scans)


@pytest.mark.integration
def test_route_info_text(tiny_bag, fixed_route):
    route_path, _ = fixed_route
    out = run("route", "info", str(route_path))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert text.splitlines()[0] == f"route {route_path}"
    assert "complete      True" in text
    assert f"selection     {FIXED}" in text
    assert f"odometry      {GT_ODOM}" in text
    assert "MB/km" in text and "built in" in text
    assert "stage 1" not in text  # only adaptive routes have stages


@pytest.mark.integration
def test_route_info_json(tiny_bag, fixed_route):
    from ltr2_gtsam.route_db import Route

    _, summary = tiny_bag
    route_path, _ = fixed_route
    out = run("route", "info", "--json", str(route_path))
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    with Route.open(route_path) as route:
        nodes = len(route.node_ids)
    assert info["complete"] is True
    assert info["nodes"] == nodes and info["edges"] == nodes - 1
    assert info["odometry_samples"] == _lidar_frames(summary)
    assert info["selection"] == FIXED
    assert info["odometry_source"] == GT_ODOM
    # the node target check ran (the shipped CMR) and found every node usable
    assert info["selection_report"] == {"selection": FIXED, "nodes": nodes, "unusable_nodes": []}
    assert info["storage_mb"] > 0 and info["length_m"] > 0
    assert {"schema_version", "created_utc", "metadata_keys", "mb_per_km"} <= set(info)


@pytest.mark.integration
def test_teach_wheel_odometry_is_rescaled_to_the_doppler(tiny_bag, tmp_path):
    """The simulated Scout's wheels slip 1 % (ltr2_sim robot.linear_slip_fraction): its
    odometry is 1 % long, and the teach radar's Doppler brings the route back to the
    ground truth's length; with the correction off the route keeps the slip."""
    def teach(name: str, *extra: str) -> dict:
        path = tmp_path / name
        proc = run("teach", "--bag", str(tiny_bag[0]), "--out", str(path), "--selection", FIXED, "--odometry",
                   "topic:/odom", "--set", "odometry.doppler_scale_min_samples=50", *extra, "--quiet")
        assert proc.returncode == 0, proc.stderr
        out = run("route", "info", "--json", str(path))
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    truth = teach("gt.db", "--odometry", GT_ODOM, "--set", "odometry.doppler_scale=false")["odometry_length_m"]
    raw = teach("raw.db", "--set", "odometry.doppler_scale=false")
    scaled = teach("scaled.db")
    assert raw["odometry_scale_correction"] is None
    assert raw["odometry_length_m"] == pytest.approx(1.01 * truth, rel=2e-3)  # the slip
    sc = scaled["odometry_scale_correction"]
    assert sc["status"] == "applied" and sc["samples"] >= 50
    assert sc["global_scale"] == pytest.approx(0.99, abs=3e-3)
    assert scaled["odometry_length_m"] == pytest.approx(truth, rel=3e-3)
    text = run("route", "info", str(tmp_path / "scaled.db")).stdout
    assert "Doppler scale 0.99" in text


@pytest.mark.integration
def test_route_export_g2o_and_png(fixed_route, tmp_path):
    route_path, _ = fixed_route
    g2o, png = tmp_path / "out" / "route.g2o", tmp_path / "route.png"
    out = run("route", "export", str(route_path), "--g2o", str(g2o), "--png", str(png))
    assert out.returncode == 0, out.stderr
    info = json.loads(run("route", "info", "--json", str(route_path)).stdout)
    lines = g2o.read_text().splitlines()
    vertices = [ln for ln in lines if ln.startswith("VERTEX_SE3")]
    edges = [ln for ln in lines if ln.startswith("EDGE_SE3")]
    assert len(vertices) == info["nodes"]
    assert len(edges) == info["nodes"] - 1
    assert len(vertices[0].split()) == 2 + 7  # tag, id, x y z qx qy qz qw
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    one_line_error(run("route", "export", str(route_path)), "--g2o")


# ----------------------------------------------------------------------------- one-line errors


def _bag_without_lidar(src: Path, out: Path) -> Path:
    """A copy of the teach bag with /odom and /tf_static only."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(src) as reader, Writer(out) as writer:
        conns = [c for c in reader.connections if c.topic in ("/odom", "/tf_static")]
        new = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                           latching=c.ext.latching) for c in conns}
        for conn, t, raw in reader.messages(connections=conns):
            writer.write(new[conn.id], t, raw)
    return out


@pytest.mark.integration
def test_teach_errors_are_one_line(tiny_bag, tmp_path):
    bag, _ = tiny_bag
    route = tmp_path / "r.db"

    def teach(bag_path: Path, *extra: str) -> subprocess.CompletedProcess:
        return run("teach", "--bag", str(bag_path), "--out", str(route), "--odometry", GT_ODOM, "--quiet", *extra)

    one_line_error(teach(tmp_path / "missing.bag"), "teach bag not found", "missing.bag")
    text = tmp_path / "notes.bag"
    text.write_text("this is not a bag\n")
    one_line_error(teach(text), "cannot read bag")
    no_lidar = _bag_without_lidar(bag, tmp_path / "odom_only.bag")
    one_line_error(teach(no_lidar, "--selection", FIXED), "missing topic(s)", LIDAR)
    one_line_error(teach(bag, "--selection", "fixed:abc"), "fixed:abc", "expected fixed:DIST_M,YAW_DEG")
    one_line_error(teach(bag, "--selection", "sometimes"), "expected 'adaptive' or 'fixed:DIST_M,YAW_DEG'")
    one_line_error(teach(bag, "--set", "nonsense=1"), "unknown config key 'teach.nonsense'")
    assert not route.exists()  # no failure leaves a route behind


def test_route_info_errors_are_one_line(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    one_line_error(run("route", "info", str(text)), "not an SQLite database")
    one_line_error(run("route", "info", str(tmp_path / "none.db")), "not found")


@pytest.mark.integration
def test_route_killed_half_way_reads_as_incomplete(tiny_bag, tmp_path):
    """A build killed between transactions (SIGKILL, WAL not folded in) leaves its partial
    route readable at the staging path (complete False) and the destination free, so the
    next ``ltr2 teach`` needs no ``--overwrite``."""
    from ltr2_core.atomic import partial_path
    from ltr2_gtsam.route_db import Route, RouteError

    path = tmp_path / "half.db"
    staged = partial_path(path)
    script = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from ltr2_gtsam.route_db import RouteWriter
        w = RouteWriter.create({str(path)!r}, {{"kind": "ltr2-route", "selection_method": "fixed:1.0,10"}})
        w.set_odometry(np.array([0.0, 0.1, 0.2]), np.tile(np.eye(4), (3, 1, 1)))
        T = np.eye(4)
        w.add_node(0, 0, 0.0, T.copy(), kind="start")
        T[0, 3] = 1.0
        w.add_node(1, 2, 0.2, T)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert killed.returncode == -9, killed.stderr
    assert not path.exists()
    out = run("route", "info", str(staged))
    assert out.returncode == 0, out.stderr
    assert "complete      False" in out.stdout
    info = json.loads(run("route", "info", "--json", str(staged)).stdout)
    assert info["complete"] is False and info["nodes"] == 2 and info["odometry_samples"] == 3
    with pytest.raises(RouteError, match="incomplete"):
        Route.open(staged, require_complete=True)

    bag, _ = tiny_bag
    rebuilt = run("teach", "--bag", str(bag), "--out", str(path), "--selection", FIXED, "--odometry", GT_ODOM,
                  "--quiet")
    assert rebuilt.returncode == 0, rebuilt.stderr
    with Route.open(path, require_complete=True) as route:
        assert route.complete and len(route.node_ids) > 2
    one_line_error(run("teach", "--bag", str(bag), "--out", str(path), "--selection", FIXED, "--odometry", GT_ODOM,
                       "--quiet"), "already exists")


# ----------------------------------------------------------------------------- teach, adaptive


@pytest.mark.integration
@pytest.mark.slow
def test_teach_adaptive_selection_with_the_shipped_cmr(tiny_bag, tmp_path):
    from ltr2_cmr.registration import DEFAULT_CHECKPOINT
    from ltr2_gtsam.route_db import Route

    bag, summary = tiny_bag
    n = _lidar_frames(summary)
    route_path = tmp_path / "adaptive.db"
    # stage 1 tests every 4th LiDAR frame instead of every 2nd: half the CMR registrations
    # (~50 instead of ~100 for the ~80 frames; on a busy 2-core machine 1-3 s each)
    proc = run("teach", "--bag", str(bag), "--out", str(route_path), "--selection", "adaptive", "--odometry",
               GT_ODOM, "--set", "node_selection.stage1_stride=4", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "stage 1" in proc.stdout and "stage 2" in proc.stdout
    out = run("route", "info", "--json", str(route_path))
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    rep = info["selection_report"]
    assert rep["selection"] == "adaptive" and rep["registration_method"] == "cmr"
    for key in ("stage1_nodes", "stage2_nodes", "stage1_registrations", "stage1_failures", "stage1_s", "stage2_s"):
        assert isinstance(rep[key], int | float), (key, rep)
    assert rep["stage1_registrations"] > 0 and 0 <= rep["stage1_failures"] <= rep["stage1_registrations"]
    assert 2 <= rep["stage1_nodes"] <= rep["stage2_nodes"] == info["nodes"]
    assert {"rounds", "converged", "inserted"} <= set(rep["refinement"])
    assert "stage 1" in run("route", "info", str(route_path)).stdout
    with Route.open(route_path, require_complete=True) as route:
        frames = route.frame_indices.copy()
        meta = route.metadata
    assert frames[0] == 0 and frames[-1] == n - 1
    assert meta["selection_method"] == "adaptive"
    assert meta["registration_method"] == "cmr" and meta["checkpoint_hash"]
    assert Path(meta["checkpoint"]).name == DEFAULT_CHECKPOINT.name
    assert meta["parameters"]["teach"]["node_selection"]["stage1_stride"] == 4
    print(f"adaptive: {info['nodes']} nodes, {rep['stage1_registrations']} registrations, {rep['stage1_s']} s")


# ----------------------------------------------------------------------------- repeat closed loop


@pytest.mark.integration
def test_repeat_closed_loop_on_the_tiny_route_reaches_the_end(fixed_route, tmp_path):
    """``ltr2 repeat``: the simulator's repeat world driven by our controller, radar only,
    localized by the shipped CMR against the route; the robot must reach the end near the
    taught path (the scenario and seed come from the route's teach bag)."""
    route, _ = fixed_route
    out = tmp_path / "repeat"
    proc = run("repeat", "--route", str(route), "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    r = json.loads((out / "results.json").read_text())
    assert r["scenario"] == "smoke" and r["seed"] == 7 and r["method"] == "cmr"
    assert r["success"], r["failure"]
    assert r["max_run_distance_m"] >= 0.9 * r["route_length_m"]
    assert 0.0 < r["ate_m"] < 0.3 and r["yae_deg"] < 5.0  # localization noise, not a lost robot
    assert 0 < r["latency_ms_median"] <= r["latency_ms_p95"] and r["latency_ms_max"] >= r["latency_ms_median"]
    rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert len(rows) == r["frames"] and rows[-1]["cmd"] == [0.0, 0.0]  # stopped at the route's end
    assert r["end_distance_m"] < 1.5  # ClosedLoopConfig.max_end_distance_m: the robot, not only its estimate
    # the raw registration and its prior against the truth (the network's own error, before
    # the graph): logged on the registered frames; sideways and in heading it is decimetre-
    # and degree-level here (along the track this small route's nodes leave it ~0.6 m behind,
    # which the graph's estimate shares: the two errors agree)
    regs = [row for row in rows if "reg_err_flu_m" in row]
    assert len(regs) > 0.5 * len(rows) and all("prior_err_rpy_deg" in row for row in regs)
    reg_err, loc_err = (np.array([row[k] for row in regs]) for k in ("reg_err_flu_m", "loc_err_flu_m"))
    assert np.median(np.abs(reg_err[:, 1])) < 0.3
    assert np.median(np.abs([row["reg_err_rpy_deg"][2] for row in regs])) < 2.0
    assert np.median(np.linalg.norm(reg_err[:, :2] - loc_err[:, :2], axis=1)) < 0.15
    assert (out / "repeat.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def clear_route(tmp_path_factory) -> Path:
    """A 10 m route in clear air (campus-long, seed 7), fixed selection, ground-truth odometry."""
    from ltr2_sim.record import record

    d = tmp_path_factory.mktemp("clear")
    assert record("campus-long", 7, d / "teach.bag", "teach", LENGTH_M, progress=False).reached_end
    proc = run("teach", "--bag", str(d / "teach.bag"), "--out", str(d / "route.db"), "--selection", FIXED,
               "--odometry", GT_ODOM, "--quiet")
    assert proc.returncode == 0, proc.stderr
    return d / "route.db"


@pytest.mark.integration
def test_lidar_baseline_reaches_the_end_in_clear_air_and_is_lost_in_smoke(clear_route, fixed_route, tmp_path):
    """``--method lidar-gicp`` (LiDAR-teach LiDAR-repeat, the paper's LiDAR baseline): in clear
    air it tracks the route to its end; inside the smoke cloud (the smoke route lies wholly in
    it, 20 m x 20 m) the early returns defeat it, the robot stays stopped and the run fails,
    where the radar-only CMR reaches the end of the same route (the test above)."""
    from ltr2_ros.closed_loop import ClosedLoopConfig, run_closed_loop

    clear = run_closed_loop(ClosedLoopConfig(route=str(clear_route), method="lidar-gicp"), tmp_path / "clear",
                            progress=False)
    assert clear.mode == "lidar" and clear.success, clear.failure
    assert clear.end_distance_m < 1.0 and clear.localization_error_m < 0.3
    assert clear.registration_accept_rate > 0.9
    smoke = run_closed_loop(ClosedLoopConfig(route=str(fixed_route[0]), method="lidar-gicp", max_stop_s=3.0),
                            tmp_path / "smoke", progress=False)
    assert not smoke.success and smoke.failure.startswith("stopped for 3 s ("), smoke.failure
    assert smoke.max_run_distance_m < 0.2 * smoke.route_length_m
    assert smoke.registration_accept_rate < 0.2


@pytest.mark.integration
def test_repeat_closed_loop_fails_a_run_that_stops_short_of_the_end(fixed_route, tmp_path):
    """Success needs the robot (ground truth) near the route's end, not only the estimate's
    belief that it arrived: with no tolerance at all the same good run fails, and says why."""
    from ltr2_ros.closed_loop import ClosedLoopConfig, run_closed_loop

    r = run_closed_loop(ClosedLoopConfig(route=str(fixed_route[0]), max_end_distance_m=0.0), tmp_path / "end",
                        progress=False)
    assert not r.success and r.failure.startswith(f"stopped {r.end_distance_m:.2f} m from the route's end")
    assert r.max_run_distance_m >= 0.9 * r.route_length_m  # it drove the route: only the end check failed


@pytest.mark.integration
def test_bench_nodes_with_closed_loop_rows(tiny_bag, tmp_path):
    """``ltr2 bench nodes --closed-loop`` repeats every route closed loop and reports it."""
    from ltr2_ros.bench_nodes import NodeBenchConfig, run_node_benchmark

    bag, _ = tiny_bag
    bag_dir = tmp_path / "bags"
    bag_dir.mkdir()
    teach = bag_dir / f"smoke_s7_l{LENGTH_M:g}_teach.bag"  # reuse the module's teach drive
    teach.symlink_to(bag)
    teach.with_name(teach.name + ".meta.json").symlink_to(bag.with_name(bag.name + ".meta.json"))
    cfg = NodeBenchConfig(scenario="smoke", seed=7, length_m=LENGTH_M, odometry=GT_ODOM, stride=5,
                          selections=["fixed:1,10", "fixed:3,30"], bag_dir=str(bag_dir), closed_loop=True)
    res = run_node_benchmark(cfg, tmp_path / "out", progress=False)
    rows = {r["selection"]: r for r in res["methods"]}
    assert rows["fixed:1,10"]["nodes"] > rows["fixed:3,30"]["nodes"] >= 2
    for r in rows.values():
        assert r["cl_success"], r["cl_failure"]
        assert 0.0 < r["cl_ate_m"] < 0.3 and r["cl_ewa_ate"] > 0
        # the headline fields come from the closed loop; the open-loop ones stay beside them
        assert r["accuracy_from"] == "closed_loop" and r["ate_m"] == r["cl_ate_m"] and r["ewa_yae"] == r["cl_ewa_yae"]
        assert r["openloop_ate_m"] > 0 and r["openloop_ewa_ate"] > 0
    assert (tmp_path / "out" / "closed_loop" / "fixed_1_10" / "results.json").exists()
    assert (tmp_path / "out" / "storage.png").exists()


@pytest.mark.integration
def test_repeat_closed_loop_stops_at_its_wall_clock_budget(fixed_route, tmp_path):
    """``ClosedLoopConfig.max_wall_s``: a run that would take too long in wall time (lockstep
    waits for the pipeline) ends with a failure that says so, and still writes its results."""
    import torch

    from ltr2_ros.closed_loop import ClosedLoopConfig, run_closed_loop

    route, _ = fixed_route
    out = tmp_path / "budget"
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        r = run_closed_loop(ClosedLoopConfig(route=str(route), max_wall_s=1.0), out, progress=False)
        # the frames run on one torch thread, as the repeat node's (~torch_threads 1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert not r.success and r.failure.startswith("wall-clock budget of 1 s spent at ")
    assert r.max_run_distance_m < 0.9 * r.route_length_m
    saved = json.loads((out / "results.json").read_text())
    assert saved["failure"] == r.failure and saved["closed_loop"]["torch_threads"] == 1


def test_repeat_set_overrides_split_between_the_repeat_and_the_registration():
    """``ltr2 repeat --set``: ``registration.*`` keys configure the method, the rest the repeat,
    and a key neither knows is refused."""
    from ltr2_cmr.registration import load_registration_config
    from ltr2_ros.closed_loop import split_overrides
    from ltr2_ros.repeat_config import load_repeat_config

    rep, reg = split_overrides({"registration.cmr_plane.iterations": 0, "registration.yaw_search.enabled": False,
                                "tracking.speed_mps": 0.4})
    assert rep == {"tracking.speed_mps": 0.4}
    rcfg, gcfg = load_repeat_config(None, rep), load_registration_config(overrides=reg)
    assert rcfg.tracking.speed_mps == 0.4
    assert gcfg.cmr_plane.iterations == 0 and not gcfg.yaw_search.enabled
    assert load_registration_config().cmr_plane.iterations > 0  # the file's own value otherwise
    with pytest.raises(KeyError):
        load_registration_config(overrides=split_overrides({"registration.cmr_plane.nope": 1})[1])
