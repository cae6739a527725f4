"""Repeat graph (paper Sec. III-D): radar poses in the route frame, fused over a fixed lag.

Variables: one Pose3 ``r_m`` = ``T_route_rm`` per radar frame m. The teach nodes are fixed and
known (``T_route_ln``), so a CMR output ``T_ln_rm`` is a PriorFactorPose3 on ``r_m`` with mean
``T_route_ln @ T_ln_rm`` (the same as a between factor to a clamped node) under a robust noise
model (Cauchy by default, ``k`` in sigmas) so a gross CMR failure is outvoted by the motion
chain. The Doppler motion prior ``D = T_r(m-1)_rm`` (pose of frame m in frame m-1) is a
BetweenFactorPose3(r_{m-1}, r_m, D) with the caller's covariance plus floors
(``cov + diag(floor^2)``); wheel odometry, when given, is one more between factor.

Frames that lack something are still constrained, so the system never goes singular:
- no registration: the frame is dead-reckoned on its motion factor;
- no motion (Doppler failure, a frame after a gap): a loose between to the previous frame with
  the last accepted motion as mean (constant velocity; identity before any) and sigmas
  ``missing_motion_sigma_*`` (1 m, 20 deg by default), so the registration decides;
- the first frame: no previous frame, so its registration alone, or, without one, a loose prior
  (``initial_prior_sigma_*``) on the caller's initial guess.

A frame may also carry a *terrain* prior ``(T_route_rm, cov)``: a PriorFactorPose3 whose
covariance is tight only where the ground fixes the pose (roll, pitch, height on a 3-D route)
and loose elsewhere; the caller builds it (``ltr2_ros.repeat``, beyond the paper).

Online, :class:`RepeatGraph` feeds these factors to a GTSAM fixed-lag smoother (batch LM or
iSAM2), keyed by the frame stamps, so only the last ``lag_s`` seconds are variables and older
frames are marginalised into a prior. Offline, :func:`batch_smooth` solves one LM problem over
all frames with the same factors (built by the same code) for evaluation.

All covariances are 6x6 in GTSAM order (rotation first); use ``ltr2_gtsam.noise`` to convert
ROS ones. The chi2 of a registration is its squared Mahalanobis distance under the *Gaussian*
model (not the robust loss) at the current estimate, comparable against ``outlier_chi2``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, NonNegativeInt, PositiveFloat, PositiveInt

from ltr2_gtsam.noise import (
    RobustKind,
    add_floors,
    base_gaussian,
    covariance_from_sigmas,
    gaussian_from_covariance,
    robust,
)

Registration = tuple[np.ndarray, np.ndarray, np.ndarray | None]  # (T_route_ln, T_ln_rm, cov GTSAM order | None)
Motion = tuple[np.ndarray, np.ndarray | None]  # (D = T_r(m-1)_rm, cov GTSAM order | None)


class RepeatGraphConfig(BaseModel):
    """Noise models, robust kernel and smoother of the repeat graph (angles in degrees where named)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    lag_s: PositiveFloat = 3.0
    registration_sigma_t_m: PositiveFloat = 0.10
    registration_sigma_rot_deg: PositiveFloat = 1.0
    robust_kernel: RobustKind = "cauchy"
    robust_k: PositiveFloat = 1.0
    motion_sigma_floor_t_m: PositiveFloat = 0.02
    motion_sigma_floor_rot_deg: PositiveFloat = 0.5
    #: the wheel odometry factor's own floors (as the motion floors by default, which it shared
    #: before): at 0.1-0.5 deg a frame, 1.2-6 deg a metre at 1.2 m/s, they leave the heading to
    #: the registrations whatever the wheel covariance says; lower them for a wheel model that
    #: should hold it (``RepeatConfig.wheel_noise``)
    wheel_sigma_floor_t_m: PositiveFloat = 0.02
    wheel_sigma_floor_rot_deg: PositiveFloat = 0.5
    missing_motion_sigma_t_m: PositiveFloat = 1.0
    missing_motion_sigma_rot_deg: PositiveFloat = 20.0
    initial_prior_sigma_t_m: PositiveFloat = 1.0
    initial_prior_sigma_rot_deg: PositiveFloat = 10.0
    smoother: Literal["batch", "incremental"] = "batch"
    # chi2 with 6 degrees of freedom, 99.9 % quantile: a Gaussian inlier exceeds it once in 1000.
    outlier_chi2: PositiveFloat = 22.458
    max_iterations: PositiveInt = 50  # LM iterations (batch smoother and batch_smooth)
    relinearize_threshold: PositiveFloat = 0.01  # iSAM2
    incremental_extra_updates: NonNegativeInt = 1  # extra iSAM2 iterations per frame (robust kernels)
    keep_history: bool = True  # keep every frame's inputs (for batch_smooth); False keeps the window only


