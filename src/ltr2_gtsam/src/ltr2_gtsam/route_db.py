"""The route database: one SQLite file per taught route.

A route holds what the repeat needs from the teach, and nothing that has to be recomputed
from the bag: the teach graph nodes (pose in the ``route`` frame, stamp, index of the LiDAR
frame in the teach bag, a compact LiDAR scan, a kind such as ``'start'``/``'stage1'``/
``'end'``), the edges between consecutive nodes (``T_src_dst = inv(T_route_src) @
T_route_dst`` and a 6x6 covariance in GTSAM Pose3 tangent order, rotation first), the
full-rate teach odometry, JSON metadata, and the tables filled by later stages: the repeat
runs (one row a run, one row a radar frame: what fine-tuning needs, streamed while the robot
drives), a fine-tuning sample library and a checkpoint history.

Why SQLite: one self-contained file, transactional writes (a teach killed at any point
leaves a file that opens and says ``complete = False``, never a silently half-written one),
and lazy reads (a scan is one blob, read when asked for).

Where a teach writes (``ltr2_core.atomic``): :meth:`RouteWriter.create` refuses an existing
destination at once unless ``overwrite`` (the ``--overwrite`` flag), and even then replaces
only an LTR2 route or an empty file. The route is written into the staging file
``.NAME.partial`` beside the destination (its SQLite -wal/-shm beside it), and
:meth:`RouteWriter.finalize` folds the WAL in and renames it onto the destination. So a
teach killed at any point, or one that fails, leaves the earlier route at the destination
untouched, and what it wrote readable at the staging path (``Route.open`` on it works and
says ``complete = False``); the next teach replaces the staging file.

Conventions: ``T_a_b`` is a 4x4 float64 array mapping points in frame b into frame a; SI
units; MB means 10^6 bytes.

Recommended metadata keys (free-form JSON values, one row each in ``meta``): ``sensors``,
``extrinsics``, ``parameters``, ``checkpoint_sha256`` (the model used for node selection),
``selection_method``, ``source_bag``, ``odometry_source``. Keys the module owns:
``schema_version``, ``created_utc``, ``complete``, ``finalized_utc``, ``summary``,
``ltr2_version`` (when given) and ``digests``.

Damage detection: SQLite's ``quick_check`` (run on open) finds broken pages but not changed
bytes inside a row, and a flipped byte in a pose is a silently wrong route. So ``finalize``
stores SHA-256 digests of the teach content (meta, nodes without their scan bytes, edges,
odometry) in ``meta['digests']``; the reader checks meta, nodes and edges on open and the
odometry when it first reads it. Each scan blob carries zlib's Adler-32 and is checked when
decoded. Runs, samples and checkpoints, appended later, are not covered.

Repeat runs (schema v2; a v1 route gets the tables the first time a run is recorded):
:class:`RunRecorder` streams a run's frames in transactions of ``commit_every`` frames, so
memory stays bounded on a route of any length and a repeat killed at any moment leaves every
committed frame readable (``runs.complete`` stays 0) and the teach content untouched. The
recorder's connection never checkpoints the WAL while it records (``wal_autocheckpoint = 0``):
the repeat reads node scans from the same file, and the main file's pages do not move under it.

Usage::

    with RouteWriter.create("route.ltr2", {"source_bag": "teach.bag"}) as w:  # writes .route.ltr2.partial
        w.add_node(0, frame_index=12, stamp=t0, T_route_node=T0, scan=scan0, kind="start")
        ...
        w.add_edge(0, 1, T_0_1, cov)
        w.set_odometry(stamps, poses)
        w.finalize({"nodes": n})  # complete: renamed onto route.ltr2
    with Route.open("route.ltr2", require_complete=True) as route:
        print(route.info())
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.atomic import OutputError, check_output, partial_path, replace_into_place

SCHEMA_VERSION = 2  #: v2 added the runs and run_frames tables (v1 routes are read and migrated)
APPLICATION_ID = 0x4C545232  #: 'LTR2' in the SQLite header, so a route is recognisable as one
XYZ_SCALE_M = 0.004  #: CompactScan coordinate unit (m): int16 covers +-131.068 m
XYZ_LIMIT_M = 32767 * XYZ_SCALE_M
ROTATION_TOL = 1e-6  #: max |R^T R - I| accepted for a pose

_SQLITE_MAGIC = b"SQLite format 3\x00"
_SCAN_MAGIC = b"LTR2SCN"
_SCAN_VERSION = 1
_SCAN_HEADER = struct.Struct("<7sBHHd")  # magic, version, rows, cols, scale (m)
_ZLIB_LEVEL = 6
_TABLES = ("meta", "nodes", "edges", "odometry", "samples", "checkpoints")  #: v1 tables (every route has them)
_RUN_TABLES = ("runs", "run_frames")  #: v2
_OWNED_KEYS = frozenset({"schema_version", "created_utc", "complete", "finalized_utc", "summary", "ltr2_version",
                         "digests"})

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE nodes (
    id INTEGER PRIMARY KEY,
    frame_index INTEGER NOT NULL,
    stamp REAL NOT NULL,
    pose BLOB NOT NULL,       -- T_route_node, 16 little-endian float64, row-major
    scan BLOB,                -- CompactScan.encode(), NULL when the node has no scan
    scan_points INTEGER,      -- valid pixels in the scan
    kind TEXT                 -- 'start', 'stage1', 'stage2', 'end', 'fixed', ...
);
CREATE TABLE edges (
    src INTEGER NOT NULL,
    dst INTEGER NOT NULL,
    transform BLOB NOT NULL,  -- T_src_dst, 16 float64
    covariance BLOB NOT NULL, -- 6x6 float64, GTSAM Pose3 tangent order (rotation first)
    PRIMARY KEY (src, dst),
    FOREIGN KEY (src) REFERENCES nodes(id),
    FOREIGN KEY (dst) REFERENCES nodes(id)
);
CREATE TABLE odometry (
    idx INTEGER PRIMARY KEY,
    stamp REAL NOT NULL,
    pose BLOB NOT NULL        -- T_route_base: 7 float64, x y z qx qy qz qw
);
CREATE TABLE samples (
    id INTEGER PRIMARY KEY,
    created_utc TEXT NOT NULL,
    kind TEXT NOT NULL,
    node_id INTEGER REFERENCES nodes(id),
    stamp REAL,
    data BLOB
);
CREATE TABLE checkpoints (
    id INTEGER PRIMARY KEY,
    created_utc TEXT NOT NULL,
    path TEXT NOT NULL,
    config_hash TEXT,
    sha256 TEXT,
    note TEXT,
    active INTEGER NOT NULL DEFAULT 0
);
""" + """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    created_utc TEXT NOT NULL,
    meta TEXT NOT NULL,       -- JSON: date, checkpoint (path, sha256, config hash), git revision, settings
    complete INTEGER NOT NULL DEFAULT 0,
    summary TEXT              -- JSON, written when the run ends
);
CREATE TABLE IF NOT EXISTS run_frames (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    idx INTEGER NOT NULL,     -- radar frame counter of the run
    stamp REAL NOT NULL,
    target INTEGER NOT NULL,  -- target node, as a row of Route.node_ids (-1 before localization)
    reg_node INTEGER NOT NULL, -- node the registration ran against (a row, -1: no registration)
    accepted INTEGER NOT NULL,-- the pipeline used the registration (a graph factor)
    success INTEGER NOT NULL, -- the registration itself succeeded
    score REAL,
    state TEXT,
    poses BLOB,               -- 5 x 16 float64 (RUN_POSE_SLOTS), NaN where none
    radar BLOB,               -- (N, 5) float32: x y z doppler power_db, as the frame arrived
    PRIMARY KEY (run_id, idx)
);
"""


