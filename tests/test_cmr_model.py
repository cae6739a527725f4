"""CMR network (ltr2_cmr.cmr): geometry helpers, masked Swin attention, model API, loss."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")

from ltr2_cmr.cmr import (  # noqa: E402
    CMRLoss,
    CMRModelConfig,
    build_model,
    compose_pose,
    load_cmr_config,
    matrix_to_quat,
    pose_to_matrix,
    quat_angle,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    weighted_procrustes,
    window_partition,
    window_reverse,
)
from ltr2_cmr.cmr.swin import SwinBlock  # noqa: E402

torch.set_num_threads(1)

H, W = 8, 48


def tiny_cfg(**kw) -> CMRModelConfig:
    base = dict(image_size=(H, W), patch_size=(1, 2), channels=[8, 8, 16], depths=[2, 1, 1], heads=[1, 1, 2],
                n_scales=3, assoc_heads=1, k_neighbours=4, search_window=(3, 3), radar_neighbours=4,
                patch_grid=(2, 2), cross_patch_heads=1, xyz_scale=10.0)
    base.update(kw)
    return CMRModelConfig(**base)


def random_transform(g: torch.Generator, rot_deg: float, trans_m: float) -> torch.Tensor:
    axis = torch.randn(3, generator=g)
    axis = axis / axis.norm()
    ang = math.radians(rot_deg) * (2 * torch.rand(1, generator=g).item() - 1)
    q = torch.cat([torch.tensor([math.cos(ang / 2)]), axis * math.sin(ang / 2)])
    t = trans_m * (2 * torch.rand(3, generator=g) - 1)
    return pose_to_matrix(q[None], t[None])[0]


def synthetic_batch(B: int = 2, M: int = 24, rot_deg: float = 3.0, trans_m: float = 0.3, seed: int = 0,
                    empty_radar: bool = False) -> dict[str, torch.Tensor]:
    """LiDAR-like images (a room of smooth walls), radar = LiDAR pixels moved by T_delta^-1, so
    the network must predict T_delta (radar at the prior -> LiDAR)."""
    g = torch.Generator().manual_seed(seed)
    elev = torch.linspace(math.radians(10), math.radians(-20), H)
    cols = torch.arange(W)
    az = math.pi - (cols + 0.5) * 2 * math.pi / W
    out: dict[str, list[torch.Tensor]] = {k: [] for k in [
        "lidar_geometry", "lidar_intensity", "lidar_mask", "radar_geometry", "radar_intensity", "radar_mask",
        "radar_doppler", "radar_points", "radar_point_values", "radar_point_valid", "T_prior", "T_delta"]}
    for _ in range(B):
        phase = torch.rand(1, generator=g) * 6
        rng = 6.0 + 3.0 * torch.sin(az[None, :] * 3 + phase) + 0.5 * torch.cos(elev[:, None] * 5)
        rng = rng + 0.2 * torch.rand(H, W, generator=g)
        x = rng * torch.cos(elev[:, None]) * torch.cos(az[None, :])
        y = rng * torch.cos(elev[:, None]) * torch.sin(az[None, :])
        z = rng * torch.sin(elev[:, None]).expand(H, W)
        xyz = torch.stack([x, y, z])
        inten = (0.5 + 0.5 * torch.sin(az[None, :] * 7 + elev[:, None] * 9)).expand(H, W)[None]
        mask = (torch.rand(1, H, W, generator=g) > 0.15) & (torch.cos(az) > -0.3)[None, None]
        Td = random_transform(g, rot_deg, trans_m)
        flat = torch.nonzero(mask[0].flatten()).squeeze(1)
        pick = flat[torch.randperm(len(flat), generator=g)[:M]]
        lp = xyz.reshape(3, -1)[:, pick].T  # (M, 3) LiDAR points
        Tinv = torch.linalg.inv(Td)
        rp = lp @ Tinv[:3, :3].T + Tinv[:3, 3]
        vals = inten.reshape(-1)[pick]
        valid = torch.ones(M, dtype=torch.bool)
        if empty_radar:
            valid[:] = False
        # radar images by the same projection convention
        rgeo = torch.zeros(3, H, W)
        rint = torch.zeros(1, H, W)
        rmask = torch.zeros(1, H, W, dtype=torch.bool)
        phi = torch.atan2(rp[:, 1], rp[:, 0])
        c = torch.floor((math.pi - phi) / (2 * math.pi / W)).long() % W
        e = torch.asin(rp[:, 2] / rp.norm(dim=1))
        r = (e[:, None] - elev[None]).abs().argmin(1)
        if not empty_radar:
            rgeo[:, r, c] = rp.T
            rint[0, r, c] = vals
            rmask[0, r, c] = True
        out["lidar_geometry"].append(xyz * mask)
        out["lidar_intensity"].append(inten * mask)
        out["lidar_mask"].append(mask)
        out["radar_geometry"].append(rgeo)
        out["radar_intensity"].append(rint)
        out["radar_mask"].append(rmask)
        out["radar_doppler"].append(torch.zeros(1, H, W))
        out["radar_points"].append(rp)
        out["radar_point_values"].append(vals)
        out["radar_point_valid"].append(valid)
        out["T_prior"].append(torch.eye(4))
        out["T_delta"].append(Td)
    return {k: torch.stack(v).float() if v[0].dtype != torch.bool else torch.stack(v) for k, v in out.items()}


# -- geometry -------------------------------------------------------------------------------


def test_window_partition_reverse_identity():
    x = torch.randn(2, 8, 12, 5)
    w = window_partition(x, 4, 4)
    assert w.shape == (2 * 2 * 3, 16, 5)
    assert torch.equal(window_reverse(w, 4, 4, 8, 12), x)
    assert torch.equal(w[1], x[0, 0:4, 4:8].reshape(16, 5))


def test_quaternion_round_trip_and_compose():
    g = torch.Generator().manual_seed(1)
    q = quat_normalize(torch.randn(64, 4, generator=g))
    q = torch.where(q[:, :1] < 0, -q, q)
    R = quat_to_matrix(q)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(64, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(64), atol=1e-5)
    assert torch.allclose(matrix_to_quat(R), q, atol=1e-5)
    # near 180 degrees (the trace branch would divide by ~0)
    q180 = quat_normalize(torch.tensor([[1e-4, 0.6, 0.8, 0.0]]))
    assert quat_angle(matrix_to_quat(quat_to_matrix(q180)), q180).item() < 1e-3
    p = torch.randn(64, 3, generator=g)
    assert torch.allclose(quat_rotate(q, p), (R @ p[..., None]).squeeze(-1), atol=1e-5)
    # composition matches matrix products: T_new = dT @ T
    dq = quat_normalize(torch.randn(64, 4, generator=g))
    dt, t = torch.randn(64, 3, generator=g), torch.randn(64, 3, generator=g)
    qn, tn = compose_pose(dq, dt, q, t)
    assert torch.allclose(pose_to_matrix(qn, tn), pose_to_matrix(dq, dt) @ pose_to_matrix(q, t), atol=1e-5)
    assert torch.allclose(quat_mul(q, q * torch.tensor([1.0, -1, -1, -1])), torch.tensor([1.0, 0, 0, 0]).expand(64, 4),
                          atol=1e-5)


def test_procrustes_recovers_known_transform():
    g = torch.Generator().manual_seed(2)
    T = torch.stack([random_transform(g, 40.0, 2.0) for _ in range(3)])
    src = torch.randn(3, 50, 3, generator=g) * 5
    dst = src @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    w = torch.rand(3, 50, generator=g)
    w[:, 40:] = 0.0
    dst[:, 40:] += 100.0  # zero-weight outliers must not matter
    R, t, ok = weighted_procrustes(src, dst, w)
    assert ok.all()
    assert torch.allclose(R, T[:, :3, :3], atol=1e-4)
    assert torch.allclose(t, T[:, :3, 3], atol=1e-3)
    # zero weights: identity, finite gradients
    src.requires_grad_(True)
    w0 = torch.zeros(3, 50, requires_grad=True)
    R, t, ok = weighted_procrustes(src, dst, w0)
    assert not ok.any() and torch.equal(R, torch.eye(3).expand(3, 3, 3))
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(src.grad).all() and torch.isfinite(w0.grad).all()


# -- masked attention ---------------------------------------------------------------------------


@pytest.mark.parametrize("shift", [0, 2])
def test_all_blank_window_is_finite(shift):
    blk = SwinBlock(8, 2, (8, 12), window=4, shift=shift, mlp_ratio=2.0)
    x = torch.randn(2, 8, 12, 8, requires_grad=True)
    valid = torch.rand(2, 8, 12) > 0.5
    valid[:, :4, :4] = False  # one whole window blank (W-MSA)
    valid[1] = False  # and a fully blank image
    y = blk(x, valid)
    assert torch.isfinite(y).all()
    y.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in blk.parameters() if p.grad is not None)


def test_blank_keys_do_not_leak():
    """A valid pixel's output must not depend on the values at blank pixels of its window."""
    torch.manual_seed(0)
    blk = SwinBlock(8, 2, (4, 8), window=4, shift=0, mlp_ratio=2.0).eval()
    x = torch.randn(1, 4, 8, 8)
    valid = torch.ones(1, 4, 8, dtype=torch.bool)
    valid[0, 2:, :] = False
    x2 = x.clone()
    x2[0, 2:] = torch.randn(2, 8, 8) * 100
    assert torch.allclose(blk(x, valid)[0, :2], blk(x2, valid)[0, :2], atol=1e-5)


