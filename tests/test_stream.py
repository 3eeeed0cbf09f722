"""The streaming loader: selection, mixing, schedule, resume, once mode, safe decoding."""

from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import signal
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import AugmentConfig, DataConfig, resolve
from msapr.config.structured import to_dict
from msapr.manifests.images import decode_image
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.decode import ShardError
from msapr.pipeline.mixing import SceneDraws, epoch_samples, scene_probabilities
from msapr.pipeline.schedule import make_schedule
from msapr.pipeline.selection import (
    SceneInfo,
    Selection,
    SelectionError,
    Shard,
    key_hash,
    select,
)
from msapr.pipeline.stream import SceneStream, StreamError, StreamSpec
from PIL import Image
from stream_packs import encode, image_of, pose_of, write_pack

SCENES_A = {("alpha", "s0"): [20, 20, 7], ("alpha", "s1"): [9]}
SCENES_B = {("beta", "x"): [15, 15]}


@pytest.fixture(scope="session")
def packs(tmp_path_factory):
    root = tmp_path_factory.mktemp("packs")
    a = write_pack(root / "a", SCENES_A)
    b = write_pack(root / "b", SCENES_B, start=1000)
    write_pack(root / "b", SCENES_B, split="test", start=2000)
    return a, b


def cfg(**kw) -> DataConfig:
    base = {"workers": 2, "shuffle_buffer": 16, "val_fraction": 0.1}
    return DataConfig(**{**base, **kw})


def keys_of(batches) -> list[str]:
    return [k for b in batches for k in b["key"]]


def take(stream: SceneStream, n: int) -> list[dict]:
    out = []
    it = iter(stream.loader())
    for _ in range(n):
        out.append(next(it))
    return out


def all_keys(pack: Path, dataset: str, split: str = "train") -> list[str]:
    import pyarrow.parquet as pq

    table = pq.read_table(pack / "manifests" / f"{dataset}-{split}.parquet")
    return table.column("key").to_pylist()


# ----------------------------------------------------------------------------- selection


def test_scene_index_is_sorted_identities_across_packs(packs):
    a, b = packs
    # Given in either order, the index is the sorted (dataset, scene) list, not a pack's ids.
    for order in ([a, b], [b, a]):
        sel = select(order, cfg())
        assert sel.identities == [("alpha", "s0"), ("alpha", "s1"), ("beta", "x")]
    stream = SceneStream([b, a], cfg(), mode="once", part="all", batch_size=64)
    for batch in stream.loader():
        for key, s in zip(batch["key"], batch["scene"].tolist(), strict=True):
            assert key.startswith("_".join(stream.scenes[s]) + "_")


def test_same_scene_in_two_packs_is_refused(packs, tmp_path):
    a, _ = packs
    copy = tmp_path / "copy"
    shutil.copytree(a, copy)
    with pytest.raises(SelectionError, match=r"alpha/s0 is in two packs"):
        select([a, copy], cfg())
    with pytest.raises(SelectionError, match="two packs"):
        select([a, a], cfg())


def test_unknown_names_are_errors_naming_the_option(packs):
    a, b = packs
    with pytest.raises(SelectionError, match=r"data.scenes: 'alpha/nope'.*known: .*alpha/s0"):
        select([a, b], cfg(scenes=["alpha/nope"]))
    with pytest.raises(SelectionError, match=r"data\.datasets: 'gamma'"):
        select([a, b], cfg(datasets=["gamma"]))
    sel = select([a, b], cfg(scenes=["s1", "beta/x"]))
    assert sel.identities == [("alpha", "s1"), ("beta", "x")]
    with pytest.raises(MsaprError, match="no such directory"):
        select([a.parent / "missing"], cfg())


def test_validation_part_is_deterministic_disjoint_and_sized(packs):
    a, b = packs
    parts = {p: select([a, b], cfg(val_fraction=0.2), part=p) for p in ("train", "val", "all")}
    for i, info in enumerate(parts["all"].scenes):
        n_val, n_train = parts["val"].scenes[i].n, parts["train"].scenes[i].n
        assert n_val == max(1, round(0.2 * info.n)) and n_val + n_train == info.n
    # The held-out keys are the lowest hashes of each scene: a function of the keys alone.
    stream = SceneStream([a, b], cfg(val_fraction=0.2), part="val", mode="once", batch_size=5)
    val = set(keys_of(stream.loader()))
    again = SceneStream([a, b], cfg(val_fraction=0.2), part="val", mode="once", batch_size=3)
    assert set(keys_of(again.loader())) == val
    train = SceneStream([a, b], cfg(val_fraction=0.2), part="train", mode="once", batch_size=7)
    train_keys = set(keys_of(train.loader()))
    assert not val & train_keys
    assert val | train_keys == set(all_keys(a, "alpha")) | set(all_keys(b, "beta"))
    s1 = sorted(k for k in all_keys(a, "alpha") if "_s1_" in k)
    assert {k for k in val if "_s1_" in k} == set(sorted(s1, key=key_hash)[:2])
    # The test split has no validation part, and the index is the same as the train split's.
    with pytest.raises(SelectionError, match="only in the train split"):
        select([a, b], cfg(), split="test", part="val")
    test = select([a, b], cfg(), split="test")
    assert test.identities == parts["all"].identities
    assert [s.n for s in test.scenes] == [0, 0, 30]


