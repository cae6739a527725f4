"""The fine-tuning sample library a route keeps across runs (paper eq. 15).

Each sample is a row of the route's ``samples`` table: kind ``negative`` or ``positive``, the
teach node it was registered against, the frame's stamp, and JSON data naming the recorded run
and frame it comes from (the radar points and poses stay in ``run_frames``, stored once) with
the window statistics that selected it. A frame enters the library once, however often its run
is evaluated, so re-evaluating never skews the positive:negative ratio.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from ltr2_cmr.finetune import FinetuneError

KINDS = ("negative", "positive")


@dataclass
class Sample:
    """One library sample with what the fine-tune needs of its frame."""

    kind: str
    run: int
    frame: int
    node_row: int  #: the registration node, as a row of Route.node_ids
    radar: np.ndarray  #: (N, 5) x y z doppler power_db
    start: np.ndarray  #: the pose the network started from in the repeat (after the yaw search)
    prior: np.ndarray  #: the prior handed to the registration
    label: np.ndarray | None  #: positives: the repeat's accepted pose in the node frame
    truth: np.ndarray | None  #: simulator: the true T_l_r (evaluation only, never trained on)


def library_keys(route: Any) -> set[tuple[int, int]]:
    """(run, frame) of every sample already in the library."""
    keys = set()
    for row in route.samples():
        if row["kind"] not in KINDS:
            continue
        try:
            d = json.loads(row["data"])
            keys.add((int(d["run"]), int(d["frame"])))
        except (TypeError, ValueError, KeyError):
            raise FinetuneError(f"{route.path}: library sample {row['id']} is damaged (its data is not the "
                                f"expected JSON)") from None
    return keys


def library_counts(route: Any) -> dict[str, int]:
    return {k: len(route.samples(k)) for k in KINDS}


def _finite(T: np.ndarray) -> np.ndarray | None:
    return T if np.all(np.isfinite(T)) else None


def load_library(route: Any) -> list[Sample]:
    """Every negative and positive sample of the route with its frame's data."""
    rows = [r for r in route.samples() if r["kind"] in KINDS]
    if not rows:
        return []
    by_run: dict[int, list[tuple[str, int]]] = {}
    for r in rows:
        d = json.loads(r["data"])
        by_run.setdefault(int(d["run"]), []).append((r["kind"], int(d["frame"])))
    T_route_l = np.asarray(route.poses)
    out: list[Sample] = []
    for run_id, items in sorted(by_run.items()):
        frames = route.run_frames(run_id)
        pos_of = {int(i): k for k, i in enumerate(frames.idx)}
        radar = route.run_radar(run_id, [f for _, f in items])
        for kind, f in items:
            k = pos_of.get(f)
            if k is None:
                raise FinetuneError(f"{route.path}: library sample of run {run_id} frame {f}: "
                                    f"the run has no such frame")
            node = int(frames.reg_node[k])
            P = frames.poses
            start = P["start"][k] if np.all(np.isfinite(P["start"][k])) else P["prior"][k]
            label = None
            if kind == "positive" and np.all(np.isfinite(P["T_route_radar"][k])):
                label = np.linalg.inv(T_route_l[node]) @ P["T_route_radar"][k]
            out.append(Sample(kind, run_id, f, node, radar[f], start, P["prior"][k], label, _finite(P["truth"][k])))
    return out
