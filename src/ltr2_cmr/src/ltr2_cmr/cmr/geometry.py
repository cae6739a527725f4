"""Batched, differentiable geometry helpers for the CMR network (torch only).

Quaternions are ``(w, x, y, z)`` (scalar first), Hamilton convention, active rotations:
``quat_to_matrix(q) @ p == quat_rotate(q, p)``. A pose ``(q, t)`` maps ``p -> R(q) p + t``.
"""

from __future__ import annotations

import torch

__all__ = [
    "quat_normalize",
    "quat_identity",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_angle",
    "compose_pose",
    "pose_to_matrix",
    "transform_points",
    "weighted_procrustes",
    "window_partition",
    "window_reverse",
]


def quat_normalize(q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_identity(batch: int, device=None, dtype=torch.float32) -> torch.Tensor:
    q = torch.zeros(batch, 4, device=device, dtype=dtype)
    q[:, 0] = 1.0
    return q


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Rotate points ``p`` (..., 3) by unit quaternions ``q`` (..., 4) (broadcast on leading dims)."""
    w = q[..., :1]
    v = q[..., 1:]
    uv = torch.cross(v.expand_as(p), p, dim=-1)
    uuv = torch.cross(v.expand_as(p), uv, dim=-1)
    return p + 2.0 * (w * uv + uuv)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion (normalised here) -> (..., 3, 3) rotation matrix."""
    q = quat_normalize(q)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion with w >= 0.

    Shepperd's method: the branch with the largest diagonal term is taken (differentiable,
    no division by a small number); the square roots are clamped so gradients stay finite.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # the four candidate solutions, each scaled by 4 * (its large component)
    sw = torch.sqrt((1.0 + tr).clamp_min(1e-8)) * 2.0
    sx = torch.sqrt((1.0 + m00 - m11 - m22).clamp_min(1e-8)) * 2.0
    sy = torch.sqrt((1.0 - m00 + m11 - m22).clamp_min(1e-8)) * 2.0
    sz = torch.sqrt((1.0 - m00 - m11 + m22).clamp_min(1e-8)) * 2.0
    qw = torch.stack([0.25 * sw, (m[..., 2, 1] - m[..., 1, 2]) / sw,
                      (m[..., 0, 2] - m[..., 2, 0]) / sw, (m[..., 1, 0] - m[..., 0, 1]) / sw], -1)
    qx = torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / sx, 0.25 * sx,
                      (m[..., 0, 1] + m[..., 1, 0]) / sx, (m[..., 0, 2] + m[..., 2, 0]) / sx], -1)
    qy = torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / sy, (m[..., 0, 1] + m[..., 1, 0]) / sy,
                      0.25 * sy, (m[..., 1, 2] + m[..., 2, 1]) / sy], -1)
    qz = torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / sz, (m[..., 0, 2] + m[..., 2, 0]) / sz,
                      (m[..., 1, 2] + m[..., 2, 1]) / sz, 0.25 * sz], -1)
    cand = torch.stack([qw, qx, qy, qz], dim=-2)  # (..., 4 candidates, 4)
    diag = torch.stack([tr, m00, m11, m22], dim=-1)
    best = diag.argmax(dim=-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = quat_normalize(q)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_angle(q_a: torch.Tensor, q_b: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad) between two (normalised here) quaternions, sign-invariant."""
    d = (quat_normalize(q_a) * quat_normalize(q_b)).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(d)


def compose_pose(dq: torch.Tensor, dt: torch.Tensor, q: torch.Tensor, t: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper eq.: ``q <- dq q``, ``[0, t] <- dq [0, t] dq^-1 + [0, dt]`` (the residual applied last)."""
    return quat_mul(dq, q), quat_rotate(dq, t) + dt


def pose_to_matrix(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, 4), (B, 3) -> (B, 4, 4) homogeneous transform."""
    T = torch.zeros(q.shape[:-1] + (4, 4), dtype=q.dtype, device=q.device)
    T[..., :3, :3] = quat_to_matrix(q)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(q: torch.Tensor, t: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply poses (B, 4), (B, 3) to points (B, M, 3)."""
    return quat_rotate(q[:, None, :], p) + t[:, None, :]


def weighted_procrustes(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor, eps: float = 1e-6
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted rigid fit ``dst ~ R src + t`` (Kabsch / Umeyama without scale), differentiable.

    src, dst: (B, M, 3); weights: (B, M) >= 0 (zero for padding). Returns ``(R (B,3,3),
    t (B,3), ok (B,) bool)``. A batch element whose total weight is below ``eps`` gets the
    identity (``ok`` False) with zero, finite gradients: its covariance is swapped for a
    constant with distinct singular values before the SVD (the SVD backward is infinite on
    repeated singular values). The reflection case is fixed with ``diag(1, 1, det(V U^T))``.
    """
    w = weights.clamp_min(0.0)
    wsum = w.sum(dim=1)  # (B,)
    ok = wsum > eps
    wn = w / wsum.clamp_min(eps)[:, None]
    mu_s = (wn[..., None] * src).sum(1)
    mu_d = (wn[..., None] * dst).sum(1)
    s = src - mu_s[:, None]
    d = dst - mu_d[:, None]
    H = torch.einsum("bm,bmi,bmj->bij", wn, s, d)  # (B, 3, 3)
    # tiny distinct diagonal: keeps singular values apart in degenerate (planar / collinear) sets
    jitter = torch.diag(H.new_tensor([3e-9, 2e-9, 1e-9]))
    safe = torch.diag(H.new_tensor([3.0, 2.0, 1.0])).expand_as(H)
    H = torch.where(ok[:, None, None], H + jitter, safe)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    det = torch.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(det), torch.ones_like(det), torch.sign(det + 1e-12)], -1))
    R = V @ D @ U.transpose(-1, -2)
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    R = torch.where(ok[:, None, None], R, eye)
    t = mu_d - (R @ mu_s[..., None]).squeeze(-1)
    t = torch.where(ok[:, None], t, torch.zeros_like(t))
    return R, t, ok


def window_partition(x: torch.Tensor, wh: int, ww: int) -> torch.Tensor:
    """(B, H, W, C) with H % wh == W % ww == 0 -> (B * nW, wh * ww, C), windows row-major."""
    B, H, W, C = x.shape
    x = x.view(B, H // wh, wh, W // ww, ww, C).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, wh * ww, C)


def window_reverse(windows: torch.Tensor, wh: int, ww: int, H: int, W: int) -> torch.Tensor:
    """Inverse of ``window_partition``: (B * nW, wh * ww, C) -> (B, H, W, C)."""
    C = windows.shape[-1]
    B = windows.shape[0] // ((H // wh) * (W // ww))
    x = windows.view(B, H // wh, W // ww, wh, ww, C).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(B, H, W, C)

