"""Checks shared by the options dataclasses of the stage modules.

Every stage owns a ``@dataclass(kw_only=True)`` of options whose ``__post_init__`` calls
:func:`check_fields`: each field is coerced to its annotated type (a ``StrEnum`` from its value, an
int where an int is due, ...) or an :class:`OptionError` names the field, the value and what is
allowed. So a bad preset or command-line value is one line of error before anything is written.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Iterable

__all__ = ["OptionError", "check_fields"]


class OptionError(ValueError):
    """An option value that cannot be used; the message is one line naming the option."""


def _describe(hint) -> str:
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in hint)
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint))
    if origin is tuple:
        return f"a list of {len(typing.get_args(hint))} numbers"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, getattr(hint, "__name__", str(hint)))


def _coerce(value, hint):
    """`value` as `hint` wants it, or raise ValueError."""
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return hint(value)
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        if value in typing.get_args(hint) and not isinstance(value, bool):
            return value
        raise ValueError
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            try:
                return _coerce(value, arg)
            except ValueError:
                continue
        raise ValueError
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ValueError
        return tuple(_coerce(v, a) for v, a in zip(value, args))
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ValueError
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ValueError
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ValueError
    if hint is str:
        if isinstance(value, str):
            return value
        raise ValueError
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        raise ValueError
    raise TypeError(f"no check for the annotation {hint!r}")


def check_fields(obj, *, positive: Iterable[str] = (), non_negative: Iterable[str] = (),
                 fractions: Iterable[str] = ()) -> None:
    """Coerce every field of the dataclass `obj` to its annotation; `positive` fields must be > 0,
    `non_negative` ones >= 0, `fractions` in [0, 1]. Raises OptionError with a one-line message."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        try:
            object.__setattr__(obj, f.name, _coerce(value, hints[f.name]))
        except ValueError:
            raise OptionError(f"{f.name}: expected {_describe(hints[f.name])}, got {value!r}") from None
    for names, ok, what in ((positive, lambda v: v > 0, "positive"),
                            (non_negative, lambda v: v >= 0, "zero or more"),
                            (fractions, lambda v: 0 <= v <= 1, "between 0 and 1")):
        for name in names:
            if not ok(getattr(obj, name)):
                raise OptionError(f"{name}: must be {what}, got {getattr(obj, name)!r}")
