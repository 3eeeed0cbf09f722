"""Typed, strict configuration: dataclasses from plain dicts, files and ``key=value`` overrides.

Unknown keys are errors (a typo must never pass silently), values are checked against the
field's annotation, and every error names the offending key path (``train.lr``) and, where it
came from one, the file.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from msapr.config.choices import check
from msapr.config.errors import MsaprError, not_utf8
from msapr.config.extras import install_hint

T = TypeVar("T")


class ConfigError(MsaprError, ValueError):
    """A configuration value or key that cannot be used; the message says which and why."""


def to_dict(obj: Any) -> Any:
    """Plain (JSON-safe) data from a config dataclass: dicts, lists, str, int, float, bool."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        present = [arg for arg in args if arg is not type(None)]
        if len(present) == 1:  # an optional setting: its own type's message
            return _convert(present[0], value, path)
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except ConfigError:
                pass
        raise ConfigError(f"{path}: {value!r} fits none of {tp}")
    if origin is typing.Literal:
        return check(tp, value, path, ConfigError)
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table of settings, got {value!r}")
        return from_dict(tp, value, path)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
            pairs = enumerate(zip(args, value, strict=True))
            return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in pairs)
        inner = args[0] if args else Any
        seq = [_convert(inner, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(kt, k, path): _convert(vt, v, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], path: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types raise ConfigError."""
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"unknown setting {where}{unknown[0]}; known settings here: {', '.join(sorted(names))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{path}.{name}" if path else name)
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if callable(check):
        check()
    return obj


def merge(obj: T, data: dict[str, Any], path: str = "") -> T:
    """A copy of dataclass ``obj`` with the (nested) values of ``data`` replacing its own.
    Sections (nested dataclasses) merge key by key; a table-valued setting such as
    ``data.weights`` is replaced as a whole (its keys are data, not settings)."""
    current = to_dict(obj)

    def deep(base: dict, over: dict, where: str, cls: type) -> dict:
        out = dict(base)
        hints = get_type_hints(cls)
        for k, v in over.items():
            key = f"{where}.{k}" if where else k
            if hints and k not in base:
                raise ConfigError(
                    f"unknown setting {key}; known settings here: {', '.join(sorted(base))}"
                )
            if (isinstance(v, dict) and isinstance(base[k], dict)
                    and dataclasses.is_dataclass(hints.get(k))):
                out[k] = deep(base[k], v, key, hints[k])
            else:
                out[k] = v
        return out

    return from_dict(type(obj), deep(current, data, path, type(obj)), path)


def parse_value(text: str) -> Any:
    """A command-line value: JSON where it parses (numbers, true/false, null, lists), else text."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["train.lr=3e-4", "model.nhead=8"]`` -> ``{"train": {"lr": 3e-4}, "model": {...}}``."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set train.lr=3e-4")
        key, text = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"--set {item!r}: empty key")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {p} is set twice")
        node[parts[-1]] = parse_value(text)
    return out


def load_file(path: str | Path) -> dict[str, Any]:
    """Settings from a JSON, TOML or YAML file (a table per section, as ``msapr config``
    prints), by suffix: ``.toml``, ``.yaml``/``.yml``, anything else JSON. YAML is read as
    strictly as the others: a key given twice is an error (naming its path and line), and
    values resolve as in JSON (``1e-4`` is a number, ``yes``/``on`` are text, not booleans)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(not_utf8(path, e)) from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = _load_yaml(text, path)
        else:
            data = json.loads(text)
    except ConfigError:
        raise
    except Exception as e:  # the parsers' messages carry line and column
        hint = (" (YAML files need the .yaml or .yml suffix)"
                if suffix not in (".yaml", ".yml", ".toml") and _looks_like_yaml(text) else "")
        raise ConfigError(f"config file {path} does not parse: {e}{hint}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a table of settings at the top")
    return data


def _looks_like_yaml(text: str) -> bool:
    first = next((line for line in text.splitlines() if line.strip()
                  and not line.lstrip().startswith("#")), "")
    return not first.lstrip().startswith(("{", "[")) and ":" in first


def _load_yaml(text: str, path: Path) -> Any:
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"config file {path}: reading YAML needs PyYAML (or write the "
                          f"settings as JSON or TOML): {install_hint('yaml')}") from None
    loader = _strict_yaml_loader(yaml)(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _no_repeated_keys(yaml, node, path)
        return loader.construct_document(node)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"config file {path}{where}: {e.problem or e}") from None
    finally:
        loader.dispose()


# Values a YAML settings file may hold with its aliases expanded: far more than any run's
# settings, far fewer than a document of nested aliases ("billion laughs") expands to.
MAX_YAML_VALUES = 10_000


def _no_repeated_keys(yaml, root, path: Path) -> None:
    """A key given twice in one table is an error, as in TOML (PyYAML keeps the last); so
    is an alias inside its own anchor, or more than :data:`MAX_YAML_VALUES` values once the
    aliases are expanded (the walk, and everything after it, stays bounded)."""
    count = 0

    def walk(node, where: str, ancestors: frozenset[int]) -> None:
        nonlocal count
        count += 1
        if count > MAX_YAML_VALUES:
            raise ConfigError(
                f"config file {path} holds more than {MAX_YAML_VALUES} values once its "
                "aliases are expanded (a YAML alias repeats all its anchor holds): no "
                "settings need that many; write the settings out without nested aliases")
        if id(node) in ancestors:
            raise ConfigError(f"config file {path} line {node.start_mark.line + 1}: an alias "
                              f"inside its own anchor (at {where or 'the top'}) never ends")
        inner = ancestors | {id(node)}
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key_node, value_node in node.value:
                key = f"{where}.{key_node.value}" if where else str(key_node.value)
                if key in seen:
                    raise ConfigError(f"config file {path} line {key_node.start_mark.line + 1}"
                                      f": setting {key} is given twice")
                seen.add(key)
                walk(value_node, key, inner)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                walk(item, f"{where}[{i}]", inner)

    walk(root, "", frozenset())


_YAML_LOADER = None


def _strict_yaml_loader(yaml):
    """A ``SafeLoader`` with JSON's value rules (YAML 1.2's core schema: ``true``/``false``,
    ``null``, decimal numbers with or without a dot, ``.inf``/``.nan``; everything else,
    ``yes``, ``on``, dates, is text)."""
    global _YAML_LOADER
    if _YAML_LOADER is not None:
        return _YAML_LOADER
    import re

    class StrictLoader(yaml.SafeLoader):
        pass

    StrictLoader.yaml_implicit_resolvers = {}
    rules = (
        ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
        ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
        ("tag:yaml.org,2002:int", r"^[-+]?[0-9]+$", list("-+0123456789")),
        ("tag:yaml.org,2002:float",
         r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
         r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", list("-+.0123456789")),
    )
    for tag, pattern, first in rules:
        StrictLoader.add_implicit_resolver(tag, re.compile(pattern), first)
    _YAML_LOADER = StrictLoader
    return StrictLoader
