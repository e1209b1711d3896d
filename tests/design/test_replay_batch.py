"""replay_batch: every element of a candidates x plants batch equals the one-at-a-time replay."""

import control as ct
import numpy as np
import pytest

from pipeline.controllers import PiController, RstController, stack
from pipeline.design.rst import design_rst, p_from_specs
from pipeline.identify.convert import first_order_to_tf
from pipeline.replay import PlantBatch, replay, replay_batch

DT = 0.05


def _plants(rng, n):
    return [first_order_to_tf(rng.uniform(0.3, 1.0), rng.uniform(0.4, 2.5), rng.uniform(0, 0.7),
                              DT, delay_mode=mode)
            for mode in ("round", "exact") for _ in range(n // 2)]


@pytest.mark.parametrize("anti_windup", [False, True])
@pytest.mark.parametrize("form", ["ip", "error", "isa"])
def test_pi_batch_equals_one_at_a_time(anti_windup, form):
    rng = np.random.default_rng(3)
    plants = _plants(rng, 6)
    kc = rng.uniform(0.5, 4.0, 5)
    tc = rng.uniform(0.2, 3.0, 5)
    ref = np.where(np.arange(400) < 250, 30.0, 20.0)
    kw = {"dt_s": DT, "max_vpp": 60.0, "anti_windup": anti_windup, "ramp_s": 1.0, "y0_deg": 4.0,
          "input_delay_s": 2 * DT}
    batch = replay_batch(plants, stack(PiController(k, t, form) for k, t in zip(kc, tc, strict=True)), ref,
                         **kw)
    assert batch.angle_deg.shape == (5, 6, 400) and batch.command_unit == "Vpp"
    assert batch.saturated.any()  # the clip is exercised
    for i in range(5):
        for j, g in enumerate(plants):
            one = replay(g, {"type": "pi", "kc": kc[i], "tc": tc[i], "form": form}, ref, **kw)
            np.testing.assert_allclose(batch.angle_deg[i, j], one.angle_deg, rtol=0, atol=1e-9)
            np.testing.assert_allclose(batch.command[i, j], one.command_vpp, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(batch.saturated[i, j], one.saturated)


def test_rst_batch_and_divergence_stay_elementwise():
    a = np.array([1.0, -1.3, 0.42])
    b = np.array([0.0, 0.0, 0.1, 0.2])
    laws = [RstController(**{k: np.asarray(v) for k, v in design_rst(
        a, b, p_from_specs(ts, 5.0, 0.1, aux_poles=[0.2])).to_controller().items()
        if k != "type"}) for ts in (1.0, 2.0, 3.0)]
    laws.append(RstController([0.0], [1.0], [1.0]))  # open loop on an unstable plant: diverges
    good = ct.tf(np.pad(b, (0, 1)), np.pad(a, (0, 2)), dt=0.1)
    unstable = ct.tf([1.0], [1.0, -1.5, 0.0, 0.0], dt=0.1)
    ref = np.full(2500, 10.0)
    batch = replay_batch([good, unstable], stack(laws), ref, dt_s=0.1,
                         max_vpp=np.finfo(float).max)
    for i, law in enumerate(laws):
        for j, g in enumerate((good, unstable)):
            one = replay(g, law.to_spec(), ref, dt_s=0.1, max_vpp=np.finfo(float).max)
            assert one.success == batch.success[i, j]
            np.testing.assert_allclose(batch.angle_deg[i, j], one.angle_deg, atol=1e-9,
                                       equal_nan=True)
    assert not batch.success[3, 1] and np.isfinite(batch.diverged_s[3, 1])
    assert batch.success[:3, 0].all()


def test_plant_batch_checks():
    with pytest.raises(ValueError, match="strictly proper"):
        PlantBatch([ct.tf([1.0, 0.0], [1.0, -0.5], dt=DT)], DT)
    with pytest.raises(ValueError, match="dt_s"):
        PlantBatch([ct.tf([1.0], [1.0, -0.5], dt=0.1)], DT)
    with pytest.raises(ValueError, match="not both"):
        PlantBatch([ct.tf([1.0], [1.0, -0.5], dt=DT), ct.ss(ct.tf([1.0], [1.0, -0.5], dt=DT))],
                   DT)