def test_validation_by_sequence_holds_out_whole_walks(packs):
    a, b = packs
    by_seq = cfg(val_fraction=0.2, val_by="sequence")
    val, train = (select([a, b], by_seq, part=p) for p in ("val", "train"))

    def seq_of(key: str) -> str:
        return key.split("_")[2]

    val_keys = set(keys_of(SceneStream([a, b], by_seq, part="val", mode="once",
                                       batch_size=5).loader()))
    train_keys = set(keys_of(SceneStream([a, b], by_seq, part="train", mode="once",
                                         batch_size=7).loader()))
    assert not val_keys & train_keys
    assert val_keys | train_keys == set(all_keys(a, "alpha")) | set(all_keys(b, "beta"))
    for i, (dataset, scene) in enumerate(val.identities):
        mine = [k for k in all_keys(a if dataset == "alpha" else b, dataset)
                if k.startswith(f"{dataset}_{scene}_")]
        held = {k for k in mine if k in val_keys}
        seqs = {seq_of(k) for k in mine}
        if len(seqs) == 1:  # alpha/s1, one walk: its lowest-hashing frames, as by frame
            assert val.scenes[i].val_sequences == ()
            assert held == set(sorted(mine, key=key_hash)[:2])
            continue
        # Whole walks, never every walk.
        assert set(val.scenes[i].val_sequences) == {seq_of(k) for k in held}
        assert held == {k for k in mine if seq_of(k) in val.scenes[i].val_sequences}
        assert val.scenes[i].n + train.scenes[i].n == len(mine) > len(held)
    # alpha/s0, walks of 20, 20 and 7 frames: only the 7 fit within 20% (9 frames).
    assert val.scenes[0].val_sequences == ("seq-02",) and val.scenes[0].n == 7
    # beta/x: two walks of 15, neither fits within 6 frames: one of them.
    assert len(val.scenes[2].val_sequences) == 1 and val.scenes[2].n == 15
    assert select([a, b], by_seq, part="val").scenes == val.scenes
    with pytest.raises(MsaprError, match=r"data\.val_by 'walk': choose frame or sequence"):
        resolve("tiny", overrides={"data": {"val_by": "walk"}})


# ----------------------------------------------------------------------------- mixing


def test_mixing_policies():
    scenes = [("d1", "a"), ("d1", "b"), ("d2", "c")]
    sizes = [100, 25, 0]
    p = scene_probabilities(DataConfig(mixing="natural"), scenes, sizes)
    assert p == pytest.approx([0.8, 0.2, 0.0])
    p = scene_probabilities(DataConfig(mixing="uniform"), scenes, sizes)
    assert p == pytest.approx([0.5, 0.5, 0.0])
    p = scene_probabilities(DataConfig(mixing="temperature", temperature=2.0), scenes, sizes)
    assert p == pytest.approx([10 / 15, 5 / 15, 0.0])
    sizes = [100, 25, 50]
    w = DataConfig(mixing="weights", weights={"d1": 1.0, "d2/c": 3.0})
    assert scene_probabilities(w, scenes, sizes) == pytest.approx([0.2, 0.05, 0.75])
    w = DataConfig(mixing="weights", weights={"d1/a": 1.0, "d1/b": 1.0, "d2": 2.0})
    assert scene_probabilities(w, scenes, sizes) == pytest.approx([0.25, 0.25, 0.5])
    with pytest.raises(MsaprError, match="gives scene d2/c no weight"):
        scene_probabilities(DataConfig(mixing="weights", weights={"d1": 1}), scenes, sizes)
    with pytest.raises(MsaprError, match="'d3' names no selected"):
        scene_probabilities(DataConfig(mixing="weights", weights={"d3": 1}), scenes, sizes)
    # An epoch: every scene drawn at least its size in expectation.
    assert epoch_samples([0.8, 0.2], [100, 25]) == 125
    assert epoch_samples([0.5, 0.5], [100, 25]) == 200  # scenes x the largest scene
    assert epoch_samples([0.5, 0.5], [100, 25], override=7) == 7


def chi_square(observed: list[int], probs: list[float]) -> float:
    n = sum(observed)
    return sum((o - n * p) ** 2 / (n * p) for o, p in zip(observed, probs, strict=True) if p > 0)


def test_draws_follow_the_probabilities_and_skip_exactly():
    probs = [0.5, 0.3, 0.15, 0.05, 0.0]
    draws = SceneDraws(probs, seed=3, consumer=1)
    counts = np.bincount(draws.take(200_000), minlength=5)
    assert counts[4] == 0
    # 4 degrees of freedom: P(chi2 > 18.5) = 0.001; the seed is fixed, so this is exact.
    assert chi_square(counts.tolist(), probs) < 18.5
    a, b = SceneDraws(probs, 3, 1), SceneDraws(probs, 3, 1)
    assert (a.skip(12_345) == np.bincount(b.take(12_345), minlength=5)).all()
    assert (a.take(100) == b.take(100)).all()
    assert not (SceneDraws(probs, 4, 1).take(100) == SceneDraws(probs, 3, 1).take(100)).all()


