"""The layers of DESIGN.md, enforced: every import of a msapr module points down, and the
light commands never load torch.

The import graph is read from the sources (ast), imports inside functions included, so a
lazy import cannot hide an upward edge.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Lowest first: a module may import from its own layer and the layers before it. `api` is
# the folder of the top package `msapr` itself (the public API, above everything).
LAYERS = ("config", "console", "storage", "geometry", "manifests", "pipeline", "synth",
          "mapping", "model", "train", "evaluate", "cli", "api")
TOP = "api"  # installed as `msapr`, not `msapr.api`


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    if parts[0] == TOP:
        parts.pop(0)
    return ".".join(["msapr", *parts])


def import_graph(root: Path) -> dict[str, list[tuple[str, int, bool]]]:
    """``module -> [(imported msapr module, line, at top level)]`` for every layer package
    under ``root``. ``from package import submodule`` is an edge to the submodule."""
    files = {_module_name(root, p): p for layer in LAYERS for p in (root / layer).rglob("*.py")}
    graph: dict[str, list[tuple[str, int, bool]]] = {}
    for name, path in sorted(files.items()):
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        tree = ast.parse(path.read_text(), str(path))
        top = {id(n) for n in tree.body}
        edges = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                subs = [f"{base}.{a.name}" for a in node.names]
                targets = [s for s in subs if s in files] or [base]
            else:
                continue
            edges += [(t, node.lineno, id(node) in top) for t in targets
                      if t == "msapr" or t.startswith("msapr.")]
        graph[name] = edges
    return graph


def layer_of(module: str) -> str:
    parts = module.split(".")
    # `msapr` itself and its own modules (msapr.__main__) are the top package's layer.
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS[:-1] else TOP


def violations(root: Path) -> list[str]:
    """Upward imports between layers, and import cycles among modules at top level."""
    graph = import_graph(root)
    out = []
    for module, edges in graph.items():
        mine = LAYERS.index(layer_of(module))
        for target, line, _ in edges:
            theirs = layer_of(target)
            if theirs not in LAYERS:
                out.append(f"{module}:{line} imports {target}, which is in no layer")
            elif LAYERS.index(theirs) > mine:
                out.append(f"{module}:{line} imports {target}: {layer_of(module)} is below "
                           f"{theirs}")
    # Cycles over top-level imports of modules that exist (attribute imports dropped).
    deps = {m: sorted({t for t, _, top in edges if top and t in graph and t != m})
            for m, edges in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in deps[m]:
            if state.get(d) == 1:
                cycle = [*stack[stack.index(d):], d]
                out.append("import cycle: " + " -> ".join(cycle))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(deps):
        if m not in state:
            visit(m)
    return out


def test_every_import_points_down_the_layers():
    found = violations(ROOT)
    assert not found, "\n".join(found)


def test_every_library_folder_is_a_layer():
    packaged = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "bench"}
    assert packaged == set(LAYERS), "DESIGN.md's layers and the package folders differ"


def test_an_upward_import_is_caught(tmp_path):
    for layer in LAYERS:
        (tmp_path / layer).mkdir()
        (tmp_path / layer / "__init__.py").write_text("")
    (tmp_path / "model" / "net.py").write_text("import torch\n")
    (tmp_path / "geometry" / "pose.py").write_text(textwrap.dedent("""
        def helper():
            from msapr.model.net import torch  # a lazy upward import
    """))
    (tmp_path / "manifests" / "a.py").write_text("from msapr.manifests import b\n")
    (tmp_path / "manifests" / "b.py").write_text("from msapr.manifests import a\n")
    found = violations(tmp_path)
    assert any("msapr.geometry.pose:3 imports msapr.model.net: geometry is below model" in f
               for f in found), found
    assert any(f.startswith("import cycle: msapr.manifests.a -> msapr.manifests.b") for f in
               found), found


LIGHT = """
import sys
from msapr.cli.app import main
sys.argv = ["msapr", *sys.argv[1:]]
try:
    main()
except SystemExit as e:
    if e.code:
        raise
# fsspec and its protocols: only for URLs (a local-only user may not have them).
heavy = sorted(m for m in ("torch", "kornia", "matplotlib", "fsspec", "s3fs", "aiohttp")
               if m in sys.modules)
sys.exit(f"loaded {heavy}" if heavy else 0)
"""


@pytest.fixture(scope="module")
def light_pack(tmp_path_factory):
    root = tmp_path_factory.mktemp("light")
    return root


@pytest.mark.parametrize("argv", [
    ["synth", "{root}/d", "--layout", "cambridge", "--scenes", "1", "--frames", "2",
     "--size", "32x24"],
    ["pack", "{root}/d", "--out", "{root}/p", "--workers", "0", "--resize-short", "24"],
    ["inspect", "{root}/p"],
    ["verify", "{root}/p", "--workers", "0"],
], ids=lambda a: a[0])
def test_light_commands_never_import_torch(light_pack, argv):
    """synth, pack, inspect and verify run without torch, and on local folders without
    fsspec (each a fresh process, in order: the later ones read what the earlier ones
    wrote)."""
    args = [a.format(root=light_pack) for a in argv]
    proc = subprocess.run([sys.executable, "-c", LIGHT, *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr + proc.stdout
