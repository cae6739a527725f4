"""Driver messages and dataset files -> :class:`~ltr2_core.frames.LidarFrame` / ``RadarFrame``.

No ROS imports: messages are duck-typed objects with the standard ``sensor_msgs`` field
names, so rospy messages and rosbags-deserialised ones both work (``data`` as ``bytes``
or a numpy ``uint8`` array; ``header.stamp`` as rosbags' ``sec``/``nanosec``, rospy's
``secs``/``nsecs`` or anything with ``to_sec()``).

Driver layouts (DESIGN.md §4):

- RoboSense ``rslidar_sdk`` PointCloud2, ``layout`` in the LiDAR config:
  ``XYZIRT`` (x y z intensity FLOAT32, ring UINT16 @16, timestamp FLOAT64 @18,
  point_step 26, unaligned), ``XYZI`` (point_step 16, no ring: the ring is the configured
  ring elevation nearest to each point's elevation) or ``generic`` (any point_step, the
  fields named by ``field_names``; ring / timestamp / intensity used where present).
  NaN returns are dropped; ``num_rings`` is the number of configured ring elevations.
- Oculii Eagle ``sensor_msgs/PointCloud`` (channels Doppler Range Power Alpha Beta) and
  the 17-field PointCloud2; any other PointCloud2 radar through ``field_names``. Doppler
  is multiplied by the config's ``doppler_sign`` to reach the project's sign (positive
  receding); every field / channel other than x y z Doppler Power goes, as published, to
  ``RadarFrame.extras`` (float64).

Config: the ``LidarConfig`` / ``RadarConfig`` pydantic models of :mod:`ltr2_core.sensors`,
or any object (or mapping) with those attribute names; missing ones take the defaults
of those models.

Dataset files (no header: ``stamp`` and ``frame_id`` are arguments):

- View-of-Delft radar ``.bin``: N x 7 float32 ``x y z RCS v_r v_r_compensated time``
  (radar frame x forward, y left, z up). The VoD docs call ``v_r`` "the relative radial
  velocity" and ``v_r_compensated`` the ego-motion compensated one, without stating the
  sign; like almost every automotive radar dataset it is read as positive receding
  (``doppler_sign=+1``). Not verified on the real data here: on a VoD frame driven
  forward, ``v_r - v_r_compensated`` of static points ahead must be negative if that holds.
  ``time`` is the scan id (0 current scan, -1, -2 ... in the accumulated variants).
- View-of-Delft LiDAR ``.bin``: N x 4 float32 ``x y z reflectance`` (Velodyne HDL-64).
- TJ4DRadSet radar ``.bin``: N x 8 float32 ``x y z V_r Range Power Alpha Beta`` (the
  maintainers' answer in TJRadarLab/TJ4DRadSet issue #2); the column map is a parameter.
  The sensor is an Oculii Eagle, so Power is read as SNR dB like our driver's.
- KITTI-style calib txt (``key: v1 v2 ...``; 12 values -> 4x4, 9 -> 3x3). In VoD,
  ``Tr_velo_to_cam`` of ``lidar/.../calib`` is ``T_camera_lidar`` and the one of
  ``radar/.../calib`` is ``T_camera_radar`` (both map sensor points into the camera).
- VoD per-frame pose JSON: three JSON objects, one a line, ``odomToCamera``,
  ``mapToCamera``, ``UTMToCamera`` (16 numbers, row-major). The devkit reads
  ``odomToCamera`` as ``T_odom_camera`` (maps camera points into odom), likewise the others.

Every failure raises :class:`~ltr2_core.frames.FrameError` with a one-line message;
empty or all-NaN clouds are not failures: they give 0-point frames.

Faulty values. A header stamp that is no time (missing, not finite, negative) raises
:class:`StampError` (a ``FrameError``; ``reason`` ``"invalid_stamp"``); a stamp of 0 is read
as 0 (ROS's "unset": the repeat node refuses it, an internal transport such as the
registration service may carry it). Points with a
non-finite per-point LiDAR time, and radar points with a non-finite power among points with a
finite one, are dropped (they cannot be deskewed / weighted); a radar frame whose power is
non-finite throughout (a layout without power, or a relay of one) keeps its points with power
NaN: the CMR then runs without intensity (``ltr2_cmr.preprocess.radar_has_power``). The
message readers take a ``counts`` mapping (e.g. a ``collections.Counter``) to which they add
the points dropped, by reason: ``nonfinite_time``, ``nonfinite_power``, and the frames whose
configured power field held no finite value, ``frames_without_power``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.frames import FrameError, LidarFrame, RadarFrame
from ltr2_core.layouts import channels_to_structured, cloud_to_structured

#: LiDAR layouts: required logical fields and the driver's point_step (None: any).
LIDAR_LAYOUTS: dict[str, tuple[tuple[str, ...], int | None]] = {
    "XYZIRT": (("x", "y", "z", "intensity", "ring", "timestamp"), 26),
    "XYZI": (("x", "y", "z", "intensity"), 16),
    "generic": (("x", "y", "z"), None),
}
DEFAULT_LIDAR_FIELDS: dict[str, str | None] = {
    "x": "x", "y": "y", "z": "z", "intensity": "intensity", "ring": "ring", "timestamp": "timestamp",
}
DEFAULT_RADAR_FIELDS: dict[str, str | None] = {
    "x": "x", "y": "y", "z": "z", "doppler": "Doppler", "power": "Power",
}
TIMESTAMP_MODES = ("absolute", "relative", "auto")
POWER_KINDS = ("snr_db", "rcs_dbsm")

#: View-of-Delft radar .bin columns.
VOD_RADAR_COLUMNS: tuple[str, ...] = ("x", "y", "z", "rcs", "v_r", "v_r_compensated", "time")
#: View-of-Delft LiDAR .bin columns.
VOD_LIDAR_COLUMNS: tuple[str, ...] = ("x", "y", "z", "reflectance")
#: TJ4DRadSet radar .bin: column of each quantity (N x 8 float32).
TJ4D_RADAR_COLUMNS: dict[str, int] = {
    "x": 0, "y": 1, "z": 2, "doppler": 3, "range": 4, "power": 5, "alpha": 6, "beta": 7,
}


#: what a message reader counts in ``counts`` (module doc, "Faulty values")
DROP_REASONS = ("nonfinite_time", "nonfinite_power", "frames_without_power")


class StampError(FrameError):
    """A message whose header stamp is no time: missing, not finite or negative."""

    reason = "invalid_stamp"


# ----------------------------------------------------------------------------- helpers
def stamp_to_sec(stamp: Any) -> float:
    """Seconds of a ROS time: rosbags (``sec``/``nanosec``), rospy (``secs``/``nsecs``,
    ``to_sec()``) or a plain number. A stamp that is not finite raises :class:`StampError`."""
    if stamp is None:
        raise StampError("message has no header stamp")
    try:
        if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
            t = int(stamp.sec) + int(stamp.nanosec) * 1e-9
        elif hasattr(stamp, "secs") and hasattr(stamp, "nsecs"):
            t = int(stamp.secs) + int(stamp.nsecs) * 1e-9
        elif hasattr(stamp, "to_sec"):
            t = float(stamp.to_sec())
        else:
            t = float(stamp)
    except (TypeError, ValueError, OverflowError):  # int(nan), float("abc")
        raise StampError(f"cannot read a time from {type(stamp).__name__} {stamp!r}") from None
    if not math.isfinite(t):
        raise StampError(f"header stamp {t} is not finite")
    return t


def _count(counts: MutableMapping[str, int] | None, key: str, n: int) -> None:
    if counts is not None and n:
        counts[key] = counts.get(key, 0) + int(n)


def _cfg(cfg: Any, key: str, default: Any) -> Any:
    if cfg is None:
        return default
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def _names(cfg: Any, defaults: Mapping[str, str | None]) -> dict[str, str | None]:
    given = _cfg(cfg, "field_names", None)
    out = dict(defaults)
    if given is None:
        return out
    if not isinstance(given, Mapping):
        given = given.model_dump() if hasattr(given, "model_dump") else vars(given)
    unknown = set(given) - set(defaults)
    if unknown:
        raise FrameError(f"unknown field_names keys {sorted(unknown)}; known: {list(defaults)}")
    out.update(given)
    return out


def _header(msg: Any, what: str) -> tuple[float, str]:
    """Stamp (s) and frame id of a message; :class:`StampError` for a stamp that is no time."""
    header = getattr(msg, "header", None)
    if header is None:
        raise FrameError(f"{what}: {type(msg).__name__} has no header")
    try:
        stamp = stamp_to_sec(getattr(header, "stamp", None))
    except StampError as exc:
        raise StampError(f"{what}: {exc}") from None
    if stamp < 0.0:
        raise StampError(f"{what}: header stamp {stamp:g} is negative")
    return stamp, str(getattr(header, "frame_id", ""))


def _check_frame(what: str, frame_id: str, cfg: Any, default_frame: str) -> None:
    if not _cfg(cfg, "check_frame_id", True):
        return
    expected = _cfg(cfg, "frame_id", default_frame)
    if expected and frame_id.lstrip("/") != str(expected).lstrip("/"):
        raise FrameError(f"{what}: expected frame '{expected}', got '{frame_id}'")


def _field_names_of(msg: Any) -> list[str]:
    out = []
    for f in getattr(msg, "fields", None) or ():
        out.append(str(f[0] if isinstance(f, tuple | list) else f.name))
    return out


def structured_from_pointcloud2(msg: Any, what: str = "PointCloud2") -> np.ndarray:
    """Flat numpy structured array of a PointCloud2 message (any field list).

    Wraps :func:`ltr2_core.layouts.cloud_to_structured`; raises :class:`FrameError` for
    a bad field list, point_step, row_step or data length.
    """
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        fields, data = msg.fields, msg.data
    except AttributeError as exc:
        raise FrameError(f"{what}: not a PointCloud2 ({exc})") from None
    nbytes = len(data)
    if height * width > 0:
        if point_step <= 0:
            raise FrameError(f"{what}: bad point_step {point_step}")
        if nbytes != height * row_step:
            raise FrameError(
                f"{what}: data has {nbytes} bytes, height {height} x row_step {row_step} "
                f"= {height * row_step} (width {width}, point_step {point_step})"
            )
    try:
        return cloud_to_structured(
            fields, point_step, data, height, width, row_step=row_step,
            is_bigendian=bool(getattr(msg, "is_bigendian", False)),
        )
    except ValueError as exc:
        raise FrameError(f"{what}: {exc}") from None


def _require(arr_names: Sequence[str], names: Mapping[str, str | None], needed: Sequence[str],
             what: str, kind: str = "field") -> None:
    for key in needed:
        name = names.get(key)
        if name is None or name not in arr_names:
            shown = name if name is not None else f"<{key}: none configured>"
            raise FrameError(f"{what} has no {kind} '{shown}'; {kind}s: {','.join(arr_names)}")


def _finite_xyz(arr: np.ndarray, names: Mapping[str, str | None]) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.stack([np.asarray(arr[names[k]], dtype=np.float64) for k in ("x", "y", "z")], axis=-1)
    xyz = xyz.reshape(-1, 3)
    keep = np.isfinite(xyz).all(axis=1)
    return xyz, keep


def ring_from_elevation(points: np.ndarray, ring_elevations_deg: Sequence[float]) -> np.ndarray:
    """Index (in the given order) of the ring elevation nearest to each point's elevation."""
    el = np.asarray(ring_elevations_deg, dtype=np.float64).reshape(-1)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if el.size == 0:
        raise FrameError("no ring elevations configured")
    elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    order = np.argsort(el, kind="stable")
    srt = el[order]
    hi = np.clip(np.searchsorted(srt, elev), 1, max(srt.size - 1, 1))
    lo = hi - 1
    if srt.size == 1:
        return np.zeros(pts.shape[0], dtype=np.int64)
    nearest = np.where(np.abs(elev - srt[lo]) <= np.abs(srt[hi] - elev), lo, hi)
    return order[nearest].astype(np.int64)


