"""Packs in object storage and on web servers, on loopback only: a moto S3 server (behind a
proxy that counts requests and injects faults), Python's http.server and ``pipe:``.

What is shown: a pack read from the bucket gives the same keys in the same order and the
same ``state_dict`` as read locally (2 workers, 2 torchrun ranks, local and remote packs
mixed); cut connections and 503s lose and repeat nothing; a corrupted object is named (and
skipped under ``on_error=skip``); an epoch with a warm cache makes no request; a pack
written to the bucket equals a local pack byte for byte, and rerunning uploads nothing.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto")

from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig
from msapr.manifests.io import read_manifests, read_pack
from msapr.pipeline.decode import ShardError
from msapr.pipeline.stream import SceneStream
from msapr.storage.cache import ShardCache
from msapr.storage.remote import RemotePath, StorageError, location
from remote_servers import FaultProxy, http_server, moto_server
from stream_packs import write_pack

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
               "AWS_DEFAULT_REGION": "us-east-1"}


class S3:
    """The bucket server, the proxy in front of it, and helpers for the tests."""

    def __init__(self, upstream: tuple[str, int]):
        import s3fs

        self.upstream = f"http://{upstream[0]}:{upstream[1]}"
        self.proxy = FaultProxy(upstream)
        self.endpoint = self.proxy.start()
        self.options = {"endpoint_url": self.endpoint}
        # Set-up and checks go to the server directly, not through the proxy.
        self.fs = s3fs.S3FileSystem(endpoint_url=self.upstream)
        if not self.fs.exists("msapr-test"):  # moto's buckets outlive a server in-process
            self.fs.mkdir("msapr-test")

    def upload(self, local: Path, name: str) -> str:
        self.fs.put(f"{local}/", f"msapr-test/{name}/", recursive=True)
        self.fs.invalidate_cache()
        return f"s3://msapr-test/{name}"

    def reset(self) -> None:
        self.proxy.plan = None
        self.proxy.log.clear()


@pytest.fixture(scope="session")
def s3_server():
    saved = {k: os.environ.get(k) for k in CREDENTIALS}
    os.environ.update(CREDENTIALS)
    try:
        with moto_server() as upstream:
            s3 = S3(upstream)
            yield s3
            s3.proxy.stop()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def s3(s3_server):
    s3_server.reset()
    yield s3_server
    s3_server.reset()


@pytest.fixture(scope="session")
def bucket_pack(s3_server, packed):
    """``packed`` (msapr pack: 4 scenes, 144 samples in 20 shards, with a shard index) in the
    bucket."""
    return s3_server.upload(packed, "packed")


def cfg(s3: S3 | None = None, **kw) -> DataConfig:
    """Settings of the tests' streams: in-process unless ``workers`` is given (a worker
    count changes the data order, so local and remote runs compare at the same count)."""
    base = {"workers": 0, "shuffle_buffer": 16, "val_fraction": 0.1, "io_retries": 4,
            "storage_options": s3.options if s3 else {}}
    return DataConfig(**{**base, **kw})


def run(packs, config: DataConfig, batches: int | None = None, **kw) -> tuple[list, dict]:
    """Keys of the first ``batches`` batches (all of one loader when None) and the state."""
    s = SceneStream(packs, config, **{"batch_size": 4, "seed": 3, "image_size": 32, **kw})
    keys = []
    for i, batch in enumerate(s.loader()):
        keys += batch["key"]
        if batches is not None and i + 1 == batches:
            break
    return keys, s.state_dict()


# ----------------------------------------------------------------------------- same data


def test_bucket_gives_the_local_keys_order_and_state(s3, packed, bucket_pack, tmp_path):
    local = run([packed], cfg(workers=2), 9)
    assert run([bucket_pack], cfg(s3, workers=2), 9) == local  # streamed, no cache
    assert run([bucket_pack], cfg(s3, workers=2, cache_dir=str(tmp_path / "c")), 9) == local
    once = run([packed], cfg(), mode="once", part="all", split="test")
    assert run([bucket_pack], cfg(s3), mode="once", part="all", split="test") == once
    # A resumed stream reading the bucket continues the local one exactly.
    s = SceneStream([bucket_pack], cfg(s3, workers=2), batch_size=4, seed=3, image_size=32)
    s.load_state_dict(run([packed], cfg(workers=2), 4)[1])
    rest = [k for _, b in zip(range(5), s.loader(), strict=False) for k in b["key"]]
    assert rest == local[0][16:]


def test_local_and_remote_packs_mixed_in_one_run(s3, packed, tmp_path):
    other = write_pack(tmp_path / "beta", {("beta", "x"): [15, 15]}, size=lambda i: (64, 48))
    url = s3.upload(other, "beta")
    both_local = run([packed, other], cfg(), 8)
    assert run([packed, url], cfg(s3), 8) == both_local
    assert run([url, packed], cfg(s3), 8)[0] == both_local[0]  # pack order does not matter


@pytest.mark.slow
def test_two_torchrun_ranks_read_the_bucket_like_local(s3, packed, bucket_pack, tmp_path):
    script = tmp_path / "rank.py"
    script.write_text(textwrap.dedent("""
        import json, os, sys
        from msapr.config.run import DataConfig
        from msapr.pipeline.stream import SceneStream
        pack, out, endpoint, cache = sys.argv[1:5]
        cfg = DataConfig(workers=2, shuffle_buffer=16, val_fraction=0.1, cache_dir=cache,
                         storage_options={"endpoint_url": endpoint})
        s = SceneStream([pack], cfg, batch_size=4, seed=3, image_size=32,
                        rank=int(os.environ["RANK"]), world_size=int(os.environ["WORLD_SIZE"]),
                        mode="epoch")
        keys = [k for b in s.loader() for k in b["key"]]
        with open(f"{out}/rank{os.environ['RANK']}.json", "w") as f:
            json.dump({"keys": keys, "state": s.state_dict()}, f)
    """))
    cache = tmp_path / "node-cache"  # shared by both ranks and their workers
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                    "--master-port", "0", str(script), bucket_pack, str(tmp_path), s3.endpoint,
                    str(cache)], check=True, capture_output=True, timeout=300)
    for rank in range(2):
        got = json.loads((tmp_path / f"rank{rank}.json").read_text())
        want = run([packed], cfg(workers=2), rank=rank, world_size=2, mode="epoch")
        assert (got["keys"], got["state"]) == (want[0], want[1])
    # Each shard the two ranks read was downloaded once, whole, and checked.
    shards = {s.path.split("?")[0] for s in s3.proxy.requests("/shards/", "GET")}
    assert len(shards) == len(s3.proxy.requests("/shards/", "GET"))
    assert sorted(p.name for p in (cache / "shards").iterdir())


# ----------------------------------------------------------------------------- the cache


def test_warm_cache_epoch_makes_no_requests(s3, packed, bucket_pack, tmp_path):
    config = cfg(s3, workers=2, cache_dir=str(tmp_path / "c"))  # workers share the cache
    s = SceneStream([bucket_pack], config, batch_size=4, seed=3, image_size=32, mode="epoch")
    first = [k for b in s.loader() for k in b["key"]]
    assert s3.proxy.requests("/shards/", "GET")
    # An epoch need not visit every shard; once every one has been read, none is fetched.
    run([bucket_pack], dataclasses.replace(config, workers=0), mode="once", part="all")
    seen = len(s3.proxy.log)
    second = [k for b in s.loader() for k in b["key"]]
    assert len(s3.proxy.log) == seen  # not one request, of any kind
    local = SceneStream([packed], cfg(workers=2), batch_size=4, seed=3, image_size=32,
                        mode="epoch")
    assert [first, second] == [[k for b in local.loader() for k in b["key"]] for _ in "12"]


def _fetch(args):
    root, url, options, sha, size = args
    src = ShardCache(root).open(RemotePath(url, "", options), sha, size)
    return src.read(0, size)


def test_cache_downloads_once_for_concurrent_processes_and_evicts_lru(s3, bucket_pack, packed,
                                                                      tmp_path):
    from msapr.manifests.io import read_shard_index

    index = read_shard_index(packed / "manifests" / "7scenes-train.parquet")
    (rel, entry), *others = sorted(index.items())
    url = f"{bucket_pack}/{rel}"
    with multiprocessing.get_context("fork").Pool(4) as pool:
        got = pool.map(_fetch, [(tmp_path / "c", url, s3.options, entry["sha256"],
                                 entry["bytes"])] * 4)
    assert all(g == (packed / rel).read_bytes() for g in got)
    assert len(s3.proxy.requests(rel, "GET")) == 1  # one download, shared
    # LRU: a cap of about two shards keeps the two used last.
    cache = ShardCache(tmp_path / "lru", max_bytes=2 * entry["bytes"] + 1)
    used = [(rel, entry), *others[:3]]
    for r, e in used:
        cache.open(location(f"{bucket_pack}/{r}", s3.options), e["sha256"], e["bytes"]).close()
    cache.open(location(f"{bucket_pack}/{used[2][0]}", s3.options), used[2][1]["sha256"],
               used[2][1]["bytes"]).close()  # touched: now the most recent
    cache.open(location(f"{bucket_pack}/{rel}", s3.options), entry["sha256"],
               entry["bytes"]).close()  # fetched again, evicts the oldest
    kept = {p.stem for p in (tmp_path / "lru" / "shards").iterdir()}
    assert kept == {used[2][1]["sha256"], entry["sha256"]}


# ----------------------------------------------------------------------------- faults


def _flaky(every_cut: int, every_503: int, cut_at: int = 700):
    def plan(method, path, headers, n):
        if method != "GET" or "/shards/" not in path:
            return None
        if n % every_503 == 1:
            return ("status", 503)
        if n % every_cut == 0:
            return ("cut", cut_at)  # the headers and part of the body, then the cut
        return None

    return plan


@pytest.mark.parametrize("cached", [False, True])
def test_cut_connections_and_503s_lose_nothing(s3, packed, bucket_pack, tmp_path, cached):
    local = run([packed], cfg(), 12)
    s3.proxy.plan = _flaky(every_cut=3, every_503=4)
    extra = {"cache_dir": str(tmp_path / "c")} if cached else {}
    assert run([bucket_pack], cfg(s3, **extra), 12) == local
    faults = [s.fault for s in s3.proxy.log if s.fault]
    assert {f[0] for f in faults} == {"cut", "status"}


def test_a_broken_range_read_resumes_at_the_sample(monkeypatch):
    """The unit the stream relies on: a range that breaks is asked for again from the same
    byte (the sample being read), never from the start of the shard or past it."""
    from msapr.storage import remote
    from msapr.storage.reader import RangeSource

    data = bytes(range(256)) * 64
    asked = []

    class Flaky:
        calls = 0

        def cat_file(self, path, start=None, end=None):
            asked.append((start, end))
            Flaky.calls += 1
            if Flaky.calls in (2, 3):
                raise ConnectionResetError("connection reset by peer")
            return data[start:end]

    monkeypatch.setattr(remote.RemotePath, "_fs", lambda self: (Flaky(), "b/x"))
    src = RangeSource(RemotePath("s3://b/x"), len(data), chunk=4096,
                      retry=remote.Retry(attempts=5, base=0.001))
    out = b"".join(src.read(at, 1000) for at in range(0, len(data), 1000))
    assert out == data
    assert asked[:4] == [(0, 4096), (4000, 8096), (4000, 8096), (4000, 8096)]


def test_corrupted_object_is_named_and_skipped_under_skip(s3, packed, tmp_path):
    url = s3.upload(packed, "corrupt")
    rows = read_manifests(packed, splits=["test"]).to_pylist()
    row = rows[0]
    data = bytearray((packed / row["shard"]).read_bytes())
    data[row["offset"] + 20] ^= 0xFF  # inside an image: same size, another sha256
    s3.fs.pipe_file(f"msapr-test/corrupt/{row['shard']}", bytes(data))
    args = dict(mode="once", part="all", split="test")
    with pytest.raises(ShardError, match=rf"corrupt/{row['shard']}.*differ from the manifest's "
                                         "sha256"):
        run([url], cfg(s3), **args)
    with pytest.raises(ShardError, match=rf"s3://msapr-test/corrupt/{row['shard']}: its sha256 "
                                         r"is \w+, the pack's shard index says"):
        run([url], cfg(s3, cache_dir=str(tmp_path / "c")), **args)
    s = SceneStream([url], cfg(s3, cache_dir=str(tmp_path / "c"), on_error="skip"),
                    batch_size=4, image_size=32, **args)
    keys = [k for b in s.loader() for k in b["key"]]
    in_shard = {r["key"] for r in rows if r["shard"] == row["shard"]}
    assert set(keys) == {r["key"] for r in rows} - in_shard
    assert len(s.skipped) == len(in_shard) and "sha256" in s.skipped[0]


def test_permanent_errors_name_the_url_and_what_to_check(s3, packed, tmp_path):
    url = s3.upload(packed, "gone")
    shard = read_manifests(packed, splits=["test"]).to_pylist()[0]["shard"]
    s3.fs.rm_file(f"msapr-test/gone/{shard}")
    args = dict(mode="once", part="all", split="test")
    with pytest.raises(ShardError, match=rf"gone/{shard}.*does not exist \(404\)"):
        run([url], cfg(s3), **args)
    s3.proxy.plan = lambda m, p, h, n: ("status", 403) if "scenes.parquet" in p else None
    with pytest.raises(StorageError, match=r"scenes.parquet.*access denied \(403\); check the "
                                           "credentials"):
        run([url], cfg(s3), **args)
    s3.proxy.plan = None
    with pytest.raises(MsaprError, match=r"not a msapr pack"):
        run(["s3://msapr-test/nothing-here"], cfg(s3))


def test_missing_protocol_package_names_the_extra():
    try:
        import gcsfs  # noqa: F401
    except ImportError:
        with pytest.raises(MsaprError, match=r"gcsfs, which is not installed.*msapr\[gcs\]"):
            read_pack("gs://bucket/pack")
    else:
        pytest.skip("gcsfs is installed")


def test_storage_options_with_secrets_are_refused():
    with pytest.raises(MsaprError, match=r"storage_options.secret.*environment"):
        DataConfig(storage_options={"secret": "x"}).validate()
    DataConfig(storage_options={"endpoint_url": "http://h", "anon": True}).validate()


def test_a_saved_runs_redacted_credential_is_never_sent():
    from msapr.config.redact import REDACTED

    saved = {"endpoint_url": "http://h", "client_kwargs": {"headers": {"Authorization":
                                                                       REDACTED}}}
    with pytest.raises(MsaprError, match=r"data\.storage_options\.client_kwargs\.headers\."
                       r"Authorization is '<redacted>'.*give it again"):
        location("s3://bucket/pack", saved)
    assert location("/local/pack", saved) == Path("/local/pack")  # options unused there


def test_a_remote_manifest_cannot_name_a_shard_outside_its_url(packed, tmp_path):
    """A ``../`` shard of a pack on a web server is refused before any request leaves the
    pack's URL prefix."""
    import pyarrow.parquet as pq
    from msapr.manifests.io import manifest_paths
    from msapr.pipeline.selection import select

    web = tmp_path / "web"
    shutil.copytree(packed, web / "pack")
    shutil.copytree(packed, web / "other")
    path = next(p for p in manifest_paths(web / "pack") if p.name.endswith("-test.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[0]["shard"] = "../other/" + rows[0]["shard"]
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), path)
    with http_server(str(web)) as (host, port):
        with pytest.raises(MsaprError, match=r"outside the pack .*tampered"):
            select([f"http://{host}:{port}/pack"], cfg(), "test", "all")


