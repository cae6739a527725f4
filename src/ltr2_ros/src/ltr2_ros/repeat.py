"""The repeat pipeline: one radar frame in, a localized pose and a velocity command out.

Paper Sec. III-D, DESIGN.md section 5 "Repeat". :class:`RepeatPipeline` is shared by the
repeat node, the closed-loop simulator runner (``ltr2 repeat``) and the tests:

1. Input checks: the frame's stamp is screened first (``HealthMonitor.screen_frame``: not a
   time, far ahead of or behind the clock, out of order); a frame that fails is rejected, its
   reason counted in ``rejected``, and changes nothing: a sensor fault is a frame fault, the
   next good frame is processed as usual. A clock that jumped back (``rosbag play --loop``)
   resets the repeat by itself (``resets``): it starts over as at its first frame. Non-finite
   points and non-finite powers among finite ones are dropped (counted in ``dropped_points``);
   too few points left, a dropout or a stale radar -> a health status.
2. Doppler ego-velocity (``ltr2_cmr.doppler``) -> the motion ``T_r(m-1)_rm`` between frames,
   with the yaw rate from the radar's lateral velocity at its mount offset.
3. Place recognition on the first frame (and on relocalization requests): the frame is
   registered against the route's first nodes, then every node, from the "robot at the node"
   prior; the best registration score wins (the offset breaks ties). After a short loss the
   nodes around the target are tried from the dead-reckoned pose instead, with a shared
   budget on how far successive relocalizations may move it.
4. The prior of the paper's eq. 12 (same node) or eq. 9 (after a switch), the registration
   against the cached node target, and the repeat graph (GTSAM fixed-lag smoother) fusing
   registrations (robust priors) with the Doppler motion (between factors). Along a direction
   the node's scan does not constrain (a corridor's axis, ``ltr2_cmr.degeneracy``) the
   registration keeps the prior's translation and its sigma is inflated.
5. The target-node switch: the paper's δ rule, measured between the base poses (the sensors'
   mount offset removed: the radar sits 0.32 m below and 0.27 m ahead of the LiDAR, so the
   raw ``‖t(T_ln_rm)‖`` never drops below δ = 0.12 m), plus the behind-the-robot rule.
6. Health (``ltr2_ros.health``) and pure pursuit (``ltr2_ros.tracking``) -> the command; the
   robot stops when lost, stale, at the route's end or on a fault.

Each step is one method of :meth:`RepeatPipeline.process`; what the next frame builds on is one
:class:`RepeatState`. The settings are :mod:`ltr2_ros.repeat_config`, the prepared node targets
:mod:`ltr2_ros.route_targets`. No rospy here: numpy in, numpy out.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np

from ltr2_cmr.degeneracy import registration_covariance, remap_translation
from ltr2_cmr.doppler import DopplerConfig
from ltr2_cmr.registration.base import pose_delta
from ltr2_core.frames import LidarFrame, RadarFrame
from ltr2_core.se3 import invert, yaw_of
from ltr2_gtsam.noise import covariance_from_sigmas
from ltr2_gtsam.repeat_graph import RepeatGraph
from ltr2_ros.gc_tuning import freeze_startup_objects
from ltr2_ros.health import HealthMonitor, HealthState, HealthStatus
from ltr2_ros.repeat_config import RepeatConfig, RepeatError
from ltr2_ros.route_targets import RouteTargets
from ltr2_ros.tracking import Command, PurePursuit, TeachPath

__all__ = ["FrameResult", "RepeatPipeline", "RepeatState", "check_route_sensors"]


#: sigmas of the axes a terrain prior leaves free (information ~1e-6 of a metre / radian)
_FREE_T_M = 1.0e3
_FREE_ROT_RAD = 1.0e3


_LOG = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- results


@dataclass
class FrameResult:
    """What one radar frame produced (one row of the per-frame log)."""

    stamp: float
    frame_index: int
    status: HealthStatus
    command: Command | None
    T_route_base: np.ndarray | None  #: None before the first localization
    T_route_radar: np.ndarray | None
    target_node: int
    switched: bool = False
    registration_ok: bool = False
    registration_score: float = float("nan")
    correction_m: float = float("nan")
    correction_deg: float = float("nan")
    chi2: float = float("nan")
    doppler_status: str = ""
    speed_mps: float = float("nan")
    relocalized: bool = False
    message: str = ""
    moving_points: int = 0  #: Doppler outliers (moving objects, ghosts); dropped with drop_moving_points
    radar_points: int = 0  #: finite points of the frame (the registration's cost grows with them)
    #: distance since the last accepted registration that observed its node's weak direction
    weak_axis_m: float = 0.0
    times_ms: dict[str, float] = field(default_factory=dict)
    #: this frame's registration prior and raw registration (T_node_radar, target node), before
    #: the graph: the evaluation compares them with the truth to tell the network's error from
    #: the graph's (None on frames without a registration)
    T_node_radar_prior: np.ndarray | None = None
    T_node_radar_registered: np.ndarray | None = None
    registration_node: int = -1  #: the node of the two above (``target_node`` may have switched since)
    #: the pose the registration method itself started from (after the yaw search); fine-tuning replays it
    T_node_radar_start: np.ndarray | None = None
    #: the method's output whether or not it succeeded (None: the method never ran)
    T_node_radar_output: np.ndarray | None = None
    #: the input check's reason when the frame was rejected unprocessed (``REJECT_REASONS``; the
    #: repeat's state is unchanged, ``message`` says why), "" for a processed frame
    rejected: str = ""
    #: why the repeat reset itself before this frame (a clock that jumped back), else ""
    reset: str = ""

    def log_row(self) -> dict[str, Any]:
        row = {"stamp": _r(self.stamp), "frame": self.frame_index, "state": str(self.status.state),
               "reason": self.status.reason, "target_node": self.target_node, "switched": self.switched,
               "registration_ok": self.registration_ok, "score": _r(self.registration_score),
               "correction_m": _r(self.correction_m), "correction_deg": _r(self.correction_deg),
               "chi2": _r(self.chi2), "doppler": self.doppler_status, "speed_mps": _r(self.speed_mps),
               "relocalized": self.relocalized, "message": self.message, "moving_points": self.moving_points,
               "radar_points": self.radar_points,
               "weak_axis_m": round(self.weak_axis_m, 2),
               "times_ms": {k: round(v, 2) for k, v in self.times_ms.items()}}
        if self.rejected:
            row["rejected"] = self.rejected
        if self.reset:
            row["reset"] = self.reset
        if self.T_route_base is not None and not self.rejected:  # a rejected frame has no pose of its own
            T = self.T_route_base
            row["pose"] = [round(float(T[0, 3]), 4), round(float(T[1, 3]), 4), round(float(T[2, 3]), 4),
                           round(math.atan2(T[1, 0], T[0, 0]), 5)]
        if self.command is not None:
            row["cmd"] = [round(self.command.v, 4), round(self.command.omega, 4)]
        return row


def _r(x: float, nd: int = 4) -> float | None:
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


# ----------------------------------------------------------------------------- pipeline


@dataclass
class RepeatState:
    """One run's state: what the next frame builds on (a clock that jumped back starts it over).

    Paper Sec. III-D: the target node ``n``, the last estimate ``T_route_rm`` (its node-relative
    ``T_ln_rm`` is what eq. 9 and eq. 12 compose the next prior from) and the last Doppler motion;
    beyond the paper, the distances dead-reckoned since the estimate was last fixed and the
    local relocalizations' budget.
    """

    target: int = 0  #: the target node n
    m: int = -1  #: the last frame's index in the repeat graph (0: the frame that localized)
    initialized: bool = False  #: localized at least once since the run started
    finished: bool = False  #: the route's end was reached
    last_stamp: float | None = None
    last_T_route_s: np.ndarray | None = None  #: the last frame's sensor pose in the route frame
    last_T_ln_s: np.ndarray | None = None  #: the same in the target node's LiDAR frame
    last_motion: np.ndarray | None = None  #: the last Doppler motion (constant velocity over a gap)
    switched_last: bool = False
    dead_reckoning_m: float = 0.0  #: since the last accepted registration
    #: dead-reckoned since an accepted registration observed its node's weak direction (health bound)
    weak_axis_m: float = 0.0
    blind_m: float = 0.0  #: dead-reckoned in a row over frames too sparse to register
    #: (m, deg) the local relocalizations have moved the estimate since it last tracked well
    relocalization_used: tuple[float, float] = (0.0, 0.0)
    tracked_since_relocalization_m: float = 0.0
    local_failures: int = 0  #: failed local relocalizations in a row


@dataclass
class _FrameContext:
    """What one frame's steps share (not kept past the frame): its stamp, index, inputs, timings."""

    stamp: float
    m: int
    t_in: float  #: ``perf_counter`` at the frame's arrival
    reset: str  #: the automatic reset this frame caused, else ""
    dt: float | None  #: since the last frame, None at a run's first
    wheel: tuple[np.ndarray, np.ndarray] | None
    times: dict[str, float] = field(default_factory=dict)
    moving: int = 0  #: Doppler outliers (counted once the Doppler has run)
    points: int = 0  #: finite points (counted once the frame is cleaned)
    D: np.ndarray | None = None  #: the frame motion ``T_s(m-1)_sm`` (None: none measured)
    D_cov: np.ndarray | None = None
    ego: Any = None  #: the Doppler fit (or the external motion standing in for it)


