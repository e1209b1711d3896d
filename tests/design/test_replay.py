"""Replay: python-control's closed loops are the oracle; saturation and delay on closed forms."""

import control as ct
import numpy as np
import pytest

from pipeline.design.lqr import design_lqr, shank_state_space
from pipeline.design.rst import design_rst, p_from_specs
from pipeline.replay import ReplayResult, pi_polynomials, replay

DT = 0.1
KC, TC = 2.0, 1.5


def fopdt(kp=0.5, tp=2.0, k_delay=3, dt=DT):
    g = ct.c2d(ct.tf([kp], [tp, 1.0]), dt, method="zoh")
    return g * ct.tf([1.0], [1.0] + [0.0] * k_delay, dt=dt) if k_delay else g


class FixedGoniometer:
    """A leg strapped still (souza2019 Table 1 bench test): the angle never moves."""

    def __init__(self):
        self.inputs = []

    def reset(self):
        self.inputs = []

    def step(self, u_vpp, antagonist_vpp=None):
        self.inputs.append((u_vpp, antagonist_vpp))
        return 0.0


def tustin(num, den, dt=DT):
    return ct.c2d(ct.tf(num, den), dt, method="tustin")


@pytest.mark.parametrize("form", ["ip", "error", "isa"])
def test_pi_equals_python_control_closed_loop_without_saturation(form):
    g = fopdt()
    n = 400
    t = np.arange(n) * DT
    ref = np.where(t < 20, 30.0, 22.0)
    res = replay(g, {"type": "pi", "kc": KC, "tc": TC}, ref, dt_s=DT, max_vpp=1e9, pi_form=form,
                 reference_before_deg=0.0)  # python-control: zero initial conditions
    assert res.success and not res.saturated.any()
    if form == "isa":
        c = tustin([KC * TC, KC], [TC, 0.0])      # Kc (1 + 1/(Tc s))
        y = ct.forced_response(ct.feedback(c * g, 1), t, ref).outputs
    else:
        c = tustin([KC * TC, KC], [1.0, 0.0])     # Kc (Tc s + 1)/s
        if form == "ip":                          # setpoint only through Kc/s
            y = ct.forced_response(ct.feedback(g, c) * tustin([KC], [1.0, 0.0]), t, ref).outputs
        else:
            y = ct.forced_response(ct.feedback(c * g, 1), t, ref).outputs
    np.testing.assert_allclose(res.angle_deg, y, atol=1e-8)
    assert res.angle_deg[-1] == pytest.approx(22.0, abs=1e-3)


def test_ip_law_matches_the_printed_difference_equation():
    r, s, t = pi_polynomials(KC, TC, dt_s=DT, form="ip")
    np.testing.assert_allclose(t, [KC * DT / 2, KC * DT / 2])
    np.testing.assert_allclose(r, [KC * (DT / 2 + TC), -KC * (TC - DT / 2)])
    np.testing.assert_allclose(s, [1.0, -1.0])


def test_rst_replay_equals_closed_loop_and_tracks():
    a = np.array([1.0, -1.3, 0.42])
    b = np.array([0.0, 0.0, 0.1, 0.2])
    des = design_rst(a, b, p_from_specs(2.0, 5.0, DT, aux_poles=[0.2, 0.1]))
    g = ct.tf(np.pad(b, (0, 1)), np.pad(a, (0, 2)), dt=DT)  # q^-1 polynomials as z-polynomials
    n = 200
    t = np.arange(n) * DT
    res = replay(g, des.to_controller(), np.full(n, 10.0), dt_s=DT, max_vpp=1e9)
    size = max(b.size, des.p.size)  # same power of z on both sides keeps the delay
    closed = ct.tf(des.t[0] * np.pad(b, (0, size - b.size)), np.pad(des.p, (0, size - des.p.size)),
                   dt=DT)
    y = ct.forced_response(closed, t, np.full(n, 10.0)).outputs
    np.testing.assert_allclose(res.angle_deg, y, atol=1e-8)
    assert res.angle_deg[-1] == pytest.approx(10.0, abs=1e-6)  # T = P(1)/B(1): unit gain


