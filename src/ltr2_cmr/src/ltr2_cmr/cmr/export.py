"""Slim checkpoints for shipping: the network weights, the loss scales, the config and its
hash, the training history — no optimiser state (which would triple the size)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ltr2_cmr.cmr.train import load_checkpoint

KEEP = ("model", "loss", "config", "config_hash", "history", "best", "epoch")


def slim_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Write the inference part of checkpoint ``src`` to ``dst`` (loadable with weights_only=True)."""
    ck = load_checkpoint(src)
    slim = {k: ck[k] for k in KEEP if k in ck}
    slim["model"] = {k: v.detach().to(torch.float32).cpu().clone() for k, v in ck["model"].items()}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(slim, tmp)
    os.replace(tmp, dst)  # never a half-written checkpoint
    return dst
