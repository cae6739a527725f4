"""Accuracy metrics shared by every benchmark (DESIGN.md §9).

Open loop: RTE / RYE of an estimated relative pose against the truth, per pair.
Closed loop (later issues): ATE / YAE against the teach path. One module so every
number in every table is computed the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ltr2_core.se3 import invert


def relative_pose_error(T_true: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """Translation error (m, 3D norm) and absolute yaw error (deg) of ``inv(T_true) @ T_est``."""
    E = invert(T_true) @ T_est
    trans = float(np.linalg.norm(E[:3, 3]))
    yaw = float(np.degrees(abs(np.arctan2(E[1, 0], E[0, 0]))))
    return trans, yaw


def signed_translation_error(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """The translation of ``inv(T_true) @ T_est``: the error along the true frame's own axes
    (x forward, y left, z up for a radar frame), signed, so a bias shows; its norm is
    :func:`relative_pose_error`'s translation error."""
    return (invert(T_true) @ T_est)[:3, 3]


@dataclass
class ErrorSummary:
    count: int
    rte_m: float
    rte_std_m: float
    rye_deg: float
    rye_std_deg: float
    rte_median_m: float
    rye_median_deg: float

    def as_dict(self) -> dict[str, float]:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def summarize_errors(trans_m: np.ndarray, yaw_deg: np.ndarray) -> ErrorSummary:
    """Mean, standard deviation and median of RTE and RYE over pairs (NaN if empty)."""
    t = np.asarray(trans_m, dtype=float)
    y = np.asarray(yaw_deg, dtype=float)
    if t.size == 0:
        nan = float("nan")
        return ErrorSummary(0, nan, nan, nan, nan, nan, nan)
    return ErrorSummary(int(t.size), float(t.mean()), float(t.std()), float(y.mean()), float(y.std()),
                        float(np.median(t)), float(np.median(y)))


def percentile_summary(values: np.ndarray, percentiles=(50, 95)) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {f"p{p}": float("nan") for p in percentiles}
    return {f"p{p}": float(np.percentile(v, p)) for p in percentiles}
