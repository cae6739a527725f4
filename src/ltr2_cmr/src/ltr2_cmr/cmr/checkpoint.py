"""CMR checkpoints: load one, build its network, check it before any work, hash a model config.

A checkpoint holds only tensors, primitives and dicts and is always read with
``torch.load(weights_only=True)``: the network's weights under ``model``, the full config
under ``config`` (``config["model"]`` the network's, ``config["train"]`` the run's) and
``config_hash``, the sha256 of the canonical JSON of the model config, which
:func:`load_checkpoint` checks. Every known way a file fails is one line,
``PATH: not a CMR checkpoint (why)``, raised as :class:`CheckpointError`.

Inference (``ltr2_cmr.registration.cmr``), fine-tuning, export and the CLI's checks load
checkpoints through this module alone; the trainer (``ltr2_cmr.cmr.train``) writes them and
uses it too, so loading a network never imports the trainer or its data pipeline.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ValidationError

__all__ = ["TrainError", "CheckpointError", "config_hash", "model_config_dict", "load_checkpoint", "load_model",
           "check_checkpoint", "validation_message"]


class TrainError(RuntimeError):
    """A known failure of training (bad data, config or checkpoint): a one-line message.

    Defined here, below the trainer, as the base of :class:`CheckpointError`;
    ``ltr2_cmr.cmr.train`` raises and exports it."""


class CheckpointError(TrainError):
    """A file the CMR cannot run, or one trained with another model config: a one-line message."""


def validation_message(exc: ValidationError, what: str) -> str:
    """A pydantic refusal as one line: ``invalid WHAT: loc: msg; ...`` (the first three)."""
    errs = exc.errors()
    parts = [f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in errs[:3]]
    return f"invalid {what}: " + "; ".join(parts)


def model_config_dict(model_cfg: Any) -> dict[str, Any]:
    """A model config (pydantic model or dict) as plain JSON data."""
    if isinstance(model_cfg, BaseModel):
        return model_cfg.model_dump(mode="json")
    if isinstance(model_cfg, dict):
        return json.loads(json.dumps(model_cfg))
    raise TypeError(f"unsupported model config type {type(model_cfg).__name__}")


#: model options added after checkpoints were shipped: left out of the hash while at their
#: defaults, so a config that does not use them keeps its older hash
_HASH_OMITTED_AT_DEFAULT = ("full_resolution_levels", "full_resolution_search_window", "extra_refinements")


def config_hash(model_cfg: Any) -> str:
    """sha256 of the canonical JSON of a model config (pydantic model or dict)."""
    from ltr2_cmr.cmr.config import CMRModelConfig

    d = model_config_dict(model_cfg)
    defaults = CMRModelConfig().model_dump(mode="json")
    for key in _HASH_OMITTED_AT_DEFAULT:
        if key in d and d[key] == defaults[key]:
            del d[key]
    blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


# ----------------------------------------------------------------------------- loading


def load_checkpoint(path: str | os.PathLike[str], expected_model_config: Any = None,
                    map_location: Any = "cpu") -> dict[str, Any]:
    """A checkpoint (``weights_only=True``). With ``expected_model_config`` (a model config or
    its :func:`config_hash`) one trained with another model config is refused."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    why = _unreadable_archive(path)
    if why:
        raise CheckpointError(f"{path}: not a CMR checkpoint ({why})")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message suggests weights_only=False, which would run the file's code: never
        raise CheckpointError(f"{path}: not a CMR checkpoint (it holds Python objects other than tensors and "
                              f"plain data; LTR2 loads tensors only)") from None
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError, EOFError, ValueError... for a bad file
        first = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a CMR checkpoint (unreadable: {first[:120]})") from None
    if not isinstance(ck, dict) or "config_hash" not in ck or "model" not in ck:
        raise CheckpointError(f"{path}: not a CMR checkpoint (no model weights and config hash in it)")
    if expected_model_config is not None:
        want = expected_model_config if isinstance(expected_model_config, str) else config_hash(expected_model_config)
        if ck["config_hash"] != want:
            name = ck.get("config", {}).get("name", "?")
            raise CheckpointError(f"checkpoint {path} was trained with another model config ('{name}', hash "
                                  f"{ck['config_hash'][:12]}) than the one given (hash {want[:12]})")
    return ck


def _unreadable_archive(path: Path) -> str:
    """Why ``path`` cannot be a checkpoint that ``torch.save`` wrote (a zip archive), or "".

    Checked before ``torch.load``, whose messages for a text file or a truncated archive are
    a bare byte value or a paragraph about miniz."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        return f"cannot be read: {exc.strerror or exc}"
    if head != b"PK\x03\x04":
        return "not a PyTorch archive: text, or another kind of file" if head else "an empty file"
    if not zipfile.is_zipfile(path):
        return "a truncated or damaged PyTorch archive"
    return ""


def load_model(path: str | os.PathLike[str], device: str = "cpu",
               build: Callable[[Any], torch.nn.Module] | None = None
               ) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The network of a checkpoint, in eval mode, and the checkpoint. ``build`` makes the network
    from the stored model config (a dict); by default the CMR network of its ``CMRModelConfig``."""
    ck = load_checkpoint(path, map_location=device)
    model_cfg = ck["config"]["model"]
    if build is None:
        from ltr2_cmr.cmr.config import CMRModelConfig
        from ltr2_cmr.cmr.model import build_model

        build = build_model
        model_cfg = CMRModelConfig(**model_cfg)
    model = build(model_cfg)
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), ck


def check_checkpoint(path: str | os.PathLike[str], *, use_intensity: bool | None = None) -> dict[str, Any]:
    """Refuse, before any work, a file the CMR cannot run: missing, not a ``torch.save``
    archive, holding more than tensors and plain data, without the model's weights and
    config, with a model config that does not validate or weights that do not fit it, or
    (``use_intensity``) a network with or without the intensity branches the method wants.

    Raises :class:`CheckpointError` with one line (``PATH: not a CMR checkpoint (why)``); returns
    the checkpoint's summary (``name``, ``config_hash``, ``use_intensity``, ``epoch``). Costs a
    load of the file and one build of its network on the CPU (a second for the shipped ones).
    """
    from ltr2_cmr.cmr.config import CMRModelConfig
    from ltr2_cmr.cmr.model import build_model

    ck = load_checkpoint(path)
    config = ck.get("config")
    model_dict = config.get("model") if isinstance(config, dict) else None
    if not isinstance(model_dict, dict):
        raise CheckpointError(f"{path}: not a CMR checkpoint (no model config in it)")
    try:
        model_cfg = CMRModelConfig(**model_dict)
    except ValidationError as exc:
        raise CheckpointError(f"{path}: not a CMR checkpoint ({validation_message(exc, 'model config')})") from None
    try:
        build_model(model_cfg).load_state_dict(ck["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a CMR checkpoint (its weights do not fit its model config: "
                              f"{first[:120]})") from None
    if use_intensity is not None and model_cfg.use_intensity != use_intensity:
        have = "with" if model_cfg.use_intensity else "without"
        raise CheckpointError(f"{path}: a network {have} the intensity branches; this method needs one "
                              f"{'with' if use_intensity else 'without'} them")
    return {"name": config.get("name", "?"), "config_hash": ck["config_hash"],
            "use_intensity": model_cfg.use_intensity, "epoch": ck.get("epoch")}
