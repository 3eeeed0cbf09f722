"""The MS-Transformer built the way the public reference implementation builds it: the speed
baseline of ``bench/model_speed.py`` and the source of reference-named state dicts in tests.

What makes it "the reference's way" (docs/reference.md "The reference
implementation"), all reproduced here:

* the backbone is a whole ``efficientnet_pytorch`` EfficientNet whose ``extract_endpoints``
  runs every block and the head even though only reduction levels 3 and 4 are used;
* one learned row/column table pair (50 entries each) shared by both maps, repeated per
  image, and an all-False padding mask resized to every map and passed to the attention;
* DETR layers built from ``nn.MultiheadAttention`` on sequence-first tensors, called with
  their default ``need_weights=True`` (so attention is always computed explicitly and
  averaged over heads), one dropout rate for residual, MLP and attention weights;
* selection by multiplying the per-scene embeddings with a one-hot mask and summing.

Its parameter names are the reference's (``backbone.0.body._conv_stem.weight``,
``backbone.1.row_embed.weight``, ``transformer_t.encoder.layers.0.self_attn.in_proj_weight``,
``query_embed_t.weight``, ``scene_embed.weight``, ``regressor_head_t.fc_h.weight`` ...), so its
``state_dict()`` has the layout of the authors' released checkpoints. Needs
``efficientnet_pytorch`` (the ``bench`` extra: ``pip install -e ".[bench]"``); msapr itself
never imports it.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn


class _EncoderLayer(nn.Module):
    def __init__(self, d, nhead, ff, dropout):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, nhead, dropout=dropout)
        self.linear1, self.linear2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2 = (nn.Dropout(dropout) for _ in range(3))

    def forward(self, src, key_padding_mask, pos):
        h = self.norm1(src)
        qk = h + pos
        src = src + self.dropout1(self.self_attn(qk, qk, value=h,
                                                 key_padding_mask=key_padding_mask)[0])
        h = self.norm2(src)
        return src + self.dropout2(self.linear2(self.dropout(F.gelu(self.linear1(h)))))


class _DecoderLayer(nn.Module):
    def __init__(self, d, nhead, ff, dropout):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, nhead, dropout=dropout)
        self.multihead_attn = nn.MultiheadAttention(d, nhead, dropout=dropout)
        self.linear1, self.linear2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2, self.dropout3 = (
            nn.Dropout(dropout) for _ in range(4))

    def forward(self, tgt, memory, key_padding_mask, pos, query_pos):
        h = self.norm1(tgt)
        qk = h + query_pos
        tgt = tgt + self.dropout1(self.self_attn(qk, qk, value=h)[0])
        h = self.norm2(tgt)
        tgt = tgt + self.dropout2(self.multihead_attn(
            query=h + query_pos, key=memory + pos, value=memory,
            key_padding_mask=key_padding_mask)[0])
        h = self.norm3(tgt)
        return tgt + self.dropout3(self.linear2(self.dropout(F.gelu(self.linear1(h)))))


class _Stack(nn.Module):
    def __init__(self, layer, n, d):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(n))
        self.norm = nn.LayerNorm(d)


class _Transformer(nn.Module):
    def __init__(self, d, nhead, enc, dec, ff, dropout):
        super().__init__()
        self.encoder = _Stack(_EncoderLayer(d, nhead, ff, dropout), enc, d)
        self.decoder = _Stack(_DecoderLayer(d, nhead, ff, dropout), dec, d)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src, mask, query_embed, pos_embed):
        b = src.shape[0]
        src = src.flatten(2).permute(2, 0, 1)  # (HW, B, C)
        pos = pos_embed.flatten(2).permute(2, 0, 1)
        query_pos = query_embed.unsqueeze(1).repeat(1, b, 1)
        mask = mask.flatten(1)
        memory = src
        for layer in self.encoder.layers:
            memory = layer(memory, mask, pos)
        memory = self.encoder.norm(memory)
        tgt = torch.zeros_like(query_pos)
        for layer in self.decoder.layers:
            tgt = layer(tgt, memory, mask, pos, query_pos)
        return self.decoder.norm(tgt).transpose(0, 1)  # (B, N, C)


class _PositionEmbedding(nn.Module):
    def __init__(self, half):
        super().__init__()
        self.row_embed = nn.Embedding(50, half)
        self.col_embed = nn.Embedding(50, half)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self, x):
        b, _, h, w = x.shape
        cols = self.col_embed(torch.arange(w, device=x.device))
        rows = self.row_embed(torch.arange(h, device=x.device))
        pos = torch.cat([cols.unsqueeze(0).repeat(h, 1, 1), rows.unsqueeze(1).repeat(1, w, 1)],
                        dim=-1)
        return pos.permute(2, 0, 1).unsqueeze(0).repeat(b, 1, 1, 1)


class _Body(nn.Module):
    def __init__(self, body):
        super().__init__()
        self.body = body


class _Head(nn.Module):
    def __init__(self, d, out):
        super().__init__()
        self.fc_h, self.fc_o = nn.Linear(d, 1024), nn.Linear(1024, out)
        nn.init.xavier_uniform_(self.fc_h.weight)
        nn.init.xavier_uniform_(self.fc_o.weight)

    def forward(self, x):
        return self.fc_o(F.gelu(self.fc_h(x)))


class ReferenceMSTransformer(nn.Module):
    """``forward(images normalised (B, 3, H, W), scene (B,) | None)`` -> dict with ``pose``
    ``(B, 7)`` (x, unnormalised q) and ``scene_log_distr`` ``(B, N)``, as the reference."""

    def __init__(self, num_scenes: int, d_model: int = 256, nhead: int = 8,
                 enc_t: int = 6, dec_t: int = 6, enc_rot: int = 4, dec_rot: int = 4,
                 dim_feedforward: int = 256, dropout: float = 0.1):
        super().__init__()
        from efficientnet_pytorch import EfficientNet

        self.backbone = nn.Sequential(_Body(EfficientNet.from_name("efficientnet-b0")),
                                      _PositionEmbedding(d_model // 2))
        self.transformer_t = _Transformer(d_model, nhead, enc_t, dec_t, dim_feedforward,
                                          dropout)
        self.transformer_rot = _Transformer(d_model, nhead, enc_rot, dec_rot, dim_feedforward,
                                            dropout)
        self.input_proj_t = nn.Conv2d(112, d_model, kernel_size=1)
        self.input_proj_rot = nn.Conv2d(40, d_model, kernel_size=1)
        self.query_embed_t = nn.Embedding(num_scenes, d_model)
        self.query_embed_rot = nn.Embedding(num_scenes, d_model)
        self.scene_embed = nn.Linear(2 * d_model, 1)
        self.regressor_head_t = _Head(d_model, 3)
        self.regressor_head_rot = _Head(d_model, 4)

    def forward(self, images: torch.Tensor, scene: torch.Tensor | None = None):
        b, _, h, w = images.shape
        mask = torch.zeros(b, h, w, dtype=torch.bool, device=images.device)
        ends = self.backbone[0].body.extract_endpoints(images)
        maps = [ends["reduction_4"], ends["reduction_3"]]
        masks = [F.interpolate(mask[None].float(), size=m.shape[-2:]).to(torch.bool)[0]
                 for m in maps]
        pos = [self.backbone[1](m).to(m.dtype) for m in maps]
        t = self.transformer_t(self.input_proj_t(maps[0]), masks[0], self.query_embed_t.weight,
                               pos[0])
        r = self.transformer_rot(self.input_proj_rot(maps[1]), masks[1],
                                 self.query_embed_rot.weight, pos[1])
        log_distr = F.log_softmax(self.scene_embed(torch.cat((t, r), dim=2)), dim=1).squeeze(2)
        idx = log_distr.max(dim=1)[1] if scene is None else scene
        one_hot = t * 0
        one_hot[range(b), idx, :] = 1
        x = self.regressor_head_t(torch.sum(one_hot * t, dim=1))
        q = self.regressor_head_rot(torch.sum(one_hot * r, dim=1))
        return {"pose": torch.cat((x, q), dim=1), "scene_log_distr": log_distr}
