"""Analysis stage: Kalman/RTS-smoothed angle, response metrics, trial correlations."""

from pipeline.analysis.correlation import TrialCorrelation, correlation_matrix, trial_correlation
from pipeline.analysis.metrics import ResponseMetrics, response_metrics, stimulation_window
from pipeline.analysis.smoothing import SmoothedAngle, estimate_measurement_noise, smooth_angle

__all__ = [
    "ResponseMetrics",
    "SmoothedAngle",
    "TrialCorrelation",
    "correlation_matrix",
    "estimate_measurement_noise",
    "response_metrics",
    "smooth_angle",
    "stimulation_window",
    "trial_correlation",
]
