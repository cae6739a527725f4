"""Training data of the CMR network (paper Sec. III-B "Pre-training Phase").

Two kinds of **sources**, each turned into (LiDAR frame, radar frame, ``T_true``) pairs,
``T_true`` the true radar pose in the LiDAR frame (``T_l_r``):

- ``teach_repeat``: a simulator teach/repeat bag pair (``*_teach.bag`` + ``*_repeat.bag``):
  each repeat radar frame with the teach LiDAR frame nearest *ahead* of it within
  ``max_pair_distance_m`` (ground truth ``ground_truth_topic``, ``ltr2_cmr.pairing.pair_ahead``);
  teach LiDAR deskewed with the ground truth.
- ``single``: one bag of a robot: each LiDAR frame with the ``radar_per_lidar`` radar frames
  nearest in time within ``max_dt_s`` (``bagio.pair_by_time``), extrinsics from ``/tf_static``
  and relative poses from the odometry topic ``odom_topic`` or, with ``single_poses:
  kiss-icp``, from LiDAR odometry over the bag's own LiDAR stream; LiDAR deskewed with them.

Preprocessing (bag decoding, deskew, crop, projection) is the expensive part, so every
source is preprocessed once into an on-disk **cache** of prior-independent data:

- the LiDAR is cropped with the NOMINAL radar pose (the extrinsic ``T_l_r`` of the robot,
  widened to ``theta_mask_deg``: what a teach node holds at repeat time, where its features
  are cached once), projected, and stored sparse: the valid pixels' flat index (int32), xyz
  (float16) and normalised intensity (float16), one LiDAR frame shared by all its pairs;
- the radar points are stored in the **radar frame** (float32) with their normalised pseudo
  intensity and Doppler (range gate and normalisation do not depend on the prior);
- per pair: the LiDAR and radar frame indices and ``T_true``.

At load time (:class:`CMRDataset`) a prior ``T_prior`` = ``T_true`` perturbed (fresh every
epoch for training, seeded per pair for validation) maps the radar points into the LiDAR
frame and they are projected (a few hundred points: cheap). ``T_delta = T_true @ T_prior^-1``.

Cache layout: ``<cache>/<key>/`` with one ``.npy`` per array (memory-mapped when read) and
``meta.json``; ``key`` hashes the bag paths, sizes and mtimes, the preprocessing config,
the pairing options and the format version. A directory is written under a temporary name
and renamed when complete, so an interrupted build is never read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from ltr2_cmr.pairing import pair_ahead, pair_at_offsets, perturb_prior
from ltr2_cmr.preprocess import (
    CylindricalProjector,
    PreprocessConfig,
    PreprocessedPair,
    crop_lidar_fov,
    load_preprocess_config,
    normalize_intensity,
    pseudo_radar_intensity,
    radar_power_db,
)

CACHE_VERSION = 1

__all__ = [
    "AugmentConfig",
    "CMRDataset",
    "DataConfig",
    "DataError",
    "SourceCache",
    "Source",
    "build_cache",
    "collate",
    "discover_sources",
    "load_data_preprocess_config",
    "draw_prior",
    "pair_to_tensors",
    "split_sources",
]


class DataError(RuntimeError):
    """Training data cannot be built as asked (no bags, missing topics, no pairs)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class AugmentConfig(_Model):
    """Prior perturbation: ``T_prior = T_true @ Δ``, Δ in the radar's own frame."""

    sigma_t_m: float = Field(0.25, ge=0.0)  #: per horizontal axis (x, y)
    sigma_z_m: float = Field(0.02, ge=0.0)
    sigma_yaw_deg: float = Field(5.0, ge=0.0)
    max_yaw_deg: float = Field(15.0, gt=0.0)  #: yaw draws beyond are redrawn
    max_t_m: float = Field(1.0, gt=0.0)  #: horizontal draws beyond are redrawn
    sigma_roll_pitch_deg: float = Field(1.0, ge=0.0)
    #: training only: this fraction of the priors is drawn with the tracking-sized sigmas below
    #: instead. In closed loop the prior is the graph's prediction (~0.1 m, ~1 deg); trained on
    #: the sigmas above alone, the small network's refinement levels turned a 0.1 m prior into a
    #: 0.19 m estimate (they had only learnt large corrections). Validation keeps the sigmas above.
    tracking_fraction: float = Field(0.0, ge=0.0, le=1.0)
    tracking_sigma_t_m: float = Field(0.07, ge=0.0)
    tracking_sigma_yaw_deg: float = Field(1.0, ge=0.0)


