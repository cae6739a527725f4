"""Stream simulator events into a ROS 1 bag with the real drivers' message layouts.

Written with ``rosbags`` (no ROS installation needed to write); the result is read by
``rosbag info`` / ``rosbag play`` and Debian's ``rosbag`` Python API. Messages are
serialised and appended to the open chunk as they arrive; each chunk is written to the
file and flushed as soon as it passes ``chunk_threshold`` bytes, so memory stays bounded
and a recording killed midway (even by SIGKILL) loses at most the last open chunk:
``rosbag reindex`` repairs the rest.

Topics (keys of :data:`DEFAULT_TOPICS`; override any name, or map it to ``None`` to drop it):

=================  =======================  ================================================
key                default topic            message
=================  =======================  ================================================
``lidar``          ``/rslidar_points``      sensor_msgs/PointCloud2, rslidar_sdk layout
``radar_pcl``      ``/radar_enhanced_pcl``  sensor_msgs/PointCloud, Oculii channels
``radar_pcl2``     ``/radar_enhanced_pcl2`` sensor_msgs/PointCloud2, Oculii 17 fields
``odom``           ``/odom``                nav_msgs/Odometry ``odom`` -> ``base_link``
``tf``             ``/tf``                  tf2_msgs/TFMessage ``odom`` -> ``base_link``
``tf_static``      ``/tf_static``           tf2_msgs/TFMessage, base -> sensors, latched
``ground_truth``   ``/ground_truth/odom``   nav_msgs/Odometry ``world`` -> ``base_link``
=================  =======================  ================================================

Header stamps and bag record times are ``SIM_EPOCH + event.stamp``; ``header.seq`` counts
per topic from 0.

An existing file is replaced only with ``overwrite``, and then only a ROS bag or an empty
file (:func:`check_bag_output`: a route database given as a bag path is never replaced).
With ``atomic=True`` (what ``ltr2 sim record`` uses) the bag is written to
``.NAME.partial`` beside ``path`` and renamed onto it by :meth:`SimBagWriter.publish`, so
an earlier bag at ``path`` stays as it was until the new one is complete.
"""

from __future__ import annotations

import functools
import io
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import lz4.frame
import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.rosbag1.reader import RecordType
from rosbags.rosbag1.writer import Header
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from ltr2_core.atomic import OutputError, check_output, partial_path, replace_into_place

from .layouts import lidar_scan_to_cloud, radar_scan_to_channels, radar_scan_to_cloud2
from .types import (
    SIM_EPOCH,
    Extrinsics,
    GroundTruthSample,
    LidarScan,
    OdomSample,
    RadarScan,
)

DEFAULT_TOPICS: dict[str, str] = {
    "lidar": "/rslidar_points",
    "radar_pcl": "/radar_enhanced_pcl",
    "radar_pcl2": "/radar_enhanced_pcl2",
    "odom": "/odom",
    "tf": "/tf",
    "tf_static": "/tf_static",
    "ground_truth": "/ground_truth/odom",
}

#: Definition of tf2_msgs/TFMessage (not in rosbags' ROS1_NOETIC store); MD5 94810edd...
TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"

#: Diagonal of /odom pose covariance, ROS order x y z roll pitch yaw (m², rad²).
ODOM_POSE_COV_DIAG = (1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 2e-3)
#: Diagonal of /odom twist covariance, ROS order vx vy vz wx wy wz ((m/s)², (rad/s)²).
ODOM_TWIST_COV_DIAG = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
#: Ground truth is exact; a tiny diagonal keeps consumers that invert it happy.
GT_COV_DIAG = (1e-9,) * 6

DEFAULT_CHUNK_THRESHOLD = 2 * 1024 * 1024
CALLERID = "/ltr2_sim"

_MSGTYPES = {
    "lidar": "sensor_msgs/msg/PointCloud2",
    "radar_pcl": "sensor_msgs/msg/PointCloud",
    "radar_pcl2": "sensor_msgs/msg/PointCloud2",
    "odom": "nav_msgs/msg/Odometry",
    "tf": TF_MESSAGE_TYPE,
    "tf_static": TF_MESSAGE_TYPE,
    "ground_truth": "nav_msgs/msg/Odometry",
}


_BAG_MAGIC = b"#ROSBAG"
_SQLITE_MAGIC = b"SQLite format 3\x00"


