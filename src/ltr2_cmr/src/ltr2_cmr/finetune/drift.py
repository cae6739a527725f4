"""Self-assessed drift of a recorded repeat (paper Sec. III-E "Evaluation and Sampling", eq. 13-15).

No ground truth: each registered radar frame's pose in the route, ``T_route_r = T_route_l T_l_r``
(eq. 13, the node's teach pose times the network's output), is brought to the base
(``T_route_r inv(T_base_radar)``) and its planar distance to the teach base path (the teach
odometry, interpolated between samples) is the frame's drift. Windows of ``window_m`` along the
teach path, every ``stride_m``, give (mu_i, sigma_i); the linear classifier marks negative
windows (abnormal drift: static change), consistent ones are positive. The decision rule fires
when the negative windows' largest mu exceeds tau_mu or they cover more than L_min of route.
Sample selection keeps every negative frame and r_a positive frames per negative one.

Everything here is numpy in, numpy out; :mod:`.library` writes what it selects into the route.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ltr2_cmr.finetune.config import FinetuneConfig


@dataclass
class TeachPath2D:
    """The teach base path as a planar polyline with its arc length."""

    xy: np.ndarray  #: (M, 2)
    s: np.ndarray  #: (M,) arc length at each vertex

    @classmethod
    def from_poses(cls, T_route_base: np.ndarray) -> TeachPath2D:
        xy = np.asarray(T_route_base, float)[:, :2, 3]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("the teach path has fewer than 2 distinct positions")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        return cls(xy, s)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def project(self, q: np.ndarray, candidates: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """(distance to the polyline, arc length of the nearest point) of planar points ``q`` (K, 2).

        The nearest point lies on a segment touching one of the ``candidates`` nearest vertices
        (a KD-tree over the vertices); each of those segments is tried exactly."""
        q = np.asarray(q, float).reshape(-1, 2)
        if len(q) == 0:
            return np.zeros(0), np.zeros(0)
        k = min(candidates, len(self.xy))
        _, idx = cKDTree(self.xy).query(q, k=k)
        idx = np.asarray(idx).reshape(len(q), k)
        best_d = np.full(len(q), np.inf)
        best_s = np.zeros(len(q))
        for j in range(k):
            for seg in (idx[:, j] - 1, idx[:, j]):
                seg = np.clip(seg, 0, len(self.xy) - 2)
                a, b = self.xy[seg], self.xy[seg + 1]
                ab = b - a
                t = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
                p = a + t[:, None] * ab
                d = np.linalg.norm(q - p, axis=1)
                better = d < best_d
                best_d[better] = d[better]
                best_s[better] = (self.s[seg] + t * (self.s[seg + 1] - self.s[seg]))[better]
        return best_d, best_s


def frame_drift(T_route_l: np.ndarray, reg_node: np.ndarray, T_l_r: np.ndarray, T_base_radar: np.ndarray,
                path: TeachPath2D) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 13 drift of frames: (drift m, arc length s m, T_route_base (F, 4, 4)).

    ``T_route_l`` (N, 4, 4) the nodes' teach LiDAR poses, ``reg_node`` (F,) each frame's node row,
    ``T_l_r`` (F, 4, 4) the registration's output, ``T_base_radar`` the repeat robot's extrinsic."""
    T_route_r = np.einsum("fij,fjk->fik", np.asarray(T_route_l)[np.asarray(reg_node, int)], np.asarray(T_l_r))
    T_route_base = T_route_r @ np.linalg.inv(np.asarray(T_base_radar, float))
    d, s = path.project(T_route_base[:, :2, 3])
    return d, s, T_route_base


@dataclass
class Window:
    start_m: float
    end_m: float
    frames: int
    mu: float
    sigma: float
    label: str  #: 'negative', 'positive', 'neutral' (between the two), 'empty' (too few frames)
    margin: float  #: mu - a sigma - b (offset form) or a sigma - mu - b (paper form): > 0 is negative

    def as_dict(self) -> dict[str, Any]:
        return {"start_m": round(self.start_m, 2), "end_m": round(self.end_m, 2), "frames": self.frames,
                "mu_m": _r(self.mu), "sigma_m": _r(self.sigma), "label": self.label, "margin_m": _r(self.margin)}


