"""Sweep lambda (L_ft = lambda L_SSIM + (1 - lambda) L_geo, eq. 17) and the anchor weight beta on
one route's sample library: the paper gives no lambda, and the anchor term is ours.

Each setting fine-tunes a copy of the route (library and history as they are; the original is
never written) from the same checkpoint with the same seed, and reports the gate's numbers:
the held-out positive frames' error against the repeat's accepted poses (what the robot can
see), the negative frames' self-assessed drift of the full registration, and, on a simulated
route, both against the truth (the held-out positives' true error is the absolute alignment
the consistency terms alone cannot see). Writes OUT/sweep.json, OUT/sweep.md, OUT/sweep.png.

    python3 benchmarks/finetune_lambda_sweep.py --route R.db --out runs/lambda_sweep \\
        --lambdas 0 0.5 1 --anchors 1 0 --epochs 10
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any


def main(argv: list[str] | None = None) -> int:
    from ltr2_core.validate import OneLineParser, existing_file, number

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--route", type=existing_file, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--lambdas", type=number(float, ge=0.0, le=1.0), nargs="+", default=[0.0, 0.5, 1.0])
    ap.add_argument("--anchors", type=number(float, ge=0.0), nargs="+", default=[1.0],
                    help="anchor weights beta; with more than one, each is run at the first lambda")
    ap.add_argument("--epochs", type=number(int, ge=1), default=None)
    ap.add_argument("--checkpoint", type=existing_file, default=None,
                    help="start from (default: the route's active checkpoint)")
    ns = ap.parse_args(argv)

    from ltr2_cmr.finetune.config import load_finetune_config
    from ltr2_cmr.finetune.pipeline import FinetunePipeline
    from ltr2_core.provenance import git_revision

    settings = [(lam, ns.anchors[0]) for lam in ns.lambdas] + [(ns.lambdas[0], b) for b in ns.anchors[1:]]
    rows: list[dict[str, Any]] = []
    ns.out.mkdir(parents=True, exist_ok=True)
    for lam, beta in settings:
        work = ns.out / f"lambda{lam:g}_beta{beta:g}"
        work.mkdir(exist_ok=True)
        route = work / "route.db"
        shutil.copyfile(ns.route, route)
        for side in (".checkpoints",):  # the history's files, where the copy's history names them
            src = ns.route.with_name(ns.route.name + side)
            if src.is_dir() and not route.with_name(route.name + side).exists():
                shutil.copytree(src, route.with_name(route.name + side))
        cfg = load_finetune_config(overrides={"train.ssim_weight": lam, "train.anchor_weight": beta})
        t0 = time.perf_counter()
        res = FinetunePipeline(route, cfg, work / "out", checkpoint=ns.checkpoint,
                               log=lambda m: print(f"  {m}", flush=True)).train(ns.epochs)
        g = res["gate"]
        rows.append({"lambda": lam, "beta": beta, "seconds": round(time.perf_counter() - t0, 1),
                     "passed": g["passed"], "heldout": g.get("heldout"), "negatives": g.get("negatives"),
                     "final_loss": res["history"][-1] if res["history"] else None})
        print(json.dumps(rows[-1]), flush=True)
    doc = {"benchmark": "finetune_lambda_sweep", "route": str(ns.route), "epochs": ns.epochs,
           "git_revision": git_revision(), "rows": rows}
    (ns.out / "sweep.json").write_text(json.dumps(doc, indent=2))
    lines = ["| lambda | beta | held-out error old -> new (m) | held-out true error old -> new (m) | "
             "negatives drift old -> new (m) | negatives true error old -> new (m) | gate | s |",
             "|---|---|---|---|---|---|---|---|"]

    def arrow(d: dict[str, Any] | None, a: str, b: str) -> str:
        d = d or {}
        return f"{d.get(a, '/')} -> {d.get(b, '/')}"

    for r in rows:
        lines.append(f"| {r['lambda']:g} | {r['beta']:g} | {arrow(r['heldout'], 'old_m', 'new_m')} | "
                     f"{arrow(r['heldout'], 'old_true_m', 'new_true_m')} | "
                     f"{arrow(r['negatives'], 'old_drift_m', 'new_drift_m')} | "
                     f"{arrow(r['negatives'], 'old_true_error_m', 'new_true_error_m')} | "
                     f"{'passed' if r['passed'] else 'refused'} | {r['seconds']} |")
    (ns.out / "sweep.md").write_text("\n".join(lines) + "\n")
    _plot(ns.out / "sweep.png", rows)
    print("\n".join(lines))
    return 0


def _plot(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for key, sub, label in (("negatives", "new_true_error_m", "negatives: true error"),
                            ("negatives", "new_drift_m", "negatives: self-assessed drift"),
                            ("heldout", "new_true_m", "held-out positives: true error"),
                            ("heldout", "new_m", "held-out positives: error vs accepted pose")):
        pts = [(r["lambda"], (r[key] or {}).get(sub)) for r in rows if r["beta"] == rows[0]["beta"]]
        pts = [(x, y) for x, y in pts if y is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="o", label=label)
    ax.set_xlabel("lambda (SSIM weight)")
    ax.set_ylabel("m (after fine-tuning)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
