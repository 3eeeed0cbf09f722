"""Comments and docstrings say why, not what was measured: no timing, throughput, speed-up,
share of a run's time or "before -> after" figure in any comment or docstring of the
project's Python files. Measurements belong in bench/RESULTS.md (a comment may point to its
section) and tuning history in the commit message.

What counts as a measured number (read from ``tokenize`` comments and ``ast`` docstrings):

* a duration: ``0.25 ms``, ``50 us``, ``15 minutes``, ``4.9 s`` (``503s`` is no duration);
* a rate: ``3.2 images/s``, ``2.47 steps/s``;
* a ratio: ``1.5x``, ``2.5 times faster`` (``14x14x112`` and ``8 x 784`` are shapes);
* an approximate or comparative share or size: ``some 5%``, ``25% shorter``, ``3% of a
  batch-1 inference``, ``~25 MB`` (``+-50% jitter`` or ``1 MiB blocks`` are settings);
* a transition with a unit: ``0.59x -> 0.52x``, ``0.35 m -> 0.36 m``.

A number after a bound (``<=``, ``at most``, ``up to``, ``more than``, ``within`` ...) is a
target or a limit, not a measurement, and passes.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("api", "cli", "evaluate", "train", "model", "synth", "pipeline", "manifests",
           "geometry", "storage", "console", "config", "bench", "tests")

NUM = r"(?<![\w.+-])\d+(?:[.,]\d+)?"
RANGE = rf"{NUM}(?:\s?[-–]\s?\d+(?:\.\d+)?)?"
APPROX = r"(?:about|some|around|roughly|nearly|~)\s?"
BOUND = re.compile(r"(?:<=|>=|<|>|≤|≥|at most|at least|up to|more than|less than|fewer than|"
                   r"within|under|over|beyond|below|above|of up to)\s*$")
TIME = r"(?:ns|us|µs|ms|min|minutes?|seconds?|hours?)\b|\ss\b(?!-)"
RATE = r"\s?(?:steps|images|imgs|img|it|samples|batches|frames|shards|MB|GB)/s\b"
RATIO = r"\s?(?:x(?![\w(])(?!\s\d)|times\s+(?:faster|slower|as|the|longer|shorter))"
UNIT = r"(?:x|%|m|°|deg|s|ms|min|images/s|steps/s)"

RULES = {
    "a duration": re.compile(rf"{RANGE}\s?(?:{TIME})"),
    "a rate": re.compile(rf"{RANGE}{RATE}"),
    "a ratio": re.compile(rf"{RANGE}{RATIO}"),
    "a share": re.compile(
        rf"{APPROX}{RANGE}\s?%|{RANGE}\s?%\s+(?:faster|slower|shorter|longer|larger|smaller|"
        rf"fewer|more|less|better|worse|cheaper)\b|{RANGE}\s?%\s+of\s+(?:a\s+|the\s+|its\s+)?"
        rf"(?:[\w'-]+\s+){{0,2}}(?:time|inference|decod\w*|run|step)\b"),
    "a size": re.compile(rf"{APPROX}{RANGE}\s?(?:[KMG]i?B)\b"),
    "a transition": re.compile(rf"{NUM}\s?{UNIT}\s?(?:->|→)\s?{NUM}\s?{UNIT}(?![\w\d])"),
}

# Files whose numbers are the subject, not a measurement: this file's examples of the rule.
EXEMPT = {"tests/test_comments.py"}
# (file, the matched text): why the number is no measurement.
ALLOWED = {
    ("console/progress.py", "61.2 images/s"): "an example of the plain progress line's format",
}


def python_files() -> list[Path]:
    files = []
    for folder in FOLDERS:
        files += sorted((ROOT / folder).rglob("*.py"))
    return files


def comment_texts(path: Path) -> list[tuple[int, str]]:
    """``(line, text)`` of every comment and docstring of ``path``."""
    src = path.read_text()
    out = [(tok.start[0], tok.string)
           for tok in tokenize.generate_tokens(io.StringIO(src).readline)
           if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(src, str(path))):
        if isinstance(node, ast.Module | ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            doc = ast.get_docstring(node, clean=False)
            if doc is not None:
                out.append((node.body[0].lineno, doc))
    return out


def measured_numbers(text: str) -> list[tuple[str, str]]:
    """``(rule, matched text)`` for each measured number in ``text`` (the module docstring
    says which)."""
    found = []
    for rule, pattern in RULES.items():
        for m in pattern.finditer(text):
            if BOUND.search(text[max(0, m.start() - 12):m.start()]):
                continue
            found.append((rule, m.group(0).strip()))
    return found


@pytest.mark.parametrize("text", [
    "# about 0.25 ms a batch", "cut training from 27 to 3.2 images/s",
    "# position errors 0.59x -> 0.52x the baseline", "# about 1.5x PIL's decode",
    "some 5% of decoding", "made its batch-1 time 25% shorter", "(3% of a batch-1 inference)",
    "# ~15-25 MB shards", "finishes within about 15 minutes", "averages 0.35 m -> 0.36 m",
    "# takes 4.9 s per step", "2.5 times faster",
])
def test_the_rule_finds_measurements(text):
    assert measured_numbers(text), text


@pytest.mark.parametrize("text", [
    "# paper: 4 -> 14x14x112, 3 -> 28x28x40", "# MLP C_d -> 1024 -> 3", "(8 x 784 x 784)",
    "Targets: position <= 0.5x, orientation <= 0.25x", "with +-50% jitter",
    "read in 1 MiB blocks", "ONNX allows that up to 2 GB", "cut connections and 503s",
    "spanning more than 20x", "640x480 -> 341x256 at 256", "a decay at 70% of the steps",
    "within 10%; no room more than 25% worse", "``\"64M\"`` -> 67108864",
])
def test_the_rule_passes_settings_shapes_and_bounds(text):
    assert not measured_numbers(text), text


def test_no_measured_numbers_in_comments_or_docstrings():
    bad = []
    for path in python_files():
        rel = path.relative_to(ROOT).as_posix()
        if rel in EXEMPT:
            continue
        for line, text in comment_texts(path):
            for rule, hit in measured_numbers(text):
                if (rel, hit) not in ALLOWED:
                    bad.append(f"{rel}:{line}: {rule} {hit!r}")
    assert not bad, ("measured numbers in comments or docstrings (move them to "
                     "bench/RESULTS.md, keep a one-clause why):\n" + "\n".join(bad))
