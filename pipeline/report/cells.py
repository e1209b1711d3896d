"""Table cells of the HTML reports: numbers, text, links and footnoted missing values.

A section builder returns tables as ``{"headers", "rows", "notes", "caption"}`` mappings (see
:func:`table`); every row is a list of cells ``{"text", "note", "cls"}`` (plus ``href`` for a
link and ``title`` for a hover text). A missing value prints a dash with a footnote giving its
reason; each distinct reason is numbered once per table (:class:`Notes`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

DASH = "—"
#: The reason printed for a value that analysis.json leaves empty without saying why.
NO_REASON = "not measured; analysis.json gives no reason"


def is_missing(value) -> bool:
    """Return True for None, pandas NA and NaN (a value that was not measured)."""
    if value is None or value is pd.NA:
        return True
    return isinstance(value, float) and math.isnan(value)


def fmt(value, digits: int = 2) -> str:
    """Format ``value`` with ``digits`` decimals (ints as ints, bools as yes/no, missing as a dash)."""
    if is_missing(value):
        return DASH
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    try:
        return f"{float(value):.{digits}f}"
    except (TypeError, ValueError):
        return str(value)


class Notes:
    """Footnotes of one table: each distinct reason gets one number."""

    def __init__(self):
        self.items: list[str] = []

    def cell(self, value, reason: str | None = None, digits: int = 2, cls: str = "num") -> dict:
        """Return a cell for ``value``; a missing value carries the footnote of ``reason``.

        Parameters
        ----------
        value : object
            The number (or text, with ``cls="text"``).
        reason : str, optional
            Why the value is missing (ignored when it is present).
        digits : int, default 2
            Decimals of a number.
        cls : {"num", "text"}
            Right-aligned number or text.
        """
        text = fmt(value, digits) if cls == "num" else (DASH if is_missing(value) else str(value))
        note = None
        if is_missing(value) and reason:
            if reason not in self.items:
                self.items.append(reason)
            note = self.items.index(reason) + 1
        return {"text": text, "note": note, "cls": cls + (" na" if is_missing(value) else "")}


def text(value, cls: str = "text") -> dict:
    """Return a text cell (a dash when missing)."""
    return {"text": DASH if is_missing(value) else str(value), "note": None, "cls": cls}


def kind_cell(kind) -> dict:
    """Return the trial-kind cell: ``closed_loop`` printed as "closed loop", never broken inside a word."""
    value = kind.replace("_", " ") if isinstance(kind, str) else kind
    return text(value, cls="text kind")


def link(label: str, href: str) -> dict:
    """Return a cell that links ``label`` to ``href`` (a relative link)."""
    return {"text": label, "note": None, "cls": "text", "href": href}


def table(headers: Sequence[str], rows: list[list[dict]], notes: Notes | None = None, *,
          caption: str = "", row_classes: Sequence[str] | None = None) -> dict:
    """Return a table for the ``m.table`` macro of ``reports/_macros.html.j2``.

    Parameters
    ----------
    headers : sequence of str
        Column headers (with units).
    rows : list of list of dict
        Cells (:func:`text`, :meth:`Notes.cell`, :func:`link`).
    notes : Notes, optional
        The footnotes the cells refer to.
    caption : str, optional
        Table caption.
    row_classes : sequence of str, optional
        One CSS class per row (``"recommended"`` marks a row).
    """
    classes = list(row_classes) if row_classes is not None else [""] * len(rows)
    if len(classes) != len(rows):
        raise ValueError(f"row_classes has {len(classes)} entries for {len(rows)} rows")
    return {"headers": list(headers), "rows": rows, "notes": notes.items if notes else [],
            "caption": caption, "row_classes": classes}


def section(mapping, key: str) -> Mapping:
    """Return ``mapping[key]`` when it is a mapping, else an empty mapping (missing or null)."""
    value = (mapping or {}).get(key) if isinstance(mapping, Mapping) else None
    return value if isinstance(value, Mapping) else {}
