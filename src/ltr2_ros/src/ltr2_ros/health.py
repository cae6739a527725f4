"""Localization health and the safety state machine of the repeat (DESIGN.md §5 "Health").

Each radar frame's registration is graded from its score (CMR confidence in [0, 1]), its
innovation against the motion-prior prediction and the smoother's position σ:

- good: score ≥ ``min_score_ok``, innovation within limits, σ ≤ ``max_position_sigma_m``;
- middling: registered, but the score lies between the two thresholds, is missing, or σ is
  too large;
- bad: registration failed, score below ``min_score_degraded`` or not finite, or an
  outlier against the motion prior (innovation beyond its limit).

Localization states: ``OK`` (full speed), ``DEGRADED`` (drive at ``degraded_speed_scale``),
``LOST`` (zero velocity, relocalization requested; only a successful relocalization leaves
it, then ``recover_after_successes`` good frames reach OK). ``LOST`` follows
``lost_after_failures`` consecutive bad frames, or dead reckoning beyond
``max_dead_reckoning_m`` since the last accepted registration, whatever the scores, or
beyond ``max_weak_axis_dead_reckoning_m`` since the last accepted registration that observed
its node's weakest direction (a corridor's axis: the registrations there hold the cross-track
position and the heading, the along-track position is the Doppler's and the wheels').

``STOPPED`` is the safe state above localization: stale radar or an unreadable clock
(cleared by the next frame, which also drops OK to DEGRADED), a fault or the route end (both
latched until :meth:`HealthMonitor.reset`). The localization state is kept underneath, so a
stale gap cannot get the robot out of LOST.

Sensor faults are frame faults, not mission faults. :meth:`HealthMonitor.screen_frame` screens
every frame's stamp before it is processed and rejects it, with a reason (:data:`REJECT_REASONS`),
when the stamp is no time (not finite, negative), lies more than ``max_future_stamp_s`` ahead
of the clock (ROS time) or more than ``max_past_stamp_s`` behind it, or does not come after the
last accepted frame (out of order, a duplicate). Without a clock reading the last accepted
frame is the reference: a frame more than ``max_future_stamp_s`` after it is rejected unless
``restart_after_frames`` frames in a row agree on the new time (a gap in the data, accepted
then). A rejected frame changes nothing; the next good one is processed as usual, and the
stale check stops the robot when nothing but rejected frames arrive. The one stamp fault that
resets is a real backward jump of the whole clock (``rosbag play --loop``, a restarted
simulator): the clock read back by more than ``clock_jump_back_s``, or, without a clock,
``restart_after_frames`` frames in a row consistently before the last accepted one. The
monitor then resets itself (LOST, not localized, relocalization requested; counted in
``resets``, the transition logged with the reason) and the frame that showed it starts the
new run. Pure Python; no ROS types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, model_validator


class HealthConfig(BaseModel):
    """Parameters of the health monitor (``health:`` in ``config/ltr2.yaml``).

    Every bound is a finite number (``inf`` / ``nan`` are refused: they would switch a safety
    check off silently) inside the range its field gives; none has a value that means "off".
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    min_score_ok: float = Field(0.5, ge=0.0, le=1.0)  #: registration score for OK (higher is better)
    min_score_degraded: float = Field(0.3, ge=0.0, le=1.0)  #: below: a failed frame
    max_innovation_m: float = Field(0.5, gt=0.0)  #: registration vs motion-prior prediction
    max_innovation_deg: float = Field(10.0, gt=0.0)
    max_position_sigma_m: float = Field(0.3, gt=0.0)  #: smoother's position σ for OK
    lost_after_failures: int = Field(5, ge=1)  #: consecutive bad frames → LOST
    recover_after_successes: int = Field(3, ge=0)  #: consecutive good frames DEGRADED → OK
    max_dead_reckoning_m: float = Field(3.0, gt=0.0)  #: distance since the last accepted registration
    #: distance since the last accepted registration whose node observed its weak direction
    #: (``ltr2_cmr.degeneracy``): along a corridor only the motion carries the along-track position
    #: (the registrations are accepted, the position along it is the Doppler's and the wheels').
    #: 350 m: where the simulator's measured along-track drift (0.51 m over 300 m of corridor,
    #: 0.17 %) reaches ``repeat.max_correction_m`` (0.6 m), beyond which the first registration
    #: out of the corridor would be rejected. Set it from the robot's own odometry drift:
    #: max_correction_m / drift rate
    max_weak_axis_dead_reckoning_m: float = Field(350.0, gt=0.0)
    stale_sensor_s: float = Field(0.5, gt=0.0)  #: no accepted radar frame for this long → STOPPED
    #: a frame before the last accepted one is rejected (out of order); one more than this before
    #: it also counts toward a restarted clock when no clock reading comes with the frames
    max_time_jump_back_s: float = Field(0.05, ge=0.0)
    #: a frame stamped more than this ahead of the clock (ROS time; without one, of the last
    #: accepted frame) is rejected: a glitch, or a sensor clock that is not synchronised
    max_future_stamp_s: float = Field(0.5, gt=0.0)
    #: a frame stamped more than this behind the clock is rejected: too old to steer by (a
    #: bag played without ``--clock`` / ``/use_sim_time`` gives nothing but these)
    max_past_stamp_s: float = Field(2.0, gt=0.0)
    #: the clock read back by more than this (``rosbag play --loop``, a restarted simulator):
    #: an automatic reset (LOST, not localized, relocalization requested)
    clock_jump_back_s: float = Field(1.0, gt=0.0)
    #: without a clock: this many frames in a row agreeing on a new time, far from the last
    #: accepted frame, are the clock itself (before it: a reset; after it: a gap)
    restart_after_frames: int = Field(3, ge=1)
    degraded_speed_scale: float = Field(0.5, ge=0.0, le=1.0)  #: speed factor in DEGRADED

    @model_validator(mode="after")
    def _check(self) -> HealthConfig:
        if self.min_score_degraded > self.min_score_ok:
            raise ValueError("min_score_degraded must not exceed min_score_ok")
        return self

    @classmethod
    def from_yaml_dict(cls, data: dict[str, Any] | None) -> HealthConfig:
        """From the ``health`` section, or from a whole ``ltr2.yaml`` mapping holding one."""
        data = dict(data or {})
        if isinstance(data.get("health"), dict):
            data = dict(data["health"])
        return cls(**data)


