"""The teach pipeline: a teach bag in, a route database out (``ltr2 teach``, teach.launch).

1. Teach odometry over the LiDAR stream (kiss-icp) or from an odometry topic in the bag
   (``ltr2_cmr.odometry``): ``T_route_lidar`` for every LiDAR frame.
2. Node selection (``ltr2_gtsam.node_selection``): the paper's two stages (Alg. 1) with
   the registration method of the route (the CMR by default) or a fixed distance/yaw rule.
   Stage 1 registers the reference radar frame R_j to each LiDAR frame L_i from a prior
   (the odometry-derived truth moved by a seeded perturbation of the size of a repeat
   prior's error) and "fails" when the result is farther than the thresholds from that
   truth.
3. The teach graph in GTSAM (``ltr2_gtsam.teach_graph``): node poses, between factors from
   the odometry, optimised; exported to g2o on request.
4. The route database (``ltr2_gtsam.route_db``): nodes with their deskewed LiDAR frames as
   compact cylindrical images, edges, the full-rate odometry, and the metadata (sensors,
   extrinsics, parameters, the checkpoint hash used for selection). Written in
   transactions into a staging file beside ``out`` and renamed onto it when finalised, so
   an interrupted build leaves an earlier route intact and its own work readable (marked
   incomplete) at the staging path.

Pure Python: no rospy; the teach node and the CLI both call ``build_route``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ltr2_cmr.odometry import OdometryTrack, TeachOdometryConfig
from ltr2_core.frames import LidarFrame
from ltr2_core.se3 import from_xyz_yaw, invert
from ltr2_gtsam.node_selection import NodeSelectionConfig

__all__ = ["TeachConfig", "TeachError", "OdometryImplausible", "load_teach_config", "parse_selection",
           "build_route", "compact_scan", "scan_to_frame", "teach_odometry", "teach_radar_topic", "doppler_scaled",
           "teach_doppler_speeds", "DopplerSpeeds", "checked_plausibility", "lidar_attitude_refined"]

_LOG = logging.getLogger(__name__)


class TeachError(RuntimeError):
    """The route cannot be built (bad bag, missing topics, odometry lost, unusable frames)."""


class OdometryImplausible(TeachError):
    """The teach odometry disagrees with the radar's Doppler (``odometry.plausibility: refuse``);
    ``report`` is :func:`ltr2_cmr.odometry.odometry_plausibility`'s."""

    def __init__(self, message: str, report: dict) -> None:
        super().__init__(message)
        self.report = report


class Stage1PriorConfig(BaseModel):
    """The prior stage 1 registers from: the truth moved by this seeded perturbation."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sigma_t_m: float = Field(0.1, ge=0.0)  #: per horizontal axis (0: the exact truth)
    sigma_yaw_deg: float = Field(1.0, ge=0.0)
    seed: int = Field(0, ge=0)


class TeachConfig(BaseModel):
    """``teach`` section of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    odometry: TeachOdometryConfig = Field(default_factory=TeachOdometryConfig)
    #: "adaptive" (two-stage, Alg. 1) or "fixed:DIST_M,YAW_DEG" (e.g. ``fixed:1.0,10``)
    selection: str = "adaptive"
    registration_method: str = "cmr"  #: what stage 1 registers with; any method of ltr2_cmr.registration
    #: CMR checkpoint; None: the method's shipped one (ltr2_cmr.registration.LEARNED_METHODS)
    checkpoint: str | None = None
    node_selection: NodeSelectionConfig = Field(default_factory=NodeSelectionConfig)
    stage1_prior: Stage1PriorConfig = Field(default_factory=Stage1PriorConfig)
    #: consecutive failed tests before stage 1 declares (L_i, R_j) failed (the CMR's error tail)
    stage1_confirm: int = Field(3, ge=1)
    #: Beyond the paper: prepare every selected node's scan as the repeat's registration target
    #: and move a node it cannot use (e.g. no LiDAR point inside the radar's field of view on a
    #: ramp's crest) to the nearest usable frame within this many frames, or drop it
    #: (ltr2_gtsam.node_selection.replace_unusable_nodes). 0 leaves the nodes as selected.
    node_target_search_frames: int = Field(10, ge=0)
    radar_topic_form: Literal["pcl", "pcl2"] = "pcl"  #: pcl (sensor_msgs/PointCloud) | pcl2 (PointCloud2)
    lidar_topic: str | None = None  #: None: the topics of config/sensors
    radar_topic: str | None = None
    base_frame: str = "base_link"

    @field_validator("selection")
    @classmethod
    def _check_selection(cls, v: str) -> str:
        try:
            parse_selection(v)
        except TeachError as exc:
            raise ValueError(str(exc)) from None
        return v

    @field_validator("registration_method")
    @classmethod
    def _check_method(cls, v: str) -> str:
        from ltr2_cmr.registration import check_method_name

        return check_method_name(v)


