"""Scaled dot-product attention with attention-weight dropout that stays fast on CPUs.

PyTorch's fused CPU kernels (``F.scaled_dot_product_attention``) handle ``dropout_p = 0`` only;
any dropout sends them to the unfused "math" path, which for the orientation encoder (784
tokens, 8 heads, batch 8: 39M attention weights per layer) costs about ten times the fused
kernel, most of it in drawing 39M float Bernoulli samples and in passes over tensors far larger
than the caches. :class:`_DropoutAttentionCPU` computes the same function, exactly (up to
float rounding), in cache-sized slices of the batch*heads dimension, with the dropout mask
drawn as in :mod:`msapr.model.dropout` (15-bit integers, two per 32-bit random draw; a weight
is dropped with probability ``round(p * 32768) / 32768``, 0.1 becomes 0.100006) and the kept
ones rescaled by ``1 / (1 - p)`` like ``F.dropout``; the backward pass reuses the saved
probabilities and mask.

On CUDA the fused kernels support dropout, so ``F.scaled_dot_product_attention`` is used.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from msapr.model.dropout import dropout, keep_mask

# Attention weights per slice: ~2M floats (8 MB) keeps a slice's scores, probabilities and
# mask in the L2/L3 caches of a server CPU while every op still has work for all threads.
_SLICE_ELEMENTS = 1 << 21


class _DropoutAttentionCPU(torch.autograd.Function):
    """softmax(q k^T / sqrt(d)) with dropout, times v, for (BH, L, d) CPU tensors."""

    @staticmethod
    def forward(ctx, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, p: float
                ) -> torch.Tensor:
        scale = q.shape[-1] ** -0.5
        bh, lq, lk = q.shape[0], q.shape[1], k.shape[1]
        step = max(1, _SLICE_ELEMENTS // (lq * lk))
        out = torch.empty_like(q)
        probs, masks = [], []
        qs = q * scale
        for i in range(0, bh, step):
            s = torch.bmm(qs[i:i + step], k[i:i + step].transpose(1, 2))
            a = torch.softmax(s, dim=-1)
            keep = keep_mask(a.shape, p)
            torch.bmm(a * keep, v[i:i + step], out=out[i:i + step])
            probs.append(a)
            masks.append(keep)
        out.mul_(1.0 / (1.0 - p))
        ctx.save_for_backward(qs, k, v)
        ctx.probs, ctx.masks, ctx.p, ctx.step, ctx.scale = probs, masks, p, step, scale
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        qs, k, v = ctx.saved_tensors
        step, scale = ctx.step, ctx.scale
        g = grad_out.contiguous() * (1.0 / (1.0 - ctx.p))
        dq, dk, dv = torch.empty_like(qs), torch.empty_like(k), torch.empty_like(v)
        for j, i in enumerate(range(0, qs.shape[0], step)):
            a, keep = ctx.probs[j], ctx.masks[j]
            gi = g[i:i + step]
            # X^T Y with a large X is several times slower in MKL than (Y^T X)^T: compute
            # the small transposed products and copy them into place.
            dv[i:i + step] = torch.bmm(gi.transpose(1, 2), a * keep).transpose(1, 2)
            da = torch.bmm(gi, v[i:i + step].transpose(1, 2)).mul_(keep)
            ds = torch._softmax_backward_data(da, a, -1, a.dtype)
            torch.bmm(ds, k[i:i + step], out=dq[i:i + step])
            dk[i:i + step] = torch.bmm(qs[i:i + step].transpose(1, 2), ds).transpose(1, 2)
        dq.mul_(scale)
        ctx.probs = ctx.masks = None
        return dq, dk, dv, None


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, dropout_p: float = 0.0,
              need_weights: bool = False, attn_mask: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Multi-head attention core.

    q ``(B, H, Lq, d)``, k and v ``(B, H, Lk, d)``; ``dropout_p`` is applied to the attention
    weights (pass 0 in eval mode). Returns the output ``(B, H, Lq, d)`` and, only when
    ``need_weights``, the weights averaged over heads ``(B, Lq, Lk)`` (before dropout),
    computed explicitly; otherwise ``None`` and a fused kernel where one exists.
    ``attn_mask (Lq, Lk)`` bool (or broadcastable to ``(B, H, Lq, Lk)``), True where a query
    may attend to a key (every row needs one True); only the decoders' small query
    self-attention uses it.
    """
    if need_weights or (attn_mask is not None and dropout_p > 0 and q.device.type == "cpu"):
        s = q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5
        if attn_mask is not None:
            s = s.masked_fill(~attn_mask, float("-inf"))
        a = torch.softmax(s, dim=-1)
        out = dropout(a, dropout_p, training=dropout_p > 0) @ v
        return out, (a.mean(1) if need_weights else None)
    if dropout_p > 0 and q.device.type == "cpu":
        b, h, lq, d = q.shape
        dt = torch.promote_types(q.dtype, v.dtype)
        # Autocast would recast inside the custom function; run it in the inputs' dtype.
        with torch.autocast("cpu", enabled=False):
            out = _DropoutAttentionCPU.apply(q.reshape(b * h, lq, d).to(dt),
                                             k.reshape(b * h, -1, d).to(dt),
                                             v.reshape(b * h, -1, d).to(dt), dropout_p)
        return out.view(b, h, lq, d), None
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p), None
