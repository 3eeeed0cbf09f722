"""The command line's own behaviour: parser errors as one `error:` line, and the options
that shape a run accepted alike by `msapr train` and `msapr config`."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from msapr.cli.app import app
from msapr.config.errors import MsaprError
from typer.testing import CliRunner


def test_an_unknown_option_is_one_error_line_with_exit_status_2():
    proc = subprocess.run([sys.executable, "-m", "msapr", "train", "--no-such-option"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: No such option: --no-such-option")


@pytest.mark.parametrize("args, says", [
    (["train", "--no-progres"], "Did you mean --no-progress"),
    (["train", "--data", "d", "--out", "o", "--steps", "x"], "Invalid value for '--steps'"),
    (["config", "--format", "xml"], "Invalid value for '--format'"),
    (["train"], "Missing option '--data'"),
    (["no-such-command"], "No such command"),
])
def test_parser_errors_are_one_line(args, says):
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = r.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert says in lines[0] or says.replace("Did you mean", "Possible options:") in lines[0]


def test_config_takes_the_shaping_options_of_train():
    r = CliRunner().invoke(app, ["config", "--preset", "tiny", "--steps", "7", "--batch-size",
                                 "3", "--scene", "room00", "--mixing", "uniform"])
    assert r.exit_code == 0, r.output
    cfg = json.loads(r.output)
    assert cfg["train"]["steps"] == 7 and cfg["train"]["epochs"] == 0.0
    assert cfg["train"]["batch_size"] == 3
    assert cfg["data"]["scenes"] == ["room00"] and cfg["data"]["mixing"] == "uniform"
    r = CliRunner().invoke(app, ["config", "--steps", "7", "--epochs", "2"])
    assert isinstance(r.exception, MsaprError)  # main() prints it as one `error:` line
    assert "--steps and --epochs both given" in str(r.exception)
