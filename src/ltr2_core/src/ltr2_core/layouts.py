"""Binary layouts of the real drivers' point clouds, in pure numpy (no ROS imports).

The field lists, point steps and channel names the real ROS 1 drivers publish, and a parser
of any ``sensor_msgs/PointCloud2`` buffer (and ``sensor_msgs/PointCloud`` channels) into a
numpy structured array. They are facts of the drivers: the driver adapters read with them,
and the simulator writes its records in them.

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
