"""``ltr2 finetune``: the fine-tuning phase on a route (thin wrapper over
:class:`ltr2_cmr.finetune.pipeline.FinetunePipeline`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ltr2_core.validate import ConfigError, check_config, existing_file
from ltr2_ros.cli_tools import COUNT, ToolError, check_checkpoint_arg, concrete_device, config_path, parse_set

DESCRIPTION = """Fine-tune the CMR network to a route's static changes (paper Sec. III-E, Alg. 2).

  ltr2 finetune --route R.db [--run ID]      evaluate a run (default: the newest complete one), train if the rule fires
  ltr2 finetune evaluate --route R.db [--run ID]   drift windows, decision, library update (no ground truth)
  ltr2 finetune train --route R.db           fine-tune on the route's library, gate, promote
  ltr2 finetune rollback --route R.db        the checkpoint active before the current one becomes active again
  ltr2 finetune history --route R.db         the route's checkpoint history and library
  ltr2 finetune fit-boundary --run R.db:ID:LABEL ... --out DIR   fit the classifier's a, b on labelled runs

Every repeat records its radar frames into the route (ltr2 repeat, repeat.launch); the repeat uses the
route's active checkpoint unless --checkpoint is given. Outputs go to --out (default ROUTE.db.finetune/)."""


def _common(p: argparse.ArgumentParser, route: bool = True) -> None:
    if route:
        p.add_argument("--route", type=existing_file, required=True)
    p.add_argument("--config", type=config_path, default=None,
                   help="YAML file or config dir (default: config/ltr2.yaml)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default ROUTE.db.finetune/)")
    p.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[],
                   metavar="finetune.KEY=VALUE", help="override a finetune setting, e.g. --set train.epochs=5")
    p.add_argument("--quiet", action="store_true")


def _train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", type=existing_file, default=None,
                   help="fine-tune from this checkpoint (default: the route's active one)")
    p.add_argument("--device", type=concrete_device, default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--epochs", type=COUNT, default=None, help="training epochs, >= 1 (default: finetune.train.epochs)")


def add_finetune_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("finetune", help="evaluate a repeat and fine-tune the CMR network to the route",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--route", type=existing_file, default=None)
    p.add_argument("--run", type=COUNT, default=None, help="recorded run id, >= 1 (default: the newest complete one)")
    p.add_argument("--force", action="store_true", help="train even when the rule does not fire")
    p.add_argument("--config", type=config_path, default=None)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[], metavar="finetune.KEY=VALUE")
    p.add_argument("--quiet", action="store_true")
    _train_args(p)
    p.set_defaults(func=cmd_finetune)
    fsub = p.add_subparsers(dest="finetune_command", metavar="STEP")
    e = fsub.add_parser("evaluate", help="self-assessed drift of a run, decision, library update")
    _common(e)
    e.add_argument("--run", type=COUNT, default=None, help="recorded run id, >= 1 (default: the newest complete one)")
    e.add_argument("--dry-run", action="store_true", help="do not add samples to the library")
    e.set_defaults(func=cmd_evaluate)
    t = fsub.add_parser("train", help="fine-tune on the route's library, gate and promote")
    _common(t)
    _train_args(t)
    t.set_defaults(func=cmd_train_ft)
    r = fsub.add_parser("rollback", help="re-activate the checkpoint active before the current one")
    r.add_argument("--route", type=existing_file, required=True)
    r.set_defaults(func=cmd_rollback)
    h = fsub.add_parser("history", help="checkpoint history, library and recorded runs")
    h.add_argument("--route", type=existing_file, required=True)
    h.set_defaults(func=cmd_history)
    b = fsub.add_parser("fit-boundary", help="fit a, b of the window classifier on labelled runs")
    _common(b, route=False)
    b.add_argument("--run", dest="runs", action="append", required=True, metavar="ROUTE.db:ID:LABEL",
                   help="a labelled run (labels: none, pedestrians, parked-cars, static-change); repeatable")
    b.set_defaults(func=cmd_fit_boundary)


def finetune_config_from_args(args: argparse.Namespace):
    """The finetune section with the ``--set`` overrides, checked whole (one line naming the
    override or the config file's entry)."""
    from ltr2_cmr.finetune.config import FinetuneConfig, load_finetune_config

    source = f"config {args.config}" if args.config else "config config/ltr2.yaml"
    try:
        return check_config(lambda o: load_finetune_config(args.config, o), args.overrides, model=FinetuneConfig,
                            section="finetune", source=source)
    except ConfigError as exc:
        raise ToolError(str(exc)) from None


def _pipeline(args: argparse.Namespace):
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_cmr.finetune.pipeline import FinetunePipeline

    cfg = finetune_config_from_args(args)
    if getattr(args, "checkpoint", None) is not None:
        check_checkpoint_arg(args.checkpoint, "cmr")
    log = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))
    try:
        return FinetunePipeline(args.route, cfg, args.out, device=getattr(args, "device", "cpu"), log=log,
                                checkpoint=getattr(args, "checkpoint", None))
    except FinetuneError as exc:
        raise ToolError(str(exc)) from None


