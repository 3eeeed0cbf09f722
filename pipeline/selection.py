"""What a stream reads: the scenes, shards and samples selected from one or more packs.

A scene's identity is ``(dataset, scene)`` in every pack. The model's scene index is the
position of that identity in the **sorted** list of the identities selected across all packs,
so two packs that each number their scenes from 0 combine correctly; a pack's own
``scene_id`` is never used for that. The same ``(dataset, scene)`` selected from two packs is
refused (which copy would be right?).

Parts of a split (``part``):

* ``"all"``: every sample of the split (the only part of ``test``);
* ``"val"``: ``DataConfig.val_fraction`` of each scene's ``train`` samples, held out for
  validation. With ``val_by="frame"`` (the default), the ``round(val_fraction * n)``
  samples (at least one when the fraction is positive and the scene has two or more) whose
  keys hash lowest (64-bit BLAKE2b of the key). With ``val_by="sequence"``, whole training
  sequences: in the order of their names' hashes, each that still fits within
  ``round(val_fraction * n)`` samples (the smallest sequence when none fits; never all of
  them); a scene with a single training sequence falls back to frames. Either choice
  depends on the keys and sequence names alone, so it is the same on every machine and run;
* ``"train"``: the other ``train`` samples; never overlaps ``"val"``.

Frames held out one by one come from the training sequences (neighbouring video frames are
in ``"train"``), so their errors are optimistic compared with the test split and a model is
often right on all of them; held-out sequences are views no training frame neighbours, at
the price of their frames. Either is for model selection, early stopping and the scene
temperature, not for reporting.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig
from msapr.geometry.checks import stored_pose_fault, stored_pose_faults
from msapr.geometry.pose import POSE_CONVENTION
from msapr.manifests.confine import pack_member
from msapr.manifests.io import (
    SCENES_FILE,
    column_array,
    manifest_rel,
    read_optional,
    read_scenes,
    shard_index,
)
from msapr.manifests.schema import MANIFEST_SCHEMA, SPLITS, is_field_of_view
from msapr.storage.remote import RemotePath, location

PARTS = ("train", "val", "all")
HASH_END = 1 << 64  # one past the largest key hash

Scene = tuple[str, str]


class SelectionError(MsaprError):
    """A pack or a selection that cannot be streamed; the message names the file or option."""


def key_hash(key: str) -> int:
    """The 64-bit hash of a sample key that decides the validation part (stable everywhere)."""
    return int.from_bytes(hashlib.blake2b(key.encode(), digest_size=8).digest(), "little")


@dataclass(frozen=True, eq=False)
class SampleIndex:
    """The selected samples of one shard in tar order, from its manifest rows: where each
    image's bytes lie (``offset``, ``size``) and its label. Readers fetch a sample directly
    at its offset and take the label from here."""

    keys: tuple[str, ...]
    offset: np.ndarray  # (n,) int64
    size: np.ndarray  # (n,) int64
    position: np.ndarray  # (n, 3) float64, camera centre, world
    orientation: np.ndarray  # (n, 4) float64, w, x, y, z camera-to-world
    width: np.ndarray  # (n,) stored image size
    height: np.ndarray
    sha256: tuple[str, ...]  # of the image bytes
    hfov: np.ndarray  # (n,) float64 horizontal field of view (degrees), NaN where unknown


@dataclass(frozen=True, eq=False)
class Shard:
    """One tar file of one scene. ``n``: samples of the selected part in it (``samples``,
    in tar order); ``n_all``: every sample the manifest lists for it. ``path``: the file or
    URL as messages show it; ``rel``: its path inside the pack; ``loc``: where to read it;
    ``sha256``/``bytes``: the whole file's, from the manifest's shard index (None for a
    pack without one)."""

    path: str
    scene: int  # model scene index
    n: int
    n_all: int
    rel: str = ""
    loc: Path | RemotePath | None = None
    sha256: str | None = None
    bytes: int | None = None
    samples: SampleIndex | None = None


@dataclass(frozen=True)
class SceneInfo:
    dataset: str
    scene: str
    pack: str
    n: int  # selected samples
    shards: tuple[int, ...]  # indices into Selection.shards with n > 0, sorted by path
    # Keys hashing below this are the validation part (0: none held out by frame).
    val_below: int
    sizes: tuple[tuple[int, int], ...]  # distinct stored (width, height) of selected samples
    val_sequences: tuple[str, ...] = ()  # sequences held out whole (data.val_by="sequence")


@dataclass(frozen=True)
class Selection:
    """The selected scenes (model index order) and their shards; plain data, picklable."""

    split: str
    part: str
    scenes: tuple[SceneInfo, ...]
    shards: tuple[Shard, ...]

    @property
    def identities(self) -> list[Scene]:
        return [(s.dataset, s.scene) for s in self.scenes]

    @property
    def num_samples(self) -> int:
        return sum(s.n for s in self.scenes)

    @property
    def sizes(self) -> set[tuple[int, int]]:
        return {wh for s in self.scenes for wh in s.sizes}

    def positions(self, scene: int) -> np.ndarray:
        """The camera centres ``(n, 3)`` of scene index ``scene``'s selected samples."""
        parts = [self.shards[k].samples.position for k in self.scenes[scene].shards]
        return np.concatenate(parts) if parts else np.zeros((0, 3))