def repeat_key(m: int) -> int:
    """GTSAM key of radar frame m."""
    return gtsam.symbol("r", int(m))


def doppler_motion_covariance(velocity_cov: np.ndarray, dt: float, yaw_rate_var: float | None = None) -> np.ndarray:
    """Covariance (GTSAM order) of ``D = v dt`` from the Doppler velocity covariance (3x3, m^2/s^2).

    Translation: ``velocity_cov * dt^2``; rotation: ``yaw_rate_var * dt^2`` on z when the yaw rate
    is estimated, else tiny (the floors of the graph then carry the rotation uncertainty).
    """
    V = np.asarray(velocity_cov, dtype=float).reshape(3, 3)
    C = np.zeros((6, 6))
    C[3:, 3:] = V * dt**2
    if yaw_rate_var is not None:
        C[2, 2] = float(yaw_rate_var) * dt**2
    return C


@dataclass
class FrameRecord:
    """Everything one frame contributed, enough to rebuild the graph (online or batch)."""

    m: int
    stamp: float
    motion: Motion | None
    registration: Registration | None
    wheel: Motion | None
    initial_guess: np.ndarray | None
    terrain: Motion | None = None  # (T_route_rm, cov): a partial prior from the ground (see module doc)
    factors: list = field(default_factory=list)  # the gtsam factors built for this frame
    registration_factor: object | None = None
    online_estimate: np.ndarray | None = None  # estimate returned by add_frame (causal)


def _as_T(T) -> np.ndarray:
    A = np.asarray(T, dtype=float)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise ValueError(f"expected a finite 4x4 transform, got shape {A.shape}")
    return A


def _normalise_motion(motion) -> Motion | None:
    if motion is None:
        return None
    if isinstance(motion, np.ndarray) and motion.shape == (4, 4):
        return (_as_T(motion), None)
    D, cov = motion
    return (_as_T(D), None if cov is None else np.asarray(cov, dtype=float).reshape(6, 6))


def _normalise_registration(reg) -> Registration | None:
    if reg is None:
        return None
    T_route_ln, T_ln_rm, cov = reg
    return (_as_T(T_route_ln), _as_T(T_ln_rm), None if cov is None else np.asarray(cov, dtype=float).reshape(6, 6))


