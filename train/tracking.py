"""Where a run's logged values go: ``RUN/metrics.jsonl`` always, and the trackers of
``train.loggers``.

* ``tensorboard``: event files in ``RUN/tb/`` (``tensorboard --logdir RUN/tb``, or several
  runs' folders at once); ``auto`` (the default) uses it when ``tensorboard`` is installed
  (the ``track`` extra) and skips it quietly otherwise.
* ``mlflow``: one MLflow run per msapr run, the settings as its parameters, in the tracking
  server or store of ``train.logger_options.mlflow_tracking_uri`` (else
  ``MLFLOW_TRACKING_URI``, else a local ``file:`` store in ``RUN/mlruns/``: ``mlflow ui
  --backend-store-uri RUN/mlruns``), experiment ``mlflow_experiment`` (else
  ``MLFLOW_EXPERIMENT_NAME``, else ``msapr``): :func:`mlflow_target`.
* ``wandb``: Weights & Biases, files in ``RUN/wandb/``, in the mode, project and entity of
  ``train.logger_options`` (else ``WANDB_MODE``, ``WANDB_PROJECT``, ``WANDB_ENTITY``); the
  mode is offline unless one says otherwise, so nothing is sent by default (``wandb sync``
  uploads an offline run later): :func:`wandb_init_kwargs`.

A setting given in ``train.logger_options`` wins over the environment variable, which wins
over the default; the run name is ``logger_options.run_name``, else the run folder's name.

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
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import REDACTED, redact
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


def _chosen(cfg: RunConfig, name: str, variable: str, default: str | None,
            env: Mapping[str, str]) -> str | None:
    """The tracker setting ``train.logger_options.<name>`` when given, else the environment
    ``variable`` when set and not empty, else ``default``. A setting saved redacted (a URL
    holding a password) must be given again: it is never sent."""
    given = getattr(cfg.train.logger_options, name)
    if given == REDACTED:
        raise MsaprError(f"train.logger_options.{name} is {REDACTED!r}: a saved run keeps no "
                         f"password, so give it again (msapr train's --set "
                         f"train.logger_options.{name}=...) or set {variable}")
    return given if given is not None else (env.get(variable) or default)


def mlflow_target(out: Path, cfg: RunConfig, env: Mapping[str, str] = os.environ
                  ) -> dict[str, str]:
    """The MLflow ``tracking_uri``, ``experiment`` and ``run_name`` of a run in ``out``
    (setting, else environment variable, else default: ``RUN/mlruns/``, ``msapr``, the
    folder's name)."""
    default_store = (out / "mlruns").resolve().as_uri()
    return {
        "tracking_uri": _chosen(cfg, "mlflow_tracking_uri", "MLFLOW_TRACKING_URI",
                                default_store, env),
        "experiment": _chosen(cfg, "mlflow_experiment", "MLFLOW_EXPERIMENT_NAME", "msapr", env),
        "run_name": cfg.train.logger_options.run_name or out.resolve().name,
    }


class MLflow:
    """One MLflow run in the store of :func:`mlflow_target`, continued by a resumed msapr run
    (its id in ``RUN/mlruns/msapr-run.json``; a resumed run keeps the same store)."""

    def __init__(self, out: Path, cfg: RunConfig, resume_step: int | None):
        from mlflow.tracking import MlflowClient

        target = mlflow_target(out, cfg)
        marker_dir = (out / "mlruns").resolve()
        marker_dir.mkdir(parents=True, exist_ok=True)
        if target["tracking_uri"] == marker_dir.as_uri():
            # MLflow 3 refuses a file: store unless asked for one; this default is msapr's.
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        self.client = MlflowClient(tracking_uri=target["tracking_uri"])
        marker = marker_dir / "msapr-run.json"
        if resume_step is not None and marker.exists():
            self.run_id = json.loads(marker.read_text())["run_id"]
            return
        name = target["experiment"]
        exp = self.client.get_experiment_by_name(name)
        exp_id = exp.experiment_id if exp is not None else self.client.create_experiment(name)
        run = self.client.create_run(exp_id, run_name=target["run_name"])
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


def wandb_init_kwargs(out: Path, cfg: RunConfig, run_id: str,
                      env: Mapping[str, str] = os.environ) -> dict[str, Any]:
    """The arguments of ``wandb.init`` for a run in ``out``: mode, project and entity from
    the setting, else ``WANDB_MODE``, ``WANDB_PROJECT``, ``WANDB_ENTITY``, else offline,
    ``msapr`` and the account's own entity (``None``); files in ``RUN/wandb/``."""
    return {
        "project": _chosen(cfg, "wandb_project", "WANDB_PROJECT", "msapr", env),
        "entity": _chosen(cfg, "wandb_entity", "WANDB_ENTITY", None, env),
        "mode": _chosen(cfg, "wandb_mode", "WANDB_MODE", "offline", env),
        "dir": str(out.resolve()), "id": run_id, "resume": "allow",
        "name": cfg.train.logger_options.run_name or out.resolve().name,
        "config": redact(to_dict(cfg)),
    }


class WandB:
    """A Weights & Biases run (:func:`wandb_init_kwargs`; offline unless set otherwise),
    continued by a resumed msapr run (its id in ``RUN/wandb/msapr-run.json``)."""

    def __init__(self, out: Path, cfg: RunConfig, resume_step: int | None):
        import wandb

        root = (out / "wandb").resolve()
        root.mkdir(parents=True, exist_ok=True)
        marker = root / "msapr-run.json"
        run_id = (json.loads(marker.read_text())["run_id"]
                  if resume_step is not None and marker.exists() else wandb.util.generate_id())
        self.run = wandb.init(**wandb_init_kwargs(out, cfg, run_id))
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
