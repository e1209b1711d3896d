"""Locate the data folders that ship with the package (JSON Schemas, report templates)."""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from pathlib import Path

_PACKAGE_NAMES = {"schemas": "pipeline._schemas", "reports": "pipeline._reports"}


def resource_dir(name: str) -> Path:
    """Return the folder ``schemas`` or ``reports``.

    In a source checkout (editable install) these are the top-level folders of the repository;
    in an installed wheel they are the packages ``pipeline._schemas`` and ``pipeline._reports``.
    """
    if name not in _PACKAGE_NAMES:
        raise ValueError(f"name must be one of {sorted(_PACKAGE_NAMES)}, got {name!r}")
    source = Path(__file__).resolve().parent.parent / name
    if source.is_dir():
        return source
    return Path(str(resources.files(_PACKAGE_NAMES[name])))


@cache
def load_schema(schema_name: str) -> dict:
    """Load ``schemas/<schema_name>.json`` (e.g. ``fes.JointAngle`` or ``session.schema``)."""
    path = resource_dir("schemas") / f"{schema_name}.json"
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)
