"""The cross-modal registration (CMR) network of LTR2 (paper Sec. IV-B), torch only.

Inputs (batch first, H x W cylindrical images in the LiDAR frame, radar mapped by the prior):
``lidar_geometry`` (B,3,H,W), ``lidar_intensity`` (B,1,H,W), ``lidar_mask`` (B,1,H,W) bool,
``radar_geometry``, ``radar_intensity``, ``radar_mask``, ``radar_doppler`` (same shapes),
``radar_points`` (B,M,3), ``radar_point_values`` (B,M), ``radar_point_valid`` (B,M) bool,
``T_prior`` (B,4,4). The output ``CMROutput.T`` is the correction: ``T_est = T @ T_prior``.
``T_prior`` itself is not read (the radar arrives mapped by it); ``radar_point_values`` join
the radar point embedding when the intensity branch is on; ``radar_doppler`` only with
``use_doppler``. The LiDAR side never sees anything radar- or prior-dependent.

Architecture (shapes for the small config, 32 x 675, patch 2 x 4, channels 16/32/48/64):

1. **Encoders** (``SwinEncoder``, ``swin.py``), one per branch and modality: geometry (xyz / xyz_scale +
   mask [+ Doppler for the radar]) and intensity (intensity + mask, no geometry). A patch
   embedding (conv, stride = patch) gives stage 0 at 16 x 169; each stage is ``depth``
   Swin blocks alternating W-MSA / SW-MSA (window 4, shift 2, relative position bias,
   blank pixels masked out of the keys with a large negative, so an all-blank window stays
   finite), then patch merging (2 x 2) to the next stage: 8 x 85, 4 x 43, 2 x 22. A stage
   lower than the window uses a window clipped to its height and no vertical shift; every
   block pads to whole windows, the padding counts as blank.
2. **Pixel channel** (paper eq. F = [x, y, z] + f): at stage s the LiDAR pixel carries the
   masked mean xyz of its footprint and the concatenated geometry / intensity features.
   Everything on the LiDAR side depends only on the LiDAR images (``encode_lidar``,
   cacheable per teach node; no prior involved).
3. **Radar branches, sparse**: the radar image has ~300 valid pixels out of 21600, so the
   radar Swin encoders (same modules as the LiDAR's) are evaluated on the valid pixels
   only (``SwinEncoder.forward_sparse``): the patch embedding is scattered from the valid
   pixels, each (S)W-MSA window is built only where it holds a valid pixel, patch merging
   gathers the valid children. Because blank pixels are masked out of the keys (and zeroed
   after every block, in both paths), this is *exactly* the dense masked Swin at every
   valid pixel (tested), at a cost that scales with the radar points. The mask-only
   bookkeeping (``sparse_plan``) is computed once per frame for both radar branches, in
   numpy (hundreds of tiny integer operations: torch's per-op cost made it 3.7 ms, 1.7 ms now),
   and the two radar branches run as one grouped pass over stacked weights (``grouped.py``).
   Each radar point (``radar_points``) is projected once, at the prior, into these maps and
   takes the feature of its pixel at every stage.
4. **Doppler-guided association** (level 0, coarsest stage): the radar points, already at
   the Doppler-derived prior, are projected into the LiDAR image (columns by azimuth, rows
   by the nearest LiDAR row elevation, measured from the LiDAR geometry image itself, so
   no ring table has to be configured); each gathers the ``k`` LiDAR pixels nearest in
   3-D inside a ``search_window`` around its pixel (RegFormer's projection-aware kNN).
   Attention radar -> LiDAR (query: radar point; keys/values: its k LiDAR pixels with an
   MLP relative-position encoding) and LiDAR -> radar (query: each gathered LiDAR pixel;
   keys/values: the ``radar_neighbours`` 3-D nearest radar points, linear relative-position
   terms) give pair embeddings, soft association weights over the k pixels, a soft
   correspondence per radar point and a per-point embedding; the pose head gives (q0, t0).
5. **Progressive optimisation** (levels 1.., finer stages): warp the radar points by the
   current pose, re-project into that stage's image, re-gather the k pixels, PWC-style
   local registration (a learned cost volume over [radar feature, LiDAR feature, offset]
   with soft weights), group the points into ``patch_grid`` patches of the stage's image,
   cross-patch self-attention over the occupied patch tokens, concatenate local and
   cross-patch features and pool into a residual (dq, dt) composed as ``q <- dq q``,
   ``t <- dq t dq^-1 + dt``.
6. **Pose heads**: ``regress`` (RegFormer-style: softmax point weights, weighted pooling,
   FC layers to a quaternion offset from identity and a translation; the pooled vector
   also carries two weighted moments of the soft correspondences, mean offset and mean
   centred-position x offset, and the translation FC starts as the mean offset) or
   ``procrustes`` (weighted SVD Procrustes from the warped radar points to their soft
   correspondences, learned sigmoid weights). No valid radar point (or none with a LiDAR
   neighbour): the level returns the identity.
7. **Plane steps** (optional, beyond the paper: ``forward_radar(..., plane=settings)``):
   point-to-plane Gauss-Newton steps in x, y and yaw on the final pose, weighted by the
   finest level's point weights, against the full-resolution LiDAR pixels (``plane.py``).
   Weight-free; the levels' ``poses`` stay the network's and ``T`` is the refined pose.

Shapes (small config, B = 1, M = 300): LiDAR stage features (1, 16, 169, 16), (1, 8, 85, 32),
(1, 4, 43, 48), (1, 2, 22, 64) per branch; radar tokens ~ (1, 260, 16) ... (1, 18, 64);
per level the gathered neighbourhoods are (1, 300, k=8, d) with d = assoc_dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import CMRModelConfig
from .geometry import (
    compose_pose,
    matrix_to_quat,
    quat_identity,
    quat_normalize,
    quat_to_matrix,
    transform_points,
    weighted_procrustes,
)
from .grouped import GroupedSparseSwin
from .plane import PlaneRefineSettings, plane_refine
from .swin import NEG_INF, SparseStage, SwinEncoder, _ceil_div, _gather_rows, _mlp, softmax

__all__ = ["CMRNet", "CMROutput", "LidarFeatures", "build_model", "masked_softmax"]


def build_model(cfg: CMRModelConfig) -> CMRNet:
    """The only reader of ``CMRModelConfig``."""
    return CMRNet(cfg)


def extra_level_init(state: dict[str, torch.Tensor], cfg: CMRModelConfig) -> dict[str, torch.Tensor]:
    """``state`` (a network's weights) with each extra refinement level of ``cfg`` that it lacks
    filled with a copy of the finest regular level's weights (``levels.{n_scales - 1}.*``):
    the network with its last level applied again, the start of a fine-tune."""
    out = dict(state)
    src = f"levels.{cfg.n_scales - 1}."
    finest = {k[len(src):]: v for k, v in state.items() if k.startswith(src)}
    for lvl in range(cfg.n_scales, cfg.n_levels):
        dst = f"levels.{lvl}."
        if not any(k.startswith(dst) for k in state):
            out.update({dst + k: v.clone() for k, v in finest.items()})
    return out


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax over ``dim`` with ``mask`` False entries excluded; all-False -> all zeros."""
    logits = logits.masked_fill(~mask, NEG_INF)
    w = softmax(logits, dim=dim) * mask
    return w / w.sum(dim=dim, keepdim=True).clamp_min(1e-12)


def _init_linear(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


# -- data holders -------------------------------------------------------------------------


@dataclass
class LidarFeatures:
    """Everything that depends only on the LiDAR images (cache it per teach node).

    Per stage s: ``geometry[s]`` (B, Hs, Ws, Cg), ``intensity[s]`` (B, Hs, Ws, Ci) or None,
    ``xyz[s]`` (B, Hs, Ws, 3) masked-mean xyz of the pixel footprint (metres),
    ``valid[s]`` (B, Hs, Ws) bool; ``row_elevation`` (B, H) radians per full-resolution row.
    """

    geometry: list[torch.Tensor]
    intensity: list[torch.Tensor] | None
    xyz: list[torch.Tensor]
    valid: list[torch.Tensor]
    row_elevation: torch.Tensor
    image_size: tuple[int, int] = field(default=(0, 0))
    full_xyz: torch.Tensor | None = None  #: (B, H, W, 3) own xyz per pixel (full-resolution levels, plane steps)
    full_valid: torch.Tensor | None = None  #: (B, H, W) bool

    @property
    def batch_size(self) -> int:
        return self.row_elevation.shape[0]

    def _map(self, fn) -> LidarFeatures:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                out[f.name] = fn(v)
            elif isinstance(v, list):
                out[f.name] = [fn(t) for t in v]
            else:
                out[f.name] = v
        return replace(self, **out)

    def to(self, *args, **kwargs) -> LidarFeatures:
        return self._map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> LidarFeatures:
        return self._map(lambda t: t.detach())

    def index(self, idx) -> LidarFeatures:
        """Select batch elements (``idx``: int, slice, list or tensor); an int keeps the batch axis."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1)
        return self._map(lambda t: t[idx])

    def expand(self, batch: int) -> LidarFeatures:
        """Repeat a batch-1 cache for ``batch`` radar frames / priors (no copy)."""
        if self.batch_size != 1:
            raise ValueError("expand needs a batch-1 LidarFeatures")
        return self._map(lambda t: t.expand((batch,) + t.shape[1:]))

    def __reduce_ex__(self, protocol: int):
        """Pickle as one flat byte buffer and a layout when every tensor is a contiguous CPU
        tensor outside autograd (a cached node's features), else as usual.

        A node's features are ~20 tensors. A prefetch process hands them to the repeat, and the
        repeat's receiving thread holds the GIL while it unpickles them beside the frame in
        flight: 2.2 ms as torch tensors by value, 8.5 ms through torch's shared memory (one
        file descriptor per tensor), 0.3-0.5 ms as one buffer (measured, v4)."""
        slots: list[tuple[str, int | None, torch.Tensor]] = []  # (field, list index, tensor)
        lists: dict[str, int] = {}
        others: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                slots.append((f.name, None, v))
            elif isinstance(v, list):
                lists[f.name] = len(v)
                slots += [(f.name, i, t) for i, t in enumerate(v)]
            else:
                others[f.name] = v
        if not all(t.device.type == "cpu" and not t.requires_grad and t.is_contiguous() for _, _, t in slots):
            return super().__reduce_ex__(protocol)
        parts, layout, off = [], [], 0
        for name, i, t in slots:
            a = t.numpy()
            pad = -off % 64  # every tensor starts aligned
            parts += [np.zeros(pad, np.uint8), a.reshape(-1).view(np.uint8)]
            off += pad
            layout.append((name, i, a.dtype.str, a.shape, off))
            off += a.nbytes
        buf = np.concatenate(parts) if parts else np.zeros(0, np.uint8)
        return _unpack_lidar_features, (buf, layout, lists, others)


def _unpack_lidar_features(buf: np.ndarray, layout: list, lists: dict[str, int], others: dict) -> LidarFeatures:
    """Inverse of ``LidarFeatures.__reduce_ex__``: tensors as views of the one buffer."""
    vals: dict = {name: [None] * n for name, n in lists.items()}
    vals.update(others)
    for name, i, dtype, shape, off in layout:
        dt = np.dtype(dtype)
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        t = torch.from_numpy(buf[off:off + n].view(dt).reshape(shape))
        if i is None:
            vals[name] = t
        else:
            vals[name][i] = t
    return LidarFeatures(**vals)


@dataclass
class CMROutput:
    """``poses``: (q (B,4) unit wxyz, t (B,3)) per level, coarse -> fine; ``T`` (B,4,4) final
    correction (``T_est = T @ T_prior``). ``residual`` (B,): weighted mean distance (m) of
    the finally warped radar points to their soft correspondences at the finest level;
    ``valid_points`` (B,): radar points with at least one LiDAR neighbour there."""

    poses: list[tuple[torch.Tensor, torch.Tensor]]
    T: torch.Tensor
    residual: torch.Tensor
    valid_points: torch.Tensor
    weights: torch.Tensor | None = None  #: (B, M) finest-level point weights (sum 1 over valid)
    plane_points: torch.Tensor | None = None  #: (B,) planar points of the last plane step (None: no plane step)


# -- association / refinement level ---------------------------------------------------------


def _mha(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor, heads: int) -> torch.Tensor:
    """Masked multi-head attention of each query set over its own key set.

    q (..., nq, d), k / v (..., n, d), mask broadcastable to (..., nq, n) -> (..., nq, d).
    The logits are laid out (..., heads, nq, n) contiguously (a softmax over a strided last
    axis is many times slower on CPU)."""
    lead, nq, d = q.shape[:-2], q.shape[-2], q.shape[-1]
    n, dh = k.shape[-2], d // heads
    if nq == 1:  # one query per set: products and sums, 2x faster than a bmm of 1-row matrices (measured)
        logits = (q.reshape(-1, 1, heads, dh) * k.reshape(-1, n, heads, dh)).sum(-1) * dh ** -0.5  # (L, n, heads)
        m = mask.expand(lead + (nq, n)).reshape(-1, n, 1)
        a = softmax(logits.masked_fill(~m, NEG_INF), 1)
        return (a[..., None] * v.reshape(-1, n, heads, dh)).sum(1).reshape(lead + (1, d))
    qh = q.reshape(-1, nq, heads, dh).transpose(1, 2)  # (L, heads, nq, dh)
    kh = k.reshape(-1, n, heads, dh).transpose(1, 2)
    vh = v.reshape(-1, n, heads, dh).transpose(1, 2)
    logits = (qh @ kh.transpose(-1, -2)) * dh ** -0.5  # (L, heads, nq, n)
    m = mask.expand(lead + (nq, n)).reshape(-1, 1, nq, n)
    logits = logits.masked_fill(~m, NEG_INF)
    out = softmax(logits, -1) @ vh  # (L, heads, nq, dh)
    return out.transpose(1, 2).reshape(lead + (nq, d))


def radar_knn(pts: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """(B, M, k) long: for every point of pts (B, M, 3), its k nearest ``valid`` points in 3-D,
    nearest first (a valid point finds itself first). Where fewer than k points are valid, the
    rest point at an invalid one (callers mask neighbours by ``valid``).

    On the CPU this is scipy's KD-tree (0.5-0.7 ms at M = 300, against 1.3-1.6 ms for the
    dense cdist + topk, measured); elsewhere the dense form, which a GPU does in one go.
    The indices carry no gradient either way."""
    B, M, _ = pts.shape
    if pts.device.type != "cpu":
        d = torch.cdist(pts, pts).masked_fill(~valid[:, None, :], float("inf"))
        return torch.topk(d, k, dim=-1, largest=False).indices
    from scipy.spatial import cKDTree

    p = pts.detach().numpy()
    finite = np.isfinite(p).all(-1)
    v = valid.numpy() & finite
    p = np.where(finite[..., None], p, 0.0)  # the KD-tree refuses non-finite points (any row will do)
    out = np.zeros((B, M, k), dtype=np.int64)
    for b in range(B):
        idx = np.flatnonzero(v[b])
        if idx.size == 0:
            continue  # every neighbour invalid: any index will do
        _, nn_ = cKDTree(p[b, idx]).query(p[b], k)
        # missing neighbours come back as idx.size: send them to an invalid point
        fill = np.flatnonzero(~v[b])[:1] if idx.size < k else np.zeros(0, dtype=np.int64)
        out[b] = np.concatenate([idx, fill])[np.asarray(nn_).reshape(M, k)]
    return torch.from_numpy(out)


def window_knn(pts: torch.Tensor, pix: torch.Tensor, lidar_xyz: torch.Tensor, lidar_valid: torch.Tensor,
               grid: tuple[int, int], window: tuple[int, int], k: int, lidar_xyz_t: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection-aware kNN (RegFormer's): for each point (B, M, 3) at its pixel ``pix``
    (B, M, 2) long of a ``grid`` (Hs, Ws) image, the ``k`` valid LiDAR pixels nearest in 3-D
    inside a ``window`` (rows, cols) around it (columns wrap). lidar_xyz (B, Hs*Ws, 3),
    lidar_valid (B, Hs*Ws) bool; lidar_xyz_t (3, B*Hs*Ws) optional coordinate-major copy.
    Returns pixel indices (B, M, k) long and which of them exist (B, M, k) bool."""
    B, M, _ = pts.shape
    Hs, Ws = grid
    sh, sw = window
    dr = torch.arange(sh, device=pts.device) - sh // 2
    dc = torch.arange(sw, device=pts.device) - sw // 2
    rows = pix[..., 0, None, None] + dr[:, None]  # (B, M, sh, 1)
    cols = (pix[..., 1, None, None] + dc[None, :]) % Ws  # (B, M, 1, sw)
    in_rows = (rows >= 0) & (rows < Hs)
    cand = (rows.clamp(0, Hs - 1) * Ws + cols).reshape(B, M, sh * sw)
    cand_ok = in_rows.expand(B, M, sh, sw).reshape(B, M, sh * sw)
    cand_ok = cand_ok & torch.gather(lidar_valid, 1, cand.view(B, -1)).view(B, M, -1)
    # squared 3-D distances, coordinate by coordinate: (x, y, z) as the last axis of 3 made
    # the subtraction and the norm ~3x slower on the CPU (measured, ~0.25 ms a level)
    P = lidar_xyz.shape[1]
    lxyz_t = lidar_xyz.permute(2, 0, 1).reshape(3, B * P) if lidar_xyz_t is None else lidar_xyz_t
    off_b = (torch.arange(B, device=pts.device) * P).view(B, 1, 1)
    d = lxyz_t.index_select(1, (cand + off_b).reshape(-1)).view(3, B, M, -1) - pts.permute(2, 0, 1)[..., None]
    dist = (d * d).sum(0).masked_fill(~cand_ok, float("inf"))  # (B, M, S)
    dist_k, sel = torch.topk(dist, k, dim=-1, largest=False)  # (B, M, k)
    return torch.gather(cand, 2, sel), torch.isfinite(dist_k)


class AssociationLevel(nn.Module):
    """One pose level: projection-aware kNN, then either the Doppler-guided association
    (``two_way``: radar -> LiDAR and LiDAR -> radar attention, level 0) or the PWC-style
    local registration of the progressive optimisation (a learned cost volume over the k
    pixels) plus cross-patch attention (``cross_patch``, levels 1..), and the pose head."""

    def __init__(self, cfg: CMRModelConfig, level: int, lidar_dim: int, radar_dim: int, two_way: bool,
                 cross_patch: bool, search_window: tuple[int, int] | None = None,
                 patch_grid: tuple[int, int] | None = None):
        super().__init__()
        d = cfg.level_dims()[level]
        self.cfg, self.d, self.heads = cfg, d, cfg.assoc_heads
        self.search_window = tuple(search_window or cfg.search_window)
        self.patch_grid = tuple(patch_grid or cfg.patch_grid)
        self.k, self.kr = cfg.k_neighbours, cfg.radar_neighbours
        self.two_way, self.cross_patch = two_way, cross_patch
        self.lidar_in = nn.Sequential(nn.Linear(lidar_dim, d), nn.LayerNorm(d))
        self.radar_in = nn.Sequential(nn.Linear(radar_dim + 3, d), nn.LayerNorm(d))
        if two_way:
            self.pos_l = _mlp(4, d, d)  # offset (LiDAR pixel - radar point) and its norm
            self.pos_r = nn.Linear(3, 2 * d, bias=False)  # linear relative-position terms of LiDAR -> radar (K, V)
            self.r2l_q, self.r2l_kv = nn.Linear(d, d), nn.Linear(d, 2 * d)
            self.r2l_out, self.r2l_norm = nn.Linear(d, d), nn.LayerNorm(d)
            self.l2r_q, self.l2r_kv = nn.Linear(d, d), nn.Linear(d, 2 * d)
            self.l2r_out, self.l2r_norm = nn.Linear(d, d), nn.LayerNorm(d)
        self.pair = _mlp((3 if two_way else 2) * d + 4, 2 * d, d)
        self.pair_score = nn.Linear(d, 1)
        point_in = d + d + 6  # + soft-correspondence offset, radar xyz / xyz_scale
        if cross_patch:
            self.patch_qkv = nn.Linear(d, 3 * d)
            self.patch_out = nn.Linear(d, d)
            self.patch_norm = nn.LayerNorm(d)
            point_in += d
        self.point = _mlp(point_in, 2 * d, d)
        self.point_score = nn.Linear(d, 1)
        if cfg.pose_head == "regress":
            self.pool = _mlp(d, 2 * d, 2 * d)
            self.fc_q = nn.Linear(2 * d + 6, 4)
            self.fc_t = nn.Linear(2 * d + 6, 3)
        self.apply(_init_linear)
        if cfg.pose_head == "regress":  # start near the identity residual ...
            for fc in (self.fc_q, self.fc_t):
                nn.init.normal_(fc.weight, std=1e-3)
                nn.init.zeros_(fc.bias)
            with torch.no_grad():  # ... with dt = the weighted mean soft-correspondence offset
                self.fc_t.weight[:, 2 * d:2 * d + 3] = torch.eye(3)

    def forward(self, pts: torch.Tensor, rfeat: torch.Tensor, rvalid: torch.Tensor, pix: torch.Tensor,
                lidar_flat: torch.Tensor, lidar_xyz: torch.Tensor, lidar_valid: torch.Tensor,
                grid: tuple[int, int], radar_nbr: torch.Tensor, stage_index: torch.Tensor | None = None,
                lidar_xyz_t: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """One level on radar points ``pts`` (B, M, 3) warped by the current pose.

        rfeat (B, M, Cr) radar point features; rvalid (B, M); pix (B, M, 2) long (row, col)
        of ``pts`` at this stage; lidar_flat (B, Hs*Ws, Cl), lidar_xyz (B, Hs*Ws, 3),
        lidar_valid (B, Hs*Ws); grid (Hs, Ws); radar_nbr (B, M, kr) radar kNN indices;
        lidar_xyz_t (3, B*Hs*Ws) optional: lidar_xyz coordinate-major (levels on the same
        pixels share it).
        A full-resolution level passes its stage's features as lidar_flat (B, Hs'*Ws', C),
        without xyz, and ``stage_index`` (H*W,) long: the stage pixel under each pixel.
        Returns the residual (dq (B,4), dt (B,3)) and diagnostics.
        """
        cfg = self.cfg
        B, M, _ = pts.shape
        nbr, nbr_ok = window_knn(pts, pix, lidar_xyz, lidar_valid, grid, self.search_window, self.k, lidar_xyz_t)
        nbr_ok = nbr_ok & rvalid[..., None]
        l_xyz = _gather_rows(lidar_xyz, nbr)  # (B, M, k, 3)
        if stage_index is None:
            l_tok = _gather_rows(self.lidar_in(lidar_flat), nbr)  # (B, M, k, d), projected before the gather
        else:  # full resolution: each pixel's own xyz with the features of the stage pixel under it.
            # The linear layer splits over [xyz / scale, feats]: the feature columns are applied
            # at the stage's resolution (172, 680 and 2704 rows for stages 2, 1, 0 of the small
            # config, against M*k = 2400 gathered pixels), and the result is gathered d wide
            # instead of C wide (the same sum; part of the stop-22 gain, not timed alone)
            lin, norm = self.lidar_in
            proj = F.linear(lidar_flat, lin.weight[:, 3:], lin.bias)  # (B, Hs*Ws, d)
            l_tok = norm(_gather_rows(proj, stage_index[nbr]) + F.linear(l_xyz / cfg.xyz_scale, lin.weight[:, :3]))
        r_tok = self.radar_in(torch.cat([rfeat, pts / cfg.xyz_scale], -1))  # (B, M, d)
        off = l_xyz - pts[:, :, None]
        off4 = torch.cat([off, off.norm(dim=-1, keepdim=True)], -1)
        if self.two_way:
            # radar -> LiDAR: each radar point queries its k LiDAR pixels
            pe = self.pos_l(off4)
            kv = self.r2l_kv(l_tok + pe)
            att = _mha(self.r2l_q(r_tok)[:, :, None], kv[..., :self.d], kv[..., self.d:], nbr_ok[:, :, None],
                       self.heads).squeeze(2)
            r_hat = self.r2l_norm(r_tok + self.r2l_out(att))
            # LiDAR -> radar: each gathered LiDAR pixel j queries the kr radar points m near this
            # radar point i. The relative-position terms are linear, K_jm = W_k r_m + A_k (x_m - l_j),
            # V_jm = W_v r_m + A_v (x_m - l_j): the A_k l_j part is constant over m and drops out of
            # the softmax, A_v l_j comes out of the sum, so nothing is (B, M, k, kr, d) sized.
            # Both terms are linear, so they are computed on the M points and then gathered:
            # W_kv r_m + A (x_m - x_i) = [W_kv r + A x]_m - A x_i (the same numbers as projecting
            # the (B, M, kr, .) gathers, 8x fewer rows; 0.7-0.9 ms a frame less by per-module timing)
            pos = self.pos_r(pts)  # (B, M, 2d)
            kv = _gather_rows(self.l2r_kv(r_tok) + pos, radar_nbr) - pos[:, :, None]  # (B, M, kr, 2d)
            rn_ok = torch.gather(rvalid, 1, radar_nbr.reshape(B, -1)).view(radar_nbr.shape)  # (B, M, kr)
            att = _mha(self.l2r_q(l_tok), kv[..., :self.d], kv[..., self.d:], rn_ok[:, :, None], self.heads)
            att = att - F.linear(off, self.pos_r.weight[self.d:])  # + A_v (x_i - l_j), off = l_j - x_i
            l_hat = self.l2r_norm(l_tok + self.l2r_out(att))  # (B, M, k, d)
            # pair embeddings -> soft association over the k pixels
            e = self._pair(r_hat, [l_hat, l_tok, off4])
        else:
            # PWC-style cost volume: [radar feature, LiDAR feature, offset] per pair
            r_hat = r_tok
            e = self._pair(r_tok, [l_tok, off4])
        a = masked_softmax(self.pair_score(e).squeeze(-1), nbr_ok)  # (B, M, k)
        emb = (a[..., None] * e).sum(2)  # (B, M, d)
        corr = (a[..., None] * l_xyz).sum(2)  # (B, M, 3) soft correspondence
        ok = nbr_ok.any(-1)  # (B, M)
        off_c = corr - pts  # (B, M, 3) where the soft correspondence wants each point to go
        parts = [emb, r_hat, off_c, pts / cfg.xyz_scale]
        if self.cross_patch:
            parts.append(self._cross_patch(emb, ok, pix, grid))
        pf = self.point(torch.cat(parts, -1))
        score = self.point_score(pf).squeeze(-1)
        has = ok.any(-1)  # (B,)
        if cfg.pose_head == "regress":
            w = masked_softmax(score, ok)
            # RegFormer-style pooled feature, plus two weighted geometric moments of the soft
            # correspondences (mean offset; mean centred-position x offset, the small-angle
            # rotation signal) so the FC layers can read the motion off linearly
            wv = w[..., None]
            ctr = pts - (wv * pts).sum(1, keepdim=True)
            rot_moment = (wv * torch.cross(ctr, off_c, dim=-1)).sum(1) / cfg.xyz_scale
            moments = torch.cat([(wv * off_c).sum(1), rot_moment], -1)
            g = torch.cat([(wv * self.pool(pf)).sum(1), moments], -1)
            dq = quat_normalize(self.fc_q(g) + g.new_tensor([1.0, 0.0, 0.0, 0.0]))
            dt = self.fc_t(g)
        else:
            w = torch.sigmoid(score) * ok
            R, dt, _ = weighted_procrustes(pts, corr, w)
            dq = matrix_to_quat(R)
            w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
        ident = quat_identity(B, pts.device, pts.dtype)
        dq = torch.where(has[:, None], dq, ident)
        dt = torch.where(has[:, None], dt, torch.zeros_like(dt))
        return dq, dt, {"corr": corr, "ok": ok, "weights": w}

    def _pair(self, radar: torch.Tensor, per_pair: list[torch.Tensor]) -> torch.Tensor:
        """``pair(cat([radar expanded over the k pixels, *per_pair], -1))``: the first layer's
        radar columns applied once per point instead of k times (the same sum; the radar part is
        a third to a half of its inputs). radar (B, M, d), per_pair[i] (B, M, k, .) -> (B, M, k, d)."""
        first, act, last = self.pair
        w = first.weight
        h = F.linear(torch.cat(per_pair, -1), w[:, self.d:], first.bias) + F.linear(radar, w[:, :self.d])[:, :, None]
        return last(act(h))

    def _cross_patch(self, emb: torch.Tensor, ok: torch.Tensor, pix: torch.Tensor, grid: tuple[int, int]
                     ) -> torch.Tensor:
        """Patch tokens (mean of their points' embeddings), self-attention across patches,
        and each point gets its patch's output back. emb (B, M, d) -> (B, M, d)."""
        B, M, d = emb.shape
        gh, gw = self.patch_grid
        nph, npw = _ceil_div(grid[0], gh), _ceil_div(grid[1], gw)
        pid = (pix[..., 0] // gh).clamp(0, nph - 1) * npw + (pix[..., 1] // gw).clamp(0, npw - 1)  # (B, M)
        okf = ok.to(emb.dtype)[..., None]
        P = nph * npw
        tok = emb.new_zeros(B, P, d).scatter_add_(1, pid[..., None].expand(-1, -1, d), emb * okf)
        cnt = emb.new_zeros(B, P, 1).scatter_add_(1, pid[..., None], okf)
        tok = tok / cnt.clamp_min(1.0)
        # only the occupied patches matter: compact them (at most M of them) for the attention
        occ = cnt.squeeze(-1) > 0  # (B, P)
        n_occ = int(occ.sum(-1).max().item()) if occ.numel() else 0
        n_occ = max(n_occ, 1)
        order = torch.argsort((~occ).to(torch.int8), dim=1, stable=True)[:, :n_occ]  # occupied first
        t = torch.gather(tok, 1, order[..., None].expand(-1, -1, d))
        t_ok = torch.gather(occ, 1, order)
        heads = self.cfg.cross_patch_heads
        dh = d // heads
        qkv = self.patch_qkv(t).view(B, n_occ, 3, heads, dh).permute(2, 0, 3, 1, 4)
        logits = (qkv[0] @ qkv[1].transpose(-1, -2)) * dh ** -0.5
        logits = logits.masked_fill(~t_ok[:, None, None, :], NEG_INF)
        out = (softmax(logits, -1) @ qkv[2]).transpose(1, 2).reshape(B, n_occ, d)
        out = self.patch_norm(t + self.patch_out(out))
        back = emb.new_zeros(B, P, d).scatter(1, order[..., None].expand(-1, -1, d), out)
        return torch.gather(back, 1, pid[..., None].expand(-1, -1, d))


# -- the network ----------------------------------------------------------------------------


class CMRNet(nn.Module):
    """Cross-modal LiDAR-radar registration; see the module docstring for the architecture."""

    def __init__(self, cfg: CMRModelConfig):
        super().__init__()
        self.cfg = cfg
        geo_in = 3
        self.lidar_geo = SwinEncoder(geo_in, cfg)
        self.radar_geo = SwinEncoder(geo_in + (1 if cfg.use_doppler else 0), cfg)
        if cfg.use_intensity:
            self.lidar_int = SwinEncoder(1, cfg)
            self.radar_int = SwinEncoder(1, cfg)
        # both radar branches in one pass (not a module: it holds no weights of its own)
        self._radar_branches = GroupedSparseSwin([self.radar_geo, self.radar_int]) if cfg.use_intensity else None
        mult = 2 if cfg.use_intensity else 1
        ph, pw = cfg.patch_size
        self.stage_factor = [(ph * 2 ** s, pw * 2 ** s) for s in range(len(cfg.channels))]
        self.levels = nn.ModuleList()
        for lvl in range(cfg.n_levels):
            s = cfg.level_stage(lvl)
            c = cfg.channels[s]
            window = grid = None
            if self._full_resolution(lvl):  # same patch footprint, in full-resolution pixels
                fh, fw = self.stage_factor[s]
                window, grid = cfg.full_resolution_search_window, (cfg.patch_grid[0] * fh, cfg.patch_grid[1] * fw)
            self.levels.append(AssociationLevel(cfg, lvl, lidar_dim=mult * c + 3,
                                                radar_dim=mult * c + (1 if cfg.use_intensity else 0),
                                                two_way=lvl == 0, cross_patch=lvl > 0,
                                                search_window=window, patch_grid=grid))

    # -- helpers --------------------------------------------------------------------------

    def _full_resolution(self, level: int) -> bool:
        """Whether pose ``level`` registers to the full-resolution LiDAR pixels."""
        return self.cfg.level_is_full_resolution(level)

    def _check(self, batch: dict[str, torch.Tensor], key: str) -> None:
        H, W = batch[key].shape[-2:]
        if (H, W) != tuple(self.cfg.image_size):
            raise ValueError(f"{key}: image {H}x{W}, the model was built for {tuple(self.cfg.image_size)}")

    @staticmethod
    def _row_elevation(geometry: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Per-row mean elevation (rad) of the valid LiDAR pixels, (B, H); empty rows are
        interpolated linearly between (or held beyond) the nearest rows that have pixels.
        This is the projection's row model: no ring table needs to be configured."""
        x, y, z = geometry[:, 0], geometry[:, 1], geometry[:, 2]
        m = mask[:, 0].to(geometry.dtype)
        r = torch.sqrt(x * x + y * y + z * z).clamp_min(1e-6)
        elev = torch.asin((z / r).clamp(-1.0, 1.0))
        cnt = m.sum(-1)
        mean = (elev * m).sum(-1) / cnt.clamp_min(1.0)  # (B, H)
        known = cnt > 0
        B, H = mean.shape
        idx = torch.arange(H, device=mean.device).expand(B, H)
        prev = torch.where(known, idx, torch.full_like(idx, -1)).cummax(1).values
        nxt = torch.where(known, idx, torch.full_like(idx, H)).flip(1).cummin(1).values.flip(1)
        has_prev, has_next = prev >= 0, nxt < H
        vp = torch.gather(mean, 1, prev.clamp(0, H - 1))
        vn = torch.gather(mean, 1, nxt.clamp(0, H - 1))
        frac = (idx - prev).to(mean.dtype) / (nxt - prev).clamp_min(1).to(mean.dtype)
        interp = vp + (vn - vp) * frac
        out = torch.where(has_prev & has_next, interp, torch.where(has_prev, vp, vn))
        # no LiDAR pixel at all: a nominal, evenly spaced table (15 deg .. -25 deg)
        default = torch.linspace(math.radians(15.0), math.radians(-25.0), H, device=mean.device, dtype=mean.dtype)
        return torch.where(known.any(1, keepdim=True), out, default.expand(B, H))

    def _project(self, pts: torch.Tensor, row_elev: torch.Tensor) -> torch.Tensor:
        """Full-resolution (row, col) (B, M, 2) long of points (B, M, 3), preprocess.py's convention:
        col = floor((pi - atan2(y, x)) / (2 pi / W)) mod W, row = nearest row elevation."""
        H, W = self.cfg.image_size
        phi = torch.atan2(pts[..., 1], pts[..., 0])
        col = torch.floor((math.pi - phi) / (2.0 * math.pi / W)).long() % W
        r = pts.norm(dim=-1).clamp_min(1e-6)
        elev = torch.asin((pts[..., 2] / r).clamp(-1.0, 1.0))
        row = (elev[..., None] - row_elev[:, None, :]).abs().argmin(-1)
        return torch.stack([row, col], -1)

    def _stage_pix(self, pix: torch.Tensor, stage: int) -> torch.Tensor:
        fh, fw = self.stage_factor[stage]
        return torch.stack([pix[..., 0] // fh, pix[..., 1] // fw], -1)

    def _masked_xyz_pyramid(self, xyz: torch.Tensor, mask: torch.Tensor, shapes: list[tuple[int, int]]
                            ) -> list[torch.Tensor]:
        out = []
        m = mask.to(xyz.dtype)
        H, W = xyz.shape[-2:]
        for (fh, fw), (Hs, Ws) in zip(self.stage_factor, shapes, strict=True):
            pad = (0, Ws * fw - W, 0, Hs * fh - H)
            s = F.avg_pool2d(F.pad(xyz * m, pad), (fh, fw))
            c = F.avg_pool2d(F.pad(m, pad), (fh, fw))
            # contiguous (B, Hs, Ws, 3): the levels gather rows of it every radar frame, and
            # index_select over rows strided by Hs*Ws ran ~20x slower (1.9 ms a level, measured)
            out.append((s / c.clamp_min(1e-6)).permute(0, 2, 3, 1).contiguous())
        return out

    # -- public API -----------------------------------------------------------------------

    def encode_lidar(self, batch: dict[str, torch.Tensor]) -> LidarFeatures:
        """Both LiDAR branches at all stages; independent of the prior (cache per teach node)."""
        self._check(batch, "lidar_geometry")
        geo = batch["lidar_geometry"].float()
        mask = batch["lidar_mask"].bool()
        g_feats, masks = self.lidar_geo(geo / self.cfg.xyz_scale, mask)
        i_feats = None
        if self.cfg.use_intensity:
            i_feats, _ = self.lidar_int(batch["lidar_intensity"].float(), mask)
        shapes = [tuple(v.shape[1:3]) for v in masks]
        xyz = self._masked_xyz_pyramid(geo, mask, shapes)
        # the pixels' own xyz: the full-resolution levels' and the plane steps' targets
        full_valid = mask[:, 0] & torch.isfinite(geo).all(1)
        full_xyz = torch.where(full_valid[:, None], geo, torch.zeros_like(geo)).permute(0, 2, 3, 1).contiguous()
        return LidarFeatures(geometry=g_feats, intensity=i_feats, xyz=xyz, valid=masks,
                             row_elevation=self._row_elevation(geo, mask), image_size=tuple(geo.shape[-2:]),
                             full_xyz=full_xyz, full_valid=full_valid)

    def plane_neighbours(self, lidar: LidarFeatures, valid: torch.Tensor, plane: PlaneRefineSettings,
                         full_xyz_t: torch.Tensor | None = None
                         ) -> Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """For the plane steps: points (B, M, 3) -> their ``plane.k`` nearest full-resolution
        LiDAR pixels in a ``plane.window`` around their projection (B, M, k, 3) and which exist
        (B, M, k; none for an invalid point). ``full_xyz_t``: the levels' coordinate-major copy."""
        if lidar.full_xyz is None:
            raise ValueError("LiDAR features without full-resolution xyz (made before the plane steps existed)")
        B, Hf, Wf = lidar.full_valid.shape
        f_xyz, f_val = lidar.full_xyz.reshape(B, Hf * Wf, 3), lidar.full_valid.reshape(B, Hf * Wf)

        def neighbours(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            nbr, nbr_ok = window_knn(p, self._project(p, lidar.row_elevation), f_xyz, f_val, (Hf, Wf),
                                     plane.window, plane.k, full_xyz_t)
            return _gather_rows(f_xyz, nbr), nbr_ok & valid[..., None]

        return neighbours

    def forward(self, batch: dict[str, torch.Tensor], plane: PlaneRefineSettings | None = None) -> CMROutput:
        return self.forward_radar(self.encode_lidar(batch), batch, plane)

    def forward_radar(self, lidar: LidarFeatures, batch: dict[str, torch.Tensor],
                      plane: PlaneRefineSettings | None = None) -> CMROutput:
        """Radar branch + association + progressive refinement against cached LiDAR features.

        ``plane``: point-to-plane Gauss-Newton steps on the final pose (``cmr/plane.py``, beyond
        the paper; weight-free, so any checkpoint takes them). The
        levels' ``poses`` stay the network's; ``T`` is the refined pose."""
        cfg = self.cfg
        self._check(batch, "radar_geometry")
        rmask = batch["radar_mask"].bool()
        rgeo = batch["radar_geometry"].float() / cfg.xyz_scale
        if cfg.use_doppler:
            rgeo = torch.cat([rgeo, batch["radar_doppler"].float()], 1)
        # sparse evaluation of the radar Swin branches: only the radar's valid pixels (exact)
        plan = self.radar_geo.sparse_plan(rmask)  # shared by both radar branches
        if self._radar_branches is not None:
            # geometry and intensity evaluated together; each stage's channels [f_geo, f_int]
            geo, inten = self._radar_branches.forward_sparse([rgeo, batch["radar_intensity"].float()], plan)
            r_stages = [SparseStage(torch.cat([g.feats, i.feats], -1), g.coords, g.valid, g.idmap, g.grid)
                        for g, i in zip(geo, inten, strict=True)]
        else:
            r_stages = self.radar_geo.forward_sparse(rgeo, rmask, plan)

        pts0 = batch["radar_points"].float()
        rvalid = batch["radar_point_valid"].bool()
        if pts0.shape[1] == 0:  # no radar point at all: one invalid dummy keeps every shape non-empty
            pts0 = pts0.new_zeros(pts0.shape[0], 1, 3)
            rvalid = rvalid.new_zeros(rvalid.shape[0], 1)
        B, M, _ = pts0.shape
        if lidar.batch_size != B:
            raise ValueError(f"LiDAR features for batch {lidar.batch_size}, radar batch {B}")
        pts0 = torch.where(rvalid[..., None], pts0, torch.zeros_like(pts0))
        pvals = batch["radar_point_values"].float().reshape(B, -1, 1)
        if pvals.shape[1] != M:  # the M = 0 dummy
            pvals = pvals.new_zeros(B, M, 1)
        pvals = pvals * rvalid[..., None]
        row_elev = lidar.row_elevation
        pix0 = self._project(pts0, row_elev)
        # radar kNN (3-D, at the prior; includes the point itself), shared by all levels
        radar_nbr = radar_knn(pts0, rvalid, min(cfg.radar_neighbours, M))

        q = quat_identity(B, pts0.device, pts0.dtype)
        t = pts0.new_zeros(B, 3)
        poses: list[tuple[torch.Tensor, torch.Tensor]] = []
        info: dict[str, torch.Tensor] = {}
        pts = pts0
        full_xyz_t = None
        for lvl, level in enumerate(self.levels):
            s = cfg.level_stage(lvl)
            Hs, Ws = lidar.valid[s].shape[1:3]
            # radar point features: their own pixel (at the prior) in the radar maps
            rp = self._stage_pix(pix0, s)
            rfeat = r_stages[s].lookup(rp)
            if cfg.use_intensity:  # + the point's own pseudo intensity
                rfeat = torch.cat([rfeat, pvals], -1)
            # LiDAR pixel channel [xyz / scale, f_geo (, f_int)] at this stage, or at full
            # resolution: each pixel's own xyz with the features of the stage pixel under it
            feats = [lidar.geometry[s]] + ([lidar.intensity[s]] if lidar.intensity is not None else [])
            full = self._full_resolution(lvl)
            stage_index = None
            if full:
                if lidar.full_xyz is None:
                    raise ValueError("LiDAR features without full-resolution xyz: encode_lidar of another config")
                Hf, Wf = lidar.full_valid.shape[1:3]
                fh, fw = self.stage_factor[s]
                rows = torch.arange(Hf, device=pts0.device) // fh
                cols = torch.arange(Wf, device=pts0.device) // fw
                stage_index = (rows[:, None] * Ws + cols[None, :]).reshape(-1)  # full pixel -> stage pixel
                lflat = torch.cat(feats, -1).reshape(B, Hs * Ws, -1)  # the level adds the own xyz
                Hs, Ws = Hf, Wf
                lxyz_img, lval_img = lidar.full_xyz, lidar.full_valid
            else:
                lxyz_img, lval_img = lidar.xyz[s], lidar.valid[s]
                lflat = torch.cat([lxyz_img / cfg.xyz_scale] + feats, -1).reshape(B, Hs * Ws, -1)
            lxyz = lxyz_img.reshape(B, Hs * Ws, 3)
            lval = lval_img.reshape(B, Hs * Ws)
            lxyz_t = None
            if full:  # the full-resolution levels share one coordinate-major copy
                if full_xyz_t is None:
                    full_xyz_t = lxyz.permute(2, 0, 1).reshape(3, B * Hs * Ws)
                lxyz_t = full_xyz_t
            if lvl > 0:
                qw, tw = (q.detach(), t.detach()) if cfg.detach_between_levels else (q, t)
                pts = transform_points(qw, tw, pts0)
            pix = self._project(pts, row_elev)
            if not full:
                pix = self._stage_pix(pix, s)
            dq, dt, info = level(pts, rfeat, rvalid, pix, lflat, lxyz, lval, (Hs, Ws), radar_nbr, stage_index,
                                 lxyz_t)
            q, t = compose_pose(dq, dt, q, t)
            q = quat_normalize(q)
            poses.append((q, t))

        ok = info.get("ok", rvalid)
        w = info.get("weights", torch.zeros_like(pts0[..., 0]))
        R = quat_to_matrix(q)
        plane_points = None
        if plane is not None and plane.iterations > 0:
            neighbours = self.plane_neighbours(lidar, rvalid, plane, full_xyz_t)
            R, t, plane_points = plane_refine(pts0, rvalid, w, R, t, neighbours, plane)
        final = pts0 @ R.transpose(1, 2) + t[:, None]
        if "corr" in info:
            res_pt = (final - info["corr"]).norm(dim=-1)
            residual = (w * res_pt * ok).sum(-1) / (w * ok).sum(-1).clamp_min(1e-12)
        else:
            residual = pts0.new_zeros(B)
        T = torch.zeros(B, 4, 4, dtype=R.dtype, device=R.device)
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
        return CMROutput(poses=poses, T=T, residual=residual, valid_points=ok.sum(-1), weights=w,
                         plane_points=plane_points)
