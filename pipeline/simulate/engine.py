"""Batched closed-loop simulation: many trials integrated side by side on one 1 ms grid.

Every quantity is an array over trials, so the Python loop runs over time steps only and each step
costs a handful of numpy operations whatever the number of trials. Trials never interact: each
element is computed from its own parameters and noise, so a trial's result does not depend on
which other trials share the batch.

Timing model per trial: log rows (= control updates) at ``k * ts_s``; stimulation on for rows
``k_on <= k < k_on + n_stim_rows``; the controller's notion of the output at time t is
``clip(u, 0, max_vpp) * ramp(t - t_on)``; the physical bursts leave the stimulator ``latency_s``
later (I2C transfer and burst phase), and the muscle answers ``emd_s`` after that (both applied as
one transport delay, on the 10 ms grid on which the drive is evaluated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains, law_increment, pi_increment

DT_S = 1e-3
DRIVE_EVERY = 10  # steps between drive evaluations (the pulse generator's ramp resolution)

__all__ = ["DT_S", "BatchSpec", "BatchResult", "run_batch"]


@dataclass(frozen=True)
class BatchSpec:
    """What to simulate, one element per trial (all arrays of shape (n,) unless noted).

    Attributes
    ----------
    ts_s : control/log period, s (a multiple of 1 ms).
    n_rows : number of log rows.
    k_on : row index at which stimulation switches on.
    n_stim_rows : number of rows with stimulation on.
    closed : bool, closed loop (PI) or open loop (constant ``v_ol_vpp``).
    kc, tc, target_deg : PI settings and setpoint (ignored in open loop).
    v_ol_vpp : open-loop amplitude.
    ratio : antagonist amplitude / agonist amplitude.
    ramp_s, max_vpp : start ramp duration and output clip.
    delay_s : latency + physiological EMD, s.
    f0, fatigue_min, fatigue_tau_s : fatigue at trial start and its law (see ``leg``).
    noise_deg : (n_rows_max, n) goniometer noise per row, degrees.
    slip_deg : (n_rows_max, n) goniometer slip offset per row (cumulative), degrees.
    mount_deg : goniometer reading at theta_v = 0 minus 0, degrees (mounting offset).
    deg_per_count : ADC step, degrees.
    force_noise : (n_slots_max, n) relative fluctuation of the agonist force per 10 ms slot
        (physiological force variability: the torque is ``drive * (1 + force_noise)``).
    law : (n,) int, optional
        Index into :data:`pipeline.simulate.stimulator.CONTROL_LAWS` per trial; default every
        trial the printed I-P law (index 0).
    """

    ts_s: np.ndarray
    n_rows: np.ndarray
    k_on: np.ndarray
    n_stim_rows: np.ndarray
    closed: np.ndarray
    kc: np.ndarray
    tc: np.ndarray
    target_deg: np.ndarray
    v_ol_vpp: np.ndarray
    ratio: np.ndarray
    ramp_s: np.ndarray
    max_vpp: np.ndarray
    delay_s: np.ndarray
    f0: np.ndarray
    fatigue_min: np.ndarray
    fatigue_tau_s: np.ndarray
    noise_deg: np.ndarray
    slip_deg: np.ndarray
    mount_deg: np.ndarray
    deg_per_count: np.ndarray
    force_noise: np.ndarray
    law: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of trials in the batch."""
        return int(self.ts_s.shape[0])

    def __post_init__(self):
        n = self.ts_s.shape[0]
        for name, value in self.__dict__.items():
            if value is None:
                continue
            if name == "force_noise":
                if value.ndim != 2 or value.shape[1] != n:
                    raise ValueError(f"BatchSpec.force_noise has shape {value.shape}, expected "
                                     f"(n_slots, {n})")
            elif name in ("noise_deg", "slip_deg"):
                if value.shape != (int(self.n_rows.max()), n):
                    raise ValueError(f"BatchSpec.{name} has shape {value.shape}, expected "
                                     f"({int(self.n_rows.max())}, {n})")
            elif value.shape != (n,):
                raise ValueError(f"BatchSpec.{name} has shape {value.shape}, expected ({n},)")
        if self.law is not None and not np.all((self.law >= 0) & (self.law < len(CONTROL_LAWS))):
            raise ValueError(f"BatchSpec.law must index CONTROL_LAWS {CONTROL_LAWS}")
        sub = self.ts_s / DT_S
        if not np.allclose(sub, np.round(sub)):
            raise ValueError("every ts_s must be a multiple of 1 ms")


@dataclass(frozen=True)
class BatchResult:
    """Per-row results, arrays of shape (n_rows_max, n); rows past a trial's ``n_rows`` are 0.

    Attributes
    ----------
    angle_true_deg : noise-free goniometer-frame angle at each row time.
    counts : ADC reading the controller saw (without the zero count), integer.
    u : internal controller output (unclipped).
    out_vpp : agonist amplitude the stimulator output (clipped and ramped).
    """

    angle_true_deg: np.ndarray
    counts: np.ndarray
    u: np.ndarray
    out_vpp: np.ndarray


