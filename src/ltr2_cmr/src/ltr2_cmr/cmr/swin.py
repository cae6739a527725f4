"""The Swin encoder of the CMR network (``SwinEncoder``) and its sparse evaluation.

Windowed self-attention with a relative position bias, Swin blocks alternating W-MSA and
SW-MSA, patch merging, and the valid-pixels-only path (``SwinEncoder.sparse_plan``,
``forward_sparse``) that the radar branches use; see ``model.py``'s docstring, items 1 and 3.
Its own module, below both the network (``model.py``) and the grouped radar pass
(``grouped.py``), so that each of those imports the encoder and neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import CMRModelConfig
from .geometry import window_partition, window_reverse

__all__ = ["NEG_INF", "PatchMerging", "SparsePlan", "SparseStage", "SwinBlock", "SwinEncoder", "WindowAttention",
           "softmax"]

#: additive attention mask for blank keys: large but finite, so an all-blank row stays finite
NEG_INF = -1.0e4


def softmax(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax written out: torch's CPU kernel is ~6x slower on the short rows used here (8-16
    entries: k neighbours, window pixels), and ``exp`` of a hugely negative number (a masked
    entry) takes a ~50x slower underflow path, so the shifted logits are clamped at -60
    first (a weight of e^-60 ~ 1e-26: still no leak worth the name)."""
    e = (x - x.amax(dim, keepdim=True)).clamp_min(-60.0).exp()
    return e / e.sum(dim, keepdim=True)


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def _gather_rows(flat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """flat (B, P, C), idx (B, ...) long in [0, P) -> (B, ..., C) (index_select: faster than gather)."""
    B, P, C = flat.shape
    off = (torch.arange(B, device=idx.device) * P).view((B,) + (1,) * (idx.dim() - 1))
    return flat.reshape(B * P, C).index_select(0, (idx + off).reshape(-1)).view(idx.shape + (C,))


# -- Swin encoder -------------------------------------------------------------------------


class WindowAttention(nn.Module):
    """Multi-head self-attention inside (wh x ww) windows with a relative position bias."""

    def __init__(self, dim: int, heads: int, wh: int, ww: int):
        super().__init__()
        self.heads, self.wh, self.ww = heads, wh, ww
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.rel_bias = nn.Parameter(torch.zeros((2 * wh - 1) * (2 * ww - 1), heads))
        nn.init.trunc_normal_(self.rel_bias, std=0.02)
        coords = torch.stack(torch.meshgrid(torch.arange(wh), torch.arange(ww), indexing="ij")).flatten(1)
        rel = coords[:, :, None] - coords[:, None, :]
        index = (rel[0] + wh - 1) * (2 * ww - 1) + (rel[1] + ww - 1)
        self.register_buffer("rel_index", index, persistent=False)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """Dense windows: x (Bw, N, C); bias (Bw, N, N) additive (blank keys, shifted regions)."""
        N = x.shape[1]
        rel = self.rel_bias[self.rel_index.view(-1)].view(N, N, self.heads).permute(2, 0, 1)
        return self.attend(x, rel[None] + bias[:, None])

    def attend(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """x (Bw, N, C); bias (Bw, heads or 1, N, N) additive, relative position bias included."""
        Bw, N, C = x.shape
        qkv = self.qkv(x).view(Bw, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = (q * self.scale) @ k.transpose(-2, -1) + bias
        out = softmax(attn, dim=-1) @ v
        return self.proj(out.transpose(1, 2).reshape(Bw, N, C))


class SwinBlock(nn.Module):
    """LN -> (S)W-MSA -> residual, LN -> MLP -> residual (paper eq. of the feature block)."""

    def __init__(self, dim: int, heads: int, hw: tuple[int, int], window: int, shift: int, mlp_ratio: float):
        super().__init__()
        H, W = hw
        self.wh, self.ww = min(window, H), min(window, W)
        self.sh = shift if (shift and H > window) else 0
        self.sw = shift if (shift and W > window) else 0
        self.Hp, self.Wp = _ceil_div(H, self.wh) * self.wh, _ceil_div(W, self.ww) * self.ww
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads, self.wh, self.ww)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = _mlp(dim, int(dim * mlp_ratio), dim)
        region = torch.zeros(1, self.Hp, self.Wp, 1)
        if self.sh or self.sw:  # Swin's shifted-window region mask: no attention across a wrap seam
            hs = (slice(0, -self.wh), slice(-self.wh, -self.sh), slice(-self.sh, None)) if self.sh else (slice(None),)
            ws = (slice(0, -self.ww), slice(-self.ww, -self.sw), slice(-self.sw, None)) if self.sw else (slice(None),)
            cnt = 0
            for h in hs:
                for w in ws:
                    region[:, h, w, :] = cnt
                    cnt += 1
        rw = window_partition(region, self.wh, self.ww).squeeze(-1)  # (nW, N)
        shift_bias = (rw[:, None, :] != rw[:, :, None]).float() * NEG_INF
        self.register_buffer("shift_bias", shift_bias, persistent=False)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """x (B, H, W, C), valid (B, H, W) bool -> (B, H, W, C)."""
        B, H, W, C = x.shape
        h = self.norm1(x)
        if (self.Hp, self.Wp) != (H, W):
            h = F.pad(h, (0, 0, 0, self.Wp - W, 0, self.Hp - H))
            valid = F.pad(valid, (0, self.Wp - W, 0, self.Hp - H))
        if self.sh or self.sw:
            h = torch.roll(h, (-self.sh, -self.sw), (1, 2))
            valid = torch.roll(valid, (-self.sh, -self.sw), (1, 2))
        hw = window_partition(h, self.wh, self.ww)  # (B*nW, N, C)
        vw = window_partition(valid[..., None], self.wh, self.ww).squeeze(-1)  # (B*nW, N)
        nW, N = self.shift_bias.shape[0], self.wh * self.ww
        key_bias = (~vw).float().mul(NEG_INF).view(B, nW, 1, N)
        bias = (key_bias + self.shift_bias[None]).view(B * nW, N, N)
        h = window_reverse(self.attn(hw, bias), self.wh, self.ww, self.Hp, self.Wp)
        if self.sh or self.sw:
            h = torch.roll(h, (self.sh, self.sw), (1, 2))
        x = x + h[:, :H, :W]
        return x + self.mlp(self.norm2(x))

    def sparse_plan(self, grid: _SparseGrid, device: torch.device) -> _WindowPlan:
        """Where each valid pixel of ``grid`` goes in this block's windows (mask-only work,
        shared by every encoder with the same geometry). A token's window is
        ``floor((row - shift) / wh), floor((col - shift) / ww)`` (the rolled, region-masked
        partition of the dense block), its slot ``(row - shift) mod wh, (col - shift) mod ww``;
        only the occupied windows are built."""
        B, N = grid.valid.shape
        r, c = grid.coords[..., 0] - self.sh, grid.coords[..., 1] - self.sw
        wr, wc = r // self.wh, c // self.ww  # numpy's // floors, as the shifted partition needs
        o_r, o_c = (1 if self.sh else 0), (1 if self.sw else 0)
        n_wr, n_wc = _ceil_div(grid.H, self.wh) + o_r, _ceil_div(grid.W, self.ww) + o_c
        wins = _SparseGrid.from_children((wr + o_r) * n_wc + (wc + o_c), grid.valid, n_wr, n_wc)
        S = self.wh * self.ww
        slot = wins.child_token * S + (r - wr * self.wh) * self.ww + (c - wc * self.ww)  # (B, N)
        fwd = _inverse_index(slot, grid.valid, wins.n * S, N)  # (B, nW*S), N = blank slot
        bias = _to_torch((fwd == N) * np.float32(NEG_INF), device).view(B * wins.n, 1, S).expand(-1, S, -1)
        return _WindowPlan(fwd=_to_torch(fwd, device), back=_to_torch(slot, device), bias=bias, n_windows=wins.n)

    def forward_sparse(self, x: torch.Tensor, plan: _WindowPlan) -> torch.Tensor:
        """The same block on the valid pixels only, x (B, N, C) tokens: exactly the dense
        block's output at valid pixels (blank keys are masked there, so only valid pixels
        interact)."""
        B, N, C = x.shape
        S = self.wh * self.ww
        h = _gather_rows(F.pad(self.norm1(x), (0, 0, 0, 1)), plan.fwd)  # (B, nW*S, C), blank slots zero
        out = self.attn(h.view(B * plan.n_windows, S, C), plan.bias).view(B, plan.n_windows * S, C)
        x = x + _gather_rows(out, plan.back)
        return x + self.mlp(self.norm2(x))


class PatchMerging(nn.Module):
    """2 x 2 neighbourhood -> LN -> Linear; a merged pixel is valid if any of its four is."""

    def __init__(self, dim: int, dim_out: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * dim)
        self.reduce = nn.Linear(4 * dim, dim_out, bias=False)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, H, W, C = x.shape
        if H % 2 or W % 2:
            x = F.pad(x, (0, 0, 0, W % 2, 0, H % 2))
            valid = F.pad(valid, (0, W % 2, 0, H % 2))
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
        v = valid[:, 0::2, 0::2] | valid[:, 1::2, 0::2] | valid[:, 0::2, 1::2] | valid[:, 1::2, 1::2]
        return self.reduce(self.norm(x)), v


class SwinEncoder(nn.Module):
    """Patch embedding + Swin stages; returns per-stage features (B, Hs, Ws, Cs) and masks."""

    def __init__(self, in_ch: int, cfg: CMRModelConfig):
        super().__init__()
        ph, pw = cfg.patch_size
        self.patch = (ph, pw)
        self.embed = nn.Conv2d(in_ch + 1, cfg.channels[0], kernel_size=(ph, pw), stride=(ph, pw))
        self.embed_norm = nn.LayerNorm(cfg.channels[0])
        H, W = _ceil_div(cfg.image_size[0], ph), _ceil_div(cfg.image_size[1], pw)
        self.stages = nn.ModuleList()
        self.merges = nn.ModuleList()
        for s, (c, d, nh) in enumerate(zip(cfg.channels, cfg.depths, cfg.heads, strict=True)):
            blocks = nn.ModuleList([
                SwinBlock(c, nh, (H, W), cfg.window, cfg.shift if i % 2 else 0, cfg.mlp_ratio) for i in range(d)
            ])
            self.stages.append(blocks)
            if s + 1 < len(cfg.channels):
                self.merges.append(PatchMerging(c, cfg.channels[s + 1]))
                H, W = _ceil_div(H, 2), _ceil_div(W, 2)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Dense: x (B, C, H, W) (zeroed where blank here), mask (B, 1, H, W) bool ->
        per stage features (B, Hs, Ws, Cs), zero at blank pixels, and masks (B, Hs, Ws)."""
        ph, pw = self.patch
        B, _, H, W = x.shape
        pad = (0, (-W) % pw, 0, (-H) % ph)
        m = mask.to(x.dtype)
        inp = F.pad(torch.cat([x * m, m], 1), pad)
        valid = F.max_pool2d(F.pad(m, pad), (ph, pw)).squeeze(1) > 0
        f = self.embed_norm(self.embed(inp).permute(0, 2, 3, 1)) * valid[..., None]
        feats, masks = [], []
        for s, blocks in enumerate(self.stages):
            for blk in blocks:
                f = blk(f, valid) * valid[..., None]
            feats.append(f)
            masks.append(valid)
            if s < len(self.merges):
                f, valid = self.merges[s](f, valid)
                f = f * valid[..., None]
        return feats, masks

    def sparse_plan(self, mask: torch.Tensor) -> SparsePlan:
        """All the mask-only bookkeeping of ``forward_sparse`` (pixel -> token grids, window
        and merge layouts per stage). Encoders built from the same config share a plan, so
        the radar's geometry and intensity branches compute it once per frame.

        Built in numpy on the CPU and handed over as tensors at the end: it is a few hundred
        small integer operations on ~300 pixels, where torch's per-op dispatch dominates
        (3.7 ms a frame in torch, 1.7 ms in numpy, measured with v4)."""
        ph, pw = self.patch
        B, _, H, W = mask.shape
        dev = mask.device
        H0, W0 = _ceil_div(H, ph), _ceil_div(W, pw)
        pix, pix_ok = _compact(mask.reshape(B, H * W).bool().cpu().numpy())  # (B, P)
        pr, pc = pix // W, pix % W
        grid = _SparseGrid.from_children((pr // ph) * W0 + pc // pw, pix_ok, H0, W0)
        plan = SparsePlan(pix=_to_torch(pix, dev), pix_ok=_to_torch(pix_ok, dev),
                          sub=_to_torch((pr % ph) * pw + (pc % pw), dev), pix_token=_to_torch(grid.child_token, dev))
        for s, blocks in enumerate(self.stages):
            wins: dict[tuple[int, int, int, int], _WindowPlan] = {}
            for blk in blocks:
                key = (blk.wh, blk.ww, blk.sh, blk.sw)
                if key not in wins:
                    wins[key] = blk.sparse_plan(grid, dev)
            merge = nxt = None
            if s < len(self.merges):
                r, c = grid.coords[..., 0], grid.coords[..., 1]
                Hn, Wn = _ceil_div(grid.H, 2), _ceil_div(grid.W, 2)
                nxt = _SparseGrid.from_children((r // 2) * Wn + c // 2, grid.valid, Hn, Wn)
                slot = nxt.child_token * 4 + (r % 2) + 2 * (c % 2)  # PatchMerging's concatenation order
                merge = _to_torch(_inverse_index(slot, grid.valid, nxt.n * 4, grid.n), dev)
            plan.stages.append(_StagePlan(coords=_to_torch(grid.coords, dev), valid=_to_torch(grid.valid, dev),
                                          idmap=_to_torch(grid.idmap, dev), H=grid.H, W=grid.W,
                                          windows=wins, merge=merge))
            grid = nxt
        return plan

    def embed_sparse(self, x: torch.Tensor, plan: SparsePlan) -> torch.Tensor:
        """The patch embedding (conv) of the valid pixels, before its norm: (B, N0, C0) stage-0
        tokens. x (B, C, H, W)."""
        ph, pw = self.patch
        B, cin, H, W = x.shape
        vals = _gather_rows(x.reshape(B, cin, H * W).transpose(1, 2), plan.pix)  # (B, P, cin)
        vals = torch.cat([vals, torch.ones_like(vals[..., :1])], -1) * plan.pix_ok[..., None].to(x.dtype)
        wt = self.embed.weight.permute(2, 3, 0, 1).reshape(ph * pw, -1, cin + 1)  # (ph*pw, C0, cin+1)
        contrib = torch.einsum("bpi,bpoi->bpo", vals, wt[plan.sub])  # (B, P, C0)
        c0 = contrib.shape[-1]
        tok = x.new_zeros(B, plan.stages[0].n, c0).scatter_add_(1, plan.pix_token[..., None].expand(-1, -1, c0),
                                                                contrib)
        return tok + self.embed.bias

    def forward_sparse(self, x: torch.Tensor, mask: torch.Tensor, plan: SparsePlan | None = None
                       ) -> list[SparseStage]:
        """The same encoder evaluated on the valid pixels only (for the sparse radar images):
        equal to ``forward`` at every valid pixel of every stage, at a cost that scales with
        the number of valid pixels instead of the image size. x (B, C, H, W), mask (B, 1, H, W)."""
        plan = plan or self.sparse_plan(mask)
        B = x.shape[0]
        f = self.embed_norm(self.embed_sparse(x, plan)) * plan.stages[0].valid[..., None]
        out: list[SparseStage] = []
        for s, blocks in enumerate(self.stages):
            sp = plan.stages[s]
            vm = sp.valid[..., None].to(f.dtype)
            for blk in blocks:
                f = blk.forward_sparse(f, sp.windows[(blk.wh, blk.ww, blk.sh, blk.sw)]) * vm
            out.append(SparseStage(f, sp.coords, sp.valid, sp.idmap, (sp.H, sp.W)))
            if sp.merge is not None:
                nxt = plan.stages[s + 1]
                C = f.shape[-1]
                cat = _gather_rows(F.pad(f, (0, 0, 0, 1)), sp.merge).view(B, nxt.n, 4 * C)
                merge = self.merges[s]
                f = merge.reduce(merge.norm(cat)) * nxt.valid[..., None]
        return out


def _to_torch(a: np.ndarray, device: torch.device) -> torch.Tensor:
    """A plan array as a tensor (zero-copy on the CPU)."""
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def _inverse_index(slot: np.ndarray, ok: np.ndarray, size: int, blank: int) -> np.ndarray:
    """slot (B, N) distinct targets in [0, size) for the ``ok`` entries -> (B, size) int64: the
    entry that went to each target, ``blank`` where none did."""
    inv = np.full((slot.shape[0], size), blank, dtype=np.int64)
    b, j = np.nonzero(ok)
    inv[b, slot[b, j]] = j
    return inv


def _compact(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """occ (B, L) bool -> (indices (B, N), valid (B, N)): the occupied positions first (in
    increasing order), N = the largest count in the batch (at least 1). The indices past a
    row's count are 0: they belong to invalid entries, which every user masks."""
    counts = occ.sum(1)
    n = max(int(counts.max()) if occ.size else 0, 1)
    order = np.zeros((occ.shape[0], n), dtype=np.int64)
    for b, row in enumerate(occ):  # one flatnonzero per row: far cheaper than a full argsort
        idx = np.flatnonzero(row)
        order[b, :idx.size] = idx
    return order, np.arange(n) < counts[:, None]


@dataclass
class _SparseGrid:
    """Occupied cells of an (H, W) grid as a compact token list (numpy, while a plan is built)."""

    coords: np.ndarray  #: (B, N, 2) int64 (row, col)
    valid: np.ndarray  #: (B, N) bool
    idmap: np.ndarray  #: (B, H * W) int64 token index per cell, -1 where empty
    child_token: np.ndarray  #: (B, P) token index of each child (0 for invalid children)
    H: int
    W: int

    @property
    def n(self) -> int:
        return self.coords.shape[1]

    @staticmethod
    def from_children(parent: np.ndarray, child_ok: np.ndarray, H: int, W: int) -> _SparseGrid:
        B = parent.shape[0]
        parent = np.where(child_ok, parent, 0)
        rows = np.arange(B)[:, None]
        occ = np.zeros((B, H * W), dtype=bool)
        b, j = np.nonzero(child_ok)
        occ[b, parent[b, j]] = True  # a cell is occupied if any valid child falls in it
        order, valid = _compact(occ)
        idmap = np.full((B, H * W), -1, dtype=np.int64)
        b, j = np.nonzero(valid)
        idmap[b, order[b, j]] = j
        child = idmap[rows, parent].clip(min=0)
        coords = np.stack([order // W, order % W], -1)
        return _SparseGrid(coords, valid, idmap, child, H, W)


@dataclass
class _WindowPlan:
    fwd: torch.Tensor  #: (B, nW * S) token feeding each window slot (N: blank slot)
    back: torch.Tensor  #: (B, N) window slot of each token
    bias: torch.Tensor  #: (B * nW, S, S) additive key mask
    n_windows: int


@dataclass
class _StagePlan:
    coords: torch.Tensor  #: (B, N, 2) long (row, col) of the stage's tokens
    valid: torch.Tensor  #: (B, N) bool
    idmap: torch.Tensor  #: (B, H * W) long token index per pixel, -1 where blank
    H: int
    W: int
    windows: dict  #: (wh, ww, sh, sw) -> _WindowPlan
    merge: torch.Tensor | None  #: (B, N_next * 4) token feeding each merge slot (N: blank)

    @property
    def n(self) -> int:
        return self.coords.shape[1]


@dataclass
class SparsePlan:
    """Mask-only layout of a sparse encoding (see ``SwinEncoder.sparse_plan``)."""

    pix: torch.Tensor  #: (B, P) flat index of each valid full-resolution pixel
    pix_ok: torch.Tensor  #: (B, P)
    sub: torch.Tensor  #: (B, P) position inside its patch
    pix_token: torch.Tensor  #: (B, P) stage-0 token of each pixel
    stages: list = field(default_factory=list)  #: _StagePlan per stage


@dataclass
class SparseStage:
    """One stage of a sparse (valid-pixels-only) encoding."""

    feats: torch.Tensor  #: (B, N, C), zero for invalid tokens
    coords: torch.Tensor  #: (B, N, 2) long (row, col) at this stage
    valid: torch.Tensor  #: (B, N) bool
    idmap: torch.Tensor  #: (B, Hs * Ws) token per pixel, -1 where blank
    grid: tuple[int, int]

    def lookup(self, pix: torch.Tensor) -> torch.Tensor:
        """Features at stage pixels pix (B, M, 2) long; zero where the pixel is blank."""
        Hs, Ws = self.grid
        flat = pix[..., 0].clamp(0, Hs - 1) * Ws + pix[..., 1].clamp(0, Ws - 1)
        tok = torch.gather(self.idmap, 1, flat)
        f = torch.gather(self.feats, 1, tok.clamp_min(0)[..., None].expand(-1, -1, self.feats.shape[-1]))
        return f * (tok >= 0)[..., None].to(f.dtype)