# ----------------------------------------------------------------------------- LiDAR
def lidar_from_pointcloud2(msg: Any, cfg: Any = None, *, topic: str | None = None,
                           counts: MutableMapping[str, int] | None = None) -> LidarFrame:
    """One LiDAR PointCloud2 (rslidar_sdk XYZIRT / XYZI, or generic) -> ``LidarFrame``.

    ``cfg`` gives ``layout``, ``frame_id`` (checked when ``check_frame_id``),
    ``field_names``, ``ring_elevations_deg`` (ring of XYZI points, ``num_rings``),
    ``timestamp_mode`` (``absolute``: the field is UNIX seconds, as rslidar_sdk writes;
    ``relative``: seconds after the header stamp; ``auto``: absolute when the values lie
    within an hour of the header stamp) and ``timestamp_scale`` (field units -> s).
    ``topic`` (default ``cfg.topic``) only names the cloud in error messages. Points with a
    non-finite time are dropped, counted in ``counts["nonfinite_time"]``.
    """
    topic = topic or _cfg(cfg, "topic", "?")
    what = f"PointCloud2 on {topic}"
    layout = _cfg(cfg, "layout", "XYZIRT")
    if layout not in LIDAR_LAYOUTS:
        raise FrameError(f"{what}: unknown lidar layout {layout!r}; use one of {list(LIDAR_LAYOUTS)}")
    required, point_step = LIDAR_LAYOUTS[layout]
    names = _names(cfg, DEFAULT_LIDAR_FIELDS)
    stamp, frame_id = _header(msg, what)
    _check_frame(what, frame_id, cfg, "rslidar")
    present = _field_names_of(msg)
    _require(present, names, required, what)
    if point_step is not None and int(msg.point_step) != point_step:
        raise FrameError(f"{what}: point_step {int(msg.point_step)}, layout {layout} has {point_step}")
    arr = structured_from_pointcloud2(msg, what)

    xyz, keep = _finite_xyz(arr, names)
    ts_name = names.get("timestamp")
    if ts_name is not None and ts_name in present:  # a point without a time cannot be deskewed
        timed = np.isfinite(np.asarray(arr[ts_name], dtype=np.float64).reshape(-1))
        _count(counts, "nonfinite_time", int(np.count_nonzero(keep & ~timed)))
        keep &= timed
    pts = xyz[keep]

    def column(key: str) -> np.ndarray | None:
        name = names.get(key)
        if name is None or name not in present:
            return None
        return np.asarray(arr[name]).reshape(-1)[keep]

    inten = column("intensity")
    intensity = np.zeros(len(pts)) if inten is None else inten.astype(np.float64)

    elevations = _cfg(cfg, "ring_elevations_deg", None)
    num_rings = int(_cfg(cfg, "num_rings", None) or (len(elevations) if elevations else 0)) or None
    ring_col = column("ring")
    if ring_col is not None:
        ring: np.ndarray | None = ring_col.astype(np.int64)
    elif elevations:
        ring = ring_from_elevation(pts, elevations)
    else:
        ring = None

    ts_col = column("timestamp")
    timestamps = None
    if ts_col is not None:
        mode = _cfg(cfg, "timestamp_mode", "absolute")
        if mode not in TIMESTAMP_MODES:
            raise FrameError(f"{what}: unknown timestamp_mode {mode!r}; use one of {list(TIMESTAMP_MODES)}")
        ts = ts_col.astype(np.float64) * float(_cfg(cfg, "timestamp_scale", 1.0))
        if mode == "auto":
            mode = "absolute" if ts.size == 0 or abs(float(np.median(ts)) - stamp) < 3600.0 else "relative"
        timestamps = ts if mode == "absolute" else stamp + ts

    return LidarFrame(stamp=stamp, points=pts, intensity=intensity,
                      frame_id=frame_id.lstrip("/") or str(_cfg(cfg, "frame_id", "rslidar")),
                      ring=ring, timestamps=timestamps, num_rings=num_rings)


