"""Driver adapters (ltr2_cmr.adapters) and bag reading (ltr2_cmr.bagio).

(a) round trips: the simulator's layouts -> adapters -> the same numbers; (b) fixtures
packed by hand with ``struct`` from the drivers' documented offsets, so a wrong offset
cannot hide behind a shared parser; (c) Doppler sign, bad input, empty / all-NaN clouds;
(d) dataset files (VoD, TJ4D, KITTI calib, VoD pose JSON) written into tmp_path; (e) a
SimBagWriter bag read back through bagio: extrinsics, index, frames, k-th access,
odometry, pairing and pose interpolation.
"""

from __future__ import annotations

import json
import struct
from types import SimpleNamespace as NS

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ltr2_cmr import bagio
from ltr2_cmr.adapters import (
    TJ4D_RADAR_COLUMNS,
    lidar_from_pointcloud2,
    parse_kitti_calib,
    radar_from_pointcloud,
    radar_from_pointcloud2,
    read_tj4d_radar,
    read_vod_lidar,
    read_vod_pose,
    read_vod_radar,
    ring_from_elevation,
    stamp_to_sec,
    vod_T_lidar_radar,
)
from ltr2_core.frames import FrameError
from ltr2_core.sensors import LidarConfig, RadarConfig
from ltr2_sim.bagwriter import SimBagWriter
from ltr2_sim.config import load_sim_config
from ltr2_sim.layouts import lidar_scan_to_cloud, radar_scan_to_channels, radar_scan_to_cloud2
from ltr2_sim.types import SIM_EPOCH, Extrinsics, GroundTruthSample, LidarScan, OdomSample, RadarScan

CFG = load_sim_config()
LCFG, RCFG = CFG.lidar, CFG.radar
ELEV = np.asarray(LCFG.ring_elevations_deg)
OCULII_NAMES = [
    "x", "y", "z", "Doppler", "Range", "Power", "Alpha", "Beta", "rangeAccu", "aziAccu",
    "eleAccu", "dopplerAccu", "recoveredSpeed", "dotFlags", "denoiseFlag",
    "historyFrameFlag", "dopplerCorrectionFlag",
]  # fmt: skip
STAMP = SIM_EPOCH + 12.25


# --------------------------------------------------------------------------- builders
def header(t: float = STAMP, frame: str = "rslidar", rospy_style: bool = False) -> NS:
    sec, nsec = int(t), round((t - int(t)) * 1e9)
    stamp = NS(secs=sec, nsecs=nsec) if rospy_style else NS(sec=sec, nanosec=nsec)
    return NS(stamp=stamp, frame_id=frame, seq=0)


