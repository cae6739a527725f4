"""Doppler ego-velocity of the 4D radar and the motion prior between radar frames.

Paper Sec. III-D, eq. 10-11 (after Doer & Trommer's REVE): every static point seen by a
sensor moving with velocity ``v`` (radar frame) has the Doppler ``doppler_i = -r̂_i · v``
(DESIGN.md §4: positive receding). Stacking ``H = [r̂_1; ...; r̂_N]`` gives the linear model
``doppler = -H v``. Moving objects, multipath ghosts and clutter break it, so ``v`` comes
from RANSAC over minimal 3-point least-squares fits, refit on the consensus set. The
covariance is ``σ² (HᵀH)⁻¹`` with σ² from the inlier residuals.

Beyond the paper: the sensor's velocity at its lever arm on a non-holonomic base gives
the yaw rate too (:func:`base_twist_from_radar_velocity`), so the motion prior
(:func:`motion_prior`) can carry the rotation over one frame period.

Pure numpy; no ROS types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ltr2_core.config import build_model, load_section

STATUSES = ("ok", "zero_velocity", "too_few_points", "ill_conditioned", "no_consensus")
VALID_STATUSES = ("ok", "zero_velocity")
#: Variance (m²/s² or rad²/s²) reported along directions the data does not observe.
UNOBSERVED_VARIANCE = 1.0e6
_CHUNK = 16  # hypotheses scored per vectorised block (early termination between blocks)


class DopplerConfig(BaseModel):
    """Parameters of the Doppler ego-velocity (``doppler:`` in ``config/ltr2.yaml``).

    Defaults are the paper's table "Parameters of the LTR² system" (M, p, η, N_iter,
    γ_doppler); the rest are this implementation's guards.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    min_sample: int = Field(3, ge=3)  #: M, points per RANSAC hypothesis
    confidence: float = Field(0.99, gt=0.0, lt=1.0)  #: p
    inlier_ratio: float = Field(0.7, gt=0.0, le=1.0)  #: η, expected (prior of the adaptive count)
    max_iterations: int = Field(120, ge=1)  #: N_iter, cap of the adaptive count
    inlier_threshold_mps: float = Field(0.10, gt=0.0)  #: γ_doppler, |residual| of an inlier
    min_points: int = Field(5, ge=3)  #: usable points below this: too_few_points
    max_condition_number: float = Field(1.0e4, gt=1.0)  #: of HᵀH (unit directions), above: ill_conditioned
    zero_velocity_threshold_mps: float = Field(0.05, ge=0.0)  #: median |doppler| below: standstill candidate
    #: ... and at least this fraction of the points within γ_doppler of zero: standstill.
    zero_velocity_min_fraction: float = Field(0.5, ge=0.0, le=1.0)
    min_range_m: float = Field(1.0, ge=0.0)  #: nearer points are dropped
    min_inlier_ratio: float = Field(0.3, ge=0.0, le=1.0)  #: consensus below this fraction: no_consensus
    refine_iterations: int = Field(2, ge=0)  #: re-select inliers with the refit and refit again
    noise_floor_mps: float = Field(0.01, gt=0.0)  #: lower bound of σ in the covariance
    #: With a velocity prior: hypotheses farther than this from it are not considered.
    prior_gate_mps: float = Field(0.25, gt=0.0)
    seed: int = 0  #: RANSAC sampling seed when no rng is given (deterministic by default)

    @classmethod
    def from_yaml_dict(cls, data: dict[str, Any] | None, overrides: dict[str, Any] | None = None) -> DopplerConfig:
        """From the ``doppler`` section, or from a whole ``ltr2.yaml`` mapping holding one.

        ``overrides`` keys are field names, optionally prefixed ``doppler.``
        (:func:`ltr2_core.config.build_model`).
        """
        data = dict(data or {})
        if isinstance(data.get("doppler"), dict):
            data = dict(data["doppler"])
        return build_model(cls, data, overrides, prefix="doppler")


def load_doppler_config(path: Path | str | None = None, overrides: dict[str, Any] | None = None) -> DopplerConfig:
    """Read the ``doppler`` section of ``ltr2.yaml`` (a file path, or a directory holding it).

    Default: ``ltr2.yaml`` in :func:`default_config_dir`. A missing section gives the
    paper's defaults; unknown keys are an error (``extra="forbid"``).
    """
    return load_section("doppler", DopplerConfig, path, overrides)


