"""Augmentation: exact crops, test view, determinism, colour jitter, rotation with its label."""

from __future__ import annotations

import colorsys
import math

import numpy as np
import pytest
import torch
from msapr.config.run import AugmentConfig
from msapr.config.structured import ConfigError, from_dict
from msapr.geometry.pose import c2w_matrix
from msapr.geometry.pose_torch import canonical_quat, quat_to_matrix
from msapr.pipeline.augment import Augmenter, AugmentError, focal_px, rotate_in_plane, turn_view
from msapr.pipeline.color import color_jitter, sample_jitter
from msapr.synth.render import Camera, Renderer
from msapr.synth.scenes import build_scene

NO_COLOUR = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


def batch(b=4, h=20, w=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = canonical_quat(torch.randn(b, 4, generator=g))
    return {"image": torch.randint(0, 256, (b, 3, h, w), dtype=torch.uint8, generator=g),
            "position": torch.randn(b, 3, generator=g), "orientation": q,
            "scene": torch.arange(b), "key": [f"k{i}" for i in range(b)]}


def test_train_crop_is_the_hand_computed_window_in_0_1():
    x = batch()
    aug = Augmenter(AugmentConfig(crop=12, **NO_COLOUR), train=True)
    out = aug(x, step=3, seed=7)
    assert out["image"].dtype == torch.float32 and out["image"].shape == (4, 3, 12, 12)
    top, left = aug.last_params["top"], aug.last_params["left"]
    for i in range(4):
        t, l = int(top[i]), int(left[i])
        assert 0 <= t <= 8 and 0 <= l <= 18
        want = x["image"][i, :, t:t + 12, l:l + 12].float() / 255.0
        assert torch.equal(out["image"][i], want)
    assert len(set(zip(top.tolist(), left.tolist(), strict=True))) > 1  # per sample
    # Labels pass through untouched without rotation.
    assert torch.equal(out["orientation"], x["orientation"]) and out["key"] == x["key"]


def test_crop_shift_keeps_the_random_crop_near_the_centre():
    x = batch(b=64, h=20, w=30)
    for shift, reach in ((0.0, (0, 0)), (0.5, (2, 4))):
        aug = Augmenter(AugmentConfig(crop=12, crop_shift=shift, **NO_COLOUR), train=True)
        out = aug(x, step=3, seed=7)
        top, left = aug.last_params["top"], aug.last_params["left"]
        assert (top - 4).abs().max() <= reach[0] and (left - 9).abs().max() <= reach[1]
        assert len(set(left.tolist())) == 2 * reach[1] + 1  # every offset in reach is drawn
        for i in range(4):
            t, l = int(top[i]), int(left[i])
            assert torch.equal(out["image"][i], x["image"][i, :, t:t + 12, l:l + 12] / 255.0)
    with pytest.raises(ConfigError, match=r"augment\.crop_shift"):
        AugmentConfig(crop_shift=1.5).validate()


def test_test_recipe_is_the_centre_crop():
    x = batch(h=21, w=30)
    out = Augmenter(AugmentConfig(crop=12), train=False)(x, step=0, seed=0)
    assert torch.equal(out["image"], x["image"][:, :, 4:16, 9:21].float() / 255.0)


def test_same_step_same_result_and_callers_rng_untouched():
    x = batch()
    aug = Augmenter(AugmentConfig(crop=12, rotate_deg=20.0), train=True)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a = aug(x, step=5, seed=1)
    assert torch.equal(torch.random.get_rng_state(), before)
    b = aug(x, step=5, seed=1)
    c = aug(x, step=6, seed=1)
    d = aug(x, step=5, seed=2)
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["orientation"],
                                                               b["orientation"])
    assert not torch.equal(a["image"], c["image"]) and not torch.equal(a["image"], d["image"])