class RouteError(ValueError):
    """A route file cannot be created, opened or read; the message is one line naming the file."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _fail(path: Path | str, problem: object) -> RouteError:
    return RouteError(_one_line(f"{path}: {problem}"))


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------------------------
# CompactScan


@dataclass(eq=False)
class CompactScan:
    """A LiDAR frame as a dense cylindrical image, one point per pixel (the caller picks the pixel).

    ``xyz`` is int16 (rows, cols, 3) in units of XYZ_SCALE_M (4 mm, range +-131 m), in the
    sensor frame; a pixel whose three values are 0 is empty. A real point that quantises to
    (0, 0, 0) (closer than 2 mm to the sensor on every axis) would read as empty; the LiDAR's
    minimum range makes that impossible in practice, and ``from_pixels`` drops such points.
    ``intensity`` is uint8 (rows, cols); the intensity of an empty pixel is not stored.

    Encoded size (``encode``): a realistic 32 x 675 scan (61 % valid pixels, smooth ranges
    2-60 m with 1 cm noise, noisy intensity) takes 50.2 KB (50-53 KB over six seeds), against
    151 KB raw and 81.8 KB for zlib of the plain image; measured by tests/test_route_db.py.
    At a node every 2 m that is about 25 MB/km, half the 50 MB/km route budget.
    """

    shape: tuple[int, int]
    xyz: np.ndarray
    intensity: np.ndarray
    dropped: int = 0  #: points ``from_pixels`` left out (out of range, non-finite, at the origin); not stored

    def __post_init__(self) -> None:
        rows, cols = (int(v) for v in self.shape)
        self.shape = (rows, cols)
        if not (0 < rows <= 0xFFFF and 0 < cols <= 0xFFFF):
            raise ValueError(f"CompactScan shape {self.shape} out of range (1..65535 each)")
        self.xyz = np.asarray(self.xyz)
        self.intensity = np.asarray(self.intensity)
        if self.xyz.dtype != np.int16 or self.xyz.shape != (rows, cols, 3):
            raise ValueError(f"CompactScan xyz must be int16 {(rows, cols, 3)}, got {self.xyz.dtype} {self.xyz.shape}")
        if self.intensity.dtype != np.uint8 or self.intensity.shape != (rows, cols):
            raise ValueError(
                f"CompactScan intensity must be uint8 {(rows, cols)}, got {self.intensity.dtype} {self.intensity.shape}"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CompactScan):
            return NotImplemented
        return (self.shape == other.shape and np.array_equal(self.xyz, other.xyz)
                and np.array_equal(self.intensity, other.intensity))

    @classmethod
    def empty(cls, shape: tuple[int, int]) -> CompactScan:
        """An image with no valid pixel."""
        rows, cols = shape
        return cls(shape, np.zeros((rows, cols, 3), np.int16), np.zeros((rows, cols), np.uint8))

    @classmethod
    def from_pixels(cls, shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray, points: np.ndarray,
                    intensity: np.ndarray) -> CompactScan:
        """Scatter N points into an image: point i goes to pixel (rows[i], cols[i]).

        Intensity is rounded and clipped to 0..255 (NaN becomes 0). Points with a coordinate
        beyond +-131 m, non-finite points and points that quantise to (0, 0, 0) are dropped and
        counted in ``dropped``. When several points land on one pixel the first one (lowest i)
        is kept. A pixel index outside the image is a ValueError (a caller bug, not data).
        """
        scan = cls.empty(shape)
        n_rows, n_cols = scan.shape
        rows = np.asarray(rows).reshape(-1)
        cols = np.asarray(cols).reshape(-1)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inten = np.asarray(intensity, dtype=np.float64).reshape(-1)
        n = pts.shape[0]
        if not (rows.shape[0] == cols.shape[0] == inten.shape[0] == n):
            raise ValueError(f"from_pixels: {n} points but {rows.shape[0]} rows, {cols.shape[0]} cols, "
                             f"{inten.shape[0]} intensities")
        if n == 0:
            return scan
        if not (np.issubdtype(rows.dtype, np.integer) and np.issubdtype(cols.dtype, np.integer)):
            raise ValueError("from_pixels: rows and cols must be integer arrays")
        if rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols:
            raise ValueError(f"from_pixels: pixel index outside the {n_rows} x {n_cols} image")
        with np.errstate(invalid="ignore"):
            q = np.rint(pts / XYZ_SCALE_M)
            keep = np.all(np.isfinite(q), axis=1) & np.all(np.abs(q) <= 32767, axis=1)
        q = np.where(keep[:, None], q, 0.0).astype(np.int16)
        keep &= np.any(q != 0, axis=1)
        flat = rows.astype(np.int64) * n_cols + cols.astype(np.int64)
        idx = np.flatnonzero(keep)
        _, first = np.unique(flat[idx], return_index=True)  # first occurrence wins
        idx = idx[first]
        inten8 = np.clip(np.rint(np.nan_to_num(inten[idx], nan=0.0)), 0, 255).astype(np.uint8)
        scan.xyz.reshape(-1, 3)[flat[idx]] = q[idx]
        scan.intensity.reshape(-1)[flat[idx]] = inten8
        scan.dropped = int(n - np.count_nonzero(keep))
        return scan

    @property
    def valid(self) -> np.ndarray:
        """(rows, cols) bool: pixels holding a point."""
        return np.any(self.xyz != 0, axis=-1)

    @property
    def n_points(self) -> int:
        """Number of valid pixels."""
        return int(np.count_nonzero(self.valid))

    def to_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Valid pixels in row-major order: points (M, 3) m, intensity (M,), row (M,).

        The row doubles as the LiDAR ring index when the image rows are rings.
        """
        r, c = np.nonzero(self.valid)
        points = self.xyz[r, c].astype(np.float64) * XYZ_SCALE_M
        return points, self.intensity[r, c].astype(np.float64), r.astype(np.int64)

    def encode(self) -> bytes:
        """Bytes for the route database: header + zlib(mask, xyz of valid pixels, their intensity).

        Header: magic b"LTR2SCN", version (u8), rows (u16), cols (u16), scale (f64, m), little
        endian. Payload (zlib level 6): the validity mask as packed bits (row-major), then the
        valid pixels' x, y and z as three int16 planes, each delta-coded along the row-major
        order (wrapping int16) and stored low bytes then high bytes, then their uint8
        intensity. Delta coding and byte splitting make neighbouring points compress: 50 KB
        instead of 82 KB for zlib of the plain image (see the class docstring).
        """
        mask = self.valid
        planes = np.ascontiguousarray(self.xyz[mask].T).astype("<i2")  # (3, M)
        delta = planes.copy()
        delta[:, 1:] = np.diff(planes, axis=1)  # int16 arithmetic wraps; cumsum undoes it exactly
        split = delta.view(np.uint8).reshape(3, delta.shape[1], 2).transpose(0, 2, 1)  # (3, 2, M): low, high
        payload = b"".join((np.packbits(mask.reshape(-1)).tobytes(), np.ascontiguousarray(split).tobytes(),
                            self.intensity[mask].tobytes()))
        header = _SCAN_HEADER.pack(_SCAN_MAGIC, _SCAN_VERSION, self.shape[0], self.shape[1], XYZ_SCALE_M)
        return header + zlib.compress(payload, _ZLIB_LEVEL)

    @classmethod
    def decode(cls, blob: bytes) -> CompactScan:
        """Inverse of ``encode``; a damaged or foreign blob is a RouteError (one line)."""
        blob = bytes(blob)
        if len(blob) < _SCAN_HEADER.size:
            raise RouteError(f"scan blob too short ({len(blob)} bytes)")
        magic, version, rows, cols, scale = _SCAN_HEADER.unpack_from(blob)
        if magic != _SCAN_MAGIC:
            raise RouteError("scan blob has no LTR2SCN header (not a CompactScan)")
        if version != _SCAN_VERSION:
            raise RouteError(f"scan blob version {version} is not supported (this LTR2 reads v{_SCAN_VERSION})")
        if scale != XYZ_SCALE_M:
            raise RouteError(f"scan blob scale {scale} m is not supported (expected {XYZ_SCALE_M} m)")
        if rows == 0 or cols == 0:
            raise RouteError(f"scan blob has an empty shape {rows} x {cols}")
        try:
            payload = zlib.decompress(blob[_SCAN_HEADER.size:])
        except zlib.error as exc:
            raise RouteError(f"scan blob damaged ({exc})") from None
        n_pix = rows * cols
        mask_bytes = (n_pix + 7) // 8
        if len(payload) < mask_bytes:
            raise RouteError(f"scan blob damaged (payload {len(payload)} bytes, mask alone needs {mask_bytes})")
        mask = np.unpackbits(np.frombuffer(payload, np.uint8, mask_bytes), count=n_pix).astype(bool)
        m = int(np.count_nonzero(mask))
        if len(payload) != mask_bytes + 7 * m:
            raise RouteError(f"scan blob damaged (payload {len(payload)} bytes, expected {mask_bytes + 7 * m} "
                             f"for {m} points)")
        split = np.frombuffer(payload, np.uint8, 6 * m, mask_bytes).reshape(3, 2, m)
        delta = np.ascontiguousarray(split.transpose(0, 2, 1)).view("<i2").reshape(3, m)
        planes = np.cumsum(delta, axis=1, dtype=np.int16)
        if m and not np.all(np.any(planes != 0, axis=0)):
            raise RouteError("scan blob damaged (a valid pixel decodes to the origin)")
        scan = cls.empty((rows, cols))
        mask = mask.reshape(rows, cols)
        scan.xyz[mask] = planes.T
        scan.intensity[mask] = np.frombuffer(payload, np.uint8, m, mask_bytes + 6 * m)
        return scan