@dataclass
class EgoVelocity:
    """The radar's ego-velocity in its own frame (``oculii``, forward-left-up).

    ``velocity`` is finite for every status; use it only when :attr:`valid`. For
    ``ill_conditioned`` it is the fit restricted to the observed directions, and the
    covariance carries :data:`UNOBSERVED_VARIANCE` along the others; for
    ``too_few_points``/``no_consensus`` it is zero with that variance everywhere.
    """

    velocity: np.ndarray  #: (3,) m/s, sensor velocity in the radar frame
    covariance: np.ndarray  #: (3, 3) (m/s)²
    inliers: np.ndarray  #: (N,) bool, aligned with the input; False = outlier or dropped
    num_inliers: int
    residual_rms: float  #: m/s over the inliers; inf when there is no fit
    status: str  #: one of STATUSES
    iterations: int = 0  #: RANSAC hypotheses drawn
    num_points: int = 0  #: usable points (finite, beyond min_range)
    stamp: float | None = None  #: the frame's stamp when the input had one
    usable: np.ndarray | None = None  #: (N,) bool, points that passed the finite/min-range filter

    @property
    def valid(self) -> bool:
        return self.status in VALID_STATUSES

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.velocity))

    @property
    def outliers(self) -> np.ndarray:
        """Usable points rejected by the consensus (moving objects, ghosts, clutter)."""
        usable = np.ones_like(self.inliers) if self.usable is None else self.usable
        return usable & ~self.inliers


# -- input handling -------------------------------------------------------------------


def _as_arrays(frame_or_arrays: Any) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(points (N,3), doppler (N,), stamp) from a RadarFrame, a sim RadarScan or a pair."""
    stamp = None
    if isinstance(frame_or_arrays, (tuple, list)):
        if len(frame_or_arrays) != 2:
            raise ValueError("expected (points, doppler)")
        points, doppler = frame_or_arrays
    elif hasattr(frame_or_arrays, "doppler"):
        points = getattr(frame_or_arrays, "points", None)
        if points is None:
            points = getattr(frame_or_arrays, "xyz", None)  # ltr2_sim.types.RadarScan
        if points is None:
            raise ValueError("frame has no points/xyz")
        doppler = frame_or_arrays.doppler
        s = getattr(frame_or_arrays, "stamp", None)
        stamp = float(s) if s is not None else None
    else:
        raise TypeError(f"cannot read points and Doppler from {type(frame_or_arrays).__name__}")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3) if np.size(points) else np.zeros((0, 3))
    doppler = np.asarray(doppler, dtype=np.float64).reshape(-1)
    if points.shape[0] != doppler.shape[0]:
        raise ValueError(f"{points.shape[0]} points but {doppler.shape[0]} Doppler values")
    return points, doppler, stamp


# -- small linear algebra helpers --------------------------------------------------------


def _condition(A: np.ndarray) -> float:
    """Condition number of a symmetric PSD matrix; inf when singular."""
    if not np.all(np.isfinite(A)):
        return math.inf
    w = np.linalg.eigvalsh(A)
    if w[-1] <= 0.0:
        return math.inf
    if w[0] <= w[-1] * 1e-15:
        return math.inf
    return float(w[-1] / w[0])


def _required_iterations(ratio: float, cfg: DopplerConfig) -> int:
    """log(1-p) / log(1-ratio^M), clamped to [1, max_iterations]."""
    w = min(max(ratio, 0.0), 1.0) ** cfg.min_sample
    if w >= 1.0:
        return 1
    if w <= 0.0:
        return cfg.max_iterations
    n = math.log(1.0 - cfg.confidence) / math.log1p(-w)
    return int(min(max(math.ceil(n), 1), cfg.max_iterations))


def _draw_samples(rng: np.random.Generator, n: int, k: int, m: int) -> np.ndarray:
    """k rows of m distinct indices in [0, n)."""
    idx = rng.integers(0, n, size=(k, m))
    for _ in range(1000):
        s = np.sort(idx, axis=1)
        dup = np.any(s[:, 1:] == s[:, :-1], axis=1)
        if not np.any(dup):
            return idx
        idx[dup] = rng.integers(0, n, size=(int(dup.sum()), m))
    return np.stack([rng.choice(n, size=m, replace=False) for _ in range(k)])


def _truncated_fit(H: np.ndarray, d: np.ndarray, cfg: DopplerConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares of d = -H v restricted to well-observed directions, covariance, rms."""
    A = H.T @ H
    w, V = np.linalg.eigh(A)
    keep = w > max(w[-1], 1e-300) / cfg.max_condition_number
    b = -(H.T @ d)
    coef = np.where(keep, (V.T @ b) / np.where(keep, w, 1.0), 0.0)
    v = V @ coef
    r = d + H @ v
    rms = float(np.sqrt(np.mean(r**2))) if len(r) else math.inf
    sigma2 = max(rms**2, cfg.noise_floor_mps**2)
    var = np.where(keep, sigma2 / np.where(keep, w, 1.0), UNOBSERVED_VARIANCE)
    cov = (V * var) @ V.T
    return v, 0.5 * (cov + cov.T), rms


