"""JSON conversion that never raises: what the session log writes its free-form fields with.

:func:`to_jsonable` turns anything into plain JSON values (NaN and infinities -> ``None``, ``bytes`` -> standard
base64, numpy arrays and scalars, tuples, sets, enums, paths, dates, dataclasses and pydantic models -> plain JSON,
anything else -> its truncated ``repr``); :func:`dumps` is compact JSON text of that. The rules are the session
log's (see :mod:`ctm_mcp.schemas.log`), but nothing here depends on the log's models.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as _dt
import enum
import json
import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

from pydantic import BaseModel

try:  # numpy is a project dependency, but the contract must import without it
    import numpy as _np
except ImportError:  # pragma: no cover
    _np = None

_MAX_DEPTH = 64
_MAX_REPR = 2000


def _safe_repr(obj: Any) -> str:
    try:
        text = repr(obj)
    except Exception as exc:  # a broken __repr__ must not break the log
        text = f"<unrepresentable {type(obj).__name__}: {type(exc).__name__}>"
    return text if len(text) <= _MAX_REPR else text[:_MAX_REPR] + "...(truncated)"


def _jsonable_list(items: Any, depth: int, seen: frozenset[int]) -> list[Any]:
    out: list[Any] = []
    append = out.append
    for v in items:
        t = type(v)
        if t is float:
            append(v if v - v == 0.0 else None)  # False for NaN and +-inf
        elif t is str or t is int or v is None or t is bool:
            append(v)
        else:
            append(to_jsonable(v, depth + 1, seen))
    return out


def to_jsonable(obj: Any, _depth: int = 0, _seen: frozenset[int] = frozenset()) -> Any:
    """Convert ``obj`` into plain JSON values: NaN/inf -> None, bytes -> standard base64, numpy -> lists/numbers.

    Never raises: what cannot be converted becomes its (truncated) ``repr``.
    """
    try:
        if obj is None or isinstance(obj, (bool, str)):
            return obj
        if isinstance(obj, int):
            return int(obj)
        if isinstance(obj, float):
            return float(obj) if math.isfinite(obj) else None
        if _depth >= _MAX_DEPTH:
            return "<max depth>"
        if _np is not None:
            if isinstance(obj, _np.ndarray):
                return _jsonable_list(obj.tolist(), _depth, _seen) if obj.ndim == 1 else to_jsonable(
                    obj.tolist(), _depth + 1, _seen)
            if isinstance(obj, _np.generic):
                return to_jsonable(obj.item(), _depth + 1, _seen)
        if isinstance(obj, (bytes, bytearray, memoryview)):
            return base64.b64encode(bytes(obj)).decode("ascii")
        if isinstance(obj, enum.Enum):
            return to_jsonable(obj.value, _depth + 1, _seen)
        if isinstance(obj, PurePath):
            return str(obj)
        if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
            return obj.isoformat()
        if isinstance(obj, complex):
            return [to_jsonable(obj.real), to_jsonable(obj.imag)]
        if isinstance(obj, BaseException):
            return f"{type(obj).__name__}: {obj}"
        # containers: guard against cycles
        if id(obj) in _seen:
            return "<cycle>"
        seen = _seen | {id(obj)}
        if isinstance(obj, BaseModel):
            return to_jsonable(obj.model_dump(mode="python", warnings=False), _depth + 1, seen)
        if isinstance(obj, Mapping):
            return {
                (k if isinstance(k, str) else str(to_jsonable(k, _depth + 1, seen))): to_jsonable(v, _depth + 1, seen)
                for k, v in obj.items()
            }
        if isinstance(obj, (list, tuple, set, frozenset)) or type(obj).__name__ == "deque":
            return _jsonable_list(obj, _depth, seen)
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return {f.name: to_jsonable(getattr(obj, f.name, None), _depth + 1, seen) for f in dataclasses.fields(obj)}
        if hasattr(obj, "tolist"):  # torch tensors, array-likes
            return to_jsonable(obj.tolist(), _depth + 1, seen)
        return _safe_repr(obj)
    except Exception:
        return _safe_repr(obj)


def dumps(obj: Any) -> str:
    """Compact JSON text of ``obj`` after :func:`to_jsonable` (so it has no NaN and never raises)."""
    return json.dumps(to_jsonable(obj), allow_nan=False, separators=(",", ":"), ensure_ascii=False)


def encode_message(msg: BaseModel | Mapping[str, Any]) -> bytes:
    """UTF-8 JSON bytes of one log message, following the encoding rules of :mod:`ctm_mcp.schemas.log`."""
    return dumps(msg).encode("utf-8")


__all__ = ["to_jsonable", "dumps", "encode_message"]
