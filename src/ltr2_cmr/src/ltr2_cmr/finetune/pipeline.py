"""Alg. 2 end to end on one route: evaluate a recorded run, grow the library, fine-tune when the
rule fires, gate the result and promote it into the route's checkpoint history.

The CLI (``ltr2 finetune``), the fine-tune node (``finetune.launch``) and the experiment
benchmark all drive this class. Outputs go to ``out_dir`` (default ``ROUTE.db.finetune/``):
``evaluation_runN.json`` / ``.png``, ``finetune_K.json``, ``curves_K.png``, the candidate
checkpoint; the route itself gets library rows (one transaction per evaluation) and, after the
gate, one checkpoint row. Each result records its configuration and the code revision.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_cmr.finetune import FinetuneError
from ltr2_cmr.finetune.checkpoints import (
    active_entry,
    checkpoint_dir,
    entry_note,
    file_sha256,
    resolve_checkpoint,
    stored_path,
)
from ltr2_cmr.finetune.config import FinetuneConfig
from ltr2_cmr.finetune.drift import evaluate_frames, window_stats
from ltr2_cmr.finetune.library import library_counts, library_keys, load_library
from ltr2_core.atomic import write_json


def _git_revision() -> str:
    from ltr2_core.provenance import git_revision

    return git_revision()


def route_digest(meta: dict[str, Any]) -> str:
    """A route's identity for runs: its nodes' content digest (set at finalize)."""
    return str((meta.get("digests") or {}).get("nodes", ""))


class FinetunePipeline:
    """Evaluate / train / promote on the route at ``route_path`` (see the module docstring)."""

    def __init__(self, route_path: str | Path, cfg: FinetuneConfig, out_dir: str | Path | None = None,
                 device: str = "cpu", log: Callable[[str], None] = print,
                 progress: Callable[[str, float], None] | None = None, checkpoint: str | Path | None = None,
                 prior_sigma_m: float | None = 0.05) -> None:
        from ltr2_gtsam.route_db import Route, RouteError

        self.route_path = Path(route_path)
        try:
            with Route.open(self.route_path, require_complete=True):
                pass
        except RouteError as exc:
            raise FinetuneError(str(exc)) from None
        self.cfg = cfg
        self.out = Path(out_dir) if out_dir else self.route_path.with_name(self.route_path.name + ".finetune")
        self.device = device
        self.log = log
        self.progress = progress or (lambda stage, f: None)
        self.checkpoint = checkpoint
        #: the yaw search's weight on the prior when the gate replays the registration: the
        #: repeat's tracking_prior_sigma_m (its tracking frames' priors are centimetres off)
        self.prior_sigma_m = prior_sigma_m

    def _open(self) -> Any:
        from ltr2_gtsam.route_db import Route

        return Route.open(self.route_path, require_complete=True)

    # -- evaluation -------------------------------------------------------------------------------

    def _teach_geometry(self, route: Any, run_meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(teach base path T_route_base (M, 4, 4), the repeat robot's T_base_radar)."""
        ext = route.metadata.get("extrinsics") or {}
        if "T_base_lidar" not in ext:
            raise FinetuneError(f"{self.route_path}: the route has no teach extrinsics (metadata 'extrinsics')")
        T_bl = np.asarray(ext["T_base_lidar"], float)
        run_ext = run_meta.get("extrinsics") or ext
        T_br = np.asarray(run_ext.get("T_base_radar", ext.get("T_base_radar")), float)
        _, odo = route.odometry()
        teach = odo @ np.linalg.inv(T_bl) if len(odo) > 1 else np.asarray(route.poses) @ np.linalg.inv(T_bl)
        return teach, T_br

    def _pick_run(self, route: Any, run_id: int | None) -> dict[str, Any]:
        runs = route.runs()
        if not runs:
            raise FinetuneError(f"{self.route_path}: no repeat run recorded in this route (repeat it first: "
                                f"`ltr2 repeat` or repeat.launch record it)")
        if run_id is None:  # the newest complete run with frames; else the newest with frames (a killed one)
            with_frames = [r for r in runs if r["frames"] > 0]
            complete = [r for r in with_frames if r["complete"]]
            if complete or with_frames:
                return (complete or with_frames)[-1]
            raise FinetuneError(f"{self.route_path}: none of the {len(runs)} recorded run(s) has a frame")
        for r in runs:
            if r["id"] == int(run_id):
                return r
        raise FinetuneError(f"{self.route_path}: no run {run_id} (recorded runs: "
                            f"{', '.join(str(r['id']) for r in runs)})")

    def evaluate(self, run_id: int | None = None, update_library: bool = True) -> dict[str, Any]:
        """Drift, windows, decision and sample selection of one run (default: the latest)."""
        from ltr2_gtsam.route_db import RouteWriter

        self.progress("evaluate", 0.0)
        with self._open() as route:
            run = self._pick_run(route, run_id)
            digest = run["meta"].get("route_digest")
            if digest and digest != route_digest(route.metadata):
                raise FinetuneError(f"{self.route_path}: run {run['id']} was recorded on another route "
                                    f"(its route digest {digest[:12]} is not this route's)")
            frames = route.run_frames(run["id"])
            if len(frames) == 0:
                raise FinetuneError(f"{self.route_path}: run {run['id']} has no recorded frame")
            teach, T_br = self._teach_geometry(route, run["meta"])
            P = frames.poses
            label_ok = np.all(np.isfinite(P["T_route_radar"]), axis=(1, 2))
            truth = P["truth"] if np.isfinite(P["truth"]).any() else None
            try:
                ev = evaluate_frames(route.poses, teach, T_br, frames.reg_node, P["T_l_r"], frames.success,
                                     frames.accepted, label_ok, self.cfg, truth)
            except ValueError as exc:
                raise FinetuneError(f"{self.route_path}: run {run['id']}: {exc}") from None
            known = library_keys(route)
            rows = []
            for kind, sel in (("negative", ev.selection.negative), ("positive", ev.selection.positive)):
                for k in sel:
                    f = int(frames.idx[ev.rows[k]])
                    if (run["id"], f) in known:
                        continue
                    node_row = int(frames.reg_node[ev.rows[k]])
                    data = {"run": run["id"], "frame": f, "node_row": node_row, "drift_m": round(float(ev.drift[k]), 4),
                            "s_m": round(float(ev.s[k]), 2)}
                    rows.append((kind, int(route.node_ids[node_row]), float(frames.stamp[ev.rows[k]]),
                                 json.dumps(data).encode()))
            before = library_counts(route)
        added = {"negative": sum(r[0] == "negative" for r in rows), "positive": sum(r[0] == "positive" for r in rows)}
        if update_library and rows:
            with RouteWriter.append(self.route_path) as w:
                w.add_samples(rows)  # one transaction: all of this run's samples or none
        with self._open() as route:
            after = library_counts(route)
        result = {
            "benchmark": "finetune_evaluate", "route": str(self.route_path), "run": run["id"],
            "run_complete": run["complete"], "run_summary": run["summary"],
            "run_checkpoint": run["meta"].get("checkpoint"),
            "frames": len(frames), "frames_evaluated": int(len(ev.rows)),
            "route_length_m": round(ev.route_length_m, 2),
            "evaluated_to_m": round(float(ev.s.max()), 2),
            "drift_mean_m": round(float(np.mean(ev.drift)), 4),
            "drift_p95_m": round(float(np.percentile(ev.drift, 95)), 4),
            "windows": [w.as_dict() for w in ev.windows],
            "window_counts": {lab: sum(w.label == lab for w in ev.windows)
                              for lab in ("negative", "positive", "neutral", "empty")},
            "decision": ev.decision.as_dict(),
            "selection": ev.selection.as_dict(), "library_added": added if update_library else {},
            "library_before": before, "library": after,
            "config": self.cfg.model_dump(mode="json"), "git_revision": _git_revision(),
            "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        if ev.true_error is not None:  # simulator: what the robot could not know, beside what it assessed
            result["truth"] = {
                "registration_error_mean_m": round(float(np.nanmean(ev.true_error)), 4),
                "negative_windows_error_m": _r(window_stats(ev.s, ev.true_error, ev.windows, "negative")),
                "positive_windows_error_m": _r(window_stats(ev.s, ev.true_error, ev.windows, "positive")),
                "negative_windows_drift_m": _r(window_stats(ev.s, ev.drift, ev.windows, "negative")),
                "positive_windows_drift_m": _r(window_stats(ev.s, ev.drift, ev.windows, "positive")),
                "drift_error_correlation": _r(_corr(ev.drift, ev.true_error)),
                "robot_offset_mean_m": round(float(np.nanmean(ev.true_offset)), 4),
            }
        self.out.mkdir(parents=True, exist_ok=True)
        stem = f"evaluation_run{run['id']}"
        write_json(self.out / f"{stem}.json", result)
        np.savez_compressed(self.out / f"{stem}.npz", s=ev.s, drift=ev.drift, frame=frames.idx[ev.rows],
                            true_error=ev.true_error if ev.true_error is not None else np.zeros(0))
        from ltr2_cmr.finetune.plots import plot_drift

        plot_drift(self.out / f"{stem}.png", ev, f"{self.route_path.name} run {run['id']}: "
                   f"{'FIRES' if ev.decision.fire else 'does not fire'} ({ev.decision.reason})")
        result["files"] = [str(self.out / f"{stem}.{x}") for x in ("json", "png", "npz")]
        self.progress("evaluate", 1.0)
        self.log(f"run {run['id']}: drift {result['drift_mean_m']} m mean over {result['frames_evaluated']} frames; "
                 f"windows {result['window_counts']}; {ev.decision.reason}; library +{added} -> {after}")
        return result

    # -- training ---------------------------------------------------------------------------------

    def _base_checkpoint(self, route: Any) -> tuple[Path, int | None]:
        choice = resolve_checkpoint(route, self.checkpoint, None)
        path = Path(choice.path)
        if not path.is_file():
            raise FinetuneError(f"checkpoint {path} not found")
        return path, choice.history_id

    def train(self, epochs: int | None = None) -> dict[str, Any]:
        """Fine-tune on the library, gate, and promote (or keep, refused) the result."""
        from ltr2_cmr.finetune.trainer import Finetuner, gate

        t_start = time.perf_counter()
        self.progress("train", 0.0)
        with self._open() as route:
            samples = load_library(route)
            if not samples:
                raise FinetuneError(f"{self.route_path}: the route has no fine-tuning samples (run "
                                    f"`ltr2 finetune evaluate --route {self.route_path}` after a repeat)")
            negatives = [s for s in samples if s.kind == "negative"]
            if not negatives:
                raise FinetuneError(f"{self.route_path}: the library has no negative sample: nothing to adapt to")
            base, base_id = self._base_checkpoint(route)
            runs = {r["id"]: r for r in route.runs()}
            tuner = Finetuner(route, self.cfg, base, self.device, self.log)
            for rid in sorted({s.run for s in samples}):
                h = (runs.get(rid, {}).get("meta") or {}).get("config_hash", "")
                if h and h != tuner.config_hash:
                    raise FinetuneError(f"checkpoint {base} has another network config (hash {tuner.config_hash[:12]}) "
                                        f"than run {rid}'s samples were recorded with ({h[:12]}); fine-tune from a "
                                        f"checkpoint of that config")
            rng = np.random.default_rng(self.cfg.train.seed)
            positives = [s for s in samples if s.kind == "positive" and s.label is not None]
            n_held = int(round(self.cfg.train.heldout_fraction * len(positives)))
            held_idx = set(rng.choice(len(positives), n_held, replace=False).tolist()) if n_held else set()
            heldout = [p for i, p in enumerate(positives) if i in held_idx]
            train_set = negatives + [p for i, p in enumerate(positives) if i not in held_idx]
            teach, T_br = self._teach_geometry(route, runs[negatives[0].run]["meta"])
            self.log(f"fine-tuning {base.name} on {len(negatives)} negative and {len(train_set) - len(negatives)} "
                     f"positive frames ({len(heldout)} positives held out), "
                     f"{len({s.node_row for s in train_set})} nodes")
            self.out.mkdir(parents=True, exist_ok=True)
            history = tuner.train(train_set, epochs, progress=lambda f: self.progress("train", 0.9 * f))
            train_s = time.perf_counter() - t_start
            k = len(route.checkpoints()) + 1
            info = {"route": str(self.route_path), "runs": sorted({s.run for s in samples}),
                    "samples": {"negative": len(negatives), "positive_train": len(train_set) - len(negatives),
                                "positive_heldout": len(heldout)},
                    "epochs": len(history), "config": self.cfg.model_dump(mode="json"),
                    "base_checkpoint": str(base), "base_sha256": file_sha256(base),
                    "git_revision": _git_revision(), "train_seconds": round(train_s, 1)}
            candidate = tuner.save(self.out / f"candidate_{k}.pt", info)
            self.progress("gate", 0.9)
            before = Finetuner(route, self.cfg, base, self.device, self.log)  # the network it started from
            verdict = gate(route, self.cfg, before, candidate, heldout, negatives, teach, T_br, self.prior_sigma_m,
                           self.device)
            self.log(f"gate: {'passed' if verdict['passed'] else 'refused'}: {verdict['reason']}")
            active = active_entry(route)
        entry = self._promote(candidate, base, base_id, active, verdict, info)
        result = {"benchmark": "finetune_train", **info, "history": [h.as_dict() for h in history],
                  "gate": verdict, "promoted": verdict["passed"], "checkpoint": entry,
                  "seconds": round(time.perf_counter() - t_start, 1), "device": self.device,
                  "date_utc": datetime.now(UTC).isoformat(timespec="seconds")}
        write_json(self.out / f"finetune_{k}.json", result)
        from ltr2_cmr.finetune.plots import plot_curves

        plot_curves(self.out / f"curves_{k}.png", result["history"], f"{self.route_path.name}: fine-tune {k}")
        self.progress("done", 1.0)
        return result

    def _promote(self, candidate: Path, base: Path, base_id: int | None, active: dict[str, Any] | None,
                 verdict: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        """Copy the candidate beside the route and record it; active only when the gate passed."""
        import shutil

        from ltr2_cmr.cmr.checkpoint import load_checkpoint
        from ltr2_gtsam.route_db import RouteWriter

        folder = checkpoint_dir(self.route_path)
        folder.mkdir(parents=True, exist_ok=True)
        sha = file_sha256(candidate)
        dst = folder / f"ft-{datetime.now(UTC).strftime('%Y%m%dT%H%M%S')}-{sha[:8]}.pt"
        tmp = dst.with_suffix(".pt.tmp")
        shutil.copyfile(candidate, tmp)
        tmp.replace(dst)  # the file is whole before the route names it
        config_hash = load_checkpoint(dst)["config_hash"]
        with RouteWriter.append(self.route_path) as w:
            previous = active["id"] if active is not None else base_id
            if previous is None:  # the route's first fine-tune: its pre-trained network opens the history,
                # copied beside the route so the route's folder holds every network its history names
                base_sha = file_sha256(base)
                kept = folder / f"pretrained-{base_sha[:8]}.pt"
                if not kept.exists():
                    shutil.copyfile(base, kept.with_suffix(".pt.tmp"))
                    kept.with_suffix(".pt.tmp").replace(kept)
                previous = w.add_checkpoint(stored_path(self.route_path, kept), config_hash, base_sha,
                                            json.dumps({"role": "pre-trained", "source": str(base)}), active=True)
            note = {"role": "fine-tuned", "previous": previous, "gate": verdict["reason"],
                    "passed": verdict["passed"], "runs": info["runs"], "samples": info["samples"]}
            cid = w.add_checkpoint(stored_path(self.route_path, dst), config_hash, sha, json.dumps(note),
                                   active=verdict["passed"])
        return {"id": cid, "path": str(dst), "sha256": sha, "active": verdict["passed"], "previous": previous}

    # -- both -------------------------------------------------------------------------------------

    def run(self, run_id: int | None = None, force: bool = False, epochs: int | None = None) -> dict[str, Any]:
        """Evaluate, then train when the decision rule fires (or ``force``)."""
        ev = self.evaluate(run_id)
        training = None
        if ev["decision"]["fire"] or force:
            training = self.train(epochs)
        else:
            self.progress("done", 1.0)
        return {"evaluation": ev, "training": training}


def history(route_path: str | Path) -> list[dict[str, Any]]:
    """The route's checkpoint history with each note decoded."""
    from ltr2_gtsam.route_db import Route

    with Route.open(route_path) as route:
        return [{**e, "note": entry_note(e)} for e in route.checkpoints()]


def _r(x: float, nd: int = 4) -> float | None:
    return round(float(x), nd) if x is not None and np.isfinite(x) else None


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])
