"""Recipes as shipped: the reference's and the paper's schedules planned against the real
datasets' frame counts, the stages, real freezing, and the README's own train commands.

The plans are checked on packs that hold only manifests (the real frame counts, empty shard
files): a dry run reads no image.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import pytest
import torch
from msapr.config.run import preset, stage_configs
from msapr.config.structured import merge
from msapr.manifests.io import manifest_rel, write_table
from msapr.manifests.schema import MANIFEST_SCHEMA, SCENES_SCHEMA
from msapr.model.checkpoint import read_checkpoint
from msapr.train.dryrun import dry_run_plan
from msapr.train.loop import train

ROOT = Path(__file__).resolve().parents[1]
# Training frames of the real datasets (docs/reference.md "The reference's recipes").
SEVEN = {"chess": 4000, "fire": 2000, "heads": 1000, "office": 6000, "pumpkin": 4000,
         "redkitchen": 7000, "stairs": 2000}
CAMBRIDGE = {"KingsCollege": 1220, "OldHospital": 895, "ShopFacade": 231, "StMarysChurch": 1487}


def manifest_pack(root: Path, datasets: dict[str, dict[str, int]],
                  size: tuple[int, int] = (455, 256)) -> Path:
    """A pack whose manifests list ``n`` training frames per scene (empty shard files)."""
    registry, scene_id = [], 0
    for dataset, scenes in datasets.items():
        rows = []
        for scene, n in sorted(scenes.items()):
            shard = f"shards/{dataset}/{scene}/train-000000.tar"
            (root / shard).parent.mkdir(parents=True, exist_ok=True)
            (root / shard).touch()
            rows += [{"key": f"{dataset}_{scene}_seq-01_{i:06d}", "shard": shard,
                      "dataset": dataset, "scene": scene, "scene_id": scene_id,
                      "split": "train", "seq": "seq-01", "position": [0.0, 0.0, float(i)],
                      "orientation": [1.0, 0.0, 0.0, 0.0], "width": size[0],
                      "height": size[1], "sha256": "0" * 64, "source": f"{scene}/{i}.png",
                      "offset": 0, "size": 0}
                     for i in range(n)]
            registry.append({"scene_id": scene_id, "dataset": dataset, "scene": scene,
                             "n_train": n, "n_test": 0, "position_min": [0.0] * 3,
                             "position_max": [0.0, 0.0, float(n)],
                             "position_mean": [0.0, 0.0, n / 2]})
            scene_id += 1
        write_table(root / manifest_rel(dataset, "train"), rows, MANIFEST_SCHEMA)
    write_table(root / "scenes.parquet", registry, SCENES_SCHEMA)
    return root


@pytest.fixture(scope="module")
def real_counts(tmp_path_factory) -> Path:
    return manifest_pack(tmp_path_factory.mktemp("real") / "pack",
                         {"7scenes": SEVEN, "cambridge": CAMBRIDGE})


def test_reference_7scenes_plans_30_epochs_of_3250_steps(real_counts):
    plan = dry_run_plan(preset("reference-7scenes"), [real_counts])
    (st,) = plan["stages"]
    assert (st["epochs"], st["steps_per_epoch"], st["steps"]) == (30, 3250, 97500)
    assert (st["batch_size"], st["global_batch_size"], st["lr"]) == (8, 8, 1e-4)
    assert st["lr_milestones_epochs"] == [10, 20] and st["lr_milestones_steps"] == [32500, 65000]
    assert (st["lr_gamma"], st["weight_decay"]) == (0.1, 1e-4)
    assert st["crop"] == "random" and st["color_jitter"] == [0.5, 0.5, 0.5, 0.2]
    assert st["loss"] == {"s_x": 0.0, "s_q": -3.0, "learned": True}
    assert st["frozen"] == []
    assert [s["n_train"] for s in st["scenes"]] == [SEVEN[s] for s in sorted(SEVEN)]
    assert sum(s["draws_per_epoch"] for s in st["scenes"]) == pytest.approx(26000)


def test_reference_cambridge_plans_both_stages_on_equalised_scenes(real_counts):
    plan = dry_run_plan(preset("reference-cambridge"), [real_counts])
    one, two = plan["stages"]
    # Equalised: every scene drawn as often as the largest (StMarysChurch, 1487) has frames.
    for st in (one, two):
        assert [s["draws_per_epoch"] for s in st["scenes"]] == [1487.0] * 4
        assert st["steps_per_epoch"] == 744  # 4 x 1487 = 5948 draws at batch 8, rounded up
    assert (one["name"], one["epochs"], one["steps"]) == ("stage1", 600, 600 * 744)
    assert one["lr_milestones_epochs"] == [200, 400]
    assert one["crop"] == "centre" and one["color_jitter"] == [0.0, 0.0, 0.0, 0.0]
    assert one["loss"] == {"s_x": -3.0, "s_q": -6.5, "learned": True}
    assert one["frozen"] == []
    assert (two["name"], two["epochs"], two["steps"]) == ("finetune", 60, 60 * 744)
    assert two["lr_milestones_epochs"] == [20, 40]
    assert two["crop"] == "random" and two["color_jitter"] == [0.5, 0.5, 0.5, 0.2]
    assert two["loss"] == {"s_x": 1.0, "s_q": 0.0, "learned": False}
    assert "backbone" in two["frozen"] and "position.head" not in two["frozen"]
    head = 256 * 1024 + 1024 + 1024 * 3 + 3  # the position head alone: C_d -> 1024 -> 3
    assert two["trainable_parameters"] == head
    assert plan["total_steps"] == 660 * 744


def test_paper_recipes_plan_their_stages(real_counts):
    seven = dry_run_plan(preset("paper-7scenes"), [real_counts])["stages"]
    assert [(s["epochs"], s["steps"]) for s in seven] == [(30, 97500)]
    cam = dry_run_plan(preset("paper-cambridge"), [real_counts])["stages"]
    assert [s["name"] for s in cam] == ["stage1", "finetune"]
    assert cam[1]["frozen"] and "position.transformer" not in cam[1]["frozen"]
    multi = dry_run_plan(preset("paper-multi"), [real_counts])["stages"]
    assert len(multi[0]["scenes"]) == 11
    assert multi[0]["steps_per_epoch"] == (26000 + 3833 + 7) // 8


# ----------------------------------------------------------------------------- stages


def _two_stage(steps=(4, 3)) -> dict:
    """A tiny recipe of two short stages: the second trains the position head alone."""
    cfg = preset("tiny")
    return merge(cfg, {
        "augment": {"crop": 32, "resize_short": 48},
        "data": {"workers": 0, "val_fraction": 0.0},
        "train": {"batch_size": 4, "log_every": 1, "val_every": 0, "checkpoint_every": 2,
                  "keep_checkpoints": 10},
        "stages": [
            {"name": "first", "overrides": {"train": {"steps": steps[0]}}},
            {"name": "second", "overrides": {
                "loss": {"learn_weights": False, "beta_x": 1.0, "beta_q": 0.0},
                "train": {"steps": steps[1], "train_only": ["position.head"], "lr": 1e-3}}},
        ]})


@pytest.fixture(scope="module")
def small_pack(tmp_path_factory, synth_7scenes):
    from msapr.pipeline.pack import PackOptions, pack

    out = tmp_path_factory.mktemp("stages") / "pack"
    pack(out, [str(synth_7scenes)], PackOptions(resize_short=48, workers=0))
    return out


@pytest.fixture(scope="module")
def two_stage_run(tmp_path_factory, small_pack):
    out = tmp_path_factory.mktemp("run") / "r"
    train(_two_stage(), [small_pack], out, progress=False)
    return out


def test_stage_two_changes_nothing_outside_the_trainable_part(two_stage_run):
    first = read_checkpoint(two_stage_run / "stage-first" / "last.pt")
    second = read_checkpoint(two_stage_run / "stage-second" / "last.pt")
    assert first["stage"] == {"index": 0, "name": "first", "step": 4, "steps": 4}
    assert second["stage"]["name"] == "second" and second["step"] == 7
    changed = [k for k, v in second["model"].items() if not torch.equal(v, first["model"][k])]
    assert changed and all(k.startswith("position.head.") for k in changed), changed
    # Buffers included (BatchNorm running statistics): every tensor but the head's is equal.
    assert any("running_mean" in k for k in first["model"])
    assert torch.equal(second["criterion"]["s_x"], torch.tensor(0.0))  # fixed, not learned
    # The optimiser holds state for the head's parameters only.
    assert len(second["optimizer"]["state"]) == 4  # fc_h and fc_o weights and biases


def test_run_folder_keeps_each_stage_and_last_is_the_newest(two_stage_run):
    assert (two_stage_run / "last.pt").samefile(two_stage_run / "stage-second" / "last.pt")
    assert {p.name for p in (two_stage_run / "stage-first").glob("step-*.pt")} == {
        "step-0000002.pt", "step-0000004.pt"}
    records = [json.loads(line) for line in (two_stage_run / "metrics.jsonl").open()]
    assert [(r["step"], r["stage"]) for r in records if r["kind"] == "train"] == [
        (1, "first"), (2, "first"), (3, "first"), (4, "first"), (5, "second"), (6, "second"),
        (7, "second")]


@pytest.mark.parametrize("stop_at", [4, 6], ids=["at-the-boundary", "inside-stage-two"])
def test_resume_across_and_inside_stages_gives_the_uninterrupted_weights(
        small_pack, two_stage_run, tmp_path, stop_at):
    class Stop(Exception):
        pass

    def stop(step, _batch):
        if step == stop_at + 1:
            raise Stop

    out = tmp_path / "r"
    with pytest.raises(Stop):
        train(_two_stage(), [small_pack], out, progress=False, on_batch=stop)
    assert read_checkpoint(out / "last.pt")["step"] == stop_at
    train(None, [small_pack], out, resume=True, progress=False)
    whole = read_checkpoint(two_stage_run / "last.pt")
    again = read_checkpoint(out / "last.pt")
    assert again["step"] == whole["step"] == 7
    for k, v in whole["model"].items():
        assert torch.equal(v, again["model"][k]), k


def test_a_stage_may_not_change_the_model():
    cfg = preset("tiny")
    with pytest.raises(Exception, match="cannot be changed by a stage"):
        merge(cfg, {"stages": [{"name": "x", "overrides": {"model": {"d_model": 32}}}]})
    with pytest.raises(Exception, match=r"stage 'x': unknown setting train\.epoch"):
        merge(cfg, {"stages": [{"name": "x", "overrides": {"train": {"epoch": 3}}}]})
    names = [n for n, _ in stage_configs(preset("reference-cambridge"))]
    assert names == ["stage1", "finetune"]


# ----------------------------------------------------------------------------- README


def readme_train_commands() -> list[list[str]]:
    """Every ``msapr train`` command of the README's code blocks, as argv lists."""
    text = (ROOT / "README.md").read_text()
    commands = []
    for block in re.findall(r"```(?:bash|sh)?\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0]
            if "msapr train" in line:
                argv = shlex.split(line[line.index("msapr train"):].split("&&")[0])
                commands.append(argv[2:])
    return commands


@pytest.fixture(scope="module")
def readme_packs(tmp_path_factory):
    """Rendered datasets under the paper's scene names (7Scenes layout: the seven indoor
    scenes; Cambridge layout: the four outdoor ones), packed as the README does."""
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("readme")
    for layout, names in (("7scenes", sorted(SEVEN)), ("cambridge", sorted(CAMBRIDGE))):
        src = write_dataset(root / f"render-{layout}", layout=layout, scenes=len(names),
                            train_seqs=1, test_seqs=1, frames=2, size=(300, 225), seed=1)
        for old, new in zip(sorted(p.name for p in src.iterdir()), names, strict=True):
            (src / old).rename(src / new)
        dst = root / layout
        shutil.move(src, dst)
        pack(root / "pack", [str(dst)], PackOptions(workers=0))
    return root / "pack"


def test_readme_train_commands_plan_on_rendered_data(readme_packs, tmp_path, tiny_checkpoint):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    commands = readme_train_commands()
    assert len(commands) >= 5
    runner = CliRunner()
    outs: dict[str, Path] = {}
    for argv in commands:
        args, i = [], 0
        while i < len(argv):
            a = argv[i]
            if a in ("--data", "--out", "--init-from") and i + 1 < len(argv):
                if a == "--out":
                    value = str(outs.setdefault(argv[i + 1], tmp_path / f"run{len(outs)}"))
                else:
                    value = str(readme_packs if a == "--data" else tiny_checkpoint[0])
                args += [a, value]
                i += 2
                continue
            args.append(a)
            i += 1
        if "--resume" in args:  # a run to resume: one real step of the recipe
            out = Path(args[args.index("--out") + 1])
            if not (out / "last.pt").exists():
                setup = runner.invoke(app, ["train", "--data", str(readme_packs), "--out",
                                            str(out), "--preset", "tiny", "--steps", "1",
                                            "--set", "data.workers=0", "--no-progress"])
                assert setup.exit_code == 0, setup.output
        res = runner.invoke(app, ["train", *args, "--dry-run", "--json"])
        assert res.exit_code == 0, f"msapr train {' '.join(argv)}:\n{res.output}"
        plan = json.loads(res.output)
        assert plan["stages"] and all(st["steps"] > 0 for st in plan["stages"])