class LidarOdometrySettings(_Model):
    """kiss-icp's settings for ``single_poses: kiss-icp`` (``train.data.lidar_odometry``): the
    LiDAR-odometry fields of ``ltr2_cmr.odometry.TeachOdometryConfig``, same meanings and defaults
    (``tests/test_cmr_train.py`` keeps the defaults equal). The teach-only fields are left out.
    The Doppler scale: a training pair spans at most ``max_dt_s`` (0.2 s, ~0.3 m of motion),
    where a scale error of a few per cent is under a centimetre. The LiDAR attitude: it gives a
    planar (wheel) odometry its roll and pitch, which kiss-icp estimates itself."""

    max_range_m: float = Field(80.0, gt=0.0)
    min_range_m: float = Field(1.0, ge=0.0)
    voxel_size_m: float = Field(0.5, gt=0.0)
    deskew: bool = True
    max_points_per_voxel: int = Field(20, ge=1)
    max_threads: int = Field(1, ge=0)  #: 0: all cores
    min_height_m: float | None = None
    max_frame_translation_m: float = Field(1.0, gt=0.0)
    max_gap_s: float = Field(0.5, gt=0.0)


class DataConfig(_Model):
    """How bags become pairs (``train.data`` in config/cmr/*.yaml)."""

    ground_truth_topic: str = "/ground_truth/odom"  #: teach/repeat pairing (simulator)
    odom_topic: str = "/ground_truth/odom"  #: single bags: relative poses (a robot: its odometry)
    #: single bags: where the relative poses come from. ``topic``: ``odom_topic``; ``kiss-icp``:
    #: LiDAR odometry over every LiDAR frame of the bag (a robot whose odometry topic is wheels
    #: only, or absent), with ``lidar_odometry``'s settings
    single_poses: Literal["topic", "kiss-icp"] = "topic"
    lidar_odometry: LidarOdometrySettings = Field(default_factory=LidarOdometrySettings)
    tf_topic: str = "/tf_static"
    base_frame: str = "base_link"
    lidar_topic: str | None = None  #: default: config/sensors LiDAR topic
    radar_topic: str | None = None  #: default: config/sensors radar topic of ``radar_form``
    radar_form: Literal["pcl", "pcl2"] = "pcl"
    lidar_frame: str | None = None  #: default: config/sensors frame_id
    radar_frame: str | None = None
    max_pair_distance_m: float = Field(3.0, gt=0.0)  #: teach/repeat: LiDAR ahead within this
    #: teach/repeat: instead of the nearest LiDAR frame ahead, the one nearest to a distance
    #: drawn uniformly from this range ahead of the radar (seeded per source). At repeat time
    #: the target node is up to a node spacing ahead, so the network must see such offsets.
    pair_ahead_m: tuple[float, float] | None = None
    radar_per_lidar: int = Field(3, ge=1)  #: single bags: N radar frames per LiDAR frame
    max_dt_s: float = Field(0.2, ge=0.0)  #: single bags: time pairing window
    radar_stride: int = Field(1, ge=1)  #: teach/repeat: every k-th repeat radar frame
    lidar_stride: int = Field(1, ge=1)  #: single bags: every k-th LiDAR frame
    max_pairs_per_source: int | None = Field(None, ge=1)  #: evenly thinned beyond this
    deskew: bool = True
    preprocess_config: str | None = None  #: file with a ``preprocess:`` section (default config/ltr2.yaml)
    preprocess_overrides: dict[str, Any] = Field(default_factory=dict)


# ----------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class Source:
    """One sequence: a teach/repeat bag pair or a single bag."""

    kind: Literal["teach_repeat", "single"]
    bags: tuple[Path, ...]  #: (teach, repeat) or (bag,)

    @property
    def name(self) -> str:
        if self.kind == "teach_repeat":
            return self.bags[0].name[: -len("_teach.bag")]
        return self.bags[0].stem


def discover_sources(paths: Sequence[str | os.PathLike[str]]) -> list[Source]:
    """Bags and directories -> sources. ``X_teach.bag`` + ``X_repeat.bag`` (same folder)
    form a teach/repeat pair; every other bag is a single bag (time pairing)."""
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.bag"))
            if not found:
                raise DataError(f"no .bag file in {p}")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise DataError(f"no bag or directory at {p}")
    files = sorted({f.resolve() for f in files})
    if not files:
        raise DataError("no bags given")
    out: list[Source] = []
    used: set[Path] = set()
    for f in files:
        if f.name.endswith("_teach.bag"):
            rep = f.with_name(f.name[: -len("_teach.bag")] + "_repeat.bag")
            if rep in files:
                out.append(Source("teach_repeat", (f, rep)))
                used |= {f, rep}
    out += [Source("single", (f,)) for f in files if f not in used]
    return sorted(out, key=lambda s: str(s.bags[0]))


