"""Which CMR checkpoint a repeat uses, and a route's checkpoint history.

A route keeps its own history in its ``checkpoints`` table: the pre-trained network it was
first fine-tuned from, and every fine-tuned one (files under ``ROUTE.db.checkpoints/``, paths
stored relative to the route's folder so a route folder can be moved). Exactly one entry is
active. The repeat (CLI, node, CMR server) uses, in order: a checkpoint given explicitly, the
route's active one, the configured one, the shipped default; every result records which and
why (:class:`CheckpointChoice`). A file whose SHA-256 no longer matches its history entry is
refused rather than silently used.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ltr2_cmr.finetune import FinetuneError
from ltr2_core.atomic import file_digest

#: registration methods that run the default network, and so the route's fine-tuned one when it has one
ROUTE_CHECKPOINT_METHODS = ("cmr", "cmr-gicp")


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a checkpoint file (hex), what the route's history records."""
    return file_digest(path)


def checkpoint_dir(route_path: str | os.PathLike) -> Path:
    """Where a route's fine-tuned checkpoints live: ``ROUTE.db.checkpoints/`` beside it."""
    p = Path(route_path)
    return p.with_name(p.name + ".checkpoints")


def stored_path(route_path: str | os.PathLike, ckpt: str | os.PathLike) -> str:
    """The path to store in the history: relative to the route's folder when inside it."""
    base = Path(route_path).resolve().parent
    ck = Path(ckpt).resolve()
    try:
        return str(ck.relative_to(base))
    except ValueError:
        return str(ck)


def resolve_stored(route_path: str | os.PathLike, stored: str) -> Path:
    p = Path(stored)
    return p if p.is_absolute() else Path(route_path).resolve().parent / p


@dataclass
class CheckpointChoice:
    """The checkpoint a run uses and why."""

    path: str
    source: str  #: 'explicit', 'route' (the route's active one), 'config' or 'shipped'
    history_id: int | None = None  #: its id in the route's history (source 'route')
    sha256: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def shipped_checkpoint() -> Path:
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    return SHIPPED_CHECKPOINT


def active_entry(route: Any) -> dict[str, Any] | None:
    """The route's active history entry with its file checked (None: no history)."""
    entry = route.active_checkpoint()
    if entry is None:
        return None
    path = resolve_stored(route.path, entry["path"])
    if not path.is_file():
        raise FinetuneError(f"{route.path}: active checkpoint {entry['id']} ({path}) is missing; "
                            f"restore the file or run `ltr2 finetune rollback --route {route.path}`")
    if entry["sha256"] and file_sha256(path) != entry["sha256"]:
        raise FinetuneError(f"{route.path}: active checkpoint {entry['id']} ({path}) does not match its "
                            f"SHA-256 in the route's history (changed on disk); refusing to use it")
    return {**entry, "resolved": str(path)}


def resolve_checkpoint(route: Any, explicit: str | os.PathLike | None = None,
                       configured: str | os.PathLike | None = None) -> CheckpointChoice:
    """The checkpoint for a repeat of ``route`` (see the module docstring for the order)."""
    if explicit:
        p = Path(explicit)
        return CheckpointChoice(str(p), "explicit", sha256=file_sha256(p) if p.is_file() else "")
    entry = active_entry(route) if route is not None else None
    if entry is not None:
        return CheckpointChoice(entry["resolved"], "route", entry["id"], entry["sha256"])
    if configured:
        p = Path(configured)
        return CheckpointChoice(str(p), "config", sha256=file_sha256(p) if p.is_file() else "")
    p = shipped_checkpoint()
    return CheckpointChoice(str(p), "shipped", sha256=file_sha256(p) if p.is_file() else "")


def entry_note(entry: dict[str, Any]) -> dict[str, Any]:
    """A history entry's note as a dict (notes are JSON; older free text becomes {'text': ...})."""
    try:
        note = json.loads(entry.get("note") or "{}")
        return note if isinstance(note, dict) else {"text": str(note)}
    except ValueError:
        return {"text": entry.get("note") or ""}


def rollback(route_path: str | os.PathLike) -> dict[str, Any]:
    """Make the checkpoint that was active before the active one active again; returns it.

    The rolled-back checkpoint stays in the history (and on disk), marked in no way but
    inactive, so a rollback can itself be undone by activating it again."""
    from ltr2_gtsam.route_db import Route, RouteWriter

    with Route.open(route_path) as route:
        history = route.checkpoints()
        active = route.active_checkpoint()
    if not history or active is None:
        raise FinetuneError(f"{route_path}: no checkpoint history (nothing was fine-tuned on this route)")
    previous = entry_note(active).get("previous")
    if previous is None:
        raise FinetuneError(f"{route_path}: the active checkpoint {active['id']} is the route's first; "
                            f"there is nothing to roll back to")
    target = next((e for e in history if e["id"] == previous), None)
    if target is None:
        raise FinetuneError(f"{route_path}: checkpoint {active['id']} names {previous} as its previous one, "
                            f"which is not in the history")
    path = resolve_stored(route_path, target["path"])
    if not path.is_file():
        raise FinetuneError(f"{route_path}: cannot roll back to checkpoint {previous}: {path} is missing")
    with RouteWriter.append(route_path) as w:
        w.set_active_checkpoint(int(previous))
    return {**target, "active": True, "rolled_back_from": active["id"]}