def test_crop_draws_of_a_batch_are_the_same_in_any_order():
    """Batch j's crop draws depend on (seed, consumer, j) only: drawn in order, after a jump
    (a resumed worker), backwards, or as a short last batch (a prefix of the full one)."""
    from msapr.pipeline.schedule import CropDraws

    ordered = CropDraws(7, 2, 4)
    in_order = [ordered.batch(j, 4) for j in range(6)]
    assert all(len(b) == 4 and all(len(p) == 2 and 0 <= min(p) and max(p) < 1 for p in b)
               for b in in_order)
    jumping = CropDraws(7, 2, 4)
    for j in (5, 2, 3, 0, 4, 1):
        assert jumping.batch(j, 4) == in_order[j]
    assert CropDraws(7, 2, 4).batch(3, 2) == in_order[3][:2]
    flat = [u for b in in_order for p in b for u in p]
    assert len(set(flat)) == len(flat)  # no batch repeats another's draws
    assert CropDraws(7, 3, 4).batch(0, 4) != in_order[0]
    assert CropDraws(8, 2, 4).batch(0, 4) != in_order[0]


@pytest.mark.parametrize("mixing", ["natural", "uniform", "temperature"])
def test_observed_scene_proportions_in_the_stream(packs, mixing):
    a, b = packs
    stream = SceneStream([a, b], cfg(mixing=mixing, workers=0, val_fraction=0.0), batch_size=50,
                         mode="infinite")
    counts = Counter()
    for batch in take(stream, 60):
        counts.update(batch["scene"].tolist())
    observed = [counts[i] for i in range(len(stream.scenes))]
    # 2 degrees of freedom: P(chi2 > 13.8) = 0.001.
    assert chi_square(observed, stream.probs) < 13.8, (observed, stream.probs)


# ----------------------------------------------------------------------------- schedule


def test_each_pass_hands_each_shard_to_exactly_one_consumer():
    shards = tuple(Shard(path=f"{i}.tar", scene=int(i == 10), n=5, n_all=5) for i in range(11))
    scenes = tuple(SceneInfo("d", name, "pack", 5 * len(members), members, 0, ((24, 16),))
                   for name, members in (("big", tuple(range(10))), ("one", (10,))))
    sched = make_schedule(StreamSpec(batch_size=4, seed=5), 0, 2,
                          DataConfig(workers=3, shuffle_buffer=8),
                          Selection("train", "train", scenes, shards), [0.5, 0.5], 100)
    c = sched.consumers
    for scene, members in enumerate(sched.scene_shards):
        n = len(members)
        for p in range(3):
            visits = [sched.visit(scene, t) for t in range(p * n, (p + 1) * n)]
            assert sorted(visits) == list(members)  # one pass = each shard once
        # Every consumer gets visits of every scene, even of a one-shard scene.
        for consumer in range(c):
            assert sched.consumer_visit(scene, consumer, 0) in members
    # Passes are reshuffled.
    assert [sched.visit(0, t) for t in range(10)] != [sched.visit(0, t) for t in range(10, 20)]
    # A loader started at batch g hands worker w every W-th batch from g + w.
    assert list(sched.worker_batches(7, 14, 1)) == [8, 11]


