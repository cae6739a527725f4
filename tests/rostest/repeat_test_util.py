"""Shared by the repeat rostest checkers: build a short simulated route, and the world frame.

A .test file cannot order its nodes, and the repeat node needs a route that does not exist
before the test: so the repeat node is started by roslaunch with ``~wait_for_route_s`` and
waits (status ``waiting_for_route``) while the checker records the teach bag and builds the
route here; the route appears complete only when ``build_route`` finalizes it. roslaunch
owns every process, so nothing outlives the test.

With ground-truth teach odometry (``odometry.source: topic:/ground_truth/odom``) the route
frame is the world frame moved to the first teach LiDAR pose:
``T_world_route = T_world_base(t_lidar0) · T_base_lidar``, with the teach ground truth
interpolated at the first LiDAR header stamp (exactly what ``odometry_from_topic`` does).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

TEACH_OVERRIDES = {"odometry.source": "topic:/ground_truth/odom", "selection": "fixed:1.0,10"}


def log(msg: str) -> None:
    try:
        import rospy

        rospy.loginfo(msg)
    except Exception:  # noqa: BLE001 - before init_node
        print(msg, flush=True)


def build_route(workdir: Path, scenario: str, seed: int, length_m: float, repeat_bag: bool) -> dict:
    """Record the teach (and optionally the repeat) drive, build the route; timings in the dict."""
    from ltr2_ros.teach import build_route as build
    from ltr2_ros.teach import load_teach_config
    from ltr2_sim.record import record

    if workdir.exists():
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True)
    out: dict = {"teach_bag": workdir / "teach.bag", "repeat_bag": workdir / "repeat.bag",
                 "route": workdir / "route.db"}
    t0 = time.monotonic()
    record(scenario, seed, out["teach_bag"], phase="teach", length_m=length_m, progress=False)
    out["teach_s"] = time.monotonic() - t0
    log(f"recorded the teach bag ({scenario}, seed {seed}, {length_m:g} m) in {out['teach_s']:.1f} s")
    if repeat_bag:
        t0 = time.monotonic()
        record(scenario, seed, out["repeat_bag"], phase="repeat", length_m=length_m, progress=False)
        out["repeat_s"] = time.monotonic() - t0
        log(f"recorded the repeat bag in {out['repeat_s']:.1f} s")
    t0 = time.monotonic()
    tmp = workdir / "route.building.db"
    info = build(out["teach_bag"], tmp, load_teach_config(None, TEACH_OVERRIDES), progress=False)
    for side in ("-wal", "-shm", "-journal"):  # a finalized route has none, but be sure
        p = tmp.with_name(tmp.name + side)
        if p.exists():
            p.unlink()
    tmp.rename(out["route"])  # appears at once and complete: the waiting node never sees it half-built
    out["route_s"] = time.monotonic() - t0
    out["nodes"] = info["nodes"]
    log(f"built the route ({info['nodes']} nodes, {info['length_m']:.1f} m) in {out['route_s']:.1f} s")
    return out


def world_route(teach_bag: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``T_world_route``, ``T_base_lidar`` and the teach ground truth (stamps, T_world_base)."""
    from ltr2_cmr import bagio

    ext = bagio.read_extrinsics(teach_bag, "base_link")
    T_bl = ext["rslidar"]
    gt_t, gt_T, _ = bagio.read_odometry(teach_bag, "/ground_truth/odom")
    lidar_t = bagio.topic_stamps(teach_bag, "/rslidar_points", source="header")
    T_w_route = bagio.interpolate_pose(gt_t, gt_T, float(lidar_t[0])) @ T_bl
    return T_w_route, T_bl, gt_t, gt_T


def planar_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """(position error, along-track, cross-track) of the estimate in the true base frame."""
    d = np.linalg.inv(T_true) @ T_est
    return float(np.hypot(d[0, 3], d[1, 3])), float(d[0, 3]), float(d[1, 3])


def recorded_run(route_path: Path) -> dict:
    """The repeat node's recording of its run into the route (``~record``): the newest run's
    id, completeness, frame count, metadata and summary, and the fraction of its successful
    registrations that carry the method's start pose (what fine-tuning replays; it travels
    back through the registration service too). ``runs`` 0 when nothing was recorded."""
    from ltr2_gtsam.route_db import Route

    with Route.open(route_path) as route:
        runs = route.runs()
        if not runs:
            return {"runs": 0}
        run = runs[-1]
        frames = route.run_frames(run["id"])
    start_ok = np.all(np.isfinite(frames.poses["start"]), axis=(1, 2))
    ok = frames.success
    return {"runs": len(runs), "id": run["id"], "complete": run["complete"], "frames": len(frames),
            "meta": run["meta"], "summary": run["summary"],
            "start_fraction": float(start_ok[ok].mean()) if ok.any() else 0.0}
