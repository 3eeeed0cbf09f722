"""One owner per choice: every enumerated setting is one alias of msapr.config.choices, the
settings and the libraries use it, the commands offer its values (help and shell completion)
and one function checks a value against it."""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

import pytest
from msapr.config import choices
from msapr.config.errors import MsaprError

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ("api", "cli", "evaluate", "train", "model", "synth", "pipeline", "manifests",
           "geometry", "storage", "console", "config")
ALIASES = {name: getattr(choices, name) for name in dir(choices)
           if typing.get_origin(getattr(choices, name)) is typing.Literal}
# Literals that are no user's choice: the renderer's own kinds of world and surface.
INTERNAL_LITERALS = {"synth/scenes.py"}
# (command, option's parameter name, alias): the options that take a choice.
OPTIONS = [
    ("pack", "on_error", "OnError"), ("pack", "image_format", "ImageFormat"),
    ("pack", "convention", "Convention"), ("pack", "position", "Position"),
    ("pack", "quat_order", "QuatOrder"), ("synth", "layout", "Layout"),
    ("synth", "convention", "Convention"), ("config", "fmt", "SettingsFormat"),
    ("export", "fmt", "ExportFormat"), ("import-reference", "frame", "Convention"),
    ("predict", "precision", "Precision"), ("eval", "precision", "Precision"),
    ("eval", "verify", "Verify"), ("eval", "split", "Split"), ("train", "mixing", "Mixing"),
    ("config", "mixing", "Mixing"), ("train", "logger", "Logger"), ("config", "logger", "Logger"),
]
# Options whose values are open or not a settings choice, and what completion offers.
OPEN_OPTIONS = [
    ("train", "preset", "paper", ["paper-7scenes", "paper-cambridge", "paper-multi", "paper"]),
    ("config", "preset", "t", ["tiny"]), ("train", "device", "cu", ["cuda", "cuda:0", "cuda:1"]),
    ("eval", "device", "", ["auto", "cpu", "cuda", "cuda:0", "cuda:1"]),
    ("predict", "device", "c", ["cpu", "cuda", "cuda:0", "cuda:1"]),
    ("attention", "device", "a", ["auto"]), ("pack", "fmt", "c", ["cambridge", "colmap", "csv"]),
]


def _sources():
    for folder in PACKAGE:
        for path in sorted((ROOT / folder).rglob("*.py")):
            yield path.relative_to(ROOT).as_posix(), ast.parse(path.read_text())


def test_check_names_the_option_and_the_values():
    assert choices.check(choices.Verify, "never", "data.verify") == "never"
    with pytest.raises(MsaprError, match=r"--on-error 'drop': choose fail or skip"):
        choices.check(choices.OnError, "drop", "--on-error")


def test_every_literal_is_defined_once_in_config_choices():
    found = []
    for rel, tree in _sources():
        if rel == "config/choices.py" or rel in INTERNAL_LITERALS:
            continue
        found += [f"{rel}:{node.lineno}" for node in ast.walk(tree)
                  if isinstance(node, ast.Subscript) and (
                      getattr(node.value, "id", None) == "Literal"
                      or getattr(node.value, "attr", None) == "Literal")]
    assert not found, "use (or add) an alias of msapr.config.choices:\n" + "\n".join(found)


def test_settings_use_the_aliases():
    from msapr.config.run import RunConfig

    def literals(tp):
        if typing.get_origin(tp) is typing.Literal:
            yield tp
        for arg in typing.get_args(tp):
            if typing.get_origin(tp) is not typing.Literal:
                yield from literals(arg)

    seen = set()
    todo = [RunConfig]
    while todo:
        cls = todo.pop()
        for f, tp in typing.get_type_hints(cls).items():
            if dataclasses.is_dataclass(tp):
                todo.append(tp)
            for lit in literals(tp):
                assert lit in ALIASES.values(), f"{cls.__name__}.{f}: {lit} is no alias"
                seen.add(lit)
    assert {choices.OnError, choices.Verify, choices.Crop, choices.Mixing} <= seen


def test_no_hand_written_choice_checks_in_commands():
    """A command compares no option with a tuple of strings: its type is the choice."""
    found = []
    for rel, tree in _sources():
        if not rel.startswith("cli/"):
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare) and any(
                    isinstance(op, ast.In | ast.NotIn) for op in node.ops):
                for c in node.comparators:
                    if isinstance(c, ast.Tuple | ast.List | ast.Set) and c.elts and all(
                            isinstance(e, ast.Constant) and isinstance(e.value, str)
                            for e in c.elts):
                        found.append(f"{rel}:{node.lineno}")
    assert not found, "type the option with msapr.cli.choices instead:\n" + "\n".join(found)


def test_command_options_offer_the_values():
    import typer.main
    from msapr.cli import choices as cli_choices
    from msapr.cli.app import app

    group = typer.main.get_command(app)
    for command, param, alias in OPTIONS:
        cmd = group.commands[command]
        ctx = cmd.make_context(command, [], resilient_parsing=True)
        (option,) = [p for p in cmd.params if p.name == param]
        offered = [item.value for item in option.shell_complete(ctx, "")]
        assert offered == list(choices.values(ALIASES[alias])), (command, param)
    for alias, enum in vars(cli_choices).items():
        if isinstance(enum, type) and issubclass(enum, str) and alias in ALIASES:
            assert [e.value for e in enum] == list(choices.values(ALIASES[alias]))


@pytest.mark.parametrize("command, param, typed, offered", OPEN_OPTIONS)
def test_open_options_offer_their_usual_values(command, param, typed, offered):
    import typer.main
    from msapr.cli.app import app

    cmd = typer.main.get_command(app).commands[command]
    ctx = cmd.make_context(command, [], resilient_parsing=True)
    (option,) = [p for p in cmd.params if p.name == param]
    assert [item.value for item in option.shell_complete(ctx, typed)] == offered


def test_tables_keyed_by_a_choice_cover_it():
    from msapr.manifests.images import IMAGE_FORMATS
    from msapr.model.inference import DTYPES

    assert tuple(IMAGE_FORMATS) == choices.values(choices.ImageFormat)
    assert tuple(DTYPES) == choices.values(choices.Precision)