# ----------------------------------------------------------------------------------------------
# Pose helpers (numpy only: this module must not need scipy)


def _rigid_problem(T: np.ndarray) -> str | None:
    """Why T is not a rigid 4x4 transform, or None when it is."""
    if T.shape != (4, 4):
        return f"pose must be 4x4, got shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "pose has non-finite entries"
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > 1e-9:
        return f"pose bottom row is {T[3].tolist()}, not [0, 0, 0, 1]"
    R = T[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if not err <= ROTATION_TOL:
        return f"pose rotation is not orthonormal (max |R^T R - I| = {err:.2e} > {ROTATION_TOL:g})"
    if np.linalg.det(R) < 0:
        return "pose rotation is a reflection (det < 0)"
    return None


def _first_non_rigid(poses: np.ndarray) -> int | None:
    """Index of the first pose in (N, 4, 4) that ``_rigid_problem`` would refuse, or None (vectorised)."""
    n = len(poses)
    if n == 0:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.all(np.isfinite(poses.reshape(n, 16)), axis=1)
        P = np.where(finite[:, None, None], poses, np.eye(4))
        R = P[:, :3, :3]
        err = np.max(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)), axis=(1, 2))
        bottom = np.max(np.abs(P[:, 3] - (0.0, 0.0, 0.0, 1.0)), axis=1)
        bad = ~finite | ~(err <= ROTATION_TOL) | (np.linalg.det(R) < 0) | (bottom > 1e-9)
    return int(np.argmax(bad)) if bad.any() else None


