"""Driver message layouts and the ROS 1 bag writer of the simulator.

(a) layouts round-trip through the generic parser; (b) hand-packed fixtures (``struct``,
from the drivers' documented offsets) against the writer and the parser; (c) a bag
written with rosbags read back with Debian's ``rosbag`` Python API; (d) ``rosbag info``;
(e) a writer killed with SIGKILL, repaired with ``rosbag reindex``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ltr2_core.layouts import (
    OCULII_PCL2_FIELDS,
    RSLIDAR_XYZI_FIELDS,
    RSLIDAR_XYZIRT_FIELDS,
    channels_to_structured,
    cloud_to_structured,
)
from ltr2_sim.bagwriter import DEFAULT_TOPICS, SimBagWriter, stamp_to_ns
from ltr2_sim.layouts import lidar_scan_to_cloud, radar_scan_to_channels, radar_scan_to_cloud2
from ltr2_sim.types import (
    SIM_EPOCH,
    Extrinsics,
    GroundTruthSample,
    LidarScan,
    OdomSample,
    RadarScan,
)

SRC = Path(__file__).resolve().parents[1] / "src" / "ltr2_sim" / "src"
OCULII_NAMES = [
    "x", "y", "z", "Doppler", "Range", "Power", "Alpha", "Beta", "rangeAccu", "aziAccu",
    "eleAccu", "dopplerAccu", "recoveredSpeed", "dotFlags", "denoiseFlag",
    "historyFrameFlag", "dopplerCorrectionFlag",
]  # fmt: skip


# --------------------------------------------------------------------------- builders
def make_lidar(rng: np.random.Generator, stamp: float, cols: int = 1800, rings: int = 32,
               nan_frac: float = 0.15) -> LidarScan:
    pts = rng.uniform(-60.0, 60.0, size=(cols, rings, 3)).astype(np.float32)
    pts[rng.random((cols, rings)) < nan_frac] = np.nan
    inten = rng.uniform(0.0, 255.0, size=(cols, rings)).astype(np.float32)
    # 10 Hz sweep; the header stamp is the last column's time (rslidar_sdk default)
    col_t = stamp - 0.1 + 0.1 * (np.arange(cols, dtype=np.float64) + 1) / cols
    return LidarScan(stamp=stamp, points=pts, intensity=inten, column_times=col_t)


def make_radar(rng: np.random.Generator, stamp: float, n: int = 300) -> RadarScan:
    f = lambda lo, hi: rng.uniform(lo, hi, n).astype(np.float32)  # noqa: E731
    return RadarScan(
        stamp=stamp, xyz=rng.uniform(-40, 40, (n, 3)).astype(np.float32),
        doppler=f(-5, 5), range=f(1, 80), power_db=f(5, 40), alpha_deg=f(-56, 56),
        beta_deg=f(-22, 22), range_accu=f(0.1, 0.9), azi_accu=f(0.1, 1), ele_accu=f(0.2, 2),
        doppler_accu=f(0.01, 0.1), label_moving=np.zeros(n, bool),
        label_ghost=np.zeros(n, bool), label_clutter=np.zeros(n, bool),
    )


def pose(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def extrinsics() -> Extrinsics:
    return Extrinsics(T_base_lidar=pose([0.12, 0.0, 0.61], [0.0, 0.0, 0.03]),
                      T_base_radar=pose([0.35, -0.02, 0.32], [0.0, -0.05, 0.0]))


def odom_at(t: float) -> OdomSample:
    return OdomSample(t, pose([1.2 * t, 0.1 * t * t, 0.01 * t], [0.02, -0.03, 0.4 * t]),
                      np.array([1.2, 0.0, 0.0]), np.array([0.0, 0.0, 0.4]))


def gt_at(t: float) -> GroundTruthSample:
    return GroundTruthSample(t, pose([5 + 1.2 * t, -3 + 0.1 * t, 0.2], [0.01, -0.02, 1 + 0.4 * t]),
                             np.array([1.21, 0.01, 0.0]), np.array([0.0, 0.0, 0.41]))


def quat_matrix(q) -> np.ndarray:
    return Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()


# --------------------------------------------------------------------- (a) round trips
@pytest.mark.parametrize("width_is_rings", [True, False])
def test_lidar_xyzirt_round_trip(width_is_rings: bool) -> None:
    rng = np.random.default_rng(1)
    scan = make_lidar(rng, 3.0, cols=50, rings=32)
    c = lidar_scan_to_cloud(scan, "XYZIRT", width_is_rings)
    assert (c.height, c.width) == ((50, 32) if width_is_rings else (32, 50))
    assert c.point_step == 26 and c.row_step == c.width * 26 and not c.is_dense
    assert len(c.data) == 50 * 32 * 26
    arr = cloud_to_structured(c.fields, c.point_step, c.data, c.height, c.width)
    arr = arr.reshape(c.height, c.width)
    if not width_is_rings:
        arr = arr.T  # back to (columns, rings)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], -1)
    np.testing.assert_array_equal(xyz, scan.points)  # exact, NaNs in place
    np.testing.assert_array_equal(arr["intensity"], scan.intensity)
    np.testing.assert_array_equal(arr["ring"], np.broadcast_to(np.arange(32), (50, 32)))
    np.testing.assert_allclose(arr["timestamp"][:, 7], SIM_EPOCH + scan.column_times,
                               rtol=0, atol=1e-6)
    assert np.all(arr["timestamp"] == arr["timestamp"][:, :1])  # one time per column
    assert arr["timestamp"][-1, 0] == pytest.approx(SIM_EPOCH + scan.stamp, abs=1e-6)


def test_lidar_xyzi_and_dense_round_trip() -> None:
    rng = np.random.default_rng(2)
    scan = make_lidar(rng, 1.0, cols=40, rings=32)
    c = lidar_scan_to_cloud(scan, "XYZI")
    assert c.point_step == 16 and [f[0] for f in c.fields] == ["x", "y", "z", "intensity"]
    arr = cloud_to_structured(c.fields, 16, c.data, c.height, c.width).reshape(40, 32)
    np.testing.assert_array_equal(arr["x"], scan.points[..., 0])
    np.testing.assert_array_equal(arr["intensity"], scan.intensity)

    d = lidar_scan_to_cloud(scan, "XYZIRT", dense=True)
    valid = np.isfinite(scan.points).all(-1)
    assert d.height == 1 and d.width == int(valid.sum()) and d.is_dense
    arr = cloud_to_structured(d.fields, 26, d.data, 1, d.width)
    np.testing.assert_array_equal(arr["y"], scan.points[..., 1][valid])  # column-major kept
    np.testing.assert_array_equal(arr["ring"], np.nonzero(valid)[1])
    with pytest.raises(ValueError):
        lidar_scan_to_cloud(scan, "XYZRGB")


def test_radar_round_trip() -> None:
    scan = make_radar(np.random.default_rng(3), 0.5, n=37)
    c = radar_scan_to_cloud2(scan)
    assert (c.height, c.width, c.point_step, c.row_step) == (1, 37, 68, 37 * 68)
    arr = cloud_to_structured(c.fields, c.point_step, c.data, c.height, c.width)
    assert list(arr.dtype.names) == OCULII_NAMES
    np.testing.assert_array_equal(np.stack([arr["x"], arr["y"], arr["z"]], -1), scan.xyz)
    for name, ref in [("Doppler", scan.doppler), ("Range", scan.range),
                      ("Power", scan.power_db), ("Alpha", scan.alpha_deg),
                      ("Beta", scan.beta_deg), ("rangeAccu", scan.range_accu),
                      ("aziAccu", scan.azi_accu), ("eleAccu", scan.ele_accu),
                      ("dopplerAccu", scan.doppler_accu), ("recoveredSpeed", scan.doppler)]:
        np.testing.assert_array_equal(arr[name], ref, err_msg=name)
    for name in OCULII_NAMES[13:]:
        assert np.all(arr[name] == 0.0)

    ch = radar_scan_to_channels(scan)
    assert [n for n, _ in ch.channels] == ["Doppler", "Range", "Power", "Alpha", "Beta"]
    back = channels_to_structured(ch.points, ch.channels)
    np.testing.assert_array_equal(back["Power"], scan.power_db)
    np.testing.assert_array_equal(back["z"], scan.xyz[:, 2])
    with pytest.raises(ValueError):
        channels_to_structured(ch.points, [("Doppler", [1.0, 2.0])])


def test_parser_generic_cases() -> None:
    # row padding, count > 1, big endian, attribute-style fields, bad inputs
    class PF:  # stands in for sensor_msgs/PointField
        def __init__(self, name, offset, datatype, count):
            self.name, self.offset, self.datatype, self.count = name, offset, datatype, count

    fields = [PF("a", 1, 3, 1), PF("v", 3, 7, 2)]  # int16 at 1 (unaligned), 2 x float32 at 3
    rows = []
    for r in range(2):
        row = b"".join(b"\xee" + struct.pack("<hff", 10 * r + i, r + 0.5, -i - 0.25) + b"\xee"
                       for i in range(3))
        rows.append(row + b"\x00" * 5)  # row_step = 3 * 12 + 5
    arr = cloud_to_structured(fields, 12, b"".join(rows), 2, 3, row_step=41)
    assert arr.shape == (6,)
    np.testing.assert_array_equal(arr["a"], [0, 1, 2, 10, 11, 12])
    np.testing.assert_array_equal(arr["v"][:, 0], [0.5] * 3 + [1.5] * 3)
    np.testing.assert_array_equal(arr["v"][:, 1], [-0.25, -1.25, -2.25] * 2)

    be = cloud_to_structured([("t", 0, 8, 1)], 8, struct.pack(">2d", 1.5, -2.0), 1, 2,
                             is_bigendian=True)
    np.testing.assert_array_equal(be["t"], [1.5, -2.0])
    view = cloud_to_structured([("t", 0, 8, 1)], 8, struct.pack("<d", 4.0), 1, 1, copy=False)
    assert view["t"][0] == 4.0
    with pytest.raises(ValueError):
        cloud_to_structured([("t", 4, 8, 1)], 8, bytes(8), 1, 1)  # field past point_step
    with pytest.raises(ValueError):
        cloud_to_structured([("t", 0, 9, 1)], 8, bytes(8), 1, 1)  # unknown datatype
    with pytest.raises(ValueError):
        cloud_to_structured([("t", 0, 8, 1)], 8, bytes(15), 1, 2)  # short buffer
    assert cloud_to_structured([("t", 0, 8, 1)], 8, b"", 0, 0).shape == (0,)


# ------------------------------------------------------------ (b) hand-packed fixtures
# The drivers' documented layouts, written out literally (not taken from the module).
DOC_XYZIRT = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
              ("ring", 16, 4, 1), ("timestamp", 18, 8, 1)]


def _fixture_lidar() -> LidarScan:
    cols, rings = 3, 4
    pts = np.array([[[c + 0.25, -r - 0.5, c * r + 0.125] for r in range(rings)]
                    for c in range(cols)], np.float32)
    pts[1, 2] = np.nan
    inten = np.array([[10 * c + r for r in range(rings)] for c in range(cols)], np.float32)
    col_t = np.array([0.9000001, 0.95, 1.0])
    return LidarScan(1.0, pts, inten, col_t)


def test_fixture_rslidar_xyzirt() -> None:
    scan = _fixture_lidar()
    assert [tuple(f) for f in RSLIDAR_XYZIRT_FIELDS] == DOC_XYZIRT
    # driver default: column by column, ring within column; '<' = no padding, 26 B
    rec = struct.Struct("<ffffHd")
    assert rec.size == 26
    fixture = b"".join(
        rec.pack(*map(float, scan.points[c, r]), float(scan.intensity[c, r]), r,
                 SIM_EPOCH + scan.column_times[c])
        for c in range(3) for r in range(4))
    cloud = lidar_scan_to_cloud(scan)
    assert (cloud.height, cloud.width, cloud.row_step) == (3, 4, 4 * 26)
    assert cloud.data == fixture  # byte-exact

    by_rows = b"".join(
        rec.pack(*map(float, scan.points[c, r]), float(scan.intensity[c, r]), r,
                 SIM_EPOCH + scan.column_times[c])
        for r in range(4) for c in range(3))
    alt = lidar_scan_to_cloud(scan, width_is_rings=False)
    assert (alt.height, alt.width, alt.row_step) == (4, 3, 3 * 26)
    assert alt.data == by_rows

    arr = cloud_to_structured(DOC_XYZIRT, 26, fixture, 3, 4)
    p = 1 * 4 + 3  # column 1, ring 3
    assert arr["x"][p] == np.float32(1.25) and arr["y"][p] == np.float32(-3.5)
    assert arr["z"][p] == np.float32(3.125) and arr["intensity"][p] == 13.0
    assert arr["ring"][p] == 3 and arr.dtype["ring"] == np.uint16
    assert arr["timestamp"][p] == SIM_EPOCH + 0.95  # float64 exact, at unaligned offset 18
    assert arr["timestamp"][0] == SIM_EPOCH + 0.9000001
    assert np.isnan(arr["x"][1 * 4 + 2]) and np.isnan(arr["z"][1 * 4 + 2])


def test_fixture_rslidar_xyzi() -> None:
    scan = _fixture_lidar()
    assert [tuple(f) for f in RSLIDAR_XYZI_FIELDS] == DOC_XYZIRT[:4]
    fixture = b"".join(struct.pack("<4f", *map(float, scan.points[c, r]),
                                   float(scan.intensity[c, r]))
                       for c in range(3) for r in range(4))
    cloud = lidar_scan_to_cloud(scan, "XYZI")
    assert cloud.point_step == 16 and cloud.data == fixture
    arr = cloud_to_structured(DOC_XYZIRT[:4], 16, fixture, 3, 4)
    assert arr["intensity"][2 * 4 + 1] == 21.0 and arr["x"][2 * 4 + 1] == np.float32(2.25)


def test_fixture_oculii_pcl2() -> None:
    scan = make_radar(np.random.default_rng(4), 0.1, n=5)
    assert [f[0] for f in OCULII_PCL2_FIELDS] == OCULII_NAMES
    assert [(f[1], f[2], f[3]) for f in OCULII_PCL2_FIELDS] == [(4 * i, 7, 1) for i in range(17)]
    rows = []
    for i in range(5):
        vals = [*scan.xyz[i], scan.doppler[i], scan.range[i], scan.power_db[i],
                scan.alpha_deg[i], scan.beta_deg[i], scan.range_accu[i], scan.azi_accu[i],
                scan.ele_accu[i], scan.doppler_accu[i], scan.doppler[i], 0, 0, 0, 0]
        rows.append(struct.pack("<17f", *map(float, vals)))
    fixture = b"".join(rows)
    assert radar_scan_to_cloud2(scan).data == fixture
    doc = [(n, 4 * i, 7, 1) for i, n in enumerate(OCULII_NAMES)]
    arr = cloud_to_structured(doc, 68, fixture, 1, 5)
    np.testing.assert_array_equal(arr["Range"], scan.range)
    np.testing.assert_array_equal(arr["Beta"], scan.beta_deg)
    np.testing.assert_array_equal(arr["recoveredSpeed"], scan.doppler)


# ---------------------------------------------------------- (c) bag, read with rosbag
DURATION = 0.5


def _events(rng: np.random.Generator) -> tuple[list, list, list]:
    lidar = [make_lidar(rng, 0.1 * (k + 1)) for k in range(5)]        # 10 Hz
    radar = [make_radar(rng, 0.03 + k / 14.0) for k in range(7)]       # 14 Hz
    odom = [odom_at(0.01 + 0.02 * k) for k in range(25)]                # 50 Hz
    gt = [gt_at(0.01 + 0.02 * k) for k in range(25)]
    events = sorted(lidar + radar + odom + gt, key=lambda e: e.stamp)
    return events, lidar, radar


@pytest.fixture(scope="module")
def written_bag(tmp_path_factory: pytest.TempPathFactory):
    rosbag = pytest.importorskip("rosbag")
    path = tmp_path_factory.mktemp("bag") / "sim.bag"
    events, lidar, radar = _events(np.random.default_rng(5))
    with SimBagWriter(path, extrinsics(), chunk_threshold=256 * 1024) as w:
        for e in events:
            w.write(e)
    msgs: dict[str, list] = {}
    with rosbag.Bag(str(path)) as bag:
        info = bag.get_type_and_topic_info()
        conn_headers = {}
        for topic, msg, t, hdr in bag.read_messages(return_connection_header=True):
            msgs.setdefault(topic, []).append((msg, t))
            conn_headers[topic] = hdr
    return dict(path=path, events=events, lidar=lidar, radar=radar, msgs=msgs, info=info,
                conn_headers=conn_headers, counts=dict(w.counts), writer=w)


def test_bag_topics_types_counts(written_bag) -> None:
    info, msgs = written_bag["info"], written_bag["msgs"]
    expect = {"/rslidar_points": ("sensor_msgs/PointCloud2", 5),
              "/radar_enhanced_pcl": ("sensor_msgs/PointCloud", 7),
              "/radar_enhanced_pcl2": ("sensor_msgs/PointCloud2", 7),
              "/odom": ("nav_msgs/Odometry", 25), "/tf": ("tf2_msgs/TFMessage", 25),
              "/tf_static": ("tf2_msgs/TFMessage", 1),
              "/ground_truth/odom": ("nav_msgs/Odometry", 25)}
    assert set(DEFAULT_TOPICS.values()) == set(expect)
    got = {t: (v.msg_type, v.message_count) for t, v in info.topics.items()}
    assert got == expect
    assert written_bag["counts"] == {t: n for t, (_, n) in expect.items()}
    assert {t: len(v) for t, v in msgs.items()} == {t: n for t, (_, n) in expect.items()}
    # MD5s equal Debian's generated classes, so rosbag play / subscribers accept them
    import nav_msgs.msg
    import sensor_msgs.msg
    import tf2_msgs.msg

    md5 = {"sensor_msgs/PointCloud2": sensor_msgs.msg.PointCloud2._md5sum,
           "sensor_msgs/PointCloud": sensor_msgs.msg.PointCloud._md5sum,
           "nav_msgs/Odometry": nav_msgs.msg.Odometry._md5sum,
           "tf2_msgs/TFMessage": tf2_msgs.msg.TFMessage._md5sum}
    assert {k: md5[k] for k in info.msg_types} == dict(info.msg_types)
    hdr = {t: {k: v.decode() if isinstance(v, bytes) else v for k, v in h.items()}
           for t, h in written_bag["conn_headers"].items()}
    assert hdr["/tf_static"].get("latching") == "1"  # rosbag play republishes it latched
    assert hdr["/tf"].get("latching") in (None, "0")
    assert hdr["/odom"]["callerid"] == "/ltr2_sim"
    assert hdr["/tf"]["md5sum"] == "94810edda583a504dfda3829e70d7eec"


def test_bag_headers_stamps_seq(written_bag) -> None:
    events, msgs = written_bag["events"], written_bag["msgs"]
    frames = {"/rslidar_points": "rslidar", "/radar_enhanced_pcl": "oculii",
              "/radar_enhanced_pcl2": "oculii", "/odom": "odom",
              "/ground_truth/odom": "world"}
    kinds = {"/rslidar_points": LidarScan, "/radar_enhanced_pcl": RadarScan,
             "/radar_enhanced_pcl2": RadarScan, "/odom": OdomSample,
             "/ground_truth/odom": GroundTruthSample, "/tf": OdomSample}
    for topic, kind in kinds.items():
        stamps = [stamp_to_ns(e.stamp) for e in events if isinstance(e, kind)]
        got = msgs[topic]
        seqs = [m.header.seq if hasattr(m, "header") else m.transforms[0].header.seq
                for m, _ in got]
        assert seqs == list(range(len(got))), topic
        for (m, t), ns in zip(got, stamps, strict=True):
            hs = m.header.stamp if hasattr(m, "header") else m.transforms[0].header.stamp
            assert hs.to_nsec() == ns and t.to_nsec() == ns, topic
            if topic in frames:
                assert m.header.frame_id == frames[topic]
    # absolute UNIX stamps
    first_lidar = msgs["/rslidar_points"][0][0].header.stamp
    assert abs(first_lidar.to_sec() - (SIM_EPOCH + 0.1)) < 1e-6
    assert stamp_to_ns(0.1) == 1_700_000_000_100_000_000


def test_bag_lidar_cloud(written_bag) -> None:
    from sensor_msgs import point_cloud2

    msgs, lidar = written_bag["msgs"]["/rslidar_points"], written_bag["lidar"]
    assert len(msgs) == len(lidar)
    for m, _ in msgs:
        assert (m.height, m.width, m.point_step, m.row_step) == (1800, 32, 26, 32 * 26)
        assert m.is_dense is False and m.is_bigendian is False
        assert [(f.name, f.offset, f.datatype, f.count) for f in m.fields] == DOC_XYZIRT
        assert len(m.data) == 1800 * 32 * 26
    # independent decoder: ROS's own read_points (struct-based) on one full scan
    m, scan = msgs[2][0], lidar[2]
    pts = np.array(list(point_cloud2.read_points(
        m, field_names=("x", "y", "z", "intensity", "ring", "timestamp"), skip_nans=False)))
    assert pts.shape == (1800 * 32, 6)
    np.testing.assert_array_equal(pts[:, :3].astype(np.float32), scan.points.reshape(-1, 3))
    np.testing.assert_array_equal(pts[:, 3].astype(np.float32), scan.intensity.reshape(-1))
    np.testing.assert_array_equal(pts[:, 4], np.tile(np.arange(32), 1800))
    np.testing.assert_allclose(pts[:, 5], np.repeat(SIM_EPOCH + scan.column_times, 32),
                               rtol=0, atol=1e-6)
    n_nan = int(np.isnan(scan.points[..., 0]).sum())
    assert 0.1 < n_nan / (1800 * 32) < 0.2
    assert int(np.isnan(pts[:, 0]).sum()) == n_nan
    dense = list(point_cloud2.read_points(m, field_names=("x",), skip_nans=True))
    assert len(dense) == 1800 * 32 - n_nan
    # our parser on the bytes as rosbag hands them back agrees with the inputs too
    arr = cloud_to_structured(m.fields, m.point_step, m.data, m.height, m.width)
    np.testing.assert_array_equal(arr["ring"].reshape(1800, 32)[5], np.arange(32))
    np.testing.assert_array_equal(arr["z"].reshape(1800, 32), scan.points[..., 2])


def test_bag_radar(written_bag) -> None:
    from sensor_msgs import point_cloud2

    pcl, pcl2 = (written_bag["msgs"][t] for t in ("/radar_enhanced_pcl", "/radar_enhanced_pcl2"))
    for (m, _), (m2, _), scan in zip(pcl, pcl2, written_bag["radar"], strict=True):
        xyz = np.array([[p.x, p.y, p.z] for p in m.points], np.float32)
        np.testing.assert_array_equal(xyz, scan.xyz)
        assert [c.name for c in m.channels] == ["Doppler", "Range", "Power", "Alpha", "Beta"]
        for c, ref in zip(m.channels, [scan.doppler, scan.range, scan.power_db,
                                       scan.alpha_deg, scan.beta_deg], strict=True):
            np.testing.assert_array_equal(np.asarray(c.values, np.float32), ref, err_msg=c.name)
        assert (m2.height, m2.width, m2.point_step, m2.row_step) == (1, 300, 68, 300 * 68)
        assert [(f.name, f.offset, f.datatype, f.count) for f in m2.fields] == [
            (n, 4 * i, 7, 1) for i, n in enumerate(OCULII_NAMES)]
        rows = np.array(list(point_cloud2.read_points(m2)), np.float32)
        assert rows.shape == (300, 17)
        np.testing.assert_array_equal(rows[:, :3], scan.xyz)
        np.testing.assert_array_equal(rows[:, 3], scan.doppler)
        np.testing.assert_array_equal(rows[:, 4], scan.range)
        np.testing.assert_array_equal(rows[:, 11], scan.doppler_accu)
        np.testing.assert_array_equal(rows[:, 12], scan.doppler)
        assert np.all(rows[:, 13:] == 0)


def test_bag_odometry_and_tf(written_bag) -> None:
    msgs, events = written_bag["msgs"], written_bag["events"]
    odoms = [e for e in events if isinstance(e, OdomSample)]
    gts = [e for e in events if isinstance(e, GroundTruthSample)]
    for (m, _), (tfm, _), o in zip(msgs["/odom"], msgs["/tf"], odoms, strict=True):
        assert m.header.frame_id == "odom" and m.child_frame_id == "base_link"
        p, q = m.pose.pose.position, m.pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], o.T_odom_base[:3, 3], atol=1e-12)
        assert abs(np.linalg.norm([q.x, q.y, q.z, q.w]) - 1) < 1e-12
        np.testing.assert_allclose(quat_matrix(q), o.T_odom_base[:3, :3], atol=1e-12)
        np.testing.assert_allclose([m.twist.twist.linear.x, m.twist.twist.angular.z], [1.2, 0.4])
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.all(np.diag(cov) > 0) and np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
        assert np.all(np.diag(np.array(m.twist.covariance).reshape(6, 6)) > 0)
        assert len(tfm.transforms) == 1
        tf = tfm.transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
        tr, rq = tf.transform.translation, tf.transform.rotation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], o.T_odom_base[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_matrix(rq), o.T_odom_base[:3, :3], atol=1e-12)
    for (m, _), g in zip(msgs["/ground_truth/odom"], gts, strict=True):
        assert m.header.frame_id == "world" and m.child_frame_id == "base_link"
        p = m.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], g.T_world_base[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_matrix(m.pose.pose.orientation),
                                   g.T_world_base[:3, :3], atol=1e-12)
        assert m.twist.twist.linear.x == pytest.approx(1.21)

    (st, t), = msgs["/tf_static"]
    first = min(e.stamp for e in events)
    assert t.to_nsec() == stamp_to_ns(first)
    ex = extrinsics()
    got = {tf.child_frame_id: tf for tf in st.transforms}
    assert set(got) == {"rslidar", "oculii"}
    for child, T in (("rslidar", ex.T_base_lidar), ("oculii", ex.T_base_radar)):
        tf = got[child]
        assert tf.header.frame_id == "base_link"
        assert tf.header.stamp.to_nsec() == stamp_to_ns(first)
        tr = tf.transform.translation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_matrix(tf.transform.rotation), T[:3, :3], atol=1e-12)


def test_writer_options_and_lifecycle(tmp_path: Path) -> None:
    rosbag = pytest.importorskip("rosbag")
    rng = np.random.default_rng(6)
    path = tmp_path / "opt.bag"
    topics = {"lidar": "/points", "radar_pcl": None, "ground_truth": None}
    w = SimBagWriter(path, extrinsics(), topics=topics, lidar_layout="XYZI",
                     compression="lz4", lidar_width_is_rings=False)
    w.write(make_lidar(rng, 0.1, cols=20))
    w.write(make_radar(rng, 0.12, n=10))
    w.write(gt_at(0.13))
    with pytest.raises(TypeError):
        w.write("not an event")
    w.close()
    w.close()  # idempotent
    assert w.closed
    with pytest.raises(ValueError):
        w.write(odom_at(0.2))
    with rosbag.Bag(str(path)) as bag:
        info = bag.get_type_and_topic_info()
        assert set(info.topics) == {"/points", "/radar_enhanced_pcl2", "/tf_static"}
        (_, m, _), = bag.read_messages(topics=["/points"])
    assert (m.height, m.width, m.point_step) == (32, 20, 16)
    assert [f.name for f in m.fields] == ["x", "y", "z", "intensity"]

    # both compressions read back with ROS's own decompressors (roslz4, bz2)
    for comp in ("lz4", "bz2"):
        p = tmp_path / f"{comp}.bag"
        scan = make_lidar(rng, 0.3, cols=300)
        with SimBagWriter(p, extrinsics(), compression=comp, chunk_threshold=100_000) as wc:
            wc.write(scan)
            wc.write(odom_at(0.31))
        with rosbag.Bag(str(p)) as bag:
            assert bag.get_compression_info().compression == comp
            got = {t: m for t, m, _ in bag.read_messages()}
        arr = cloud_to_structured(got["/rslidar_points"].fields, 26, got["/rslidar_points"].data,
                                  300, 32)
        np.testing.assert_array_equal(arr["x"].reshape(300, 32), scan.points[..., 0])
        assert got["/odom"].pose.pose.position.x == pytest.approx(1.2 * 0.31)

    # an exception inside the with-block still leaves an indexed, readable bag
    path2 = tmp_path / "exc.bag"
    with pytest.raises(RuntimeError), SimBagWriter(path2, extrinsics()) as w2:
        w2.write(odom_at(0.1))
        raise RuntimeError("boom")
    with rosbag.Bag(str(path2)) as bag:
        assert bag.get_message_count() == 3  # tf_static, odom, tf
    with pytest.raises(Exception, match="exists"):
        SimBagWriter(path2, extrinsics())
    SimBagWriter(path2, extrinsics(), overwrite=True).close()
    with pytest.raises(ValueError):
        SimBagWriter(tmp_path / "x.bag", extrinsics(), topics={"lidarr": "/x"})


# ------------------------------------------------------------------- (d) rosbag info
def test_rosbag_info_cli(written_bag) -> None:
    exe = shutil.which("rosbag")
    if exe is None:
        pytest.skip("rosbag CLI not installed")
    out = subprocess.run([exe, "info", str(written_bag["path"])], capture_output=True,
                         text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    for topic in DEFAULT_TOPICS.values():
        assert topic in out.stdout
    assert "messages:    95" in out.stdout
    assert "tf2_msgs/TFMessage      [94810edda583a504dfda3829e70d7eec]" in out.stdout
    yml = subprocess.run([exe, "info", "--yaml", "--key=duration", str(written_bag["path"])],
                         capture_output=True, text=True, timeout=20)
    assert yml.returncode == 0
    assert float(yml.stdout) == pytest.approx(0.5 - 0.01, abs=1e-6)  # first gt .. last lidar


# ----------------------------------------------------------- (e) SIGKILL + reindex
KILLED_WRITER = textwrap.dedent("""
    import json, sys, time, os
    import numpy as np
    from ltr2_sim.bagwriter import SimBagWriter
    from ltr2_sim.types import Extrinsics, LidarScan, OdomSample
    path = sys.argv[1]
    w = SimBagWriter(path, Extrinsics(np.eye(4), np.eye(4)), chunk_threshold=64 * 1024)
    boundaries, seen = [], 0
    for k in range(40):
        st = 0.1 * (k + 1)
        pts = np.full((100, 32, 3), k, np.float32)   # 83 KB: every scan closes a chunk
        w.write(LidarScan(st, pts, np.ones((100, 32), np.float32), st - 0.1 + np.arange(100) / 1e3))
        for j in range(5):
            T = np.eye(4); T[0, 3] = k + j / 10
            w.write(OdomSample(st + 0.02 * j, T, np.zeros(3), np.zeros(3)))
        if w.messages_on_disk != seen:
            seen = w.messages_on_disk
            boundaries.append((os.path.getsize(path), seen))
    print(json.dumps({"written": w.messages_written, "boundaries": boundaries}), flush=True)
    time.sleep(120)  # never closes: killed here