def test_every_rank_yields_the_same_number_of_batches(packs):
    a, b = packs
    counts, keys = [], []
    for rank in range(2):
        s = SceneStream([a, b], cfg(), batch_size=4, rank=rank, world_size=2, mode="epoch")
        batches = list(s.loader())
        counts.append(len(batches))
        assert all(len(x["key"]) == 4 for x in batches)
        keys.append(keys_of(batches))
        assert s.epoch == 1 and len(s.loader()) == s.batches_per_epoch
    # epoch = sum of train samples (natural mixing) over world x batch, rounded up
    n = SceneStream([a, b], cfg(), mode="epoch").num_samples()
    assert counts == [-(-n // 8)] * 2
    assert keys[0] != keys[1]


def test_uniform_epoch_is_scenes_times_largest_scene(packs):
    a, b = packs
    s = SceneStream([a, b], cfg(mixing="uniform", val_fraction=0.0), batch_size=8, mode="epoch")
    assert s.epoch_samples == 3 * 47
    assert s.batches_per_epoch == -(-3 * 47 // 8)


# ----------------------------------------------------------------------------- resume


def _images(batches):
    return torch.cat([b["image"] for b in batches])


@pytest.mark.parametrize("mode, k, n", [("infinite", 5, 12), ("epoch", -3, 6)])
def test_resume_yields_exactly_the_next_batches(packs, mode, k, n):
    a, b = packs
    args = dict(batch_size=3, seed=11, mode=mode)
    aug = Augmenter(AugmentConfig(crop=12, rotate_deg=10.0), train=True)
    full = SceneStream([a, b], cfg(), **args)
    if k < 0:  # stop 3 batches before the end of the first epoch: the rest crosses into the next
        k += full.batches_per_epoch
    reference = []
    while len(reference) < k + n:  # across an epoch boundary in epoch mode
        for batch in full.loader():
            reference.append(batch)
            if len(reference) == k + n:
                break
    first = SceneStream([a, b], cfg(), **args)
    seen = take(first, k)
    assert keys_of(seen) == keys_of(reference[:k])
    state = first.state_dict()
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)

    resumed = SceneStream([a, b], cfg(), **args)
    resumed.load_state_dict(state)
    rest = []
    while len(rest) < n:
        for batch in resumed.loader():
            rest.append(batch)
            if len(rest) == n:
                break
    assert keys_of(rest) == keys_of(reference[k:])
    assert torch.equal(_images(rest), _images(reference[k:]))
    for step, (x, y) in enumerate(zip(rest, reference[k:], strict=True), start=k + 1):
        ax, ay = aug(x, step=step, seed=1), aug(y, step=step, seed=1)
        assert torch.equal(ax["image"], ay["image"])
        assert torch.equal(ax["orientation"], ay["orientation"])


def test_resume_refuses_a_different_stream(packs):
    a, b = packs
    s = SceneStream([a, b], cfg(), batch_size=3)
    take(s, 2)
    other = SceneStream([a, b], cfg(workers=1), batch_size=3)
    with pytest.raises(StreamError, match="workers: saved 2, now 1"):
        other.load_state_dict(s.state_dict())
    with pytest.raises(StreamError, match="selection"):
        SceneStream([a], cfg(), batch_size=3).load_state_dict(s.state_dict())


def test_data_order_depends_on_seed_only_through_the_schedule(packs):
    a, b = packs
    x = keys_of(take(SceneStream([a, b], cfg(), batch_size=4, seed=1), 6))
    y = keys_of(take(SceneStream([a, b], cfg(), batch_size=4, seed=1), 6))
    z = keys_of(take(SceneStream([a, b], cfg(), batch_size=4, seed=2), 6))
    assert x == y and x != z
    # workers=0 (in-process) and workers=1 are the same single consumer per rank.
    w0 = keys_of(take(SceneStream([a, b], cfg(workers=0), batch_size=4, seed=1), 6))
    w1 = keys_of(take(SceneStream([a, b], cfg(workers=1), batch_size=4, seed=1), 6))
    assert w0 == w1


# ----------------------------------------------------------------------------- once mode


def test_once_mode_yields_every_sample_exactly_once_over_ranks_and_workers(packs):
    a, b = packs
    expected = set(all_keys(a, "alpha")) | set(all_keys(b, "beta"))
    seen: list[str] = []
    for rank in range(2):
        s = SceneStream([a, b], cfg(workers=2), batch_size=4, part="all", mode="once",
                        rank=rank, world_size=2)
        batches = list(s.loader())
        sizes = [len(x["key"]) for x in batches]
        assert all(n == 4 for n in sizes[:-1]) and 1 <= sizes[-1] <= 4
        assert len(batches) == s.batches_per_epoch
        seen += keys_of(batches)
        # A second pass gives the same order.
        assert keys_of(s.loader()) == keys_of(batches)
    assert len(seen) == len(expected) == 86 and set(seen) == expected
    # The order: scene index, shard path, tar order.
    assert seen == sorted(seen, key=lambda k: (k.split("_")[:2], k.split("_")[2:]))


def test_once_mode_resumes_mid_pass(packs):
    a, b = packs
    args = dict(batch_size=5, part="all", mode="once")
    full = keys_of(SceneStream([a, b], cfg(), **args).loader())
    s = SceneStream([a, b], cfg(), **args)
    head = keys_of(take(s, 3))
    t = SceneStream([a, b], cfg(), **args)
    t.load_state_dict(s.state_dict())
    assert head + keys_of(t.loader()) == full


# ----------------------------------------------------------------------------- images


def test_batch_format(packs):
    a, b = packs
    s = SceneStream([a, b], cfg(), batch_size=4, mode="once", part="all")
    batch = next(iter(s.loader()))
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape == (4, 3, 16, 24)
    assert batch["position"].dtype == torch.float32 and batch["position"].shape == (4, 3)
    assert batch["orientation"].dtype == torch.float32 and batch["orientation"].shape == (4, 4)
    assert batch["scene"].dtype == torch.int64 and batch["scene"].tolist() == [0, 0, 0, 0]
    i = int(batch["key"][0].rsplit("_", 1)[1])
    pos, ori = pose_of(i)
    assert batch["position"][0].tolist() == pytest.approx(pos)
    assert batch["orientation"][0].tolist() == pytest.approx(ori)
    decoded = np.array(Image.open(io.BytesIO(encode(image_of(i, 24, 16)))).convert("RGB"))
    assert torch.equal(batch["image"][0], torch.from_numpy(decoded).permute(2, 0, 1))


@pytest.fixture(scope="session")
def mixed_sizes(tmp_path_factory):
    # Scenes with different aspect ratios, and one scene with two sizes.
    return write_pack(tmp_path_factory.mktemp("sizes"), {("d", "wide"): [6], ("d", "tall"): [6]},
                      size=_mixed_size)


def _mixed_size(i: int) -> tuple[int, int]:
    # Samples 0-5 are scene d/tall (sorted first), in two sizes; 6-11 are d/wide.
    return ((16, 24) if i % 2 else (18, 26)) if i < 6 else (30, 20)


def test_different_sizes_need_an_image_size_and_get_cropped_in_the_worker(mixed_sizes):
    with pytest.raises(StreamError, match=r"do not all have one size .*pass image_size"):
        SceneStream([mixed_sizes], cfg(), batch_size=4)
    with pytest.raises(StreamError, match=r"image_size=17 does not fit .*16x24 \(scene d/tall"):
        SceneStream([mixed_sizes], cfg(), batch_size=4, image_size=17)
    s = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=4, image_size=16)
    batches = take(s, 4)
    assert all(x["image"].shape == (4, 3, 16, 16) for x in batches)
    # Random crops: each a window of the stored image, deterministic in the seed.
    for batch in batches:
        for img, key in zip(batch["image"], batch["key"], strict=True):
            i = int(key.rsplit("_", 1)[1])
            w, h = _mixed_size(i)
            full = torch.from_numpy(np.array(Image.open(io.BytesIO(
                encode(image_of(i, w, h)))).convert("RGB"))).permute(2, 0, 1)
            windows = [full[:, y:y + 16, x:x + 16] for y in range(h - 15) for x in range(w - 15)]
            assert any(torch.equal(img, win) for win in windows)
    again = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=4, image_size=16)
    assert torch.equal(_images(take(again, 4)), _images(batches))
    # once mode: the centre window.
    once = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=12, image_size=16,
                       mode="once")
    batch = next(iter(once.loader()))
    key, img = batch["key"][0], batch["image"][0]
    full = torch.from_numpy(np.array(Image.open(io.BytesIO(encode(image_of(
        0, 18, 26)))).convert("RGB"))).permute(2, 0, 1)
    assert key.endswith("000000") and torch.equal(img, full[:, 5:21, 1:17])


