"""Strict loading of frozen config dataclasses.

HighwayEnv's ``configure()`` silently accepts typos; ours does not. An unknown key is an error that
names the key and the nearest valid one; a wrong type or an out-of-range value is an error that says
what range is allowed. Every config class calls :func:`from_mapping` and implements ``validate()``.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type, or out of range."""


def _suggest(key: str, valid: list[str]) -> str:
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    if near:
        return f" Did you mean {near[0]!r}?"
    return f" Valid keys: {', '.join(sorted(valid))}."


def _coerce(name: str, value: Any, annotation: Any) -> Any:
    """Coerce YAML/JSON scalars to the annotated field type, or raise ConfigError."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(name, value, arg)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{name}={value!r} is not allowed; choose one of {choices}.")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list like {list(args)}, got {value!r}.")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(name, v, args[0]) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{name} must have {len(args)} elements, got {len(value)}.")
        return tuple(_coerce(name, v, a) for v, a in zip(value, args, strict=True))
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name} must be true or false, got {value!r}.")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{name} must be an integer, got {value!r}.")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}.")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}.")
        return value
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        if isinstance(value, annotation):
            return value
        if isinstance(value, Mapping):
            return from_mapping(annotation, value, prefix=f"{name}.")
        raise ConfigError(f"{name} must be a mapping, got {value!r}.")
    return value


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, *, prefix: str = "") -> T:
    """Build ``cls`` from ``data`` strictly: unknown keys and bad types raise ConfigError.

    Nested dataclass fields accept nested mappings. The result's ``validate()`` is called.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = unknown[0]
        raise ConfigError(
            f"unknown config key '{prefix}{key}' for {cls.__name__}.{_suggest(key, list(fields))}"
        )
    kwargs = {k: _coerce(f"{prefix}{k}", v, hints[k]) for k, v in data.items()}
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def replace(obj: T, **changes: Any) -> T:
    """``dataclasses.replace`` with the same strictness as :func:`from_mapping`."""
    merged = {**to_dict(obj), **changes}
    return from_mapping(type(obj), merged)


def to_dict(obj: Any) -> dict[str, Any]:
    """Plain, JSON-friendly dict of a (nested) config dataclass; tuples become lists."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return plain(obj)


def check_range(
    name: str,
    value: float,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise ConfigError unless ``lo <= value <= hi`` (open ends where asked)."""
    bad = False
    if lo is not None:
        bad |= value <= lo if lo_open else value < lo
    if hi is not None:
        bad |= value >= hi if hi_open else value > hi
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ConfigError(f"{name}={value!r} is out of range; it must lie in {left}{lo_s}, {hi_s}{right}.")


def check_interval(
    name: str, pair: tuple[float, float], lo: float | None = None, hi: float | None = None
) -> None:
    """Raise ConfigError unless ``pair`` is an ordered interval inside ``[lo, hi]``."""
    a, b = pair
    if a > b:
        raise ConfigError(f"{name}={list(pair)} must be ordered [low, high].")
    check_range(f"{name}[0]", a, lo, hi)
    check_range(f"{name}[1]", b, lo, hi)


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in, key by key at every depth (a copy: neither is changed); a
    dataclass value in ``over`` is merged as its dict (:func:`to_dict`)."""
    import copy

    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out[k] = to_dict(v)
        else:
            out[k] = copy.deepcopy(v)
    return out
