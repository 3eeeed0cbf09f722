"""Hostile input and faults (issue 17): each case gives one ``error:`` line naming the path or
option and what to do, exit status 2, nothing half-written and nothing lost.

The CLI runs in this process (:func:`cli`, the real ``main`` with its ``error:`` line and exit
status), so no case pays for a fresh interpreter and torch import. The kill -9 cases are in
``tests/test_kill.py``.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

# Settings that make a training step cheap (tests/test_train.py's, without workers).
FAST = ["augment.crop=32", "augment.resize_short=48", "train.batch_size=4", "data.workers=0",
        "data.shuffle_buffer=16", "train.log_every=1", "data.val_fraction=0.1"]


@dataclass
class Result:
    code: int
    out: str
    err: str

    def refused(self, *words: str) -> str:
        """Assert exit 2 with one ``error:`` line holding ``words`` and no traceback;
        returns the line."""
        assert self.code == 2, (self.code, self.out, self.err)
        assert "Traceback" not in self.err, self.err
        lines = [ln for ln in self.err.splitlines() if ln.startswith("error: ")]
        assert len(lines) == 1, self.err
        for w in words:
            assert w in lines[0], (w, lines[0])
        return lines[0]


@pytest.fixture
def cli(capsys, monkeypatch):
    """``cli(*args)``: run ``msapr *args`` in this process through the real entry point."""
    from msapr.cli.app import main

    def run(*args: str) -> Result:
        capsys.readouterr()
        monkeypatch.setattr(sys, "argv", ["msapr", *map(str, args)])
        # --max-pixels sets the environment for the workers: keep it to this command.
        monkeypatch.setenv("MSAPR_MAX_PIXELS", os.environ.get("MSAPR_MAX_PIXELS", ""))
        code = 0
        # `msapr train` holds the stop signals for its process's life: not this one's.
        handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1)}
        try:
            main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        finally:
            if threading.current_thread() is threading.main_thread():
                for s, handler in handlers.items():
                    signal.signal(s, handler)
        out, err = capsys.readouterr()
        return Result(code, out, err)

    return run


def _temps(folder: Path) -> list[Path]:
    return [p for p in Path(folder).rglob("*") if ".tmp-" in p.name]


@pytest.fixture(scope="session")
def fault_pack(tmp_path_factory):
    """Two rendered rooms (7Scenes layout) packed at 48 px, 8 samples per shard."""
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("fault-data")
    raw = write_dataset(root / "synth", layout="7scenes", scenes=2, train_seqs=2, test_seqs=1,
                        frames=8, size=(64, 48), seed=0)
    pack(root / "pack", [str(raw)], PackOptions(resize_short=48, workers=0, shard_samples=8))
    return root / "pack"


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, fault_pack):
    """A run of 2 training steps (checkpoint with optimizer, RNG and stream state)."""
    from msapr.config.run import resolve
    from msapr.config.structured import parse_overrides
    from msapr.train.loop import train

    out = tmp_path_factory.mktemp("fault-run") / "run"
    cfg = resolve("tiny", overrides=parse_overrides([*FAST, "train.steps=2",
                                                     "train.checkpoint_every=2"]))
    train(cfg, [fault_pack], out, progress=False)
    return out


def _copy_run(run: Path, dest: Path) -> Path:
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns(".lock"))
    return dest


# ----------------------------------------------------------------------------- 1 run lock


def test_a_second_train_into_a_locked_run_is_refused(cli, fault_pack, tmp_path):
    from msapr.train.checkpoint import run_lock

    run = tmp_path / "run"
    with run_lock(run):
        r = cli("train", "--data", fault_pack, "--out", run, "--steps", "2", "--preset",
                "tiny", "--no-progress", *[f"--set={s}" for s in FAST])
    r.refused(f"--out {run}", "another `msapr train`", "--resume")
    assert not (run / "metrics.jsonl").exists() and not (run / "last.pt").exists()


def test_the_run_lock_is_held_across_processes(tmp_path):
    from msapr.train.checkpoint import RunLockedError, run_lock

    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from msapr.train.checkpoint import run_lock
            with run_lock({str(run)!r}):
                print("held", flush=True)
                sys.stdin.read()
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLockedError, match=f"pid {holder.pid}"), run_lock(run):
            pass
    finally:
        holder.communicate("")
    with run_lock(run):  # released with its holder
        pass


# ----------------------------------------------------------------------------- 2, 11 trees


def _cambridge_copy(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest, symlinks=True)
    return dest


def _label_line(image: str, position=(1.0, 2.0, 3.0)) -> str:
    return f"{image} {' '.join(map(repr, position))} 1 0 0 0\n"


def test_label_paths_that_leave_the_dataset_are_bad_samples(cli, synth_cambridge, tmp_path):
    data = _cambridge_copy(synth_cambridge, tmp_path / "data" / "cam")
    secret = tmp_path / "secret.png"
    Image.new("RGB", (64, 48), (200, 10, 10)).save(secret)
    labels = data / "Plaza00" / "dataset_train.txt"
    with open(labels, "a") as f:
        f.write(_label_line("../../../secret.png"))
        f.write(_label_line(str(secret)))
    out = tmp_path / "pack"
    r = cli("pack", data, "--out", out, "--workers", "0", "--quiet")
    r.refused(str(labels), "leads outside", "--allow-outside-root")
    assert not out.exists()
    r = cli("pack", data, "--out", out, "--workers", "0", "--on-error", "skip", "--quiet")
    assert r.code == 0, r.err
    from msapr.manifests.io import read_manifests

    keys = read_manifests(out).column("key").to_pylist()
    assert keys and not any("secret" in k for k in keys)
    rejects = pq.read_table(next((out / "rejects").glob("*.parquet"))).to_pylist()
    assert sum("leads outside" in json.dumps(r) for r in rejects) == 2


def test_a_symbolic_link_out_of_the_tree_is_a_bad_sample(cli, synth_7scenes, tmp_path):
    data = tmp_path / "seven"
    shutil.copytree(synth_7scenes, data)
    secret = tmp_path / "secret.png"
    Image.new("RGB", (64, 48)).save(secret)
    image = data / "room00" / "seq-01" / "frame-000000.color.png"
    image.unlink()
    image.symlink_to(secret)
    r = cli("pack", data, "--out", tmp_path / "pack", "--workers", "0", "--quiet")
    r.refused(str(image), "leads outside")
    assert not (tmp_path / "pack").exists()


def test_symbolic_link_loops_in_a_source_tree_give_no_traceback(cli, synth_7scenes, tmp_path):
    data = tmp_path / "seven"
    shutil.copytree(synth_7scenes, data)
    (data / "room00" / "loop").symlink_to(data / "room00" / "loop")
    (data / "room00" / "seq-01" / "a").symlink_to(data / "room00" / "seq-01" / "b")
    (data / "room00" / "seq-01" / "b").symlink_to(data / "room00" / "seq-01" / "a")
    r = cli("pack", data, "--out", tmp_path / "pack", "--workers", "0", "--quiet")
    assert r.code == 0 and "Traceback" not in r.err, r.err


# ----------------------------------------------------------------------------- 3 image modes


def _mode_image(mode: str) -> tuple[Image.Image, str]:
    """An image of ``mode`` (and the file format that keeps the mode) with varied values."""
    rng = np.random.default_rng(0)
    if mode == "I;16":
        a = rng.integers(0, 65536, (12, 16), dtype=np.uint16)
        return Image.fromarray(a), "PNG"
    if mode == "RGBA":
        a = rng.integers(0, 256, (12, 16, 4), dtype=np.uint8)
        a[:6, :, 3] = 0  # transparent, with a colour hidden under it
        return Image.fromarray(a, mode="RGBA"), "PNG"
    if mode == "LA":
        a = rng.integers(0, 256, (12, 16, 2), dtype=np.uint8)
        a[:6, :, 1] = 0
        return Image.fromarray(a, mode="LA"), "PNG"
    base = Image.fromarray(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), mode="RGB")
    if mode == "P":
        return base.quantize(16), "PNG"
    if mode == "CMYK":
        return base.convert("CMYK"), "TIFF"
    if mode == "F":
        return Image.fromarray(rng.uniform(-20, 300, (12, 16)).astype(np.float32)), "TIFF"
    if mode == "I":
        return Image.fromarray(rng.integers(0, 4000, (12, 16)).astype(np.int32)), "TIFF"
    return base.convert(mode), "PNG"


@pytest.mark.parametrize("mode", ["1", "L", "LA", "P", "RGB", "RGBA", "I;16", "I", "F",
                                  "CMYK"])
def test_pack_and_predict_see_the_same_pixels_in_every_mode(mode, tmp_path):
    from msapr.evaluate.preprocess import load_rgb
    from msapr.manifests.images import decode_image
    from msapr.pipeline.encode import EncodeSpec, encode_image

    img, fmt = _mode_image(mode)
    path = tmp_path / f"x.{fmt.lower()}"
    img.save(path, fmt)
    assert Image.open(path).mode == mode
    packed = encode_image(path.read_bytes(), EncodeSpec(resize_short=0, image_format="png"))
    stored = np.asarray(decode_image(packed.data, "png"))
    seen = np.asarray(load_rgb(path))
    assert stored.shape == seen.shape == (12, 16, 3)
    np.testing.assert_array_equal(stored, seen)
    if mode == "I;16":  # top 8 bits, never clipped to white
        np.testing.assert_array_equal(seen[..., 0], np.asarray(img, np.uint16) >> 8)
    if mode in ("RGBA", "LA"):  # transparent pixels are black in both
        assert (seen[:6] == 0).all() and seen[6:].any()


# ----------------------------------------------------------------------------- 4, 12 CLI


@pytest.mark.parametrize("args, option", [
    (["--steps", "0"], "steps"),
    (["--steps", "-5"], "steps"),
    (["--set", "train.steps=0"], "train.steps"),
    (["--set", "train.steps=1.5"], "train.steps"),
    (["--set", "train.lr=-1"], "train.lr"),
    (["--set", "train=1"], "train"),
    (["--set", "train.batch_size=many"], "train.batch_size"),
])
def test_bad_training_settings_are_refused_before_the_run(cli, fault_pack, tmp_path, args,
                                                          option):
    run = tmp_path / "run"
    r = cli("train", "--data", fault_pack, "--out", run, "--preset", "tiny", "--no-progress",
            *args)
    r.refused(option)  # by the option parser or the settings, one `error:` line either way
    assert not run.exists()


def test_output_paths_are_checked_before_the_work(cli, tiny_checkpoint, fault_pack, tmp_path):
    path = tiny_checkpoint[0]
    taken = tmp_path / "a-file"
    taken.write_text("keep")
    r = cli("eval", path, "--data", fault_pack, "--out", taken, "--no-plots", "--quiet")
    r.refused(f"--out {taken}", "is a file")
    assert taken.read_text() == "keep"
    image = tmp_path / "img.png"
    Image.new("RGB", (64, 48)).save(image)
    folder = tmp_path / "folder"
    folder.mkdir()
    r = cli("predict", path, image, "--csv", folder)
    r.refused(f"--csv {folder}", "is a folder")
    assert list(folder.iterdir()) == []
    r = cli("export", path, "--out", folder / "below" / "x.onnx")  # fine: made on write
    r = cli("export", path, "--out", taken / "x.pt2", "--format", "pt2")
    r.refused("--out", "is a file")


# ----------------------------------------------------------------------------- 5 poses, JSON


def test_absurd_positions_are_refused_at_pack(cli, synth_cambridge, tmp_path):
    data = _cambridge_copy(synth_cambridge, tmp_path / "cam")
    labels = data / "Plaza00" / "dataset_train.txt"
    lines = labels.read_text().splitlines(keepends=True)
    first = lines[3].split()
    lines[3] = _label_line(first[0], (1e300, 0.0, 0.0))
    labels.write_text("".join(lines))
    r = cli("pack", data, "--out", tmp_path / "pack", "--workers", "0", "--quiet")
    r.refused(str(data / "Plaza00" / first[0]), "1e+07 m", "re-centre")
    assert not (tmp_path / "pack").exists()


def test_metrics_stay_strict_json(tmp_path):
    from msapr.train.metrics_jsonl import MetricsLog

    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.write({"kind": "train", "step": 1, "loss": math.inf, "x": [math.nan, 1.0]})
    log.close()

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    rows = [json.loads(line, parse_constant=refuse)
            for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["loss"] is None and rows[-1]["x"] == [None, 1.0]


# ----------------------------------------------------------------------------- 6 skips


def test_skipped_samples_are_counted_per_shard_and_all_skipped_is_its_own_error(tmp_path):
    from msapr.config.errors import MsaprError
    from msapr.config.run import DataConfig
    from msapr.pipeline.stream import SceneStream
    from stream_packs import write_pack

    pack = write_pack(tmp_path / "p", {("d", "s"): [5, 5]})
    shard = pack / "shards/d/s/train-000001.tar"
    shard.write_bytes(shard.read_bytes()[:1500])  # the second shard cut short
    cfg = DataConfig(val_fraction=0, on_error="skip", shuffle_buffer=1)
    s = SceneStream([pack], cfg, batch_size=4, mode="once")
    keys = [k for b in s.loader() for k in b["key"]]
    assert sum(s.skipped_per_shard.values()) == 10 - len(keys) > 0
    assert [Path(k).name for k in s.skipped_per_shard] == ["train-000001.tar"]
    for sh in (pack / "shards/d/s").glob("*.tar"):
        sh.write_bytes(b"\0" * 10)
    s = SceneStream([pack], cfg, batch_size=4, mode="once")
    with pytest.raises(MsaprError, match="skipped") as e:
        list(s.loader())
    assert "larger than the images" not in str(e.value)


@pytest.mark.slow
def test_training_reports_skipped_samples_in_log_metrics_and_checkpoint(cli, fault_pack,
                                                                       tmp_path):
    from msapr.model.checkpoint import read_checkpoint
    from msapr.train.metrics_jsonl import read_metrics

    pack = tmp_path / "pack"
    shutil.copytree(fault_pack, pack)
    for shard in pack.glob("shards/**/train-*.tar"):
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    run = tmp_path / "run"
    r = cli("train", "--data", pack, "--out", run, "--preset", "tiny", "--steps", "3",
            "--no-progress", *[f"--set={s}" for s in FAST], "--set=data.on_error=skip",
            "--set=data.val_fraction=0")
    assert r.code == 0, r.err
    assert "malformed sample(s)" in r.err and "train-" in r.err, r.err
    records = list(read_metrics(run / "metrics.jsonl", "skipped"))
    assert records and all(rec["shards"] for rec in records)
    counts = read_checkpoint(run / "last.pt")["skipped"][0]
    assert sum(counts.values()) == records[-1]["total"] > 0


# ----------------------------------------------------------------------------- 8 temp files


def test_stale_temp_files_of_a_run_are_removed(tmp_path):
    from msapr.train.checkpoint import remove_stale_temps

    run = tmp_path / "run"
    (run / "stage-fine").mkdir(parents=True)
    stale = [run / ".step-0000008.pt.tmp-4242", run / ".last.pt.tmp-17",
             run / "stage-fine" / ".best.pt.tmp-99"]
    for p in [*stale, run / "last.pt", run / "notes.txt"]:
        p.write_bytes(b"x")
    assert sorted(remove_stale_temps(run)) == sorted(stale)
    assert sorted(p.name for p in run.iterdir()) == ["last.pt", "notes.txt", "stage-fine"]


# ----------------------------------------------------------------------------- 9 full disk


class _FullDisk:
    """A file whose writes fail with ENOSPC after ``room`` bytes."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, data) -> int:
        if len(data) > self._room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def test_a_full_disk_during_pack_names_the_file_and_keeps_the_pack(cli, monkeypatch,
                                                                   synth_7scenes, tmp_path):
    from msapr.manifests import shards
    from msapr.manifests.verify import verify_pack

    out = tmp_path / "pack"
    assert cli("pack", synth_7scenes, "--out", out, "--workers", "0", "--quiet").code == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real_open = open
    monkeypatch.setattr(shards, "open", lambda *a, **k: _FullDisk(real_open(*a, **k), 20_000),
                        raising=False)
    r = cli("pack", synth_7scenes, "--out", out, "--workers", "0", "--quiet",
            "--resize-short", "32")
    line = r.refused("No space left", str(out))
    assert "as it was" in line or "intact" in line
    monkeypatch.undo()
    assert verify_pack(out, workers=0).ok
    for p, data in before.items():
        assert p.read_bytes() == data, p
    assert not [p for p in out.rglob("*.partial")]


