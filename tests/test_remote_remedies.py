"""Remedies that remedy, in object storage (issue 35, item 4): an object changed in the
bucket is uploaded again by the command its error names (``pack --out URL
--check-remote``; one whose size changed by any rerun); a cached shard that is truncated or
damaged on local disk is fetched again and the run goes on; a copy the cache cannot replace
is named as the cache's, a bad object as the bucket's.

On loopback only: the moto S3 server behind ``test_remote``'s counting proxy.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import test_faults
import test_remote
from msapr.manifests.io import read_manifests, read_shard_index
from msapr.pipeline.decode import ShardError
from test_remote import cfg, run

# Fixtures shared with the modules that define them (found by name in this namespace).
cli = test_faults.cli
s3_server, s3, bucket_pack = test_remote.s3_server, test_remote.s3, test_remote.bucket_pack

ONCE = dict(mode="once", part="all", split="test")


def _shard(pack: Path) -> tuple[str, dict]:
    """A test shard of ``pack`` and its shard index entry."""
    index = read_shard_index(pack / "manifests" / "7scenes-test.parquet")
    return sorted(index.items())[0]


def _pack_to(cli, s3, source: Path, name: str, stage: Path, *extra: str):
    url = f"s3://msapr-test/{name}"
    r = cli("pack", source, "--out", url, "--stage", stage, "--workers", "0",
            "--storage-option", f"endpoint_url={s3.endpoint}", *extra)
    assert r.code == 0, r.err
    return url, r


def _verify(cli, s3, url: str):
    return cli("verify", url, "--workers", "0", "--quiet", "--storage-option",
               f"endpoint_url={s3.endpoint}")


# ----------------------------------------------------------------------------- the bucket


def test_a_tampered_object_is_uploaded_again_by_the_command_its_error_names(
        cli, s3, synth_7scenes, tmp_path):
    stage = tmp_path / "stage"
    url, _ = _pack_to(cli, s3, synth_7scenes, "tampered", stage)
    rel, _ = _shard(stage)
    key = f"msapr-test/tampered/{rel}"
    data = bytearray(s3.fs.cat_file(key))
    data[len(data) // 2] ^= 0xFF  # same size, another sha256
    s3.fs.pipe_file(key, bytes(data))
    assert _verify(cli, s3, url).code == 1
    for cache in ({}, {"cache_dir": str(tmp_path / "c")}):  # streamed or cached: one remedy
        with pytest.raises(ShardError, match="--check-remote"):
            run([url], cfg(s3, **cache), **ONCE)
    _pack_to(cli, s3, synth_7scenes, "tampered", stage)  # the size alone cannot tell
    assert _verify(cli, s3, url).code == 1
    _, r = _pack_to(cli, s3, synth_7scenes, "tampered", stage, "--check-remote")
    assert f"{url}/{rel}" in r.err and "uploading it again" in r.err, r.err
    assert _verify(cli, s3, url).code == 0
    s3.reset()
    _pack_to(cli, s3, synth_7scenes, "tampered", stage, "--check-remote")
    assert s3.proxy.requests(method="PUT") == []  # nothing else was wrong


def test_an_object_of_another_size_is_uploaded_again_by_any_rerun(cli, s3, synth_7scenes,
                                                                  tmp_path):
    stage = tmp_path / "stage"
    url, _ = _pack_to(cli, s3, synth_7scenes, "shortened", stage)
    rel, _ = _shard(stage)
    key = f"msapr-test/shortened/{rel}"
    s3.fs.pipe_file(key, s3.fs.cat_file(key)[:-100])
    _, r = _pack_to(cli, s3, synth_7scenes, "shortened", stage)
    assert "uploading it again" in r.err, r.err
    assert _verify(cli, s3, url).code == 0


def test_check_remote_needs_a_url(cli, synth_7scenes, tmp_path):
    cli("pack", synth_7scenes, "--out", tmp_path / "p", "--check-remote").refused(
        "--check-remote")


# ----------------------------------------------------------------------------- the cache


def _cached(cache: Path, sha256: str) -> Path:
    return cache / "shards" / f"{sha256}.tar"


def test_a_truncated_cached_shard_is_fetched_again(s3, packed, bucket_pack, tmp_path):
    config = cfg(s3, cache_dir=str(tmp_path / "c"))
    want = run([packed], cfg(), **ONCE)
    assert run([bucket_pack], config, **ONCE) == want
    rel, entry = _shard(packed)
    copy = _cached(tmp_path / "c", entry["sha256"])
    copy.write_bytes(copy.read_bytes()[:1000])
    s3.reset()
    assert run([bucket_pack], config, **ONCE) == want
    assert len(s3.proxy.requests(rel, "GET")) >= 1  # fetched again, nothing else
    assert copy.stat().st_size == entry["bytes"]


@pytest.mark.parametrize("verify", ["never", "always"])
def test_a_damaged_cached_shard_is_fetched_again_once(s3, packed, bucket_pack, tmp_path,
                                                      verify):
    config = cfg(s3, cache_dir=str(tmp_path / "c"), verify=verify)
    want = run([packed], cfg(), **ONCE)
    assert run([bucket_pack], config, **ONCE) == want
    rel, entry = _shard(packed)
    row = next(r for r in read_manifests(packed, splits=["test"]).to_pylist()
               if r["shard"] == rel)
    copy = _cached(tmp_path / "c", entry["sha256"])
    data = bytearray(copy.read_bytes())
    at = row["offset"] - 512 if verify == "never" else row["offset"] + 20
    data[at:at + 8] = b"\xff" * 8  # its tar header, or (verified) its image bytes
    copy.write_bytes(bytes(data))
    assert run([bucket_pack], config, **ONCE) == want
    assert copy.read_bytes() == (packed / rel).read_bytes()


def test_a_cached_copy_that_cannot_be_replaced_names_the_cache(s3, packed, bucket_pack,
                                                               tmp_path, monkeypatch):
    cache = tmp_path / "c"
    config = cfg(s3, cache_dir=str(cache))
    run([bucket_pack], config, **ONCE)
    _, entry = _shard(packed)
    copy = _cached(cache, entry["sha256"])
    copy.write_bytes(copy.read_bytes()[:1000])
    real = Path.unlink

    def refuse(self, missing_ok=False):
        if self == copy:
            raise PermissionError(13, "Permission denied", str(self))
        real(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", refuse)
    with pytest.raises(ShardError, match=rf"cached copy {copy} is damaged and cannot be "
                                         r"replaced .*data\.cache_dir"):
        run([bucket_pack], config, **ONCE)


def test_a_bad_object_behind_a_damaged_copy_is_the_buckets(s3, packed, tmp_path):
    url = s3.upload(packed, "both-bad")
    config = cfg(s3, cache_dir=str(tmp_path / "c"))
    run([url], config, **ONCE)
    rel, entry = _shard(packed)
    copy = _cached(tmp_path / "c", entry["sha256"])
    copy.write_bytes(copy.read_bytes()[:1000])
    key = f"msapr-test/both-bad/{rel}"
    data = bytearray(s3.fs.cat_file(key))
    data[len(data) // 2] ^= 0xFF
    s3.fs.pipe_file(key, bytes(data))
    with pytest.raises(ShardError, match=rf"{url}/{rel}: its sha256 .*--check-remote"):
        run([url], config, **ONCE)
    shutil.rmtree(tmp_path / "c")


@pytest.mark.parametrize("cached", [False, True])
def test_a_pack_malformed_itself_is_blamed_on_the_pack(s3, packed, tmp_path, cached):
    """The bucket holds what was packed: the error says to re-pack, not to upload again."""
    import pyarrow.parquet as pq

    pack = tmp_path / "pack"
    shutil.copytree(packed, pack)
    path = pack / "manifests" / "7scenes-test.parquet"
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[0]["offset"] += 512  # the manifest places the image where it is not
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
    url = s3.upload(pack, f"malformed-{cached}")
    extra = {"cache_dir": str(tmp_path / "c")} if cached else {}
    with pytest.raises(ShardError, match="re-pack the data") as e:
        run([url], cfg(s3, **extra), **ONCE)
    assert "--check-remote" not in str(e.value)
