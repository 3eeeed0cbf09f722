"""Manifests: atomic IO with schema checks, read_pack, the scene-id registry, inspect, and
verify finding each kind of damage (on copies of the session's `packed` fixture)."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import tarfile

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from msapr.config.errors import MsaprError
from msapr.manifests.inspect import inspect_pack
from msapr.manifests.io import (
    NotAPackError,
    read_manifests,
    read_pack,
    read_shard_index,
    read_table,
    write_table,
)
from msapr.manifests.registry import assign_scene_ids, registry_rows, replace_dataset
from msapr.manifests.schema import MANIFEST_SCHEMA, SCENES_SCHEMA
from msapr.manifests.shards import ShardWriter, iter_samples
from msapr.manifests.verify import verify_pack
from stream_packs import write_pack


def _registry(*rows: tuple[int, str, str]) -> pa.Table:
    return pa.Table.from_pylist(
        [{"scene_id": i, "dataset": d, "scene": s, "n_train": 1, "n_test": 0,
          "position_min": [0.0] * 3, "position_max": [0.0] * 3, "position_mean": [0.0] * 3}
         for i, d, s in rows], schema=SCENES_SCHEMA)


def test_scene_ids_keep_existing_and_number_new_ones_after_the_largest():
    assert assign_scene_ids(None, "a", ["y", "x"]) == {"x": 0, "y": 1}
    reg = _registry((0, "a", "x"), (5, "b", "z"))
    assert assign_scene_ids(reg, "a", ["w", "x", "y"]) == {"w": 6, "x": 0, "y": 7}
    assert assign_scene_ids(reg, "c", ["x"]) == {"x": 6}  # identity is (dataset, scene)


def test_registry_rows_use_training_positions_and_replace_one_dataset():
    rows = [{"scene": "x", "split": "train", "position": [0.0, 0.0, 0.0]},
            {"scene": "x", "split": "train", "position": [2.0, 4.0, 6.0]},
            {"scene": "x", "split": "test", "position": [100.0, 100.0, 100.0]},
            {"scene": "y", "split": "test", "position": [1.0, 1.0, 1.0]}]
    got = {r["scene"]: r for r in registry_rows("a", {"x": 3, "y": 4}, rows)}
    assert got["x"]["position_mean"] == [1.0, 2.0, 3.0] and got["x"]["position_max"][0] == 2.0
    assert (got["x"]["n_train"], got["x"]["n_test"]) == (2, 1)
    assert got["y"]["position_min"] == [1.0, 1.0, 1.0]  # no training samples: all of them
    table = replace_dataset(_registry((0, "b", "z"), (3, "a", "old")), "a", list(got.values()))
    assert [(r["scene_id"], r["dataset"], r["scene"]) for r in table.to_pylist()] == [
        (0, "b", "z"), (3, "a", "x"), (4, "a", "y")]


def test_write_is_atomic_and_read_checks_the_schema(tmp_path):
    path = tmp_path / "m" / "x.parquet"
    write_table(path, _registry((0, "a", "x")), SCENES_SCHEMA, {b"extra": b"1"})
    assert [p.name for p in path.parent.iterdir()] == ["x.parquet"]  # no temporary left
    assert read_table(path, SCENES_SCHEMA).num_rows == 1
    assert pq.read_schema(path).metadata[b"extra"] == b"1"
    with pytest.raises(MsaprError, match=r"x\.parquet: column 'key' is missing"):
        read_table(path, MANIFEST_SCHEMA)
    old = _registry((0, "a", "x")).replace_schema_metadata({b"msapr.schema_version": b"0"})
    pq.write_table(old, path)
    with pytest.raises(MsaprError, match=r"x\.parquet: pack schema version 0.*repack"):
        read_table(path, SCENES_SCHEMA)
    path.write_bytes(b"garbage")
    with pytest.raises(MsaprError, match="not a readable Parquet file"):
        read_table(path, SCENES_SCHEMA)


def test_read_pack_whole_and_selected(packed, tmp_path):
    scenes, manifest = read_pack(packed)
    assert [(r["scene_id"], r["dataset"], r["scene"]) for r in scenes.to_pylist()] == [
        (0, "7scenes", "room00"), (1, "7scenes", "room01"), (2, "cambridge", "Plaza00"),
        (3, "cambridge", "Plaza01")]
    assert manifest.num_rows == 144 and manifest.schema.equals(MANIFEST_SCHEMA,
                                                               check_metadata=False)
    assert all((packed / s).is_file() for s in set(manifest.column("shard").to_pylist()))
    test = read_manifests(packed, datasets=["cambridge"], splits=["test"])
    assert set(test.column("split").to_pylist()) == {"test"} and test.num_rows == 24
    with pytest.raises(MsaprError, match="no dataset nope in this pack"):
        read_manifests(packed, datasets=["nope"])
    # plain pyarrow reads every file without msapr
    assert pq.read_table(packed / "manifests" / "7scenes-train.parquet").num_rows == 48
    index = read_shard_index(packed / "manifests" / "7scenes-train.parquet")
    assert len(index) == 6 and all(len(e["sha256"]) == 64 for e in index.values())
    with pytest.raises(NotAPackError, match="no such directory"):
        read_pack(tmp_path / "absent")
    with pytest.raises(NotAPackError, match="not a msapr pack"):
        read_pack(tmp_path)


def test_inspect_counts_shards_and_extents(packed):
    s = inspect_pack(packed)
    assert s["totals"]["samples"] == 144 and s["totals"]["scenes"] == 4
    room = s["datasets"][0]["scenes"][0]
    assert room["scene"] == "room00" and room["scene_id"] == 0
    assert room["splits"]["train"]["shards"] == 3 and room["splits"]["train"]["shard_samples"] == [
        8, 8]
    assert room["splits"]["test"]["shard_samples"] == [6, 6]
    assert room["splits"]["train"]["image_sizes"] == {"64x48": 24}
    lo, hi = room["splits"]["train"]["position_min"], room["splits"]["train"]["position_max"]
    assert all(a <= b for a, b in zip(lo, hi, strict=True))
    json.dumps(s)  # JSON-ready


def test_verify_accepts_a_pack_written_by_hand_to_the_contract(tmp_path):
    root = write_pack(tmp_path / "hand", {("d", "s"): [3, 2], ("d", "t"): [4]})
    report = verify_pack(root, workers=0)
    assert report.ok, report.problems
    assert (report.samples, report.shards) == (9, 3)


@pytest.fixture
def copy(packed, tmp_path):
    dst = tmp_path / "pack"
    shutil.copytree(packed, dst)
    return dst


def _rewrite(shard, change):
    """Rewrite a shard with ``change(key, members) -> members or None (drop)``."""
    samples = [(s.key, s.fields) for s in iter_samples(shard)]
    with ShardWriter(shard) as w:
        for key, members in samples:
            new = change(key, dict(members))
            if new is not None:
                w.add(key, list(new.items()))
        w.commit()


def _problems(root) -> list[str]:
    return [str(p) for p in verify_pack(root, workers=0).problems]


def test_verify_finds_label_and_image_damage(copy):
    rows = read_pack(copy).manifest.to_pylist()
    a, b = rows[0], rows[1]
    assert a["shard"] == b["shard"]

    def change(key, members):
        if key == a["key"]:
            label = json.loads(members["json"])
            label["position"][0] += 1e-9  # verify compares poses bit for bit
            members["json"] = json.dumps(label).encode()
        if key == b["key"]:
            members["jpg"] = b"not a jpeg"
        return members

    _rewrite(copy / a["shard"], change)
    found = _problems(copy)
    assert any(a["key"] in p and "JSON position" in p for p in found)
    assert any(b["key"] in p and "sha256 differs" in p for p in found)
    assert any(b["key"] in p and "does not decode" in p for p in found)
    assert any("file sha256 differs from the manifest's shard index" in p for p in found)


def test_verify_finds_missing_extra_and_misplaced_samples(copy):
    rows = read_pack(copy).manifest.to_pylist()
    first = rows[0]
    _rewrite(copy / first["shard"], lambda k, m: None if k == first["key"] else m)
    last = rows[-1]
    early = next(r for r in rows if r["shard"] == last["shard"])
    with tarfile.open(copy / last["shard"], "a") as tar:
        for row in (last, early):  # a member repeated at once; a key again, not adjacent
            data = json.dumps({}).encode()
            info = tarfile.TarInfo(f"{row['key']}.json")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    (copy / rows[40]["shard"]).unlink()
    found = _problems(copy)
    assert any(first["key"] in p and "in the manifest but not in the shard" in p for p in found)
    assert any(last["key"] in p and "appears twice" in p for p in found)
    assert any(early["key"] in p and "appears twice" in p for p in found)
    assert any(f"{rows[40]['shard']}: shard file is missing" in p for p in found)


def test_verify_finds_registry_and_manifest_disagreements(copy):
    scenes = read_pack(copy).scenes.to_pylist()
    scenes[0]["n_train"] += 1
    scenes[1]["scene_id"] = 3  # now taken twice, and the manifests say 1
    write_table(copy / "scenes.parquet", scenes, SCENES_SCHEMA)
    manifest = copy / "manifests" / "cambridge-test.parquet"
    shutil.copy(manifest, copy / "manifests" / "cambridge-extra-test.parquet")
    found = _problems(copy)
    assert any("room00: n_train = 25, the manifests hold 24" in p for p in found)
    assert any("scene_id 3 is used by 2 scenes" in p for p in found)
    assert any("scene_id 1, scenes.parquet says 3" in p for p in found)
    assert any("should be named cambridge-test.parquet" in p for p in found)
    assert any("key also in manifests/cambridge-extra-test.parquet" in p
               or "key also in manifests/cambridge-test.parquet" in p for p in found)


def test_shard_writer_never_leaves_a_named_partial_shard(tmp_path):
    path = tmp_path / "s" / "train-000000.tar"
    with pytest.raises(RuntimeError), ShardWriter(path) as w:
        w.add("k", [("json", b"{}")])
        raise RuntimeError
    assert not path.exists() and not list(path.parent.iterdir())
    w = ShardWriter(path)
    w.add("k", [("json", b"{}")])
    sha, size = w.commit()
    assert size % 10240 == 0 and sha == hashlib.sha256(path.read_bytes()).hexdigest()
    with pytest.raises(ValueError, match="contains"):
        ShardWriter(tmp_path / "x.tar").add("a.b", [("json", b"{}")])


def test_verify_checks_the_recorded_offsets(copy):
    path = copy / "manifests" / "7scenes-train.parquet"
    table = read_table(path, MANIFEST_SCHEMA)
    rows = table.to_pylist()
    rows[2]["offset"] += 512  # points at the wrong bytes
    rows[3]["size"] -= 1
    write_table(path, rows, MANIFEST_SCHEMA, {k: v for k, v in table.schema.metadata.items()
                                               if k.startswith(b"msapr.s")})
    found = _problems(copy)
    for row in rows[2:4]:
        assert any(row["key"] in p and f"places the image at offset {row['offset']}, size "
                   f"{row['size']}" in p for p in found), found
    assert len(found) == 2


def _cut(path, n, tmp_path):
    """A copy of the file ``path`` with only its first ``n`` bytes."""
    out = tmp_path / f"cut-{n}.tar"
    out.write_bytes(path.read_bytes()[:n])
    return out


def test_a_sample_is_read_at_its_offset_whatever_its_name_length(tmp_path):
    """Offsets from the writer, the tar parsed from there: long names (GNU long-name
    members) and a label member that is missing or followed by an extra member."""
    from msapr.manifests import sample
    from msapr.manifests.shards import ShardReadError, read_image_at, read_sample_at
    from msapr.storage.reader import LocalSource

    long_key = "k" * 150
    path = tmp_path / "t.tar"
    with ShardWriter(path) as w:
        where = {}
        for key, members in (("a", [("jpg", b"\xff\xd8\xff1"), ("json", b"{}")]),
                             (long_key, [("png", b"\x89PNG\r\n\x1a\n2"), ("json", b"[1]")]),
                             ("c", [("jpg", b"\xff\xd8\xff3")]),
                             ("d", [("jpg", b"\xff\xd8\xff4"), ("json", b"{}"),
                                    ("txt", b"x")])):
            w.add(key, members)
            where[key] = w.last[members[0][0]]
        w.commit()
    src = LocalSource(path)
    got = {k: read_sample_at(src, k, *where[k]) for k in where}
    assert got["a"].fields == {"jpg": b"\xff\xd8\xff1", "json": b"{}"}
    assert got[long_key].fields == {"png": b"\x89PNG\r\n\x1a\n2", "json": b"[1]"}
    assert got["c"].fields == {"jpg": b"\xff\xd8\xff3"}  # the label is missing
    assert set(got["d"].fields) == {"jpg", "json", "txt"} and got["d"].fields["txt"] == b""
    with pytest.raises(ShardReadError, match=r"places sample 'd' .*the tar member there is "
                                             r"'a.jpg' \(4 bytes\)"):
        read_sample_at(src, "d", *where["a"])
    with pytest.raises(ShardReadError, match="ends before sample"):
        read_sample_at(src, "z", 10 ** 6, 4)
    # Image only (a stream past its verified epoch): the same image, the same header checks.
    for k in where:
        image = read_image_at(src, k, *where[k]).fields
        assert image == {e: b for e, b in got[k].fields.items() if e in ("jpg", "png")}
        assert sample.check_image_member(k, image) is None
    assert "not d's image" in sample.check_image_member("d", {"txt": b"x"})
    with pytest.raises(ShardReadError, match=r"places sample 'd' .*'a.jpg' \(4 bytes\)"):
        read_image_at(src, "d", *where["a"])
    with pytest.raises(ShardReadError, match="ends before sample"):
        read_image_at(src, "z", 10 ** 6, 4)
    offset, size = where["c"]
    with pytest.raises(ShardReadError, match="ends inside sample 'c'"):
        read_image_at(LocalSource(_cut(path, offset + 2, tmp_path)), "c", offset, size)


def test_stock_webdataset_reads_a_packed_shard(packed):
    import webdataset as wds

    rows = read_pack(packed).manifest.to_pylist()
    shard = rows[0]["shard"]
    want = [r["key"] for r in rows if r["shard"] == shard]
    got = [s["__key__"] for s in wds.WebDataset(str(packed / shard), shardshuffle=False)]
    assert got == want
