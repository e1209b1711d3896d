"""JSON for the files the pipeline writes: one normaliser, one deterministic text form.

Every document goes to disk through :func:`to_jsonable` (numpy scalars and arrays to Python,
NaN and infinities to ``null``: JSON has neither) and :func:`dump_json` (sorted keys, shortest
round-trip floats, one trailing newline), so the same analysis is the same bytes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path


def to_jsonable(obj):
    """Return ``obj`` as plain JSON types.

    Parameters
    ----------
    obj : object
        Mappings (read-only views too), sequences, numbers, strings, None, numpy scalars and arrays, paths.

    Returns
    -------
    object
        Dicts with string keys, lists, finite floats, ints, bools, strings and None; a
        non-finite float becomes None.

    Raises
    ------
    TypeError
        For any other type (naming it), rather than writing its ``repr``.
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str | bool | int):
        return obj
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return to_jsonable(obj.tolist())
    if isinstance(obj, Path):
        return obj.as_posix()
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON: {obj!r}")


def dump_json(doc) -> str:
    """Return deterministic JSON text: sorted keys, shortest round-trip floats, a final newline."""
    return json.dumps(to_jsonable(doc), sort_keys=True, indent=1, ensure_ascii=False,
                      allow_nan=False) + "\n"
