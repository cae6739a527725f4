"""Closed-loop repeat on the simulator (``ltr2 repeat``): our controller drives the robot.

The simulator runs the scenario's *repeat* world state with the external driver, in
lockstep with :class:`ltr2_ros.repeat.RepeatPipeline`: every sensor frame is processed
before simulated time moves on, so a slow machine gives the same result as a fast one.
Ground truth is used for the evaluation only.

Methods (``--method``):
- ``cmr``, ``cmr-no-intensity``: radar frames against the route's LiDAR nodes (the system);
  ``cmr-gicp``: the CMR's pose refined by GICP (beyond the paper).
- ``icp``, ``gicp``, ``ndt``, ``gicp_sg``, ``vgicp``, ``adpgicp``: cross-modal classical
  registration of the same radar frames to the same LiDAR nodes.
- ``lidar-gicp``: LiDAR-teach LiDAR-repeat: the simulated LiDAR's sweeps (deskewed with the
  wheel odometry's twist) registered to the LiDAR nodes with GICP, motion from wheel odometry.
- ``radar-gicp``, ``radar-ndt``: radar-teach radar-repeat: each node holds the teach radar
  frame nearest to it (read from the route's teach bag), registered radar to radar.

Outputs under ``--out``: ``results.json`` (the issue's fields, the config, the git
revision), ``frames.jsonl`` (per-frame log), ``repeat.png`` (the repeat path coloured by
its error over the teach path, like the paper's Fig. 1b), each written to a temporary file
and renamed into place. The teach ground truth is cached beside the route, keyed on the
route's content digest (:func:`teach_ground_truth`).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_cmr.finetune.checkpoints import ROUTE_CHECKPOINT_METHODS
from ltr2_core.atomic import atomic_path, write_json
from ltr2_core.frames import LidarFrame, RadarFrame
from ltr2_core.se3 import invert

LIDAR_METHODS = {"lidar-gicp": "gicp"}
RADAR_TEACH_METHODS = {"radar-gicp": "gicp", "radar-ndt": "ndt"}


class ClosedLoopError(RuntimeError):
    """The closed-loop run cannot start (route and scenario disagree, no teach bag...)."""


@dataclass
class ClosedLoopConfig:
    route: str
    scenario: str | None = None  #: default: the route's teach bag metadata
    seed: int | None = None
    length_m: float | None = None
    method: str = "cmr"
    checkpoint: str | None = None
    max_deviation_m: float = 1.0  #: farther from the teach path: a collision (the sim has no contact physics)
    #: the run ends (the pipeline says the route is done) farther than this from the teach path's
    #: end: it did not reach the end, whatever the estimate believed (a lost LiDAR baseline in
    #: smoke "finished" 9.6 m short on the tiny test route). Along-track stop errors of the
    #: successful runs so far reach 1.0 m.
    max_end_distance_m: float = 1.5
    #: LiDAR baseline: voxel size (m) the repeat sweep is thinned to before GICP; None: the node
    #: clouds' (registration.voxel_m, 0.3 m); 0 registers all ~55 k points (0.3-5 s a frame)
    lidar_source_voxel_m: float | None = None
    max_stop_s: float = 15.0  #: stopped (lost, stale) longer than this: failure
    timeout_factor: float = 3.0  #: give up after this multiple of the route's length / speed
    #: give up after this much wall-clock time (None: no limit). Lockstep makes the simulated
    #: time wait for the pipeline, so a slow method on a slow machine can take hours of wall
    #: time inside the simulated timeout (the LiDAR baseline through smoke on 2 cores).
    max_wall_s: float | None = None
    use_wheel_odometry: bool = True  #: fuse /odom as a between factor (the Scout publishes it)
    #: torch CPU threads for the frames (0: torch's default, all cores), as the repeat node's
    #: ``~torch_threads``. Two threads on the 2-core machine fought the prefetch process: the frame
    #: after a switch took 65 ms in the median against 46-54 ms with one (docs/measured.md)
    torch_threads: int = 1
    overrides: dict[str, Any] = field(default_factory=dict)  #: repeat.* (and registration.*) config overrides
    #: stream every radar frame into the route as a repeat run (what fine-tuning evaluates)
    record: bool = True
    #: a supervised drive: the simulator's pilot drives the route (as an operator would on the
    #: robot) while the localization runs and records; its commands are not used, so a lost
    #: localization cannot end the run and the recording covers the whole route
    supervised: bool = False


@dataclass(kw_only=True)
class ClosedLoopResult:
    """One closed-loop repeat's outcome: what the CLI, the demo and the benchmarks read.

    The fields are ``results.json``'s keys in the file's order; :meth:`to_json` gives its content.
    """

    benchmark: str = "closed_loop_repeat"
    scenario: str
    seed: int
    length_m: float | None
    method: str
    mode: str  #: "radar", "lidar" or "radar-teach"
    route: str
    route_nodes: int
    success: bool
    failure: str  #: why the run failed, "" on success
    route_length_m: float
    max_run_distance_m: float
    end_distance_m: float
    ate_m: float | None
    ate_std_m: float | None
    yae_deg: float | None
    yae_std_deg: float | None
    ate_max_m: float | None
    localization_error_m: float | None
    registration_hz: float | None
    registration_accept_rate: float | None
    #: the longest stretch dead-reckoned along degenerate nodes' weak direction (a corridor)
    max_weak_axis_m: float
    latency_ms_median: float | None
    latency_ms_p95: float | None
    #: one long stall (a command held for a second) does not show in the p95
    latency_ms_max: float | None
    frames: int
    sim_seconds: float
    wall_seconds: float
    states: dict[str, int]  #: frames per health state
    #: input faults: frames rejected unprocessed and points dropped, by reason; automatic resets
    rejected_frames: dict[str, int]
    dropped_points: dict[str, int]
    resets: int
    checkpoint: dict[str, Any] | None
    recorded_run: int | None  #: the run's id in the route, when recorded
    config: dict[str, Any]  #: the repeat config
    registration: dict[str, Any]  #: the registration config
    closed_loop: dict[str, Any]  #: the :class:`ClosedLoopConfig`
    git_revision: str

    def to_json(self) -> dict[str, Any]:
        """``results.json``'s content: every field by name, in declaration order (values as held)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _meta_of_bag(bag: Path) -> dict:
    meta = bag.with_name(bag.name + ".meta.json")
    return json.loads(meta.read_text()) if meta.exists() else {}


