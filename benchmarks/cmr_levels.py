"""What each pose level of the CMR network does to its prior's error (issue: CMR network).

Pairs from simulator teach/repeat bags (the checkpoint's own ``train.data`` pairing: each
repeat radar frame with a teach LiDAR frame 0-5 m ahead), three prior regimes with fixed
seeds, and for each the mean translation / rotation error after every level (coarse ->
fine; the loss's per-level statistics) next to the prior's:

- ``exact``: the true pose (a registration should stay there);
- ``tracking``: N(0, 0.07 m) per horizontal axis and N(0, 1 deg) of yaw, the size of the
  graph's prediction in closed loop;
- ``nominal``: 0.25 m and 5 deg, the small configs' training and validation sigmas (fixed
  here, so that checkpoints trained otherwise are compared on the same priors).

For the priors that are off it also gives each level's correction gains in x, y and yaw: the
slope of the correction the level's pose made on the one the prior needed (1: the prior's
error removed, 0: kept). ``--extra-refinements N`` builds each network with N extra
refinement levels, copies of its finest level where the checkpoint has none (untrained).
Per regime, the output's forward and sideways bias in bins of the pair's offset (how far
ahead of the radar frame its LiDAR frame is). ``--pair-offsets LO HI`` pairs every
checkpoint's data at offsets drawn from LO..HI m ahead (negative: the LiDAR frame behind)
instead of its own ``train.data.pair_ahead_m``, binned per metre: how the bias depends on an
offset the network was or was not trained on.

  scripts/env.sh python3 benchmarks/cmr_levels.py --checkpoint A.pt [--checkpoint B.pt ...] \\
      --data runs/val_bags --cache runs/train/cache [--pairs 120] [--extra-refinements N] \\
      [--pair-offsets -3 5] --out runs/bench/cmr_levels.json

Writes the JSON (config included) and, beside it, a PNG of the per-level translation errors.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

REGIMES = {  # name: (sigma_t_m per horizontal axis, sigma_yaw_deg, sigma_z_m, sigma_roll_pitch_deg)
    "exact": (0.0, 0.0, 0.0, 0.0),
    "tracking": (0.07, 1.0, 0.0, 0.0),
    "nominal": (0.25, 5.0, 0.02, 1.0),
}


def load_network(checkpoint: str, extra_refinements: int | None = None):
    """The checkpoint's network; with ``extra_refinements``, built with that many extra levels,
    those it lacks filled with copies of its finest level (``extra_level_init``), untrained."""
    from ltr2_cmr.cmr.checkpoint import load_checkpoint, load_model
    from ltr2_cmr.cmr.export import extended_network
    from ltr2_cmr.cmr.model import build_model

    if extra_refinements is None:
        return load_model(checkpoint)
    ck = load_checkpoint(checkpoint)
    cfg, state = extended_network(ck, extra_refinements)
    model = build_model(cfg)
    model.load_state_dict(state)
    return model.eval(), ck


def correction_gains(needed: np.ndarray, done: np.ndarray) -> list[float]:
    """Per axis (x, y, yaw): the slope of the correction a level made on the one the prior
    needed (1: all of the prior's error removed, 0: the prior kept)."""
    return [round(float(np.polyfit(needed[:, a], done[:, a], 1)[0]), 3) for a in range(needed.shape[1])]


OFFSET_BINS_M = (-1.0, 0.5, 1.5, 2.5, 3.5, 6.0)  #: bins for the 0-5 m pairs the small configs train on


def offset_bins(pair_offsets: tuple[float, float] | None) -> tuple[float, ...]:
    """Bin edges for the bias table: per metre over ``pair_offsets`` (and the pairing's 0.3 m
    tolerance), else :data:`OFFSET_BINS_M`."""
    if pair_offsets is None:
        return OFFSET_BINS_M
    lo, hi = np.floor(pair_offsets[0] - 0.3), np.ceil(pair_offsets[1] + 0.3)
    return tuple(float(x) for x in np.arange(lo, hi + 0.5, 1.0))


def bias_by_offset(offsets: np.ndarray, err: np.ndarray, bins: tuple[float, ...] = OFFSET_BINS_M) -> list[dict]:
    """The output's signed error (true radar frame: x forward, y left) per bin of the pair's
    offset (how far ahead of the radar its LiDAR frame is): mean (bias) and RMS forward
    (``openloop_bias.bias_by_bin``, the open-loop benchmark's binning)."""
    from openloop_bias import bias_by_bin  # beside this script: benchmarks/ is on sys.path when it runs

    return bias_by_bin(offsets, err, bins)


def _xy_yaw(T: np.ndarray) -> np.ndarray:
    """(B, 4, 4) -> (B, 3): x, y (m) and yaw (deg) of each transform."""
    return np.column_stack([T[:, 0, 3], T[:, 1, 3], np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0]))])