""")


@pytest.mark.parametrize("cut_mid_chunk", [False, True])
def test_sigkill_then_reindex(tmp_path: Path, cut_mid_chunk: bool) -> None:
    rosbag = pytest.importorskip("rosbag")
    exe = shutil.which("rosbag")
    if exe is None:
        pytest.skip("rosbag CLI not installed")
    path = tmp_path / "killed.bag"
    script = tmp_path / "writer.py"
    script.write_text(KILLED_WRITER)
    pythonpath = os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": pythonpath}
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            text=True, env=env)
    try:
        line = proc.stdout.readline()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    report = json.loads(line)
    boundaries = report["boundaries"]
    size, on_disk = boundaries[-1]
    assert report["written"] == 1 + 40 * 11  # tf_static + (lidar + 5 odom + 5 tf) x 40
    assert 30 <= len(boundaries) and on_disk < report["written"]  # open chunk lost
    assert path.stat().st_size == size  # every finished chunk reached the file
    if cut_mid_chunk:  # a kill during a chunk write leaves a torn last chunk
        (prev_size, prev_on_disk) = boundaries[-2]
        with path.open("r+b") as f:
            f.truncate((prev_size + size) // 2)
        expected = prev_on_disk
    else:
        expected = on_disk

    with pytest.raises(rosbag.ROSBagUnindexedException):
        rosbag.Bag(str(path))
    res = subprocess.run([exe, "reindex", str(path)], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "killed.orig.bag").exists()
    with rosbag.Bag(str(path)) as bag:
        assert bag.get_message_count() == expected
        lidar = [(m, t) for _, m, t in bag.read_messages(topics=["/rslidar_points"])]
        odom = [m for _, m, _ in bag.read_messages(topics=["/odom"])]
        assert len(list(bag.read_messages(topics=["/tf_static"]))) == 1
    # recovered messages decode to what was written, in order
    assert len(lidar) >= 25
    for k, (m, t) in enumerate(lidar):
        assert m.header.seq == k and t.to_nsec() == stamp_to_ns(0.1 * (k + 1))
        arr = cloud_to_structured(m.fields, m.point_step, m.data, m.height, m.width)
        assert np.all(arr["x"] == k) and np.all(arr["ring"].reshape(100, 32)[0] == np.arange(32))
    for i, m in enumerate(odom):
        assert m.pose.pose.position.x == pytest.approx(i // 5 + (i % 5) / 10)
    info = subprocess.run([exe, "info", str(path)], capture_output=True, text=True, timeout=20)
    assert info.returncode == 0 and "/rslidar_points" in info.stdout
