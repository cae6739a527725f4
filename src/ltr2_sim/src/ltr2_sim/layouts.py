"""Binary layouts of the real drivers' point clouds, in pure numpy (no ROS imports).

These functions turn the simulator's records (:mod:`ltr2_sim.types`) into the exact byte
layouts that the real ROS 1 drivers publish, and parse any ``sensor_msgs/PointCloud2``
buffer back into a numpy structured array. They are shared by the bag writer, the live
sim node and (through :func:`cloud_to_structured`) the driver adapters.

Layouts (DESIGN.md §4):

- RoboSense ``rslidar_sdk`` (``/rslidar_points``, frame ``rslidar``):
  ``XYZIRT``: x, y, z, intensity float32 at 0, 4, 8, 12; ring uint16 at 16; timestamp
  float64 at 18; point_step 26, *unaligned*. ``XYZI``: 4 float32, point_step 16.
  With the driver's default ``ros_send_by_rows: false`` the cloud has ``width`` = rings
  and ``height`` = columns, the buffer ordered column by column, ring within column.
  With ``ros_send_by_rows: true`` it has ``height`` = rings, ``width`` = columns, ordered
  ring by ring. ``dense_points: true`` drops NaN returns (``height`` 1, ``is_dense``).
- Oculii Eagle: ``sensor_msgs/PointCloud2`` (``/radar_enhanced_pcl2``) with 17 float32
  fields (point_step 68, height 1), and ``sensor_msgs/PointCloud`` (``/radar_enhanced_pcl``)
  with channels Doppler, Range, Power, Alpha, Beta.

Fields are plain ``(name, offset, datatype, count)`` tuples with the
``sensor_msgs/PointField`` datatype codes below.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np

from .types import SIM_EPOCH, LidarScan, RadarScan

# sensor_msgs/PointField datatype codes
INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

#: PointField datatype code -> numpy scalar type (little endian; ``is_bigendian`` flips it).
DATATYPE_TO_NUMPY: dict[int, str] = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}
DATATYPE_SIZE: dict[int, int] = {k: np.dtype(v).itemsize for k, v in DATATYPE_TO_NUMPY.items()}

#: (name, offset, datatype, count)
Field = tuple[str, int, int, int]

RSLIDAR_XYZIRT_FIELDS: tuple[Field, ...] = (
    ("x", 0, FLOAT32, 1),
    ("y", 4, FLOAT32, 1),
    ("z", 8, FLOAT32, 1),
    ("intensity", 12, FLOAT32, 1),
    ("ring", 16, UINT16, 1),
    ("timestamp", 18, FLOAT64, 1),
)
RSLIDAR_XYZIRT_POINT_STEP = 26

RSLIDAR_XYZI_FIELDS: tuple[Field, ...] = RSLIDAR_XYZIRT_FIELDS[:4]
RSLIDAR_XYZI_POINT_STEP = 16

LIDAR_LAYOUTS: dict[str, tuple[tuple[Field, ...], int]] = {
    "XYZIRT": (RSLIDAR_XYZIRT_FIELDS, RSLIDAR_XYZIRT_POINT_STEP),
    "XYZI": (RSLIDAR_XYZI_FIELDS, RSLIDAR_XYZI_POINT_STEP),
}

OCULII_PCL2_FIELD_NAMES: tuple[str, ...] = (
    "x",
    "y",
    "z",
    "Doppler",
    "Range",
    "Power",
    "Alpha",
    "Beta",
    "rangeAccu",
    "aziAccu",
    "eleAccu",
    "dopplerAccu",
    "recoveredSpeed",
    "dotFlags",
    "denoiseFlag",
    "historyFrameFlag",
    "dopplerCorrectionFlag",
)
OCULII_PCL2_FIELDS: tuple[Field, ...] = tuple(
    (name, 4 * i, FLOAT32, 1) for i, name in enumerate(OCULII_PCL2_FIELD_NAMES)
)
OCULII_PCL2_POINT_STEP = 68

#: Channel names of the Oculii ``sensor_msgs/PointCloud`` (``/radar_enhanced_pcl``).
OCULII_PCL_CHANNELS: tuple[str, ...] = ("Doppler", "Range", "Power", "Alpha", "Beta")


class Cloud2(NamedTuple):
    """Everything of a ``sensor_msgs/PointCloud2`` except the header."""

    height: int
    width: int
    fields: tuple[Field, ...]
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool = False


class ChannelCloud(NamedTuple):
    """Everything of a ``sensor_msgs/PointCloud`` except the header."""

    points: np.ndarray  #: (N, 3) float32
    channels: tuple[tuple[str, np.ndarray], ...]  #: (name, (N,) float32 values)


def fields_to_dtype(
    fields: Iterable[Any], point_step: int, *, is_bigendian: bool = False
) -> np.dtype:
    """Packed numpy structured dtype for a PointCloud2 field list.

    ``fields`` holds ``(name, offset, datatype, count)`` tuples or objects with those
    attributes (``sensor_msgs/PointField`` from rospy or rosbags). Offsets may be
    unaligned; ``count > 1`` becomes a subarray field. Raises ``ValueError`` for unknown
    datatypes, duplicate names or fields that do not fit in ``point_step``.
    """
    order = ">" if is_bigendian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    for f in fields:
        name, offset, datatype, count = _field_tuple(f)
        if datatype not in DATATYPE_TO_NUMPY:
            raise ValueError(f"field {name!r}: unknown PointField datatype {datatype}")
        if name in names:
            raise ValueError(f"duplicate field name {name!r}")
        count = max(int(count), 1)
        end = offset + DATATYPE_SIZE[datatype] * count
        if offset < 0 or end > point_step:
            raise ValueError(
                f"field {name!r} (offset {offset}, {count} x {DATATYPE_SIZE[datatype]} B) "
                f"does not fit in point_step {point_step}"
            )
        base = np.dtype(order + DATATYPE_TO_NUMPY[datatype])
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(offset))
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)}
    )


def cloud_to_structured(
    fields: Iterable[Any],
    point_step: int,
    data: bytes | bytearray | memoryview | np.ndarray,
    height: int,
    width: int,
    *,
    row_step: int | None = None,
    is_bigendian: bool = False,
    copy: bool = True,
) -> np.ndarray:
    """Parse a PointCloud2 buffer into a flat ``(height * width,)`` structured array.

    Generic over any field list (see :func:`fields_to_dtype`), including unaligned
    offsets and padding between points or at the end of rows (``row_step`` larger than
    ``width * point_step``). Point ``i`` is row ``i // width``, column ``i % width``.
    With ``copy=False`` (and no row padding) the result is a read-only view on ``data``.
    """
    dtype = fields_to_dtype(fields, point_step, is_bigendian=is_bigendian)
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1).view(np.uint8)
    height, width, point_step = int(height), int(width), int(point_step)
    row_step = width * point_step if row_step is None else int(row_step)
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} < width {width} x point_step {point_step}")
    n = height * width
    if n == 0:
        return np.zeros(0, dtype=dtype)
    needed = (height - 1) * row_step + width * point_step
    if buf.size < needed:
        raise ValueError(f"data has {buf.size} bytes, the cloud needs {needed}")
    if row_step == width * point_step:
        out = np.frombuffer(buf, dtype=dtype, count=n)
        return out.copy() if copy else out
    rows = [
        np.frombuffer(buf, dtype=dtype, count=width, offset=r * row_step) for r in range(height)
    ]
    return np.concatenate(rows)


def structured_to_xyz(cloud: np.ndarray) -> np.ndarray:
    """(N, 3) float32 x, y, z of a structured cloud."""
    return np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=-1).astype(np.float32, copy=False)


def lidar_scan_to_cloud(
    scan: LidarScan,
    layout: str = "XYZIRT",
    width_is_rings: bool = True,
    *,
    dense: bool = False,
    epoch: float = SIM_EPOCH,
) -> Cloud2:
    """The rslidar_sdk PointCloud2 body of one sweep.

    ``width_is_rings=True`` (driver default, ``ros_send_by_rows: false``): height =
    columns, width = rings, buffer column by column with ring 0 first in each column.
    ``width_is_rings=False`` (``ros_send_by_rows: true``): height = rings, width =
    columns, buffer ring by ring. NaN returns are kept (``is_dense`` False) unless
    ``dense=True`` (``dense_points: true``): then they are dropped, height is 1 and the
    remaining points keep column-major order. ``ring`` is the ring index of the scan;
    ``timestamp`` is the column's absolute UNIX time, ``epoch + column_times[c]``.
    """
    try:
        fields, point_step = LIDAR_LAYOUTS[layout]
    except KeyError:
        known = list(LIDAR_LAYOUTS)
        raise ValueError(f"unknown lidar layout {layout!r}; use one of {known}") from None
    pts = np.asarray(scan.points, dtype=np.float32)
    n_cols, n_rings = int(pts.shape[0]), int(pts.shape[1])
    dtype = fields_to_dtype(fields, point_step)
    arr = np.empty((n_cols, n_rings), dtype=dtype)
    arr["x"] = pts[..., 0]
    arr["y"] = pts[..., 1]
    arr["z"] = pts[..., 2]
    arr["intensity"] = np.asarray(scan.intensity, dtype=np.float32)
    if layout == "XYZIRT":
        arr["ring"] = np.arange(n_rings, dtype=np.uint16)[None, :]
        col_t = np.asarray(scan.column_times, dtype=np.float64)
        arr["timestamp"] = (epoch + col_t)[:, None]
    if dense:
        valid = np.isfinite(pts).all(axis=-1).reshape(-1)
        flat = arr.reshape(-1)[valid]
        return Cloud2(1, int(flat.size), fields, point_step, int(flat.size) * point_step,
                      flat.tobytes(), True)
    if width_is_rings:
        height, width = n_cols, n_rings
    else:
        arr = arr.T  # (rings, columns)
        height, width = n_rings, n_cols
    data = np.ascontiguousarray(arr).tobytes()
    return Cloud2(height, width, fields, point_step, width * point_step, data, False)


def radar_scan_to_cloud2(scan: RadarScan) -> Cloud2:
    """The Oculii 17-field PointCloud2 body (height 1, width N, point_step 68).

    ``recoveredSpeed`` repeats Doppler; the flag fields are 0.
    """
    n = len(scan)
    cols = np.zeros((n, len(OCULII_PCL2_FIELD_NAMES)), dtype="<f4")
    xyz = np.asarray(scan.xyz, dtype=np.float32).reshape(n, 3)
    cols[:, 0:3] = xyz
    cols[:, 3] = scan.doppler
    cols[:, 4] = scan.range
    cols[:, 5] = scan.power_db
    cols[:, 6] = scan.alpha_deg
    cols[:, 7] = scan.beta_deg
    cols[:, 8] = scan.range_accu
    cols[:, 9] = scan.azi_accu
    cols[:, 10] = scan.ele_accu
    cols[:, 11] = scan.doppler_accu
    cols[:, 12] = scan.doppler
    return Cloud2(1, n, OCULII_PCL2_FIELDS, OCULII_PCL2_POINT_STEP, n * OCULII_PCL2_POINT_STEP,
                  cols.tobytes(), True)


def radar_scan_to_channels(scan: RadarScan) -> ChannelCloud:
    """The Oculii ``sensor_msgs/PointCloud`` body: points and 5 float32 channels."""
    n = len(scan)
    values = (scan.doppler, scan.range, scan.power_db, scan.alpha_deg, scan.beta_deg)
    return ChannelCloud(
        np.asarray(scan.xyz, dtype=np.float32).reshape(n, 3),
        tuple(
            (name, np.asarray(v, dtype=np.float32).reshape(n))
            for name, v in zip(OCULII_PCL_CHANNELS, values, strict=True)
        ),
    )


def channels_to_structured(
    points: np.ndarray, channels: Sequence[tuple[str, Sequence[float] | np.ndarray]]
) -> np.ndarray:
    """Parse a ``sensor_msgs/PointCloud`` (points + named channels) into a structured array.

    Fields x, y, z and one float32 field per channel; every channel must have one value per
    point (``ValueError`` otherwise).
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    names = ["x", "y", "z"] + [str(name) for name, _ in channels]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate channel names in {names}")
    out = np.zeros(pts.shape[0], dtype=[(name, "<f4") for name in names])
    out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for name, vals in channels:
        v = np.asarray(vals, dtype=np.float32).reshape(-1)
        if v.size != pts.shape[0]:
            raise ValueError(f"channel {name!r} has {v.size} values for {pts.shape[0]} points")
        out[str(name)] = v
    return out


def _field_tuple(f: Any) -> Field:
    if isinstance(f, tuple | list):
        name, offset, datatype, count = f
    else:
        name, offset, datatype, count = f.name, f.offset, f.datatype, f.count
    return str(name), int(offset), int(datatype), int(count)
