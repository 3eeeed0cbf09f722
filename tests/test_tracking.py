"""train.loggers: TensorBoard events equal to metrics.jsonl (read back with TensorBoard's own
EventAccumulator), MLflow and W&B fed the same values, the training curves."""

from __future__ import annotations

import importlib.machinery
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from msapr.config.errors import MsaprError
from msapr.config.run import resolve
from msapr.config.structured import parse_overrides
from msapr.train import tracking
from msapr.train.metrics_jsonl import read_metrics

VAL = {"kind": "val", "step": 10, "stage": "main", "n": 4, "score": 0.8,
       "scene_accuracy": 1.0, "median_position_m": 0.5, "median_orientation_deg": 9.0,
       "scenes": {"synth/room00": {"n": 4, "median_position_m": 0.5, "position_ratio": 0.7}}}


def flat(record: dict) -> dict[str, float]:
    """The test's own reading of a record: every number, nested keys joined by '/'."""
    out = {}

    def walk(prefix, v):
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}/{k}", x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[prefix] = float(v)

    for k, v in record.items():
        if k not in ("kind", "step", "stage"):
            walk(f"{record['kind']}/{k}", v)
    return out


def test_every_number_of_a_record_becomes_a_scalar():
    assert tracking.scalars(VAL) == flat(VAL)
    assert tracking.scalars(VAL)["val/scenes/synth/room00/position_ratio"] == 0.7
    assert "val/score" not in tracking.scalars({**VAL, "score": None})


def test_a_named_tracker_that_is_not_installed_is_an_error(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "mlflow" else real(name, *a))
    with pytest.raises(MsaprError, match=r'mlflow, which is not installed: pip install -e '
                                         r'"\.\[mlflow\]".*pip install "msapr\[mlflow\]"'):
        tracking.trackers(["jsonl", "mlflow"])
    assert tracking.trackers(["jsonl"]) == []


def test_auto_is_tensorboard_only_when_installed(monkeypatch):
    assert tracking.trackers(["auto"]) == ["tensorboard"]  # the test extra installs it
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "tensorboard" else real(name, *a))
    assert tracking.trackers(["auto"]) == []


def tensorboard_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"]}


def metrics_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list[tuple[int, float]]] = {}
    for record in read_metrics(path):
        for tag, value in flat(record).items():
            out.setdefault(tag, []).append((record["step"], value))
    return out


def assert_same(tb: dict, jsonl: dict) -> None:
    assert sorted(tb) == sorted(jsonl)
    for tag, points in jsonl.items():
        assert [s for s, _ in tb[tag]] == [s for s, _ in points], tag
        # TensorBoard stores float32
        assert np.array_equal(np.float32([v for _, v in tb[tag]]),
                              np.float32([v for _, v in points]), equal_nan=True), tag


@pytest.mark.slow
def test_a_20_step_tiny_run_writes_tensorboard_events_equal_to_metrics_jsonl(packed, tmp_path):
    from msapr.train.loop import train

    cfg = resolve("tiny", overrides=parse_overrides([
        "augment.crop=48", "augment.resize_short=48", "train.batch_size=8",
        "data.workers=0", "data.shuffle_buffer=16", "train.steps=20", "train.log_every=2",
        "data.val_fraction=0.1", "train.val_every=10", "train.checkpoint_every=10"]))
    assert cfg.train.loggers == ["auto"]
    run = tmp_path / "run"
    train(cfg, [packed], run, progress=False)
    jsonl = metrics_scalars(run / "metrics.jsonl")
    tb = tensorboard_scalars(run / "tb")
    assert_same(tb, jsonl)
    for tag in ("train/loss", "train/position", "train/orientation", "train/scene_nll",
                "train/s_x", "train/s_q", "train/lr", "train/images_per_s",
                "val/score", "val/scenes/7scenes/room00/median_position_m",
                "val/scenes/cambridge/Plaza01/median_orientation_deg"):
        assert tag in tb, tag
    assert [s for s, _ in tb["train/loss"]] == list(range(2, 21, 2))
    assert [s for s, _ in tb["val/score"]] == [10, 20]


