"""Open-loop registration benchmark (``ltr2 bench openloop``).

Records (or reuses) a teach and a repeat bag of a scenario, pairs each repeat radar frame
with the teach LiDAR frame nearest *ahead* of it within 3 m (ground truth, ``ltr2_cmr.pairing``), gives every
method the same prior — the true ``T_l_r`` perturbed by σ_t per horizontal axis and σ_yaw,
plus an extra yaw noise level — and measures RTE, RYE, success rate and time per frame.
It also measures the Doppler ego-speed error of every evaluated radar frame and, with
``bound``, each pair's radar-noise Cramér-Rao bound (``ltr2_cmr.noise_bound``): the floor an
estimator that knew each radar point's teach surface would reach, beside the methods.

Teach LiDAR frames are deskewed with ground truth to their header stamp (what a teach
graph built with good odometry holds); repeat radar frames are used as recorded.
Pure Python: bags through ``ltr2_cmr.bagio``, no ROS master.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_cmr.pairing import pair_ahead, pair_at_offsets, perturb_prior
from ltr2_core.atomic import atomic_path, write_json, write_text
from ltr2_core.metrics import percentile_summary, relative_pose_error, signed_translation_error, summarize_errors

DEFAULT_METHODS = ("icp", "gicp", "ndt", "vgicp", "adpgicp")  #: classical; add cmr, cmr-no-intensity


@dataclass
class OpenLoopConfig:
    scenario: str
    seed: int = 100
    length_m: float | None = None
    methods: list[str] = field(default_factory=lambda: list(DEFAULT_METHODS))
    yaw_noise_deg: list[float] = field(default_factory=lambda: [0.0, 5.0, 15.0, 30.0])
    sigma_t_m: float = 0.25  #: prior noise per horizontal axis
    sigma_yaw_deg: float = 2.0  #: nominal prior yaw noise
    max_pair_distance_m: float = 3.0
    #: instead of the nearest LiDAR frame ahead, the one nearest to a distance drawn from this
    #: range ahead of the radar (negative: behind), as the CMR's training pairs are drawn
    pair_ahead_m: tuple[float, float] | None = None
    stride: int = 5  #: evaluate every stride-th repeat radar frame
    max_pairs: int | None = None
    prior_seed: int = 0
    bag_dir: str | None = None  #: where bags are recorded or reused (default OUT/bags)
    checkpoints: dict[str, str] = field(default_factory=dict)  #: learned method -> checkpoint (default shipped)
    registration_overrides: dict[str, Any] = field(default_factory=dict)  #: e.g. {"cmr_plane.iterations": 0}
    #: also compute each pair's radar-noise Cramér-Rao bound (``ltr2_cmr.noise_bound``)
    bound: bool = False
    #: torch CPU threads for the learned methods: 1, as the repeat node and the closed loop run
    #: them (two threads on two busy cores took 2.2 s a frame against 74 ms); 0: torch's own
    torch_threads: int = 1


@dataclass
class Pair:
    radar_index: int  #: index among the evaluated repeat radar frames
    lidar_index: int  #: index of the teach LiDAR message
    T_true: np.ndarray  #: true T_l_r


@dataclass(kw_only=True)
class OpenLoopResult:
    """The benchmark's outcome: what the CLI, the demo and the benchmarks read.

    The JSON fields are ``results.json``'s keys in the file's order (``bound`` only with
    ``OpenLoopConfig.bound``); :meth:`to_json` gives its content. The per-pair arrays behind the
    summary (``raw``, ``T_true``, ``bound_rows``) go to ``pairs.npz`` and ``errors.png`` only.
    """

    benchmark: str = "openloop"
    scenario: str
    seed: int
    length_m: float
    pairs: int
    teach_lidar_frames_used: int
    methods: list[str]
    results: dict[str, dict[str, dict[str, Any]]]  #: method -> yaw noise level -> summary
    doppler: dict[str, Any]  #: the Doppler ego-speed error over the evaluated radar frames
    bound: dict[str, Any] | None = None  #: the radar-noise bound's summary, with ``OpenLoopConfig.bound``
    wall_seconds: float
    checkpoints: dict[str, dict[str, str]]
    bags: dict[str, str]
    git_revision: str
    config: dict[str, Any]  #: the open-loop, registration and Doppler configs (and the bound's)
    #: per method and level, every pair's errors, times and priors (and ``_prepare_ms`` per method)
    raw: dict[str, Any] = field(repr=False, metadata={"json": False})
    T_true: np.ndarray = field(repr=False, metadata={"json": False})  #: (pairs, 4, 4) true T_l_r
    #: (pairs, 3): each pair's bound E|e_xy| m, E|e_yaw| deg and points; (0, 3) without the bound
    bound_rows: np.ndarray = field(repr=False, metadata={"json": False})

    def to_json(self) -> dict[str, Any]:
        """``results.json``'s content: the JSON fields by name, in declaration order (values as held)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.metadata.get("json", True) and not (f.name == "bound" and self.bound is None)}


