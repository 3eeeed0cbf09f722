"""The augmentation recipe, all of it: where the crop lies, colour jitter and rotation on the
training device, and the test-time view. uint8 stream batches in, float ``[0, 1]`` crops out.

Recipes (``AugmentConfig``, paper sec. 4 / the reference implementation):

* train: a ``crop x crop`` window per sample, random (``train_crop="random"``, the
  reference's RandomCrop) or central (``"centre"``, the test transform its Cambridge stage 1
  trains with), then colour jitter with torchvision's ``ColorJitter`` semantics
  (:mod:`msapr.pipeline.color`; ``brightness``, ``contrast``, ``saturation``, ``hue``, per
  sample with probability ``color_p``; ``color_jitter="jiggle"`` takes kornia's ColorJiggle
  instead, as `tiny` does); optionally an in-plane rotation first;
* test (validation, evaluation, predict): the centre window.

The window is cut in the stream's loader workers when images differ in size
(:func:`~msapr.pipeline.crops.stream_crop` says which kind for a split); the same offsets
otherwise here, both from :mod:`msapr.pipeline.crops`.
Normalisation is not part of either: the model normalises with its backbone's statistics.

Poses. A crop is treated as pose-preserving, as the paper does (it moves the principal point
off centre, which an absolute-pose regressor is asked to ignore), unless
``augment.crop_turn_fov`` gives the images' horizontal field of view: a random training crop
is then labelled as the view of the same camera turned to look at the crop's centre (a yaw
and a pitch of ``atan(shift / focal)`` about the image centre, no roll, position unchanged;
:func:`msapr.pipeline.crops.crop_ray`, :func:`msapr.geometry.pose.turn_to_ray`), which is
what the window shows up to the small perspective difference between a shifted window and a
turned camera. Flips and zoom/rescale have no correct label for an absolute pose (a mirrored
image is no view of the scene; a zoom is a change of focal length, not of pose), so they are
not offered (``AugmentConfig`` has no such setting; unknown settings are errors). An in-plane
rotation by ``theta`` about the image centre (counter-clockwise as displayed) is the view of
the same camera rolled about its optical axis: the camera-to-world orientation becomes
``q * q_z(theta)`` (w-first, ``q_z = (cos theta/2, 0, 0, sin theta/2)``), the position is
unchanged. It is exact for a camera whose principal point is the image centre; corners
without data are black. A turn (``augment.turn_deg``, :func:`turn_view`) is the view of the
same camera turned about its centre by a yaw and a pitch: the window reprojected through a
homography, exact whatever the scene's depth, the label ``q * q_yaw * q_pitch``.

Determinism: every random parameter is drawn from torch's global CPU generator, seeded from
``(seed, step)`` inside ``torch.random.fork_rng`` (the caller's RNG state is left as it
was), whatever the images' device, so a resumed run augments step ``k`` exactly as the
uninterrupted run did.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from kornia.augmentation import ColorJiggle
from kornia.geometry.transform import rotate, warp_perspective
from msapr.config.errors import MsaprError
from msapr.config.run import AugmentConfig
from msapr.geometry.pose import turn_to_ray
from msapr.geometry.pose_torch import canonical_quat, quat_multiply
from msapr.pipeline.color import color_jitter, sample_jitter
from msapr.pipeline.crops import centre_offset, crop_ray, focal_px, random_offset, stream_crop


class AugmentError(MsaprError):
    """An augmentation setting or input that cannot work; names the option."""


def has_jitter(cfg: AugmentConfig) -> bool:
    return bool(cfg.brightness or cfg.contrast or cfg.saturation or cfg.hue)


def step_seed(seed: int, step: int) -> int:
    """The torch seed of one batch's augmentation, from the run's seed and the step."""
    words = np.random.SeedSequence([int(seed) & (2**64 - 1), int(step) & (2**64 - 1), 0xA6])
    return int(words.generate_state(1, dtype=np.uint64)[0] >> 1)


def rotate_in_plane(image: torch.Tensor, orientation: torch.Tensor,
                    angle_deg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate float images ``(B, C, H, W)`` about their centre by ``angle_deg`` ``(B,)``
    (counter-clockwise as displayed) and update the camera-to-world orientations ``(B, 4)``
    (w, x, y, z) to match: ``q' = q * q_z(angle)``, canonical (``w >= 0``)."""
    angle = angle_deg.to(image.device, image.dtype)
    out = rotate(image, angle, mode="bilinear", padding_mode="zeros", align_corners=True)
    half = torch.deg2rad(angle_deg.to(orientation.device, torch.float64)) / 2
    zero = torch.zeros_like(half)
    q_z = torch.stack((half.cos(), zero, zero, half.sin()), dim=-1)
    q = canonical_quat(quat_multiply(orientation.to(torch.float64), q_z))
    return out, q.to(orientation.dtype)


