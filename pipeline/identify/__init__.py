"""Plant identification: first order plus dead time, ARX, validation, python-control conversion.

The plant interface design and replay build on is :mod:`pipeline.identify.plant`.

ARX delays follow MATLAB (``nk`` = total input delay in samples); fit percent is
``100 (1 - ||y - yhat|| / ||y - mean y||)``, labelled simulation or 1-step prediction.
"""

from .arx import (
    DELAY_CONVENTION,
    ArxFit,
    ArxSelection,
    arx_validation_fit_pct,
    fit_arx,
    persistent_excitation_order,
    select_arx,
    simulate_arx,
)
from .convert import arx_to_tf, first_order_to_continuous, first_order_to_tf
from .first_order import FirstOrderFit, fit_first_order, simulate_first_order
from .plant import ArxPlant, FirstOrderPlant, HammersteinPlant, Plant, SecondOrderPlant
from .validation import (
    CorrelationTest,
    fit_percent,
    input_residual_xcorr_test,
    whiteness_test,
)

__all__ = ["DELAY_CONVENTION", "ArxFit", "ArxPlant", "ArxSelection", "CorrelationTest",
           "FirstOrderFit", "FirstOrderPlant", "HammersteinPlant", "Plant", "SecondOrderPlant",
           "arx_to_tf", "arx_validation_fit_pct", "first_order_to_continuous",
           "first_order_to_tf", "fit_arx", "fit_first_order", "fit_percent",
           "input_residual_xcorr_test", "persistent_excitation_order", "select_arx",
           "simulate_arx", "simulate_first_order", "whiteness_test"]