def check_bag_output(path: str | os.PathLike[str], overwrite: bool = False, what: str = "bag") -> Path:
    """Refuse a bag destination before anything is written (:class:`OutputError`, one line).

    Refused: a folder at ``path`` or a missing parent folder, an existing file without
    ``overwrite`` (the message names ``--overwrite``), and, even with it, any file that is
    neither a ROS bag nor empty: a route database or a config never gets replaced by a bag.
    """
    p = check_output(path, overwrite=overwrite, what=what)
    if p.exists() and not _replaceable_bag(p):
        kind = "an SQLite database (an LTR2 route?)" if _head(p, len(_SQLITE_MAGIC)) == _SQLITE_MAGIC else \
            "not a ROS bag"
        raise OutputError(f"{what} {p}: exists and is {kind}; refusing to replace it")
    return p


def _head(path: Path, n: int) -> bytes:
    try:
        with path.open("rb") as f:
            return f.read(n)
    except OSError:
        return b""


def _replaceable_bag(path: Path) -> bool:
    """An empty file or a ROS bag: the only files ``overwrite`` may replace with a bag."""
    try:
        if path.is_file() and path.stat().st_size == 0:
            return True
    except OSError:
        return False
    return path.is_file() and _head(path, len(_BAG_MAGIC)) == _BAG_MAGIC


@functools.cache
def make_typestore() -> Any:
    """ROS1 Noetic typestore with ``tf2_msgs/msg/TFMessage`` registered (cached)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(TF_MESSAGE_MSG, TF_MESSAGE_TYPE))
    return store


def stamp_to_ns(stamp: float, epoch: float = SIM_EPOCH) -> int:
    """``epoch + stamp`` seconds as integer nanoseconds, without float64 precision loss."""
    whole = round(epoch)
    return whole * 1_000_000_000 + round((epoch - whole) * 1e9) + round(float(stamp) * 1e9)


def quaternion_xyzw(T: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), ROS order, of the rotation block of a 4x4 pose."""
    return Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat()


class _FlushingWriter(Writer):
    """rosbags Writer made crash-tolerant and compatible with ``rosbag reindex``.

    - Every finished chunk is flushed to the OS (``Writer.write_chunk`` leaves it in
      Python's file buffer), optionally fsync'ed.
    - ``Writer`` keeps a (time, offset) tuple per message until ``close``, which only needs
      per-connection counts: after a chunk is written its lists become ``range`` objects of
      the same length (O(1) memory), so long recordings stay bounded.
    - The bag header record is padded the way ROS pads it. rosbags pads the whole record
      (header + data) to 4096 bytes; ROS (``bag.py``/``bag.cpp``) pads the *data* to
      ``4096 - header_len``, 8 bytes more. ``rosbag reindex`` rewrites the header its own
      way before scanning, so on a rosbags-written unindexed bag it overwrote the first 8
      bytes of the first chunk and recovered nothing. We write ROS's size at open and
      restore it after rosbags' rewrite at close.
    """

    _HEADER_POS = 13  # after b"#ROSBAG V2.0\n"
    _FILE_HEADER_LENGTH = 4096

    def __init__(self, path: Path, *, fsync: bool = False) -> None:
        super().__init__(path)
        self.fsync = fsync
        self.messages_in_chunks = 0  #: messages whose chunk has reached the file
        self.messages_total = 0

    @classmethod
    def _header_len(cls) -> int:
        header = Header()
        header.set_uint64("index_pos", 0)
        header.set_uint32("conn_count", 0)
        header.set_uint32("chunk_count", 0)
        return header.write(io.BytesIO(), RecordType.BAGHEADER) - 4

    def _pad_header_ros_style(self, f: Any) -> None:
        hlen = self._header_len()
        f.seek(self._HEADER_POS)
        (stored,) = struct.unpack("<I", f.read(4)) if f.readable() else (hlen,)
        if stored != hlen:
            raise RuntimeError(f"unexpected bag header length {stored} (expected {hlen})")
        pad = self._FILE_HEADER_LENGTH - hlen
        f.seek(self._HEADER_POS + 4 + hlen)
        f.write(struct.pack("<I", pad) + b" " * pad)

    def open(self) -> None:
        super().open()
        assert self.bio is not None
        self._pad_header_ros_style(self.bio)
        self.bio.flush()

    def close(self) -> None:
        super().close()
        with self.path.open("r+b") as f:
            self._pad_header_ros_style(f)

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        self.messages_total += 1
        super().write(connection, timestamp, data)

    def write_chunk(self, chunk: Any) -> None:
        written = chunk.data.tell() > 0
        n = sum(len(v) for v in chunk.connections.values())
        super().write_chunk(chunk)
        if written and self.bio is not None:
            self.bio.flush()
            if self.fsync:
                os.fsync(self.bio.fileno())
            self.messages_in_chunks += n
            chunk.connections = {cid: range(len(v)) for cid, v in chunk.connections.items()}