def _check_pose(path: Path, what: str, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    problem = _rigid_problem(T)
    if problem is not None:
        raise _fail(path, f"{what}: {problem}")
    return T


def _quat_from_rotations(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations to (N, 4) unit quaternions x y z w (ROS order), w >= 0.

    Shepperd's method: derive the largest of |w|, |x|, |y|, |z| from the diagonal, the
    other three from off-diagonal sums and differences divided by 4 * that largest one.
    """
    n = len(R)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    diag = np.stack([m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22], axis=1)
    case = np.argmax(diag, axis=1)
    s = 2.0 * np.sqrt(np.maximum(1.0 + diag[np.arange(n), case], 1e-300))  # 4 * largest component
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    s2 = 0.25 * s * s  # so that s2 / s = s / 4, the largest component itself
    numerators = (  # (x, y, z, w) numerators, one tuple per case (w, x, y, z largest)
        (d21, d02, d10, s2),
        (s2, s01, s02, d21),
        (s01, s2, s12, d02),
        (s02, s12, s2, d10),
    )
    q = np.empty((n, 4))
    for k, comps in enumerate(numerators):
        sel = case == k
        for j in range(4):
            q[sel, j] = comps[j][sel] / s[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def _rotations_from_quat(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions x y z w to (N, 3, 3) rotations (normalising first)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _matrix_blob(M: np.ndarray) -> bytes:
    return np.ascontiguousarray(M, dtype="<f8").tobytes()


def _to_json(path: Path, key: str, value: Any) -> str:
    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

    try:
        return json.dumps(value, default=default, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise _fail(path, f"metadata {key!r}: {exc}") from None


_DIGEST_QUERIES = {
    "meta": "SELECT key, value FROM meta WHERE key != 'digests' ORDER BY key",
    "nodes": "SELECT id, frame_index, stamp, pose, scan_points, kind, LENGTH(scan) FROM nodes ORDER BY id",
    "edges": "SELECT src, dst, transform, covariance FROM edges ORDER BY src, dst",
    "odometry": "SELECT idx, stamp, pose FROM odometry ORDER BY idx",
}


def _digest_rows(rows: Iterable[tuple]) -> str:
    """SHA-256 of table rows, each value tagged with its type and length so the encoding is unambiguous."""
    h = hashlib.sha256()
    for row in rows:
        for value in row:
            if value is None:
                h.update(b"N")
            elif isinstance(value, int):
                h.update(b"I" + struct.pack("<q", value))
            elif isinstance(value, float):
                h.update(b"F" + struct.pack("<d", value))
            else:
                data = value.encode("utf-8", "surrogateescape") if isinstance(value, str) else bytes(value)
                h.update((b"S" if isinstance(value, str) else b"B") + struct.pack("<Q", len(data)) + data)
        h.update(b";")
    return h.hexdigest()


def _sidecars(path: Path) -> tuple[Path, Path, Path]:
    return (path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm"),
            path.with_name(path.name + "-journal"))


def _read_header(path: Path) -> bytes:
    """The first 16 bytes, after the checks that need no SQLite (exists, a file, SQLite magic)."""
    if not path.exists():
        raise _fail(path, "route file not found")
    if not path.is_file():
        raise _fail(path, "not a regular file")
    try:
        with path.open("rb") as f:
            head = f.read(len(_SQLITE_MAGIC))
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror})") from None
    if len(head) == 0:
        raise _fail(path, "empty file (0 bytes), not an LTR2 route")
    if head != _SQLITE_MAGIC:
        raise _fail(path, "not an SQLite database, so not an LTR2 route")
    return head


def _connect_readonly(path: Path) -> sqlite3.Connection:
    """Read-only connection that never changes the route file.

    A WAL-mode database opened with ``mode=ro`` needs its -wal/-shm files: when a -wal exists
    (a writer is running, or one was killed) it is used as is, so the committed transactions
    in it are seen. Without one (finalized or cleanly closed route, WAL checkpointed) the file
    is opened ``immutable``, so SQLite creates no -wal/-shm next to it.

    The connection may be used from any thread (``check_same_thread=False``): a ROS node opens
    the route in its main thread and reads scans in its callbacks' threads. That is safe for
    this read-only use: Python's sqlite3 runs SQLite in serialized mode (``threadsafety`` 3),
    and the route is never written through it.
    """
    wal = _sidecars(path)[0]
    query = "?mode=ro" if wal.exists() else "?mode=ro&immutable=1"
    conn = sqlite3.connect(path.absolute().as_uri() + query, uri=True, isolation_level=None,
                           check_same_thread=False)
    conn.text_factory = lambda b: b.decode("utf-8", "surrogateescape")  # damaged text must not raise here
    return conn


# ----------------------------------------------------------------------------------------------
# Writer


def check_route_output(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Refuse a route destination before any work starts; returns it as a ``Path``.

    Refused (one line, a :class:`RouteError`): a missing parent folder, a folder at ``path``,
    an existing file without ``overwrite`` (the message names ``--overwrite``), and with it
    anything but an LTR2 route or an empty file, so a mistyped path never replaces a bag.
    """
    path = Path(path)
    try:
        check_output(path, overwrite=overwrite, what="route")
    except OutputError as exc:
        raise RouteError(_one_line(exc)) from None
    if (path.exists() or path.is_symlink()) and not _replaceable(path):
        raise _fail(path, "exists and is not an LTR2 route; refusing to overwrite it")
    return path


class RouteWriter:
    """Writes a route; each call is one transaction, so a kill leaves a consistent, incomplete file.

    A new route is written into its staging file (``path``, ``.NAME.partial`` beside the
    destination ``target``) and renamed onto ``target`` by :meth:`finalize`; from then on
    ``path`` is ``target``. A writer from :meth:`append` writes the route in place.
    """

    def __init__(self, path: Path, conn: sqlite3.Connection, complete: bool, *, target: Path | None = None,
                 overwrite: bool = False) -> None:
        self.path = path  #: the file being written: the staging file until finalize, then the route
        self._target = path if target is None else target
        self._overwrite = overwrite
        self._conn: sqlite3.Connection | None = conn
        self._complete = complete

    @property
    def target(self) -> Path:
        """Where the route is once finalized (``path`` itself for a writer from :meth:`append`)."""
        return self._target

    # -- opening -------------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike, metadata: dict[str, Any], overwrite: bool = False, *,
               ltr2_version: str | None = None) -> RouteWriter:
        """New route with ``metadata`` (a dict of JSON-able values); ``complete`` is false until finalize.

        ``path`` is checked at once (:func:`check_route_output`): an existing file is refused
        unless ``overwrite``, and even then only an LTR2 route or an empty file is replaced.
        Nothing at ``path`` changes before :meth:`finalize`: the route is written into
        ``ltr2_core.atomic.partial_path(path)`` (a stale one from an interrupted teach is
        replaced).
        """
        path = Path(path)
        rows = {k: _to_json(path, k, v) for k, v in dict(metadata).items()}  # refused before any file is touched
        owned = sorted(_OWNED_KEYS.intersection(rows))
        if owned:
            raise _fail(path, f"metadata keys {owned} are set by the route database itself")
        check_route_output(path, overwrite)
        staging = partial_path(path)
        for p in (staging, *_sidecars(staging)):
            p.unlink(missing_ok=True)
        rows.update({
            "schema_version": json.dumps(SCHEMA_VERSION),
            "created_utc": json.dumps(_utc_now()),
            "complete": json.dumps(False),
        })
        if ltr2_version is not None:
            rows["ltr2_version"] = json.dumps(str(ltr2_version))
        try:
            conn = sqlite3.connect(staging, isolation_level=None)
            conn.execute("PRAGMA journal_mode=WAL")
        except sqlite3.Error as exc:
            raise _fail(staging, f"cannot create ({exc})") from None
        writer = cls(staging, conn, complete=False, target=path, overwrite=overwrite)
        writer._configure()
        with writer._tx() as c:
            c.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            c.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    c.execute(statement)
            c.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", sorted(rows.items()))
        return writer

    @classmethod
    def append(cls, path: str | os.PathLike) -> RouteWriter:
        """Reopen an existing route to add samples or checkpoints (teach content stays frozen once complete)."""
        with Route.open(path) as route:
            complete = route.complete
        path = Path(path)
        try:
            conn = sqlite3.connect(path, isolation_level=None)
        except sqlite3.Error as exc:
            raise _fail(path, f"cannot open for writing ({exc})") from None
        writer = cls(path, conn, complete=complete)
        writer._configure()
        return writer

    def _configure(self) -> None:
        c = self._connection()
        c.execute("PRAGMA foreign_keys = ON")
        c.execute("PRAGMA synchronous = FULL")  # a committed node survives a power cut too

    def __enter__(self) -> RouteWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the file; without ``finalize`` it stays ``complete = False`` at the staging path."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    @property
    def complete(self) -> bool:
        return self._complete

    # -- plumbing ------------------------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise _fail(self.path, "route writer is closed")
        return self._conn

    def _teach_open(self) -> None:
        if self._complete:
            raise _fail(self.path, "route is finalized; its teach content can no longer change")

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        c = self._connection()
        try:
            c.execute("BEGIN IMMEDIATE")
            yield c
            c.execute("COMMIT")
        except BaseException as exc:
            if c.in_transaction:
                c.execute("ROLLBACK")
            if isinstance(exc, sqlite3.IntegrityError):
                raise _fail(self.path, f"refused by the database ({exc})") from None
            if isinstance(exc, sqlite3.Error):
                raise _fail(self.path, f"write failed ({exc})") from None
            raise

    # -- teach content -------------------------------------------------------------------------

    def _node_row(self, node_id: int, frame_index: int, stamp: float, T_route_node: np.ndarray,
                  scan: CompactScan | None, kind: str | None) -> tuple:
        what = f"node {node_id}"
        if not isinstance(node_id, int | np.integer) or isinstance(node_id, bool):
            raise _fail(self.path, f"{what}: id must be an integer")
        if not isinstance(frame_index, int | np.integer) or isinstance(frame_index, bool) or frame_index < 0:
            raise _fail(self.path, f"{what}: frame_index must be a non-negative integer, got {frame_index!r}")
        try:
            stamp = float(stamp)
        except (TypeError, ValueError):
            raise _fail(self.path, f"{what}: stamp {stamp!r} is not a number") from None
        if not np.isfinite(stamp):
            raise _fail(self.path, f"{what}: stamp {stamp!r} is not finite")
        if kind is not None and not isinstance(kind, str):
            raise _fail(self.path, f"{what}: kind must be a string or None")
        if scan is not None and not isinstance(scan, CompactScan):
            raise _fail(self.path, f"{what}: scan must be a CompactScan or None")
        T = _check_pose(self.path, what, T_route_node)
        blob = scan.encode() if scan is not None else None
        points = scan.n_points if scan is not None else None
        return int(node_id), int(frame_index), float(stamp), _matrix_blob(T), blob, points, kind

    def add_node(self, node_id: int, frame_index: int, stamp: float, T_route_node: np.ndarray,
                 scan: CompactScan | None = None, kind: str | None = None) -> None:
        """Add one teach node (its pose ``T_route_node`` must be rigid); one transaction."""
        self.add_nodes([node_id], [frame_index], [stamp], [T_route_node], [scan], [kind])

    def add_nodes(self, node_ids: Sequence[int], frame_indices: Sequence[int], stamps: Sequence[float],
                  T_route_nodes: Sequence[np.ndarray] | np.ndarray,
                  scans: Sequence[CompactScan | None] | None = None,
                  kinds: Sequence[str | None] | None = None) -> None:
        """Add several nodes in one transaction (all or none)."""
        self._teach_open()
        n = len(node_ids)
        scans = [None] * n if scans is None else list(scans)
        kinds = [None] * n if kinds is None else list(kinds)
        lengths = {len(frame_indices), len(stamps), len(T_route_nodes), len(scans), len(kinds)}
        if lengths != {n}:
            raise _fail(self.path, f"add_nodes: {n} node ids but argument lengths {sorted(lengths)}")
        rows = [self._node_row(*args) for args in zip(node_ids, frame_indices, stamps, T_route_nodes, scans, kinds,
                                                      strict=True)]
        with self._tx() as c:
            c.executemany("INSERT INTO nodes (id, frame_index, stamp, pose, scan, scan_points, kind) "
                          "VALUES (?, ?, ?, ?, ?, ?, ?)", rows)

    def add_edge(self, src: int, dst: int, T_src_dst: np.ndarray, covariance: np.ndarray) -> None:
        """Add the edge src -> dst (both nodes must exist); covariance is 6x6, rotation first."""
        self._teach_open()
        what = f"edge {src}->{dst}"
        T = _check_pose(self.path, what, T_src_dst)
        cov = np.asarray(covariance, dtype=np.float64)
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
            raise _fail(self.path, f"{what}: covariance must be a finite 6x6 matrix, got shape {cov.shape}")
        if np.max(np.abs(cov - cov.T)) > 1e-9 * max(1.0, float(np.max(np.abs(cov)))):
            raise _fail(self.path, f"{what}: covariance is not symmetric")
        if np.any(np.diag(cov) < 0):
            raise _fail(self.path, f"{what}: covariance has a negative variance")
        with self._tx() as c:
            c.execute("INSERT INTO edges (src, dst, transform, covariance) VALUES (?, ?, ?, ?)",
                      (int(src), int(dst), _matrix_blob(T), _matrix_blob(cov)))

    def set_odometry(self, stamps: np.ndarray, poses: np.ndarray) -> None:
        """Store (replace) the full-rate teach odometry: stamps (N,) non-decreasing, poses T_route_base (N, 4, 4)."""
        self._teach_open()
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64)
        n = stamps.shape[0]
        if poses.shape != (n, 4, 4):
            raise _fail(self.path, f"odometry: {n} stamps need poses of shape ({n}, 4, 4), got {poses.shape}")
        if not np.all(np.isfinite(stamps)):
            raise _fail(self.path, f"odometry sample {int(np.argmin(np.isfinite(stamps)))}: stamp is not finite")
        back = np.flatnonzero(np.diff(stamps) < 0)
        if back.size:
            raise _fail(self.path, f"odometry sample {int(back[0]) + 1}: stamp goes back in time")
        i = _first_non_rigid(poses)
        if i is not None:
            raise _fail(self.path, f"odometry sample {i}: {_rigid_problem(poses[i])}")
        packed = np.empty((n, 7), dtype="<f8")
        if n:
            packed[:, :3] = poses[:, :3, 3]
            packed[:, 3:] = _quat_from_rotations(poses[:, :3, :3])
        with self._tx() as c:
            c.execute("DELETE FROM odometry")
            c.executemany("INSERT INTO odometry (idx, stamp, pose) VALUES (?, ?, ?)",
                          zip(range(n), stamps.tolist(), (row.tobytes() for row in packed), strict=True))

    def update_metadata(self, metadata: dict[str, Any]) -> None:
        """Add or replace metadata keys (not the ones the database owns)."""
        self._teach_open()
        rows = {k: _to_json(self.path, k, v) for k, v in dict(metadata).items()}
        owned = sorted(_OWNED_KEYS.intersection(rows))
        if owned:
            raise _fail(self.path, f"metadata keys {owned} are set by the route database itself")
        with self._tx() as c:
            c.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", sorted(rows.items()))

    def finalize(self, summary: dict[str, Any] | None = None) -> None:
        """Write ``summary``, ``complete = true`` and the content digests in one transaction, then fold the WAL in."""
        self._teach_open()
        rows = [("summary", _to_json(self.path, "summary", summary or {})),
                ("complete", json.dumps(True)), ("finalized_utc", json.dumps(_utc_now()))]
        with self._tx() as c:
            c.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", rows)
            digests = {name: _digest_rows(c.execute(sql)) for name, sql in _DIGEST_QUERIES.items()}
            c.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('digests', ?)",
                      (json.dumps(digests, sort_keys=True),))
        self._complete = True
        try:
            self._connection().execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        except sqlite3.Error as exc:
            raise _fail(self.path, f"WAL checkpoint failed ({exc})") from None
        if self.path != self._target:
            self._publish()

    def _publish(self) -> None:
        """Rename the finished staging file onto the destination and keep writing there.

        The destination is checked again (it may have appeared, or changed kind, while the
        teach ran); when it is refused the finished route stays at the staging path. Stale
        -wal/-shm files of the destination are removed before the rename: SQLite would
        otherwise read them as part of the new route.
        """
        staging, target = self.path, self._target
        self._connection().close()
        self._conn = None
        for p in _sidecars(staging)[:2]:  # empty after the TRUNCATE checkpoint
            p.unlink(missing_ok=True)
        try:
            check_route_output(target, self._overwrite)
        except RouteError as exc:
            raise RouteError(f"{exc}; the finished route stays at {staging}") from None
        for p in _sidecars(target):
            p.unlink(missing_ok=True)
        try:
            replace_into_place(staging, target)
        except OSError as exc:
            raise _fail(target, f"cannot rename {staging.name} into place ({exc.strerror or exc})") from None
        self.path = target
        try:
            self._conn = sqlite3.connect(target, isolation_level=None)
        except sqlite3.Error as exc:
            raise _fail(target, f"cannot reopen for writing ({exc})") from None
        self._configure()

    # -- libraries filled by later stages ------------------------------------------------------

    def add_sample(self, kind: str, data: bytes, node_id: int | None = None, stamp: float | None = None) -> int:
        """Add a fine-tuning sample (opaque bytes); returns its id. Allowed on a finalized route."""
        with self._tx() as c:
            cur = c.execute("INSERT INTO samples (created_utc, kind, node_id, stamp, data) VALUES (?, ?, ?, ?, ?)",
                            (_utc_now(), str(kind), None if node_id is None else int(node_id),
                             None if stamp is None else float(stamp), None if data is None else bytes(data)))
            return int(cur.lastrowid)

    def add_checkpoint(self, path: str, config_hash: str = "", sha256: str = "", note: str = "",
                       active: bool = False) -> int:
        """Record a model checkpoint; ``active`` makes it the only active one. Returns its id."""
        with self._tx() as c:
            if active:
                c.execute("UPDATE checkpoints SET active = 0")
            cur = c.execute("INSERT INTO checkpoints (created_utc, path, config_hash, sha256, note, active) "
                            "VALUES (?, ?, ?, ?, ?, ?)",
                            (_utc_now(), str(path), str(config_hash), str(sha256), str(note), int(bool(active))))
            return int(cur.lastrowid)

    def set_active_checkpoint(self, checkpoint_id: int) -> None:
        """Make checkpoint ``checkpoint_id`` the only active one (one transaction)."""
        with self._tx() as c:
            if c.execute("SELECT 1 FROM checkpoints WHERE id = ?", (int(checkpoint_id),)).fetchone() is None:
                raise _fail(self.path, f"no checkpoint {checkpoint_id} in the route's history")
            c.execute("UPDATE checkpoints SET active = (id = ?)", (int(checkpoint_id),))

    def add_samples(self, rows: Sequence[tuple[str, int | None, float | None, bytes]]) -> int:
        """Add many samples (kind, node_id, stamp, data) in one transaction; returns how many."""
        now = _utc_now()
        with self._tx() as c:
            c.executemany("INSERT INTO samples (created_utc, kind, node_id, stamp, data) VALUES (?, ?, ?, ?, ?)",
                          [(now, str(k), None if n is None else int(n), None if t is None else float(t), bytes(d))
                           for k, n, t, d in rows])
        return len(rows)


