"""`msapr attention`: the figures exist, have the image's size, and the maps are normalised."""

from __future__ import annotations

import json

import numpy as np
import pytest
from msapr.config.version import MSAPR_VERSION
from msapr.evaluate.attention import normalise, overlay, write_attention
from PIL import Image


@pytest.fixture(scope="module")
def figures(tiny_checkpoint, tmp_path_factory):
    d = tmp_path_factory.mktemp("att")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (150, 200, 3), dtype=np.uint8)).save(d / "photo.jpg")
    return d / "photo.jpg", write_attention(tiny_checkpoint[0], d / "photo.jpg", d / "out",
                                            device="cpu")


def test_files_exist_at_image_size(figures, tiny_checkpoint):
    _, files = figures
    scenes = tiny_checkpoint[3]
    singles = ["position_encoder", "orientation_encoder"]
    singles += [f"position_decoder_{i}_{d}_{s}" for i, (d, s) in enumerate(scenes)]
    for name in singles:
        with Image.open(files[name]) as im:
            assert im.size == (200, 150) and im.mode == "RGB", name
    tile = (320, 240)  # a 200x150 image's tiles grow to a long side of TILE_MIN = 320
    with Image.open(files["encoder"]) as im:
        assert im.size == (3 * tile[0], tile[1])  # input | position | orientation
    with Image.open(files["position_decoder"]) as im:
        assert im.size == (tile[0] * len(scenes), tile[1])
    summary = json.loads(files["summary"].read_text())
    assert summary["scenes"] == [f"{d}/{s}" for d, s in scenes]
    assert summary["image_size"] == [200, 150]
    assert summary["msapr_version"] == MSAPR_VERSION


def test_maps_normalised(figures, tiny_checkpoint):
    _, files = figures
    _, _, cfg, scenes = tiny_checkpoint
    maps = np.load(files["maps"])
    crop = cfg.augment.crop
    grids = {"position_encoder": (crop // 16,) * 2, "orientation_encoder": (crop // 8,) * 2}
    for name, shape in grids.items():
        a = maps[name]
        assert a.shape == shape
        assert a.min() == 0.0 and a.max() == pytest.approx(1.0)
    dec = maps["position_decoder"]
    assert dec.shape == (len(scenes), *grids["position_encoder"])
    # One scale shared by all scenes, so their strengths compare.
    assert dec.min() == 0.0 and dec.max() == pytest.approx(1.0)
    assert maps["scene_probs"].sum() == pytest.approx(1.0, abs=1e-5)


def test_probabilities_at_the_checkpoints_temperature(figures, tiny_checkpoint, tmp_path):
    """As eval and predict state them: a checkpoint's scene temperature applies here too."""
    from msapr.model.checkpoint import read_checkpoint, save_checkpoint
    from msapr.model.temperature import tempered_log_probs

    image, files = figures
    plain = np.load(files["maps"])["scene_probs"].astype(np.float64)
    warm = save_checkpoint({**read_checkpoint(tiny_checkpoint[0]), "scene_temperature": 4.0},
                           tmp_path / "t.pt")
    got = np.load(write_attention(warm, image, tmp_path / "out", device="cpu")["maps"])
    want = np.exp(tempered_log_probs(np.log(plain), 4.0))
    np.testing.assert_allclose(got["scene_probs"], want, atol=1e-5)


def test_overlay_places_map_on_crop():
    img = Image.new("RGB", (40, 20), (100, 100, 100))
    heat = np.zeros((2, 2), np.float32)
    out = np.asarray(overlay(img, heat, box=(10, 0, 30, 20)))
    assert out.shape == (20, 40, 3)
    assert (out[:, :10] == 35).all() and (out[:, 30:] == 35).all()  # outside: dimmed
    assert not np.array_equal(out[:, 10:30], out[:, :20])  # inside: blended colour
    assert np.array_equal(normalise(np.full((3, 3), 5.0)), np.zeros((3, 3)))
    assert normalise(np.array([2.0, 4.0, 6.0])).tolist() == [0.0, 0.5, 1.0]


def test_cli_attention_bad_image(tiny_checkpoint, tmp_path):
    from msapr.cli.app import app
    from msapr.config.errors import MsaprError
    from typer.testing import CliRunner

    (tmp_path / "x.png").write_text("nope")
    res = CliRunner().invoke(app, ["attention", str(tiny_checkpoint[0]), str(tmp_path / "x.png"),
                                   "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, MsaprError) and "x.png" in str(res.exception)
