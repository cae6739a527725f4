"""Roll, pitch and z of a planar odometry from LiDAR key-frame registrations (ltr2_cmr.lidar_attitude).

Analytic cases: a ramp whose true base poses are known, a planar odometry made from them the
way a 2-D wheel odometry integrates (body-frame forward motion and yaw, nothing else), and
registrations that are the true relative poses (or GICP on a synthetic tilted scene).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ltr2_cmr.lidar_attitude import (
    LidarAttitudeConfig,
    fuse_lidar_attitude,
    is_planar,
    keyframe_indices,
    propagate_corrections,
    register_pair,
)
from ltr2_core.se3 import from_xyz_rpy, invert


def ramp_truth(n: int = 400, step_m: float = 0.1) -> np.ndarray:
    """Base poses along a path that curves gently while its pitch and roll follow waves of
    up to 12 and 6 degrees (a ramp crest every ~15 m), built by integrating body-frame steps."""
    T = [np.eye(4)]
    s = np.arange(n) * step_m
    pitch = np.radians(12.0) * np.sin(2 * np.pi * s / 15.0)
    roll = np.radians(6.0) * np.sin(2 * np.pi * s / 11.0)
    yaw = 0.01 * s
    for k in range(1, n):
        R = Rotation.from_euler("ZYX", [yaw[k], pitch[k], roll[k]]).as_matrix()
        p = T[-1][:3, 3] + T[-1][:3, :3] @ np.array([step_m, 0.0, 0.0])
        Tk = np.eye(4)
        Tk[:3, :3], Tk[:3, 3] = R, p
        T.append(Tk)
    return np.stack(T)


def planar_odometry(truth: np.ndarray) -> np.ndarray:
    """What a 2-D wheel odometry reports over ``truth``: each step's forward distance and yaw
    change integrated in the plane (z = 0, no roll or pitch)."""
    out = [np.eye(4)]
    x = y = th = 0.0
    for a, b in zip(truth[:-1], truth[1:], strict=True):
        E = invert(a) @ b
        d = float(np.linalg.norm(E[:3, 3]))
        th += float(np.arctan2(b[1, 0], b[0, 0]) - np.arctan2(a[1, 0], a[0, 0]))
        x, y = x + d * np.cos(th), y + d * np.sin(th)
        out.append(from_xyz_rpy([x, y, 0.0], [0.0, 0.0, th]))
    return np.stack(out)


def tilt_errors_deg(T: np.ndarray, truth: np.ndarray, lag: int) -> np.ndarray:
    """Roll/pitch error (max of the two, deg) of the relative poses ``lag`` frames apart."""
    out = []
    for a in range(0, len(T) - lag, 3):
        E = invert(invert(truth[a]) @ truth[a + lag]) @ (invert(T[a]) @ T[a + lag])
        out.append(np.abs(Rotation.from_matrix(E[:3, :3]).as_euler("ZYX", degrees=True)[1:]).max())
    return np.asarray(out)


def test_planarity_and_keyframes():
    truth = ramp_truth()
    odo = planar_odometry(truth)
    assert is_planar(odo) and not is_planar(truth)
    keys = keyframe_indices(odo, 1.0, 10.0)
    assert keys[0] == 0 and keys[-1] == len(odo) - 1
    assert np.all(np.diff(keys[:-1]) == 10)  # 0.1 m steps, the gentle turn never reaches 10 deg
    standstill = np.repeat(odo[:1], 50, axis=0)
    assert list(keyframe_indices(standstill, 1.0, 10.0)) == [0, 49]
    turn = np.stack([from_xyz_rpy([0, 0, 0], [0, 0, np.radians(a)]) for a in range(0, 40, 2)])
    assert list(keyframe_indices(turn, 1.0, 10.0)) == [0, 5, 10, 15, 19]
    assert len(keyframe_indices(np.zeros((0, 4, 4)), 1.0, 10.0)) == 0


def test_propagation_puts_key_frames_on_their_new_poses_and_is_continuous():
    truth = ramp_truth(200)
    odo = planar_odometry(truth)
    keys = keyframe_indices(odo, 1.0, 10.0)
    assert np.allclose(propagate_corrections(odo, keys, odo[keys]), odo)  # no correction, no change
    new = propagate_corrections(odo, keys, truth[keys])
    assert np.allclose(new[keys], truth[keys], atol=1e-9)
    steps = np.linalg.norm(np.diff(new[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.12  # 0.1 m steps stay steps: no jump at a key frame
    # the truth between key frames is recovered to within the interpolation of a 1 m interval
    assert np.abs(new[:, :3, 3] - truth[:, :3, 3]).max() < 0.02


def test_fusion_recovers_the_terrain_attitude_from_exact_registrations():
    truth = ramp_truth()
    odo = planar_odometry(truth)
    keys = keyframe_indices(odo, 1.0, 10.0)
    rng = np.random.default_rng(0)
    regs = []
    for a, b in zip(keys[:-1], keys[1:], strict=True):
        E = invert(truth[a]) @ truth[b]
        noise = from_xyz_rpy(rng.normal(0, [0.05, 0.05, 0.005]), rng.normal(0, np.radians([0.1, 0.1, 0.5])))
        regs.append((E @ noise, 0.9, 0.05))
    cfg = LidarAttitudeConfig()
    before = tilt_errors_deg(odo, truth, 20)
    fused, report = fuse_lidar_attitude(odo, keys, regs, cfg, planar=True)
    after = tilt_errors_deg(fused, truth, 20)
    assert np.median(before) > 3.0  # the planar odometry is off by the terrain
    assert np.median(after) < 0.3 and after.max() < 1.0
    assert report["status"] == "applied" and report["registrations_used"] == len(regs)
    dz_true = truth[:, 2, 3].max() - truth[:, 2, 3].min()
    # 40 noisy edges of 0.1 deg pitch each: a random walk of ~0.6 deg over 40 m, ~0.2 m of height
    assert report["height_range_m"] == pytest.approx(dz_true, abs=0.25)
    # x, y and yaw stay the odometry's: the LiDAR factors are loose there
    steps_odo = np.linalg.norm(np.diff(odo[keys, :3, 3], axis=0), axis=1)
    steps_new = np.linalg.norm(np.diff(fused[keys, :3, 3], axis=0), axis=1)
    assert np.allclose(steps_new, steps_odo, atol=0.02)


def test_fusion_drops_registrations_that_disagree_with_the_odometry():
    truth = ramp_truth(120)
    odo = planar_odometry(truth)
    keys = keyframe_indices(odo, 1.0, 10.0)
    regs = [(invert(truth[a]) @ truth[b], 0.9, 0.05) for a, b in zip(keys[:-1], keys[1:], strict=True)]
    regs[2] = (regs[2][0] @ from_xyz_rpy([1.5, 0.0, 0.0], [0, 0, 0]), 0.9, 0.05)  # slid along the track
    regs[4] = (regs[4][0] @ from_xyz_rpy([0, 0, 0], [0, 0, np.radians(12.0)]), 0.9, 0.05)  # a wrong turn
    regs[6] = (regs[6][0], 0.05, 0.5)  # matched too few points
    regs[8] = None
    fused, report = fuse_lidar_attitude(odo, keys, regs, LidarAttitudeConfig(), planar=True)
    assert report["rejected"] == {"unregistered": 1, "fitness": 1, "deviation": 2}
    assert report["registrations_used"] == len(regs) - 4
    assert np.all(np.isfinite(fused))
    with pytest.raises(ValueError, match="registrations"):
        fuse_lidar_attitude(odo, keys, regs[:-1], LidarAttitudeConfig(), planar=True)


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A synthetic scene in a world frame: ground, two walls and some poles."""
    g = rng.uniform([-30, -30], [30, 30], (20000, 2))
    ground = np.c_[g, 0.02 * rng.standard_normal(len(g))]
    w = rng.uniform([-30, 0], [30, 4], (6000, 2))
    wall1 = np.c_[w[:, 0], np.full(len(w), 8.0), w[:, 1]]
    wall2 = np.c_[np.full(len(w), 20.0), w[:, 0] * 0.5, w[:, 1]]
    poles = []
    for cx, cy in rng.uniform(-25, 25, (15, 2)):
        a, h = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, 5, 300)
        poles.append(np.c_[cx + 0.15 * np.cos(a), cy + 0.15 * np.sin(a), h])
    return np.vstack([ground, wall1, wall2, *poles])


