"""``ltr2 train``: pre-train the CMR network on recorded bags (thin wrapper over
:func:`ltr2_cmr.cmr.train.train`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ltr2_core.validate import ConfigError, check_config
from ltr2_ros.cli_tools import COUNT, ToolError, device_name, parse_set

DESCRIPTION = """Pre-train the CMR network (paper Sec. III-B) on bags.

--data takes bags and directories: X_teach.bag + X_repeat.bag (same folder) form a simulator
teach/repeat pair (each repeat radar frame with the teach LiDAR frame nearest ahead within 3 m,
by /ground_truth/odom); any other bag is a robot recording whose LiDAR frames are paired by
time with N radar frames (extrinsics from /tf_static, relative poses from train.data.odom_topic,
or from kiss-icp LiDAR odometry over the bag with --set train.data.single_poses=kiss-icp).
Validation runs every epoch on the --val bags, or on held-out sequences of --data.
Writes DIR/{config.json,train.log,history.json,curves.png,last.pt,best.pt}, each through a
temporary file renamed into place; the preprocessed pairs are cached in DIR/cache (or --cache).
A DIR that already holds a run is refused at once: --resume continues it, --overwrite starts it
afresh (its checkpoints are replaced only as the new run writes its own). Under torchrun
--nproc_per_node=N it trains with DDP.
"""


def add_train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="pre-train the CMR network on bags",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="config/cmr/small.yaml",
                   help="config/cmr/<size>.yaml or a size name (small, paper); default small")
    p.add_argument("--data", nargs="+", type=Path, required=True, help="bags or directories of bags")
    p.add_argument("--val", nargs="+", type=Path, default=None, help="validation bags or directories")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--cache", type=Path, default=None, help="preprocessed-pair cache (default DIR/cache)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/last.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a DIR that holds a run (its checkpoints are replaced as new ones are written)")
    p.add_argument("--epochs", type=COUNT, default=None, help="epochs, >= 1 (default: the config's)")
    p.add_argument("--device", type=device_name, default=None, help="auto, cpu, cuda or cuda:N (default: the config's)")
    p.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[], metavar="train.KEY=VALUE",
                   help="override a train setting (repeatable), e.g. --set train.batch_size=8")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from ltr2_cmr.cmr.train import TrainError, train

    check_train_args(args)
    try:
        result = train(args.config, args.data, args.out, resume=args.resume, val=args.val, epochs=args.epochs,
                       device=args.device, overrides=dict(args.overrides), cache_dir=args.cache,
                       progress=not args.quiet, overwrite=args.overwrite)
    except TrainError as exc:
        raise ToolError(str(exc)) from None
    if os.environ.get("RANK", "0") != "0":  # torchrun: one report
        return 0
    best = result["best"]
    if result["history"]:
        h = result["history"][-1]
        print(f"epoch {h['epoch']}: val RTE {h['val_rte_m']:.3f} m, RYE {h['val_rye_deg']:.2f} deg; best "
              f"{best['metric']} {best['value']:.4f} at epoch {best['epoch']}")
    print(f"wrote {args.out / 'last.pt'}, {args.out / 'best.pt'}, {args.out / 'history.json'}")
    return 0


def check_train_args(args: argparse.Namespace) -> None:
    """The ``--data`` and ``--val`` paths, the train section with the ``--set`` overrides checked
    whole (one line naming the override), and ``train.init_from``'s checkpoint loaded once, all
    before any data is read or any output written. A model config that does not load is left to
    :func:`ltr2_cmr.cmr.train.train`, which says why."""
    from ltr2_cmr.cmr.checkpoint import check_checkpoint
    from ltr2_cmr.cmr.config import load_cmr_config
    from ltr2_cmr.cmr.train import TrainConfig, TrainError, apply_overrides

    for flag, paths in (("--data", args.data), ("--val", args.val or [])):
        missing = [str(p) for p in paths if not Path(p).exists()]
        if missing:
            raise ToolError(f"{flag}: no bag or directory at {', '.join(missing)}")
    try:
        _, _, train_dict = load_cmr_config(args.config)
    except (OSError, ValueError):
        return

    def build(overrides: dict) -> TrainConfig:
        tree = apply_overrides(train_dict, overrides)
        tree.update({k: v for k, v in (("epochs", args.epochs), ("device", args.device)) if v is not None})
        return TrainConfig(**tree)

    try:
        cfg = check_config(build, args.overrides, model=TrainConfig, section="train", source=f"config {args.config}")
    except (ConfigError, TrainError) as exc:
        raise ToolError(f"invalid train config: {exc}") from None
    if cfg.init_from:
        try:
            check_checkpoint(cfg.init_from)
        except TrainError as exc:
            raise ToolError(f"train.init_from {exc}") from None