def cloud2(fields, point_step: int, data: bytes, height: int, width: int, *, frame="rslidar",
           t: float = STAMP, row_step: int | None = None, rospy_style: bool = False) -> NS:
    return NS(header=header(t, frame, rospy_style), height=height, width=width,
              fields=[NS(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
              is_bigendian=False, point_step=point_step,
              row_step=width * point_step if row_step is None else row_step, data=data, is_dense=False)


def msg_of(c, frame: str, t: float = STAMP) -> NS:
    """A duck-typed PointCloud2 from a layouts.Cloud2 body."""
    return cloud2(c.fields, c.point_step, c.data, c.height, c.width, frame=frame, t=t, row_step=c.row_step)


def make_lidar(rng: np.random.Generator, stamp: float, cols: int = 60, nan_frac: float = 0.15) -> LidarScan:
    """Points on the configured ring elevations (so the ring can be recovered from them)."""
    rings = ELEV.size
    az = np.linspace(-np.pi, np.pi, cols, endpoint=False)[:, None] + np.zeros((1, rings))
    el = np.deg2rad(ELEV)[None, :] + rng.uniform(-0.002, 0.002, (cols, rings))
    r = rng.uniform(1.0, 60.0, (cols, rings))
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
    pts = pts.astype(np.float32)
    pts[rng.random((cols, rings)) < nan_frac] = np.nan
    inten = rng.uniform(0.0, 255.0, (cols, rings)).astype(np.float32)
    col_t = stamp - 0.1 + 0.1 * (np.arange(cols, dtype=np.float64) + 1) / cols
    return LidarScan(stamp=stamp, points=pts, intensity=inten, column_times=col_t)


def make_radar(rng: np.random.Generator, stamp: float, n: int = 50) -> RadarScan:
    f = lambda lo, hi: rng.uniform(lo, hi, n).astype(np.float32)  # noqa: E731
    return RadarScan(
        stamp=stamp, xyz=rng.uniform(-40, 40, (n, 3)).astype(np.float32),
        doppler=f(-5, 5), range=f(1, 80), power_db=f(5, 40), alpha_deg=f(-56, 56),
        beta_deg=f(-22, 22), range_accu=f(0.1, 0.9), azi_accu=f(0.1, 1), ele_accu=f(0.2, 2),
        doppler_accu=f(0.01, 0.1), label_moving=np.zeros(n, bool),
        label_ghost=np.zeros(n, bool), label_clutter=np.zeros(n, bool),
    )


def pcl_msg(xyz, channels: dict[str, np.ndarray], frame: str = "oculii", t: float = STAMP) -> NS:
    """A duck-typed sensor_msgs/PointCloud from plain namespaces."""
    return NS(header=header(t, frame), points=[NS(x=float(a), y=float(b), z=float(c)) for a, b, c in xyz],
              channels=[NS(name=k, values=list(map(float, v))) for k, v in channels.items()])


def pose(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def lidar_cfg(**kw) -> LidarConfig:
    return LCFG.model_copy(update=kw)


def radar_cfg(**kw) -> RadarConfig:
    return RCFG.model_copy(update=kw)


# --------------------------------------------------------------------- (a) round trips
@pytest.mark.parametrize("width_is_rings", [True, False])
def test_lidar_xyzirt_round_trip(width_is_rings: bool) -> None:
    scan = make_lidar(np.random.default_rng(1), 3.0)
    c = lidar_scan_to_cloud(scan, "XYZIRT", width_is_rings)
    f = lidar_from_pointcloud2(msg_of(c, "rslidar", SIM_EPOCH + 3.0), LCFG)
    order = (lambda a: a) if width_is_rings else (lambda a: np.swapaxes(a, 0, 1))  # buffer order
    pts = order(scan.points).reshape(-1, 3)
    valid = np.isfinite(pts).all(axis=1)
    assert len(f) == valid.sum() and f.points.dtype == np.float64
    np.testing.assert_array_equal(f.points, pts[valid])
    np.testing.assert_array_equal(f.intensity, order(scan.intensity).reshape(-1)[valid])
    rings = order(np.broadcast_to(np.arange(32), (60, 32))).reshape(-1)[valid]
    np.testing.assert_array_equal(f.ring, rings)
    times = order(np.broadcast_to((SIM_EPOCH + scan.column_times)[:, None], (60, 32))).reshape(-1)[valid]
    np.testing.assert_allclose(f.timestamps, times, rtol=0, atol=1e-6)
    assert f.stamp == pytest.approx(SIM_EPOCH + 3.0, abs=1e-6)
    assert (f.num_rings, f.frame_id) == (32, "rslidar")


@pytest.mark.parametrize("dense", [False, True])
def test_lidar_xyzi_round_trip_ring_from_elevation(dense: bool) -> None:
    scan = make_lidar(np.random.default_rng(2), 1.0)
    c = lidar_scan_to_cloud(scan, "XYZI", True, dense=dense)
    assert c.point_step == 16
    f = lidar_from_pointcloud2(msg_of(c, "rslidar"), lidar_cfg(layout="XYZI"))
    valid = np.isfinite(scan.points).all(axis=-1)
    np.testing.assert_array_equal(f.points, scan.points[valid])
    np.testing.assert_array_equal(f.intensity, scan.intensity[valid])
    # no ring field: the nearest configured ring elevation gives it back exactly
    np.testing.assert_array_equal(f.ring, np.broadcast_to(np.arange(32), (60, 32))[valid])
    assert f.timestamps is None and f.num_rings == 32
    # without ring elevations there is no ring
    g = lidar_from_pointcloud2(msg_of(c, "rslidar"), NS(layout="XYZI", frame_id="rslidar"))
    assert g.ring is None and g.num_rings is None


def test_ring_from_elevation_unsorted_config() -> None:
    el = [5.0, -10.0, 0.0]
    pts = np.array([[10, 0, np.tan(np.radians(e)) * 10] for e in (-9.0, 0.4, 4.0, 30.0, -40.0)])
    np.testing.assert_array_equal(ring_from_elevation(pts, el), [1, 2, 0, 0, 1])


def test_radar_round_trip_both_forms() -> None:
    scan = make_radar(np.random.default_rng(3), 2.0)
    f2 = radar_from_pointcloud2(msg_of(radar_scan_to_cloud2(scan), "oculii"), RCFG)
    body = radar_scan_to_channels(scan)
    f1 = radar_from_pointcloud(pcl_msg(body.points, dict(body.channels)), RCFG)
    for f in (f1, f2):
        np.testing.assert_array_equal(f.points, scan.xyz.astype(np.float64))
        np.testing.assert_array_equal(f.doppler, scan.doppler)
        np.testing.assert_array_equal(f.power_db, scan.power_db)
        np.testing.assert_array_equal(f.extras["Range"], scan.range)
        np.testing.assert_array_equal(f.extras["Alpha"], scan.alpha_deg)
        np.testing.assert_array_equal(f.extras["Beta"], scan.beta_deg)
        assert (f.frame_id, f.power_kind, f.stamp) == ("oculii", "snr_db", pytest.approx(STAMP, abs=1e-6))
    assert set(f1.extras) == {"Range", "Alpha", "Beta"}
    assert set(f2.extras) == set(OCULII_NAMES) - {"x", "y", "z", "Doppler", "Power"}
    np.testing.assert_array_equal(f2.extras["dopplerAccu"], scan.doppler_accu)
    np.testing.assert_array_equal(f2.extras["aziAccu"], scan.azi_accu)


# ------------------------------------------------------------ (b) hand-packed fixtures
XYZIRT_DOC = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
              ("ring", 16, 4, 1), ("timestamp", 18, 8, 1)]


def test_fixture_rslidar_xyzirt_unaligned() -> None:
    t0 = 1_700_000_123.456789
    nan = float("nan")
    rows = [  # (x, y, z, intensity, ring, timestamp): width = 2 rings, height = 2 columns
        (1.5, -2.25, 0.125, 17.0, 0, t0), (3.0, 4.0, -1.0, 200.0, 1, t0),
        (nan, nan, nan, 0.0, 0, t0 + 1e-4), (-7.5, 0.5, 2.0, 99.0, 1, t0 + 1e-4),
    ]
    data = b"".join(struct.pack("<ffffHd", *r) for r in rows)
    assert len(data) == 4 * 26
    f = lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, data, 2, 2, t=t0 + 0.1), LCFG)
    np.testing.assert_array_equal(f.points, [[1.5, -2.25, 0.125], [3, 4, -1], [-7.5, 0.5, 2]])
    np.testing.assert_array_equal(f.intensity, [17, 200, 99])
    np.testing.assert_array_equal(f.ring, [0, 1, 1])
    np.testing.assert_array_equal(f.timestamps, [t0, t0, t0 + 1e-4])  # float64, bit exact
    assert f.stamp == pytest.approx(t0 + 0.1, abs=1e-6)


