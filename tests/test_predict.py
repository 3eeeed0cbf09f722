"""Test-time preprocessing of arbitrary images and `msapr predict`."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.config.version import MSAPR_VERSION
from msapr.evaluate.predict import forward_images, predict, scene_index
from msapr.evaluate.preprocess import (
    ImageReadError,
    expand_inputs,
    load_rgb,
    preprocess_file,
    preprocess_pil,
)
from msapr.geometry.pose_torch import canonical_quat
from msapr.manifests.images import resized_size
from PIL import Image


def _photo(w: int, h: int, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


# ----------------------------------------------------------------------------- preprocess


@pytest.mark.parametrize(
    ("size", "resize_short", "crop", "want"),
    [
        ((640, 480), 256, 224, (341, 256)),  # the pack's rule: short side down to 256
        ((480, 640), 256, 224, (256, 341)),
        ((300, 240), 256, 224, (300, 240)),  # between crop and resize_short: kept
        ((150, 100), 256, 112, (168, 112)),  # smaller than the crop: up to the crop
        ((640, 480), 0, 224, (640, 480)),  # 0 keeps originals, as `pack --resize-short 0`
        ((256, 256), 256, 224, (256, 256)),
    ],
)
def test_resized_size(size, resize_short, crop, want):
    assert resized_size(*size, resize_short, min_short=crop) == want


def test_centre_crop_and_box():
    img = _photo(300, 240)
    p = preprocess_pil(img, crop=112, resize_short=0)
    want = np.asarray(img)[64:176, 94:206].transpose(2, 0, 1)
    assert p.image.dtype == torch.uint8 and p.image.shape == (3, 112, 112)
    assert np.array_equal(p.image.numpy(), want)
    assert p.size == (300, 240) and p.box == (94, 64, 206, 176)
    # After a resize the box is in the original's pixels: a square of side crop / scale.
    p = preprocess_pil(_photo(640, 480), crop=224, resize_short=256)
    left, top, right, bottom = p.box
    assert right - left == pytest.approx(224 * 480 / 256, rel=1e-2)
    assert (left + right) / 2 == pytest.approx(320, abs=2)
    assert (top + bottom) / 2 == pytest.approx(240, abs=2)


def test_same_pixels_as_pack_then_test_augment(tmp_path):
    """A user's photo gets exactly what training's test path gives: `pack`'s resize, then the
    Augmenter's centre crop."""
    import io

    from msapr.config.run import AugmentConfig
    from msapr.pipeline.augment import Augmenter
    from msapr.pipeline.encode import EncodeSpec, encode_image

    src = _photo(64, 48).resize((640, 480), Image.Resampling.BICUBIC)
    src.save(tmp_path / "src.png")
    stored = encode_image((tmp_path / "src.png").read_bytes(),
                          EncodeSpec(resize_short=256, image_format="png"))
    packed = torch.from_numpy(np.array(Image.open(io.BytesIO(stored.data)))).permute(2, 0, 1)
    cfg = AugmentConfig(crop=224, resize_short=256)
    want = Augmenter(cfg, train=False)({"image": packed[None]}, step=0, seed=0)["image"][0]
    got = preprocess_file(tmp_path / "src.png", cfg.crop, cfg.resize_short).image
    assert torch.equal(got, (want * 255).round().to(torch.uint8))


def test_modes_and_exif_ignored(tmp_path):
    rgba = Image.new("RGBA", (40, 30), (200, 100, 50, 0))
    rgba.save(tmp_path / "a.png")
    assert load_rgb(tmp_path / "a.png").getpixel((0, 0)) == (0, 0, 0)  # transparent -> black
    Image.new("L", (40, 30), 77).save(tmp_path / "g.png")
    assert load_rgb(tmp_path / "g.png").getpixel((5, 5)) == (77, 77, 77)
    Image.fromarray(np.full((30, 40), 40000, np.uint16)).save(tmp_path / "d.png")
    assert load_rgb(tmp_path / "d.png").getpixel((5, 5)) == (156, 156, 156)  # top 8 bits
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display": ignored, as `msapr pack` ignores it
    _photo(64, 48).save(tmp_path / "r.jpg", exif=exif)
    assert load_rgb(tmp_path / "r.jpg").size == (64, 48)