@pytest.mark.parametrize("density", [0.05, 0.6])
def test_sparse_encoder_matches_dense(density):
    """The radar branch runs the Swin encoder on its valid pixels only: same numbers as dense."""
    torch.manual_seed(0)
    from ltr2_cmr.cmr.swin import SwinEncoder

    cfg = tiny_cfg(channels=[8, 8, 16], depths=[2, 2, 2], heads=[2, 1, 2], window=4, shift=2)
    enc = SwinEncoder(3, cfg).eval()
    x = torch.randn(2, 3, H, W)
    mask = torch.rand(2, 1, H, W) < density
    mask[1, :, :, :20] = False
    with torch.no_grad():
        dense, masks = enc(x, mask)
        sparse = enc.forward_sparse(x * mask, mask)
    for f, m, st in zip(dense, masks, sparse, strict=True):
        assert st.grid == tuple(m.shape[1:])
        for b in range(2):
            cells = torch.nonzero(m[b])
            got = st.lookup(torch.stack([cells] * 2))[b]
            assert torch.allclose(got, f[b, cells[:, 0], cells[:, 1]], atol=1e-4)
            assert int(st.valid[b].sum()) == len(cells)


# -- model ------------------------------------------------------------------------------------


@pytest.mark.parametrize("head", ["regress", "procrustes"])
def test_forward_equals_cached_lidar(head):
    torch.manual_seed(0)
    model = build_model(tiny_cfg(pose_head=head)).eval()
    batch = synthetic_batch()
    with torch.no_grad():
        out = model(batch)
        lf = model.encode_lidar(batch)
        out2 = model.forward_radar(lf, batch)
        # a batch-1 cache expanded to the batch (one teach node, several priors)
        lf0 = model.encode_lidar({k: v[:1] for k, v in batch.items()})
        b2 = {k: v[:1].expand((2,) + v.shape[1:]) for k, v in batch.items()}
        out3 = model.forward_radar(lf0.expand(2), b2)
        out4 = model({k: v[:1] for k, v in batch.items()})
    assert len(out.poses) == 3
    for (q1, t1), (q2, t2) in zip(out.poses, out2.poses, strict=True):
        assert q1.shape == (2, 4) and t1.shape == (2, 3)
        assert torch.allclose(q1, q2) and torch.allclose(t1, t2)
        assert torch.allclose(q1.norm(dim=-1), torch.ones(2), atol=1e-5)
    assert torch.allclose(out.T, out2.T)
    assert out.T.shape == (2, 4, 4)
    assert torch.allclose(out3.T[0], out4.T[0], atol=1e-5) and torch.allclose(out3.T[1], out4.T[0], atol=1e-5)