class _Recorder:
    """Stands in for mlflow / wandb: records what msapr calls."""

    def __init__(self):
        self.calls = []


def _fake_modules(monkeypatch) -> _Recorder:
    rec = _Recorder()

    def module(name: str) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, None)
        monkeypatch.setitem(sys.modules, name, m)
        return m

    mlflow, entities, trk = module("mlflow"), module("mlflow.entities"), module("mlflow.tracking")
    mlflow.entities, mlflow.tracking = entities, trk
    entities.Metric = lambda key, value, timestamp, step: ("metric", key, value, step)
    entities.Param = lambda key, value: ("param", key, value)

    class Client:
        def __init__(self, tracking_uri):
            rec.calls.append(("client", tracking_uri))

        def get_experiment_by_name(self, name):
            return None

        def create_experiment(self, name):
            rec.calls.append(("experiment", name))
            return "1"

        def create_run(self, experiment_id, run_name=None):
            rec.calls.append(("run", experiment_id, run_name))
            return types.SimpleNamespace(info=types.SimpleNamespace(run_id="abc"))

        def log_batch(self, run_id, metrics=(), params=()):
            rec.calls.append(("batch", run_id, list(metrics), list(params)))

        def set_terminated(self, run_id):
            rec.calls.append(("end", run_id))

    trk.MlflowClient = Client

    wandb = module("wandb")
    wandb.util = types.SimpleNamespace(generate_id=lambda: "w1")

    class Run:
        def log(self, values, step):
            rec.calls.append(("wandb-log", step, values))

        def finish(self):
            rec.calls.append(("wandb-end",))

    def init(**kw):
        rec.calls.append(("wandb-init", kw))
        return Run()

    wandb.init = init
    return rec


def _no_tracker_variables(monkeypatch) -> None:
    for name in TRACKER_VARIABLES:
        monkeypatch.delenv(name, raising=False)


def test_mlflow_and_wandb_get_every_value_with_the_step(monkeypatch, tmp_path):
    _no_tracker_variables(monkeypatch)
    rec = _fake_modules(monkeypatch)
    cfg = resolve("tiny", overrides={"train": {"loggers": ["jsonl", "mlflow", "wandb"]}})
    train_record = {"kind": "train", "step": 5, "stage": "main", "loss": 1.5, "s_x": 0.0,
                    "lr": 5e-4, "images_per_s": 20.0, "time": 3.0}
    logs = tracking.open_loggers(tmp_path, cfg, resume_step=None)
    for record in (train_record, VAL):
        logs.write(record)
    logs.close()

    assert ("client", (tmp_path / "mlruns").resolve().as_uri()) in rec.calls
    batches = [c for c in rec.calls if c[0] == "batch"]
    params = {p[1]: p[2] for c in batches for p in c[3]}
    assert json.loads(params["train.lr"]) == cfg.train.lr
    logged = {(m[1], m[3]): m[2] for c in batches for m in c[2]}
    for record in (train_record, VAL):
        for tag, value in flat(record).items():
            assert logged[(tag, record["step"])] == value
    assert ("end", "abc") in rec.calls
    init = next(c[1] for c in rec.calls if c[0] == "wandb-init")
    assert init["mode"] == "offline" and init["dir"] == str(tmp_path.resolve())
    assert [c[1:] for c in rec.calls if c[0] == "wandb-log"] == [
        (5, flat(train_record)), (10, flat(VAL))]
    assert json.loads((tmp_path / "mlruns" / "msapr-run.json").read_text())["run_id"] == "abc"
    assert read_metrics(tmp_path / "metrics.jsonl") == [train_record, VAL]

    # A resumed run continues the same MLflow and W&B runs.
    rec.calls.clear()
    tracking.open_loggers(tmp_path, cfg, resume_step=5).close()
    assert not [c for c in rec.calls if c[0] == "run"]
    assert next(c[1] for c in rec.calls if c[0] == "wandb-init")["id"] == "w1"


