"""The live repeat: radar frames in, the localized pose and ``/cmd_vel`` out.

A thin adapter over :class:`ltr2_ros.repeat.RepeatPipeline` (paper Sec. III-D, DESIGN.md §5
"Repeat"): each radar message is decoded (``ltr2_cmr.adapters``), processed by the pipeline
in the subscriber callback (``queue_size=1``: a slow frame makes the node drop stale frames
instead of lagging) and its command published. The registration runs in process, or in
``cmr_server_node`` through the ``ltr2_ros/Register`` service
(:class:`ltr2_ros.registration_client.ServiceRegistration`).

Checkpoint. The methods that run the default network (``cmr``, ``cmr-gicp``) use, in order,
``~checkpoint``, the route's active (fine-tuned) checkpoint, the config's, the shipped one
(:func:`ltr2_cmr.finetune.checkpoints.resolve_checkpoint`); the node logs which and why, and
``~status`` and the recorded run carry it. With ``~registration: service`` the server
chooses (the same rule) and reports it on its latched ``~status``, which this node waits for
up to ``~server_wait_s``. A route whose active checkpoint is missing or changed
on disk is a failed start.

Recording. With ``~record`` (default) every processed radar frame is streamed into the route
(:class:`ltr2_gtsam.route_db.RunRecorder`, filled by :func:`ltr2_ros.run_recording.record_frame`
from the pipeline's FrameResult, as ``ltr2 repeat`` does), which is what ``finetune.launch``
learns from afterwards. The run is added at the first processed frame (a node started and
stopped without driving leaves no empty run) and finished (marked complete) at the route's
end or when the node shuts down. A recording failure (route read-only, disk full) is logged
once and turns recording off; the repeat goes on (:class:`RunRecording`).

Input faults. A sensor fault is a frame fault, not a mission fault: a radar message that
cannot be decoded (``bad_message``; a header stamp that is no time, ``invalid_stamp``) or whose
stamp the pipeline's input check refuses (``future_stamp``, ``past_stamp``: beyond
``health.max_future_stamp_s`` / ``max_past_stamp_s`` of the node's ROS time; ``out_of_order``)
is rejected and counted by reason; the node logs each reason (at once, then at most every
5 s with the count since), publishes no ``/cmd_vel`` for it (a rejected frame is a dropped
frame: the stale check stops the robot when only rejected frames arrive), no pose, and goes on
with the next good frame. Points with a non-finite power or time are dropped and counted. A
backward jump of ROS time itself (``rosbag play --loop``, a restarted simulator) resets the
repeat by itself: it is logged, the recorded run is finished and the next pass is recorded as
a new run, and the robot localizes again from the route's start. The counts are in every
``~status`` under ``inputs``. A radar layout without a power field runs the CMR with its
intensity input zeroed (logged at start; ``~method: cmr-no-intensity`` is the network trained
without it).

Private parameters (``launch/repeat.launch``; each is checked at start, a bad one is a fatal
one-line error naming it):

=======================  ======================  ==================================================
``~route``               (required)              route database (``ltr2 teach`` output)
``~wait_for_route_s``    ``0``                   wait this long for the route to appear complete
                                                 (a teach still being built); 0: fail at once
``~method``              ``""``                  registration method; ``""``: ``repeat.method``
``~checkpoint``          ``""``                  CMR checkpoint; ``""``: ``repeat.checkpoint``/shipped
``~config``              ``""``                  ``ltr2.yaml`` (or its directory); ``""``: the repo's
``~overrides``           ``{}``                  ``repeat.*`` keys, e.g. ``{tracking.speed_mps: 1.0}``
``~registration``        ``inprocess``           ``inprocess`` or ``service``
``~service_name``        ``/ltr2/cmr_server/``   the server's ``~register`` (``service`` only)
                         ``register``
``~service_timeout_s``   ``5.0``                 wall seconds per service call
``~radar_topic``         ``/radar_enhanced_pcl``
``~radar_form``          ``pcl``                 ``pcl`` (sensor_msgs/PointCloud) or ``pcl2``
``~odom_topic``          ``/odom``               wheel odometry, fused as a between factor
``~use_wheel_odometry``  ``true``
``~cmd_vel_topic``       ``/cmd_vel``
``~base_frame``          ``base_link``
``~route_frame``         ``route``               the teach odometry frame
``~odom_frame``          ``odom``                parent of base_link (``tf_mode: route_to_odom``)
``~tf_mode``             ``base_to_route``       how the pose goes on ``/tf`` (see below)
``~extrinsics``          ``tf``                  ``tf`` (``/tf_static``), ``config`` (config/sensors)
                                                 or ``tf_or_config`` (config when tf times out)
``~tf_timeout_s``        ``30``                  wall seconds to wait for the extrinsics
``~stale_check_hz``      ``10``                  timer calling ``pipeline.check_stale`` (ROS time); > 0
``~lockstep_ack``        ``true``                ack each frame on ``/ltr2/frame_ack`` (sim lockstep)
``~publish_covariance``  ``true``                pose covariance from the repeat graph's marginals
``~frame_log``           ``""``                  JSON-lines per-frame log file; ``""``: none
``~idle_rate_hz``        ``2``                   zero ``/cmd_vel`` rate after a failed start
``~torch_threads``       ``1``                   torch CPU threads (1: no oversubscription; 0: torch's)
``~record``              ``true``                record the run into the route (fine-tuning)
``~server_wait_s``       ``30``                  wall seconds to wait for the server's report
                                                 of its checkpoint (``service`` only)
=======================  ======================  ==================================================

Topics. In: the radar, ``/odom``, ``/tf_static``. Out: ``/cmd_vel`` (Twist; zero whenever the
health forbids driving, on a stale radar, at the route's end, after a fault and after a
failed start), ``~pose`` (Odometry in ``route``, child ``base_link``), ``~target_node`` (Int32),
``~status`` (String, JSON: ``state`` one of ``starting``, ``waiting_for_route``,
``waiting_for_server``, ``waiting_for_extrinsics``, ``ready`` (no frame yet), ``ok``,
``degraded``, ``lost``, ``stopped``, ``done`` (route end), ``fault`` (an exception while
processing; latched: the robot stays stopped until the node restarts), ``failed`` (could not
start); plus reason, target node, registration ok/score, latency, the checkpoint, the id
of the run recorded into the route and ``inputs``: the rejected frames and dropped points by
reason, the automatic resets and the last rejection), ``~teach_path`` (Path, latched),
``~graph`` (MarkerArray, latched: node spheres and the edge line strip) and
``/ltr2/frame_ack`` (Header with the radar frame's stamp, after its ``/cmd_vel``).

TF. ``base_link`` already has a parent (``odom``, from the base driver), and a frame can have
only one, so by default (``tf_mode: base_to_route``) the node publishes ``base_link -> route``
(the inverse of ``T_route_base``): ``lookup_transform('route', 'base_link', t)`` gives the pose
all the same, and route-frame displays work in any fixed frame of the tree.
``route_to_odom`` publishes REP 105's ``route -> odom`` (``T_route_base · T_odom_base⁻¹``, the
odometry from ``~odom_topic`` at the frame's stamp; not in the simulator, whose ``world ->
odom`` already parents odom), ``route_to_base`` the literal ``route -> base_link`` (only
where nothing else publishes base_link's parent), ``none`` nothing.
"""

from __future__ import annotations

import collections
import inspect
import json
import math
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.se3 import quaternion_xyzw
from ltr2_core.validate import as_bool, param_number

TF_MODES = ("base_to_route", "route_to_odom", "route_to_base", "none")
EXTRINSICS_SOURCES = ("tf", "config", "tf_or_config")
REGISTRATIONS = ("inprocess", "service")
RADAR_FORMS = ("pcl", "pcl2")


