"""The CMR network's per-frame fast paths compute what the plain forms compute: both radar
branches in one pass (``GroupedSparseSwin``), the radar KD-tree kNN, the pair MLP's radar
columns applied per point; and the shipped network still gives the pose it gave before them."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_cmr_model import H, W, synthetic_batch, tiny_cfg  # noqa: E402

from ltr2_cmr.cmr import build_model, load_cmr_config  # noqa: E402
from ltr2_cmr.cmr.grouped import GroupedSparseSwin  # noqa: E402
from ltr2_cmr.cmr.model import radar_knn  # noqa: E402
from ltr2_cmr.cmr.swin import SwinEncoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)


def _encoders(seed: int = 0) -> tuple[SwinEncoder, SwinEncoder]:
    torch.manual_seed(seed)
    cfg = tiny_cfg(channels=[8, 8, 16], depths=[2, 2, 2], heads=[2, 1, 2], window=4, shift=2)
    return SwinEncoder(3, cfg), SwinEncoder(1, cfg)


def _inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(2, 1, H, W, generator=g) < 0.3
    mask[1, :, :, :20] = False
    return torch.randn(2, 3, H, W, generator=g) * mask, torch.rand(2, 1, H, W, generator=g) * mask, mask


def test_grouped_branches_equal_each_encoder_alone():
    geo, inten = _encoders()
    xg, xi, mask = _inputs()
    with torch.no_grad():
        plan = geo.sparse_plan(mask)
        want = [geo.forward_sparse(xg, mask, plan), inten.forward_sparse(xi, mask, plan)]
        got = GroupedSparseSwin([geo, inten]).forward_sparse([xg, xi], plan)
    for w_enc, g_enc in zip(want, got, strict=True):
        for w, g in zip(w_enc, g_enc, strict=True):
            assert g.feats.shape == w.feats.shape and g.grid == w.grid
            assert torch.allclose(g.feats, w.feats, atol=1e-5)
            assert w.feats.abs().max() > 0.1  # not a comparison of zeros


def test_grouped_branches_give_each_encoders_gradients():
    """Training runs the grouped pass with autograd on: the stacked weights must pass the
    gradients back to each encoder's own parameters."""
    grads = []
    for grouped in (False, True):
        geo, inten = _encoders()
        xg, xi, mask = _inputs()
        plan = geo.sparse_plan(mask)
        if grouped:
            outs = GroupedSparseSwin([geo, inten]).forward_sparse([xg, xi], plan)
        else:
            outs = [geo.forward_sparse(xg, mask, plan), inten.forward_sparse(xi, mask, plan)]
        loss = sum((st.feats ** 2).sum() * (i + 1) for enc in outs for i, st in enumerate(enc))
        loss.backward()
        grads.append({f"{k}.{n}": p.grad.clone() for k, e in (("g", geo), ("i", inten))
                      for n, p in e.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 50
    for name, g in grads[0].items():
        assert torch.allclose(grads[1][name], g, atol=1e-4, rtol=1e-4), name


def test_grouped_weight_cache_follows_parameter_updates():
    """Without autograd the stacked weights are cached; an in-place update (an optimiser step,
    load_state_dict) must not leave the cache stale."""
    geo, inten = _encoders()
    xg, xi, mask = _inputs()
    grouped = GroupedSparseSwin([geo, inten])
    with torch.no_grad():
        plan = geo.sparse_plan(mask)
        before = grouped.forward_sparse([xg, xi], plan)[1][0].feats.clone()
        inten.stages[0][0].mlp[0].weight.mul_(3.0)
        after = grouped.forward_sparse([xg, xi], plan)[1][0].feats
        want = inten.forward_sparse(xi, mask, plan)[0].feats
    assert not torch.allclose(before, after)
    assert torch.allclose(after, want, atol=1e-5)
    # a parameter assigned anew (not updated in place) is seen too
    blk = inten.stages[0][0].mlp[0]
    blk.weight = torch.nn.Parameter(blk.weight.detach() * 0.5)
    with torch.no_grad():
        again = grouped.forward_sparse([xg, xi], plan)[1][0].feats
        want = inten.forward_sparse(xi, mask, plan)[0].feats
    assert not torch.allclose(again, after)
    assert torch.allclose(again, want, atol=1e-5)


def test_grouped_branches_refuse_encoders_of_another_shape():
    geo, _ = _encoders()
    other = SwinEncoder(1, tiny_cfg(channels=[8, 16, 16]))
    with pytest.raises(ValueError, match="differ in more than the embedding"):
        GroupedSparseSwin([geo, other])


@pytest.mark.parametrize("n_valid", [0, 3, 40])
def test_radar_knn_matches_the_dense_search(n_valid):
    g = torch.Generator().manual_seed(n_valid)
    B, M, k = 2, 40, 8
    pts = torch.randn(B, M, 3, generator=g) * 5
    valid = torch.zeros(B, M, dtype=torch.bool)
    valid[0, torch.randperm(M, generator=g)[:n_valid]] = True
    valid[1, :M // 2] = True
    got = radar_knn(pts, valid, k)
    assert got.shape == (B, M, k) and got.dtype == torch.long
    d = torch.cdist(pts, pts).masked_fill(~valid[:, None, :], float("inf"))
    want_d, _ = torch.topk(d, k, dim=-1, largest=False)
    got_d = torch.gather(d, 2, got)
    # the same neighbours (compared by distance: ties may come in another order), nearest first
    assert torch.allclose(got_d, want_d)
    for b in range(B):
        for i in torch.nonzero(valid[b]).squeeze(1):
            assert got[b, i, 0] == i  # a valid point finds itself first
        n = int(valid[b].sum())
        if 0 < n < k:  # the missing neighbours point at invalid points
            assert not valid[b][got[b, :, n:]].any()


def test_radar_knn_treats_non_finite_points_as_invalid():
    pts = torch.randn(1, 12, 3)
    pts[0, 4] = float("nan")
    valid = torch.ones(1, 12, dtype=torch.bool)
    got = radar_knn(pts, valid, 4)
    assert not (got[0, torch.arange(12) != 4] == 4).any()


@pytest.mark.parametrize("level", [0, 1])
def test_pair_mlp_per_point_columns_equal_the_concatenated_input(level):
    torch.manual_seed(0)
    lvl = build_model(tiny_cfg()).levels[level]
    B, M, k, d = 2, 5, lvl.k, lvl.d
    radar = torch.randn(B, M, d)
    per_pair = [torch.randn(B, M, k, d) for _ in range(2 if lvl.two_way else 1)] + [torch.randn(B, M, k, 4)]
    want = lvl.pair(torch.cat([radar[:, :, None].expand(-1, -1, k, -1)] + per_pair, -1))
    assert torch.allclose(lvl._pair(radar, per_pair), want, atol=1e-5)


def test_tiny_network_gives_finite_poses_through_the_fast_paths():
    torch.manual_seed(0)
    model = build_model(tiny_cfg()).eval()
    with torch.no_grad():
        out = model(synthetic_batch())
    assert torch.isfinite(out.T).all() and out.T.shape == (2, 4, 4)


def _synthetic_pair():
    spec = importlib.util.spec_from_file_location("cmr_timing", ROOT / "benchmarks" / "cmr_timing.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.synthetic_pair


# forward_radar of the shipped networks on cmr_timing's synthetic pair (M = 300, seed 3), as the
# code of commit 3332b88 computed it, before the fast paths: rows 0-2 of T and the residual
GOLDEN = {
    ("small_v4", "cmr_small_v4.pt"): (
        [[0.9998059272766113, -0.003349310252815485, -0.01941419392824173, -0.05988078564405441],
         [0.003321234602481127, 0.9999933838844299, -0.0014781971694901586, -0.032433487474918365],
         [0.019419018179178238, 0.001413431135006249, 0.9998104572296143, 0.11076824367046356]],
        0.11189501732587814),
    ("small_v4_no_intensity", "cmr_small_v4_no_intensity.pt"): (
        [[0.9997125864028931, -0.005290901754051447, -0.023383116349577904, -0.07585502415895462],
         [0.005254505667835474, 0.999984860420227, -0.0016176917124539614, -0.036087822169065475],
         [0.023391323164105415, 0.0014943599235266447, 0.9997252821922302, 0.12330305576324463]],
        0.12493094801902771),
}


@pytest.mark.parametrize("config, checkpoint", list(GOLDEN))
def test_shipped_network_gives_the_pose_it_gave_before_the_fast_paths(config, checkpoint):
    from ltr2_cmr.cmr.checkpoint import load_checkpoint

    _, cfg, _ = load_cmr_config(config)
    model = build_model(cfg).eval()
    model.load_state_dict(load_checkpoint(ROOT / "models" / checkpoint, expected_model_config=cfg)["model"])
    batch = _synthetic_pair()(*cfg.image_size, 300, seed=3)
    with torch.inference_mode():
        out = model.forward_radar(model.encode_lidar(batch), batch)
    T, residual = GOLDEN[(config, checkpoint)]
    assert np.allclose(out.T[0, :3].numpy(), np.array(T), atol=2e-5)  # 20 um, 1e-3 deg
    assert abs(float(out.residual[0]) - residual) < 2e-5


def test_single_query_attention_equals_the_batched_form():
    """``_mha`` with one query per set takes its own path; it must equal the matrix form."""
    from ltr2_cmr.cmr.model import _mha

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 7, n, 16, generator=g) for n in (1, 8, 8))
    mask = torch.rand(2, 7, 1, 8, generator=g) > 0.3
    mask[0, 0] = False  # an all-masked set stays finite
    got = _mha(q, k, v, mask, 2)
    want = _mha(torch.cat([q, q], 2), k, v, mask, 2)[:, :, :1]  # two queries: the bmm path
    assert got.shape == (2, 7, 1, 16) and torch.isfinite(got).all()
    assert torch.allclose(got, want, atol=1e-5)