def test_gicp_recovers_a_relative_pitch_the_planar_guess_lacks():
    rng = np.random.default_rng(3)
    world = _scene(rng)
    T_w_a = from_xyz_rpy([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    T_w_b = from_xyz_rpy([1.2, 0.1, 1.15], np.radians([2.0, -7.0, 3.0]))
    def seen_from(T):
        p = (world - T[:3, 3]) @ T[:3, :3]
        return p + 0.01 * rng.standard_normal(p.shape)
    true = invert(T_w_a) @ T_w_b
    guess = from_xyz_rpy([1.2, 0.1, 0.0], [0.0, 0.0, np.radians(3.0)])  # what a planar odometry says
    T, fitness, rmse = register_pair(seen_from(T_w_b), seen_from(T_w_a), guess, LidarAttitudeConfig())
    err = invert(true) @ T
    assert fitness > 0.5 and rmse < 0.3
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(err[:3, :3]).as_rotvec())) < 0.3
    assert abs(err[2, 3]) < 0.03


def test_config_is_checked():
    with pytest.raises(ValueError, match="one value per GICP round"):
        LidarAttitudeConfig(voxel_m=[0.5], max_correspondence_m=[1.0, 0.5])
    with pytest.raises(ValueError, match="three values"):
        LidarAttitudeConfig(lidar_sigma_rot_rad=[0.1, 0.1])
    with pytest.raises(ValueError):
        LidarAttitudeConfig(mode="sometimes")