def prepare_run_tables(path: str | os.PathLike) -> None:
    """Give a v1 route its run tables now (a no-op on v2). Call it before the route is opened
    for reading by a repeat: adding tables changes the schema under an open reader."""
    path = Path(path)
    with Route.open(path, require_complete=True) as route:
        if route.schema_version >= SCHEMA_VERSION:
            return
    try:
        conn = sqlite3.connect(path, isolation_level=None)
    except sqlite3.Error as exc:
        raise _fail(path, f"cannot open for writing ({exc})") from None
    try:
        _ensure_run_tables(path, conn)
    finally:
        conn.close()


def _ensure_run_tables(path: Path, conn: sqlite3.Connection) -> None:
    """Create the v2 run tables in a v1 route (idempotent) and mark it v2."""
    try:
        conn.execute("BEGIN IMMEDIATE")
        for statement in _SCHEMA.split(";"):
            if "IF NOT EXISTS" in statement:
                conn.execute(statement)
        if int(conn.execute("PRAGMA user_version").fetchone()[0]) < SCHEMA_VERSION:
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        conn.execute("COMMIT")
    except sqlite3.Error as exc:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise _fail(path, f"cannot add the run tables ({exc})") from None


#: pose slots of a run frame's ``poses`` blob, in order
RUN_POSE_SLOTS = ("prior", "start", "T_l_r", "T_route_radar", "truth")