class SimBagWriter:
    """Write :data:`~ltr2_sim.types.SimEvent` records into a ROS 1 bag, streaming.

    Args:
        path: the bag file to create (must not exist unless ``overwrite``).
        extrinsics: sensor mounting, written once on ``/tf_static`` at the first event.
        topics: overrides of :data:`DEFAULT_TOPICS` by key; a value of ``None`` drops
            that stream.
        lidar_layout: ``"XYZIRT"`` (rslidar_sdk default build) or ``"XYZI"``.
        lidar_width_is_rings: rslidar_sdk ``ros_send_by_rows: false`` (default, width =
            rings) or ``true`` (width = columns); see :func:`lidar_scan_to_cloud`.
        lidar_dense: drop NaN returns like ``dense_points: true``.
        chunk_threshold: bytes of serialised messages after which a chunk is written.
        compression: ``None``, ``"lz4"`` or ``"bz2"`` chunk compression.
        fsync: ``os.fsync`` after every chunk (survives power loss, not only a kill).
        overwrite: replace an existing file at ``path`` (only a ROS bag or an empty file).
        atomic: write to ``.NAME.partial`` beside ``path`` (:attr:`path` while writing) and
            rename it onto ``path`` (:attr:`target`) in :meth:`publish`; an earlier bag at
            ``path`` is untouched until then. Without it the bag is written at ``path``
            directly, and ``overwrite`` deletes an earlier one at once.
        odom_pose_cov_diag, odom_twist_cov_diag: diagonals of the /odom covariances.

    Use as a context manager, or call :meth:`close` (idempotent). An exception inside the
    ``with`` block still closes the bag properly, so what was written stays indexed; an
    atomic bag is then left at its temporary name (a clean exit publishes it).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        extrinsics: Extrinsics,
        topics: Mapping[str, str | None] | None = None,
        lidar_layout: str = "XYZIRT",
        *,
        lidar_width_is_rings: bool = True,
        lidar_dense: bool = False,
        chunk_threshold: int = DEFAULT_CHUNK_THRESHOLD,
        compression: str | None = None,
        fsync: bool = False,
        overwrite: bool = False,
        atomic: bool = False,
        odom_pose_cov_diag: tuple[float, ...] = ODOM_POSE_COV_DIAG,
        odom_twist_cov_diag: tuple[float, ...] = ODOM_TWIST_COV_DIAG,
    ) -> None:
        unknown = set(topics or {}) - set(DEFAULT_TOPICS)
        if unknown:
            raise ValueError(f"unknown topic keys {sorted(unknown)}; known: {list(DEFAULT_TOPICS)}")
        if lidar_layout not in ("XYZIRT", "XYZI"):
            raise ValueError(f"unknown lidar layout {lidar_layout!r}")
        if chunk_threshold <= 0:
            raise ValueError("chunk_threshold must be positive")
        self.target = Path(path)  #: where the finished bag is
        self.path = partial_path(self.target) if atomic else self.target  #: the file being written
        self.atomic = atomic
        self.overwrite = overwrite
        self.extrinsics = extrinsics
        self.topics: dict[str, str | None] = {**DEFAULT_TOPICS, **dict(topics or {})}
        self.lidar_layout = lidar_layout
        self.lidar_width_is_rings = lidar_width_is_rings
        self.lidar_dense = lidar_dense
        self._odom_pose_cov = _diag36(odom_pose_cov_diag)
        self._odom_twist_cov = _diag36(odom_twist_cov_diag)
        self._gt_cov = _diag36(GT_COV_DIAG)

        self._ts = make_typestore()
        self._t = self._ts.types
        self.target.parent.mkdir(parents=True, exist_ok=True)
        check_bag_output(self.target, overwrite)
        if self.path.exists():  # a stale temporary bag (atomic), or the bag ``overwrite`` replaces
            self.path.unlink()
        self._writer = _FlushingWriter(self.path, fsync=fsync)
        self._writer.chunk_threshold = int(chunk_threshold)
        if compression is not None:
            fmt = {"lz4": Writer.CompressionFormat.LZ4, "bz2": Writer.CompressionFormat.BZ2}
            if compression not in fmt:
                raise ValueError(f"compression must be None, 'lz4' or 'bz2', not {compression!r}")
            self._writer.set_compression(fmt[compression])
            if compression == "lz4":
                self._writer.compressor = _roslz4_compatible
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}  #: messages written per topic name
        self._static_written = False
        self._closed = False

    # ------------------------------------------------------------------ public API
    def __enter__(self) -> SimBagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close(publish=exc_type is None)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def messages_on_disk(self) -> int:
        """Messages whose chunk has been written and flushed (survive a kill)."""
        return self._writer.messages_in_chunks

    @property
    def messages_written(self) -> int:
        return self._writer.messages_total

    def write(self, event: Any) -> None:
        """Write one simulator event (dispatch on its type)."""
        if self._closed:
            raise ValueError(f"bag {self.path} is closed")
        if not self._static_written:
            self._write_tf_static(event.stamp)
        if isinstance(event, LidarScan):
            self.write_lidar(event)
        elif isinstance(event, RadarScan):
            self.write_radar(event)
        elif isinstance(event, OdomSample):
            self.write_odom(event)
        elif isinstance(event, GroundTruthSample):
            self.write_ground_truth(event)
        else:
            raise TypeError(f"cannot write {type(event).__name__} to a bag")

    def write_lidar(self, scan: LidarScan) -> None:
        if self.topics["lidar"] is None:
            return
        cloud = lidar_scan_to_cloud(
            scan, self.lidar_layout, self.lidar_width_is_rings, dense=self.lidar_dense
        )
        self._emit("lidar", scan.stamp, lambda h: self._pointcloud2(h, cloud), scan.frame_id)

    def write_radar(self, scan: RadarScan) -> None:
        if self.topics["radar_pcl"] is not None:
            body = radar_scan_to_channels(scan)
            T = self._t
            Point32 = T["geometry_msgs/msg/Point32"]
            Channel = T["sensor_msgs/msg/ChannelFloat32"]

            def make(h: Any) -> Any:
                pts = [Point32(float(x), float(y), float(z)) for x, y, z in body.points.tolist()]
                chans = [Channel(name, vals) for name, vals in body.channels]
                return T["sensor_msgs/msg/PointCloud"](h, pts, chans)

            self._emit("radar_pcl", scan.stamp, make, scan.frame_id)
        if self.topics["radar_pcl2"] is not None:
            cloud = radar_scan_to_cloud2(scan)
            self._emit(
                "radar_pcl2", scan.stamp, lambda h: self._pointcloud2(h, cloud), scan.frame_id
            )

    def write_odom(self, sample: OdomSample) -> None:
        self._emit(
            "odom",
            sample.stamp,
            lambda h: self._odometry(
                h, sample.child_frame_id, sample.T_odom_base, sample.linear, sample.angular,
                self._odom_pose_cov, self._odom_twist_cov,
            ),
            sample.frame_id,
        )
        if self.topics["tf"] is not None:
            parent, child, T_pc = sample.frame_id, sample.child_frame_id, sample.T_odom_base
            self._emit(
                "tf", sample.stamp, lambda h: self._tf_message([(h, child, T_pc)]), parent
            )

    def write_ground_truth(self, sample: GroundTruthSample) -> None:
        self._emit(
            "ground_truth",
            sample.stamp,
            lambda h: self._odometry(
                h, sample.child_frame_id, sample.T_world_base, sample.linear, sample.angular,
                self._gt_cov, self._gt_cov,
            ),
            sample.frame_id,
        )

    def close(self, publish: bool = True) -> None:
        """Write the open chunk and the index; an atomic bag is also renamed into place unless
        ``publish`` is false (:meth:`publish` does it later). Safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._writer.close()
        if publish:
            self.publish()

    def publish(self) -> Path:
        """Rename a closed atomic bag onto :attr:`target` (the destination is checked again:
        it may have appeared while recording); a no-op once done or for a direct bag."""
        if not self._closed:
            raise ValueError(f"bag {self.path} is still open; close it before publishing")
        if self.path != self.target:
            check_bag_output(self.target, self.overwrite)
            replace_into_place(self.path, self.target)
            self.path = self.target
        return self.target

    # ------------------------------------------------------------------ internals
    def _write_tf_static(self, stamp: float) -> None:
        self._static_written = True
        ex = self.extrinsics
        self._emit(
            "tf_static",
            stamp,
            lambda h: self._tf_message(
                [(h, ex.lidar_frame, ex.T_base_lidar), (h, ex.radar_frame, ex.T_base_radar)]
            ),
            ex.base_frame,
        )

    def _emit(self, key: str, stamp: float, make: Any, frame_id: str) -> None:
        topic = self.topics[key]
        if topic is None:
            return
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(
                topic,
                _MSGTYPES[key],
                typestore=self._ts,
                callerid=CALLERID,
                latching=1 if key == "tf_static" else None,
            )
            self._connections[key] = conn
        ns = stamp_to_ns(stamp)
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        header = self._t["std_msgs/msg/Header"](
            seq, self._t["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), frame_id
        )
        msg = make(header)
        self._writer.write(conn, ns, self._ts.serialize_ros1(msg, _MSGTYPES[key]))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _pointcloud2(self, header: Any, cloud: Any) -> Any:
        T = self._t
        PointField = T["sensor_msgs/msg/PointField"]
        return T["sensor_msgs/msg/PointCloud2"](
            header,
            cloud.height,
            cloud.width,
            [PointField(n, o, d, c) for n, o, d, c in cloud.fields],
            False,
            cloud.point_step,
            cloud.row_step,
            np.frombuffer(cloud.data, dtype=np.uint8),
            cloud.is_dense,
        )

    def _pose(self, T_ab: np.ndarray) -> Any:
        T = self._t
        q = quaternion_xyzw(T_ab)
        p = np.asarray(T_ab, dtype=np.float64)[:3, 3]
        return T["geometry_msgs/msg/Pose"](
            T["geometry_msgs/msg/Point"](*map(float, p)),
            T["geometry_msgs/msg/Quaternion"](*map(float, q)),
        )

    def _odometry(
        self,
        header: Any,
        child: str,
        T_ab: np.ndarray,
        linear: np.ndarray,
        angular: np.ndarray,
        pose_cov: np.ndarray,
        twist_cov: np.ndarray,
    ) -> Any:
        T = self._t
        V3 = T["geometry_msgs/msg/Vector3"]
        twist = T["geometry_msgs/msg/Twist"](
            V3(*map(float, np.asarray(linear).reshape(3))),
            V3(*map(float, np.asarray(angular).reshape(3))),
        )
        return T["nav_msgs/msg/Odometry"](
            header,
            child,
            T["geometry_msgs/msg/PoseWithCovariance"](self._pose(T_ab), pose_cov),
            T["geometry_msgs/msg/TwistWithCovariance"](twist, twist_cov),
        )

    def _tf_message(self, items: list[tuple[Any, str, np.ndarray]]) -> Any:
        T = self._t
        out = []
        for header, child, T_pc in items:
            q = quaternion_xyzw(T_pc)
            p = np.asarray(T_pc, dtype=np.float64)[:3, 3]
            tf = T["geometry_msgs/msg/Transform"](
                T["geometry_msgs/msg/Vector3"](*map(float, p)),
                T["geometry_msgs/msg/Quaternion"](*map(float, q)),
            )
            out.append(T["geometry_msgs/msg/TransformStamped"](header, child, tf))
        return T[TF_MESSAGE_TYPE](out)


def _roslz4_compatible(data: bytes) -> bytes:
    """LZ4 frame that ROS's ``roslz4`` can read.

    rosbags' default (``lz4.frame.compress(x, 0)``) stores the content size and links
    blocks; roslz4 rejects such frames ("malformed data to decompress"), so ``rosbag
    play``/``info`` and Debian's Python API fail on the chunks. roslz4 itself writes
    independent 1 MB blocks with a content checksum and no content size.
    """
    return lz4.frame.compress(
        data,
        compression_level=0,
        store_size=False,
        content_checksum=True,
        block_linked=False,
        block_size=lz4.frame.BLOCKSIZE_MAX1MB,
    )


def _diag36(diag: tuple[float, ...]) -> np.ndarray:
    d = np.asarray(diag, dtype=np.float64).reshape(-1)
    if d.size != 6:
        raise ValueError(f"covariance diagonal needs 6 values, got {d.size}")
    return np.diag(d).reshape(36)
