"""Slim checkpoints for shipping: the network weights, the loss scales, the config and its
hash, the training history — no optimiser state (which would triple the size)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ltr2_cmr.cmr.checkpoint import config_hash, load_checkpoint

KEEP = ("model", "loss", "config", "config_hash", "history", "best", "epoch", "derived_from")


def slim_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Write the inference part of checkpoint ``src`` to ``dst`` (loadable with weights_only=True)."""
    ck = load_checkpoint(src)
    slim = {k: ck[k] for k in KEEP if k in ck}
    slim["model"] = {k: v.detach().to(torch.float32).cpu().clone() for k, v in ck["model"].items()}
    return _save_atomically(slim, Path(dst))


def _save_atomically(obj: dict, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, dst)  # never a half-written checkpoint
    return dst


def extended_network(ck: dict, extra_refinements: int) -> tuple[Any, dict[str, torch.Tensor]]:
    """The model config and weights of checkpoint ``ck``'s network with ``extra_refinements``
    extra refinement levels, those it lacks copies of its finest level (``extra_level_init``);
    the weights are checked to fill that network exactly."""
    from ltr2_cmr.cmr.config import CMRModelConfig
    from ltr2_cmr.cmr.model import build_model, extra_level_init

    cfg = CMRModelConfig(**(ck["config"]["model"] | {"extra_refinements": extra_refinements}))
    state = extra_level_init(ck["model"], cfg)
    build_model(cfg).load_state_dict(state)  # strict: every level of the new network is filled
    return cfg, state


def extend_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], extra_refinements: int) -> Path:
    """Write checkpoint ``src`` with ``extra_refinements`` extra refinement levels to ``dst``:
    each a copy of its finest level (``extra_level_init``), so the network applies its last
    refinement that many more times. Untrained: the copies are the trained level's weights.
    The result has its own config and hash, and records what it was derived from."""
    ck = load_checkpoint(src)
    have = ck["config"]["model"].get("extra_refinements", 0)
    if extra_refinements <= have:
        raise ValueError(f"{src} already has {have} extra refinement level(s); asked for {extra_refinements}")
    cfg, state = extended_network(ck, extra_refinements)
    out = {k: ck[k] for k in KEEP if k in ck}
    out["model"] = {k: v.detach().to(torch.float32).cpu().clone() for k, v in state.items()}
    out["config"] = {**ck["config"], "name": f"{ck['config'].get('name', 'cmr')}_x{extra_refinements}",
                     "model": cfg.model_dump(mode="json")}
    out["config_hash"] = config_hash(cfg)
    out["derived_from"] = {"checkpoint": Path(src).name, "config_hash": ck["config_hash"],
                           "extra_refinements": extra_refinements,
                           "how": "extra refinement levels copied from the finest level, untrained"}
    return _save_atomically(out, Path(dst))
