"""Node-selection benchmark (``ltr2 bench nodes``): the paper's Tab. "Performance Comparison
of Node Selection Methods" and its storage figure, on the simulator.

One teach and one radar-only repeat bag of a scenario (recorded with lz4, or reused), one teach
odometry, then one route per selection: the adaptive two-stage selection (Alg. 1) and
the fixed distance/yaw thresholds 0.5 m/5° ... 8 m/60°. Each route is written as a real
route database (its file size is ``storage_mb``). Open-loop accuracy: every k-th
repeat radar frame is registered with the CMR to the node the repeat would target (the
switch rule applied on ground truth: the first node not yet passed and farther than δ),
from the true pose moved by a tracking-sized prior error; ``openloop_ate_m`` /
``openloop_yae_deg`` are the mean translation / yaw errors of the localized radar pose, and
EWA is the paper's ``1 / ((error / e0) ln N)``. The same frames and priors serve every
selection. By default every route is then also repeated closed loop (``ltr2 repeat``, the
CMR, the scenario's repeat world), and ``ate_m``, ``yae_deg``, ``ewa_ate``, ``ewa_yae`` are
the closed-loop repeat's (``cl_*`` hold its success and failure too); ``--open-loop-only``
skips the repeats.

It also checks that the compact node scans lose nothing: the adaptive route's frames are
registered once more against the raw deskewed LiDAR frames (``compact_vs_raw``).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ltr2_core.atomic import atomic_path, write_json
from ltr2_core.se3 import from_xyz_yaw, invert


@dataclass
class NodeBenchConfig:
    scenario: str = "campus-long"
    seed: int = 100
    length_m: float = 600.0
    odometry: str | None = None  #: teach odometry source (default: the config's)
    selections: list[str] = field(default_factory=lambda: ["adaptive"] + [
        f"fixed:{d:g},{y:g}" for d, y in ((0.5, 5), (1, 10), (2, 15), (3, 30), (5, 45), (8, 60))])
    stride: int = 10  #: every k-th repeat radar frame
    prior_sigma_t_m: float = 0.10  #: tracking-sized prior error (per horizontal axis)
    prior_sigma_yaw_deg: float = 1.0
    prior_seed: int = 0
    max_error_m: float = 1.0  #: a localization farther off counts as a failure
    checkpoint: str | None = None
    bag_dir: str | None = None
    compression: str | None = "lz4"
    #: also repeat each route closed loop (``ltr2 repeat``, CMR) in the scenario's repeat world:
    #: ``cl_*`` fields (success, ATE / YAE of the driven path, EWA from them), and ``ate_m``,
    #: ``yae_deg``, ``ewa_ate``, ``ewa_yae`` are then the closed-loop ones (``accuracy_from``)
    closed_loop: bool = True


def _bags(cfg: NodeBenchConfig, bag_dir: Path, progress: bool) -> dict[str, Path]:
    """The teach and repeat bags: reused when complete recordings of this configuration
    (:func:`ltr2_sim.record.recorded_bag_problem`), else recorded (again)."""
    from ltr2_sim.record import record, recorded_bag_problem
    from ltr2_sim.scenarios import validate

    out = {}
    for phase in ("teach", "repeat"):
        p = bag_dir / f"{cfg.scenario}_s{cfg.seed}_l{cfg.length_m:g}_{phase}.bag"
        # the repeat bag feeds only radar frames and ground truth to the open-loop part:
        # radar-only, it is 0.18 GB instead of ~8 GB at 600 m (measured)
        lidar = phase == "teach"
        _, length = validate(cfg.scenario, cfg.length_m, phase)
        problem = recorded_bag_problem(p, {"scenario": cfg.scenario, "seed": cfg.seed, "phase": phase,
                                           "length_m": length, "lidar": lidar})
        if problem is not None:
            if p.exists() or p.with_name(p.name + ".meta.json").exists():
                print(f"recording {p.name} again: {problem}", flush=True)
            # overwrite: the file there is an incomplete or other recording (record() still
            # refuses anything that is not a bag)
            record(cfg.scenario, cfg.seed, p, phase, cfg.length_m, compression=cfg.compression, progress=progress,
                   lidar=lidar, overwrite=True)
        out[phase] = p
    return out


def _target_nodes(T_w_b_rep: np.ndarray, T_w_b_nodes: np.ndarray, delta: float) -> np.ndarray:
    """Per repeat frame, the node the switch rule targets (applied on ground truth)."""
    n, K = 0, len(T_w_b_nodes)
    out = np.zeros(len(T_w_b_rep), int)
    for i, T in enumerate(T_w_b_rep):
        while n < K - 1:
            off = invert(T_w_b_nodes[n]) @ T  # repeat base in the node's base frame
            if np.linalg.norm(off[:2, 3]) < delta or invert(off)[0, 3] < 0.0:
                n += 1
            else:
                break
        out[i] = n
    return out


def run_node_benchmark(cfg: NodeBenchConfig, out: Path, progress: bool = True) -> dict:
    from tqdm import tqdm

    from ltr2_cmr import bagio
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_core.metrics import relative_pose_error
    from ltr2_core.provenance import git_revision
    from ltr2_gtsam.node_selection import ewa
    from ltr2_gtsam.route_db import Route
    from ltr2_ros.route_targets import RouteTargets
    from ltr2_ros.teach import _deskewed, build_route, load_teach_config, teach_odometry
    from ltr2_sim.config import load_sim_config

    out.mkdir(parents=True, exist_ok=True)
    bag_dir = Path(cfg.bag_dir) if cfg.bag_dir else out / "bags"
    bag_dir.mkdir(parents=True, exist_ok=True)
    bags = _bags(cfg, bag_dir, progress)
    sensors = load_sim_config()
    base_over = {"odometry.source": cfg.odometry} if cfg.odometry else {}
    if cfg.checkpoint:
        base_over["checkpoint"] = cfg.checkpoint
    teach_cfg = load_teach_config(None, base_over)
    from ltr2_ros.repeat_config import load_repeat_config

    delta = load_repeat_config().switch_delta_m
    method = build_registration("cmr", load_registration_config(), checkpoint=cfg.checkpoint)

    with bagio.Bag(bags["teach"]) as teach, bagio.Bag(bags["repeat"]) as repeat:
        ext = bagio.read_extrinsics(teach)
        T_bl, T_br = ext[sensors.lidar.frame_id], ext[sensors.radar.frame_id]
        t0 = time.perf_counter()
        track = teach_odometry(teach, teach_cfg, sensors, T_bl)
        odo_s = time.perf_counter() - t0
        gt_t, gt_T, _ = bagio.read_odometry(teach, "/ground_truth/odom")
        gr_t, gr_T, _ = bagio.read_odometry(repeat, "/ground_truth/odom")
        r_st = bagio.topic_stamps(repeat, sensors.radar.topic, source="header")
        keep = np.flatnonzero((r_st >= gr_t[0]) & (r_st <= gr_t[-1]))[:: cfg.stride]
        T_w_b_rep = bagio.interpolate_pose(gr_t, gr_T, r_st[keep])
        radars = {int(j): bagio.radar_at(repeat, sensors.radar, int(j), "pcl") for j in
                  tqdm(keep, desc="repeat radar", disable=not progress, leave=False)}
        rng = np.random.default_rng(cfg.prior_seed)
        perturb = [from_xyz_yaw(*rng.normal(0, cfg.prior_sigma_t_m, 2), 0.0,
                                np.deg2rad(rng.normal(0, cfg.prior_sigma_yaw_deg))) for _ in keep]

        rows, route_plots = [], {}
        for sel in cfg.selections:
            name = sel.replace(":", "_").replace(",", "_")
            route_path = out / "routes" / f"{name}.db"
            scfg = load_teach_config(None, {**base_over, "selection": sel})
            info = build_route(bags["teach"], route_path, scfg, overwrite=True, progress=progress, track=track)
            with Route.open(route_path, require_complete=True) as route:
                targets = RouteTargets(route, method, cache_nodes=8)
                T_w_b_nodes = bagio.interpolate_pose(gt_t, gt_T, np.clip(route.stamps, gt_t[0], gt_t[-1]))
                tn = _target_nodes(T_w_b_rep, T_w_b_nodes, delta)
                errs_t, errs_y, fails = [], [], 0
                for k, j in enumerate(tqdm(keep, desc=f"open loop {sel}", disable=not progress, leave=False)):
                    n = int(tn[k])
                    T_true = invert(T_w_b_nodes[n] @ T_bl) @ T_w_b_rep[k] @ T_br
                    res = method.register(targets.target(n), radars[int(j)], T_true @ perturb[k])
                    e_t, e_y = relative_pose_error(T_true, res.T_l_r)
                    if not res.success or e_t > cfg.max_error_m:
                        fails += 1
                    errs_t.append(e_t)
                    errs_y.append(e_y)
                route_plots[sel] = (route.poses.copy(), route.odometry()[1])
                gaps = np.linalg.norm(np.diff(route.poses[:, :2, 3], axis=0), axis=1)
            ate, yae = float(np.mean(errs_t)), float(np.mean(errs_y))
            row = {"selection": sel, "nodes": int(info["nodes"]), "storage_mb": round(info["storage_mb"], 3),
                   "mb_per_km": round(info["mb_per_km"], 2),
                   "openloop_ate_m": round(ate, 4), "openloop_yae_deg": round(yae, 3),
                   "openloop_ate_std_m": round(float(np.std(errs_t)), 4),
                   "openloop_yae_std_deg": round(float(np.std(errs_y)), 3),
                   "openloop_ate_median_m": round(float(np.median(errs_t)), 4),
                   "openloop_success_rate": round(1.0 - fails / max(len(keep), 1), 4),
                   "openloop_ewa_ate": round(ewa(ate, int(info["nodes"]), 1.0), 3),
                   "openloop_ewa_yae": round(ewa(yae, int(info["nodes"]), 1.0), 3),
                   "node_spacing_m_median": round(float(np.median(gaps)), 2),
                   "node_spacing_m_max": round(float(np.max(gaps)), 2),
                   "build_s": info.get("build_s"), "selection_report": info.get("selection_report")}
            row["accuracy_from"] = "open_loop"
            for k in ("ate_m", "yae_deg", "ewa_ate", "ewa_yae"):
                row[k] = row["openloop_" + k]
            if cfg.closed_loop:  # the headline fields come from the closed-loop repeat once it exists
                cl = _closed_loop_row(cfg, route_path, bags["teach"], out / "closed_loop" / name,
                                      int(info["nodes"]), progress)
                row.update(cl)
                row.update(accuracy_from="closed_loop", ate_m=cl["cl_ate_m"], yae_deg=cl["cl_yae_deg"],
                           ewa_ate=cl["cl_ewa_ate"], ewa_yae=cl["cl_ewa_yae"])
            print(json.dumps({k: v for k, v in row.items() if k != "selection_report"}), flush=True)
            rows.append(row)

        # compact scans vs raw frames on the adaptive route, same frames and priors
        compact_vs_raw = None
        if "adaptive" in cfg.selections:
            route_path = out / "routes" / "adaptive.db"
            with Route.open(route_path) as route:
                targets = RouteTargets(route, method, cache_nodes=8)
                T_w_b_nodes = bagio.interpolate_pose(gt_t, gt_T, np.clip(route.stamps, gt_t[0], gt_t[-1]))
                tn = _target_nodes(T_w_b_rep, T_w_b_nodes, delta)
                raw_cache: dict[int, object] = {}
                e_c, e_r = [], []
                for k, j in enumerate(tqdm(keep, desc="compact vs raw", disable=not progress, leave=False)):
                    n = int(tn[k])
                    T_true = invert(T_w_b_nodes[n] @ T_bl) @ T_w_b_rep[k] @ T_br
                    if n not in raw_cache:
                        raw_cache.clear()
                        raw_cache[n] = method.prepare_target(_deskewed(teach, sensors, sensors.lidar.topic, track,
                                                                       int(route.frame_indices[n])))
                    prior = T_true @ perturb[k]
                    e_c.append(relative_pose_error(T_true, method.register(targets.target(n), radars[int(j)],
                                                                           prior).T_l_r))
                    e_r.append(relative_pose_error(T_true, method.register(raw_cache[n], radars[int(j)],
                                                                           prior).T_l_r))
                e_c, e_r = np.asarray(e_c), np.asarray(e_r)
                compact_vs_raw = {"frames": len(keep), "compact_ate_m": round(float(e_c[:, 0].mean()), 4),
                                  "raw_ate_m": round(float(e_r[:, 0].mean()), 4),
                                  "compact_yae_deg": round(float(e_c[:, 1].mean()), 3),
                                  "raw_yae_deg": round(float(e_r[:, 1].mean()), 3)}
                print(json.dumps({"compact_vs_raw": compact_vs_raw}), flush=True)

    result = {"benchmark": "nodes", "config": asdict(cfg), "git_revision": git_revision(),
              "teach_odometry": track.source, "odometry_s": round(odo_s, 1),
              "route_length_m": round(track.path_length_m(), 1), "evaluated_frames": len(keep),
              "definition": "ate_m/yae_deg/ewa_*: from the closed-loop repeat (ltr2 repeat, CMR; ATE/YAE of the "
                            "driven path) when accuracy_from is closed_loop, else open loop; openloop_*: CMR "
                            "registration of every stride-th repeat radar frame to the node the switch rule "
                            "targets on ground truth, prior = truth moved by N(0, prior_sigma), mean "
                            "translation/yaw error of the localized radar pose",
              "methods": rows, "compact_vs_raw": compact_vs_raw}
    write_json(out / "results.json", result, default=str)
    plot_storage(out / "storage.png", rows, route_plots)
    return result


def _closed_loop_row(cfg: NodeBenchConfig, route_path: Path, teach_bag: Path, out: Path, nodes: int,
                     progress: bool) -> dict:
    """Repeat one route closed loop with the CMR; the ``cl_*`` fields of its row."""
    from ltr2_gtsam.node_selection import ewa
    from ltr2_ros.closed_loop import ClosedLoopConfig, run_closed_loop, teach_ground_truth

    teach_ground_truth(route_path, teach_bag)
    r = run_closed_loop(ClosedLoopConfig(route=str(route_path), scenario=cfg.scenario, seed=cfg.seed,
                                         method="cmr", checkpoint=cfg.checkpoint), out, progress=progress)
    ok = r.ate_m is not None and r.yae_deg is not None
    return {"cl_success": r.success, "cl_failure": r.failure, "cl_ate_m": r.ate_m,
            "cl_yae_deg": r.yae_deg, "cl_max_run_distance_m": r.max_run_distance_m,
            "cl_localization_error_m": r.localization_error_m,
            "cl_ewa_ate": round(ewa(r.ate_m, nodes, 1.0), 3) if ok else None,
            "cl_ewa_yae": round(ewa(r.yae_deg, nodes, 1.0), 3) if ok else None}


def plot_storage(path: Path, rows: list[dict], route_plots: dict) -> None:
    """The paper's storage figure: each selection's nodes on the route, coloured by density."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ltr2_ros.route_report import node_density_per_10m

    n = len(rows)
    cols = min(4, n)
    nrows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4.5 * cols, 4.0 * nrows), squeeze=False)
    vmax = max(float(node_density_per_10m(route_plots[r["selection"]][0]).max()) for r in rows)
    for ax, row in zip(axes.ravel(), rows, strict=False):
        poses, odo = route_plots[row["selection"]]
        ax.plot(odo[:, 0, 3], odo[:, 1, 3], "-", color="0.8", lw=1)
        sc = ax.scatter(poses[:, 0, 3], poses[:, 1, 3], c=node_density_per_10m(poses), s=6, cmap="viridis",
                        vmin=0, vmax=vmax)
        if row["accuracy_from"] == "closed_loop" and row["ate_m"] is not None:
            acc = (f"closed loop {'ok' if row['cl_success'] else 'failed'}: ATE {row['ate_m']:.3f} m, "
                   f"YAE {row['yae_deg']:.2f}°, EWA {row['ewa_ate']:.2f}/{row['ewa_yae']:.3f}")
        else:
            acc = (f"open loop: ATE {row['openloop_ate_m']:.3f} m, YAE {row['openloop_yae_deg']:.2f}°, "
                   f"EWA {row['openloop_ewa_ate']:.2f}/{row['openloop_ewa_yae']:.3f}")
        ax.set_title(f"{row['selection']}: {row['nodes']} nodes, {row['storage_mb']:.1f} MB\n{acc}", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.colorbar(sc, ax=axes.ravel().tolist(), label="nodes per 10 m", shrink=0.6)
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