# ----------------------------------------------------------------------------- parameters


def flatten_overrides(value: Any, prefix: str = "") -> dict[str, Any]:
    """``~overrides`` as dotted keys (one implementation: ``ltr2_core.config.flatten_overrides``)."""
    from ltr2_core.config import flatten_overrides as flatten

    return flatten(value, prefix, what="repeat.* keys")


@dataclass
class RepeatNodeParams:
    """The node's parameters (module doc); :meth:`from_ros` reads them."""

    route: str = ""
    wait_for_route_s: float = 0.0
    method: str = ""
    checkpoint: str = ""
    config: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    registration: str = "inprocess"
    service_name: str = "/ltr2/cmr_server/register"
    service_timeout_s: float = 5.0
    radar_topic: str = "/radar_enhanced_pcl"
    radar_form: str = "pcl"
    odom_topic: str = "/odom"
    use_wheel_odometry: bool = True
    cmd_vel_topic: str = "/cmd_vel"
    ack_topic: str = "/ltr2/frame_ack"
    base_frame: str = "base_link"
    route_frame: str = "route"
    odom_frame: str = "odom"
    tf_mode: str = "base_to_route"
    extrinsics: str = "tf"
    tf_timeout_s: float = 30.0
    stale_check_hz: float = 10.0
    lockstep_ack: bool = True
    publish_covariance: bool = True
    frame_log: str = ""
    idle_rate_hz: float = 2.0
    torch_threads: int = 1
    record: bool = True
    server_wait_s: float = 30.0

    def __post_init__(self) -> None:
        """Every parameter checked (type, finite, range); a ValueError of one line names it."""
        checks = (("registration", REGISTRATIONS), ("radar_form", RADAR_FORMS), ("tf_mode", TF_MODES),
                  ("extrinsics", EXTRINSICS_SOURCES))
        for name, allowed in checks:
            if getattr(self, name) not in allowed:
                raise ValueError(f"~{name} must be one of {', '.join(allowed)} (got {getattr(self, name)!r})")
        for name, kind, bounds in _NUMERIC_PARAMS:
            setattr(self, name, param_number(f"~{name}", getattr(self, name), kind, **bounds))
        for name in _BOOL_PARAMS:
            setattr(self, name, as_bool(getattr(self, name), f"~{name}"))
        for name in _NAMED_PARAMS:
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise ValueError(f"~{name} must be a non-empty topic or frame name (got {value!r})")
        self.overrides = flatten_overrides(self.overrides)

    @classmethod
    def from_ros(cls) -> RepeatNodeParams:
        import rospy

        d = cls()
        kw: dict[str, Any] = {}
        for name, default in vars(d).items():
            v = rospy.get_param(f"~{name}", default)
            if isinstance(default, bool):
                v = as_bool(v, f"~{name}")
            elif isinstance(default, int | float):
                v = param_number(f"~{name}", v, type(default))
            elif isinstance(default, str):
                v = "" if v is None else str(v)
            kw[name] = v
        return cls(**kw)


#: (name, type, bounds) of the numeric parameters; none has a value that switches a check off
_NUMERIC_PARAMS: tuple[tuple[str, type, dict[str, float]], ...] = (
    ("wait_for_route_s", float, {"ge": 0.0}),
    ("service_timeout_s", float, {"gt": 0.0}),
    ("tf_timeout_s", float, {"ge": 0.0}),
    ("stale_check_hz", float, {"gt": 0.0}),  # the stale radar check is a safety check: no "off"
    ("idle_rate_hz", float, {"gt": 0.0}),
    ("torch_threads", int, {"ge": 0}),  # 0: torch's own default
    ("server_wait_s", float, {"ge": 0.0}),
)
_BOOL_PARAMS = ("use_wheel_odometry", "lockstep_ack", "publish_covariance", "record")
_NAMED_PARAMS = ("service_name", "radar_topic", "odom_topic", "cmd_vel_topic", "ack_topic", "base_frame",
                 "route_frame", "odom_frame")


# ----------------------------------------------------------------------------- pure helpers