def split_sources(sources: Sequence[Source], val_fraction: float, seed: int = 0
                  ) -> tuple[list[Source], list[Source]]:
    """Hold out ``round(val_fraction * n)`` whole sequences (at least one when n >= 2 and
    val_fraction > 0), chosen by a seeded shuffle. With a single sequence nothing is held
    out here (:class:`CMRDataset` then splits it by time, see ``tail_split``)."""
    src = list(sources)
    if len(src) < 2 or val_fraction <= 0:
        return src, []
    n_val = min(max(1, round(val_fraction * len(src))), len(src) - 1)
    order = np.random.default_rng(seed).permutation(len(src))
    val = {int(i) for i in order[:n_val]}
    return [s for i, s in enumerate(src) if i not in val], [s for i, s in enumerate(src) if i in val]


# ----------------------------------------------------------------------------- cache


def _file_id(p: Path) -> list[Any]:
    st = p.stat()
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


def _sensor_config(cfg: DataConfig) -> tuple[Any, Any, dict[str, str]]:
    from ltr2_core.sensors import load_sensor_config

    sensors = load_sensor_config()
    radar_topic = cfg.radar_topic or (sensors.radar.topic if cfg.radar_form == "pcl" else sensors.radar.topic_pcl2)
    names = {"lidar_topic": cfg.lidar_topic or sensors.lidar.topic, "radar_topic": radar_topic,
             "lidar_frame": cfg.lidar_frame or sensors.lidar.frame_id,
             "radar_frame": cfg.radar_frame or sensors.radar.frame_id}
    return sensors.lidar, sensors.radar, names


def load_data_preprocess_config(cfg: DataConfig) -> PreprocessConfig:
    return load_preprocess_config(cfg.preprocess_config, cfg.preprocess_overrides or None)


def cache_key(source: Source, cfg: DataConfig, pre: PreprocessConfig) -> str:
    _, _, names = _sensor_config(cfg)
    omit = {"preprocess_config", "preprocess_overrides"}
    if cfg.single_poses == "topic":  # kiss-icp's settings do not matter (and caches built before it existed stay valid)
        omit |= {"single_poses", "lidar_odometry"}
    relevant = cfg.model_dump(mode="json", exclude=omit)
    blob = {"version": CACHE_VERSION, "kind": source.kind, "bags": [_file_id(b) for b in source.bags],
            "data": relevant, "names": names, "preprocess": pre.model_dump(mode="json")}
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:20]


ARRAYS = ("lidar_offsets", "lidar_pix", "lidar_xyz", "lidar_int", "lidar_msg", "lidar_stamp",
          "radar_offsets", "radar_xyz", "radar_val", "radar_dop", "radar_msg", "radar_stamp",
          "pair_lidar", "pair_radar", "T_true", "T_crop")


class SourceCache:
    """The cached arrays of one source (memory-mapped, opened lazily per process)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.meta = json.loads((self.path / "meta.json").read_text())
        self._arrays: dict[str, np.ndarray] | None = None

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers reopen the maps
        return {"path": self.path, "meta": self.meta, "_arrays": None}

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            self._arrays = {k: np.load(self.path / f"{k}.npy", mmap_mode="r") for k in ARRAYS}
        return self._arrays

    def __len__(self) -> int:
        return int(self.meta["pairs"])

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.meta["image_shape"])  # type: ignore[return-value]

    def lidar_images(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dense (H, W, 3) float32 geometry, (H, W) intensity and mask of LiDAR frame k."""
        a = self.arrays
        lo, hi = int(a["lidar_offsets"][k]), int(a["lidar_offsets"][k + 1])
        H, W = self.shape
        pix = np.asarray(a["lidar_pix"][lo:hi], dtype=np.int64)
        geom = np.zeros((H * W, 3), np.float32)
        inten = np.zeros(H * W, np.float32)
        mask = np.zeros(H * W, bool)
        geom[pix] = a["lidar_xyz"][lo:hi]
        inten[pix] = a["lidar_int"][lo:hi]
        mask[pix] = True
        return geom.reshape(H, W, 3), inten.reshape(H, W), mask.reshape(H, W)

    def radar_points(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 3) points in the radar frame, (M,) normalised pseudo intensity, (M,) Doppler."""
        a = self.arrays
        lo, hi = int(a["radar_offsets"][k]), int(a["radar_offsets"][k + 1])
        return (np.array(a["radar_xyz"][lo:hi], np.float64), np.array(a["radar_val"][lo:hi], np.float32),
                np.array(a["radar_dop"][lo:hi], np.float32))

    def pair(self, i: int) -> tuple[int, int, np.ndarray]:
        a = self.arrays
        return int(a["pair_lidar"][i]), int(a["pair_radar"][i]), np.asarray(a["T_true"][i], np.float64)


def _lidar_record(lidar: Any, T_crop: np.ndarray, pre: PreprocessConfig, projector: CylindricalProjector
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop with the nominal radar pose, normalise, project; the valid pixels sparse."""
    cropped = crop_lidar_fov(lidar, T_crop, pre)
    values = normalize_intensity(cropped.intensity, pre, "lidar")
    proj = projector.project(cropped.points, values, cropped.ring)
    pix = np.flatnonzero(proj.mask.reshape(-1)).astype(np.int32)
    return (pix, proj.geometry.reshape(-1, 3)[pix].astype(np.float16),
            proj.intensity.reshape(-1)[pix].astype(np.float16))