# ----------------------------------------------------------------------------- radar
def _power_keep(power: np.ndarray, keep: np.ndarray, counts: MutableMapping[str, int] | None) -> np.ndarray:
    """``keep`` without the points whose power is not finite, when some kept point has a finite
    one; all of them non-finite: a frame without power readings (module doc), kept whole."""
    finite = np.isfinite(power)
    if not keep.any():
        return keep
    if not finite[keep].any():
        _count(counts, "frames_without_power", 1)
        return keep
    _count(counts, "nonfinite_power", int(np.count_nonzero(keep & ~finite)))
    return keep & finite


def _radar_frame(arr: np.ndarray, present: Sequence[str], names: Mapping[str, str | None], cfg: Any,
                 stamp: float, frame_id: str, what: str, counts: MutableMapping[str, int] | None) -> RadarFrame:
    xyz, keep = _finite_xyz(arr, names)
    doppler = np.asarray(arr[names["doppler"]], dtype=np.float64).reshape(-1)
    keep &= np.isfinite(doppler)
    sign = float(_cfg(cfg, "doppler_sign", 1.0))
    if sign not in (1.0, -1.0):
        raise FrameError(f"{what}: doppler_sign must be +1 or -1, not {sign}")
    power_kind = _cfg(cfg, "power_kind", "snr_db")
    if power_kind not in POWER_KINDS:
        raise FrameError(f"{what}: unknown power_kind {power_kind!r}; use one of {list(POWER_KINDS)}")
    power_name = names.get("power")
    if power_name is None:  # a layout without power: the CMR runs without intensity
        power = np.full(int(keep.sum()), np.nan)
    else:
        raw_power = np.asarray(arr[power_name], dtype=np.float64).reshape(-1)
        keep = _power_keep(raw_power, keep, counts)
        power = raw_power[keep]
    used = {names[k] for k in ("x", "y", "z", "doppler", "power") if names.get(k) is not None}
    extras = {n: np.asarray(arr[n], dtype=np.float64)[keep] for n in present if n not in used}
    return RadarFrame(stamp=stamp, points=xyz[keep], doppler=sign * doppler[keep], power_db=power,
                      frame_id=frame_id.lstrip("/") or str(_cfg(cfg, "frame_id", "oculii")),
                      power_kind=power_kind, extras=extras)


