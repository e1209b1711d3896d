"""The controller registry: one conformance check over every registered law, and a fake law added
by touching only this file (a registry entry), replayed and shown in the tables."""

import numpy as np
import pytest

from pipeline import controllers
from pipeline.controllers import CONTROLLERS, Controller, controller_from_spec, register, stack
from pipeline.design.lqr import design_lqr, shank_state_space
from pipeline.identify.convert import first_order_to_tf
from pipeline.replay import replay, replay_batch

DT = 0.1
EXAMPLES = {
    "pi": {"type": "pi", "kc": 2.0, "tc": 1.5},
    "rst": {"type": "rst", "r": [0.8, -0.5], "s": [1.0, -1.0], "t": [0.3]},
    "lqr": design_lqr(shank_state_space(pulse_unit_s=1e-4, output_unit="deg"), [1, 0.5, 0], 1.0,
                      dt_s=DT).to_controller(),
}


def _plant_for(law):
    if law.needs_state:
        return design_lqr(shank_state_space(pulse_unit_s=1e-4, output_unit="deg"), [1, 0.5, 0],
                          1.0, dt_s=DT).sys
    return first_order_to_tf(0.6, 0.9, 0.3, DT)


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_every_registered_law_conforms(kind):
    assert set(EXAMPLES) <= set(CONTROLLERS)
    law = controller_from_spec(EXAMPLES[kind])
    assert isinstance(law, CONTROLLERS[kind]) and law.type == kind
    again = controller_from_spec(law.to_spec())
    assert again.to_spec() == law.to_spec()
    assert isinstance(law.describe(), str) and law.describe()
    assert law.unit in ("Vpp", "us")
    lo, hi = law.limits(242.0)
    assert lo < hi
    g = _plant_for(law)
    ref = np.full(80, 20.0)
    one = replay(g, law.to_spec(), ref, dt_s=DT)
    assert one.command_unit == law.unit
    assert np.all(one.command_vpp >= lo * law.output_scale - 1e-12)
    batch = replay_batch([g, g], law, ref, dt_s=DT)
    np.testing.assert_allclose(batch.angle_deg[..., 0, :], one.angle_deg, atol=1e-9)
    with pytest.raises(ValueError, match="missing"):
        controller_from_spec({"type": kind})


def test_unknown_type_names_the_registered_ones():
    with pytest.raises(ValueError, match="'lqr', 'pi', 'rst'"):
        controller_from_spec({"type": "pid"})
    with pytest.raises(ValueError, match="one type"):
        stack([controller_from_spec(EXAMPLES["pi"]), controller_from_spec(EXAMPLES["rst"])])


class _Proportional(Controller):
    """A fake law, ``v = kp (r - y) + bias``: added by this test with a registry entry only."""

    type = "fake_p"

    def __init__(self, kp, bias):
        self.kp, self.bias = np.asarray(kp, float), float(bias)

    @classmethod
    def from_spec(cls, spec):
        return cls(spec["kp"], spec.get("bias", 0.0))

    def to_spec(self):
        return {"type": self.type, "kp": self.kp.tolist(), "bias": self.bias}

    def describe(self):
        return f"P controller kp = {self.kp} Vpp/deg"

    def gains(self):
        return {"kc": self.kp.tolist(), "tc": None}

    @property
    def batch_shape(self):
        return self.kp.shape

    def start(self, shape, *, dt_s, r_before, y_before):  # noqa: ARG002
        return float(self.kp) if tuple(shape) == () else self.kp

    def step(self, state, r, y, x=None):  # noqa: ARG002
        return state * (r - y) + self.bias


@pytest.fixture
def fake_law():
    register(_Proportional)
    yield _Proportional
    del CONTROLLERS[_Proportional.type]


def test_a_fake_law_replays_and_shows_in_the_tables(fake_law):
    spec = {"type": "fake_p", "kp": 3.0, "bias": 5.0}
    g = first_order_to_tf(0.6, 0.9, 0.0, DT)
    n = 300
    res = replay(g, spec, np.full(n, 20.0), dt_s=DT)
    # closed form of the proportional loop's steady state: y = K (kp (r - y) + bias)
    k = 0.6
    assert res.angle_deg[-1] == pytest.approx(k * (3.0 * 20.0 + 5.0) / (1 + k * 3.0), abs=1e-6)
    batch = replay_batch([g], fake_law(np.array([[1.0], [3.0]]), 5.0), np.full(n, 20.0), dt_s=DT)
    np.testing.assert_allclose(batch.angle_deg[1, 0], res.angle_deg, atol=1e-9)
    # what trials.csv and the report's Kc/Tc cells read (pipeline/report/tables.py, html.py)
    assert controllers.table_gains(spec) == ({"kc": 3.0, "tc": None}, None)
    assert controllers.controller_from_spec(spec).describe().startswith("P controller")
