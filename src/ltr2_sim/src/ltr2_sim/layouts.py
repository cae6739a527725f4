"""The simulator's records (:mod:`ltr2_sim.types`) in the real drivers' byte layouts.

The layouts themselves (field lists, point steps, channel names) and the parser back are the
drivers' facts, in :mod:`ltr2_core.layouts`; these functions pack a simulated sweep or radar
scan into them, for the bag writer and the live sim node.
"""

from __future__ import annotations

import numpy as np

from ltr2_core.layouts import (
    LIDAR_LAYOUTS,
    OCULII_PCL2_FIELD_NAMES,
    OCULII_PCL2_FIELDS,
    OCULII_PCL2_POINT_STEP,
    OCULII_PCL_CHANNELS,
    ChannelCloud,
    Cloud2,
    fields_to_dtype,
)

from .types import SIM_EPOCH, LidarScan, RadarScan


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
