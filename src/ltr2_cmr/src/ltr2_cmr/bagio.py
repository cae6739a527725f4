"""Read ROS 1 bags with ``rosbags`` (no ROS installation): frames, extrinsics, odometry.

Streaming: :func:`iter_lidar` / :func:`iter_radar` deserialise one message at a time,
so multi-GB bags stay in bounded memory; :func:`bag_index` (record stamps and counts per
topic) reads only the bag's index, no message data; :func:`lidar_at` / :func:`radar_at`
seek the k-th message of a topic through its record time.

Every function takes a bag path or an open :class:`Bag` (reuse one to read the index only
once). Times are seconds (float64) on the bag clock; ``start``/``stop`` filter on the
record time (``start <= t < stop``). "Record" stamps are the times the recorder stored
(free to read); "header" stamps are the messages' ``header.stamp`` (needs the raw bytes,
not a full deserialisation). The simulator writes both equal; on a real robot they differ
by the transport latency — pair frames by header stamps.

Failures raise :class:`BagError` (a :class:`~ltr2_core.frames.FrameError`), damaged bags
included: whatever ``rosbags`` raises while it opens or reads one (``ReaderError``, its
internal asserts, a ``KeyError`` for a connection id that a flipped byte invented) becomes
a one-line ``BagError``. A ROS bag stores no checksums, so a changed byte inside a
message's data is read as it is; what the format does make checkable is checked: the
index's connections against the chunks' message counts (a corrupted connection id would
otherwise drop its topic's messages silently), each message's connection against the
topic asked for and its length against the room its record has before the next one, and
the poses' quaternions (``read_odometry``, ``read_extrinsics``).
``scripts/fuzz_readers.py`` (``make fuzz``) corrupts a small bag byte by byte against this.
"""

from __future__ import annotations

import bisect
import heapq
import os
import struct
from collections import Counter, deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from rosbags.rosbag1 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from ltr2_core.frames import FrameError, LidarFrame, RadarFrame

from .adapters import _cfg, lidar_from_pointcloud2, radar_from_pointcloud, radar_from_pointcloud2, stamp_to_sec

TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
HEADER_TYPE = "std_msgs/msg/Header"
RADAR_FORMS = ("pcl", "pcl2")
_MSG_RECORD_MIN = 46  #: bytes of a message record before its data: lengths (2 x 4) and the op, conn, time fields


class BagError(FrameError):
    """A bag cannot be read as asked (missing topic, index out of range, bad message).

    The message is kept on one line: it can quote a damaged bag's topic or type names.
    """

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


@dataclass
class TopicIndex:
    """What the bag index says about one topic (no message data read)."""

    topic: str
    msgtype: str  #: rosbags name, e.g. ``sensor_msgs/msg/PointCloud2``
    stamps: np.ndarray  #: (N,) float64 record times, seconds, sorted
    stamps_ns: np.ndarray  #: (N,) int64 record times, nanoseconds

    @property
    def count(self) -> int:
        return int(self.stamps.size)


def _ns(t: float | None) -> int | None:
    return None if t is None else int(round(float(t) * 1e9))