def test_colour_jiggle_per_sample_within_range():
    img = torch.full((6, 3, 16, 16), 100, dtype=torch.uint8)
    img[:, 0] = 200
    aug = Augmenter(AugmentConfig(crop=16), train=True)
    out = aug({"image": img, "orientation": torch.tensor([[1.0, 0, 0, 0]] * 6)}, step=1, seed=0)
    y = out["image"]
    assert y.min() >= 0 and y.max() <= 1
    means = y.mean(dim=(1, 2, 3))
    assert len(set(means.tolist())) == 6  # identical inputs, different factors per sample
    off = Augmenter(AugmentConfig(crop=16, **NO_COLOUR), train=True)
    y0 = off({"image": img, "orientation": out["orientation"]}, step=1, seed=0)["image"]
    assert torch.equal(y0, img.float() / 255.0)


def project(points, position, orientation, f, cx, cy):
    """Pixels (u, v) of world points for camera-to-world poses (x right, y down, z fwd)."""
    r = quat_to_matrix(orientation.double())  # (B, 3, 3) camera-to-world
    cam = torch.einsum("bji,bj->bi", r, points.double() - position.double())  # R^T (X - C)
    return torch.stack((f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy), -1)


def scene_point(uv, position, orientation, f, cx, cy, depth=4.0):
    """World points that the cameras see at pixels ``uv`` (B, 2)."""
    cam = torch.stack(((uv[:, 0] - cx) / f * depth, (uv[:, 1] - cy) / f * depth,
                       torch.full((uv.shape[0],), depth, dtype=torch.float64)), -1)
    r = quat_to_matrix(orientation.double())
    return torch.einsum("bij,bj->bi", r, cam) + position.double()


def test_rotating_90_degrees_moves_a_points_projection_with_the_label():
    b, n, f = 3, 33, 25.0
    c = (n - 1) / 2
    g = torch.Generator().manual_seed(1)
    position = torch.randn(b, 3, generator=g, dtype=torch.float64)
    orientation = canonical_quat(torch.randn(b, 4, generator=g, dtype=torch.float64))
    uv = torch.tensor([[24.0, 10.0], [5.0, 7.0], [16.0, 30.0]], dtype=torch.float64)
    world = scene_point(uv, position, orientation, f, c, c)
    assert torch.allclose(project(world, position, orientation, f, c, c), uv)
    image = torch.zeros(b, 3, n, n)
    for i, (u, v) in enumerate(uv.long().tolist()):
        image[i, :, v, u] = 1.0
    out, q = rotate_in_plane(image, orientation, torch.full((b,), 90.0))
    assert torch.allclose(q.norm(dim=-1), torch.ones(b, dtype=q.dtype)) and (q[:, 0] >= 0).all()
    want = project(world, position, q, f, c, c)
    for i in range(b):
        v, u = divmod(int(out[i, 0].argmax()), n)
        assert (u, v) == tuple(round(x) for x in want[i].tolist())
        assert out[i, 0, v, u] == pytest.approx(1.0, abs=1e-5)
    # 90 degrees counter-clockwise as displayed: the right of the image goes to the top.
    assert want[0].tolist() == pytest.approx([10.0, 8.0])