def test_crop_shift_moves_the_workers_random_crop_towards_the_centre(mixed_sizes):
    from msapr.pipeline.crops import random_offset

    assert [random_offset(30, 16, u, 0.5) for u in (0.0, 0.49, 0.5, 0.9999)] == [4, 7, 7, 10]
    assert {random_offset(30, 16, u, 0.0) for u in (0.0, 0.5, 0.9999)} == {7}
    assert [random_offset(30, 16, u) for u in (0.0, 0.5, 0.9999)] == [0, 7, 14]
    centred = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=12, image_size=16,
                          mode="once")
    centre = dict(zip(*(lambda b: (b["key"], b["image"]))(next(iter(centred.loader()))),
                      strict=True))
    s = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=4, image_size=16,
                    crop_shift=0.0)
    for batch in take(s, 3):
        for key, img in zip(batch["key"], batch["image"], strict=True):
            assert torch.equal(img, centre[key])


def _check_turned_crops(pack, s: int, option: float, fov_of) -> None:
    """Each random crop of ``pack`` (crop_turn_fov=``option``) is labelled as the camera
    turned to look at its centre, for sample ``i``'s field of view ``fov_of(i)``."""
    from msapr.geometry.pose import quat_to_matrix

    plain = SceneStream([pack], cfg(val_fraction=0), batch_size=4, image_size=s)
    turned = SceneStream([pack], cfg(val_fraction=0), batch_size=4, image_size=s,
                         crop_turn_fov=option)
    moved = 0
    for a, b in zip(take(plain, 3), take(turned, 3), strict=True):
        assert a["key"] == b["key"] and torch.equal(a["image"], b["image"])
        assert torch.equal(a["position"], b["position"])
        assert "focal" not in a and b["focal"].shape == (len(b["key"]),)
        for key, img, q in zip(b["key"], b["image"], b["orientation"].double().numpy(),
                               strict=True):
            i = int(key.rsplit("_", 1)[1])
            w, h = _mixed_size(i)
            full = torch.from_numpy(np.array(Image.open(io.BytesIO(
                encode(image_of(i, w, h)))).convert("RGB"))).permute(2, 0, 1)
            (y, x), = [(y, x) for y in range(h - s + 1) for x in range(w - s + 1)
                       if torch.equal(img, full[:, y:y + s, x:x + s])]
            # The turned camera's optical axis is the ray through the window's centre.
            focal = w / 2 / np.tan(np.radians(fov_of(i)) / 2)
            assert float(b["focal"][b["key"].index(key)]) == pytest.approx(focal, rel=1e-6)
            ray = np.array([x + (s - 1) / 2 - (w - 1) / 2, y + (s - 1) / 2 - (h - 1) / 2, focal])
            want = quat_to_matrix(np.asarray(pose_of(i)[1])) @ (ray / np.linalg.norm(ray))
            np.testing.assert_allclose(quat_to_matrix(q)[:, 2], want, atol=1e-6)
            moved += bool(ray[0] or ray[1])
    assert moved > 0


def test_crop_turn_labels_each_workers_crop_as_the_camera_turned_to_its_centre(mixed_sizes):
    fov, s = 50.0, 16
    _check_turned_crops(mixed_sizes, s, fov, lambda i: fov)
    # Centre crops (once mode: evaluation) keep the label.
    once = SceneStream([mixed_sizes], cfg(val_fraction=0), batch_size=12, image_size=s,
                       mode="once", crop_turn_fov=fov)
    batch = next(iter(once.loader()))
    want = [pose_of(int(k.rsplit("_", 1)[1]))[1] for k in batch["key"]]
    np.testing.assert_allclose(batch["orientation"].numpy(), want, atol=1e-7)


