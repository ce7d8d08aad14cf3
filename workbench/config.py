"""Typed-config machinery: dataclass fields with bounds, strict coercion of TOML values.

Each stage declares its recipe section as a dataclass in its own ``config.py`` using
:func:`spec`; :mod:`workbench.recipe` assembles the sections into one ``Recipe``.
:func:`from_dict` rejects unknown keys and ill-typed values and :func:`validate` enforces bounds,
choices and a class's optional ``check()`` hook, always raising
:class:`~workbench.errors.ConfigError` with a one-line message naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import field
from typing import Any

from workbench.errors import ConfigError

SEED_MAX = 2**63 - 1  # every seed field's bound: the random generators (torch's among them) take a signed 64-bit seed


def spec(default=dataclasses.MISSING, *, default_factory=dataclasses.MISSING, ge=None, gt=None, le=None,
         lt=None, choices=None, help: str = "") -> Any:
    """A dataclass field with validation metadata."""
    md = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "help": help}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=md)
    return field(default=default, metadata=md)


# ---------------------------------------------------------------------------- coercion


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a TOML value to the annotated type ``tp``; raise ConfigError on mismatch."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errs.append(str(e))
        raise ConfigError(errs[0] if errs else f"{where}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {_type_name(tp)}")


def _check_bounds(value: Any, md: dict, where: str) -> None:
    vals = value if isinstance(value, (list, tuple)) else [value]
    for v in vals:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if md.get("ge") is not None and v < md["ge"]:
            raise ConfigError(f"{where}: {v} must be >= {md['ge']}")
        if md.get("gt") is not None and v <= md["gt"]:
            raise ConfigError(f"{where}: {v} must be > {md['gt']}")
        if md.get("le") is not None and v > md["le"]:
            raise ConfigError(f"{where}: {v} must be <= {md['le']}")
        if md.get("lt") is not None and v >= md["lt"]:
            raise ConfigError(f"{where}: {v} must be < {md['lt']}")
    if md.get("choices") is not None and value not in md["choices"]:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, md['choices']))}")


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from a dict, rejecting unknown keys and ill-typed values."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        known = ", ".join(sorted(names))
        raise ConfigError(f"unknown recipe field '{_join(where, unknown[0])}' (known in [{where or 'root'}]: {known})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            w = _join(where, f.name)
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], w)
    try:
        obj = cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"[{where}]: {e}") from None
    validate(obj, where)
    return obj


def validate(obj, where: str = "") -> None:
    """Enforce field bounds/choices recursively and run a ``check()`` hook if the class has one."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        w = _join(where, f.name)
        _check_bounds(v, f.metadata, w)
        if dataclasses.is_dataclass(v):
            validate(v, w)
        elif isinstance(v, (list, tuple)):
            for i, item in enumerate(v):
                if dataclasses.is_dataclass(item):
                    validate(item, f"{w}[{i}]")
    check = getattr(obj, "check", None)
    if callable(check):
        msg = check()
        if msg:
            raise ConfigError(f"[{where or 'root'}] {msg}")


def _join(a: str, b: str) -> str:
    return f"{a}.{b}" if a else b