def level_errors(checkpoint: str, data: list[str], cache: str, pairs: int, seed: int = 0,
                 extra_refinements: int | None = None, pair_offsets: tuple[float, float] | None = None) -> dict:
    """Per regime: the prior's and every level's mean errors over ``pairs`` evenly spaced pairs,
    and (priors that are off) every level's correction gains in x, y and yaw. ``pair_offsets``
    replaces the checkpoint's ``train.data.pair_ahead_m`` (the pairs, not the network)."""
    from ltr2_cmr.cmr.data import AugmentConfig, CMRDataset, DataConfig, build_cache, collate, discover_sources
    from ltr2_cmr.cmr.geometry import pose_to_matrix
    from ltr2_cmr.cmr.loss import CMRLoss
    from ltr2_core.metrics import relative_pose_error, signed_translation_error

    model, ck = load_network(checkpoint, extra_refinements)
    data_cfg = dict(ck["config"]["train"]["data"])
    if pair_offsets is not None:
        data_cfg["pair_ahead_m"] = tuple(pair_offsets)
    dcfg = DataConfig(**data_cfg)
    caches = [build_cache(s, dcfg, cache) for s in discover_sources(data)]
    levels = len(model.levels)
    loss = CMRLoss(level_weights=(1.0,) * levels)  # the statistics only; the weights do not enter them
    out: dict = {"checkpoint": checkpoint, "config_hash": ck["config_hash"], "extra_refinements_added":
                 extra_refinements, "pair_ahead_m": dcfg.pair_ahead_m, "regimes": {}}
    for name, (s_t, s_yaw, s_z, s_rp) in REGIMES.items():
        aug = AugmentConfig(sigma_t_m=s_t, sigma_yaw_deg=s_yaw, sigma_z_m=s_z, sigma_roll_pitch_deg=s_rp)
        ds = CMRDataset(caches, aug, train=False, seed=seed)
        idx = np.unique(np.linspace(0, len(ds) - 1, min(pairs, len(ds))).round().astype(int))
        stats: dict[str, list[float]] = {}
        prior_t, prior_r = [], []
        needed, done = [], [[] for _ in range(levels)]
        offsets, out_err = [], []  # per pair: how far ahead the LiDAR frame is; the output's error
        for j in range(0, len(idx), 8):
            batch = collate([ds[int(i)] for i in idx[j:j + 8]])
            with torch.no_grad():
                result = model(batch)
                _, st = loss(result, batch["T_delta"])
            for k, v in st.items():
                stats.setdefault(k, []).append(v * len(batch["T_delta"]))
            needed.append(_xy_yaw(batch["T_delta"].double().numpy()))  # the correction onto the truth
            T_out = result.T.double().numpy() @ batch["T_prior"].double().numpy()
            for T_t, T_o in zip(batch["T_true"].double().numpy(), T_out, strict=True):
                offsets.append(-T_t[0, 3])  # the teach LiDAR frame is ahead: the radar at -x in it
                out_err.append(signed_translation_error(T_t, T_o))  # in the true radar frame
            for lvl, (q, t) in enumerate(result.poses):
                done[lvl].append(_xy_yaw(pose_to_matrix(q, t).double().numpy()))
            for T_t, T_p in zip(batch["T_true"].double().numpy(), batch["T_prior"].double().numpy(), strict=True):
                e_t, e_r = relative_pose_error(T_t, T_p)
                prior_t.append(e_t)
                prior_r.append(e_r)
        n = len(idx)
        need = np.concatenate(needed)
        gains = ([correction_gains(need, np.concatenate(d)) for d in done] if s_t > 0 and s_yaw > 0 else None)
        out["regimes"][name] = {
            "sigmas": {"t_m": s_t, "yaw_deg": s_yaw, "z_m": s_z, "roll_pitch_deg": s_rp}, "pairs": int(n),
            "prior_trans_m": round(float(np.mean(prior_t)), 4), "prior_yaw_deg": round(float(np.mean(prior_r)), 3),
            "level_trans_m": [round(sum(stats[f"trans_err_m/l{i}"]) / n, 4) for i in range(levels)],
            "level_rot_deg": [round(sum(stats[f"rot_err_deg/l{i}"]) / n, 3) for i in range(levels)],
            "level_gain_x_y_yaw": gains,
            "output_bias_by_offset": bias_by_offset(np.asarray(offsets), np.asarray(out_err),
                                                   offset_bins(pair_offsets)),
        }
    return out


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(REGIMES), figsize=(5 * len(REGIMES), 4), sharey=False)
    for ax, name in zip(axes, REGIMES, strict=True):
        for r in results:
            reg = r["regimes"][name]
            (line,) = ax.plot(range(len(reg["level_trans_m"])), reg["level_trans_m"], "o-",
                              label=Path(r["checkpoint"]).name)
            ax.axhline(reg["prior_trans_m"], color=line.get_color(), ls=":", lw=1)
        ax.set_title(f"{name} prior (dotted: the prior's error)")
        ax.set_xlabel("pose level (0 = coarse association)")
        ax.set_ylabel("mean translation error (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    from ltr2_core.validate import OneLineParser, existing_file, number
    from ltr2_ros.cli_tools import existing_path

    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", type=existing_file, required=True)
    ap.add_argument("--data", nargs="+", type=existing_path, required=True,
                    help="teach/repeat bags or directories (held out)")
    ap.add_argument("--cache", default="runs/train/cache")
    ap.add_argument("--pairs", type=number(int, ge=1), default=120)
    ap.add_argument("--extra-refinements", type=number(int, ge=0, le=16), default=None,
                    help="build each network with this many extra refinement levels; those its checkpoint "
                         "lacks are copies of its finest level (untrained)")
    ap.add_argument("--pair-offsets", type=number(float, ge=-100.0, le=100.0), nargs=2, default=None,
                    metavar=("LO", "HI"),
                    help="pair every checkpoint's data with the LiDAR frame LO..HI m ahead of the radar "
                         "(negative: behind) instead of its own train.data.pair_ahead_m")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/cmr_levels.json"))
    args = ap.parse_args()
    args.data, args.checkpoint = [str(p) for p in args.data], [str(p) for p in args.checkpoint]
    if args.pair_offsets is not None and args.pair_offsets[0] >= args.pair_offsets[1]:
        ap.error(f"--pair-offsets: LO ({args.pair_offsets[0]}) must be below HI ({args.pair_offsets[1]})")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    results = [level_errors(c, args.data, args.cache, args.pairs, extra_refinements=args.extra_refinements,
                            pair_offsets=args.pair_offsets) for c in args.checkpoint]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": "cmr_levels", "data": args.data, "pairs": args.pairs, "pair_offsets_m": args.pair_offsets,
           "regimes": REGIMES,
           "results": results, "seconds": round(time.perf_counter() - t0, 1)}
    args.out.write_text(json.dumps(doc, indent=1))
    plot(results, args.out.with_suffix(".png"))
    for r in results:
        for name, reg in r["regimes"].items():
            print(f"{Path(r['checkpoint']).name:28s} {name:9s} prior {reg['prior_trans_m']:.3f} m "
                  f"{reg['prior_yaw_deg']:.2f} deg | levels " + " ".join(f"{x:.3f}" for x in reg["level_trans_m"])
                  + " m | " + " ".join(f"{x:.2f}" for x in reg["level_rot_deg"]) + " deg")
            print(f"{'':28s} {'':9s} output bias x / y by offset: " + "  ".join(
                f"{b['offset_m'][0]:g}-{b['offset_m'][1]:g} m ({b['pairs']}): {b['bias_x_m']:+.3f}/{b['bias_y_m']:+.3f}"
                for b in reg["output_bias_by_offset"]))
            if reg["level_gain_x_y_yaw"]:
                print(f"{'':28s} {'':9s} gains x / y / yaw per level: "
                      + "  ".join("/".join(f"{g:.2f}" for g in lv) for lv in reg["level_gain_x_y_yaw"]))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
