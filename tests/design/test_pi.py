"""PI frequency-response tuning: python-control's margins are the oracle."""

import control as ct
import numpy as np
import pytest

from pipeline.design.pi import design_pi, pi_loop

PLANTS = [(0.5, 2.0), (0.6, 0.9), (1.3, 0.35)]


@pytest.mark.parametrize(("kp", "tp"), PLANTS, ids=["souza-note-example", "typical", "fast"])
def test_every_uncapped_row_has_unit_gain_and_requested_margin_at_wc(kp, tp):
    design = design_pi(kp, tp, kc_max=None)
    assert len(design.rows) == 10 * 6 and not design.excluded
    for row in design.rows:
        loop = pi_loop(kp, tp, row.kc, row.tc)
        assert abs(abs(loop(1j * row.wc)) - 1.0) < 1e-9
        gm, pm, _, _, wgc, _ = ct.stability_margins(loop)
        assert pm == pytest.approx(row.pm_deg, abs=1e-6)
        assert wgc == pytest.approx(row.wc, abs=1e-6)
        assert row.pm_check_deg == pytest.approx(row.pm_deg, abs=1e-6)
        assert row.wc_check == pytest.approx(row.wc, abs=1e-6)
        assert np.isinf(gm)  # a first-order plant with a PI never reaches -180 degrees


def test_table_extremes_match_closed_forms():
    kp, tp = 0.7, 1.6
    rows = {(r.pm_deg, r.wc_tp): r for r in design_pi(kp, tp, kc_max=None).rows}
    for x in (1.5, 2.0, 2.5, 3.0, 3.5, 4.0):
        r90 = rows[(90.0, x)]  # pole-zero cancellation: Tc = Tp, Kc = wc/Kp
        assert r90.tc == pytest.approx(tp, rel=1e-12)
        assert r90.kc == pytest.approx(r90.wc / kp, rel=1e-12)
    # MF 45 deg, x = 4: wc Tc = tan(atan 4 - 45 deg) = 3/5, Kc Kp Tp = 4 sqrt(17)/sqrt(1.36)
    r45 = rows[(45.0, 4.0)]
    assert r45.tc * r45.wc == pytest.approx(0.6, rel=1e-12)
    assert r45.kc * kp * tp == pytest.approx(np.sqrt(200.0), rel=1e-12)
    # Kc Kp Tp spans 1.5 (MF 90, x 1.5) to 14.14 (MF 45, x 4) (souza2019-methods.md section 3.4)
    spans = [r.kc * kp * tp for r in rows.values()]
    assert min(spans) == pytest.approx(1.5) and max(spans) == pytest.approx(14.142, abs=1e-3)


def test_note_numeric_example_table():
    # souza2019-methods.md section 3.6: Kp = 0.5 deg/V, Tp = 2 s
    expected = {(45, 1.5): (0.267, 2.652), (45, 2.0): (0.333, 4.243), (60, 2.0): (0.660, 3.732),
                (75, 3.0): (1.010, 5.227), (60, 4.0): (0.517, 11.464), (90, 4.0): (2.000, 4.000)}
    rows = {(r.pm_deg, r.wc_tp): r for r in design_pi(0.5, 2.0, kc_max=None).rows}
    for (mf, x), (tc, kc) in expected.items():
        assert rows[(mf, x)].tc == pytest.approx(tc, abs=5e-4)
        assert rows[(mf, x)].kc == pytest.approx(kc, abs=5e-4)


def test_capped_rows_are_solved_at_the_cap_for_the_requested_margin():
    kp, tp = 0.5, 2.0
    design = design_pi(kp, tp)  # kc_max = 4 (the source's safety limit)
    capped = [r for r in design.rows if r.kc_capped]
    assert capped and all(r.kc == 4.0 and r.kc_formula > 4.0 for r in capped)
    for r in capped:  # python-control is the oracle of the capped loop's margins
        _, pm, _, _, wgc, _ = ct.stability_margins(pi_loop(kp, tp, 4.0, r.tc))
        assert pm == pytest.approx(r.pm_deg, abs=1e-6)
        assert r.wc_check == pytest.approx(wgc, abs=1e-6)
        assert r.wc_check < r.wc  # less gain, lower crossover
    assert all(r.kc <= 4.0 for r in design.rows)
    # at the cap one margin is one controller: the other grid points say which row it is
    assert len({r.pm_deg for r in capped}) == len(capped)
    same = [e for e in design.excluded if "at the cap this margin is the row" in e["reason"]]
    assert len(design.rows) + len(design.excluded) == 60 and same


def test_delay_free_basis_keeps_the_source_rows():
    kp, tp = 0.5, 2.0
    old = design_pi(kp, tp, basis="delay_free")
    # MF 90 deg cancels the pole (Tc = Tp): capped at 4, every wc gives one controller
    assert len(old.rows) + len(old.excluded) == 60
    assert all("at the cap this margin is the row" in e["reason"] for e in old.excluded)
    for r in (r for r in old.rows if r.kc_capped):  # the source's practice: the formula's Tc
        _, pm, _, _, wgc, _ = ct.stability_margins(pi_loop(kp, tp, 4.0, r.tc))
        assert r.pm_check_deg == pytest.approx(pm, abs=1e-6)
        assert r.wc_check == pytest.approx(wgc, abs=1e-6)


def test_dead_time_is_compensated_and_verified():
    kp, tp, delay = 0.6, 0.9, 0.2
    design = design_pi(kp, tp, delay_s=delay, kc_max=None)
    assert design.excluded  # long delay: the zero cannot supply the lead at high wc and MF
    assert all("phase lead" in e["reason"] for e in design.excluded)
    for r in design.rows:
        assert r.pm_check_deg == pytest.approx(r.pm_deg, abs=1e-6)
        # independent check with the exact delay factor on the frequency response
        lw = pi_loop(kp, tp, r.kc, r.tc)(1j * r.wc) * np.exp(-1j * r.wc * delay)
        assert abs(lw) == pytest.approx(1.0, abs=1e-9)
        assert np.degrees(np.angle(lw)) + 180.0 == pytest.approx(r.pm_deg, abs=1e-6)


@pytest.mark.parametrize(("kwargs", "word"), [
    ({"pm_deg": (40, 60)}, "pm_deg"), ({"pm_deg": (95,)}, "pm_deg"), ({"kp": 0.0}, "kp"),
    ({"tp": -1.0}, "tp"), ({"wc_tp": (0.0,)}, "wc_tp"), ({"kc_max": 0}, "kc_max"),
    ({"delay_s": -0.1}, "delay_s")], ids=lambda v: str(v))
def test_invalid_parameters_name_themselves(kwargs, word):
    args = {"kp": 0.5, "tp": 2.0, **kwargs}
    with pytest.raises(ValueError, match=word):
        design_pi(args.pop("kp"), args.pop("tp"), **args)


def test_to_dict_and_text():
    design = design_pi(0.5, 2.0, pm_deg=(45, 90), wc_tp=(1.5, 4.0))
    d = design.to_dict()
    assert [set(r) >= {"pm_deg", "wc", "kc", "tc", "kc_capped"} for r in d["rows"]] == [True] * 4
    assert d["rows"][0]["pm_deg"] == 45.0 and d["params"]["kc_max"] == 4.0
    lines = design.to_text().splitlines()
    assert lines[0].split()[:5] == ["pm_deg", "wc_tp", "wc_rad_s", "kc", "tc_s"]
    assert len({len(line) for line in lines[:5]}) == 1  # aligned columns
