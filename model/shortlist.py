"""A cheap scene shortlist (``model.scene_shortlist = K``): decode K scenes, not all N.

The paper's model decodes every scene's query for every image, so the decoders' cost grows
with the number of scenes (their self-attention with its square). With a shortlist, a linear
classifier on the backbone's two maps, average-pooled, scores all N scenes; only K of them
are decoded:

* training (the ground-truth scene given): the true scene and the K - 1 other scenes the
  pooled classifier scores highest, the hard negatives;
* inference: the K scenes the pooled classifier scores highest.

The scene distribution stays over all N scenes: a scene outside the shortlist keeps the
pooled classifier's probability, and the shortlist's total pooled probability is shared out
by the decoder classifier's softmax over the K decoded scenes,

    p(s) = p_pool(s)                          s not decoded
    p(s) = P_pool(shortlist) * p_dec(s | K)   s decoded

so with K = N it is the paper's distribution exactly, and the argmax is always a decoded
scene (each decoded scene's share is at least the shortlist's mean pooled probability, which
no scene left out exceeds). The pooled classifier trains with its own NLL term beside the
model's (``shortlist_log_probs``, see :mod:`msapr.model.loss`). It reads the maps detached
(``model.shortlist_trains_backbone`` false, the default), so that term and the shortlist's
share of the scene NLL train only the pooled classifier and the backbone learns from the
paper's losses alone; true lets them train the backbone too.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SceneShortlist(nn.Module):
    """``Linear(C_x + C_q, N)`` on the average-pooled position and orientation maps
    (detached from the backbone unless ``trains_backbone``)."""

    def __init__(self, in_features: int, num_scenes: int, trains_backbone: bool = False):
        super().__init__()
        self.classifier = nn.Linear(in_features, num_scenes)
        self.trains_backbone = trains_backbone

    def forward(self, fx: torch.Tensor, fq: torch.Tensor) -> torch.Tensor:
        """``fx (B, C_x, h, w)``, ``fq (B, C_q, h', w')`` -> logits ``(B, N)`` (float32)."""
        if not self.trains_backbone:
            fx, fq = fx.detach(), fq.detach()
        pooled = torch.cat([fx.float().mean((-2, -1)), fq.float().mean((-2, -1))], dim=-1)
        with torch.autocast(fx.device.type, enabled=False):
            return self.classifier(pooled)

    def grow(self, n: int) -> None:
        """Append ``n`` scenes' rows (new rows as a fresh Linear draws them)."""
        old = self.classifier
        fresh = nn.Linear(old.in_features, n, device=old.weight.device, dtype=old.weight.dtype)
        new = nn.Linear(old.in_features, old.out_features + n, device=old.weight.device,
                        dtype=old.weight.dtype)
        with torch.no_grad():
            new.weight.copy_(torch.cat([old.weight, fresh.weight]))
            new.bias.copy_(torch.cat([old.bias, fresh.bias]))
        self.classifier = new


def select(logits: torch.Tensor, k: int, scene: torch.Tensor | None) -> torch.Tensor:
    """The ``(B, k)`` scene indices to decode, ascending: the top ``k`` of ``logits``, with
    ``scene (B,)`` (when given) forced in."""
    score = logits.detach()
    if scene is not None:
        score = score.scatter(1, scene.view(-1, 1), float("inf"))
    return score.topk(k, dim=-1).indices.sort(dim=-1).values


def combine(pooled_log_probs: torch.Tensor, index: torch.Tensor,
            decoded_logits: torch.Tensor) -> torch.Tensor:
    """Log-probabilities over all N scenes ``(B, N)`` from the pooled classifier's
    ``(B, N)``, the decoded scenes ``index (B, K)`` and their decoder logits ``(B, K)``."""
    mass = pooled_log_probs.gather(1, index).logsumexp(dim=-1, keepdim=True)
    return pooled_log_probs.scatter(1, index, mass + F.log_softmax(decoded_logits, dim=-1))
