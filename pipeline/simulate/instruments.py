"""Instruments: electrogoniometer (10-bit ADC), electrode voltages and oscilloscope acquisition.

Everything here is a pure function of its arguments and a ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline.simulate.stimulator import PULSE_PERIOD_S, PULSES_PER_BURST

__all__ = ["Goniometer", "goniometer_noise", "force_fluctuation", "electrode_vpp", "peak_detect",
           "quantise"]


@dataclass(frozen=True)
class Goniometer:
    """A potentiometer goniometer on the ATmega328's 10-bit ADC.

    Attributes
    ----------
    deg_per_count : float
        ADC step in degrees (the quantisation step).
    zero_count : int
        ADC count at a reading of 0 degrees.
    mount_deg : float
        Reading at theta_v = 0 (how the goniometer sits on the leg), degrees.
    noise_sd_deg : float
        Electrical noise before quantisation, degrees (white, per log row).
    slip_p : float
        Probability that the goniometer slips once during a trial.
    """

    deg_per_count: float = 270.0 / 1024
    zero_count: int = 512
    mount_deg: float = 0.0
    noise_sd_deg: float = 0.15
    slip_p: float = 0.1

    def to_dict(self) -> dict:
        """Return the fields as a plain dict (JSON-ready)."""
        return asdict(self)


def goniometer_noise(gon: Goniometer, n_rows: int, stim_rows: tuple[int, int],
                     rng: np.random.Generator, *, force_slip: bool | None = None):
    """Per-row noise and slip offset for one trial.

    Returns ``(noise_deg, slip_deg, slips)``: arrays of shape (n_rows,) and a list of
    ``{"row", "offset_deg"}`` slip events (the strap slides: a step that stays until the trial ends).
    A slip happens with probability ``slip_p`` (or exactly once when ``force_slip`` is True),
    at a random row while stimulation is on.
    """
    noise = rng.normal(0.0, gon.noise_sd_deg, n_rows)
    slip = np.zeros(n_rows)
    events = []
    happens = rng.random() < gon.slip_p
    row = int(rng.integers(stim_rows[0] + 1, max(stim_rows[1], stim_rows[0] + 2)))
    offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 2.5))
    if force_slip is not None:
        happens = force_slip
    if happens:
        slip[row:] = offset
        events.append({"row": row, "offset_deg": round(offset, 4)})
    return noise, slip, events


def force_fluctuation(n_slots: int, slot_s: float, *, sd: float, tau_s: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Relative muscle-force fluctuation: a stationary Ornstein-Uhlenbeck process, shape (n_slots,).

    Exact discretisation ``x[k+1] = a x[k] + sd sqrt(1 - a^2) w[k]`` with ``a = exp(-slot_s/tau_s)``,
    ``sd`` the stationary standard deviation.
    """
    from scipy.signal import lfilter

    a = float(np.exp(-slot_s / tau_s))
    w = rng.normal(0.0, sd * np.sqrt(1 - a * a), n_slots)
    w[0] = rng.normal(0.0, sd)
    return lfilter([1.0], [1.0, -a], w)


def electrode_vpp(amplitude_vpp, skin_scale: float, rng: np.random.Generator, *,
                  burst_sd: float = 0.01) -> np.ndarray:
    """Peak-to-peak voltage across the electrodes for each burst of amplitude ``amplitude_vpp``.

    The stimulator's amplitude is calibrated on a 1 kOhm load; the skin-electrode impedance
    scales it by ``skin_scale`` (about 0.8-0.97 here), and burst-to-burst variation adds a
    relative noise of ``burst_sd``.
    """
    amp = np.asarray(amplitude_vpp, float)
    return amp * skin_scale * (1.0 + rng.normal(0.0, burst_sd, amp.shape))


def quantise(v, step):
    """Round to the instrument's vertical resolution."""
    return np.round(np.asarray(v, float) / step) * step + 0.0  # + 0.0 turns -0.0 into 0.0


def peak_detect(t0_s: float, dt_s: float, n_times: int, burst_t_s: np.ndarray,
                burst_vpp: np.ndarray, *, noise_sd_v: float, rng: np.random.Generator):
    """Peak-detect acquisition of a burst train: per interval the (min, max) of the waveform.

    Interval i spans ``[t0 + i dt, t0 + (i + 1) dt)``. A burst of ``PULSES_PER_BURST`` biphasic
    pulses starting at ``burst_t_s`` with peak-to-peak ``burst_vpp`` swings to ``+vpp/2`` and
    ``-vpp/2``; an interval that overlaps a burst holds both extremes (the largest burst if it
    overlaps several), others hold only noise. Returns ``(vmin, vmax)`` of shape (n_times,).
    """
    burst_len = PULSES_PER_BURST * PULSE_PERIOD_S
    start = np.floor((burst_t_s - t0_s) / dt_s).astype(np.int64)
    stop = np.floor((burst_t_s + burst_len - t0_s) / dt_s).astype(np.int64)
    half = np.zeros(n_times)
    for offset in range(int((stop - start).max(initial=0)) + 1):
        i = start + offset
        ok = (i <= stop) & (i >= 0) & (i < n_times)
        np.maximum.at(half, i[ok], burst_vpp[ok] / 2)
    vmax = half + np.abs(rng.normal(0.0, noise_sd_v, n_times))
    vmin = -half - np.abs(rng.normal(0.0, noise_sd_v, n_times))
    return vmin, vmax