def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous_one(monkeypatch, tmp_path):
    from msapr.model import checkpoint as ckpt
    from msapr.storage.atomic import DiskFullError

    path = tmp_path / "last.pt"
    ckpt.save_checkpoint({"step": 1, "w": torch.zeros(10)}, path)
    real = ckpt._Recording.write

    def full(self, data):
        if len(data) > 64:
            self.error = self.error or OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            raise self.error
        return real(self, data)

    monkeypatch.setattr(ckpt._Recording, "write", full)
    with pytest.raises(DiskFullError, match=str(path)) as e:
        ckpt.save_checkpoint({"step": 2, "w": torch.ones(100_000)}, path)
    assert "unexpected pos" not in str(e.value)
    monkeypatch.undo()
    assert torch.load(path, weights_only=True)["step"] == 1
    assert not _temps(tmp_path)


@pytest.mark.slow
def test_a_full_disk_during_training_names_the_newest_complete_checkpoint(
        cli, monkeypatch, fault_pack, tmp_path):
    from msapr.model import checkpoint as ckpt

    run = tmp_path / "run"
    real = ckpt._Recording.write

    def full_after_the_first(self, data):
        if (run / "last.pt").exists():
            self.error = self.error or OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            raise self.error
        return real(self, data)

    monkeypatch.setattr(ckpt._Recording, "write", full_after_the_first)
    r = cli("train", "--data", fault_pack, "--out", run, "--preset", "tiny", "--steps", "2",
            "--checkpoint-every", "1", "--no-progress", *[f"--set={s}" for s in FAST],
            "--set=data.val_fraction=0")
    r.refused("cannot write", "No space left", "(step 1)", "--resume")
    monkeypatch.undo()
    assert ckpt.read_checkpoint(run / "last.pt")["step"] == 1
    assert not _temps(run)