def test_crop_turn_takes_each_images_field_of_view_from_the_manifest(tmp_path):
    # Samples whose manifest row records a field of view are turned for it; the others for
    # the option's (the pack does not know their camera).
    def recorded(i):
        return (70.0 if i % 3 else 35.0) if i < 8 else None

    pack = write_pack(tmp_path / "fov", {("d", "wide"): [6], ("d", "tall"): [6]},
                      size=_mixed_size, hfov=recorded)
    _check_turned_crops(pack, 16, 50.0, lambda i: recorded(i) or 50.0)
    bad = write_pack(tmp_path / "bad", {("d", "s"): [3]}, hfov=lambda i: -10.0 if i == 1 else 60.0)
    with pytest.raises(SelectionError, match=r"d-train.parquet: sample 'd_s_seq-00_000001': "
                       r"field of view hfov_deg=-10.0 is not in \(0, 180\)"):
        SceneStream([bad], cfg(), batch_size=2, image_size=16, crop_turn_fov=50.0)


def test_image_size_larger_than_the_images_is_an_error_at_start(packs):
    a, _ = packs
    with pytest.raises(StreamError, match=r"image_size=17 .*smallest is 24x16"):
        SceneStream([a], cfg(), image_size=17)


def test_resize_short_uses_reduced_decoding_and_matches_the_rule(tmp_path):
    big = write_pack(tmp_path / "big", {("d", "s"): [3]}, size=lambda i: (96, 64))
    s = SceneStream([big], cfg(val_fraction=0), batch_size=3, mode="once", resize_short=32)
    assert s.image_hw == (32, 48)
    batch = next(iter(s.loader()))
    assert batch["image"].shape == (3, 3, 32, 48)
    data = encode(image_of(0, 96, 64))
    fast = decode_image(data, "jpg", resize_short=32, decode_scale=True)
    slow = decode_image(data, "jpg", resize_short=32, decode_scale=False)
    assert fast.shape == slow.shape == (32, 48, 3)
    assert np.abs(fast.astype(int) - slow.astype(int)).mean() < 12  # DCT vs bilinear shrink


def test_png_and_webp_images(tmp_path):
    for fmt in ("png", "webp"):
        p = write_pack(tmp_path / fmt, {("d", "s"): [2]}, fmt=fmt)
        batch = next(iter(SceneStream([p], cfg(val_fraction=0), batch_size=2, mode="once")
                          .loader()))
        assert batch["image"].shape == (2, 3, 16, 24)
    png = encode(image_of(3, 24, 16), "png")
    assert np.array_equal(decode_image(png, "png"), image_of(3, 24, 16))


