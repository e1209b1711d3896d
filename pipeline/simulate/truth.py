"""Ground truth computed from the noise-free simulation: response metrics and first-order fits.

The metrics come from :func:`pipeline.analysis.metrics.response_metrics`, given the noise-free
angle as its own smoothed signal, so the definitions are exactly the pipeline's.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["trial_metrics", "open_loop_emd", "emd_threshold", "fit_first_order_truth",
           "METRIC_NAMES"]

#: Written into truth.json's ``metrics``. Beside the maximum overshoot and the final-entry
#: settling, the first-peak overshoot (the source's UM), the held-entry settling (the source's
#: TA) and the first entry into the band: the twin is compared with the source's table in the
#: source's own definitions (docs/simulation.md).
METRIC_NAMES = ("emd_s", "ppm_s", "overshoot_deg", "settling_s", "delta_v_vpp", "rise_time_s",
                "steady_error_deg", "overshoot_first_peak_deg", "settling_first_entry_s",
                "settling_held_s")


def emd_threshold(t_s, recorded_deg, stim_on_s, *, baseline_s: float = 0.5,
                  emd_min_deg: float = 0.5, emd_sigma_mult: float = 3.0) -> float:
    """Return the movement-onset threshold DOMAIN.md gives a recording, degrees.

    ``max(emd_min_deg, emd_sigma_mult * sigma)`` with sigma the population standard deviation of
    the RECORDED angle over ``[t_on - baseline_s, t_on)`` (the first 3 finite samples when that is
    empty), as :func:`pipeline.analysis.metrics.response_metrics` computes it. The noise-free
    angle has sigma 0, so without this the truth's EMD would use 0.5 deg where the recording's
    definition says up to 1.1 deg, and the comparison would measure the threshold, not the
    estimator (souza2019 seed 3: 59/62 EMDs within 0.15 s, 62/62 with the recording's threshold).
    """
    t = np.asarray(t_s, float)
    y = np.asarray(recorded_deg, float)
    finite = np.isfinite(y)
    idx = np.flatnonzero(finite & (t >= stim_on_s - baseline_s) & (t < stim_on_s))
    if idx.size == 0:
        idx = np.flatnonzero(finite)[:3]
    return max(emd_min_deg, emd_sigma_mult * float(np.std(y[idx])))


def trial_metrics(t_s, angle_deg, command_vpp, target_deg, stim_on_s, stim_off_s, *,
                  recorded_deg=None, envelope_t_s=None, envelope_vpp=None) -> dict:
    """Metrics of one trial, as a dict of the ``METRIC_NAMES`` (None where undefined).

    EMD uses the onset threshold of ``recorded_deg`` (the angle as logged) when given, see
    :func:`emd_threshold`; else 0.5 deg. ``delta_v_measured_vpp`` reads the electrode envelope
    (burst times on the trial clock and their electrode Vpp) when given.
    """
    from pipeline.analysis.metrics import response_metrics

    angle = np.asarray(angle_deg, float)
    h = 0.5 if recorded_deg is None else emd_threshold(t_s, recorded_deg, stim_on_s)
    m = response_metrics(t_s, angle, command_vpp, target_deg, stim_on_s, stim_off_s,
                         smoothed_deg=angle, angle_signal="raw", emd_min_deg=h,
                         envelope_t_s=envelope_t_s, envelope_vpp=envelope_vpp)
    out = {name: getattr(m, name) for name in METRIC_NAMES}
    if envelope_t_s is not None:
        out["delta_v_measured_vpp"] = m.delta_v_measured_vpp
    return out


def open_loop_emd(t_s, angle_deg, command_vpp, stim_on_s, stim_off_s, *,
                  recorded_deg=None) -> float | None:
    """Electromechanical delay of an open-loop test (the one response metric defined there).

    With the threshold of ``recorded_deg`` when given (:func:`emd_threshold`).
    """
    from pipeline.analysis.metrics import response_metrics

    angle = np.asarray(angle_deg, float)
    h = 0.5 if recorded_deg is None else emd_threshold(t_s, recorded_deg, stim_on_s)
    m = response_metrics(t_s, angle, command_vpp, None, stim_on_s, stim_off_s,
                         smoothed_deg=angle, kind="open_loop", angle_signal="raw",
                         emd_min_deg=h)
    return m.emd_s


def _fopdt_response(t_s, u, kp, tp, delay_s):
    """First order plus dead time driven by the zero-order-held input ``u`` on grid ``t_s``."""
    ts = float(np.median(np.diff(t_s)))
    a = math.exp(-ts / tp)
    shift = delay_s / ts
    n0 = int(math.floor(shift))
    frac = shift - n0
    ud = np.concatenate([np.zeros(n0 + 1), u])[: len(u) + 1]
    ud = (1 - frac) * ud[1:] + frac * ud[:-1]
    from scipy.signal import lfilter

    return lfilter([0.0, kp * (1 - a)], [1.0, -a], ud)


def fit_first_order_truth(t_s, command_vpp, angle_rel_deg, *, valid_fit_pct: float = 90.0) -> dict:
    """Best first-order-plus-dead-time model of the noise-free open-loop response.

    Simulation-error least squares over (kp, tp, delay) on the log grid, input zero-order held.
    ``valid`` is True when the fit explains the response to ``valid_fit_pct`` (NRMSE fit %,
    ``100 (1 - |y - yhat| / |y - mean y|)``): the criterion for "approximately first order".
    """
    from scipy.optimize import least_squares

    t = np.asarray(t_s, float)
    u = np.asarray(command_vpp, float)
    y = np.asarray(angle_rel_deg, float)
    umax = max(float(u.max()), 1e-9)
    kp0 = float(y.max()) / umax

    def resid(p):
        return _fopdt_response(t, u, p[0], p[1], p[2]) - y

    best = None
    for tp0 in (0.3, 1.0, 2.5):
        for d0 in (0.05, 0.3, 0.8):
            sol = least_squares(resid, [kp0, tp0, d0], bounds=([0, 0.02, 0], [10, 30, 3]))
            if best is None or sol.cost < best.cost:
                best = sol
    kp, tp, delay = (float(v) for v in best.x)
    err = np.linalg.norm(best.fun)
    fit = 100.0 * (1.0 - err / max(np.linalg.norm(y - y.mean()), 1e-12))
    return {"kp_deg_per_v": kp, "tp_s": tp, "delay_s": delay, "fit_pct": float(fit),
            "valid": bool(fit >= valid_fit_pct),
            "validity_rule": f"fit_pct >= {valid_fit_pct} (simulation-error NRMSE fit)"}
