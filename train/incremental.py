"""Scenes that a model knows versus scenes that the data brings, matched by ``(dataset, scene)``.

A model's scene index is the position in its checkpoint's scene list; a stream's is the
position in its sorted selection. The two agree for a run trained from scratch, and differ
after ``--init-from``: there the model keeps every old scene at its old index (its query rows
untouched) and appends the data's new scenes at the end, so nothing old is renumbered. Batches
are translated with :func:`scene_lut` before they reach the model.

The decoders' self-attention mixes all scene queries (docs/reference.md "The paper"); the new
queries are added as a new generation that the old ones do not attend to
(:meth:`MSTransformer.add_scenes`), so right after growing, every old scene's embeddings are
exactly what they were. What a fine-tune on old and new scenes together then changes is the
shared weights, and the scene classifier's softmax now also has the new scenes.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from msapr.config.errors import MsaprError

Scene = tuple[str, str]


def names(scenes: Sequence[Scene]) -> str:
    return ", ".join(f"{d}/{s}" for d, s in scenes)


def merged_scenes(old: Sequence[Scene], data: Sequence[Scene]) -> list[Scene]:
    """The model's scene list after adding the data's scenes: old order, then new (sorted)."""
    known = set(old)
    return [*old, *sorted(s for s in set(data) if s not in known)]


def scene_lut(model_scenes: Sequence[Scene], stream_scenes: Sequence[Scene]) -> torch.Tensor:
    """``lut[stream_index] = model_index``, a LongTensor of ``len(stream_scenes)``.

    Every scene of the stream must be one the model knows.
    """
    index = {s: i for i, s in enumerate(model_scenes)}
    unknown = [s for s in stream_scenes if s not in index]
    if unknown:
        raise MsaprError(
            f"the data has scenes the model does not know: {names(unknown)}; the model knows "
            f"{names(model_scenes)}. Add scenes with --init-from CKPT (a new run), not --resume"
        )
    return torch.tensor([index[s] for s in stream_scenes], dtype=torch.long)


def add_scenes(model: torch.nn.Module, old: Sequence[Scene], data: Sequence[Scene]
               ) -> list[Scene]:
    """Grow ``model`` (trained on ``old``) with query rows for the data's new scenes.

    Returns the model's new scene list (:func:`merged_scenes`). Every existing weight and the
    old scenes' queries are kept as they are.
    """
    scenes = merged_scenes(old, data)
    extra = len(scenes) - len(old)
    if extra:
        model.add_scenes(extra)
    return scenes