def test_jpeg_decoders_agree():
    data = encode(image_of(5, 40, 30))
    ref = np.array(Image.open(io.BytesIO(data)).convert("RGB"))
    assert np.array_equal(decode_image(data, "jpg"), ref)
    # A resize that changes nothing (a pack stored at the recipe's short side) gives the
    # same pixels; so do JPEGs in other modes (greyscale, CMYK: Pillow's conversion).
    for short in (30, 31, 256):
        assert np.array_equal(decode_image(data, "jpg", resize_short=short), ref)
    for mode in ("L", "CMYK"):
        buf = io.BytesIO()
        Image.fromarray(image_of(6, 40, 30)).convert(mode).save(buf, "JPEG", quality=90)
        want = np.array(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
        for short in (0, 30):
            assert np.array_equal(decode_image(buf.getvalue(), "jpg", resize_short=short), want)


# ----------------------------------------------------------------------------- bad shards


def _bad_pack(tmp_path: Path, bad_key_suffix: str, change) -> Path:
    def tamper(key, members):
        return change(key, members) if key.endswith(bad_key_suffix) else members

    return write_pack(tmp_path / "bad", {("d", "s"): [5, 5]}, tamper=tamper)


def _label(members):
    return json.loads(members["json"])


@pytest.mark.parametrize("change, message", [
    (lambda k, m: {**m, "jpg": b"\xff\xd8\xff" + b"garbage" * 20}, "cannot decode the JPEG"),
    (lambda k, m: {**m, "jpg": encode(image_of(0, 24, 16), "png")}, "not a JPEG file"),
    (lambda k, m: {"jpg": m["jpg"]}, r"label member .*\.json is missing"),
    (lambda k, m: {**m, "json": b"{not json"}, "not UTF-8 JSON"),
    (lambda k, m: {**m, "json": json.dumps({**_label(m), "position": [1, 2]}).encode()},
     "'position' must be 3 finite numbers"),
    (lambda k, m: {**m, "json": json.dumps({**_label(m), "scene": "other"}).encode()},
     "the label says scene d/other"),
    (lambda k, m: {**m, "txt": b"hello"}, r"\.txt are not fields msapr writes"),
])
def test_malformed_sample_names_shard_and_key(tmp_path, change, message):
    pack = _bad_pack(tmp_path, "000007", change)
    s = SceneStream([pack], cfg(val_fraction=0), batch_size=4, mode="once")
    with pytest.raises(MsaprError, match=message) as err:
        list(s.loader())
    text = str(err.value)
    assert "shards/d/s/train-000001.tar" in text and "d_s_seq-01_000007" in text


class _Exploit:
    """Unpickling this runs ``open(path, "w")``: the test checks that never happens."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("on_error", ["fail", "skip"])
def test_pickle_members_are_never_unpickled(tmp_path, on_error):
    marker = tmp_path / "unpickled"
    payload = pickle.dumps(_Exploit(str(marker)))
    pack = _bad_pack(tmp_path, "000002", lambda k, m: {**m, "pyd": payload})
    s = SceneStream([pack], cfg(val_fraction=0, on_error=on_error), batch_size=4, mode="once")
    if on_error == "fail":
        with pytest.raises(ShardError, match=r"d_s_seq-00_000002.*\.pyd are not fields msapr "
                                            r"writes.*not decoded"):
            list(s.loader())
    else:
        keys = keys_of(s.loader())
        assert len(keys) == 9 and "d_s_seq-00_000002" not in keys
        assert len(s.skipped) == 1 and "train-000000.tar" in s.skipped[0]
    assert not marker.exists()


def test_truncated_and_miscounted_shards(tmp_path):
    pack = write_pack(tmp_path / "t", {("d", "s"): [5, 5]})
    shard = pack / "shards/d/s/train-000001.tar"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    s = SceneStream([pack], cfg(val_fraction=0), batch_size=4, mode="once")
    with pytest.raises(ShardError, match=r"train-000001.tar (cannot be read past sample|holds \d "
                                        r"samples of the selected part, its manifest lists 5)"):
        list(s.loader())
    skip = SceneStream([pack], cfg(val_fraction=0, on_error="skip"), batch_size=4, mode="once")
    keys = keys_of(skip.loader())
    assert len(keys) + len(skip.skipped) == 10 and len(skip.skipped) >= 1


def test_state_dict_is_plain_data(packs):
    a, b = packs
    s = SceneStream([a, b], cfg(), batch_size=4)
    take(s, 1)
    state = s.state_dict()
    assert json.loads(json.dumps(state)) == state
    assert to_dict(state) == state


# ----------------------------------------------------------------------------- real packs


def test_a_pack_made_by_msapr_pack_streams_as_its_manifest_says(packed):
    from msapr.manifests.io import read_manifests

    rows = read_manifests(packed).to_pylist()
    for split in ("train", "test"):
        want = {r["key"]: r for r in rows if r["split"] == split}
        s = SceneStream([packed], cfg(), split=split, part="all", batch_size=16, mode="once",
                        image_size=32)
        assert s.scenes == sorted({(r["dataset"], r["scene"]) for r in rows})
        got = {}
        for batch in s.loader():
            assert batch["image"].shape[1:] == (3, 32, 32)
            for i, key in enumerate(batch["key"]):
                got[key] = (s.scenes[int(batch["scene"][i])], batch["position"][i],
                            batch["orientation"][i])
        assert set(got) == set(want)
        for key, (scene, pos, ori) in got.items():
            r = want[key]
            assert scene == (r["dataset"], r["scene"])
            assert torch.equal(pos, torch.tensor(r["position"], dtype=torch.float32))
            assert torch.equal(ori, torch.tensor(r["orientation"], dtype=torch.float32))
    # Training with validation held out, and resuming, on the real layout.
    train = SceneStream([packed], cfg(), batch_size=4, seed=3, image_size=32)
    ref = keys_of(take(train, 7))
    first = SceneStream([packed], cfg(), batch_size=4, seed=3, image_size=32)
    take(first, 3)
    again = SceneStream([packed], cfg(), batch_size=4, seed=3, image_size=32)
    again.load_state_dict(first.state_dict())
    assert ref[12:] == keys_of(take(again, 4))


def test_batches_are_pinned_by_the_dataloaders_pin_thread(monkeypatch):
    # No CUDA here: stand in for pinning to check that every tensor of the batch is pinned.
    from msapr.pipeline.transport import WireBatch
    from torch.utils.data._utils.pin_memory import pin_memory

    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory",
                        lambda self, *a: pinned.append(self) or self.clone())
    wire = WireBatch({"image": np.zeros((2, 4, 5, 3), np.uint8),
                      "position": np.zeros((2, 3), np.float32),
                      "orientation": np.zeros((2, 4), np.float32),
                      "scene": np.zeros(2, np.int64)}, ["a", "b"])
    batch = pin_memory(wire).tensors()
    assert len(pinned) == 4 and batch["key"] == ["a", "b"]
    assert batch["image"].shape == (2, 3, 4, 5) and batch["scene"].dtype == torch.int64


def test_once_mode_rank_without_a_share(packs):
    a, b = packs
    s = SceneStream([a, b], cfg(workers=1), batch_size=2, part="all", mode="once", rank=0,
                    world_size=100)
    assert s.batches_per_epoch == 0 and list(s.loader()) == [] and s.epoch == 0


def test_the_verify_setting_never_changes_the_batches(packs):
    """Past the verified epoch samples are read image-only; the batches are the same."""
    a, b = packs
    streams = {v: SceneStream([a, b], cfg(verify=v), batch_size=4, seed=3, mode="infinite")
               for v in ("always", "first-epoch", "never")}
    n = streams["always"].batches_per_epoch * 5 // 2
    got = {v: take(s, n) for v, s in streams.items()}
    for v in ("first-epoch", "never"):
        assert keys_of(got[v]) == keys_of(got["always"])
        assert torch.equal(_images(got[v]), _images(got["always"]))
        for x, y in zip(got[v], got["always"], strict=True):
            assert torch.equal(x["position"], y["position"])


def test_decoding_only_the_crop_never_changes_the_batches(tmp_path, monkeypatch):
    """data.region_decode: the crops decoded alone are the crops of whole decodes."""
    from msapr.manifests import jpeg_region

    pack = write_pack(tmp_path / "p", {("d", "a"): [10], ("d", "b"): [7]},
                      size=lambda i: (70, 52) if i % 3 else (64, 64))
    got = {}
    for region in (True, False):
        s = SceneStream([pack], cfg(workers=2, region_decode=region), batch_size=4,
                        image_size=40, seed=5, mode="infinite")
        got[region] = take(s, 2 * s.batches_per_epoch)
    assert keys_of(got[True]) == keys_of(got[False])
    assert torch.equal(_images(got[True]), _images(got[False]))
    if jpeg_region.region_decoder() is None:
        pytest.skip("no libjpeg-turbo 3 library here: both streams decoded whole images")
    calls = []
    decode = jpeg_region.RegionDecoder.decode
    monkeypatch.setattr(jpeg_region.RegionDecoder, "decode",
                        lambda self, *a: calls.append(a) or decode(self, *a))
    main = {region: take(SceneStream([pack], cfg(workers=0, region_decode=region),
                                     batch_size=4, image_size=40, seed=5, mode="infinite"), 3)
            for region in (False, True)}
    assert torch.equal(_images(main[True]), _images(main[False]))
    assert len(calls) == 12  # every image of the three batches was cut by the library


def _live_children() -> set[int]:
    """PIDs of this process's children that have not ended (zombies are ended, unreaped)."""
    kids = set()
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text()
        except (OSError, ValueError):
            continue
        state, ppid = stat[stat.rindex(")") + 2:].split()[:2]
        if int(ppid) == os.getpid():
            if state != "Z":
                kids.add(int(d.name))
    return kids


def _started(packs, workers: int):
    """A loader that has made its first batch, and the PIDs of its workers."""
    before = _live_children()
    it = iter(SceneStream(list(packs), cfg(workers=workers), batch_size=4).loader())
    next(it)
    return it, _live_children() - before


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forked workers")
def test_a_loader_left_early_ends_and_reaps_its_workers(packs):
    it, workers = _started(packs, 2)
    assert len(workers) == 2
    it.close()
    for pid in workers:
        with pytest.raises(ChildProcessError):  # reaped: no zombie left behind
            os.waitpid(pid, os.WNOHANG)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forked workers")
def test_a_killed_loader_worker_is_an_error_naming_it(packs):
    it, (pid,) = _started(packs, 1)
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(MsaprError, match=rf"loader worker 0 \(pid {pid}\) was killed by signal "
                                         "SIGKILL.*data.workers=0"):
        for _ in range(10):
            next(it)


def test_torch_dataloader_workers_give_the_same_batches(packs, monkeypatch):
    """Where processes are spawned (no shared ring) the stream runs torch DataLoader workers;
    forced here by taking the ring away, the batches are the same as the forked workers'."""
    from msapr.pipeline.transport import ImageRing

    a, b = packs

    def batches():
        return take(SceneStream([a, b], cfg(workers=2), batch_size=4, seed=5), 7)

    forked = batches()
    monkeypatch.setattr(ImageRing, "make", classmethod(lambda cls, *args: None))
    loaded = batches()
    assert keys_of(loaded) == keys_of(forked)
    for x, y in zip(loaded, forked, strict=True):
        assert torch.equal(x["image"], y["image"])
        assert torch.equal(x["orientation"], y["orientation"])


def test_pinned_batches_copy_the_image_once_out_of_the_workers_ring(packs, monkeypatch):
    # No CUDA here: stand in for pinning (a copy) to count what is pinned.
    a, b = packs
    plain = take(SceneStream([a, b], cfg(workers=1), batch_size=4, seed=2), 3)
    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory",
                        lambda self, *args: pinned.append(tuple(self.shape)) or self.clone())
    batches = take(SceneStream([a, b], cfg(workers=1), batch_size=4, seed=2, pin_memory=True), 3)
    images = [shape for shape in pinned if len(shape) == 4]
    assert len(images) == 3 and len(pinned) == 3 * 4  # image, position, orientation, scene
    assert images[0][-1] == 3  # copied straight out of the ring: (B, H, W, 3)
    for x, y in zip(batches, plain, strict=True):
        assert x["key"] == y["key"] and torch.equal(x["image"], y["image"])
        assert torch.equal(x["position"], y["position"])


def test_docs_stream_md_reads_a_pack_with_stock_webdataset(packed):
    """docs/stream.md's pipeline for users who keep their own webdataset code: it runs, and
    reads every training sample once with its label."""
    import re

    import pyarrow.parquet as pq

    text = (Path(__file__).resolve().parents[1] / "docs" / "stream.md").read_text()
    (block,) = [b for b in re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
                if "wds.WebDataset" in b]
    namespace = {"pack": str(packed)}
    exec(compile(block, "docs/stream.md webdataset block", "exec"), namespace)
    seen = [(label["dataset"], label["scene_id"], image.shape[2])
            for image, label in namespace["dataset"]]
    rows = sum(pq.read_metadata(m).num_rows for m in (packed / "manifests").glob("*-train.parquet"))
    assert len(seen) == rows
    assert {s[0] for s in seen} == {"7scenes", "cambridge"} and {s[2] for s in seen} == {3}
