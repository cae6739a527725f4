"""Point-to-plane Gauss-Newton steps on the CMR network's pose (beyond the paper).

Why: the network's refinement levels move the pose by a weighted mean of soft-correspondence
offsets. A radar point on a wall has its correspondence on the wall, so its offset is the
point-to-plane residual; where most of the scene's surfaces run along the road (walls,
kerbs, parked cars), the mean offset recovers only a fraction of a forward error (measured:
a forward correction gain of 0.22 from the nominal prior, 0.76 sideways). A least-squares
step on the same residuals weights each direction by how many surfaces constrain it, so a
direction with few constraints is corrected in full by those few (and one with none is
held at the network's pose by a prior on the step).

Each step, in the planar degrees of freedom (x, y, yaw; the network's z, roll and pitch are
kept, they are its most precise axes): warp the radar points by the current pose, take each
point's ``k`` nearest full-resolution LiDAR pixels in an image window (the network's own
projection-aware kNN), fit their plane (PCA: the normal is the eigenvector of the smallest
eigenvalue; a neighbourhood that is not flat is skipped), and solve

    min  sum_i w_i rho(n_i . (p_i - c_i)) / sigma_r^2  +  |x - x_net|^2_Lambda

for x = (t_x, t_y, yaw) by one Gauss-Newton step, with ``w_i`` the network's finest-level
point weights (which already discount moving objects and ghosts), ``rho`` a Huber kernel
(IRLS weights) and ``Lambda`` a prior on the total step away from the network's pose.
Written here rather than taken from open3d's point-to-plane ICP because it runs on the
network's tensors, uses its per-point weights and projection-aware neighbours (no KD-tree
over the teach scan per frame), and stays differentiable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import torch


class PlaneRefineSettings(Protocol):
    """The steps' parameters: ``registration.cmr_plane`` and ``train.plane_steps``
    (``ltr2_cmr.plane_config.CmrPlaneConfig``, defaults and meanings there) is the one
    implementation."""

    iterations: int
    huber_m: float  #: residuals beyond are down-weighted (IRLS)
    sigma_residual_m: float  #: point-to-plane noise the prior is weighed against
    prior_sigma_t_m: float  #: per horizontal axis: how far the steps may leave the network's pose
    prior_sigma_yaw_deg: float
    window: tuple[int, int]  #: full-resolution search window (rows, cols)
    k: int  #: neighbours per radar point for its plane
    min_neighbours: int  #: fewer: no plane
    max_planarity: float  #: smallest / middle eigenvalue above this: not a plane
    refit_planes: bool  #: new neighbours and planes every step (False: the first step's throughout)


def _plane_fit(nb: torch.Tensor, ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Neighbours (B, M, k, 3) with ``ok`` (B, M, k) -> centroid (B, M, 3), unit normal
    (B, M, 3) and eigenvalues (B, M, 3) ascending of their covariance."""
    w = ok.to(nb.dtype)[..., None]
    n = w.sum(2)  # (B, M, 1)
    c = (nb * w).sum(2) / n.clamp_min(1.0)
    d = (nb - c[:, :, None]) * w
    cov = d.transpose(-1, -2) @ d / n[..., None].clamp_min(1.0)
    ev, evec = torch.linalg.eigh(cov)
    return c, evec[..., 0], ev


def _rot_z(yaw: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    R = torch.zeros(yaw.shape + (3, 3), dtype=yaw.dtype, device=yaw.device)
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def plane_refine(pts0: torch.Tensor, valid: torch.Tensor, weights: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                 neighbours: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
                 cfg: PlaneRefineSettings) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cfg.iterations`` point-to-plane steps from the pose (R (B,3,3), t (B,3)) that maps the
    radar points ``pts0`` (B, M, 3; ``valid`` (B, M)) onto the LiDAR. ``weights`` (B, M) are
    the network's point weights; ``neighbours(pts)`` gives each warped point's LiDAR
    neighbours (B, M, k, 3) and which exist (B, M, k). Returns the refined (R, t) and the
    number of planar points used in the last step (B,). A batch element with fewer than three
    planar points keeps its pose (the prior term alone moves nothing)."""
    B = pts0.shape[0]
    dtype = pts0.dtype
    lam = torch.diag(torch.tensor([cfg.prior_sigma_t_m ** -2, cfg.prior_sigma_t_m ** -2,
                                   math.radians(cfg.prior_sigma_yaw_deg) ** -2], dtype=dtype, device=pts0.device))
    total = pts0.new_zeros(B, 3)  # the step so far away from the network's pose (tx, ty, yaw)
    used = torch.zeros(B, dtype=torch.long, device=pts0.device)
    for it in range(cfg.iterations):
        pts = pts0 @ R.transpose(1, 2) + t[:, None]
        if it == 0 or cfg.refit_planes:
            nb, ok = neighbours(pts)
            c, n, ev = _plane_fit(nb, ok)
            planar = valid & (ok.sum(-1) >= cfg.min_neighbours) & (ev[..., 0] <= cfg.max_planarity * ev[..., 1])
        r = ((pts - c) * n).sum(-1)  # signed point-to-plane distance (B, M)
        huber = torch.where(r.abs() <= cfg.huber_m, torch.ones_like(r), cfg.huber_m / r.abs().clamp_min(1e-12))
        w = weights * huber * planar.to(dtype)
        used = planar.sum(-1)
        # the weights as counts: mean 1 over the planar points, so sigma_r means one point's noise
        w = w * used[:, None].to(dtype) / w.sum(-1, keepdim=True).clamp_min(1e-12)
        # d r / d (tx, ty, yaw) at the current points (yaw about the LiDAR z axis)
        J = torch.stack([n[..., 0], n[..., 1], n[..., 1] * pts[..., 0] - n[..., 0] * pts[..., 1]], -1)
        H = torch.einsum("bm,bmi,bmj->bij", w, J, J) / cfg.sigma_residual_m ** 2
        g = torch.einsum("bm,bmi,bm->bi", w, J, r) / cfg.sigma_residual_m ** 2
        step = -torch.linalg.solve(H + lam, (g + total @ lam)[..., None]).squeeze(-1)
        step = torch.where((used >= 3)[:, None], step, torch.zeros_like(step))
        total = total + step
        Rz = _rot_z(step[:, 2])
        R = Rz @ R
        t = (Rz @ t[..., None]).squeeze(-1) + torch.cat([step[:, :2], step.new_zeros(B, 1)], -1)
    return R, t, used
