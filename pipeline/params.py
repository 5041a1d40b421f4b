"""Typed, validated parameter sets.

Every component's parameters are one frozen dataclass whose fields are declared with
:func:`param` (default, unit, allowed range or choices). :func:`validate` checks a whole
instance and :func:`updated` builds a new, checked instance from a partial change, so a
rejected change leaves the old parameters untouched (checking is separate from applying).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any


MAX_ECHO = 200  # characters of a rejected value an error message repeats
MAX_STRING = 4096  # longest string parameter: hosts, URLs, tokens and lists of origins fit


def short(value: Any) -> Any:
    """A rejected value as an error may echo it: numbers, booleans and None as they are, anything
    else as text cut to MAX_ECHO characters (a 10 MB input must not come back in its error)."""
    if isinstance(value, (bool, int, float)) or value is None:
        return value
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= MAX_ECHO else text[:MAX_ECHO] + f"... ({len(text)} characters)"


MASK = "***"  # a secret as responses, reports and logs show it


class ParamError(ValueError):
    """A parameter value that is missing, unknown, of the wrong type or out of range."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {short(value)!r}: {allowed}")


def param(default: Any, *, unit: str = "", lo: float | None = None, hi: float | None = None,
          choices: tuple | None = None, doc: str = "", secret: bool = False) -> Any:
    """Declare a parameter field: `lo`/`hi` are inclusive bounds, `choices` the allowed values; a
    `secret` (a token, a key) is shown masked wherever the parameters are shown."""
    meta = {"unit": unit, "lo": lo, "hi": hi, "choices": choices, "doc": doc, "secret": secret}
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple for sequence defaults (dataclasses are frozen)")
    return dataclasses.field(default=default, metadata=meta)


def _allowed(meta: dict, kind: str) -> str:
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if meta.get("choices") is not None:
        return "must be one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        return f"must be a {kind} in [{lo}, {hi}]{unit}"
    if lo is not None:
        return f"must be a {kind} >= {lo}{unit}"
    if hi is not None:
        return f"must be a {kind} <= {hi}{unit}"
    return f"must be a {kind}{unit}"


def _check_scalar(key: str, value: Any, tp: type, meta: dict) -> Any:
    try:
        return _checked_scalar(key, value, tp, meta)
    except ParamError as exc:
        if meta.get("secret"):  # the refusal names the key, never the secret itself
            raise ParamError(key, MASK, exc.allowed) from None
        raise


def _checked_scalar(key: str, value: Any, tp: type, meta: dict) -> Any:
    if meta.get("secret") and value == MASK:  # a view's copy (`app config`, GET /api/params) fed back
        raise ParamError(key, value, "is the mask every view shows, not a secret: give the real value")
    kind = {float: "number", int: "integer", bool: "boolean", str: "string"}[tp]
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            try:
                value = float(value)
            except OverflowError:  # an integer beyond any float
                raise ParamError(key, value, _allowed(meta, "finite " + kind)) from None
            ok = math.isfinite(value)  # NaN and infinity are never valid parameters
    else:
        ok = isinstance(value, str) and len(value) <= MAX_STRING
    if not ok:
        raise ParamError(key, value, _allowed(meta, kind))
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ParamError(key, value, _allowed(meta, kind))
    lo, hi = meta.get("lo"), meta.get("hi")
    if tp in (int, float) and ((lo is not None and value < lo) or (hi is not None and value > hi)):
        raise ParamError(key, value, _allowed(meta, kind))
    return value


def check_value(key: str, value: Any, field: dataclasses.Field, owner: type) -> Any:
    """Return `value` coerced to the field's type, or raise :class:`ParamError`."""
    tp = typing.get_type_hints(owner)[field.name]
    meta = dict(field.metadata)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        elem = args[0]
        if not isinstance(value, (list, tuple)):
            raise ParamError(key, value, f"must be a list of {elem.__name__}")
        n = None if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        if n is not None and len(value) != n:
            raise ParamError(key, value, f"must be a list of {n} values")
        return tuple(_check_scalar(f"{key}[{i}]", v, elem, meta) for i, v in enumerate(value))
    return _check_scalar(key, value, tp, meta)


def validate(obj: Any, prefix: str = "") -> Any:
    """Check every field of a parameter dataclass (and its `__post_init__` rules); return it."""
    for f in dataclasses.fields(obj):
        check_value(prefix + f.name, getattr(obj, f.name), f, type(obj))
    return obj


def from_mapping(cls: type, data: dict, prefix: str = "") -> Any:
    """Build a checked `cls` from a mapping of field names: unknown keys are errors."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ParamError(prefix + k, data[k], "unknown key; known: " + ", ".join(sorted(names)))
    values = {k: check_value(prefix + k, v, names[k], cls) for k, v in data.items()}
    return validate(cls(**values), prefix)


def updated(obj: Any, changes: dict, prefix: str = "") -> Any:
    """A new checked instance with `changes` applied; `obj` itself never changes."""
    current = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    names = set(current)
    for k, v in changes.items():
        if k not in names:
            raise ParamError(prefix + k, v, "unknown key; known: " + ", ".join(sorted(names)))
    return from_mapping(type(obj), {**current, **changes}, prefix)


def describe(cls: type) -> list[dict]:
    """Field name, type, default, unit, range and doc: for the console and the README."""
    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        rows.append({"key": f.name, "type": getattr(hints[f.name], "__name__", str(hints[f.name])),
                     "default": f.default, "unit": m.get("unit", ""), "min": m.get("lo"),
                     "max": m.get("hi"), "choices": list(m["choices"]) if m.get("choices") else None,
                     "doc": m.get("doc", "")})
    return rows
