"""The registry of oscilloscope formats a manifest can name, and ``read_scope``.

Every value of ``scope.format`` in ``session.toml`` is a key of :data:`SCOPE_FORMATS`. The
session schema's enum and :class:`pipeline.session.ScopeRef`'s check are read from it, and one
conformance test (``tests/ingest/test_scope_registry.py``) runs over every entry, as
scikit-learn's estimator checks run over every estimator. Adding a format is a reader module
(``read_<format>(path) -> ScopeCapture`` plus the sample renderer its conformance test reads), one
:class:`ScopeFormat` entry below, and its section in ``docs/formats.md``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from pipeline.ingest.model import ScopeCapture, ScopeSample
from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv, rohde_schwarz_sample
from pipeline.ingest.tektronix import (
    read_tektronix_csv,
    tektronix_legacy_sample,
    tektronix_new_sample,
)

__all__ = ["SCOPE_FORMATS", "ScopeFormat", "read_scope", "register_scope_format",
           "scope_format_names"]


@dataclass(frozen=True)
class ScopeFormat:
    """One oscilloscope export format.

    Attributes
    ----------
    name : str
        The manifest's ``scope.format`` value.
    read : callable(path) -> ScopeCapture
        The reader. Bad input raises :class:`pipeline.errors.FormatError` naming the file and
        line; nothing else escapes it.
    description : str
        One line for messages and docs (instruments, layouts).
    samples : tuple of callable(sep, decimal) -> ScopeSample
        Renderers of small files in this format (one per layout the reader tells apart), in a
        given separator and decimal mark; the conformance test parses each one.
    """

    name: str
    read: Callable[[str | os.PathLike], ScopeCapture]
    description: str
    samples: tuple[Callable[[str, str], ScopeSample], ...]

    def __post_init__(self):
        if not self.name.isidentifier():
            raise ValueError(f"ScopeFormat.name must be an identifier, got {self.name!r}")
        if not self.samples:
            raise ValueError(f"scope format {self.name!r} needs at least one sample renderer")


#: Manifest ``scope.format`` -> its format, in the order messages list them.
SCOPE_FORMATS: dict[str, ScopeFormat] = {}


def register_scope_format(fmt: ScopeFormat) -> ScopeFormat:
    """Add ``fmt`` to :data:`SCOPE_FORMATS` (a name may be registered once)."""
    if fmt.name in SCOPE_FORMATS:
        raise ValueError(f"scope format {fmt.name!r} is already registered")
    SCOPE_FORMATS[fmt.name] = fmt
    return fmt


register_scope_format(ScopeFormat(
    "tektronix", read_tektronix_csv,
    "Tektronix TDS/TBS legacy CSV (also re-saved by a spreadsheet) and MSO/DPO new-style CSV",
    (tektronix_legacy_sample, tektronix_new_sample)))
register_scope_format(ScopeFormat(
    "rohde_schwarz", read_rohde_schwarz_csv, "Rohde & Schwarz RTB/RTM CSV",
    (rohde_schwarz_sample,)))


def scope_format_names() -> list[str]:
    """Return the allowed ``scope.format`` values, in registry order."""
    return list(SCOPE_FORMATS)


def read_scope(path, format: str) -> ScopeCapture:
    """Read an oscilloscope capture with the reader of ``format``.

    Parameters
    ----------
    path : path-like
    format : str
        A key of :data:`SCOPE_FORMATS`.

    Returns
    -------
    ScopeCapture

    Raises
    ------
    ValueError
        ``format`` is not registered (a manifest read by :func:`pipeline.session.read_manifest`
        has been checked against the registry already).
    FormatError
        The file does not follow the format.
    """
    try:
        fmt = SCOPE_FORMATS[format]
    except KeyError:
        raise ValueError(f"format must be one of {scope_format_names()}, got {format!r}") from None
    return fmt.read(path)
