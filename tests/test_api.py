"""The public API: `import msapr` (light), its names, `python -m msapr`, and docs/api.md's
code, run block by block so the documented loop cannot rot."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_msapr_is_light_and_has_a_version():
    code = ("import sys, msapr; print(msapr.__version__); "
            "print(sorted(m for m in ('torch', 'pyarrow', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    from msapr.config.version import MSAPR_VERSION

    assert out[0] == MSAPR_VERSION
    assert out[1] == "[]"


def test_every_public_name_resolves():
    import msapr

    for name in msapr.__all__:
        assert getattr(msapr, name) is not None, name
    assert msapr.train_run is __import__("msapr.train.loop", fromlist=["train"]).train
    assert "SceneStream" in dir(msapr)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        msapr.nope  # noqa: B018


@pytest.mark.parametrize("argv", [["-m", "msapr", "--version"],
                                  ["-m", "msapr.cli", "--version"]])
def test_version_option_and_python_dash_m(argv):
    from msapr.config.version import MSAPR_VERSION

    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"msapr {MSAPR_VERSION}"


def test_shell_completion_is_offered():
    proc = subprocess.run([sys.executable, "-m", "msapr", "--help"], capture_output=True,
                          text=True, env={**os.environ, "COLUMNS": "200"})
    assert "--install-completion" in proc.stdout and "--show-completion" in proc.stdout


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", markdown, flags=re.S | re.M)


@pytest.mark.slow
def test_docs_api_md_runs(tmp_path, monkeypatch, capsys):
    blocks = python_blocks((ROOT / "docs" / "api.md").read_text())
    assert len(blocks) >= 3
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "docs_api"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/api.md block {i + 1}", "exec"), namespace)
    printed = capsys.readouterr().out
    assert "step 30: loss" in printed
    assert (tmp_path / "api-demo" / "run" / "last.pt").is_file()
    assert (tmp_path / "api-demo" / "curves" / "loss.png").is_file()