def write_outputs(out: Path, result: OpenLoopResult) -> None:
    """results.json, tables.md, pairs.npz and errors.png, each written whole or not at all
    (a temporary file renamed into place), so a reader never sees half a result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    write_json(out / "results.json", result.to_json(), indent=1)
    methods = result.methods
    levels = [f"{x:g}" for x in result.config["openloop"]["yaw_noise_deg"]]
    lines = [f"# Open-loop registration: {result.scenario} (seed {result.seed}, "
             f"{result.length_m:.0f} m, {result.pairs} pairs)", ""]
    for metric, unit in [("rte_m", "m"), ("rye_deg", "deg"), ("success_rate", ""), ("ms_per_frame_median", "ms")]:
        lines += [f"## {metric}" + (f" [{unit}]" if unit else ""), "",
                  "| method | " + " | ".join(f"yaw noise {lv}°" for lv in levels) + " |",
                  "|---|" + "---|" * len(levels)]
        for m in methods:
            cells = []
            for lv in levels:
                r = result.results[m][lv]
                v = r[metric]
                if metric in ("rte_m", "rye_deg"):
                    std = r[metric.replace("_m", "_std_m").replace("_deg", "_std_deg")]
                    cells.append(f"{v:.3f} ± {std:.3f}")
                elif metric == "success_rate":
                    cells.append(f"{v:.1%}")
                else:
                    cells.append(f"{v:.1f} (p95 {r['ms_per_frame_p95']:.1f})")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    if result.bound is not None:
        b = result.bound
        lines += ["## Radar-noise bound (`--bound`)", "",
                  f"An efficient estimator that knew which teach surface each radar point lies on: planar RTE "
                  f"{b['rte_xy_m']:.4f} m (median {b['rte_xy_median_m']:.4f}), RYE {b['rye_deg']:.3f}° "
                  f"(median {b['rye_median_deg']:.3f}) over the {b['observable_fraction']:.1%} of pairs that "
                  f"observe x, y and yaw ({b['points_median']:.0f} radar points on planes, median).", "",
                  "| method | " + " | ".join(f"planar RTE @ {lv}°" for lv in levels) + " |",
                  "|---|" + "---|" * len(levels)]
        for m in methods:
            cells = " | ".join(f"{result.results[m][lv]['rte_xy_m']:.4f}" for lv in levels)
            lines.append(f"| {m} | {cells} |")
        lines.append("")
    dop = result.doppler
    lines += ["## Doppler ego-speed error", "",
              f"median {dop['speed_error_median_mps']:.3f} m/s, p95 {dop['speed_error_p95_mps']:.3f} m/s over "
              f"{dop['frames']} frames ({dop['valid_fraction']:.1%} valid estimates)", ""]
    write_text(out / "tables.md", "\n".join(lines))
    # every pair's numbers, for analyses the summary does not hold (errors against the offset)
    per_pair = {f"{m}/{lv}/{k}": np.asarray(v) for m in methods for lv in levels
                for k, v in result.raw[m][lv].items()}
    if len(result.bound_rows):
        per_pair |= {"bound/trans_xy": result.bound_rows[:, 0], "bound/yaw": result.bound_rows[:, 1],
                     "bound/points": result.bound_rows[:, 2]}
    with atomic_path(out / "pairs.npz", overwrite=True) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, T_true=result.T_true, **per_pair)  # a file object: no ".npz" appended

    raw = result.raw
    fig, axes = plt.subplots(2, len(levels), figsize=(4 * len(levels), 7), squeeze=False)
    for k, lv in enumerate(levels):
        for m in methods:
            t = np.asarray(raw[m][lv]["trans"])
            y = np.asarray(raw[m][lv]["yaw"])
            axes[0, k].hist(np.clip(t, 0, 2.0), bins=40, range=(0, 2.0), histtype="step", label=m)
            axes[1, k].hist(np.clip(y, 0, 20.0), bins=40, range=(0, 20.0), histtype="step", label=m)
        axes[0, k].set_title(f"extra yaw noise {lv}°")
        axes[0, k].set_xlabel("RTE [m] (clipped at 2)")
        axes[1, k].set_xlabel("RYE [deg] (clipped at 20)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{result.scenario}: error distributions over {result.pairs} pairs")
    fig.tight_layout()
    with atomic_path(out / "errors.png", overwrite=True) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def summarize(raw: dict, methods: list[str], levels: list[str]) -> dict:
    out: dict = {}
    for m in methods:
        out[m] = {}
        for lv in levels:
            r = raw[m][lv]
            s = summarize_errors(np.asarray(r["trans"]), np.asarray(r["yaw"]))
            ms = percentile_summary(np.asarray(r["ms"]), (50, 95))
            ok = np.asarray(r["success"], dtype=bool)
            ok_s = summarize_errors(np.asarray(r["trans"])[ok], np.asarray(r["yaw"])[ok])
            exyz = np.asarray(r["err_xyz"], dtype=float).reshape(-1, 3)
            out[m][lv] = {
                "rte_m": s.rte_m, "rte_std_m": s.rte_std_m, "rye_deg": s.rye_deg, "rye_std_deg": s.rye_std_deg,
                "rte_median_m": s.rte_median_m, "rye_median_deg": s.rye_median_deg,
                "success_rate": float(ok.mean()) if ok.size else float("nan"),
                "rte_successful_m": ok_s.rte_m, "rye_successful_deg": ok_s.rye_deg,
                "prior_rte_m": float(np.mean(r["prior_trans"])), "prior_rye_deg": float(np.mean(r["prior_yaw"])),
                "ms_per_frame_median": ms["p50"], "ms_per_frame_p95": ms["p95"],
                "prepare_ms_median": percentile_summary(np.asarray(raw[m]["_prepare_ms"]), (50,))["p50"],
                "pairs": s.count,
                # per axis of the true radar frame (x forward, y left, z up): mean (bias) and RMS
                "err_mean_xyz_m": [round(float(v), 4) for v in exyz.mean(0)] if len(exyz) else [],
                "err_rms_xyz_m": [round(float(v), 4) for v in np.sqrt((exyz ** 2).mean(0))] if len(exyz) else [],
                # the planar part of the RTE (x, y of the true radar frame): what the bound compares with
                "rte_xy_m": float(np.linalg.norm(exyz[:, :2], axis=1).mean()) if len(exyz) else float("nan"),
            }
    return out


def bound_settings(radar_cfg) -> tuple:
    """The bound's radar noise (the sensor config's: a fraction of its resolution cell, as the
    simulator draws it) and its plane settings (``ltr2_cmr.noise_bound`` defaults)."""
    from ltr2_cmr.noise_bound import BoundConfig, RadarNoise

    noise = RadarNoise.from_resolution(radar_cfg.position_noise_fraction, radar_cfg.range_resolution_m,
                                       radar_cfg.azimuth_resolution_deg, radar_cfg.elevation_resolution_deg)
    return noise, BoundConfig()


def _pair_bounds(lidar, pair_ids: list[int], pairs: list[Pair], radar: dict, r_idx: np.ndarray, noise,
                 bound_cfg) -> dict[int, tuple[float, float, int]]:
    """The radar-noise bound of each pair on one teach LiDAR frame (one KD-tree for them all)."""
    from scipy.spatial import cKDTree

    from ltr2_cmr.noise_bound import planar_bound

    pts = np.asarray(lidar.points, dtype=float)
    pts = pts[np.all(np.isfinite(pts), 1)]
    tree = cKDTree(pts) if len(pts) else None
    out = {}
    for n in pair_ids:
        b = planar_bound(pts, radar[int(r_idx[pairs[n].radar_index])].points, pairs[n].T_true, noise, bound_cfg,
                         tree=tree)
        out[n] = (b.expected_translation_m, b.expected_yaw_deg, b.points)
    return out


def summarize_bound(rows: list[tuple[float, float, int]]) -> dict:
    """Means over the pairs whose pose the radar's planes observe at all (the rest counted)."""
    a = np.asarray(rows, dtype=float).reshape(-1, 3)
    ok = np.isfinite(a[:, 0]) & np.isfinite(a[:, 1])
    b = a[ok]
    nan = float("nan")
    return {
        "what": "E|error| of an efficient unbiased estimator, radar noise only, oracle association (a floor)",
        "rte_xy_m": float(b[:, 0].mean()) if len(b) else nan,
        "rte_xy_median_m": float(np.median(b[:, 0])) if len(b) else nan,
        "rye_deg": float(b[:, 1].mean()) if len(b) else nan,
        "rye_median_deg": float(np.median(b[:, 1])) if len(b) else nan,
        "observable_fraction": float(ok.mean()) if len(a) else nan,
        "points_median": float(np.median(a[:, 2])) if len(a) else nan,
    }


