"""The controller read back from a closed-loop log (issue 15 acceptance): simulated trials under
each of the three forms, 50 ms rows, the simulator's goniometer noise and ADC, give Kc and Tc
within 2 % and the right form in every one of 50 seeds; a manifest with Kc and Tc swapped is
flagged."""

import numpy as np
import pytest

from pipeline.design.readback import fit_controller
from pipeline.identify.plant import FirstOrderPlant
from pipeline.replay import replay
from pipeline.simulate.instruments import Goniometer, quantise

DT, N_PRE, N_STIM, RAMP_S, TARGET = 0.05, 20, 400, 1.0, 30.0


class NoisyLeg:
    """A first-order-plus-delay leg read through the simulator's goniometer (noise, 10-bit ADC)."""

    def __init__(self, plant, rng):
        self.stepper, self.rng, self.gon = plant.stepper(DT), rng, Goniometer()

    def reset(self):
        self.stepper.reset()

    def step(self, u_vpp):
        true = self.stepper.step(u_vpp)
        return float(quantise(true + self.rng.normal(0, self.gon.noise_sd_deg),
                              self.gon.deg_per_count))


def simulated_log(seed: int, form: str):
    """One closed-loop trial: the setpoint steps at onset, the stimulator ramps over 1 s."""
    rng = np.random.default_rng(seed)
    plant = FirstOrderPlant(rng.uniform(0.3, 0.8), rng.uniform(0.8, 3.0), rng.uniform(0.1, 0.6))
    kc, tc = rng.uniform(1.0, 4.0), rng.uniform(0.5, 4.0)
    res = replay(NoisyLeg(plant, rng), {"type": "pi", "kc": kc, "tc": tc, "form": form},
                 np.full(N_STIM, TARGET), dt_s=DT, ramp_s=RAMP_S, reference_before_deg=0.0)
    rest = 12.0 + rng.normal(0, 0.15, N_PRE)  # the leg at rest before stimulation, any offset
    t = np.arange(N_PRE + N_STIM) * DT
    angle = np.concatenate([rest, 12.0 + res.angle_deg])
    command = np.round(np.concatenate([np.zeros(N_PRE), res.command_vpp]), 2)  # the log's 2 dp
    setpoint = np.concatenate([np.zeros(N_PRE), np.full(N_STIM, TARGET)])
    stim = np.arange(t.size) >= N_PRE
    return (t, command, angle, setpoint, stim), kc, tc


@pytest.mark.parametrize("form", ["ip", "error", "isa"])
def test_kc_tc_and_form_recovered_in_every_seed(form):
    worst = 0.0
    for seed in range(50):
        (t, u, y, r, stim), kc, tc = simulated_log(seed, form)
        fit = fit_controller(t, u, y, r, stim=stim, skip_s=RAMP_S,
                             manifest={"type": "pi", "kc": kc, "tc": tc})
        assert fit.form == form, (seed, fit.b, fit.reasons)
        worst = max(worst, abs(fit.kc / kc - 1), abs(fit.tc / tc - 1))
        assert fit.kc_ci[0] <= fit.kc <= fit.kc_ci[1]
        assert not fit.warnings, fit.warnings
    assert worst < 0.02, worst


@pytest.mark.parametrize("form", ["ip", "error", "isa"])
def test_a_manifest_with_kc_and_tc_swapped_is_flagged(form):
    for seed in range(10):
        (t, u, y, r, stim), kc, tc = simulated_log(100 + seed, form)
        if abs(kc / tc - 1) < 0.1:
            continue  # swapping equal numbers changes nothing
        fit = fit_controller(t, u, y, r, stim=stim, skip_s=RAMP_S,
                             manifest={"type": "pi", "kc": tc, "tc": kc})
        assert fit.warnings and "manifest says" in fit.warnings[0]


def test_without_a_manifest_and_without_a_setpoint_step():
    (t, u, y, r, stim), kc, tc = simulated_log(7, "ip")
    fit = fit_controller(t, u, y, r, stim=stim, skip_s=RAMP_S)  # as fes init would read a log
    assert fit.form == "ip" and fit.kc == pytest.approx(kc, rel=0.02)
    assert fit.b == pytest.approx(0.0, abs=0.02)
    # the source's logs hold the target from before the onset: b is then not identifiable
    held = np.full_like(r, TARGET)
    rng = np.random.default_rng(3)
    plant = FirstOrderPlant(0.5, 1.5, 0.3)
    res = replay(NoisyLeg(plant, rng), {"type": "pi", "kc": 2.0, "tc": 1.5}, np.full(N_STIM, 30.0),
                 dt_s=DT)
    cmd = np.concatenate([np.zeros(N_PRE), np.round(res.command_vpp, 2)])
    ang = np.concatenate([np.zeros(N_PRE), res.angle_deg])
    fit = fit_controller(t, cmd, ang, held, stim=stim, skip_s=0.0)
    assert fit.b is None and "not identifiable" in fit.reasons["b"]
    assert set(fit.readings) == {"ip", "isa"} and fit.form == "ip"
    assert fit.kc == pytest.approx(2.0, rel=0.01) and fit.tc == pytest.approx(1.5, rel=0.01)
    open_loop = fit_controller(t, np.where(stim, 50.0, 0.0), ang, held, stim=stim)
    assert open_loop.form is None and open_loop.reasons["kc"]


