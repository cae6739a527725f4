"""ltr2_sim.ros_messages: simulator records -> rospy messages (no ROS master needed)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

rospy = pytest.importorskip("rospy")
point_cloud2 = pytest.importorskip("sensor_msgs.point_cloud2")

from ltr2_sim import ros_messages as rm  # noqa: E402
from ltr2_sim import types as st  # noqa: E402

SIM_EPOCH = st.SIM_EPOCH
Extrinsics, GroundTruthSample, OdomSample = st.Extrinsics, st.GroundTruthSample, st.OdomSample
LidarScan, RadarScan = st.LidarScan, st.RadarScan


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def matrix_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def roundtrip(msg):
    """Serialize and deserialize: catches wrong Python types in any field."""
    buf = io.BytesIO()
    msg.serialize(buf)
    out = type(msg)()
    out.deserialize(buf.getvalue())
    return out


@pytest.fixture
def lidar_scan() -> LidarScan:
    cols, rings = 5, 4
    pts = np.zeros((cols, rings, 3), dtype=np.float32)
    for c in range(cols):
        for r in range(rings):
            pts[c, r] = (c + 1.0, 0.5 * r, -0.25 * c + 0.1 * r)
    pts[2, 1] = np.nan  # a lost return, kept by the driver
    intensity = np.arange(cols * rings, dtype=np.float32).reshape(cols, rings)
    column_times = 12.0 + np.arange(cols) * 0.02
    return LidarScan(
        stamp=float(column_times[-1]), points=pts, intensity=intensity, column_times=column_times
    )


@pytest.fixture
def radar_scan() -> RadarScan:
    n = 6
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-10, 10, (n, 3)).astype(np.float32)
    f = lambda k: (np.arange(n, dtype=np.float32) + k)  # noqa: E731
    return RadarScan(
        stamp=3.25,
        xyz=xyz,
        doppler=f(0.5) * -0.1,
        range=np.linalg.norm(xyz, axis=1).astype(np.float32),
        power_db=f(10.0),
        alpha_deg=f(-3.0),
        beta_deg=f(1.0),
        range_accu=f(0.1),
        azi_accu=f(0.2),
        ele_accu=f(0.3),
        doppler_accu=f(0.4),
        label_moving=np.zeros(n, bool),
        label_ghost=np.zeros(n, bool),
        label_clutter=np.zeros(n, bool),
    )


# --------------------------------------------------------------------------- time


def test_stamp_is_epoch_plus_sim_seconds_exactly():
    st = rm.stamp_from_sim(1.5)
    assert (st.secs, st.nsecs) == (int(SIM_EPOCH) + 1, 500_000_000)
    st = rm.stamp_from_sim(0.0714285714)  # a radar period: rounded to the nanosecond
    assert (st.secs, st.nsecs) == (int(SIM_EPOCH), 71_428_571)
    assert rm.sim_from_stamp(rm.stamp_from_sim(1234.567)) == pytest.approx(1234.567, abs=1e-9)
    assert rm.clock_msg(2.0).clock == rospy.Time(int(SIM_EPOCH) + 2, 0)
    assert rm.stamp_from_sim(1.0, epoch=100.0) == rospy.Time(101, 0)


# --------------------------------------------------------------------------- rotations


def test_quaternion_of_known_rotations():
    s = math.sqrt(0.5)
    assert rm.quaternion_from_matrix(rot_z(math.pi / 2)) == pytest.approx((0, 0, s, s))
    assert rm.quaternion_from_matrix(rot_x(math.pi / 2)) == pytest.approx((s, 0, 0, s))
    # 180 deg about x: trace -1, exercises the non-trace branch; w >= 0 by convention
    assert rm.quaternion_from_matrix(rot_x(math.pi)) == pytest.approx((1, 0, 0, 0), abs=1e-12)
    assert rm.quaternion_from_matrix(np.eye(3)) == pytest.approx((0, 0, 0, 1))


def test_quaternion_roundtrip_random_rotations():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = matrix_from_quaternion(*q)
        out = np.array(rm.quaternion_from_matrix(R))
        assert out[3] >= 0.0
        assert np.linalg.norm(out) == pytest.approx(1.0)
        np.testing.assert_allclose(matrix_from_quaternion(*out), R, atol=1e-12)


# --------------------------------------------------------------------------- lidar


def test_lidar_cloud_xyzirt(lidar_scan):
    msg = rm.lidar_msg(lidar_scan)
    assert msg.header.frame_id == "rslidar"
    assert msg.header.stamp == rm.stamp_from_sim(lidar_scan.stamp)
    cols, rings = lidar_scan.num_columns, lidar_scan.num_rings
    assert (msg.height, msg.width) == (cols, rings)  # rslidar_sdk default: width = rings
    assert msg.point_step == 26
    assert msg.row_step == rings * 26
    assert len(msg.data) == cols * rings * 26
    assert not msg.is_dense and not msg.is_bigendian
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    assert fields == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
        ("ring", 16, 4, 1), ("timestamp", 18, 8, 1),
    ]

    msg = roundtrip(msg)
    got = list(point_cloud2.read_points(msg, field_names=("x", "y", "z", "ring"), skip_nans=True))
    expected = []
    for c in range(cols):
        for r in range(rings):
            p = lidar_scan.points[c, r]
            if np.isfinite(p).all():
                expected.append((*p.tolist(), r))
    assert len(got) == cols * rings - 1
    np.testing.assert_allclose(np.array(got), np.array(expected), rtol=0, atol=1e-6)

    # read_points yields the fields in the cloud's order
    all_pts = list(point_cloud2.read_points(msg, field_names=("x", "intensity", "timestamp")))
    assert len(all_pts) == cols * rings  # the NaN point is kept
    assert math.isnan(all_pts[2 * rings + 1][0])
    # per-point timestamp: absolute UNIX time of the column, same epoch as the header
    np.testing.assert_allclose(
        [p[2] for p in all_pts[::rings]], SIM_EPOCH + lidar_scan.column_times, rtol=0, atol=1e-6
    )
    np.testing.assert_allclose([p[1] for p in all_pts], lidar_scan.intensity.reshape(-1))


def test_lidar_cloud_xyzi_and_rows(lidar_scan):
    msg = rm.lidar_msg(lidar_scan, layout="XYZI")
    assert msg.point_step == 16
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
    assert len(msg.data) == lidar_scan.num_columns * lidar_scan.num_rings * 16

    msg = rm.lidar_msg(lidar_scan, width_is_rings=False)
    assert (msg.height, msg.width) == (lidar_scan.num_rings, lidar_scan.num_columns)
    assert msg.row_step == lidar_scan.num_columns * 26
    rings = [p[0] for p in point_cloud2.read_points(msg, field_names=("ring",))]
    assert rings == [r for r in range(lidar_scan.num_rings) for _ in range(lidar_scan.num_columns)]


# --------------------------------------------------------------------------- radar


def test_radar_pcl2_seventeen_fields(radar_scan):
    msg = roundtrip(rm.radar_pcl2_msg(radar_scan))
    assert msg.header.frame_id == "oculii"
    assert msg.header.stamp == rospy.Time(int(SIM_EPOCH) + 3, 250_000_000)
    assert (msg.height, msg.width) == (1, len(radar_scan))
    assert msg.point_step == 68 and msg.row_step == 68 * len(radar_scan)
    assert len(msg.data) == 68 * len(radar_scan)
    names = [f.name for f in msg.fields]
    assert names[:8] == ["x", "y", "z", "Doppler", "Range", "Power", "Alpha", "Beta"]
    assert len(names) == 17 and names[-1] == "dopplerCorrectionFlag"
    assert all(f.datatype == 7 and f.count == 1 for f in msg.fields)
    got = np.array(
        list(point_cloud2.read_points(msg, field_names=("x", "y", "z", "Doppler", "Power")))
    )
    np.testing.assert_allclose(got[:, :3], radar_scan.xyz, atol=1e-6)
    np.testing.assert_allclose(got[:, 3], radar_scan.doppler, atol=1e-6)
    np.testing.assert_allclose(got[:, 4], radar_scan.power_db, atol=1e-6)


def test_radar_pcl_channels(radar_scan):
    msg = roundtrip(rm.radar_pcl_msg(radar_scan))
    assert msg.header.frame_id == "oculii"
    assert msg.header.stamp == rm.stamp_from_sim(3.25)
    assert len(msg.points) == len(radar_scan)
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in msg.points], radar_scan.xyz, atol=1e-6)
    assert [c.name for c in msg.channels] == ["Doppler", "Range", "Power", "Alpha", "Beta"]
    expected = [radar_scan.doppler, radar_scan.range, radar_scan.power_db,
                radar_scan.alpha_deg, radar_scan.beta_deg]
    for ch, values in zip(msg.channels, expected, strict=True):
        np.testing.assert_allclose(ch.values, values, atol=1e-6)


def test_empty_radar_frame():
    e = np.zeros(0, np.float32)
    scan = RadarScan(0.5, np.zeros((0, 3), np.float32), e, e, e, e, e, e, e, e, e,
                     np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, bool))
    assert roundtrip(rm.radar_pcl2_msg(scan)).width == 0
    assert len(roundtrip(rm.radar_pcl_msg(scan)).points) == 0


# --------------------------------------------------------------------------- odometry, tf


def test_odometry_and_tf():
    T = rot_z(math.pi / 2)
    T[:3, 3] = [1.0, 2.0, 0.3]
    s = OdomSample(stamp=4.0, T_odom_base=T, linear=np.array([0.5, 0.0, 0.0]),
                   angular=np.array([0.0, 0.0, 0.2]))
    msg = roundtrip(rm.odom_msg(s))
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    assert msg.header.stamp == rospy.Time(int(SIM_EPOCH) + 4, 0)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((1.0, 2.0, 0.3))
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0, 0, math.sqrt(0.5), math.sqrt(0.5)))
    assert msg.twist.twist.linear.x == pytest.approx(0.5)
    assert msg.twist.twist.angular.z == pytest.approx(0.2)

    tf = roundtrip(rm.odom_tf_msg(s))
    assert len(tf.transforms) == 1
    t = tf.transforms[0]
    assert t.header.frame_id == "odom" and t.child_frame_id == "base_link"
    assert t.header.stamp == msg.header.stamp
    assert t.transform.translation.y == pytest.approx(2.0)
    assert t.transform.rotation.z == pytest.approx(math.sqrt(0.5))

    g = GroundTruthSample(stamp=4.0, T_world_base=T, linear=np.zeros(3), angular=np.zeros(3))
    gt = roundtrip(rm.ground_truth_msg(g))
    assert gt.header.frame_id == "world" and gt.child_frame_id == "base_link"


def test_static_tf_and_path():
    T_bl = np.eye(4)
    T_bl[:3, 3] = [0.05, 0.0, 0.62]
    T_br = np.eye(4)
    T_br[:3, 3] = [0.36, 0.0, 0.30]
    T_wo = rot_z(0.3)
    T_wo[:3, 3] = [10.0, -5.0, 1.0]
    msg = roundtrip(rm.static_tf_msg(Extrinsics(T_bl, T_br), T_wo))
    pairs = [(t.header.frame_id, t.child_frame_id) for t in msg.transforms]
    assert pairs == [("world", "odom"), ("base_link", "rslidar"), ("base_link", "oculii")]
    wo = msg.transforms[0].transform
    assert (wo.translation.x, wo.translation.y, wo.translation.z) == pytest.approx((10, -5, 1))
    assert wo.rotation.z == pytest.approx(math.sin(0.15))
    assert msg.transforms[1].transform.translation.z == pytest.approx(0.62)
    assert msg.transforms[2].transform.translation.x == pytest.approx(0.36)

    xyz = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [1.0, 2.0, 1.0]])
    path = roundtrip(rm.path_msg(xyz))
    assert path.header.frame_id == "world"
    assert len(path.poses) == 4
    assert all(ps.header.frame_id == "world" for ps in path.poses)
    assert path.poses[3].pose.position.z == pytest.approx(1.0)
    q = path.poses[0].pose.orientation  # heading +y: yaw 90 deg
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0, 0, math.sqrt(0.5), math.sqrt(0.5)))
    q = path.poses[2].pose.orientation  # +x and up 45 deg: pitch -45 deg (nose up)
    R = matrix_from_quaternion(q.x, q.y, q.z, q.w)
    np.testing.assert_allclose(R[:, 0], [math.sqrt(0.5), 0, math.sqrt(0.5)], atol=1e-12)
    assert len(rm.path_msg(np.zeros((0, 3))).poses) == 0


def test_event_dispatch(lidar_scan, radar_scan):
    odom = OdomSample(1.0, np.eye(4), np.zeros(3), np.zeros(3))
    gt = GroundTruthSample(1.0, np.eye(4), np.zeros(3), np.zeros(3))
    topics = lambda ev: [t for t, _ in rm.event_messages(ev)]  # noqa: E731
    assert topics(lidar_scan) == ["/rslidar_points"]
    assert topics(radar_scan) == ["/radar_enhanced_pcl", "/radar_enhanced_pcl2"]
    assert topics(odom) == ["/odom", "/tf"]
    assert topics(gt) == ["/ground_truth/odom"]
    (_, msg), = rm.event_messages(lidar_scan, lidar_layout="XYZI", epoch=0.0)
    assert msg.point_step == 16 and msg.header.stamp == rospy.Time(12, 80_000_000)
    with pytest.raises(TypeError):
        rm.event_messages(object())
