"""The self-supervised fine-tuning losses (paper Sec. III-E, eq. 16-17) and the anchor term.

Two radar frames tracked to the same teach node, both mapped into that node's LiDAR frame by
the network's outputs (``x = T p``):

- ``geometric_loss`` (eq. 16): mean squared distance of nearest-neighbour pairs between the two
  mapped frames, both ways. The pairing is recomputed from the current poses without gradient
  (as ICP pairs points), the distances carry it; pairs farther than ``nn_max_m`` are dropped.
- ``ssim_loss``: both mapped frames as pseudo-images (range per pixel on a coarse cylindrical
  grid around the LiDAR origin, sparse pixels filled by a normalized Gaussian blur), compared by
  kornia's SSIM map averaged over the pixels both images cover; ``(1 - SSIM) / 2`` in [0, 1].
  Pixel positions are discrete (no gradient), pixel values (ranges) carry it.
- ``anchor_loss`` (ours, DESIGN.md §5): the two terms above only tie radar frames to each other,
  so a network can satisfy them while drifting off the LiDAR. A positive sample's frame is also
  pulled to the repeat's accepted pose for it: mean squared distance between ``T p`` and
  ``T_label p`` over its points, in the same unit as L_geo.

Everything is torch, batch-first, float32; points carry a validity mask for padding.
"""

from __future__ import annotations

import math

import torch

from ltr2_cmr.finetune.config import SsimConfig


def transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) x (B, M, 3) -> (B, M, 3)."""
    return p @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def _nn_sq(a: torch.Tensor, a_ok: torch.Tensor, b: torch.Tensor, b_ok: torch.Tensor, nn_max_m: float
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared distance from each valid point of ``a`` (M, 3) to its nearest valid point of ``b``
    (pairing without gradient), and which pairs count (within ``nn_max_m``)."""
    with torch.no_grad():
        d = torch.cdist(a, b)
        d = d.masked_fill(~b_ok[None, :], float("inf"))
        j = d.argmin(dim=1)
        keep = a_ok & (d.gather(1, j[:, None])[:, 0] <= nn_max_m)
    sq = ((a - b[j]) ** 2).sum(-1)
    return sq, keep


def geometric_loss(x1: torch.Tensor, ok1: torch.Tensor, x2: torch.Tensor, ok2: torch.Tensor,
                   nn_max_m: float = 1.0) -> tuple[torch.Tensor, int]:
    """Eq. 16 for one pair of mapped frames (M1, 3), (M2, 3): (loss m^2, pairs used)."""
    sq12, k12 = _nn_sq(x1, ok1, x2, ok2, nn_max_m)
    sq21, k21 = _nn_sq(x2, ok2, x1, ok1, nn_max_m)
    n = int(k12.sum()) + int(k21.sum())
    if n == 0:
        return x1.sum() * 0.0, 0
    return ((sq12 * k12).sum() + (sq21 * k21).sum()) / n, n


def pseudo_image(x: torch.Tensor, ok: torch.Tensor, cfg: SsimConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Range image (1, 1, H, W) of points (M, 3) on the coarse cylindrical grid, normalized to
    [0, 1] by ``max_range_m``, and its coverage (1, 1, H, W) in [0, 1]."""
    H, W = cfg.rows, cfg.cols
    r = x.norm(dim=-1)
    with torch.no_grad():
        az = torch.atan2(x[:, 1], x[:, 0])
        el = torch.asin((x[:, 2] / r.clamp_min(1e-6)).clamp(-1, 1))
        half = math.radians(cfg.azimuth_deg) / 2
        lo, hi = (math.radians(v) for v in cfg.elevation_deg)
        u = ((az + half) / (2 * half) * W).floor().long()
        v = ((hi - el) / (hi - lo) * H).floor().long()
        inside = ok & (u >= 0) & (u < W) & (v >= 0) & (v < H) & (r > 0.1) & (r < cfg.max_range_m)
        pix = (v * W + u)[inside]
    val = x.new_zeros(H * W).index_add(0, pix, (r / cfg.max_range_m)[inside])
    cnt = x.new_zeros(H * W).index_add(0, pix, torch.ones_like(r[inside]))
    img = (val / cnt.clamp_min(1.0)).reshape(1, 1, H, W)
    cov = (cnt > 0).float().reshape(1, 1, H, W)
    if cfg.blur_sigma_px > 0:  # normalized convolution: sparse pixels spread to their neighbours
        from kornia.filters import gaussian_blur2d

        k = 2 * int(math.ceil(2 * cfg.blur_sigma_px)) + 1
        s = (cfg.blur_sigma_px, cfg.blur_sigma_px)
        num = gaussian_blur2d(img * cov, (k, k), s, border_type="constant")
        den = gaussian_blur2d(cov, (k, k), s, border_type="constant")
        img = num / den.clamp_min(1e-6)
        cov = (den > 1e-3).float()
    return img, cov


def ssim_loss(x1: torch.Tensor, ok1: torch.Tensor, x2: torch.Tensor, ok2: torch.Tensor, cfg: SsimConfig
              ) -> tuple[torch.Tensor, int]:
    """(1 - mean SSIM over the commonly covered pixels) / 2 of the two frames' pseudo-images."""
    from kornia.metrics import ssim

    i1, c1 = pseudo_image(x1, ok1, cfg)
    i2, c2 = pseudo_image(x2, ok2, cfg)
    both = (c1 * c2)[0, 0] > 0
    n = int(both.sum())
    if n == 0:
        return x1.sum() * 0.0, 0
    smap = ssim(i1, i2, cfg.window, max_val=1.0)[0, 0]
    return (1.0 - smap[both].mean()) / 2.0, n


def anchor_loss(T: torch.Tensor, T_label: torch.Tensor, p: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Mean squared distance between ``T p`` and ``T_label p`` (B, M) over the valid points."""
    d = ((transform(T, p) - transform(T_label, p)) ** 2).sum(-1)
    w = ok.float()
    return (d * w).sum() / w.sum().clamp_min(1.0)
