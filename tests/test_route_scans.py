"""Route node scans: a LiDAR frame stored as a compact image decodes to a frame that
projects back onto the same pixels (rows are by elevation, the Helios's rings are not)."""

from __future__ import annotations

import numpy as np

from ltr2_core.frames import LidarFrame
from ltr2_gtsam.route_db import CompactScan
from ltr2_ros.teach import compact_scan, default_projector, scan_to_frame


def _helios_like_frame(rng: np.random.Generator) -> LidarFrame:
    P = default_projector()
    ring_elev = P.row_elevation[P.ring_to_row]  # elevation of each ring, ring order
    rings = np.repeat(np.arange(P.rows), 400)
    az = rng.uniform(-np.pi, np.pi, rings.size)
    el = ring_elev[rings] + rng.normal(0, 0.0005, rings.size)
    r = rng.uniform(3, 40, rings.size)
    pts = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    return LidarFrame(stamp=1.0, points=pts, intensity=rng.uniform(0, 255, rings.size), ring=rings, num_rings=P.rows)


def test_the_helios_rings_are_not_in_elevation_order():
    P = default_projector()
    assert not np.array_equal(P.row_to_ring, np.arange(P.rows)), "the test below would not catch a row/ring mix-up"


def test_compact_scan_round_trip_keeps_rows_and_points():
    rng = np.random.default_rng(0)
    P = default_projector()
    frame = _helios_like_frame(rng)
    scan = CompactScan.decode(compact_scan(frame, P).encode())
    back = scan_to_frame(scan, frame.stamp)
    idx_a, _ = P.index_image(frame.points, frame.ring)
    idx_b, pix_b = P.index_image(back.points, back.ring)
    rows_b = pix_b[:, 0]
    stored_rows, _ = np.nonzero(scan.valid)
    np.testing.assert_array_equal(rows_b, stored_rows)  # every point lands on its own row
    # columns: only points within 4 mm of a column boundary may move to the neighbour
    same = (idx_a >= 0) & (idx_b >= 0)
    assert same.sum() >= 0.95 * (idx_a >= 0).sum()
    d = np.linalg.norm(frame.points[idx_a[same]] - back.points[idx_b[same]], axis=1)
    assert np.median(d) < 0.004 and np.mean(d < 0.01) > 0.95