def _radar_required(names: Mapping[str, str | None]) -> list[str]:
    return ["doppler"] + (["power"] if names.get("power") is not None else [])


def radar_from_pointcloud(msg: Any, cfg: Any = None, *, topic: str | None = None,
                          counts: MutableMapping[str, int] | None = None) -> RadarFrame:
    """Oculii ``sensor_msgs/PointCloud`` (points + channels Doppler Range Power Alpha Beta).

    Channel names come from ``cfg.field_names`` (``doppler``, ``power``; x y z are the
    points); every other channel lands in ``extras``. ``topic`` (default ``cfg.topic``)
    names the message in errors; ``counts`` gets the dropped points (module doc).
    """
    topic = topic or _cfg(cfg, "topic", "?")
    what = f"PointCloud on {topic}"
    stamp, frame_id = _header(msg, what)
    _check_frame(what, frame_id, cfg, "oculii")
    points = getattr(msg, "points", None)
    channels = getattr(msg, "channels", None)
    if points is None or channels is None:
        raise FrameError(f"{what}: not a PointCloud (needs points and channels)")
    names = {**_names(cfg, DEFAULT_RADAR_FIELDS), "x": "x", "y": "y", "z": "z"}
    chans = [(str(c.name), c.values) for c in channels]
    present = [name for name, _ in chans]
    _require(present, names, _radar_required(names), what, "channel")
    xyz = np.array([(p.x, p.y, p.z) for p in points], dtype=np.float64).reshape(-1, 3)
    try:  # Point32 and ChannelFloat32 are float32: nothing is lost
        arr = channels_to_structured(xyz, chans)
    except ValueError as exc:
        raise FrameError(f"{what}: {exc}") from None
    return _radar_frame(arr, present, names, cfg, stamp, frame_id, what, counts)