class RunRecorder:
    """Streams one repeat run into a route: a ``runs`` row, then a ``run_frames`` row a radar frame.

    Frames are buffered and written ``commit_every`` at a time (one transaction), so memory is
    bounded whatever the route's length and a kill loses at most the uncommitted buffer; the
    run's row is marked complete by :meth:`finish`. Poses are ``T_node_radar`` in the node's
    LiDAR frame (``prior``, ``start``: the pose handed to the method after the yaw search,
    ``T_l_r``: the method's output), ``T_route_radar`` (the pipeline's estimate) and ``truth``
    (``T_node_radar`` from a simulator's ground truth; NaN on a robot).
    """

    def __init__(self, path: Path, conn: sqlite3.Connection, run_id: int, commit_every: int) -> None:
        self.path = path
        self.run_id = run_id
        self.commit_every = max(int(commit_every), 1)
        self._conn: sqlite3.Connection | None = conn
        self._buffer: list[tuple] = []
        self._next = 0
        self.frames = 0

    @classmethod
    def start(cls, path: str | os.PathLike, metadata: dict[str, Any], commit_every: int = 14) -> RunRecorder:
        """Open ``path`` (a complete route) and add a run with ``metadata`` (JSON-able)."""
        path = Path(path)
        with Route.open(path, require_complete=True):
            pass  # the same checks as a reader: an LTR2 route, undamaged, complete
        meta = _to_json(path, "run metadata", dict(metadata))
        try:
            conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA foreign_keys = ON")
            conn.execute("PRAGMA wal_autocheckpoint = 0")  # the main file's pages stay put while the repeat reads
        except sqlite3.Error as exc:
            raise _fail(path, f"cannot open for recording ({exc})") from None
        _ensure_run_tables(path, conn)
        try:
            cur = conn.execute("INSERT INTO runs (created_utc, meta) VALUES (?, ?)", (_utc_now(), meta))
        except sqlite3.Error as exc:
            conn.close()
            raise _fail(path, f"cannot add a run ({exc})") from None
        return cls(path, conn, int(cur.lastrowid), commit_every)

    def add_frame(self, stamp: float, target: int, reg_node: int, accepted: bool, success: bool, score: float,
                  radar: np.ndarray, state: str = "", prior: np.ndarray | None = None,
                  start: np.ndarray | None = None, T_l_r: np.ndarray | None = None,
                  T_route_radar: np.ndarray | None = None, truth: np.ndarray | None = None) -> None:
        """Buffer one frame (``radar``: (N, 5) x y z doppler power_db); commit when the buffer is full."""
        if self._conn is None:
            raise _fail(self.path, f"run {self.run_id} recorder is closed")
        poses = np.full((len(RUN_POSE_SLOTS), 4, 4), np.nan)
        for i, T in enumerate((prior, start, T_l_r, T_route_radar, truth)):
            if T is not None:
                poses[i] = np.asarray(T, float)
        radar = np.asarray(radar, np.float32).reshape(-1, 5)
        score = float(score) if score is not None and np.isfinite(score) else None
        self._buffer.append((self.run_id, self._next, float(stamp), int(target), int(reg_node), int(bool(accepted)),
                             int(bool(success)), score, str(state), poses.astype("<f8").tobytes(),
                             radar.astype("<f4").tobytes()))
        self._next += 1
        if len(self._buffer) >= self.commit_every:
            self.flush()

    def flush(self) -> None:
        """Commit the buffered frames."""
        if not self._buffer or self._conn is None:
            return
        c = self._conn
        try:
            c.execute("BEGIN IMMEDIATE")
            c.executemany("INSERT INTO run_frames (run_id, idx, stamp, target, reg_node, accepted, success, score, "
                          "state, poses, radar) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", self._buffer)
            c.execute("COMMIT")
        except sqlite3.Error as exc:
            if c.in_transaction:
                c.execute("ROLLBACK")
            raise _fail(self.path, f"run {self.run_id}: writing frames failed ({exc})") from None
        self.frames += len(self._buffer)
        self._buffer.clear()

    def finish(self, summary: dict[str, Any] | None = None) -> None:
        """Commit what is buffered, mark the run complete with ``summary``, fold the WAL in, close."""
        self.flush()
        if self._conn is None:
            return
        text = _to_json(self.path, "run summary", summary or {})
        self._conn.execute("UPDATE runs SET complete = 1, summary = ? WHERE id = ?", (text, self.run_id))
        self.close()

    def close(self) -> None:
        """Commit the buffer and close (the run stays incomplete unless :meth:`finish` ran)."""
        if self._conn is None:
            return
        try:
            self.flush()
            self._conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        finally:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RunFrames:
    """A recorded run's frames as arrays (rows in recording order); radar points read separately."""

    run_id: int
    idx: np.ndarray  #: (F,) frame counter
    stamp: np.ndarray
    target: np.ndarray  #: (F,) target node row (-1 before localization)
    reg_node: np.ndarray  #: (F,) registration node row (-1: none)
    accepted: np.ndarray  #: (F,) bool
    success: np.ndarray
    score: np.ndarray  #: NaN where none
    state: list[str]
    poses: dict[str, np.ndarray]  #: slot (RUN_POSE_SLOTS) -> (F, 4, 4), NaN where none

    def __len__(self) -> int:
        return int(len(self.idx))


def _replaceable(path: Path) -> bool:
    """True for an empty file or an LTR2 route (the only files ``overwrite`` may delete)."""
    try:
        if path.is_file() and path.stat().st_size == 0:
            return True
        _read_header(path)
        conn = _connect_readonly(path)
        try:
            return int(conn.execute("PRAGMA application_id").fetchone()[0]) == APPLICATION_ID
        finally:
            conn.close()
    except (RouteError, sqlite3.Error, OSError, UnicodeDecodeError):
        return False


# ----------------------------------------------------------------------------------------------
# Reader


