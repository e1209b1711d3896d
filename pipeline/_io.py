"""JSON text and atomic writes: the one implementation every writer of the package uses.

Temporary names follow one scheme, :func:`temp_path`: ``.<stem>.tmp<pid><suffix>`` beside the
final file (same file system, so ``os.replace`` is atomic; the suffix is kept because some
writers choose a format by extension). A writer handed a temporary name by the runner makes its
own temporary of it with the same rule (``..<stem>.tmp<pid>.tmp<pid><suffix>``), so
:func:`is_temp_name` recognises every file a killed process can leave behind and
:func:`remove_stale_temps` removes them all.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path

# The one scheme, plus ``.<name>.<pid>.tmp``: what the writers of version 0.1.0 made, which a
# killed run of that version may have left in an OUT that this version now cleans.
_TEMP_RE = re.compile(r"^\..+(\.tmp\d+(\.[^.]+)?|\.\d+\.tmp)$")


def temp_path(final: str | Path) -> Path:
    """Return the temporary name beside ``final`` for this process (see the module docstring)."""
    final = Path(final)
    return final.with_name(f".{final.stem}.tmp{os.getpid()}{final.suffix}")


def is_temp_name(name: str) -> bool:
    """Tell whether ``name`` was made by :func:`temp_path`, at any depth of nesting."""
    return bool(_TEMP_RE.match(name))


@contextlib.contextmanager
def atomic_path(final: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed onto ``final``.

    On an exception (or a kill) ``final`` is untouched: the temporary is removed, or left for
    :func:`remove_stale_temps`. The parent folder is created. Files are created with
    ``open()``, so they honour the umask (reports are meant to be shared).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(final)
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary name, so ``path`` is never partial."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """UTF-8 variant of :func:`atomic_write_bytes` (line ends written exactly as in ``text``)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete every temporary file under ``folder`` (left by a killed process); return them."""
    removed = []
    for dirpath, _, filenames in os.walk(folder):
        for name in filenames:
            if is_temp_name(name):
                path = Path(dirpath, name)
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def to_jsonable(obj, *, significant_digits: int | None = None):
    """Plain JSON types: numpy to Python, NaN/inf to null (JSON has neither), dates to ISO text.

    Parameters
    ----------
    obj : object
        Mappings, read-only views too (keys become strings), lists, tuples, numpy arrays and scalars, floats, ints,
        bools, strings, None, :class:`pathlib.Path` (POSIX text), dates and times (ISO 8601).
    significant_digits : int, optional
        Round every float to this many significant digits (the simulator's fixtures).

    Raises
    ------
    TypeError
        Any other type (a silent ``str()`` would hide a bug).
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v, significant_digits=significant_digits)
                for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, significant_digits=significant_digits) for v in obj]
    if isinstance(obj, float):
        if not math.isfinite(obj):
            return None
        return float(f"{obj:.{significant_digits}g}") if significant_digits else float(obj)
    if obj is None or isinstance(obj, str | bool | int):
        return obj
    if hasattr(obj, "tolist"):  # numpy arrays and scalars (np.float64 is a float: above)
        return to_jsonable(obj.tolist(), significant_digits=significant_digits)
    if isinstance(obj, Path):
        return obj.as_posix()
    if isinstance(obj, _dt.date | _dt.time):  # datetime is a date
        return obj.isoformat()
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON: {obj!r}")


def dump_json(doc, *, significant_digits: int | None = None) -> str:
    """Deterministic JSON text: sorted keys, shortest round-trip floats, one trailing newline."""
    return json.dumps(to_jsonable(doc, significant_digits=significant_digits), sort_keys=True,
                      indent=1, ensure_ascii=False, allow_nan=False) + "\n"


def read_json(path: str | Path):
    """Read the JSON document in ``path`` (UTF-8)."""
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)
