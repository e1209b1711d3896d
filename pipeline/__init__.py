"""fes-pipeline: batch analysis of functional electrical stimulation sessions.

The public API (DESIGN.md section 7) is imported lazily so that ``import pipeline`` stays cheap
in worker processes and a stage's heavy dependencies load only when that stage is used.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "read_session": "pipeline.store",
    "Session": "pipeline.store",
    "Trial": "pipeline.store",
    "smooth_angle": "pipeline.analysis.smoothing",
    "response_metrics": "pipeline.analysis.metrics",
    "trial_correlation": "pipeline.analysis.correlation",
    "fit_first_order": "pipeline.identify.first_order",
    "fit_arx": "pipeline.identify.arx",
    "select_arx": "pipeline.identify.arx",
    "design_pi": "pipeline.design.pi",
    "design_rst": "pipeline.design.rst",
}

# ``replay`` is bound eagerly: the submodule ``pipeline.replay`` (an ordinary module) would
# otherwise become this package's ``replay`` attribute the first time anything imports it, and
# ``from pipeline import replay`` would then return the module instead of the function
# (DESIGN.md section 7). Costs the numpy import (python-control still loads lazily).
from pipeline.replay import replay  # noqa: E402, F401

__all__ = sorted([*_EXPORTS, "replay"]) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
