"""Hostile input, second pass (issue 35, items 4 and 5): remedies that remedy (a tampered
object is uploaded again, a damaged cache entry fetched again, ``verify`` over a web server
without listings), and no traceback where a path cannot be written, a file is not UTF-8,
manifest metadata is not JSON, or a trajectory is compact.

Each case runs the real ``main`` in this process (``test_faults``'s ``cli``) and expects one
``error:`` line naming the path, or the remedy to work.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
import test_faults
from test_faults import FAST

# test_faults' fixtures, shared (a module's fixtures are found by name in its namespace)
cli, fault_pack, trained_run = test_faults.cli, test_faults.fault_pack, test_faults.trained_run

FILE = "a-file"


def _a_file(tmp_path: Path) -> Path:
    """A regular file to put a path below: writing there fails as not a directory, also for
    root (whom permissions do not stop)."""
    f = tmp_path / FILE
    f.write_text("keep")
    return f


# ----------------------------------------------------------------------------- writes


def test_synth_and_pack_below_a_file_name_the_path(cli, tmp_path, synth_7scenes):
    f = _a_file(tmp_path)
    cli("synth", f / "out", "--scenes", "1", "--frames", "2").refused(str(f))
    cli("pack", synth_7scenes, "--out", f / "pack", "--quiet").refused(str(f), "not a folder")
    assert f.read_text() == "keep"


def test_plot_out_below_a_file_names_the_path(cli, trained_run, tmp_path):
    f = _a_file(tmp_path)
    cli("plot", trained_run, "--out", f / "curves").refused(str(f))


def test_a_run_folder_below_a_file_is_refused(cli, fault_pack, tmp_path):
    f = _a_file(tmp_path)
    cli("train", "--data", fault_pack, "--out", f / "run", "--preset", "tiny",
        "--no-progress").refused(str(f))


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS, errno.EPERM])
def test_a_last_checkpoint_that_cannot_be_written_names_it(cli, fault_pack, tmp_path,
                                                           monkeypatch, code):
    from msapr.storage import atomic

    real = atomic.commit

    def refuse(tmp: Path, path: Path) -> None:
        if Path(path).name == "last.pt":
            raise OSError(code, os.strerror(code), str(tmp))
        real(tmp, path)

    monkeypatch.setattr(atomic, "commit", refuse)
    run = tmp_path / "run"
    r = cli("train", "--data", fault_pack, "--out", run, "--preset", "tiny", "--steps", "1",
            "--no-progress", *[f"--set={s}" for s in FAST])
    r.refused(str(run / "last.pt"), os.strerror(code))


@pytest.mark.parametrize("workers", [0, 2])
def test_a_cache_dir_that_is_a_file_names_it(cli, fault_pack, tmp_path, workers):
    from remote_servers import http_server

    f = _a_file(tmp_path)
    with http_server(str(fault_pack.parent)) as (host, port):
        url = f"http://{host}:{port}/{fault_pack.name}"
        r = cli("train", "--data", url, "--out", tmp_path / "run", "--preset", "tiny",
                "--steps", "1", "--no-progress", *[f"--set={s}" for s in FAST],
                f"--set=data.cache_dir={f / 'cache'}", f"--set=data.workers={workers}",
                "--set=data.on_error=skip")
    r.refused(f"data.cache_dir {f / 'cache'}", "Not a directory")
    assert f.read_text() == "keep"


# ----------------------------------------------------------------------------- encodings

LATIN1 = "é".encode("latin-1")


@pytest.mark.parametrize("suffix, text", [
    (".json", b'{"train": {"lr": "' + LATIN1 + b'"}}'),
    (".toml", b'[train]\nname = "' + LATIN1 + b'"\n'),
    (".yaml", b"train:\n  name: " + LATIN1 + b"\n"),
])
def test_a_settings_file_that_is_not_utf8_is_named(cli, tmp_path, suffix, text):
    f = tmp_path / f"settings{suffix}"
    f.write_bytes(text)
    cli("config", "--config", f).refused(str(f), "UTF-8", "0xe9")


@pytest.mark.parametrize("where", ["header", "row"])
def test_a_table_that_is_not_utf8_is_named(cli, tmp_path, where):
    header = b"scene,image,x,y,z,qw,qx,qy,qz\n"
    row = b"s,a.png,1,2,3,1,0,0,0\n"
    if where == "header":
        header = header.replace(b"scene", b"sc" + LATIN1 + b"ne")
    else:
        row = row.replace(b"a.png", LATIN1 + b".png")
    f = tmp_path / "poses.csv"
    f.write_bytes(header + row)
    cli("pack", f, "--name", "d", "--out", tmp_path / "pack", "--quiet").refused(str(f),
                                                                                 "UTF-8")
    cli("synth", "--trajectory", f, tmp_path / "out").refused(str(f), "UTF-8")


# ----------------------------------------------------------------------------- synth


@pytest.mark.parametrize("layout", ["7scenes", "cambridge"])
def test_synth_renders_along_a_compact_trajectory(cli, tmp_path, layout):
    """Six cameras within half a metre, one position repeated, every frame a test frame."""
    points = [(0, 0, 0), (0.1, 0, 0), (0.2, 0.1, 0), (0.2, 0.1, 0), (0.3, 0.2, 0.1),
              (0.4, 0.1, 0.2)]
    lines = ["scene,split,seq,image,x,y,z,qw,qx,qy,qz"]
    lines += [f"room,test,1,f{i}.png,{x},{y},{z},1,0,0,0" for i, (x, y, z) in enumerate(points)]
    table = tmp_path / "compact" / "poses.csv"
    table.parent.mkdir()
    table.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    r = cli("synth", "--trajectory", table, "--layout", layout, "--size", "32x24", out)
    assert r.code == 0, r.err
    assert len([p for p in out.rglob("*.png")]) == len(points)


# ----------------------------------------------------------------------------- shard index


def _damage_index(path: Path, value: bytes) -> None:
    """Replace a manifest's ``msapr.shards`` metadata, its rows kept."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {**(table.schema.metadata or {}), b"msapr.shards": value}
    pq.write_table(table.replace_schema_metadata(meta), path)


