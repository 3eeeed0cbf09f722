"""Colour jitter with torchvision's ``ColorJitter`` semantics, batched, per sample, on any
device (the reference implementation's train transform is ``ColorJitter(0.5, 0.5, 0.5, 0.2)``).

For each image, with factors ``b``, ``c``, ``s`` (drawn from ``[1 - v, 1 + v]``) and a hue
shift ``h`` (from ``[-v, v]``), applied in a random order of the four, on float RGB in
``[0, 1]`` (as torchvision's tensor functions):

* brightness: ``clamp(b * x)``;
* contrast: ``clamp(c * x + (1 - c) * mean(gray(x)))``, the mean over the whole image;
* saturation: ``clamp(s * x + (1 - s) * gray(x))``;
* hue: to HSV, ``H = (H + h) mod 1``, back to RGB;

with ``gray = 0.2989 R + 0.587 G + 0.114 B``. (kornia's ``ColorJiggle`` differs: additive
brightness, contrast without the mean.) ``tests/test_augment.py`` checks this module against
an independent per-pixel implementation of those formulas.
"""

from __future__ import annotations

import torch

_GRAY = (0.2989, 0.587, 0.114)
OPS = ("brightness", "contrast", "saturation", "hue")


def _gray(x: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` luma of RGB ``(B, 3, H, W)``."""
    r, g, b = x.unbind(1)
    return (_GRAY[0] * r + _GRAY[1] * g + _GRAY[2] * b).unsqueeze(1)


def _blend(x: torch.Tensor, other: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    f = factor.view(-1, 1, 1, 1)
    return (f * x + (1.0 - f) * other).clamp_(0.0, 1.0)


def rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    """HSV ``(B, 3, H, W)`` (each in ``[0, 1]``) from RGB in ``[0, 1]``."""
    r, g, b = x.unbind(1)
    maxc = x.amax(1)
    minc = x.amin(1)
    eqc = maxc == minc
    cr = maxc - minc
    ones = torch.ones_like(maxc)
    s = cr / torch.where(eqc, ones, maxc)
    div = torch.where(eqc, ones, cr)
    rc, gc, bc = (maxc - r) / div, (maxc - g) / div, (maxc - b) / div
    hr = (maxc == r) * (bc - gc)
    hg = ((maxc == g) & (maxc != r)) * (2.0 + rc - bc)
    hb = ((maxc != g) & (maxc != r)) * (4.0 + gc - rc)
    h = torch.fmod((hr + hg + hb) / 6.0 + 1.0, 1.0)
    return torch.stack((h, s, maxc), dim=1)


def hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """RGB ``(B, 3, H, W)`` in ``[0, 1]`` from HSV in ``[0, 1]``."""
    h, s, v = x.unbind(1)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.to(torch.int64) % 6
    p = (v * (1.0 - s)).clamp(0.0, 1.0)
    q = (v * (1.0 - s * f)).clamp(0.0, 1.0)
    t = (v * (1.0 - s * (1.0 - f))).clamp(0.0, 1.0)
    # Per sector i: (R, G, B) = (v,t,p) (q,v,p) (p,v,t) (p,q,v) (t,p,v) (v,p,q).
    table = torch.stack((torch.stack((v, q, p, p, t, v)),
                         torch.stack((t, v, v, q, p, p)),
                         torch.stack((p, p, t, v, v, q))))  # (3, 6, B, H, W)
    index = i.unsqueeze(0).unsqueeze(0).expand(3, 1, *i.shape)
    return table.gather(1, index).squeeze(1).permute(1, 0, 2, 3)


def _apply(op: str, x: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    if op == "brightness":
        return _blend(x, torch.zeros_like(x), factor)
    if op == "contrast":
        mean = _gray(x).mean(dim=(1, 2, 3), keepdim=True)
        return _blend(x, mean, factor)
    if op == "saturation":
        return _blend(x, _gray(x), factor)
    hsv = rgb_to_hsv(x)
    hsv[:, 0] = torch.remainder(hsv[:, 0] + factor.view(-1, 1, 1), 1.0)
    return hsv_to_rgb(hsv)


def color_jitter(x: torch.Tensor, factors: torch.Tensor, order: torch.Tensor,
                 select: bool | None = None) -> torch.Tensor:
    """Jitter float RGB images ``x (B, 3, H, W)`` in ``[0, 1]``.

    ``factors (B, 4)``: per image the brightness, contrast and saturation factors and the hue
    shift (identity: ``1, 1, 1, 0``); ``order (B, 4)``: per image a permutation of ``0..3``
    (indices into :data:`OPS`), the order the four are applied in.

    On the CPU each round applies each operation to the images whose turn it is (skipping
    identity factors); on a GPU (or with ``select=True``) every operation runs on the whole
    batch and the results are selected per image: more arithmetic, but no host
    synchronisation. Both give the same images.
    """
    if select is None:
        select = x.device.type != "cpu"
    factors, order = factors.to(x.device), order.to(x.device)
    identity = factors.new_tensor([1.0, 1.0, 1.0, 0.0])
    out = x
    for rnd in range(4):
        step = order[:, rnd]
        if not select:
            parts = out.clone()
            for k, op in enumerate(OPS):
                idx = ((step == k) & (factors[:, k] != identity[k])).nonzero().squeeze(1)
                if len(idx):
                    parts[idx] = _apply(op, out[idx], factors[idx, k])
        else:
            parts = out
            for k, op in enumerate(OPS):
                pick = (step == k).view(-1, 1, 1, 1)
                parts = torch.where(pick, _apply(op, out, factors[:, k]), parts)
        out = parts
    return out


def sample_jitter(batch: int, brightness: float, contrast: float, saturation: float,
                  hue: float, p: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(factors (B, 4), order (B, 4))`` drawn as torchvision's ``ColorJitter.get_params``
    does, per image, from torch's global CPU generator; an image is left alone (identity
    factors) with probability ``1 - p``."""
    lo = torch.tensor([1 - brightness, 1 - contrast, 1 - saturation, -hue])
    hi = torch.tensor([1 + brightness, 1 + contrast, 1 + saturation, hue])
    factors = lo + (hi - lo) * torch.rand(batch, 4)
    factors[:, :3].clamp_(min=0.0)
    order = torch.argsort(torch.rand(batch, 4), dim=1)
    if p < 1.0:
        skip = torch.rand(batch) >= p
        factors[skip] = torch.tensor([1.0, 1.0, 1.0, 0.0])
    return factors, order