def test_saturation_and_windup_closed_form():
    # fixed goniometer: u ramps at Kc r per second (I-P), clips at max_vpp; r goes to -r at m.
    # The setpoint is held from before the start, so each sample adds Kc Ts r from k = 0 on.
    n, m, r0, vmax = 260, 120, 30.0, 242.0
    ref = np.where(np.arange(n) < m, r0, -r0)
    rate = KC * DT * r0
    k = np.arange(n)
    wound = np.where(k < m, rate * (k + 1), rate * m - rate * (k - m))
    res = replay(FixedGoniometer(), {"type": "pi", "kc": KC, "tc": TC}, ref, dt_s=DT,
                 max_vpp=vmax)
    np.testing.assert_allclose(res.controller_output_vpp, wound, atol=1e-9)
    np.testing.assert_allclose(res.command_vpp, np.clip(wound, 0, vmax), atol=1e-9)
    np.testing.assert_array_equal(res.saturated, (wound > vmax) | (wound < 0))
    # anti-windup: the memory holds max_vpp, so the output leaves saturation right after m
    aw = replay(FixedGoniometer(), {"type": "pi", "kc": KC, "tc": TC}, ref, dt_s=DT,
                max_vpp=vmax, anti_windup=True)
    k_sat = int(np.ceil(vmax / rate - 1))  # first sample above max_vpp
    expected = np.clip(wound, 0, vmax)
    expected[k_sat:m] = vmax
    expected[m:] = np.clip(vmax - rate * (k[m:] - m), 0, vmax)
    np.testing.assert_allclose(aw.command_vpp, expected, atol=1e-9)
    first_below = m + int(np.argmax(res.command_vpp[m:] < vmax))
    assert first_below - m == int(np.floor((wound[m - 1] - vmax) / rate)) + 1
    assert np.argmax(aw.command_vpp[m:] < vmax) == 1
    # a setpoint stepping at sample 0 integrates only half a period on the first sample
    step = replay(FixedGoniometer(), {"type": "pi", "kc": KC, "tc": TC}, ref, dt_s=DT,
                  reference_before_deg=0.0)
    np.testing.assert_allclose(step.controller_output_vpp[:m], rate * (k[:m] + 0.5), atol=1e-9)


def test_input_delay_shifts_by_whole_samples():
    g = fopdt(k_delay=0)
    ref = np.full(150, 30.0)
    ctl = {"type": "pi", "kc": KC, "tc": TC}
    delayed = replay(g, ctl, ref, dt_s=DT, input_delay_s=4 * DT)
    np.testing.assert_allclose(delayed.angle_deg, replay(fopdt(k_delay=4), ctl, ref,
                                                          dt_s=DT).angle_deg, atol=1e-12)
    leg = FixedGoniometer()
    res = replay(leg, ctl, ref, dt_s=DT, input_delay_s=4 * DT)
    seen = np.array([u for u, _ in leg.inputs])
    np.testing.assert_allclose(seen[4:], res.command_vpp[: len(seen) - 4], atol=0)
    np.testing.assert_array_equal(seen[:4], 0.0)
    assert res.params["input_delay_samples"] == 4
    with pytest.raises(ValueError, match="whole number of samples"):
        replay(g, ctl, ref, dt_s=DT, input_delay_s=0.25)


def test_ramps_and_antagonist():
    ref = np.full(100, 30.0)
    ctl = {"type": "pi", "kc": KC, "tc": TC}
    res = replay(FixedGoniometer(), ctl, ref, dt_s=DT, ramp_vpp_per_s=10.0)
    t = np.arange(100) * DT
    np.testing.assert_allclose(res.command_vpp, np.minimum(res.controller_output_vpp, 10.0 * t))
    assert res.saturated[0] and res.saturated[-1]
    leg = FixedGoniometer()
    res = replay(leg, ctl, ref, dt_s=DT, ramp_s=2.0, antagonist_ratio=0.08)
    np.testing.assert_allclose(res.command_vpp, np.clip(res.controller_output_vpp, 0, 242.0)
                               * np.minimum(t / 2.0, 1))
    np.testing.assert_allclose(res.antagonist_vpp, 0.08 * res.command_vpp)
    np.testing.assert_allclose([a for _, a in leg.inputs], 0.08 * res.command_vpp[:-1])
    np.testing.assert_array_equal(res.saturated, res.controller_output_vpp > 242.0)  # ramp: no