class Route:
    """A route file opened read-only: nodes and edges in memory, scans and odometry read on demand."""

    def __init__(self, path: Path, conn: sqlite3.Connection) -> None:
        self.path = path
        self._conn: sqlite3.Connection | None = conn
        self._odometry: tuple[np.ndarray, np.ndarray] | None = None
        self.schema_version = int(self._query("PRAGMA user_version")[0][0])
        self._meta = self._load_meta()
        self._digests: dict[str, str] = {}
        if self._meta["complete"]:
            digests = self._meta.get("digests")
            if not (isinstance(digests, dict) and set(_DIGEST_QUERIES) <= set(digests)):
                raise _fail(self.path, "route file is damaged (a complete route without content digests)")
            self._digests = digests
        self._verify("meta", self._query(_DIGEST_QUERIES["meta"]))
        self._load_nodes()
        self._load_edges()

    @classmethod
    def open(cls, path: str | os.PathLike, require_complete: bool = False) -> Route:
        """Open a route, checking in order: exists, SQLite, LTR2, schema version, integrity, tables, complete."""
        path = Path(path)
        _read_header(path)
        try:
            conn = _connect_readonly(path)
        except sqlite3.Error as exc:
            raise _fail(path, f"cannot open ({exc})") from None
        try:
            route = cls._checked(path, conn)
        except BaseException:
            conn.close()
            raise
        if require_complete and not route.complete:
            route.close()
            raise _fail(path, "route is incomplete (the teach was interrupted); rebuild it from the bag")
        return route

    @classmethod
    def _checked(cls, path: Path, conn: sqlite3.Connection) -> Route:
        try:
            app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
            if app_id != APPLICATION_ID:
                raise _fail(path, f"not an LTR2 route (SQLite application_id 0x{app_id:08X}, "
                                  f"expected 0x{APPLICATION_ID:08X})")
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            if version > SCHEMA_VERSION:
                raise _fail(path, f"route schema v{version} is newer than this LTR2 supports (v{SCHEMA_VERSION})")
            if version < 1:
                raise _fail(path, f"route schema v{version} is not valid (this LTR2 reads v1..v{SCHEMA_VERSION})")
            check = [row[0] for row in conn.execute("PRAGMA quick_check").fetchall()]
            if check != ["ok"]:
                raise _fail(path, f"route file is damaged (SQLite quick_check: {check[0]}"
                                  f"{f' and {len(check) - 1} more problems' if len(check) > 1 else ''})")
            tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except (sqlite3.DatabaseError, UnicodeDecodeError) as exc:  # a damaged schema can garble SQLite's message
            raise _fail(path, f"route file is damaged ({exc})") from None
        missing = [t for t in _TABLES if t not in tables]
        if missing:
            raise _fail(path, f"route file is damaged (missing tables: {', '.join(missing)})")
        return cls(path, conn)

    # -- plumbing ------------------------------------------------------------------------------

    def __enter__(self) -> Route:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _query(self, sql: str, params: Iterable[Any] = ()) -> list[tuple]:
        if self._conn is None:
            raise _fail(self.path, "route is closed")
        try:
            return self._conn.execute(sql, tuple(params)).fetchall()
        except (sqlite3.DatabaseError, UnicodeDecodeError) as exc:
            raise _fail(self.path, f"route file is damaged ({exc})") from None

    def _matrix(self, blob: bytes | None, shape: tuple[int, ...], what: str) -> np.ndarray:
        size = int(np.prod(shape)) * 8
        if not isinstance(blob, bytes) or len(blob) != size:
            got = "NULL" if blob is None else f"{len(blob)} bytes" if isinstance(blob, bytes) else type(blob).__name__
            raise _fail(self.path, f"route file is damaged ({what}: {got}, expected {size} bytes)")
        return np.frombuffer(blob, "<f8").astype(np.float64).reshape(shape)

    def _verify(self, table: str, rows: list[tuple]) -> None:
        """Compare rows with the digest written at finalize (incomplete routes have none)."""
        if self._digests and _digest_rows(rows) != self._digests[table]:
            raise _fail(self.path, f"route file is damaged (the {table} table does not match its checksum)")

    def _load_meta(self) -> dict[str, Any]:
        meta = {}
        # read as the meta digest reads it: a plain scan takes the keys from the table's b-tree
        # and the digest's ORDER BY from the key's index, so a damaged key in the one would pass
        # the check on the other unseen (quick_check does not compare an index with its table)
        rows = self._query("SELECT key, value FROM meta WHERE key = 'digests'") + self._query(_DIGEST_QUERIES["meta"])
        for key, value in rows:
            try:
                meta[key] = json.loads(value)
            except (TypeError, ValueError):
                raise _fail(self.path, f"route file is damaged (meta {key!r} is not JSON)") from None
        if not isinstance(meta.get("complete"), bool):
            raise _fail(self.path, "route file is damaged (meta has no boolean 'complete')")
        return meta

    def _load_nodes(self) -> None:
        rows = self._query(_DIGEST_QUERIES["nodes"])
        self._verify("nodes", rows)
        n = len(rows)
        try:
            self._node_ids = np.array([r[0] for r in rows], dtype=np.int64)
            self._frame_indices = np.array([r[1] for r in rows], dtype=np.int64)
            self._stamps = np.array([r[2] for r in rows], dtype=np.float64)
            self._scan_points = [None if r[4] is None else int(r[4]) for r in rows]
            self._scan_bytes = sum(int(r[6]) for r in rows if r[6] is not None)
        except (TypeError, ValueError):
            raise _fail(self.path, "route file is damaged (a node row has values of the wrong type)") from None
        poses = np.empty((n, 4, 4))
        for i, r in enumerate(rows):
            poses[i] = self._matrix(r[3], (4, 4), f"node {r[0]} pose")
        bad = _first_non_rigid(poses)  # what the digest cannot check on an incomplete route
        if bad is not None:
            raise _fail(self.path, f"route file is damaged (node {rows[bad][0]}: {_rigid_problem(poses[bad])})")
        self._poses = poses
        self._kinds = [r[5] for r in rows]
        self._row_of = {int(node_id): i for i, node_id in enumerate(self._node_ids)}
        for arr in (self._node_ids, self._frame_indices, self._stamps, self._poses):
            arr.flags.writeable = False

    def _load_edges(self) -> None:
        self._edges = []
        rows = self._query(_DIGEST_QUERIES["edges"])
        self._verify("edges", rows)
        for src, dst, T, cov in rows:
            what = f"edge {src}->{dst}"
            if not (isinstance(src, int) and isinstance(dst, int)):
                raise _fail(self.path, f"route file is damaged ({what}: node ids are not integers)")
            T = self._matrix(T, (4, 4), f"{what} transform")
            if _rigid_problem(T) is not None:
                raise _fail(self.path, f"route file is damaged ({what}: {_rigid_problem(T)})")
            self._edges.append((src, dst, T, self._matrix(cov, (6, 6), f"{what} covariance")))

    # -- content -------------------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, Any]:
        """All meta keys, JSON-decoded (a copy)."""
        return json.loads(json.dumps(self._meta))

    @property
    def complete(self) -> bool:
        return bool(self._meta["complete"])

    @property
    def content_digest(self) -> str | None:
        """SHA-256 over the teach content's digests (``meta['digests']``), None for an incomplete route.

        It changes whenever the route is rebuilt (even from the same bag: the metadata holds
        the build time) and not when runs, samples or checkpoints are added, so caches derived
        from the teach (``ROUTE.teach_gt.npz``) key on it.
        """
        if not self._digests:
            return None
        return hashlib.sha256(json.dumps(self._digests, sort_keys=True).encode()).hexdigest()

    @property
    def node_ids(self) -> np.ndarray:
        """(N,) int64, sorted; every per-node array below follows this order."""
        return self._node_ids

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) T_route_node."""
        return self._poses

    @property
    def stamps(self) -> np.ndarray:
        return self._stamps

    @property
    def frame_indices(self) -> np.ndarray:
        """(N,) index of each node's LiDAR frame in the teach bag."""
        return self._frame_indices

    @property
    def kinds(self) -> list[str | None]:
        return list(self._kinds)

    @property
    def scan_points(self) -> list[int | None]:
        """Valid pixels of each node's scan (None where the node has no scan)."""
        return list(self._scan_points)

    @property
    def edges(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """(src, dst, T_src_dst, covariance 6x6) sorted by (src, dst)."""
        return [(s, d, T.copy(), C.copy()) for s, d, T, C in self._edges]

    def pose(self, node_id: int) -> np.ndarray:
        """T_route_node of one node."""
        return self._poses[self._row(node_id)].copy()

    def _row(self, node_id: int) -> int:
        try:
            return self._row_of[int(node_id)]
        except KeyError:
            raise KeyError(f"{self.path}: no node {node_id}") from None

    def scan(self, node_id: int) -> CompactScan | None:
        """The node's scan, read and decoded now (None if the node was stored without one)."""
        self._row(node_id)
        (blob,), = self._query("SELECT scan FROM nodes WHERE id = ?", (int(node_id),))
        if blob is None:
            return None
        try:
            return CompactScan.decode(blob)
        except RouteError as exc:
            raise _fail(self.path, f"node {node_id}: {exc}") from None

    def odometry(self) -> tuple[np.ndarray, np.ndarray]:
        """Teach odometry: stamps (M,) and poses T_route_base (M, 4, 4) (read and checked once, then cached)."""
        if self._odometry is None:
            rows = self._query(_DIGEST_QUERIES["odometry"])
            self._verify("odometry", rows)
            m = len(rows)
            try:
                stamps = np.array([r[1] for r in rows], dtype=np.float64)
            except (TypeError, ValueError):
                raise _fail(self.path, "route file is damaged (an odometry stamp is not a number)") from None
            if any(not isinstance(r[2], bytes) or len(r[2]) != 56 for r in rows):
                raise _fail(self.path, "route file is damaged (an odometry pose is not 7 float64)")
            packed = np.frombuffer(b"".join(r[2] for r in rows), "<f8").reshape(m, 7)
            with np.errstate(over="ignore", invalid="ignore"):
                norms = np.linalg.norm(packed[:, 3:], axis=1)
                sane = np.all(np.isfinite(packed[:, :3]), axis=1) & (np.abs(norms - 1.0) < 1e-6)
            if not np.all(sane):  # what the digest cannot check on an incomplete route
                raise _fail(self.path, f"route file is damaged (odometry sample {int(np.argmin(sane))} is not a pose)")
            poses = np.tile(np.eye(4), (m, 1, 1))
            poses[:, :3, 3] = packed[:, :3]
            if m:
                poses[:, :3, :3] = _rotations_from_quat(packed[:, 3:])
            stamps.flags.writeable = False
            poses.flags.writeable = False
            self._odometry = (stamps, poses)
        return self._odometry

    def samples(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Fine-tuning samples (id, created_utc, kind, node_id, stamp, data), optionally of one kind."""
        sql = "SELECT id, created_utc, kind, node_id, stamp, data FROM samples"
        if kind is None:
            rows = self._query(sql + " ORDER BY id")
        else:
            rows = self._query(sql + " WHERE kind = ? ORDER BY id", (kind,))
        keys = ("id", "created_utc", "kind", "node_id", "stamp", "data")
        return [dict(zip(keys, r, strict=True)) for r in rows]

    def checkpoints(self) -> list[dict[str, Any]]:
        """Checkpoint history, oldest first (active as bool)."""
        keys = ("id", "created_utc", "path", "config_hash", "sha256", "note", "active")
        rows = self._query(f"SELECT {', '.join(keys)} FROM checkpoints ORDER BY id")
        return [{**dict(zip(keys, r, strict=True)), "active": bool(r[-1])} for r in rows]

    def active_checkpoint(self) -> dict[str, Any] | None:
        """The active entry of the checkpoint history, or None."""
        active = [c for c in self.checkpoints() if c["active"]]
        return active[-1] if active else None

    # -- repeat runs -----------------------------------------------------------------------------

    def _has_run_tables(self) -> bool:
        names = {r[0] for r in self._query("SELECT name FROM sqlite_master WHERE type = 'table'")}
        return set(_RUN_TABLES) <= names

    def runs(self) -> list[dict[str, Any]]:
        """Recorded repeat runs, oldest first: id, created_utc, meta, complete, summary, frames."""
        if not self._has_run_tables():
            return []
        rows = self._query("SELECT r.id, r.created_utc, r.meta, r.complete, r.summary, "
                           "(SELECT COUNT(*) FROM run_frames f WHERE f.run_id = r.id) FROM runs r ORDER BY r.id")
        out = []
        for rid, created, meta, complete, summary, frames in rows:
            try:
                meta_d = json.loads(meta)
                summary_d = json.loads(summary) if summary else None
            except (TypeError, ValueError):
                raise _fail(self.path, f"route file is damaged (run {rid}'s metadata is not JSON)") from None
            out.append({"id": int(rid), "created_utc": created, "meta": meta_d, "complete": bool(complete),
                        "summary": summary_d, "frames": int(frames)})
        return out

    def run_frames(self, run_id: int) -> RunFrames:
        """Every recorded frame of run ``run_id`` (without radar points: :meth:`run_radar`)."""
        if not any(r["id"] == int(run_id) for r in self.runs()):
            known = ", ".join(str(r["id"]) for r in self.runs()) or "none"
            raise _fail(self.path, f"no run {run_id} recorded in this route (runs: {known})")
        rows = self._query("SELECT idx, stamp, target, reg_node, accepted, success, score, state, poses "
                           "FROM run_frames WHERE run_id = ? ORDER BY idx", (int(run_id),))
        n_slots = len(RUN_POSE_SLOTS)
        size = n_slots * 16 * 8
        if any(not isinstance(r[8], bytes) or len(r[8]) != size for r in rows):
            raise _fail(self.path, f"route file is damaged (run {run_id}: a frame's poses are not {size} bytes)")
        poses = np.frombuffer(b"".join(r[8] for r in rows), "<f8").reshape(len(rows), n_slots, 4, 4)
        return RunFrames(
            run_id=int(run_id), idx=np.array([r[0] for r in rows], np.int64),
            stamp=np.array([r[1] for r in rows], float), target=np.array([r[2] for r in rows], np.int64),
            reg_node=np.array([r[3] for r in rows], np.int64), accepted=np.array([bool(r[4]) for r in rows]),
            success=np.array([bool(r[5]) for r in rows]),
            score=np.array([np.nan if r[6] is None else r[6] for r in rows], float),
            state=[r[7] or "" for r in rows],
            poses={slot: poses[:, i].copy() for i, slot in enumerate(RUN_POSE_SLOTS)})

    def run_radar(self, run_id: int, idx: Iterable[int]) -> dict[int, np.ndarray]:
        """Radar points ((N, 5) float32: x y z doppler power_db) of frames ``idx`` of run ``run_id``."""
        out: dict[int, np.ndarray] = {}
        wanted = sorted({int(i) for i in idx})
        for k in range(0, len(wanted), 500):  # SQLite's bound-parameter limit
            chunk = wanted[k:k + 500]
            rows = self._query(f"SELECT idx, radar FROM run_frames WHERE run_id = ? AND idx IN "
                               f"({', '.join('?' * len(chunk))})", (int(run_id), *chunk))
            for i, blob in rows:
                if not isinstance(blob, bytes) or len(blob) % 20:
                    raise _fail(self.path, f"route file is damaged (run {run_id} frame {i}: radar blob)")
                out[int(i)] = np.frombuffer(blob, "<f4").reshape(-1, 5).copy()
        missing = [i for i in wanted if i not in out]
        if missing:
            raise _fail(self.path, f"run {run_id} has no frame {missing[0]}")
        return out

    # -- sizes ---------------------------------------------------------------------------------

    @property
    def length_m(self) -> float:
        """Path length through the node positions, in node order."""
        return _polyline_length(self._poses[:, :3, 3])

    @property
    def odometry_length_m(self) -> float:
        """Path length of the full-rate odometry."""
        return _polyline_length(self.odometry()[1][:, :3, 3])

    @property
    def storage_bytes(self) -> int:
        """Bytes on disk: the file plus its -wal when one exists."""
        wal = _sidecars(self.path)[0]
        return self.path.stat().st_size + (wal.stat().st_size if wal.exists() else 0)

    @property
    def scan_bytes(self) -> int:
        """Bytes of all encoded scans."""
        return self._scan_bytes

    def info(self) -> dict[str, Any]:
        """A summary for people and logs (sizes in MB = 10^6 bytes)."""
        length = self.length_m
        storage_mb = self.storage_bytes / 1e6
        return {
            "path": str(self.path),
            "nodes": int(len(self._node_ids)),
            "edges": len(self._edges),
            "odometry_samples": int(len(self.odometry()[0])),
            "length_m": round(length, 3),
            "odometry_length_m": round(self.odometry_length_m, 3),
            "storage_mb": round(storage_mb, 3),
            "scan_mb": round(self.scan_bytes / 1e6, 3),
            "mb_per_km": round(storage_mb / (length / 1000.0), 3) if length > 0 else None,
            "selection": self._meta.get("selection_method"),
            "complete": self.complete,
            "schema_version": self.schema_version,
            "created_utc": self._meta.get("created_utc"),
            "metadata_keys": sorted(self._meta),
        }


def _polyline_length(points: np.ndarray) -> float:
    if len(points) < 2:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):  # absurd but finite positions give inf, not a warning
        return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