class _FactorBuilder:
    """Turns one frame's inputs into factors; shared by the online graph and batch_smooth."""

    def __init__(self, cfg: RepeatGraphConfig) -> None:
        self.cfg = cfg
        c = cfg
        self.registration_cov = covariance_from_sigmas(
            np.radians(c.registration_sigma_rot_deg), c.registration_sigma_t_m
        )
        self.missing_noise = gaussian_from_covariance(
            covariance_from_sigmas(np.radians(c.missing_motion_sigma_rot_deg), c.missing_motion_sigma_t_m)
        )
        self.initial_noise = gaussian_from_covariance(
            covariance_from_sigmas(np.radians(c.initial_prior_sigma_rot_deg), c.initial_prior_sigma_t_m)
        )
        self.last_motion = np.eye(4)  # constant-velocity mean for a frame without motion

    def motion_noise(self, cov: np.ndarray | None) -> gtsam.noiseModel.Base:
        c = self.cfg
        return gaussian_from_covariance(add_floors(cov, np.radians(c.motion_sigma_floor_rot_deg),
                                                   c.motion_sigma_floor_t_m))

    def wheel_noise(self, cov: np.ndarray | None) -> gtsam.noiseModel.Base:
        c = self.cfg
        return gaussian_from_covariance(add_floors(cov, np.radians(c.wheel_sigma_floor_rot_deg),
                                                   c.wheel_sigma_floor_t_m))

    def registration_noise(self, cov: np.ndarray | None) -> gtsam.noiseModel.Base:
        base = gaussian_from_covariance(self.registration_cov if cov is None else cov)
        return robust(base, self.cfg.robust_kernel, self.cfg.robust_k)

    def build(self, rec: FrameRecord, prev_m: int | None) -> tuple[np.ndarray | None, list, object | None]:
        """Factors of ``rec`` (previous frame ``prev_m``); returns (motion mean used, factors, registration factor)."""
        key = repeat_key(rec.m)
        factors: list = []
        used: np.ndarray | None = None
        if prev_m is not None:
            pk = repeat_key(prev_m)
            if rec.motion is not None:
                D, cov = rec.motion
                factors.append(gtsam.BetweenFactorPose3(pk, key, gtsam.Pose3(D), self.motion_noise(cov)))
                self.last_motion = D
                used = D
            else:
                used = self.last_motion
                factors.append(gtsam.BetweenFactorPose3(pk, key, gtsam.Pose3(used), self.missing_noise))
            if rec.wheel is not None:
                W, wcov = rec.wheel
                factors.append(gtsam.BetweenFactorPose3(pk, key, gtsam.Pose3(W), self.wheel_noise(wcov)))
        reg_factor = None
        if rec.registration is not None:
            T_route_ln, T_ln_rm, cov = rec.registration
            reg_factor = gtsam.PriorFactorPose3(key, gtsam.Pose3(T_route_ln @ T_ln_rm), self.registration_noise(cov))
            factors.append(reg_factor)
        elif prev_m is None:
            if rec.initial_guess is None:
                raise ValueError(f"frame {rec.m}: the first frame needs a registration or an initial guess")
            factors.append(gtsam.PriorFactorPose3(key, gtsam.Pose3(rec.initial_guess), self.initial_noise))
        if rec.terrain is not None:
            T_t, cov_t = rec.terrain
            if cov_t is None:
                raise ValueError(f"frame {rec.m}: a terrain prior needs its covariance")
            factors.append(gtsam.PriorFactorPose3(key, gtsam.Pose3(T_t), gaussian_from_covariance(cov_t)))
        return used, factors, reg_factor


def registration_chi2(factor, T_route_rm: np.ndarray) -> float:
    """Squared Mahalanobis distance of a registration prior at ``T_route_rm`` (Gaussian part of its model)."""
    values = gtsam.Values()
    values.insert(factor.keys()[0], gtsam.Pose3(T_route_rm))
    e = np.asarray(factor.unwhitenedError(values), dtype=float)
    return float(base_gaussian(factor.noiseModel()).squaredMahalanobisDistance(e))


