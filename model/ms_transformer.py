"""The MS-Transformer (paper sec. 3): one model that regresses camera poses in many scenes.

    image -> normalise -> EfficientNet trunk -> level-4 map (position), level-3 map (orientation)
    each map -> 1x1 conv to C_d -> tokens + learned row/column encoding -> Transformer whose
    decoder is queried by N learned scene queries -> N per-scene embeddings
    scene classifier: one Linear(2 C_d, 1) shared by all scenes on each scene's concatenated
    position and orientation embeddings, log-softmax over the N scenes
    selection: the given scene (training: the ground truth) else the argmax
    optional (model.scene_shortlist = K > 0): a pooled-feature classifier picks the K scenes
    decoded (msapr.model.shortlist); the distribution stays over all N scenes
    heads: MLP C_d -> 1024 -> 3 (position) and C_d -> 1024 -> 4 (quaternion, normalised)

Outputs are in the pose convention of :mod:`msapr.geometry.pose`: position = camera centre in
world coordinates, orientation = unit quaternion (w, x, y, z) of the camera-to-world rotation.
The model does not force ``w >= 0``; errors compare ``|<q, q_gt>|``.

Module names: ``backbone``, ``position`` and ``orientation`` (the branches: ``input_proj``,
``pos_embed``, ``transformer``, ``queries``, ``head``), ``scene_classifier``; so
``train.train_only=["position"]`` selects one branch. ``forward`` has no data-dependent Python
control flow: ``torch.export`` captures it with a dynamic batch size.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from msapr.config.errors import MsaprError
from msapr.config.run import ModelConfig
from msapr.model.backbone import Backbone, build_backbone
from msapr.model.shortlist import SceneShortlist, combine, select
from msapr.model.transformer import Transformer
from torch import nn


class LearnedPositionEncoding(nn.Module):
    """Two learned 1D tables, columns and rows, ``C_d / 2`` each (paper sec. 3.1): token
    ``(i, j)`` of an ``h x w`` map is encoded as ``[col[j], row[i]]``. Tables hold ``size``
    entries (maps up to ``size`` tokens a side); initialised uniform in [0, 1) as the
    reference."""

    def __init__(self, d_model: int, size: int):
        super().__init__()
        self.col_embed = nn.Parameter(torch.rand(size, d_model // 2))
        self.row_embed = nn.Parameter(torch.rand(size, d_model // 2))

    def forward(self, h: int, w: int) -> torch.Tensor:
        """``(h * w, C_d)`` encodings in row-major token order."""
        size = self.col_embed.shape[0]
        if h > size or w > size:
            raise MsaprError(f"a {h}x{w} feature map exceeds the {size}-entry positional "
                             "tables (model.pos_embed_size): use a smaller input crop, or "
                             "raise model.pos_embed_size for a new model")
        c = self.col_embed[:w].unsqueeze(0).expand(h, w, -1)
        r = self.row_embed[:h].unsqueeze(1).expand(h, w, -1)
        return torch.cat([c, r], dim=-1).reshape(h * w, -1)


class PoseHead(nn.Module):
    """MLP ``C_d -> hidden -> out`` with one GELU hidden layer; Xavier-uniform weights."""

    def __init__(self, d_model: int, hidden: int, out: int):
        super().__init__()
        self.fc_h = nn.Linear(d_model, hidden)
        self.fc_o = nn.Linear(hidden, out)
        nn.init.xavier_uniform_(self.fc_h.weight)
        nn.init.xavier_uniform_(self.fc_o.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Always float32, also under autocast: bf16 keeps 3 significant digits, which for a
        # coordinate of 50 m is a quarter of a metre.
        with torch.autocast(x.device.type, enabled=False):
            return self.fc_o(F.gelu(self.fc_h(x.float())))


class Branch(nn.Module):
    """One task branch: 1x1 projection, positional tables, Transformer, scene queries, head."""

    def __init__(self, cfg: ModelConfig, in_channels: int, num_scenes: int, out_dim: int,
                 enc_layers: int, dec_layers: int):
        super().__init__()
        d = cfg.d_model
        self.input_proj = nn.Conv2d(in_channels, d, kernel_size=1)
        self.pos_embed = LearnedPositionEncoding(d, cfg.pos_embed_size)
        self.transformer = Transformer(d, cfg.nhead, enc_layers, dec_layers,
                                       cfg.dim_feedforward, cfg.dropout, cfg.attn_dropout,
                                       cfg.activation)
        self.queries = nn.Embedding(num_scenes, d)  # normal(0, 1), as the reference
        self.head = PoseHead(d, cfg.head_hidden, out_dim)

    def forward(self, fmap: torch.Tensor, return_attention: bool = False,
                query_mask: torch.Tensor | None = None, index: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``fmap (B, C_a, h, w)`` -> per-scene embeddings ``(B, N, C_d)``; ``query_mask``
        ``(N, N)`` bool, True where scene query i may attend to scene query j. With
        ``index (B, K)`` only those scenes' queries are decoded: ``(B, K, C_d)``."""
        h, w = fmap.shape[-2:]
        src = self.input_proj(fmap).flatten(2).transpose(1, 2)  # (B, h*w, C_d)
        queries = self.queries.weight
        if index is not None:
            queries = queries[index]
            if query_mask is not None:
                query_mask = query_mask[index.unsqueeze(-1), index.unsqueeze(-2)]
        return self.transformer(src, self.pos_embed(h, w), queries, return_attention,
                                query_mask)