def load_teach_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> TeachConfig:
    """The ``teach`` section of config/ltr2.yaml (or ``path``) with dotted overrides
    (:func:`ltr2_core.config.load_section`)."""
    from ltr2_core.config import load_section

    return load_section("teach", TeachConfig, path, overrides)


def parse_selection(text: str) -> tuple[str, float | None, float | None]:
    """``adaptive`` or ``fixed:1.0,10`` -> (kind, distance_m, yaw_deg)."""
    if text == "adaptive":
        return "adaptive", None, None
    if text.startswith("fixed:"):
        try:
            d, y = (float(x) for x in text[len("fixed:"):].split(","))
        except ValueError:
            raise TeachError(f"selection {text!r}: expected fixed:DIST_M,YAW_DEG, e.g. fixed:1.0,10") from None
        # NaN compares false with everything: "not > 0" refuses it where "<= 0" would let it through
        if not (math.isfinite(d) and d > 0):
            raise TeachError(f"selection {text!r}: DIST_M must be a finite number > 0 (metres)")
        if not (math.isfinite(y) and 0 < y <= 180):
            raise TeachError(f"selection {text!r}: YAW_DEG must be a finite number > 0 and <= 180 (degrees)")
        return "fixed", d, y
    raise TeachError(f"selection {text!r}: expected 'adaptive' or 'fixed:DIST_M,YAW_DEG'")


# ----------------------------------------------------------------------------- scans


def compact_scan(frame: LidarFrame, projector: Any):
    """A deskewed LiDAR frame as the route's compact cylindrical image (nearest point per pixel).

    The image has the CMR's resolution (32 x 675 for the Helios), so the network sees
    the same pixels from the route as from the raw frame.
    """
    from ltr2_gtsam.route_db import CompactScan

    index, pixels = projector.index_image(frame.points, frame.ring)
    rows, cols = np.nonzero(index >= 0)
    sel = index[rows, cols]
    return CompactScan.from_pixels(projector.shape, rows, cols, frame.points[sel], frame.intensity[sel])


def scan_to_frame(scan: Any, stamp: float, frame_id: str = "rslidar", projector: Any = None) -> LidarFrame:
    """A route node's compact scan back as a LiDAR frame (:func:`ltr2_cmr.route_scans.scan_to_frame`)."""
    from ltr2_cmr.route_scans import ScanShapeError
    from ltr2_cmr.route_scans import scan_to_frame as _scan_to_frame

    try:
        return _scan_to_frame(scan, stamp, frame_id, projector)
    except ScanShapeError as exc:
        raise TeachError(str(exc)) from None


def default_projector() -> Any:
    """The cylindrical projector of config/ltr2.yaml's preprocessing (cached)."""
    from ltr2_cmr.route_scans import default_projector as _default_projector

    return _default_projector()


# ----------------------------------------------------------------------------- odometry


def teach_radar_topic(cfg: TeachConfig, sensors: Any) -> str:
    """The teach radar topic: the config's, else the simulator's for the configured form."""
    return cfg.radar_topic or (sensors.radar.topic if cfg.radar_topic_form == "pcl" else sensors.radar.topic_pcl2)