#: why :meth:`HealthMonitor.screen_frame` rejected a frame (the keys of the repeat's counters)
REJECT_REASONS: tuple[str, ...] = ("invalid_stamp", "future_stamp", "past_stamp", "out_of_order")


class FrameVerdict(NamedTuple):
    """What :meth:`HealthMonitor.screen_frame` says of one frame's stamp."""

    ok: bool  #: process the frame
    reason: str = ""  #: rejected: one of :data:`REJECT_REASONS`
    detail: str = ""  #: rejected: one line for the log
    reset: str = ""  #: the automatic reset (a clock jumped back) this frame or its clock reading caused


class _Candidate(NamedTuple):
    """Frames in a row that agree on a time far from the last accepted frame (no clock)."""

    direction: str  #: "back" or "ahead"
    last: float  #: the newest of them
    count: int


class HealthState(StrEnum):
    OK = "ok"
    DEGRADED = "degraded"
    LOST = "lost"
    STOPPED = "stopped"


@dataclass(frozen=True)
class HealthStatus:
    """What the repeat may do now, and why."""

    state: HealthState
    reason: str
    may_drive: bool  #: False in LOST and STOPPED: command zero velocity
    speed_scale: float  #: 1 in OK, degraded_speed_scale in DEGRADED, 0 otherwise
    request_relocalization: bool  #: LOST (and not latched stopped): run place recognition
    reset_required: bool = False  #: latched STOPPED (a fault, the route end): call reset()
    stamp: float | None = None  #: of the event that produced this status
    consecutive_failures: int = 0
    consecutive_successes: int = 0


class Transition(NamedTuple):
    """One change of the reported state."""

    stamp: float | None
    from_state: HealthState | None
    to_state: HealthState
    reason: str


_STALE = "stale"
_LATCHED = "latched"


