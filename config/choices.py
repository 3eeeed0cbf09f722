"""Every enumerated setting, defined once: the settings' dataclasses and the libraries type
their arguments with these aliases, the CLI builds its options' choices from them
(:mod:`msapr.cli.choices`, so shell completion offers the values), and :func:`check` is the
one check of a value against them, so a config file, ``--set`` and a command-line option
accept the same strings and refuse others with the same message."""

from __future__ import annotations

from typing import Any, Literal, get_args

from msapr.config.errors import MsaprError

# The model (ModelConfig).
Backbone = Literal["efficientnet-b0", "efficientnet-lite0"]
Activation = Literal["gelu", "relu"]
PositionFrame = Literal["world", "scene"]  # model.position_frame
# Augmentation (AugmentConfig): where the training crop lies; which colour-jitter formulas.
Crop = Literal["random", "centre"]
ColorJitter = Literal["torchvision", "jiggle"]
# The stream (DataConfig) and the readers: how scenes share batches; what a bad sample does;
# when samples are checked against their manifest rows.
Mixing = Literal["natural", "uniform", "temperature", "weights"]
OnError = Literal["fail", "skip"]
Verify = Literal["first-epoch", "always", "never"]
ValBy = Literal["frame", "sequence"]
# Training (TrainConfig).
Amp = Literal["none", "bf16", "fp16"]
Logger = Literal["auto", "jsonl", "tensorboard", "mlflow", "wandb"]
WandbMode = Literal["offline", "online", "disabled"]  # train.logger_options.wandb_mode
# Pose files (pipeline.sources.options, synth --trajectory, import-reference): the rotation's
# frame, what the translation columns hold, the order of the quaternion's columns.
Convention = Literal["c2w", "w2c"]
Position = Literal["centre", "translation"]
QuatOrder = Literal["wxyz", "xyzw"]
# Packs, renders, splits.
ImageFormat = Literal["jpg", "png", "webp"]
Layout = Literal["7scenes", "cambridge", "capture"]
Split = Literal["train", "test"]
# Inference commands: the weights' precision; exported files; printed settings.
Precision = Literal["fp32", "bf16"]
ExportFormat = Literal["onnx", "pt2"]
SettingsFormat = Literal["json", "yaml"]


def values(choice: Any) -> tuple[str, ...]:
    """The strings ``choice`` (one of the aliases above) allows, in their order."""
    return get_args(choice)


def check(choice: Any, value: Any, option: str, error: type[MsaprError] = MsaprError) -> str:
    """``value`` if ``choice`` allows it, else ``error`` naming ``option`` and the values."""
    allowed = values(choice)
    if value not in allowed:
        listed = ", ".join(allowed[:-1]) + " or " + allowed[-1]
        raise error(f"{option} {value!r}: choose {listed}")
    return value