def test_fixture_rslidar_xyzi_and_rospy_stamp() -> None:
    rows = [(10.0, 0.0, 0.0, 5.0), (0.0, 10.0, np.tan(np.radians(-55.2)) * 10.0, 6.0)]
    data = b"".join(struct.pack("<ffff", *r) for r in rows)
    fields = XYZIRT_DOC[:4]
    m = cloud2(fields, 16, data, 1, 2, rospy_style=True)
    f = lidar_from_pointcloud2(m, lidar_cfg(layout="XYZI"))
    np.testing.assert_allclose(f.points, np.array(rows, np.float32)[:, :3].astype(np.float64))
    np.testing.assert_array_equal(f.ring, [22, 0])  # 0 deg is ring 22, -55 deg ring 0
    assert f.stamp == pytest.approx(STAMP, abs=1e-6)
    assert stamp_to_sec(NS(to_sec=lambda: 4.5)) == 4.5


def test_fixture_oculii_pcl2_17_float32() -> None:
    vals = [np.arange(17, dtype=np.float32) + 100 * k for k in range(3)]
    data = b"".join(struct.pack("<17f", *v) for v in vals)
    fields = [(n, 4 * i, 7, 1) for i, n in enumerate(OCULII_NAMES)]
    f = radar_from_pointcloud2(cloud2(fields, 68, data, 1, 3, frame="oculii"), RCFG)
    v = np.array(vals, np.float64)
    np.testing.assert_array_equal(f.points, v[:, 0:3])
    np.testing.assert_array_equal(f.doppler, v[:, 3])
    np.testing.assert_array_equal(f.power_db, v[:, 5])
    for i, name in enumerate(OCULII_NAMES):
        if name not in ("x", "y", "z", "Doppler", "Power"):
            np.testing.assert_array_equal(f.extras[name], v[:, i], err_msg=name)
    # doppler_sign -1 flips Doppler only
    g = radar_from_pointcloud2(cloud2(fields, 68, data, 1, 3, frame="oculii"), radar_cfg(doppler_sign=-1.0))
    np.testing.assert_array_equal(g.doppler, -v[:, 3])
    np.testing.assert_array_equal(g.extras["Range"], v[:, 4])


def test_fixture_oculii_pointcloud_channels() -> None:
    xyz = [(1.0, 2.0, 3.0), (4.0, -5.0, 0.5)]
    ch = {"Doppler": [-1.25, 0.5], "Range": [3.74, 6.4], "Power": [20.0, 13.5],
          "Alpha": [63.4, -51.3], "Beta": [53.3, 4.5]}
    f = radar_from_pointcloud(pcl_msg(xyz, ch), RCFG)
    np.testing.assert_array_equal(f.points, xyz)
    np.testing.assert_allclose(f.doppler, ch["Doppler"])
    np.testing.assert_allclose(f.power_db, ch["Power"])
    np.testing.assert_allclose(f.extras["Alpha"], np.float32(ch["Alpha"]))
    g = radar_from_pointcloud(pcl_msg(xyz, ch), radar_cfg(doppler_sign=-1.0))
    np.testing.assert_allclose(g.doppler, [1.25, -0.5])