def test_full_resolution_levels_share_the_pooled_models_weights_and_cache():
    """``full_resolution_levels``: the refinements register to the LiDAR's own pixels. The
    parameters are those of the pooled model (so a trained one fine-tunes into it), the
    cached-LiDAR path equals the direct one, the pose differs, and gradients stay finite."""
    torch.manual_seed(0)
    pooled = build_model(tiny_cfg()).eval()
    full = build_model(tiny_cfg(full_resolution_levels=[1, 2], full_resolution_search_window=(3, 5))).eval()
    full.load_state_dict(pooled.state_dict())  # strict: the same tensors and shapes
    batch = synthetic_batch()
    with torch.no_grad():
        out = full(batch)
        cached = full.forward_radar(full.encode_lidar(batch), batch)
        out_pooled = pooled(batch)
    assert torch.allclose(out.T, cached.T) and torch.isfinite(out.T).all()
    assert torch.allclose(out.poses[0][1], out_pooled.poses[0][1])  # the association level is shared
    assert not torch.allclose(out.T, out_pooled.T)  # the refinements saw other pixels
    full.train()
    loss = CMRLoss()(full(batch), batch["T_delta"])[0]
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in full.parameters() if p.grad is not None)
    with pytest.raises(ValueError, match="refinement levels"):
        tiny_cfg(full_resolution_levels=[0])


