"""The columns of the cohort tables, declared once: ``COLUMNS`` drives every view of a trial's values.

One :class:`Column` per column of ``OUT/tables/trials.csv``, in the file's order (the contract
columns of DESIGN.md section 5 first, then the extras). Each says its ``key`` (the CSV header),
``label`` and ``unit`` (the report's header ``label (unit)`` and the Rerun markers), ``digits``
(decimals written to trials.csv), ``shown`` (decimals in the report's trials table, None when the
table does not show it), a ``description``, and how to take the value (and, when it is missing,
the reason) from a :class:`~pipeline.document.TrialAnalysis` of a
:class:`~pipeline.document.SessionAnalysis`. The readers are

- :func:`pipeline.report.tables.trials_table` (one row per trial; a failed trial's row is the
  same getters on its empty sections) and :func:`pipeline.report.tables.csv_text` (rounding);
- the report's volunteer trials table (``pipeline/report/html.py``): headers and cells of
  every column with ``shown`` set, in :data:`REPORT_ORDER` and then in ``COLUMNS`` order;
- the Rerun recording's event markers (``pipeline/viz/rerun.py``): labels and units.

Readers look ``COLUMNS`` up when they run (``columns.COLUMNS``), never copy it at import.

Adding a column
---------------
Append a :class:`Column` to ``COLUMNS`` (after the contract columns: their order is the
contract). For a metric of :class:`~pipeline.analysis.metrics.ResponseMetrics` write
``value=metric("name_unit")``; for a member of another section of the trial
``value=member("first_order", "name")``; for anything else a function ``(session, trial) ->
value``. Give ``digits`` (the resolution the value is known to: trials.csv rounds to it) and
``shown`` when the report's trials table should show it. Nothing else needs changing: the CSV,
the failed-trial rows and the report table pick it up.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.document import SessionAnalysis, TrialAnalysis

Getter = Callable[[SessionAnalysis, TrialAnalysis], Any]

__all__ = ["COLUMNS", "CORRELATION_COLUMNS", "REPORT_ORDER", "Column", "column",
           "markdown_table", "member", "metric", "report_columns"]


@dataclass(frozen=True)
class Column:
    """One column of a cohort table.

    Attributes
    ----------
    key : str
        Column name in the CSV (units in the name: ``emd_s``, ``overshoot_deg``).
    label : str
        Short human name (``"EMD"``).
    unit : str or None
        Unit printed after the label (``"s"``, ``"deg"``, ``"% of target"``); None when none.
    digits : int or None
        Decimals written to the CSV (None: written as computed, for text, integers and values
        whose full precision is the point).
    description : str
        What the value is, for the documentation and tooltips.
    value : callable or None
        ``(session, trial) -> value`` (None for columns a table computes itself).
    reason : callable or None
        ``(session, trial) -> str or None``: why the value is missing.
    kind : str
        ``"float"``, ``"int"`` or ``"text"`` (the table's dtype).
    contract : bool
        Part of the DESIGN.md contract (fixed position) rather than an extra.
    shown : int or None
        Decimals in the report's trials table; None when the table does not show the column.
    """

    key: str
    label: str
    unit: str | None
    digits: int | None
    description: str
    value: Getter | None = None
    reason: Getter | None = None
    kind: str = "float"
    contract: bool = False
    shown: int | None = None

    def __post_init__(self):
        if self.kind not in ("float", "int", "text"):
            raise ValueError(f"column {self.key!r}: kind must be float, int or text, "
                             f"got {self.kind!r}")
        if self.kind != "float" and self.digits is not None:
            raise ValueError(f"column {self.key!r}: digits are for float columns only")

    @property
    def header(self) -> str:
        """Return ``label (unit)``, or the label alone when the column has no unit."""
        return self.label if not self.unit else f"{self.label} ({self.unit})"


def member(section: str, key: str) -> Getter:
    """Return a getter of ``trial.<section>[key]`` (None when the trial has no such section)."""
    def get(_session: SessionAnalysis, trial: TrialAnalysis):
        values = getattr(trial, section)
        return None if values is None else values.get(key)
    get.__name__ = f"{section}.{key}"
    return get


def member_reason(section: str, key: str) -> Getter:
    """Return a getter of why ``trial.<section>[key]`` is missing."""
    def why(_session: SessionAnalysis, trial: TrialAnalysis):
        values = getattr(trial, section)
        return trial.reason(section) if values is None else values.reason(key)
    return why


def metric(key: str, **kwargs) -> dict:
    """Return the ``value`` and ``reason`` getters of a metric (``Column(..., **metric(key))``)."""
    return {"value": member("metrics", key), "reason": member_reason("metrics", key), **kwargs}


def _session(attr: str) -> Getter:
    def get(session: SessionAnalysis, _trial: TrialAnalysis):
        return getattr(session, attr)
    return get


def _trial(attr: str) -> Getter:
    def get(_session: SessionAnalysis, trial: TrialAnalysis):
        return getattr(trial, attr)
    return get


def _gains(trial: TrialAnalysis) -> tuple[dict, str | None]:
    from pipeline.controllers import table_gains

    return table_gains(None if trial.controller is None else trial.controller.to_json())


def _pi_gain(key: str) -> Getter:
    """Return a getter of the recorded controller's ``kc`` or ``tc`` (None for a law without)."""
    def get(_session: SessionAnalysis, trial: TrialAnalysis):
        return _gains(trial)[0][key]
    return get


def _pi_reason(_session: SessionAnalysis, trial: TrialAnalysis) -> str | None:
    return _gains(trial)[1]


def _because(text: str) -> Getter:
    def why(_session: SessionAnalysis, _trial: TrialAnalysis) -> str:
        return text
    return why


def _validation(key: str) -> Getter:
    def get(_session: SessionAnalysis, trial: TrialAnalysis):
        val = None if trial.arx is None else trial.arx.get("validation")
        return None if val is None else val.get(key)
    return get


def _n_slips(_session: SessionAnalysis, trial: TrialAnalysis) -> int | None:
    # Failed trials and documents written before slip detection carry no slips list.
    return None if trial.slips is None else len(trial.slips)


def _controller_type(_session: SessionAnalysis, trial: TrialAnalysis) -> str | None:
    return None if trial.controller is None else trial.controller.get("type")


def _plant(key: str) -> Getter:
    """Return a getter of the session plant's ``key`` (``model``, ``cv_fit_pct`` or a parameter)."""
    def get(session: SessionAnalysis, _trial: TrialAnalysis):
        sp = session.session_plant
        if sp is None:
            return None
        if key == "model":
            return sp.get("model")
        if key == "cv_fit_pct":
            rows = [r for r in sp.get("table") or () if r.get("model") == sp.get("model")]
            return rows[0].get("cv_fit_pct") if rows else None
        plant = sp.get("plant") or {}
        if key == "kp_deg_per_v" and plant.get("model") == "arx":
            return plant.get("dc_gain_deg_per_v")
        return plant.get(key)
    get.__name__ = f"session_plant.{key}"
    return get


def _plant_reason(session: SessionAnalysis, _trial: TrialAnalysis) -> str | None:
    sp = session.session_plant
    return session.reason("session_plant") if sp is None else sp.reason("model")


def _representation_row(session: SessionAnalysis,
                        trial: TrialAnalysis) -> tuple[dict | None, str | None]:
    """Return the trial's row of the session plant's ``representation`` (or None) and why not."""
    sp = session.session_plant
    if sp is None or sp.get("model") is None:
        return None, _plant_reason(session, trial) or "no session plant"
    rep = sp.get("representation")
    if rep is None:  # a document written before the verdict existed
        return None, "no representation verdict in analysis.json (written before it existed)"
    for row in rep.get("by_trial") or ():
        if row.get("trial") == trial.trial:
            return row, None
    return None, "trial not among the session plant's trials (failed or not identifiable)"


def _represent(key: str) -> Getter:
    """Return a getter of the trial's ``heldout_fit_pct`` or ``represents`` (as 1 / 0)."""
    def get(session: SessionAnalysis, trial: TrialAnalysis):
        row, _ = _representation_row(session, trial)
        value = None if row is None else row.get(key)
        return int(value) if isinstance(value, bool) else value
    get.__name__ = f"session_plant.representation.{key}"
    return get


def _represent_reason(key: str) -> Getter:
    def why(session: SessionAnalysis, trial: TrialAnalysis) -> str | None:
        row, reason = _representation_row(session, trial)
        if row is None:
            return reason
        return None if row.get(key) is not None else (row.get("reasons") or {}).get(key)
    return why


def _drift(key: str) -> Getter:
    def get(session: SessionAnalysis, _trial: TrialAnalysis):
        return None if session.drift is None else session.drift.get(key)
    return get


def _drift_reason(session: SessionAnalysis, _trial: TrialAnalysis) -> str | None:
    d = session.drift
    return session.reason("drift") if d is None else d.reason("gain_trend_pct_per_min")


def _drift_ci(i: int) -> Getter:
    def get(session: SessionAnalysis, _trial: TrialAnalysis):
        ci = None if session.drift is None else session.drift.get("gain_trend_ci95_pct_per_min")
        return None if ci is None else ci[i]
    return get


_TEXT = {"kind": "text", "contract": True}

#: The columns of ``OUT/tables/trials.csv``, in order.
COLUMNS: tuple[Column, ...] = (
    Column("volunteer", "volunteer", None, None, "Volunteer id.", _session("volunteer"), **_TEXT),
    Column("session", "session", None, None, "Session folder (<date>_<side>).",
           _session("session"), **_TEXT),
    Column("trial", "Test", None, None, "Trial id.", _trial("trial"), **_TEXT),
    Column("kind", "kind", None, None, "open_loop or closed_loop.", _trial("kind"), **_TEXT),
    Column("side", "side", None, None, "Leg or arm side.", _session("side"), **_TEXT),
    Column("joint", "joint", None, None, "knee or elbow.", _session("joint"), **_TEXT),
    Column("muscles", "muscles", None, None, "Stimulated muscle group code.", _trial("muscles"),
           **_TEXT),
    Column("kc", "Kc", "Vpp/(deg·s)", 4,
           "Recorded PI gain Kc of C(s) = Kc (Tc s + 1)/s (PI controllers only).",
           _pi_gain("kc"), _pi_reason, contract=True, shown=2),
    Column("tc", "Tc", "s", 4, "Recorded PI integral time (PI controllers only).",
           _pi_gain("tc"), _pi_reason, contract=True, shown=2),
    Column("target_deg", "target", "deg", 3, "Protocol target angle (closed loop).",
           _trial("target_deg"), _because("no target (open loop)"), contract=True, shown=2),
    Column("antagonist_ratio", "antagonist ratio", None, 4,
           "Antagonist amplitude as a fraction of the agonist's.", _trial("antagonist_ratio"),
           contract=True),
    Column("emd_s", "EMD", "s", 3, "Electromechanical delay (AEM) after stimulation onset.",
           **metric("emd_s", contract=True, shown=2)),
    Column("ppm_s", "first passage PPM", "s", 3, "First time the angle reaches the target.",
           **metric("ppm_s", contract=True, shown=2)),
    Column("overshoot_deg", "overshoot, maximum", "deg", 3,
           "Largest excess over the target after PPM (a late oscillation counts; not the "
           "source's UM, which is overshoot_first_peak_deg).",
           **metric("overshoot_deg", contract=True, shown=1)),
    Column("settling_s", "settling, final entry", "s", 3,
           "Start of the final stay within the settling band of the target, to t_off (not the "
           "source's TA where the angle oscillates late: settling_held_s).",
           **metric("settling_s", contract=True, shown=2)),
    Column("delta_v_vpp", "ΔV commanded", "Vpp", 3,
           "Commanded agonist amplitude at t_off minus that at PPM.",
           **metric("delta_v_vpp", contract=True, shown=1)),
    Column("delta_v_measured_vpp", "ΔV measured", "Vpp", 3,
           "The same from the measured burst envelope.",
           **metric("delta_v_measured_vpp", contract=True, shown=1)),
    Column("rise_time_s", "rise 10-90 %", "s", 3, "Time from 10 % to 90 % of the target.",
           **metric("rise_time_s", contract=True, shown=2)),
    Column("steady_error_deg", "steady error", "deg", 3,
           "Mean angle minus target over the last steady window before t_off.",
           **metric("steady_error_deg", contract=True, shown=2)),
    Column("kp_deg_per_v", "Kp", "deg/Vpp", 5, "Gain of the first-order-plus-delay fit.",
           member("first_order", "kp_deg_per_v"), member_reason("first_order", "kp_deg_per_v"),
           contract=True),
    Column("tp_s", "Tp", "s", 4, "Time constant of the first-order fit.",
           member("first_order", "tp_s"), member_reason("first_order", "tp_s"), contract=True),
    Column("delay_s", "delay", "s", 4, "Dead time of the first-order fit.",
           member("first_order", "delay_s"), member_reason("first_order", "delay_s"),
           contract=True),
    Column("fo_fit_pct", "fit", "%", 2, "Simulation fit of the first-order model.",
           member("first_order", "fit_pct"), member_reason("first_order", "fit_pct"),
           contract=True),
    Column("kp_rule_deg_per_v", "Kp 10-90 % rule", "deg/Vpp", 5,
           "The source's gain rule, delta theta / delta V.",
           member("first_order", "kp_rule_deg_per_v"),
           member_reason("first_order", "kp_rule_deg_per_v"), contract=True),
    Column("tp_rule_s", "Tp rule", "s", 4, "The source's (t90 - t10) rule.",
           member("first_order", "tp_rule_s"), member_reason("first_order", "tp_rule_s"),
           contract=True),
    Column("arx_na", "ARX na", None, None, "ARX output order.", member("arx", "na"),
           kind="int", contract=True),
    Column("arx_nb", "ARX nb", None, None, "ARX input order.", member("arx", "nb"),
           kind="int", contract=True),
    Column("arx_nk", "ARX nk", "samples", None, "ARX input delay (MATLAB convention).",
           member("arx", "nk"), kind="int", contract=True),
    Column("arx_fit_pct", "ARX fit, simulation", "%", 2, "Simulation fit of the ARX model.",
           member("arx", "fit_pct"), member_reason("arx", "fit_pct"), contract=True),
    Column("replay_r", "replay r", None, 4,
           "Correlation of the recorded trial with its controller replayed on the session plant.",
           member("replay", "r"), member_reason("replay", "r"), contract=True),
    Column("replay_rmse_deg", "replay RMSE", "deg", 3, "RMS difference of that replay.",
           member("replay", "rmse_deg"), member_reason("replay", "rmse_deg"), contract=True),
    Column("overshoot_first_peak_deg", "overshoot, first peak (UM)", "deg", 3,
           "Excess over the target at the first peak after PPM (the source's UM).",
           **metric("overshoot_first_peak_deg", contract=True, shown=1)),
    Column("late_oscillation_s", "late oscillation", "s", 3,
           "Time the angle leaves the settling band again after it first settled.",
           **metric("late_oscillation_s", contract=True, shown=2)),
    Column("controller_fit_form", "controller read back", None, None,
           "PI form read back from the log (ip: the printed I-P law, error, isa; "
           "pipeline/design/readback.py).",
           member("controller_fit", "form"), member_reason("controller_fit", "form"),
           kind="text", contract=True),
    Column("controller_fit_kc", "Kc read back", None, 4,
           "Kc read back from the log in that form (CI in analysis.json).",
           member("controller_fit", "kc"), member_reason("controller_fit", "kc"), contract=True),
    Column("controller_fit_tc", "Tc read back", "s", 4,
           "Tc read back from the log in that form (CI in analysis.json).",
           member("controller_fit", "tc"), member_reason("controller_fit", "tc"), contract=True),
    # Extras, after the contract columns.
    Column("condition", "condition", None, None, "Volunteer's condition.", _session("condition"),
           kind="text"),
    Column("controller_type", "controller", None, None, "Recorded control law.",
           _controller_type, kind="text"),
    Column("settling_held_s", "settling, held entry (TA)", "s", 3,
           "Start of the first stay within the settling band that lasts settled_hold_s (the "
           "source's TA).",
           **metric("settling_held_s", shown=2)),
    Column("settling_first_entry_s", "settling, first entry", "s", 3,
           "First entry into the settling band of the target.",
           **metric("settling_first_entry_s", shown=2)),
    Column("overshoot_pct", "overshoot, maximum", "% of target", 2,
           "Maximum overshoot in percent of the target.",
           **metric("overshoot_pct", shown=1)),
    Column("delta_v_source", "ΔV source", None, None, "Source of delta_v_vpp.",
           **metric("delta_v_source", kind="text")),
    Column("fo_rule_fit_pct", "rule fit", "%", 2, "Simulation fit of the rule's model.",
           member("first_order", "rule_fit_pct"), member_reason("first_order", "rule_fit_pct")),
    Column("arx_fit_one_step_pct", "ARX one-step prediction fit", "%", 2,
           "One-step prediction fit of the ARX model (about 100 % for any model on a smooth "
           "angle: not a simulation fit).",
           member("arx", "fit_pred_pct_one_step"), member_reason("arx", "fit_pred_pct_one_step")),
    Column("arx_validation_trial", "validated on", None, None,
           "Trial the ARX model was cross-validated on.", _validation("trial"), kind="text"),
    Column("arx_validation_fit_pct", "validation fit", "%", 2,
           "Simulation fit of the ARX model on the validation trial.", _validation("fit_pct")),
    Column("replay_plant", "replay plant", None, None, "Plant model of the replay.",
           member("replay", "plant"), kind="text"),
    Column("replay_own_r", "own-fit replay r", None, 4,
           "Correlation with the controller replayed on the trial's own first-order fit.",
           member("replay_own", "r"), member_reason("replay_own", "r")),
    Column("replay_own_rmse_deg", "own-fit replay RMSE", "deg", 3, "RMS difference of that replay.",
           member("replay_own", "rmse_deg"), member_reason("replay_own", "rmse_deg")),
    # Identification (pipeline/identify/, issue 14): SEs beside their parameters.
    Column("kp_se_deg_per_v", "Kp SE", "deg/Vpp", 5, "Standard error of the first-order Kp.",
           member("first_order", "kp_se_deg_per_v"), member_reason("first_order", "kp_se_deg_per_v")),
    Column("tp_se_s", "Tp SE", "s", 4, "Standard error of the first-order Tp.",
           member("first_order", "tp_se_s"), member_reason("first_order", "tp_se_s")),
    Column("delay_se_s", "delay SE", "s", 4, "Standard error of the first-order delay.",
           member("first_order", "delay_se_s"), member_reason("first_order", "delay_se_s")),
    Column("arx_delay_s", "ARX delay", "s", 4,
           "ARX dead time beyond the hold's sample, (arx_nk - 1) * log period.",
           member("arx", "arx_delay_s"), member_reason("arx", "arx_delay_s")),
    Column("session_model", "session plant", None, None,
           "Model class of the session plant, chosen by leave-one-trial-out simulation fit.",
           _plant("model"), _plant_reason, kind="text"),
    Column("session_cv_fit_pct", "session plant CV fit", "%", 2,
           "Mean held-back simulation fit of the chosen class.", _plant("cv_fit_pct")),
    Column("session_plant_heldout_fit_pct", "session plant held-back fit", "%", 2,
           "Simulation fit of this trial by the session plant's class fitted on the session's "
           "other trials (leave one trial out); empty for a session of one trial.",
           _represent("heldout_fit_pct"), _represent_reason("heldout_fit_pct")),
    Column("session_plant_represents", "session plant represents", None, None,
           "1 when that held-back fit is at least identify.represent_min_fit_pct (the session "
           "plant represents the trial), 0 when below it (not shown to represent it: its replay "
           "on the session plant and the design on it may not hold for it); empty for an "
           "open-loop test (fes run judges closed-loop trials only) and a session of one trial.",
           _represent("represents"), _represent_reason("represents"), kind="int"),
    Column("session_kp_deg_per_v", "session Kp", "deg/Vpp", 5,
           "Static gain of the session plant (DC gain of an ARX; per Vpp above the threshold "
           "of a Hammerstein).", _plant("kp_deg_per_v"), _plant_reason),
    Column("session_kp_se_deg_per_v", "session Kp SE", "deg/Vpp", 5,
           "Standard error of the session plant's gain.", _plant("kp_se_deg_per_v")),
    Column("session_delay_s", "session delay", "s", 4, "Dead time of the session plant.",
           _plant("delay_s"), _plant_reason),
    Column("session_delay_se_s", "session delay SE", "s", 4,
           "Standard error of the session plant's dead time.", _plant("delay_se_s")),
    Column("session_threshold_vpp", "session threshold", "Vpp", 2,
           "Recruitment threshold of a Hammerstein session plant.", _plant("threshold_vpp")),
    Column("session_threshold_se_vpp", "session threshold SE", "Vpp", 2,
           "Standard error of the recruitment threshold.", _plant("threshold_se_vpp")),
    Column("trial_kp_deg_per_v", "trial Kp", "deg/Vpp", 5,
           "The trial's own gain, the session plant's other parameters held (the drift).",
           member("drift", "kp_deg_per_v"), member_reason("drift", "kp_deg_per_v")),
    Column("trial_kp_se_deg_per_v", "trial Kp SE", "deg/Vpp", 5,
           "Standard error of the trial's own gain.", member("drift", "kp_se_deg_per_v")),
    Column("trial_delay_s", "trial delay", "s", 4,
           "The trial's own delay, the session plant's other parameters held.",
           member("drift", "delay_s"), member_reason("drift", "delay_s")),
    Column("trial_delay_se_s", "trial delay SE", "s", 4,
           "Standard error of the trial's own delay.", member("drift", "delay_se_s")),
    Column("trial_stim_mid_min", "stimulation clock", "min", 3,
           "Session stimulation time at the middle of the trial (the drift clock).",
           member("drift", "stim_mid_min")),
    Column("gain_trend_pct_per_min", "gain trend", "% per min", 2,
           "Session gain change per minute of stimulation (fatigue), percent of the starting gain.",
           _drift("gain_trend_pct_per_min"), _drift_reason),
    Column("gain_trend_ci95_lo_pct_per_min", "gain trend 95 % CI low", "% per min", 2,
           "Lower end of the gain trend's 95 % interval.", _drift_ci(0)),
    Column("gain_trend_ci95_hi_pct_per_min", "gain trend 95 % CI high", "% per min", 2,
           "Upper end of the gain trend's 95 % interval.", _drift_ci(1)),
    Column("log_period_s", "log period", "s", 4, "Log sample period.", _trial("log_period_s")),
    Column("stim_on_s", "stimulation on", "s", 3, "Stimulation onset on the log clock.",
           _trial("stim_on_s")),
    Column("stim_off_s", "stimulation off", "s", 3, "Stimulation offset on the log clock.",
           _trial("stim_off_s")),
    Column("version", "version", None, None, "Pipeline version that wrote the analysis.",
           _session("version"), kind="text"),
    Column("n_slips", "slips", None, None, "Suspected goniometer slips in the trial.", _n_slips,
           kind="int"),
)

#: The report's trials table shows these first, in this order (the source's Tabelas 4, 6, 7),
#: then any other column with ``shown`` set, in ``COLUMNS`` order.
REPORT_ORDER = ("kc", "tc", "target_deg", "emd_s", "overshoot_first_peak_deg", "overshoot_deg",
                "overshoot_pct", "ppm_s", "settling_held_s", "settling_s", "settling_first_entry_s",
                "late_oscillation_s", "delta_v_measured_vpp", "delta_v_vpp", "rise_time_s",
                "steady_error_deg")

#: The columns of ``OUT/tables/correlations.csv`` (computed by ``correlation_table``).
CORRELATION_COLUMNS: tuple[Column, ...] = (
    Column("volunteer_a", "volunteer A", None, None, "Volunteer of the first trial.", kind="text",
           contract=True),
    Column("trial_a", "trial A", None, None, "First trial.", kind="text", contract=True),
    Column("volunteer_b", "volunteer B", None, None, "Volunteer of the second trial.",
           kind="text", contract=True),
    Column("trial_b", "trial B", None, None, "Second trial.", kind="text", contract=True),
    Column("r", "r", None, None, "Pearson correlation of the onset-aligned smoothed angles.",
           contract=True),
    Column("n", "N", "grid points", None, "Common grid points the correlation used.", kind="int",
           contract=True),
    Column("session_a", "session A", None, None, "Session of the first trial.", kind="text"),
    Column("session_b", "session B", None, None, "Session of the second trial.", kind="text"),
    Column("reason", "reason", None, None, "Why r is missing.", kind="text"),
    Column("window_s", "common window", "s", 3,
           "End of the common stimulation window the pair was compared on, after onset."),
    Column("r_shape", "r shape", None, 4,
           "Lin's concordance of the two trajectories divided by their targets."),
    Column("n_eff", "effective N", None, 2,
           "Independent samples behind r (Bartlett's correction for autocorrelation)."),
    Column("p_eff", "p (effective N)", None, None,
           "Two-sided p of r on n_eff - 2 degrees of freedom."),
)


def column(key: str) -> Column:
    """Return the trials.csv column ``key`` (KeyError listing the known keys)."""
    for col in COLUMNS:
        if col.key == key:
            return col
    raise KeyError(f"no column {key!r}; known: {', '.join(c.key for c in COLUMNS)}")


def report_columns() -> list[Column]:
    """Return the columns the report's trials table shows, in its order."""
    shown = [c for c in COLUMNS if c.shown is not None]
    rank = {key: i for i, key in enumerate(REPORT_ORDER)}
    return sorted(shown, key=lambda c: rank.get(c.key, len(rank)))


def markdown_table(spec=None) -> str:
    """Return a Markdown table of ``spec`` (default :data:`COLUMNS`): the columns' reference.

    ``python -m pipeline.columns`` prints it for trials.csv (and ``correlations`` for
    correlations.csv), so the documentation of the CSV never has to list the columns by hand.
    """
    spec = COLUMNS if spec is None else spec
    rows = ["| column | label | unit | decimals | contract | description |",
            "|---|---|---|---|---|---|"]
    rows += [f"| `{c.key}` | {c.label} | {c.unit or ''} | "
             f"{'' if c.digits is None else c.digits} | {'yes' if c.contract else ''} | "
             f"{c.description} |" for c in spec]
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover - a documentation helper
    import sys

    sys.stdout.write(markdown_table(CORRELATION_COLUMNS if sys.argv[1:] == ["correlations"]
                                    else None))