def pose_covariance_ros(cov_sensor: np.ndarray, T_route_sensor: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """The base pose's 6x6 covariance as ROS wants it: order x y z rx ry rz, axes of ``route``.

    ``cov_sensor`` is GTSAM's marginal of the sensor pose (order rx ry rz tx ty tz, in the
    pose's own tangent: ``T Exp(ξ)``). Moving it to the base, ``T_rs Exp(ξ) T_sb =
    T_rb Exp(Ad(T_bs) ξ)``; then rotating the body-axis perturbation into the route frame.
    """
    C = np.asarray(cov_sensor, dtype=np.float64).reshape(6, 6)
    T_bs = np.asarray(T_base_sensor, dtype=np.float64)
    R, t = T_bs[:3, :3], T_bs[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = tx @ R
    C_base = Ad @ C @ Ad.T
    R_rb = (np.asarray(T_route_sensor, dtype=np.float64) @ np.linalg.inv(T_bs))[:3, :3]
    B = np.zeros((6, 6))
    B[:3, :3] = R_rb
    B[3:, 3:] = R_rb
    C_route = B @ C_base @ B.T
    perm = [3, 4, 5, 0, 1, 2]
    out = C_route[np.ix_(perm, perm)]
    return 0.5 * (out + out.T)


def _finite(x: Any, nd: int = 4) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return round(v, nd) if math.isfinite(v) else None


def input_counts(pipeline: Any, last_rejected: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``inputs`` of ``~status``: rejected frames and dropped points by reason, the automatic
    resets (and why the last one happened) and the last rejected frame."""
    return {"rejected": dict(sorted(getattr(pipeline, "rejected", {}).items())),
            "rejected_total": int(sum(getattr(pipeline, "rejected", {}).values())),
            "dropped_points": dict(sorted(getattr(pipeline, "dropped_points", {}).items())),
            "resets": int(getattr(pipeline, "resets", 0)), "last_reset": getattr(pipeline, "last_reset", ""),
            "last_rejected": last_rejected}


class ReasonLog:
    """Log lines throttled per reason: the first of a reason at once, then at most one every
    ``period_s`` (wall seconds) saying how many came since. rospy's own throttle is per call
    site, so one reason would hide every other."""

    def __init__(self, period_s: float = 5.0, clock: Any = time.monotonic) -> None:
        self.period_s = float(period_s)
        self.clock = clock
        self._last: dict[str, float] = {}
        self._since: collections.Counter[str] = collections.Counter()

    def line(self, reason: str, text: str) -> str | None:
        """The line to log for this occurrence of ``reason`` now, or None (throttled)."""
        now = self.clock()
        self._since[reason] += 1
        last = self._last.get(reason)
        if last is not None and now - last < self.period_s:
            return None
        n, self._since[reason] = self._since[reason], 0
        self._last[reason] = now
        more = f" ({n} since the last report)" if last is not None and n > 1 else ""
        return f"{text}{more}"


def status_dict(state: str, reason: str, *, result: Any = None, target_node: int | None = None,
                nodes: int | None = None, latency_ms: float | None = None, frames: int = 0,
                method: str = "", registration: str = "", may_drive: bool = False,
                checkpoint: dict[str, Any] | None = None, run_id: int | None = None,
                inputs: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``~status`` JSON: the node's state, and the last frame's result when there is one.
    ``checkpoint``: the network's path, source and history id (None: no network);
    ``run_id``: the run being recorded into the route (None: not recording); ``inputs``: the
    input counts (:func:`input_counts`; None before the pipeline exists)."""
    d: dict[str, Any] = {"state": state, "reason": reason, "may_drive": bool(may_drive),
                         "target_node": target_node, "nodes": nodes, "frames": frames,
                         "method": method, "registration": registration,
                         "latency_ms": _finite(latency_ms, 2),
                         "checkpoint": None if checkpoint is None else
                         {k: checkpoint.get(k) for k in ("path", "source", "history_id")},
                         "run_id": run_id, "inputs": inputs}
    if result is not None:
        T = result.T_route_base
        d.update({
            "health_state": str(result.status.state), "stamp": _finite(result.stamp, 4),
            "frame": result.frame_index, "registration_ok": bool(result.registration_ok),
            "score": _finite(result.registration_score), "correction_m": _finite(result.correction_m),
            "relocalized": bool(result.relocalized), "switched": bool(result.switched),
            "doppler": result.doppler_status, "speed_mps": _finite(result.speed_mps),
            "message": result.message,
            "pose": None if T is None else [round(float(T[0, 3]), 4), round(float(T[1, 3]), 4),
                                            round(math.atan2(T[1, 0], T[0, 0]), 5)],
            "cmd": None if result.command is None else [round(result.command.v, 4),
                                                        round(result.command.omega, 4)],
        })
    return d


def node_state(result: Any, finished: bool, fault: str) -> tuple[str, str]:
    """The reported state and reason of a processed frame."""
    if fault:
        return "fault", fault
    if finished:
        return "done", "route end reached"
    return str(result.status.state), result.status.reason


class OdomBuffer:
    """Recent wheel odometry poses (``T_odom_base``) for the wheel factor and ``route_to_odom``."""

    def __init__(self, max_samples: int = 1000, max_extrapolation_s: float = 0.1) -> None:
        self._buf: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=max_samples)
        self._lock = threading.Lock()
        self.max_extrapolation_s = max_extrapolation_s

    def add(self, stamp: float, T_odom_base: np.ndarray) -> None:
        with self._lock:
            if self._buf and stamp <= self._buf[-1][0]:
                if stamp < self._buf[-1][0] - 1.0:  # time went back (a bag restarted): start over
                    self._buf.clear()
                else:
                    return
            self._buf.append((float(stamp), np.asarray(T_odom_base, dtype=np.float64)))

    def at(self, t: float) -> np.ndarray | None:
        """Pose at ``t``: interpolated inside the samples, the nearest end within the tolerance."""
        from ltr2_cmr.bagio import interpolate_pose

        with self._lock:
            if not self._buf:
                return None
            stamps = np.array([s for s, _ in self._buf])
            if t < stamps[0] - self.max_extrapolation_s or t > stamps[-1] + self.max_extrapolation_s:
                return None
            k = int(np.searchsorted(stamps, t))
            lo, hi = max(k - 1, 0), min(k + 1, len(stamps))
            sel = list(self._buf)[lo:hi]
        st = np.array([s for s, _ in sel])
        Ts = np.stack([T for _, T in sel])
        return interpolate_pose(st, Ts, float(t), clamp_s=self.max_extrapolation_s)


def route_pending(exc: BaseException) -> bool:
    """True when a route error means the route is not there yet (or still being written):
    the only case worth waiting for."""
    text = str(exc)
    return "not found" in text or "incomplete" in text


def choose_checkpoint(route: Any, method: str, explicit: str = "", configured: str | None = None) -> Any:
    """The :class:`~ltr2_cmr.finetune.checkpoints.CheckpointChoice` of a method that runs the
    default network (``ROUTE_CHECKPOINT_METHODS``): ``explicit`` > the route's active one >
    ``configured`` > shipped. None for the other methods (they keep their own checkpoint).
    Raises :class:`ltr2_cmr.finetune.FinetuneError` when the route's active file is missing
    or changed."""
    from ltr2_cmr.finetune.checkpoints import ROUTE_CHECKPOINT_METHODS, resolve_checkpoint

    if method not in ROUTE_CHECKPOINT_METHODS:
        return None

    return resolve_checkpoint(route, explicit or None, configured or None)


def describe_checkpoint(info: dict[str, Any] | None) -> str:
    """One line for the log: which checkpoint and why."""
    if not info:
        return "no network checkpoint"
    why = {"explicit": "~checkpoint", "route": "the route's active checkpoint", "config": "the config's",
           "shipped": "the shipped default"}.get(str(info.get("source")), str(info.get("source")))
    hist = f", history id {info['history_id']}" if info.get("history_id") is not None else ""
    return f"checkpoint {info.get('path')} ({why}{hist})"


def server_status_topic(service_name: str) -> str:
    """The registration server's ``~status`` topic from its ``~register`` service name."""
    ns = service_name.rstrip("/").rsplit("/", 1)[0]
    return f"{ns}/status"


class RunRecording:
    """The node's recording of its run into the route (module doc, "Recording").

    Wraps one :class:`ltr2_gtsam.route_db.RunRecorder`. :meth:`arm` takes the run's metadata
    at start-up; the run is added to the route at the first processed frame, so a node
    started and stopped without driving leaves no empty run behind (``finetune.launch``
    evaluates the newest one). Adding it opens and checks the route (SQLite's quick check
    reads the whole file: seconds on a long route), so with ``background`` that happens on a
    thread while the first frames wait in memory (at most ``max_pending``).

    Nothing here raises past the route's own "not there yet" (:meth:`prepare`): the first
    failure is logged once through ``log_error``, the recorder is closed (its committed
    frames stay in the route, the run incomplete) and recording stays off, so a full disk
    or a read-only route never stops the robot. Frames are handed in under the node's frame
    lock; only the start runs beside them.
    """

    def __init__(self, route_path: str | Path, enabled: bool = True, commit_every: int = 14,
                 log_error: Any = print, log_info: Any = print, background: bool = True,
                 max_pending: int = 3000) -> None:
        self.route_path = str(route_path)
        self.enabled = bool(enabled)
        self.commit_every = int(commit_every)
        self.log_error = log_error
        self.log_info = log_info
        self.background = bool(background)
        self.max_pending = int(max_pending)
        self.metadata: dict[str, Any] | None = None
        self.recorder: Any = None
        self.run_id: int | None = None
        self.error = ""
        self.frames = 0
        self.finished = False
        self._pending: list[tuple[Any, Any, Any]] = []
        self._starter: threading.Thread | None = None
        self._started: Any = None  #: the recorder the start thread made, handed over by the frame thread
        self._start_error: BaseException | None = None

    @property
    def active(self) -> bool:
        """Armed and not failed or finished: frames are (or will be) recorded."""
        return self.metadata is not None and not self.error and not self.finished

    def prepare(self) -> None:
        """Give the route its run tables before the node opens it for reading. Re-raises a
        :func:`route_pending` RouteError (the caller waits for the route); any other problem
        turns recording off (reported by :meth:`arm`: a damaged route fails the node's own
        open anyway)."""
        if not self.enabled or self.error:
            return
        from ltr2_gtsam.route_db import RouteError, prepare_run_tables

        try:
            prepare_run_tables(self.route_path)
        except RouteError as exc:
            if route_pending(exc):
                raise
            self.error = _one_line(exc)
        except Exception as exc:  # noqa: BLE001 - recording must not stop the repeat
            self.error = _one_line(f"{type(exc).__name__}: {exc}")

    def arm(self, metadata: dict[str, Any]) -> bool:
        """Record the run with ``metadata`` from the first frame on; False (logged) when off."""
        if not self.enabled:
            self.log_info("ltr2 repeat: not recording the run (~record: false)")
            return False
        if self.error:
            self._report()
            return False
        self.metadata = dict(metadata)
        return True

    def frame(self, frame: Any, result: Any, truth: np.ndarray | None = None) -> None:
        """Record one processed radar frame (a no-op when not recording)."""
        if not self.active:
            return
        if self.recorder is None and not self._take_recorder(wait_s=0.0):
            if self.active and len(self._pending) < self.max_pending:
                self._pending.append((frame, result, truth))
            return
        self._write(frame, result, truth)

    def finish(self, summary: dict[str, Any]) -> None:
        """Mark the run complete with ``summary`` (the route's end, the node's shutdown)."""
        if not self.active:
            return
        if self._starter is None and self.recorder is None:  # no frame came: no run
            self.metadata = None
            self.log_info(f"ltr2 repeat: no radar frame was processed: no run recorded ({summary.get('end', '')})")
            return
        if self.recorder is None and not self._take_recorder(wait_s=10.0):
            return
        rec, self.recorder = self.recorder, None
        try:
            rec.finish({**summary, "frames_recorded": self.frames})
        except Exception as exc:  # noqa: BLE001 - the run stays incomplete; its frames stay
            self.recorder = rec
            self._fail(exc)
            return
        self.finished = True
        self.log_info(f"ltr2 repeat: run {self.run_id} recorded ({self.frames} frames, {summary.get('end', '')})")

    def close(self) -> None:
        """Close without finishing (the run stays incomplete, its committed frames readable)."""
        self._pending.clear()
        rec, self.recorder = self.recorder, None
        if rec is None and self._starter is not None:  # a start under way: close what it makes
            if self._starter.is_alive():
                self._starter.join(5.0)
            rec, self._started = self._started, None
        if rec is not None:
            try:
                rec.close()
            except Exception:  # noqa: BLE001 - closing after a failure
                pass

    # -- internals -----------------------------------------------------------------------

    def _start(self) -> None:
        from ltr2_gtsam.route_db import RunRecorder

        try:
            self._started = RunRecorder.start(self.route_path, self.metadata or {}, commit_every=self.commit_every)
        except Exception as exc:  # noqa: BLE001 - reported by the frame thread
            self._start_error = exc

    def _take_recorder(self, wait_s: float) -> bool:
        """Start the run (first call), and take the recorder once it exists; True when taken."""
        if self._starter is None:
            self._starter = threading.Thread(target=self._start, name="ltr2-run-recorder", daemon=True)
            if self.background:
                self._starter.start()
            else:
                self._starter.run()
        if self._starter.is_alive():
            self._starter.join(wait_s)
            if self._starter.is_alive():
                if wait_s > 0:
                    self._fail(TimeoutError(f"adding the run to the route took more than {wait_s:.0f} s"))
                return False
        if self._start_error is not None:
            self._fail(self._start_error)
            return False
        self.recorder, self._started = self._started, None
        self.run_id = int(self.recorder.run_id)
        self.log_info(f"ltr2 repeat: recording this run into {self.route_path} as run {self.run_id}")
        pending, self._pending = self._pending, []
        for item in pending:
            self._write(*item)
        return self.recorder is not None

    def _write(self, frame: Any, result: Any, truth: Any) -> None:
        if self.recorder is None:
            return
        from ltr2_ros.run_recording import record_frame

        try:
            record_frame(self.recorder, frame, result, truth)
        except Exception as exc:  # noqa: BLE001 - recording must not stop the repeat
            self._fail(exc)
            return
        self.frames += 1

    def _fail(self, exc: BaseException) -> None:
        self.error = _one_line(f"{type(exc).__name__}: {exc}")
        self.close()
        self._report()

    def _report(self) -> None:
        run = f" (run {self.run_id}, {self.frames} frames recorded)" if self.run_id is not None else ""
        self.log_error(f"ltr2 repeat: recording the run into {self.route_path} failed{run}: {self.error}; "
                       f"recording is off for the rest of this run, the repeat goes on")


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


# ----------------------------------------------------------------------------- ROS messages


def stamp_msg(t: float) -> Any:
    import rospy

    ns = round(float(t) * 1e9)
    return rospy.Time(ns // 1_000_000_000, ns % 1_000_000_000)


def odometry_msg(T_route_base: np.ndarray, stamp: Any, frame_id: str, child_frame_id: str,
                 covariance: np.ndarray | None = None, speed_mps: float | None = None) -> Any:
    """``nav_msgs/Odometry`` of the localized base pose (twist: the Doppler forward speed)."""
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header

    msg = Odometry(header=Header(stamp=stamp, frame_id=frame_id), child_frame_id=child_frame_id)
    msg.pose.pose = pose_msg(T_route_base)
    if covariance is not None:
        msg.pose.covariance = [float(v) for v in np.asarray(covariance, dtype=np.float64).reshape(36)]
    if speed_mps is not None and math.isfinite(speed_mps):
        msg.twist.twist.linear.x = float(speed_mps)
    return msg


def tf_message(mode: str, T_route_base: np.ndarray, stamp: Any, route_frame: str, base_frame: str,
               odom_frame: str, T_odom_base: np.ndarray | None = None) -> Any:
    """The ``/tf`` message of one pose for ``tf_mode`` (None when there is nothing to publish)."""
    from geometry_msgs.msg import Quaternion, Transform, TransformStamped, Vector3
    from std_msgs.msg import Header
    from tf2_msgs.msg import TFMessage

    from ltr2_core.se3 import invert

    T_route_base = np.asarray(T_route_base, dtype=np.float64)
    if mode == "base_to_route":
        parent, child, T = base_frame, route_frame, invert(T_route_base)
    elif mode == "route_to_base":
        parent, child, T = route_frame, base_frame, T_route_base
    elif mode == "route_to_odom":
        if T_odom_base is None:
            return None
        parent, child, T = route_frame, odom_frame, T_route_base @ invert(np.asarray(T_odom_base, float))
    else:
        return None
    x, y, z, w = (float(v) for v in quaternion_xyzw(T))
    tr = Transform(translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                   rotation=Quaternion(x=x, y=y, z=z, w=w))
    return TFMessage(transforms=[TransformStamped(header=Header(stamp=stamp, frame_id=parent),
                                                  child_frame_id=child, transform=tr)])


def pose_msg(T: np.ndarray) -> Any:
    """``geometry_msgs/Pose`` of a 4x4 ``T_parent_child``."""
    from geometry_msgs.msg import Pose

    T = np.asarray(T, dtype=np.float64)
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in quaternion_xyzw(T))
    return p


def teach_path_msg(T_route_base: np.ndarray, frame_id: str) -> Any:
    """``nav_msgs/Path`` of the teach base poses, each with its own orientation (stamp 0: rviz
    uses the latest transform)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    from std_msgs.msg import Header

    header = Header(frame_id=frame_id)
    msg = Path(header=header)
    msg.poses = [PoseStamped(header=header, pose=pose_msg(T))
                 for T in np.asarray(T_route_base, dtype=np.float64).reshape(-1, 4, 4)]
    return msg


def graph_markers(T_route_nodes: np.ndarray, frame_id: str, ns: str = "ltr2_route_graph") -> Any:
    """``visualization_msgs/MarkerArray``: the teach nodes as spheres and the edges as a line strip."""
    import rospy
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA, Header
    from visualization_msgs.msg import Marker, MarkerArray

    xyz = np.asarray(T_route_nodes, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    pts = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in xyz]
    hdr = Header(stamp=rospy.Time(0), frame_id=frame_id)
    nodes = Marker(header=hdr, ns=ns, id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, points=pts,
                   color=ColorRGBA(r=1.0, g=0.55, b=0.0, a=0.9))
    nodes.scale.x = nodes.scale.y = nodes.scale.z = 0.3
    nodes.pose.orientation.w = 1.0
    edges = Marker(header=hdr, ns=ns, id=1, type=Marker.LINE_STRIP, action=Marker.ADD, points=pts,
                   color=ColorRGBA(r=0.2, g=0.6, b=1.0, a=0.8))
    edges.scale.x = 0.05
    edges.pose.orientation.w = 1.0
    return MarkerArray(markers=[nodes, edges])


def transform_matrix(tf: Any) -> np.ndarray:
    """4x4 of a ``geometry_msgs/Transform``(Stamped)."""
    from scipy.spatial.transform import Rotation

    tr = getattr(tf, "transform", tf)
    q = tr.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def twist_msg(v: float = 0.0, omega: float = 0.0) -> Any:
    from geometry_msgs.msg import Twist

    msg = Twist()
    msg.linear.x, msg.angular.z = float(v), float(omega)
    return msg


# ----------------------------------------------------------------------------- the node


class SetupError(RuntimeError):
    """The repeat cannot start; the message is one line."""


class RepeatNode:
    """ROS adapter of one RepeatPipeline (module doc). ``start()`` sets up and subscribes."""

    def __init__(self, p: RepeatNodeParams) -> None:
        import rospy
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry, Path
        from std_msgs.msg import Int32, String
        from tf2_msgs.msg import TFMessage
        from visualization_msgs.msg import MarkerArray

        self.p = p
        self.pipeline: Any = None
        self.route: Any = None
        self.method_name = ""
        self._lock = threading.Lock()
        self._fault = ""
        self._failed = ""
        self._frames = 0
        self._faults = 0
        self._last_odom_T: np.ndarray | None = None
        self._odom = OdomBuffer()
        self._reason_log = ReasonLog(5.0)  #: the rejected frames' log lines, per reason
        self._last_rejected: dict[str, Any] | None = None  #: reason, message, stamp of the last one
        self._dropped_logged: dict[str, int] = {}  #: dropped-point counts already logged
        self._run_meta: dict[str, Any] | None = None  #: the recorded run's metadata (a reset records anew)
        self._wheel_ok = False
        self._log: Any = None
        self._stale_timer: Any = None
        self._ack_pub: Any = None
        self._T_bs: np.ndarray | None = None
        #: the network's checkpoint (path, source, history_id, sha256; the server's with
        #: ``service``), None for a method without one
        self.checkpoint_info: dict[str, Any] | None = None
        self._config_hash = ""
        self._server_status: dict[str, Any] = {}
        self._server_sub: Any = None
        self.recording = RunRecording(p.route, p.record, log_error=rospy.logerr, log_info=rospy.loginfo)
        self._status_pub = rospy.Publisher("~status", String, queue_size=10, latch=True)
        self._cmd_pub = rospy.Publisher(p.cmd_vel_topic, Twist, queue_size=10, tcp_nodelay=True)
        self._pose_pub = rospy.Publisher("~pose", Odometry, queue_size=10)
        self._target_pub = rospy.Publisher("~target_node", Int32, queue_size=10, latch=True)
        self._path_pub = rospy.Publisher("~teach_path", Path, queue_size=1, latch=True)
        self._graph_pub = rospy.Publisher("~graph", MarkerArray, queue_size=1, latch=True)
        self._tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=100) if p.tf_mode != "none" else None
        self._publish_status(self._status("starting", "loading the route and the registration method"))

    # -- start -------------------------------------------------------------------------

    def start(self) -> bool:
        """Set up the pipeline and subscribe; False (status ``failed``, zero /cmd_vel) on failure."""
        import rospy

        t0 = time.monotonic()
        try:
            self._setup()
        except rospy.ROSInterruptException:
            raise
        except Exception as exc:  # noqa: BLE001 - every setup problem ends as one line and a stop
            msg = " ".join(str(exc).split()) if isinstance(exc, SetupError) else \
                " ".join(f"{type(exc).__name__}: {exc}".split())
            self._fail(msg)
            return False
        self._subscribe()
        rospy.loginfo("ltr2 repeat: %s (%s) on %s, %d nodes, %.1f m; extrinsics from %s; tf %s; ready in %.1f s",
                      self.method_name, self.p.registration, self.p.route, len(self.pipeline.targets),
                      self.pipeline.path.length, self._extrinsics_source, self.p.tf_mode, time.monotonic() - t0)
        return True

    def _setup(self) -> None:
        from ltr2_cmr.doppler import load_doppler_config
        from ltr2_core.se3 import invert
        from ltr2_core.validate import ConfigError, check_config
        from ltr2_gtsam.route_db import Route, RouteError
        from ltr2_ros.repeat import RepeatPipeline, check_route_sensors
        from ltr2_ros.repeat_config import RepeatConfig, load_repeat_config

        p = self.p
        try:
            cfg = check_config(lambda ov: load_repeat_config(p.config or None, ov), p.overrides, model=RepeatConfig,
                               section="repeat", source=p.config or "config/ltr2.yaml", flag="~overrides")
        except ConfigError as exc:
            raise SetupError(str(exc)) from None
        self.method_name = p.method or cfg.method
        if not p.route:
            raise SetupError("~route is not set (path of the route database built by ltr2 teach)")
        self.route = self._open_route(Route, RouteError)
        method = self._build_method(cfg)
        self._check_radar_layout(method)
        T_bl, T_br = self._extrinsics()
        check_route_sensors(self.route, T_bl, T_br)
        node_frames = None
        if p.registration == "service":
            from ltr2_ros.registration_client import NodeRefs

            node_frames = NodeRefs(self.route)
        self.pipeline = RepeatPipeline(self.route, cfg, method, T_bl, T_br, load_doppler_config(),
                                       node_frames=node_frames)
        self._T_bs = self.pipeline.T_bs
        self._process_takes_wheel = "wheel" in inspect.signature(self.pipeline.process).parameters
        self._start_recording(cfg, T_bl, T_br)
        if p.frame_log:
            Path(p.frame_log).parent.mkdir(parents=True, exist_ok=True)
            self._log = open(p.frame_log, "w", buffering=1)  # noqa: SIM115 - closed on shutdown
        # latched displays of the route
        T_rb_nodes = self.pipeline.targets.T_route_l @ invert(self.pipeline.T_bl)
        try:
            _, odo = self.route.odometry()
            dense = odo @ invert(self.pipeline.T_bl) if len(odo) > 1 else T_rb_nodes
        except Exception:  # noqa: BLE001 - an old route without odometry: nodes only
            dense = T_rb_nodes
        self._path_pub.publish(teach_path_msg(dense, p.route_frame))
        self._graph_pub.publish(graph_markers(self.pipeline.targets.T_route_l, p.route_frame))

    def _open_route(self, Route: Any, RouteError: type[Exception]) -> Any:
        import rospy

        deadline = time.monotonic() + max(self.p.wait_for_route_s, 0.0)
        announced = False
        while True:
            try:
                self.recording.prepare()  # the run tables before the route is opened for reading
                return Route.open(self.p.route, require_complete=True)
            except RouteError as exc:
                # only a route not there yet (or still being written) is worth waiting for
                if not route_pending(exc) or time.monotonic() >= deadline or rospy.is_shutdown():
                    raise SetupError(f"route: {exc}") from None
                if not announced:
                    rospy.loginfo("ltr2 repeat: waiting up to %.0f s for the route %s (%s)",
                                  self.p.wait_for_route_s, self.p.route, exc)
                    self._publish_status(self._status("waiting_for_route", str(exc)))
                    announced = True
                time.sleep(0.5)

    def _build_method(self, cfg: Any) -> Any:
        import rospy

        from ltr2_cmr.finetune import FinetuneError

        p = self.p
        if p.registration == "service":
            from ltr2_ros.registration_client import ServiceRegistration

            method = ServiceRegistration(p.service_name, p.service_timeout_s, name=self.method_name)
            self._wait_for_server()
            return method
        from ltr2_cmr.registration import build_registration, load_registration_config

        try:
            choice = choose_checkpoint(self.route, self.method_name, p.checkpoint, cfg.checkpoint)
        except FinetuneError as exc:
            raise SetupError(f"checkpoint: {exc}") from None
        try:
            method = build_registration(self.method_name, load_registration_config(p.config or None),
                                        checkpoint=choice.path if choice is not None else
                                        (p.checkpoint or cfg.checkpoint))
        except FileNotFoundError as exc:
            raise SetupError(str(exc)) from None
        except ValueError as exc:
            raise SetupError(f"~method: {exc}") from None
        self._config_hash = str(getattr(method, "config_hash", "") or "")
        if choice is not None:
            self.checkpoint_info = choice.as_dict()
        elif getattr(method, "checkpoint", None) is not None:  # a learned method outside the route's rule
            self.checkpoint_info = {"path": str(method.checkpoint), "source": "explicit" if p.checkpoint else "method",
                                    "history_id": None, "sha256": ""}
        if self.checkpoint_info is not None:
            rospy.loginfo("ltr2 repeat: %s uses %s", self.method_name, describe_checkpoint(self.checkpoint_info))
        return method

    def _check_radar_layout(self, method: Any) -> None:
        """A radar configured without a power field: the CMR runs with its intensity input zeroed
        (every point kept, ``ltr2_cmr.registration.cmr``); said once, at start, naming the layout."""
        import rospy

        from ltr2_core.sensors import load_sensor_config

        self._radar_cfg = radar = load_sensor_config().radar
        fields = radar.field_names
        if getattr(fields, "power", None) is not None:
            return
        uses = getattr(method, "uses_intensity", None)
        if uses is None:  # the service's network: judge by the method's name
            uses = self.method_name in ("cmr", "cmr-gicp")
        layout = (f"radar '{radar.name}' ({self.p.radar_form} on {self.p.radar_topic}, fields x y z "
                  f"{fields.doppler}, no power: field_names.power is null)")
        if uses:
            rospy.logwarn("ltr2 repeat: %s: %s runs with its intensity input zeroed, outside its training; "
                          "~method: cmr-no-intensity is the network trained without it", layout, self.method_name)
        else:
            rospy.loginfo("ltr2 repeat: %s: %s does not use the intensity", layout, self.method_name)

    def _wait_for_server(self) -> None:
        """``service``: the server's latched ``~status`` says which checkpoint it runs (recorded
        with the run). Waits up to ``~server_wait_s`` wall seconds; without it the repeat
        goes on (the registrations then say what is wrong) and the run records no checkpoint."""
        import rospy
        from std_msgs.msg import String

        topic = server_status_topic(self.p.service_name)
        got = threading.Event()

        def on_status(msg: Any) -> None:
            try:
                d = json.loads(msg.data)
            except ValueError:
                return
            if isinstance(d, dict) and d.get("state") in ("ready", "failed"):
                self._server_status = d
                got.set()

        self._server_sub = rospy.Subscriber(topic, String, on_status, queue_size=1)
        if self.p.server_wait_s > 0:
            self._publish_status(self._status("waiting_for_server", f"waiting for the registration server's "
                                                                    f"report on {topic}"))
        deadline = time.monotonic() + max(self.p.server_wait_s, 0.0)
        while not got.wait(0.1):
            if time.monotonic() >= deadline or rospy.is_shutdown():
                rospy.logwarn("ltr2 repeat: no report from the registration server on %s within %.0f s; its "
                              "checkpoint is not recorded", topic, self.p.server_wait_s)
                return
        d = self._server_status
        if d.get("state") == "failed":
            rospy.logerr("ltr2 repeat: the registration server failed to start: %s", d.get("error"))
        self.checkpoint_info = d.get("checkpoint") or None
        self._config_hash = str(d.get("config_hash") or "")
        if self.checkpoint_info is not None:
            rospy.loginfo("ltr2 repeat: the server's %s uses %s", d.get("method"),
                          describe_checkpoint(self.checkpoint_info))

    def _start_recording(self, cfg: Any, T_bl: np.ndarray, T_br: np.ndarray) -> None:
        """Add this run to the route (module doc, "Recording"); never raises."""
        import rospy

        from ltr2_ros.run_recording import run_metadata

        p = self.p
        if not self.recording.enabled:
            self.recording.arm({})  # logs that it is off
            return
        meta: dict[str, Any] = {}
        try:
            settings = {"method": self.method_name, "registration": p.registration,
                        "params": asdict(p), "repeat": json.loads(cfg.model_dump_json())}
            extra = {"node": rospy.get_name(), "extrinsics_source": self._extrinsics_source}
            if p.registration == "service":
                extra["server"] = {k: self._server_status.get(k) for k in ("method", "route", "device", "state")}
            meta = run_metadata("node", p.route, self.checkpoint_info, settings, T_bl, T_br, self._config_hash,
                                extra=extra)
        except Exception as exc:  # noqa: BLE001 - recording must not stop the repeat
            self.recording.error = _one_line(f"run metadata: {type(exc).__name__}: {exc}")
        self._run_meta = meta
        self.recording.arm(meta)

    def _record_anew(self, reason: str) -> None:
        """After an automatic reset: finish the run recorded so far and record the next pass over
        the route (a restarted clock) as a run of its own."""
        import rospy

        if not self.recording.enabled or self.recording.error or self._run_meta is None:
            return  # not recording, or recording failed earlier: it stays off
        if self.recording.active:  # the summary of the run as it was before the reset
            summary = {**self._run_summary(f"automatic reset: {reason}"), **(self.pipeline.last_run or {})}
            self.recording.finish(summary)
        self.recording = RunRecording(self.p.route, self.p.record, log_error=rospy.logerr, log_info=rospy.loginfo)
        if self._run_meta is not None:
            self.recording.arm(self._run_meta)

    def _run_summary(self, end: str) -> dict[str, Any]:
        pl = self.pipeline
        return {"end": end, "finished": bool(pl is not None and pl.finished), "frames": self._frames,
                "faults": self._faults, "fault": self._fault, "checkpoint": self.checkpoint_info,
                "target_node": None if pl is None else int(pl.target)}

    def _status(self, state: str, reason: str, **kw: Any) -> dict[str, Any]:
        """:func:`status_dict` with the node's method, registration, checkpoint and run."""
        kw.setdefault("method", self.method_name or self.p.method)
        if self.pipeline is not None:
            kw.setdefault("inputs", input_counts(self.pipeline, self._last_rejected))
        return status_dict(state, reason, registration=self.p.registration, checkpoint=self.checkpoint_info,
                           run_id=self.recording.run_id, **kw)

    def _extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """``T_base_lidar``, ``T_base_radar`` from /tf_static (or the sensor config)."""
        import rospy

        sensors = (self.route.metadata.get("sensors") or {}) if self.route is not None else {}
        from ltr2_core.sensors import load_sensor_config

        config = load_sensor_config()
        base = self.p.base_frame or sensors.get("base_frame") or config.base.base_frame
        lidar = sensors.get("lidar_frame") or config.lidar.frame_id
        radar = sensors.get("radar_frame") or config.radar.frame_id
        self._radar_frame_id = radar
        if self.p.extrinsics != "config":
            self._publish_status(self._status("waiting_for_extrinsics", f"waiting for /tf_static {base} -> {lidar}, "
                                                                        f"{radar}"))
            try:
                T = self._lookup_static(base, [lidar, radar], self.p.tf_timeout_s)
                self._extrinsics_source = "/tf_static"
                return T[lidar], T[radar]
            except SetupError as exc:
                if self.p.extrinsics == "tf":
                    raise
                rospy.logwarn("ltr2 repeat: %s; using config/sensors (~extrinsics: tf_or_config)", exc)
        ext = config.base.extrinsics
        self._extrinsics_source = "config/sensors"
        return ext.lidar.matrix(), ext.radar.matrix()

    def _lookup_static(self, base: str, children: list[str], timeout_s: float) -> dict[str, np.ndarray]:
        """Wall-clock wait for tf: with /use_sim_time the clock may not run yet (a sim in lockstep
        waits for this node), so no tf2 call that sleeps in ROS time is used."""
        import rospy

        try:
            import tf2_ros
        except ImportError:
            raise SetupError("python3-tf2-ros is not installed (make setup), or set ~extrinsics: config") from None
        buf = tf2_ros.Buffer()
        listener = tf2_ros.TransformListener(buf)
        deadline = time.monotonic() + max(timeout_s, 0.0)
        out: dict[str, np.ndarray] = {}
        try:
            while True:
                for c in children:
                    if c in out:
                        continue
                    try:
                        out[c] = transform_matrix(buf.lookup_transform(base, c, rospy.Time(0)))
                    except (tf2_ros.LookupException, tf2_ros.ConnectivityException, tf2_ros.ExtrapolationException):
                        pass
                if len(out) == len(children):
                    return out
                if time.monotonic() > deadline or rospy.is_shutdown():
                    missing = ", ".join(f"{base} -> {c}" for c in children if c not in out)
                    raise SetupError(f"no extrinsics on /tf_static within {timeout_s:g} s: {missing}")
                time.sleep(0.05)
        finally:
            listener.unregister()

    def _subscribe(self) -> None:
        import rospy
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud, PointCloud2
        from std_msgs.msg import Header

        p = self.p
        if p.use_wheel_odometry or p.tf_mode == "route_to_odom":
            rospy.Subscriber(p.odom_topic, Odometry, self._on_odom, queue_size=200, tcp_nodelay=True)
        msg_type = PointCloud if p.radar_form == "pcl" else PointCloud2
        # the radar first, then the ack topic: the sim's lockstep contract
        rospy.Subscriber(p.radar_topic, msg_type, self._on_radar, queue_size=1, buff_size=1 << 24,
                         tcp_nodelay=True)
        if p.lockstep_ack:
            self._ack_pub = rospy.Publisher(p.ack_topic, Header, queue_size=10, tcp_nodelay=True)
        # reset=True: a timer on a ROS time that jumps back (rosbag play --loop) sleeps on instead of
        # dying with ROSTimeMovedBackwardsException, which would end the stale check for good
        self._stale_timer = rospy.Timer(rospy.Duration(1.0 / p.stale_check_hz), self._on_timer, reset=True)
        self._publish_status(self._status("ready", f"waiting for radar frames on {p.radar_topic}",
                                          nodes=len(self.pipeline.targets), target_node=self.pipeline.target))

    def _fail(self, msg: str) -> None:
        import rospy

        self._failed = msg
        rospy.logerr("ltr2 repeat: %s", msg)
        self.recording.close()
        self._publish_status(self._status("failed", msg))
        threading.Thread(target=self._idle_loop, name="ltr2-repeat-idle", daemon=True).start()

    def _idle_loop(self) -> None:
        """After a failed start: zero /cmd_vel (and the status) at a low wall-clock rate."""
        import rospy

        period = 1.0 / max(self.p.idle_rate_hz, 0.1)
        while not rospy.is_shutdown():
            self._cmd_pub.publish(twist_msg())
            self._publish_status(self._status("failed", self._failed))
            time.sleep(period)

    # -- callbacks ---------------------------------------------------------------------

    def _on_odom(self, msg: Any) -> None:
        T = transform_matrix(_PoseAsTransform(msg.pose.pose))
        self._odom.add(msg.header.stamp.to_sec(), T)

    def _decode(self, msg: Any) -> Any:
        """The radar message as a RadarFrame; the points it drops are counted in the pipeline's
        ``dropped_points``. Raises ``FrameError`` (``StampError`` for a stamp that is no time)."""
        from ltr2_cmr.adapters import radar_from_pointcloud, radar_from_pointcloud2
        from ltr2_core.sensors import load_sensor_config

        if not hasattr(self, "_radar_cfg"):
            self._radar_cfg = load_sensor_config().radar
        counts = self.pipeline.dropped_points
        if self.p.radar_form == "pcl":
            return radar_from_pointcloud(msg, self._radar_cfg, topic=self.p.radar_topic, counts=counts)
        return radar_from_pointcloud2(msg, self._radar_cfg, topic=self.p.radar_topic, counts=counts)

    def _wheel(self, stamp: float) -> tuple[tuple[np.ndarray, None] | None, np.ndarray | None]:
        """The wheel motion since the last processed frame (None: none), and the odometry pose at
        ``stamp``, which becomes the last one only when the frame is processed (not rejected)."""
        if not self.p.use_wheel_odometry:
            return None, None
        T_now = self._odom.at(stamp)
        prev = self._last_odom_T
        if T_now is None or prev is None:
            return None, T_now
        from ltr2_core.se3 import invert

        return (invert(prev) @ T_now, None), T_now  # the pipeline's repeat.wheel_noise model, as ltr2 repeat

    def _on_radar(self, msg: Any) -> None:
        import rospy

        from ltr2_core.frames import FrameError

        t_in = time.perf_counter()
        with self._lock:
            pl = self.pipeline
            if pl is None:
                return
            now = rospy.get_time()  # ROS time: the bag's or the simulator's clock with /use_sim_time
            resets = pl.resets
            res = frame = None
            try:
                frame = self._decode(msg)
            except FrameError as exc:  # an input fault of this frame: rejected, counted, the repeat goes on
                res = pl.reject(str(getattr(exc, "reason", "bad_message")), _one_line(exc))
            if frame is not None and float(frame.stamp) == 0.0:
                res, frame = pl.reject("invalid_stamp", f"radar message on {self.p.radar_topic} has header "
                                       "stamp 0 (ROS's unset stamp)"), None
            if frame is not None:
                try:
                    wheel, T_odom = self._wheel(float(frame.stamp))
                    kw = {"wheel": wheel} if self._process_takes_wheel else {}
                    res = pl.process(frame, now=now, **kw)
                    if pl.resets != resets:  # this frame's clock had jumped back: it starts the new run
                        resets = pl.resets
                        self._after_reset()
                    if not res.rejected:
                        self._last_odom_T = T_odom
                except Exception as exc:  # noqa: BLE001 - a bug must stop the robot, not the node
                    self._faults += 1
                    self._fault = self._fault or " ".join(f"fault: {type(exc).__name__}: {exc}".split())
                    rospy.logerr("ltr2 repeat: exception while processing the frame at %.3f s: %s: %s; stopping",
                                 msg.header.stamp.to_sec(), type(exc).__name__, exc)
                    try:
                        pl.health.stop(self._fault, float(frame.stamp))
                    except Exception:  # noqa: BLE001
                        pass
            if pl.resets != resets:
                self._after_reset()
            self._frames += 1
            rejected = res is not None and bool(res.rejected)
            if rejected:
                self._log_rejected(res)
            else:  # a rejected frame is a dropped frame: no command (the stale check bounds a run of them)
                cmd = res.command if res is not None else None
                drive = cmd is not None and not self._fault
                self._cmd_pub.publish(twist_msg(cmd.v, cmd.omega) if drive else twist_msg())
            self._log_dropped()
            if self._ack_pub is not None and self._may_ack(msg, res, now):  # after its /cmd_vel (lockstep)
                from std_msgs.msg import Header

                self._ack_pub.publish(Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id))
            latency = (time.perf_counter() - t_in) * 1e3
            try:
                self._publish_frame(msg, res, latency)
            except Exception as exc:  # noqa: BLE001 - display problems never stop the loop
                rospy.logwarn_throttle(10.0, f"ltr2 repeat: publishing the frame's outputs failed: {exc}")
            if res is not None and not rejected:  # after the frame's outputs: recording is off the control path
                self.recording.frame(frame, res)
                if pl.finished:
                    self.recording.finish(self._run_summary("route end"))

    def _may_ack(self, msg: Any, res: Any, now: float) -> bool:
        """Whether the frame is acked for the simulator's lockstep. Acks are monotone there (a later
        stamp releases every earlier frame), so a rejected frame is acked only when its stamp lies
        in the past: one stamped ahead (a glitch) would release frames the node never saw."""
        if res is None or not res.rejected:
            return True
        if res.rejected in ("past_stamp", "out_of_order"):
            return True
        try:
            stamp = float(msg.header.stamp.to_sec())
        except Exception:  # noqa: BLE001 - no readable stamp: nothing to ack
            return False
        ref = now if now > 0.0 else (self.pipeline.last_stamp or 0.0)
        return math.isfinite(stamp) and 0.0 < stamp <= ref

    def _log_rejected(self, res: Any) -> None:
        import rospy

        self._last_rejected = {"reason": res.rejected, "message": res.message, "stamp": _finite(res.stamp, 4)}
        total = self.pipeline.rejected[res.rejected]
        line = self._reason_log.line(res.rejected, f"ltr2 repeat: rejected a radar frame ({res.rejected}, "
                                                   f"{total} in all): {res.message}; going on with the next")
        if line is not None:
            rospy.logwarn(line)

    def _log_dropped(self) -> None:
        """Points dropped from frames (non-finite power or time): logged per reason, throttled."""
        import rospy

        for reason, n in self.pipeline.dropped_points.items():
            if n != self._dropped_logged.get(reason, 0):
                line = self._reason_log.line(f"dropped:{reason}", f"ltr2 repeat: dropped radar points "
                                             f"({reason}): {n} in all")
                if line is not None:
                    self._dropped_logged[reason] = n
                    rospy.logwarn(line)

    def _after_reset(self) -> None:
        """The pipeline reset itself (a clock that jumped back): log it, restart the odometry pairing
        and record the next pass as a new run."""
        import rospy

        reason = self.pipeline.last_reset
        rospy.logwarn("ltr2 repeat: automatic reset (%d so far): %s; localizing again from the route's start",
                      self.pipeline.resets, reason)
        self._last_odom_T = None
        self._record_anew(reason)

    def _publish_frame(self, msg: Any, res: Any, latency_ms: float) -> None:
        from std_msgs.msg import Int32

        pl = self.pipeline
        common = {"nodes": len(pl.targets), "frames": self._frames, "latency_ms": latency_ms}
        if res is None:
            self._publish_status(self._status("fault", self._fault, target_node=pl.target, **common))
            return
        state, reason = node_state(res, pl.finished, self._fault)
        if res.rejected:  # the state as it was; the input counts say what came
            may_drive = bool(res.status.may_drive and not self._fault and not pl.finished)
            self._publish_status(self._status(state, reason, target_node=pl.target, may_drive=may_drive, **common))
            if self._log is not None:
                row = res.log_row()
                row.update({"node_latency_ms": round(latency_ms, 2), "node_state": state})
                self._log.write(json.dumps(row) + "\n")
            return
        may_drive = bool(res.status.may_drive and not self._fault and not pl.finished)
        self._publish_status(self._status(state, reason, result=res, target_node=res.target_node,
                                          may_drive=may_drive, **common))
        self._target_pub.publish(Int32(data=int(res.target_node)))
        if res.T_route_base is not None and pl.initialized:
            cov = None
            if self.p.publish_covariance and res.T_route_radar is not None:
                try:
                    cov = pose_covariance_ros(pl.graph.covariance(res.frame_index), res.T_route_radar, self._T_bs)
                except Exception:  # noqa: BLE001 - the window may not hold the frame (a restart)
                    cov = None
            self._pose_pub.publish(odometry_msg(res.T_route_base, msg.header.stamp, self.p.route_frame,
                                                self.p.base_frame, cov, res.speed_mps))
            if self._tf_pub is not None:
                T_ob = self._odom.at(msg.header.stamp.to_sec()) if self.p.tf_mode == "route_to_odom" else None
                tfm = tf_message(self.p.tf_mode, res.T_route_base, msg.header.stamp, self.p.route_frame,
                                 self.p.base_frame, self.p.odom_frame, T_ob)
                if tfm is not None:
                    self._tf_pub.publish(tfm)
        if self._log is not None:
            row = res.log_row()
            row.update({"node_latency_ms": round(latency_ms, 2), "node_state": state})
            self._log.write(json.dumps(row) + "\n")

    def _on_timer(self, event: Any) -> None:
        """Stale radar: the pipeline stops the robot; publish the zero command and the status."""
        import rospy

        now = rospy.get_time()
        if now <= 0.0:  # /use_sim_time and no /clock yet
            return
        with self._lock:
            if self.pipeline is None:
                return
            resets = self.pipeline.resets
            status = self.pipeline.check_stale(now)
            if self.pipeline.resets != resets:  # ROS time jumped back: the pipeline reset itself
                self._after_reset()
                self._cmd_pub.publish(twist_msg())
                self._publish_status(self._status(str(status.state), status.reason, target_node=self.pipeline.target,
                                                  nodes=len(self.pipeline.targets), frames=self._frames))
            elif status.state == "stopped" and ("stale" in status.reason or "clock" in status.reason):
                self._cmd_pub.publish(twist_msg())
                self._publish_status(self._status("stopped", status.reason, target_node=self.pipeline.target,
                                                  nodes=len(self.pipeline.targets), frames=self._frames))

    def _publish_status(self, d: dict[str, Any]) -> None:
        from std_msgs.msg import String

        self._status_pub.publish(String(data=json.dumps(d)))

    def shutdown(self) -> None:
        """Zero ``/cmd_vel``, close the frame log, finish the recorded run, close the pipeline."""
        import rospy

        try:
            self._cmd_pub.publish(twist_msg())
        except Exception:  # noqa: BLE001 - shutting down
            pass
        if self._log is not None:
            self._log.close()
            self._log = None
        # a frame in progress finishes first (the recorder is not thread-safe); a stuck one
        # leaves the run incomplete, its committed frames readable
        if self._lock.acquire(timeout=5.0):
            try:
                self.recording.finish(self._run_summary("shutdown"))
            finally:
                self._lock.release()
        elif self.recording.active:
            rospy.logwarn("ltr2 repeat: a frame is still being processed; run %s is left incomplete",
                          self.recording.run_id)
        if self.pipeline is not None:
            self.pipeline.close()


@dataclass
class _PoseAsTransform:
    """A geometry_msgs/Pose seen as a Transform (for :func:`transform_matrix`)."""

    pose: Any

    @property
    def transform(self) -> Any:
        return self

    @property
    def translation(self) -> Any:
        return self.pose.position

    @property
    def rotation(self) -> Any:
        return self.pose.orientation


def main() -> None:
    """Entry point of ``rosrun ltr2_ros repeat_node``."""
    import rospy

    rospy.init_node("repeat")
    try:
        params = RepeatNodeParams.from_ros()
    except ValueError as exc:
        rospy.logfatal("ltr2 repeat: %s", exc)
        raise SystemExit(2) from None
    if params.torch_threads > 0:
        try:
            import torch

            torch.set_num_threads(params.torch_threads)
        except ImportError:
            pass
    node = RepeatNode(params)
    rospy.on_shutdown(node.shutdown)
    node.start()
    rospy.spin()