def test_large_jpeg_reduced_decode_close_to_full(tmp_path):
    img = _photo(120, 90).resize((1200, 900), Image.Resampling.BICUBIC)  # smooth, like a photo
    img.save(tmp_path / "big.jpg", quality=95)
    fast = preprocess_file(tmp_path / "big.jpg", crop=112, resize_short=128)
    slow = preprocess_pil(Image.open(tmp_path / "big.jpg").convert("RGB"), 112, 128)
    assert fast.size == (1200, 900)  # the original's size, not the reduced decode's
    assert np.allclose(fast.box, slow.box, atol=4)
    diff = (fast.image.float() - slow.image.float()).abs().mean()
    assert diff < 4.0


def test_unreadable_files_name_the_file(tmp_path):
    (tmp_path / "text.jpg").write_text("not an image")
    buf = tmp_path / "trunc.jpg"
    _photo(64, 64).save(buf)
    buf.write_bytes(buf.read_bytes()[:200])
    for name in ("text.jpg", "trunc.jpg", "missing.png"):
        with pytest.raises(ImageReadError, match=name):
            load_rgb(tmp_path / name)
    with pytest.raises(ImageReadError, match="directory"):
        load_rgb(tmp_path)


def test_expand_inputs(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for name in ("b.png", "a.JPG", "notes.txt", "c.webp"):
        (d / name).write_bytes(b"x")
    (d / "sub").mkdir()
    extra = tmp_path / "z.dat"
    got = expand_inputs([extra, d])
    assert got == [extra, d / "a.JPG", d / "b.png", d / "c.webp"]


# ----------------------------------------------------------------------------- predict


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    _photo(320, 240, 1).save(d / "a.jpg")
    _photo(100, 150, 2).save(d / "b.png")  # smaller than the crop, portrait
    _photo(640, 480, 3).convert("L").save(d / "c.png")
    (d / "d_broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    return d


def test_predict_directory(tiny_checkpoint, images, tmp_path):
    path, model, cfg, scenes = tiny_checkpoint
    skipped = []
    rows = predict(path, [images], out_csv=tmp_path / "p.csv", out_json=tmp_path / "p.json",
                   device="cpu", batch_size=2, on_skip=lambda p, r: skipped.append((p, r)))
    assert [r["file"] for r in rows] == [str(images / n) for n in ("a.jpg", "b.png", "c.png")]
    assert len(skipped) == 1 and skipped[0][0] == images / "d_broken.jpg"
    assert "d_broken.jpg" in skipped[0][1]
    names = [f"{d}/{s}" for d, s in scenes]
    for r in rows:
        assert f"{r['dataset']}/{r['scene']}" == names[r["scene_index"]]
        assert 0.0 < r["scene_prob"] <= 1.0 and not r["scene_forced"]
        q = np.array(r["orientation"])
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5) and q[0] >= 0

    # Same numbers as the model run on each preprocessed crop alone (batched == unbatched).
    for r in rows:
        x = preprocess_file(r["file"], cfg.augment.crop, cfg.augment.resize_short).image
        out = forward_images(model, x[None])
        assert np.allclose(r["position"], out["position"][0].numpy(), atol=1e-4)
        q = canonical_quat(out["orientation"][0])
        assert np.allclose(r["orientation"], q.numpy(), atol=1e-5)
        assert r["scene_index"] == int(out["scene"][0])

    with open(tmp_path / "p.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 3 and float(table[0]["x"]) == pytest.approx(rows[0]["position"][0])
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["scenes"] == names and doc["predictions"] == rows
    assert doc["msapr_version"] == MSAPR_VERSION
    assert [s["file"] for s in doc["skipped"]] == [str(images / "d_broken.jpg")]
    assert doc["preprocess"] == {"resize_short": cfg.augment.resize_short,
                                 "crop": cfg.augment.crop}


def test_predict_forced_scene(tiny_checkpoint, images):
    path, model, cfg, scenes = tiny_checkpoint
    dataset, name = scenes[1]
    rows = predict(path, [images / "a.jpg", images / "b.png"], scene=f"{dataset}/{name}",
                   device="cpu", on_skip=lambda p, r: None)
    x = preprocess_file(images / "a.jpg", cfg.augment.crop, cfg.augment.resize_short).image
    out = forward_images(model, x[None], scene=1)
    assert all(r["scene_index"] == 1 and r["scene_forced"] for r in rows)
    assert np.allclose(rows[0]["position"], out["position"][0].numpy(), atol=1e-4)
    assert rows[0]["scene_prob"] == pytest.approx(float(out["scene_log_probs"][0, 1].exp()),
                                                  rel=1e-5)


def test_predict_in_bf16(tiny_checkpoint, images):
    """bf16 runs and gives unit quaternions for the same files (how close it comes to fp32 is
    a property of the trained model: test_model and docs/model.md)."""
    path = tiny_checkpoint[0]
    files = [images / "a.jpg", images / "c.png"]
    fp32 = predict(path, files, device="cpu", on_skip=lambda p, r: None)
    bf16 = predict(path, files, device="cpu", precision="bf16", on_skip=lambda p, r: None)
    assert [r["file"] for r in bf16] == [r["file"] for r in fp32]
    for r in bf16:
        assert np.linalg.norm(r["orientation"]) == pytest.approx(1.0, abs=1e-5)
        assert np.isfinite(r["position"]).all()
    with pytest.raises(MsaprError, match="--precision 'fp16': choose fp32 or bf16"):
        predict(path, files, device="cpu", precision="fp16")


def test_scene_names(tiny_checkpoint):
    scenes = tiny_checkpoint[3]
    assert scene_index(scenes, f"{scenes[2][0]}/{scenes[2][1]}") == 2
    assert scene_index(scenes, scenes[0][1]) == 0  # a bare, unique scene name
    with pytest.raises(MsaprError, match=r"--scene 'nope'.*it has"):
        scene_index(scenes, "nope")
    dup = [("a", "x"), ("b", "x")]
    with pytest.raises(MsaprError, match="ambiguous"):
        scene_index(dup, "x")


def test_predict_nothing_to_read(tiny_checkpoint, tmp_path):
    with pytest.raises(MsaprError, match="no input images"):
        predict(tiny_checkpoint[0], [tmp_path], device="cpu")


def test_cli_predict(tiny_checkpoint, images, tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["predict", str(tiny_checkpoint[0]), str(images),
                                   "--csv", str(tmp_path / "o.csv"), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "a.jpg" in res.output and "3 predicted, 1 skipped" in res.output
    assert (tmp_path / "o.csv").is_file()


def test_predict_runner_up_abstention_and_temperature(tiny_checkpoint, images, tmp_path):
    from msapr.model.checkpoint import save_checkpoint

    path, model, cfg, scenes = tiny_checkpoint
    files = [images / "a.jpg", images / "b.png"]
    rows = predict(path, files, device="cpu", out_csv=tmp_path / "p.csv",
                   out_json=tmp_path / "p.json", min_scene_prob=0.99)
    for r in rows:
        x = preprocess_file(r["file"], cfg.augment.crop, cfg.augment.resize_short).image
        probs = forward_images(model, x[None])["scene_log_probs"][0].exp()
        second = int(torch.argsort(probs, descending=True)[1])
        assert r["abstained"] and r["scene_prob"] < 0.99  # kept, marked
        assert r["runner_up_prob"] == pytest.approx(float(probs[second]), rel=1e-5)
        assert r["runner_up_prob"] <= r["scene_prob"]
        assert (r["runner_up_dataset"], r["runner_up_scene"]) != (r["dataset"], r["scene"])
    with open(tmp_path / "p.csv") as f:
        table = list(csv.DictReader(f))
    assert [t["abstained"] for t in table] == ["true", "true"]
    assert {"runner_up_dataset", "runner_up_scene", "runner_up_prob"} <= set(table[0])
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["abstained"] == 2 and doc["scene_temperature"] is None
    assert not any(r["abstained"] for r in predict(path, files, device="cpu"))

    # A checkpoint with a temperature: the same choices, probabilities at that temperature.
    warm = tmp_path / "warm.pt"
    save_checkpoint({**torch.load(path, weights_only=True), "scene_temperature": 4.0}, warm)
    hot = predict(warm, files, device="cpu")
    raw = predict(warm, files, device="cpu", temperature=False)
    assert [r["scene_index"] for r in hot] == [r["scene_index"] for r in raw]
    for h, r in zip(hot, raw, strict=True):
        assert abs(h["scene_prob"] - 1 / len(scenes)) <= abs(r["scene_prob"] - 1 / len(scenes))
    with pytest.raises(MsaprError, match="--min-scene-prob"):
        predict(path, files, device="cpu", min_scene_prob=1.5)
