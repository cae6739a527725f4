"""The point-to-plane steps on the CMR network's pose (``ltr2_cmr.cmr.plane``): a known planar
transform recovered, a degenerate direction held by the prior, and the steps through the
network's own image neighbours and the registration interface."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ltr2_cmr.cmr.plane import plane_refine
from ltr2_cmr.registration.base import CmrPlaneConfig

OFF = (0.12, -0.08, math.radians(1.2))  # the correction to find: tx, ty (m), yaw (rad)


def _scene(front_wall: bool, rng: np.random.Generator) -> np.ndarray:
    """Dense points (N, 3) of a street: walls at y = +-4 m, the ground at z = -1 m, two
    pillars and (optionally) a wall across the street at x = 20 m."""
    xs = np.arange(-5.0, 25.0, 0.1)
    zs = np.arange(-1.0, 3.0, 0.1)
    X, Z = np.meshgrid(xs, zs)
    parts = [np.column_stack([X.ravel(), np.full(X.size, s * 4.0), Z.ravel()]) for s in (-1, 1)]
    gx, gy = np.meshgrid(xs, np.arange(-4.0, 4.0, 0.2))
    parts.append(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.0)]))
    for cx, cy in ((8.0, 2.0), (14.0, -2.5)):  # pillars: vertical cylinders of radius 0.3 m
        a, z = np.meshgrid(np.linspace(0, 2 * np.pi, 40, endpoint=False), zs)
        parts.append(np.column_stack([cx + 0.3 * np.cos(a.ravel()), cy + 0.3 * np.sin(a.ravel()), z.ravel()]))
    if front_wall:
        Y, Z2 = np.meshgrid(np.arange(-4.0, 4.0, 0.1), zs)
        parts.append(np.column_stack([np.full(Y.size, 20.0), Y.ravel(), Z2.ravel()]))
    pts = np.concatenate(parts)
    return pts + rng.normal(0.0, 0.003, pts.shape)


def _setup(front_wall: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    scene = _scene(front_wall, rng)
    # radar points: scene points ahead, seen from the pose the correction OFF maps them back to
    ahead = scene[(scene[:, 0] > 2.0) & (scene[:, 0] < 22.0)]
    pick = ahead[rng.choice(len(ahead), 300, replace=False)]
    tx, ty, yaw = OFF
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    radar = (pick - np.array([tx, ty, 0.0])) @ R  # R @ radar + t = pick
    lidar = torch.from_numpy(scene).float()

    def neighbours(p: torch.Tensor):
        d = torch.cdist(p[0], lidar)
        _, idx = torch.topk(d, 8, dim=-1, largest=False)
        return lidar[idx][None], torch.ones(1, p.shape[1], 8, dtype=torch.bool)

    pts0 = torch.from_numpy(radar).float()[None]
    return pts0, neighbours


def _xy_yaw(R: torch.Tensor, t: torch.Tensor) -> tuple[float, float, float]:
    return float(t[0, 0]), float(t[0, 1]), math.atan2(float(R[0, 1, 0]), float(R[0, 0, 0]))


@pytest.mark.parametrize("refit", [True, False])
def test_plane_steps_recover_a_known_planar_transform(refit):
    """With new neighbours every step to 5 mm; with the first step's planes throughout (the
    faster option) to 3 cm: a point whose first neighbours lay on another surface keeps them."""
    pts0, neighbours = _setup(front_wall=True)
    valid = torch.ones(1, pts0.shape[1], dtype=torch.bool)
    weights = torch.full((1, pts0.shape[1]), 1.0 / pts0.shape[1])
    weak_prior = CmrPlaneConfig(iterations=6, prior_sigma_t_m=10.0, prior_sigma_yaw_deg=45.0, huber_m=0.5,
                                     refit_planes=refit)
    R, t, used = plane_refine(pts0, valid, weights, torch.eye(3)[None], torch.zeros(1, 3), neighbours, weak_prior)
    tx, ty, yaw = _xy_yaw(R, t)
    tol_m, tol_deg = (0.005, 0.05) if refit else (0.03, 0.2)
    assert tx == pytest.approx(OFF[0], abs=tol_m) and ty == pytest.approx(OFF[1], abs=tol_m)
    assert math.degrees(yaw) == pytest.approx(math.degrees(OFF[2]), abs=tol_deg)
    assert int(used[0]) > 250  # walls, ground, pillars: nearly every point lies on a plane
    R2 = R[0].double().numpy()
    np.testing.assert_allclose(R2 @ R2.T, np.eye(3), atol=1e-5)


def test_the_prior_holds_a_direction_no_surface_constrains():
    """Without the wall across the street only the two thin pillars constrain the forward
    direction; with them out of the weights too (zero weight), the forward step is held at the
    start by the prior while the sideways offset and the yaw are found from the walls."""
    pts0, neighbours = _setup(front_wall=False, seed=1)
    valid = torch.ones(1, pts0.shape[1], dtype=torch.bool)
    nb, _ = neighbours(pts0)
    on_pillar = ((nb[0, :, :, :2] - torch.tensor([8.0, 2.0])).norm(dim=-1).min(-1).values < 0.6) | (
        (nb[0, :, :, :2] - torch.tensor([14.0, -2.5])).norm(dim=-1).min(-1).values < 0.6)
    weights = (~on_pillar).float()[None]
    cfg = CmrPlaneConfig(iterations=5, huber_m=0.5)
    R, t, _ = plane_refine(pts0, valid, weights, torch.eye(3)[None], torch.zeros(1, 3), neighbours, cfg)
    tx, ty, yaw = _xy_yaw(R, t)
    assert abs(tx) < 0.03  # held near the start (the true forward correction is 0.12 m)
    assert ty == pytest.approx(OFF[1], abs=0.01)
    assert math.degrees(yaw) == pytest.approx(math.degrees(OFF[2]), abs=0.1)


def test_no_planar_points_leave_the_pose_unchanged():
    pts0, neighbours = _setup(front_wall=True)
    valid = torch.zeros(1, pts0.shape[1], dtype=torch.bool)  # every point invalid
    R0, t0 = torch.eye(3)[None], torch.tensor([[0.3, -0.2, 0.05]])
    R, t, used = plane_refine(pts0, valid, torch.ones(1, pts0.shape[1]), R0, t0, neighbours,
                             CmrPlaneConfig(iterations=3))
    assert int(used[0]) == 0 and torch.equal(R, R0) and torch.equal(t, t0)


def test_plane_steps_through_the_networks_image_neighbours_and_the_registration(tmp_path, campus_sim_frames):
    """The image path: a simulated LiDAR sweep through an (untrained) network's
    ``encode_lidar``, radar points that are that sweep's points seen from a known pose, and
    the steps from 0.15 m / 1 deg off it with the image kNN find it again. Through the
    registration interface the steps are on with ``registration.cmr_plane.iterations`` > 0
    and change the network's pose; at 0 they are off."""
    from ltr2_cmr.cmr.checkpoint import config_hash
    from ltr2_cmr.cmr.config import load_cmr_config
    from ltr2_cmr.cmr.data import load_data_preprocess_config
    from ltr2_cmr.cmr.model import build_model
    from ltr2_cmr.cmr.train import TrainConfig
    from ltr2_cmr.preprocess import CylindricalProjector
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_core.frames import RadarFrame
    from ltr2_core.se3 import from_xyz_yaw

    lidar, _, T_nom = campus_sim_frames
    name, model_cfg, train = load_cmr_config("config/cmr/small_v4.yaml")
    torch.manual_seed(0)
    model = build_model(model_cfg).eval()
    pre = load_data_preprocess_config(TrainConfig(**train).data)
    proj = CylindricalProjector.from_config(pre)
    p = proj.project(lidar.points, np.zeros(len(lidar.points)), lidar.ring)
    batch = {"lidar_geometry": torch.from_numpy(np.nan_to_num(p.geometry).transpose(2, 0, 1)[None].copy()).float(),
             "lidar_intensity": torch.zeros(1, 1, *proj.shape), "lidar_mask": torch.from_numpy(p.mask[None, None])}
    with torch.no_grad():
        feats = model.encode_lidar(batch)
    rng = np.random.default_rng(2)
    ahead = lidar.points[(lidar.points[:, 0] > 3.0) & (np.linalg.norm(lidar.points, axis=1) < 40.0)
                         & (np.abs(np.arctan2(lidar.points[:, 1], lidar.points[:, 0])) < 1.0)]
    pick = torch.from_numpy(ahead[rng.choice(len(ahead), 300, replace=False)]).float()[None]
    # the network "lands" 0.15 m / 1 deg off: the points warped by that error
    E = torch.from_numpy(from_xyz_yaw(0.15, -0.1, 0.0, math.radians(1.0))).float()
    valid = torch.ones(1, 300, dtype=torch.bool)
    cfg = CmrPlaneConfig(iterations=4, prior_sigma_t_m=1.0, prior_sigma_yaw_deg=10.0, huber_m=0.2)
    R, t, used = plane_refine(pick, valid, torch.full((1, 300), 1 / 300), E[None, :3, :3], E[None, :3, 3],
                              model.plane_neighbours(feats, valid, cfg), cfg)
    assert int(used[0]) > 100
    residual = torch.cat([R[0], t[0, :, None]], 1)  # should be back at the identity
    assert float(residual[:2, 3].norm()) < 0.03
    assert abs(math.degrees(math.atan2(float(R[0, 1, 0]), float(R[0, 0, 0])))) < 0.2

    # through the registration interface (the untrained network's pose, then the steps)
    path = tmp_path / "v4_untrained.pt"
    torch.save({"model": model.state_dict(), "config": {"name": name, "model": model_cfg.model_dump(mode="json"),
                "train": train}, "config_hash": config_hash(model_cfg), "epoch": 0, "history": [{}]}, path)
    radar = RadarFrame(lidar.stamp, ahead[:300], np.zeros(300), np.full(300, 20.0))
    prior = T_nom @ from_xyz_yaw(0.1, 0.05, 0.0, math.radians(1.0))
    plain = build_registration("cmr", load_registration_config(overrides={"cmr_plane.iterations": 0}), str(path))
    stepped = build_registration("cmr", load_registration_config(overrides={"cmr_plane.iterations": 3}), str(path))
    assert plain.plane is None and stepped.plane is not None and stepped.plane.iterations == 3
    a = plain.register(plain.prepare_target(lidar), radar, prior)
    b = stepped.register(stepped.prepare_target(lidar), radar, prior)
    assert np.all(np.isfinite(b.T_l_r)) and not np.allclose(a.T_l_r, b.T_l_r)
