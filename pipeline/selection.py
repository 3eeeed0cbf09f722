"""What a stream reads: the scenes, shards and samples selected from one or more packs.

A scene's identity is ``(dataset, scene)`` in every pack. The model's scene index is the
position of that identity in the **sorted** list of the identities selected across all packs,
so two packs that each number their scenes from 0 combine correctly; a pack's own
``scene_id`` is never used for that. The same ``(dataset, scene)`` selected from two packs is
refused (which copy would be right?).

Parts of a split (``part``):

* ``"all"``: every sample of the split (the only part of ``test``);
* ``"val"``: ``DataConfig.val_fraction`` of each scene's ``train`` samples, held out for
  validation: the ``round(val_fraction * n)`` samples (at least one when the fraction is
  positive and the scene has two or more) whose keys hash lowest (64-bit BLAKE2b of the
  key). The choice depends on the keys alone, so it is the same on every machine and run,
  and adding frames to a scene moves only the frames near the cut;
* ``"train"``: the other ``train`` samples; never overlaps ``"val"``.

The held-out frames come from the training sequences (neighbouring video frames are in
``"train"``), so validation errors are optimistic compared with the test split; they are for
model selection and early stopping, not for reporting.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq
from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig
from msapr.geometry.pose import POSE_CONVENTION
from msapr.manifests.io import SCENES_FILE, read_manifests, read_scenes
from msapr.manifests.schema import SPLITS
from msapr.pipeline.decode import Expected

PARTS = ("train", "val", "all")
HASH_END = 1 << 64  # one past the largest key hash

Scene = tuple[str, str]


class SelectionError(MsaprError):
    """A pack or a selection that cannot be streamed; the message names the file or option."""


def key_hash(key: str) -> int:
    """The 64-bit hash of a sample key that decides the validation part (stable everywhere)."""
    return int.from_bytes(hashlib.blake2b(key.encode(), digest_size=8).digest(), "little")


@dataclass(frozen=True)
class Shard:
    """One tar file of one scene. ``n``: samples of the selected part in it (in tar order the
    reader keeps those for which :meth:`Selection.keeps` is true); ``n_all``: every sample
    the manifest lists for it."""

    path: str
    scene: int  # model scene index
    n: int
    n_all: int


@dataclass(frozen=True)
class SceneInfo:
    dataset: str
    scene: str
    pack: str
    n: int  # selected samples
    shards: tuple[int, ...]  # indices into Selection.shards with n > 0, sorted by path
    # Keys hashing below this are the validation part (0: none held out).
    val_below: int
    sizes: tuple[tuple[int, int], ...]  # distinct stored (width, height) of selected samples


@dataclass(frozen=True)
class Selection:
    """The selected scenes (model index order) and their shards; plain data, picklable."""

    split: str
    part: str
    scenes: tuple[SceneInfo, ...]
    shards: tuple[Shard, ...]
    # key -> its manifest row's image sha256 and pose, for data.verify (None: not read).
    expected: dict[str, Expected] | None = None

    @property
    def identities(self) -> list[Scene]:
        return [(s.dataset, s.scene) for s in self.scenes]

    @property
    def num_samples(self) -> int:
        return sum(s.n for s in self.scenes)

    @property
    def sizes(self) -> set[tuple[int, int]]:
        return {wh for s in self.scenes for wh in s.sizes}

    def keeps(self, scene: int, key: str) -> bool:
        """Whether sample ``key`` of scene index ``scene`` belongs to the selected part."""
        if self.part == "all":
            return True
        held_out = key_hash(key) < self.scenes[scene].val_below
        return held_out if self.part == "val" else not held_out


def _check_convention(path: Path) -> None:
    meta = pq.read_schema(path).metadata or {}
    got = meta.get(b"msapr.pose_convention")
    if got is not None and got.decode() != POSE_CONVENTION:
        raise SelectionError(
            f"{path} was written with another pose convention ({got.decode()!r}); msapr uses "
            f"{POSE_CONVENTION!r}. Re-pack the dataset with this version of msapr."
        )


def _val_threshold(keys: list[str], fraction: float) -> int:
    """Hash threshold below which keys are held out (see the module docstring)."""
    n = len(keys)
    n_val = round(fraction * n)
    if fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    if n_val <= 0:
        return 0
    return sorted(key_hash(k) for k in keys)[n_val]


def _matches(wanted: Sequence[str], dataset: str, scene: str) -> set[str]:
    """The entries of ``data.scenes`` that name this scene ("dataset/scene" or "scene")."""
    return {w for w in wanted if w in (f"{dataset}/{scene}", scene)}


def select(packs: Sequence[Path], cfg: DataConfig, split: str = "train",
           part: str | None = None, *, digests: bool = False) -> Selection:
    """Read the packs' registries and manifests and select what ``cfg`` asks for.

    The scene index comes from the packs' registries (``scenes.parquet``) filtered by
    ``data.datasets`` and ``data.scenes``, not from the split or part, so the train, val and
    test streams of the same packs and config index scenes alike; a scene without samples in
    the selected split and part keeps its index and is never drawn. ``part`` defaults to
    ``"train"`` for the train split and ``"all"`` for test. Raises :class:`SelectionError`
    for a missing or unreadable pack file, an unknown dataset or scene in ``cfg``, a scene
    present in two packs, a missing shard or an empty selection. ``digests``: also keep
    every selected row's sha256 and pose (:attr:`Selection.expected`, for ``data.verify``).
    """
    if split not in SPLITS:
        raise SelectionError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    part = part or ("train" if split == "train" else "all")
    if part not in PARTS:
        raise SelectionError(f"part {part!r} is not one of {', '.join(PARTS)}")
    if split != "train" and part != "all":
        raise SelectionError(f"part {part!r} exists only in the train split; use part='all'")
    if not packs:
        raise SelectionError("no pack given: pass at least one --data DIR made by `msapr pack`")

    owner: dict[Scene, Path] = {}
    seen_datasets: set[str] = set()
    seen_scenes: set[str] = set()
    for pack in map(Path, packs):
        registry = read_scenes(pack)  # a clear error for a folder that is not a pack
        _check_convention(pack / SCENES_FILE)
        for d, s in zip(registry.column("dataset").to_pylist(),
                        registry.column("scene").to_pylist(), strict=True):
            seen_datasets.add(d)
            seen_scenes.update((s, f"{d}/{s}"))
            if cfg.datasets and d not in cfg.datasets:
                continue
            if cfg.scenes and not _matches(cfg.scenes, d, s):
                continue
            if (d, s) in owner:
                raise SelectionError(
                    f"scene {d}/{s} is in two packs, {owner[(d, s)]} and {pack}; a scene is "
                    f"identified by (dataset, scene), so select it from one of them "
                    f"(data.scenes) or give each pack once"
                )
            owner[(d, s)] = pack
    for option, wanted, known in (("data.datasets", cfg.datasets, seen_datasets),
                                  ("data.scenes", cfg.scenes, seen_scenes)):
        unknown = [w for w in wanted if w not in known]
        if unknown:
            raise SelectionError(
                f"{option}: {', '.join(map(repr, unknown))} is in none of the packs "
                f"({', '.join(map(str, packs))}); known: {', '.join(sorted(known)) or 'none'}"
            )
    identities = sorted(owner)
    if not identities:
        raise SelectionError(f"no scenes selected from {', '.join(map(str, packs))}")

    found: dict[Scene, dict] = {ident: {"keys": {}, "sizes": set()} for ident in identities}
    expected: dict[str, Expected] | None = {} if digests else None
    for pack in dict.fromkeys(owner.values()):
        for dataset in sorted({d for (d, _), p in owner.items() if p == pack}):
            _collect(pack, dataset, split, owner, found, expected)

    scenes: list[SceneInfo] = []
    shards: list[Shard] = []
    for index, ident in enumerate(identities):
        pack = owner[ident]
        keys_by_shard: dict[str, list[str]] = found[ident]["keys"]
        below = 0
        if split == "train" and part != "all":
            below = _val_threshold([k for ks in keys_by_shard.values() for k in ks],
                                   cfg.val_fraction)
        members: list[int] = []
        for rel in sorted(keys_by_shard):
            keys = keys_by_shard[rel]
            path = pack / rel
            if not path.is_file():
                raise SelectionError(
                    f"{path} is listed in {pack / 'manifests'} but does not exist; "
                    f"check the pack with `msapr verify {pack}`"
                )
            if part == "all":
                n = len(keys)
            else:
                n_val = sum(key_hash(k) < below for k in keys)
                n = n_val if part == "val" else len(keys) - n_val
            if n:  # a shard without samples of the part is never opened
                members.append(len(shards))
                shards.append(Shard(path=str(path), scene=index, n=n, n_all=len(keys)))
        scenes.append(SceneInfo(dataset=ident[0], scene=ident[1], pack=str(pack),
                                n=sum(shards[i].n for i in members), shards=tuple(members),
                                val_below=below, sizes=tuple(sorted(found[ident]["sizes"]))))
    selection = Selection(split=split, part=part, scenes=tuple(scenes), shards=tuple(shards),
                          expected=expected)
    if selection.num_samples == 0:
        raise SelectionError(
            f"nothing to stream: the {part} part of the {split} split of "
            f"{', '.join(map(str, packs))} is empty for data.datasets={cfg.datasets} "
            f"data.scenes={cfg.scenes}"
            + (" (data.val_fraction is 0)" if part == "val" and cfg.val_fraction == 0 else "")
        )
    return selection


def _collect(pack: Path, dataset: str, split: str, owner: dict[Scene, Path],
             found: dict[Scene, dict], expected: dict[str, Expected] | None = None) -> None:
    """Add the keys (grouped by shard) and image sizes of one manifest's selected scenes
    (and, into ``expected``, each row's sha256 and pose)."""
    table = read_manifests(pack, [dataset], [split])
    names = ["key", "shard", "dataset", "scene", "width", "height"]
    if expected is not None:
        names += ["sha256", "position", "orientation"]
    cols = {c: table.column(c).to_pylist() for c in names}
    for i, (key, rel, d, s, w, h) in enumerate(zip(
            cols["key"], cols["shard"], cols["dataset"], cols["scene"], cols["width"],
            cols["height"], strict=True)):
        if owner.get((d, s)) != pack:
            continue  # a scene that was not selected
        info = found[(d, s)]
        info["keys"].setdefault(rel, []).append(key)
        info["sizes"].add((w, h))
        if expected is not None:
            expected[key] = Expected(cols["sha256"][i], tuple(cols["position"][i]),
                                     tuple(cols["orientation"][i]))
