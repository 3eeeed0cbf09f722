"""Where a run starts: a new run, ``--resume`` (``RUN/last.pt`` exactly), ``--resume auto``
(resume when ``RUN/last.pt`` exists, else start) or ``--init-from`` (a new run from another
checkpoint's weights), resolved once, reading each checkpoint once (:func:`resolve_start`).

The rules: ``--resume`` and ``--init-from`` exclude each other, except that a requeued
``--resume auto`` run which began from ``--init-from`` resumes its own ``last.pt``; a resumed
run may change only :data:`RESUMABLE_CHANGES`; the architecture comes with the weights (a run
from ``--init-from`` takes the source's ``model`` settings, and so does its requeued resume),
except :data:`ADDABLE_MODEL_SETTINGS`, the scene shortlist, which the run's settings decide
(its classifier starts fresh when the source has none); a new run refuses a folder that
already holds one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from msapr.config.errors import MsaprError
from msapr.config.run import RunConfig, run_config_from_dict
from msapr.config.structured import to_dict
from msapr.model.checkpoint import check_weights, read_checkpoint, read_resumable

# Settings a resumed run may change: they decide when things happen or how data is read,
# not what a step computes. Anything else would make the resumed run a different run.
RESUMABLE_CHANGES = {
    "train.steps", "train.epochs", "train.log_every", "train.val_every",
    "train.checkpoint_every", "train.keep_checkpoints", "train.threads", "train.loggers",
    "data.cache_dir", "data.cache_max_gb", "data.io_retries", "data.storage_options",
    "data.verify", "data.region_decode", "train.fit_temperature", "train.temperature_min",
    *(f"train.logger_options.{k}" for k in (
        "run_name", "mlflow_tracking_uri", "mlflow_experiment", "wandb_project", "wandb_entity",
        "wandb_mode")),
}

# Model settings a run from --init-from may set other than its source's: the shortlist's
# classifier is new when added (msapr.model.checkpoint.load_weights), and the rest of the
# weights fit either way.
ADDABLE_MODEL_SETTINGS = ("scene_shortlist", "shortlist_trains_backbone")

# The settings of a run from its base: the resumed run's saved settings (``--resume``), the
# source's (``--init-from``) or None (a new run); None back: the saved settings unchanged.
Settings = Callable[[RunConfig | None], RunConfig | None]


@dataclasses.dataclass(frozen=True)
class Start:
    """A resolved start. ``cfg``: the run's settings; ``saved``: ``RUN/last.pt`` when the run
    resumes (checked for it); ``init_from`` and ``source``: the checkpoint a new run takes
    its weights from (its weights checked) and its path."""

    cfg: RunConfig
    saved: dict[str, Any] | None = None
    init_from: Path | None = None
    source: dict[str, Any] | None = None

    @property
    def weights(self) -> dict[str, Any] | None:
        """The checkpoint the model's weights come from (``saved`` or ``source``)."""
        return self.saved if self.saved is not None else self.source


def resolve_start(out: Path, settings: Settings, *, resume: bool | str = False,
                  init_from: Path | None = None) -> Start:
    """The start of a run in ``out``; ``resume``: False, True or ``"auto"``. ``settings``
    maps the base settings (see :data:`Settings`) to the run's."""
    last = Path(out) / "last.pt"
    auto = resume == "auto"
    resume = last.exists() if auto else bool(resume)
    if resume and init_from is not None and not auto:
        raise MsaprError("--resume continues a run, --init-from starts a new one: pass one")
    saved = read_resumable(last) if resume else None
    source = read_checkpoint(init_from) if init_from is not None else None
    source_cfg = run_config_from_dict(source["config"]) if source is not None else None
    if saved is not None:
        saved_cfg = run_config_from_dict(saved["config"])
        cfg = settings(source_cfg if auto and source is not None else
                       None if auto else saved_cfg)
        if source_cfg is not None and cfg is not None:  # the architecture it took from the source
            cfg = _architecture_of(source_cfg, cfg)
        return Start(check_resume_config(saved_cfg, cfg), saved=saved)
    if last.exists():
        raise MsaprError(f"{out} already holds a run ({last}); pass --resume to continue it "
                         "or choose another --out")
    cfg = settings(source_cfg)
    if cfg is None:
        raise MsaprError("train() needs a RunConfig unless it resumes")
    if source is not None:
        check_weights(source, init_from)
        cfg = _architecture_of(source_cfg, cfg)
    return Start(cfg, init_from=None if source is None else Path(init_from), source=source)


def _architecture_of(source: RunConfig, cfg: RunConfig) -> RunConfig:
    """``cfg`` with the source's model settings, but for :data:`ADDABLE_MODEL_SETTINGS`."""
    model = dataclasses.replace(source.model, **{k: getattr(cfg.model, k)
                                                 for k in ADDABLE_MODEL_SETTINGS})
    return cfg if model == cfg.model else dataclasses.replace(cfg, model=model)


def check_resume_config(saved: RunConfig, given: RunConfig | None) -> RunConfig:
    """``given`` (``None``: ``saved``), refused naming each setting that differs from the
    saved run's and is not in :data:`RESUMABLE_CHANGES`."""
    if given is None:
        return saved
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(given))

    def known(key: str) -> bool:  # a table's keys ("data.storage_options.X") go with it
        return key in RESUMABLE_CHANGES or key.startswith("data.storage_options.")

    def resumable(key: str) -> bool:  # "train.steps", or a stage's: "stages.<name>.train.steps"
        return known(key) or (key.startswith("stages.") and known(key.split(".", 2)[-1]))

    changed = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k) and not resumable(k))
    if changed:
        shown = "; ".join(f"{k}: saved {a.get(k)!r}, given {b.get(k)!r}" for k in changed[:5])
        raise MsaprError(
            f"--resume cannot change {', '.join(changed)} ({shown}). A resumed run keeps its "
            f"settings except {', '.join(sorted(RESUMABLE_CHANGES))}; to train with other "
            "settings from these weights start a new run with --init-from RUN/last.pt"
        )
    return given


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a config dict; stages as ``stages.<name>.<section>.<key>`` (their
    order as ``stages.order``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if key == "stages":
            out["stages.order"] = [st["name"] for st in v]
            for st in v:
                out.update(_flatten(st["overrides"], f"stages.{st['name']}."))
        elif isinstance(v, dict) and v and all(isinstance(x, str) for x in v) and key != (
                "data.weights"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out