def radar_from_pointcloud2(msg: Any, cfg: Any = None, *, topic: str | None = None,
                           counts: MutableMapping[str, int] | None = None) -> RadarFrame:
    """Oculii 17-field PointCloud2 (or any PointCloud2 radar named by ``cfg.field_names``).

    ``topic`` defaults to ``cfg.topic_pcl2`` and only names the message in errors; ``counts``
    gets the dropped points (module doc).
    """
    topic = topic or _cfg(cfg, "topic_pcl2", None) or _cfg(cfg, "topic", "?")
    what = f"PointCloud2 on {topic}"
    stamp, frame_id = _header(msg, what)
    _check_frame(what, frame_id, cfg, "oculii")
    names = _names(cfg, DEFAULT_RADAR_FIELDS)
    present = _field_names_of(msg)
    _require(present, names, ["x", "y", "z", *_radar_required(names)], what)
    arr = structured_from_pointcloud2(msg, what)
    return _radar_frame(arr, present, names, cfg, stamp, frame_id, what, counts)


# ----------------------------------------------------------------------------- datasets
def _read_bin(path: str | os.PathLike[str], ncols: int, what: str) -> np.ndarray:
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise FrameError(f"{what} {p}: {exc.strerror or exc}") from None
    if size % (4 * ncols):
        raise FrameError(f"{what} {p}: {size} bytes is not a whole number of {ncols} x float32 rows "
                         f"({4 * ncols} B)")
    return np.fromfile(p, dtype="<f4").reshape(-1, ncols).astype(np.float64)