def random_cameras(b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``b`` random camera centres (float64) and orientations (float32, w >= 0)."""
    g = torch.Generator().manual_seed(seed)
    position = torch.randn(b, 3, generator=g, dtype=torch.float64)
    return position, canonical_quat(torch.randn(b, 4, generator=g, dtype=torch.float64)).float()


def test_random_rotation_in_the_augmenter_keeps_points_on_their_projection():
    b, n, f = 4, 41, 30.0
    c = (n - 1) / 2
    position, orientation = random_cameras(b, 2)
    uv = torch.tensor([[28.0, 12.0], [10.0, 30.0], [33.0, 33.0], [8.0, 9.0]], dtype=torch.float64)
    world = scene_point(uv, position, orientation, f, c, c)
    yy, xx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    blobs = torch.stack([torch.exp(-((xx - u) ** 2 + (yy - v) ** 2) / 2.0) for u, v in uv])
    image = (blobs[:, None].expand(b, 3, n, n) * 255).round().to(torch.uint8)
    aug = Augmenter(AugmentConfig(crop=n, rotate_deg=40.0, **NO_COLOUR), train=True)
    out = aug({"image": image, "orientation": orientation, "position": position}, step=9, seed=3)
    angles = aug.last_params["angle_deg"]
    assert (angles.abs() <= 40).all() and angles.abs().min() > 1  # really rotated
    want = project(world, position, out["orientation"], f, c, c)
    for i in range(b):
        w = out["image"][i, 0].double()
        centroid = torch.stack(((w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()))
        assert torch.allclose(centroid, want[i], atol=0.3), (centroid, want[i], angles[i])
    # The label update is q * q_z(angle): the rotation about the camera's own z axis.
    half = torch.deg2rad(angles.double()) / 2
    r_rel = quat_to_matrix(orientation.double()).transpose(1, 2) @ quat_to_matrix(
        out["orientation"].double())
    assert torch.allclose(r_rel[:, 2, 2], torch.ones(b, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(torch.atan2(r_rel[:, 1, 0], r_rel[:, 0, 0]), 2 * half, atol=1e-6)


def test_crop_turn_labels_a_random_crop_as_the_camera_turned_to_its_centre():
    x = batch(b=16, h=20, w=30, seed=5)
    fov = 60.0
    f, cx, cy = 15 / math.tan(math.radians(fov) / 2), 14.5, 9.5  # the 30x20 image's camera
    aug = Augmenter(AugmentConfig(crop=12, crop_turn_fov=fov, **NO_COLOUR), train=True)
    out = aug(x, step=3, seed=7)
    top, left = aug.last_params["top"].double(), aug.last_params["left"].double()
    assert len(set(left.tolist())) > 1
    # The point seen at the window's centre is at the turned camera's principal point.
    centre = torch.stack((left + 5.5, top + 5.5), -1)
    world = scene_point(centre, x["position"], x["orientation"], f, cx, cy)
    seen = project(world, x["position"], out["orientation"], f, 5.5, 5.5)
    assert torch.allclose(seen, torch.full_like(seen, 5.5), atol=1e-4)
    assert torch.equal(out["position"], x["position"])
    q = out["orientation"]
    assert q.dtype == x["orientation"].dtype and (q[:, 0] >= 0).all()
    # The images are the plain crops; the test recipe (centre crop) keeps the label.
    plain = Augmenter(AugmentConfig(crop=12, **NO_COLOUR), train=True)(x, step=3, seed=7)
    assert torch.equal(out["image"], plain["image"])
    test = Augmenter(AugmentConfig(crop=12, crop_turn_fov=fov, **NO_COLOUR), train=False)
    assert torch.equal(test(x, step=3, seed=7)["orientation"], x["orientation"])
    with pytest.raises(ConfigError, match=r"augment\.crop_turn_fov"):
        AugmentConfig(crop_turn_fov=180).validate()
    # Each image's focal length from the batch (the stream's: the pack's field of view)
    # wins over the option's: half the images here have a 40 degree camera.
    focal = torch.where(torch.arange(16) % 2 == 0, f, 15 / math.tan(math.radians(20)))
    out = aug({**x, "focal": focal}, step=3, seed=7)
    world = scene_point(centre, x["position"], x["orientation"], focal.double(), cx, cy)
    seen = project(world, x["position"], out["orientation"], focal.double(), 5.5, 5.5)
    assert torch.allclose(seen, torch.full_like(seen, 5.5), atol=1e-4)


def test_turned_view_keeps_points_of_any_depth_on_their_projection():
    b, n, f = 4, 41, 30.0
    c = (n - 1) / 2
    position, orientation = random_cameras(b, 4)
    uv = torch.tensor([[24.0, 14.0], [14.0, 26.0], [26.0, 25.0], [15.0, 15.0]], dtype=torch.float64)
    depth = torch.tensor([0.5, 2.0, 8.0, 40.0], dtype=torch.float64)  # parallax plays no part
    world = torch.cat([scene_point(uv[i:i + 1], position[i:i + 1], orientation[i:i + 1], f, c, c,
                                   depth=float(depth[i])) for i in range(b)])
    yy, xx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    blobs = torch.stack([torch.exp(-((xx - u) ** 2 + (yy - v) ** 2) / 2.0) for u, v in uv])
    image = (blobs[:, None].expand(b, 3, n, n) * 255).round().to(torch.uint8)
    cfg = AugmentConfig(crop=n, turn_deg=12.0, crop_turn_fov=float(2 * np.degrees(
        np.arctan(n / 2 / f))), **NO_COLOUR)
    aug = Augmenter(cfg, train=True)
    # The stream's crops carry each image's focal length (here: the crop is the image).
    x = {"image": image, "orientation": orientation, "position": position,
         "focal": torch.full((b,), f)}
    out = aug(x, step=5, seed=1)
    yaw, pitch = aug.last_params["yaw_deg"], aug.last_params["pitch_deg"]
    assert (yaw.abs() <= 12).all() and (pitch.abs() <= 12).all()
    assert yaw.abs().min() > 0.5 and pitch.abs().min() > 0.5  # really turned
    assert torch.equal(out["position"], position)
    want = project(world, position, out["orientation"], f, c, c)
    assert (want - uv).norm(dim=-1).min() > 1  # the points moved
    for i in range(b):
        w = out["image"][i, 0].double()
        centroid = torch.stack(((w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()))
        assert torch.allclose(centroid, want[i], atol=0.3), (centroid, want[i])
    # Same step, same turn; the focal from the field of view when the batch has none.
    del x["focal"]
    again = Augmenter(cfg, train=True)(x, step=5, seed=1)
    assert torch.allclose(again["image"], out["image"], atol=1e-5)
    assert torch.allclose(again["orientation"], out["orientation"], atol=1e-6)
    # The test recipe never turns.
    test = Augmenter(cfg, train=False)(x, step=5, seed=1)
    assert torch.equal(test["orientation"], orientation)


def test_turned_view_is_what_the_turned_camera_renders():
    """On a rendered room: the warped view matches a render from the turned pose."""
    scene = build_scene("indoor", 3, 0)
    camera = Camera.for_size(96, 72)
    renderer = Renderer(scene, camera)
    walk = scene.walkable
    position = np.zeros(3)
    for axis, lo, hi in zip(walk.horizontal, walk.lo, walk.hi, strict=True):
        position[axis] = (lo + hi) / 2
    position[1] = -1.5  # indoor: y down, the floor at y = 0
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    seen = renderer.render(c2w_matrix(position, q[0].numpy()))
    image = torch.from_numpy(seen).permute(2, 0, 1)[None].double() / 255
    fov = float(np.degrees(2 * np.arctan(camera.width / 2 / camera.fx)))
    for yaw, pitch in ((8.0, 0.0), (0.0, -9.0), (-6.0, 5.0)):
        out, turned = turn_view(image, q, torch.tensor([focal_px(camera.width, fov)]),
                                torch.tensor([yaw]), torch.tensor([pitch]))
        truth = renderer.render(c2w_matrix(position, turned[0].numpy())) / 255.0
        warped = out[0].permute(1, 2, 0).numpy()
        inside = out[0].sum(0).numpy() > 0
        inside[:2], inside[-2:], inside[:, :2], inside[:, -2:] = False, False, False, False
        assert inside.mean() > 0.6
        err = np.abs(warped - truth).mean(-1)[inside].mean()
        unturned = np.abs(seen / 255.0 - truth).mean(-1)[inside].mean()
        assert err < 0.15 * unturned and err < 0.02, (yaw, pitch, err, unturned)


def test_turn_needs_the_field_of_view_and_a_sane_range():
    with pytest.raises(ConfigError, match=r"augment\.turn_deg.*crop_turn_fov"):
        AugmentConfig(turn_deg=5).validate()
    with pytest.raises(ConfigError, match=r"augment\.turn_deg"):
        AugmentConfig(turn_deg=60, crop_turn_fov=57.0).validate()
    AugmentConfig(turn_deg=5, crop_turn_fov=57.0).validate()


def test_crop_larger_than_the_images_is_an_error():
    aug = Augmenter(AugmentConfig(crop=24), train=True)
    with pytest.raises(AugmentError, match=r"augment.crop=24 is larger than the images \(30x20\)"):
        aug.check(20, 30)
    with pytest.raises(AugmentError, match="larger than the images"):
        aug(batch(h=20, w=30), step=0, seed=0)


def test_flips_and_zoom_are_not_offered_and_bad_values_are_named():
    for name in ("hflip", "vflip", "scale", "zoom"):
        with pytest.raises(ConfigError, match=f"unknown setting {name}"):
            from_dict(AugmentConfig, {name: True})
    for field, value in (("brightness", 1.5), ("hue", 0.7), ("crop", 0), ("rotate_deg", -1.0)):
        with pytest.raises(ConfigError, match=f"augment.{field}"):
            Augmenter(AugmentConfig(**{field: value}), train=True)
    with pytest.raises(AugmentError, match="uint8"):
        Augmenter(AugmentConfig(crop=4), train=False)({"image": torch.zeros(1, 3, 8, 8)}, 0, 0)


def test_empty_batch_and_rotation_angle_range():
    aug = Augmenter(AugmentConfig(crop=4, rotate_deg=5.0), train=True)
    out = aug({"image": torch.zeros(0, 3, 8, 8, dtype=torch.uint8),
               "orientation": torch.zeros(0, 4)}, step=1, seed=0)
    assert out["image"].shape == (0, 3, 4, 4)
    assert math.isclose(aug.cfg.rotate_deg, 5.0)


# ----------------------------------------------------------------------------- colour jitter


def _torchvision_formulas(img: np.ndarray, factors, order) -> np.ndarray:
    """torchvision's adjust_brightness/contrast/saturation/hue on one float image (H, W, 3)
    in [0, 1], written from its formulas, pixel by pixel for the hue (colorsys)."""
    b, c, s, h = factors
    for op in order:
        gray = img @ np.array([0.2989, 0.587, 0.114])
        if op == 0:
            img = np.clip(b * img, 0, 1)
        elif op == 1:
            img = np.clip(c * img + (1 - c) * gray.mean(), 0, 1)
        elif op == 2:
            img = np.clip(s * img + (1 - s) * gray[..., None], 0, 1)
        else:
            out = np.empty_like(img)
            for (y, x), _ in np.ndenumerate(img[..., 0]):
                hh, ss, vv = colorsys.rgb_to_hsv(*img[y, x])
                out[y, x] = colorsys.hsv_to_rgb((hh + h) % 1.0, ss, vv)
            img = out
    return img


@pytest.mark.parametrize("select", [False, True], ids=["subsets", "whole-batch"])
def test_color_jitter_follows_torchvision_formulas(select):
    rng = np.random.default_rng(0)
    images = rng.uniform(size=(4, 7, 9, 3))
    images[0, :2, :2] = 0.5  # grey pixels: hue undefined, saturation 0
    factors = np.array([[1.4, 0.6, 1.3, 0.15], [0.7, 1.5, 0.5, -0.2], [1.0, 1.0, 1.0, 0.0],
                        [1.2, 0.8, 0.0, 0.5]])
    orders = np.array([[0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2], [2, 0, 3, 1]])
    x = torch.from_numpy(images).permute(0, 3, 1, 2)
    got = color_jitter(x, torch.from_numpy(factors), torch.from_numpy(orders), select=select)
    for i in range(4):
        want = _torchvision_formulas(images[i], factors[i], orders[i])
        np.testing.assert_allclose(got[i].permute(1, 2, 0).numpy(), want, atol=1e-9)


def test_jitter_draws_torchvision_ranges_and_no_jitter_is_identity():
    torch.manual_seed(0)
    factors, order = sample_jitter(2000, 0.5, 0.5, 0.5, 0.2)
    assert factors[:, :3].min() >= 0.5 and factors[:, :3].max() <= 1.5
    assert factors[:, 3].abs().max() <= 0.2 and factors[:, 3].abs().max() > 0.19
    assert (order.sort(dim=1).values == torch.arange(4)).all()
    assert len({tuple(o) for o in order.tolist()}) == 24  # every order occurs
    off = AugmentConfig(crop=8, brightness=0, contrast=0, saturation=0, hue=0)
    batch = {"image": torch.randint(0, 256, (3, 3, 8, 8), dtype=torch.uint8),
             "orientation": torch.tensor([[1.0, 0, 0, 0]] * 3)}
    out = Augmenter(off, train=True)(batch, step=1, seed=0)
    assert torch.equal(out["image"], batch["image"].float() / 255)