class RepeatPipeline:
    """Localize each radar frame against the route and command the base (see module doc)."""

    def __init__(self, route: Any, cfg: RepeatConfig, method: Any, T_base_lidar: np.ndarray,
                 T_base_radar: np.ndarray, doppler_cfg: DopplerConfig | None = None,
                 node_frames: dict[int, LidarFrame] | None = None, T_base_sensor: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.route = route
        self.method = method
        self.T_bl = np.asarray(T_base_lidar, float)
        self.T_br = np.asarray(T_base_radar, float)
        #: the repeat sensor (the radar; the LiDAR for the LiDAR-repeat baseline)
        self.T_bs = self.T_br if T_base_sensor is None else np.asarray(T_base_sensor, float)
        self.doppler_cfg = doppler_cfg or DopplerConfig()
        self.targets = RouteTargets(route, method, cfg.target_cache_nodes, node_frames,
                                    background=cfg.prefetch_background, worker=cfg.prefetch_worker,
                                    # radar-teach baselines: a radar node scan is too sparse for normals
                                    degeneracy=cfg.degeneracy if node_frames is None else None)
        if len(self.targets) < 2:
            raise RepeatError(f"the route has {len(self.targets)} node(s); a repeat needs at least 2")
        T_route_base_nodes = self.targets.T_route_l @ invert(self.T_bl)
        try:
            _, odo = route.odometry()
            dense = odo @ invert(self.T_bl) if len(odo) > 1 else None
        except Exception:  # noqa: BLE001 - an old route without odometry: nodes only
            dense = None
        self.path = TeachPath.from_poses(T_route_base_nodes, dense)
        self.attitude = None
        if cfg.teach_attitude and dense is not None:
            from ltr2_cmr.lidar_attitude import TeachAttitude, is_planar

            if not is_planar(invert(dense[0]) @ dense):
                self.attitude = TeachAttitude(dense)
        self._terrain_cov = self._terrain_prior_covariance()  #: constant: computed once, not per frame
        self.controller = PurePursuit(self.path, cfg.tracking)
        self.health = HealthMonitor(cfg.health)
        self.graph = RepeatGraph(cfg.graph)
        self.state = RepeatState()
        self.latencies_ms: list[float] = []
        #: frames rejected unprocessed, by reason (``ltr2_ros.health.REJECT_REASONS``, and the
        #: reasons a caller adds through :meth:`reject`, e.g. a message that cannot be decoded)
        self.rejected: Counter[str] = Counter()
        #: points dropped from frames that were processed, by reason (``nonfinite_points``: x y z
        #: or Doppler; ``nonfinite_power``; the driver adapter adds its own here when given it)
        self.dropped_points: Counter[str] = Counter()
        self.last_run: dict[str, Any] | None = None  #: how far the run before the last automatic reset got

    @property
    def target(self) -> int:
        """The target node (``state.target``)."""
        return self.state.target

    @property
    def initialized(self) -> bool:
        """Whether the run has localized (``state.initialized``)."""
        return self.state.initialized

    @property
    def finished(self) -> bool:
        """Whether the run reached the route's end (``state.finished``)."""
        return self.state.finished

    @property
    def last_stamp(self) -> float | None:
        """The last processed frame's stamp (``state.last_stamp``)."""
        return self.state.last_stamp

    @property
    def resets(self) -> int:
        """Automatic resets so far (a clock that jumped back); ``last_reset`` says why."""
        return self.health.resets

    @property
    def last_reset(self) -> str:
        return self.health.last_reset

    def _reset_run(self) -> None:
        """Start over as at the first frame (after the health monitor's automatic reset): a fresh
        graph, place recognition from the route's start, the route end no longer reached. How far
        the run before it got is kept in ``last_run`` (its summary)."""
        self.last_run = {"finished": bool(self.state.finished), "target_node": int(self.state.target),
                         "localized": bool(self.state.initialized)}
        self.graph = RepeatGraph(self.cfg.graph)
        # the frame count goes on until the next localization numbers the new graph's frames from 0
        self.state = RepeatState(m=self.state.m)
        self.controller.reset(0)

    # -- helpers -------------------------------------------------------------------------

    def _base_offset(self, T_ln_s: np.ndarray) -> np.ndarray:
        """Repeat base pose in the teach base frame at the node: ``T_bn_bm``."""
        return self.T_bl @ T_ln_s @ invert(self.T_bs)

    def _wheel_radar_velocity(self, wheel: tuple[np.ndarray, Any] | None, dt: float | None) -> np.ndarray | None:
        """The radar's velocity (radar frame) that the wheel odometry's base motion over ``dt`` implies."""
        if wheel is None or dt is None or not (0.0 < dt <= self.cfg.max_frame_gap_s):
            return None
        T = np.asarray(wheel[0], dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return None
        from ltr2_cmr.doppler import radar_velocity_from_base_twist

        return radar_velocity_from_base_twist(T[:3, 3] / dt, [0.0, 0.0, yaw_of(T) / dt], self.T_br)

    def _motion(self, frame: RadarFrame, dt: float | None,
                v_prior: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None, Any]:
        """Frame motion ``T_s(m-1)_sm`` and its covariance (GTSAM order) from the Doppler.

        ``v_prior``: the radar velocity the wheels imply; RANSAC hypotheses farther from it
        than the Doppler config's ``prior_gate_mps`` are not considered (none left: no motion,
        and the caller falls back to the wheels).
        """
        from ltr2_cmr.doppler import base_twist_from_radar_velocity, estimate_ego_velocity, frame_motion

        ego = estimate_ego_velocity(frame, self.doppler_cfg, prior=v_prior)
        if not ego.valid or dt is None or dt <= 0 or dt > self.cfg.max_frame_gap_s:
            return None, None, ego
        tw = base_twist_from_radar_velocity(ego.velocity, self.T_br, ego.covariance)
        wz = tw.yaw_rate if tw.yaw_rate is not None else 0.0
        omega_r = self.T_br[:3, :3].T @ np.array([0.0, 0.0, wz])
        D = frame_motion(ego.velocity, 1.0 / dt, angular_velocity=omega_r)
        cov = np.zeros((6, 6))
        cov[3:, 3:] = np.asarray(ego.covariance) * dt * dt
        yaw_var = tw.yaw_rate_var if math.isfinite(tw.yaw_rate_var) else 0.05
        # The yaw rate comes from the lateral velocity at a 0.3 m lever arm: 0.1 m/s of error
        # (a crowd walking across, a bad fit) is 0.3 rad/s. Its covariance does not know that,
        # so floor it; the wheels and the registrations carry the heading.
        cov[2, 2] = max(yaw_var * dt * dt, math.radians(self.cfg.doppler_yaw_sigma_floor_deg) ** 2)
        cov[0, 0] = cov[1, 1] = math.radians(self.cfg.doppler_roll_pitch_sigma_deg) ** 2
        return D, cov, ego

    def _static_points(self, frame: RadarFrame, ego: Any) -> tuple[RadarFrame, int]:
        """The frame without the Doppler consensus's outliers (moving objects, ghosts), and their count.

        The count is reported whenever the fit is valid; the points are dropped only with
        ``drop_moving_points`` and when enough are left. Unchanged for an external motion (no
        inlier mask) or a fit that is not valid (no consensus: nothing is known to move).
        """
        outliers = getattr(ego, "outliers", None)
        if outliers is None or not ego.valid or len(outliers) != len(frame):
            return frame, 0
        n_out = int(np.count_nonzero(outliers))
        if not self.cfg.drop_moving_points or n_out == 0 or len(frame) - n_out < self.cfg.min_radar_points:
            return frame, n_out
        keep = ~outliers
        extras = {k: np.asarray(v)[keep] for k, v in frame.extras.items() if len(v) == len(frame)}
        return RadarFrame(stamp=frame.stamp, points=np.asarray(frame.points, float)[keep],
                          doppler=np.asarray(frame.doppler)[keep], power_db=np.asarray(frame.power_db)[keep],
                          frame_id=frame.frame_id, power_kind=frame.power_kind, extras=extras), n_out

    def _clean(self, frame: RadarFrame) -> RadarFrame:
        """The frame's points with finite x y z and Doppler, and, when the frame has power readings
        at all, a finite power (a radar without any keeps its points: the CMR then runs without
        intensity); the dropped points are counted in ``dropped_points``."""
        pts = np.asarray(frame.points, float).reshape(-1, 3)
        ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(np.asarray(frame.doppler, float).reshape(-1))
        if not ok.all():
            self.dropped_points["nonfinite_points"] += int(np.count_nonzero(~ok))
        power = np.asarray(frame.power_db, float).reshape(-1)
        if power.shape == ok.shape:
            has_power = np.isfinite(power)
            if has_power[ok].any() and not has_power[ok].all():
                self.dropped_points["nonfinite_power"] += int(np.count_nonzero(ok & ~has_power))
                ok &= has_power
        if ok.all():
            return frame
        return RadarFrame(stamp=frame.stamp, points=pts[ok], doppler=np.asarray(frame.doppler)[ok],
                          power_db=np.asarray(frame.power_db)[ok], frame_id=frame.frame_id,
                          power_kind=frame.power_kind)

    def reject(self, reason: str, detail: str = "", stamp: float | None = None) -> FrameResult:
        """Count a frame rejected unprocessed (``reason``: the counter's key) and say so in a
        FrameResult: the state unchanged, no command (the frame never happened)."""
        self.rejected[reason] += 1
        T_rs = self.state.last_T_route_s
        return FrameResult(float("nan") if stamp is None else float(stamp), -1, self.health.status(stamp), None,
                           None if T_rs is None else T_rs @ invert(self.T_bs), T_rs, self.state.target,
                           message=detail or reason, weak_axis_m=self.state.weak_axis_m, rejected=reason)

    # -- place recognition ------------------------------------------------------------------

    def _register(self, n: int, frame: RadarFrame, prior: np.ndarray, prior_sigma_m: float | None = None) -> Any:
        """Register ``frame`` to node n from ``prior`` (``prior_sigma_m``: its position error per
        axis, None: the registration's default); along a direction node n's scan does not
        constrain, the result keeps the prior's translation (``ltr2_cmr.degeneracy``)."""
        target = self.targets.target(n)
        res = self.method.register(target, frame, prior, prior_sigma_m=prior_sigma_m)
        deg = self.targets.degeneracy(n)
        if deg is not None and deg.degenerate and res.success:
            res = replace(res, T_l_r=remap_translation(res.T_l_r, prior, deg))
        return res

    def _registration_factor(self, n: int, T_l_r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The repeat graph's registration input; a degenerate node's covariance is inflated
        along its weak direction (None: the graph's configured sigmas)."""
        deg = self.targets.degeneracy(n)
        cov = None
        if deg is not None and deg.degenerate:
            g = self.cfg.graph
            cov = registration_covariance(T_l_r, deg, math.radians(g.registration_sigma_rot_deg),
                                          g.registration_sigma_t_m, self.cfg.degeneracy)
        return self.targets.T_route_l[n], T_l_r, cov

    @property
    def _terrain_active(self) -> bool:
        return self.attitude is not None and self.cfg.terrain_prior.enabled

    def _terrain_prior_covariance(self) -> np.ndarray:
        """The terrain prior's covariance on the sensor pose (GTSAM order), from the base's sigmas.

        ``T_route_s = T_route_b @ T_bs``, so a base perturbation ``exp(xi_b)`` is the sensor
        perturbation ``exp(Ad(T_sb) xi_b)``."""
        tp = self.cfg.terrain_prior
        cov_b = covariance_from_sigmas([math.radians(tp.sigma_roll_pitch_deg)] * 2 + [_FREE_ROT_RAD],
                                       [_FREE_T_M, _FREE_T_M, tp.sigma_z_m])
        A = gtsam.Pose3(invert(self.T_bs)).AdjointMap()
        return A @ cov_b @ A.T

    def _terrain_prior(self, T_route_s: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The ground's partial prior on a sensor pose (:class:`TerrainPriorConfig`), or None."""
        if not self._terrain_active:
            return None
        T_b = self.attitude.terrain_pose(T_route_s @ invert(self.T_bs))
        if T_b is None:
            return None
        return T_b @ self.T_bs, self._terrain_cov.copy()

    def place_recognition(self, frame: RadarFrame, around: int | None = None, window: int = 10,
                          prefer_first: bool = False) -> tuple[int, Any] | None:
        """Register the frame against the teach nodes (all, or ``window`` around ``around``)
        from the "robot at the node" prior; the best (node, result) or None. ``prefer_first``
        (the route's start): the first node within ``start_score_margin`` of the best score."""
        pr = self.cfg.place_recognition
        K = len(self.targets)
        if around is None:
            candidates = list(range(0, K, max(pr.node_stride, 1)))
        else:
            candidates = list(range(max(0, around - window), min(K, around + window + 1)))
        T_nominal = invert(self.T_bl) @ self.T_bs
        found = []
        for n in candidates:
            res = self._register(n, frame, T_nominal)
            if not res.success or res.score < pr.min_score:
                continue
            off = float(np.linalg.norm(self._base_offset(res.T_l_r)[:2, 3]))
            if off <= pr.max_offset_m:
                found.append((n, res, off))
        if not found:
            return None
        if prefer_first:
            best_score = max(res.score for _, res, _ in found)
            n, res, _ = next(f for f in found if f[1].score >= best_score - pr.start_score_margin)
            return n, res
        # The paper takes the node with the smallest transformation; a network that regresses
        # toward small offsets makes every node look close, so the registration score
        # (agreement of the radar points with the node's LiDAR points) ranks the candidates
        # and the offset only breaks ties.
        n, res, _ = min(found, key=lambda f: (-round(f[1].score, 3), f[2]))
        return n, res

    def relocalize_local(self, frame: RadarFrame, T_route_pred: np.ndarray) -> tuple[int, Any] | None:
        """Relocalize around the current target from the dead-reckoned pose (not the "robot at
        the node" prior, which is metres off when the robot is between nodes)."""
        pr = self.cfg.place_recognition
        K = len(self.targets)
        # what the relocalizations since the robot last tracked well have left of the budget
        max_m = min(pr.max_local_correction_m, pr.relocalization_budget_m - self.state.relocalization_used[0])
        max_deg = min(pr.max_local_correction_deg, pr.relocalization_budget_deg - self.state.relocalization_used[1])
        best = None
        for n in range(max(0, self.state.target - pr.local_behind), min(K, self.state.target + pr.local_ahead + 1)):
            prior = invert(self.targets.T_route_l[n]) @ T_route_pred
            res = self._register(n, frame, prior)
            corr, corr_deg = pose_delta(prior, res.T_l_r)
            if not res.success or res.score < pr.min_score or corr > max_m or corr_deg > max_deg:
                continue
            key = (-round(res.score, 3), corr)
            if best is None or key < best[0]:
                best = (key, n, res, corr, corr_deg)
        if best is None:
            return None
        _, n, res, corr, corr_deg = best
        used_m, used_deg = self.state.relocalization_used
        self.state.relocalization_used = (used_m + corr, used_deg + corr_deg)
        self.state.tracked_since_relocalization_m = 0.0
        return n, res

    # -- one frame ---------------------------------------------------------------------------

    def process(self, frame: RadarFrame, motion: tuple[np.ndarray, np.ndarray | None] | None = None,
                wheel: tuple[np.ndarray, np.ndarray | None] | None = None, now: float | None = None) -> FrameResult:
        """Localize one frame and command the base.

        ``frame`` is a radar frame; for the LiDAR-repeat baseline a LiDAR cloud in the same
        container, with ``motion = (T_s(m-1)_sm, cov)`` from wheel odometry instead of the
        Doppler (which a LiDAR does not measure). ``wheel = (T_b(m-1)_bm, cov)`` is the wheel
        odometry's base motion since the previous frame: one more between factor (``cov`` None:
        ``wheel_noise``'s model). ``now`` is the clock (ROS time) at the frame's arrival; None:
        the stamps are checked against the last accepted frame only (module doc, step 1).

        A frame whose stamp fails the input check comes back with ``rejected`` set, no command
        and the state unchanged (:meth:`reject`). The steps follow the paper's Sec. III-D (module
        doc): screen the input, the motion prior, then place recognition (first frame,
        relocalization) or the target node, the registration prior (eq. 12 / eq. 9), the
        registration, the repeat graph, health, and the target switch with the command.
        """
        t_in = time.perf_counter()
        f = self._screen_stamp(frame, now, wheel, t_in)
        if isinstance(f, FrameResult):
            return f
        frame, sparse = self._screen_points(frame, f)
        if sparse is not None:
            return sparse
        frame = self._motion_prior(frame, f, motion)
        if not self.state.initialized or self.health.status().request_relocalization:
            return self._localize(frame, f)
        n = self._choose_target_node(f)
        step_motion, T_route_pred, prior = self._registration_prior(n, f)
        res = self._register(n, frame, prior, self.cfg.tracking_prior_sigma_m)
        f.times["registration"] = res.time_ms
        corr_m, corr_deg = pose_delta(prior, res.T_l_r)
        accepted = bool(res.success and corr_m <= self.cfg.max_correction_m and corr_deg <= self.cfg.max_correction_deg)
        T_route_s, chi2, accepted, graph_message = self._update_graph(n, res.T_l_r, accepted, T_route_pred, f)
        self._advance_estimate(n, accepted, step_motion, T_route_s, f)
        status = self._tracking_health(f, accepted, res.score, corr_m, corr_deg)
        switched = self._switch()
        t0 = time.perf_counter()
        cmd = self._command(status, f.dt)
        f.times["control"] = (time.perf_counter() - t0) * 1e3
        return self._done(f, status, cmd, switched=switched, registration_ok=accepted, registration_score=res.score,
                          correction_m=corr_m, correction_deg=corr_deg, chi2=chi2, doppler_status=f.ego.status,
                          speed_mps=f.ego.speed, message=graph_message or (res.message if not res.success else ""),
                          T_node_radar_prior=prior, T_node_radar_registered=res.T_l_r if res.success else None,
                          T_node_radar_start=res.T_start, registration_node=n,
                          T_node_radar_output=res.T_l_r if res.T_start is not None else None)

    # -- the steps of one frame ------------------------------------------------------------

    def _screen_stamp(self, frame: RadarFrame, now: float | None, wheel: tuple[np.ndarray, np.ndarray | None] | None,
                      t_in: float) -> _FrameContext | FrameResult:
        """Step 1, the stamp (beyond the paper, docs/faults.md): a frame whose stamp fails the
        health monitor's screen is rejected (a FrameResult, the state unchanged); a clock that
        jumped back resets the run first. Otherwise the frame's context, with its index and the
        wheel motion's covariance (``wheel_noise`` where the caller gave none)."""
        try:
            stamp = float(frame.stamp)
        except (TypeError, ValueError):
            stamp = float("nan")
        verdict = self.health.screen_frame(stamp, now)
        if verdict.reset:
            self._reset_run()
            _LOG.warning("repeat: automatic reset: %s; localizing again from the route's start", verdict.reset)
        if not verdict.ok:
            res = self.reject(verdict.reason, verdict.detail, stamp if math.isfinite(stamp) else None)
            res.reset = verdict.reset
            return res
        if wheel is not None and wheel[1] is None:
            wheel = (wheel[0], self.cfg.wheel_noise.covariance(wheel[0]))
        self.state.m += 1
        dt = None if self.state.last_stamp is None else stamp - self.state.last_stamp
        return _FrameContext(stamp, self.state.m, t_in, verdict.reset, dt, wheel)

    def _screen_points(self, frame: RadarFrame, f: _FrameContext) -> tuple[RadarFrame, FrameResult | None]:
        """Step 1, the points (beyond the paper): non-finite points dropped (:meth:`_clean`). Too
        few left: no registration and no Doppler; the frame is dead-reckoned on the wheels when
        all its points were finite (a sparse scene, :meth:`_blind_frame`), else it counts as a
        failure. Returns the clean frame and, for such a frame, its result."""
        st = self.state
        n_raw = len(frame)
        frame = self._clean(frame)
        f.points = len(frame)
        if len(frame) < self.cfg.min_radar_points:
            st.last_stamp = f.stamp
            message = f"only {len(frame)} finite points"
            if len(frame) == n_raw and self._may_dead_reckon_blind(f.wheel, f.dt):
                return frame, self._blind_frame(f, message)
            status = self.health.update_frame(f.stamp, False, None, distance_since_last_accept_m=st.dead_reckoning_m,
                                              weak_axis_distance_m=st.weak_axis_m)
            return frame, self._done(f, status, self._command(status, f.dt), message=message)
        st.blind_m = 0.0
        return frame, None

    def _motion_prior(self, frame: RadarFrame, f: _FrameContext,
                      motion: tuple[np.ndarray, np.ndarray | None] | None) -> RadarFrame:
        """Step 2, the motion prior ``D`` (paper eq. 10-11, :meth:`_motion`): the Doppler ego-velocity
        (its RANSAC gated by the wheels' velocity, ``doppler_wheel_gate``), or the caller's
        ``motion`` (the LiDAR-repeat baseline). Fills ``f.D``, ``f.D_cov`` and ``f.ego``; returns the
        frame without the points the Doppler calls moving (with ``drop_moving_points``)."""
        t0 = time.perf_counter()
        if motion is None:
            v_wheel = self._wheel_radar_velocity(f.wheel, f.dt) if self.cfg.doppler_wheel_gate else None
            f.D, f.D_cov, f.ego = self._motion(frame, f.dt, v_wheel)
        else:
            f.D, f.D_cov = motion
            f.ego = _ExternalMotion(f.D, f.dt)
        frame, f.moving = self._static_points(frame, f.ego)
        f.times["doppler"] = (time.perf_counter() - t0) * 1e3
        self.state.last_stamp = f.stamp
        return frame

    def _localize(self, frame: RadarFrame, f: _FrameContext) -> FrameResult:
        """Step 3, place recognition (paper Sec. III-D "Localization"), on the first frame and on
        the health monitor's relocalization request: :meth:`_find_node`, then a fresh repeat
        graph from its registration (:meth:`_start_tracking`)."""
        t0 = time.perf_counter()
        found = self._find_node(frame, f)
        f.times["place_recognition"] = (time.perf_counter() - t0) * 1e3
        if found is None:
            st = self.state
            self.health.relocalized(False, f.stamp)
            status = self.health.update_frame(f.stamp, False, None, distance_since_last_accept_m=st.dead_reckoning_m,
                                              weak_axis_distance_m=st.weak_axis_m)
            return self._done(f, status, self.controller.stop("not localized"), message="place recognition failed",
                              doppler_status=f.ego.status)
        return self._start_tracking(*found, f)

    def _find_node(self, frame: RadarFrame, f: _FrameContext) -> tuple[int, Any] | None:
        """The node the frame localizes against, with its registration, or None.

        Lost a moment ago (within ``max_dead_reckoning_m``): the estimate is dead-reckoned on
        ``D`` and the nodes around the target are tried from it (:meth:`relocalize_local`, beyond
        the paper). Otherwise the paper's search from the "robot at the node" prior
        (:meth:`place_recognition`): on the first frame the route's first nodes first.
        """
        st = self.state
        pr = self.cfg.place_recognition
        if st.initialized and st.dead_reckoning_m <= pr.max_dead_reckoning_m:
            # lost a moment ago: the dead-reckoned estimate is still the best prior
            motion = f.D if f.D is not None else np.eye(4)
            st.last_T_route_s = self._on_terrain(st.last_T_route_s @ motion)
            step = float(np.linalg.norm(motion[:3, 3]))
            st.dead_reckoning_m += step
            self._advance_weak_axis(None, step)
            if st.local_failures >= pr.local_attempts_before_reset:
                st.relocalization_used = (0.0, 0.0)
                st.local_failures = 0
            found = self.relocalize_local(frame, st.last_T_route_s)
            st.local_failures = 0 if found is not None else st.local_failures + 1
            return found
        found = None
        if not st.initialized and pr.start_window is not None:
            # a repeat starts where the teach started (the operator puts the robot there):
            # the first nodes first, the whole route only if none of them registers
            found = self.place_recognition(frame, 0, window=pr.start_window, prefer_first=True)
        if found is None:
            found = self.place_recognition(frame, None)
        if found is not None:  # a fresh start: the local budget is whole again
            st.relocalization_used = (0.0, 0.0)
        return found

    def _start_tracking(self, n: int, res: Any, f: _FrameContext) -> FrameResult:
        """Node n becomes the target and its registration the first frame of a fresh repeat graph
        (paper Sec. III-D: the old estimates are not trusted); the frames are numbered from 0."""
        st = self.state
        st.target = n
        if not st.initialized:
            self.controller.reset(self._path_hint(n))
        T_route_s = self.targets.T_route_l[n] @ res.T_l_r
        self.graph = RepeatGraph(self.cfg.graph)  # a fresh graph: the old estimates are not trusted
        st.m = f.m = 0
        self.graph.add_frame(0, f.stamp, None, None, self._registration_factor(n, res.T_l_r), T_route_s,
                             terrain=self._terrain_prior(T_route_s))
        if not st.initialized and self.cfg.freeze_gc_at_start:
            freeze_startup_objects()  # the robot is still at its start: a good moment for a full collection
        st.initialized = True
        self.health.relocalized(True, f.stamp)
        st.dead_reckoning_m = 0.0
        self._advance_weak_axis(n, 0.0)
        st.last_T_route_s = T_route_s
        st.last_T_ln_s = res.T_l_r
        status = self.health.update_frame(f.stamp, True, res.score, 0.0, 0.0, None, 0.0,
                                          weak_axis_distance_m=st.weak_axis_m)
        self._switch()
        return self._done(f, status, self._command(status, f.dt), relocalized=True, registration_ok=True,
                          registration_score=res.score, doppler_status=f.ego.status, speed_mps=f.ego.speed)

    def _choose_target_node(self, f: _FrameContext) -> int:
        """Step 4, the node to register against (paper Sec. III-D): the target node, or its stand-in
        when the method could make no target of its scan (:meth:`_registration_node`)."""
        t0 = time.perf_counter()
        n = self._registration_node(self.state.target)
        f.times["prepare"] = (time.perf_counter() - t0) * 1e3
        return n

    def _registration_prior(self, n: int, f: _FrameContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step 5, the registration prior ``T'_ln_r(m+1)`` (paper eq. 12; eq. 9 after a switch).

        The last estimate moved by the frame motion ``D⁻¹ = T_rm_r(m+1)`` (the Doppler; without
        one the wheels, else the last Doppler motion over the gap, else none), put on the teach
        track's terrain (``teach_attitude``), in node n's frame: ``T_ln_route T_route_rm D⁻¹``.
        Through the route frame this is eq. 12 for the same node and eq. 9 after a switch (the
        teach edge ``T_l(n+1)_ln`` is ``T_l(n+1)_route T_route_ln``). Returns the motion, the
        prediction ``T_route_r(m+1)`` and the prior.
        """
        st = self.state
        if f.D is not None:
            motion = f.D
        elif f.wheel is not None:  # no Doppler motion (a gap, a failed fit): the wheels say how far
            motion = invert(self.T_bs) @ f.wheel[0] @ self.T_bs
        elif st.last_motion is not None and f.dt is not None and f.dt > 0:  # constant velocity over the gap
            steps = max(1, min(int(round(f.dt * self.cfg.radar_rate_hz)), 50))
            motion = np.linalg.matrix_power(st.last_motion, steps)
        else:
            motion = np.eye(4)
        T_route_pred = self._on_terrain(st.last_T_route_s @ motion)
        prior = invert(self.targets.T_route_l[n]) @ T_route_pred
        return motion, T_route_pred, prior

    def _update_graph(self, n: int, T_l_r: np.ndarray, accepted: bool, T_route_pred: np.ndarray,
                      f: _FrameContext) -> tuple[np.ndarray, float, bool, str]:
        """Step 6, the repeat graph (paper Sec. III-D, ``ltr2_gtsam.repeat_graph``): the accepted
        registration as a robust prior, the Doppler and the wheels as between factors, the terrain
        prior. A registration the graph calls an outlier is no longer accepted; a singular system
        restarts the graph from the prediction. Returns the estimate, the registration's chi²,
        whether it stays accepted and a message ("" unless the graph restarted)."""
        t0 = time.perf_counter()
        reg = self._registration_factor(n, T_l_r) if accepted else None
        graph_message = ""
        wheel_s = None
        if f.wheel is not None:
            wheel_s = (invert(self.T_bs) @ f.wheel[0] @ self.T_bs, f.wheel[1])
        try:
            T_route_s = self.graph.add_frame(f.m, f.stamp, f.D, f.D_cov, reg, T_route_pred, wheel=wheel_s,
                                             terrain=self._terrain_prior(T_route_pred))
            chi2 = float(self.graph.registration_chi2(f.m)) if accepted else float("nan")
            if accepted and self.graph.is_registration_outlier(f.m):
                accepted = False
        except Exception as exc:  # noqa: BLE001 - a singular system: restart the graph, keep driving safely
            self.graph = RepeatGraph(self.cfg.graph)
            self.graph.add_frame(f.m, f.stamp, None, None, reg, T_route_pred)
            T_route_s, chi2 = T_route_pred, float("nan")
            f.times["graph_error"] = 1.0
            graph_message = f"repeat graph restarted: {type(exc).__name__}: {exc}"
        f.times["graph"] = (time.perf_counter() - t0) * 1e3
        return T_route_s, chi2, accepted, graph_message

    def _advance_estimate(self, n: int, accepted: bool, motion: np.ndarray, T_route_s: np.ndarray,
                          f: _FrameContext) -> None:
        """The graph's estimate becomes the last one (what the next prior composes from), and the
        distances dead-reckoned since a fix and since the last relocalization grow or restart."""
        st = self.state
        if f.D is not None:
            st.last_motion = f.D
        step = float(np.linalg.norm(motion[:3, 3]))
        st.dead_reckoning_m = 0.0 if accepted else st.dead_reckoning_m + step
        self._advance_weak_axis(n if accepted else None, step)
        if accepted:
            st.tracked_since_relocalization_m += step
            if st.tracked_since_relocalization_m >= self.cfg.place_recognition.relocalization_memory_m:
                st.relocalization_used = (0.0, 0.0)
        st.last_T_route_s = T_route_s
        st.last_T_ln_s = invert(self.targets.T_route_l[n]) @ T_route_s

    def _tracking_health(self, f: _FrameContext, accepted: bool, score: float, corr_m: float,
                         corr_deg: float) -> HealthStatus:
        """Step 7, health (DESIGN.md section 5 "Health", beyond the paper): the registration's
        score, its correction of the prediction, the graph's position sigma and the dead reckoning."""
        sigma = None
        try:
            cov = self.graph.covariance(f.m)
            sigma = float(np.sqrt(max(cov[3, 3] + cov[4, 4], 0.0)))
        except Exception:  # noqa: BLE001 - marginals are a health input, not essential
            sigma = None
        return self.health.update_frame(f.stamp, accepted, score, corr_m, math.radians(corr_deg), sigma,
                                        self.state.dead_reckoning_m, weak_axis_distance_m=self.state.weak_axis_m)

    def _done(self, f: _FrameContext, status: HealthStatus, command: Command | None, **kw: Any) -> FrameResult:
        """The frame's result: its total latency (kept when it commanded the base) and the state it left."""
        f.times["total"] = (time.perf_counter() - f.t_in) * 1e3
        if command is not None:
            self.latencies_ms.append(f.times["total"])
        st = self.state
        T_rs = st.last_T_route_s
        return FrameResult(f.stamp, f.m, status, command, None if T_rs is None else T_rs @ invert(self.T_bs), T_rs,
                           st.target, times_ms=f.times, moving_points=f.moving, radar_points=f.points,
                           weak_axis_m=st.weak_axis_m, reset=f.reset, **kw)

    # -- helpers of the steps -------------------------------------------------------------------

    def _advance_weak_axis(self, node: int | None, step: float) -> None:
        """Count ``step`` as dead reckoning along a weak axis unless an accepted registration
        against ``node`` (None: none accepted) observed that node's weak direction.

        Along a corridor every registration is accepted, but its along-track translation is the
        prior's (``ltr2_cmr.degeneracy``), so only the Doppler and the wheels carry that position:
        ``dead_reckoning_m`` stays at 0 while this grows. Distance travelled, not the projection
        on the axis: conservative where the corridor turns. A node without a verdict (degeneracy
        disabled, a radar-teach route) counts as observed.
        """
        deg = None if node is None else self.targets.degeneracy(node)
        observed = node is not None and (deg is None or deg.observed >= self.cfg.degeneracy.min_observed_fix)
        self.state.weak_axis_m = 0.0 if observed else self.state.weak_axis_m + float(step)

    def _on_terrain(self, T_route_s: np.ndarray) -> np.ndarray:
        """A sensor pose with the teach track's roll, pitch and height where it is (``teach_attitude``)."""
        if self.attitude is None:
            return T_route_s
        return self.attitude.on_terrain(T_route_s @ invert(self.T_bs)) @ self.T_bs

    def _may_dead_reckon_blind(self, wheel: tuple[np.ndarray, Any] | None, dt: float | None) -> bool:
        return bool(self.state.initialized and wheel is not None and dt is not None
                    and 0.0 < dt <= self.cfg.max_frame_gap_s and not self.health.status().request_relocalization
                    and self.state.blind_m < self.cfg.blind_dead_reckoning_m)

    def _blind_frame(self, f: _FrameContext, message: str) -> FrameResult:
        """A frame too sparse to register (nor to fit a Doppler): the wheels carry the pose.

        The frame joins the graph with the wheel motion as its only measurement, so the next
        registration corrects what the wheels got wrong; the distance counts as dead reckoning
        (the health monitor's ``max_dead_reckoning_m`` still applies) and as blind distance.
        """
        st, wheel = self.state, f.wheel
        motion = invert(self.T_bs) @ wheel[0] @ self.T_bs
        T_route_pred = self._on_terrain(st.last_T_route_s @ motion)
        try:
            T_route_s = self.graph.add_frame(f.m, f.stamp, None, None, None, T_route_pred, wheel=(motion, wheel[1]),
                                             terrain=self._terrain_prior(T_route_pred))
        except Exception:  # noqa: BLE001 - a singular system: restart the graph from the prediction
            self.graph = RepeatGraph(self.cfg.graph)
            self.graph.add_frame(f.m, f.stamp, None, None, None, T_route_pred)
            T_route_s = T_route_pred
        step = float(np.linalg.norm(motion[:3, 3]))
        st.blind_m += step
        st.dead_reckoning_m += step
        self._advance_weak_axis(None, step)
        st.last_T_route_s = T_route_s
        st.last_T_ln_s = invert(self.targets.T_route_l[st.target]) @ T_route_s
        reason = f"{message}, {st.blind_m:.2f} of {self.cfg.blind_dead_reckoning_m:.2f} m blind on the wheels"
        status = self.health.update_frame(f.stamp, False, None, distance_since_last_accept_m=st.dead_reckoning_m,
                                          blind=reason, weak_axis_distance_m=st.weak_axis_m)
        switched = self._switch()
        return self._done(f, status, self._command(status, f.dt), switched=switched, message=reason)

    def _path_hint(self, n: int) -> int:
        s = self.path.node_s[min(n, len(self.path.node_s) - 1)] if self.path.node_s is not None else 0.0
        return int(np.searchsorted(self.path.s, s))

    def _registration_node(self, n: int) -> int:
        """The node this frame registers against: the target, or, when the method could make no
        target of its scan, the first usable node among the ``stand_in_nodes`` ahead, then the one
        behind (the target itself when none is usable: the frame fails as before).

        On `slopes` a node on a ramp's crest kept no LiDAR point in the radar's field of view;
        with it as the target every registration failed and the robot stood lost for 28 s of
        simulated time before a relocalization got it past (docs/measured.md, latency)."""
        if getattr(self.targets.target(n), "ok", True):
            return n
        K = len(self.targets)
        k = self.cfg.stand_in_nodes
        for c in [n + i for i in range(1, k + 1)] + ([n - 1] if k else []):
            if 0 <= c < K and getattr(self.targets.target(c), "ok", True):
                return c
        return n

    def _switch(self) -> bool:
        """Step 8, the target switch (paper Sec. III-D): advance the target node by the δ rule and the
        behind rule; prefetch ahead."""
        st = self.state
        switched = False
        K = len(self.targets)
        steps = 0
        # at most max_switch_per_frame nodes a frame: a wrong heading estimate puts every node
        # "behind" the robot, and an unbounded loop would skip to the end of the route
        while st.target < K - 1 and st.last_T_route_s is not None and steps < self.cfg.max_switch_per_frame:
            T_ln_s = invert(self.targets.T_route_l[st.target]) @ st.last_T_route_s
            off = self._base_offset(T_ln_s)  # repeat base in the teach node's base frame
            close = float(np.linalg.norm(off[:2, 3])) < self.cfg.switch_delta_m
            behind = self.cfg.switch_when_behind and float(invert(off)[0, 3]) < 0.0  # node behind the robot
            if not (close or behind):
                break
            st.target += 1
            steps += 1
            switched = True
        st.switched_last = switched
        for k in range(1, self.cfg.prefetch_nodes + 1):  # keep the next targets warm
            # in the foreground, one node a frame (the latency of this frame pays for it)
            if self.targets.prefetch(st.target + k) and not self.cfg.prefetch_background:
                break
        return switched

    def _command(self, status: HealthStatus, dt: float | None) -> Command:
        """Step 8, the command (paper Sec. III-D "Trajectory Tracking", eq. 13): pure pursuit on the
        estimate, scaled down when degraded; a stop at the route's end or when health forbids driving."""
        if self.state.finished:
            return self.controller.stop("route end")
        if not status.may_drive or self.state.last_T_route_s is None:
            return self.controller.stop(status.reason or str(status.state))
        T_route_base = self.state.last_T_route_s @ invert(self.T_bs)
        cmd = self.controller.command(T_route_base, dt if dt and 0 < dt < 1.0 else 1.0 / self.cfg.radar_rate_hz)
        if cmd.finished:
            self.state.finished = True
            self.health.stop("route end", self.state.last_stamp)
        if status.state == HealthState.DEGRADED:
            cmd.v *= status.speed_scale
            cmd.omega *= status.speed_scale
        return cmd

    def close(self) -> None:
        """Stop the background prefetch (call when the repeat ends)."""
        self.targets.close()

    def check_stale(self, now: float) -> HealthStatus:
        """Call from a timer: a stale radar stops the robot; a clock that jumped back resets the
        repeat (``resets`` counts it)."""
        before = self.health.resets
        status = self.health.check_stale(now)
        if self.health.resets != before:
            self._reset_run()
            _LOG.warning("repeat: automatic reset: %s; localizing again from the route's start",
                         self.health.last_reset)
        return status


@dataclass
class _ExternalMotion:
    """Stands in for the Doppler result when the motion comes from wheel odometry."""

    D: np.ndarray
    dt: float | None
    status: str = "external"

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.D[:3, 3]) / self.dt) if self.dt else float("nan")


def check_route_sensors(route: Any, T_base_lidar: np.ndarray, T_base_radar: np.ndarray, tol_m: float = 0.05,
                        tol_deg: float = 2.0) -> None:
    """Refuse a route taught with another sensor setup (extrinsics differ beyond tolerance)."""
    ext = route.metadata.get("extrinsics") or {}
    for name, T_now in (("T_base_lidar", T_base_lidar), ("T_base_radar", T_base_radar)):
        if name not in ext:
            raise RepeatError(f"route has no {name} in its metadata: taught with another LTR2 version?")
        T_route = np.asarray(ext[name], float)
        dm, dd = pose_delta(T_route, np.asarray(T_now, float))
        if dm > tol_m or dd > tol_deg:
            raise RepeatError(f"route was taught with another sensor setup: {name} differs by {dm:.3f} m / "
                              f"{dd:.1f} deg from this robot's")