def turn_matrix(yaw_deg: torch.Tensor, pitch_deg: torch.Tensor) -> torch.Tensor:
    """``(B, 3, 3)`` float64 rotations from a turned camera's frame to the camera's own: a yaw
    about its y axis (positive: to the right), then a pitch about the turned x axis (positive:
    down, y being down), no roll, as :func:`msapr.geometry.pose.turn_to_ray`. The third
    column is the direction the turned camera looks along."""
    psi = torch.deg2rad(yaw_deg.to(torch.float64))
    phi = torch.deg2rad(pitch_deg.to(torch.float64))
    cy, sy, cp, sp = psi.cos(), psi.sin(), phi.cos(), phi.sin()
    zero = torch.zeros_like(psi)
    # R_y(yaw) @ R_x(-pitch)
    return torch.stack((
        torch.stack((cy, -sy * sp, sy * cp), -1),
        torch.stack((zero, cp, sp), -1),
        torch.stack((-sy, -cy * sp, cy * cp), -1),
    ), -2)


def turn_view(image: torch.Tensor, orientation: torch.Tensor, focal: torch.Tensor,
              yaw_deg: torch.Tensor, pitch_deg: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """What the camera of each float image ``(B, C, H, W)`` would see turned about its
    centre by ``yaw_deg`` and ``pitch_deg`` ``(B,)`` (:func:`turn_matrix`), with its
    orientation ``(B, 4)`` (camera-to-world, w, x, y, z) turned to match.

    A turn about the centre moves no point relative to another, whatever its depth, so the
    new view is the old one reprojected through the homography ``K R^T K^-1`` (``K``: focal
    ``focal`` ``(B,)`` pixels, principal point at the image centre): exact for a pinhole
    camera, up to bilinear resampling; where the turned camera sees beyond the image is
    black. The position does not change."""
    b, _, h, w = image.shape
    rot = turn_matrix(yaw_deg, pitch_deg)  # (B, 3, 3), turned frame -> camera frame
    f = focal.to(torch.float64).reshape(b)
    k = torch.zeros(b, 3, 3, dtype=torch.float64)
    k[:, 0, 0], k[:, 1, 1], k[:, 2, 2] = f, f, 1.0
    k[:, 0, 2], k[:, 1, 2] = (w - 1) / 2, (h - 1) / 2
    # source pixel -> turned pixel (kornia's warp maps source to destination points)
    m = k @ rot.transpose(1, 2) @ torch.linalg.inv(k)
    out = warp_perspective(image, m.to(image.device, image.dtype), (h, w), mode="bilinear",
                           padding_mode="zeros", align_corners=True)
    turned = turn_to_ray(orientation.detach().cpu().double().numpy(), rot[:, :, 2].numpy())
    return out, torch.from_numpy(turned).to(orientation.device, orientation.dtype)


def crop_batch(image: torch.Tensor, top: torch.Tensor, left: torch.Tensor,
               size: int) -> torch.Tensor:
    """Per-sample ``size x size`` windows of ``image (B, C, H, W)`` at ``top``/``left``
    ``(B,)`` integer offsets: exact pixel copies (no resampling)."""
    b = image.shape[0]
    rows = (top.to(image.device)[:, None] + torch.arange(size, device=image.device))  # (B, S)
    cols = (left.to(image.device)[:, None] + torch.arange(size, device=image.device))  # (B, S)
    idx = torch.arange(b, device=image.device)[:, None, None]
    # (B, S, S, C) gathered with advanced indexing, back to (B, C, S, S)
    return image.permute(0, 2, 3, 1)[idx, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


class Augmenter:
    """``augment(batch, step, seed)``: a stream batch made ready for the model.

    ``batch["image"]`` uint8 ``(B, 3, H, W)`` on any device becomes float32
    ``(B, 3, crop, crop)`` in ``[0, 1]`` on that device; ``orientation`` is updated when a
    rotation or a turn is applied, and for a random crop with ``crop_turn_fov``; other
    entries pass through. A crop's turn and a view's turn take each image's focal length
    from ``batch["focal"]`` (the stream's, from the pack's field of view or
    ``crop_turn_fov``) or else from ``crop_turn_fov`` and the width. ``train=False`` gives
    the test recipe (centre crop, nothing random). The parameters used last are in
    :attr:`last_params` (``top``, ``left``, ``angle_deg``, and ``yaw_deg``, ``pitch_deg``
    with a turn; CPU tensors).
    """

    def __init__(self, cfg: AugmentConfig, train: bool):
        cfg.validate()
        self.cfg, self.train = cfg, train
        self.jitter = train and has_jitter(cfg)
        self.jiggle = None
        if self.jitter and cfg.color_jitter == "jiggle":
            self.jiggle = ColorJiggle(brightness=cfg.brightness, contrast=cfg.contrast,
                                      saturation=cfg.saturation, hue=cfg.hue, p=cfg.color_p)
        self.last_params: dict[str, torch.Tensor] = {}

    def check(self, height: int, width: int) -> None:
        """Refuse images the crop does not fit (call at start-up with the stream's
        ``image_hw``); a crop is never made by silently resizing."""
        if self.cfg.crop > min(height, width):
            raise AugmentError(
                f"augment.crop={self.cfg.crop} is larger than the images ({width}x{height}); "
                "use a smaller crop or re-pack with a larger --resize-short")

    def __call__(self, batch: dict[str, Any], step: int, seed: int) -> dict[str, Any]:
        image = batch["image"]
        if image.dtype != torch.uint8 or image.dim() != 4 or image.shape[1] != 3:
            raise AugmentError(f"expected a uint8 (B, 3, H, W) image batch, got {image.dtype} "
                               f"{tuple(image.shape)}")
        b, _, h, w = image.shape
        self.check(h, w)
        c = self.cfg.crop
        out = dict(batch)
        x = image.float().div_(255.0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(step_seed(seed, step))
            angle = torch.zeros(b)
            if self.train and self.cfg.rotate_deg > 0:
                angle = (torch.rand(b) * 2 - 1) * self.cfg.rotate_deg
                x, out["orientation"] = rotate_in_plane(x, batch["orientation"], angle)
            random_crop = stream_crop(self.cfg, self.train) == "random"
            if random_crop:
                shift = self.cfg.crop_shift
                top = random_offset(h, c, torch.rand(b), shift).long().clamp_(max=h - c)
                left = random_offset(w, c, torch.rand(b), shift).long().clamp_(max=w - c)
            else:
                top = torch.full((b,), centre_offset(h, c), dtype=torch.long)
                left = torch.full((b,), centre_offset(w, c), dtype=torch.long)
            if (h, w) != (c, c):
                x = crop_batch(x, top, left, c)
                if random_crop and self.cfg.crop_turn_fov:
                    q = out["orientation"]
                    focal = batch.get("focal")  # per image, as the stream found it
                    focal = (focal_px(w, self.cfg.crop_turn_fov) if focal is None
                             else focal.cpu().double().numpy())
                    ray = crop_ray(top.numpy(), left.numpy(), c, h, w, focal)
                    turned = turn_to_ray(q.detach().cpu().double().numpy(), ray)
                    out["orientation"] = torch.from_numpy(turned).to(q.device, q.dtype)
            if self.train and self.cfg.turn_deg > 0 and b:
                yaw = (torch.rand(b) * 2 - 1) * self.cfg.turn_deg
                pitch = (torch.rand(b) * 2 - 1) * self.cfg.turn_deg
                focal = batch.get("focal")
                if focal is None:  # cut here: the images are as stored
                    focal = torch.full((b,), float(focal_px(w, self.cfg.crop_turn_fov)))
                x, out["orientation"] = turn_view(x, out["orientation"], focal.cpu(), yaw,
                                                  pitch)
            factors = torch.tensor([[1.0, 1.0, 1.0, 0.0]]).expand(b, 4)
            if self.jiggle is not None and b:
                x = self.jiggle(x)
            elif self.jitter and b:
                cfg = self.cfg
                factors, order = sample_jitter(b, cfg.brightness, cfg.contrast,
                                               cfg.saturation, cfg.hue, cfg.color_p)
                x = color_jitter(x, factors, order)
        self.last_params = {"top": top, "left": left, "angle_deg": angle, "jitter": factors}
        if self.train and self.cfg.turn_deg > 0 and b:
            self.last_params.update(yaw_deg=yaw, pitch_deg=pitch)
        out["image"] = x.clamp_(0.0, 1.0).contiguous()
        return out


