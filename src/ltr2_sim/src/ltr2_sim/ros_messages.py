"""Simulator records (:mod:`ltr2_sim.types`) as rospy messages, with the real drivers' layouts.

This is the only module of ``ltr2_sim`` besides :mod:`ltr2_sim.sim_node` that imports
rospy message classes; everything here is a pure function of its arguments, so it is
testable without a ROS master. Byte layouts come from :mod:`ltr2_sim.layouts` (which packs
records into the drivers' layouts of :mod:`ltr2_core.layouts`), which the bag writer uses
too, so a bag and the live node carry identical clouds.

Topics (DESIGN.md §4) and what each record becomes:

- :class:`~ltr2_sim.types.LidarScan` -> ``/rslidar_points`` ``sensor_msgs/PointCloud2``
  (rslidar_sdk XYZIRT or XYZI, width = rings by default, NaNs kept).
- :class:`~ltr2_sim.types.RadarScan` -> ``/radar_enhanced_pcl`` ``sensor_msgs/PointCloud``
  (channels Doppler, Range, Power, Alpha, Beta) and ``/radar_enhanced_pcl2``
  ``sensor_msgs/PointCloud2`` (17 float32 fields).
- :class:`~ltr2_sim.types.OdomSample` -> ``/odom`` ``nav_msgs/Odometry`` (odom -> base_link,
  twist in base_link as scout_ros gives it) and one ``/tf`` transform odom -> base_link.
- :class:`~ltr2_sim.types.GroundTruthSample` -> ``/ground_truth/odom`` ``nav_msgs/Odometry``
  in ``world`` (evaluation only; deliberately not on ``/tf``).
- static: ``/tf_static`` world -> odom (the start pose), base_link -> rslidar,
  base_link -> oculii; ``/sim/path`` ``nav_msgs/Path`` of the route in ``world``.

Stamps are ``epoch + sim seconds`` computed in integer nanoseconds (``SIM_EPOCH`` by
default), so the same sim time always gives the same ``rospy.Time``.
"""

from __future__ import annotations

import math

import numpy as np
import rospy
from geometry_msgs.msg import (
    Point32,
    Pose,
    PoseStamped,
    Quaternion,
    Transform,
    TransformStamped,
    Vector3,
)
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import ChannelFloat32, PointCloud, PointCloud2, PointField
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from ltr2_core.layouts import Cloud2, Field

from . import layouts
from .types import (
    SIM_EPOCH,
    Extrinsics,
    GroundTruthSample,
    LidarScan,
    OdomSample,
    RadarScan,
)

LIDAR_TOPIC = "/rslidar_points"
RADAR_PCL_TOPIC = "/radar_enhanced_pcl"
RADAR_PCL2_TOPIC = "/radar_enhanced_pcl2"
ODOM_TOPIC = "/odom"
GROUND_TRUTH_TOPIC = "/ground_truth/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
PATH_TOPIC = "/sim/path"
WORLD_FRAME = "world"
ODOM_FRAME = "odom"


# --------------------------------------------------------------------------- time