def _check_convention(table: pa.Table, path: object) -> None:
    meta = table.schema.metadata or {}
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


def _val_sequences(ident: Scene, counts: dict[str, int], fraction: float) -> tuple[str, ...]:
    """The sequences of scene ``ident`` held out whole (see the module docstring);
    ``counts``: its training samples per sequence. Empty when fewer than two sequences or
    no fraction. The hash includes the scene, so scenes whose sequences share names do not
    all hold out the same-named one."""
    if fraction <= 0 or len(counts) < 2:
        return ()
    room = max(1, round(fraction * sum(counts.values())))
    order = sorted(counts, key=lambda q: (key_hash(f"{ident[0]}/{ident[1]}/{q}"), q))
    held: list[str] = []
    for seq in order:
        if counts[seq] <= room and len(held) < len(order) - 1:  # one stays for training
            held.append(seq)
            room -= counts[seq]
    if not held:  # every sequence is larger than the fraction: the smallest one
        held = [min(order, key=counts.__getitem__)]
    return tuple(sorted(held))


def _matches(wanted: Sequence[str], dataset: str, scene: str) -> set[str]:
    """The entries of ``data.scenes`` that name this scene ("dataset/scene" or "scene")."""
    return {w for w in wanted if w in (f"{dataset}/{scene}", scene)}


def select(packs: Sequence[Path | RemotePath | str], cfg: DataConfig, split: str = "train",
           part: str | None = None) -> Selection:
    """Read the packs' registries and manifests and select what ``cfg`` asks for.

    The scene index comes from the packs' registries (``scenes.parquet``) filtered by
    ``data.datasets`` and ``data.scenes``, not from the split or part, so the train, val and
    test streams of the same packs and config index scenes alike; a scene without samples in
    the selected split and part keeps its index and is never drawn. ``part`` defaults to
    ``"train"`` for the train split and ``"all"`` for test. Raises :class:`SelectionError`
    for a missing or unreadable pack file, an unknown dataset or scene in ``cfg``, a scene
    present in two packs, a missing shard or an empty selection.
    """
    part = _checked_part(split, part)
    if not packs:
        raise SelectionError("no pack given: pass at least one --data DIR made by `msapr pack`")
    packs = [location(p, cfg.storage_options) for p in packs]
    owner = _owners(packs, cfg)
    identities = sorted(owner)
    if not identities:
        raise SelectionError(f"no scenes selected from {', '.join(map(str, packs))}")

    found: dict[Scene, dict] = {ident: {"shards": {}, "sizes": set()} for ident in identities}
    for pack in dict.fromkeys(owner.values()):
        for dataset in sorted({d for (d, _), p in owner.items() if p == pack}):
            _collect(pack, dataset, split, owner, found)

    shards: list[Shard] = []
    scenes = [_select_scene(index, ident, owner[ident], found[ident], part, cfg, shards)
              for index, ident in enumerate(identities)]
    selection = Selection(split=split, part=part, scenes=tuple(scenes), shards=tuple(shards))
    if selection.num_samples == 0:
        raise SelectionError(
            f"nothing to stream: the {part} part of the {split} split of "
            f"{', '.join(map(str, packs))} is empty for data.datasets={cfg.datasets} "
            f"data.scenes={cfg.scenes}"
            + (" (data.val_fraction is 0)" if part == "val" and cfg.val_fraction == 0 else "")
        )
    return selection