class RepeatGraph:
    """Online repeat localisation: add one radar frame at a time, read the fixed-lag estimate."""

    def __init__(self, cfg: RepeatGraphConfig | None = None) -> None:
        self.cfg = cfg or RepeatGraphConfig()
        self._builder = _FactorBuilder(self.cfg)
        self._smoother = self._make_smoother()
        self._records: list[FrameRecord] = []
        self._by_m: dict[int, FrameRecord] = {}
        self._estimates: dict[int, np.ndarray] = {}  # latest estimate per frame (frozen once marginalised)
        self._last_m: int | None = None
        self._last_stamp: float | None = None
        self._last_registration_m: int | None = None

    def _make_smoother(self):
        c = self.cfg
        if c.smoother == "batch":
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(c.max_iterations)
            return gtsam.BatchFixedLagSmoother(c.lag_s, params)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(c.relinearize_threshold)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # reuse slots of marginalised factors: bounded memory
        return gtsam.IncrementalFixedLagSmoother(c.lag_s, params)

    # -- online -------------------------------------------------------------------------------

    def add_frame(
        self,
        m: int,
        stamp: float,
        D_prev_m: np.ndarray | None,
        D_cov: np.ndarray | None,
        registration: Registration | None,
        initial_guess: np.ndarray | None = None,
        wheel: Motion | None = None,
        terrain: Motion | None = None,
    ) -> np.ndarray:
        """Add radar frame m at ``stamp`` (s) and return the current estimate of ``T_route_rm``.

        ``D_prev_m`` is the Doppler motion from the previously added frame (``None``: no motion
        factor, a loose constant-velocity between instead); ``registration`` is
        ``(T_route_ln, T_ln_rm, cov | None)``; ``initial_guess`` overrides the linearisation point
        (default: previous estimate composed with the motion, or the registration for the first
        frame); ``wheel`` is ``(T_r(m-1)_rm, cov | None)`` from wheel odometry; ``terrain`` is
        ``(T_route_rm, cov)``, a partial prior from the ground (module doc).

        If the smoother raises (e.g. an indeterminate system), the frame is not recorded and the
        exception propagates; :meth:`rebuild` then restarts the smoother from the window.
        """
        m = int(m)
        stamp = float(stamp)
        if self._last_m is not None and m <= self._last_m:
            raise ValueError(f"frame {m} does not come after frame {self._last_m}")
        if self._last_stamp is not None and stamp < self._last_stamp:
            raise ValueError(f"stamp {stamp} is earlier than the previous frame's {self._last_stamp}")
        motion = None if D_prev_m is None else _normalise_motion((D_prev_m, D_cov))
        rec = FrameRecord(
            m=m,
            stamp=stamp,
            motion=motion,
            registration=_normalise_registration(registration),
            wheel=_normalise_motion(wheel),
            initial_guess=None if initial_guess is None else _as_T(initial_guess),
            terrain=_normalise_motion(terrain),
        )
        used, factors, reg_factor = self._builder.build(rec, self._last_m)
        rec.factors, rec.registration_factor = factors, reg_factor

        if rec.initial_guess is not None:
            guess = rec.initial_guess
        elif self._last_m is not None:
            guess = self._estimates[self._last_m] @ used
        else:
            T_route_ln, T_ln_rm, _ = rec.registration  # build() guarantees one exists
            guess = T_route_ln @ T_ln_rm

        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        values = gtsam.Values()
        values.insert(repeat_key(m), gtsam.Pose3(guess))
        self._update(graph, values, {repeat_key(m): stamp})

        self._records.append(rec)
        self._by_m[m] = rec
        self._last_m, self._last_stamp = m, stamp
        if reg_factor is not None:
            self._last_registration_m = m
        self._refresh_estimates()
        rec.online_estimate = self._estimates[m].copy()
        self._trim_history()
        return rec.online_estimate.copy()

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float]) -> None:
        self._smoother.update(graph, values, stamps)
        if self.cfg.smoother == "incremental":
            for _ in range(self.cfg.incremental_extra_updates):
                self._smoother.update()

    def _refresh_estimates(self) -> None:
        est = self._smoother.calculateEstimate()
        for key in est.keys():
            self._estimates[gtsam.Symbol(key).index()] = est.atPose3(key).matrix()

    def _trim_history(self) -> None:
        if self.cfg.keep_history:
            return
        window = self.window_frames()
        oldest = window[0] if window else self._last_m
        keep = [r for r in self._records if r.m >= oldest]
        for r in self._records[: len(self._records) - len(keep)]:
            self._by_m.pop(r.m, None)
            self._estimates.pop(r.m, None)
        self._records = keep

    # -- queries --------------------------------------------------------------------------------

    def window_frames(self) -> list[int]:
        """Frames currently variables of the smoother (the lag window), oldest first."""
        return sorted(gtsam.Symbol(k).index() for k in self._smoother.timestamps())

    @property
    def num_variables(self) -> int:
        """Variables in the smoother now; bounded by ``lag_s`` times the frame rate (plus one)."""
        return len(self._smoother.timestamps())

    @property
    def num_factors(self) -> int:
        """Non-empty factors in the smoother now (marginal priors included)."""
        factors = self._smoother.getFactors()
        return sum(1 for i in range(factors.size()) if factors.at(i) is not None)

    def estimate(self, m: int) -> np.ndarray:
        """Latest estimate of ``T_route_rm``: smoothed while m is in the window, frozen after."""
        return self._estimates[int(m)].copy()

    def online_estimate(self, m: int) -> np.ndarray:
        """Estimate of frame m returned when it was added (causal, what a controller saw)."""
        return self._by_m[int(m)].online_estimate.copy()

    def covariance(self, m: int) -> np.ndarray:
        """Marginal covariance (6x6 GTSAM order, frame m's own tangent) of a frame inside the window."""
        key = repeat_key(m)
        if key not in self._smoother.timestamps():
            raise KeyError(f"frame {m} is not in the smoother's window {self.window_frames()[:1]}...")
        if self.cfg.smoother == "incremental":
            return np.asarray(self._smoother.marginalCovariance(key), dtype=float)
        # The smoother's own graph, with the empty slots its marginalisation leaves: linearising
        # skips them (tested against a copy without them). Copying the factors into a new graph
        # first cost 0.3 ms of Python a frame (measured).
        marginals = gtsam.Marginals(self._smoother.getFactors(), self._smoother.calculateEstimate())
        return np.asarray(marginals.marginalCovariance(key), dtype=float)

    def registration_chi2(self, m: int | None = None) -> float | None:
        """chi2 of frame m's registration at its latest estimate (default: the last registered frame).

        ``None`` when the frame had no registration. Compare with ``cfg.outlier_chi2``.
        """
        if m is None:
            m = self._last_registration_m
            if m is None:
                return None
        rec = self._by_m[int(m)]
        if rec.registration_factor is None:
            return None
        return registration_chi2(rec.registration_factor, self._estimates[rec.m])

    def whitened_error_of_last_registration(self) -> float | None:
        """Mahalanobis distance (sigmas, sqrt of chi2) of the last registration at the current estimate."""
        chi2 = self.registration_chi2()
        return None if chi2 is None else float(np.sqrt(chi2))

    def is_registration_outlier(self, m: int | None = None) -> bool | None:
        """Whether frame m's registration (default: the last one) exceeds ``cfg.outlier_chi2``."""
        chi2 = self.registration_chi2(m)
        return None if chi2 is None else bool(chi2 > self.cfg.outlier_chi2)

    def history(self) -> list[FrameRecord]:
        """Recorded frames, oldest first (all of them unless ``keep_history`` is False)."""
        return list(self._records)

    # -- recovery and offline ----------------------------------------------------------------------

    def rebuild(self) -> None:
        """Recreate the smoother from the frames in the window (e.g. after a solver exception).

        The oldest frame in the window is anchored with a Gaussian prior at its current estimate and
        marginal covariance (this stands for everything marginalised before it); the later frames'
        recorded factors are re-added with their current estimates as linearisation points.
        Approximate: the anchor's marginal already holds the window's own information, so the
        rebuilt window starts slightly over-confident; a recovery path, not normal operation.
        """
        window = self.window_frames()
        if not window:
            return
        oldest = window[0]
        try:
            anchor_cov = self.covariance(oldest)
        except RuntimeError:  # the smoother may be the reason for rebuilding
            anchor_cov = covariance_from_sigmas(
                np.radians(self.cfg.initial_prior_sigma_rot_deg), self.cfg.initial_prior_sigma_t_m
            )
        in_window = set(window)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        anchor = gaussian_from_covariance(anchor_cov)
        graph.add(gtsam.PriorFactorPose3(repeat_key(oldest), gtsam.Pose3(self._estimates[oldest]), anchor))
        for m in window:
            rec = self._by_m[m]
            values.insert(repeat_key(m), gtsam.Pose3(self._estimates[m]))
            stamps[repeat_key(m)] = rec.stamp
            for f in rec.factors:
                if all(gtsam.Symbol(k).index() in in_window for k in f.keys()):
                    graph.add(f)
        self._smoother = self._make_smoother()
        self._update(graph, values, stamps)
        self._refresh_estimates()

    def batch_smooth(self) -> np.ndarray:
        """Full batch LM over every recorded frame, initialised at the latest online estimates: (M, 4, 4)."""
        recs = self._records
        return batch_smooth(
            [r.stamp for r in recs],
            [r.motion for r in recs],
            [r.registration for r in recs],
            self.cfg,
            wheels=[r.wheel for r in recs],
            terrains=[r.terrain for r in recs],
            initial=np.stack([self._estimates[r.m] for r in recs]),
            first_guess=(recs[0].initial_guess if recs[0].initial_guess is not None else self._estimates[recs[0].m])
            if recs
            else None,
        )