def _r(x: float, nd: int = 4) -> float | None:
    return round(float(x), nd) if np.isfinite(x) else None


def classifier_margin(mu: np.ndarray, sigma: np.ndarray, cfg: FinetuneConfig) -> np.ndarray:
    """> 0 marks a negative window: mu - a sigma - b ('offset') or a sigma - mu - b ('paper')."""
    mu, sigma = np.asarray(mu, float), np.asarray(sigma, float)
    if cfg.classifier == "paper":
        return cfg.a * sigma - mu - cfg.b
    return mu - cfg.a * sigma - cfg.b


def sliding_windows(s: np.ndarray, drift: np.ndarray, route_length_m: float, cfg: FinetuneConfig) -> list[Window]:
    """Windows [s0, s0 + window_m) every stride_m over [0, route_length_m], classified."""
    s, drift = np.asarray(s, float), np.asarray(drift, float)
    order = np.argsort(s)
    s, drift = s[order], drift[order]
    starts = np.arange(0.0, max(route_length_m - cfg.window_m, 0.0) + 1e-9, cfg.stride_m)
    out = []
    for s0 in starts:
        lo, hi = np.searchsorted(s, s0, "left"), np.searchsorted(s, s0 + cfg.window_m, "left")
        d = drift[lo:hi]
        if len(d) < cfg.min_window_frames:
            out.append(Window(float(s0), float(s0 + cfg.window_m), len(d), np.nan, np.nan, "empty", np.nan))
            continue
        mu, sigma = float(np.mean(d)), float(np.std(d))
        m = float(classifier_margin(mu, sigma, cfg))
        label = "negative" if m > 0 else "positive" if m < -cfg.positive_margin_m else "neutral"
        out.append(Window(float(s0), float(s0 + cfg.window_m), len(d), mu, sigma, label, m))
    return out


def covered_length(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of intervals (overlapping windows count once)."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return float(total)


@dataclass
class Decision:
    fire: bool
    reason: str
    max_negative_mu_m: float
    negative_length_m: float

    def as_dict(self) -> dict[str, Any]:
        return {"fire": self.fire, "reason": self.reason, "max_negative_mu_m": _r(self.max_negative_mu_m),
                "negative_length_m": round(self.negative_length_m, 2)}


def decide(windows: list[Window], cfg: FinetuneConfig) -> Decision:
    """The decision rule: max mu over negative windows > tau_mu, or their length > L_min."""
    neg = [w for w in windows if w.label == "negative"]
    max_mu = max((w.mu for w in neg), default=float("nan"))
    length = covered_length([(w.start_m, w.end_m) for w in neg])
    if not neg:
        return Decision(False, "no negative window", max_mu, 0.0)
    if max_mu > cfg.tau_mu_m:
        return Decision(True, f"max mu of the negative windows {max_mu:.3f} m > tau_mu {cfg.tau_mu_m} m",
                        max_mu, length)
    if length > cfg.min_negative_length_m:
        return Decision(True, f"negative windows cover {length:.1f} m > L_min {cfg.min_negative_length_m} m",
                        max_mu, length)
    return Decision(False, f"{len(neg)} negative window(s): max mu {max_mu:.3f} m <= tau_mu {cfg.tau_mu_m} m and "
                           f"{length:.1f} m <= L_min {cfg.min_negative_length_m} m", max_mu, length)


def in_windows(s: np.ndarray, windows: list[Window], label: str) -> np.ndarray:
    """Which arc lengths lie inside a window of ``label``."""
    s = np.asarray(s, float)
    hit = np.zeros(len(s), bool)
    for w in windows:
        if w.label == label:
            hit |= (s >= w.start_m) & (s < w.end_m)
    return hit


@dataclass
class Selection:
    negative: np.ndarray  #: frame rows (into the evaluated arrays)
    positive: np.ndarray
    candidates_positive: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"negative": int(len(self.negative)), "positive": int(len(self.positive)),
                "positive_candidates": int(self.candidates_positive)}