class MSTransformer(nn.Module):
    """See the module docstring. Build with :func:`build_model`."""

    def __init__(self, cfg: ModelConfig, num_scenes: int, backbone: Backbone):
        super().__init__()
        if num_scenes < 1:
            raise ValueError("the model needs at least one scene")
        self.cfg = cfg
        self.register_buffer("mean", torch.tensor(cfg.normalize_mean).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(cfg.normalize_std).view(1, 3, 1, 1),
                             persistent=False)
        self.backbone = backbone
        self.position = Branch(cfg, backbone.position_channels, num_scenes, 3,
                               cfg.enc_layers_position, cfg.dec_layers_position)
        self.orientation = Branch(cfg, backbone.orientation_channels, num_scenes, 4,
                                  cfg.enc_layers_orientation, cfg.dec_layers_orientation)
        if cfg.share_pos_embed:  # the reference: one pair of tables for both maps
            self.orientation.pos_embed = self.position.pos_embed
        self.scene_classifier = nn.Linear(2 * cfg.d_model, 1)
        if cfg.scene_shortlist:
            self.scene_shortlist = SceneShortlist(
                backbone.position_channels + backbone.orientation_channels, num_scenes,
                trains_backbone=cfg.shortlist_trains_backbone)
        # The generation in which each scene joined the model (0: trained from the start,
        # g: the g-th add_scenes). A scene's decoder query attends only to queries of its own
        # or earlier generations, so adding scenes leaves the old scenes' outputs exactly as
        # they were. With one generation there is no mask: the paper's model.
        self.register_buffer("scene_generation", torch.zeros(num_scenes, dtype=torch.long))
        # Each scene's position frame (model.position_frame): position = centre + scale * the
        # head's output. The identity (0, 1) unless set_position_frames() sets it.
        self.register_buffer("position_centre", torch.zeros(num_scenes, 3))
        self.register_buffer("position_scale", torch.ones(num_scenes))
        self._query_mask: torch.Tensor | None = None
        self.register_load_state_dict_pre_hook(_default_generation)
        self.register_load_state_dict_pre_hook(_default_position_frames)
        self.register_load_state_dict_post_hook(lambda module, _: module._update_query_mask())
        # Convolutions run faster on channels-last tensors (oneDNN on CPUs, tensor cores on
        # GPUs), and a channels-last map flattens into a contiguous token sequence for free.
        self.backbone.to(memory_format=torch.channels_last)
        for branch in (self.position, self.orientation):
            branch.input_proj.to(memory_format=torch.channels_last)

        self.frozen: list[str] = []  # see freeze()

    @property
    def num_scenes(self) -> int:
        return self.position.queries.num_embeddings

    def freeze(self, trainable: list[str]) -> list[nn.Parameter]:
        """Freeze every parameter outside the submodules named in ``trainable`` (dotted
        names such as ``position.head``; empty: nothing frozen) and return those that train.

        Frozen for real: no gradient (``requires_grad`` off, so autograd records nothing
        through them and an optimiser built from the returned list holds no state for them),
        and always in eval mode, whatever ``train()`` is called with (BatchNorm statistics
        and dropout untouched). Parameters shared with a trainable part (the reference's
        shared positional tables) train only if they sit inside a named part.
        """
        names = dict(self.named_modules())
        missing = [t for t in trainable if t not in names]
        if missing:
            parts = ", ".join(sorted(n for n in names if n and n.count(".") <= 1))
            raise MsaprError(f"train.train_only: {', '.join(missing)} names no part of the "
                             f"model; its parts are: {parts}")
        keep = {id(p) for t in trainable for p in names[t].parameters()}
        for p in self.parameters():
            p.requires_grad_(not trainable or id(p) in keep)
        self.frozen = _frozen_parts(self)
        self.train(self.training)
        return [p for p in self.parameters() if p.requires_grad]

    def train(self, mode: bool = True) -> MSTransformer:
        super().train(mode)
        for name in self.frozen:
            self.get_submodule(name).eval()
        return self

    def forward(self, images: torch.Tensor, scene: torch.Tensor | None = None,
                return_attention: bool = False) -> dict[str, torch.Tensor]:
        """``images`` float RGB in [0, 1] ``(B, 3, H, W)``; ``scene`` LongTensor ``(B,)`` of
        scene indices to select (training: the ground truth), else each image's argmax.

        Returns ``position (B, 3)`` (metres, world), ``orientation (B, 4)`` (unit, w-first,
        camera-to-world), ``scene_log_probs (B, N)``, ``scene (B,)`` (the index used),
        ``position_scale (B,)`` (that scene's position frame scale: the loss's unit); with a
        shortlist also ``shortlist_log_probs (B, N)`` (the pooled classifier's) and
        ``shortlist (B, K)`` (the scenes decoded, ascending); with
        ``return_attention`` also ``attention``: head-averaged weights of the last encoder
        layer ``position_encoder (B, T_x, T_x)`` / ``orientation_encoder (B, T_q, T_q)`` and
        of the last decoder cross-attention ``position_decoder (B, N, T_x)`` /
        ``orientation_decoder (B, N, T_q)`` (tokens row-major over the feature map; zeros
        for scenes a shortlist left out).
        """
        x = (images - self.mean) / self.std
        # The body's dtype: float32, or bfloat16 after msapr.model.inference.for_inference.
        x = x.to(self.scene_classifier.weight.dtype)
        fx, fq = self.backbone(x)
        mask = self._query_mask
        if mask is not None and mask.device != images.device:
            mask = self._query_mask = mask.to(images.device)
        out: dict[str, torch.Tensor] = {}
        decoded = None
        k = min(self.cfg.scene_shortlist, self.num_scenes)
        if k:
            pooled = self.scene_shortlist(fx, fq)
            out["shortlist_log_probs"] = F.log_softmax(pooled, dim=-1)
            decoded = out["shortlist"] = select(pooled, k, scene)
        ex, att_x = self.position(fx, return_attention, mask, decoded)  # (B, N or K, C_d)
        eq, att_q = self.orientation(fq, return_attention, mask, decoded)
        logits = self.scene_classifier(torch.cat([ex, eq], dim=-1)).squeeze(-1).float()
        if decoded is None:
            log_probs = F.log_softmax(logits, dim=-1)
        else:
            log_probs = combine(out["shortlist_log_probs"], decoded, logits)
        if decoded is None:
            scene = log_probs.argmax(dim=-1) if scene is None else scene
            row = scene
        elif scene is None:  # the most probable decoded scene: the argmax, ties aside
            row = log_probs.gather(1, decoded).argmax(dim=-1)
            scene = decoded.gather(1, row.unsqueeze(-1)).squeeze(-1)
        else:  # the given scene's place among the decoded ones (select forced it in)
            row = (decoded == scene.unsqueeze(-1)).int().argmax(dim=-1)
        index = row.view(-1, 1, 1).expand(-1, 1, ex.shape[-1])
        scale = self.position_scale[scene]
        position = (self.position_centre[scene]
                    + scale.unsqueeze(-1) * self.position.head(ex.gather(1, index).squeeze(1)))
        q = self.orientation.head(eq.gather(1, index).squeeze(1))
        out.update({
            "position": position,
            "position_scale": scale,
            "orientation": F.normalize(q.float(), dim=-1),
            "scene_log_probs": log_probs,
            "scene": scene,
        })
        if return_attention:
            out["attention"] = {
                "position_encoder": att_x["encoder"],
                "orientation_encoder": att_q["encoder"],
                "position_decoder": self._all_scenes(att_x["decoder"], decoded),
                "orientation_decoder": self._all_scenes(att_q["decoder"], decoded),
            }
        return out

    def _all_scenes(self, weights: torch.Tensor, decoded: torch.Tensor | None) -> torch.Tensor:
        """Decoder weights ``(B, K, T)`` of the ``decoded (B, K)`` scenes as ``(B, N, T)``."""
        if decoded is None:
            return weights
        full = weights.new_zeros(weights.shape[0], self.num_scenes, weights.shape[-1])
        return full.scatter(1, decoded.unsqueeze(-1).expand_as(weights), weights)

    def set_position_frames(self, scenes: list[int], positions: list[np.ndarray]) -> None:
        """Fix the position frame of each scene index in ``scenes`` from its training camera
        centres (``positions[i]``, ``(n, 3)`` metres, world): centre = their mean, scale =
        their RMS distance from it (at least 1 mm). See ``model.position_frame``."""
        with torch.no_grad():
            for s, xyz in zip(scenes, positions, strict=True):
                xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
                if not len(xyz):
                    raise ValueError(f"scene index {s} has no training positions")
                centre = xyz.mean(axis=0)
                rms = float(np.sqrt(((xyz - centre) ** 2).sum(axis=1).mean()))
                self.position_centre[s] = torch.from_numpy(centre)
                self.position_scale[s] = max(rms, 1e-3)

    def _update_query_mask(self) -> None:
        g = self.scene_generation
        if bool((g == g[0]).all()):
            self._query_mask = None
        else:  # query i sees query j when j is not newer than i
            self._query_mask = g.view(1, -1) <= g.view(-1, 1)

    def add_scenes(self, n: int) -> int:
        """Append ``n`` scene queries per branch (new rows normal(0, 1), old rows kept, so old
        indices keep their meaning) as a new generation; returns the new number of scenes.
        Rebuild the optimiser afterwards: the query parameters are new tensors.

        The decoders' self-attention would mix the new queries into the old scenes' outputs;
        the old queries are masked from the new ones instead, so each old scene's embeddings
        stay exactly as they were (what changes for old images is the scene classifier's
        softmax, which now has more scenes, and whatever a fine-tune changes in the shared
        weights). New queries attend to all older ones."""
        if n < 0:
            raise ValueError("add_scenes(n) needs n >= 0")
        if n == 0:
            return self.num_scenes
        for branch in (self.position, self.orientation):
            old = branch.queries.weight
            new = nn.Embedding(old.shape[0] + n, old.shape[1], device=old.device,
                               dtype=old.dtype)
            with torch.no_grad():
                new.weight[: old.shape[0]] = old
            new.weight.requires_grad_(old.requires_grad)
            branch.queries = new
        g = self.scene_generation
        self.scene_generation = torch.cat([g, g.new_full((n,), int(g.max()) + 1)])
        self.position_centre = torch.cat([self.position_centre,
                                          self.position_centre.new_zeros(n, 3)])
        self.position_scale = torch.cat([self.position_scale, self.position_scale.new_ones(n)])
        if self.cfg.scene_shortlist:
            self.scene_shortlist.grow(n)
        self._update_query_mask()
        return self.num_scenes