def teach_odometry(bag: Any, cfg: TeachConfig, sensors: Any, T_base_lidar: np.ndarray,
                   progress: Callable[[int, int], None] | None = None) -> OdometryTrack:
    """``T_route_lidar`` of every LiDAR frame of the bag from the configured source, its
    scale corrected to the teach radar's Doppler when ``odometry.doppler_scale`` is set, and
    checked against that Doppler (:func:`checked_plausibility`: raises
    :class:`OdometryImplausible` before any route is written)."""
    from ltr2_cmr import bagio
    from ltr2_cmr.odometry import KissOdometry, OdometryError, doppler_scale_correction, odometry_from_topic

    lidar_topic = cfg.lidar_topic or sensors.lidar.topic
    stamps = bagio.topic_stamps(bag, lidar_topic, source="header")
    if cfg.odometry.topic:
        topic = cfg.odometry.topic
        if topic not in bag.topics:
            raise TeachError(f"odometry topic {topic} is not in the bag (topics: {', '.join(bag.topics)})")
        t, T, _ = bagio.read_odometry(bag, topic)
        try:
            track = odometry_from_topic(t, T, stamps, T_base_lidar, cfg.odometry.source, cfg.odometry.max_gap_s)
        except OdometryError as exc:
            raise TeachError(str(exc)) from exc
    else:
        odo = KissOdometry(cfg.odometry)
        for k, frame in enumerate(bagio.iter_lidar(bag, sensors.lidar, topic=lidar_topic)):
            try:
                odo.process(frame)
            except OdometryError as exc:
                raise TeachError(f"kiss-icp: {exc}") from exc
            if progress:
                progress(k + 1, len(stamps))
        track = odo.track()
    speeds = teach_doppler_speeds(bag, cfg, sensors, track, T_base_lidar)
    if cfg.odometry.doppler_scale:
        track = doppler_scale_correction(track, T_base_lidar, speeds.stamps, speeds.gated_mps, speeds.gated_valid,
                                         cfg.odometry)
    track = checked_plausibility(track, T_base_lidar, speeds, cfg.odometry)
    return lidar_attitude_refined(bag, cfg, sensors, track, T_base_lidar)


def checked_plausibility(track: OdometryTrack, T_base_lidar: np.ndarray, speeds: DopplerSpeeds,
                         cfg: TeachOdometryConfig) -> OdometryTrack:
    """The track with :func:`ltr2_cmr.odometry.odometry_plausibility`'s report attached.

    A failed verdict raises :class:`OdometryImplausible` (``plausibility: refuse``, the
    default) or, with ``plausibility: warn``, logs a warning and returns the track: the
    route's metadata then carries the failed report (``odometry_plausibility``).
    """
    from dataclasses import replace

    from ltr2_cmr.odometry import odometry_plausibility

    report = odometry_plausibility(track, T_base_lidar, speeds.stamps, speeds.check_mps, speeds.check_valid, cfg)
    if report["verdict"] == "fail":
        what = f"teach odometry ({track.source}) disagrees with the radar's Doppler: {'; '.join(report['reasons'])}"
        if cfg.plausibility == "refuse":
            raise OdometryImplausible(f"{what}; route refused (--set odometry.plausibility=warn builds it anyway)",
                                      report)
        _LOG.warning("ltr2 teach: WARNING: %s; building the route anyway (odometry.plausibility=warn), "
                     "marked in its metadata (odometry_plausibility)", what)
    return replace(track, plausibility=report)