def test_lqr_replay_on_the_shank_model_equals_the_discrete_closed_loop():
    plant_c = shank_state_space(pulse_unit_s=1e-4, output_unit="deg")
    des = design_lqr(plant_c, [1, 0.5, 0], 1.0, dt_s=0.01)  # gentle: the pulse stays >= 0
    plant = des.sys
    n = 600
    t = np.arange(n) * 0.01
    res = replay(plant, des.to_controller(), np.full(n, 30.0), dt_s=0.01, max_vpp=1e9)
    cl = ct.ss(plant.A - plant.B @ des.k[None, :], plant.B * des.n, plant.C, 0, dt=0.01)
    y = ct.forced_response(cl, t, np.full(n, 30.0)).outputs
    np.testing.assert_allclose(res.angle_deg, y, atol=1e-9)
    assert not res.saturated.any()
    assert res.angle_deg[-1] == pytest.approx(30.0, abs=0.05)  # nbar: unit static gain
    # the note's cheap-control design under a hypothetical 500 us cap (5 units of 100 us): the
    # LQR clips its own pulse width in us, whatever the amplitude limit max_vpp says
    fast = design_lqr(plant_c, [1, 0.5, 1e-5], 1e-5, dt_s=0.01)
    capped = replay(fast.sys, fast.to_controller(), np.full(n, 30.0), dt_s=0.01, max_vpp=5.0)
    assert capped.command_unit == "us" and capped.params["limits"] == [0.0, 5.0]
    assert capped.saturated.any() and capped.command_vpp.max() == pytest.approx(500.0)
    lower = replay(fast.sys, {**fast.to_controller(), "max_pulse_us": 300.0}, np.full(n, 30.0),
                   dt_s=0.01, max_vpp=1e9)
    assert lower.command_vpp.max() == pytest.approx(300.0)
    np.testing.assert_allclose(lower.command_vpp, np.clip(lower.controller_output_vpp, 0, 300))
    assert res.command_unit == "us"
    np.testing.assert_allclose(res.command_vpp, res.controller_output_vpp)  # never clipped
    with pytest.raises(ValueError, match="StateSpace plant"):
        replay(ct.tf(plant), des.to_controller(), np.full(n, 30.0), dt_s=0.01)


def test_divergence_is_reported_not_raised():
    unstable = ct.tf([1.0], [1.0, -1.5], dt=DT)
    res = replay(unstable, {"type": "rst", "r": [0.0], "s": [1.0], "t": [1.0]},
                 np.full(2000, 1.0), dt_s=DT, max_vpp=np.finfo(float).max)
    assert not res.success and "diverged" in res.message
    assert np.isnan(res.angle_deg[-1])


@pytest.mark.parametrize(("plant", "controller", "word"), [
    (ct.tf([1.0], [1.0, 1.0]), {"type": "pi", "kc": 1, "tc": 1}, "discrete"),
    (ct.tf([1.0], [1.0, -0.5], dt=0.05), {"type": "pi", "kc": 1, "tc": 1}, "dt_s"),
    (ct.tf([1.0, 0.0], [1.0, -0.5], dt=DT), {"type": "pi", "kc": 1, "tc": 1}, "strictly proper"),
    (ct.tf([1.0], [1.0, -0.5], dt=DT), {"type": "pid"}, "type"),
    (ct.tf([1.0], [1.0, -0.5], dt=DT), {"type": "pi", "kc": 1}, "tc"),
    (ct.tf([1.0], [1.0, -0.5], dt=DT), {"type": "pi", "kc": -1, "tc": 1}, "kc"),
    ("leg", {"type": "pi", "kc": 1, "tc": 1}, "reset"),
], ids=["continuous", "dt", "proper", "type", "missing", "negative", "object"])
def test_bad_inputs(plant, controller, word):
    with pytest.raises((ValueError, TypeError), match=word):
        replay(plant, controller, np.ones(10), dt_s=DT)


def test_result_checks_shapes():
    z = np.zeros(3)
    with pytest.raises(ValueError, match="does not match the time vector"):
        ReplayResult(t_s=np.arange(3.0), reference_deg=z, angle_deg=np.zeros(2), command_vpp=z,
                     controller_output_vpp=z, antagonist_vpp=z, saturated=np.zeros(3, bool),
                     success=True, message="ok")
