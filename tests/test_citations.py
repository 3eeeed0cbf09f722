"""The project cites only what a user of msapr has: no file cites the lab's own notes (a
reference-facts file or a shared folder beside the repository), and every citation of
docs/reference.md names one of its sections."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Spelled in pieces so that this file does not match itself.
FORBIDDEN = re.compile("REFERENCE" + r"(?:\.md|\s+sec\b)" + "|" + r"\.\./" + "shared")
CITATION = re.compile(r'docs/reference\.md\)?\s+"([^"]+)"')


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: every source file
        out = [p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*")
               if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts]
    return [ROOT / name for name in out if name and (ROOT / name).is_file()]


def _text(path: Path) -> str:
    try:
        return path.read_text()
    except UnicodeDecodeError:
        return ""


def test_no_file_cites_the_lab_notes():
    bad = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
           for p in tracked_files() for n, line in enumerate(_text(p).splitlines(), 1)
           if FORBIDDEN.search(line)]
    assert not bad, "cite docs/reference.md (a section) instead:\n" + "\n".join(bad)


def test_citations_of_reference_name_its_sections():
    headings = {line.lstrip("#").strip()
                for line in (ROOT / "docs/reference.md").read_text().splitlines()
                if line.startswith("#")}
    bad = []
    for p in tracked_files():
        # A citation may wrap over lines: they are joined before its section is read.
        text = re.sub(r"\s*\n\s*(?:#\s*)?", " ", _text(p))
        bad += [f"{p.relative_to(ROOT)}: {m.group(1)!r}" for m in CITATION.finditer(text)
                if m.group(1) not in headings]
    assert not bad, "sections docs/reference.md does not have:\n" + "\n".join(bad)