def stamp_from_sim(t: float, epoch: float = SIM_EPOCH) -> rospy.Time:
    """``rospy.Time`` of sim time ``t`` seconds: ``epoch + t``, rounded to nanoseconds.

    Epoch and offset are rounded separately in integer nanoseconds, so no float64
    precision is lost at UNIX-time magnitudes.
    """
    ns = round(epoch * 1e9) + round(float(t) * 1e9)
    return rospy.Time(ns // 1_000_000_000, ns % 1_000_000_000)


def sim_from_stamp(stamp: rospy.Time, epoch: float = SIM_EPOCH) -> float:
    """Inverse of :func:`stamp_from_sim` (sim seconds of a ROS stamp)."""
    return (stamp.to_nsec() - round(epoch * 1e9)) * 1e-9


def header(stamp: float, frame_id: str, epoch: float = SIM_EPOCH) -> Header:
    return Header(stamp=stamp_from_sim(stamp, epoch), frame_id=frame_id)


def clock_msg(t: float, epoch: float = SIM_EPOCH) -> Clock:
    """``rosgraph_msgs/Clock`` at sim time ``t``."""
    return Clock(clock=stamp_from_sim(t, epoch))


# --------------------------------------------------------------------------- geometry


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of a 3x3 rotation (or the rotation of a 4x4), w >= 0.

    Shepperd's method: branch on the largest diagonal term for numerical stability.
    """
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (m[2, 1] - m[1, 2]) / s
        y = (m[0, 2] - m[2, 0]) / s
        z = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w = (m[2, 1] - m[1, 2]) / s
        x = 0.25 * s
        y = (m[0, 1] + m[1, 0]) / s
        z = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w = (m[0, 2] - m[2, 0]) / s
        x = (m[0, 1] + m[1, 0]) / s
        y = 0.25 * s
        z = (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w = (m[1, 0] - m[0, 1]) / s
        x = (m[0, 2] + m[2, 0]) / s
        y = (m[1, 2] + m[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def quaternion_msg(T: np.ndarray) -> Quaternion:
    x, y, z, w = quaternion_from_matrix(T)
    return Quaternion(x=x, y=y, z=z, w=w)


def pose_msg(T: np.ndarray) -> Pose:
    """``geometry_msgs/Pose`` of a 4x4 ``T_parent_child``."""
    T = np.asarray(T, dtype=np.float64)
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation = quaternion_msg(T)
    return p


def transform_msg(
    T_parent_child: np.ndarray,
    parent: str,
    child: str,
    stamp: float,
    epoch: float = SIM_EPOCH,
) -> TransformStamped:
    """``geometry_msgs/TransformStamped`` parent -> child (``p_parent = T @ p_child``)."""
    T = np.asarray(T_parent_child, dtype=np.float64)
    tr = Transform(
        translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=quaternion_msg(T),
    )
    return TransformStamped(
        header=header(stamp, parent, epoch), child_frame_id=child, transform=tr
    )


# --------------------------------------------------------------------------- clouds


def _point_fields(fields: tuple[Field, ...]) -> list[PointField]:
    return [
        PointField(name=name, offset=offset, datatype=datatype, count=count)
        for name, offset, datatype, count in fields
    ]


def cloud2_msg(body: Cloud2, hdr: Header) -> PointCloud2:
    """A ``sensor_msgs/PointCloud2`` from a :class:`~ltr2_core.layouts.Cloud2` body and a header."""
    return PointCloud2(
        header=hdr,
        height=body.height,
        width=body.width,
        fields=_point_fields(body.fields),
        is_bigendian=False,
        point_step=body.point_step,
        row_step=body.row_step,
        data=body.data,
        is_dense=body.is_dense,
    )


def lidar_msg(
    scan: LidarScan,
    layout: str = "XYZIRT",
    width_is_rings: bool = True,
    epoch: float = SIM_EPOCH,
) -> PointCloud2:
    """``/rslidar_points`` of one sweep; the per-point ``timestamp`` uses the same epoch."""
    body = layouts.lidar_scan_to_cloud(scan, layout, width_is_rings, epoch=epoch)
    return cloud2_msg(body, header(scan.stamp, scan.frame_id, epoch))


def radar_pcl2_msg(scan: RadarScan, epoch: float = SIM_EPOCH) -> PointCloud2:
    """``/radar_enhanced_pcl2``: the Oculii 17-field PointCloud2."""
    return cloud2_msg(layouts.radar_scan_to_cloud2(scan), header(scan.stamp, scan.frame_id, epoch))


def radar_pcl_msg(scan: RadarScan, epoch: float = SIM_EPOCH) -> PointCloud:
    """``/radar_enhanced_pcl``: the Oculii PointCloud with its five channels."""
    body = layouts.radar_scan_to_channels(scan)
    pts = body.points.astype(np.float64).tolist()
    return PointCloud(
        header=header(scan.stamp, scan.frame_id, epoch),
        points=[Point32(x=p[0], y=p[1], z=p[2]) for p in pts],
        channels=[
            ChannelFloat32(name=name, values=values.astype(np.float64).tolist())
            for name, values in body.channels
        ],
    )


# --------------------------------------------------------------------------- odometry


def _odometry(
    T: np.ndarray,
    linear: np.ndarray,
    angular: np.ndarray,
    stamp: float,
    frame_id: str,
    child_frame_id: str,
    epoch: float,
) -> Odometry:
    msg = Odometry(header=header(stamp, frame_id, epoch), child_frame_id=child_frame_id)
    msg.pose.pose = pose_msg(T)
    lin = np.asarray(linear, dtype=np.float64).reshape(3)
    ang = np.asarray(angular, dtype=np.float64).reshape(3)
    msg.twist.twist.linear = Vector3(x=float(lin[0]), y=float(lin[1]), z=float(lin[2]))
    msg.twist.twist.angular = Vector3(x=float(ang[0]), y=float(ang[1]), z=float(ang[2]))
    return msg


def odom_msg(sample: OdomSample, epoch: float = SIM_EPOCH) -> Odometry:
    """``/odom`` as scout_ros publishes it: pose in odom, twist in base_link, no covariance."""
    return _odometry(
        sample.T_odom_base, sample.linear, sample.angular, sample.stamp,
        sample.frame_id, sample.child_frame_id, epoch,
    )


def ground_truth_msg(sample: GroundTruthSample, epoch: float = SIM_EPOCH) -> Odometry:
    """``/ground_truth/odom``: true pose in ``world``, true body-frame twist."""
    return _odometry(
        sample.T_world_base, sample.linear, sample.angular, sample.stamp,
        sample.frame_id, sample.child_frame_id, epoch,
    )


def odom_tf_msg(sample: OdomSample, epoch: float = SIM_EPOCH) -> TFMessage:
    """``/tf`` odom -> base_link of one odometry sample."""
    return TFMessage(
        transforms=[
            transform_msg(
                sample.T_odom_base, sample.frame_id, sample.child_frame_id, sample.stamp, epoch
            )
        ]
    )


# --------------------------------------------------------------------------- static


def static_tf_msg(
    extrinsics: Extrinsics,
    T_world_odom: np.ndarray,
    stamp: float = 0.0,
    epoch: float = SIM_EPOCH,
    world_frame: str = WORLD_FRAME,
    odom_frame: str = ODOM_FRAME,
) -> TFMessage:
    """``/tf_static`` (latched): world -> odom, base_link -> rslidar, base_link -> oculii."""
    e = extrinsics
    return TFMessage(
        transforms=[
            transform_msg(T_world_odom, world_frame, odom_frame, stamp, epoch),
            transform_msg(e.T_base_lidar, e.base_frame, e.lidar_frame, stamp, epoch),
            transform_msg(e.T_base_radar, e.base_frame, e.radar_frame, stamp, epoch),
        ]
    )


def path_msg(
    path_xyz: np.ndarray,
    stamp: float = 0.0,
    epoch: float = SIM_EPOCH,
    frame_id: str = WORLD_FRAME,
) -> Path:
    """``nav_msgs/Path`` of the route centre line; each pose faces along the route.

    Orientation is yaw and pitch of the segment to the next point (the last point keeps
    the previous heading), roll zero.
    """
    xyz = np.asarray(path_xyz, dtype=np.float64).reshape(-1, 3)
    hdr = header(stamp, frame_id, epoch)
    msg = Path(header=hdr)
    if len(xyz) == 0:
        return msg
    d = np.diff(xyz, axis=0)
    if len(d) == 0:
        d = np.array([[1.0, 0.0, 0.0]])
    d = np.vstack([d, d[-1:]])
    yaw = np.arctan2(d[:, 1], d[:, 0])
    pitch = -np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    # q = q_yaw * q_pitch (ZYX with roll 0)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    qx, qy, qz, qw = -sy * sp, cy * sp, sy * cp, cy * cp
    for i in range(len(xyz)):
        ps = PoseStamped(header=hdr)
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in xyz[i])
        ps.pose.orientation = Quaternion(
            x=float(qx[i]), y=float(qy[i]), z=float(qz[i]), w=float(qw[i])
        )
        msg.poses.append(ps)
    return msg


# --------------------------------------------------------------------------- dispatch


def event_messages(
    event: LidarScan | RadarScan | OdomSample | GroundTruthSample,
    *,
    epoch: float = SIM_EPOCH,
    lidar_layout: str = "XYZIRT",
    lidar_width_is_rings: bool = True,
) -> list[tuple[str, object]]:
    """``(topic, message)`` pairs that one simulator event becomes, in publish order."""
    if isinstance(event, LidarScan):
        return [(LIDAR_TOPIC, lidar_msg(event, lidar_layout, lidar_width_is_rings, epoch))]
    if isinstance(event, RadarScan):
        return [
            (RADAR_PCL_TOPIC, radar_pcl_msg(event, epoch)),
            (RADAR_PCL2_TOPIC, radar_pcl2_msg(event, epoch)),
        ]
    if isinstance(event, OdomSample):
        return [(ODOM_TOPIC, odom_msg(event, epoch)), (TF_TOPIC, odom_tf_msg(event, epoch))]
    if isinstance(event, GroundTruthSample):
        return [(GROUND_TRUTH_TOPIC, ground_truth_msg(event, epoch))]
    raise TypeError(f"not a simulator event: {type(event).__name__}")