def test_teach_attitude_puts_a_repeat_pose_on_the_teach_terrain():
    from ltr2_cmr.lidar_attitude import TeachAttitude

    truth = ramp_truth()
    att = TeachAttitude(truth, max_distance_m=3.0)
    k = 150
    yaw_k = np.arctan2(truth[k, 1, 0], truth[k, 0, 0])
    # a predicted pose 0.2 m beside the teach pose, level, 0.3 m too high, yawed 4 deg off
    pred = from_xyz_rpy(truth[k, :3, 3] + [0.0, 0.2, 0.3], [0.0, 0.0, yaw_k + np.radians(4.0)])
    out = att.on_terrain(pred)
    ypr_out = Rotation.from_matrix(out[:3, :3]).as_euler("ZYX")
    ypr_teach = Rotation.from_matrix(truth[k, :3, :3]).as_euler("ZYX")
    assert np.allclose(out[:2, 3], pred[:2, 3])  # x, y kept
    assert ypr_out[0] == pytest.approx(yaw_k + np.radians(4.0))  # yaw kept
    assert np.allclose(ypr_out[1:], ypr_teach[1:], atol=np.radians(0.5))  # the teach's pitch, roll there
    assert out[2, 3] == pytest.approx(truth[k, 2, 3], abs=0.05)
    far = from_xyz_rpy([500.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert np.allclose(att.on_terrain(far), far)  # off the route: unchanged


def test_teach_attitude_picks_the_level_of_a_route_that_passes_over_itself():
    from ltr2_cmr.lidar_attitude import TeachAttitude

    low = np.stack([from_xyz_rpy([x, 0.0, 0.0], [0.0, 0.0, 0.0]) for x in np.arange(0, 10, 0.1)])
    high = np.stack([from_xyz_rpy([x, 0.0, 2.5], [0.0, np.radians(-8.0), 0.0]) for x in np.arange(0, 10, 0.1)])
    att = TeachAttitude(np.concatenate([low, high]))
    on_high = att.on_terrain(from_xyz_rpy([5.0, 0.1, 2.3], [0.0, 0.0, 0.0]))
    on_low = att.on_terrain(from_xyz_rpy([5.0, 0.1, 0.2], [0.0, np.radians(-8.0), 0.0]))
    assert on_high[2, 3] == pytest.approx(2.5) and on_low[2, 3] == pytest.approx(0.0)
    assert np.degrees(np.arcsin(-on_high[2, 0])) == pytest.approx(-8.0, abs=1e-6)
    assert np.allclose(on_low[:3, :3], np.eye(3))
    with pytest.raises(ValueError, match="teach track"):
        TeachAttitude(np.zeros((0, 4, 4)))