def lidar_attitude_refined(bag: Any, cfg: TeachConfig, sensors: Any, track: OdometryTrack,
                           T_base_lidar: np.ndarray) -> OdometryTrack:
    """The track with roll, pitch and z from GICP between LiDAR key frames about a metre
    apart (``ltr2_cmr.lidar_attitude``): a planar wheel odometry on ramps would give the
    route flat nodes whose scans are pitched by the terrain. ``mode: auto`` runs it only on
    a planar odometry; the report goes to ``track.attitude_correction``.

    A planar track cannot deskew a sweep's pitch motion (up to ~0.5 deg a sweep on the
    simulator's ramps, and the registrations inherit it), so each pass after the first
    deskews the key frames with the previous pass's 3-D track."""
    from dataclasses import replace

    from ltr2_cmr.lidar_attitude import fuse_lidar_attitude, is_planar, keyframe_indices, register_pair

    acfg = cfg.odometry.lidar_attitude
    T_bl = np.asarray(T_base_lidar, float)
    T_lb = invert(T_bl)
    T_rb = track.T_route_lidar @ T_lb
    planar = is_planar(invert(T_rb[0]) @ T_rb)
    if acfg.mode == "off" or (acfg.mode == "auto" and not planar):
        return replace(track, attitude_correction={"status": "off" if acfg.mode == "off" else "not_planar",
                                                   "planar_odometry": planar})
    keys = keyframe_indices(T_rb, acfg.keyframe_spacing_m, acfg.keyframe_yaw_deg)
    lidar_topic = cfg.lidar_topic or sensors.lidar.topic
    t0 = time.perf_counter()
    current = track  # deskews the key frames and seeds GICP; the fusion always starts from the odometry
    for _ in range(acfg.passes):
        regs, prev = [], None
        for k, i in enumerate(keys):
            pts = _deskewed(bag, sensors, lidar_topic, current, int(i)).points
            if prev is not None:
                T_init = invert(current.T_route_lidar[keys[k - 1]]) @ current.T_route_lidar[i]
                T, fitness, rmse = register_pair(pts, prev, T_init, acfg)
                regs.append((T_bl @ T @ T_lb, fitness, rmse))
            prev = pts
        T_new, report = fuse_lidar_attitude(T_rb, keys, regs, acfg, planar)
        current = replace(track, T_route_lidar=T_new @ T_bl)
    report["passes"] = acfg.passes
    report["register_s"] = round(time.perf_counter() - t0, 2)
    return replace(track, T_route_lidar=T_new @ T_bl, attitude_correction=report)


@dataclass
class DopplerSpeeds:
    """The base's forward speed from every teach radar frame's Doppler ego-velocity.

    ``gated_*``: RANSAC gated around the velocity the odometry implies (the scale
    correction's input). ``check_*``: the same where that succeeded, else the ungated
    RANSAC (the plausibility check's input): an odometry far from the truth leaves no
    hypothesis inside the gate, and the check must not depend on the odometry it judges.
    """

    stamps: np.ndarray
    gated_mps: np.ndarray
    gated_valid: np.ndarray
    check_mps: np.ndarray
    check_valid: np.ndarray


def doppler_scaled(bag: Any, cfg: TeachConfig, sensors: Any, track: OdometryTrack,
                   T_base_lidar: np.ndarray) -> OdometryTrack:
    """The track rescaled to the base's forward speed from every teach radar frame's Doppler.

    Each frame's RANSAC is gated around the radar velocity the odometry implies (as the
    repeat's wheel gate does), so a crowd walking beside the robot cannot win the
    consensus; the gate (``doppler.prior_gate_mps``, 0.25 m/s) is far wider than any slip.
    """
    from ltr2_cmr.odometry import doppler_scale_correction

    s = teach_doppler_speeds(bag, cfg, sensors, track, T_base_lidar)
    return doppler_scale_correction(track, T_base_lidar, s.stamps, s.gated_mps, s.gated_valid, cfg.odometry)


