"""The one serializer of results to JSON values: dataclasses, enums, numpy, paths; non-finite floats as null."""

from __future__ import annotations

import dataclasses
import enum
import math
from pathlib import PurePath

import numpy as np

__all__ = ["jsonable"]


def jsonable(value, digits: int | None = None):
    """`value` as plain JSON values. A dataclass becomes its fields (its own ``to_json()`` when it has
    one), an enum its value, a numpy array a list; NaN and inf become None; floats are rounded to
    `digits` when given."""
    if hasattr(value, "to_json") and not isinstance(value, type):
        return value.to_json()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name), digits) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {str(jsonable(k)): jsonable(v, digits) for k, v in value.items()}
    if isinstance(value, (set, frozenset)):
        return [jsonable(v, digits) for v in sorted(value)]
    if isinstance(value, (list, tuple)):
        return [jsonable(v, digits) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), digits)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            return None
        return round(v, digits) if digits is not None else v
    if isinstance(value, PurePath):
        return str(value)
    return value
