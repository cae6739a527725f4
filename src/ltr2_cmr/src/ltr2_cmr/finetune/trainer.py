"""The self-supervised fine-tune of the CMR network on a route's sample library, and its gate.

:class:`Finetuner` loads the route's active network (or a given one), caches each library
node's LiDAR features once (``encode_lidar`` without gradient: the LiDAR branches stay frozen,
so the features the repeat caches stay valid) and trains the radar branches and the
association / refinement levels (``finetune.train.trainable``) with

    L = lambda L_SSIM + (1 - lambda) L_geo + beta L_anchor

over, per epoch and per library node, ``pairs_per_node`` random pairs of its radar frames and
``anchors_per_node`` of its positive frames (:mod:`.losses`). Each frame enters the network as
in the repeat: from the pose the registration started from (the recorded prior after the yaw
search), the network alone (no plane steps). Nothing in the route changes while it trains; a
kill leaves the route and its active checkpoint as they were.

:func:`gate` compares the candidate with the network it started from on held-out positive
frames (the network's error against the repeat's accepted poses) and on the negative frames
(the full registration replayed from the recorded priors, its eq. 13 drift).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ltr2_cmr.finetune import FinetuneError
from ltr2_cmr.finetune.config import FinetuneConfig
from ltr2_cmr.finetune.library import Sample
from ltr2_cmr.finetune.losses import anchor_loss, geometric_loss, ssim_loss, transform
from ltr2_core.frames import RadarFrame


def radar_frame(sample: Sample) -> RadarFrame:
    r = sample.radar.astype(np.float64)
    return RadarFrame(stamp=0.0, points=r[:, :3], doppler=r[:, 3], power_db=r[:, 4])


def _collate(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Radar inputs of several frames as one batch (points padded, ``radar_point_valid`` False there)."""
    M = max(b["radar_points"].shape[1] for b in batches)
    out: dict[str, torch.Tensor] = {}
    for key in batches[0]:
        parts = []
        for b in batches:
            t = b[key]
            if key.startswith("radar_point") and t.shape[1] < M:
                pad = M - t.shape[1]
                t = torch.cat([t, t.new_zeros((1, pad) + tuple(t.shape[2:]))], 1)
            parts.append(t)
        out[key] = torch.cat(parts, 0)
    return out


@dataclass
class EpochStats:
    epoch: int
    loss: float
    geo: float
    ssim: float
    anchor: float
    steps: int
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


