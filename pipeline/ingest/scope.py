"""``read_scope``: one entry point for every oscilloscope format named in a manifest."""

from __future__ import annotations

from pipeline.ingest.model import ScopeCapture
from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv
from pipeline.ingest.tektronix import read_tektronix_csv

__all__ = ["SCOPE_READERS", "read_scope"]

#: Manifest ``scope.format`` -> reader.
SCOPE_READERS = {"tektronix": read_tektronix_csv, "rohde_schwarz": read_rohde_schwarz_csv}


def read_scope(path, format: str) -> ScopeCapture:  # noqa: A002 - the manifest key's name
    """Read an oscilloscope capture with the reader of ``format``.

    Parameters
    ----------
    path : path-like
    format : str
        ``"tektronix"`` (legacy, re-saved and new-style CSV) or ``"rohde_schwarz"``.

    Returns
    -------
    ScopeCapture
    """
    try:
        reader = SCOPE_READERS[format]
    except KeyError:
        raise ValueError(f"format must be one of {sorted(SCOPE_READERS)}, got {format!r}") from None
    return reader(path)
