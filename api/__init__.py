"""msapr: multi-scene absolute camera pose regression (MS-Transformer) with a streaming
webdataset pipeline.

The public entry points, importable from ``msapr`` (docs/api.md has a training loop in plain
PyTorch on them)::

    import msapr
    msapr.pack("pack", ["data/indoor"])                    # native datasets -> a pack
    stream = msapr.SceneStream(["pack"], cfg.data, batch_size=8, image_size=96)
    model = msapr.build_model(cfg.model, num_scenes=len(stream.scenes))
    criterion = msapr.PoseLoss(cfg.loss)
    msapr.train_run(cfg, ["pack"], "runs/x")                # the whole trainer
    msapr.evaluate_checkpoint("runs/x/last.pt", ["pack"], "reports/x")
    model, cfg, scenes = msapr.load_model("runs/x/last.pt")

``train_run`` and ``evaluate_checkpoint`` are :func:`msapr.train.loop.train` and
:func:`msapr.evaluate.runner.evaluate` (``msapr.train`` and ``msapr.evaluate`` are the
packages that hold them). Each name is imported when first used, so ``import msapr`` stays
light (no torch until a name that needs it is touched).
"""

from __future__ import annotations

import importlib
from typing import Any

from msapr.config.version import MSAPR_VERSION

__version__ = MSAPR_VERSION

# name -> (module, attribute): the public API, each loaded on first use.
_API: dict[str, tuple[str, str]] = {
    # settings
    "RunConfig": ("msapr.config.run", "RunConfig"),
    "preset": ("msapr.config.run", "preset"),
    "resolve": ("msapr.config.run", "resolve"),
    "load_file": ("msapr.config.structured", "load_file"),
    "MsaprError": ("msapr.config.errors", "MsaprError"),
    # data
    "write_dataset": ("msapr.synth", "write_dataset"),
    "pack": ("msapr.pipeline.pack", "pack"),
    "PackOptions": ("msapr.pipeline.pack", "PackOptions"),
    "SourceOptions": ("msapr.pipeline.sources.options", "SourceOptions"),
    "SceneStream": ("msapr.pipeline.stream", "SceneStream"),
    "Augmenter": ("msapr.pipeline.augment", "Augmenter"),
    # model and loss
    "build_model": ("msapr.model", "build_model"),
    "PoseLoss": ("msapr.model", "PoseLoss"),
    "load_model": ("msapr.model.checkpoint", "load_model"),
    "read_checkpoint": ("msapr.model.checkpoint", "read_checkpoint"),
    # training, evaluation, use
    "train_run": ("msapr.train.loop", "train"),
    "read_metrics": ("msapr.train.metrics_jsonl", "read_metrics"),
    "evaluate_checkpoint": ("msapr.evaluate.runner", "evaluate"),
    "EvalOptions": ("msapr.evaluate.runner", "EvalOptions"),
    "predict": ("msapr.evaluate.predict", "predict"),
    "plot_runs": ("msapr.evaluate.curves", "plot_runs"),
}

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'msapr' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later uses skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
