"""The multi-scene camera pose loss (paper sec. 3.2).

    L_x = ||x0 - x||_2,  L_q = ||q0 - q / ||q|| ||_2   (each averaged over the batch)
    L_p = L_x exp(-s_x) + s_x + L_q exp(-s_q) + s_q      (learned s_x, s_q; Kendall et al.)
      or  beta_x L_x + beta_q L_q                        (``learn_weights=False``)
    loss = L_p + scene_weight * NLL(scene log-probabilities, ground-truth scene)
           (+ scene_weight * the shortlist classifier's NLL, with model.scene_shortlist > 0)

With ``scene_smoothing`` = e > 0 each scene term is label-smoothed: (1 - e) NLL + e times the
mean over the N scenes of -log p(scene), the cross-entropy against a target that gives the
true scene 1 - e and spreads e evenly over all N (Szegedy et al., 2016); ``scene_nll`` stays
the plain NLL, the measure validation and the report share.

``x0``: ground-truth camera centre (world); L_x is in metres, or with
``model.position_frame="scene"`` in units of each sample's scene scale (the model's
``position_scale`` output); ``q0``: ground-truth unit quaternion (w, x, y, z),
camera-to-world, as the stream delivers them. ``s_x`` and ``s_q`` are parameters of this
module (trainable only with ``learn_weights``), so a wrapper that holds model and loss puts
them under DDP with everything else.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from msapr.config.run import LossConfig
from torch import nn


class PoseLoss(nn.Module):
    def __init__(self, cfg: LossConfig):
        super().__init__()
        self.cfg = cfg
        self.s_x = nn.Parameter(torch.tensor(float(cfg.s_x)), requires_grad=cfg.learn_weights)
        self.s_q = nn.Parameter(torch.tensor(float(cfg.s_q)), requires_grad=cfg.learn_weights)

    def forward(self, outputs: dict[str, torch.Tensor], position: torch.Tensor,
                orientation: torch.Tensor, scene: torch.Tensor) -> dict[str, torch.Tensor]:
        """``outputs``: the model's dict (``position (B, 3)``, ``orientation (B, 4)``,
        ``scene_log_probs (B, N)``, optional ``position_scale (B,)``); targets
        ``position (B, 3)``, ``orientation (B, 4)`` and ``scene (B,)``. Returns scalar tensors
        ``loss`` (the total), ``pose`` (L_p), ``position`` (L_x), ``orientation`` (L_q),
        ``scene_nll``, ``s_x``, ``s_q`` (and ``shortlist_nll`` when the outputs have
        ``shortlist_log_probs``)."""
        l_x = torch.linalg.vector_norm(position - outputs["position"], dim=-1)
        if "position_scale" in outputs:  # the scene's position frame unit (1 for metres)
            l_x = l_x / outputs["position_scale"]
        l_x = l_x.mean()
        q = F.normalize(outputs["orientation"], dim=-1)
        l_q = torch.linalg.vector_norm(orientation - q, dim=-1).mean()
        if self.cfg.learn_weights:
            pose = (l_x * torch.exp(-self.s_x) + self.s_x
                    + l_q * torch.exp(-self.s_q) + self.s_q)
        else:
            pose = self.cfg.beta_x * l_x + self.cfg.beta_q * l_q
        nll = F.nll_loss(outputs["scene_log_probs"], scene)
        scene_terms = self._smoothed(nll, outputs["scene_log_probs"])
        extra = {}
        if "shortlist_log_probs" in outputs:  # the pooled classifier that picks the shortlist
            extra["shortlist_nll"] = F.nll_loss(outputs["shortlist_log_probs"], scene)
            scene_terms = scene_terms + self._smoothed(extra["shortlist_nll"],
                                                       outputs["shortlist_log_probs"])
        return {
            "loss": pose + self.cfg.scene_weight * scene_terms,
            "pose": pose,
            "position": l_x,
            "orientation": l_q,
            "scene_nll": nll,
            "s_x": self.s_x.detach().clone(),
            "s_q": self.s_q.detach().clone(),
            **extra,
        }

    def _smoothed(self, nll: torch.Tensor, log_probs: torch.Tensor) -> torch.Tensor:
        e = self.cfg.scene_smoothing
        if not e:
            return nll
        return (1 - e) * nll - e * log_probs.mean(dim=-1).mean()