def _failure(status: str, n_input: int, usable: np.ndarray, iterations: int = 0,
             stamp: float | None = None) -> EgoVelocity:
    out = EgoVelocity(
        velocity=np.zeros(3),
        covariance=np.eye(3) * UNOBSERVED_VARIANCE,
        inliers=np.zeros(n_input, dtype=bool),
        num_inliers=0,
        residual_rms=math.inf,
        status=status,
        iterations=iterations,
        num_points=int(usable.sum()),
        stamp=stamp,
        usable=usable,
    )
    return out


# -- the estimator ----------------------------------------------------------------------


def estimate_ego_velocity(frame_or_arrays: Any, cfg: DopplerConfig | None = None,
                          rng: np.random.Generator | int | None = None, prior=None) -> EgoVelocity:
    """RANSAC ego-velocity of the radar from one frame's Doppler (paper eq. 10-11).

    ``frame_or_arrays``: a :class:`~ltr2_core.frames.RadarFrame`, anything with
    ``points`` (or ``xyz``) and ``doppler`` (the simulator's RadarScan), or a pair
    ``(points (N,3), doppler (N,))``; Doppler in the project's sign (positive receding).

    Steps: drop non-finite points and those nearer than ``min_range_m``; fewer than
    ``min_points`` left → ``too_few_points``. Standstill: median |doppler| below
    ``zero_velocity_threshold_mps`` and at least ``zero_velocity_min_fraction`` of the
    points within γ of zero → v = 0, ``zero_velocity``, covariance σ²(HᵀH)⁻¹ from the
    Doppler scatter. ``HᵀH`` of all points ill-conditioned → ``ill_conditioned``.
    Otherwise RANSAC: each hypothesis is the least-squares fit of M random points
    (degenerate samples are skipped but counted); score = inlier count (|residual| ≤ γ),
    ties broken by the lower inlier residual; the count of hypotheses adapts as
    ``log(1-p)/log(1-w^M)`` with w = η at first, then the best hypothesis' inlier ratio,
    capped at ``max_iterations`` (it never stops before one usable hypothesis exists).
    A consensus smaller than ``min_inlier_ratio`` of the points (or than ``min_points``)
    → ``no_consensus``. The winner is refit on its inliers (and the inliers re-selected,
    ``refine_iterations`` times); an ill-conditioned inlier ``HᵀH`` → ``ill_conditioned``.
    Covariance σ²(HᵀH)⁻¹ with σ² = Σr²/(n-3) over the inliers, floored at
    ``noise_floor_mps``².

    ``prior`` (optional): an expected radar velocity (3,) or a valid :class:`EgoVelocity`
    (the previous frame's, or wheel odometry mapped to the radar), for scenes where
    moving objects outnumber the static world: a crowd walking past yields a larger
    consensus than the static points, and inlier count alone picks the crowd. With a
    prior, hypotheses farther than ``prior_gate_mps`` from it are skipped; when none
    survives, or the refit leaves the gate, the result is ``no_consensus`` (a caller
    should then drop a stale prior). The standstill test does not use it.

    Deterministic: ``rng`` None uses ``cfg.seed``; an int seeds a fresh generator.
    """
    cfg = cfg or DopplerConfig()
    if rng is None or isinstance(rng, (int, np.integer)):
        rng = np.random.default_rng(cfg.seed if rng is None else int(rng))
    points, doppler, stamp = _as_arrays(frame_or_arrays)
    n_input = len(doppler)
    v_prior = None
    if prior is not None:
        if isinstance(prior, EgoVelocity):
            v_prior = prior.velocity if prior.valid else None
        else:
            v_prior = np.asarray(prior, dtype=np.float64).reshape(3)
        if v_prior is not None and not np.all(np.isfinite(v_prior)):
            v_prior = None

    with np.errstate(invalid="ignore"):
        rng_m = np.linalg.norm(points, axis=1)
        usable = np.all(np.isfinite(points), axis=1) & np.isfinite(doppler) & (rng_m >= cfg.min_range_m)
        usable &= rng_m > 0.0
    sel = np.flatnonzero(usable)
    n = len(sel)
    if n < max(cfg.min_points, cfg.min_sample):
        return _failure("too_few_points", n_input, usable, stamp=stamp)
    H = points[sel] / rng_m[sel, None]
    d = doppler[sel]

    def result(status: str, v: np.ndarray, cov: np.ndarray, inl_local: np.ndarray, rms: float,
               iterations: int) -> EgoVelocity:
        mask = np.zeros(n_input, dtype=bool)
        mask[sel[inl_local]] = True
        out = EgoVelocity(velocity=np.asarray(v, dtype=np.float64), covariance=np.asarray(cov, dtype=np.float64),
                          inliers=mask, num_inliers=int(inl_local.sum()), residual_rms=float(rms), status=status,
                          iterations=iterations, num_points=n, stamp=stamp, usable=usable)
        return out

    gamma = cfg.inlier_threshold_mps

    # Standstill: the Doppler of the static world is noise around zero.
    abs_d = np.abs(d)
    zero_inl = abs_d <= gamma
    if np.median(abs_d) < cfg.zero_velocity_threshold_mps and zero_inl.mean() >= cfg.zero_velocity_min_fraction:
        Hz, dz = H[zero_inl], d[zero_inl]
        rms = float(np.sqrt(np.mean(dz**2)))
        sigma2 = max(rms**2, cfg.noise_floor_mps**2)
        A = Hz.T @ Hz
        w, V = np.linalg.eigh(A)
        w = np.maximum(w, max(w[-1], 1e-12) / cfg.max_condition_number)
        cov = (V * (sigma2 / w)) @ V.T
        return result("zero_velocity", np.zeros(3), 0.5 * (cov + cov.T), zero_inl, rms, 0)

    # Geometry of the whole frame: if even all points cannot observe v, no subset can.
    if _condition(H.T @ H) > cfg.max_condition_number:
        v, cov, rms = _truncated_fit(H, d, cfg)
        return result("ill_conditioned", v, cov, np.ones(n, dtype=bool), rms, 0)

    # RANSAC over minimal fits, scored in vectorised blocks, terminated adaptively.
    M = cfg.min_sample
    K = cfg.max_iterations
    samples = _draw_samples(rng, n, K, M)
    required = _required_iterations(cfg.inlier_ratio, cfg)
    best_count, best_sse, best_v = -1, math.inf, None
    iterations = 0
    k0 = 0
    while k0 < K and (best_v is None or iterations < required):
        block = samples[k0:k0 + _CHUNK]
        k0 += len(block)
        Hs = H[block]  # (B, M, 3)
        ds = d[block]  # (B, M)
        A = np.einsum("bmi,bmj->bij", Hs, Hs)
        b = -np.einsum("bmi,bm->bi", Hs, ds)
        w = np.linalg.eigvalsh(A)
        good = (w[:, 0] > 0) & (w[:, -1] <= w[:, 0] * cfg.max_condition_number)
        V = np.zeros((len(block), 3))
        if np.any(good):
            V[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
        if v_prior is not None:
            good &= np.linalg.norm(V - v_prior, axis=1) <= cfg.prior_gate_mps
        R = d[None, :] + V @ H.T  # (B, n) residuals
        inl = np.abs(R) <= gamma
        counts = inl.sum(axis=1)
        sse = np.where(inl, R**2, 0.0).sum(axis=1)
        for j in range(len(block)):
            iterations += 1
            if good[j] and (counts[j] > best_count or (counts[j] == best_count and sse[j] < best_sse)):
                best_count, best_sse, best_v = int(counts[j]), float(sse[j]), V[j].copy()
                required = _required_iterations(best_count / n, cfg)
            if best_v is not None and iterations >= required:
                break

    min_consensus = max(cfg.min_points, M, int(math.ceil(cfg.min_inlier_ratio * n)))
    if best_v is None or best_count < min_consensus:
        return _failure("no_consensus", n_input, usable, iterations, stamp)

    # Refit on the consensus; re-select the inliers with the refit.
    inl = np.abs(d + H @ best_v) <= gamma
    v = best_v
    for it in range(cfg.refine_iterations + 1):
        Hi, di = H[inl], d[inl]
        A = Hi.T @ Hi
        if _condition(A) > cfg.max_condition_number:
            break
        v = np.linalg.solve(A, -(Hi.T @ di))
        if it == cfg.refine_iterations:
            break
        new_inl = np.abs(d + H @ v) <= gamma
        if new_inl.sum() < min_consensus or np.array_equal(new_inl, inl):
            break
        inl = new_inl

    Hi, di = H[inl], d[inl]
    A = Hi.T @ Hi
    if _condition(A) > cfg.max_condition_number:
        v, cov, rms = _truncated_fit(Hi, di, cfg)
        return result("ill_conditioned", v, cov, inl, rms, iterations)
    v = np.linalg.solve(A, -(Hi.T @ di))
    if v_prior is not None and np.linalg.norm(v - v_prior) > cfg.prior_gate_mps:
        return _failure("no_consensus", n_input, usable, iterations, stamp)
    r = di + Hi @ v
    n_in = len(di)
    rms = float(np.sqrt(np.mean(r**2)))
    sigma2 = max(float(r @ r) / max(n_in - 3, 1), cfg.noise_floor_mps**2)
    cov = sigma2 * np.linalg.inv(A)
    return result("ok", v, 0.5 * (cov + cov.T), inl, rms, iterations)


# -- motion prior -----------------------------------------------------------------------


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _se3_exp(omega: np.ndarray, v: np.ndarray) -> np.ndarray:
    """exp of the body twist (ω, v) (already multiplied by the time step)."""
    th = float(np.linalg.norm(omega))
    K = _skew(omega)
    K2 = K @ K
    if th < 1e-6:
        a, b, c = 1.0 - th**2 / 6.0, 0.5 - th**2 / 24.0, 1.0 / 6.0 - th**2 / 120.0
    else:
        a, b, c = math.sin(th) / th, (1.0 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * K + b * K2
    T[:3, 3] = (np.eye(3) + b * K + c * K2) @ v
    return T


def frame_motion(velocity, rate_hz: float, yaw_rate: float = 0.0, angular_velocity=None) -> np.ndarray:
    """``T_rm_r(m+1)``: pose of the next radar frame in the current one, one period 1/f later.

    Constant body twist over the period: translation ``v/f`` when there is no rotation
    (paper eq. 11), otherwise the exact arc (SE(3) exponential of ``(ω, v)/f``).
    ``velocity`` (3,) and ``angular_velocity`` (3,) are in the radar frame; ``yaw_rate``
    is a rotation rate about the radar's z axis (the base's yaw rate for a level mount;
    for a tilted mount pass ``angular_velocity = R_base_radarᵀ @ (0, 0, yaw_rate)``).
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    v = np.asarray(velocity, dtype=np.float64).reshape(3)
    w = (np.array([0.0, 0.0, float(yaw_rate)]) if angular_velocity is None
         else np.asarray(angular_velocity, dtype=np.float64).reshape(3))
    dt = 1.0 / float(rate_hz)
    return _se3_exp(w * dt, v * dt)


def motion_prior(velocity, rate_hz: float, yaw_rate: float = 0.0, angular_velocity=None) -> np.ndarray:
    """The paper's Doppler motion prior ``D_m^{m+1}`` (eq. 11: ``D = v_r / f``), 4x4.

    Returned as ``T_r(m+1)_rm`` (it maps points of radar frame m into frame m+1), which
    is what DESIGN.md's priors need: ``T'_ln_r(m+1) = T_ln_rm @ inv(D)`` (eq. 12) and
    ``T'_l(n+1)_r(m+2) = T_l(n+1)_ln @ T_ln_r(m+1) @ inv(D)`` (eq. 9). Its translation has
    magnitude ``|v|/f`` and points backwards (a static point moves by ``-v/f`` in the
    sensor frame); ``inv(D)`` is :func:`frame_motion`. With ``yaw_rate`` (or
    ``angular_velocity``) it also carries the rotation over the period.
    """
    T = frame_motion(velocity, rate_hz, yaw_rate, angular_velocity)
    R, t = T[:3, :3], T[:3, 3]
    D = np.eye(4)
    D[:3, :3] = R.T
    D[:3, 3] = -R.T @ t
    return D


# -- non-holonomic base ----------------------------------------------------------------------


class BaseTwist(NamedTuple):
    """Planar twist of a non-holonomic base recovered from the radar's velocity."""

    v_forward: float  #: m/s along base x
    yaw_rate: float | None  #: rad/s about base z; None when the lever arm gives no yaw information
    lateral_residual: float  #: m/s, base-frame lateral velocity the model leaves unexplained
    vertical_residual: float  #: m/s, base-frame vertical velocity of the radar (0 on flat ground)
    v_forward_var: float  #: (m/s)²
    yaw_rate_var: float  #: (rad/s)², inf when unobservable
    yaw_observable: bool


def radar_velocity_from_base_twist(linear, angular, T_base_radar: np.ndarray) -> np.ndarray:
    """Velocity of the radar in its own frame: ``R_brᵀ (v_b + ω × r)``, r = t(T_base_radar)."""
    T = np.asarray(T_base_radar, dtype=np.float64)
    vb = np.asarray(linear, dtype=np.float64).reshape(3)
    wb = np.asarray(angular, dtype=np.float64).reshape(3)
    return T[:3, :3].T @ (vb + np.cross(wb, T[:3, 3]))


def base_twist_from_radar_velocity(v_radar, T_base_radar: np.ndarray, covariance=None,
                                   min_lever_arm_m: float = 0.05) -> BaseTwist:
    """Forward speed and yaw rate of a non-holonomic, flat-driving base from the radar velocity.

    The radar at lever arm ``r = t(T_base_radar)`` moves with ``v_r = R_brᵀ (v_b + ω × r)``.
    With the base's lateral and vertical velocity zero and ω = (0, 0, ω_z), the radar
    velocity in base axes ``u = R_br v_r`` obeys ``u_x = v_x - r_y ω_z`` and
    ``u_y = r_x ω_z``: two equations, two unknowns, solved exactly
    (``ω_z = u_y / r_x``, ``v_x = u_x + r_y ω_z``), so ``lateral_residual`` is 0 then and
    ``vertical_residual = u_z`` is the model check that remains (slopes, pitching, a
    wrong extrinsic or a bad Doppler fit make it large).

    Radar on the rear-axle line (``|r_x| < min_lever_arm_m``, through the base's centre
    of rotation): its lateral velocity carries no yaw information; ``yaw_rate`` is None,
    ``yaw_rate_var`` inf, ``yaw_observable`` False, ``v_forward = u_x`` (biased by
    ``-r_y ω_z`` if the radar also sits off the centre line) and ``lateral_residual = u_y``
    (side slip). Variances come from ``covariance`` (3x3, of ``v_radar``, e.g.
    :attr:`EgoVelocity.covariance`): ``var ω_z = var(u_y) / r_x²``; without it they are 0.
    """
    T = np.asarray(T_base_radar, dtype=np.float64)
    R, r = T[:3, :3], T[:3, 3]
    u = R @ np.asarray(v_radar, dtype=np.float64).reshape(3)
    S = np.zeros((3, 3)) if covariance is None else R @ np.asarray(covariance, dtype=np.float64) @ R.T
    rx, ry = float(r[0]), float(r[1])
    if abs(rx) < min_lever_arm_m:
        return BaseTwist(float(u[0]), None, float(u[1]), float(u[2]), float(S[0, 0]), math.inf, False)
    wz = u[1] / rx
    vx = u[0] + ry * wz
    J = np.array([[1.0, ry / rx, 0.0], [0.0, 1.0 / rx, 0.0]])
    C = J @ S @ J.T
    return BaseTwist(float(vx), float(wz), 0.0, float(u[2]), float(C[0, 0]), float(C[1, 1]), True)