TRACKER_VARIABLES = ("WANDB_MODE", "WANDB_PROJECT", "WANDB_ENTITY", "MLFLOW_TRACKING_URI",
                     "MLFLOW_EXPERIMENT_NAME")


def _logger_cfg(**options):
    return resolve("tiny", overrides={"train": {"logger_options": options}})


def test_wandb_takes_a_setting_over_its_variable_over_offline(tmp_path):
    run = tmp_path / "run-7"
    plain = tracking.wandb_init_kwargs(run, _logger_cfg(), "id1", env={})
    assert {k: plain[k] for k in ("mode", "project", "entity", "name", "id", "dir")} == {
        "mode": "offline", "project": "msapr", "entity": None, "name": "run-7", "id": "id1",
        "dir": str(run.resolve())}
    env = {"WANDB_MODE": "online", "WANDB_PROJECT": "poses", "WANDB_ENTITY": "lab"}
    from_env = tracking.wandb_init_kwargs(run, _logger_cfg(), "id1", env=env)
    assert (from_env["mode"], from_env["project"], from_env["entity"]) == ("online", "poses",
                                                                           "lab")
    cfg = _logger_cfg(wandb_mode="disabled", wandb_project="p2", wandb_entity="team",
                      run_name="first")
    given = tracking.wandb_init_kwargs(run, cfg, "id1", env=env)
    assert (given["mode"], given["project"], given["entity"], given["name"]) == (
        "disabled", "p2", "team", "first")
    assert given["config"]["train"]["logger_options"]["wandb_project"] == "p2"
    with pytest.raises(MsaprError, match=r"train\.logger_options\.wandb_mode 'cloud': choose "
                                         r"offline, online or disabled"):
        _logger_cfg(wandb_mode="cloud")


def test_mlflow_takes_a_setting_over_its_variable_over_the_run_folder(tmp_path):
    run = tmp_path / "run"
    assert tracking.mlflow_target(run, _logger_cfg(), env={}) == {
        "tracking_uri": (run / "mlruns").resolve().as_uri(), "experiment": "msapr",
        "run_name": "run"}
    env = {"MLFLOW_TRACKING_URI": "http://mlflow.lab:5000", "MLFLOW_EXPERIMENT_NAME": "poses"}
    assert tracking.mlflow_target(run, _logger_cfg(), env=env) == {
        "tracking_uri": "http://mlflow.lab:5000", "experiment": "poses", "run_name": "run"}
    cfg = _logger_cfg(mlflow_tracking_uri="sqlite:///x.db", mlflow_experiment="e",
                      run_name="r1")
    assert tracking.mlflow_target(run, cfg, env=env) == {
        "tracking_uri": "sqlite:///x.db", "experiment": "e", "run_name": "r1"}


def test_a_tracking_uri_holding_a_password_is_saved_redacted_and_asked_again(tmp_path):
    from msapr.config.redact import REDACTED, redact
    from msapr.config.run import run_config_from_dict
    from msapr.config.structured import to_dict

    uri = "postgresql://msapr:s3cr3t@db.lab/mlflow"
    saved = redact(to_dict(_logger_cfg(mlflow_tracking_uri=uri)))
    assert saved["train"]["logger_options"]["mlflow_tracking_uri"] == REDACTED
    assert "s3cr3t" not in json.dumps(saved)
    kept = redact(to_dict(_logger_cfg(mlflow_tracking_uri="file:///srv/mlruns")))
    assert kept["train"]["logger_options"]["mlflow_tracking_uri"] == "file:///srv/mlruns"
    resumed = run_config_from_dict(saved)
    with pytest.raises(MsaprError, match=r"train\.logger_options\.mlflow_tracking_uri is "
                                         r"'<redacted>'.*give it again .*MLFLOW_TRACKING_URI"):
        tracking.mlflow_target(tmp_path, resumed, env={"MLFLOW_TRACKING_URI": uri})


