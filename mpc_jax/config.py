"""YAML configuration files mapped onto frozen dataclasses.

A configuration schema is a frozen dataclass whose fields are plain values (``float``, ``int``,
``bool``, ``str``), tuples of them, or nested frozen dataclasses (the file's sections). Keys
left out keep the schema's defaults (for a section: its default section, field by field).
Loading is strict: an unknown or mistyped key, or a value of the wrong type, raises
:class:`ConfigError` naming the key and the file. A file may start from another with
``extends: other.yaml`` (a path relative to the file); its keys then override the other file's,
section by section. Single keys can be overridden from the command line with
``section.key=value`` items (:func:`parse_overrides`; values read as YAML).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file or mapping does not match its schema."""


def load_yaml(path: str | os.PathLike, schema: type[T],
              overrides: Mapping[str, Any] | None = None) -> T:
    """Loads the YAML file at ``path`` into the frozen dataclass ``schema``; ``overrides`` (a
    nested mapping, see :func:`parse_overrides`) is merged over the file's keys."""
    data, source = read_yaml(path), str(path)
    if overrides:
        data, source = _deep_merge(data, overrides), f"{path} (with overrides)"
    return from_dict(schema, data, source=source)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["sim.duration=60", "sim.push.force=0"]`` → ``{"sim": {"duration": 60, "push": ...}}``;
    each value is read as YAML (numbers, booleans, lists)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} must look like section.key=value")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ConfigError(f"override {item!r}: the value is not valid YAML: {err}") from err
        *sections, name = key.strip().split(".")
        node = out
        for section in sections:
            node = node.setdefault(section, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override")
        node[name] = value
    return out


def read_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """Reads a YAML mapping, following ``extends:`` chains (deep-merged, later keys win)."""
    path = os.fspath(path)
    seen: list[str] = []
    layers: list[dict[str, Any]] = []
    while path is not None:
        real = os.path.realpath(path)
        if real in seen:
            raise ConfigError(f"{path}: 'extends' chain loops back to {real}")
        seen.append(real)
        if not os.path.isfile(path):
            raise ConfigError(f"config file not found: {path}")
        try:
            with open(path, encoding="utf-8") as f:
                data = yaml.safe_load(f) or {}
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a YAML text file (it is not UTF-8 text)") from None
        except OSError as err:
            raise ConfigError(f"cannot read config file {path}: {err.strerror}") from None
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: not valid YAML: {err}") from err
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping, got {type(data).__name__}")
        parent = data.pop("extends", None)
        layers.append(data)
        path = os.path.join(os.path.dirname(path), parent) if parent is not None else None
    merged: dict[str, Any] = {}
    for layer in reversed(layers):
        merged = _deep_merge(merged, layer)
    return merged


def from_dict(schema: type[T], data: Mapping[str, Any], *, source: str = "<mapping>") -> T:
    """Builds ``schema`` from a (nested) mapping, strictly; see the module docstring."""
    return _build(schema, data, source, prefix="")


def to_dict(config: Any) -> dict[str, Any]:
    """The inverse of :func:`from_dict`: a nested dict of plain values (tuples become lists)."""
    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value
    return plain(config)


def _deep_merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def _build(schema: type, data: Any, source: str, prefix: str, default: Any = None):
    """``default`` (an instance) supplies the keys the mapping leaves out (else the schema's)."""
    where = prefix.rstrip(".") or "the top level"
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: '{where}' must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(schema)}
    hints = typing.get_type_hints(schema)
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            raise ConfigError(
                f"{source}: unknown key '{prefix}{key}'{hint} (known keys of '{where}': "
                f"{', '.join(fields)})"
            )
    base = schema() if default is None else default
    values = {name: _convert(hints[name], data[name], source, f"{prefix}{name}",
                             getattr(base, name)) for name in fields if name in data}
    try:
        return dataclasses.replace(base, **values)
    except ValueError as err:                      # a schema's own check (__post_init__)
        raise ConfigError(f"{source}: '{where}': {err}") from err


def _convert(hint: Any, value: Any, source: str, key: str, default: Any = None):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, source, prefix=f"{key}.", default=default)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, source, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: '{key}' must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{source}: '{key}' must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, source, f"{key}[{i}]") for i, (a, v) in
                     enumerate(zip(args, value, strict=True)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"{source}: '{key}' has an unsupported type {hint!r} in the schema")
