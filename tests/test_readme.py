"""The README's commands run as written, on rendered data, so that a user's first commands
cannot rot (as tests/test_api.py runs docs/api.md).

Every command of the README's ``bash`` blocks is either run here, in order, through the real
entry point, or listed in :data:`NOT_HERE` with the test that covers it and why it cannot run
here (a clone, a GPU cluster, a bucket, the real datasets). Sizes are the one thing changed, by
the rewrites in :data:`SMALLER`, so that the block takes seconds instead of the demo's minutes.
"""

from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Commands (by their first words) that do not run here, and where they are tested instead.
NOT_HERE = {
    "git clone": "the set-up; .ci/run starts from a clean clone",
    "python3 -m venv": "the set-up and `msapr demo`; .ci/run and .ci/wheel install in "
                       "fresh venvs, tests/test_demo.py runs the demo (--quick)",
    ". .venv/bin/activate": "the test command; .ci/run runs it",
    "tensorboard": "not msapr's command; tests/test_tracking.py reads RUN/tb/ back",
    "msapr torchrun": "several processes; tests/test_cluster.py runs msapr torchrun on gloo",
    "msapr pack data/indoor data/outdoor --out s3://": "a bucket; tests/test_remote.py packs "
                                                       "to a loopback S3 server",
    "msapr pack downloads/": "the real datasets' zips; tests/test_sources.py reads both layouts",
    "msapr train --data packs/real": "the real datasets; tests/test_recipes.py plans every "
                                     "recipe on a pack with their frame counts",
    "msapr eval runs/paper-7scenes": "a paper recipe's run (above)",
    "msapr import-reference": "the authors' released files; tests/test_export.py imports a "
                              "checkpoint in their format",
    "msapr map CAPTURE": "structure from motion; tests/test_map.py maps a rendered capture "
                         "with --test-walk and --scale-from",
    "msapr pack mapped": "follows msapr map; tests/test_map.py packs a map",
    "msapr train --data pack --out runs/mine": "follows msapr map (the same train as above)",
}

# Smaller sizes for the commands that run: (pattern, replacement), applied in order.
SMALLER = [
    (r"--frames 120", "--frames 6"),
    (r"--preset tiny(?!\S)", "--preset tiny --steps 4 --set train.batch_size=4 "
                              "--set data.workers=0 --set train.log_every=1"),
]


def bash_lines(markdown: str) -> list[str]:
    """Each command line of the ``bash`` blocks, continuations joined, ``# comments`` dropped."""
    lines = []
    for block in re.findall(r"^```bash\n(.*?)^```", markdown, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#\s.*$", "", line).strip()
            if line:
                lines.append(re.sub(r"\s+", " ", line))
    return lines


def _not_here(command: str) -> str | None:
    return next((why for start, why in NOT_HERE.items() if command.startswith(start)), None)


def _smaller(command: str) -> str:
    for pattern, replacement in SMALLER:
        command = re.sub(pattern, replacement, command)
    return command


def test_every_readme_command_is_run_or_accounted_for():
    lines = bash_lines((ROOT / "README.md").read_text())
    assert len(lines) >= 15
    run_here = [c for line in lines if _not_here(line) is None for c in line.split(" && ")]
    assert [c for c in run_here if not c.startswith("msapr ")] == [], \
        "README commands that neither run here nor are listed in NOT_HERE"
    used = {start for start in NOT_HERE if any(line.startswith(start) for line in lines)}
    assert used == set(NOT_HERE), f"NOT_HERE entries without a README line: {set(NOT_HERE) - used}"


@pytest.mark.slow
def test_readme_commands_run(tmp_path, monkeypatch, capsys):
    from msapr.cli.app import main

    commands = [_smaller(c) for line in bash_lines((ROOT / "README.md").read_text())
                if _not_here(line) is None for c in line.split(" && ")]
    monkeypatch.chdir(tmp_path)
    for command in commands:
        monkeypatch.setattr(sys, "argv", shlex.split(command))
        try:
            main()
            code = 0
        except SystemExit as e:
            code = 0 if e.code is None else e.code
        out, err = capsys.readouterr()
        assert code == 0, f"{command}\n{out}\n{err}"
    assert (tmp_path / "runs" / "tiny" / "last.pt").is_file()
    assert (tmp_path / "reports" / "tiny" / "report.md").is_file()
    assert sorted(p.name for p in (tmp_path / "curves").glob("*.png"))
