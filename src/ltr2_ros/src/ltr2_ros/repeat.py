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

No rospy here: numpy in, numpy out.
"""

from __future__ import annotations

import gc
import logging
import math
import multiprocessing
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, field_validator

from ltr2_cmr.degeneracy import Degeneracy, DegeneracyConfig, analyse_scan, registration_covariance, remap_translation
from ltr2_cmr.doppler import DopplerConfig
from ltr2_cmr.frames import LidarFrame, RadarFrame
from ltr2_cmr.registration.base import pose_delta
from ltr2_core.se3 import invert, yaw_of
from ltr2_gtsam.noise import covariance_from_sigmas
from ltr2_gtsam.repeat_graph import RepeatGraph, RepeatGraphConfig
from ltr2_ros.health import HealthConfig, HealthMonitor, HealthState, HealthStatus
from ltr2_ros.tracking import Command, PurePursuit, TeachPath, TrackingConfig

__all__ = ["RepeatConfig", "RepeatError", "RepeatPipeline", "FrameResult", "prior_same_node", "prior_after_switch",
           "load_repeat_config", "RouteTargets"]


class RepeatError(RuntimeError):
    """The repeat cannot start (route of another sensor setup, missing checkpoint...)."""


class PlaceRecognitionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    node_stride: int = Field(1, ge=1)  #: test every k-th node (1: all, as the paper)
    #: first localization: try nodes 0..N first (None: the whole route at once)
    start_window: int | None = Field(8, ge=1)
    #: in the start window, the first node scoring within this of the best wins: in a corridor
    #: every node scores alike and the best score put the start 8 m down the route
    start_score_margin: float = Field(0.1, ge=0.0)
    local_behind: int = Field(2, ge=0)  #: local relocalization tries these nodes behind the target ...
    local_ahead: int = Field(3, ge=0)  #: ... and these ahead, from the dead-reckoned pose
    max_local_correction_m: float = Field(1.0, gt=0.0)  #: a local relocalization may move the estimate this far
    #: ... and turn it this far (a 40 deg "fix" drove off the path)
    max_local_correction_deg: float = Field(10.0, gt=0.0)
    #: successive local relocalizations together may move the estimate this far (and turn it
    #: this far) until the robot has tracked ``relocalization_memory_m`` again: in parked-cars
    #: five relocalizations around one node, each inside the 1 m above, walked the estimate
    #: 6.5 m down the track and the robot off the path
    relocalization_budget_m: float = Field(1.0, ge=0.0)
    relocalization_budget_deg: float = Field(10.0, ge=0.0)
    relocalization_memory_m: float = Field(5.0, ge=0.0)
    #: after this many failed local attempts in a row (the robot stands still, so neither its
    #: dead reckoning nor its tracked distance grows) the budget is whole again; a search from
    #: the "robot at the node" prior instead put smoke's estimate 9.7 m off (measured)
    local_attempts_before_reset: int = Field(28, ge=1)
    max_dead_reckoning_m: float = Field(10.0, gt=0.0)  #: beyond this since the last fix: global place recognition
    min_score: float = Field(0.3, ge=0.0, le=1.0)  #: a candidate needs at least this registration score
    max_offset_m: float = Field(3.0, gt=0.0)  #: and to land within this distance of the node


#: sigmas of the axes a terrain prior leaves free (information ~1e-6 of a metre / radian)
_FREE_T_M = 1.0e3
_FREE_ROT_RAD = 1.0e3


class TerrainPriorConfig(BaseModel):
    """The ground as a measurement in the repeat graph (beyond the paper; 3-D routes only).

    With ``teach_attitude`` on a 3-D route, every frame gets a partial prior from the teach
    track where it is: tight in the base's roll, pitch and height above the ground, free in
    x, y and yaw. The radar barely observes the first three (a few degrees of elevation
    resolution), and the small CMR is confidently wrong in them on ramps: on ``slopes`` seed
    101 its pitch drifted 7 deg from the truth while the prediction held the terrain's.
    Registrations keep their six axes: taking only their yaw, x and y, or loosening their
    roll, pitch and z, were both measured worse (a corridor's along-track estimate walked
    1.25-1.40 m away, and ``slopes`` seed 101 failed at 9.6 m; docs/measured.md).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    sigma_roll_pitch_deg: float = Field(0.5, gt=0.0)  #: the teach track's tilt error plus a cross slope's
    sigma_z_m: float = Field(0.05, gt=0.0)