def test_a_resumed_run_may_read_its_packs_another_way():
    """A requeued job may find another endpoint or cache disk; what a step computes may not
    change."""
    from msapr.config.run import preset
    from msapr.config.structured import merge
    from msapr.train.resume import check_resume_config

    saved = preset("tiny")
    moved = merge(saved, {"data": {"cache_dir": "/local/nvme", "cache_max_gb": 5.0,
                                   "io_retries": 2,
                                   "storage_options": {"endpoint_url": "http://h:9000"}}})
    assert check_resume_config(saved, moved) is moved
    with pytest.raises(MsaprError, match=r"cannot change train\.lr"):
        check_resume_config(saved, merge(moved, {"train": {"lr": 0.5}}))


# ----------------------------------------------------------------------------- writing


def _bucket_files(s3: S3, name: str) -> dict[str, bytes]:
    s3.fs.invalidate_cache()
    root = f"msapr-test/{name}/"
    return {p[len(root):]: s3.fs.cat_file(p) for p in s3.fs.find(root)}


def _local_files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_pack_to_the_bucket_equals_a_local_pack(s3, tmp_path, synth_7scenes, synth_cambridge):
    from msapr.pipeline.pack import PackOptions, pack

    opts = PackOptions(resize_short=32, shard_samples=8, workers=0)
    url = "s3://msapr-test/written"
    pack(url, [str(synth_7scenes)], opts, stage=tmp_path / "stage",
         storage_options=s3.options)
    pack(tmp_path / "local", [str(synth_7scenes)], opts)
    assert _bucket_files(s3, "written") == _local_files(tmp_path / "local")
    # A reader of the bucket sees what a reader of the local pack sees.
    assert run([url], cfg(s3), 6) == run([tmp_path / "local"], cfg(), 6)
    # Rerunning uploads nothing; adding a dataset keeps the scene ids, as locally, and
    # uploads its shards and the tables only.
    s3.reset()
    pack(url, [str(synth_7scenes)], opts, stage=tmp_path / "stage", storage_options=s3.options)
    assert s3.proxy.requests(method="PUT") == []
    pack(url, [str(synth_cambridge)], opts, stage=tmp_path / "stage",
         storage_options=s3.options)
    pack(tmp_path / "local", [str(synth_cambridge)], opts)
    assert _bucket_files(s3, "written") == _local_files(tmp_path / "local")
    puts = {s.path.split("?")[0] for s in s3.proxy.requests(method="PUT")}
    assert all("/shards/7scenes/" not in p for p in puts)
    assert (read_pack(location(url, s3.options)).scenes.to_pylist()
            == read_pack(tmp_path / "local").scenes.to_pylist())
    # From a fresh staging folder (another machine), the bucket's pack is the starting point.
    pack(url, [str(synth_7scenes)], opts, stage=tmp_path / "stage2",
         storage_options=s3.options)
    assert _bucket_files(s3, "written") == _local_files(tmp_path / "local")