def teach_ground_truth(route_path: Path, source_bag: Path,
                       route_digest: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Teach ground-truth base poses (world) for the evaluation, from the route's teach bag.

    Cached beside the route (``ROUTE.teach_gt.npz``) together with the route's content digest
    (:attr:`ltr2_gtsam.route_db.Route.content_digest`, read from the route unless given): a
    route rebuilt since (``ltr2 teach --overwrite``, from this bag or another) has another
    digest, and its truth is read from the bag again instead of judging the repeat against
    the old drive. The cache is written to a temporary file and renamed into place.
    """
    route_path, source_bag = Path(route_path), Path(source_bag)
    if route_digest is None:
        from ltr2_gtsam.route_db import Route

        with Route.open(route_path, require_complete=True) as route:
            route_digest = route.content_digest
    cache = route_path.with_name(route_path.name + ".teach_gt.npz")
    cached = _cached_ground_truth(cache, route_digest)
    if cached is not None:
        return cached
    if not source_bag.exists():
        why = "holds another build of the route" if cache.exists() else "does not exist"
        raise ClosedLoopError(f"the evaluation needs the teach ground truth: {source_bag} is missing "
                              f"and {cache.name} {why}")
    from ltr2_cmr import bagio

    t, T, _ = bagio.read_odometry(source_bag, "/ground_truth/odom")
    if route_digest is not None:  # an incomplete route has no digest: nothing to key a cache on
        with atomic_path(cache, overwrite=True) as tmp, open(tmp, "wb") as f:  # a file object: no ".npz" added
            np.savez_compressed(f, stamps=t, T_world_base=T, route_digest=np.array(route_digest))
    return t, T


def _cached_ground_truth(cache: Path, route_digest: str | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The cached teach truth when ``cache`` was made for the route with ``route_digest``, else None
    (no cache, one of another build or from before digests were recorded, or a damaged file)."""
    import zipfile

    if route_digest is None or not cache.is_file():
        return None
    try:
        with np.load(cache, allow_pickle=False) as d:
            if "route_digest" not in d.files or str(d["route_digest"]) != route_digest:
                return None
            return d["stamps"], d["T_world_base"]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


def _lidar_frame_from_scan(scan: Any, v: float, w: float, T_base_lidar: np.ndarray) -> LidarFrame:
    """A sim sweep as a LiDAR frame deskewed to its stamp with the wheel twist (v, w)."""
    from ltr2_cmr.doppler import frame_motion

    pts = scan.points.reshape(-1, 3).astype(np.float64)
    times = np.repeat(scan.column_times, scan.points.shape[1])
    ok = np.all(np.isfinite(pts), axis=1)
    pts, times = pts[ok], times[ok]
    # base twist -> LiDAR twist; pose of the LiDAR at time t_i in the frame at the stamp
    R = T_base_lidar[:3, :3]
    lever = T_base_lidar[:3, 3]
    v_l = R.T @ (np.array([v, 0.0, 0.0]) + np.cross([0.0, 0.0, w], lever))
    w_l = R.T @ np.array([0.0, 0.0, w])
    out = np.empty_like(pts)
    bins = np.linspace(times.min(), times.max() + 1e-9, 33)
    idx = np.clip(np.digitize(times, bins) - 1, 0, 31)
    for b in range(32):
        sel = idx == b
        if not sel.any():
            continue
        dt = float(0.5 * (bins[b] + bins[b + 1]) - scan.stamp)  # <= 0: fired before the stamp
        # pose at t_i in the frame at the stamp: exp(twist * dt) = exp(-twist * |dt|)
        T = frame_motion(-v_l, 1.0 / abs(dt), angular_velocity=-w_l) if dt < 0 else np.eye(4)
        out[sel] = pts[sel] @ T[:3, :3].T + T[:3, 3]
    return LidarFrame(stamp=float(scan.stamp), points=out, intensity=scan.intensity.reshape(-1)[ok].astype(float))


def _voxel_thin(frame: LidarFrame, voxel_m: float) -> LidarFrame:
    """The sweep thinned to one point per ``voxel_m`` voxel; the intensity is dropped (zeros):
    the LiDAR baseline's GICP uses the geometry only."""
    from ltr2_cmr.registration.base import voxel_downsample

    if voxel_m <= 0 or len(frame.points) == 0:
        return frame
    pts = voxel_downsample(frame.points, voxel_m)
    return LidarFrame(stamp=frame.stamp, points=pts, intensity=np.zeros(len(pts)), frame_id=frame.frame_id)


def _radar_node_frames(route: Any, source_bag: Path, T_lr: np.ndarray) -> dict[int, LidarFrame]:
    """Radar-teach baselines: the teach radar frame nearest each node, in the node's LiDAR frame."""
    from ltr2_cmr import bagio
    from ltr2_sim.config import load_sim_config

    if not source_bag.exists():
        raise ClosedLoopError(f"radar-teach baselines read the teach radar frames from {source_bag}: missing")
    sensors = load_sim_config()
    topic = route.metadata.get("sensors", {}).get("radar_topic", sensors.radar.topic)
    stamps = bagio.topic_stamps(source_bag, topic, source="header")
    odo_t, odo_T = route.odometry()
    odo_pose = bagio.PoseInterpolator(odo_t, odo_T)
    out = {}
    with bagio.Bag(source_bag) as bag:
        for n, t_node in enumerate(route.stamps):
            j = int(np.argmin(np.abs(stamps - t_node)))
            radar = bagio.radar_at(bag, sensors.radar, j, "pcl", topic=topic)
            tj = float(np.clip(stamps[j], odo_t[0], odo_t[-1]))
            T_ln_lj = invert(route.poses[n]) @ odo_pose(tj)
            T = T_ln_lj @ T_lr
            pts = radar.points @ T[:3, :3].T + T[:3, 3]
            out[n] = LidarFrame(stamp=float(t_node), points=pts, intensity=np.zeros(len(pts)))
    return out


def split_overrides(overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``--set`` overrides -> (the repeat config's, the registration config's): keys under
    ``registration.`` go to the registration (prefix kept: its loader accepts it), the rest to
    ``repeat``."""
    reg = {k: v for k, v in overrides.items() if k.startswith("registration.")}
    return {k: v for k, v in overrides.items() if k not in reg}, reg


def run_closed_loop(cfg: ClosedLoopConfig, out: Path, progress: bool = True) -> ClosedLoopResult:
    """One closed-loop repeat; writes results.json, frames.jsonl, repeat.png under ``out``."""
    from scipy.spatial import cKDTree
    from tqdm import tqdm

    from ltr2_cmr.doppler import load_doppler_config
    from ltr2_cmr.finetune.checkpoints import CheckpointChoice, resolve_checkpoint
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_core.provenance import git_revision
    from ltr2_gtsam.route_db import Route, RunRecorder, prepare_run_tables
    from ltr2_ros.repeat import RepeatPipeline, check_route_sensors
    from ltr2_ros.repeat_config import load_repeat_config
    from ltr2_ros.run_recording import record_frame, run_metadata
    from ltr2_sim.simulator import Simulator
    from ltr2_sim.types import LidarScan, OdomSample, RadarScan

    revision = git_revision()  # now: the code this process runs (the tree may change during the run)
    out.mkdir(parents=True, exist_ok=True)
    route_path = Path(cfg.route)
    if cfg.record:  # before the route is opened for reading: a v1 route gets its run tables now
        prepare_run_tables(route_path)
    route = Route.open(route_path, require_complete=True)
    source_bag = Path(route.metadata.get("source_bag", ""))
    meta = _meta_of_bag(source_bag) if source_bag.name else {}
    scenario = cfg.scenario or meta.get("scenario")
    seed = cfg.seed if cfg.seed is not None else meta.get("seed")
    length = cfg.length_m if cfg.length_m is not None else meta.get("length_m")
    if scenario is None or seed is None:
        raise ClosedLoopError("give --scenario and --seed (the route's teach bag metadata has none)")
    if meta and (meta.get("scenario"), meta.get("seed")) != (scenario, seed):
        raise ClosedLoopError(f"route was taught on {meta.get('scenario')} seed {meta.get('seed')}, "
                              f"not {scenario} seed {seed}")
    repeat_overrides, reg_overrides = split_overrides(cfg.overrides)
    rcfg = load_repeat_config(None, repeat_overrides)
    mode = "lidar" if cfg.method in LIDAR_METHODS else "radar-teach" if cfg.method in RADAR_TEACH_METHODS else "radar"
    reg_name = LIDAR_METHODS.get(cfg.method) or RADAR_TEACH_METHODS.get(cfg.method) or cfg.method
    choice = None
    if reg_name in ROUTE_CHECKPOINT_METHODS:  # the route's fine-tuned network unless told otherwise
        choice = resolve_checkpoint(route, cfg.checkpoint, rcfg.checkpoint)
    elif cfg.checkpoint or rcfg.checkpoint:
        choice = CheckpointChoice(str(cfg.checkpoint or rcfg.checkpoint), "explicit" if cfg.checkpoint else "config")
    method = build_registration(reg_name, load_registration_config(overrides=reg_overrides),
                                checkpoint=None if choice is None else choice.path)
    torch = sys.modules.get("torch")  # loaded by the learned methods only
    if torch is not None and cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    lidar_voxel_m = method.cfg.voxel_m if cfg.lidar_source_voxel_m is None else cfg.lidar_source_voxel_m

    sim = Simulator(scenario, int(seed), length, "repeat", driver="pilot" if cfg.supervised else "external",
                    render_lidar=(mode == "lidar"))
    T_bl, T_br = sim.extrinsics.T_base_lidar, sim.extrinsics.T_base_radar
    check_route_sensors(route, T_bl, T_br)
    node_frames = _radar_node_frames(route, source_bag, invert(T_bl) @ T_br) if mode == "radar-teach" else None
    pipeline = RepeatPipeline(route, rcfg, method, T_bl, T_br, load_doppler_config(), node_frames=node_frames,
                              T_base_sensor=T_bl if mode == "lidar" else None)
    gt_t, gt_T = teach_ground_truth(route_path, source_bag, route.content_digest)
    recorder = None
    if cfg.record:
        settings = {"repeat": json.loads(rcfg.model_dump_json()), "registration": method.cfg.model_dump(mode="json"),
                    "method": cfg.method, "use_wheel_odometry": cfg.use_wheel_odometry}
        recorder = RunRecorder.start(route_path, run_metadata(
            "closed-loop", route_path, None if choice is None else choice.as_dict(), settings, T_bl, T_br,
            getattr(method, "config_hash", ""),
            extra={"simulator": {"scenario": scenario, "seed": int(seed), "length_m": length},
                   "supervised": cfg.supervised}))
    from ltr2_cmr.bagio import PoseInterpolator

    gt_pose = PoseInterpolator(gt_t, gt_T)  # the teach truth at a node's stamp, every frame
    teach_xy = gt_T[:, :2, 3]
    teach_yaw = np.arctan2(gt_T[:, 1, 0], gt_T[:, 0, 0])
    tree = cKDTree(teach_xy)
    teach_len = float(np.linalg.norm(np.diff(teach_xy, axis=0), axis=1).sum())
    timeout = cfg.timeout_factor * teach_len / max(rcfg.tracking.speed_mps, 0.1) + 60.0

    frame_log: list[str] = []  #: frames.jsonl's rows as JSON, kept out of the garbage collector's scans
    ate, yae, xy_rep, loc_err = [], [], [], []
    odom_prev: Any = None
    odom_last: Any = None
    wheel_twist = (0.0, 0.0)
    odom_at_frame: Any = None  #: wheel odometry at the previous radar frame (the wheel factor)
    stopped_since: float | None = None
    failure = ""
    distance = 0.0
    last_xy = sim.T_world_base[:2, 3].copy()
    t_wall = time.perf_counter()
    bar = tqdm(total=round(teach_len), desc=f"repeat {scenario} {cfg.method}", unit="m", disable=not progress,
               leave=False)
    dt = sim.cfg.physics_dt_s
    frames = 0
    while True:
        events = sim.advance(dt)
        for ev in events:
            if isinstance(ev, OdomSample):
                odom_last = ev
                wheel_twist = (float(ev.linear[0]), float(ev.angular[2]))
                continue
            if mode == "lidar" and isinstance(ev, LidarScan):
                frame_l = _voxel_thin(_lidar_frame_from_scan(ev, *wheel_twist, T_bl), lidar_voxel_m)
                frame = RadarFrame(stamp=frame_l.stamp, points=frame_l.points, doppler=np.zeros(len(frame_l)),
                                   power_db=np.zeros(len(frame_l)), frame_id="rslidar")
                motion = None
                if odom_prev is not None and odom_last is not None:
                    D_b = invert(odom_prev.T_odom_base) @ odom_last.T_odom_base
                    motion = (invert(T_bl) @ D_b @ T_bl, np.diag([1e-4, 1e-4, 4e-4, 1e-4, 1e-4, 1e-4]))
                odom_prev = odom_last
                res = pipeline.process(frame, motion if motion is not None else (np.eye(4), np.eye(6)))
            elif mode != "lidar" and isinstance(ev, RadarScan):
                frame = RadarFrame(stamp=float(ev.stamp), points=ev.xyz.astype(np.float64),
                                   doppler=ev.doppler.astype(np.float64), power_db=ev.power_db.astype(np.float64))
                wheel = None
                if cfg.use_wheel_odometry and odom_at_frame is not None and odom_last is not None:
                    wheel = (invert(odom_at_frame.T_odom_base) @ odom_last.T_odom_base, None)  # repeat.wheel_noise
                odom_at_frame = odom_last
                res = pipeline.process(frame, wheel=wheel)
            else:
                continue
            frames += 1
            cmd = res.command
            if cmd is not None:
                sim.set_command(cmd.v, cmd.omega)
            T_gt = sim.T_world_base
            d, k = tree.query(T_gt[:2, 3])
            yaw = math.atan2(T_gt[1, 0], T_gt[0, 0])
            e_yaw = abs(math.degrees((yaw - teach_yaw[k] + math.pi) % (2 * math.pi) - math.pi))
            row = res.log_row()
            row.update({"sim_time": round(sim.time, 3), "gt_xy": [round(float(T_gt[0, 3]), 3),
                                                                   round(float(T_gt[1, 3]), 3)],
                        "ate_m": round(float(d), 4), "yae_deg": round(e_yaw, 3)})
            truth = None  #: the radar's true pose in the registration node's LiDAR frame (recorded)
            if res.T_route_radar is not None and pipeline.initialized:
                n = res.target_node
                t_node = float(route.stamps[n])
                T_w_bn = gt_pose(float(np.clip(t_node, gt_t[0], gt_t[-1])))
                T_w_ln = T_w_bn @ T_bl
                T_est = T_w_ln @ invert(route.poses[n]) @ res.T_route_radar
                T_true = T_gt @ (T_bl if mode == "lidar" else T_br)
                row["loc_err_m"] = round(float(np.linalg.norm(T_est[:2, 3] - T_true[:2, 3])), 4)
                row.update(_localization_error_parts(T_est, T_true))
                # the registration's prior and raw result against the truth, in the target node's
                # frame: the network's own error, apart from what the graph made of it
                if res.registration_node >= 0:
                    T_w_lr = T_w_ln  # the registration's node, unless the target switched after it
                    if res.registration_node != n:
                        t_reg = float(np.clip(route.stamps[res.registration_node], gt_t[0], gt_t[-1]))
                        T_w_lr = gt_pose(t_reg) @ T_bl
                    truth = invert(T_w_lr) @ T_true
                    for key, T_rel in (("prior", res.T_node_radar_prior), ("reg", res.T_node_radar_registered)):
                        if T_rel is not None:
                            parts = _localization_error_parts(T_w_lr @ T_rel, T_true)
                            row[f"{key}_err_flu_m"] = parts["loc_err_flu_m"]
                            row[f"{key}_err_rpy_deg"] = parts["loc_err_rpy_deg"]
                loc_err.append(row["loc_err_m"])
            frame_log.append(json.dumps(row))
            if recorder is not None and mode == "radar":
                record_frame(recorder, frame, res, truth)
            if pipeline.initialized:
                ate.append(float(d))
                yae.append(e_yaw)
                xy_rep.append(T_gt[:2, 3].copy())
            if d > cfg.max_deviation_m and pipeline.initialized and not cfg.supervised:
                failure = f"left the teach path by {d:.2f} m at {distance:.1f} m (collision risk)"
            moving = cmd is not None and (abs(cmd.v) > 1e-3 or abs(cmd.omega) > 1e-3)
            if not moving and not pipeline.finished and not cfg.supervised:
                stopped_since = sim.time if stopped_since is None else stopped_since
                if sim.time - stopped_since > cfg.max_stop_s:
                    failure = f"stopped for {cfg.max_stop_s:.0f} s ({res.status.reason or res.status.state})"
            else:
                stopped_since = None
        xy = sim.T_world_base[:2, 3]
        step = float(np.linalg.norm(xy - last_xy))
        distance += step
        last_xy = xy.copy()
        bar.update(step)
        if cfg.supervised and sim.finished:
            break
        if failure or (pipeline.finished and abs(sim.base.state.v_wheel) < 1e-3) or sim.time > timeout:
            break
        if cfg.max_wall_s is not None and time.perf_counter() - t_wall > cfg.max_wall_s:
            failure = (f"wall-clock budget of {cfg.max_wall_s:.0f} s spent at {distance:.1f} m "
                       f"({sim.time:.0f} s simulated)")
            break
    bar.close()
    pipeline.close()
    wall = time.perf_counter() - t_wall
    end_gap = float(np.linalg.norm(sim.T_world_base[:2, 3] - teach_xy[-1]))
    if not failure and not pipeline.finished and not cfg.supervised:
        failure = f"timeout after {sim.time:.0f} s"
    if not failure and end_gap > cfg.max_end_distance_m:
        failure = f"stopped {end_gap:.2f} m from the route's end (the estimate believed it had arrived)"
    rows = [json.loads(r) for r in frame_log]
    lat = np.asarray(pipeline.latencies_ms)
    #: the slowest frame that did not run place recognition (the start's takes ~1 s, standing)
    lat_tracking = [r["times_ms"]["total"] for r in rows
                    if "total" in r["times_ms"] and "place_recognition" not in r["times_ms"]]
    reg_ms = np.asarray([r["times_ms"].get("registration", np.nan) for r in rows], float)
    result = ClosedLoopResult(
        scenario=scenario, seed=int(seed), length_m=length, method=cfg.method, mode=mode,
        route=str(route_path), route_nodes=len(route.node_ids),
        success=not failure, failure=failure,
        route_length_m=round(teach_len, 2),
        max_run_distance_m=round(distance, 2),
        end_distance_m=round(end_gap, 3),
        ate_m=_stat(ate, np.mean), ate_std_m=_stat(ate, np.std),
        yae_deg=_stat(yae, np.mean), yae_std_deg=_stat(yae, np.std),
        ate_max_m=_stat(ate, np.max),
        localization_error_m=_stat(loc_err, np.mean),
        registration_hz=round(1e3 / float(np.nanmean(reg_ms)), 2) if np.isfinite(reg_ms).any() else None,
        registration_accept_rate=round(float(np.mean([r["registration_ok"] for r in rows])), 4) if rows else None,
        max_weak_axis_m=round(max((r.get("weak_axis_m", 0.0) for r in rows), default=0.0), 2),
        latency_ms_median=_stat(lat, np.median), latency_ms_p95=_stat(lat, lambda a: np.percentile(a, 95)),
        latency_ms_max=_stat(lat_tracking, np.max),
        frames=frames, sim_seconds=round(sim.time, 2), wall_seconds=round(wall, 1),
        states={s: sum(1 for r in rows if r["state"] == s) for s in sorted({r["state"] for r in rows})},
        rejected_frames=dict(pipeline.rejected), dropped_points=dict(pipeline.dropped_points),
        resets=pipeline.resets,
        checkpoint=None if choice is None else choice.as_dict(),
        recorded_run=None if recorder is None else recorder.run_id,
        config=json.loads(rcfg.model_dump_json()), registration=method.cfg.model_dump(mode="json"),
        closed_loop=cfg.__dict__, git_revision=revision,
    )
    write_json(out / "results.json", result.to_json(), default=str)
    with atomic_path(out / "frames.jsonl", overwrite=True) as tmp, open(tmp, "w") as f:
        for r in frame_log:
            f.write(r + "\n")
    plot_repeat(out / "repeat.png", teach_xy, np.asarray(xy_rep).reshape(-1, 2), np.asarray(ate),
                f"{scenario} seed {seed}, {cfg.method}: {'success' if not failure else failure[:60]}, "
                f"ATE {result.ate_m} m, YAE {result.yae_deg} deg")
    route.close()
    if recorder is not None:  # after the route's reader is closed: the WAL is folded into the file
        recorder.finish({"success": result.success, "failure": result.failure,
                         "max_run_distance_m": result.max_run_distance_m, "ate_m": result.ate_m,
                         "yae_deg": result.yae_deg})
    return result


def _localization_error_parts(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, Any]:
    """The estimate's error in the true sensor frame: forward/left/up (m) and roll/pitch/yaw (deg).

    Splits ``loc_err_m`` so a log tells an along-track error (harmless to tracking) from a
    lateral or heading one (what steers the robot off the path).
    """
    from scipy.spatial.transform import Rotation

    E = invert(T_true) @ T_est
    rpy = Rotation.from_matrix(E[:3, :3]).as_euler("xyz", degrees=True)
    return {"loc_err_flu_m": [round(float(v), 4) for v in E[:3, 3]],
            "loc_err_rpy_deg": [round(float(v), 3) for v in rpy]}


def _stat(values: Any, fn: Any) -> float | None:
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    return round(float(fn(a)), 4) if a.size else None


def plot_repeat(path: Path, teach_xy: np.ndarray, repeat_xy: np.ndarray, err: np.ndarray, title: str) -> None:
    """The repeat path coloured by its distance to the teach path (paper Fig. 1b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6))
    ax.plot(teach_xy[:, 0], teach_xy[:, 1], "-", color="0.6", lw=3, label="teach path")
    if len(repeat_xy):
        sc = ax.scatter(repeat_xy[:, 0], repeat_xy[:, 1], c=err, s=5, cmap="turbo", vmin=0, zorder=3,
                        vmax=max(0.3, float(np.percentile(err, 99))), label="repeat (colour: ATE)")
        plt.colorbar(sc, ax=ax, label="distance to teach path (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