def test_a_swapped_manifest_is_a_warning_in_the_analysis(tmp_path):
    """The example's V02 session with t02's Kc and Tc swapped in its manifest: the trial's
    warnings and a ControllerMismatchWarning (what run.json collects) say so; t01 stays clean."""
    import shutil
    import warnings
    from pathlib import Path

    from pipeline.analyze import analyze
    from pipeline.design.readback import ControllerMismatchWarning
    from pipeline.ingest import ingest_session
    from pipeline.session import read_manifest
    from pipeline.store import read_session

    src = Path(__file__).resolve().parents[2] / "datasets" / "example" / "V02"
    folder = tmp_path / "V02"
    shutil.copytree(src, folder)
    toml = folder / "2019-05-23_right" / "session.toml"
    toml.write_text(toml.read_text().replace("kc = 3.21, tc = 1.79", "kc = 1.79, tc = 3.21"))
    mcap = tmp_path / "s.mcap"
    ingest_session(read_manifest(toml.parent), mcap)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        doc = analyze(read_session(mcap))
    trials = {t.trial: t for t in doc.trials}
    assert any("manifest says 1.79" in w for w in trials["t02"].warnings)
    assert not any("manifest" in w for w in trials["t01"].warnings)
    assert trials["t02"].controller_fit.get("kc") == pytest.approx(3.21, rel=1e-3)
    assert any(issubclass(w.category, ControllerMismatchWarning) and "t02" in str(w.message)
               for w in caught)
    row = doc.to_json()["trials"][2]
    assert row["controller_fit"]["form"] == "ip" and row["warnings"]


def test_a_manifest_form_reaches_the_replay_and_the_readback(tmp_path, monkeypatch):
    """The example's V02 session (simulated under I-P) with ``form = "isa"`` on t02: the MCAP
    keeps the form, t02 is replayed under the ISA law (t01 under ``[replay] pi_form``, I-P), and
    the readback says the log reads as I-P while the manifest says ISA."""
    import shutil
    from pathlib import Path

    import pipeline.analyze as analyze_mod
    from pipeline.controllers import controller_from_spec
    from pipeline.design.readback import ControllerMismatchWarning
    from pipeline.ingest import ingest_session
    from pipeline.session import read_manifest
    from pipeline.store import read_session

    src = Path(__file__).resolve().parents[2] / "datasets" / "example" / "V02"
    folder = tmp_path / "V02"
    shutil.copytree(src, folder)
    toml = folder / "2019-05-23_right" / "session.toml"
    toml.write_text(toml.read_text().replace("kc = 3.21, tc = 1.79",
                                             'kc = 3.21, tc = 1.79, form = "isa"'))
    mcap = tmp_path / "s.mcap"
    ingest_session(read_manifest(toml.parent), mcap)
    session = read_session(mcap)
    stored = {tid: session.trials[tid].controller for tid in ("t01", "t02")}
    assert stored["t02"].get("form") == "isa" and "form" not in stored["t01"]

    laws = []

    def spy(plant, controller, *args, pi_form="ip", **kwargs):
        laws.append(controller_from_spec(controller, pi_form=pi_form).describe())
        return real(plant, controller, *args, pi_form=pi_form, **kwargs)

    real = analyze_mod.replay
    monkeypatch.setattr(analyze_mod, "replay", spy)
    with pytest.warns(ControllerMismatchWarning, match="t02: the log's controller reads as"):
        doc = analyze_mod.analyze(session)
    assert "PI Kc (1 + 1/(Tc s)) (ISA), Kc = 3.21, Tc = 1.79 s" in laws
    assert "PI Kc (Tc s + 1)/s (I-P, setpoint through the integrator), Kc = 1.78, Tc = 2.74 s" in laws
    trials = {t.trial: t for t in doc.trials}
    assert trials["t02"].controller.get("form") == "isa"
    assert any("reads as the ip form, the manifest says isa" in w for w in trials["t02"].warnings)
    assert not any("manifest says" in w for w in trials["t01"].warnings)
