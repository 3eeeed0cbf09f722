"""What a stream is asked for: a frozen :class:`StreamSpec` (which part of which split, in what
order, in batches of what size) and its :class:`StreamView` (how each image is cut).

```python
spec = StreamSpec(split="train", part="train", batch_size=8, seed=0, mode="infinite",
                  view=StreamView.from_augment(run_cfg.augment, train=True))
stream = SceneStream(packs, run_cfg.data, spec)
```

Both check their values when made (:class:`StreamError` naming the option), so a spec that
exists can be streamed, up to what only the packs can say (a crop larger than the images).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from msapr.config.errors import MsaprError
from msapr.config.run import AugmentConfig
from msapr.manifests.images import resized_size
from msapr.pipeline.crops import CROPS, stream_crop
from msapr.pipeline.decode import SKIP_HINT
from msapr.pipeline.selection import Selection

MODES = ("infinite", "epoch", "once")


class StreamError(MsaprError):
    """A stream that cannot be built or resumed as asked; the message says which option."""


@dataclass(frozen=True)
class StreamView:
    """How the stream's loader workers cut each image (:mod:`msapr.pipeline.crops`).

    ``image_size``: when set, every image is cropped to ``image_size x image_size`` (after
    ``resize_short``): at a random place in the shuffled modes, in the centre in ``once``
    mode (``crop`` overrides: ``"auto"``, ``"random"`` or ``"centre"``). Needed when the
    selected images do not all have one size. ``None``: images come at their stored size,
    which must then be the same for all selected samples, and the augmenter crops them on
    the device. ``crop_shift``: how far a random crop may lie from the centre, as a fraction
    of the room the image leaves either way (1: anywhere, 0: centred). ``crop_turn_fov`` >
    0: a random crop's ``orientation`` is that of the camera turned to look at the crop's
    centre, for each image's horizontal field of view (its manifest's ``hfov_deg`` where the
    pack records one, else this value, degrees); batches then carry each image's ``focal``.
    ``resize_short``: shrink each image's short side to this size first (0: as stored; never
    enlarges).
    """

    image_size: int | None = None
    crop: str = "auto"
    crop_shift: float = 1.0
    crop_turn_fov: float = 0.0
    resize_short: int = 0

    def __post_init__(self) -> None:
        if self.crop not in CROPS:
            raise StreamError(f"crop={self.crop!r} must be 'auto', 'random' or 'centre'")
        if not 0.0 <= self.crop_shift <= 1.0:
            raise StreamError(f"crop_shift={self.crop_shift!r} must be in [0, 1]")
        if not 0.0 <= self.crop_turn_fov < 180.0:
            raise StreamError(f"crop_turn_fov={self.crop_turn_fov!r} must be in [0, 180) "
                              "degrees")

    @classmethod
    def from_augment(cls, cfg: AugmentConfig, *, train: bool) -> StreamView:
        """The view of the augmentation recipe ``cfg``: its crop (``augment.crop``) cut in
        the loader's workers after ``augment.resize_short``, so packs whose images differ in
        size stream together. A training view (``train``) lies as ``augment.train_crop``
        says, within ``augment.crop_shift`` of the centre, and turns the label with
        ``augment.crop_turn_fov``; the test view (validation, evaluation) is the centre crop
        with the label as stored."""
        if not train:
            return cls(image_size=cfg.crop, crop="centre", resize_short=cfg.resize_short)
        return cls(image_size=cfg.crop, crop=stream_crop(cfg, train=True),
                   crop_shift=cfg.crop_shift, crop_turn_fov=cfg.crop_turn_fov,
                   resize_short=cfg.resize_short)

    @property
    def turns_labels(self) -> bool:
        """Whether a crop of this view turns its image's label (a random crop with a field
        of view)."""
        return self.crop_turn_fov > 0 and self.crop != "centre" and self.image_size is not None

    def for_mode(self, mode: str) -> StreamView:
        """This view with ``crop="auto"`` resolved: centred in ``once`` mode, else random."""
        if self.crop != "auto":
            return self
        return replace(self, crop="centre" if mode == "once" else "random")

    def delivered_hw(self, selection: Selection) -> tuple[int, int]:
        """The ``(H, W)`` of every image this view makes of ``selection``'s; a clear error
        now rather than a bad batch later."""
        delivered: dict[tuple[int, int], str] = {}
        for info in selection.scenes:
            if info.n == 0:
                continue
            for w, h in info.sizes:
                delivered.setdefault(resized_size(w, h, self.resize_short),
                                     f"{info.dataset}/{info.scene}")
        size = self.image_size
        if size is not None:
            (w, h), where = min(delivered.items(), key=lambda kv: min(kv[0]))
            if size > min(w, h) or size < 1:
                raise StreamError(
                    f"image_size={size} does not fit the selected images: the smallest is "
                    f"{w}x{h} (scene {where}" + (
                        f", after resize_short={self.resize_short}" if self.resize_short else "")
                    + "). Use a crop no larger than the images' short side, or re-pack with a "
                    "larger --resize-short")
            return size, size
        if len(delivered) > 1:
            shown = ", ".join(f"{w}x{h} ({where})" for (w, h), where in sorted(delivered.items()))
            raise StreamError(
                f"the selected images do not all have one size ({shown}); pass image_size "
                "(the crop, e.g. augment.crop) so that each image is cropped to a square in "
                "the loader")
        (w, h), = delivered
        return h, w


@dataclass(frozen=True)
class StreamSpec:
    """What a :class:`~msapr.pipeline.stream.SceneStream` streams.

    ``split``: ``"train"`` or ``"test"``; ``part``: ``"train"`` / ``"val"`` (the held-out
    part of the train split) / ``"all"`` (default: ``"train"`` for the train split, ``"all"``
    for test). ``mode``: ``"infinite"`` (endless, step-based training), ``"epoch"`` (a
    loader yields the rest of the current epoch) or ``"once"`` (every selected sample
    exactly once over all ranks, in a fixed order, no mixing or shuffling; the last batch
    may be smaller; for evaluation). ``batch_size``: samples per batch on each rank;
    ``seed``: the data order's seed (shard passes, mixing, shuffle, crops). ``view``: how
    each image is cut. ``selection``: the packs' samples as :func:`msapr.pipeline.selection.
    select` chose them for this split and part (None: the stream selects them), so a caller
    that selected already does not read the manifests again. ``hint``: what an error about
    a malformed sample tells the user to do (evaluation, which cannot skip, has its own).
    """

    split: str = "train"
    part: str | None = None
    mode: str = "infinite"
    batch_size: int = 8
    seed: int = 0
    view: StreamView = field(default_factory=StreamView)
    selection: Selection | None = field(default=None, repr=False)
    hint: str = SKIP_HINT

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise StreamError(f"mode={self.mode!r} is not one of {', '.join(MODES)}")
        if self.batch_size < 1:
            raise StreamError(f"batch_size={self.batch_size} must be at least 1")
        sel = self.selection
        if sel is not None and (sel.split, sel.part) != (self.split, self.resolved_part):
            raise StreamError(
                f"the given selection is of the {sel.part} part of the {sel.split} split, the "
                f"stream's of the {self.resolved_part} part of the {self.split} split")

    @property
    def resolved_part(self) -> str:
        """``part``, or its default for the split."""
        return self.part or ("train" if self.split == "train" else "all")

    def with_options(self, **options: Any) -> StreamSpec:
        """This spec with fields replaced by name, its view's fields among them (the keyword
        form of :class:`~msapr.pipeline.stream.SceneStream`)."""
        view_names = {f.name for f in fields(StreamView)}
        view = {k: options.pop(k) for k in list(options) if k in view_names}
        unknown = sorted(set(options) - {f.name for f in fields(StreamSpec)})
        if unknown:
            known = sorted(view_names | {f.name for f in fields(StreamSpec)})
            raise StreamError(f"unknown stream option(s) {', '.join(unknown)}; known: "
                              f"{', '.join(known)}")
        base = options.pop("view", self.view)
        return replace(self, view=replace(base, **view) if view else base, **options)
