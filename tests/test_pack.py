"""`pack`: round trip against the readers, exact counts, byte-for-byte determinism, stable
scene ids, key rules, every bad input under both policies, the lock, and a real kill + resume.

Data: the session's rendered datasets (tests/conftest.py: 2 scenes x 3 sequences x 12 frames,
64x48 PNG, in 7Scenes and Cambridge layout), packed at ``--resize-short 32``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import textwrap
import time
import zipfile
from collections import Counter, defaultdict
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from msapr.config.errors import MsaprError
from msapr.manifests.images import resized_size
from msapr.manifests.io import NotAPackError, read_pack, read_rejects
from msapr.manifests.sample import sample_key
from msapr.manifests.staging import PackLock, PackLockedError
from msapr.manifests.verify import verify_pack
from msapr.pipeline.encode import EncodeSpec, encode_image
from msapr.pipeline.pack import PackOptions, pack
from msapr.pipeline.sources import SourceOptions, load_source
from msapr.pipeline.sources.base import Record, SourceResult
from msapr.storage import atomic
from PIL import Image

OPTS = PackOptions(resize_short=32, shard_samples=5, workers=0)
N = 72  # records per synth dataset: 2 scenes x 3 sequences x 12 frames


def tree(d: Path) -> dict[str, str]:
    """sha256 of every file under ``d``, by relative path (hidden state included)."""
    return {
        p.relative_to(d).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(d).rglob("*"))
        if p.is_file()
    }


def shard_samples(path: Path) -> dict[str, dict[str, bytes]]:
    out: dict[str, dict[str, bytes]] = defaultdict(dict)
    with tarfile.open(path) as tar:
        for m in tar.getmembers():
            key, _, ext = m.name.partition(".")
            out[key][ext] = tar.extractfile(m).read()
    return out


@pytest.fixture(scope="module")
def packed_7scenes(tmp_path_factory, synth_7scenes):
    """synth_7scenes packed with two worker processes (the pool path)."""
    out = tmp_path_factory.mktemp("pack") / "p"
    report = pack(out, [str(synth_7scenes)], PackOptions(resize_short=32, shard_samples=5,
                                                          workers=2))
    return out, report


# ----------------------------------------------------------------------------- round trip


def test_round_trip_every_sample_equals_its_record(packed_7scenes, synth_7scenes):
    out, report = packed_7scenes
    records = load_source(str(synth_7scenes)).records
    scenes, manifest = read_pack(out)
    rows = {r["source"]: r for r in manifest.to_pylist()}
    assert len(rows) == manifest.num_rows == len(records) == N
    assert report.datasets[0].samples == {"train": 48, "test": 24}
    assert report.datasets[0].encoded == N and report.datasets[0].rejects == 0
    for rec in records:
        row = rows[rec.source]
        assert row["position"] == list(rec.position)  # exact, float64
        assert row["orientation"] == list(rec.orientation)
        assert (row["dataset"], row["scene"], row["split"], row["seq"]) == (
            rec.dataset, rec.scene, rec.split, rec.seq)
        assert (row["width"], row["height"]) == (43, 32)  # 64x48 -> short side 32
    # every sample's JSON in its shard is the manifest row; image bytes match the sha256
    by_shard = defaultdict(list)
    for row in rows.values():
        by_shard[row["shard"]].append(row)
    for shard, shard_rows in by_shard.items():
        assert re.fullmatch(r"shards/7scenes/room0[01]/(train|test)-\d{6}\.tar", shard)
        got = shard_samples(out / shard)
        assert set(got) == {r["key"] for r in shard_rows}
        for r in shard_rows:
            label = json.loads(got[r["key"]]["json"])
            assert label == {k: r[k] for k in label}
            assert set(label) == {"dataset", "scene", "scene_id", "split", "seq", "position",
                                  "orientation", "width", "height", "source"}
            assert hashlib.sha256(got[r["key"]]["jpg"]).hexdigest() == r["sha256"]
            assert Image.open(io.BytesIO(got[r["key"]]["jpg"])).size == (43, 32)
    # registry: counts and position stats over the training samples
    reg = {r["scene"]: r for r in scenes.to_pylist()}
    assert {s: (r["scene_id"], r["n_train"], r["n_test"]) for s, r in reg.items()} == {
        "room00": (0, 24, 12), "room01": (1, 24, 12)}
    train = [r["position"] for r in rows.values() if r["scene"] == "room00"
             and r["split"] == "train"]
    assert reg["room00"]["position_min"] == [min(p[i] for p in train) for i in range(3)]
    meta = pq.read_schema(out / "manifests" / "7scenes-train.parquet").metadata
    assert b"camera-to-world" in meta[b"msapr.pose_convention"]
    assert verify_pack(out, workers=0).ok


def test_keys_have_no_dot_are_unique_and_map_back(packed_7scenes):
    out, _ = packed_7scenes
    manifest = read_pack(out).manifest.to_pylist()
    keys = [r["key"] for r in manifest]
    assert len(set(keys)) == len(keys)
    for r in manifest:
        assert re.fullmatch(r"[A-Za-z0-9_-]+", r["key"])
        frame = Path(r["source"]).name.split(".")[0]  # frame-000003.color.png -> frame-000003
        assert r["key"] == f"7scenes_{r['scene']}_{r['seq']}_{frame}"
    assert sample_key("d", "s.1", "seq 1", "frame-000001.color") == "d_s-1_seq-1_frame-000001-color"


def test_shards_balanced_and_samples_permuted(packed_7scenes):
    out, _ = packed_7scenes
    manifest = read_pack(out).manifest.to_pylist()
    per_shard = Counter(r["shard"] for r in manifest)
    groups = defaultdict(list)
    for shard, n in per_shard.items():
        groups[shard.rsplit("-", 1)[0]].append(n)
    # 24 train samples, at most 5 per shard -> 5 shards of 5,5,5,5,4; 12 test -> 5,4,3? no: 4,4,4
    assert sorted(groups["shards/7scenes/room00/train"]) == [4, 5, 5, 5, 5]
    assert sorted(groups["shards/7scenes/room00/test"]) == [4, 4, 4]
    order = [r["source"] for r in manifest if r["scene"] == "room00" and r["split"] == "train"]
    assert order != sorted(order)  # a seeded permutation, not file order
    seqs = [r["seq"] for r in manifest if r["shard"] == "shards/7scenes/room00/train-000000.tar"]
    assert len(set(seqs)) > 1  # a shard mixes sequences


def test_shard_bytes_cap_makes_more_balanced_shards(tmp_path, synth_7scenes):
    small = PackOptions(resize_short=32, shard_samples=100, shard_bytes=8 * 4096, workers=0)
    pack(tmp_path / "p", [str(synth_7scenes)], small)
    manifest = read_pack(tmp_path / "p").manifest.to_pylist()
    counts = Counter(r["shard"] for r in manifest if r["scene"] == "room00"
                     and r["split"] == "train")
    assert len(counts) > 1 and max(counts.values()) - min(counts.values()) <= 1


# ----------------------------------------------------------------------------- determinism


def test_same_inputs_same_bytes_whatever_the_workers(tmp_path, packed_7scenes, synth_7scenes):
    out, _ = packed_7scenes
    pack(tmp_path / "again", [str(synth_7scenes)], OPTS)  # in-process instead of 2 workers
    assert tree(tmp_path / "again") == tree(out)
    other = PackOptions(resize_short=32, shard_samples=5, workers=0, seed=1)
    pack(tmp_path / "seed1", [str(synth_7scenes)], other)
    assert tree(tmp_path / "seed1") != tree(out)


def test_tar_members_have_fixed_metadata(packed_7scenes):
    out, _ = packed_7scenes
    with tarfile.open(out / "shards/7scenes/room00/train-000000.tar") as tar:
        members = tar.getmembers()
    assert [m.name.split(".")[1] for m in members[:2]] == ["jpg", "json"]  # adjacent pair
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in members} == {
        (0, 0, 0, "", "", 0o644)}


@pytest.mark.parametrize("fmt", ["png", "webp"])
def test_other_image_formats_are_deterministic(tmp_path, synth_cambridge, fmt):
    opts = PackOptions(resize_short=32, image_format=fmt, workers=0)
    pack(tmp_path / "a", [str(synth_cambridge)], opts)
    pack(tmp_path / "b", [str(synth_cambridge)], opts)
    assert tree(tmp_path / "a") == tree(tmp_path / "b")
    row = read_pack(tmp_path / "a").manifest.to_pylist()[0]
    data = shard_samples(tmp_path / "a" / row["shard"])[row["key"]][fmt]
    assert Image.open(io.BytesIO(data)).format == {"png": "PNG", "webp": "WEBP"}[fmt]


def test_zipped_scenes_pack_to_the_same_samples(tmp_path, synth_cambridge):
    zipped = tmp_path / "cambridge"
    zipped.mkdir()
    for scene in sorted(p for p in synth_cambridge.iterdir() if p.is_dir()):
        with zipfile.ZipFile(zipped / f"{scene.name}.zip", "w") as z:
            for f in sorted(scene.rglob("*")):
                z.write(f, f.relative_to(synth_cambridge).as_posix())
    pack(tmp_path / "from_zip", [str(zipped)], OPTS)
    pack(tmp_path / "from_dir", [str(synth_cambridge)], OPTS)
    cols = ["key", "shard", "sha256", "source", "position", "orientation"]
    a = read_pack(tmp_path / "from_zip").manifest.select(cols)
    b = read_pack(tmp_path / "from_dir").manifest.select(cols)
    assert a.equals(b)


# ----------------------------------------------------------------------------- scene ids


def test_ids_stable_when_adding_datasets_and_scenes(tmp_path, synth_7scenes, synth_cambridge):
    out = tmp_path / "p"
    only = SourceOptions(scenes=["room00"])
    pack(out, [str(synth_7scenes)], OPTS, only)
    before = tree(out)
    inode = {p: os.stat(out / p).st_ino for p in before if p.startswith("shards/")}
    pack(out, [str(synth_cambridge)], OPTS)
    after = tree(out)
    # the first dataset's files are untouched; the registry gained the new scenes
    assert {p: h for p, h in after.items() if "7scenes" in p} == {
        p: h for p, h in before.items() if "7scenes" in p}
    ids = {(r["dataset"], r["scene"]): r["scene_id"] for r in read_pack(out).scenes.to_pylist()}
    assert ids == {("7scenes", "room00"): 0, ("cambridge", "Plaza00"): 1,
                   ("cambridge", "Plaza01"): 2}
    # adding a scene to the first dataset: a new id, and room00's shards are not rewritten
    report = pack(out, [str(synth_7scenes)], OPTS)
    ids = {(r["dataset"], r["scene"]): r["scene_id"] for r in read_pack(out).scenes.to_pylist()}
    assert ids[("7scenes", "room00")] == 0 and ids[("7scenes", "room01")] == 3
    assert all(os.stat(out / p).st_ino == i for p, i in inode.items())
    assert report.datasets[0].encoded == N // 2
    # idempotent: packing the same sources again changes no byte, encodes nothing
    full = tree(out)
    report = pack(out, [str(synth_7scenes), str(synth_cambridge)], OPTS)
    assert tree(out) == full
    assert [d.encoded for d in report.datasets] == [0, 0]
    assert [d.scene_ids for d in report.datasets] == [
        {"room00": 0, "room01": 3}, {"Plaza00": 1, "Plaza01": 2}]
    assert verify_pack(out, workers=0).ok


def test_changed_options_repack_the_dataset(tmp_path, synth_cambridge):
    out = tmp_path / "p"
    pack(out, [str(synth_cambridge)], OPTS)
    report = pack(out, [str(synth_cambridge)], PackOptions(resize_short=24, workers=0))
    assert report.datasets[0].encoded == N
    sizes = {(r["width"], r["height"]) for r in read_pack(out).manifest.to_pylist()}
    assert sizes == {(32, 24)}
    assert verify_pack(out, workers=0).ok  # old shard files (more of them) are gone


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def damaged(tmp_path, synth_7scenes):
    """A copy of synth_7scenes with a truncated, a garbage and a missing image (room01)."""
    root = tmp_path / "7scenes"
    shutil.copytree(synth_7scenes, root)
    seq = root / "room01" / "seq-01"
    truncated = seq / "frame-000001.color.png"
    truncated.write_bytes(truncated.read_bytes()[:200])
    (seq / "frame-000002.color.png").write_bytes(b"not an image at all")
    (seq / "frame-000003.color.png").unlink()
    return root


def test_bad_images_fail_and_nothing_becomes_visible(tmp_path, damaged, synth_cambridge):
    out = tmp_path / "p"
    pack(out, [str(synth_cambridge)], OPTS)
    before = tree(out)
    with pytest.raises(MsaprError, match=r"frame-00000[123]\.color\.png"):
        pack(out, [str(damaged)], OPTS)
    # the missing file is found by the reader; the others by decoding
    (damaged / "room01" / "seq-01" / "frame-000003.color.png").write_bytes(
        (damaged / "room01" / "seq-01" / "frame-000004.color.png").read_bytes())
    with pytest.raises(MsaprError, match=r"frame-00000[12].color.png: cannot decode image.*skip"):
        pack(out, [str(damaged)], OPTS)
    visible = {p: h for p, h in tree(out).items() if not p.startswith(".staging/")}
    assert visible == before


def test_bad_images_skipped_and_listed_in_rejects(tmp_path, damaged):
    out = tmp_path / "p"
    skip = PackOptions(resize_short=32, shard_samples=5, workers=0, on_error="skip")
    report = pack(out, [str(damaged)], skip, SourceOptions(on_error="skip"))
    rejects = read_rejects(out, "7scenes").to_pylist()
    assert sorted(r["source"] for r in rejects) == [
        f"room01/seq-01/frame-00000{i}.color.png" for i in (1, 2, 3)]
    reasons = {r["source"][-16:]: r["reason"] for r in rejects}
    assert "cannot decode image" in reasons["000001.color.png"]
    assert "cannot decode image" in reasons["000002.color.png"]
    assert "frame-000003.color.png" in reasons["000003.color.png"]
    assert report.datasets[0].rejects == 3
    manifest = read_pack(out).manifest.to_pylist()
    assert len(manifest) == N - 3
    assert not {r["source"] for r in rejects} & {r["source"] for r in manifest}
    assert read_pack(out).scenes.to_pylist()[1]["n_train"] == 24 - 3
    assert verify_pack(out, workers=0).ok
    # the rerun keeps every shard and the rejects
    again = pack(out, [str(damaged)], skip, SourceOptions(on_error="skip"))
    assert again.datasets[0].encoded == 0 and again.datasets[0].rejects == 3
    # a shard kept with rejects does not let --on-error fail pass
    seq = damaged / "room01" / "seq-01"
    (seq / "frame-000003.color.png").write_bytes((seq / "frame-000004.color.png").read_bytes())
    with pytest.raises(MsaprError, match="cannot decode image"):
        pack(out, [str(damaged)], OPTS)
    assert read_rejects(out, "7scenes").num_rows == 3  # the pack is as it was


def test_two_sources_of_one_dataset_name_are_refused(tmp_path, synth_7scenes):
    twin = tmp_path / "elsewhere" / "7scenes"
    shutil.copytree(synth_7scenes, twin)
    with pytest.raises(MsaprError, match="is dataset '7scenes' like"):
        pack(tmp_path / "p", [str(synth_7scenes), str(twin)], OPTS)


def _png(value: int, size=(6, 4)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, (value, 0, 0)).save(buf, "PNG")
    return buf.getvalue()


def _records(tmp_path: Path, frames: list[tuple[str, str]], poses=None) -> SourceResult:
    """Hand-made records of dataset 'hand', scene 's', one PNG per (seq, frame)."""
    recs = []
    for i, (seq, frame) in enumerate(frames):
        p = tmp_path / "img" / f"{i}.png"
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(_png(i))
        pos, q = (poses or {}).get(i, ((float(i), 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)))
        recs.append(Record("hand", "s", "train", seq, frame, pos, q, f"img/{i}.png", p))
    return SourceResult("hand", "table", tmp_path, recs)


def test_sanitised_key_collisions_are_told_apart(tmp_path):
    src = _records(tmp_path, [("a", "f.1"), ("a", "f-1"), ("a", "f2")])
    pack(tmp_path / "p", [src], OPTS)
    keys = sorted(r["key"] for r in read_pack(tmp_path / "p").manifest.to_pylist())
    assert len(set(keys)) == 3 and "hand_s_a_f2" in keys
    assert all(re.fullmatch(r"hand_s_a_f-1-[0-9a-f]{8}", k) for k in keys if k != "hand_s_a_f2")


@pytest.mark.parametrize(
    ("frames", "poses", "message"),
    [
        ([("a", "f1"), ("a", "f1")], None, "duplicate frame"),
        ([("a", "f1"), ("a", "f2")], {1: ((float("nan"), 0.0, 0.0), (1.0, 0, 0, 0))},
         "non-finite pose"),
        ([("a", "f1"), ("a", "f2")], {1: ((0.0, 0.0, 0.0), (0.5, 0, 0, 0))}, "unit quaternion"),
    ],
)
def test_bad_records_fail_or_are_skipped(tmp_path, frames, poses, message):
    with pytest.raises(MsaprError, match=message):
        pack(tmp_path / "p", [_records(tmp_path, frames, poses)], OPTS)
    skip = PackOptions(resize_short=32, workers=0, on_error="skip")
    pack(tmp_path / "q", [_records(tmp_path, frames, poses)], skip)
    assert read_pack(tmp_path / "q").manifest.num_rows == 1
    assert message in read_rejects(tmp_path / "q", "hand").column("reason")[0].as_py()


def test_unusable_names_and_directories_are_refused(tmp_path, synth_7scenes):
    bad = _records(tmp_path, [("a", "f1")])
    bad.dataset = "my data"
    with pytest.raises(MsaprError, match=r"dataset name 'my data'.*--name"):
        pack(tmp_path / "p", [bad], OPTS)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(MsaprError, match="not empty and not a msapr pack"):
        pack(tmp_path / "busy", [str(synth_7scenes)], OPTS)
    with pytest.raises(NotAPackError, match="not a msapr pack"):
        read_pack(tmp_path / "busy")


def test_encode_never_upscales_and_keeps_same_format_bytes():
    assert resized_size(640, 480, 256) == (341, 256)
    assert resized_size(480, 640, 256) == (256, 341)
    assert resized_size(200, 100, 256) == (200, 100)
    assert resized_size(640, 480, 0) == (640, 480)
    png = _png(7, (20, 10))
    assert encode_image(png, EncodeSpec(256, "png")).data == png  # nothing to do
    enc = encode_image(png, EncodeSpec(5, "jpg"))
    assert (enc.width, enc.height) == (10, 5)
    assert enc.sha256 == hashlib.sha256(enc.data).hexdigest()


# ----------------------------------------------------------------------------- lock, kill


def _python(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_second_pack_refused_then_stale_lock_taken_over(tmp_path, synth_cambridge):
    out = tmp_path / "p"
    out.mkdir()
    holder = _python(f"""
        import time
        from msapr.manifests.staging import PackLock
        with PackLock({str(out)!r}):
            print("locked", flush=True)
            time.sleep(60)
    """)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(PackLockedError, match=f"another `msapr pack`.*pid {holder.pid}"):
            pack(out, [str(synth_cambridge)], OPTS)
    finally:
        holder.kill()
        holder.wait()
    assert f"pid {holder.pid}" in (out / ".lock").read_text()  # a killed holder leaves it
    logs = []
    pack(out, [str(synth_cambridge)], OPTS, log=logs.append)
    assert any("stale lock" in m for m in logs)
    assert not (out / ".lock").exists()
    with PackLock(out), pytest.raises(PackLockedError):  # also refused within one process
        PackLock(out).__enter__()


SLOW_PACK = """
    import sys, time
    from msapr.manifests import shards
    from msapr.pipeline.pack import PackOptions, pack
    real_add = shards.ShardWriter.add
    def add(self, key, members):  # slow enough for the test to kill it mid-way
        time.sleep(0.05)
        real_add(self, key, members)
    shards.ShardWriter.add = add
    pack(sys.argv[1], [sys.argv[2]], PackOptions(resize_short=32, shard_samples=5, workers=2))
