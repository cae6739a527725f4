"""The fine-tuning experiment (paper Tab. X, Sec. V-G) on the simulator: before and after.

For each case ``SCENARIO:SEED:LENGTH``: record the teach bag (teach world) and teach the route
(adaptive node selection, as a user would); repeat the changed world with the pre-trained
checkpoint in each repeat configuration (``radar+wheel``: the default, wheel odometry fused;
``radar``: ``--no-wheel``, the paper's radar alone), each run recorded into the route;
evaluate the runs (library grows); fine-tune when the decision rule fires; repeat again with
the route's active checkpoint. Rounds: while the default configuration's repeat after does not
reach the end and rounds remain, its run is evaluated and the library fine-tuned again. With
``--supervised`` a supervised drive (the simulator's pilot driving, the localization running
and recording) is added before the first evaluation, so the library covers the whole route
even when the first repeat stops early.

Control cases (``--control``) run the same way; the rule should not fire there, and when it
does the repeat after must not be worse.

Every step is a CLI call (``ltr2 sim record``, ``ltr2 teach``, ``ltr2 repeat``,
``ltr2 finetune``), logged under the case folder, and skipped when its output exists, so an
interrupted experiment resumes. Writes OUT/results.json, OUT/tables.md and OUT/figures/.

    python3 benchmarks/finetune_experiment.py --out runs/finetune_exp \\
        --case change-2:101:150 --case change-1:101:150 --control campus-long:101:100
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CONFIGS = {"radar+wheel": [], "radar": ["--no-wheel"]}


def sh(cmd: list[str], log: Path) -> int:
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
        f.write(f"# rc {rc}, {time.perf_counter() - t0:.1f} s\n")
    print(f"  [{rc}] {' '.join(cmd[1:4])} ... ({time.perf_counter() - t0:.0f} s)", flush=True)
    return rc


def repeat(case_dir: Path, name: str, config: str, extra: list[str], log: Path) -> dict[str, Any]:
    out = case_dir / name
    if not (out / "results.json").exists():
        sh(["ltr2", "repeat", "--route", str(case_dir / "route.db"), "--out", str(out), "--quiet",
            *CONFIGS[config], *extra], log)
    if not (out / "results.json").exists():
        return {"name": name, "config": config, "success": False, "failure": "the repeat did not run (see log)"}
    r = json.loads((out / "results.json").read_text())
    keep = ("success", "failure", "route_length_m", "max_run_distance_m", "ate_m", "ate_std_m", "yae_deg",
            "yae_std_deg", "localization_error_m", "recorded_run", "checkpoint", "wall_seconds")
    return {"name": name, "config": config, **{k: r.get(k) for k in keep}}


def finetune_step(case_dir: Path, step: str, args: list[str], log: Path) -> dict[str, Any] | None:
    marker = case_dir / f"{step}.json"
    if not marker.exists():
        out = case_dir / "finetune"
        cmd = ["ltr2", "finetune", *args, "--route", str(case_dir / "route.db"), "--out", str(out), "--quiet"]
        if sh(cmd, log) != 0:
            return None
        files = sorted(out.glob("finetune_*.json" if args[0] == "train" else f"evaluation_run{args[-1]}.json"),
                       key=lambda p: p.stat().st_mtime)
        if not files:
            return None
        shutil.copyfile(files[-1], marker)
    return json.loads(marker.read_text())


def run_case(spec: str, root: Path, control: bool, ns: argparse.Namespace) -> dict[str, Any]:
    scenario, seed, length = spec.split(":")
    case_dir = root / f"{scenario}_s{seed}_{length}m"
    case_dir.mkdir(parents=True, exist_ok=True)
    log = case_dir / "log.txt"
    print(f"== {spec}{' (control)' if control else ''}", flush=True)
    bag = case_dir / "teach.bag"
    if not (case_dir / "teach.bag.meta.json").exists():
        sh(["ltr2", "sim", "record", "--scenario", scenario, "--seed", seed, "--length", length, "--phase", "teach",
            "--quiet", "--out", str(bag)], log)
    if not (case_dir / "route.db").exists():
        sh(["ltr2", "teach", "--bag", str(bag), "--out", str(case_dir / "route.db"), "--quiet",
            *(["--checkpoint", ns.checkpoint] if ns.checkpoint else [])], log)
    base = ["--checkpoint", ns.checkpoint] if ns.checkpoint else ["--checkpoint", str(default_checkpoint())]
    result: dict[str, Any] = {"case": spec, "control": control, "before": {}, "after": {}, "evaluations": [],
                              "trainings": [], "rounds": 0}
    for cfg in ns.configs:
        result["before"][cfg] = repeat(case_dir, f"before_{cfg}", cfg, base, log)
    runs = [r["recorded_run"] for r in result["before"].values() if r.get("recorded_run")]
    if ns.supervised:
        sup = repeat(case_dir, "supervised", ns.configs[0], [*base, "--supervised"], log)
        result["supervised"] = sup
        if sup.get("recorded_run"):
            runs.append(sup["recorded_run"])
    fired = False
    for run in runs:
        ev = finetune_step(case_dir, f"evaluate_run{run}", ["evaluate", "--run", str(run)], log)
        if ev is not None:
            result["evaluations"].append({k: ev.get(k) for k in ("run", "decision", "window_counts", "drift_mean_m",
                                                                   "library_added", "library", "truth")})
            fired |= bool(ev["decision"]["fire"])
    result["fired"] = fired
    rounds = 0
    while fired and rounds < ns.max_rounds:
        rounds += 1
        tr = finetune_step(case_dir, f"train_round{rounds}",
                           ["train", *(["--epochs", str(ns.epochs)] if ns.epochs else [])], log)
        if tr is not None:
            result["trainings"].append({k: tr.get(k) for k in ("promoted", "gate", "checkpoint", "seconds",
                                                               "samples", "epochs")})
        for cfg in ns.configs:
            result["after"][cfg] = repeat(case_dir, f"after_{cfg}_round{rounds}", cfg, [], log)
        first = result["after"][ns.configs[0]]
        if first.get("success") or rounds >= ns.max_rounds or not first.get("recorded_run"):
            break
        ev = finetune_step(case_dir, f"evaluate_run{first['recorded_run']}",
                           ["evaluate", "--run", str(first["recorded_run"])], log)
        if ev is None:
            break
        result["evaluations"].append({k: ev.get(k) for k in ("run", "decision", "window_counts", "library")})
    result["rounds"] = rounds
    figs = root / "figures"
    figs.mkdir(exist_ok=True)
    for png in (case_dir / "finetune").glob("*.png"):
        shutil.copyfile(png, figs / f"{case_dir.name}_{png.name}")
    for sub in case_dir.glob("*/repeat.png"):
        shutil.copyfile(sub, figs / f"{case_dir.name}_{sub.parent.name}.png")
    return result


def default_checkpoint() -> Path:
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    return SHIPPED_CHECKPOINT


def _f(x: Any, nd: int = 3) -> str:
    return "/" if x is None else f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def tables(results: list[dict[str, Any]], configs: list[str]) -> str:
    lines = ["# Fine-tuning experiment (simulator analog of Tab. X)", "",
             "ATE / YAE: distance and heading difference to the nearest teach sample, over the run; "
             "a failed run shows its ATE up to where it stopped and `fail@m`.", ""]
    for cfg in configs:
        lines += [f"## `{cfg}`", "",
                  "| case | before ATE m | YAE deg | ATE STD | YAE STD | reached | after ATE m | YAE deg | ATE STD | "
                  "YAE STD | reached | ATE change | rule | rounds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in results:
            b, a = r["before"].get(cfg, {}), r["after"].get(cfg, {})

            def reached(x: dict[str, Any]) -> str:
                if not x:
                    return "/"
                return "end" if x.get("success") else f"fail@{_f(x.get('max_run_distance_m'), 0)}"

            change = "/"
            if a.get("ate_m") and b.get("ate_m"):
                change = f"{100 * (a['ate_m'] - b['ate_m']) / b['ate_m']:+.0f} %"
            lines.append(f"| {r['case']}{' (control)' if r['control'] else ''} | {_f(b.get('ate_m'))} | "
                         f"{_f(b.get('yae_deg'), 2)} | {_f(b.get('ate_std_m'))} | {_f(b.get('yae_std_deg'), 2)} | "
                         f"{reached(b)} | {_f(a.get('ate_m'))} | {_f(a.get('yae_deg'), 2)} | "
                         f"{_f(a.get('ate_std_m'))} | "
                         f"{_f(a.get('yae_std_deg'), 2)} | {reached(a)} | {change} | "
                         f"{'fired' if r.get('fired') else 'no'} | {r['rounds']} |")
        lines.append("")
    lines += ["## Fine-tunes and their gate", "", "| case | round | promoted | gate | seconds |",
              "|---|---|---|---|---|"]
    for r in results:
        for k, t in enumerate(r["trainings"], 1):
            lines.append(f"| {r['case']} | {k} | {t.get('promoted')} | {(t.get('gate') or {}).get('reason')} | "
                         f"{t.get('seconds')} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from ltr2_core.validate import OneLineParser, existing_file, number

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--case", action="append", default=[], metavar="SCENARIO:SEED:LENGTH")
    ap.add_argument("--control", action="append", default=[], metavar="SCENARIO:SEED:LENGTH")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--checkpoint", type=existing_file, default=None,
                    help="the pre-trained checkpoint (default: the shipped one)")
    ap.add_argument("--max-rounds", type=number(int, ge=1), default=2)
    ap.add_argument("--epochs", type=number(int, ge=1), default=None)
    ap.add_argument("--supervised", action="store_true", help="add a supervised drive before the first evaluation")
    ap.add_argument("--doc", type=Path, default=None, help="also write the tables here (e.g. docs/finetune_results.md)")
    ns = ap.parse_args(argv)
    ns.checkpoint = str(ns.checkpoint) if ns.checkpoint else None
    if not ns.case and not ns.control:
        ap.error("give at least one --case or --control")
    ns.out.mkdir(parents=True, exist_ok=True)
    results = [run_case(c, ns.out, False, ns) for c in ns.case] + [run_case(c, ns.out, True, ns) for c in ns.control]
    from ltr2_core.provenance import git_revision

    doc = {"benchmark": "finetune_experiment", "args": {k: str(v) for k, v in vars(ns).items()},
           "git_revision": git_revision(), "results": results}
    (ns.out / "results.json").write_text(json.dumps(doc, indent=2, default=str))
    text = tables(results, ns.configs)
    (ns.out / "tables.md").write_text(text)
    if ns.doc is not None:
        cmd = " ".join(["python3", "benchmarks/finetune_experiment.py", *(argv if argv is not None else sys.argv[1:])])
        ns.doc.write_text(text.replace("\n\n", f"\n\nWritten by `{cmd}` at {doc['git_revision']}.\n\n", 1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