def test_generic_pointcloud2_renamed_relative_padded() -> None:
    """Ouster-like: X Y Z reflectivity (uint16), t uint32 ns after the stamp, padding."""
    fields = [("X", 0, 7, 1), ("Y", 4, 7, 1), ("Z", 8, 7, 1), ("reflectivity", 16, 4, 1), ("t", 20, 6, 1)]
    pt = lambda x, y, z, r, t: struct.pack("<fff4xHxxI8x", x, y, z, r, t)  # noqa: E731  32 B
    assert len(pt(0, 0, 0, 0, 0)) == 32
    rows = [pt(1, 2, 3, 7, 1000), pt(4, 5, 6, 8, 2_000_000)]
    data = rows[0] + b"\0" * 8 + rows[1] + b"\0" * 8  # row_step 40: 8 B padding per row
    cfg = NS(layout="generic", frame_id="os_sensor", timestamp_mode="relative", timestamp_scale=1e-9,
             field_names=dict(x="X", y="Y", z="Z", intensity="reflectivity", ring=None, timestamp="t"))
    f = lidar_from_pointcloud2(cloud2(fields, 32, data, 2, 1, frame="os_sensor", row_step=40), cfg)
    np.testing.assert_array_equal(f.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(f.intensity, [7, 8])
    np.testing.assert_allclose(f.timestamps - STAMP, [1e-6, 2e-3], atol=1e-6)
    assert f.ring is None
    # auto mode sees offsets far from the stamp and treats them as relative too
    f2 = lidar_from_pointcloud2(cloud2(fields, 32, data, 2, 1, frame="os_sensor", row_step=40),
                                NS(**{**vars(cfg), "timestamp_mode": "auto"}))
    np.testing.assert_allclose(f2.timestamps, f.timestamps)


def test_real_rospy_messages_if_available() -> None:
    """Debian's sensor_msgs classes and point_cloud2.create_cloud with the documented fields."""
    pc2 = pytest.importorskip("sensor_msgs.point_cloud2")
    msg_mod = pytest.importorskip("sensor_msgs.msg")
    std = pytest.importorskip("std_msgs.msg")
    rospy = pytest.importorskip("rospy")
    h = std.Header(stamp=rospy.Time(1_700_000_000, 500_000_000), frame_id="rslidar")
    fields = [msg_mod.PointField(n, o, d, c) for n, o, d, c in XYZIRT_DOC]
    pts = [(1.0, 2.0, 3.0, 9.0, 5, 1_700_000_000.4), (float("nan"),) * 4 + (6, 1_700_000_000.45)]
    m = pc2.create_cloud(h, fields, pts)
    assert m.point_step == 26
    f = lidar_from_pointcloud2(m, LCFG)
    np.testing.assert_array_equal(f.points, [[1, 2, 3]])
    assert f.ring.tolist() == [5] and f.timestamps.tolist() == [1_700_000_000.4]
    assert f.stamp == pytest.approx(1_700_000_000.5)


# ------------------------------------------------------- (c) bad input, empty clouds
def test_missing_field_names_the_field() -> None:
    data = struct.pack("<ffff", 1, 2, 3, 4)
    with pytest.raises(FrameError, match=r"PointCloud2 on /rslidar_points has no field 'ring'; "
                                         r"fields: x,y,z,intensity"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC[:4], 16, data, 1, 1), LCFG)
    fields = [(n, 4 * i, 7, 1) for i, n in enumerate(OCULII_NAMES) if n != "Doppler"]
    with pytest.raises(FrameError, match=r"/radar_enhanced_pcl2 has no field 'Doppler'"):
        radar_from_pointcloud2(cloud2(fields, 68, b"\0" * 68, 1, 1, frame="oculii"), RCFG)
    with pytest.raises(FrameError, match=r"PointCloud on /radar_enhanced_pcl has no channel 'Power'; "
                                         r"channels: Doppler,Range"):
        radar_from_pointcloud(pcl_msg([(1, 2, 3)], {"Doppler": [1.0], "Range": [3.7]}), RCFG)


def test_truncated_and_bad_layouts() -> None:
    data = struct.pack("<ffffHd", 1, 2, 3, 4, 0, 5.0) * 3
    with pytest.raises(FrameError, match=r"data has 52 bytes.*= 78"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, data[:52], 1, 3), LCFG)
    with pytest.raises(FrameError, match=r"point_step 28, layout XYZIRT has 26"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 28, b"\0" * 28, 1, 1), LCFG)
    with pytest.raises(FrameError, match=r"unknown lidar layout 'XYZRGB'"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, data, 1, 3), lidar_cfg(layout="XYZRGB"))
    with pytest.raises(FrameError, match=r"field 'timestamp'.*does not fit in point_step 20"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 20, b"\0" * 20, 1, 1), lidar_cfg(layout="generic"))
    with pytest.raises(FrameError, match=r"channel 'Range' has 1 values for 2 points"):
        radar_from_pointcloud(pcl_msg([(1, 2, 3), (4, 5, 6)], {"Doppler": [1, 2], "Power": [3, 4],
                                                               "Range": [1]}), RCFG)


def test_wrong_frame_id() -> None:
    scan = make_radar(np.random.default_rng(4), 0.0, n=3)
    with pytest.raises(FrameError, match=r"expected frame 'oculii', got 'radar'"):
        radar_from_pointcloud2(msg_of(radar_scan_to_cloud2(scan), "radar"), RCFG)
    body = radar_scan_to_channels(scan)
    with pytest.raises(FrameError, match=r"PointCloud on /radar_enhanced_pcl: expected frame 'oculii', got 'radar'"):
        radar_from_pointcloud(pcl_msg(body.points, dict(body.channels), frame="radar"), RCFG)
    with pytest.raises(FrameError, match=r"expected frame 'rslidar', got 'velodyne'"):
        lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, b"", 0, 0, frame="velodyne"), LCFG)
    # the check can be switched off; a leading slash is not a different frame
    f = radar_from_pointcloud2(msg_of(radar_scan_to_cloud2(scan), "radar"), radar_cfg(check_frame_id=False))
    assert f.frame_id == "radar" and len(f) == 3
    assert len(radar_from_pointcloud2(msg_of(radar_scan_to_cloud2(scan), "/oculii"), RCFG)) == 3


