"""Build frozen dataclasses from plain dicts (TOML, JSON), checking every key and type.

One mechanism serves configs and command requests: an unknown key, a missing key or a value
of the wrong type is refused with a message naming the dotted key and what was expected.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from typing import Annotated, Any, get_args, get_origin, get_type_hints

from .errors import BadRequest

QUOTE_CHARS = 60  # a rejected value is quoted this far, never whole (a huge list stays out of replies)


@dataclasses.dataclass(frozen=True)
class Range:
    """Bounds of a number field: ``Annotated[float, Range(0, 1)]``; ``above`` excludes ``lo``."""

    lo: float | None = None
    hi: float | None = None
    above: bool = False

    def check(self, value: float, key: str) -> None:
        low_ok = self.lo is None or (value > self.lo if self.above else value >= self.lo)
        if low_ok and (self.hi is None or value <= self.hi):
            return
        parts = [] if self.lo is None else [f"{'more than' if self.above else 'at least'} {self.lo:g}"]
        parts += [] if self.hi is None else [f"at most {self.hi:g}"]
        raise Invalid(key, f"expected {' and '.join(parts)}, got {value:g}")


def quote(value: Any) -> str:
    """``repr(value)``, cut to QUOTE_CHARS characters."""
    text = repr(value)
    return text if len(text) <= QUOTE_CHARS else f"{text[:QUOTE_CHARS]}... ({len(text)} characters)"


class Invalid(BadRequest):
    """A value that does not fit its declared type; ``key`` is the dotted path to it."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key
        self.detail = message


def _describe(tp: Any) -> str:
    if get_origin(tp) is Annotated:
        return _describe(get_args(tp)[0])
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if dataclasses.is_dataclass(tp):
        return "a table"
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} numbers" if all(a is float for a in args) else f"a list of {len(args)} values"
    if origin is dict:
        return "a table"
    if tp is type(None):
        return "nothing"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(tp, str(tp))


def convert(tp: Any, value: Any, key: str) -> Any:
    """Convert ``value`` to type ``tp`` or raise Invalid naming ``key``."""
    if get_origin(tp) is Annotated:
        base, *marks = get_args(tp)
        out = convert(base, value, key)
        for mark in marks:
            if isinstance(mark, Range):
                for i, v in enumerate(out if isinstance(out, tuple) else (out,)):
                    mark.check(v, f"{key}[{i}]" if isinstance(out, tuple) else key)
        return out
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise Invalid(key, f"expected {_describe(tp)}, got {quote(value)}")
        return build(tp, value, key)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise Invalid(key, f"expected {_describe(tp)}, got {quote(value)}") from None
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        real = [a for a in args if a is not type(None)]
        if len(real) == 1:  # an optional value: its own type's message says what is wrong
            return convert(real[0], value, key)
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(arg, value, key)
            except Invalid:
                pass
        raise Invalid(key, f"expected {_describe(tp)}, got {quote(value)}")
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise Invalid(key, f"expected {_describe(tp)}, got {quote(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise Invalid(key, f"expected {_describe(tp)}, got {len(value)} values")
        return tuple(convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = get_args(tp)
        if not isinstance(value, dict):
            raise Invalid(key, f"expected a table, got {quote(value)}")
        return {convert(kt, k, f"{key}.{k}"): convert(vt, v, f"{key}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise Invalid(key, f"expected a number, got {quote(value)}")
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise Invalid(key, f"expected a finite number, got {quote(value)}")
        return number
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise Invalid(key, f"expected an integer, got {quote(value)}")
        return value
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise Invalid(key, f"expected {_describe(tp)}, got {quote(value)}")
        return value
    raise TypeError(f"unsupported field type {tp!r} at {key}")


def build(cls: type, data: dict, key: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``; unknown and missing keys are errors.

    A dataclass may define ``check(self)`` raising ValueError; its message is reported with the key.
    """
    hints = get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{key}." if key else ""
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise Invalid(prefix + unknown[0], f"unknown key (expected one of {', '.join(sorted(fields))})")
    values = {}
    for name, field in fields.items():
        if name in data:
            values[name] = convert(hints[name], data[name], prefix + name)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise Invalid(prefix + name, f"missing key (expected {_describe(hints[name])})")
    obj = cls(**values)
    check = getattr(obj, "check", None)
    if check is not None:
        try:
            check()
        except Invalid as exc:
            raise Invalid(prefix + exc.key, exc.detail) from None
        except ValueError as exc:
            raise Invalid(key, str(exc)) from None
    return obj


def to_plain(obj: Any) -> Any:
    """The inverse of ``build``: dataclasses and enums to JSON/TOML-able values."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    return obj
