"""What the model looks at: the paper's attention figures (sec. 4.6, figures 3 and 4).

* Figure 3: the **last encoder layer**'s self-attention of the position branch (reduction
  level 4, 14x14 tokens at 224) and of the orientation branch (level 3, 28x28 tokens),
  averaged over heads; each token's value is the attention it **receives**, averaged over
  all query tokens, so the map shows which image regions the encoder draws on.
* Figure 4: the **position decoder**'s cross-attention of its last layer, one map per scene
  query (averaged over heads): the scene the image comes from should attend most sharply.

Maps are upsampled (bilinear) to the crop, placed where the crop lies in the original image,
colour-coded and blended over it; the rest of the image, which the model never saw, is dimmed.
Each map is normalised to [0, 1] by its minimum and maximum; the per-scene decoder maps share
one minimum and maximum so that their strengths compare.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from msapr.config.errors import MsaprError
from msapr.config.version import MSAPR_VERSION
from msapr.evaluate.predict import Scenes, scene_names
from msapr.evaluate.preprocess import Preprocessed, load_rgb, preprocess_pil
from msapr.model.checkpoint import load_model
from msapr.model.device import resolve_device
from msapr.model.temperature import tempered
from msapr.storage import atomic
from PIL import Image, ImageDraw, ImageFont

ALPHA = 0.5  # heat-map opacity over the image
DIM = 0.35  # brightness kept outside the crop
CMAP = "jet"  # the paper's figures use a rainbow heat map
# Long side of a tile in the composite figures (single-map files keep the image's size): big
# photos shrink, small images (synthetic data is often 64x48) grow enough to be looked at.
TILE_MIN, TILE_MAX = 320, 640


@dataclass
class AttentionMaps:
    """Normalised attention of one image, on the token grids, all in [0, 1].

    ``position_encoder (h4, w4)``, ``orientation_encoder (h3, w3)``: attention received per
    token, last encoder layer, head mean. ``position_decoder (N, h4, w4)``: each scene
    query's cross-attention over the position tokens, last decoder layer, head mean, one
    shared normalisation. ``scenes``: ``dataset/scene`` names in index order;
    ``scene_probs (N,)``: the classifier's probabilities (at the checkpoint's temperature);
    ``scene``: its argmax.
    """

    position_encoder: np.ndarray
    orientation_encoder: np.ndarray
    position_decoder: np.ndarray
    scenes: list[str]
    scene_probs: np.ndarray
    scene: int


def normalise(a: np.ndarray) -> np.ndarray:
    """Min-max scale to [0, 1] (a constant map becomes all zeros)."""
    a = np.asarray(a, dtype=np.float32)
    lo, hi = float(a.min()), float(a.max())
    return (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)


def _grid(tokens: int) -> tuple[int, int]:
    side = math.isqrt(tokens)
    if side * side != tokens:  # crops are square, so token grids are too
        raise ValueError(f"{tokens} attention tokens do not form a square grid")
    return side, side


def _head_mean(a: torch.Tensor) -> torch.Tensor:
    """``(H, L, S)`` or ``(L, S)`` attention of one image to ``(L, S)``."""
    return a.float().mean(0) if a.dim() == 3 else a.float()


def received(self_attention: torch.Tensor) -> np.ndarray:
    """Attention received per key token (mean over queries) of one image's self-attention
    ``(H, T, T)`` or ``(T, T)``, reshaped to its square token grid."""
    a = _head_mean(self_attention).mean(0)
    return a.reshape(_grid(a.numel())).cpu().numpy()


def per_query(cross_attention: torch.Tensor) -> np.ndarray:
    """One map per query ``(N, h, w)`` from one image's cross-attention ``(H, N, T)`` or
    ``(N, T)``."""
    a = _head_mean(cross_attention)
    return a.reshape(a.shape[0], *_grid(a.shape[1])).cpu().numpy()


@torch.inference_mode()
def attention_maps(model: torch.nn.Module, image: torch.Tensor, scenes: Scenes,
                   temperature: float | None = None) -> AttentionMaps:
    """The normalised maps of one uint8 crop ``image (3, S, S)`` (see :class:`AttentionMaps`);
    the scene probabilities at ``temperature`` (the checkpoint's, as eval and predict give
    them; ``None``: as the model gives them)."""
    device = next(model.parameters()).device
    x = image[None].to(device).float().div_(255.0)
    out = model(x, return_attention=True)
    att = out.get("attention")
    if not isinstance(att, dict):
        raise MsaprError("this model does not return attention maps (forward(..., "
                         "return_attention=True) gave no 'attention' dict)")
    return AttentionMaps(
        position_encoder=normalise(received(_last(att, "position_encoder")[0])),
        orientation_encoder=normalise(received(_last(att, "orientation_encoder")[0])),
        position_decoder=normalise(per_query(_last(att, "position_decoder")[0])),
        scenes=scene_names(scenes),
        scene_probs=tempered(out["scene_log_probs"][0].float(), temperature).exp().cpu().numpy(),
        scene=int(out["scene"][0]),
    )


def _last(att: dict, name: str) -> torch.Tensor:
    """The last layer's weights ``(B, [H,] L, S)`` of ``att[name]`` (a tensor, or a list of
    per-layer tensors)."""
    if name not in att:
        raise MsaprError(f"the model's attention output has no {name!r} "
                         f"(it has {', '.join(att)})")
    a = att[name]
    return a[-1] if isinstance(a, (list, tuple)) else a


# ----------------------------------------------------------------------------- drawing


def overlay(img: Image.Image, heat: np.ndarray, box: tuple[float, float, float, float],
            alpha: float = ALPHA, cmap: str = CMAP) -> Image.Image:
    """``img`` (RGB, any size) with ``heat (h, w)`` in [0, 1] upsampled onto ``box`` (the
    crop in ``img``'s pixels, ``left, top, right, bottom``), colour-coded and blended; pixels
    outside the box dimmed. Same size as ``img``."""
    from matplotlib import colormaps

    w, h = img.size
    left, top = max(0, round(box[0])), max(0, round(box[1]))
    right, bottom = min(w, round(box[2])), min(h, round(box[3]))
    t = torch.from_numpy(np.ascontiguousarray(heat, dtype=np.float32))[None, None]
    up = F.interpolate(t, size=(bottom - top, right - left), mode="bilinear",
                       align_corners=False)[0, 0].clamp_(0, 1).numpy()
    colour = (colormaps[cmap](up)[..., :3] * 255.0).astype(np.float32)
    base = np.asarray(img, dtype=np.float32)
    out = base * DIM
    region = base[top:bottom, left:right]
    out[top:bottom, left:right] = (1 - alpha) * region + alpha * colour
    return Image.fromarray(np.clip(out + 0.5, 0, 255).astype(np.uint8))


def _font(height: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=max(10, height // 18))


def caption(img: Image.Image, text: str) -> Image.Image:
    """``img`` with ``text`` in the top-left corner on a dark band (same size)."""
    img = img.copy()
    draw = ImageDraw.Draw(img)
    font = _font(img.size[1])
    l, t, r, b = draw.textbbox((0, 0), text, font=font)
    pad = max(2, (b - t) // 4)
    draw.rectangle((0, 0, r - l + 2 * pad, b - t + 2 * pad), fill=(0, 0, 0))
    draw.text((pad - l, pad - t), text, fill=(255, 255, 255), font=font)
    return img


def tile(images: list[Image.Image], captions: list[str], cols: int) -> Image.Image:
    """Equal-size images on a grid of ``cols`` columns, each scaled so that its long side is
    within ``TILE_MIN..TILE_MAX``, then captioned."""
    w, h = images[0].size
    s = min(max(1.0, TILE_MIN / max(w, h)), TILE_MAX / max(w, h))
    tw, th = max(1, round(w * s)), max(1, round(h * s))
    rows = math.ceil(len(images) / cols)
    sheet = Image.new("RGB", (cols * tw, rows * th), (255, 255, 255))
    for i, (im, text) in enumerate(zip(images, captions, strict=True)):
        if im.size != (tw, th):
            im = im.resize((tw, th), Image.Resampling.BILINEAR)
        sheet.paste(caption(im, text), ((i % cols) * tw, (i // cols) * th))
    return sheet


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "scene"


def render(img: Image.Image, pre: Preprocessed, maps: AttentionMaps,
           out_dir: Path) -> dict[str, Path]:
    """Write the figures for one image into ``out_dir``; returns ``{name: path}``.

    * ``position_encoder.png``, ``orientation_encoder.png``: figure 3's panels (image size);
    * ``encoder.png``: figure 3's row: input | position | orientation (tiles scaled to a
      long side of ``TILE_MIN..TILE_MAX`` pixels);
    * ``position_decoder_NN_<dataset>_<scene>.png``: figure 4's panel of scene ``NN``
      (image size), captioned with the scene name and its probability;
    * ``position_decoder.png``: all scenes' panels on one sheet;
    * ``maps.npz``: the normalised token-grid maps and the scene names;
    * ``attention.json``: what was drawn (scenes, probabilities, files, crop box).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}

    def save(name: str, im: Image.Image) -> None:
        files[name] = out_dir / f"{name}.png"
        with atomic.atomic_open(files[name]) as f:
            im.save(f, format="PNG")

    pos = overlay(img, maps.position_encoder, pre.box)
    ori = overlay(img, maps.orientation_encoder, pre.box)
    save("position_encoder", pos)
    save("orientation_encoder", ori)
    save("encoder", tile([img, pos, ori], ["input", "position encoder", "orientation encoder"],
                         cols=3))
    panels, captions = [], []
    width = len(str(len(maps.scenes) - 1))
    for i, name in enumerate(maps.scenes):
        mark = " (predicted)" if i == maps.scene else ""
        panels.append(overlay(img, maps.position_decoder[i], pre.box))
        captions.append(f"{name}  p={maps.scene_probs[i]:.2f}{mark}")
        save(f"position_decoder_{i:0{width}d}_{_slug(name)}", caption(panels[-1], captions[-1]))
    save("position_decoder", tile(panels, captions, cols=min(len(panels), 4)))

    files["maps"] = out_dir / "maps.npz"
    with atomic.atomic_open(files["maps"]) as f:
        np.savez_compressed(f, position_encoder=maps.position_encoder,
                            orientation_encoder=maps.orientation_encoder,
                            position_decoder=maps.position_decoder,
                            scene_probs=maps.scene_probs, scenes=np.array(maps.scenes))
    summary = {
        "scenes": maps.scenes, "scene_probs": [float(p) for p in maps.scene_probs],
        "predicted_scene": maps.scenes[maps.scene], "image_size": list(pre.size),
        "crop_box": [float(v) for v in pre.box],
        "files": {k: p.name for k, p in files.items()},
        "msapr_version": MSAPR_VERSION,
    }
    files["summary"] = out_dir / "attention.json"
    atomic.write_json(files["summary"], summary, indent=2)
    return files


def write_attention(checkpoint: str | Path, image: str | Path, out_dir: str | Path, *,
                    device: str = "auto") -> dict[str, Path]:
    """``msapr attention``: load the checkpoint, preprocess ``image`` as for prediction, and
    write the figures (see :func:`render`) into ``out_dir``."""
    atomic.check_output_dir(Path(out_dir), "--out")
    loaded = load_model(checkpoint, device=str(resolve_device(device)))
    model, cfg, scenes = loaded
    img = load_rgb(image)
    pre = preprocess_pil(img, cfg.augment.crop, cfg.augment.resize_short)
    maps = attention_maps(model, pre.image, scenes, loaded.scene_temperature)
    return render(img, pre, maps, Path(out_dir))
