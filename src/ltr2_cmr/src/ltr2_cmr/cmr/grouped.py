"""Several sparse Swin encoders of one architecture evaluated as one (the radar's geometry and
intensity branches).

The radar image holds ~300 valid pixels, so each radar encoder's sparse forward
(``SwinEncoder.forward_sparse``) is hundreds of operations on tensors of a few thousand
numbers: torch's per-operation cost, not arithmetic, set its time (5.5 ms a branch with v4 on
one core, measured). Two encoders built from the same config differ only in their weights
and in the embedding's input channels, and they share the sparse plan, so every block can run
both at once: the weights stacked on a leading group axis, ``baddbmm`` for the linear layers,
one layer norm without affine and a ``addcmul`` for its per-group scale and shift. That halves
the operation count. The result equals each encoder's own ``forward_sparse`` up to float
rounding (tested).

The stacked weights are rebuilt on every call while autograd records (training: the stacking
is differentiable) and cached otherwise, keyed by each parameter's storage and version
counter, so an optimiser step, ``load_state_dict``, ``.to()`` or a parameter assigned anew
invalidates the cache.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from .swin import SparsePlan, SparseStage, SwinEncoder, softmax

__all__ = ["GroupedSparseSwin"]


def _ln(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, eps: float) -> torch.Tensor:
    """Layer norm over the last axis with a per-group affine: x (G, L, C), w / b (G, 1, C)."""
    return torch.addcmul(b, F.layer_norm(x, x.shape[-1:], eps=eps), w)


def _linear(x: torch.Tensor, wt: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """Per-group linear layer: x (G, L, I), wt (G, I, O) (the transposed weight), b (G, 1, O)."""
    return torch.bmm(x, wt) if b is None else torch.baddbmm(b, x, wt)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (G, B, P, C), idx (B, L) long in [0, P), the same for every group -> (G, B, L, C)."""
    G, B, P, C = x.shape
    off = (torch.arange(G * B, device=idx.device) * P).view(G, B, 1)
    return x.reshape(G * B * P, C).index_select(0, (idx[None] + off).reshape(-1)).view(G, B, idx.shape[1], C)


