"""The sample format of a pack, written once (DESIGN.md "Pack layout"): keys, members, labels.

A sample in a shard is two adjacent tar members with the same key:

* ``<key>.jpg`` / ``.png`` / ``.webp``: the stored image (:mod:`msapr.manifests.images`);
* ``<key>.json``: its label, UTF-8 JSON with exactly :data:`LABEL_FIELDS`.

Keys match ``[A-Za-z0-9_-]+`` (webdataset cuts a member name at its first dot) and are built
by :func:`sample_key`. `pack` writes samples with :func:`label` and :func:`label_bytes`; the
stream and `verify` read them back with :func:`check_members` and compare the label with
the manifest row (:func:`label_disagrees`, `verify`'s field checks), so a sample means the
same thing to every stage. The image member comes first, the label right after it; the
manifest records where the image's bytes lie (``offset``, ``size``). Nothing here is ever
unpickled.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

from msapr.manifests.images import IMAGE_FORMATS

KEY = re.compile(r"[A-Za-z0-9_-]+")
_KEY_BAD = re.compile(r"[^A-Za-z0-9_-]+")
IMAGE_EXTS = tuple(IMAGE_FORMATS)  # jpg, png, webp
LABEL_EXT = "json"
LABEL_FIELDS = ("dataset", "scene", "scene_id", "split", "seq", "position", "orientation",
                "width", "height", "source")


def sample_key(dataset: str, scene: str, seq: str, frame: str) -> str:
    """``<dataset>_<scene>_<seq>_<frame>`` with every run of characters outside
    ``[A-Za-z0-9_-]`` replaced by ``-``."""
    return "_".join(_KEY_BAD.sub("-", str(p)) for p in (dataset, scene, seq, frame))


def is_key(key: str) -> bool:
    return KEY.fullmatch(key) is not None


def label(*, dataset: str, scene: str, scene_id: int, split: str, seq: str,
          position: Sequence[float], orientation: Sequence[float], width: int, height: int,
          source: str) -> dict:
    """A sample's label (the JSON member and, with ``key``, ``shard`` and ``sha256``, its
    manifest row): position = camera centre (m, world), orientation = w, x, y, z of the
    camera-to-world rotation, width/height of the stored image."""
    return {"dataset": dataset, "scene": scene, "scene_id": scene_id, "split": split,
            "seq": seq, "position": [float(v) for v in position],
            "orientation": [float(v) for v in orientation], "width": width, "height": height,
            "source": source}


def label_bytes(lab: dict) -> bytes:
    """The JSON member's bytes (compact, fields in :data:`LABEL_FIELDS` order)."""
    return json.dumps(lab, separators=(",", ":")).encode()


def check_members(key: str, fields: dict[str, bytes]) -> str | None:
    """Why the members ``{extension: bytes}`` of sample ``key`` are not one image and one
    label under a valid key, or None."""
    if not is_key(key):
        return "the key has characters outside [A-Za-z0-9_-]"
    unexpected = sorted(set(fields) - set(IMAGE_EXTS) - {LABEL_EXT})
    if unexpected:
        return (f"member(s) {', '.join(f'{key}.{e}' for e in unexpected)} are not fields msapr "
                "writes (one .jpg/.png/.webp image and one .json label); they were not decoded")
    images = [e for e in fields if e in IMAGE_EXTS]
    if len(images) != 1:
        return f"expected one image member (.jpg, .png or .webp), found {len(images)}"
    if LABEL_EXT not in fields:
        return f"the label member {key}.json is missing"
    return None


def check_image_member(key: str, fields: dict[str, bytes]) -> str | None:
    """Why ``fields``, read image-only (the member at the manifest's offset, nothing after
    it), is not sample ``key``'s image, or None."""
    if len(fields) != 1 or next(iter(fields)) not in IMAGE_EXTS:
        return (f"the member at the manifest's offset is not {key}'s image "
                "(.jpg, .png or .webp)")
    return None


def image_ext(fields: dict[str, bytes]) -> str:
    """The extension of the image member of a checked sample."""
    for ext in fields:  # a loop, not next(generator): once per sample read
        if ext in IMAGE_EXTS:
            return ext
    raise ValueError(f"no image member among {sorted(fields)}")


def label_disagrees(data: bytes, identity: tuple[str, str], position: Sequence[float],
                    orientation: Sequence[float], width: int, height: int) -> str | None:
    """Why the label member ``data`` is not the JSON object msapr writes for a sample of
    scene ``identity`` whose manifest row holds this pose and stored size, or None.

    The label a reader uses is the manifest row's (validated with the whole manifest); this
    checks that the shard says the same, field by field, without re-deriving the pose."""
    try:
        lab = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        return f"the label is not UTF-8 JSON ({e})"
    if not isinstance(lab, dict):
        return "the label is not a JSON object"
    for name, n in (("position", 3), ("orientation", 4)):
        v = lab.get(name)
        if not isinstance(v, list) or len(v) != n:
            return f"label field {name!r} must be {n} finite numbers, got {v!r}"
    for name in ("dataset", "scene"):
        if not isinstance(lab.get(name), str):
            return f"label field {name!r} must be a string, got {lab.get(name)!r}"
    if (lab["dataset"], lab["scene"]) != tuple(identity):
        return (f"the label says scene {lab['dataset']}/{lab['scene']}, the shard belongs to "
                f"{identity[0]}/{identity[1]}")
    row = {"position": _floats(position), "orientation": _floats(orientation), "width": width,
           "height": height}
    for name, want in row.items():
        if lab.get(name) != want:
            return (f"the label's {name} {lab.get(name)!r} differs from the manifest's "
                    f"{want!r}: the shard and its manifest disagree")
    return None


def _floats(values: Sequence[float]) -> list[float]:
    tolist = getattr(values, "tolist", None)  # numpy rows: one call, not one per value
    return tolist() if tolist is not None else [float(v) for v in values]
