"""Replay with the simulator's true plant reproduces its noise-free closed-loop trial.

The simulator integrates its legs in batches (``run_batch``); it has no per-trial
``reset()/step(u)`` object, so ``EngineLeg`` wraps its ``KneeBatch`` with ``run_batch``'s own
timing (1 ms steps, drive every 10 ms, start ramp and transport delay on that 10 ms grid). The
controller then runs only in ``replay``: agreement means the replay's I-P law, memory and clipping
are the simulator's.
"""

import numpy as np
import pytest

from pipeline.replay import replay
from pipeline.simulate.engine import DRIVE_EVERY, DT_S, BatchSpec, run_batch
from pipeline.simulate.leg import KneeBatch, ShankParams, fatigue_factor

TS, K_ON, N_STIM, RAMP_S, DELAY_S = 0.1, 5, 200, 1.0, 0.1


class EngineLeg:
    """One simulated leg stepped a log period at a time, as ``run_batch`` steps it."""

    def __init__(self, params: ShankParams):
        self.params = params

    def reset(self):
        self.knee = KneeBatch([self.params])
        self.j = 0
        self.pending = [(0.0, 0.0)] * int(round(DELAY_S / (DT_S * DRIVE_EVERY)))
        self.drive = (0.0, 0.0)
        self.start_deg = float(self.knee.angle_deg()[0])

    def step(self, u_vpp, antagonist_vpp=0.0):
        for _ in range(int(round(TS / DT_S))):
            if self.j % DRIVE_EVERY == 0:
                ramp = min(self.j * DT_S / RAMP_S, 1.0)
                fat = float(fatigue_factor(self.j * DT_S, 1.0, self.params))
                q, h = self.knee.drive(np.array([min(u_vpp, 242.0) * ramp]),
                                       np.array([antagonist_vpp * ramp]), fat)
                self.pending.append((float(q[0]), float(h[0])))
                self.drive = self.pending.pop(0)
            self.knee.step(np.array([self.drive[0]]), np.array([self.drive[1]]), DT_S)
            self.j += 1
        return float(self.knee.angle_deg()[0]) - self.start_deg


def engine_run(params, kc, tc, *, ratio=0.0, ramp_s=RAMP_S, law=None):
    """One noise-free closed-loop trial of ``run_batch`` (target 30 deg); ``law`` a CONTROL_LAWS
    index (None: the engine's default, the printed I-P law)."""
    n_rows = K_ON + N_STIM

    def one(v, dtype=float):
        return np.array([v], dtype=dtype)

    spec = BatchSpec(
        ts_s=one(TS), n_rows=one(n_rows, int), k_on=one(K_ON, int), n_stim_rows=one(N_STIM, int),
        closed=one(True, bool), kc=one(kc), tc=one(tc), target_deg=one(30.0), v_ol_vpp=one(0.0),
        ratio=one(ratio), ramp_s=one(ramp_s), max_vpp=one(242.0), delay_s=one(DELAY_S),
        f0=one(1.0), fatigue_min=one(params.fatigue_min), fatigue_tau_s=one(params.fatigue_tau_s),
        noise_deg=np.zeros((n_rows, 1)), slip_deg=np.zeros((n_rows, 1)), mount_deg=one(0.0),
        deg_per_count=one(1e-7), force_noise=np.zeros((0, 1)),
        law=None if law is None else one(law, int))
    return run_batch(KneeBatch([params]), spec)


def noise_free_trial(params, kc, tc, ratio):
    out = engine_run(params, kc, tc, ratio=ratio)
    angle = out.angle_true_deg[K_ON:, 0]
    return angle - angle[0], out.u[K_ON:, 0]


@pytest.mark.parametrize(("kc", "tc", "b_nms", "ratio"), [
    (2.11, 3.20, 1.5, 0.0), (3.99, 1.93, 2.0, 0.0), (1.78, 2.74, 1.2, 0.085)],
    ids=["souza-test-1", "souza-test-16", "souza-test-14-q+i"])
def test_true_plant_replay_reproduces_the_noise_free_trial(kc, tc, b_nms, ratio):
    params = ShankParams(b_nms=b_nms)
    angle, u = noise_free_trial(params, kc, tc, ratio)
    res = replay(EngineLeg(params), {"type": "pi", "kc": kc, "tc": tc}, np.full(N_STIM, 30.0),
                 dt_s=TS, antagonist_ratio=ratio)
    assert res.success
    assert np.corrcoef(angle, res.angle_deg)[0, 1] > 0.99
    assert np.sqrt(np.mean((angle - res.angle_deg) ** 2)) < 1e-3  # degrees
    np.testing.assert_allclose(res.controller_output_vpp, u, atol=1e-3)
