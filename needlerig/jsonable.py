"""JSON-safe copies of values, one rule for the journal and the control socket.

Tuples become lists, Enums their value, objects with ``to_dict()`` that dict, dataclasses their
fields, numpy arrays and scalars plain numbers; a float that is not finite (NaN, +-inf) becomes
null, because JSON has no such number; anything else its ``repr``.
"""
from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from typing import Any


def to_jsonable(value: Any) -> Any:
    """A copy of ``value`` that ``json.dumps(..., allow_nan=False)`` accepts (see module doc)."""
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if value is None or isinstance(value, (bool, str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if callable(getattr(value, "to_dict", None)):
        return to_jsonable(value.to_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if callable(getattr(value, "tolist", None)):  # numpy arrays and scalars
        return to_jsonable(value.tolist())
    return repr(value)


__all__ = ["to_jsonable"]