# ----------------------------------------------------------------------------- 10, 13 ckpts


def _edited(src: Path, dest: Path, edit) -> Path:
    ck = torch.load(src, weights_only=True)
    edit(ck)
    torch.save(ck, dest)
    return dest


def _nan_weights(ck):
    name = next(k for k, v in ck["model"].items() if v.is_floating_point())
    ck["model"][name] = torch.full_like(ck["model"][name], math.nan)


def test_non_finite_weights_are_refused_by_every_command(cli, tiny_checkpoint, fault_pack,
                                                         tmp_path):
    bad = _edited(tiny_checkpoint[0], tmp_path / "nan.pt", _nan_weights)
    image = tmp_path / "img.png"
    Image.new("RGB", (64, 48)).save(image)
    cli("eval", bad, "--data", fault_pack, "--out", tmp_path / "rep", "--no-plots",
        "--quiet").refused(str(bad), "non-finite")
    assert not (tmp_path / "rep").exists()
    cli("predict", bad, image, "--csv", tmp_path / "p.csv").refused(str(bad), "non-finite")
    assert not (tmp_path / "p.csv").exists()
    cli("export", bad, "--out", tmp_path / "m.pt2", "--format", "pt2").refused(str(bad),
                                                                               "non-finite")
    assert not (tmp_path / "m.pt2").exists() and not _temps(tmp_path)