def teach_doppler_speeds(bag: Any, cfg: TeachConfig, sensors: Any, track: OdometryTrack,
                         T_base_lidar: np.ndarray) -> DopplerSpeeds:
    """The base's forward speed at every teach radar frame (:class:`DopplerSpeeds`)."""
    from ltr2_cmr import bagio
    from ltr2_cmr.doppler import (
        base_twist_from_radar_velocity,
        estimate_ego_velocity,
        load_doppler_config,
        radar_velocity_from_base_twist,
    )
    from ltr2_cmr.odometry import base_increments, odometry_forward_speed

    topic = teach_radar_topic(cfg, sensors)
    if topic not in bag.topics:
        raise TeachError(f"radar topic {topic} is not in the bag (topics: {', '.join(bag.topics)})")
    ext = bagio.read_extrinsics(bag, cfg.base_frame)
    if sensors.radar.frame_id not in ext:
        raise TeachError(f"no /tf_static extrinsic {cfg.base_frame} -> {sensors.radar.frame_id}")
    T_br = ext[sensors.radar.frame_id]
    dcfg = load_doppler_config()
    mid, v_seg = odometry_forward_speed(track, T_base_lidar)
    _, D = base_increments(track, T_base_lidar)
    dyaw = np.arctan2(D[:, 1, 0], D[:, 0, 0])  # yaw of each increment (se3.yaw_of, batched)
    w_seg = dyaw / np.diff(track.stamps)
    stamps, v_fwd, valid, v_chk, valid_chk = [], [], [], [], []
    for frame in bagio.iter_radar(bag, sensors.radar, cfg.radar_topic_form, topic=topic):
        v_o, w_o = float(np.interp(frame.stamp, mid, v_seg)), float(np.interp(frame.stamp, mid, w_seg))
        prior = radar_velocity_from_base_twist([v_o, 0.0, 0.0], [0.0, 0.0, w_o], T_br)
        ego = estimate_ego_velocity(frame, dcfg, prior=prior)
        stamps.append(frame.stamp)
        valid.append(ego.valid)
        v_fwd.append(base_twist_from_radar_velocity(ego.velocity, T_br, ego.covariance).v_forward
                     if ego.valid else np.nan)
        free = ego if ego.valid else estimate_ego_velocity(frame, dcfg)
        valid_chk.append(free.valid)
        v_chk.append(base_twist_from_radar_velocity(free.velocity, T_br, free.covariance).v_forward
                     if free.valid else np.nan)
    return DopplerSpeeds(np.array(stamps, float), np.array(v_fwd, float), np.array(valid, bool),
                         np.array(v_chk, float), np.array(valid_chk, bool))


# ----------------------------------------------------------------------------- selection


@dataclass
class Stage1Context:
    """What stage 1 needs: frames on demand, the odometry-derived truth, the method."""

    bag: Any
    sensors: Any
    cfg: TeachConfig
    track: OdometryTrack
    radar_stamps: np.ndarray
    T_lidar_radar: np.ndarray
    method: Any
    lidar_topic: str
    radar_topic: str
    tests: int = 0
    failures: int = 0

    def __post_init__(self) -> None:
        self._targets: dict[int, Any] = {}
        self._radars: dict[int, Any] = {}
        self._rng = np.random.default_rng(self.cfg.stage1_prior.seed)

    def lidar_frame(self, i: int) -> LidarFrame:
        from ltr2_cmr import bagio
        from ltr2_cmr.deskew import deskew

        frame = bagio.lidar_at(self.bag, self.sensors.lidar, i, topic=self.lidar_topic)
        return deskew(frame, lambda ts: self.track.pose_at(np.clip(ts, self.track.stamps[0], self.track.stamps[-1])))

    def nearest_radar(self, i: int) -> int:
        t = self.track.stamps[i]
        return int(np.argmin(np.abs(self.radar_stamps - t)))

    def truth(self, i: int, j: int) -> np.ndarray:
        """T_li_rj from the odometry: radar j's pose at its stamp in LiDAR frame i."""
        t = float(np.clip(self.radar_stamps[j], self.track.stamps[0], self.track.stamps[-1]))
        return invert(self.track.T_route_lidar[i]) @ self.track.pose_at(t)[0] @ self.T_lidar_radar

    def _test(self, i: int, j: int) -> bool:
        from ltr2_cmr import bagio
        from ltr2_core.metrics import relative_pose_error

        if i not in self._targets:
            if len(self._targets) > 8:  # the confirmation looks a few frames ahead and comes back
                self._targets.clear()
            self._targets[i] = self.method.prepare_target(self.lidar_frame(i))
        if j not in self._radars:
            self._radars = {j: bagio.radar_at(self.bag, self.sensors.radar, j, self.cfg.radar_topic_form,
                                              topic=self.radar_topic)}
        T_true = self.truth(i, j)
        p = self.cfg.stage1_prior
        dx, dy = self._rng.normal(0.0, p.sigma_t_m, 2)
        prior = T_true @ from_xyz_yaw(dx, dy, 0.0, np.deg2rad(self._rng.normal(0.0, p.sigma_yaw_deg)))
        # the prior's own error is known here, and the search's fine stage weighs it as such
        # (an exact prior, sigma 0, is held by a millimetre's)
        res = self.method.register(self._targets[i], self._radars[j], prior, prior_sigma_m=max(p.sigma_t_m, 1e-3))
        self.tests += 1
        err_t, err_yaw = relative_pose_error(T_true, res.T_l_r)
        ns = self.cfg.node_selection
        return bool(res.success and err_t <= ns.stage1_max_error_m and err_yaw <= ns.stage1_max_error_deg)

    def registration_ok(self, i: int, j: int) -> bool:
        """Alg. 1's test with confirmation: (L_i, R_j) fails only when it and the next
        ``stage1_confirm - 1`` tested frames all fail, so one noisy registration (the CMR's
        error has a tail) does not place a node; the node is still the frame before i."""
        ns = self.cfg.node_selection
        n = len(self.track)
        for k in range(max(self.cfg.stage1_confirm, 1)):
            ii = i + k * ns.stage1_stride
            if ii >= n:
                break
            if self._test(ii, j):
                return True
        self.failures += 1
        return False