def evaluate_pair(method, target, radar, T_true: np.ndarray, prior: np.ndarray, sink: dict) -> None:
    res = method.register(target, radar, prior)
    t_err, y_err = relative_pose_error(T_true, res.T_l_r)
    # the signed error in the true radar frame (x forward, y left, z up): a bias shows here
    sink["err_xyz"].append(signed_translation_error(T_true, res.T_l_r).tolist())
    pt, py = relative_pose_error(T_true, prior)
    sink["trans"].append(t_err)
    sink["yaw"].append(y_err)
    sink["success"].append(bool(res.success))
    sink["ms"].append(float(res.time_ms))
    sink["prior_trans"].append(pt)
    sink["prior_yaw"].append(py)




# --------------------------------------------------------------------------- the run


def bag_paths(cfg: OpenLoopConfig, bag_dir: Path, length: float) -> dict[str, Path]:
    """Where the benchmark records or finds the teach and repeat bags of a configuration."""
    stem = f"{cfg.scenario}_s{cfg.seed}_l{length:g}"
    return {phase: bag_dir / f"{stem}_{phase}.bag" for phase in ("teach", "repeat")}


def ensure_bags(cfg: OpenLoopConfig, bag_dir: Path, length: float, progress: bool = True) -> dict[str, Path]:
    """Record the teach and repeat bags unless a complete recording of them exists
    (:func:`ltr2_sim.record.recorded_bag_problem`: the meta says complete, and matches the
    bag's size and digest and this configuration)."""
    from ltr2_sim.record import record, recorded_bag_problem

    paths = bag_paths(cfg, bag_dir, length)
    for phase, path in paths.items():
        if recorded_bag_problem(path, {"scenario": cfg.scenario, "seed": cfg.seed, "phase": phase}) is None:
            continue
        # overwrite: what is there is an incomplete or other recording (record() refuses a non-bag)
        record(cfg.scenario, cfg.seed, path, phase, length, progress=progress, overwrite=True)
    return paths


