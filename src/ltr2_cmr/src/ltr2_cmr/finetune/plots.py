"""Figures of the fine-tuning phase: drift along the route with the windows shaded (Fig.
fintune_error), the training curves, the window classes and boundary (Fig. ATE_classify)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.atomic import atomic_path


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_drift(path: Path, ev: Any, title: str) -> None:
    """Self-assessed drift per frame along the route; negative windows red, positive blue; the
    simulator's true registration error beside it when known."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4))
    for w in ev.windows:
        if w.label in ("negative", "positive"):
            ax.axvspan(w.start_m, w.end_m, color="tab:red" if w.label == "negative" else "tab:blue", alpha=0.12, lw=0)
    order = np.argsort(ev.s)
    ax.plot(ev.s[order], ev.drift[order], ".", ms=2, color="0.3", label="self-assessed drift (eq. 13)")
    mids = [(w.start_m + w.end_m) / 2 for w in ev.windows if np.isfinite(w.mu)]
    mus = [w.mu for w in ev.windows if np.isfinite(w.mu)]
    ax.plot(mids, mus, "-", color="k", lw=1.2, label="window mean")
    if ev.true_error is not None:
        ax.plot(ev.s[order], ev.true_error[order], ".", ms=2, color="tab:orange", alpha=0.6,
                label="true registration error (simulator)")
    ax.set_xlabel("route position (m)")
    ax.set_ylabel("m")
    ax.set_ylim(0, max(0.6, float(np.nanpercentile(ev.drift, 99)) * 1.1))
    ax.set_title(title[:140], fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_curves(path: Path, history: list[dict[str, Any]], title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    ep = [h["epoch"] for h in history]
    for key in ("loss", "geo", "ssim", "anchor"):
        ax.plot(ep, [h[key] for h in history], marker="o", ms=3, label=key)
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_classes(path: Path, classes: dict[str, np.ndarray], a: float, b: float, title: str) -> None:
    """Windows' (sigma, mu) per class with a Gaussian ellipse each and the line mu = a sigma + b."""
    plt = _plt()
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(6.5, 5))
    colors = {"none": "tab:green", "pedestrians": "tab:blue", "parked-cars": "tab:purple", "static-change": "tab:red"}
    for name, ms in classes.items():
        if len(ms) == 0:
            continue
        c = colors.get(name, "0.4")
        ax.plot(ms[:, 1], ms[:, 0], ".", ms=3, color=c, alpha=0.5, label=f"{name} ({len(ms)})")
        if len(ms) >= 3:
            mean = ms[:, ::-1].mean(0)
            cov = np.cov(ms[:, ::-1].T)
            vals, vecs = np.linalg.eigh(cov)
            ang = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            for k in (1, 2):
                ax.add_patch(Ellipse(mean, 2 * k * np.sqrt(max(vals[1], 0)), 2 * k * np.sqrt(max(vals[0], 0)),
                                     angle=ang, fill=False, color=c, lw=1, alpha=0.8 / k))
    xs = np.linspace(0, max(0.3, max((ms[:, 1].max() for ms in classes.values() if len(ms)), default=0.3)), 50)
    ax.plot(xs, a * xs + b, "k-", lw=1.5, label=f"boundary mu = {a:.3f} sigma + {b:.3f}")
    ax.set_xlabel("window sigma (m)")
    ax.set_ylabel("window mu (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _save(fig: Any, path: Path) -> None:
    """Write the figure through a temporary file renamed into place (a reader never sees half a PNG)."""
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