def test_empty_and_all_nan_give_zero_points() -> None:
    f = lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, b"", 0, 32), LCFG)
    assert len(f) == 0 and f.points.shape == (0, 3) and f.ring.shape == (0,) and f.timestamps.shape == (0,)
    nan = float("nan")
    data = struct.pack("<ffffHd", nan, nan, nan, 0, 3, 1.0) * 64
    g = lidar_from_pointcloud2(cloud2(XYZIRT_DOC, 26, data, 2, 32), LCFG)
    assert len(g) == 0 and g.intensity.shape == (0,)
    h = lidar_from_pointcloud2(cloud2(XYZIRT_DOC[:4], 16, struct.pack("<ffff", nan, nan, nan, 1), 1, 1),
                               lidar_cfg(layout="XYZI"))
    assert len(h) == 0 and h.ring.shape == (0,)
    fields = [(n, 4 * i, 7, 1) for i, n in enumerate(OCULII_NAMES)]
    r = radar_from_pointcloud2(cloud2(fields, 68, b"", 1, 0, frame="oculii"), RCFG)
    assert len(r) == 0 and r.extras["Range"].shape == (0,)
    r1 = radar_from_pointcloud(pcl_msg([], {n: [] for n in ("Doppler", "Range", "Power", "Alpha", "Beta")}), RCFG)
    assert len(r1) == 0 and r1.doppler.shape == (0,)


def test_config_keys_added() -> None:
    assert LCFG.field_names.ring == "ring" and LCFG.timestamp_mode == "absolute" and LCFG.check_frame_id
    assert RCFG.field_names.doppler == "Doppler" and RCFG.power_kind == "snr_db" and RCFG.check_frame_id
    cfg = load_sim_config(overrides={"lidar.field_names.intensity": "reflectivity", "radar.doppler_sign": -1.0})
    assert cfg.lidar.field_names.intensity == "reflectivity" and cfg.radar.doppler_sign == -1.0
    with pytest.raises(Exception, match="extra|forbid|nope"):
        LidarConfig(**{**LCFG.model_dump(), "field_names": {"nope": "x"}})


# ------------------------------------------------------------------- (d) dataset files
def test_vod_radar_and_lidar_bins(tmp_path) -> None:
    rng = np.random.default_rng(6)
    radar = rng.normal(size=(40, 7)).astype(np.float32)
    radar[:, 6] = np.repeat([0, -1, -2, -3], 10)
    radar[3, 0] = np.nan
    radar.tofile(tmp_path / "00042.bin")
    f = read_vod_radar(tmp_path / "00042.bin", stamp=7.0)
    keep = np.arange(40) != 3
    np.testing.assert_array_equal(f.points, radar[keep, :3])
    np.testing.assert_array_equal(f.power_db, radar[keep, 3])
    np.testing.assert_array_equal(f.doppler, radar[keep, 4])
    np.testing.assert_array_equal(f.extras["v_r_compensated"], radar[keep, 5])
    np.testing.assert_array_equal(f.extras["time"], radar[keep, 6])
    assert (f.power_kind, f.stamp, f.frame_id) == ("rcs_dbsm", 7.0, "radar")
    g = read_vod_radar(tmp_path / "00042.bin", doppler_sign=-1.0, velocity="v_r_compensated")
    np.testing.assert_array_equal(g.doppler, -radar[keep, 5])
    np.testing.assert_array_equal(g.extras["v_r"], -radar[keep, 4])
    (tmp_path / "bad.bin").write_bytes(b"\0" * (28 * 3 + 4))
    with pytest.raises(FrameError, match=r"88 bytes is not a whole number of 7 x float32"):
        read_vod_radar(tmp_path / "bad.bin")
    with pytest.raises(FrameError, match=r"missing.bin"):
        read_vod_radar(tmp_path / "missing.bin")

    lidar = rng.normal(size=(100, 4)).astype(np.float32)
    lidar.tofile(tmp_path / "lidar.bin")
    lf = read_vod_lidar(tmp_path / "lidar.bin")
    np.testing.assert_array_equal(lf.points, lidar[:, :3])
    np.testing.assert_array_equal(lf.intensity, lidar[:, 3])
    assert lf.ring is None and lf.num_rings == 64
    np.zeros(0, np.float32).tofile(tmp_path / "empty.bin")
    assert len(read_vod_lidar(tmp_path / "empty.bin")) == 0
    assert len(read_vod_radar(tmp_path / "empty.bin")) == 0