def radar_record(radar: Any, pre: PreprocessConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A radar frame's range-gated points (radar frame), normalised pseudo intensity and
    Doppler: exactly what ``preprocess_pair`` computes before mapping by the prior."""
    pts = np.asarray(radar.points, dtype=float).reshape(-1, 3)
    power = radar_power_db(radar) if len(pts) else np.zeros(0)
    dop = np.asarray(radar.doppler, dtype=float).reshape(-1)
    rng = np.linalg.norm(pts, axis=1)
    keep = (np.all(np.isfinite(pts), axis=1) & np.isfinite(power) & (rng >= pre.min_range_m)
            & (rng <= pre.max_range_m) & (rng > 0.0))
    pseudo = pseudo_radar_intensity(power[keep], rng[keep], pre.atmospheric_alpha_per_km)
    vals = normalize_intensity(pseudo, pre, "radar")
    return pts[keep].astype(np.float32), vals.astype(np.float32), np.nan_to_num(dop[keep]).astype(np.float32)


def _require_topics(bag: Any, topics: Sequence[str], role: str) -> None:
    have = set(bag.topics)
    missing = [t for t in topics if t not in have]
    if missing:
        raise DataError(f"{role} bag {bag.path} lacks topic(s) {', '.join(missing)} "
                        f"(has {', '.join(sorted(have)) or 'none'})")


def _extrinsic(bag: Any, cfg: DataConfig, frame: str) -> np.ndarray:
    from ltr2_cmr import bagio

    try:
        ext = bagio.read_extrinsics(bag, cfg.base_frame, cfg.tf_topic)
    except bagio.BagError as exc:
        raise DataError(str(exc)) from None
    if frame not in ext:
        raise DataError(f"{cfg.tf_topic} of {bag.path} does not connect '{frame}' to '{cfg.base_frame}' "
                        f"(frames: {', '.join(sorted(ext))})")
    return ext[frame]


def _thin(n: int, cap: int | None) -> np.ndarray:
    if cap is None or n <= cap:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, cap).round().astype(np.int64))


def _plan_teach_repeat(source: Source, cfg: DataConfig, names: dict[str, str]) -> dict[str, Any]:
    from ltr2_cmr import bagio

    teach_path, repeat_path = source.bags
    teach, repeat = bagio.Bag(teach_path), bagio.Bag(repeat_path)
    try:
        _require_topics(teach, [names["lidar_topic"], cfg.ground_truth_topic, cfg.tf_topic], "teach")
        _require_topics(repeat, [names["radar_topic"], cfg.ground_truth_topic, cfg.tf_topic], "repeat")
        T_bl = _extrinsic(teach, cfg, names["lidar_frame"])
        T_br = _extrinsic(repeat, cfg, names["radar_frame"])
        T_bl_rep = _extrinsic(repeat, cfg, names["lidar_frame"])
        gt_t, gt_T, _ = bagio.read_odometry(teach, cfg.ground_truth_topic)
        gr_t, gr_T, _ = bagio.read_odometry(repeat, cfg.ground_truth_topic)
        l_st = bagio.topic_stamps(teach, names["lidar_topic"], source="header")
        r_st = bagio.topic_stamps(repeat, names["radar_topic"], source="header")
    finally:
        teach.close()
        repeat.close()
    if len(gt_t) < 2 or len(gr_t) < 2:
        raise DataError(f"{source.name}: {cfg.ground_truth_topic} has fewer than 2 poses")
    keep_l = np.flatnonzero((l_st >= gt_t[0]) & (l_st <= gt_t[-1]))
    keep_r = np.flatnonzero((r_st >= gr_t[0]) & (r_st <= gr_t[-1]))[:: cfg.radar_stride]
    if not keep_l.size or not keep_r.size:
        raise DataError(f"{source.name}: no LiDAR/radar frame within the ground-truth time span")
    T_wl = bagio.interpolate_pose(gt_t, gt_T, l_st[keep_l]) @ T_bl
    T_wr = bagio.interpolate_pose(gr_t, gr_T, r_st[keep_r]) @ T_br
    if cfg.pair_ahead_m is None:
        pairs = pair_ahead(T_wr, T_wl, cfg.max_pair_distance_m)
    else:
        pairs = pair_at_offsets(T_wr, T_wl, cfg.pair_ahead_m, seed=int(hashlib.sha256(
            source.name.encode()).hexdigest()[:8], 16))
    pairs = [pairs[i] for i in _thin(len(pairs), cfg.max_pairs_per_source)]
    if not pairs:
        raise DataError(f"{source.name}: no repeat radar frame has a teach LiDAR frame within "
                        f"{cfg.max_pair_distance_m} m ahead")
    triples = [(int(keep_l[j]), int(keep_r[i]), np.linalg.inv(T_wl[j]) @ T_wr[i]) for i, j in pairs]
    return {"triples": triples, "lidar_bag": teach_path, "radar_bag": repeat_path, "lidar_stamps": l_st,
            "radar_stamps": r_st, "pose": (gt_t, gt_T, T_bl), "T_crop": np.linalg.inv(T_bl_rep) @ T_br}


def _lidar_odometry(bag: Any, cfg: DataConfig, names: dict[str, str], T_bl: np.ndarray, source_name: str,
                    n_frames: int, log: Callable[[str], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """kiss-icp over every LiDAR frame of the bag (``ltr2_cmr.odometry.KissOdometry``, the teach's
    LiDAR odometry): base poses (stamps (N,), ``T_odom_base`` (N, 4, 4)) at the LiDAR header
    stamps, the form an odometry topic gives. A lost track or a gap is a ``DataError``."""
    from ltr2_cmr import adapters
    from ltr2_cmr.odometry import KissOdometry, TeachOdometryConfig
    from ltr2_core.frames import FrameError
    from ltr2_core.se3 import invert

    lidar_cfg, _, _ = _sensor_config(cfg)
    topic = names["lidar_topic"]
    if log:
        log(f"{source_name}: kiss-icp over {n_frames} LiDAR frames for the relative poses")
    odo = KissOdometry(TeachOdometryConfig(source="kiss-icp", **cfg.lidar_odometry.model_dump()))
    try:  # OdometryError is a FrameError, as is a malformed message
        for _, msg in bag.messages(topic):
            odo.process(adapters.lidar_from_pointcloud2(msg, lidar_cfg, topic=topic))
        track = odo.track()
    except FrameError as exc:
        raise DataError(f"{source_name}: LiDAR odometry (kiss-icp) failed: {exc}") from exc
    return track.stamps, track.T_route_lidar @ invert(T_bl)


def _plan_single(source: Source, cfg: DataConfig, names: dict[str, str],
                 log: Callable[[str], None] | None = None) -> dict[str, Any]:
    from ltr2_cmr import bagio

    (path,) = source.bags
    by_topic = cfg.single_poses == "topic"
    pose_source = cfg.odom_topic if by_topic else "kiss-icp"
    bag = bagio.Bag(path)
    try:
        _require_topics(bag, [names["lidar_topic"], names["radar_topic"], cfg.tf_topic]
                        + ([cfg.odom_topic] if by_topic else []), "")
        T_bl = _extrinsic(bag, cfg, names["lidar_frame"])
        T_br = _extrinsic(bag, cfg, names["radar_frame"])
        l_st = bagio.topic_stamps(bag, names["lidar_topic"], source="header")
        r_st = bagio.topic_stamps(bag, names["radar_topic"], source="header")
        if by_topic:
            od_t, od_T, _ = bagio.read_odometry(bag, cfg.odom_topic)
        else:
            od_t, od_T = _lidar_odometry(bag, cfg, names, T_bl, source.name, len(l_st), log)
    finally:
        bag.close()
    if len(od_t) < 2:
        raise DataError(f"{source.name}: {pose_source} has fewer than 2 poses")
    lidx = np.flatnonzero((l_st >= od_t[0]) & (l_st <= od_t[-1]))[:: cfg.lidar_stride]
    ridx = np.flatnonzero((r_st >= od_t[0]) & (r_st <= od_t[-1]))
    matches = bagio.pair_by_time(l_st[lidx], r_st[ridx], cfg.max_dt_s, max_per_lidar=cfg.radar_per_lidar)
    flat = [(int(lidx[i]), int(ridx[j])) for i, js in matches for j in js]
    flat = [flat[i] for i in _thin(len(flat), cfg.max_pairs_per_source)]
    if not flat:
        raise DataError(f"{source.name}: no radar frame within {cfg.max_dt_s} s of a LiDAR frame")
    T_wl = bagio.interpolate_pose(od_t, od_T, l_st[[li for li, _ in flat]]) @ T_bl
    T_wr = bagio.interpolate_pose(od_t, od_T, r_st[[ri for _, ri in flat]]) @ T_br
    triples = [(li, ri, np.linalg.inv(T_wl[k]) @ T_wr[k]) for k, (li, ri) in enumerate(flat)]
    return {"triples": triples, "lidar_bag": path, "radar_bag": path, "lidar_stamps": l_st, "radar_stamps": r_st,
            "pose": (od_t, od_T, T_bl), "T_crop": np.linalg.inv(T_bl) @ T_br}


def _read_selected(bag_path: Path, topic: str, wanted: set[int], decode: Callable[[Any], Any]) -> dict[int, Any]:
    """Decode only the wanted messages of a topic, in one streaming pass."""
    from ltr2_cmr import bagio

    out: dict[int, Any] = {}
    if not wanted:
        return out
    last = max(wanted)
    with bagio.Bag(bag_path) as bag:
        for k, (conn, _, raw) in enumerate(bag.raw_messages(topic)):
            if k in wanted:
                out[k] = decode(bag.deserialize(conn, raw))
            if k >= last:
                break
    return out


def build_cache(source: Source, cfg: DataConfig, cache_dir: str | os.PathLike[str], *,
                progress: bool = False, log: Callable[[str], None] | None = None) -> SourceCache:
    """The cache of one source: reuse a complete one with the same key, else build it."""
    from ltr2_cmr import adapters, bagio
    from ltr2_cmr.deskew import deskew

    pre = load_data_preprocess_config(cfg)
    key = cache_key(source, cfg, pre)
    root = Path(cache_dir)
    final = root / f"{source.name}-{key}"
    if (final / "meta.json").is_file():
        return SourceCache(final)
    lidar_cfg, radar_cfg, names = _sensor_config(cfg)
    start = time.perf_counter()
    plan = (_plan_teach_repeat(source, cfg, names) if source.kind == "teach_repeat"
            else _plan_single(source, cfg, names, log))
    triples = plan["triples"]
    lidar_ids = sorted({li for li, _, _ in triples})
    radar_ids = sorted({ri for _, ri, _ in triples})
    l_pos = {k: n for n, k in enumerate(lidar_ids)}
    r_pos = {k: n for n, k in enumerate(radar_ids)}
    projector = CylindricalProjector.from_config(pre)
    pose_t, pose_T, T_bl = plan["pose"]
    pose_at = lambda ts: bagio.interpolate_pose(pose_t, pose_T, ts, clamp_s=0.2) @ T_bl  # noqa: E731

    radar_form = adapters.radar_from_pointcloud if cfg.radar_form == "pcl" else adapters.radar_from_pointcloud2
    radars = _read_selected(plan["radar_bag"], names["radar_topic"], set(radar_ids),
                            lambda m: radar_record(radar_form(m, radar_cfg, topic=names["radar_topic"]), pre))
    T_crop = plan["T_crop"]

    def lidar_decode(msg: Any) -> Any:
        frame = adapters.lidar_from_pointcloud2(msg, lidar_cfg, topic=names["lidar_topic"])
        if cfg.deskew:
            frame = deskew(frame, pose_at)
        return _lidar_record(frame, T_crop, pre, projector)

    lidars = _read_selected(plan["lidar_bag"], names["lidar_topic"], set(lidar_ids), lidar_decode)
    missing = set(lidar_ids) - set(lidars) or set(radar_ids) - set(radars)
    if missing:  # pragma: no cover - the index and the messages disagree
        raise DataError(f"{source.name}: messages {sorted(missing)[:5]} not found in the bag")

    def offsets(sizes: list[int]) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    arrays = {
        "lidar_offsets": offsets([len(lidars[k][0]) for k in lidar_ids]),
        "lidar_pix": np.concatenate([lidars[k][0] for k in lidar_ids]).astype(np.int32),
        "lidar_xyz": np.concatenate([lidars[k][1] for k in lidar_ids]).reshape(-1, 3).astype(np.float16),
        "lidar_int": np.concatenate([lidars[k][2] for k in lidar_ids]).astype(np.float16),
        "lidar_msg": np.asarray(lidar_ids, np.int64),
        "lidar_stamp": plan["lidar_stamps"][lidar_ids].astype(np.float64),
        "radar_offsets": offsets([len(radars[k][0]) for k in radar_ids]),
        "radar_xyz": np.concatenate([radars[k][0] for k in radar_ids]).reshape(-1, 3).astype(np.float32),
        "radar_val": np.concatenate([radars[k][1] for k in radar_ids]).astype(np.float32),
        "radar_dop": np.concatenate([radars[k][2] for k in radar_ids]).astype(np.float32),
        "radar_msg": np.asarray(radar_ids, np.int64),
        "radar_stamp": plan["radar_stamps"][radar_ids].astype(np.float64),
        "pair_lidar": np.asarray([l_pos[li] for li, _, _ in triples], np.int32),
        "pair_radar": np.asarray([r_pos[ri] for _, ri, _ in triples], np.int32),
        "T_true": np.stack([T for _, _, T in triples]).astype(np.float64),
        "T_crop": np.asarray(T_crop, np.float64),
    }
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{final.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for k, v in arrays.items():
        np.save(tmp / f"{k}.npy", v)
    seconds = time.perf_counter() - start
    meta = {"version": CACHE_VERSION, "key": key, "source": source.name, "kind": source.kind,
            "bags": [str(b) for b in source.bags], "pairs": len(triples), "lidar_frames": len(lidar_ids),
            "radar_frames": len(radar_ids), "image_shape": list(projector.shape),
            "preprocess": pre.model_dump(mode="json"), "data": cfg.model_dump(mode="json"),
            "names": names, "build_seconds": round(seconds, 2),
            "bytes": int(sum(v.nbytes for v in arrays.values()))}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    try:
        tmp.rename(final)
    except OSError:  # another process finished first
        shutil.rmtree(tmp, ignore_errors=True)
    if log:
        log(f"cache {final.name}: {len(triples)} pairs ({len(lidar_ids)} LiDAR, {len(radar_ids)} radar frames), "
            f"{meta['bytes'] / 1e6:.1f} MB, {seconds:.1f} s")
    return SourceCache(final)


# ----------------------------------------------------------------------------- samples


def draw_prior(T_true: np.ndarray, rng: np.random.Generator, aug: AugmentConfig, train: bool = False) -> np.ndarray:
    """``T_true`` perturbed in the radar's own frame: x, y and yaw by
    ``ltr2_cmr.pairing.perturb_prior`` (redrawn beyond ``max_t_m`` / ``max_yaw_deg``), then
    small z, roll and pitch. ``train``: ``aug.tracking_fraction`` of the draws use the
    tracking-sized sigmas."""
    from ltr2_core.metrics import relative_pose_error
    from ltr2_core.se3 import from_xyz_rpy

    sigma_t, sigma_yaw = aug.sigma_t_m, aug.sigma_yaw_deg
    if train and aug.tracking_fraction > 0 and rng.random() < aug.tracking_fraction:
        sigma_t, sigma_yaw = aug.tracking_sigma_t_m, aug.tracking_sigma_yaw_deg
    for _ in range(20):
        P = perturb_prior(T_true, rng, sigma_t, sigma_yaw, 0.0)
        t_err, yaw_err = relative_pose_error(T_true, P)
        if t_err <= aug.max_t_m and yaw_err <= aug.max_yaw_deg:
            break
    else:  # pragma: no cover - only with sigmas far above the limits
        P = T_true.copy()
    dz = rng.normal(0.0, aug.sigma_z_m) if aug.sigma_z_m > 0 else 0.0
    rp = np.deg2rad(rng.normal(0.0, aug.sigma_roll_pitch_deg, 2)) if aug.sigma_roll_pitch_deg > 0 else np.zeros(2)
    return P @ from_xyz_rpy((0.0, 0.0, dz), (rp[0], rp[1], 0.0))


def _chw(a: np.ndarray) -> torch.Tensor:
    a = np.asarray(a)
    a = np.moveaxis(a, -1, 0) if a.ndim == 3 else a[None]
    return torch.from_numpy(np.ascontiguousarray(a))


def _sample(lidar_geometry: np.ndarray, lidar_intensity: np.ndarray, lidar_mask: np.ndarray,
            radar_geometry: np.ndarray, radar_intensity: np.ndarray, radar_mask: np.ndarray,
            radar_doppler: np.ndarray, radar_points_l: np.ndarray, radar_values: np.ndarray,
            radar_doppler_points: np.ndarray, T_prior: np.ndarray, T_true: np.ndarray | None) -> dict[str, Any]:
    f32 = np.float32
    out: dict[str, Any] = {
        "lidar_geometry": _chw(lidar_geometry.astype(f32)),
        "lidar_intensity": _chw(lidar_intensity.astype(f32)),
        "lidar_mask": _chw(lidar_mask.astype(bool)),
        "radar_geometry": _chw(radar_geometry.astype(f32)),
        "radar_intensity": _chw(radar_intensity.astype(f32)),
        "radar_mask": _chw(radar_mask.astype(bool)),
        "radar_doppler": _chw(radar_doppler.astype(f32)),
        "radar_points": torch.from_numpy(np.ascontiguousarray(radar_points_l, dtype=f32).reshape(-1, 3)),
        "radar_point_values": torch.from_numpy(np.ascontiguousarray(radar_values, dtype=f32).reshape(-1)),
        "radar_point_doppler": torch.from_numpy(np.ascontiguousarray(radar_doppler_points, dtype=f32).reshape(-1)),
        "T_prior": torch.from_numpy(np.asarray(T_prior, f32)),
    }
    out["radar_point_valid"] = torch.ones(out["radar_points"].shape[0], dtype=torch.bool)
    if T_true is not None:
        T_true = np.asarray(T_true, np.float64)
        out["T_true"] = torch.from_numpy(T_true.astype(f32))
        out["T_delta"] = torch.from_numpy((T_true @ np.linalg.inv(np.asarray(T_prior, np.float64))).astype(f32))
    return out


def pair_to_tensors(pair: PreprocessedPair, T_true: np.ndarray | None = None) -> dict[str, Any]:
    """One preprocessed pair as a sample of the batch contract (no batch axis: images
    (C, H, W), points (M, 3)); ``T_prior`` is the pair's prior, and with ``T_true`` the
    sample also holds ``T_true`` and ``T_delta = T_true @ T_prior^-1``."""
    return _sample(pair.lidar_geometry, pair.lidar_intensity, pair.lidar_mask, pair.radar_geometry,
                   pair.radar_intensity, pair.radar_mask, pair.radar_doppler, pair.radar_points,
                   pair.radar_values, pair.radar_doppler_points, pair.T_l_r_prior, T_true)


POINT_KEYS = ("radar_points", "radar_point_values", "radar_point_doppler", "radar_point_valid")


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples batch first; radar point lists are zero-padded to the longest (at
    least one entry) with ``radar_point_valid`` False on the padding. Non-tensor entries
    (``meta``) become lists."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    m = max(1, max(int(s["radar_points"].shape[0]) for s in samples))
    out: dict[str, Any] = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        if key in POINT_KEYS:
            padded = []
            for v in vals:
                pad = torch.zeros((m, *v.shape[1:]), dtype=v.dtype)
                pad[: v.shape[0]] = v
                padded.append(pad)
            out[key] = torch.stack(padded)
        elif isinstance(vals[0], torch.Tensor):
            out[key] = torch.stack(vals)
        else:
            out[key] = vals
    return out


@dataclass
class _Item:
    source: int
    pair: int


@dataclass
class CMRDataset(torch.utils.data.Dataset):
    """Pairs of several source caches; the prior is drawn at load time.

    ``train=True``: a fresh prior per (seed, epoch, item) — call :meth:`set_epoch` before
    every epoch; ``train=False``: a fixed prior per (seed, item) whatever the epoch.
    """

    caches: list[SourceCache]
    augment: AugmentConfig
    preprocess: PreprocessConfig | None = None  #: default: the one the caches were built with
    train: bool = True
    seed: int = 0
    items: list[_Item] = field(default_factory=list)
    epoch: int = 0

    def __post_init__(self) -> None:
        if not self.items:
            self.items = [_Item(s, i) for s, c in enumerate(self.caches) for i in range(len(c))]
        self._projector: CylindricalProjector | None = None
        if self.preprocess is None:
            if not self.caches:
                raise DataError("a dataset needs at least one source cache")
            self.preprocess = PreprocessConfig(**self.caches[0].meta["preprocess"])
        for c in self.caches:
            if c.meta["preprocess"] != self.preprocess.model_dump(mode="json"):
                raise DataError(f"cache {c.path.name} was built with another preprocessing config")

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_projector"] = None
        return state

    @property
    def projector(self) -> CylindricalProjector:
        if self._projector is None:
            self._projector = CylindricalProjector.from_config(self.preprocess)
        return self._projector

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def subset(self, indices: Sequence[int], train: bool | None = None) -> CMRDataset:
        return CMRDataset(self.caches, self.augment, self.preprocess, self.train if train is None else train,
                          self.seed, [self.items[i] for i in indices], self.epoch)

    def __len__(self) -> int:
        return len(self.items)

    def prior_rng(self, index: int) -> np.random.Generator:
        it = self.items[index]
        if self.train:
            return np.random.default_rng([self.seed, 1, self.epoch, it.source, it.pair])
        return np.random.default_rng([self.seed, 2, it.source, it.pair])

    def __getitem__(self, index: int) -> dict[str, Any]:
        it = self.items[index]
        cache = self.caches[it.source]
        li, ri, T_true = cache.pair(it.pair)
        T_prior = draw_prior(T_true, self.prior_rng(index), self.augment, train=self.train)
        lg, lint, lmask = cache.lidar_images(li)
        pts, vals, dop = cache.radar_points(ri)
        pts_l = pts @ T_prior[:3, :3].T + T_prior[:3, 3]
        proj, idx = self.projector.project_with_index(pts_l, vals)
        dimg = np.zeros(self.projector.shape, np.float32)
        dimg[proj.mask] = dop[idx[proj.mask]]
        return _sample(lg, lint, lmask, proj.geometry, proj.intensity, proj.mask, dimg, pts_l, vals, dop,
                       T_prior, T_true)

    def tail_split(self, val_fraction: float) -> tuple[list[int], list[int]]:
        """Split by time within each source: the last ``val_fraction`` of its LiDAR frames
        (and every pair on them) are validation, the pairs before are training."""
        train_idx, val_idx = [], []
        for s, cache in enumerate(self.caches):
            ids = [n for n, it in enumerate(self.items) if it.source == s]
            if not ids:
                continue
            lidar = np.asarray(cache.arrays["pair_lidar"])[[self.items[n].pair for n in ids]]
            n_l = int(lidar.max()) + 1
            cut = n_l - max(1, int(round(val_fraction * n_l))) if val_fraction > 0 and n_l >= 2 else n_l
            for n, li in zip(ids, lidar, strict=True):
                (val_idx if li >= cut else train_idx).append(n)
        return train_idx, val_idx
