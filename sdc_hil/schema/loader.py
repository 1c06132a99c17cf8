"""Build frozen dataclasses from YAML, in one place, with one-line errors.

Every error names the file, the dotted key and what is wrong (unknown key, wrong type, a value
the dataclass rejects in __post_init__, malformed YAML, missing file). Nothing deeper than
this module reads raw dicts.

A section left out takes its field's default; a section given in part takes the missing keys
from that same default, not from its type's, so a rig file's `encoders: {noise_counts: 1}`
changes the noise of the rig's ideal encoders and nothing else.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar

import yaml

from sdc_hil.errors import ConfigError
from sdc_hil.fileio import read_text_bounded

T = TypeVar("T")


def load_yaml(path: str | Path) -> tuple[dict[str, Any], str]:
    """Parsed top-level mapping of a YAML file, and the name to put in error messages. The file
    is read bounded (fileio.read_text_bounded: a regular file, at most 1 MiB)."""
    source = str(path)
    text = read_text_bounded(path)
    try:
        data = yaml.safe_load(text)
    except RecursionError:  # PyYAML's composer recurses once per nesting level
        raise ConfigError(source, "", "malformed YAML: nested too deeply") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError(source, "", f"malformed YAML{where}: {problem}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"expected a mapping at the top, got {_kind(data)}")
    return data, source


def build(cls: type[T], data: Any, source: str, key: str = "", base: T | None = None) -> T:
    """Instance of the dataclass `cls` from a mapping; unknown keys are rejected. Keys left
    out take their value from `base` if given, else the field's default."""
    if not isinstance(data, dict):
        raise ConfigError(source, key or "(top)", f"expected a mapping, got {_kind(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(
            source, _join(key, repr(unknown[0]) if not _plain(unknown[0]) else str(unknown[0])),
            f"unknown key (allowed: {', '.join(sorted(fields))})",
        )
    values: dict[str, Any] = {}
    for name, f in fields.items():
        sub = _join(key, name)
        if name in data:
            inner = getattr(base, name) if base is not None else _default(f)
            values[name] = _convert(hints[name], data[name], source, sub, inner)
        elif (base is None and f.default is dataclasses.MISSING
              and f.default_factory is dataclasses.MISSING):
            raise ConfigError(source, sub, "required key is missing")
    try:
        if base is not None:
            return dataclasses.replace(base, **values)  # type: ignore[type-var]
        return cls(**values)
    except ValueError as exc:
        # Validators start their message with the field name where one field is at fault.
        message = str(exc)
        first = message.split(" ", 1)[0].rstrip(":")
        where = _join(key, first) if first in fields else key or "(top)"
        if message.startswith(f"{first}: "):
            message = message[len(first) + 2 :]
        raise ConfigError(source, where, message) from None


def _default(f: dataclasses.Field[Any]) -> Any:
    """A field's default if it is a dataclass instance (a section's own defaults), else None."""
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        value = None if f.default is dataclasses.MISSING else f.default
    return value if dataclasses.is_dataclass(value) and not isinstance(value, type) else None


def _convert(tp: Any, value: Any, source: str, key: str, base: Any = None) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, source, key, base)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, source, key, base)  # type: ignore[arg-type]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(source, key, f"expected a list, got {_kind(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, key, f"expected {len(args)} values, got {len(value)}")
        return tuple(
            _convert(a, v, source, f"{key}[{i}]")
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if isinstance(tp, type) and issubclass(tp, Enum):
        try:
            return tp(value)
        except ValueError:
            allowed = ", ".join(str(m.value) for m in tp)
            raise ConfigError(source, key, f"{value!r} is not one of: {allowed}") from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, f"expected true or false, got {_kind(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, key, f"expected an integer, got {_kind(value)}")
        return value
    if tp is float:
        if isinstance(value, str):
            # PyYAML (YAML 1.1) reads 1e-3 without a dot as a string; accept it as a number.
            try:
                value = float(value)
            except (ValueError, OverflowError):
                raise ConfigError(source, key, f"expected a number, got {_kind(value)}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, key, f"expected a number, got {_kind(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise ConfigError(source, key, "number too large") from None
        if number != number or number in (float("inf"), float("-inf")):
            raise ConfigError(source, key, "expected a finite number")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, f"expected a string, got {_kind(value)}")
        return value
    raise TypeError(f"config field {key} has an unsupported type {tp!r}")  # a bug, not input


def _plain(name: object) -> bool:
    return isinstance(name, str) and name.isprintable() and name.strip() == name and name != ""


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _kind(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"boolean {value}".lower()
    if isinstance(value, (int, float)):
        return f"number {value}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__