def test_tj4d_radar_bin(tmp_path) -> None:
    a = np.random.default_rng(7).normal(size=(25, 8)).astype(np.float32)
    a.tofile(tmp_path / "070070.bin")
    f = read_tj4d_radar(tmp_path / "070070.bin")
    np.testing.assert_array_equal(f.points, a[:, :3])
    np.testing.assert_array_equal(f.doppler, a[:, 3])
    np.testing.assert_array_equal(f.power_db, a[:, 5])
    np.testing.assert_array_equal(f.extras["range"], a[:, 4])
    np.testing.assert_array_equal(f.extras["alpha"], a[:, 6])
    np.testing.assert_array_equal(f.extras["beta"], a[:, 7])
    assert f.power_kind == "snr_db" and TJ4D_RADAR_COLUMNS["doppler"] == 3
    # a 9-column variant with the compensated velocity appended
    b = np.random.default_rng(8).normal(size=(5, 9)).astype(np.float32)
    b.tofile(tmp_path / "nine.bin")
    g = read_tj4d_radar(tmp_path / "nine.bin", num_columns=9, doppler_sign=-1.0,
                        columns={**TJ4D_RADAR_COLUMNS, "v_r_compensated": 8})
    np.testing.assert_array_equal(g.doppler, -b[:, 3])
    np.testing.assert_array_equal(g.extras["v_r_compensated"], b[:, 8])
    with pytest.raises(FrameError, match=r"lacks \['power'\]"):
        read_tj4d_radar(tmp_path / "070070.bin", columns={"x": 0, "y": 1, "z": 2, "doppler": 3})


_P = "1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0"
_R0 = "R0_rect: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0"
# VoD example_set format: 12-number Tr_velo_to_cam, an empty key (with a trailing space in the radar file)
VOD_LIDAR_CALIB = "\n".join([
    f"P0: {_P}", f"P2: {_P}", _R0,
    "Tr_velo_to_cam: -0.0079802 -0.9998541 0.0151049 0.151 0.118497 -0.0159445 -0.9928264 -0.461 "
    "0.9929224 -0.0061331 0.1186069 -0.915",
    "Tr_imu_to_velo:",
]) + "\n"
VOD_RADAR_CALIB = "\n".join([
    f"P2: {_P}", _R0,
    "Tr_velo_to_cam: -0.013857 -0.9997468 0.01772762 0.05283124 0.10934269 -0.01913807 -0.99381983 "
    "0.98100483 0.99390751 -0.01183297 0.1095802 1.44445002",
    "Tr_imu_to_velo: ",
]) + "\n"


def test_kitti_calib_and_vod_transforms(tmp_path) -> None:
    (tmp_path / "lidar.txt").write_text(VOD_LIDAR_CALIB)
    (tmp_path / "radar.txt").write_text(VOD_RADAR_CALIB)
    c = parse_kitti_calib(tmp_path / "lidar.txt")
    assert set(c) == {"P0", "P2", "R0_rect", "Tr_velo_to_cam"}
    assert c["P2"].shape == (4, 4) and c["R0_rect"].shape == (3, 3)
    T = c["Tr_velo_to_cam"]
    np.testing.assert_allclose(T[0], [-0.0079802, -0.9998541, 0.0151049, 0.151])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    assert parse_kitti_calib(VOD_LIDAR_CALIB).keys() == c.keys()  # text works as well as a path
    T_lr = vod_T_lidar_radar(tmp_path / "lidar.txt", tmp_path / "radar.txt")
    T_cr = parse_kitti_calib(tmp_path / "radar.txt")["Tr_velo_to_cam"]
    np.testing.assert_allclose(T @ T_lr, T_cr, atol=1e-12)
    # radar (x forward) is ~2.4 m ahead of the LiDAR and ~1.4 m lower: FLU radar frame
    assert T_lr[0, 3] > 1.5 and T_lr[2, 3] < -1.0 and T_lr[0, 0] > 0.99
    with pytest.raises(FrameError, match=r"line 1: expected 'key: numbers'"):
        parse_kitti_calib("no colon here\nP0: 1")
    with pytest.raises(FrameError, match=r"non-numeric value in 'P0'"):
        parse_kitti_calib("P0: 1 two 3\n")


def test_vod_pose_json(tmp_path) -> None:
    T_odom = pose([-25.46, -27.54, 1.30], [-1.45, 0.0, 2.1])
    T_map = pose([-1411.5, 1581.8, 1.30], [-1.45, 0.0, 2.11])
    T_utm = pose([593199.68, 5763066.56, 1.30], [-1.45, 0.0, 2.13])
    lines = [json.dumps({"odomToCamera": T_odom.reshape(-1).tolist()}),
             json.dumps({"mapToCamera": T_map.reshape(-1).tolist()}),
             json.dumps({"UTMToCamera": T_utm.reshape(-1).tolist()})]
    (tmp_path / "00001.json").write_text("\n".join(lines))  # VoD: one object a line, no final newline
    p = read_vod_pose(tmp_path / "00001.json")
    assert set(p) == {"odomToCamera", "mapToCamera", "UTMToCamera"}
    np.testing.assert_array_equal(p["odomToCamera"], T_odom)
    np.testing.assert_array_equal(p["UTMToCamera"], T_utm)
    one = json.dumps({"cameraToWorld": T_map.tolist(), "frame": 3})  # single object, nested 4x4
    np.testing.assert_array_equal(read_vod_pose(one)["cameraToWorld"], T_map)
    with pytest.raises(FrameError, match="no 4x4 pose"):
        read_vod_pose('{"a": [1, 2]}')


