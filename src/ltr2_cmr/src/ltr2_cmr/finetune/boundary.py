"""Fitting the window classifier on labelled runs (paper Fig. ATE_classify; DESIGN.md §5).

Each labelled run (none, pedestrians, parked-cars, static-change) is evaluated like any run;
its windows' (mu, sigma) form a class. A Gaussian per class is reported (mean, covariance),
and the line ``mu = a sigma + b`` separating static change from the rest is fitted by
logistic regression on the windows (scipy's L-BFGS on the mean log-loss, classes weighted to
equal total weight so a long unchanged route does not drown a short change): the classifier's
``mu - a sigma - b > 0`` is then that line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from ltr2_cmr.finetune import FinetuneError
from ltr2_cmr.finetune.config import FinetuneConfig
from ltr2_core.atomic import write_json

LABELS = ("none", "pedestrians", "parked-cars", "static-change")


def fit_line(mu: np.ndarray, sigma: np.ndarray, positive: np.ndarray) -> tuple[float, float, float]:
    """(a, b, training accuracy) of the logistic boundary between ``positive`` windows and the rest."""
    mu, sigma, y = np.asarray(mu, float), np.asarray(sigma, float), np.asarray(positive, bool).astype(float)
    if y.sum() == 0 or y.sum() == len(y):
        raise FinetuneError("fit-boundary needs windows of static change and of at least one other class")
    X = np.column_stack([np.ones_like(mu), mu, sigma])
    scale = np.array([1.0, max(mu.std(), 1e-6), max(sigma.std(), 1e-6)])
    Xs = X / scale
    w = np.where(y > 0, 0.5 / y.sum(), 0.5 / (len(y) - y.sum()))

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        z = Xs @ theta
        p = 1.0 / (1.0 + np.exp(-z))
        ll = np.logaddexp(0, z) - y * z
        return float(np.sum(w * ll) + 1e-4 * theta[1:] @ theta[1:]), Xs.T @ (w * (p - y)) + 2e-4 * np.r_[0, theta[1:]]

    theta = minimize(loss, np.zeros(3), jac=True, method="L-BFGS-B").x / scale
    if abs(theta[1]) < 1e-9:
        raise FinetuneError("fit-boundary: the windows' mean drift does not separate the classes")
    a, b = -theta[2] / theta[1], -theta[0] / theta[1]
    pred = (mu - a * sigma - b > 0) if theta[1] > 0 else (mu - a * sigma - b < 0)
    return float(a), float(b), float(np.mean(pred == (y > 0)))


def fit_boundary_from_runs(runs: list[tuple[Path, int, str]], cfg: FinetuneConfig, out: Path) -> dict[str, Any]:
    """Evaluate each (route, run, label) without touching its library, fit a, b, write JSON + PNG."""
    from ltr2_cmr.finetune.pipeline import FinetunePipeline
    from ltr2_cmr.finetune.plots import plot_classes

    classes: dict[str, list[tuple[float, float]]] = {k: [] for k in LABELS}
    for route, run, label in runs:
        if label not in LABELS:
            raise FinetuneError(f"unknown label {label!r} (known: {', '.join(LABELS)})")
        ev = FinetunePipeline(route, cfg, out / f"{Path(route).stem}_run{run}", log=lambda m: None
                              ).evaluate(run, update_library=False)
        classes[label] += [(w["mu_m"], w["sigma_m"]) for w in ev["windows"] if w["mu_m"] is not None]
    arrays = {k: np.asarray(v, float).reshape(-1, 2) for k, v in classes.items()}
    ms = np.concatenate([a for a in arrays.values()])
    is_change = np.concatenate([np.full(len(a), k == "static-change") for k, a in arrays.items()])
    a, b, acc = fit_line(ms[:, 0], ms[:, 1], is_change)
    out.mkdir(parents=True, exist_ok=True)
    res = {"a": round(a, 4), "b": round(b, 4), "accuracy": round(acc, 4),
           "classes": {k: {"windows": int(len(v)), "mean": np.round(v.mean(0), 4).tolist() if len(v) else None,
                           "cov": np.round(np.cov(v.T), 6).tolist() if len(v) > 2 else None}
                       for k, v in arrays.items()},
           "runs": [[str(r), i, lab] for r, i, lab in runs], "config": cfg.model_dump(mode="json"),
           "paper_defaults": {"a": 0.3, "b": 0.245}}
    write_json(out / "boundary.json", res)
    plot_classes(out / "boundary.png", arrays, a, b, f"window drift classes; fitted mu = {a:.3f} sigma + {b:.3f} "
                                                  f"(accuracy {acc:.2f})")
    return res