@pytest.mark.parametrize("value", [b"{not json", b"[1, 2]", b"\xff"])
def test_a_shard_index_that_is_not_json_is_named_and_repacked(cli, synth_7scenes, tmp_path,
                                                              value):
    from msapr.manifests.verify import verify_pack

    out = tmp_path / "pack"
    args = ("pack", synth_7scenes, "--out", out, "--workers", "0", "--quiet")
    assert cli(*args).code == 0
    path = out / "manifests" / "7scenes-test.parquet"
    _damage_index(path, value)
    r = cli("verify", out, "--workers", "0")
    assert r.code == 1 and str(path) in r.out + r.err and "shard index" in r.out + r.err, r
    assert "Traceback" not in r.err
    r = cli("inspect", out)
    assert r.code in (0, 2) and "Traceback" not in r.err, r.err
    r = cli(*args)  # docs/pack.md: pack repairs what it wrote
    assert r.code == 0, r.err
    assert verify_pack(out, workers=0).ok


def test_eval_names_a_shard_index_that_is_not_json(cli, trained_run, fault_pack, tmp_path):
    import shutil

    pack = tmp_path / "pack"
    shutil.copytree(fault_pack, pack)
    path = next((pack / "manifests").glob("*-test.parquet"))
    _damage_index(path, b"{not json")
    r = cli("eval", trained_run / "last.pt", "--data", pack, "--out", tmp_path / "rep",
            "--no-plots", "--quiet")
    r.refused(str(path), "shard index", "msapr pack")
    assert not (tmp_path / "rep").exists()


# ----------------------------------------------------------------------------- web servers


def test_verify_over_a_web_server_without_listings(cli, fault_pack, tmp_path):
    """What the manifests name is checked; the listing-only check is skipped, not failed."""
    import shutil

    from remote_servers import http_server

    with http_server(str(fault_pack.parent), listings=False) as (host, port):
        url = f"http://{host}:{port}/{fault_pack.name}"
        r = cli("verify", url, "--workers", "0", "--quiet")
        assert r.code == 0 and "OK" in r.out and "skipped: files under shards/" in r.out, r
        assert cli("inspect", url).code == 0
    pack = tmp_path / "pack"
    shutil.copytree(fault_pack, pack)
    shard = sorted(pack.glob("shards/**/test-*.tar"))[0]
    shard.write_bytes(shard.read_bytes()[:-600])
    with http_server(str(tmp_path), listings=False) as (host, port):
        r = cli("verify", f"http://{host}:{port}/pack", "--workers", "0", "--quiet")
    assert r.code == 1 and str(shard.relative_to(pack)) in r.out, r
    assert "n_train" not in r.out and "n_test" not in r.out


@pytest.mark.skipif(os.geteuid() == 0, reason="permissions do not stop root")
def test_a_folder_without_write_permission_is_named(cli, tmp_path):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        cli("synth", folder / "out", "--scenes", "1", "--frames", "2").refused(str(folder))
    finally:
        folder.chmod(0o755)


def test_every_write_error_reads_as_one_line():
    from msapr.cli.os_errors import os_error_line

    for code in (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EEXIST,
                 errno.EISDIR):
        line = os_error_line(OSError(code, os.strerror(code), "/some/path"))
        assert line.startswith(f"/some/path: {os.strerror(code)}; ") and "\n" not in line
    assert os_error_line(OSError(errno.EIO, "I/O error", "/x")) is None  # a bug: traceback
    assert os_error_line(OSError(errno.EACCES, "Permission denied")) is None  # no path


def test_an_immutable_run_folder_is_named(cli, fault_pack, tmp_path, monkeypatch):
    """A run folder whose files cannot be made (``chattr +i``: EPERM even for root)."""
    from msapr.storage import lock

    run = tmp_path / "run"
    run.mkdir()
    real = os.open

    def immutable(path, *args, **kwargs):
        if Path(path).parent == run:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(lock.os, "open", immutable)
    r = cli("train", "--data", fault_pack, "--out", run, "--preset", "tiny", "--steps", "1",
            "--no-progress", *[f"--set={s}" for s in FAST])
    r.refused(str(run), "immutable")
