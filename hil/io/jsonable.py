"""Plain JSON values of records: the project's one NaN → ``null`` cleaner.

Every JSON the project writes (MCAP messages, zenoh payloads, review and paper summaries) passes
its nested values through :func:`to_jsonable`: numpy arrays → nested lists, numpy scalars →
numbers, NaN/±inf → ``None`` (strict JSON has no NaN), ``datetime`` → ISO-8601 with ``Z``, enums →
their value, dataclasses, NamedTuples and mappings → objects (keys as strings), bytes → lower-case
hex string, sets → sorted lists, anything else → ``str()``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["to_jsonable"]


def to_jsonable(obj: Any) -> Any:
    """Convert a record into plain JSON types (see the module docstring for the rules).

    NaN and ±inf become ``None`` because strict JSON cannot carry them.
    """
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "iub" or (obj.dtype.kind == "f" and np.isfinite(obj).all()):
            return obj.tolist()  # fast path: plain numbers, nothing to replace
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, _dt.datetime):
        if obj.tzinfo is not None:
            obj = obj.astimezone(_dt.UTC).replace(tzinfo=None)
        return obj.isoformat() + "Z"
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    if hasattr(obj, "_asdict"):  # NamedTuple
        return to_jsonable(obj._asdict())
    if isinstance(obj, (set, frozenset)):
        return [to_jsonable(v) for v in sorted(obj, key=str)]
    return str(obj)