"""

DIE_IN_COMMIT = """
    import os, signal, sys
    from msapr.pipeline.pack import PackOptions, pack
    real_replace, moved = os.replace, []
    def replace(a, b):  # SIGKILL itself after 4 of the journal's shard renames
        if str(b).endswith(".tar") and "/.staging/" not in str(b):
            if len(moved) == 4:
                os.kill(os.getpid(), signal.SIGKILL)
            moved.append(b)
        real_replace(a, b)
    os.replace = replace
    pack(sys.argv[1], [sys.argv[2]], PackOptions(resize_short=32, shard_samples=5, workers=2))
"""

KILL_OPTS = PackOptions(resize_short=32, shard_samples=5, workers=2)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, synth_7scenes, synth_cambridge):
    """An uninterrupted pack of both datasets: what every interrupted one must end as."""
    out = tmp_path_factory.mktemp("reference") / "p"
    pack(out, [str(synth_cambridge), str(synth_7scenes)], KILL_OPTS)
    return tree(out)


def test_sigkill_while_staging_then_rerun_equals_an_uninterrupted_pack(
    tmp_path, synth_7scenes, synth_cambridge, reference
):
    out = tmp_path / "p"
    pack(out, [str(synth_cambridge)], KILL_OPTS)  # an existing dataset that must survive
    staged = out / ".staging" / "7scenes"
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(SLOW_PACK), str(out),
                             str(synth_7scenes)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while len(list(staged.rglob("*.done.json"))) < 3:
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the pack staged no shards in 120 s"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    finished = len(list(staged.rglob("*.done.json")))
    # being written (a temporary name), or renamed but not yet recorded as done (killed in
    # between)
    unfinished = sum(atomic.is_temp(p) for p in staged.rglob("*")) + sum(
        not p.with_name(p.name + ".done.json").exists() for p in staged.rglob("*.tar"))
    assert 3 <= finished < 16 and unfinished <= 1
    assert not (out / "shards" / "7scenes").exists()  # nothing of it visible
    assert [r["dataset"] for r in read_pack(out).scenes.to_pylist()] == ["cambridge"] * 2

    logs = []
    report = pack(out, [str(synth_7scenes)], KILL_OPTS, log=logs.append)
    assert report.datasets[0].reused == finished  # finished shards kept, not re-encoded
    assert any("discarded" in m for m in logs) == (unfinished == 1)
    assert tree(out) == reference
    assert verify_pack(out, workers=0).ok


def test_sigkill_during_commit_then_rerun_equals_an_uninterrupted_pack(
    tmp_path, synth_7scenes, synth_cambridge, reference
):
    out = tmp_path / "p"
    pack(out, [str(synth_cambridge)], KILL_OPTS)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(DIE_IN_COMMIT), str(out),
                           str(synth_7scenes)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert (out / ".staging" / "7scenes" / "commit.json").is_file()
    assert len(list((out / "shards" / "7scenes").rglob("*.tar"))) == 4  # half published
    with pytest.raises(NotAPackError, match="interrupted"):
        read_pack(out)
    logs = []
    report = pack(out, [str(synth_7scenes)], KILL_OPTS, log=logs.append)
    assert any("finishing the interrupted commit" in m for m in logs)
    assert report.datasets[0].encoded == 0
    assert tree(out) == reference
    assert verify_pack(out, workers=0).ok


# ----------------------------------------------------------------------------- CLI


def test_cli_pack_inspect_verify(tmp_path, synth_cambridge):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    runner = CliRunner(env={"COLUMNS": "200"})  # rich reads the width from COLUMNS
    out = tmp_path / "p"
    r = runner.invoke(app, ["pack", str(synth_cambridge), "--out", str(out), "--resize-short",
                            "32", "--shard-samples", "8", "--workers", "0"])
    assert r.exit_code == 0, r.output
    assert "detected format cambridge" in r.output and "cambridge" in r.output
    r = runner.invoke(app, ["inspect", str(out), "--json"])
    summary = json.loads(r.output)
    assert summary["totals"] == {"datasets": 1, "scenes": 2, "samples": N, "shards": 10,
                                 "bytes": summary["totals"]["bytes"]}
    split = summary["datasets"][0]["scenes"][0]["splits"]["train"]
    assert split["samples"] == 24 and split["shard_samples"] == [8, 8]
    assert split["image_sizes"] == {"43x32": 24}
    r = runner.invoke(app, ["inspect", str(out)])
    assert r.exit_code == 0 and "Plaza00" in r.output
    r = runner.invoke(app, ["verify", str(out), "--workers", "0"])
    assert r.exit_code == 0 and "OK" in r.output
    # damage: one flipped image byte, one extra sample, one stray shard
    row = read_pack(out).manifest.to_pylist()[0]
    shard = out / row["shard"]
    data = bytearray(shard.read_bytes())
    data[512 + 100] ^= 0xFF
    shard.write_bytes(bytes(data))
    other = out / "shards" / "cambridge" / "Plaza01" / "train-000000.tar"
    with tarfile.open(other, "a") as tar:
        info = tarfile.TarInfo("intruder.json")
        info.size = 2
        tar.addfile(info, io.BytesIO(b"{}"))
    (out / "shards" / "cambridge" / "stray.tar").write_bytes(b"")
    r = runner.invoke(app, ["verify", str(out), "--workers", "0"])
    assert r.exit_code == 1
    for text in ("image sha256 differs", "intruder", "no manifest lists", "FAILED"):
        assert text in r.output, r.output
    r = runner.invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code != 0