@dataclass
class Finetuner:
    """The network being fine-tuned and its cached inputs (see the module docstring)."""

    route: Any
    cfg: FinetuneConfig
    checkpoint: Path
    device: str = "cpu"
    log: Callable[[str], None] = print
    _feats: dict[int, Any] = field(default_factory=dict)
    _radar: dict[tuple[int, int], tuple[dict[str, torch.Tensor], torch.Tensor]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ltr2_cmr.registration import load_registration_config
        from ltr2_cmr.registration.cmr import CMRRegistration

        if self.cfg.train.torch_threads > 0:
            torch.set_num_threads(self.cfg.train.torch_threads)
        try:
            self.method = CMRRegistration(load_registration_config(), checkpoint=self.checkpoint, device=self.device)
        except Exception as exc:  # noqa: BLE001 - a bad checkpoint is a one-line error here
            raise FinetuneError(f"cannot load checkpoint {self.checkpoint}: {exc}") from None
        self.model = self.method.model
        self.config_hash = self.method.config_hash
        self.dev = torch.device(self.device)

    # -- inputs ---------------------------------------------------------------------------------

    def features(self, node_row: int) -> Any:
        """The node's LiDAR features (no gradient; computed once)."""
        if node_row not in self._feats:
            from ltr2_cmr.route_scans import scan_to_frame

            node_id = int(self.route.node_ids[node_row])
            scan = self.route.scan(node_id)
            if scan is None:
                raise FinetuneError(f"{self.route.path}: node {node_id} has no stored scan")
            batch = self.method.lidar_batch(scan_to_frame(scan, float(self.route.stamps[node_row])))
            with torch.no_grad():
                self._feats[node_row] = self.model.encode_lidar(batch).detach()
        return self._feats[node_row]

    def radar_input(self, s: Sample) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The frame's network input from its recorded start pose, and its gated points (radar frame)."""
        key = (s.run, s.frame)
        if key not in self._radar:
            batch, pts = self.method.radar_batch(radar_frame(s), s.start)
            self._radar[key] = (batch, torch.from_numpy(pts.astype(np.float32)).to(self.dev))
        return self._radar[key]

    def forward(self, node_row: int, samples: list[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network's poses ``T_l_r`` (B, 4, 4) for frames of one node, their points (B, M, 3)
        and validity (B, M). Gradient flows when enabled by the caller."""
        inputs = [self.radar_input(s) for s in samples]
        batch = _collate([b for b, _ in inputs])
        feats = self.features(node_row).expand(len(samples))
        out = self.model.forward_radar(feats, batch)
        T_start = torch.from_numpy(np.stack([s.start for s in samples]).astype(np.float32)).to(self.dev)
        T = out.T.float() @ T_start
        M = max(len(p) for _, p in inputs)
        pts = torch.zeros(len(samples), M, 3, device=self.dev)
        ok = torch.zeros(len(samples), M, dtype=torch.bool, device=self.dev)
        for i, (_, p) in enumerate(inputs):
            pts[i, :len(p)], ok[i, :len(p)] = p, True
        return T, pts, ok

    def predict(self, samples: list[Sample], batch: int = 8) -> np.ndarray:
        """The network's ``T_l_r`` of each sample (no gradient), (K, 4, 4) float64."""
        out = np.zeros((len(samples), 4, 4))
        by_node: dict[int, list[int]] = {}
        for i, s in enumerate(samples):
            by_node.setdefault(s.node_row, []).append(i)
        with torch.no_grad():
            for node, idx in by_node.items():
                for k in range(0, len(idx), batch):
                    part = idx[k:k + batch]
                    T, _, _ = self.forward(node, [samples[i] for i in part])
                    out[part] = T.double().cpu().numpy()
        return out

    # -- training -------------------------------------------------------------------------------

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        prefixes = self.cfg.train.trainable
        names = [n for n, _ in self.model.named_parameters()]
        unused = [p for p in prefixes if not any(n.startswith(p) for n in names)]
        if unused:
            raise FinetuneError(f"finetune.train.trainable: {', '.join(unused)} names no parameter of this network")
        params = []
        for n, p in self.model.named_parameters():
            p.requires_grad_(any(n.startswith(pre) for pre in prefixes))
            if p.requires_grad:
                params.append(p)
        return params

    def step_loss(self, node: int, pair: list[Sample], anchors: list[Sample]) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of one node's pair (and its anchors) in one forward pass."""
        tc = self.cfg.train
        batch = pair + anchors
        T, pts, ok = self.forward(node, batch)
        x = transform(T, pts)
        geo, _ = geometric_loss(x[0][ok[0]], ok[0][ok[0]], x[1][ok[1]], ok[1][ok[1]], tc.nn_max_m)
        ssim, _ = ssim_loss(x[0][ok[0]], ok[0][ok[0]], x[1][ok[1]], ok[1][ok[1]], tc.ssim)
        loss = tc.ssim_weight * ssim + (1.0 - tc.ssim_weight) * geo
        anc = torch.zeros((), device=self.dev)
        if anchors and tc.anchor_weight > 0:
            labels = torch.from_numpy(np.stack([a.label for a in anchors]).astype(np.float32)).to(self.dev)
            anc = anchor_loss(T[2:], labels, pts[2:], ok[2:])
            loss = loss + tc.anchor_weight * anc
        return loss, {"geo": geo.item(), "ssim": ssim.item(), "anchor": anc.item()}

    def train(self, train_set: list[Sample], epochs: int | None = None,
              progress: Callable[[float], None] | None = None,
              on_epoch: Callable[[EpochStats], None] | None = None) -> list[EpochStats]:
        """Fine-tune in place on ``train_set`` (negatives and the training positives)."""
        tc = self.cfg.train
        epochs = tc.epochs if epochs is None else epochs
        rng = np.random.default_rng(tc.seed)
        torch.manual_seed(tc.seed)
        by_node: dict[int, list[Sample]] = {}
        for s in train_set:
            by_node.setdefault(s.node_row, []).append(s)
        nodes = sorted(n for n, ss in by_node.items() if len(ss) >= 2)
        if not nodes:
            raise FinetuneError("no library node has two radar frames to pair; record and evaluate more runs")
        params = self.trainable_parameters()
        opt = torch.optim.Adam(params, lr=tc.lr, betas=(0.9, 0.999))
        self.model.train()
        history = []
        #: nodes an epoch visits: all, or a random subset when they would exceed max_steps_per_epoch
        per_epoch = min(len(nodes), max(1, tc.max_steps_per_epoch // tc.pairs_per_node))
        total = epochs * per_epoch * tc.pairs_per_node
        done = 0
        try:
            for epoch in range(1, epochs + 1):
                t0 = time.perf_counter()
                sums = {"loss": 0.0, "geo": 0.0, "ssim": 0.0, "anchor": 0.0}
                steps = 0
                for node in rng.permutation(nodes)[:per_epoch]:
                    frames = by_node[int(node)]
                    positives = [s for s in frames if s.kind == "positive" and s.label is not None]
                    for _ in range(tc.pairs_per_node):
                        i, j = rng.choice(len(frames), 2, replace=False)
                        anchors = []
                        if positives and tc.anchors_per_node > 0 and tc.anchor_weight > 0:
                            pick = rng.choice(len(positives), min(tc.anchors_per_node, len(positives)), replace=False)
                            anchors = [positives[k] for k in pick]
                        loss, parts = self.step_loss(int(node), [frames[i], frames[j]], anchors)
                        if not torch.isfinite(loss):
                            raise FinetuneError(f"epoch {epoch}: the loss is not finite ({parts}); nothing promoted")
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                        torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
                        opt.step()
                        sums["loss"] += loss.item()
                        for k, v in parts.items():
                            sums[k] += v
                        steps += 1
                        done += 1
                        if progress is not None:
                            progress(done / total)
                st = EpochStats(epoch, *(sums[k] / max(steps, 1) for k in ("loss", "geo", "ssim", "anchor")),
                                steps, time.perf_counter() - t0)
                history.append(st)
                self.log(f"epoch {epoch}/{epochs}: loss {st.loss:.4f} (geo {st.geo:.4f} m^2, ssim {st.ssim:.4f}, "
                         f"anchor {st.anchor:.4f} m^2), {steps} steps, {st.seconds:.1f} s")
                if on_epoch is not None:
                    on_epoch(st)
        finally:
            self.model.eval()
            for p in self.model.parameters():
                p.requires_grad_(False)
        return history

    def save(self, path: Path, extra: dict[str, Any]) -> Path:
        """The fine-tuned network as a slim checkpoint (loadable with weights_only=True)."""
        from ltr2_cmr.cmr.checkpoint import load_checkpoint
        from ltr2_cmr.cmr.export import _save_atomically

        base = load_checkpoint(self.checkpoint)
        ck = {k: base[k] for k in ("loss", "config", "config_hash", "history", "best", "epoch") if k in base}
        ck["model"] = {k: v.detach().float().cpu().clone() for k, v in self.model.state_dict().items()}
        ck["derived_from"] = str(self.checkpoint)
        ck["finetune"] = extra
        return _save_atomically(ck, Path(path))


def translation_errors(T: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """Per-frame translation error (the project's RTE, ``ltr2_core.metrics``) of ``T`` against ``T_ref``."""
    from ltr2_core.metrics import relative_pose_error

    return np.array([relative_pose_error(R, E)[0] for R, E in zip(T_ref, T, strict=True)])


def spread(items: list[Any], k: int) -> list[Any]:
    """At most ``k`` items evenly spread over ``items`` (order kept)."""
    if len(items) <= k:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, k).round().astype(int)]


def replay_registration(route: Any, checkpoint: Path, samples: list[Sample], prior_sigma_m: float | None,
                        device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """The full registration (yaw search, network, plane steps: the repeat's) of each sample from
    its recorded prior: (T_l_r (K, 4, 4), success (K,))."""
    from ltr2_cmr.registration import load_registration_config
    from ltr2_cmr.registration.cmr import CMRRegistration
    from ltr2_cmr.route_scans import scan_to_frame

    method = CMRRegistration(load_registration_config(), checkpoint=checkpoint, device=device)
    targets: dict[int, Any] = {}
    T = np.zeros((len(samples), 4, 4))
    ok = np.zeros(len(samples), bool)
    for i, s in enumerate(samples):
        if s.node_row not in targets:
            scan = route.scan(int(route.node_ids[s.node_row]))
            targets[s.node_row] = method.prepare_target(scan_to_frame(scan, float(route.stamps[s.node_row])))
        res = method.register(targets[s.node_row], radar_frame(s), s.prior, prior_sigma_m)
        T[i], ok[i] = res.T_l_r, res.success
    return T, ok


def gate(route: Any, cfg: FinetuneConfig, old: Finetuner, candidate: Path, heldout: list[Sample],
         negatives: list[Sample], T_teach_base: np.ndarray, T_base_radar: np.ndarray,
         prior_sigma_m: float | None, device: str = "cpu") -> dict[str, Any]:
    """Is ``candidate`` not worse than ``old`` on held-out positives and better on the negatives?"""
    from ltr2_cmr.finetune.drift import TeachPath2D, frame_drift

    g = cfg.gate
    result: dict[str, Any] = {"positive_tolerance_m": g.positive_tolerance_m,
                              "min_negative_gain_m": g.min_negative_gain_m}
    new = Finetuner(route, cfg, candidate, device, log=old.log)
    held = spread([s for s in heldout if s.label is not None], g.max_frames)
    if held:
        labels = np.stack([s.label for s in held])
        T_old, T_new = old.predict(held), new.predict(held)
        e_old, e_new = translation_errors(T_old, labels), translation_errors(T_new, labels)
        result["heldout"] = {"frames": len(held), "old_m": round(float(e_old.mean()), 4),
                             "new_m": round(float(e_new.mean()), 4)}
        truths = [s.truth for s in held]
        if all(t is not None for t in truths):  # simulator: the same against the truth, for the report
            tt = np.stack(truths)
            result["heldout"]["old_true_m"] = round(float(translation_errors(T_old, tt).mean()), 4)
            result["heldout"]["new_true_m"] = round(float(translation_errors(T_new, tt).mean()), 4)
        held_ok = bool(e_new.mean() <= e_old.mean() + g.positive_tolerance_m)
    else:
        result["heldout"] = {"frames": 0}
        held_ok = True  # nothing held out (heldout_fraction 0): the negatives decide alone
    neg = spread(negatives, g.max_frames)
    path = TeachPath2D.from_poses(T_teach_base)
    T_route_l = np.asarray(route.poses)
    nodes = np.array([s.node_row for s in neg], int)
    drifts = {}
    for name, ck in (("old", old.checkpoint), ("new", candidate)):
        T, ok = replay_registration(route, ck, neg, prior_sigma_m, device)
        d, _, T_rb = frame_drift(T_route_l, nodes, T, T_base_radar, path)
        drifts[name] = float(np.mean(d)) if len(d) else float("nan")
        result.setdefault("negatives", {"frames": len(neg)})[f"{name}_drift_m"] = round(drifts[name], 4)
        result["negatives"][f"{name}_success"] = round(float(ok.mean()), 4) if len(ok) else None
        truths = [s.truth for s in neg]
        if neg and all(t is not None for t in truths):
            _, _, T_true = frame_drift(T_route_l, nodes, np.stack(truths), T_base_radar, path)
            err = np.linalg.norm(T_rb[:, :2, 3] - T_true[:, :2, 3], axis=1)
            result["negatives"][f"{name}_true_error_m"] = round(float(err.mean()), 4)
    neg_ok = bool(neg) and math.isfinite(drifts["new"]) and drifts["new"] < drifts["old"] - g.min_negative_gain_m
    result["heldout_ok"], result["negatives_ok"] = held_ok, neg_ok
    result["passed"] = held_ok and neg_ok
    reasons = []
    if not held_ok:
        reasons.append(f"held-out positives worse: {result['heldout']['new_m']} m > {result['heldout']['old_m']} m "
                       f"+ {g.positive_tolerance_m} m")
    if not neg_ok:
        reasons.append(f"negative windows' drift not lower: {drifts.get('new', float('nan')):.4f} m vs "
                       f"{drifts.get('old', float('nan')):.4f} m")
    result["reason"] = "; ".join(reasons) if reasons else "not worse on held-out positives, lower drift on negatives"
    return result