def _frozen_parts(model: nn.Module) -> list[str]:
    """The largest submodules that have parameters and none of them trains."""
    out: list[str] = []

    def walk(module: nn.Module, prefix: str) -> None:
        params = list(module.parameters())
        if params and not any(p.requires_grad for p in params):
            out.append(prefix)
            return
        for name, child in module.named_children():
            walk(child, f"{prefix}.{name}" if prefix else name)

    if any(not p.requires_grad for p in model.parameters()):
        walk(model, "")
    return out


def _default_generation(module: MSTransformer, state_dict: dict, prefix: str, *args) -> None:
    """State dicts from before scene generations existed (and the reference's): every scene
    of the first generation."""
    key = prefix + "scene_generation"
    if key not in state_dict:
        n = state_dict[prefix + "position.queries.weight"].shape[0]
        state_dict[key] = torch.zeros(n, dtype=torch.long)


def _default_position_frames(module: MSTransformer, state_dict: dict, prefix: str,
                             *args) -> None:
    """State dicts from before position frames existed (and the reference's): world
    coordinates, the identity frame."""
    n = state_dict[prefix + "position.queries.weight"].shape[0]
    state_dict.setdefault(prefix + "position_centre", torch.zeros(n, 3))
    state_dict.setdefault(prefix + "position_scale", torch.ones(n))


def build_model(cfg: ModelConfig, num_scenes: int, load_backbone_weights: bool = True
                ) -> MSTransformer:
    """The MS-Transformer for ``num_scenes`` scenes. With ``load_backbone_weights`` the
    backbone's weights come from ``cfg.backbone_weights`` (see :mod:`msapr.model.backbone`;
    a clear ``MsaprError`` if they cannot be found); without, the backbone is random (use it
    when a checkpoint's weights are loaded next)."""
    cfg.validate()
    return MSTransformer(cfg, num_scenes, build_backbone(cfg, load_backbone_weights))