def select_nodes(cfg: TeachConfig, track: OdometryTrack, stage1: Stage1Context | None,
                 progress: Callable[[int, int], None] | None = None) -> tuple[list[int], dict]:
    """Frame indices of the nodes and a report, by the configured selection."""
    from ltr2_gtsam.node_selection import refine_nodes, select_fixed, select_stage1

    kind, dist, yaw = parse_selection(cfg.selection)
    if len(track) < 2:
        raise TeachError(f"the teach has {len(track)} LiDAR frame(s); at least 2 are needed")
    if kind == "fixed":
        nodes = select_fixed(track.T_route_lidar, dist, yaw)
        return nodes, {"selection": cfg.selection, "nodes": len(nodes)}
    assert stage1 is not None
    n = len(track)
    t0 = time.perf_counter()
    stage1_nodes = select_stage1(n, stage1.nearest_radar, stage1.registration_ok, cfg.node_selection,
                                 progress=(lambda i: progress(i, n)) if progress else None,
                                 poses=track.T_route_lidar)
    t1 = time.perf_counter()
    nodes, refine = refine_nodes(stage1_nodes, track.stamps, track.T_route_lidar, cfg.node_selection)
    report = {"selection": "adaptive", "stage1_nodes": len(stage1_nodes), "stage2_nodes": len(nodes),
              "stage1_registrations": stage1.tests, "stage1_failures": stage1.failures,
              "stage1_s": round(t1 - t0, 2), "stage2_s": round(time.perf_counter() - t1, 3),
              "refinement": {k: v for k, v in refine.items() if k != "final_segment_errors_m"},
              "registration_method": stage1.method.name}
    return nodes, report


# ----------------------------------------------------------------------------- build


def _git_revision() -> str:
    try:
        from ltr2_core.provenance import git_revision

        return git_revision()
    except Exception:  # noqa: BLE001 - provenance only
        return "unknown"