def batch_smooth(
    stamps: Sequence[float],
    motions: Sequence[Motion | np.ndarray | None],
    registrations: Sequence[Registration | None],
    cfg: RepeatGraphConfig | None = None,
    *,
    wheels: Sequence[Motion | None] | None = None,
    terrains: Sequence[Motion | None] | None = None,
    initial: np.ndarray | None = None,
    first_guess: np.ndarray | None = None,
) -> np.ndarray:
    """Offline smoothing of a whole repeat: one LM over all M frames with the online graph's factors.

    ``motions[m]`` is ``(D_prev_m, cov | None)`` (or a bare 4x4, or None; entry 0 is ignored),
    ``registrations[m]`` is ``(T_route_ln, T_ln_rm, cov | None)`` or None; ``terrains[m]`` a
    terrain prior ``(T_route_rm, cov)`` or None. Without ``initial``
    (M, 4, 4) the linearisation point comes from an online pass over the same data: robust kernels
    need a start near the answer, and a causal filter provides one. ``first_guess`` plays the role
    of ``add_frame``'s initial guess for frame 0 when it has no registration. Returns (M, 4, 4).
    """
    cfg = cfg or RepeatGraphConfig()
    M = len(stamps)
    if (len(motions) != M or len(registrations) != M or (wheels is not None and len(wheels) != M)
            or (terrains is not None and len(terrains) != M)):
        raise ValueError("stamps, motions, registrations (and wheels, terrains) must have one entry per frame")
    if M == 0:
        return np.zeros((0, 4, 4))
    wheels = wheels if wheels is not None else [None] * M
    terrains = terrains if terrains is not None else [None] * M
    recs = [
        FrameRecord(
            m=m,
            stamp=float(stamps[m]),
            motion=_normalise_motion(motions[m]) if m > 0 else None,
            registration=_normalise_registration(registrations[m]),
            wheel=_normalise_motion(wheels[m]) if m > 0 else None,
            initial_guess=None if (m > 0 or first_guess is None) else _as_T(first_guess),
            terrain=_normalise_motion(terrains[m]),
        )
        for m in range(M)
    ]
    if initial is None:
        online = RepeatGraph(cfg.model_copy(update={"keep_history": False}))
        initial = np.stack(
            [
                online.add_frame(
                    r.m,
                    r.stamp,
                    None if r.motion is None else r.motion[0],
                    None if r.motion is None else r.motion[1],
                    r.registration,
                    r.initial_guess,
                    r.wheel,
                    r.terrain,
                )
                for r in recs
            ]
        )
    initial = np.asarray(initial, dtype=float)
    if initial.shape != (M, 4, 4):
        raise ValueError(f"initial must be ({M}, 4, 4), got {initial.shape}")

    builder = _FactorBuilder(cfg)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for m, rec in enumerate(recs):
        _, factors, _ = builder.build(rec, m - 1 if m > 0 else None)
        for f in factors:
            graph.add(f)
        values.insert(repeat_key(m), gtsam.Pose3(initial[m]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return np.stack([result.atPose3(repeat_key(m)).matrix() for m in range(M)])