def read_vod_radar(path: str | os.PathLike[str], *, doppler_sign: float = 1.0, velocity: str = "v_r",
                   stamp: float = 0.0, frame_id: str = "radar") -> RadarFrame:
    """View-of-Delft radar ``.bin`` (N x 7 float32) -> ``RadarFrame``.

    ``velocity``: ``"v_r"`` (relative radial velocity, what the radar measures: default)
    or ``"v_r_compensated"``; times ``doppler_sign`` (VoD is taken as positive receding,
    see the module docstring). ``power_db`` is the RCS (dBsm); extras: the other velocity
    column and ``time`` (scan id, 0 = current scan).
    """
    if velocity not in ("v_r", "v_r_compensated"):
        raise FrameError(f"velocity must be 'v_r' or 'v_r_compensated', not {velocity!r}")
    a = _read_bin(path, len(VOD_RADAR_COLUMNS), "VoD radar file")
    col = {n: a[:, i] for i, n in enumerate(VOD_RADAR_COLUMNS)}
    other = "v_r_compensated" if velocity == "v_r" else "v_r"
    keep = _power_keep(col["rcs"], np.isfinite(a[:, :3]).all(axis=1) & np.isfinite(col[velocity]), None)
    return RadarFrame(
        stamp=float(stamp), points=a[keep, :3], doppler=float(doppler_sign) * col[velocity][keep],
        power_db=col["rcs"][keep], frame_id=frame_id, power_kind="rcs_dbsm",
        extras={other: float(doppler_sign) * col[other][keep], "time": col["time"][keep]},
    )


def read_vod_lidar(path: str | os.PathLike[str], *, stamp: float = 0.0, frame_id: str = "lidar",
                   num_rings: int | None = 64,
                   ring_elevations_deg: Sequence[float] | None = None) -> LidarFrame:
    """View-of-Delft LiDAR ``.bin`` (N x 4 float32 x y z reflectance) -> ``LidarFrame``.

    No ring or per-point time in the file (the scans are already deskewed); with
    ``ring_elevations_deg`` the ring is the nearest elevation's index.
    """
    a = _read_bin(path, len(VOD_LIDAR_COLUMNS), "VoD LiDAR file")
    a = a[np.isfinite(a[:, :3]).all(axis=1)]
    ring = ring_from_elevation(a[:, :3], ring_elevations_deg) if ring_elevations_deg else None
    return LidarFrame(stamp=float(stamp), points=a[:, :3], intensity=a[:, 3], frame_id=frame_id, ring=ring,
                      num_rings=num_rings)


def read_tj4d_radar(path: str | os.PathLike[str], *, columns: Mapping[str, int] | None = None,
                    num_columns: int = 8, doppler_sign: float = 1.0, power_kind: str = "snr_db",
                    stamp: float = 0.0, frame_id: str = "radar") -> RadarFrame:
    """TJ4DRadSet radar ``.bin`` (N x ``num_columns`` float32) -> ``RadarFrame``.

    ``columns`` maps quantities to column indices (default :data:`TJ4D_RADAR_COLUMNS`:
    x y z V_r Range Power Alpha Beta); it must name x, y, z, doppler and power, every
    other entry (e.g. ``{"v_r_compensated": 8}`` with ``num_columns=9``) goes to extras,
    values as stored. Doppler times ``doppler_sign`` (Oculii: positive receding).
    """
    cols = dict(TJ4D_RADAR_COLUMNS if columns is None else columns)
    missing = [k for k in ("x", "y", "z", "doppler", "power") if k not in cols]
    if missing:
        raise FrameError(f"TJ4D column map lacks {missing}; it has {sorted(cols)}")
    bad = {k: v for k, v in cols.items() if not 0 <= int(v) < num_columns}
    if bad:
        raise FrameError(f"TJ4D columns {bad} outside 0..{num_columns - 1}")
    if power_kind not in POWER_KINDS:
        raise FrameError(f"unknown power_kind {power_kind!r}; use one of {list(POWER_KINDS)}")
    a = _read_bin(path, num_columns, "TJ4D radar file")
    xyz = a[:, [cols["x"], cols["y"], cols["z"]]]
    doppler = a[:, cols["doppler"]]
    keep = _power_keep(a[:, cols["power"]], np.isfinite(xyz).all(axis=1) & np.isfinite(doppler), None)
    extras = {k: a[keep, int(v)] for k, v in cols.items() if k not in ("x", "y", "z", "doppler", "power")}
    return RadarFrame(stamp=float(stamp), points=xyz[keep], doppler=float(doppler_sign) * doppler[keep],
                      power_db=a[keep, cols["power"]], frame_id=frame_id, power_kind=power_kind, extras=extras)