class WheelNoiseConfig(BaseModel):
    """Wheel odometry noise per radar frame, for its between factor (beyond the paper).

    ``fixed``: ``fixed_sigmas`` whatever the motion. ``motion``: from the frame's own motion,
    as a skid-steer base errs: its heading error grows with the angle it turned (slip; the
    simulator's Scout turns 4 % +- 2 % less than its wheels say) and slowly with the distance
    (unequal wheels, bumps), its distance error with the distance. On a straight the fixed
    0.005 rad a frame is ~8x the motion model's, so the registrations alone steer the heading
    frame to frame. Used when a caller passes the wheel motion without a covariance
    (``process(wheel=(T, None))``): the node and ``ltr2 repeat`` do; a caller that knows better
    (an odometry message's covariance) passes its own.

    ``motion`` (with the graph's wheel floors at 0.01 deg / 0.001 m) was measured against
    ``fixed`` on the 3-D routes: ``riverbank`` seed 100, which failed 0.3 m before its end
    after its registrations drifted 8 deg in heading over the last 15 m, succeeds with it;
    on seed 101 ``slopes`` was lost at 6.5 m (a start that is marginal with either), and
    ``campus-long`` (ATE 0.079 -> 0.090 m), ``corridor`` (localization error 0.22 -> 0.68 m)
    and ``riverbank`` (0.230 -> 0.253 m) were worse. So ``fixed`` stays the default (docs/measured.md,
    Closed-loop repeat).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["fixed", "motion"] = "fixed"
    #: roll pitch yaw (rad), x y z (m) per frame; roll, pitch and z are also ``motion``'s
    fixed_sigmas: tuple[PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat] = (
        0.02, 0.02, 0.005, 0.01, 0.01, 0.02)
    yaw_per_turned: float = Field(0.08, ge=0.0)  #: 1-sigma yaw error per radian turned
    yaw_deg_per_m: float = Field(0.2, ge=0.0)  #: 1-sigma yaw error per metre driven
    #: 1-sigma x and y error per metre driven: the 1 % slip the repeat does not calibrate, skids
    translation_per_m: float = Field(0.1, ge=0.0)
    floor_deg: float = Field(0.02, gt=0.0)  #: per frame, at rest too
    floor_m: float = Field(0.002, gt=0.0)

    def covariance(self, T_prev_now: np.ndarray) -> np.ndarray:
        """Covariance (GTSAM order: roll pitch yaw x y z) of one frame's wheel motion ``T_prev_now``."""
        sig = np.array(self.fixed_sigmas, dtype=float)
        if self.mode == "motion":
            dist = float(np.linalg.norm(T_prev_now[:2, 3]))
            turned = abs(math.atan2(T_prev_now[1, 0], T_prev_now[0, 0]))
            sig[2] = math.radians(self.floor_deg + self.yaw_deg_per_m * dist) + self.yaw_per_turned * turned
            sig[3] = sig[4] = self.floor_m + self.translation_per_m * dist
        return np.diag(sig**2)


