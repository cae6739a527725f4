"""Route database: compact scans, write/read round trip, interrupted teaches and refused files."""

from __future__ import annotations

import hashlib
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ltr2_core.atomic import partial_path
from ltr2_core.se3 import from_xyz_rpy, invert, quaternion_xyzw
from ltr2_gtsam import route_db
from ltr2_gtsam.route_db import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    XYZ_SCALE_M,
    CompactScan,
    Route,
    RouteError,
    RouteWriter,
)

ROWS, COLS = 32, 675
RADIUS_M = 40.0
N_NODES = 50
N_ODOM = 2000


def _realistic_scan(seed: int = 0, rows: int = ROWS, cols: int = COLS) -> CompactScan:
    """A 32-ring scan of walls at smoothly varying distance plus a ground plane, 1 cm range noise, ~60 % valid."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(-22.5, 22.5, rows))[:, None]
    az = np.linspace(-np.pi, np.pi, cols, endpoint=False)[None, :]
    phase = rng.uniform(0, 2 * np.pi)
    wall = 12 + 8 * np.sin(3 * az + phase) + 5 * np.cos(7 * az + 1.0) + 3 * np.sin(13 * az)
    wall = np.broadcast_to(np.clip(wall * (1 + 0.8 * np.sin(0.5 * az) ** 2), 2, 60), (rows, cols))
    ground = np.where(elev < 0, 1.8 / np.maximum(np.sin(-elev), 1e-3), np.inf)
    r = np.clip(np.minimum(wall, ground), 2, 60) + rng.normal(0, 0.01, (rows, cols))
    valid = ~((elev > np.deg2rad(8)) & (wall > 14)) & (rng.random((rows, cols)) > 0.25)  # sky, dropouts
    xyz = np.stack([r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev)], axis=-1)
    intensity = np.clip(rng.normal(40, 15, (rows, cols)) + 30 * (elev < 0), 0, 255)
    rr, cc = np.nonzero(valid)
    return CompactScan.from_pixels((rows, cols), rr, cc, xyz[rr, cc], intensity[rr, cc])


def _circle_pose(theta: float) -> np.ndarray:
    """Pose on a circle of RADIUS_M about the origin, heading along the tangent, gently rolling/pitching."""
    xyz = (RADIUS_M * np.cos(theta), RADIUS_M * np.sin(theta), 0.0)
    return from_xyz_rpy(xyz, (0.02 * np.sin(3 * theta), 0.01 * np.cos(2 * theta), theta + np.pi / 2))


def _chord_length(n: int, arc: float) -> float:
    """Length of the polyline through n equally spaced points on an arc of ``arc`` rad."""
    return (n - 1) * 2 * RADIUS_M * np.sin(arc / (n - 1) / 2)


ARC_RAD = 1.5  # ~60 m of route
THETAS = np.linspace(0.0, ARC_RAD, N_NODES)


def _spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(6, 6)) * 0.01
    return A @ A.T + np.diag([1e-4] * 3 + [1e-2] * 3)


def _write_route(path: Path, finalize: bool = True, scans: bool = True) -> dict:
    """A 50-node route along an arc, 49 edges, 2000 odometry samples; returns what was written."""
    rng = np.random.default_rng(7)
    poses = np.array([_circle_pose(t) for t in THETAS])
    stamps = 100.0 + np.arange(N_NODES) * 0.5
    frames = np.arange(N_NODES) * 5 + 3
    kinds = ["start"] + ["stage1" if i % 2 else "stage2" for i in range(1, N_NODES - 1)] + ["end"]
    node_scans = [_realistic_scan(i, rows=16, cols=128) if scans else None for i in range(N_NODES)]
    covs = [_spd(rng) for _ in range(N_NODES - 1)]
    odom_stamps = 100.0 + np.linspace(0.0, 24.5, N_ODOM)
    odom_poses = np.array([_circle_pose(t) for t in np.linspace(0.0, ARC_RAD, N_ODOM)])
    metadata = {"sensors": {"lidar": "os1-32", "radar": "oculii"}, "extrinsics": {"T_base_lidar": np.eye(4)},
                "selection_method": "cmr-uncertainty", "checkpoint_sha256": "ab" * 32, "source_bag": "teach.bag"}
    with RouteWriter.create(path, metadata, ltr2_version="0.1.0") as w:
        w.add_node(0, int(frames[0]), float(stamps[0]), poses[0], node_scans[0], kinds[0])
        w.add_nodes(list(range(1, N_NODES)), frames[1:].tolist(), stamps[1:].tolist(), poses[1:], node_scans[1:],
                    kinds[1:])
        for i in range(N_NODES - 1):
            w.add_edge(i, i + 1, invert(poses[i]) @ poses[i + 1], covs[i])
        w.set_odometry(odom_stamps, odom_poses)
        w.update_metadata({"odometry_source": "kiss-icp"})
        if finalize:
            w.finalize({"note": "synthetic"})
    return {"poses": poses, "stamps": stamps, "frames": frames, "kinds": kinds, "scans": node_scans, "covs": covs,
            "odom_stamps": odom_stamps, "odom_poses": odom_poses, "metadata": metadata}


def _digest(*paths: Path) -> dict[str, str | None]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else None for p in paths}


def _sidecars(path: Path) -> list[Path]:
    return [path.with_name(path.name + suffix) for suffix in ("-wal", "-shm", "-journal")]


# ----------------------------------------------------------------------------------------------
# CompactScan


def test_compact_scan_round_trip_quantisation_and_pixels():
    rng = np.random.default_rng(1)
    shape = (8, 20)
    n = 120
    rows = rng.integers(0, shape[0], n)
    cols = rng.integers(0, shape[1], n)
    points = rng.uniform(-100, 100, (n, 3))
    intensity = rng.uniform(-20, 300, n)
    points[5] = (140.0, 0.0, 0.0)  # beyond +-131 m: dropped
    points[6] = (0.0, np.nan, 1.0)  # non-finite: dropped
    points[7] = (0.001, -0.001, 0.0)  # quantises to the origin, would read as empty: dropped
    scan = CompactScan.from_pixels(shape, rows, cols, points, intensity)
    assert scan.dropped == 3

    # The expected image: first kept point per pixel wins.
    expected = {}
    for i in range(n):
        if i in (5, 6, 7):
            continue
        expected.setdefault((int(rows[i]), int(cols[i])), i)
    assert len(expected) < n - 3  # there were collisions to resolve
    pts, inten, ring = scan.to_points()
    order = sorted(expected)  # row-major order of valid pixels
    assert len(pts) == len(order) == scan.n_points
    src = np.array([expected[k] for k in order])
    assert np.array_equal(ring, [k[0] for k in order])
    assert np.max(np.abs(pts - points[src])) <= XYZ_SCALE_M / 2 + 1e-12
    assert np.array_equal(inten, np.clip(np.rint(intensity[src]), 0, 255))
    valid = np.zeros(shape, bool)
    valid[tuple(np.array(order).T)] = True
    assert np.array_equal(scan.valid, valid)
    assert not scan.xyz[~valid].any() and not scan.intensity[~valid].any()

    decoded = CompactScan.decode(scan.encode())
    assert decoded == scan
    assert decoded.encode() == scan.encode()


def test_compact_scan_extremes_and_empty_encode_exactly():
    empty = CompactScan.empty((4, 5))
    assert empty.to_points()[0].shape == (0, 3)
    assert CompactScan.decode(empty.encode()) == empty
    # Neighbouring pixels at opposite ends of the int16 range: the deltas wrap and must unwrap exactly.
    scan = CompactScan.empty((2, 3))
    scan.xyz[0, 0] = (32767, -32767, 1)
    scan.xyz[0, 1] = (-32767, 32767, -1)
    scan.xyz[1, 2] = (-32768, 0, 32767)
    scan.intensity[0, 0], scan.intensity[1, 2] = 255, 7
    blob = scan.encode()
    assert CompactScan.decode(blob) == scan
    assert CompactScan.decode(blob).encode() == blob
    with pytest.raises(ValueError, match="int16"):
        CompactScan((2, 3), np.zeros((2, 3, 3), np.float32), np.zeros((2, 3), np.uint8))
    with pytest.raises(ValueError, match="outside"):
        CompactScan.from_pixels((2, 3), [2], [0], [[1.0, 0, 0]], [1.0])


def test_damaged_scan_blob_is_refused():
    blob = _realistic_scan(3, rows=16, cols=64).encode()
    header = route_db._SCAN_HEADER.size
    with pytest.raises(RouteError, match="too short"):
        CompactScan.decode(blob[:10])
    with pytest.raises(RouteError, match="damaged"):
        CompactScan.decode(blob[:-5])
    with pytest.raises(RouteError, match="LTR2SCN"):
        CompactScan.decode(b"X" + blob[1:])
    with pytest.raises(RouteError, match="version"):
        CompactScan.decode(blob[:7] + bytes([9]) + blob[8:])
    with pytest.raises(RouteError, match="damaged"):  # rows changed: payload no longer fits the image
        CompactScan.decode(blob[:8] + (17).to_bytes(2, "little") + blob[10:])
    for pos in np.linspace(header + 2, len(blob) - 1, 12).astype(int):  # bit flips across the zlib stream
        flipped = bytearray(blob)
        flipped[pos] ^= 0x10
        with pytest.raises(RouteError):
            CompactScan.decode(bytes(flipped))
    for bad in (blob[:3], blob[:-1], b"LTR2SCN" + bytes(20)):
        with pytest.raises(RouteError) as err:
            CompactScan.decode(bad)
        assert "\n" not in str(err.value)


def test_realistic_scan_encodes_well_under_100_kb():
    scan = _realistic_scan(0)
    frac = scan.n_points / (ROWS * COLS)
    assert 0.55 < frac < 0.65
    ranges = np.linalg.norm(scan.to_points()[0], axis=1)
    assert ranges.min() > 1.9 and ranges.max() < 60.5
    size = len(scan.encode())
    print(f"\nrealistic {ROWS}x{COLS} scan, {frac:.0%} valid: {size} bytes encoded "
          f"({ROWS * COLS * 7} raw)")
    assert size < 100_000
    assert CompactScan.decode(scan.encode()) == scan


# ----------------------------------------------------------------------------------------------
# Round trip


def test_route_round_trip(tmp_path):
    path = tmp_path / "route.ltr2"
    wrote = _write_route(path)
    with Route.open(path, require_complete=True) as route:
        assert route.complete
        assert np.array_equal(route.node_ids, np.arange(N_NODES))
        assert np.array_equal(route.poses, wrote["poses"])  # exact: float64 blobs
        assert np.array_equal(route.stamps, wrote["stamps"])
        assert np.array_equal(route.frame_indices, wrote["frames"])
        assert route.kinds == wrote["kinds"]
        assert route.scan_points == [s.n_points for s in wrote["scans"]]
        for i in (0, 17, N_NODES - 1):
            assert route.scan(i) == wrote["scans"][i]
        assert np.array_equal(route.pose(17), wrote["poses"][17])
        with pytest.raises(KeyError):
            route.scan(N_NODES)

        edges = route.edges
        assert [(s, d) for s, d, _, _ in edges] == [(i, i + 1) for i in range(N_NODES - 1)]
        for (_, _, T, C), i in zip(edges, range(N_NODES - 1), strict=True):
            assert np.array_equal(T, invert(wrote["poses"][i]) @ wrote["poses"][i + 1])
            assert np.array_equal(C, wrote["covs"][i])

        stamps, poses = route.odometry()
        assert np.array_equal(stamps, wrote["odom_stamps"])
        assert poses.shape == (N_ODOM, 4, 4)
        assert np.max(np.abs(poses - wrote["odom_poses"])) < 1e-12

        meta = route.metadata
        assert meta["sensors"] == wrote["metadata"]["sensors"]
        assert meta["extrinsics"]["T_base_lidar"] == np.eye(4).tolist()
        assert meta["odometry_source"] == "kiss-icp"
        assert meta["summary"] == {"note": "synthetic"}
        assert meta["ltr2_version"] == "0.1.0"
        assert meta["schema_version"] == SCHEMA_VERSION and meta["complete"] is True

        node_len = _chord_length(N_NODES, ARC_RAD)
        odom_len = _chord_length(N_ODOM, ARC_RAD)
        assert route.length_m == pytest.approx(node_len, abs=1e-9)
        assert route.odometry_length_m == pytest.approx(odom_len, abs=1e-9)
        assert route.scan_bytes == sum(len(s.encode()) for s in wrote["scans"])
        info = route.info()
        assert info["nodes"] == N_NODES and info["edges"] == N_NODES - 1 and info["odometry_samples"] == N_ODOM
        assert info["length_m"] == pytest.approx(node_len, abs=1e-3)
        assert info["odometry_length_m"] == pytest.approx(odom_len, abs=1e-3)
        assert info["storage_mb"] == pytest.approx(path.stat().st_size / 1e6, abs=1e-3)
        assert 0 < info["scan_mb"] < info["storage_mb"]
        assert info["mb_per_km"] == pytest.approx(info["storage_mb"] / (node_len / 1000), rel=1e-3)
        assert info["selection"] == "cmr-uncertainty"
        assert info["complete"] is True and info["schema_version"] == SCHEMA_VERSION
        assert info["created_utc"] == meta["created_utc"]
        assert {"sensors", "source_bag", "checkpoint_sha256"} <= set(info["metadata_keys"])

    # The stored odometry really is x y z qx qy qz qw (ROS order, as ltr2_core.se3 writes it).
    with sqlite3.connect(path) as conn:
        blob = conn.execute("SELECT pose FROM odometry WHERE idx = 1234").fetchone()[0]
        assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    raw = np.frombuffer(blob, "<f8")
    assert np.allclose(raw[:3], wrote["odom_poses"][1234][:3, 3], atol=1e-12)
    q = quaternion_xyzw(wrote["odom_poses"][1234])
    assert np.allclose(raw[3:] * np.sign(raw[6]), q * np.sign(q[3]), atol=1e-12)


def test_finalized_route_opens_without_touching_the_file(tmp_path):
    path = tmp_path / "route.ltr2"
    _write_route(path, scans=False)
    assert not any(p.exists() for p in _sidecars(path))  # WAL folded into the file
    before = _digest(path)
    with Route.open(path) as route:
        assert route.complete and route.scan(3) is None and route.scan_bytes == 0
    assert _digest(path) == before
    assert not any(p.exists() for p in _sidecars(path))


def test_odometry_quaternions_round_trip_near_half_turns(tmp_path):
    """Every branch of the matrix-to-quaternion conversion (w, x, y or z largest) is exact to 1e-12."""
    rng = np.random.default_rng(5)
    rpys = [(np.pi, 0, 0), (0, np.pi, 0), (0, 0, np.pi), (np.pi - 1e-9, 0.3, 0), (0, 0, 0), (0.1, -0.2, 3.1)]
    rpys += [tuple(r) for r in rng.uniform(-np.pi, np.pi, (200, 3))]
    poses = np.array([from_xyz_rpy(rng.normal(size=3) * 100, rpy) for rpy in rpys])
    stamps = np.arange(len(poses)) * 0.1
    path = tmp_path / "q.ltr2"
    with RouteWriter.create(path, {}) as w:
        w.set_odometry(stamps, poses)
        w.finalize()
    with Route.open(path) as route:
        _, back = route.odometry()
    assert np.max(np.abs(back - poses)) < 1e-12


def test_large_odometry_is_quick(tmp_path):
    """100k samples (a 5 km teach) write and read back in well under the time of a teach."""
    import time

    n = 100_000
    theta = np.linspace(0, 20, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = (np.cos(theta), -np.sin(theta),
                                                                      np.sin(theta), np.cos(theta))
    poses[:, :2, 3] = np.stack([np.cos(theta), np.sin(theta)], axis=1) * 200
    path = tmp_path / "big.ltr2"
    start = time.perf_counter()
    with RouteWriter.create(path, {}) as w:
        w.set_odometry(np.arange(n) * 0.05, poses)
        w.finalize()
    with Route.open(path) as route:
        _, back = route.odometry()
    elapsed = time.perf_counter() - start
    assert np.max(np.abs(back - poses)) < 1e-9
    assert elapsed < 10.0, elapsed


# ----------------------------------------------------------------------------------------------
# Interrupted teaches


_KILLED_WRITER = textwrap.dedent("""
    import os, sys
    import numpy as np
    from ltr2_gtsam.route_db import CompactScan, RouteWriter

    class DieBeforeCommit:
        # Proxy for the writer's connection: dies with the transaction open (a kill mid-write).
        def __init__(self, conn):
            self.conn, self.armed = conn, False
        def execute(self, sql, *args):
            if self.armed and sql == "COMMIT":
                os._exit(1)
            return self.conn.execute(sql, *args)
        def __getattr__(self, name):
            return getattr(self.conn, name)

    w = RouteWriter.create(sys.argv[1], {"source_bag": "teach.bag"})
    for i in range(7):
        T = np.eye(4)
        T[0, 3] = 2.0 * i
        scan = CompactScan.empty((4, 8))
        scan.xyz[1, i] = (1000 + i, 0, 0)
        w.add_node(i, 10 * i, 0.5 * i, T, scan, "stage1")
        if i:
            w.add_edge(i - 1, i, np.eye(4), np.eye(6))
    w._conn = DieBeforeCommit(w._conn)
    w._conn.armed = True
    w.add_nodes([7, 8, 9], [70, 80, 90], [3.5, 4.0, 4.5], [np.eye(4)] * 3)
    os._exit(2)  # never reached
