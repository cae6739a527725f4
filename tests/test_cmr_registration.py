"""The CMR network behind the registration interface: cached LiDAR side, finite results, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ltr2_cmr.cmr.checkpoint import config_hash, load_checkpoint
from ltr2_cmr.cmr.config import CMRModelConfig, load_cmr_config
from ltr2_cmr.cmr.export import slim_checkpoint
from ltr2_cmr.cmr.model import build_model
from ltr2_cmr.registration import ALL_METHODS, build_registration
from ltr2_core.frames import LidarFrame, RadarFrame
from ltr2_core.se3 import from_xyz_yaw

SMALL = Path(__file__).resolve().parents[1] / "config" / "cmr" / "small.yaml"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained small network saved as a training checkpoint would be."""
    torch.manual_seed(0)
    name, model_cfg, train = load_cmr_config(SMALL)
    model = build_model(model_cfg)
    path = tmp_path_factory.mktemp("ck") / "full.pt"
    torch.save({"model": model.state_dict(), "optimizer": {}, "config": {"name": name,
                "model": model_cfg.model_dump(mode="json"), "train": train},
                "config_hash": config_hash(model_cfg), "epoch": 0}, path)
    slim = slim_checkpoint(path, path.with_name("slim.pt"))
    return slim


@pytest.fixture(scope="module")
def frames(campus_sim_frames):
    return campus_sim_frames


def test_slim_checkpoint_loads_with_weights_only_and_keeps_the_hash(checkpoint):
    ck = load_checkpoint(checkpoint, expected_model_config=CMRModelConfig(**load_cmr_config(
        SMALL)[1].model_dump()))
    assert "optimizer" not in ck and ck["config"]["name"] == "small"
    assert checkpoint.stat().st_size < 5e6


def test_cmr_method_caches_the_lidar_side_and_returns_finite_poses(checkpoint, frames):
    lidar, radar, T_nominal = frames
    assert {"cmr", "cmr-no-intensity"} <= set(ALL_METHODS)
    reg = build_registration("cmr", checkpoint=str(checkpoint))
    target = reg.prepare_target(lidar)
    assert target.ok and "features" in target.payload
    prior = T_nominal @ from_xyz_yaw(0.2, -0.1, 0.0, np.deg2rad(2.0))
    a = reg.register(target, radar, prior)
    b = reg.register(lidar, radar, prior)
    assert np.all(np.isfinite(a.T_l_r)) and a.time_ms > 0
    np.testing.assert_allclose(a.T_l_r, b.T_l_r, atol=1e-5)  # the cache changes nothing
    R = a.T_l_r[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_cmr_method_never_raises_on_bad_input(checkpoint, frames):
    lidar, radar, T_nominal = frames
    reg = build_registration("cmr", checkpoint=str(checkpoint))
    empty_radar = RadarFrame(0.0, np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    nan_prior = np.full((4, 4), np.nan)
    empty_lidar = LidarFrame(0.0, np.zeros((0, 3)), np.zeros(0))
    for lid, rad, prior, why in [(lidar, empty_radar, T_nominal, "empty radar"),
                                 (lidar, radar, nan_prior, "non-finite"),
                                 (empty_lidar, radar, T_nominal, "empty LiDAR")]:
        res = reg.register(lid, rad, prior)
        assert not res.success and np.all(np.isfinite(res.T_l_r)), why
        assert res.message


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="CMR checkpoint not found"):
        build_registration("cmr", checkpoint=str(tmp_path / "none.pt"))


def test_cmr_gicp_refines_a_nearby_network_pose_and_gates_a_large_move(checkpoint, frames):
    """``cmr-gicp``: GICP from the network's pose recovers a known transform when the network
    lands 0.25 m / 1.5 deg off; a refinement larger than the gate leaves the network's pose."""
    from ltr2_cmr.registration import load_registration_config
    from ltr2_cmr.registration.cmr import CMRRegistration

    lidar, _, T_nom = frames
    T_true = T_nom @ from_xyz_yaw(0.4, -0.2, 0.0, np.radians(2.0))
    rng = np.random.default_rng(5)
    # radar points: LiDAR points 3-60 m ahead, seen from the true radar pose (exact correspondences)
    ahead = lidar.points[(lidar.points[:, 0] > 3.0) & (np.linalg.norm(lidar.points, axis=1) < 60.0)]
    pick = ahead[rng.choice(len(ahead), 300, replace=False)]
    pts_r = (pick - T_true[:3, 3]) @ T_true[:3, :3]
    radar = RadarFrame(lidar.stamp, pts_r, np.zeros(300), np.full(300, 20.0))
    method = build_registration("cmr-gicp", checkpoint=str(checkpoint))
    assert method.name == "cmr-gicp"
    target = method.prepare_target(lidar)
    assert "refine" in target.payload
    T_net = T_true @ from_xyz_yaw(0.25, -0.1, 0.0, np.radians(1.5))
    T = method._refine(target, pts_r, radar, np.arange(300), T_net)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.03
    assert abs(np.degrees(np.arctan2(T[1, 0], T[0, 0]) - np.arctan2(T_true[1, 0], T_true[0, 0]))) < 0.3
    tight = load_registration_config(overrides={"cmr_refine.max_correction_m": 0.05})
    gated = CMRRegistration(tight, checkpoint=checkpoint, refine=True)
    T = gated._refine(gated.prepare_target(lidar), pts_r, radar, np.arange(300), T_net)
    assert np.array_equal(T, T_net)
    res = method.register(target, radar, T_nom)  # end to end through the untrained network
    assert np.all(np.isfinite(res.T_l_r))


def test_teach_moves_a_node_whose_scan_has_nothing_in_the_radars_view(checkpoint, frames):
    """The route build's node check with the CMR itself: a scan with LiDAR points only behind
    the robot gives no CMR target (the radar looks forward), so its node moves to the
    nearest frame that does."""
    from ltr2_ros.teach import check_node_targets

    lidar, _, _ = frames
    behind = lidar.points[:, 0] < -2.0
    assert behind.sum() > 500 and (~behind).sum() > 500
    only_behind = LidarFrame(lidar.stamp, lidar.points[behind], lidar.intensity[behind],
                             ring=lidar.ring[behind], num_rings=lidar.num_rings)
    method = build_registration("cmr", checkpoint=checkpoint)
    assert not method.prepare_target(only_behind).ok
    assert method.prepare_target(lidar).ok
    # a few dozen points in view where a scan has thousands is no target either
    from ltr2_cmr.preprocess import fov_mask

    in_view = fov_mask(lidar.points, method.T_crop, method.pre)
    assert in_view.sum() > 1000
    few = behind | in_view & (np.cumsum(in_view) <= 40)
    sparse = LidarFrame(lidar.stamp, lidar.points[few], lidar.intensity[few], ring=lidar.ring[few],
                        num_rings=lidar.num_rings)
    target = method.prepare_target(sparse)
    assert not target.ok and "(< min_target_pixels_in_view 500)" in target.error
    scans = {i: (only_behind if i in (5, 6) else lidar) for i in range(12)}
    nodes, records = check_node_targets([0, 5, 11], scans.__getitem__, method, 3, 12)
    assert nodes == [0, 4, 11]
    assert records == [{"frame": 5, "reason": "no LiDAR points inside the radar's widened field of view",
                        "moved_to": 4, "action": "moved"}]