def _why(exc: BaseException, limit: int = 200) -> str:
    """An exception as one short line: its message (a definition that fails to parse is
    quoted whole, over many lines), else its type (rosbags' asserts have none)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


class Bag:
    """An open ROS 1 bag: the rosbags reader, a typestore, the per-topic index (cached).

    Types missing from the Noetic store (custom messages) are registered from the
    definitions stored in the bag when first needed.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise BagError(f"no bag at {self.path}")
        self.reader = Reader(self.path)
        try:
            self.reader.open()
        except Exception as exc:  # rosbags raises ReaderError, struct.error, AssertionError...
            raise BagError(f"cannot read bag {self.path}: {_why(exc)}") from None
        try:
            self._check_index()
        except BagError:
            self.reader.close()
            raise
        self.store = get_typestore(Stores.ROS1_NOETIC)
        self.store.register(get_types_from_msg(TF_MESSAGE_MSG, TF_MESSAGE_TYPE))
        self._index: dict[str, TopicIndex] | None = None
        self._next_record: dict[int, np.ndarray] | None = None
        self._merged: dict[str, list[Any]] = {}

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self.reader.close()

    # ----------------------------------------------------------------- index
    def _check_index(self) -> None:
        """The index's connections against the chunks' message counts.

        rosbags keeps the index entries of the connections it knows and drops the others: a
        connection record whose id was corrupted would leave its topic with no messages.
        """
        r = self.reader
        counted: Counter[int] = Counter()
        for info in r.chunk_infos:
            counted.update(info.connection_counts)
        known = {c.id for c in r.connections}
        unknown = sorted(set(counted) - known)
        if unknown:
            raise BagError(f"cannot read bag {self.path}: its chunks hold messages of connection(s) "
                           f"{', '.join(map(str, unknown[:5]))} that its index does not define (damaged index)")
        for c in r.connections:
            have = len(r.indexes.get(c.id, ()))
            if have != counted[c.id]:
                raise BagError(f"cannot read bag {self.path}: the index lists {have} messages on {c.topic}, "
                               f"its chunks {counted[c.id]} (damaged index)")

    @property
    def topics(self) -> list[str]:
        return sorted({c.topic for c in self.reader.connections})

    def connections(self, topic: str) -> list[Any]:
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            raise BagError(f"bag {self.path.name} has no topic '{topic}'; topics: {','.join(self.topics)}")
        return conns

    def _entries(self, topic: str) -> list[Any]:
        """Index entries of a topic in the order :meth:`Reader.messages` yields them (cached:
        every :meth:`message_at` and every read walks them)."""
        if topic not in self._merged:
            self._merged[topic] = list(heapq.merge(*[self.reader.indexes[c.id] for c in self.connections(topic)]))
        return self._merged[topic]

    def index(self) -> dict[str, TopicIndex]:
        if self._index is None:
            out = {}
            for topic in self.topics:
                ns = np.array([e.time for e in self._entries(topic)], dtype=np.int64)
                out[topic] = TopicIndex(topic, self.connections(topic)[0].msgtype, ns * 1e-9, ns)
            self._index = out
        return self._index

    # ----------------------------------------------------------------- messages
    def _ensure_type(self, conn: Any) -> None:
        if conn.msgtype not in self.store.fielddefs:
            try:
                self.store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
            except Exception as exc:
                raise BagError(f"cannot parse the definition of {conn.msgtype!r} on {conn.topic}: "
                               f"{_why(exc)}") from None

    def deserialize(self, conn: Any, raw: bytes | memoryview) -> Any:
        self._ensure_type(conn)
        try:
            return self.store.deserialize_ros1(raw, conn.msgtype)
        except Exception as exc:
            raise BagError(f"cannot deserialise {conn.msgtype} on {conn.topic}: {_why(exc)}") from None

    def _room(self, chunk_pos: int, offset: int) -> float:
        """Bytes from an indexed record to the next indexed record of its chunk (inf for the last)."""
        if self._next_record is None:
            offsets: dict[int, list[int]] = {}
            for entries in self.reader.indexes.values():
                for e in entries:
                    offsets.setdefault(e.chunk_pos, []).append(e.offset)
            self._next_record = {pos: np.unique(np.asarray(v, dtype=np.int64)) for pos, v in offsets.items()}
        offs = self._next_record.get(chunk_pos)
        if offs is None:
            return float("inf")
        k = int(np.searchsorted(offs, offset, side="right"))
        return float(offs[k] - offset) if k < len(offs) else float("inf")

    def _read(self, topic: str, start_ns: int | None, stop_ns: int | None) -> Iterator[tuple[Any, int, bytes]]:
        """rosbags' messages of a topic with its failures as ``BagError``, and what its reader
        takes on trust checked: each message's connection against the topic's (a damaged
        record can name another one), and its length against the room before the next
        indexed record (a damaged length would read the records after it as its data)."""
        conns = self.connections(topic)
        ids = {c.id for c in conns}
        # the index entries in the order rosbags yields them (the same merge, the same start)
        merged = self._entries(topic)
        first = 0 if start_ns is None else bisect.bisect_left(merged, (start_ns,))  # entries compare by time
        entries = (merged[i] for i in range(first, len(merged)))
        messages = self.reader.messages(conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                conn, t, raw = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # ReaderError, AssertionError, KeyError, struct.error... of a damaged bag
                raise BagError(f"bag {self.path.name}: cannot read {topic} ({_why(exc)}); the bag is damaged") from None
            if conn.id not in ids:
                raise BagError(f"bag {self.path.name}: a message indexed on {topic} names connection {conn.id} "
                               f"({conn.topic}); the bag is damaged")
            entry = next(entries, None)
            # a message record is at least 4 + 38 + 4 bytes before its data (op, conn and time)
            if entry is not None and _MSG_RECORD_MIN + len(raw) > self._room(entry.chunk_pos, entry.offset):
                raise BagError(f"bag {self.path.name}: a {topic} message at t={t * 1e-9:.3f} claims {len(raw)} bytes, "
                               f"more than its record holds; the bag is damaged")
            yield conn, t, raw

    def raw_messages(self, topic: str, start: float | None = None,
                     stop: float | None = None) -> Iterator[tuple[Any, int, bytes]]:
        """(connection, record time ns, serialised bytes) of a topic, in time order."""
        yield from self._read(topic, _ns(start), _ns(stop))

    def messages(self, topic: str, start: float | None = None,
                 stop: float | None = None) -> Iterator[tuple[float, Any]]:
        """(record time s, deserialised message) of a topic, in time order, one at a time."""
        for conn, t, raw in self.raw_messages(topic, start, stop):
            yield t * 1e-9, self.deserialize(conn, raw)

    def message_at(self, topic: str, k: int) -> tuple[float, Any]:
        """The k-th message of a topic (negative k counts from the end), by seeking its time."""
        entries = self._entries(topic)
        n = len(entries)
        if not -n <= k < n:
            raise BagError(f"index {k} out of range: {topic} has {n} messages")
        k %= n
        t = entries[k].time
        skip = k - next(i for i in range(k, -1, -1) if i == 0 or entries[i - 1].time != t)
        for conn, time, raw in self._read(topic, t, None):
            if skip == 0:
                return time * 1e-9, self.deserialize(conn, raw)
            skip -= 1
        raise BagError(f"message {k} of {topic} not found at its indexed time")  # pragma: no cover

    def header_stamps(self, topic: str) -> np.ndarray:
        """(N,) ``header.stamp`` of every message of a topic, from the raw bytes."""
        out = []
        for conn, _, raw in self.raw_messages(topic):
            self._ensure_type(conn)
            fields = self.store.fielddefs[conn.msgtype][1]
            if not fields or fields[0][1][1] != HEADER_TYPE:
                raise BagError(f"{topic} ({conn.msgtype}) has no header")
            if len(raw) < 12:
                raise BagError(f"bag {self.path.name}: a {topic} message of {len(raw)} bytes is too short for a header")
            _, sec, nsec = struct.unpack_from("<III", raw, 0)
            out.append(sec + nsec * 1e-9)
        return np.asarray(out, dtype=np.float64)


@contextmanager
def _opened(bag: Bag | str | os.PathLike[str]) -> Iterator[Bag]:
    if isinstance(bag, Bag):
        yield bag
        return
    b = Bag(bag)
    try:
        yield b
    finally:
        b.close()


# ----------------------------------------------------------------------------- index
def bag_index(bag: Bag | str | os.PathLike[str]) -> dict[str, TopicIndex]:
    """Per topic: message type, count and record stamps, from the index alone."""
    with _opened(bag) as b:
        return b.index()


def topic_stamps(bag: Bag | str | os.PathLike[str], topic: str, source: str = "record") -> np.ndarray:
    """(N,) stamps of a topic: ``"record"`` (index only) or ``"header"`` (raw bytes, no decode)."""
    with _opened(bag) as b:
        if source == "record":
            if topic not in b.index():
                b.connections(topic)  # raises with the topic list
            return b.index()[topic].stamps.copy()
        if source == "header":
            return b.header_stamps(topic)
    raise BagError(f"unknown stamp source {source!r}; use 'record' or 'header'")


# ----------------------------------------------------------------------------- transforms
def _rotation(q: Any, what: str) -> np.ndarray:
    """The rotation matrix of a ROS quaternion; a zero or non-finite one is a ``BagError``."""
    xyzw = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        norm = float(np.linalg.norm(xyzw))
    if not (np.isfinite(norm) and norm > 1e-12):
        raise BagError(f"{what}: quaternion {xyzw.tolist()} is not a rotation")
    return Rotation.from_quat(xyzw).as_matrix()


def _transform_matrix(tf: Any, what: str = "transform") -> np.ndarray:
    q = tf.rotation
    t = tf.translation
    T = np.eye(4)
    T[:3, :3] = _rotation(q, what)
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def read_extrinsics(bag: Bag | str | os.PathLike[str], base_frame: str = "base_link",
                    topic: str = "/tf_static") -> dict[str, np.ndarray]:
    """``{frame: T_base_frame}`` for every frame the static transforms connect to ``base_frame``.

    Chains are composed (``base -> mount -> rslidar``) and edges walked both ways; later
    messages override earlier ones for the same child. Frame names lose a leading ``/``.
    """
    edges: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
    with _opened(bag) as b:
        for _, msg in b.messages(topic):
            for ts in msg.transforms:
                parent = str(ts.header.frame_id).lstrip("/")
                child = str(ts.child_frame_id).lstrip("/")
                edges[child] = (parent, _transform_matrix(ts.transform, f"{topic} {parent} -> {child}"))
    base = base_frame.lstrip("/")
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    for child, (parent, T) in edges.items():
        adj.setdefault(parent, []).append((child, T))
        adj.setdefault(child, []).append((parent, np.linalg.inv(T)))
    if base not in adj:
        raise BagError(f"{topic} has no transform touching '{base}'; frames: {','.join(sorted(adj))}")
    out: dict[str, np.ndarray] = {base: np.eye(4)}
    queue = deque([base])
    while queue:
        f = queue.popleft()
        for g, T_fg in adj[f]:
            if g not in out:
                out[g] = out[f] @ T_fg
                queue.append(g)
    del out[base]
    return out


# ----------------------------------------------------------------------------- frames
def iter_lidar(bag: Bag | str | os.PathLike[str], cfg: Any = None, *, topic: str | None = None,
               start: float | None = None, stop: float | None = None) -> Iterator[LidarFrame]:
    """LiDAR frames of ``topic`` (default ``cfg.topic``), one at a time."""
    topic = topic or _cfg(cfg, "topic", "/rslidar_points")
    with _opened(bag) as b:
        for _, msg in b.messages(topic, start, stop):
            yield lidar_from_pointcloud2(msg, cfg, topic=topic)


def _radar_topic_and_adapter(cfg: Any, form: str, topic: str | None) -> tuple[str, Any]:
    if form not in RADAR_FORMS:
        raise BagError(f"unknown radar form {form!r}; use one of {list(RADAR_FORMS)}")
    if form == "pcl":
        return topic or _cfg(cfg, "topic", "/radar_enhanced_pcl"), radar_from_pointcloud
    return topic or _cfg(cfg, "topic_pcl2", "/radar_enhanced_pcl2"), radar_from_pointcloud2


def iter_radar(bag: Bag | str | os.PathLike[str], cfg: Any = None, form: str = "pcl", *,
               topic: str | None = None, start: float | None = None,
               stop: float | None = None) -> Iterator[RadarFrame]:
    """Radar frames, one at a time: ``form="pcl"`` (PointCloud on ``cfg.topic``) or
    ``"pcl2"`` (PointCloud2 on ``cfg.topic_pcl2``)."""
    topic, adapt = _radar_topic_and_adapter(cfg, form, topic)
    with _opened(bag) as b:
        for _, msg in b.messages(topic, start, stop):
            yield adapt(msg, cfg, topic=topic)


def lidar_at(bag: Bag | str | os.PathLike[str], cfg: Any, k: int, *, topic: str | None = None) -> LidarFrame:
    """The k-th LiDAR message (0-based, negative from the end) as a frame."""
    topic = topic or _cfg(cfg, "topic", "/rslidar_points")
    with _opened(bag) as b:
        return lidar_from_pointcloud2(b.message_at(topic, k)[1], cfg, topic=topic)


def radar_at(bag: Bag | str | os.PathLike[str], cfg: Any, k: int, form: str = "pcl", *,
             topic: str | None = None) -> RadarFrame:
    """The k-th radar message of the chosen form as a frame."""
    topic, adapt = _radar_topic_and_adapter(cfg, form, topic)
    with _opened(bag) as b:
        return adapt(b.message_at(topic, k)[1], cfg, topic=topic)


def read_lidar_frames(bag: Bag | str | os.PathLike[str], cfg: Any, indices: Sequence[int] | None = None, *,
                      topic: str | None = None) -> list[LidarFrame]:
    """A list of LiDAR frames: all of them (memory!) or those at ``indices``."""
    if indices is None:
        return list(iter_lidar(bag, cfg, topic=topic))
    with _opened(bag) as b:
        return [lidar_at(b, cfg, int(k), topic=topic) for k in indices]


# ----------------------------------------------------------------------------- odometry
def read_odometry(bag: Bag | str | os.PathLike[str],
                  topic: str = "/odom") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``nav_msgs/Odometry`` of a topic -> header stamps (N,), ``T_frame_child`` (N, 4, 4)
    and twist (N, 6) ``vx vy vz wx wy wz`` in the child frame (ROS convention)."""
    stamps, Ts, twists = [], [], []
    with _opened(bag) as b:
        for conn in b.connections(topic):
            if conn.msgtype != "nav_msgs/msg/Odometry":
                raise BagError(f"{topic} holds {conn.msgtype}, not nav_msgs/msg/Odometry")
        for _, msg in b.messages(topic):
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            T = np.eye(4)
            T[:3, :3] = _rotation(q, f"{topic} message {len(stamps)}")
            T[:3, 3] = (p.x, p.y, p.z)
            lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
            stamps.append(stamp_to_sec(msg.header.stamp))
            Ts.append(T)
            twists.append((lin.x, lin.y, lin.z, ang.x, ang.y, ang.z))
    return (np.asarray(stamps, dtype=np.float64), np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4),
            np.asarray(twists, dtype=np.float64).reshape(-1, 6))


# ----------------------------------------------------------------------------- time
def pair_by_time(lidar_stamps: Sequence[float] | np.ndarray, radar_stamps: Sequence[float] | np.ndarray,
                 max_dt: float, *, max_per_lidar: int | None = None, unique: bool = False,
                 keep_empty: bool = False) -> list[tuple[int, list[int]]]:
    """Pair each LiDAR frame with the radar frames within ``max_dt`` seconds of it.

    Returns ``[(i_lidar, [j_radar, ...]), ...]`` in LiDAR order, radar indices nearest
    first (ties: earlier first), at most ``max_per_lidar`` of them. ``unique=True`` gives
    each radar frame only to its nearest LiDAR frame. LiDAR frames without a radar frame
    are left out unless ``keep_empty``.
    """
    lt = np.asarray(lidar_stamps, dtype=np.float64).reshape(-1)
    rt = np.asarray(radar_stamps, dtype=np.float64).reshape(-1)
    if max_dt < 0:
        raise ValueError(f"max_dt must be >= 0, got {max_dt}")
    order = np.argsort(rt, kind="stable")
    rs = rt[order]
    owner = None
    if unique and lt.size and rt.size:
        lorder = np.argsort(lt, kind="stable")
        ls = lt[lorder]
        pos = np.clip(np.searchsorted(ls, rt), 1, max(ls.size - 1, 1))
        if ls.size == 1:
            owner = np.zeros(rt.size, dtype=np.int64)
        else:
            left = np.abs(rt - ls[pos - 1]) <= np.abs(ls[pos] - rt)
            owner = lorder[np.where(left, pos - 1, pos)]
    out: list[tuple[int, list[int]]] = []
    for i, t in enumerate(lt):
        lo, hi = np.searchsorted(rs, t - max_dt, "left"), np.searchsorted(rs, t + max_dt, "right")
        cand = order[lo:hi]
        if owner is not None:
            cand = cand[owner[cand] == i]
        cand = cand[np.lexsort((rt[cand], np.abs(rt[cand] - t)))]
        if max_per_lidar is not None:
            cand = cand[:max_per_lidar]
        if cand.size or keep_empty:
            out.append((i, [int(j) for j in cand]))
    return out


class PoseInterpolator:
    """Poses at any time(s) from samples ``(stamps, T)``: slerp rotation, lerp translation.

    Built once per trajectory: the closed loop's evaluation called :func:`interpolate_pose` on
    the whole teach truth every frame, and setting up scipy's ``Slerp`` over its thousands of
    samples took 45 ms a call (a profiled 60 s repeat, the other core busy). Duplicate stamps
    keep their first sample."""

    def __init__(self, stamps: Sequence[float] | np.ndarray, T: np.ndarray):
        st = np.asarray(stamps, dtype=np.float64).reshape(-1)
        Ts = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        if st.size != Ts.shape[0] or st.size == 0:
            raise ValueError(f"need as many poses as stamps (>0), got {Ts.shape[0]} and {st.size}")
        order = np.argsort(st, kind="stable")
        st, Ts = st[order], Ts[order]
        keep = np.concatenate([[True], np.diff(st) > 0])
        self.stamps, self.T = st[keep], Ts[keep]
        self._slerp = Slerp(self.stamps, Rotation.from_matrix(self.T[:, :3, :3])) if self.stamps.size > 1 else None

    def __call__(self, t: float | Sequence[float] | np.ndarray, *, clamp_s: float = 0.0) -> np.ndarray:
        """``t`` a scalar gives (4, 4), an array (M, 4, 4). Times outside the samples raise
        ``ValueError`` unless within ``clamp_s`` of the ends (then the end pose is used)."""
        st, Ts = self.stamps, self.T
        tq = np.asarray(t, dtype=np.float64)
        scalar = tq.ndim == 0
        tq = tq.reshape(-1)
        outside = (tq < st[0] - clamp_s) | (tq > st[-1] + clamp_s)
        if np.any(outside):
            bad = tq[outside][0]
            raise ValueError(f"time {bad:.6f} outside the pose samples [{st[0]:.6f}, {st[-1]:.6f}] (clamp {clamp_s} s)")
        tq = np.clip(tq, st[0], st[-1])
        out = np.tile(np.eye(4), (tq.size, 1, 1))
        if self._slerp is None:
            out[:] = Ts[0]
        else:
            out[:, :3, :3] = self._slerp(tq).as_matrix()
            for k in range(3):
                out[:, k, 3] = np.interp(tq, st, Ts[:, k, 3])
        return out[0] if scalar else out


def interpolate_pose(stamps: Sequence[float] | np.ndarray, T: np.ndarray, t: float | Sequence[float] | np.ndarray,
                     *, clamp_s: float = 0.0) -> np.ndarray:
    """Pose at time(s) ``t`` from samples ``(stamps, T)`` (one-off :class:`PoseInterpolator`;
    build one to query the same trajectory many times)."""
    return PoseInterpolator(stamps, T)(t, clamp_s=clamp_s)