def _checked_part(split: str, part: str | None) -> str:
    """``part``, defaulted for ``split``; an error for a split or part that does not exist."""
    if split not in SPLITS:
        raise SelectionError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    part = part or ("train" if split == "train" else "all")
    if part not in PARTS:
        raise SelectionError(f"part {part!r} is not one of {', '.join(PARTS)}")
    if split != "train" and part != "all":
        raise SelectionError(f"part {part!r} exists only in the train split; use part='all'")
    return part


def _owners(packs: Sequence[Path | RemotePath], cfg: DataConfig
            ) -> dict[Scene, Path | RemotePath]:
    """The pack of each scene ``cfg`` selects, from the packs' registries; an error for a
    scene in two packs or a ``data.datasets`` / ``data.scenes`` entry in none."""
    owner: dict[Scene, Path | RemotePath] = {}
    seen_datasets: set[str] = set()
    seen_scenes: set[str] = set()
    for pack in packs:
        registry = read_scenes(pack)  # a clear error for a folder that is not a pack
        _check_convention(registry, pack / SCENES_FILE)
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
    return owner


def _select_scene(index: int, ident: Scene, pack: Path | RemotePath, found: dict, part: str,
                  cfg: DataConfig, shards: list[Shard]) -> SceneInfo:
    """Scene ``index``'s info; appends its shards with samples of ``part`` to ``shards``."""
    groups: dict[str, _Group] = found["shards"]
    below, held = 0, ()
    if part != "all":  # the val and train parts exist only in the train split
        if cfg.val_by == "sequence":
            counts = Counter(q for g in groups.values() for q in g.seqs)
            held = _val_sequences(ident, counts, cfg.val_fraction)
        if not held:
            below = _val_threshold([k for g in groups.values() for k in g.keys],
                                   cfg.val_fraction)
    held_set = frozenset(held)
    members: list[int] = []
    for rel in sorted(groups):
        g = groups[rel]
        path = pack / rel
        # A remote pack's shards are not checked one by one here (a request each): a
        # missing one is an error naming it when it is read.
        if not isinstance(path, RemotePath) and not path.is_file():
            what = "is not a regular file" if path.exists() else "does not exist"
            raise SelectionError(
                f"{path} is listed in {pack / 'manifests'} but {what}; "
                f"check the pack with `msapr verify {pack}`"
            )
        kept = _kept(g, part, below, held_set)
        n = int(kept.sum())
        if n:  # a shard without samples of the part is never opened
            members.append(len(shards))
            shards.append(Shard(path=str(path), scene=index, n=n, n_all=len(g.keys),
                                rel=rel, loc=path, sha256=g.sha256, bytes=g.bytes,
                                samples=g.index(kept)))
    return SceneInfo(dataset=ident[0], scene=ident[1], pack=str(pack),
                     n=sum(shards[i].n for i in members), shards=tuple(members),
                     val_below=below, sizes=tuple(sorted(found["sizes"])),
                     val_sequences=held)


def _kept(g: _Group, part: str, below: int, held: frozenset[str]) -> np.ndarray:
    """Which of a shard's samples belong to ``part`` (val: keys hashing below ``below``,
    or samples of the ``held`` sequences)."""
    n = len(g.keys)
    if part == "all":
        return np.ones(n, bool)
    if held:
        held_out = np.fromiter((q in held for q in g.seqs), bool, n)
    else:
        held_out = np.fromiter((key_hash(k) < below for k in g.keys), bool, n)
    return held_out if part == "val" else ~held_out


