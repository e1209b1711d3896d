"""Delay-aware PI design (issue 15 acceptance): on random first- and second-order plants with
delay, every row's phase margin equals the request and its crossover the one stated, both read
independently here on the delayed frequency response."""

import numpy as np
import pytest
from scipy.optimize import brentq

from pipeline.design.pi import design_pi, design_pi_for, loop_margins
from pipeline.identify.plant import FirstOrderPlant, SecondOrderPlant


def _plants():
    rng = np.random.default_rng(15)
    out = []
    for _ in range(5):
        out.append(FirstOrderPlant(rng.uniform(0.1, 1.5), rng.uniform(0.3, 5.0),
                                   rng.uniform(0.05, 0.8)))
        out.append(SecondOrderPlant(rng.uniform(0.1, 1.5), rng.uniform(1.0, 8.0),
                                    rng.uniform(0.8, 2.0), rng.uniform(0.02, 0.12)))
    return out


def _independent_margin(plant, kc, tc, w0):
    """PM and crossover from scratch: |L| = 1 bracketed on a fine grid, phase with the delay."""
    def loop(w):
        return kc * (1 + 1j * w * tc) / (1j * w) * plant.frequency_response(w)

    w = np.geomspace(w0 / 30, w0 * 30, 20_000)
    mag = np.abs(loop(w))
    idx = np.flatnonzero((mag[:-1] - 1) * (mag[1:] - 1) < 0)
    best = None
    for i in idx:
        wc = brentq(lambda v: abs(loop(v)) - 1, w[i], w[i + 1], xtol=1e-14)
        # phase: rational part without delay is in (-270, 0] deg for these loops; the delay exact
        rational = loop(wc) * np.exp(1j * wc * plant.delay_s)
        pm = 180 + np.degrees(np.angle(rational) - wc * plant.delay_s)
        pm = (pm + 180) % 360 - 180
        if best is None or pm < best[0]:
            best = (pm, wc)
    return best


@pytest.mark.parametrize("plant", _plants(), ids=lambda p: f"{p.kind}")
def test_every_row_meets_the_requested_margin_on_the_delayed_plant(plant):
    design = design_pi_for(plant, kc_max=4.0)
    assert design.rows, design.excluded
    assert design.basis == "delayed"
    for row in design.rows:
        pm, wc = _independent_margin(plant, row.kc, row.tc, row.wc_check)
        assert pm == pytest.approx(row.pm_deg, abs=1e-4)
        assert wc == pytest.approx(row.wc_check, abs=1e-6)
        assert row.pm_check_deg == pytest.approx(row.pm_deg, abs=1e-6)
        if not row.kc_capped:
            assert row.wc_check == pytest.approx(row.wc, abs=1e-6)
        else:
            assert row.kc == 4.0 and row.kc_formula > 4.0 and row.wc_check < row.wc
        assert row.gm_db > 0
    for e in design.excluded:
        assert e["reason"]
    keys = {(r.pm_deg, r.wc_tp) for r in design.rows} | {(e["pm_deg"], e["wc_tp"])
                                                          for e in design.excluded}
    assert len(keys) == 60  # every grid point is a row or an exclusion with its reason


def test_gain_margin_against_the_phase_crossover():
    plant = FirstOrderPlant(0.6, 0.9, 0.3)
    row = design_pi_for(plant, pm_deg=(60,), wc_tp=(1.5,), kc_max=None).rows[0]
    m = loop_margins(plant, row.kc, row.tc, w_hint=row.wc)
    l180 = row.kc * (1 + 1j * m.w180_rad_s * row.tc) / (1j * m.w180_rad_s) \
        * plant.frequency_response(m.w180_rad_s)
    assert np.degrees(np.angle(l180)) == pytest.approx(180.0, abs=1e-6) or \
        np.degrees(np.angle(l180)) == pytest.approx(-180.0, abs=1e-6)
    assert m.gm_db == pytest.approx(-20 * np.log10(abs(l180)), abs=1e-9)
    assert row.gm_db == pytest.approx(m.gm_db, abs=1e-9)


def test_delay_free_basis_reports_the_true_lower_margins():
    kp, tp, delay = 0.25, 2.44, 0.58  # the example's V01 plant
    free = design_pi(kp, tp, delay_s=delay, basis="delay_free")
    aware = design_pi(kp, tp, delay_s=delay)
    assert free.basis == "delay_free" and "pm_deg_delay_free" in free.to_text().splitlines()[0]
    uncapped = [r for r in free.rows if not r.kc_capped]
    for r in uncapped:  # the delay takes wc*delay off the margin the formula promised
        assert r.pm_check_deg == pytest.approx(r.pm_deg - np.degrees(r.wc * delay), abs=1e-6)
    assert all(r.pm_check_deg < r.pm_deg for r in free.rows)
    assert all(r.pm_check_deg == pytest.approx(r.pm_deg, abs=1e-6) for r in aware.rows)
    assert aware.excluded and all("lead" in e["reason"] or "cap" in e["reason"]
                                  for e in aware.excluded)
