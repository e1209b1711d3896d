"""The recorded controller fed the recorded angle reproduces the simulator's logged command.

Known answers: the simulator's own stimulator (``pipeline.simulate.engine.run_batch``) under each
control law, noise-free, with its start ramp; the replay's law, started with a zeroed memory (the
setpoint steps from 0 at the first row, the b = 1 laws' kick), must give the same command row
for row, and the start ramp read back from the log must be the simulator's. Replaying the law on
the simulator's true leg then reproduces the trial (the ISA twin is the default souza2019 cohort).
"""

import numpy as np
import pytest

from pipeline.replay import controller_on_record, replay, start_ramp_s
from pipeline.simulate.leg import ShankParams
from pipeline.simulate.stimulator import CONTROL_LAWS

from .test_replay_simulator import K_ON, N_STIM, RAMP_S, TS, EngineLeg, engine_run

FORMS = {"pi": "error", "isa": "isa"}  # the simulator's law name -> the controller's form


def engine_trial(params, kc, tc, law, ramp_s=RAMP_S):
    out = engine_run(params, kc, tc, ramp_s=ramp_s, law=CONTROL_LAWS.index(law))
    angle = out.counts[K_ON:, 0] * 1e-7   # what the controller read
    return angle, out.out_vpp[K_ON:, 0], out.angle_true_deg[K_ON:, 0]


@pytest.mark.parametrize("law", ["isa", "pi"])
@pytest.mark.parametrize("ramp_s", [RAMP_S, 1.35])
def test_the_law_on_the_recorded_angle_gives_the_logged_command(law, ramp_s):
    kc, tc = (2.5, 2.0) if law == "isa" else (2.11, 3.2)
    angle, logged, _ = engine_trial(ShankParams(b_nms=1.5), kc, tc, law, ramp_s)
    ref = np.full(N_STIM, 30.0)
    ctl = {"type": "pi", "kc": kc, "tc": tc, "form": FORMS[law]}
    res = controller_on_record(ctl, angle, ref, dt_s=TS, reference_before_deg=0.0)
    found = start_ramp_s(logged, res.command_vpp, TS)
    assert found == pytest.approx(ramp_s, rel=1e-9)
    gain = np.clip(np.arange(N_STIM) * TS / found, 0.0, 1.0)
    np.testing.assert_allclose(res.command_vpp * gain, logged, atol=1e-6)
    # the setpoint held from before the onset (no kick) is not the law that ran
    held = controller_on_record(ctl, angle, ref, dt_s=TS)
    assert np.max(np.abs(held.command_vpp * gain - logged)) > 0.5 * kc * (tc if law == "pi" else 1) * 30


def test_no_ramp_in_the_log_reads_none():
    law = np.linspace(10.0, 80.0, 50)
    assert start_ramp_s(law.copy(), law, 0.05) is None


def test_isa_replay_on_the_true_leg_reproduces_the_trial():
    params = ShankParams(b_nms=1.5)
    _, _, true = engine_trial(params, 2.5, 2.0, "isa")
    res = replay(EngineLeg(params), {"type": "pi", "kc": 2.5, "tc": 2.0, "form": "isa"},
                 np.full(N_STIM, 30.0), dt_s=TS, reference_before_deg=0.0)
    assert res.params["pi_form"] == "isa"
    np.testing.assert_allclose(res.angle_deg, true - true[0], atol=1e-3)