def build_route(bag_path: str | Path, out: str | Path, cfg: TeachConfig | None = None, *, overwrite: bool = False,
                progress: bool = True, log: Callable[[str], None] | None = None,
                track: OdometryTrack | None = None) -> dict:
    """Build the route of a teach bag into ``out`` (SQLite); returns the route's info dict.

    ``track`` reuses an odometry already computed for this bag (the node benchmark builds
    several routes from one odometry). ``out`` is checked before the bag is read (an existing
    file needs ``overwrite``, and only a route or an empty file is replaced); the route is
    written beside it and renamed onto it when complete, so a failed or interrupted build
    leaves an earlier route at ``out`` as it was.
    """
    from tqdm import tqdm

    from ltr2_cmr import bagio
    from ltr2_cmr.preprocess import CylindricalProjector, load_preprocess_config
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_core.sensors import load_sensor_config
    from ltr2_gtsam.route_db import Route, RouteError, RouteWriter, check_route_output
    from ltr2_gtsam.teach_graph import TeachGraph

    cfg = cfg or load_teach_config()
    say = log or (lambda s: None)
    bag_path, out = Path(bag_path), Path(out)
    if not bag_path.exists():
        raise TeachError(f"teach bag not found: {bag_path}")
    try:  # before minutes of odometry and selection: a refused --out fails now
        if not out.parent.exists():
            out.parent.mkdir(parents=True)
        check_route_output(out, overwrite)
    except OSError as exc:
        raise TeachError(f"route {out}: cannot create folder {out.parent} ({exc.strerror or exc})") from None
    except RouteError as exc:
        raise TeachError(str(exc)) from None
    kind, _, _ = parse_selection(cfg.selection)
    sensors = load_sensor_config()
    lidar_topic = cfg.lidar_topic or sensors.lidar.topic
    radar_topic = teach_radar_topic(cfg, sensors)
    pre = load_preprocess_config()
    projector = CylindricalProjector.from_config(pre)
    t_start = time.perf_counter()

    with bagio.Bag(bag_path) as bag:
        missing = [t for t in (lidar_topic, radar_topic) if t not in bag.topics]
        if missing:
            raise TeachError(f"{bag_path.name}: missing topic(s) {', '.join(missing)} (has {', '.join(bag.topics)})")
        ext = bagio.read_extrinsics(bag, cfg.base_frame)
        for fid in (sensors.lidar.frame_id, sensors.radar.frame_id):
            if fid not in ext:
                raise TeachError(f"{bag_path.name}: no /tf_static extrinsic {cfg.base_frame} -> {fid}")
        T_bl, T_br = ext[sensors.lidar.frame_id], ext[sensors.radar.frame_id]
        T_lr = invert(T_bl) @ T_br
        n_lidar = bag.index()[lidar_topic].count

        if track is None:
            say(f"teach odometry ({cfg.odometry.source}) over {n_lidar} LiDAR frames")
            bar = tqdm(total=n_lidar, desc="odometry", unit="frame", disable=not progress, leave=False)
            track = teach_odometry(bag, cfg, sensors, T_bl, lambda k, n: bar.update(1))
            bar.close()
        if len(track) != n_lidar:
            raise TeachError(f"odometry has {len(track)} poses for {n_lidar} LiDAR frames")

        method = None
        stage1 = None
        if kind == "adaptive":
            method = build_registration(cfg.registration_method, load_registration_config(),
                                        checkpoint=cfg.checkpoint)
            radar_stamps = bagio.topic_stamps(bag, radar_topic, source="header")
            if len(radar_stamps) == 0:
                raise TeachError(f"{bag_path.name}: no radar frames on {radar_topic}")
            stage1 = Stage1Context(bag, sensors, cfg, track, radar_stamps, T_lr, method, lidar_topic, radar_topic)
        say(f"node selection: {cfg.selection}")
        bar = tqdm(total=n_lidar, desc="node selection", unit="frame", disable=not progress, leave=False)
        last = [0]

        def step(i: int, n: int) -> None:
            bar.update(max(i - last[0], 0))
            last[0] = i

        nodes, report = select_nodes(cfg, track, stage1, step)
        bar.close()
        frame_of = stage1.lidar_frame if stage1 else (lambda i: _deskewed(bag, sensors, lidar_topic, track, i))
        if cfg.node_target_search_frames > 0:
            checker = method or build_registration(cfg.registration_method, load_registration_config(),
                                                   checkpoint=cfg.checkpoint)

            def as_stored(i: int) -> LidarFrame:
                """Frame i as the repeat will read it back from the route. The compact image
                keeps the nearest point per pixel of the whole sweep, so it can differ from the
                raw frame in the radar's view: slopes seed 101's frame 426 has points there
                raw and none stored (measured)."""
                frame = frame_of(i)
                if len(frame) == 0:
                    return frame
                return scan_to_frame(compact_scan(frame, projector), float(track.stamps[i]), projector=projector)

            nodes, unusable = check_node_targets(nodes, as_stored, checker, cfg.node_target_search_frames,
                                                 len(track))
            report["unusable_nodes"] = unusable
            if any(r["action"] == "dropped" for r in unusable):
                report["nodes_after_target_check"] = len(nodes)
            for rec in unusable:
                say(f"node at LiDAR frame {rec['frame']} {rec['action']}"
                    + (f" to frame {rec['moved_to']}" if rec["moved_to"] is not None else "")
                    + f": {rec['reason']}")

        graph = TeachGraph.from_odometry(track.T_route_lidar[nodes], None)
        opt = graph.optimize()
        edges, covs = graph.edges(), graph.edge_covariances()

        meta = {
            "kind": "ltr2-route",
            "source_bag": str(bag_path.resolve()),
            "selection_method": cfg.selection,
            "odometry_source": track.source,
            "odometry_scale_correction": track.scale_correction,
            "odometry_attitude_correction": track.attitude_correction,
            "odometry_plausibility": track.plausibility,
            "registration_method": method.name if method else None,
            "checkpoint": str(getattr(method, "checkpoint", "")) if method else None,
            "checkpoint_hash": getattr(method, "config_hash", None) if method else None,
            "sensors": {"lidar_topic": lidar_topic, "radar_topic": radar_topic,
                        "lidar_frame": sensors.lidar.frame_id, "radar_frame": sensors.radar.frame_id,
                        "base_frame": cfg.base_frame, "radar_form": cfg.radar_topic_form},
            "extrinsics": {"T_base_lidar": T_bl.tolist(), "T_base_radar": T_br.tolist()},
            "image_shape": list(projector.shape),
            "parameters": {"teach": json.loads(cfg.model_dump_json()), "preprocess": json.loads(pre.model_dump_json())},
            "git_revision": _git_revision(),
        }
        say(f"writing {len(nodes)} nodes to {out}")
        bar = tqdm(total=len(nodes), desc="route", unit="node", disable=not progress, leave=False)
        with RouteWriter.create(out, meta, overwrite=overwrite) as writer:
            writer.set_odometry(track.stamps, track.T_route_lidar)
            kinds = _node_kinds(nodes, report)
            for k, i in enumerate(nodes):
                # read and compacted again after the node check: keeping every node's scan from
                # the check would hold ~46 KB a node in memory (180 MB for a 10 km route)
                frame = frame_of(i)
                if len(frame) == 0:
                    raise TeachError(f"LiDAR frame {i} (node {k}) has no points")
                writer.add_node(k, int(i), float(track.stamps[i]), opt.poses[k], compact_scan(frame, projector),
                                kinds.get(i, "node"))
                if k > 0:
                    writer.add_edge(k - 1, k, edges[k - 1], covs[k - 1])
                bar.update(1)
            bar.close()
            build_s = time.perf_counter() - t_start
            writer.finalize({"selection_report": report, "build_s": round(build_s, 2),
                             "graph": {"initial_error": opt.initial_error, "final_error": opt.final_error,
                                       "iterations": opt.iterations},
                             "odometry_length_m": round(track.path_length_m(), 3)})
    with Route.open(out) as route:
        info = route.info()
    info["selection_report"] = report
    info["build_s"] = round(time.perf_counter() - t_start, 2)
    return info