@pytest.mark.parametrize("by", ["setting", "variable", "default"])
def test_mlflow_logs_to_the_tracking_uri_it_is_given(monkeypatch, tmp_path, by):
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient

    _no_tracker_variables(monkeypatch)
    # MLflow 3 refuses a file: store unless this is set (a database needs sqlalchemy); msapr
    # sets it for its own default store only.
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    if by != "default":
        monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    store = (tmp_path / "elsewhere" / "store").as_uri()
    run = tmp_path / "run"
    if by == "default":
        store = (run / "mlruns").resolve().as_uri()
        cfg = _logger_cfg(mlflow_experiment="poses", run_name="trial")
    elif by == "setting":
        cfg = _logger_cfg(mlflow_tracking_uri=store, mlflow_experiment="poses",
                          run_name="trial")
    else:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
        monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "poses")
        cfg = _logger_cfg(run_name="trial")
    cfg.train.loggers = ["mlflow"]
    logs = tracking.open_loggers(run, cfg, resume_step=None)
    for step in (1, 2):
        logs.write({"kind": "train", "step": step, "stage": "main", "loss": 1.0 / step})
    logs.close()
    client = MlflowClient(tracking_uri=store)
    exp = client.get_experiment_by_name("poses")
    (found,) = client.search_runs([exp.experiment_id])
    assert found.info.run_name == "trial" and found.info.status == "FINISHED"
    assert [(m.step, m.value) for m in client.get_metric_history(found.info.run_id,
                                                                  "train/loss")] == [
        (1, 1.0), (2, 0.5)]
    assert json.loads(found.data.params["train.loggers"]) == ["mlflow"]
    if by != "default":
        assert not list((run / "mlruns").glob("*/meta.yaml"))  # nothing in the default store


def _write_run(path: Path, lr: float, stages=("main",), val=True) -> Path:
    path.mkdir(parents=True)
    lines = []
    for step in range(2, 41, 2):
        stage = stages[0] if step <= 20 or len(stages) == 1 else stages[1]
        lines.append({"kind": "train", "step": step, "stage": stage, "loss": 10 / step * lr,
                      "pose": 9 / step, "position": 1 / step, "orientation": 0.5 / step,
                      "scene_nll": 0.1, "s_x": -3 + step * 1e-3, "s_q": -6.5, "lr": lr,
                      "position_error": 1 / step, "orientation_error": 30 / step,
                      "images_per_s": 25.0, "time": step * 0.5})
        if val and step % 10 == 0:
            lines.append({"kind": "val", "step": step, "stage": stage, "n": 8,
                          "score": 1 / step, "scene_accuracy": 0.9,
                          "scenes": {s: {"median_position_m": 2 / step,
                                         "median_orientation_deg": 40 / step,
                                         "baseline_position_m": 1.0,
                                         "baseline_orientation_deg": 60.0}
                                     for s in ("synth/room00", "synth/room01")}})
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return path


def test_plot_runs_writes_the_figures_of_several_runs(tmp_path):
    from msapr.evaluate.curves import load_runs, plot_runs, run_of_checkpoint
    from PIL import Image

    a = _write_run(tmp_path / "a" / "run", 5e-4, stages=("stage1", "finetune"))
    b = _write_run(tmp_path / "b" / "run", 1e-4, val=False)
    files = plot_runs([a, b], tmp_path / "curves", mark_step=30)
    assert [f.name for f in files] == ["loss.png", "optimisation.png", "validation.png"]
    for f in files:
        with Image.open(f) as im:
            assert im.format == "PNG" and im.width > 800 and im.height > 400
    assert [c.label for c in load_runs([a, b])] == ["a/run", "b/run"]  # same names: parents
    assert load_runs([a]).pop().stage_starts == [(22, "finetune")]
    (a / "stage-finetune").mkdir()
    assert run_of_checkpoint(a / "stage-finetune" / "last.pt") == a.resolve()
    assert run_of_checkpoint(a / "last.pt") == a.resolve()
    assert run_of_checkpoint(tmp_path / "elsewhere.pt") is None
    with pytest.raises(MsaprError, match=r"no metrics\.jsonl"):
        plot_runs([tmp_path / "none"], tmp_path / "x")
    with pytest.raises(MsaprError, match="--label given 1 times for 2 runs"):
        plot_runs([a, b], tmp_path / "x", labels=["one"])