def test_an_export_that_differs_is_never_published(monkeypatch, tmp_path):
    from msapr.config.errors import MsaprError
    from msapr.evaluate import export as ex

    out = tmp_path / "model.onnx"
    out.write_bytes(b"the earlier export")
    monkeypatch.setattr(ex, "export_model", lambda m, c, s, f, path: Path(path).write_bytes(
        b"a wrong program"))
    monkeypatch.setattr(ex, "check_export", lambda model, path: 0.5)
    with pytest.raises(MsaprError, match=r"differs from PyTorch by 5\.00e-01.*not written"):
        ex.export_checked(None, None, [], "onnx", out)
    assert out.read_bytes() == b"the earlier export" and not _temps(tmp_path)
    monkeypatch.setattr(ex, "check_export", lambda model, path: 1e-6)
    assert ex.export_checked(None, None, [], "onnx", out) == 1e-6
    assert out.read_bytes() == b"a wrong program" and not _temps(tmp_path)


@pytest.mark.parametrize("edit, field", [
    (lambda ck: ck.pop("optimizer"), "optimizer"),
    (lambda ck: ck.update(step="abc"), "step"),
    (lambda ck: ck.update(scenes="room00"), "scenes"),
    (lambda ck: ck.update(rng=[{"torch": "garbage"}]), "rng"),
    (lambda ck: ck["model"].update(
        {k: torch.zeros(3, 3) for k in list(ck["model"])[:1]}), "model"),
    (_nan_weights, "non-finite"),
])
def test_damaged_checkpoints_are_refused_naming_the_field(cli, trained_run, fault_pack,
                                                          tmp_path, edit, field):
    run = _copy_run(trained_run, tmp_path / "run")
    before = (run / "metrics.jsonl").read_bytes()
    _edited(trained_run / "last.pt", run / "last.pt", edit)
    r = cli("train", "--data", fault_pack, "--out", run, "--resume", "--steps", "3",
            "--no-progress")
    r.refused(str(run / "last.pt"), field)
    assert (run / "metrics.jsonl").read_bytes() == before
    assert not _temps(run) and not (run / ".lock").exists()