@dataclass
class _Group:
    """One shard's manifest rows (tar order) while selecting; ``cols``: the manifest's
    columns as arrays, shared by its shards."""

    cols: dict
    rows: np.ndarray
    keys: list[str]
    seqs: list[str]
    sha256: str | None
    bytes: int | None

    def index(self, kept: np.ndarray) -> SampleIndex:
        rows, c = self.rows[kept], self.cols
        return SampleIndex(
            keys=tuple(k for k, keep in zip(self.keys, kept.tolist(), strict=True) if keep),
            offset=c["offset"][rows], size=c["size"][rows], position=c["position"][rows],
            orientation=c["orientation"][rows], width=c["width"][rows],
            height=c["height"][rows], sha256=tuple(c["sha256"][i] for i in rows.tolist()),
            hfov=c["hfov_deg"][rows])


def _collect(pack: Path | RemotePath, dataset: str, split: str,
             owner: dict[Scene, Path | RemotePath], found: dict[Scene, dict]) -> None:
    """Add the shards (rows grouped in tar order) and image sizes of one manifest's
    selected scenes."""
    path = pack / manifest_rel(dataset, split)
    table = read_optional(path, MANIFEST_SCHEMA)  # a pack made otherwise may lack a split
    if table is None or table.num_rows == 0:
        return
    index = shard_index(table, path)
    arrays = {c: column_array(table, c) for c in ("offset", "size", "position", "orientation",
                                                   "width", "height", "hfov_deg")}
    arrays["hfov_deg"] = arrays["hfov_deg"].astype(np.float64)  # nulls: NaN
    arrays["offset"] = arrays["offset"].astype(np.int64)
    arrays["size"] = arrays["size"].astype(np.int64)
    bad = stored_pose_faults(arrays["position"], arrays["orientation"])
    if bad:
        row = table.slice(bad[0], 1).to_pylist()[0]
        fault = stored_pose_fault(row["position"], row["orientation"])
        raise SelectionError(f"{path}: sample {row['key']!r}: {fault} ({len(bad)} such "
                             "rows); re-pack the dataset with `msapr pack`")
    fov = arrays["hfov_deg"]
    bad = np.flatnonzero(~np.isnan(fov) & ~is_field_of_view(fov))
    if len(bad):
        row = table.slice(int(bad[0]), 1).to_pylist()[0]
        raise SelectionError(f"{path}: sample {row['key']!r}: field of view hfov_deg="
                             f"{row['hfov_deg']!r} is not in (0, 180) degrees ({len(bad)} such "
                             "rows); re-pack the dataset with `msapr pack` (--hfov DEG)")
    cols = {c: table.column(c).to_pylist()
            for c in ("key", "shard", "dataset", "scene", "seq", "width", "height", "sha256")}
    arrays["sha256"] = cols["sha256"]
    rows_of: dict[tuple[Scene, str], list[int]] = {}
    for i, (rel, d, s, w, h) in enumerate(zip(cols["shard"], cols["dataset"], cols["scene"],
                                              cols["width"], cols["height"], strict=True)):
        if owner.get((d, s)) != pack:
            continue  # a scene that was not selected
        if ((d, s), rel) not in rows_of:  # inside the pack, before any shard is opened
            pack_member(pack, rel, manifest=path, key=cols["key"][i])
        rows_of.setdefault(((d, s), rel), []).append(i)
        found[(d, s)]["sizes"].add((w, h))
    for (ident, rel), rows in rows_of.items():
        rows = np.asarray(rows, np.int64)
        rows = rows[np.argsort(arrays["offset"][rows], kind="stable")]  # tar order
        entry = index.get(rel, {})
        found[ident]["shards"][rel] = _Group(
            arrays, rows, [cols["key"][i] for i in rows.tolist()],
            [cols["seq"][i] for i in rows.tolist()], entry.get("sha256"), entry.get("bytes"))
