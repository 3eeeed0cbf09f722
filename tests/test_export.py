"""`msapr export`: each exported file runs and matches the PyTorch model."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.evaluate import export as ex
from msapr.geometry.pose_torch import canonical_quat

HAS_ONNX = all(importlib.util.find_spec(m) for m in ("onnx", "onnxscript"))
HAS_ORT = importlib.util.find_spec("onnxruntime") is not None


def _images(batch: int, crop: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 3, crop, crop), dtype=torch.uint8, generator=g)


def _expected(model, images):
    with torch.no_grad():
        out = model(images.float() / 255.0)
    out["orientation"] = canonical_quat(out["orientation"])
    return [out[n].numpy() for n in ex.OUTPUT_NAMES]


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, tmp_path_factory):
    """Both exports of the tiny checkpoint, written once: ``{fmt: path}``."""
    _, model, cfg, scenes = tiny_checkpoint
    d = tmp_path_factory.mktemp("export")
    program = ex.export_program(model, cfg.augment.crop)  # once for both formats
    files = {"pt2": ex.export_model(model, cfg, scenes, "pt2", d / "model.pt2", program)}
    if HAS_ONNX:
        files["onnx"] = ex.export_model(model, cfg, scenes, "onnx", d / "model.onnx", program)
    return files


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["pt2", "onnx"])
def test_export_matches_pytorch(fmt, exported, tiny_checkpoint):
    _, model, cfg, scenes = tiny_checkpoint
    if fmt == "onnx" and not (HAS_ONNX and HAS_ORT):
        pytest.skip('onnx/onnxscript/onnxruntime not installed (pip install "msapr[export]")')
    loaded = ex.load_exported(exported[fmt])  # pt2: torch.export.load; onnx: onnxruntime
    meta = loaded.metadata
    assert meta["scenes"] == [f"{d}/{s}" for d, s in scenes]
    assert meta["input"]["shape"] == ["batch", 3, cfg.augment.crop, cfg.augment.crop]
    assert meta["preprocess"]["resize_short"] == cfg.augment.resize_short
    assert meta["config"]["model"]["d_model"] == cfg.model.d_model
    for batch in (1, 3):  # the batch dimension is dynamic
        images = _images(batch, cfg.augment.crop, seed=batch)
        got = loaded.run(images.numpy())
        want = _expected(model, images)
        for name, w in zip(ex.OUTPUT_NAMES, want, strict=True):
            assert got[name].shape == w.shape, name
            np.testing.assert_allclose(got[name], w, atol=2e-4, rtol=1e-3, err_msg=name)
        q = got["orientation"]
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5) and (q[:, 0] >= 0).all()


@pytest.mark.slow
def test_onnx_metadata_props(exported, tiny_checkpoint):
    if "onnx" not in exported:
        pytest.skip("onnx/onnxscript not installed")
    import json

    import onnx

    proto = onnx.load(str(exported["onnx"]), load_external_data=False)
    props = {p.key: p.value for p in proto.metadata_props}
    scenes = tiny_checkpoint[3]
    assert json.loads(props["scenes"]) == [f"{d}/{s}" for d, s in scenes]
    assert json.loads(props["msapr"])["outputs"] == list(ex.OUTPUT_NAMES)
    assert [i.name for i in proto.graph.input] == ["images"]
    assert [o.name for o in proto.graph.output] == list(ex.OUTPUT_NAMES)


def test_missing_onnx_packages_say_what_to_install(monkeypatch, tiny_checkpoint, tmp_path):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "onnxscript" else real(name, *a))
    _, model, cfg, scenes = tiny_checkpoint
    with pytest.raises(MsaprError, match=r'onnxscript.*pip install "msapr\[export\]"'):
        ex.export_model(model, cfg, scenes, "onnx", tmp_path / "m.onnx")
    assert not list(tmp_path.iterdir())


def test_load_exported_bad_files(tmp_path):
    with pytest.raises(MsaprError, match="no such exported model"):
        ex.load_exported(tmp_path / "none.pt2")
    (tmp_path / "junk.pt2").write_bytes(b"not a zip")
    with pytest.raises(MsaprError, match=r"junk\.pt2"):
        ex.load_exported(tmp_path / "junk.pt2")


@pytest.mark.slow
def test_cli_export(tiny_checkpoint, exported, tmp_path, monkeypatch):
    import shutil

    from msapr.cli.app import app
    from typer.testing import CliRunner

    # The export itself is tested above; reuse its file (an export takes tens of seconds).
    def fake_export(model, cfg, scenes, fmt, out, program=None):
        return shutil.copyfile(exported[fmt], out)

    monkeypatch.setattr(ex, "export_model", fake_export)
    runner = CliRunner()
    ckpt = str(tiny_checkpoint[0])
    res = runner.invoke(app, ["export", ckpt, "--format", "pt2", "--out", str(tmp_path / "m.pt2")])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and "checked" in res.output
    # An unknown format is refused by the option itself (a usage error naming its values).
    res = runner.invoke(app, ["export", ckpt, "--format", "tflite", "--out", str(tmp_path / "m")])
    assert res.exit_code == 2 and "--format" in res.output and "pt2" in res.output
    res = runner.invoke(app, ["export", ckpt, "--format", "onnx", "--out", str(tmp_path / "m.pt2")])
    assert isinstance(res.exception, MsaprError) and ".onnx" in str(res.exception)