def _text_of(path_or_text: str | os.PathLike[str]) -> tuple[str, str]:
    """(text, name for messages) of a path, or of a string that is the content itself."""
    if isinstance(path_or_text, str):
        s = path_or_text
        looks_like_text = "\n" in s or s.lstrip().startswith("{") or len(s) > 4096
        if not looks_like_text and ":" in s:
            try:
                looks_like_text = not Path(s).exists()
            except OSError:
                looks_like_text = True
        if looks_like_text:
            return s, "calib/pose text"
    p = Path(path_or_text)
    try:
        return p.read_text(), str(p)
    except OSError as exc:
        raise FrameError(f"{p}: {exc.strerror or exc}") from None


def parse_kitti_calib(path_or_text: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """KITTI-style calibration (``key: numbers`` lines; a path or the text itself).

    12 numbers (3x4, e.g. ``P2``, ``Tr_velo_to_cam``) become a 4x4 with ``[0 0 0 1]``
    appended, 9 a 3x3 (``R0_rect``), other counts a flat array; keys without numbers
    (VoD's empty ``Tr_imu_to_velo:``) are left out.
    """
    text, src = _text_of(path_or_text)
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise FrameError(f"{src} line {lineno}: expected 'key: numbers', got {line[:40]!r}")
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise FrameError(f"{src} line {lineno}: non-numeric value in {key.strip()!r}") from None
        if vals.size == 0:
            continue
        if vals.size == 12:
            vals = np.vstack([vals.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
        elif vals.size == 9:
            vals = vals.reshape(3, 3)
        elif vals.size == 16:
            vals = vals.reshape(4, 4)
        out[key.strip()] = vals
    return out


def read_vod_calib_transform(path_or_text: str | os.PathLike[str], key: str = "Tr_velo_to_cam") -> np.ndarray:
    """``T_camera_sensor`` (4x4) of a VoD calib file: its ``Tr_velo_to_cam``."""
    calib = parse_kitti_calib(path_or_text)
    if key not in calib or calib[key].shape != (4, 4):
        raise FrameError(f"calib has no 3x4 '{key}'; keys: {','.join(calib)}")
    return calib[key]


def vod_T_lidar_radar(lidar_calib: str | os.PathLike[str], radar_calib: str | os.PathLike[str]) -> np.ndarray:
    """``T_lidar_radar`` from VoD's LiDAR and radar calib files (both ``T_camera_*``)."""
    T_cam_lidar = read_vod_calib_transform(lidar_calib)
    T_cam_radar = read_vod_calib_transform(radar_calib)
    return np.linalg.inv(T_cam_lidar) @ T_cam_radar


def read_vod_pose(path_or_text: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """VoD per-frame pose JSON -> ``{key: 4x4}`` (``odomToCamera``, ``mapToCamera``, ``UTMToCamera``).

    Accepts VoD's one-object-a-line files and a single JSON object; every value holding
    16 numbers (flat row-major or 4x4 nested) is returned as a float64 4x4. ``xToCamera``
    is ``T_x_camera`` (maps camera points into frame x), as the VoD devkit uses it.
    """
    text, src = _text_of(path_or_text)
    objs: list[Any] = []
    try:
        objs = [json.loads(text)]
    except json.JSONDecodeError:
        for lineno, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    objs.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise FrameError(f"{src} line {lineno}: bad JSON ({exc.msg})") from None
    out: dict[str, np.ndarray] = {}
    for obj in objs:
        if not isinstance(obj, dict):
            raise FrameError(f"{src}: expected JSON objects, got {type(obj).__name__}")
        for key, val in obj.items():
            try:
                m = np.asarray(val, dtype=np.float64)
            except (TypeError, ValueError):
                continue
            if m.size == 16:
                out[key] = m.reshape(4, 4)
    if not out:
        raise FrameError(f"{src}: no 4x4 pose (16 numbers) in the JSON")
    return out