def check_node_targets(nodes: list[int], frame_of: Callable[[int], LidarFrame], method: Any, search_frames: int,
                       n_frames: int) -> tuple[list[int], list[dict]]:
    """The nodes with each one ``method`` cannot prepare as a target moved or dropped
    (:func:`ltr2_gtsam.node_selection.replace_unusable_nodes`), and the records of those."""
    from ltr2_gtsam.node_selection import replace_unusable_nodes

    verdicts: dict[int, str | None] = {}

    def why_unusable(i: int) -> str | None:
        if i not in verdicts:
            frame = frame_of(i)
            if len(frame) == 0:
                verdicts[i] = "the scan has no points"
            else:
                target = method.prepare_target(frame)
                verdicts[i] = None if target.ok else (target.error or "not usable as a target")
        return verdicts[i]

    return replace_unusable_nodes(nodes, why_unusable, search_frames, n_frames)


def _node_kinds(nodes: list[int], report: dict) -> dict[int, str]:
    kinds = {nodes[0]: "start", nodes[-1]: "end"}
    return kinds


def _deskewed(bag: Any, sensors: Any, topic: str, track: OdometryTrack, i: int) -> LidarFrame:
    from ltr2_cmr import bagio
    from ltr2_cmr.deskew import deskew

    frame = bagio.lidar_at(bag, sensors.lidar, i, topic=topic)
    return deskew(frame, lambda ts: track.pose_at(np.clip(ts, track.stamps[0], track.stamps[-1])))