def test_weights_that_do_not_fit_are_refused_for_use(cli, trained_run, tmp_path):
    bad = _edited(trained_run / "last.pt", tmp_path / "bad.pt", lambda ck: ck["model"].update(
        {k: torch.zeros(3, 3) for k in list(ck["model"])[:1]}))
    image = tmp_path / "img.png"
    Image.new("RGB", (64, 48)).save(image)
    cli("predict", bad, image, "--csv", tmp_path / "p.csv").refused(str(bad))
    assert not (tmp_path / "p.csv").exists()


# ----------------------------------------------------------------------------- 15 repack


@pytest.mark.parametrize("victim", ["scenes.parquet", "manifests/7scenes-train.parquet"])
def test_repack_rebuilds_a_truncated_manifest_or_registry(cli, synth_7scenes, tmp_path,
                                                          victim):
    from msapr.manifests.verify import verify_pack

    out = tmp_path / "pack"
    args = ("pack", synth_7scenes, "--out", out, "--workers", "0", "--quiet")
    assert cli(*args).code == 0
    good = pq.read_table(out / "scenes.parquet").to_pylist()
    path = out / victim
    path.write_bytes(path.read_bytes()[:100])
    r = cli("inspect", out)
    r.refused(str(path), "msapr pack")
    r = cli(*args)
    assert r.code == 0, r.err
    assert verify_pack(out, workers=0).ok
    assert pq.read_table(out / "scenes.parquet").to_pylist() == good


# ----------------------------------------------------------------------------- 16 hints


def test_eval_errors_do_not_suggest_an_option_eval_lacks(cli, trained_run, fault_pack,
                                                          tmp_path):
    pack = tmp_path / "pack"
    shutil.copytree(fault_pack, pack)
    shard = sorted(pack.glob("shards/**/test-*.tar"))[0]
    shard.write_bytes(shard.read_bytes()[:1500])
    r = cli("eval", trained_run / "last.pt", "--data", pack, "--out", tmp_path / "rep",
            "--no-plots", "--quiet", "--verify", "never")
    line = r.refused(str(shard.relative_to(pack)))
    assert "on_error" not in line and "on-error" not in line
    assert not (tmp_path / "rep").exists()


# ----------------------------------------------------------------------------- 17 pixels


def test_images_over_the_pixel_limit_are_refused_everywhere(cli, synth_7scenes, monkeypatch,
                                                            tmp_path, tiny_checkpoint):
    out = tmp_path / "pack"
    r = cli("--max-pixels", "1000", "pack", synth_7scenes, "--out", out, "--workers", "0",
            "--quiet")
    r.refused("3072 pixels", "--max-pixels")
    assert not out.exists(), list(out.rglob("*"))
    cli("--max-pixels", "0", "inspect", out).refused("--max-pixels")
    image = tmp_path / "img.png"
    Image.new("RGB", (64, 48)).save(image)
    monkeypatch.setenv("MSAPR_MAX_PIXELS", "1000")
    r = cli("predict", tiny_checkpoint[0], image, "--csv", tmp_path / "p.csv")
    # predict skips (and names) the images it cannot use, as for any unreadable file
    assert r.code != 0 and "3072 pixels" in r.err and "--max-pixels" in r.err, r.err
    monkeypatch.setenv("MSAPR_MAX_PIXELS", "lots")
    cli("inspect", out).refused("MSAPR_MAX_PIXELS")


def test_a_decompression_bomb_is_refused_before_decoding(tmp_path):
    from msapr.manifests.images import ImageFault, open_image

    bomb = tmp_path / "bomb.png"
    Image.new("1", (12_000, 8_000)).save(bomb)  # 96 megapixels in a few kB
    assert bomb.stat().st_size < 100_000
    with pytest.raises(ImageFault, match=r"96000000 pixels|12000x8000"):
        open_image(bomb.read_bytes())


