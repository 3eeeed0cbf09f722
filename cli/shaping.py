"""The options that shape a run's settings (``--steps``, ``--batch-size``, ``--seed``, ...):
one definition each, and their mapping onto settings keys, shared by ``msapr train`` and
``msapr config`` so that both resolve the same settings from the same command line."""

from __future__ import annotations

from typing import Any

import typer
from msapr.cli.choices import DEVICE_HELP, complete_device, plain
from msapr.config.errors import MsaprError
from msapr.config.structured import ConfigError, merge, parse_overrides, to_dict

# option name (the command function's parameter) -> (settings key, typer.Option arguments)
OPTIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "steps": ("train.steps", {"help": "Optimiser steps (train.steps; of every stage)."}),
    "epochs": ("train.epochs", {"help": "Passes over the training data instead of --steps, "
                                "at the global batch size (train.epochs; of every stage)."}),
    "batch_size": ("train.batch_size", {"help": "Images per step PER RANK "
                                        "(train.batch_size); the global batch is this times "
                                        "the number of processes."}),
    "seed": ("train.seed", {"help": "Seed of weights, data order and augmentation."}),
    "checkpoint_every": ("train.checkpoint_every", {
        "help": "Write RUN/last.pt and a periodic checkpoint every N steps "
        "(train.checkpoint_every)."}),
    "device": ("train.device", {"help": DEVICE_HELP, "autocompletion": complete_device}),
    "threads": ("train.threads", {"min": 0, "help": "CPU compute threads (train.threads; "
                                  "default: the usable CPUs less one per 4 loader workers)."}),
    "logger": ("train.loggers", {"decls": ["--logger"], "help": "Also log to: tensorboard, "
                                 "mlflow, wandb (repeatable; train.loggers, default auto: "
                                 "TensorBoard when installed; metrics.jsonl always)."}),
    "dataset": ("data.datasets", {"decls": ["--dataset"], "help": "Train only on this "
                                  "dataset (repeatable; default: every dataset in the "
                                  "packs)."}),
    "scene": ("data.scenes", {"decls": ["--scene"], "help": "Train only on this scene, "
                              "DATASET/SCENE or SCENE (repeatable; default: all)."}),
    "mixing": ("data.mixing", {"help": "How scenes share the batches: natural (by size), "
                               "uniform, temperature or weights (data.mixing)."}),
}
_REPEATED = {"logger", "dataset", "scene"}


def option(name: str) -> Any:
    """The ``typer.Option`` of shaping option ``name`` (a key of :data:`OPTIONS`)."""
    kwargs = dict(OPTIONS[name][1])
    decls = kwargs.pop("decls", [])
    return typer.Option([] if name in _REPEATED else None, *decls, **kwargs)


def shaping_overrides(set_: list[str], **values: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """``--set`` items and the shaping options' values (by :data:`OPTIONS` name) as the nested
    overrides (the options win over ``--set``) and the run length (``--steps``/``--epochs``,
    which :func:`with_length` sets in every stage; empty when neither was given)."""
    steps, epochs = values.get("steps"), values.get("epochs")
    if steps is not None and epochs is not None:
        raise MsaprError("--steps and --epochs both given: pass one")
    if steps is not None and epochs is None:
        values = {**values, "epochs": 0.0}  # --steps replaces the recipe's epochs
    out = parse_overrides(set_)
    for name, value in values.items():
        if value is None or value == []:
            continue
        value = plain(value)
        dotted = OPTIONS[name][0]
        section, key = dotted.split(".")
        if not isinstance(out.setdefault(section, {}), dict):
            raise ConfigError(f"--set {section}={out[section]!r}: {section} is a table of "
                              f"settings, not one value; set a key of it, e.g. --set "
                              f"{dotted}=... (`msapr config --preset tiny` lists them)")
        out[section][key] = value
    train_set = out.get("train")
    length = {k: train_set.pop(k) for k in ("steps", "epochs")
              if isinstance(train_set, dict) and k in train_set
              and (steps is not None or epochs is not None)}
    return out, length


def with_length(cfg, length: dict[str, Any]):
    """``--steps``/``--epochs`` are how long every stage trains: set them in the run's
    settings and in each stage's overrides."""
    if not length:
        return cfg
    cfg = merge(cfg, {"train": length})
    if not cfg.stages:
        return cfg
    stages = []
    for st in to_dict(cfg)["stages"]:
        train = {**st["overrides"].get("train", {}), **length}
        stages.append({**st, "overrides": {**st["overrides"], "train": train}})
    return merge(cfg, {"stages": stages})