def _guard(fn):
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_gtsam.route_db import RouteError

    try:
        return fn()
    except (FinetuneError, RouteError) as exc:
        raise ToolError(str(exc)) from None


def cmd_finetune(args: argparse.Namespace) -> int:
    if args.route is None:
        raise ToolError("give --route ROUTE.db (or a step: evaluate, train, rollback, history, fit-boundary)")
    p = _pipeline(args)
    out = _guard(lambda: p.run(args.run, force=args.force, epochs=args.epochs))
    ev, tr = out["evaluation"], out["training"]
    print(json.dumps({"run": ev["run"], "decision": ev["decision"], "library": ev["library"],
                      "trained": tr is not None, "promoted": None if tr is None else tr["promoted"],
                      "gate": None if tr is None else tr["gate"]["reason"]}, indent=1))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    p = _pipeline(args)
    ev = _guard(lambda: p.evaluate(args.run, update_library=not args.dry_run))
    keys = ("run", "frames_evaluated", "drift_mean_m", "window_counts", "decision", "library_added", "library")
    print(json.dumps({k: ev[k] for k in keys} | ({"truth": ev["truth"]} if "truth" in ev else {}), indent=1))
    print(f"wrote {', '.join(ev['files'])}")
    return 0


def cmd_train_ft(args: argparse.Namespace) -> int:
    p = _pipeline(args)
    tr = _guard(lambda: p.train(args.epochs))
    print(json.dumps({"promoted": tr["promoted"], "gate": tr["gate"], "checkpoint": tr["checkpoint"],
                      "seconds": tr["seconds"]}, indent=1))
    return 0


def cmd_rollback(args: argparse.Namespace) -> int:
    from ltr2_cmr.finetune.checkpoints import rollback

    entry = _guard(lambda: rollback(args.route))
    print(f"checkpoint {entry['id']} ({entry['path']}) is active again (was {entry['rolled_back_from']})")
    return 0


def cmd_history(args: argparse.Namespace) -> int:
    from ltr2_cmr.finetune.library import library_counts
    from ltr2_cmr.finetune.pipeline import history
    from ltr2_gtsam.route_db import Route

    def show() -> dict:
        with Route.open(args.route) as route:
            runs = [{k: r[k] for k in ("id", "created_utc", "complete", "frames", "summary")} | {
                "checkpoint": (r["meta"].get("checkpoint") or {}).get("path")} for r in route.runs()]
            return {"checkpoints": history(args.route), "library": library_counts(route), "runs": runs}

    print(json.dumps(_guard(show), indent=1, default=str))
    return 0


def cmd_fit_boundary(args: argparse.Namespace) -> int:
    from ltr2_cmr.finetune.boundary import fit_boundary_from_runs

    cfg = finetune_config_from_args(args)
    runs = []
    for spec in args.runs:
        parts = spec.rsplit(":", 2)
        if len(parts) != 3 or not parts[1].isdigit():
            raise ToolError(f"--run {spec!r}: expected ROUTE.db:ID:LABEL")
        runs.append((Path(parts[0]), int(parts[1]), parts[2]))
    out = args.out or Path("runs/fit_boundary")
    res = _guard(lambda: fit_boundary_from_runs(runs, cfg, out))
    print(json.dumps({k: res[k] for k in ("a", "b", "classes", "accuracy")}, indent=1))
    print(f"wrote {out}/boundary.json, boundary.png")
    return 0