def select_samples(s: np.ndarray, accepted: np.ndarray, has_label: np.ndarray, windows: list[Window],
                   cfg: FinetuneConfig, rng: np.random.Generator | None = None) -> Selection:
    """Every frame in a negative window, and up to r_a positive frames per negative one from the
    positive windows (outside every negative window, accepted, with the repeat's pose as label),
    drawn at random (seeded) so they spread over the route."""
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    neg = np.flatnonzero(in_windows(s, windows, "negative"))
    cand = np.flatnonzero(in_windows(s, windows, "positive") & ~in_windows(s, windows, "negative")
                          & np.asarray(accepted, bool) & np.asarray(has_label, bool))
    k = min(len(cand), int(round(cfg.positive_ratio * len(neg))))
    pos = np.sort(rng.choice(cand, size=k, replace=False)) if k > 0 else np.zeros(0, np.int64)
    return Selection(neg, pos, len(cand))


@dataclass
class RunEvaluation:
    """What :func:`evaluate_frames` found for one run."""

    rows: np.ndarray  #: frame rows of the run that carry a drift
    drift: np.ndarray
    s: np.ndarray
    windows: list[Window]
    decision: Decision
    selection: Selection
    route_length_m: float
    true_error: np.ndarray | None = None  #: simulator: the registration's true planar error per frame
    true_offset: np.ndarray | None = None  #: simulator: the robot's true distance from the teach path
    extra: dict[str, Any] = field(default_factory=dict)


def evaluate_frames(T_route_l: np.ndarray, T_teach_base: np.ndarray, T_base_radar: np.ndarray,
                    reg_node: np.ndarray, T_l_r: np.ndarray, success: np.ndarray, accepted: np.ndarray,
                    label_ok: np.ndarray, cfg: FinetuneConfig, truth: np.ndarray | None = None) -> RunEvaluation:
    """Drift, windows, decision and samples for one run's frames (see the module docstring).

    ``T_teach_base`` (M, 4, 4): the teach base path; ``truth`` (F, 4, 4) or None: the true
    ``T_l_r`` (simulator), NaN where unknown."""
    path = TeachPath2D.from_poses(T_teach_base)
    use = np.asarray(success, bool) & (np.asarray(reg_node) >= 0) & np.all(np.isfinite(T_l_r), axis=(1, 2))
    if cfg.frames == "accepted":
        use &= np.asarray(accepted, bool)
    rows = np.flatnonzero(use)
    if len(rows) == 0:
        raise ValueError("the run has no registered frame to evaluate")
    drift, s, T_rb = frame_drift(T_route_l, reg_node[rows], T_l_r[rows], T_base_radar, path)
    windows = sliding_windows(s, drift, path.length_m, cfg)
    decision = decide(windows, cfg)
    selection = select_samples(s, np.asarray(accepted)[rows], np.asarray(label_ok)[rows], windows, cfg)
    ev = RunEvaluation(rows, drift, s, windows, decision, selection, path.length_m)
    if truth is not None:
        tr = np.asarray(truth)[rows]
        ok = np.all(np.isfinite(tr), axis=(1, 2))
        if ok.any():
            err = np.full(len(rows), np.nan)
            off = np.full(len(rows), np.nan)
            _, _, T_true_base = frame_drift(T_route_l, reg_node[rows][ok], tr[ok], T_base_radar, path)
            err[ok] = np.linalg.norm(T_rb[ok, :2, 3] - T_true_base[:, :2, 3], axis=1)
            off[ok] = path.project(T_true_base[:, :2, 3])[0]
            ev.true_error, ev.true_offset = err, off
    return ev


def window_stats(s: np.ndarray, values: np.ndarray, windows: list[Window], label: str) -> float:
    """Mean of ``values`` over the frames inside windows of ``label`` (NaN when none)."""
    hit = in_windows(s, windows, label) & np.isfinite(values)
    return float(np.mean(values[hit])) if hit.any() else float("nan")
