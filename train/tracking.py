"""Where a run's logged values go: ``RUN/metrics.jsonl`` always, and the trackers of
``train.loggers``.

* ``tensorboard``: event files in ``RUN/tb/`` (``tensorboard --logdir RUN/tb``, or several
  runs' folders at once); ``auto`` (the default) uses it when ``tensorboard`` is installed
  (the ``track`` extra) and skips it quietly otherwise.
* ``mlflow``: a local ``file:`` store in ``RUN/mlruns/`` (``mlflow ui --backend-store-uri
  RUN/mlruns``), one MLflow run per msapr run, the settings as its parameters.
* ``wandb``: Weights & Biases in offline mode, files in ``RUN/wandb/`` (``wandb sync``
  uploads them later, from a machine that may reach the service).

Every tracker gets every value of every ``metrics.jsonl`` record, with the record's global
``step`` as x: a training record's loss terms, ``s_x``/``s_q``, ``lr``, the batch medians,
``images_per_s`` and ``time`` as ``train/<key>``; a validation record's numbers as
``val/<key>`` and each scene's as ``val/scenes/<dataset>/<scene>/<key>``
(:func:`scalars`). A resumed run drops what was logged after its checkpoint from
``metrics.jsonl`` and from TensorBoard (its ``purge_step``); MLflow and W&B cannot take
values back, so they keep both.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import time
from pathlib import Path
from typing import Any

from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import redact
from msapr.config.run import RunConfig
from msapr.config.structured import to_dict
from msapr.storage import atomic
from msapr.train.metrics_jsonl import MetricsLog

# What each tracker imports, and the extra that installs it.
_PACKAGES = {"tensorboard": ("tensorboard", "track"), "mlflow": ("mlflow", "mlflow"),
             "wandb": ("wandb", "wandb")}
_NOT_VALUES = ("kind", "step", "stage")


def trackers(names: list[str]) -> list[str]:
    """The trackers ``train.loggers`` turns on (``auto``: TensorBoard when installed);
    raises :class:`MsaprError` for a named one that is not installed."""
    out = []
    for name in names:
        if name == "auto":
            if importlib.util.find_spec("tensorboard") is not None:
                out.append("tensorboard")
        elif name in _PACKAGES:
            module, extra = _PACKAGES[name]
            if importlib.util.find_spec(module) is None:
                raise MsaprError(f"train.loggers names {name}, which is not installed: "
                                 f"{install_hint(extra)}, or drop it from train.loggers "
                                 "(RUN/metrics.jsonl is always written)")
            out.append(name)
    return list(dict.fromkeys(out))


def scalars(record: dict[str, Any]) -> dict[str, float]:
    """Every number of a ``metrics.jsonl`` record as ``{tag: value}``: ``<kind>/<key>``, nested
    tables joined by ``/`` (``val/scenes/synth/room00/median_position_m``). Booleans, text
    and missing values (``None``) are left out."""
    kind = str(record.get("kind", "train"))
    out: dict[str, float] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}/{k}", v)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[prefix] = float(value)

    for key, value in record.items():
        if key not in _NOT_VALUES:
            walk(f"{kind}/{key}", value)
    return out


class Loggers:
    """``RUN/metrics.jsonl`` and the trackers, written together (what the loop's ``log`` is)."""

    def __init__(self, jsonl: MetricsLog, others: list[Any]):
        self.jsonl, self.others = jsonl, others

    def write(self, record: dict[str, Any]) -> None:
        self.jsonl.write(record)
        for tracker in self.others:
            tracker.write(record)

    def close(self) -> None:
        self.jsonl.close()
        for tracker in self.others:
            tracker.close()


def open_loggers(out: Path, cfg: RunConfig, *, resume_step: int | None) -> Loggers:
    """Open ``out/metrics.jsonl`` (truncated after ``resume_step`` when resuming) and the
    trackers of ``cfg.train.loggers``."""
    names = trackers(cfg.train.loggers)
    jsonl = MetricsLog(out / "metrics.jsonl", resume_step=resume_step)
    others: list[Any] = []
    try:
        for name in names:
            make = {"tensorboard": TensorBoard, "mlflow": MLflow, "wandb": WandB}[name]
            others.append(make(out, cfg, resume_step))
    except BaseException:
        jsonl.close()
        for tracker in others:
            tracker.close()
        raise
    return Loggers(jsonl, others)


class TensorBoard:
    """Scalars in ``RUN/tb/``. A fresh run removes older event files there (they would
    belong to a run that no longer exists); a resumed one purges the steps after its
    checkpoint, as ``metrics.jsonl`` drops them."""

    def __init__(self, out: Path, cfg: RunConfig, resume_step: int | None):
        from torch.utils.tensorboard import SummaryWriter

        log_dir = out / "tb"
        if resume_step is None and log_dir.is_dir():
            for old in log_dir.glob("events.out.tfevents.*"):
                old.unlink()
        self.writer = SummaryWriter(
            str(log_dir), purge_step=None if resume_step is None else resume_step + 1)

    def write(self, record: dict[str, Any]) -> None:
        step = int(record["step"])
        for tag, value in scalars(record).items():
            self.writer.add_scalar(tag, value, step)
        self.writer.flush()  # a killed run's events are on disk up to its last record

    def close(self) -> None:
        self.writer.close()


def _mlflow_key(tag: str) -> str:
    # MLflow allows letters, digits, "_", "-", ".", " ", ":" and "/" in names.
    return re.sub(r"[^A-Za-z0-9_\-. :/]", "_", tag)


class MLflow:
    """One MLflow run in a local ``file:`` store (``RUN/mlruns/``; no server), continued by a
    resumed msapr run (its id in ``RUN/mlruns/msapr-run.json``)."""

    def __init__(self, out: Path, cfg: RunConfig, resume_step: int | None):
        from mlflow.tracking import MlflowClient

        store = (out / "mlruns").resolve()
        store.mkdir(parents=True, exist_ok=True)
        self.client = MlflowClient(tracking_uri=store.as_uri())
        marker = store / "msapr-run.json"
        if resume_step is not None and marker.exists():
            self.run_id = json.loads(marker.read_text())["run_id"]
            return
        exp = self.client.get_experiment_by_name("msapr")
        exp_id = exp.experiment_id if exp is not None else self.client.create_experiment("msapr")
        run = self.client.create_run(exp_id, run_name=out.resolve().name)
        self.run_id = run.info.run_id
        from mlflow.entities import Param

        params = [Param(_mlflow_key(k), json.dumps(v)[:6000])
                  for k, v in _flat(redact(to_dict(cfg))).items()]
        for i in range(0, len(params), 100):  # MLflow takes at most 100 parameters a call
            self.client.log_batch(self.run_id, params=params[i:i + 100])
        atomic.write_json(marker, {"run_id": self.run_id})

    def write(self, record: dict[str, Any]) -> None:
        from mlflow.entities import Metric

        step, now = int(record["step"]), int(time.time() * 1000)
        metrics = [Metric(_mlflow_key(tag), value, now, step)
                   for tag, value in scalars(record).items() if math.isfinite(value)]
        for i in range(0, len(metrics), 1000):
            self.client.log_batch(self.run_id, metrics=metrics[i:i + 1000])

    def close(self) -> None:
        self.client.set_terminated(self.run_id)


class WandB:
    """A Weights & Biases run in offline mode (``RUN/wandb/``), continued by a resumed msapr
    run (its id in ``RUN/wandb/msapr-run.json``)."""

    def __init__(self, out: Path, cfg: RunConfig, resume_step: int | None):
        import wandb

        root = (out / "wandb").resolve()
        root.mkdir(parents=True, exist_ok=True)
        marker = root / "msapr-run.json"
        run_id = (json.loads(marker.read_text())["run_id"]
                  if resume_step is not None and marker.exists() else wandb.util.generate_id())
        self.run = wandb.init(project="msapr", dir=str(out.resolve()), mode="offline",
                              id=run_id, resume="allow", name=out.resolve().name,
                              config=redact(to_dict(cfg)))
        atomic.write_json(marker, {"run_id": run_id})

    def write(self, record: dict[str, Any]) -> None:
        self.run.log(scalars(record), step=int(record["step"]))

    def close(self) -> None:
        self.run.finish()


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
