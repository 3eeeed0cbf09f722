"""DESIGN.md against the code: the paths its owner tables name exist, its lists of
checkpoint keys, batch keys and presets are the code's own, and lazy imports of msapr's
modules are only where it says.

Each list is a Markdown table in DESIGN.md whose header's first cell names it (``checkpoint
key``, ``batch key``, ``preset``); its first column holds the names in backticks.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import torch
from msapr.config.run import PRESETS, DataConfig
from msapr.model.checkpoint import CHECKPOINT_KEYS, OPTIONAL_KEYS
from msapr.pipeline.stream import SceneStream
from stream_packs import write_pack
from test_layers import import_graph

ROOT = Path(__file__).resolve().parents[1]
DESIGN = (ROOT / "DESIGN.md").read_text()
TICKED = re.compile(r"`([^`]+)`")


def table(first_header: str) -> list[list[str]]:
    """The body rows (cells, stripped) of the DESIGN.md table whose first header cell is
    ``first_header``; exactly one such table must exist."""
    tables, rows = [], None
    for line in DESIGN.splitlines():
        if not line.startswith("|"):
            rows = None
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if rows is None:
            rows = [] if cells[0] == first_header else None
            if rows is not None:
                tables.append(rows)
        elif not set(cells[0]) <= set(":-"):
            rows.append(cells)
    assert len(tables) == 1, f"DESIGN.md: {len(tables)} tables headed {first_header!r}"
    return tables[0]


def first_column(first_header: str) -> list[str]:
    """The backticked name in the first cell of each row of that table."""
    names = []
    for cells in table(first_header):
        ticked = TICKED.findall(cells[0])
        assert len(ticked) == 1, f"DESIGN.md {first_header!r} row {cells[0]!r}: one `name`"
        names.append(ticked[0])
    return names


def repository_paths(first_header: str) -> list[str]:
    """Every backticked repository path (a name with a slash, not a template such as
    ``pipeline/sources/<new>.py``) in the table's cells after the first."""
    paths = []
    for cells in table(first_header):
        for cell in cells[1:]:
            paths += [t for t in TICKED.findall(cell)
                      if "/" in t and "<" not in t and " " not in t and "=" not in t]
    return paths


@pytest.mark.parametrize("first_header", ["contract", "change"])
def test_owner_paths_exist(first_header):
    paths = repository_paths(first_header)
    assert paths, f"DESIGN.md's {first_header!r} table names no path"
    missing = sorted({p for p in paths if not (ROOT / p).exists()})
    assert not missing, f"DESIGN.md names paths that do not exist: {missing}"


def test_checkpoint_keys_are_the_formats():
    assert tuple(first_column("checkpoint key")) == CHECKPOINT_KEYS
    optional = tuple(cells[0].strip("`") for cells in table("checkpoint key")
                     if cells[1].startswith("optional"))
    assert optional == OPTIONAL_KEYS


def test_presets_are_the_registrys():
    assert first_column("preset") == list(PRESETS)


DTYPES = {"uint8 tensor": torch.uint8, "float32 tensor": torch.float32,
          "int64 tensor": torch.int64}


def batch_keys() -> dict[str, tuple[str, str, bool]]:
    """``key -> (type, shape, only with crop_turn_fov)`` as DESIGN.md's batch table says."""
    return {TICKED.findall(c[0])[0]: (c[1], c[2].strip("`"), "crop_turn_fov" in c[3])
            for c in table("batch key")}


def check_batch(batch: dict, batch_size: int, size: int, turned: bool) -> None:
    listed = batch_keys()
    assert set(batch) == {k for k, (_, _, only) in listed.items() if turned or not only}
    dims = {"B": batch_size, "H": size, "W": size}
    for key, value in batch.items():
        kind, shape, _ = listed[key]
        if kind == "list[str]":
            assert isinstance(value, list) and all(isinstance(v, str) for v in value)
            assert len(value) == dims[shape]
            continue
        assert value.dtype == DTYPES[kind], key
        want = tuple(dims.get(d.strip(), None) or int(d)
                     for d in shape.strip("()").split(",") if d.strip())
        assert tuple(value.shape) == want, key


@pytest.mark.parametrize("turned", [False, True], ids=["plain", "crop_turn_fov"])
def test_batch_keys_are_a_real_batchs(tmp_path, turned):
    pack = write_pack(tmp_path / "pack", {("d", "a"): [6], ("d", "b"): [6]})
    cfg = DataConfig(workers=0, shuffle_buffer=4, val_fraction=0.0)
    options = {"crop_turn_fov": 50.0} if turned else {}
    stream = SceneStream([pack], cfg, batch_size=4, image_size=12, **options)
    batch = next(iter(stream.loader()))
    check_batch(batch, 4, 12, turned)


def test_lazy_imports_only_where_design_says():
    """Function-level imports of msapr modules only in the CLI's command modules (the public
    API ``msapr`` imports its names by ``importlib``, which is no import statement)."""
    lazy = sorted(f"{module}:{line} imports {target}"
                  for module, edges in import_graph(ROOT).items()
                  for target, line, top in edges
                  if not top and not module.startswith("msapr.cli."))
    assert not lazy, f"lazy imports outside the CLI (DESIGN.md \"Layers\"): {lazy}"


# The training loop, the stream's stages and the evaluation runner stay readable: no function
# longer than a screen and a half, no constructor taking more than a handful of values.
SIZED = ["train/*.py", "pipeline/stream.py", "pipeline/stream_spec.py", "pipeline/forked.py",
         "pipeline/transport.py", "pipeline/assembly.py", "pipeline/cursors.py",
         "pipeline/decode.py", "pipeline/schedule.py", "pipeline/crops.py",
         "pipeline/selection.py", "pipeline/mixing.py", "evaluate/runner.py"]
MAX_LINES, MAX_INIT_PARAMETERS = 80, 8


def test_functions_are_short_and_constructors_small():
    long, wide = [], []
    for pattern in SIZED:
        for path in sorted(ROOT.glob(pattern)):
            rel = path.relative_to(ROOT).as_posix()
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_LINES:
                    long.append(f"{rel}:{node.lineno} {node.name} ({lines} lines)")
                a = node.args
                params = [*a.posonlyargs, *a.args, *a.kwonlyargs]
                params = [p for p in params if p.arg not in ("self", "cls")]
                if node.name == "__init__" and len(params) > MAX_INIT_PARAMETERS:
                    wide.append(f"{rel}:{node.lineno} ({len(params)} parameters)")
    assert not long, f"functions over {MAX_LINES} lines: {long}"
    assert not wide, f"constructors over {MAX_INIT_PARAMETERS} parameters: {wide}"