def run_openloop(cfg: OpenLoopConfig, out: Path, progress: bool = True) -> OpenLoopResult:
    """The whole benchmark; writes results.json, tables.md, errors.png under ``out``."""
    from tqdm import tqdm

    from ltr2_cmr import bagio
    from ltr2_cmr.deskew import deskew
    from ltr2_cmr.doppler import estimate_ego_velocity, load_doppler_config
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_core.provenance import git_revision
    from ltr2_sim.config import load_sim_config
    from ltr2_sim.scenarios import validate

    _, length = validate(cfg.scenario, cfg.length_m, "teach")
    out.mkdir(parents=True, exist_ok=True)
    bag_dir = Path(cfg.bag_dir) if cfg.bag_dir else out / "bags"
    bag_dir.mkdir(parents=True, exist_ok=True)
    bags = ensure_bags(cfg, bag_dir, length, progress)
    sensors = load_sim_config()
    reg_cfg = load_registration_config(overrides=dict(cfg.registration_overrides))
    dop_cfg = load_doppler_config()
    methods = {name: build_registration(name, reg_cfg, checkpoint=cfg.checkpoints.get(name)) for name in cfg.methods}
    torch = sys.modules.get("torch")  # loaded by the learned methods only
    if torch is not None and cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    levels = [f"{x:g}" for x in cfg.yaw_noise_deg]

    with bagio.Bag(bags["teach"]) as teach, bagio.Bag(bags["repeat"]) as repeat:
        ext = bagio.read_extrinsics(teach)
        T_bl, T_br = ext[sensors.lidar.frame_id], ext[sensors.radar.frame_id]
        gt_t_teach, gt_T_teach, _ = bagio.read_odometry(teach, "/ground_truth/odom")
        gt_t_rep, gt_T_rep, _ = bagio.read_odometry(repeat, "/ground_truth/odom")
        lidar_stamps = bagio.topic_stamps(teach, sensors.lidar.topic, source="header")
        radar_stamps = bagio.topic_stamps(repeat, sensors.radar.topic, source="header")
        keep_l = (lidar_stamps >= gt_t_teach[0]) & (lidar_stamps <= gt_t_teach[-1])
        keep_r = (radar_stamps >= gt_t_rep[0]) & (radar_stamps <= gt_t_rep[-1])
        T_wl = np.full((len(lidar_stamps), 4, 4), np.nan)
        T_wl[keep_l] = bagio.interpolate_pose(gt_t_teach, gt_T_teach, lidar_stamps[keep_l]) @ T_bl
        r_idx = np.flatnonzero(keep_r)[:: max(cfg.stride, 1)]
        T_wr = bagio.interpolate_pose(gt_t_rep, gt_T_rep, radar_stamps[r_idx]) @ T_br
        valid_l = np.flatnonzero(keep_l)
        if cfg.pair_ahead_m is None:
            pairs_local = pair_ahead(T_wr, T_wl[valid_l], cfg.max_pair_distance_m)
        else:
            pairs_local = pair_at_offsets(T_wr, T_wl[valid_l], cfg.pair_ahead_m, seed=cfg.prior_seed)
        pairs = [Pair(i, int(valid_l[j]), np.linalg.inv(T_wl[valid_l[j]]) @ T_wr[i]) for i, j in pairs_local]
        if cfg.max_pairs:
            pairs = pairs[: cfg.max_pairs]
        if not pairs:
            where = (f"within {cfg.max_pair_distance_m} m ahead" if cfg.pair_ahead_m is None else
                     f"{cfg.pair_ahead_m[0]:g}..{cfg.pair_ahead_m[1]:g} m ahead")
            raise RuntimeError(f"no radar frame of {bags['repeat']} has a teach LiDAR frame {where}")

        # Radar frames of the evaluated pairs (small: ~300 points each), read in one pass.
        wanted = {int(r_idx[p.radar_index]) for p in pairs}
        radar: dict[int, object] = {}
        for k, frame in enumerate(bagio.iter_radar(repeat, sensors.radar, "pcl")):
            if k in wanted:
                radar[k] = frame

        # Doppler ego-speed against ground truth for every evaluated radar frame.
        speed_err, vec_err, dop_valid = [], [], 0
        for k in sorted(wanted):
            est = estimate_ego_velocity(radar[k], dop_cfg)
            # True radar velocity from the derivative of the ground-truth radar pose (exact,
            # whatever the recorded twist holds).
            t = radar[k].stamp
            T_a, T_b = bagio.interpolate_pose(gt_t_rep, gt_T_rep, np.array([t - 0.01, t + 0.01]), clamp_s=0.05) @ T_br
            v_true = T_a[:3, :3].T @ (T_b[:3, 3] - T_a[:3, 3]) / 0.02
            if est.valid:
                dop_valid += 1
                speed_err.append(abs(np.linalg.norm(est.velocity) - np.linalg.norm(v_true)))
                vec_err.append(float(np.linalg.norm(est.velocity - v_true)))

        # Same priors for every method: one seeded draw per pair and noise level.
        rng = np.random.default_rng(cfg.prior_seed)
        priors = {lv: [perturb_prior(p.T_true, rng, cfg.sigma_t_m, cfg.sigma_yaw_deg, float(lv)) for p in pairs]
                  for lv in levels}
        raw = {m: {lv: {k: [] for k in ("trans", "yaw", "success", "ms", "prior_trans", "prior_yaw", "err_xyz")}
                   for lv in levels} | {"_prepare_ms": []} for m in methods}

        by_lidar: dict[int, list[int]] = {}
        for n, p in enumerate(pairs):
            by_lidar.setdefault(p.lidar_index, []).append(n)
        bound_of: dict[int, tuple[float, float, int]] = {}  # per pair: E|e_xy| m, E|e_yaw| deg, points
        noise, bound_cfg = bound_settings(sensors.radar)
        pose_at = lambda ts: bagio.interpolate_pose(gt_t_teach, gt_T_teach, ts, clamp_s=0.2) @ T_bl  # noqa: E731
        start = time.perf_counter()
        bar = tqdm(total=len(pairs), desc=f"openloop {cfg.scenario}", unit="pair", disable=not progress)
        for li in sorted(by_lidar):
            lidar = deskew(bagio.lidar_at(teach, sensors.lidar, li), pose_at)
            if cfg.bound:
                bound_of.update(_pair_bounds(lidar, by_lidar[li], pairs, radar, r_idx, noise, bound_cfg))
            for name, method in methods.items():
                target = method.prepare_target(lidar)
                raw[name]["_prepare_ms"].append(float(getattr(target, "prepare_ms", float("nan"))))
                for n in by_lidar[li]:
                    frame = radar[int(r_idx[pairs[n].radar_index])]
                    for lv in levels:
                        evaluate_pair(method, target, frame, pairs[n].T_true, priors[lv][n], raw[name][lv])
            bar.update(len(by_lidar[li]))
        bar.close()
        wall = time.perf_counter() - start
        bound_rows = [bound_of[n] for n in range(len(pairs))] if cfg.bound else []

    result = OpenLoopResult(
        scenario=cfg.scenario,
        seed=cfg.seed,
        length_m=length,
        pairs=len(pairs),
        teach_lidar_frames_used=len(by_lidar),
        methods=list(methods),
        results=summarize(raw, list(methods), levels),
        doppler={
            "frames": len(wanted),
            "valid_fraction": dop_valid / max(len(wanted), 1),
            "speed_error_median_mps": percentile_summary(np.asarray(speed_err), (50,))["p50"],
            "speed_error_p95_mps": percentile_summary(np.asarray(speed_err), (95,))["p95"],
            "velocity_error_median_mps": percentile_summary(np.asarray(vec_err), (50,))["p50"],
        },
        bound=summarize_bound(bound_rows) if cfg.bound else None,
        wall_seconds=round(wall, 1),
        checkpoints={name: {"path": str(m.checkpoint), "config_hash": m.config_hash}
                     for name, m in methods.items() if hasattr(m, "checkpoint")},
        bags={k: str(v) for k, v in bags.items()},
        git_revision=git_revision(),
        config={"openloop": asdict(cfg), "registration": reg_cfg.model_dump(mode="json"),
                "doppler": dop_cfg.model_dump(mode="json"),
                **({"bound": {"radar_noise": noise.model_dump(), "planes": bound_cfg.model_dump()}}
                   if cfg.bound else {})},
        raw=raw,
        T_true=np.stack([p.T_true for p in pairs]),
        bound_rows=np.asarray(bound_rows, dtype=float).reshape(-1, 3),
    )
    write_outputs(out, result)
    return result