def test_cli_inspect_and_verify_a_bucket(s3, packed, tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    url = s3.upload(packed, "cli")
    runner = CliRunner(env={"COLUMNS": "200"})
    option = ["--storage-option", f"endpoint_url={s3.endpoint}"]
    r = runner.invoke(app, ["inspect", url, "--json", *option])
    assert r.exit_code == 0, r.output
    local = runner.invoke(app, ["inspect", str(packed), "--json"])
    assert json.loads(r.output)["totals"] == json.loads(local.output)["totals"]
    r = runner.invoke(app, ["verify", url, "--workers", "0", *option])
    assert r.exit_code == 0 and "OK: 144 samples in 20 shards" in r.output, r.output
    row = read_manifests(packed).to_pylist()[5]
    s3.fs.rm_file(f"msapr-test/cli/{row['shard']}")
    r = runner.invoke(app, ["verify", url, "--workers", "0", *option])
    assert r.exit_code == 1 and row["shard"] in r.output and "does not exist" in r.output


# ----------------------------------------------------------------------------- web, pipe


def test_http_server_and_pipe_command(packed):
    local = run([packed], cfg(), 6)
    once = run([packed], cfg(), mode="once", part="all", split="test")
    with http_server(str(packed.parent)) as (host, port):
        url = f"http://{host}:{port}/{packed.name}"
        assert run([url], cfg(), 6) == local  # this server ignores ranges: handled
        assert run([url], cfg(), mode="once", part="all", split="test") == once
        from msapr.manifests.verify import verify_pack

        assert verify_pack(url, workers=0).ok
    pipe = f"pipe:cat {packed}/{{}}"
    assert run([pipe], cfg(), 6) == local


@pytest.mark.slow
def test_cli_train_and_eval_straight_from_the_bucket(s3, packed, bucket_pack, tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    runner = CliRunner(env={"COLUMNS": "200"})
    option = ["--storage-option", f"endpoint_url={s3.endpoint}"]
    sets = ["--set=augment.crop=32", "--set=train.batch_size=4", "--set=data.workers=1",
            "--set=train.val_every=0", f"--set=data.cache_dir={tmp_path / 'cache'}"]
    r = runner.invoke(app, ["train", "--data", bucket_pack, "--out", str(tmp_path / "run"),
                            "--steps", "2", "--device", "cpu", "--no-progress", *sets,
                            *option])
    assert r.exit_code == 0, r.output
    assert any((tmp_path / "cache" / "shards").iterdir())
    r = runner.invoke(app, ["eval", str(tmp_path / "run" / "last.pt"), "--data", bucket_pack,
                            "--out", str(tmp_path / "report"), "--device", "cpu",
                            "--timing-images", "0", "--no-plots", "--workers", "0", *option])
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["overall"]["n"] == read_manifests(packed, splits=["test"]).num_rows
    assert report["packs"] == [bucket_pack]
