"""The settled-rise bound: the law's telescoped sum on simulated loops, and the source's rows."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.simulate import rise_bound as rb
from pipeline.simulate.calibrate import SETTLING_BAND, surrogate_metrics, surrogate_run
from pipeline.simulate.stimulator import CONTROL_LAWS, law_gains
from pipeline.simulate.twin import TWIN_PARAMS, twin_legs


def _loops(law: str, n: int = 24, seed: int = 5):
    """``n`` noise-free closed-loop trials on the package twin's legs with random Kc, Tc.

    Returns the surrogate's columns, its angle and command rows, and its metrics. The start ramp
    is 0.5 s so that every first passage is after it (the bound is the command's).
    """
    rng = np.random.default_rng(seed)
    legs = list(twin_legs(law).values())
    pick = [legs[i % len(legs)] for i in range(n)]
    cols = {k: np.array([p[k] for p in pick], float) for k in TWIN_PARAMS}
    cols.update(kc=rng.uniform(1.0, 4.0, n), tc=rng.uniform(0.8, 8.0, n),
                target_deg=rng.choice([22.0, 30.0, 40.0], n), ratio=np.zeros(n),
                ts_s=np.full(n, 0.05), n_stim=np.full(n, 600), f0=np.ones(n))
    angle, out = surrogate_run(cols, law, ramp_s=0.5)
    return cols, angle, out, surrogate_metrics(angle, out, cols)


@pytest.mark.parametrize("law", CONTROL_LAWS)
def test_the_law_telescopes_to_its_integral_and_end_error(law):
    # the module's identity, on the surrogate's own loop: between any two rows after the ramp
    # (no clip), u1 - u0 = ki * trapz(e) + kp * (e1 - e0); b drops out with the set-point fixed
    cols, angle, out, _m = _loops(law)
    ki, kp, _b = law_gains(cols["kc"], cols["tc"], law)
    ts = 0.05
    e = cols["target_deg"][None, :] - angle
    k0, k1 = 40, 599
    trapz = ts / 2 * (e[k0:k1] + e[k0 + 1:k1 + 1]).sum(axis=0)
    unclipped = (out[k0:k1 + 1] > 0).all(axis=0) & (out[k0:k1 + 1] < 240).all(axis=0)
    assert unclipped.sum() >= 12
    want = ki * trapz + kp * (e[k1] - e[k0])
    np.testing.assert_allclose((out[k1] - out[k0])[unclipped], want[unclipped], atol=1e-9)


@pytest.mark.parametrize("law", CONTROL_LAWS)
def test_no_settled_loop_rises_beyond_its_bound(law):
    cols, angle, out, m = _loops(law, n=96)
    ts, last = 0.05, 599
    ppm, settle = m["ppm_s"], m["settling_s"]  # settled to the end: the final entry
    ok = np.isfinite(ppm) & np.isfinite(settle) & (ppm > 0.5)
    assert ok.sum() >= 20
    k_ppm = np.floor(np.nan_to_num(ppm) / ts + 1e-9).astype(int)
    rise = np.array([out[last, i] - out[k, i] if o else np.nan
                     for i, (k, o) in enumerate(zip(np.clip(k_ppm, 0, last), ok, strict=True))])
    e = cols["target_deg"][None, :] - angle
    t = np.arange(angle.shape[0]) * ts
    # the deepest fall below the target between the first passage and the settling time
    under = np.array([e[(t >= ppm[i]) & (t <= max(settle[i], ppm[i])), i].max(initial=0.0)
                      if o else 0.0 for i, o in enumerate(ok)])
    args = (cols["kc"], cols["tc"], law, cols["target_deg"], ppm, settle, t[last])
    tight = rb.settled_rise_bound_vpp(*args, undershoot_deg=under + 1e-9)
    loose = rb.settled_rise_bound_vpp(*args)
    # the first passage falls between rows, so the command's row is up to one row early: one
    # row of the law's increments in slack
    slack = law_gains(cols["kc"], cols["tc"], law)[0] * cols["target_deg"] * ts
    assert np.all(rise[ok] <= tight[ok] + slack[ok])
    assert np.all(tight[ok] <= loose[ok])
    # and the bound is not vacuous: the rises use a good share of it somewhere
    assert np.max(rise[ok] / tight[ok]) > 0.2


def test_the_bound_by_hand_for_source_test_20():
    # Kc 1.65, Tc 8.8 under ISA: ki = 0.1875, kp = 1.65; target 22 deg, band 1.1 deg; it enters
    # the band before its first passage (TA 8.8 < PPM 14.4) and holds it to 30 s:
    # 0.1875 * 1.1 * (30 - 14.4) + 1.65 * 1.1 = 5.0325 Vpp, against 10 / 0.885 = 11.3 risen
    got = rb.settled_rise_bound_vpp(1.65, 8.8, "isa", 22.0, 14.4, 8.8, 30.0)
    assert got == pytest.approx(0.1875 * 1.1 * 15.6 + 1.65 * 1.1, rel=1e-12)
    # under I-P the integral gain is Kc: 1.65 * 1.1 * 15.6 + 14.52 * 1.1
    assert rb.settled_rise_bound_vpp(1.65, 8.8, "ip", 22.0, 14.4, 8.8, 30.0) == pytest.approx(
        1.65 * 1.1 * 15.6 + 1.65 * 8.8 * 1.1, rel=1e-12)
    need = rb.band_needed(10.0 / 0.885, 1.65, 8.8, "isa", 22.0, 14.4, 8.8, 30.0)
    assert rb.settled_rise_bound_vpp(1.65, 8.8, "isa", 22.0, 14.4, 8.8, 30.0,
                                     band=need) == pytest.approx(10.0 / 0.885, rel=1e-9)


def test_an_overshoot_before_settling_adds_its_undershoot_window():
    # TA after PPM: the window PPM..TA is charged at the undershoot, the rest at the band
    got = rb.settled_rise_bound_vpp(2.0, 4.0, "isa", 30.0, 3.0, 9.0, 30.0, undershoot_deg=2.0)
    assert got == pytest.approx(0.5 * (2.0 * 6.0 + 1.5 * 21.0) + 2.0 * 1.5, rel=1e-12)


@pytest.mark.parametrize("skin", [rb.SKIN_MEAN, 1.0])
@pytest.mark.parametrize("undershoot", rb.UNDERSHOOT_READINGS)
def test_the_source_rows_isa_rules_out(skin, undershoot):
    checks = rb.rise_consistency(skin=skin, undershoot=undershoot)
    bad = {law: sorted(c.test for c in checks if c.law == law and not c.consistent)
           for law in CONTROL_LAWS}
    assert bad["ip"] == [] and bad["pi"] == []
    # tests 20-22 whatever the reading; test 27 (+82 V over a 98 s trial) only when its rise is
    # the electrode's at the twin's skin scale and its undershoot no deeper than its UM
    extra = [27] if (skin == rb.SKIN_MEAN and undershoot == "overshoot") else []
    assert bad["isa"] == sorted([20, 21, 22] + extra)
    assert len({c.test for c in checks}) == 42  # every row with a TA and a ΔV
    assert all(c.band_needed > SETTLING_BAND for c in checks if not c.consistent)
    assert all(c.band_needed <= SETTLING_BAND + 1e-12 for c in checks if c.consistent)


#: One trial's arguments of the bound, which the refusal tests vary one at a time.
_TRIAL = {"kc": 2.0, "tc": 3.0, "law": "isa", "target_deg": 30.0, "ppm_s": 3.0,
          "settling_s": 5.0, "stim_s": 30.0}


@pytest.mark.parametrize("kwargs, match", [
    ({"law": "pid"}, "law must be one of"),
    ({"band": 0.0}, "band must be > 0"),
    ({"target_deg": 0.0}, "target_deg must be > 0"),
    ({"undershoot_deg": -1.0}, "undershoot_deg must be >= 0"),
    ({"stim_s": 2.0}, "ends before the first passage"),
])
def test_refusals(kwargs, match):
    base = {**_TRIAL, **kwargs}
    with pytest.raises(ValueError, match=match):
        rb.settled_rise_bound_vpp(**base)


def test_command_line_prints_the_table(capsys):
    assert rb.main(["--laws", "isa", "--skin", "1"]) == 0
    out = capsys.readouterr().out
    assert "| isa | 42 | 3 | 20: 10.0 / 5.0 (9.9%); 21: 9.0 / 5.6 (8.0%); 22: 17.0 / 12.1" in out
    assert rb.main(["--skin", "0"]) == 2
    assert "skin must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, match", [
    ({"kc": 0.0}, "kc must be > 0"),
    ({"tc": -1.0}, "tc must be > 0"),
    ({"settling_s": 31.0}, "settles after the end of stimulation"),
])
def test_refusals_of_what_the_bound_does_not_cover(kwargs, match):
    # the sum is bounded above only for gains >= 0, and the kp term by the band only if the
    # trial is in it at the end: a settling time after stim_s would make the bound too tight
    base = {**_TRIAL, **kwargs}
    with pytest.raises(ValueError, match=match):
        rb.settled_rise_bound_vpp(**base)
    with pytest.raises(ValueError, match=match):
        rb.band_needed(5.0, **base)


def test_band_needed_refuses_as_the_bound_does_and_floors_at_zero():
    with pytest.raises(ValueError, match="ends before the first passage"):
        rb.band_needed(5.0, 2.0, 3.0, "isa", 30.0, 40.0, 5.0, 30.0)
    with pytest.raises(ValueError, match="target_deg must be > 0"):
        rb.band_needed(5.0, 2.0, 3.0, "isa", 0.0, 3.0, 5.0, 30.0)
    # the undershoot window alone allows the rise: 0.5 * 30 * 6 = 90 Vpp > 5
    assert rb.band_needed(5.0, 2.0, 4.0, "isa", 30.0, 3.0, 9.0, 30.0) == 0.0


def test_the_bound_and_the_band_needed_broadcast_over_arrays():
    ppm = np.array([3.0, 4.0, 5.0])
    settle = np.array([9.0, np.nan, 2.0])
    got = rb.settled_rise_bound_vpp(2.0, 4.0, "isa", 30.0, ppm, settle, 30.0, undershoot_deg=2.0)
    want = [rb.settled_rise_bound_vpp(2.0, 4.0, "isa", 30.0, p, s, 30.0, undershoot_deg=2.0)
            for p, s in zip(ppm, settle, strict=True)]
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[1])  # never settled: no settled bound
    need = rb.band_needed(np.array([10.0, 20.0, 30.0]), 2.0, 4.0, "isa", 30.0, ppm, settle, 30.0,
                          undershoot_deg=2.0)
    np.testing.assert_allclose(
        need, [rb.band_needed(r, 2.0, 4.0, "isa", 30.0, p, s, 30.0, undershoot_deg=2.0)
               for r, p, s in zip([10.0, 20.0, 30.0], ppm, settle, strict=True)])


def test_an_array_refusal_is_one_line_naming_the_element():
    target = np.full(50, 30.0)
    target[7] = 0.0
    with pytest.raises(ValueError, match=r"target_deg must be > 0, got 0 at index 7$") as err:
        rb.settled_rise_bound_vpp(2.0, 3.0, "isa", target, 3.0, 5.0, 30.0)
    assert "\n" not in str(err.value)
    ppm = np.full(50, 3.0)
    ppm[12] = 31.0
    with pytest.raises(ValueError, match=r"stim_s 30 ends before the first passage 31 at index 12$"):
        rb.settled_rise_bound_vpp(2.0, 3.0, "isa", 30.0, ppm, 5.0, np.full(50, 30.0))


def test_rise_consistency_refuses_an_unknown_reading():
    with pytest.raises(ValueError, match="undershoot must be one of"):
        rb.rise_consistency(undershoot="rest")
    with pytest.raises(ValueError, match="skin must be > 0"):
        rb.rise_consistency(skin=-1.0)