# -------------------------------------------------------------------------- (e) bags
def extrinsics() -> Extrinsics:
    return Extrinsics(T_base_lidar=pose([0.12, 0.0, 0.61], [0.0, 0.0, 0.03]),
                      T_base_radar=pose([0.35, -0.02, 0.32], [0.0, -0.05, 0.0]))


def odom_at(t: float) -> OdomSample:
    return OdomSample(t, pose([1.2 * t, 0.1 * t, 0.01], [0.02, -0.03, 0.4 * t]),
                      np.array([1.2, 0.01, 0.0]), np.array([0.0, 0.0, 0.4]))


def gt_at(t: float) -> GroundTruthSample:
    return GroundTruthSample(t, pose([5 + 1.2 * t, -3 + 0.1 * t, 0.2], [0.01, -0.02, 1 + 0.4 * t]),
                             np.array([1.21, 0.01, 0.0]), np.array([0.0, 0.0, 0.41]))


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    rng = np.random.default_rng(9)
    lidar = [make_lidar(rng, 0.1 * (k + 1), cols=40) for k in range(6)]  # 10 Hz
    radar = [make_radar(rng, 0.03 + k / 14.0, n=20 + k) for k in range(9)]  # 14 Hz
    odom = [odom_at(0.01 + 0.02 * k) for k in range(31)]
    gt = [gt_at(0.01 + 0.02 * k) for k in range(31)]
    events = sorted(lidar + radar + odom + gt, key=lambda e: e.stamp)
    path = tmp_path_factory.mktemp("bag") / "sim.bag"
    with SimBagWriter(path, extrinsics(), chunk_threshold=64 * 1024) as w:
        for e in events:
            w.write(e)
    return NS(path=path, lidar=lidar, radar=radar, odom=odom, gt=gt)


def test_bag_extrinsics_and_index(sim_bag) -> None:
    ex = bagio.read_extrinsics(sim_bag.path)
    assert set(ex) == {"rslidar", "oculii"}
    np.testing.assert_allclose(ex["rslidar"], extrinsics().T_base_lidar, atol=1e-12)
    np.testing.assert_allclose(ex["oculii"], extrinsics().T_base_radar, atol=1e-12)
    # seen from the LiDAR, the radar is T_lidar_base @ T_base_radar (edges walked both ways)
    ex_l = bagio.read_extrinsics(sim_bag.path, base_frame="rslidar")
    np.testing.assert_allclose(ex_l["oculii"], np.linalg.inv(ex["rslidar"]) @ ex["oculii"], atol=1e-12)
    with pytest.raises(bagio.BagError, match="no transform touching 'map'"):
        bagio.read_extrinsics(sim_bag.path, base_frame="map")

    idx = bagio.bag_index(sim_bag.path)
    counts = {t: i.count for t, i in idx.items()}
    assert counts == {"/rslidar_points": 6, "/radar_enhanced_pcl": 9, "/radar_enhanced_pcl2": 9,
                      "/odom": 31, "/tf": 31, "/tf_static": 1, "/ground_truth/odom": 31}
    assert idx["/rslidar_points"].msgtype == "sensor_msgs/msg/PointCloud2"
    want = SIM_EPOCH + np.array([s.stamp for s in sim_bag.lidar])
    np.testing.assert_allclose(idx["/rslidar_points"].stamps, want, rtol=0, atol=1e-6)
    with bagio.Bag(sim_bag.path) as b:
        hdr = bagio.topic_stamps(b, "/radar_enhanced_pcl2", source="header")
        np.testing.assert_allclose(hdr, SIM_EPOCH + np.array([s.stamp for s in sim_bag.radar]), atol=1e-6)
        np.testing.assert_array_equal(bagio.topic_stamps(b, "/radar_enhanced_pcl2"), idx["/radar_enhanced_pcl2"].stamps)
        with pytest.raises(bagio.BagError, match=r"no topic '/velodyne_points'; topics: /ground_truth/odom,"):
            bagio.topic_stamps(b, "/velodyne_points")
        with pytest.raises(bagio.BagError, match="has no header"):
            bagio.topic_stamps(b, "/tf", source="header")


