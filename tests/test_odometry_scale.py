"""Doppler scale correction of the teach odometry (ltr2_cmr.odometry.doppler_scale_correction).

Analytic cases: a drive whose odometry is long by a known factor, with the Doppler's
forward speed at the true speed plus noise, must come back at the true length and end
point; a scale that changes along the route is followed window by window; too few
Doppler samples leave the track as it is and say so.
"""

from __future__ import annotations

import numpy as np
import pytest

from ltr2_cmr.odometry import OdometryTrack, TeachOdometryConfig, doppler_scale_correction, odometry_forward_speed
from ltr2_core.se3 import from_xyz_yaw, invert

# LiDAR 0.2 m ahead of the base and 0.5 m up, as on the Scout
T_BASE_LIDAR = from_xyz_yaw(0.2, 0.0, 0.5, 0.0)
LIDAR_HZ, RADAR_HZ = 10.0, 14.0


def true_drive(duration_s: float = 200.0, speed: float = 1.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Base poses of a drive (straight, a left arc, straight) at 10 Hz: (stamps, poses, speeds)."""
    t = np.arange(0.0, duration_s, 1.0 / LIDAR_HZ)
    yaw_rate = np.where((t > 60) & (t < 90), 0.05, 0.0)
    v = np.full_like(t, speed)
    v[t < 2.0] = speed * t[t < 2.0] / 2.0  # start from standstill
    x = y = yaw = 0.0
    poses = []
    for k in range(len(t)):
        poses.append(from_xyz_yaw(x, y, 0.0, yaw))
        if k + 1 < len(t):
            dt = t[k + 1] - t[k]
            x += v[k] * dt * np.cos(yaw)
            y += v[k] * dt * np.sin(yaw)
            yaw += yaw_rate[k] * dt
    return t, np.array(poses), v


def odometry_of(t: np.ndarray, B_true: np.ndarray, scale_of_t) -> OdometryTrack:
    """The odometry a wheel with slip reports: each increment's translation times scale(t)."""
    B = [B_true[0]]
    for k in range(len(t) - 1):
        D = invert(B_true[k]) @ B_true[k + 1]
        D[:3, 3] *= scale_of_t(t[k])
        B.append(B[-1] @ D)
    T = np.array(B) @ T_BASE_LIDAR
    T = np.einsum("ij,njk->nik", invert(T[0]), T)
    return OdometryTrack(t.copy(), T, "topic:/odom")


def doppler_samples(t: np.ndarray, v: np.ndarray, noise: float, rng: np.random.Generator):
    t_r = np.arange(t[0] + 0.03, t[-1], 1.0 / RADAR_HZ)
    v_r = np.interp(t_r, t, v) + rng.normal(0.0, noise, len(t_r))
    return t_r, v_r, np.ones(len(t_r), bool)


def lidar_path_true(B_true: np.ndarray) -> np.ndarray:
    T = B_true @ T_BASE_LIDAR
    return np.einsum("ij,njk->nik", invert(T[0]), T)


def path_length(T: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())


def test_forward_speed_of_a_straight_drive():
    t, B, v = true_drive(30.0)
    track = odometry_of(t, B, lambda _t: 1.0)
    mid, v_seg = odometry_forward_speed(track, T_BASE_LIDAR)
    assert np.allclose(mid, 0.5 * (t[1:] + t[:-1]))
    assert np.allclose(v_seg, v[:-1], atol=1e-9)


def test_a_one_percent_long_odometry_comes_back_to_the_true_length_and_end():
    rng = np.random.default_rng(3)
    t, B, v = true_drive()
    truth = lidar_path_true(B)
    track = odometry_of(t, B, lambda _t: 1.01)  # wheel slip: the odometry is 1 % long
    assert path_length(track.T_route_lidar) == pytest.approx(1.01 * path_length(truth), rel=1e-6)
    t_r, v_r, ok = doppler_samples(t, v, 0.03, rng)
    fixed = doppler_scale_correction(track, T_BASE_LIDAR, t_r, v_r, ok, TeachOdometryConfig())
    rep = fixed.scale_correction
    assert rep["status"] == "applied" and rep["samples"] > 2000
    # 3 sigma of the fit: 0.03 m/s / 1.2 m/s / sqrt(2800 samples) = 5e-4
    assert rep["global_scale"] == pytest.approx(1 / 1.01, abs=1.5e-3)
    # 234 m of drive: 2.3 m too long before, within 0.1 % after
    assert path_length(fixed.T_route_lidar) == pytest.approx(path_length(truth), rel=1e-3)
    end_err_before = np.linalg.norm(track.T_route_lidar[-1, :3, 3] - truth[-1, :3, 3])
    end_err_after = np.linalg.norm(fixed.T_route_lidar[-1, :3, 3] - truth[-1, :3, 3])
    assert end_err_before > 1.5 and end_err_after < 0.25
    # rotations are the odometry's, untouched
    assert np.allclose(fixed.T_route_lidar[:, :3, :3], track.T_route_lidar[:, :3, :3], atol=1e-9)
    assert np.allclose(fixed.T_route_lidar[0], np.eye(4))


def test_a_scale_that_changes_along_the_route_is_followed_by_the_window():
    rng = np.random.default_rng(5)
    t, B, v = true_drive(240.0)
    # slip on a different surface for the second half: 1 % long, then 4 % long
    track = odometry_of(t, B, lambda tt: 1.01 if tt < 120 else 1.04)
    t_r, v_r, ok = doppler_samples(t, v, 0.03, rng)
    fixed = doppler_scale_correction(track, T_BASE_LIDAR, t_r, v_r, ok, TeachOdometryConfig(doppler_scale_window_m=20))
    truth = lidar_path_true(B)
    _, v_fixed = odometry_forward_speed(fixed, T_BASE_LIDAR)
    mid = 0.5 * (t[1:] + t[:-1])
    away = (np.abs(mid - 120) > 20) & (mid > 5)  # away from the change and the start
    assert np.abs(v_fixed[away] / v[:-1][away] - 1.0).max() < 0.006
    assert path_length(fixed.T_route_lidar) == pytest.approx(path_length(truth), rel=2e-3)
    rep = fixed.scale_correction
    # extremes over all windows, the route's ends included (half a window, ~115 samples: sigma 2.3e-3)
    assert rep["scale_min"] == pytest.approx(1 / 1.04, abs=8e-3)
    assert rep["scale_max"] == pytest.approx(1 / 1.01, abs=8e-3)


def test_outlier_doppler_samples_do_not_move_the_scale():
    rng = np.random.default_rng(9)
    t, B, v = true_drive()
    track = odometry_of(t, B, lambda _t: 1.01)
    t_r, v_r, ok = doppler_samples(t, v, 0.03, rng)
    bad = rng.random(len(t_r)) < 0.1
    v_r[bad] = 0.3 * v_r[bad]  # a crowd won the consensus: 70 % too slow
    v_r[rng.random(len(t_r)) < 0.02] = np.nan
    fixed = doppler_scale_correction(track, T_BASE_LIDAR, t_r, v_r, ok, TeachOdometryConfig())
    assert fixed.scale_correction["global_scale"] == pytest.approx(1 / 1.01, abs=1e-3)
    assert fixed.scale_correction["rejected_samples"] > 0.09 * len(t_r)


def test_too_few_doppler_samples_leave_the_track_and_say_so():
    t, B, v = true_drive(60.0)
    track = odometry_of(t, B, lambda _t: 1.01)
    t_r, v_r, ok = doppler_samples(t, v, 0.03, np.random.default_rng(0))
    ok[:] = False
    ok[:20] = True  # the radar fitted only 20 frames
    fixed = doppler_scale_correction(track, T_BASE_LIDAR, t_r, v_r, ok, TeachOdometryConfig())
    assert fixed.scale_correction["status"] == "insufficient" and fixed.scale_correction["samples"] < 100
    assert np.array_equal(fixed.T_route_lidar, track.T_route_lidar)


def test_a_standstill_teach_is_left_alone():
    t = np.arange(0.0, 30.0, 0.1)
    track = OdometryTrack(t, np.tile(np.eye(4), (len(t), 1, 1)), "topic:/odom")
    t_r = np.arange(0.0, 30.0, 1 / RADAR_HZ)
    fixed = doppler_scale_correction(track, T_BASE_LIDAR, t_r, np.zeros(len(t_r)), np.ones(len(t_r), bool))
    assert fixed.scale_correction["status"] == "insufficient"
    assert np.array_equal(fixed.T_route_lidar, track.T_route_lidar)