@pytest.mark.parametrize("full_resolution", [False, True])
def test_extra_refinements_start_as_the_finest_level_applied_again(full_resolution):
    """``extra_refinements``: levels after the finest, on its stage (and at full resolution when
    it is). Filled by ``extra_level_init`` from a network without them, the first levels give
    that network's poses exactly, and each extra level is the finest level applied again: the
    same weights on the pose the level before it left."""
    from ltr2_cmr.cmr.model import extra_level_init

    kw = dict(full_resolution_levels=[1, 2], full_resolution_search_window=(3, 5)) if full_resolution else {}
    torch.manual_seed(0)
    base = build_model(tiny_cfg(**kw)).eval()
    cfg = tiny_cfg(extra_refinements=2, **kw)
    assert cfg.n_levels == 5 and [cfg.level_stage(lvl) for lvl in range(5)] == [2, 1, 0, 0, 0]
    assert cfg.level_dims()[3:] == cfg.level_dims()[2:3] * 2
    assert [cfg.level_is_full_resolution(lvl) for lvl in range(5)] == [False] + [full_resolution] * 4
    more = build_model(cfg).eval()
    state = extra_level_init(base.state_dict(), cfg)
    more.load_state_dict(state)  # strict: every extra tensor was filled
    assert torch.equal(state["levels.3.point_score.weight"], state["levels.2.point_score.weight"])
    assert extra_level_init(state, cfg)["levels.4.fc_t.bias"] is state["levels.4.fc_t.bias"]  # kept, not refilled
    batch = synthetic_batch()
    with torch.no_grad():
        out_base, out = base(batch), more(batch)
    assert len(out.poses) == 5
    for (qa, ta), (qb, tb) in zip(out_base.poses, out.poses[:3], strict=True):
        assert torch.allclose(qa, qb, atol=1e-6) and torch.allclose(ta, tb, atol=1e-6)
    assert not torch.allclose(out.poses[3][1], out.poses[2][1])  # the extra level moved the pose
    assert torch.isfinite(out.T).all()
    with pytest.raises(ValueError, match="level weights"):  # the loss needs a weight per level
        CMRLoss()(out, batch["T_delta"])
    loss, _ = CMRLoss(level_weights=(1.6, 0.8, 0.8, 0.4, 0.2))(out, batch["T_delta"])
    assert torch.isfinite(loss)


def test_cached_lidar_xyz_is_laid_out_row_per_pixel():
    """The levels gather pixel rows of the cached xyz every radar frame; a channel-strided
    layout gives the same numbers at ~20x the cost of that gather (docs/measured.md, latency)."""
    model = build_model(tiny_cfg(full_resolution_levels=[1, 2], full_resolution_search_window=(3, 5))).eval()
    with torch.no_grad():
        feats = model.encode_lidar(synthetic_batch())
    assert feats.full_xyz.is_contiguous() and all(x.is_contiguous() for x in feats.xyz)
    assert feats.full_xyz.shape[-1] == 3


