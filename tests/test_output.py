"""What the commands print when their output goes to a file, as on a cluster: plain progress
lines with the time left (no carriage returns, no colour codes), tables never cut (no "…"),
and every number of the report in the log."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ENV = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "FORCE_COLOR", "TERM")}
TRAIN = ["augment.crop=32", "augment.resize_short=48", "train.batch_size=4",
         "data.workers=1", "data.shuffle_buffer=16", "train.log_every=2",
         "data.val_fraction=0.1", "train.val_every=4", "train.checkpoint_every=4"]


def _run(log: Path, *args: str) -> str:
    """``msapr ARGS`` with stdout and stderr into one file; returns what it wrote."""
    with log.open("w") as f:
        rc = subprocess.call([sys.executable, "-m", "msapr", *args], stdout=f,
                             stderr=subprocess.STDOUT, env=ENV)
    text = log.read_text()
    assert rc == 0, text
    return text


@pytest.mark.slow
def test_every_command_writes_a_readable_log(tmp_path):
    data, pack, run, report = (tmp_path / n for n in ("data", "pack", "run", "report"))
    logs = {}
    logs["synth"] = _run(tmp_path / "synth.log", "synth", str(data / "indoor"), "--layout",
                         "7scenes", "--scenes", "2", "--train-seqs", "2", "--test-seqs", "1",
                         "--frames", "12", "--size", "64x48")
    logs["synth2"] = _run(tmp_path / "synth2.log", "synth", str(data / "a-long-outdoor-name"),
                          "--layout", "cambridge", "--scenes", "1", "--train-seqs", "2",
                          "--frames", "12", "--size", "64x48", "--seed", "1")
    logs["pack"] = _run(tmp_path / "pack.log", "pack", str(data / "indoor"),
                        str(data / "a-long-outdoor-name"), "--out", str(pack),
                        "--resize-short", "48", "--workers", "0")
    logs["inspect"] = _run(tmp_path / "inspect.log", "inspect", str(pack))
    logs["verify"] = _run(tmp_path / "verify.log", "verify", str(pack), "--workers", "0")
    logs["train"] = _run(tmp_path / "train.log", "train", "--data", str(pack), "--out",
                         str(run), "--steps", "8", *[f"--set={s}" for s in TRAIN])
    logs["eval"] = _run(tmp_path / "eval.log", "eval", str(run / "last.pt"), "--data",
                        str(pack), "--out", str(report), "--timing-images", "4")
    logs["plot"] = _run(tmp_path / "plot.log", "plot", str(run))
    logs["predict"] = _run(tmp_path / "predict.log", "predict", str(run / "last.pt"),
                           str(data / "indoor" / "room00" / "seq-03"))
    logs["export"] = _run(tmp_path / "export.log", "export", str(run / "last.pt"),
                          "--format", "pt2", "--out", str(tmp_path / "model.pt2"))

    for name, text in logs.items():
        assert "\r" not in text, name
        assert "\x1b[" not in text, name  # no colour or cursor codes
        assert "…" not in text, name

    # Progress: plain lines, each with the time left (or taken, at the end).
    for name, what in (("synth", "rendering 7scenes: "), ("pack", "encoding indoor: "),
                       ("verify", "verifying: "), ("train", "training: "),
                       ("eval", "evaluating test: "), ("predict", "predicting: "),
                       ("export", "export pt2: ")):
        lines = [line for line in logs[name].splitlines() if line.startswith(what)]
        assert lines, (name, logs[name])
        assert all(", eta " in line or ", took " in line for line in lines), (name, lines)
        assert ", took " in lines[-1], (name, lines)
    assert "training: 8/8 steps (100%)" in logs["train"]
    assert "val step 8: score" in logs["train"]

    # Tables: whole cells, whole numbers.
    summary = json.loads(subprocess.run([sys.executable, "-m", "msapr", "inspect", str(pack),
                                         "--json"], capture_output=True, text=True,
                                        check=True).stdout)
    for d in summary["datasets"]:
        n = {split: sum(sc["splits"][split]["samples"] for sc in d["scenes"]
                        if split in sc["splits"]) for split in ("train", "test")}
        assert f"| {d['dataset']} | " in logs["pack"]
        assert f" | {n['train']} | {n['test']} | " in logs["pack"], logs["pack"]
        for sc in d["scenes"]:
            assert f"| {d['dataset']}/{sc['scene']} | {sc['scene_id']} |" in logs["inspect"]

    from msapr.evaluate.report import dataset_tables, summary_table

    rep = json.loads((report / "report.json").read_text())
    tables = [*dataset_tables(rep), summary_table(rep)]
    for t in tables:
        assert t.title in logs["eval"]
        for row in t.rows:
            assert "| " + " | ".join(row) + " |" in logs["eval"], (row, logs["eval"])
    rt = rep["runtime"]
    assert f"{rt['ms_per_image_batch1']:.1f} ms/image at batch 1" in logs["eval"]
    assert f"{rt['ms_per_image_batch']:.1f} ms/image at batch" in logs["eval"]
    assert "plots/training_loss.png" in (report / "report.md").read_text()
    assert (run / "curves" / "loss.png").is_file() and "loss.png" in logs["plot"]
