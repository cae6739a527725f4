"""Multi-level pose loss of the CMR network (paper Sec. IV-B "Loss Function", Sec. V-A).

Per level ``L = ||q^/||q^|| - q|| e^{-s_q} + s_q + ||t^ - t|| e^{-s_t} + s_t`` with learnable
``s_q`` (paper's k_r, initialised to -2.5) and ``s_t`` (k_t, initialised to 0.0); total
``sum_l lambda_l L_l``. The weights (1.6, 0.8, 0.4, 0.2) are given finest level first, as in
PWCLO-Net / RegFormer whose scheme the paper follows (level 1 = the final, finest output
gets 1.6; the coarsest, Doppler-guided association pose gets 0.2). ``CMROutput.poses`` is
coarse -> fine, so the weights are applied in reverse order. With fewer levels than
weights, the finest levels take the first weights.

The ground truth ``q`` (w >= 0) and ``t`` come from ``T_delta``; the quaternion sign
ambiguity is removed per sample by comparing against whichever of ``+q``, ``-q`` is closer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .geometry import matrix_to_quat, quat_angle, quat_normalize

__all__ = ["CMRLoss"]


class CMRLoss(nn.Module):
    def __init__(self, level_weights: Sequence[float] = (1.6, 0.8, 0.4, 0.2), s_q_init: float = -2.5,
                 s_t_init: float = 0.0, learn_scales: bool = True):
        super().__init__()
        self.level_weights = tuple(float(w) for w in level_weights)  # finest first
        self.s_q = nn.Parameter(torch.tensor(float(s_q_init)), requires_grad=learn_scales)
        self.s_t = nn.Parameter(torch.tensor(float(s_t_init)), requires_grad=learn_scales)

    def forward(self, output, T_delta: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """``output``: a ``CMROutput`` (or anything with ``.poses``, coarse -> fine);
        ``T_delta`` (B, 4, 4). Returns ``(loss, stats)``; stats has per-level
        ``rot_err_deg/l{i}``, ``trans_err_m/l{i}``, ``loss/l{i}`` (i = 0 coarsest), the final
        level's ``rot_err_deg`` / ``trans_err_m`` and ``s_q`` / ``s_t``."""
        poses = output.poses if hasattr(output, "poses") else output
        n = len(poses)
        if n > len(self.level_weights):
            raise ValueError(f"{n} pose levels but only {len(self.level_weights)} level weights")
        T_delta = T_delta.to(poses[-1][0].dtype)
        q_gt = matrix_to_quat(T_delta[:, :3, :3])
        t_gt = T_delta[:, :3, 3]
        total = poses[-1][0].new_zeros(())
        stats: dict[str, float] = {}
        for i, (q, t) in enumerate(poses):
            lam = self.level_weights[n - 1 - i]
            qn = quat_normalize(q)
            err_q = torch.minimum((qn - q_gt).norm(dim=-1), (qn + q_gt).norm(dim=-1))
            err_t = (t - t_gt).norm(dim=-1)
            lvl = (err_q * torch.exp(-self.s_q) + self.s_q + err_t * torch.exp(-self.s_t) + self.s_t).mean()
            total = total + lam * lvl
            with torch.no_grad():
                stats[f"loss/l{i}"] = float(lvl)
                stats[f"rot_err_deg/l{i}"] = float(torch.rad2deg(quat_angle(qn, q_gt)).mean())
                stats[f"trans_err_m/l{i}"] = float(err_t.mean())
        stats["rot_err_deg"] = stats[f"rot_err_deg/l{n - 1}"]
        stats["trans_err_m"] = stats[f"trans_err_m/l{n - 1}"]
        stats["s_q"] = float(self.s_q.detach())
        stats["s_t"] = float(self.s_t.detach())
        stats["loss"] = float(total.detach())
        return total, stats