class RepeatConfig(BaseModel):
    """``repeat`` section of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    method: str = "cmr"  #: registration method (cmr, cmr-gicp, cmr-no-intensity, icp, gicp, ndt, adpgicp, ...)
    checkpoint: str | None = None  #: CMR checkpoint (default: the method's shipped one, ltr2_cmr.registration)
    switch_delta_m: float = Field(0.12, ge=0.0)  #: δ (paper Tab. param), between base poses
    switch_when_behind: bool = True  #: also switch once the node lies behind the robot
    max_switch_per_frame: int = Field(2, ge=1)  #: nodes the target may advance per radar frame
    #: a target node whose scan gives the method no target (no LiDAR point in the radar's field of
    #: view: a ramp's crest) is stood in for by the first usable node up to this many ahead, then
    #: the one behind; 0: register against the target only
    stand_in_nodes: int = Field(2, ge=0)
    radar_rate_hz: float = Field(14.0, gt=0.0)  #: nominal; the motion uses the measured frame interval
    min_radar_points: int = Field(20, ge=1)  #: fewer finite points: no registration, no Doppler
    #: a frame with fewer points, all of them finite (a sparse scene: a ramp's crest pitches the
    #: radar at the sky), is dead-reckoned on the wheel odometry at degraded speed for at most
    #: this far in a row (beyond the paper; 0: such frames count as failures). Without wheel
    #: odometry, or with non-finite points (a faulty sensor), they count as failures as before.
    blind_dead_reckoning_m: float = Field(2.0, ge=0.0)
    max_frame_gap_s: float = Field(0.5, gt=0.0)  #: a longer gap: the motion prior is not trusted (loose between)
    doppler_yaw_sigma_floor_deg: float = Field(1.5, gt=0.0)  #: per frame, the Doppler yaw-rate's floor (see _motion)
    #: per frame, roll and pitch change in the Doppler motion (not observed by the Doppler): the
    #: registrations carry them. Ramps pitch the robot by ~1 deg a frame at 1.2 m/s.
    doppler_roll_pitch_sigma_deg: float = Field(0.115, gt=0.0)
    #: beyond the paper: the motion prediction takes roll, pitch and height from the teach
    #: track where the robot is (``ltr2_cmr.lidar_attitude.TeachAttitude``), on a route whose
    #: track has them (not a planar one); the Doppler does not measure them and ramps change them
    teach_attitude: bool = True
    terrain_prior: TerrainPriorConfig = Field(default_factory=TerrainPriorConfig)
    wheel_noise: WheelNoiseConfig = Field(default_factory=WheelNoiseConfig)
    #: a registration farther than this from the motion prediction is rejected
    max_correction_m: float = Field(0.6, gt=0.0)
    max_correction_deg: float = Field(8.0, gt=0.0)
    #: the tracking prediction's position error per axis, handed to the registration (its yaw
    #: search's fine stage weighs the start against the scan with it, ``Registration.register``);
    #: place recognition and relocalisation, whose priors are metres off, leave the search's own
    #: ``fine_prior_sigma_m``. Smoke closed loop: docs/cmr_trials.md (yaw search settings)
    tracking_prior_sigma_m: float = Field(0.05, gt=0.0)
    #: register only the points the Doppler consensus calls static (its outliers are moving
    #: people and cars, and ghosts). Off: with the shipped network, trained on whole frames, it
    #: made `pedestrians` fail at 41 m instead of succeeding (measured before the wheel gate; docs/repeat.md)
    drop_moving_points: bool = False
    #: gate the Doppler RANSAC by the velocity the wheel odometry implies (``prior_gate_mps`` of
    #: the Doppler config): people walking beside the robot in a sparse scene outnumber the
    #: static points and inlier count alone picks them (riverbank: 1.2-2.1 m/s fitted at 0.2-1.1 m/s)
    doppler_wheel_gate: bool = True
    target_cache_nodes: int = Field(12, ge=1)  #: prepared node targets kept (LRU); CMR features are ~MB each
    prefetch_nodes: int = Field(2, ge=0)  #: prepare the next nodes ahead of the switch
    prefetch_background: bool = True  #: prepare upcoming nodes in the background, outside the frames' latency
    #: where: "process" for methods whose preparation holds the GIL (the CMR's LiDAR branch: on a
    #: thread it made the frame's own registration 2.5x slower, measured), a thread for the rest
    prefetch_worker: Literal["process", "thread"] = "process"
    #: once the first frame is localized, collect and freeze every object alive (``gc.freeze``):
    #: the collector then never rescans the start-up's ~300 k objects (torch, the route, the
    #: simulator). Without it a full collection took 35-120 ms, inside whichever frame ran it (measured).
    freeze_gc_at_start: bool = True
    place_recognition: PlaceRecognitionConfig = Field(default_factory=PlaceRecognitionConfig)
    #: along a direction a node's scan does not constrain (corridors), registrations keep the
    #: prior's translation and count as no information (``ltr2_cmr.degeneracy``)
    degeneracy: DegeneracyConfig = Field(default_factory=DegeneracyConfig)
    graph: RepeatGraphConfig = Field(default_factory=RepeatGraphConfig)
    health: HealthConfig = Field(default_factory=HealthConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @field_validator("method")
    @classmethod
    def _check_method(cls, v: str) -> str:
        from ltr2_cmr.registration import ALL_METHODS

        if v not in ALL_METHODS:
            raise ValueError(f"unknown registration method {v!r} (known: {', '.join(ALL_METHODS)})")
        return v


def load_repeat_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> RepeatConfig:
    from ltr2_core.config import apply_overrides, read_section

    # overrides apply to the full tree (defaults included): a key the YAML leaves out is settable too
    tree = RepeatConfig(**read_section(path, "repeat")).model_dump()
    apply_overrides(tree, overrides, prefix="repeat")
    return RepeatConfig(**tree)


# ----------------------------------------------------------------------------- priors


def prior_same_node(T_ln_rm: np.ndarray, T_rm_rnext: np.ndarray) -> np.ndarray:
    """Paper eq. 12: ``T'_ln_r(m+1) = T_ln_rm D⁻¹`` with ``D⁻¹ = T_rm_r(m+1)`` (the frame motion)."""
    return T_ln_rm @ T_rm_rnext


def prior_after_switch(T_ln_lnext: np.ndarray, T_ln_rm: np.ndarray, T_rm_rnext: np.ndarray) -> np.ndarray:
    """Paper eq. 9: ``T'_l(n+1)_r(m+1) = T_l(n+1)_ln T_ln_rm D⁻¹``; ``T_ln_lnext`` is the teach edge."""
    return invert(T_ln_lnext) @ T_ln_rm @ T_rm_rnext


# ----------------------------------------------------------------------------- route targets


_LOG = logging.getLogger(__name__)
_WORKER: dict[str, Any] = {}  # the prefetch process's own RouteTargets


def freeze_startup_objects() -> int:
    """Collect, then move every object alive to the collector's permanent generation.

    Python's full (generation-2) collections walk every tracked object; with torch, a route
    and a simulator loaded that is ~300 k objects and 35-120 ms, spent inside whichever radar
    frame triggers it. Frozen objects are still freed by reference counting; only a cycle
    among them is never collected, so freeze once, when start-up is over. Returns the number
    frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _worker_init(route_path: str, method: Any, node_frames: dict[int, LidarFrame] | None,
                 degeneracy: DegeneracyConfig | None) -> None:
    """Prefetch process: open the route and keep the method (one CPU thread and a lower priority:
    it runs beside the frames, which must not wait for it)."""
    import os

    import torch

    torch.set_num_threads(1)
    try:
        os.nice(5)
    except OSError:  # not permitted here: run at the normal priority
        pass
    _exit_with_parent(os.getppid())
    from ltr2_gtsam.route_db import Route

    _WORKER["targets"] = RouteTargets(Route.open(route_path, require_complete=True), method,
                                      node_frames=node_frames, degeneracy=degeneracy)


class _Prefetched(NamedTuple):
    """What the prefetch process sends back for one node."""

    target: Any
    degeneracy: Degeneracy | None
    prepare_ms: float


def _exit_with_parent(parent: int, period_s: float = 1.0) -> threading.Thread:
    """End this process once ``parent`` is gone. A repeat killed without its shutdown (SIGKILL,
    a crash) otherwise leaves the idle prefetch process behind, holding the route's memory
    (seen: one stayed 25 min after its run was killed with SIGTERM)."""
    import os

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(0)

    th = threading.Thread(target=watch, name="ltr2-prefetch-parent-watch", daemon=True)
    th.start()
    return th


def _worker_ready() -> int:
    """The prefetch process's first job: it exists and has run its initializer."""
    import os

    return os.getpid()