""")


def test_killed_writer_leaves_an_incomplete_route_with_every_committed_node(tmp_path):
    target = tmp_path / "killed.ltr2"
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(target)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1, proc.stderr
    assert not target.exists()  # never finalized: nothing at the destination
    path = partial_path(target)  # the interrupted route stays at the staging path
    wal = path.with_name(path.name + "-wal")
    assert wal.exists() and wal.stat().st_size > 0  # the committed nodes live in the WAL only
    before = _digest(path, wal)

    with Route.open(path) as route:
        assert route.complete is False
        assert route.metadata["source_bag"] == "teach.bag"
        assert np.array_equal(route.node_ids, np.arange(7))  # the killed batch (7, 8, 9) is absent, not partial
        assert np.array_equal(route.poses[:, 0, 3], 2.0 * np.arange(7))
        assert [(s, d) for s, d, _, _ in route.edges] == [(i, i + 1) for i in range(6)]
        assert route.scan(6).xyz[1, 6, 0] == 1006
        assert route.info()["complete"] is False
    assert _digest(path, wal) == before  # inspecting changed neither the file nor its WAL

    with pytest.raises(RouteError, match="incomplete") as err:
        Route.open(path, require_complete=True)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_route_can_be_inspected_while_the_teach_is_written(tmp_path):
    path = tmp_path / "live.ltr2"
    with RouteWriter.create(path, {}) as w:
        assert w.path == partial_path(path) and w.target == path
        w.add_node(0, 0, 0.0, np.eye(4), None, "start")
        with Route.open(w.path) as route:  # the writer holds the WAL: read through it
            assert not route.complete and list(route.node_ids) == [0]
        w.add_node(1, 1, 0.1, np.eye(4), None, "end")
        w.finalize()
        assert w.path == path and not partial_path(path).exists()
        with Route.open(path, require_complete=True) as route:
            assert list(route.node_ids) == [0, 1]
    with Route.open(path, require_complete=True) as route:
        assert route.kinds == ["start", "end"]


def test_closed_without_finalize_is_incomplete(tmp_path):
    target = tmp_path / "aborted.ltr2"
    with pytest.raises(RuntimeError, match="operator"), RouteWriter.create(target, {}) as w:
        w.add_node(0, 0, 0.0, np.eye(4), None, "start")
        w.add_node(1, 1, 0.1, np.eye(4), None, "stage1")
        raise RuntimeError("operator stopped the teach")
    assert not target.exists()
    path = partial_path(target)
    assert not path.with_name(path.name + "-wal").exists()  # clean close: WAL folded in, no sidecars
    with Route.open(path) as route:
        assert not route.complete and len(route.node_ids) == 2
    with pytest.raises(RouteError, match="incomplete"):
        Route.open(path, require_complete=True)
    with pytest.raises(RouteError, match="closed"):
        w.add_node(2, 2, 0.2, np.eye(4))


# ----------------------------------------------------------------------------------------------
# Refusals


def _finalized(tmp_path: Path, name: str = "route.ltr2") -> Path:
    path = tmp_path / name
    with RouteWriter.create(path, {"source_bag": "x.bag"}) as w:
        for i in range(30):
            w.add_node(i, i, float(i), _circle_pose(0.05 * i), _realistic_scan(i, rows=16, cols=96), "stage1")
            if i:
                w.add_edge(i - 1, i, invert(_circle_pose(0.05 * (i - 1))) @ _circle_pose(0.05 * i), np.eye(6))
        w.finalize()
    return path


def _read_everything(path: Path) -> None:
    with Route.open(path) as route:
        route.odometry()
        for node_id in route.node_ids:
            route.scan(int(node_id))
        route.info()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: None, "not found"),
        (lambda p: p.write_text("node,x,y\n0,1,2\n"), "not an SQLite database"),
        (lambda p: p.write_bytes(b""), "empty file"),
        (lambda p: sqlite3.connect(p).execute("CREATE TABLE t (x)").connection.commit(), "not an LTR2 route"),
        (lambda p: p.mkdir(), "not a regular file"),
    ],
    ids=["missing", "text", "zero-length", "other-sqlite", "directory"],
)
def test_foreign_files_are_refused(tmp_path, make, message):
    path = tmp_path / "route.ltr2"
    make(path)
    with pytest.raises(RouteError, match=message) as err:
        Route.open(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_newer_schema_is_refused(tmp_path):
    path = _finalized(tmp_path)
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(RouteError, match=r"route schema v99 is newer than this LTR2 supports \(v2\)"):
        Route.open(path)


def test_missing_table_is_refused(tmp_path):
    path = _finalized(tmp_path)
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE checkpoints")
    conn.commit()
    conn.close()
    with pytest.raises(RouteError, match="missing tables: checkpoints"):
        Route.open(path)


def _page_layout(path: Path) -> tuple[int, int, dict[str, int]]:
    with Route.open(path):  # valid before we damage it
        pass
    conn = sqlite3.connect(f"{path.as_uri()}?mode=ro&immutable=1", uri=True)
    page = conn.execute("PRAGMA page_size").fetchone()[0]
    count = conn.execute("PRAGMA page_count").fetchone()[0]
    roots = dict(conn.execute("SELECT name, rootpage FROM sqlite_master WHERE type = 'table'").fetchall())
    conn.close()
    return page, count, roots


def _overwrite_page(path: Path, page_size: int, page_no: int, seed: int) -> None:
    garbage = np.random.default_rng(seed).integers(0, 256, page_size, dtype=np.uint8).tobytes()
    with path.open("r+b") as f:
        f.seek((page_no - 1) * page_size)
        f.write(garbage)


def test_damaged_table_page_is_caught_on_open(tmp_path):
    path = _finalized(tmp_path)
    page_size, _, roots = _page_layout(path)
    _overwrite_page(path, page_size, roots["edges"], seed=0)
    with pytest.raises(RouteError, match="damaged") as err:
        Route.open(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_garbage_in_the_middle_is_caught(tmp_path):
    """Any whole page of garbage in the middle: open (quick_check) or reading the route says 'damaged'."""
    pristine = _finalized(tmp_path, "pristine.ltr2")
    page_size, page_count, _ = _page_layout(pristine)
    assert page_count > 20
    for k, page_no in enumerate(np.linspace(2, page_count, 6).astype(int)):
        path = tmp_path / f"damaged{k}.ltr2"
        path.write_bytes(pristine.read_bytes())
        _overwrite_page(path, page_size, int(page_no), seed=k)
        with pytest.raises(RouteError, match="damaged"):
            _read_everything(path)


def test_overwrite_rules(tmp_path):
    path = _finalized(tmp_path)
    with pytest.raises(RouteError, match=r"already exists \(--overwrite replaces it\)"):
        RouteWriter.create(path, {})
    with pytest.raises(RouteError, match="is a folder"):
        RouteWriter.create(tmp_path, {}, overwrite=True)
    with RouteWriter.create(path, {"run": 2}, overwrite=True) as w:
        w.finalize()
    with Route.open(path) as route:
        assert route.metadata["run"] == 2 and len(route.node_ids) == 0
    bag = tmp_path / "teach.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(RouteError, match="not an LTR2 route; refusing"):
        RouteWriter.create(bag, {}, overwrite=True)
    assert bag.read_bytes().startswith(b"#ROSBAG")
    with pytest.raises(RouteError, match="does not exist"):
        RouteWriter.create(tmp_path / "nowhere" / "r.ltr2", {})
    with pytest.raises(RouteError, match="set by the route database"):
        RouteWriter.create(tmp_path / "r2.ltr2", {"complete": True})
    with pytest.raises(RouteError, match="'bad'"):  # bad metadata is refused before the old route is deleted
        RouteWriter.create(path, {"bad": {1, 2}}, overwrite=True)
    with Route.open(path, require_complete=True) as route:
        assert route.metadata["run"] == 2


# ----------------------------------------------------------------------------------------------
# Validation, libraries


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        (np.diag([1.1, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.eye(4) + np.triu(np.full((4, 4), 1e-4), 1) * np.array([1, 1, 1, 0])[:, None], "not orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "reflection"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.eye(3), "4x4"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "bottom row"),
    ],
    ids=["scaled", "sheared", "reflection", "nan", "3x3", "bottom-row"],
)
def test_non_rigid_pose_is_refused(tmp_path, pose, message):
    with RouteWriter.create(tmp_path / "r.ltr2", {}) as w:
        with pytest.raises(RouteError, match=f"node 4: .*{message}"):
            w.add_node(4, 0, 0.0, pose)
        assert issubclass(RouteError, ValueError)
        w.add_node(0, 0, 0.0, np.eye(4))
        w.add_node(1, 1, 0.1, np.eye(4))
        with pytest.raises(RouteError, match=f"edge 0->1: .*{message}"):
            w.add_edge(0, 1, pose, np.eye(6))
        odom = np.tile(np.eye(4), (5, 1, 1))
        if pose.shape == (4, 4):
            odom[3] = pose
            with pytest.raises(RouteError, match=f"odometry sample 3: .*{message}"):
                w.set_odometry(np.arange(5.0), odom)
    with Route.open(partial_path(tmp_path / "r.ltr2")) as route:  # closed unfinished: at the staging path
        assert list(route.node_ids) == [0, 1] and route.edges == [] and len(route.odometry()[0]) == 0


def test_other_write_errors(tmp_path):
    path = tmp_path / "r.ltr2"
    with RouteWriter.create(path, {}) as w:
        w.add_node(0, 0, 0.0, np.eye(4))
        with pytest.raises(RouteError, match="refused by the database"):
            w.add_node(0, 1, 0.1, np.eye(4))  # duplicate id
        with pytest.raises(RouteError, match="refused by the database"):
            w.add_edge(0, 5, np.eye(4), np.eye(6))  # no node 5
        with pytest.raises(RouteError, match="symmetric"):
            w.add_edge(0, 0, np.eye(4), np.triu(np.ones((6, 6))))
        with pytest.raises(RouteError, match="back in time"):
            w.set_odometry([0.0, 1.0, 0.5], np.tile(np.eye(4), (3, 1, 1)))
        with pytest.raises(RouteError, match="node 2: stamp"):
            w.add_nodes([1, 2], [1, 2], [0.1, float("inf")], [np.eye(4)] * 2)
        with pytest.raises(RouteError, match="'bad'"):
            w.update_metadata({"bad": object()})
        w.finalize()
        with pytest.raises(RouteError, match="finalized"):
            w.add_node(3, 3, 0.3, np.eye(4))
    with Route.open(path) as route:
        assert list(route.node_ids) == [0]  # the failed batch left nothing behind


def test_samples_and_checkpoints(tmp_path):
    path = _finalized(tmp_path)
    with RouteWriter.append(path) as w:
        assert w.complete
        s1 = w.add_sample("radar_lidar_pair", b"\x00\x01payload", node_id=3, stamp=12.5)
        w.add_sample("hard_negative", b"zz")
        c1 = w.add_checkpoint("models/a.pt", "cfg1", "aa" * 32, "initial", active=True)
        c2 = w.add_checkpoint("models/b.pt", "cfg1", "bb" * 32, "fine-tuned", active=True)
        with pytest.raises(RouteError, match="finalized"):
            w.set_odometry([0.0], np.eye(4)[None])
    with Route.open(path, require_complete=True) as route:
        samples = route.samples()
        assert [s["kind"] for s in samples] == ["radar_lidar_pair", "hard_negative"]
        assert samples[0]["id"] == s1 and samples[0]["data"] == b"\x00\x01payload"
        assert samples[0]["node_id"] == 3 and samples[0]["stamp"] == 12.5
        assert len(route.samples("hard_negative")) == 1
        cps = route.checkpoints()
        assert [(c["id"], c["active"]) for c in cps] == [(c1, False), (c2, True)]
        assert cps[1]["sha256"] == "bb" * 32


def test_changed_bytes_inside_rows_are_caught_by_the_digests(tmp_path):
    """quick_check sees structure only; a changed pose, edge or odometry value must still read as damaged."""
    pristine = _finalized(tmp_path, "pristine.ltr2")
    with RouteWriter.append(pristine) as w:
        assert w.complete
    tampering = {
        "nodes": "UPDATE nodes SET pose = ? WHERE id = 12",
        "edges": "UPDATE edges SET transform = ? WHERE src = 3",
        "meta": "UPDATE meta SET value = '\"y.bag\"' WHERE key = 'source_bag' AND ? IS NOT NULL",
    }
    shifted = np.eye(4)
    shifted[0, 3] = 12.001
    for table, sql in tampering.items():
        path = tmp_path / f"{table}.ltr2"
        path.write_bytes(pristine.read_bytes())
        conn = sqlite3.connect(path)
        conn.execute(sql, (shifted.tobytes(),))
        conn.commit()
        conn.close()
        with pytest.raises(RouteError, match=f"damaged \\(the {table} table does not match its checksum\\)"):
            Route.open(path)

    path = tmp_path / "odometry.ltr2"
    with RouteWriter.create(path, {}) as w:
        w.set_odometry(np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)))
        w.finalize()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE odometry SET stamp = 1.5 WHERE idx = 1")
    conn.commit()
    conn.close()
    with Route.open(path) as route, pytest.raises(RouteError, match="odometry table does not match"):
        route.odometry()
