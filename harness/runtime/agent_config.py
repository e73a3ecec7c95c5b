"""Typed agent configs: a frozen dataclass per agent, filled from a file and ``--set`` pairs.

``resolve_config(cls, file, sets)`` starts from the dataclass defaults, applies a TOML or JSON
file (``--config``), then ``key=value`` pairs (``--set``), validating every key and value
against the field types: an unknown key or a wrong type is one ``ConfigError`` line naming the
key. ``config_dict`` gives the resolved values, defaults included, for the run manifest.

Field types understood: ``str``, ``int``, ``float``, ``bool``, ``X | None``, ``Literal[...]``
and ``tuple[X, ...]``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from harness.core.errors import HarnessError


class ConfigError(HarnessError):
    """An agent config key or value is not valid; the message names the key."""


C = TypeVar("C")


@dataclasses.dataclass(frozen=True)
class EmptyConfig:
    """An agent without options."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(key: str, tp: Any, value: Any, from_text: bool) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None or (from_text and str(value).lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(key, a, value, from_text)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"config key {key!r}: bad value {value!r}")
    if origin is typing.Literal:
        for a in args:
            if value == a or (from_text and str(a) == str(value)):
                return a
        raise ConfigError(f"config key {key!r}: {value!r} is not one of "
                          f"{', '.join(repr(a) for a in args)}")
    if origin is tuple:
        if from_text and isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                value = [v.strip() for v in value.split(",") if v.strip()]
        if isinstance(value, str) or not isinstance(value, Sequence):
            raise ConfigError(f"config key {key!r}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        return tuple(_coerce(key, inner, v, from_text) for v in value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if from_text and str(value).lower() in ("true", "false", "1", "0", "yes", "no"):
            return str(value).lower() in ("true", "1", "yes")
        raise ConfigError(f"config key {key!r}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if from_text:
            try:
                return int(str(value))
            except ValueError:
                pass
        raise ConfigError(f"config key {key!r}: expected an integer, got {value!r}")
    if tp is float:
        out: float | None = None
        if isinstance(value, int | float) and not isinstance(value, bool):
            out = float(value)
        elif from_text:
            try:
                out = float(str(value))
            except ValueError:
                out = None
        if out is None or not math.isfinite(out):
            raise ConfigError(f"config key {key!r}: expected a finite number, got {value!r}")
        return out
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key {key!r}: expected a string, got {value!r}")
    raise ConfigError(f"config key {key!r}: unsupported field type {_type_name(tp)}")


def _fields(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A ``.toml`` or ``.json`` file of key/value pairs (one flat table)."""
    from harness.core import inputs
    from harness.core.errors import InputError

    p = Path(path)
    if p.suffix.lower() not in (".toml", ".json"):
        raise ConfigError(f"{p}: a config file must end in .toml or .json")
    try:
        # stat before open (a FIFO would hang), UTF-8, JSON depth and number limits
        text = inputs.read_text(p)
        data: Any = (tomllib.loads(text) if p.suffix.lower() == ".toml"
                     else inputs.parse_json(text, p))
    except InputError as e:
        raise ConfigError(str(e)) from None
    except (tomllib.TOMLDecodeError, RecursionError, ValueError) as e:
        raise ConfigError(f"{p}: not a valid config file ({str(e)[:200]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the config must be a table of keys, got {type(data).__name__}")
    return data


def parse_sets(pairs: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for kv in pairs:
        key, sep, val = kv.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {kv!r} is not KEY=VALUE")
        out[key.strip()] = val
    return out


def resolve_config(cls: type[C], values: Mapping[str, Any] | None = None,
                   sets: Mapping[str, str] | None = None, *, where: str = "") -> C:
    """``cls`` with defaults, then ``values`` (typed, from a file), then ``sets`` (text)."""
    fields = _fields(cls)
    kwargs: dict[str, Any] = {}
    for source, from_text in ((values or {}, False), (sets or {}, True)):
        for key, value in source.items():
            if key not in fields:
                known = ", ".join(sorted(fields)) or "none"
                raise ConfigError(f"{where + ': ' if where else ''}unknown config key {key!r} "
                                  f"for {cls.__name__} (known: {known})")
            try:
                kwargs[key] = _coerce(key, fields[key], value, from_text)
            except ConfigError as e:
                raise ConfigError(f"{where + ': ' if where else ''}{e}") from None
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where + ': ' if where else ''}{cls.__name__}: {e}") from None


def config_dict(config: Any) -> dict[str, Any]:
    """The resolved config as JSON-able values (tuples as lists), defaults included."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out