# ----------------------------------------------------------------------------- data.verify


def _tampered(pack: Path, dest: Path, how: str) -> Path:
    from msapr.manifests.io import manifest_paths

    shutil.copytree(pack, dest)
    path = next(p for p in manifest_paths(dest) if p.name.endswith("-train.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    if how == "pose":
        rows[0]["position"] = [v + 1.0 for v in rows[0]["position"]]
        pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
        return dest
    shard = dest / rows[0]["shard"]
    data = bytearray(shard.read_bytes())
    if how == "flip":
        at = data.index(b"\xff\xda") + 40  # inside the first JPEG's scan data
        data[at] ^= 0x01
        shard.write_bytes(bytes(data))
        return dest
    import io
    import tarfile

    with tarfile.open(fileobj=io.BytesIO(bytes(data))) as tar:  # swap two samples' images
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    images = [i for i, (m, _) in enumerate(members) if not m.name.endswith(".json")]
    a, b = images[0], images[1]
    members[a], members[b] = (members[a][0], members[b][1]), (members[b][0], members[a][1])
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for m, payload in members:
            m.size = len(payload)
            tar.addfile(m, io.BytesIO(payload))
    shard.write_bytes(buf.getvalue())
    return dest


@pytest.mark.parametrize("how", ["flip", "swap", "pose"])
def test_data_verify_catches_tampered_samples(fault_pack, tmp_path, how):
    from msapr.config.errors import MsaprError
    from msapr.config.run import DataConfig
    from msapr.pipeline.stream import SceneStream

    pack = _tampered(fault_pack, tmp_path / "pack", how)
    for verify in ("always", "first-epoch"):
        s = SceneStream([pack], DataConfig(val_fraction=0, verify=verify), batch_size=4,
                        mode="once")
        with pytest.raises(MsaprError, match=r"sha256|pose|manifest"):
            list(s.loader())
    s = SceneStream([pack], DataConfig(val_fraction=0, verify="never"), batch_size=4,
                    mode="once")
    if how == "swap":
        # Samples are read at the offsets the manifest records: a rewritten tar whose
        # members moved is found out without data.verify too (the header there differs).
        with pytest.raises(MsaprError, match=r"the shard and its manifest disagree"):
            list(s.loader())
        return
    assert len([k for b in s.loader() for k in b["key"]]) > 0


def test_eval_verifies_by_default(cli, trained_run, fault_pack, tmp_path):
    from msapr.manifests.io import manifest_paths

    pack = tmp_path / "pack"
    shutil.copytree(fault_pack, pack)
    path = next(p for p in manifest_paths(pack) if p.name.endswith("-test.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[0]["position"] = [v + 1.0 for v in rows[0]["position"]]
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
    r = cli("eval", trained_run / "last.pt", "--data", pack, "--out", tmp_path / "rep",
            "--no-plots", "--quiet")
    r.refused(rows[0]["key"])
    assert not (tmp_path / "rep").exists()


# ----------------------------------------------------------------------------- pack paths


def _shard_named(pack: Path, dest: Path, shard: str) -> tuple[Path, Path, str]:
    """A copy of ``pack`` whose test manifest's first row names ``shard``; returns the copy,
    the manifest and the row's key."""
    from msapr.manifests.io import manifest_paths

    shutil.copytree(pack, dest)
    path = next(p for p in manifest_paths(dest) if p.name.endswith("-test.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[0]["shard"] = shard
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
    return dest, path, rows[0]["key"]


@pytest.mark.parametrize("shard", ["../other/shards/7scenes/room00/test-000000.tar",
                                   "/etc/passwd", "shards/%2e%2e/%2e%2e/x.tar", "link"])
def test_a_manifest_cannot_name_a_shard_outside_its_pack(fault_pack, tmp_path, shard):
    from msapr.config.errors import MsaprError
    from msapr.config.run import DataConfig
    from msapr.manifests.inspect import inspect_pack
    from msapr.manifests.verify import verify_pack
    from msapr.pipeline.selection import select

    other = shutil.copytree(fault_pack, tmp_path / "other")  # what a "../" path would read
    link = shard == "link"
    shard = "shards/out.tar" if link else shard
    pack, manifest, key = _shard_named(fault_pack, tmp_path / "pack", shard)
    if link:  # a link inside the pack to another pack's shard
        (pack / shard).symlink_to(next((other / "shards").rglob("test-*.tar")))
    words = (str(manifest), repr(key), repr(shard), "outside the pack", "tampered",
             "msapr verify")
    with pytest.raises(MsaprError) as e:  # at selection: before any shard is opened
        select([pack], DataConfig(), "test", "all")
    assert all(w in str(e.value) for w in words), str(e.value)
    with pytest.raises(MsaprError, match="outside the pack"):
        inspect_pack(pack)
    report = verify_pack(pack, workers=0)
    assert [p.key for p in report.problems if "outside the pack" in p.what] == [key]


# ----------------------------------------------------------------------------- 35 messages


@pytest.mark.parametrize("url", ["http://", "s3://", "s3:///"])
def test_a_url_with_no_path_says_so(cli, url):
    scheme = url.split(":")[0]
    line = cli("inspect", url).refused(url, "has no path", f"{scheme}://")
    assert "NoneType" not in line, line


def test_a_pickle_given_as_a_checkpoint_is_one_short_line(cli, tmp_path):
    import pickle

    path = tmp_path / "model.pt"
    path.write_bytes(pickle.dumps({"step": 1, "model": Path("x")}))
    image = tmp_path / "img.png"
    Image.new("RGB", (64, 48)).save(image)
    line = cli("predict", path, image).refused(str(path), "not an msapr checkpoint")
    assert "weights_only" not in line, line


# ----------------------------------------------------------------------------- 35 limits


def _laughs(levels: int = 9) -> str:
    """A YAML document of nested aliases: ten of the level below on each level."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, levels)]
    return "\n".join([*lines, "train: {steps: 2}", ""])


@pytest.mark.parametrize("text, words", [
    (_laughs(), ("more than", "values once its aliases are expanded")),
    ("train: &t\n  x: *t\n", ("alias inside its own anchor", "train.x")),
])
def test_yaml_aliases_are_expanded_within_a_budget(cli, fault_pack, tmp_path, text, words):
    config = tmp_path / "run.yaml"
    config.write_text(text)
    r = cli("train", "--config", config, "--data", fault_pack, "--out", tmp_path / "run",
            "--dry-run")
    r.refused(f"config file {config}", *words)


def test_yaml_aliases_within_the_budget_are_read(tmp_path):
    from msapr.config.structured import load_file

    config = tmp_path / "run.yaml"
    config.write_text("train: &t {steps: 5}\nstages: [{name: a, train: *t}]\n")
    assert load_file(config) == {"train": {"steps": 5}, "stages": [{"name": "a",
                                                                    "train": {"steps": 5}}]}


@pytest.mark.parametrize("setting, words", [
    ("train.steps=1e12", ("train.steps=1000000000000 is more than", "steps a stage may plan")),
    ("train.epochs=1e12", ("train.epochs=1e+12 makes", "steps a stage may plan")),
    ("train.steps=" + "1" * 23, ("train.steps=" + "1" * 23, "steps a stage may plan")),
    ("train.lr_step=1", ("train.lr_step=1 decays the learning rate", "decays a stage may plan")),
])
def test_a_plan_past_its_limits_is_refused_not_listed(cli, fault_pack, tmp_path, setting,
                                                      words):
    extra = ["train.steps=100000"] if setting.startswith("train.lr_step") else []
    r = cli("train", "--data", fault_pack, "--out", tmp_path / "run", "--dry-run",
            *[f"--set={s}" for s in [*FAST, *extra, setting]])
    r.refused(*words)


@pytest.mark.parametrize("verify", ["always", "never"])
def test_a_manifest_size_past_the_shard_is_refused_before_it_is_read(fault_pack, tmp_path,
                                                                     verify):
    from msapr.config.errors import MsaprError
    from msapr.config.run import DataConfig
    from msapr.manifests.io import manifest_paths
    from msapr.pipeline.stream import SceneStream

    pack = shutil.copytree(fault_pack, tmp_path / "pack")
    path = next(p for p in manifest_paths(pack) if p.name.endswith("-train.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[0]["size"] = 10**12
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
    s = SceneStream([pack], DataConfig(val_fraction=0, verify=verify), batch_size=4,
                    mode="once")
    with pytest.raises(MsaprError) as e:
        list(s.loader())
    for w in (rows[0]["shard"], repr(rows[0]["key"]), f"{10**12} bytes", "manifest"):
        assert w in str(e.value), (w, str(e.value))


def _special(kind: str, tmp_path: Path) -> Path:
    """A path named like an image that is no regular file: a FIFO, a folder, a device."""
    if kind == "device":
        return Path("/dev/zero")  # reads without end
    path = tmp_path / "image.png"
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    return path


@pytest.mark.parametrize("kind, what", [("fifo", "a FIFO"), ("folder", "a directory"),
                                        ("device", "a character device")])
def test_only_regular_files_are_opened_as_images(tiny_checkpoint, tmp_path, kind, what):
    image = _special(kind, tmp_path)

    def msapr(*args) -> subprocess.CompletedProcess:  # a blocking open fails, never hangs
        return subprocess.run([sys.executable, "-m", "msapr", *map(str, args)], text=True,
                              capture_output=True, timeout=120)

    r = msapr("attention", tiny_checkpoint[0], image, "--out", tmp_path / "att")
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert f"{image}: is {what}" in lines[0] and "not an image file" in lines[0], lines
    if kind != "fifo":  # predict reads the images in a folder (here none)
        return
    # predict names each file it cannot use and goes on (exit 1: no image was read)
    r = msapr("predict", tiny_checkpoint[0], image)
    assert r.returncode == 1 and f"{image}: is {what}" in r.stderr, r.stderr


def _unblocked(fn, fifo: Path, seconds: float = 60):
    """``fn()`` in a thread, its result or error; an open of ``fifo`` that blocks is let go
    (a writer opens it) and fails the test, so a regression fails rather than hangs."""
    import threading

    out: dict = {}

    def run() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # handed to the test's thread
            out["error"] = e

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    if worker.is_alive():
        with open(fifo, "wb"):
            pass
        worker.join(seconds)
        pytest.fail(f"opening the FIFO {fifo} blocked")
    if "error" in out:
        raise out["error"]
    return out.get("value")


def test_a_shard_that_is_a_fifo_is_refused_not_waited_on(fault_pack, tmp_path):
    from msapr.config.errors import MsaprError
    from msapr.config.run import DataConfig
    from msapr.manifests.verify import verify_pack
    from msapr.pipeline.stream import SceneStream
    from msapr.storage.reader import LocalSource

    pack = shutil.copytree(fault_pack, tmp_path / "pack")
    shard = next((pack / "shards").rglob("train-*.tar"))
    shard.unlink()
    os.mkfifo(shard)
    for attempt in (lambda: list(SceneStream([pack], DataConfig(val_fraction=0), batch_size=4,
                                             mode="once").loader()),
                    lambda: LocalSource(shard)):  # what the stream's workers open
        with pytest.raises(MsaprError, match="not a regular file") as e:
            _unblocked(attempt, shard)
        assert str(shard) in str(e.value), str(e.value)
    report = _unblocked(lambda: verify_pack(pack, workers=0), shard)
    rel = shard.relative_to(pack).as_posix()
    assert [(p.where, p.what) for p in report.problems] == [
        (rel, "shard file is a FIFO (named pipe), not a regular file")], report.problems


@pytest.mark.parametrize("member", ["color.png", "pose.txt"])
def test_pack_refuses_a_fifo_in_a_source_tree(cli, synth_7scenes, tmp_path, member):
    src = shutil.copytree(synth_7scenes, tmp_path / "src", symlinks=True)
    fifo = sorted(src.rglob(f"frame-*.{member}"))[0]
    fifo.unlink()
    os.mkfifo(fifo)
    r = _unblocked(lambda: cli("pack", src, "--out", tmp_path / "pack", "--workers", "0",
                               "--quiet"), fifo)
    r.refused(fifo.name, "a FIFO", "not a file")


def test_a_registry_with_a_scene_id_twice_is_refused_wherever_it_is_read(cli, trained_run,
                                                                         fault_pack, tmp_path):
    from msapr.manifests.verify import verify_pack

    pack = shutil.copytree(fault_pack, tmp_path / "pack")
    table = pq.read_table(pack / "scenes.parquet")
    rows = table.to_pylist()
    rows[1]["scene_id"] = rows[0]["scene_id"]
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), pack / "scenes.parquet")
    words = (str(pack / "scenes.parquet"), f"scene_id {rows[0]['scene_id']} is used by 2 scenes",
             "msapr pack")
    cli("eval", trained_run / "last.pt", "--data", pack, "--out", tmp_path / "rep",
        "--no-plots", "--quiet").refused(*words)
    assert not (tmp_path / "rep").exists()
    cli("train", "--data", pack, "--out", tmp_path / "run", "--dry-run").refused(*words)
    problems = [p.what for p in verify_pack(pack, workers=0).problems]
    assert f"scene_id {rows[0]['scene_id']} is used by 2 scenes" in problems, problems


def _trajectory(pack: Path, path: Path, scale_first: float = 1.0) -> Path:
    """A pose table (c2w, centres, w first) of ``pack``'s test rows; the first row's
    quaternion times ``scale_first``."""
    from msapr.manifests.io import read_pack

    rows = [r for r in read_pack(pack).manifest.to_pylist() if r["split"] == "test"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("image,scene,split,seq,x,y,z,qw,qx,qy,qz\n")
        for i, r in enumerate(rows):
            q = [v * (scale_first if i == 0 else 1.0) for v in r["orientation"]]
            f.write(",".join(map(str, [r["key"] + ".png", r["scene"], "test", r["seq"],
                                       *r["position"], *q])) + "\n")
    return path


def test_synth_along_a_trajectory_notes_the_quaternions_it_normalised(cli, fault_pack,
                                                                      tmp_path):
    table = _trajectory(fault_pack, tmp_path / "capture" / "poses.csv", scale_first=2.0)
    r = cli("synth", tmp_path / "out", "--trajectory", f"table:{table}", "--size", "32x24",
            "--quiet")
    assert r.code == 0, r.err
    note = next(ln for ln in r.out.splitlines() if "label quaternions" in ln)
    assert note.startswith("capture: 1 label quaternions were not of unit norm"), note
    assert note.endswith("and were normalised: room00/test 1"), note


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_trajectory_table_past_the_row_limit_is_refused(cli, fault_pack, tmp_path,
                                                           monkeypatch, suffix):
    from msapr.synth import along_poses

    table = _trajectory(fault_pack, tmp_path / "capture" / "poses.csv")
    if suffix == ".parquet":
        import pyarrow.csv as pacsv

        pq.write_table(pacsv.read_csv(table), table.with_suffix(suffix))
        table = table.with_suffix(suffix)
    monkeypatch.setattr(along_poses, "MAX_TRAJECTORY_ROWS", 3)
    r = cli("synth", tmp_path / "out", "--trajectory", f"table:{table}", "--quiet")
    r.refused(f"--trajectory table:{table}", "more than 3 rows")
    assert not (tmp_path / "out").exists()