def run_batch(plant, spec: BatchSpec) -> BatchResult:
    """Integrate ``plant`` (a batched plant: ``drive``, ``step``, ``angle_deg``) under ``spec``."""
    n = spec.n
    idx = np.arange(n)
    n_sub = np.round(spec.ts_s / DT_S).astype(np.int64)
    sub_gcd = int(np.gcd.reduce(n_sub))
    n_rows_max = int(spec.n_rows.max())
    n_steps = int((spec.n_rows * n_sub).max())
    t_on = spec.k_on * spec.ts_s
    t_off = (spec.k_on + spec.n_stim_rows) * spec.ts_s
    k_off = spec.k_on + spec.n_stim_rows
    delay_slots = np.round(spec.delay_s / (DT_S * DRIVE_EVERY)).astype(np.int64)
    n_buf = int(delay_slots.max()) + 2
    buf1 = np.zeros((n_buf, n))
    buf2 = np.zeros((n_buf, n))

    angle_rows = np.zeros((n_rows_max, n))
    count_rows = np.zeros((n_rows_max, n), dtype=np.int64)
    u_rows = np.zeros((n_rows_max, n))
    out_rows = np.zeros((n_rows_max, n))

    u_held = np.zeros(n)
    y_prev = np.zeros(n)
    base = np.zeros(n)
    r = np.where(spec.closed, spec.target_deg, 0.0)
    d1 = np.zeros(n)
    d2 = np.zeros(n)
    ki, kp, b_sp = _gains(spec)
    general = spec.law is not None and bool(np.any(spec.law != 0))

    for j in range(n_steps):
        if j % sub_gcd == 0:
            due = (j % n_sub == 0) & (j // n_sub < spec.n_rows)
            if due.any():
                m = idx[due]
                k = j // n_sub[m]
                ang = plant.angle_deg()[m] + spec.mount_deg[m]
                counts = np.round((ang + spec.noise_deg[k, m] + spec.slip_deg[k, m])
                                  / spec.deg_per_count[m]).astype(np.int64)
                meas = counts * spec.deg_per_count[m]
                on = (k >= spec.k_on[m]) & (k < k_off[m])
                first = k == spec.k_on[m]
                base[m] = np.where(first, meas, base[m])
                y = np.where(on, meas - base[m], 0.0)
                yp = np.where(first, 0.0, y_prev[m])
                up = np.where(first, 0.0, u_held[m])
                u_cl = up + pi_increment(r[m], r[m], y, yp, kc=spec.kc[m], tc=spec.tc[m],
                                         ts_s=spec.ts_s[m])
                if general:
                    # The setpoint steps from 0 to r at the first row (the b = 1 laws' kick).
                    rp = np.where(first, 0.0, r[m])
                    u_gen = up + law_increment(r[m], rp, y, yp, ki=ki[m], kp=kp[m], b=b_sp[m],
                                               ts_s=spec.ts_s[m])
                    u_cl = np.where(spec.law[m] == 0, u_cl, u_gen)
                u = np.where(on, np.where(spec.closed[m], u_cl, spec.v_ol_vpp[m]), 0.0)
                y_prev[m] = y
                u_held[m] = u
                ramp = np.clip((k - spec.k_on[m]) * spec.ts_s[m] / spec.ramp_s[m], 0.0, 1.0)
                angle_rows[k, m] = ang
                count_rows[k, m] = counts
                u_rows[k, m] = u
                out_rows[k, m] = np.clip(u, 0.0, spec.max_vpp[m]) * ramp * on
        if j % DRIVE_EVERY == 0:
            t = j * DT_S
            active = (t >= t_on) & (t < t_off)
            amp = (np.clip(u_held, 0.0, spec.max_vpp)
                   * np.clip((t - t_on) / spec.ramp_s, 0.0, 1.0) * active)
            t_stim = np.clip(t - t_on, 0.0, t_off - t_on)
            fat = spec.fatigue_min + (spec.f0 - spec.fatigue_min) * np.exp(-t_stim / spec.fatigue_tau_s)
            slot = j // DRIVE_EVERY
            b1, b2 = plant.drive(amp, spec.ratio * amp, fat)
            if slot < spec.force_noise.shape[0]:
                b1 = b1 * (1.0 + spec.force_noise[slot])
            buf1[slot % n_buf] = b1
            buf2[slot % n_buf] = b2
            read = (slot - delay_slots) % n_buf
            d1 = np.where(slot >= delay_slots, buf1[read, idx], 0.0)
            d2 = np.where(slot >= delay_slots, buf2[read, idx], 0.0)
        plant.step(d1, d2, DT_S)
    return BatchResult(angle_true_deg=angle_rows, counts=count_rows, u=u_rows, out_vpp=out_rows)


def _gains(spec: BatchSpec):
    """Per-trial (ki, kp, b) of each trial's law (I-P where ``spec.law`` is None)."""
    law = np.zeros(spec.n, np.int64) if spec.law is None else spec.law
    ki, kp, b = np.zeros(spec.n), np.zeros(spec.n), np.zeros(spec.n)
    tc = np.where(spec.tc > 0, spec.tc, 1.0)  # open-loop rows carry tc = 0; their gains are unused
    for code, name in enumerate(CONTROL_LAWS):
        sel = law == code
        g = law_gains(spec.kc[sel], tc[sel], name)
        ki[sel], kp[sel], b[sel] = g
    return ki, kp, b