class GroupedSparseSwin:
    """``forward_sparse`` of several ``SwinEncoder`` of one config, evaluated together."""

    def __init__(self, encoders: Sequence[SwinEncoder]):
        if len(encoders) < 2:
            raise ValueError("GroupedSparseSwin needs at least two encoders")
        ref = encoders[0]
        for enc in encoders[1:]:
            shapes = [tuple(p.shape) for n, p in enc.named_parameters() if not n.startswith("embed.")]
            if shapes != [tuple(p.shape) for n, p in ref.named_parameters() if not n.startswith("embed.")] \
                    or enc.patch != ref.patch:
                raise ValueError("GroupedSparseSwin: the encoders differ in more than the embedding's inputs")
        self.encoders = list(encoders)
        # each parameter's slot (its module's parameter dict and name), found once: walking the
        # modules for every call's cache key took 0.37 ms a frame, reading the slots 0.05 ms
        # (measured, v4). A slot, not the tensor, so a replaced parameter is seen too.
        self._slots = [(mod._parameters, name) for enc in self.encoders for mod in enc.modules()
                       for name, p in mod._parameters.items() if p is not None]
        self._cache: tuple[tuple, dict] | None = None

    def __getstate__(self) -> dict:  # a pickled or copied network rebuilds its cache
        return {**self.__dict__, "_cache": None}

    # -- stacked weights ------------------------------------------------------------------

    def _key(self) -> tuple:
        return tuple((slot[name].data_ptr(), slot[name]._version) for slot, name in self._slots)

    def _weights(self) -> dict:
        """The stacked weights, cached while autograd is off."""
        if torch.is_grad_enabled():
            return self._stack()
        key = self._key()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self._stack())
        return self._cache[1]

    def _stack(self) -> dict:
        encs = self.encoders

        def vec(get) -> torch.Tensor:  # (G, 1, C): per-group bias, scale or shift
            return torch.stack([get(e) for e in encs])[:, None]

        def wt(get) -> torch.Tensor:  # (G, I, O): transposed linear weights
            return torch.stack([get(e).t() for e in encs])

        ref = encs[0]
        out: dict = {"embed_norm": (vec(lambda e: e.embed_norm.weight), vec(lambda e: e.embed_norm.bias)),
                     "blocks": [], "merges": []}
        for s, blocks in enumerate(ref.stages):
            stage = []
            for i, blk in enumerate(blocks):
                def b(e, s=s, i=i):
                    return e.stages[s][i]
                a = blk.attn
                S = a.wh * a.ww
                rel = torch.stack([b(e).attn.rel_bias[a.rel_index.view(-1)].view(S, S, a.heads).permute(2, 0, 1)
                                   for e in encs])  # (G, heads, S, S)
                stage.append({
                    "n1": (vec(lambda e, b=b: b(e).norm1.weight), vec(lambda e, b=b: b(e).norm1.bias)),
                    "qkv": (wt(lambda e, b=b: b(e).attn.qkv.weight), vec(lambda e, b=b: b(e).attn.qkv.bias)),
                    "proj": (wt(lambda e, b=b: b(e).attn.proj.weight), vec(lambda e, b=b: b(e).attn.proj.bias)),
                    "rel": rel,
                    "n2": (vec(lambda e, b=b: b(e).norm2.weight), vec(lambda e, b=b: b(e).norm2.bias)),
                    "fc1": (wt(lambda e, b=b: b(e).mlp[0].weight), vec(lambda e, b=b: b(e).mlp[0].bias)),
                    "fc2": (wt(lambda e, b=b: b(e).mlp[2].weight), vec(lambda e, b=b: b(e).mlp[2].bias)),
                })
            out["blocks"].append(stage)
        for s in range(len(ref.merges)):
            out["merges"].append({"norm": (vec(lambda e, s=s: e.merges[s].norm.weight),
                                           vec(lambda e, s=s: e.merges[s].norm.bias)),
                                  "reduce": wt(lambda e, s=s: e.merges[s].reduce.weight)})
        return out

    # -- forward --------------------------------------------------------------------------

    def forward_sparse(self, xs: Sequence[torch.Tensor], plan: SparsePlan) -> list[list[SparseStage]]:
        """Each encoder's ``forward_sparse(xs[g], mask, plan)``, computed together.
        xs[g] (B, C_g, H, W); ``plan`` from ``encoders[0].sparse_plan(mask)``."""
        if len(xs) != len(self.encoders):
            raise ValueError(f"GroupedSparseSwin: {len(xs)} inputs for {len(self.encoders)} encoders")
        W8 = self._weights()
        ref = self.encoders[0]
        G = len(self.encoders)
        tok = torch.stack([enc.embed_sparse(x, plan) for enc, x in zip(self.encoders, xs, strict=True)])
        B, N0, C0 = tok.shape[1:]
        eps = ref.embed_norm.eps
        st = plan.stages[0]
        f = _ln(tok.view(G, B * N0, C0), *W8["embed_norm"], eps).view(G, B, N0, C0) * st.valid[..., None]
        outs: list[list[SparseStage]] = [[] for _ in range(G)]
        for s, blocks in enumerate(ref.stages):
            sp = plan.stages[s]
            vm = sp.valid[..., None].to(f.dtype)
            for blk, w in zip(blocks, W8["blocks"][s], strict=True):
                wp = sp.windows[(blk.wh, blk.ww, blk.sh, blk.sw)]
                f = self._block(f, blk, w, wp, softmax) * vm
            C = f.shape[-1]
            for g in range(G):
                outs[g].append(SparseStage(f[g], sp.coords, sp.valid, sp.idmap, (sp.H, sp.W)))
            if sp.merge is not None:
                nxt = plan.stages[s + 1]
                m = W8["merges"][s]
                cat = _gather(F.pad(f, (0, 0, 0, 1)), sp.merge).view(G, B * nxt.n, 4 * C)
                red = _linear(_ln(cat, *m["norm"], ref.merges[s].norm.eps), m["reduce"], None)
                f = red.view(G, B, nxt.n, -1) * nxt.valid[..., None]
        return outs

    @staticmethod
    def _block(x: torch.Tensor, blk, w: dict, wp, softmax) -> torch.Tensor:
        """One Swin block on (G, B, N, C) tokens: ``SwinBlock.forward_sparse`` per group."""
        G, B, N, C = x.shape
        a = blk.attn
        S, nW, heads = a.wh * a.ww, wp.n_windows, a.heads
        eps = blk.norm1.eps
        h = _ln(x.view(G, B * N, C), *w["n1"], eps).view(G, B, N, C)
        h = _gather(F.pad(h, (0, 0, 0, 1)), wp.fwd)  # (G, B, nW*S, C), blank slots zero
        qkv = _linear(h.view(G, B * nW * S, C), *w["qkv"])
        qkv = qkv.view(G * B * nW, S, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
        bias = (w["rel"][:, None] + wp.bias[None, :, None]).view(G * B * nW, heads, S, S)
        att = (qkv[0] * a.scale) @ qkv[1].transpose(-2, -1) + bias
        o = (softmax(att, dim=-1) @ qkv[2]).transpose(1, 2).reshape(G, B * nW * S, C)
        o = _linear(o, *w["proj"]).view(G, B, nW * S, C)
        x = x + _gather(o, wp.back)
        xf = x.view(G, B * N, C)
        hid = F.gelu(_linear(_ln(xf, *w["n2"], blk.norm2.eps), *w["fc1"]))
        return x + _linear(hid, *w["fc2"]).view(G, B, N, C)
