"""DETR-style pre-norm Transformer encoder-decoder, one per branch of the MS-Transformer.

Positional encodings follow DETR (and the reference implementation): the encoding ``pos`` of
the image tokens is added to the *queries and keys* of every attention layer that reads them
(each encoder self-attention; the keys of each decoder cross-attention), never to the values
and never to the input sequence itself. The decoder's input starts at zeros and the learned
scene queries enter the same way, as query positions, at every decoder attention (its
self-attention's queries and keys, and its cross-attention's queries). The paper's Eq. 2
(``Z0 = A + E``) would add ``E`` once more to the input; we follow the reference and DETR.

Each layer is pre-norm (LayerNorm before attention and MLP, residual after) with a two-layer
MLP; the encoder and the decoder end in a LayerNorm. Tensors are batch-first: tokens
``(B, L, C)``, encodings ``(L, C)`` shared by the batch, scene queries ``(N, C)`` shared by
the batch, or ``(B, K, C)``, each image's own K (``model.scene_shortlist``).

Residual/MLP dropout (``dropout``) and attention-weight dropout (``attn_dropout``) are separate
settings (see :mod:`msapr.model.attention` for why the latter matters on CPUs). Parameter names
match ``nn.MultiheadAttention`` and DETR's layers (``self_attn.in_proj_weight``,
``multihead_attn``, ``linear1``, ``norm3`` ...), so the reference's checkpoints map one to one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from msapr.model.attention import attention
from msapr.model.dropout import Dropout
from torch import nn


class MultiheadAttention(nn.Module):
    """Multi-head attention over ``query (B, L, C)`` and ``key``/``value (B, S, C)``; the caller
    adds positional encodings to ``query`` and ``key`` (never to ``value``). When ``query`` and
    ``key`` are the same tensor their projections run as one matrix product."""

    def __init__(self, d_model: int, nhead: int, attn_dropout: float = 0.0):
        super().__init__()
        self.d_model, self.nhead, self.attn_dropout = d_model, nhead, attn_dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: torch.Tensor, parts: int) -> tuple[torch.Tensor, ...]:
        b, n, _ = x.shape
        x = x.view(b, n, parts, self.nhead, self.d_model // self.nhead)
        return x.permute(2, 0, 3, 1, 4).unbind(0)  # parts x (B, H, n, d)

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                need_weights: bool = False, attn_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns ``(B, L, C)`` and, if ``need_weights``, the head-averaged attention
        weights ``(B, L, S)``. ``attn_mask (L, S)`` bool: True where a query may attend."""
        c = self.d_model
        w, b = self.in_proj_weight, self.in_proj_bias
        if query is key:
            q, k = self._heads(F.linear(query, w[:2 * c], b[:2 * c]), 2)
        else:
            (q,) = self._heads(F.linear(query, w[:c], b[:c]), 1)
            (k,) = self._heads(F.linear(key, w[c:2 * c], b[c:2 * c]), 1)
        (v,) = self._heads(F.linear(value, w[2 * c:], b[2 * c:]), 1)
        p = self.attn_dropout if self.training else 0.0
        out, weights = attention(q, k, v, p, need_weights, attn_mask)
        bsz, _, n, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(bsz, n, c)), weights


def _activation(name: str):
    if name == "gelu":
        return F.gelu
    if name == "relu":
        return F.relu
    raise ValueError(f"model.activation must be gelu or relu, not {name!r}")


class EncoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float,
                 attn_dropout: float, activation: str):
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, nhead, attn_dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = Dropout(dropout)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)
        self.activation = _activation(activation)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, need_weights: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.norm1(x)
        qk = h + pos
        a, weights = self.self_attn(qk, qk, h, need_weights=need_weights)
        x = x + self.dropout1(a)
        h = self.linear2(self.dropout(self.activation(self.linear1(self.norm2(x)))))
        return x + self.dropout2(h), weights


class DecoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float,
                 attn_dropout: float, activation: str):
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, nhead, attn_dropout)
        self.multihead_attn = MultiheadAttention(d_model, nhead, attn_dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = Dropout(dropout)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)
        self.dropout3 = Dropout(dropout)
        self.activation = _activation(activation)

    def forward(self, tgt: torch.Tensor, memory: torch.Tensor, memory_key: torch.Tensor,
                query_pos: torch.Tensor, need_weights: bool = False,
                query_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``memory_key`` is ``memory + pos`` (the same for every layer, added once);
        ``query_mask (N, N)`` restricts the queries' self-attention."""
        h = self.norm1(tgt)
        qk = h + query_pos
        a, _ = self.self_attn(qk, qk, h, attn_mask=query_mask)
        tgt = tgt + self.dropout1(a)
        a, weights = self.multihead_attn(self.norm2(tgt) + query_pos, memory_key, memory,
                                         need_weights=need_weights)
        tgt = tgt + self.dropout2(a)
        h = self.linear2(self.dropout(self.activation(self.linear1(self.norm3(tgt)))))
        return tgt + self.dropout3(h), weights


class Encoder(nn.Module):
    def __init__(self, num_layers: int, **layer_args):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(**layer_args) for _ in range(num_layers))
        self.norm = nn.LayerNorm(layer_args["d_model"])

    def forward(self, x: torch.Tensor, pos: torch.Tensor, need_weights: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns the encoded tokens and (if asked) the last layer's self-attention."""
        weights = None
        for i, layer in enumerate(self.layers):
            x, weights = layer(x, pos, need_weights and i == len(self.layers) - 1)
        return self.norm(x), weights


class Decoder(nn.Module):
    def __init__(self, num_layers: int, **layer_args):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(**layer_args) for _ in range(num_layers))
        self.norm = nn.LayerNorm(layer_args["d_model"])

    def forward(self, memory: torch.Tensor, pos: torch.Tensor, query_pos: torch.Tensor,
                need_weights: bool = False, query_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Decodes the ``N`` queries of ``query_pos`` (``(N, C)``, or ``(B, N, C)`` per image)
        in parallel from zeros; returns ``(B, N, C)`` and (if asked) the last layer's
        cross-attention ``(B, N, S)``. ``query_mask (N, N)`` or ``(B, N, N)`` bool: True where
        query i may attend to query j in the self-attention."""
        tgt = memory.new_zeros(memory.shape[0], query_pos.shape[-2], memory.shape[2])
        if query_mask is not None and query_mask.dim() == 3:  # per image, shared by the heads
            query_mask = query_mask.unsqueeze(1)
        memory_key = memory + pos
        weights = None
        for i, layer in enumerate(self.layers):
            tgt, weights = layer(tgt, memory, memory_key, query_pos,
                                 need_weights and i == len(self.layers) - 1, query_mask)
        return self.norm(tgt), weights


class Transformer(nn.Module):
    """Encoder over the image tokens, decoder queried by the scene queries."""

    def __init__(self, d_model: int, nhead: int, num_encoder_layers: int,
                 num_decoder_layers: int, dim_feedforward: int, dropout: float,
                 attn_dropout: float, activation: str = "gelu"):
        super().__init__()
        args = {"d_model": d_model, "nhead": nhead, "dim_feedforward": dim_feedforward,
                "dropout": dropout, "attn_dropout": attn_dropout, "activation": activation}
        self.encoder = Encoder(num_encoder_layers, **args)
        self.decoder = Decoder(num_decoder_layers, **args)
        # As the reference: Xavier-uniform for every weight matrix, PyTorch defaults otherwise.
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src: torch.Tensor, pos: torch.Tensor, query_pos: torch.Tensor,
                return_attention: bool = False, query_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``src (B, L, C)`` tokens, ``pos (L, C)``, ``query_pos (N, C)`` or ``(B, N, C)`` ->
        ``(B, N, C)`` and
        ``{"encoder": (B, L, L), "decoder": (B, N, L)}`` when ``return_attention``;
        ``query_mask (N, N)``: see :class:`Decoder`."""
        memory, enc_w = self.encoder(src, pos, return_attention)
        out, dec_w = self.decoder(memory, pos, query_pos, return_attention, query_mask)
        att = {"encoder": enc_w, "decoder": dec_w} if return_attention else {}
        return out, att
