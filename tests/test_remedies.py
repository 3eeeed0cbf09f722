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


def test_a_cache_dir_that_is_a_file_names_it(cli, fault_pack, tmp_path):
    from remote_servers import http_server

    f = _a_file(tmp_path)
    with http_server(str(fault_pack.parent)) as (host, port):
        url = f"http://{host}:{port}/{fault_pack.name}"
        r = cli("train", "--data", url, "--out", tmp_path / "run", "--preset", "tiny",
                "--steps", "1", "--no-progress", *[f"--set={s}" for s in FAST],
                f"--set=data.cache_dir={f}")
    r.refused(str(f))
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