@pytest.mark.parametrize("pickler", ["pickle", "forking"])
def test_cached_lidar_features_pickle_as_one_buffer_and_give_the_same_pose(pickler):
    """A prefetch process hands a node's features to the repeat: one flat buffer (cheap to
    receive while a frame runs), the same tensors and the same pose to the last bit. torch's
    ForkingPickler (what a process pool uses) takes the same path."""
    import pickle
    from multiprocessing.reduction import ForkingPickler

    from ltr2_cmr.cmr.model import _unpack_lidar_features

    model = build_model(tiny_cfg(full_resolution_levels=[1, 2], full_resolution_search_window=(3, 5))).eval()
    batch = synthetic_batch()
    with torch.no_grad():
        feats = model.encode_lidar(batch)
    assert feats.__reduce_ex__(5)[0] is _unpack_lidar_features
    dumps, loads = (pickle.dumps, pickle.loads) if pickler == "pickle" else (ForkingPickler.dumps, ForkingPickler.loads)
    back = loads(dumps(feats))
    pairs = [(getattr(feats, k), getattr(back, k)) for k in ("row_elevation", "full_xyz", "full_valid")]
    for k in ("geometry", "intensity", "xyz", "valid"):
        pairs += list(zip(getattr(feats, k), getattr(back, k), strict=True))
    for a, b in pairs:
        assert a.dtype == b.dtype and a.shape == b.shape and a.stride() == b.stride() and torch.equal(a, b)
    assert back.image_size == feats.image_size
    with torch.no_grad():
        assert torch.equal(model.forward_radar(back, batch).T, model.forward_radar(feats, batch).T)


def test_lidar_features_outside_the_cache_layout_pickle_as_usual():
    """A strided view keeps torch's own pickling, strides included."""
    import pickle

    model = build_model(tiny_cfg()).eval()
    with torch.no_grad():
        feats = model.encode_lidar(synthetic_batch())
    x = feats.xyz[0]
    strided = replace(feats, xyz=[x.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)] + feats.xyz[1:])
    back = pickle.loads(pickle.dumps(strided))
    assert back.xyz[0].stride() == strided.xyz[0].stride() and torch.equal(back.xyz[0], x)


def test_lidar_features_do_not_depend_on_prior():
    model = build_model(tiny_cfg()).eval()
    batch = synthetic_batch()
    b2 = dict(batch)
    b2["T_prior"] = torch.randn(2, 4, 4)
    b2["radar_points"] = batch["radar_points"] + 1.0
    with torch.no_grad():
        a, b = model.encode_lidar(batch), model.encode_lidar(b2)
    for x, y in zip(a.geometry + a.intensity, b.geometry + b.intensity, strict=True):
        assert torch.equal(x, y)


def test_without_intensity_has_fewer_parameters():
    full = build_model(tiny_cfg())
    geo = build_model(tiny_cfg(use_intensity=False))
    n_full = sum(p.numel() for p in full.parameters())
    n_geo = sum(p.numel() for p in geo.parameters())
    assert n_geo < n_full
    assert not hasattr(geo, "lidar_int")
    out = geo(synthetic_batch())
    assert torch.isfinite(out.T).all()
    assert geo.encode_lidar(synthetic_batch()).intensity is None


def test_doppler_input_option():
    model = build_model(tiny_cfg(use_doppler=True))
    out = model(synthetic_batch())
    assert torch.isfinite(out.T).all()


@pytest.mark.parametrize("head", ["regress", "procrustes"])
def test_empty_radar_gives_identity_and_finite_grads(head):
    model = build_model(tiny_cfg(pose_head=head))
    loss_fn = CMRLoss(level_weights=(1.6, 0.8, 0.4))
    batch = synthetic_batch(empty_radar=True)
    out = model(batch)
    assert torch.allclose(out.T, torch.eye(4).expand(2, 4, 4), atol=1e-6)
    assert (out.valid_points == 0).all() and torch.isfinite(out.residual).all()
    loss, stats = loss_fn(out, batch["T_delta"])
    assert torch.isfinite(loss)
    loss.backward()
    for p in list(model.parameters()) + list(loss_fn.parameters()):
        if p.grad is not None:
            assert torch.isfinite(p.grad).all()
    # no radar points at all (M = 0)
    b0 = dict(batch)
    b0["radar_points"] = torch.zeros(2, 0, 3)
    b0["radar_point_values"] = torch.zeros(2, 0)
    b0["radar_point_valid"] = torch.zeros(2, 0, dtype=torch.bool)
    out = model(b0)
    assert torch.allclose(out.T, torch.eye(4).expand(2, 4, 4), atol=1e-6)