class HealthMonitor:
    """The health state machine; screen every radar frame (:meth:`screen_frame`), feed it the
    frames it accepts (:meth:`update_frame`) and call :meth:`check_stale` from a timer.

    Starts (and :meth:`reset` returns) in LOST, "not localized": the initial localization is a
    relocalization (place recognition against all teach nodes), reported by :meth:`relocalized`.
    ``transitions`` holds the last ``max_transitions`` state changes for the per-frame log;
    ``resets`` counts the automatic resets (a clock that jumped back) and ``last_reset`` says why
    the last one happened.
    """

    def __init__(self, config: HealthConfig | None = None, max_transitions: int = 1000) -> None:
        self.config = config or HealthConfig()
        self.max_transitions = int(max_transitions)
        self.transitions: list[Transition] = []
        self._reported: HealthState | None = None
        self.resets = 0
        self.last_reset = ""
        self.reset()

    # ----------------------------------------------------------------- state handling
    def reset(self, stamp: float | None = None, reason: str = "") -> HealthStatus:
        """Back to "not localized" (LOST, relocalization requested); clears stops, counters, clocks.

        ``reason`` (an automatic reset's cause) goes into the LOST reason and the logged transition.
        """
        self._loc = HealthState.LOST
        self._loc_reason = (f"lost: {reason}; reset, relocalization requested" if reason
                            else "lost: not localized yet; relocalization requested")
        self._stop_kind: str | None = None
        self._stop_reason = ""
        self._failures = 0
        self._successes = 0
        self._reloc_failures = 0
        self._last_stamp: float | None = None
        self._last_received: float | None = None
        self._watch_start: float | None = None
        self._last_clock: float | None = None
        self._candidate: _Candidate | None = None
        if reason and self._reported is HealthState.LOST:  # logged even when it was LOST already
            self._append(Transition(stamp, HealthState.LOST, HealthState.LOST, self._loc_reason))
        return self._sync(stamp)

    def _auto_reset(self, reason: str, stamp: float | None) -> str:
        """The automatic reset of a clock that jumped back; returns ``reason``."""
        self.resets += 1
        self.last_reset = reason
        self.reset(stamp, reason)
        return reason

    def status(self, stamp: float | None = None) -> HealthStatus:
        """The current status (no update)."""
        state = HealthState.STOPPED if self._stop_kind else self._loc
        scale = {HealthState.OK: 1.0, HealthState.DEGRADED: self.config.degraded_speed_scale}.get(state, 0.0)
        return HealthStatus(
            state=state,
            reason=self._stop_reason if self._stop_kind else self._loc_reason,
            may_drive=state in (HealthState.OK, HealthState.DEGRADED),
            speed_scale=scale,
            request_relocalization=self._loc is HealthState.LOST and self._stop_kind != _LATCHED,
            reset_required=self._stop_kind == _LATCHED,
            stamp=stamp,
            consecutive_failures=self._failures,
            consecutive_successes=self._successes,
        )

    def drain_transitions(self) -> list[Transition]:
        """The logged transitions, removed from ``transitions``."""
        out, self.transitions = self.transitions, []
        return out

    def _append(self, tr: Transition) -> None:
        self.transitions.append(tr)
        if len(self.transitions) > self.max_transitions:
            del self.transitions[: len(self.transitions) - self.max_transitions]

    def _sync(self, stamp: float | None) -> HealthStatus:
        st = self.status(stamp)
        if st.state != self._reported:
            self._append(Transition(stamp, self._reported, st.state, st.reason))
            self._reported = st.state
        return st

    def _latch(self, reason: str, stamp: float | None) -> HealthStatus:
        self._stop_kind, self._stop_reason = _LATCHED, reason
        return self._sync(stamp)

    def _set_loc(self, state: HealthState, reason: str) -> None:
        self._loc, self._loc_reason = state, reason

    # ----------------------------------------------------------------- stamps and the clock
    @staticmethod
    def _clock_value(now: float | None) -> float | None:
        """A usable clock reading, or None (none given; ROS time 0: /clock not received yet)."""
        if now is None:
            return None
        try:
            now = float(now)
        except (TypeError, ValueError):
            return None
        return now if math.isfinite(now) and now > 0.0 else None

    def observe_clock(self, now: float | None) -> str:
        """Note a clock reading; when it went back by more than ``clock_jump_back_s``, reset
        (automatic, logged) and return why (else "")."""
        now = self._clock_value(now)
        if now is None:
            return ""
        last = self._last_clock
        if last is not None and now < last - self.config.clock_jump_back_s:
            reason = f"clock jumped back {last - now:.3f} s (from {last:.3f} to {now:.3f} s)"
            self._auto_reset(reason, now)
            self._last_clock = now
            return reason
        self._last_clock = now if last is None else max(last, now)
        return ""

    def _confirm(self, stamp: float, direction: str) -> int:
        """Count ``stamp`` among the frames in a row agreeing on a far time; their number."""
        c = self._candidate
        if c is not None and c.direction == direction and c.last < stamp <= c.last + self.config.max_future_stamp_s:
            c = _Candidate(direction, stamp, c.count + 1)
        else:
            c = _Candidate(direction, stamp, 1)
        self._candidate = c
        return c.count

    def screen_frame(self, stamp: float | None, now: float | None = None) -> FrameVerdict:
        """Whether a frame stamped ``stamp`` may be processed (module doc: the stamp rules).

        ``now`` is the clock (ROS time) when the frame arrived; None (or 0: no clock yet) makes
        the last accepted frame the reference. A frame that is accepted becomes the last one; a
        rejected frame changes nothing else (it never latches a stop). ``reset`` is set when the
        clock reading, or this frame with the ones before it, showed a clock that jumped back:
        the monitor has reset itself and the caller resets its own state before processing.
        """
        cfg = self.config
        reset = self.observe_clock(now)
        clock = self._clock_value(now)
        try:
            stamp = float(stamp)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return FrameVerdict(False, "invalid_stamp", f"stamp {stamp!r} is not a time", reset)
        if not math.isfinite(stamp) or stamp < 0.0:
            return FrameVerdict(False, "invalid_stamp", f"stamp {stamp} is not a time", reset)
        if clock is not None:
            if stamp > clock + cfg.max_future_stamp_s:
                return FrameVerdict(False, "future_stamp", f"stamp {stamp:.3f} s is {stamp - clock:.3f} s ahead of "
                                    f"the clock {clock:.3f} s (max_future_stamp_s {cfg.max_future_stamp_s:g})",
                                    reset)
            if stamp < clock - cfg.max_past_stamp_s:
                return FrameVerdict(False, "past_stamp", f"stamp {stamp:.3f} s is {clock - stamp:.3f} s behind "
                                    f"the clock {clock:.3f} s (max_past_stamp_s {cfg.max_past_stamp_s:g})", reset)
        last = self._last_stamp
        if last is not None and stamp <= last:
            if clock is None and stamp < last - cfg.max_time_jump_back_s:
                n = self._confirm(stamp, "back")
                if n >= cfg.restart_after_frames:
                    reset = self._auto_reset(f"stamps went back {last - stamp:.3f} s ({n} frames in a row from "
                                             f"{last:.3f} to {stamp:.3f} s)", stamp)
                    self._last_stamp = stamp
                    return FrameVerdict(True, reset=reset)
            else:
                self._candidate = None
            return FrameVerdict(False, "out_of_order", f"stamp {stamp:.3f} s is not after the last accepted "
                                f"frame's {last:.3f} s", reset)
        if clock is None and last is not None and stamp > last + cfg.max_future_stamp_s:
            n = self._confirm(stamp, "ahead")
            if n < cfg.restart_after_frames:
                return FrameVerdict(False, "future_stamp", f"stamp {stamp:.3f} s is {stamp - last:.3f} s after the "
                                    f"last accepted frame's {last:.3f} s (max_future_stamp_s "
                                    f"{cfg.max_future_stamp_s:g}; {n} of {cfg.restart_after_frames} in a row)", reset)
        self._candidate = None
        self._last_stamp = stamp
        return FrameVerdict(True, reset=reset)

    # ----------------------------------------------------------------- inputs
    def stop(self, reason: str, stamp: float | None = None) -> HealthStatus:
        """Latched safe stop (route end, a fault elsewhere): STOPPED until :meth:`reset`."""
        return self._latch(f"stopped: {reason}; reset required", stamp)

    def update_frame(self, stamp: float, registration_ok: bool, score: float | None,
                     innovation_m: float | None = None, innovation_rad: float | None = None,
                     position_sigma_m: float | None = None, distance_since_last_accept_m: float | None = None,
                     received: float | None = None, blind: str | None = None,
                     weak_axis_distance_m: float | None = None) -> HealthStatus:
        """Grade one radar frame's registration and update the state.

        ``innovation_rad`` is the rotation angle of the innovation (radians; the limit is the
        config's ``max_innovation_deg``). ``None`` means "not available": a missing score keeps
        the frame from being good; missing innovation, σ or distance are not checked.
        ``received`` is the arrival time on the clock :meth:`check_stale` uses (default: ``stamp``).
        ``blind`` (the reason) marks a frame that could not be registered at all but whose
        motion was measured (a sparse scene, dead-reckoned on the wheels): DEGRADED, neither a
        failure nor a success; ``distance_since_last_accept_m`` still bounds it.
        ``weak_axis_distance_m`` is the distance since the last accepted registration whose node
        observed its weak direction; beyond ``max_weak_axis_dead_reckoning_m`` it is LOST too.

        The stamp is :meth:`screen_frame`'s to judge, before the frame is processed; a stamp
        that is no time at all is ignored here (the status is returned unchanged).
        """
        cfg = self.config
        if self._stop_kind == _LATCHED:
            return self.status(stamp)
        if stamp is None or not math.isfinite(stamp):
            return self.status(stamp)
        self._last_stamp = stamp if self._last_stamp is None else max(self._last_stamp, stamp)
        now = stamp if received is None or not math.isfinite(received) else received
        self._last_received = now if self._last_received is None else max(self._last_received, now)

        if self._stop_kind == _STALE:
            self._stop_kind, self._stop_reason = None, ""
            if self._loc is HealthState.OK:
                self._set_loc(HealthState.DEGRADED, "degraded: radar frames resumed after a stale gap")
            self._successes = 0

        if blind is not None:
            quality, detail = "blind", blind
            self._successes = 0  # and the failure count stays where it was
        else:
            quality, detail = self._grade(registration_ok, score, innovation_m, innovation_rad, position_sigma_m)
        if quality == "blind":
            pass
        elif quality == "bad":
            self._failures += 1
            self._successes = 0
        elif quality == "middling":
            self._failures = 0
            self._successes = 0
        else:
            self._failures = 0
            self._successes += 1

        dr = distance_since_last_accept_m
        if dr is not None and not (math.isfinite(dr) and dr <= cfg.max_dead_reckoning_m):
            if self._loc is not HealthState.LOST:
                self._set_loc(HealthState.LOST, f"lost: dead reckoning {dr:.2f} m beyond "
                              f"{cfg.max_dead_reckoning_m:.2f} m since the last accepted registration; "
                              "relocalization requested")
        elif weak_axis_distance_m is not None and not (math.isfinite(weak_axis_distance_m)
                                                       and weak_axis_distance_m <= cfg.max_weak_axis_dead_reckoning_m):
            # a relocalization against a node that does not observe the axis cannot end this
            self._set_loc(HealthState.LOST, f"lost: dead reckoning {weak_axis_distance_m:.1f} m beyond "
                          f"{cfg.max_weak_axis_dead_reckoning_m:.1f} m along degenerate nodes (a corridor: "
                          "no registration observed the along-track position); relocalization requested")
        elif self._loc is HealthState.LOST:
            pass  # only relocalized(True) leaves LOST
        elif quality == "blind":
            self._set_loc(HealthState.DEGRADED, f"degraded: no registration ({detail}), dead reckoning "
                          f"{0.0 if dr is None else dr:.2f} of {cfg.max_dead_reckoning_m:.2f} m")
        elif quality == "bad":
            if self._failures >= cfg.lost_after_failures:
                self._set_loc(HealthState.LOST, f"lost: {self._failures} consecutive failed/outlier frames "
                              f"(last: {detail}); relocalization requested")
            else:
                self._set_loc(HealthState.DEGRADED,
                              f"degraded: bad frame {self._failures}/{cfg.lost_after_failures}: {detail}")
        elif quality == "middling":
            self._set_loc(HealthState.DEGRADED, f"degraded: {detail}")
        elif self._loc is HealthState.DEGRADED:
            if self._successes >= cfg.recover_after_successes:
                self._set_loc(HealthState.OK, f"ok: recovered after {self._successes} good frames ({detail})")
            else:
                self._set_loc(HealthState.DEGRADED, f"degraded: recovering, {self._successes}/"
                              f"{cfg.recover_after_successes} good frames ({detail})")
        else:
            self._set_loc(HealthState.OK, f"ok: {detail}")
        return self._sync(stamp)

    def _grade(self, registration_ok: bool, score: float | None, innovation_m: float | None,
               innovation_rad: float | None, sigma: float | None) -> tuple[str, str]:
        cfg = self.config
        if not registration_ok:
            return "bad", "registration failed"
        if score is not None and not math.isfinite(score):
            return "bad", f"score {score}"
        if score is not None and score < cfg.min_score_degraded:
            return "bad", f"score {score:.2f} < {cfg.min_score_degraded:.2f}"
        if innovation_m is not None and not (math.isfinite(innovation_m) and innovation_m <= cfg.max_innovation_m):
            return "bad", f"outlier: innovation {innovation_m:.2f} m > {cfg.max_innovation_m:.2f} m"
        max_rad = math.radians(cfg.max_innovation_deg)
        if innovation_rad is not None and not (math.isfinite(innovation_rad) and abs(innovation_rad) <= max_rad):
            return "bad", (f"outlier: innovation {math.degrees(innovation_rad):.1f} deg > "
                           f"{cfg.max_innovation_deg:.1f} deg")
        if score is None:
            return "middling", "no registration score"
        if score < cfg.min_score_ok:
            return "middling", f"score {score:.2f} < {cfg.min_score_ok:.2f}"
        if sigma is not None and not (math.isfinite(sigma) and sigma <= cfg.max_position_sigma_m):
            return "middling", f"position sigma {sigma:.2f} m > {cfg.max_position_sigma_m:.2f} m"
        return "good", f"score {score:.2f}"

    def check_stale(self, now: float) -> HealthStatus:
        """Timer check: no accepted radar frame for ``stale_sensor_s`` → STOPPED (cleared by the
        next frame). A clock read back by more than ``clock_jump_back_s`` resets the monitor
        (automatic; ``resets`` counts it); an unreadable clock stops the robot like a stale radar.

        Before the first frame the gap counts from the first call.
        """
        cfg = self.config
        try:
            finite = now is not None and math.isfinite(float(now))
        except (TypeError, ValueError):
            finite = False
        if finite:
            now = float(now)
            self.observe_clock(now)  # before the latch: a restarted bag replays a finished route
        if self._stop_kind == _LATCHED:
            return self.status(now if finite else None)
        if not finite:
            self._stop_kind, self._stop_reason = _STALE, f"stopped: unreadable clock {now!r}"
            return self._sync(None)
        ref = self._last_received if self._last_received is not None else self._watch_start
        if ref is None:
            self._watch_start = now
            return self._sync(now)
        # The timer's clock and the frames arrive on different connections: a clock a little
        # behind the last frame's stamp is a zero gap.
        gap = max(now - ref, 0.0)
        if gap > cfg.stale_sensor_s:
            none_yet = " (none received yet)" if self._last_received is None else ""
            self._stop_kind, self._stop_reason = _STALE, f"stale radar: no accepted frame for {gap:.2f} s{none_yet}"
        return self._sync(now)

    def relocalized(self, success: bool, stamp: float | None = None) -> HealthStatus:
        """Result of a relocalization (place recognition) attempt.

        Success leaves LOST for DEGRADED (OK at once if ``recover_after_successes`` is 0); the
        caller restarts its dead-reckoning distance, as the relocalization is an accepted
        registration. Failure keeps LOST.
        """
        cfg = self.config
        if self._stop_kind == _LATCHED:
            return self.status(stamp)
        if success:
            self._failures = 0
            self._successes = 0
            self._reloc_failures = 0
            if cfg.recover_after_successes == 0:
                self._set_loc(HealthState.OK, "ok: relocalized")
            elif self._loc is not HealthState.OK:
                self._set_loc(HealthState.DEGRADED, f"degraded: relocalized, recovering 0/"
                              f"{cfg.recover_after_successes} good frames")
        elif self._loc is HealthState.LOST:
            self._reloc_failures += 1
            self._loc_reason = (f"lost: relocalization failed ({self._reloc_failures} attempts); "
                                "relocalization requested")
        return self._sync(stamp)
