"""The radar-noise Cramér-Rao bound (ltr2_cmr.noise_bound) on scenes whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ltr2_cmr.noise_bound import (
    BoundConfig,
    RadarNoise,
    expected_norm_2d,
    normal_sigmas,
    planar_bound,
    planar_information,
)
from ltr2_core.se3 import from_xyz_yaw

NOISE = RadarNoise(range_m=0.26, azimuth_deg=0.15, elevation_deg=0.3)


def _wall(axis: int, value: float, lo: float, hi: float, step: float = 0.1) -> np.ndarray:
    """A dense grid of LiDAR points on the vertical plane {x_axis = value}, z from -1 to 3 m."""
    s, z = np.meshgrid(np.arange(lo, hi + 1e-9, step), np.arange(-1.0, 3.0 + 1e-9, step))
    pts = np.zeros((s.size, 3))
    pts[:, axis] = value
    pts[:, 1 - axis] = s.ravel()
    pts[:, 2] = z.ravel()
    return pts


def _room(cx: float = 0.0) -> np.ndarray:
    """Walls x = cx ± 8 (y in ±5), y = ±5 (x in cx ± 8)."""
    return np.vstack([_wall(0, cx + 8.0, -5, 5), _wall(0, cx - 8.0, -5, 5), _wall(1, 5.0, cx - 8, cx + 8),
                      _wall(1, -5.0, cx - 8, cx + 8)])


def test_normal_sigma_is_the_noise_projected_on_the_normal():
    # a point at (x, 3, 0) on the wall y = 3: the range noise enters with the ray's share of the
    # normal (3 / rho), the azimuth noise with the rest (x / rho), times the range; elevation none
    x = 6.0
    rho = math.hypot(x, 3.0)
    got = normal_sigmas(np.array([[x, 3.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]), NOISE)[0]
    want = math.sqrt((3.0 / rho * 0.26) ** 2 + (x / rho * rho * math.radians(0.15)) ** 2)
    assert got == pytest.approx(want, rel=1e-9)
    # head-on: the range noise alone; a floor seen straight down: the range noise alone too
    assert normal_sigmas(np.array([[10.0, 0, 0]]), np.array([[1.0, 0, 0]]), NOISE)[0] == pytest.approx(0.26)
    assert normal_sigmas(np.array([[0, 0, -2.0]]), np.array([[0, 0, 1.0]]), NOISE)[0] == pytest.approx(0.26)


def test_expected_norm_matches_sampling():
    rng = np.random.default_rng(1)
    cov = np.array([[0.04, 0.01], [0.01, 0.0025]])
    e = rng.multivariate_normal(np.zeros(2), cov, 200_000)
    assert expected_norm_2d(cov) == pytest.approx(np.linalg.norm(e, axis=1).mean(), rel=0.01)
    # isotropic: Rayleigh mean sigma sqrt(pi / 2)
    assert expected_norm_2d(np.eye(2) * 0.01) == pytest.approx(0.1 * math.sqrt(math.pi / 2), rel=1e-6)
    # all along one axis: |N(0, 1)| has mean sqrt(2 / pi)
    assert expected_norm_2d(np.diag([0.0, 1.0])) == pytest.approx(math.sqrt(2 / math.pi), rel=1e-9)
    assert expected_norm_2d(np.zeros((2, 2))) == 0.0
    assert expected_norm_2d(np.full((2, 2), np.inf)) == math.inf


@pytest.mark.parametrize("radar_xy", [(1.0, 0.5), (25.0, 0.0)])
def test_bound_is_the_covariance_of_the_best_linear_estimator_in_a_room(radar_xy):
    """In a box room, radar points on the walls with the model's noise: the covariance of the
    weighted least-squares pose (one Gauss-Newton step from the truth with the exact planes),
    taken at the radar origin, matches the bound; a ghost 1 m behind a wall is not counted.
    With the room and the radar 25 m from the LiDAR origin, the yaw error's share of the radar
    origin's error is as large as the translation's own."""
    cx = radar_xy[0]
    lidar = _room(cx)
    T = from_xyz_yaw(radar_xy[0], radar_xy[1], 0.0, math.radians(10.0))
    R, t = T[:3, :3], T[:3, 3]
    rng = np.random.default_rng(0)
    # points on the four walls, away from the corners, as the radar sees them
    on = [np.column_stack([np.full(20, cx + 8.0), rng.uniform(-4, 4, 20), rng.uniform(-0.5, 2.5, 20)]),
          np.column_stack([rng.uniform(cx - 7, cx + 7, 25), np.full(25, 5.0), rng.uniform(-0.5, 2.5, 25)]),
          np.column_stack([rng.uniform(cx - 7, cx + 7, 25), np.full(25, -5.0), rng.uniform(-0.5, 2.5, 25)])]
    normals = np.vstack([np.tile([1.0, 0, 0], (20, 1)), np.tile([0, 1.0, 0], (25, 1)), np.tile([0, -1.0, 0], (25, 1))])
    p_l = np.vstack(on)
    q = (p_l - t) @ R  # into the radar frame
    ghost = (np.array([[cx + 9.0, 0.0, 1.0]]) - t) @ R
    cfg = BoundConfig()
    b = planar_bound(lidar, np.vstack([q, ghost]), T, NOISE, cfg)
    assert b.observable and b.points == len(q)  # the ghost has no plane within 3 sigma (none within 1.5 m)

    sig = np.sqrt(normal_sigmas(q, normals @ R, NOISE) ** 2 + cfg.floor_m ** 2)
    F = planar_information(p_l, normals, sig)
    J = np.stack([normals[:, 0], normals[:, 1], normals[:, 1] * p_l[:, 0] - normals[:, 0] * p_l[:, 1]], 1)
    A = np.array([[1.0, 0.0, -t[1]], [0.0, 1.0, t[0]], [0.0, 0.0, 1.0]])
    errs = []
    for _ in range(3000):
        rho = np.linalg.norm(q, axis=1)
        az, el = np.arctan2(q[:, 1], q[:, 0]), np.arcsin(q[:, 2] / rho)
        rho_n = rho + rng.normal(0, NOISE.range_m, len(q))
        az_n = az + rng.normal(0, math.radians(NOISE.azimuth_deg), len(q))
        el_n = el + rng.normal(0, math.radians(NOISE.elevation_deg), len(q))
        qn = np.column_stack([rho_n * np.cos(el_n) * np.cos(az_n), rho_n * np.cos(el_n) * np.sin(az_n),
                              rho_n * np.sin(el_n)])
        pn = qn @ R.T + t
        r = ((pn - p_l) * normals).sum(1) + rng.normal(0, cfg.floor_m, len(q))  # plane offset at the truth: 0
        delta = -np.linalg.solve(F, (J * (r / sig ** 2)[:, None]).sum(0))  # the pose correction the LS makes
        errs.append(A @ delta)
    emp = np.cov(np.asarray(errs).T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(b.covariance)), rtol=0.1)
    e = np.asarray(errs)
    assert b.expected_translation_m == pytest.approx(np.linalg.norm(e[:, :2], axis=1).mean(), rel=0.1)
    assert b.expected_yaw_deg == pytest.approx(np.degrees(np.abs(e[:, 2])).mean(), rel=0.1)


def test_a_corridor_does_not_observe_the_along_track_position():
    """Two long walls: nothing constrains x, so the bound is infinite rather than a number."""
    lidar = np.vstack([_wall(1, 3.0, -30, 30), _wall(1, -3.0, -30, 30)])
    rng = np.random.default_rng(2)
    q = np.column_stack([rng.uniform(3, 20, 40), np.where(rng.random(40) < 0.5, 3.0, -3.0), rng.uniform(0, 2, 40)])
    b = planar_bound(lidar, q, np.eye(4), NOISE)
    assert b.points == 40 and not b.observable
    assert b.expected_translation_m == math.inf and b.expected_yaw_deg == math.inf


def test_a_collinear_ring_gives_no_plane():
    """One LiDAR ring on a wall is a line: its "normal" is arbitrary, so no plane is fitted."""
    ring = np.column_stack([np.full(400, 8.0), np.linspace(-4, 4, 400), np.zeros(400)])
    b = planar_bound(ring, np.array([[8.0, 0.0, 0.0], [8.0, 1.0, 0.0]]), np.eye(4), NOISE)
    assert b.matched == 0 and b.points == 0 and not b.observable


def test_no_points_no_bound():
    assert not planar_bound(_room(), np.zeros((0, 3)), np.eye(4), NOISE).observable
    assert not planar_bound(_room(), np.full((3, 3), np.nan), np.eye(4), NOISE).observable


def test_the_simulator_model_reads_its_resolution():
    n = RadarNoise.from_resolution(0.3, 0.86, 0.5, 1.0)
    assert (n.range_m, n.azimuth_deg, n.elevation_deg) == pytest.approx((0.258, 0.15, 0.3))