def test_loss_sign_ambiguity_and_weights():
    loss_fn = CMRLoss()
    g = torch.Generator().manual_seed(3)
    T = torch.stack([random_transform(g, 20.0, 1.0) for _ in range(4)])
    q = matrix_to_quat(T[:, :3, :3])
    poses = [(-q, T[:, :3, 3])] * 4  # perfect up to the quaternion sign
    loss, stats = loss_fn(poses, T)
    # only the s terms remain: sum(weights) * (s_q + s_t)
    assert abs(loss.item() - 3.0 * (-2.5 + 0.0)) < 1e-4
    assert stats["rot_err_deg/l3"] < 1e-2 and stats["trans_err_m/l0"] < 1e-6
    # the finest level (last pose) carries the weight 1.6
    bad = [(q, T[:, :3, 3])] * 3 + [(q, T[:, :3, 3] + torch.tensor([1.0, 0, 0]))]
    loss_b, _ = loss_fn(bad, T)
    assert abs((loss_b - loss).item() - 1.6) < 1e-4


@pytest.mark.parametrize("head", ["regress", "procrustes"])
def test_loss_decreases_on_tiny_batch(head):
    torch.manual_seed(0)
    model = build_model(tiny_cfg(pose_head=head))
    loss_fn = CMRLoss(level_weights=(1.6, 0.8, 0.4))
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=2e-3)
    batch = synthetic_batch(B=2, M=24)
    losses = []
    for _ in range(20):
        out = model(batch)
        loss, _ = loss_fn(out, batch["T_delta"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        assert math.isfinite(losses[-1])
    assert min(losses[-5:]) < losses[0] - 0.05, losses


def test_config_files_load():
    for size in ("small", "paper"):
        name, cfg, train = load_cmr_config(size)
        assert name == size and isinstance(cfg, CMRModelConfig) and isinstance(train, dict)
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        CMRModelConfig(bogus=1)


def test_training_through_the_plane_steps_scores_their_pose_and_reaches_the_network():
    """``train.plane_steps``: the steps' pose is one more loss level (the finest), and its
    gradient reaches the network's parameters, finite."""
    from ltr2_cmr.cmr.train import _Net
    from ltr2_cmr.registration.base import CmrPlaneConfig

    torch.manual_seed(0)
    model = build_model(tiny_cfg())
    batch = synthetic_batch(B=2, M=24)
    n = len(model(batch).poses)
    plane = CmrPlaneConfig(iterations=2, window=(3, 5), k=4, min_neighbours=3, max_planarity=0.5)
    net = _Net(model, CMRLoss(level_weights=(1.6, 1.6, 0.8, 0.4)[: n + 1]), plane)
    loss, stats, out = net(batch)
    assert (out.plane_points > 0).all()  # the steps had planes to work with
    assert f"trans_err_m/l{n}" in stats and stats["trans_err_m"] == stats[f"trans_err_m/l{n}"]
    assert stats[f"trans_err_m/l{n}"] != stats[f"trans_err_m/l{n - 1}"]  # the steps moved the pose
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    _, stats_net, _ = _Net(model, CMRLoss(level_weights=(1.6, 0.8, 0.4)[:n]))(batch)
    assert f"trans_err_m/l{n}" not in stats_net  # without: the network's own levels only


def test_the_training_module_does_not_load_the_classical_registration_libraries():
    """``train.plane_steps`` shares ``registration.cmr_plane``'s schema without making every
    training process (torchrun ranks included) import open3d and small_gicp."""
    import subprocess
    import sys

    code = ("import sys, ltr2_cmr.cmr.train; "
            "print(sorted(m for m in ('open3d', 'small_gicp', 'ltr2_cmr.registration') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