def test_bag_frames_stream_and_random_access(sim_bag) -> None:
    frames = list(bagio.iter_lidar(sim_bag.path, LCFG))
    assert len(frames) == 6
    for f, scan in zip(frames, sim_bag.lidar, strict=True):
        valid = np.isfinite(scan.points).all(axis=-1)
        np.testing.assert_array_equal(f.points, scan.points[valid])
        np.testing.assert_array_equal(f.ring, np.broadcast_to(np.arange(32), valid.shape)[valid])
        assert f.stamp == pytest.approx(SIM_EPOCH + scan.stamp, abs=1e-6)
    with bagio.Bag(sim_bag.path) as b:
        for k in (0, 3, 5, -1):
            g = bagio.lidar_at(b, LCFG, k)
            np.testing.assert_array_equal(g.points, frames[k].points)
            assert g.stamp == frames[k].stamp
        with pytest.raises(bagio.BagError, match="index 6 out of range: /rslidar_points has 6 messages"):
            bagio.lidar_at(b, LCFG, 6)
        sub = bagio.read_lidar_frames(b, LCFG, [4, 1])
        assert [f.stamp for f in sub] == [frames[4].stamp, frames[1].stamp]
        # time window on the record time
        win = list(bagio.iter_lidar(b, LCFG, start=SIM_EPOCH + 0.15, stop=SIM_EPOCH + 0.45))
        assert [round(f.stamp - SIM_EPOCH, 3) for f in win] == [0.2, 0.3, 0.4]
        for form in ("pcl", "pcl2"):
            rs = list(bagio.iter_radar(b, RCFG, form=form))
            assert len(rs) == 9
            for r, scan in zip(rs, sim_bag.radar, strict=True):
                np.testing.assert_array_equal(r.points, scan.xyz)
                np.testing.assert_array_equal(r.doppler, scan.doppler)
                np.testing.assert_array_equal(r.extras["Range"], scan.range)
            r7 = bagio.radar_at(b, RCFG, 7, form=form)
            np.testing.assert_array_equal(r7.power_db, sim_bag.radar[7].power_db)
        with pytest.raises(bagio.BagError, match="unknown radar form 'pc3'"):
            bagio.radar_at(b, RCFG, 0, form="pc3")


def test_bag_odometry_pairing_and_interpolation(sim_bag) -> None:
    for topic, samples, attr in (("/odom", sim_bag.odom, "T_odom_base"),
                                 ("/ground_truth/odom", sim_bag.gt, "T_world_base")):
        st, T, tw = bagio.read_odometry(sim_bag.path, topic)
        assert st.shape == (31,) and T.shape == (31, 4, 4) and tw.shape == (31, 6)
        np.testing.assert_allclose(st, SIM_EPOCH + np.array([s.stamp for s in samples]), atol=1e-6)
        np.testing.assert_allclose(T, np.array([getattr(s, attr) for s in samples]), atol=1e-9)
        np.testing.assert_allclose(tw, np.array([np.r_[s.linear, s.angular] for s in samples]), atol=1e-12)
    with pytest.raises(bagio.BagError, match="holds sensor_msgs/msg/PointCloud2"):
        bagio.read_odometry(sim_bag.path, "/rslidar_points")

    idx = bagio.bag_index(sim_bag.path)
    ls, rs = idx["/rslidar_points"].stamps, idx["/radar_enhanced_pcl"].stamps
    pairs = bagio.pair_by_time(ls, rs, max_dt=0.05)
    for i, js in pairs:
        assert js and all(abs(rs[j] - ls[i]) <= 0.05 + 1e-9 for j in js)
        assert list(np.argsort(np.abs(rs[js] - ls[i]), kind="stable")) == list(range(len(js)))
    assert [i for i, _ in pairs] == list(range(6))

    # ground truth at the radar stamps: yaw and translation are linear in t, so slerp/lerp is exact
    st, T, _ = bagio.read_odometry(sim_bag.path, "/ground_truth/odom")
    tq = rs[1:-1]
    Ti = bagio.interpolate_pose(st, T, tq)
    for t, Tt in zip(tq, Ti, strict=True):
        np.testing.assert_allclose(Tt, gt_at(t - SIM_EPOCH).T_world_base, atol=1e-6)
    np.testing.assert_allclose(bagio.interpolate_pose(st, T, st[4]), T[4], atol=1e-12)
    with pytest.raises(ValueError, match="outside the pose samples"):
        bagio.interpolate_pose(st, T, st[0] - 0.5)
    np.testing.assert_allclose(bagio.interpolate_pose(st, T, st[-1] + 0.01, clamp_s=0.02), T[-1])
    # built once, queried many times (the closed loop's evaluation): the same poses
    interp = bagio.PoseInterpolator(st, T)
    for t in tq:
        np.testing.assert_allclose(interp(float(t)), bagio.interpolate_pose(st, T, float(t)), atol=1e-12)
    with pytest.raises(ValueError, match="outside the pose samples"):
        interp(st[-1] + 0.5)


def test_pair_by_time_rules() -> None:
    lidar = [0.0, 0.1, 0.2, 0.3]
    radar = [0.01, 0.04, 0.07, 0.11, 0.14, 0.29, 0.5]
    assert bagio.pair_by_time(lidar, radar, 0.05) == [(0, [0, 1]), (1, [3, 2, 4]), (3, [5])]  # nearest first
    assert bagio.pair_by_time(lidar, radar, 0.05, keep_empty=True)[2] == (2, [])
    assert bagio.pair_by_time(lidar, radar, 0.05, max_per_lidar=1) == [(0, [0]), (1, [3]), (3, [5])]
    # unique: 0.07 is nearer to 0.1 than to 0.0, 0.04 nearer to 0.0; each radar frame once
    uni = bagio.pair_by_time(lidar, radar, 0.1, unique=True)
    assert uni == [(0, [0, 1]), (1, [3, 2, 4]), (3, [5])]
    got = [j for _, js in uni for j in js]
    assert len(got) == len(set(got))
    assert bagio.pair_by_time([], radar, 0.1) == [] and bagio.pair_by_time(lidar, [], 0.1) == []