def _worker_prepare(n: int) -> _Prefetched:
    targets: RouteTargets = _WORKER["targets"]
    tgt = targets._prepare(n)
    return _Prefetched(tgt, targets.degeneracy(n), targets.prepare_ms[-1])


class RouteTargets:
    """Teach nodes of a route and their prepared registration targets (LRU cache).

    ``target(n)`` decodes node n's compact scan and runs ``method.prepare_target`` (for the
    CMR: the LiDAR branch of the network), once per node while it stays in the cache.
    ``prefetch(n)`` prepares a node ahead of need: on a background thread when
    ``background`` (a switch frame then finds its target ready instead of paying ~30 ms for
    the LiDAR branch inside the frame's latency), else at once. ``worker="process"`` prepares in
    a separate process for a method that says its preparation holds the GIL
    (``prefetch_in_process``, the CMR): a thread then slows the frame's own registration; a
    target the process has not finished when it is needed is prepared at once instead of
    waited for. If the process cannot be used (a method or target that does not pickle, a
    crash) the thread takes over, with a warning. With a ``degeneracy`` config
    each prepared node also gets its scan's degeneracy (``degeneracy(n)``), kept for the whole
    route (a few numbers a node).
    """

    def __init__(self, route: Any, method: Any, cache_nodes: int = 12,
                 node_frames: dict[int, LidarFrame] | None = None, background: bool = False,
                 degeneracy: DegeneracyConfig | None = None, worker: str = "thread") -> None:
        self.route = route
        self.method = method
        self.T_route_l = np.asarray(route.poses)
        self.node_ids = np.asarray(route.node_ids)
        self.edges = np.einsum("nij,njk->nik", np.linalg.inv(self.T_route_l[:-1]), self.T_route_l[1:])
        self.cache_nodes = max(int(cache_nodes), 2)
        self._cache: OrderedDict[int, Any] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()  # guards _cache and _pending
        self._read_lock = threading.Lock()  # one route reader at a time
        self._node_frames = node_frames  #: override (radar-teach baselines): frames by node index
        self.prepare_ms: list[float] = []
        self.degeneracy_cfg = degeneracy if degeneracy is not None and degeneracy.enabled else None
        self._degeneracy: dict[int, Degeneracy] = {}
        self._executor: ThreadPoolExecutor | ProcessPoolExecutor | None = None
        self.worker = "inline"
        self._ready: Future | None = None  #: the prefetch process's start-up job
        if background:
            route_path = getattr(route, "path", None)
            if worker == "process" and getattr(method, "prefetch_in_process", False) and route_path is not None:
                self._executor = ProcessPoolExecutor(
                    1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                    initargs=(str(route_path), method, node_frames, self.degeneracy_cfg))
                self.worker = "process"
                # Start the process now, not at the first prefetch: a pool spawns on its first
                # job, and the spawn writes the method (the network) down a pipe that the child
                # reads only once it has imported torch. At the first target switch that held
                # one frame's command for 1.1-2.3 s (docs/measured.md, latency).
                try:
                    self._ready = self._executor.submit(_worker_ready)
                except (BrokenProcessPool, OSError, RuntimeError) as exc:  # the child died at its start
                    self._fall_back_to_thread(exc)
            else:
                self._executor = ThreadPoolExecutor(1, thread_name_prefix="ltr2-prefetch")
                self.worker = "thread"

    def __len__(self) -> int:
        return int(self.T_route_l.shape[0])

    def frame(self, n: int) -> LidarFrame:
        from ltr2_ros.teach import scan_to_frame

        if self._node_frames is not None:
            return self._node_frames[n]
        with self._read_lock:
            scan = self.route.scan(int(self.node_ids[n]))
        if scan is None:
            raise RepeatError(f"route node {n} has no stored scan")
        return scan_to_frame(scan, float(self.route.stamps[n]))

    def _prepare(self, n: int) -> Any:
        t0 = time.perf_counter()
        frame = self.frame(n)
        tgt = self.method.prepare_target(frame)
        if self.degeneracy_cfg is not None and n not in self._degeneracy:
            deg = analyse_scan(frame.points, self.degeneracy_cfg)
            with self._lock:
                self._degeneracy[n] = deg
        self.prepare_ms.append((time.perf_counter() - t0) * 1e3)
        return tgt

    def degeneracy(self, n: int) -> Degeneracy | None:
        """Node n's scan degeneracy (None when disabled or the node was never prepared)."""
        with self._lock:
            return self._degeneracy.get(int(n))

    def _store(self, n: int, tgt: Any) -> None:
        with self._lock:
            self._cache[n] = tgt
            self._cache.move_to_end(n)
            while len(self._cache) > self.cache_nodes:
                self._cache.popitem(last=False)

    def cached(self, n: int) -> bool:
        """Whether node n is prepared or being prepared."""
        with self._lock:
            return int(n) in self._cache or int(n) in self._pending

    def target(self, n: int) -> Any:
        """Node n's prepared target (waits for a prefetch in flight; prepares it otherwise)."""
        n = int(n)
        with self._lock:
            if n in self._cache:
                self._cache.move_to_end(n)
                return self._cache[n]
            fut = self._pending.pop(n, None)
        if fut is not None and (self.worker == "thread" or fut.done()):
            try:
                tgt = fut.result()
            except Exception as exc:  # noqa: BLE001 - the process failed: prepare here, use a thread from now on
                self._fall_back_to_thread(exc)
                tgt = self._prepare(n)
            if isinstance(tgt, _Prefetched):  # done, its callback not yet run: file it here
                self._file_degeneracy(n, tgt)
                tgt = tgt.target
        else:  # not prefetched, or the process is still on it: waiting could take a whole start-up
            tgt = self._prepare(n)
        self._store(n, tgt)
        return tgt

    def _fall_back_to_thread(self, exc: BaseException) -> None:
        if self.worker != "process":
            return
        _LOG.warning("node prefetch process failed (%s: %s); preparing on a thread from now on",
                     type(exc).__name__, exc)
        old, self._executor = self._executor, ThreadPoolExecutor(1, thread_name_prefix="ltr2-prefetch")
        self.worker = "thread"
        with self._lock:
            self._pending.clear()
        old.shutdown(wait=False, cancel_futures=True)

    def prefetch(self, n: int) -> bool:
        """Start preparing node n unless it is cached or pending; True when it started."""
        n = int(n)
        if not 0 <= n < len(self) or self.cached(n):
            return False
        if self._executor is None:
            self._store(n, self._prepare(n))
            return True

        if self.worker == "process":
            def collect(fut: Future) -> None:  # the executor's thread: file the process's result
                if fut.cancelled() or fut.exception() is not None:
                    return  # target() falls back when it meets the failed future
                out = fut.result()
                self._file_degeneracy(n, out)
                self._file_prefetched(n, fut, out.target)

            try:
                fut = self._executor.submit(_worker_prepare, n)
            except (BrokenProcessPool, RuntimeError) as exc:  # the process died, or its start-up failed
                self._fall_back_to_thread(exc)
                return self.prefetch(n)
            with self._lock:
                self._pending[n] = fut
            fut.add_done_callback(collect)
            return True

        def job() -> Any:
            tgt = self._prepare(n)
            self._file_prefetched(n, None, tgt)
            return tgt

        with self._lock:
            self._pending[n] = self._executor.submit(job)
        return True

    def _file_degeneracy(self, n: int, out: _Prefetched) -> None:
        with self._lock:
            if out.degeneracy is not None:
                self._degeneracy.setdefault(n, out.degeneracy)
            self.prepare_ms.append(out.prepare_ms)

    def _file_prefetched(self, n: int, fut: Future | None, tgt: Any) -> None:
        """Cache a prefetched target unless target() took node n meanwhile (it popped the pending
        entry; ``fut``: only if the pending entry is still this future)."""
        with self._lock:
            if n not in self._pending or (fut is not None and self._pending[n] is not fut):
                return
            del self._pending[n]
            self._cache[n] = tgt
            while len(self._cache) > self.cache_nodes:
                self._cache.popitem(last=False)

    def close(self) -> None:
        """Stop the prefetch thread (pending preparations finish first)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)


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
        self.target = 0
        self.m = -1
        self.initialized = False
        self.last_stamp: float | None = None
        self.last_T_route_s: np.ndarray | None = None
        self.last_T_ln_s: np.ndarray | None = None
        self.last_motion: np.ndarray | None = None
        self.switched_last = False
        self.dead_reckoning_m = 0.0
        #: dead-reckoned since an accepted registration observed its node's weak direction (health bound)
        self.weak_axis_m = 0.0
        self.blind_m = 0.0  #: dead-reckoned in a row over frames too sparse to register
        #: (m, deg) the local relocalizations have moved the estimate since it last tracked well
        self.relocalization_used: tuple[float, float] = (0.0, 0.0)
        self._tracked_since_relocalization_m = 0.0
        self._local_failures = 0  #: failed local relocalizations in a row
        self.finished = False
        self.latencies_ms: list[float] = []
        #: frames rejected unprocessed, by reason (``ltr2_ros.health.REJECT_REASONS``, and the
        #: reasons a caller adds through :meth:`reject`, e.g. a message that cannot be decoded)
        self.rejected: Counter[str] = Counter()
        #: points dropped from frames that were processed, by reason (``nonfinite_points``: x y z
        #: or Doppler; ``nonfinite_power``; the driver adapter adds its own here when given it)
        self.dropped_points: Counter[str] = Counter()
        self.last_run: dict[str, Any] | None = None  #: how far the run before the last automatic reset got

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
        self.last_run = {"finished": bool(self.finished), "target_node": int(self.target),
                         "localized": bool(self.initialized)}
        self.graph = RepeatGraph(self.cfg.graph)
        self.target = 0
        self.initialized = False
        self.finished = False
        self.last_stamp = None
        self.last_T_route_s = None
        self.last_T_ln_s = None
        self.last_motion = None
        self.switched_last = False
        self.dead_reckoning_m = 0.0
        self.weak_axis_m = 0.0
        self.blind_m = 0.0
        self.relocalization_used = (0.0, 0.0)
        self._tracked_since_relocalization_m = 0.0
        self._local_failures = 0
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
        T_rs = self.last_T_route_s
        return FrameResult(float("nan") if stamp is None else float(stamp), -1, self.health.status(stamp), None,
                           None if T_rs is None else T_rs @ invert(self.T_bs), T_rs, self.target,
                           message=detail or reason, weak_axis_m=self.weak_axis_m, rejected=reason)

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
        max_m = min(pr.max_local_correction_m, pr.relocalization_budget_m - self.relocalization_used[0])
        max_deg = min(pr.max_local_correction_deg, pr.relocalization_budget_deg - self.relocalization_used[1])
        best = None
        for n in range(max(0, self.target - pr.local_behind), min(K, self.target + pr.local_ahead + 1)):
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
        self.relocalization_used = (self.relocalization_used[0] + corr, self.relocalization_used[1] + corr_deg)
        self._tracked_since_relocalization_m = 0.0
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
        and the state unchanged (:meth:`reject`).
        """
        t_in = time.perf_counter()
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
        times: dict[str, float] = {}
        moving = 0  # Doppler outliers in this frame (counted once the Doppler has run)
        points = 0  # finite points (counted once the frame is cleaned)
        self.m += 1
        m = self.m

        def done(status: HealthStatus, command: Command | None, **kw: Any) -> FrameResult:
            times["total"] = (time.perf_counter() - t_in) * 1e3
            if command is not None:
                self.latencies_ms.append(times["total"])
            T_rs = self.last_T_route_s
            return FrameResult(stamp, m, status, command, None if T_rs is None else T_rs @ invert(self.T_bs), T_rs,
                               self.target, times_ms=times, moving_points=moving, radar_points=points,
                               weak_axis_m=self.weak_axis_m, reset=verdict.reset, **kw)

        dt = None if self.last_stamp is None else stamp - self.last_stamp
        n_raw = len(frame)
        frame = self._clean(frame)
        points = len(frame)
        if len(frame) < self.cfg.min_radar_points:
            self.last_stamp = stamp
            message = f"only {len(frame)} finite points"
            if len(frame) == n_raw and self._may_dead_reckon_blind(wheel, dt):
                return self._blind_frame(m, stamp, dt, wheel, message, done)
            status = self.health.update_frame(stamp, False, None, distance_since_last_accept_m=self.dead_reckoning_m,
                                              weak_axis_distance_m=self.weak_axis_m)
            return done(status, self._command(status, dt), message=message)
        self.blind_m = 0.0

        t0 = time.perf_counter()
        if motion is None:
            v_wheel = self._wheel_radar_velocity(wheel, dt) if self.cfg.doppler_wheel_gate else None
            D, D_cov, ego = self._motion(frame, dt, v_wheel)
        else:
            D, D_cov = motion
            ego = _ExternalMotion(D, dt)
        frame, moving = self._static_points(frame, ego)
        times["doppler"] = (time.perf_counter() - t0) * 1e3
        self.last_stamp = stamp

        # first frame / relocalization: place recognition
        if not self.initialized or self.health.status().request_relocalization:
            t0 = time.perf_counter()
            pr = self.cfg.place_recognition
            if self.initialized and self.dead_reckoning_m <= pr.max_dead_reckoning_m:
                # lost a moment ago: the dead-reckoned estimate is still the best prior
                motion = D if D is not None else np.eye(4)
                self.last_T_route_s = self._on_terrain(self.last_T_route_s @ motion)
                step = float(np.linalg.norm(motion[:3, 3]))
                self.dead_reckoning_m += step
                self._advance_weak_axis(None, step)
                if self._local_failures >= pr.local_attempts_before_reset:
                    self.relocalization_used = (0.0, 0.0)
                    self._local_failures = 0
                found = self.relocalize_local(frame, self.last_T_route_s)
                self._local_failures = 0 if found is not None else self._local_failures + 1
            else:
                found = None
                if not self.initialized and pr.start_window is not None:
                    # a repeat starts where the teach started (the operator puts the robot there):
                    # the first nodes first, the whole route only if none of them registers
                    found = self.place_recognition(frame, 0, window=pr.start_window, prefer_first=True)
                if found is None:
                    found = self.place_recognition(frame, None)
                if found is not None:  # a fresh start: the local budget is whole again
                    self.relocalization_used = (0.0, 0.0)
            times["place_recognition"] = (time.perf_counter() - t0) * 1e3
            if found is None:
                self.health.relocalized(False, stamp)
                status = self.health.update_frame(stamp, False, None,
                                                  distance_since_last_accept_m=self.dead_reckoning_m,
                                                  weak_axis_distance_m=self.weak_axis_m)
                return done(status, self.controller.stop("not localized"), message="place recognition failed",
                            doppler_status=ego.status)
            n, res = found
            self.target = n
            if not self.initialized:
                self.controller.reset(self._path_hint(n))
            T_route_s = self.targets.T_route_l[n] @ res.T_l_r
            self.graph = RepeatGraph(self.cfg.graph)  # a fresh graph: the old estimates are not trusted
            self.m = m = 0
            self.graph.add_frame(0, stamp, None, None, self._registration_factor(n, res.T_l_r), T_route_s,
                                 terrain=self._terrain_prior(T_route_s))
            if not self.initialized and self.cfg.freeze_gc_at_start:
                freeze_startup_objects()  # the robot is still at its start: a good moment for a full collection
            self.initialized = True
            self.health.relocalized(True, stamp)
            self.dead_reckoning_m = 0.0
            self._advance_weak_axis(n, 0.0)
            self.last_T_route_s = T_route_s
            self.last_T_ln_s = res.T_l_r
            status = self.health.update_frame(stamp, True, res.score, 0.0, 0.0, None, 0.0,
                                              weak_axis_distance_m=self.weak_axis_m)
            self._switch()
            return done(status, self._command(status, dt), relocalized=True, registration_ok=True,
                        registration_score=res.score, doppler_status=ego.status, speed_mps=ego.speed)

        # prior (eq. 12 / eq. 9 through the graph's last estimate) and registration
        t0 = time.perf_counter()
        n = self._registration_node(self.target)
        times["prepare"] = (time.perf_counter() - t0) * 1e3
        if D is not None:
            motion = D
        elif wheel is not None:  # no Doppler motion (a gap, a failed fit): the wheels say how far
            motion = invert(self.T_bs) @ wheel[0] @ self.T_bs
        elif self.last_motion is not None and dt is not None and dt > 0:  # constant velocity over the gap
            steps = max(1, min(int(round(dt * self.cfg.radar_rate_hz)), 50))
            motion = np.linalg.matrix_power(self.last_motion, steps)
        else:
            motion = np.eye(4)
        T_route_pred = self._on_terrain(self.last_T_route_s @ motion)
        prior = invert(self.targets.T_route_l[n]) @ T_route_pred
        res = self._register(n, frame, prior, self.cfg.tracking_prior_sigma_m)
        times["registration"] = res.time_ms
        corr_m, corr_deg = pose_delta(prior, res.T_l_r)
        accepted = bool(res.success and corr_m <= self.cfg.max_correction_m and corr_deg <= self.cfg.max_correction_deg)

        t0 = time.perf_counter()
        reg = self._registration_factor(n, res.T_l_r) if accepted else None
        graph_message = ""
        wheel_s = None
        if wheel is not None:
            wheel_s = (invert(self.T_bs) @ wheel[0] @ self.T_bs, wheel[1])
        try:
            T_route_s = self.graph.add_frame(m, stamp, D, D_cov, reg, T_route_pred, wheel=wheel_s,
                                             terrain=self._terrain_prior(T_route_pred))
            chi2 = float(self.graph.registration_chi2(m)) if accepted else float("nan")
            if accepted and self.graph.is_registration_outlier(m):
                accepted = False
        except Exception as exc:  # noqa: BLE001 - a singular system: restart the graph, keep driving safely
            self.graph = RepeatGraph(self.cfg.graph)
            self.graph.add_frame(m, stamp, None, None, reg, T_route_pred)
            T_route_s, chi2 = T_route_pred, float("nan")
            times["graph_error"] = 1.0
            graph_message = f"repeat graph restarted: {type(exc).__name__}: {exc}"
        times["graph"] = (time.perf_counter() - t0) * 1e3
        if D is not None:
            self.last_motion = D
        step = float(np.linalg.norm(motion[:3, 3]))
        self.dead_reckoning_m = 0.0 if accepted else self.dead_reckoning_m + step
        self._advance_weak_axis(n if accepted else None, step)
        if accepted:
            self._tracked_since_relocalization_m += step
            if self._tracked_since_relocalization_m >= self.cfg.place_recognition.relocalization_memory_m:
                self.relocalization_used = (0.0, 0.0)
        self.last_T_route_s = T_route_s
        self.last_T_ln_s = invert(self.targets.T_route_l[n]) @ T_route_s
        sigma = None
        try:
            cov = self.graph.covariance(m)
            sigma = float(np.sqrt(max(cov[3, 3] + cov[4, 4], 0.0)))
        except Exception:  # noqa: BLE001 - marginals are a health input, not essential
            sigma = None
        status = self.health.update_frame(stamp, accepted, res.score, corr_m, math.radians(corr_deg), sigma,
                                          self.dead_reckoning_m, weak_axis_distance_m=self.weak_axis_m)
        switched = self._switch()
        t0 = time.perf_counter()
        cmd = self._command(status, dt)
        times["control"] = (time.perf_counter() - t0) * 1e3
        return done(status, cmd, switched=switched, registration_ok=accepted, registration_score=res.score,
                    correction_m=corr_m, correction_deg=corr_deg, chi2=chi2, doppler_status=ego.status,
                    speed_mps=ego.speed, message=graph_message or (res.message if not res.success else ""),
                    T_node_radar_prior=prior, T_node_radar_registered=res.T_l_r if res.success else None,
                    T_node_radar_start=res.T_start, registration_node=n,
                    T_node_radar_output=res.T_l_r if res.T_start is not None else None)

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
        self.weak_axis_m = 0.0 if observed else self.weak_axis_m + float(step)

    def _on_terrain(self, T_route_s: np.ndarray) -> np.ndarray:
        """A sensor pose with the teach track's roll, pitch and height where it is (``teach_attitude``)."""
        if self.attitude is None:
            return T_route_s
        return self.attitude.on_terrain(T_route_s @ invert(self.T_bs)) @ self.T_bs

    def _may_dead_reckon_blind(self, wheel: tuple[np.ndarray, Any] | None, dt: float | None) -> bool:
        return bool(self.initialized and wheel is not None and dt is not None and 0.0 < dt <= self.cfg.max_frame_gap_s
                    and not self.health.status().request_relocalization
                    and self.blind_m < self.cfg.blind_dead_reckoning_m)

    def _blind_frame(self, m: int, stamp: float, dt: float, wheel: tuple[np.ndarray, Any], message: str,
                     done: Callable[..., FrameResult]) -> FrameResult:
        """A frame too sparse to register (nor to fit a Doppler): the wheels carry the pose.

        The frame joins the graph with the wheel motion as its only measurement, so the next
        registration corrects what the wheels got wrong; the distance counts as dead reckoning
        (the health monitor's ``max_dead_reckoning_m`` still applies) and as blind distance.
        """
        motion = invert(self.T_bs) @ wheel[0] @ self.T_bs
        T_route_pred = self._on_terrain(self.last_T_route_s @ motion)
        try:
            T_route_s = self.graph.add_frame(m, stamp, None, None, None, T_route_pred, wheel=(motion, wheel[1]),
                                             terrain=self._terrain_prior(T_route_pred))
        except Exception:  # noqa: BLE001 - a singular system: restart the graph from the prediction
            self.graph = RepeatGraph(self.cfg.graph)
            self.graph.add_frame(m, stamp, None, None, None, T_route_pred)
            T_route_s = T_route_pred
        step = float(np.linalg.norm(motion[:3, 3]))
        self.blind_m += step
        self.dead_reckoning_m += step
        self._advance_weak_axis(None, step)
        self.last_T_route_s = T_route_s
        self.last_T_ln_s = invert(self.targets.T_route_l[self.target]) @ T_route_s
        reason = f"{message}, {self.blind_m:.2f} of {self.cfg.blind_dead_reckoning_m:.2f} m blind on the wheels"
        status = self.health.update_frame(stamp, False, None, distance_since_last_accept_m=self.dead_reckoning_m,
                                          blind=reason, weak_axis_distance_m=self.weak_axis_m)
        switched = self._switch()
        return done(status, self._command(status, dt), switched=switched, message=reason)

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
        """Advance the target node by the δ rule and the behind rule; prefetch ahead."""
        switched = False
        K = len(self.targets)
        steps = 0
        # at most max_switch_per_frame nodes a frame: a wrong heading estimate puts every node
        # "behind" the robot, and an unbounded loop would skip to the end of the route
        while self.target < K - 1 and self.last_T_route_s is not None and steps < self.cfg.max_switch_per_frame:
            T_ln_s = invert(self.targets.T_route_l[self.target]) @ self.last_T_route_s
            off = self._base_offset(T_ln_s)  # repeat base in the teach node's base frame
            close = float(np.linalg.norm(off[:2, 3])) < self.cfg.switch_delta_m
            behind = self.cfg.switch_when_behind and float(invert(off)[0, 3]) < 0.0  # node behind the robot
            if not (close or behind):
                break
            self.target += 1
            steps += 1
            switched = True
        self.switched_last = switched
        for k in range(1, self.cfg.prefetch_nodes + 1):  # keep the next targets warm
            # in the foreground, one node a frame (the latency of this frame pays for it)
            if self.targets.prefetch(self.target + k) and not self.cfg.prefetch_background:
                break
        return switched

    def _command(self, status: HealthStatus, dt: float | None) -> Command:
        if self.finished:
            return self.controller.stop("route end")
        if not status.may_drive or self.last_T_route_s is None:
            return self.controller.stop(status.reason or str(status.state))
        T_route_base = self.last_T_route_s @ invert(self.T_bs)
        cmd = self.controller.command(T_route_base, dt if dt and 0 < dt < 1.0 else 1.0 / self.cfg.radar_rate_hz)
        if cmd.finished:
            self.finished = True
            self.health.stop("route end", self.last_stamp)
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
