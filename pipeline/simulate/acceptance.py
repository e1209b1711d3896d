"""How closely a simulated souza2019 cohort follows the source, trial by trial (issue 17).

The souza2019 twin (:mod:`pipeline.simulate.twin`) is calibrated to the rows of
``souza2019_tests.csv``; this module measures what it reaches on a cohort written by the simulator
(:func:`pipeline.simulate.simulate_cohort`), with each figure's uncertainty:

* per metric of :data:`SOURCE_COLUMNS`, the trial-by-trial Spearman rho between the twin's metric
  (truth.json: the pipeline's definitions on the noise-free angle; the voltage rise read from the
  simulated electrode envelope) and the source's, and the relative difference of their medians;
* the trials the source completed that the twin does not (target never reached) and those where
  the source's voltage rose and the twin's did not;
* the median absolute difference of the within-leg correlation factors
  (``souza2019_correlations.csv``) computed on the recorded angle logs.

Each estimate carries a percentile bootstrap interval over trials (over pairs for the correlation
factors): :data:`BOOTSTRAP_RESAMPLES` resamples, :data:`BOOTSTRAP_LEVEL` coverage, a fixed seed.
Two conventions the source leaves undefined are measured apart: the EMD at fixed movement-onset
thresholds (:func:`emd_onset_sensitivity`) and the voltage rise under each reading of "from when
the target is reached" (:func:`delta_v_reading_sensitivity`). Whether the twin's metrics depend on
Kc and Tc as the source's do, each given the other, is :func:`mechanism`. How closely the twin
follows itself between seeds (:func:`seed_agreement`) bounds what its own noise takes from those
figures.

``python -m pipeline.simulate.acceptance [--law LAW] [--seeds 0 1] [--twin CANDIDATE.json | --root
COHORT] [--emd-onset-deg [H ...]] [--delta-v-readings] [--settling-readings] [--mechanism]
[--retest] [--resamples N] [--json OUT]``
writes the cohort of each seed in a temporary folder (with the package's legs, or a candidate twin's from
``calibrate --out``), or measures a written one, and prints the tables (docs/simulation.md, "The
twin against the source").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, spearmanr

from pipeline._io import atomic_write_text

__all__ = ["SOURCE_COLUMNS", "SPEARMAN_TARGET", "MEDIAN_TARGET", "CORRELATION_TARGET",
           "GENERATION_TARGET_S", "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_LEVEL", "EMD_ONSET_GRID_DEG",
           "DELTA_V_READINGS", "SETTLING_READINGS", "Criterion", "emd_onset_sensitivity",
           "delta_v_reading_sensitivity", "settling_reading_sensitivity",
           "TwinAcceptance", "twin_metrics", "metric_agreement", "metric_criteria",
           "correlation_diffs", "pair_diffs", "correlation_criterion", "twin_criteria",
           "twin_acceptance", "seed_agreement", "MECHANISM_METRICS", "MECHANISM_SETTINGS",
           "partial_spearman", "mechanism", "main"]

#: truth.json metric -> column of ``souza2019_tests.csv`` it is compared with.
SOURCE_COLUMNS = {"emd_s": "emd_s", "ppm_s": "ppm_s", "overshoot_first_peak_deg": "overshoot_deg",
                  "settling_held_s": "settling_s", "delta_v_measured_vpp": "delta_v_V"}
#: Issue 17's targets: the least trial-by-trial Spearman rho per metric ...
SPEARMAN_TARGET = {"emd_s": 0.7, "ppm_s": 0.7, "settling_held_s": 0.7, "overshoot_first_peak_deg": 0.5,
                   "delta_v_measured_vpp": 0.5}
#: ... the largest |median_twin / median_source - 1| ...
MEDIAN_TARGET = 0.2
#: ... the largest median |r_twin - r_source| of the within-leg correlation factors ...
CORRELATION_TARGET = 0.05
#: ... and the longest generation of the cohort, s (on 2 cores).
GENERATION_TARGET_S = 60.0
#: Bootstrap resamples and two-sided coverage of every interval.
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_LEVEL = 0.95
#: Movement-onset thresholds of :func:`emd_onset_sensitivity`, degrees (the source defines none,
#: souza2019-methods.md 5.2; the analysis' default is max(0.5 deg, 3 sigma of the baseline)).
EMD_ONSET_GRID_DEG = (0.5, 1.0, 1.5, 2.0, 3.0)
#: Readings of the source's settling time TA compared by :func:`settling_reading_sensitivity`:
#: the held entry (the start of the first stay of ``settled_hold_s`` in the band, the reading
#: the acceptance uses), the final entry (to the end of stimulation) and the first entry.
SETTLING_READINGS = ("settling_held_s", "settling_s", "settling_first_entry_s")
#: Readings of the source's voltage rise compared by :func:`delta_v_reading_sensitivity`.
DELTA_V_READINGS = ("first_passage", "lowest_after_first_passage", "settled")


@dataclass(frozen=True)
class Criterion:
    """One acceptance criterion of issue 17 on one cohort.

    ``value`` is the figure (a Spearman rho, a relative median difference, a count of trials or
    a median absolute difference), ``ci`` its bootstrap interval (None for counts), ``target`` the
    issue's bound and ``met`` whether the figure is on its side of it; ``tests`` lists the source
    tests a count holds.
    """

    name: str
    metric: str
    value: float
    target: float
    met: bool
    ci: tuple[float, float] | None = None
    n: int = 0
    tests: tuple[int, ...] = ()


@dataclass(frozen=True)
class TwinAcceptance:
    """Issue 17's acceptance criteria measured on one simulated souza2019 cohort."""

    criteria: tuple[Criterion, ...]
    seed: int | None = None
    law: str | None = None
    generation_s: float | None = None
    level: float = BOOTSTRAP_LEVEL

    @property
    def n_met(self) -> int:
        """Number of criteria met."""
        return sum(c.met for c in self.criteria)

    def criterion(self, name: str, metric: str = "") -> Criterion:
        """Return the criterion ``name`` of ``metric`` (empty for the cohort-wide ones).

        ``name`` is one of "spearman", "median", "missed", "falling", "correlation" and
        "generation".
        """
        for c in self.criteria:
            if c.name == name and c.metric == metric:
                return c
        raise KeyError(f"no criterion {name!r} for metric {metric!r}")

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return {"seed": self.seed, "law": self.law, "generation_s": self.generation_s,
                "level": self.level, "n_met": self.n_met,
                "criteria": [asdict(c) for c in self.criteria]}

    def to_markdown(self) -> str:
        """Return the criteria as a Markdown table (value, interval, pairs, target, met)."""
        rows = [f"| criterion | metric | value | {self.level:.0%} interval | n | target | met |",
                "|---|---|---|---|---|---|---|"]
        for c in self.criteria:
            rows.append(f"| {c.name} | {c.metric or '-'} | {_fmt(c)} | {_fmt_ci(c)} | "
                        f"{c.n or '-'} | {_fmt_target(c)} | {'yes' if c.met else 'no'} |")
        return "\n".join(rows)


#: How the table prints a criterion's value, interval bounds and target, by criterion name
#: (the rest: value and bounds to 3 decimals, target "<= x").
_VALUE_FMT = {"median": "{:+.1%}", "generation": "{:.1f} s"}
#: The criteria whose value counts source tests (listed in ``Criterion.tests``).
COUNT_CRITERIA = ("missed", "falling")
_TARGET_FMT = {"spearman": ">= {:g}", "median": "within {:.0%}", "generation": "< {:.0f} s"}


def _fmt(c: Criterion) -> str:
    if c.name in COUNT_CRITERIA:
        return f"{int(c.value)} ({', '.join(map(str, c.tests)) or 'none'})"
    return _VALUE_FMT.get(c.name, "{:.3f}").format(c.value)


def _fmt_ci(c: Criterion) -> str:
    if c.ci is None:
        return "-"
    bound = _VALUE_FMT.get(c.name, "{:.3f}")
    return f"{bound.format(c.ci[0])} .. {bound.format(c.ci[1])}"


def _fmt_target(c: Criterion) -> str:
    return _TARGET_FMT.get(c.name, "<= {:g}").format(c.target)


def _source_rows() -> dict[int, dict]:
    from pipeline.simulate.calibrate import _read_csv

    return {int(r["test"]): r for r in _read_csv("souza2019_tests.csv")}


def _source_values(source: dict[int, dict], tests, column: str) -> np.ndarray:
    """Return the source's ``column`` for ``tests``, NaN where it was not recorded."""
    return np.array([math.nan if source[i][column] == "" else float(source[i][column])
                     for i in tests])


def _not_rising(tests, twin, source) -> tuple[int, ...]:
    """Source tests whose voltage rose (> 0) and the twin's did not (<= 0 or undefined)."""
    return tuple(i for i, a, b in zip(tests, twin, source, strict=True) if b > 0 and not a > 0)


def _closed_loop_logs(root) -> dict[int, tuple]:
    """Source test -> (controller log, truth.json trial) of every closed-loop trial of a cohort."""
    from pipeline.session import discover_sessions
    from pipeline.simulate.calibrate import closed_loop_logs

    out = {}
    for folder in discover_sessions(root):
        out.update(closed_loop_logs(folder))
    return out


def twin_metrics(root) -> dict[int, dict]:
    """Source test -> the twin's metrics (truth.json) of a simulated souza2019 cohort folder.

    ``delta_v_measured_vpp`` is the voltage rise read from the simulated electrode envelope
    (truth.json's ``measured``). Raises ValueError naming the tests missing from the cohort, or
    the file and metric of a trial that lacks one the source is compared on (a cohort written
    before the metric existed, e.g. ``settling_held_s`` before 2026-12-18).
    """
    sim = {}
    for f in sorted(Path(root).glob("*/*/truth.json")):
        for t in json.loads(f.read_text(encoding="utf-8"))["trials"]:
            if t["kind"] == "closed_loop":
                lacking = [m for m in SOURCE_COLUMNS
                           if m != "delta_v_measured_vpp" and m not in t["metrics"]]
                if lacking:
                    raise ValueError(
                        f"{f}: source test {t['source_test']} has no {', '.join(lacking)} in "
                        "its metrics (written before the metric existed; write the cohort again "
                        "with `fes simulate --cohort souza2019`)")
                sim[t["source_test"]] = {**t["metrics"],
                                         "delta_v_measured_vpp": t["measured"]["delta_v_vpp"]}
    missing = sorted(set(_source_rows()) - set(sim))
    if missing:
        raise ValueError(f"{root}: not a souza2019 cohort: source tests {missing} have no "
                         "truth.json trial (write one with `fes simulate --cohort souza2019`)")
    return sim


def _bootstrap(stat, n: int, rng, resamples: int, level: float) -> tuple[float, float]:
    """Percentile interval of ``stat(index array)`` over resamples of ``range(n)``."""
    vals = np.array([stat(rng.integers(0, n, n)) for _ in range(resamples)])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:  # no resample has an estimate (e.g. a partial that z explains away)
        return math.nan, math.nan
    lo, hi = np.quantile(vals, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def metric_agreement(twin, source, *, resamples: int = BOOTSTRAP_RESAMPLES,
                     level: float = BOOTSTRAP_LEVEL, seed: int = 0) -> dict:
    """Spearman rho and relative median difference of paired values, with bootstrap intervals.

    Parameters
    ----------
    twin, source : array_like of float
        The twin's and the source's values of one metric, trial by trial (NaN = undefined; a
        pair counts where both are finite).
    resamples, level : int, float
        Bootstrap resamples (of the pairs, with replacement) and two-sided coverage.
    seed : int
        Seed of the resampling.

    Returns
    -------
    dict
        ``rho``, ``rho_ci``, ``median_rel`` (``median(twin) / median(source) - 1``),
        ``median_rel_ci`` and ``n`` (pairs).
    """
    s, o = np.asarray(twin, float), np.asarray(source, float)
    if s.shape != o.shape:
        raise ValueError(f"twin and source differ in length: {s.shape} vs {o.shape}")
    both = np.isfinite(s) & np.isfinite(o)
    s, o = s[both], o[both]
    if s.size < 3:
        raise ValueError(f"need at least 3 pairs with both values finite, got {s.size}")
    rng = np.random.default_rng(seed)

    def rho(i):
        if np.ptp(s[i]) == 0 or np.ptp(o[i]) == 0:
            return math.nan  # a resample of ties only has no rank correlation
        return spearmanr(s[i], o[i])[0]

    def rel(i):
        return np.median(s[i]) / np.median(o[i]) - 1.0

    every = np.arange(s.size)
    return {"rho": float(rho(every)), "rho_ci": _bootstrap(rho, s.size, rng, resamples, level),
            "median_rel": float(rel(every)),
            "median_rel_ci": _bootstrap(rel, s.size, rng, resamples, level), "n": int(s.size)}


def seed_agreement(metrics_by_seed: dict[int, dict[int, dict]],
                   metrics=(*SOURCE_COLUMNS, "settling_s")) -> list[dict]:
    """How closely the twin follows itself between seeds: its retest reliability, per metric.

    A seed changes the instruments (the goniometer's noise, mount and slips, the electrodes' skin
    scale, the scope's noise), the stimulator latency and the force fluctuation, never the legs.
    The Spearman rho of a metric between two seeds is its reliability ``rho_tt``; by Spearman's
    attenuation the rho against the source is at most about ``sqrt(rho_tt rho_tt_source)``, so
    the twin's own noise alone caps it at ``sqrt(rho_tt)`` (a noiseless source), and at
    ``rho_tt`` if the source is as noisy as the twin (docs/simulation.md, "The twin's own
    noise").

    Parameters
    ----------
    metrics_by_seed : dict
        Seed -> :func:`twin_metrics` of that seed's cohort (at least two seeds).
    metrics : sequence of str
        The metrics to compare (default: those compared with the source, and the final-entry
        settling beside the held one the source is compared on).

    Returns
    -------
    list of dict
        Per metric: ``rho_min`` and ``rho_max`` over every pair of seeds (Spearman over the trials
        defined in both; NaN when a pair's rho is undefined, fewer than two trials or no spread),
        ``median_abs_diff`` (median |a - b| over those trials and pairs, in the metric's unit)
        and ``pairs`` (how many pairs of seeds).
    """
    import itertools

    seeds = sorted(metrics_by_seed)
    if len(seeds) < 2:
        raise ValueError(f"seed agreement needs at least 2 seeds, got {seeds}")
    tests = sorted(metrics_by_seed[seeds[0]])
    rows = []
    for metric in metrics:
        rhos, diffs = [], []
        for a, b in itertools.combinations(seeds, 2):
            x = np.array([metrics_by_seed[a][t][metric] for t in tests], dtype=float)
            y = np.array([metrics_by_seed[b][t][metric] for t in tests], dtype=float)
            both = np.isfinite(x) & np.isfinite(y)
            rhos.append(float(spearmanr(x[both], y[both])[0]))
            diffs.extend(np.abs(x[both] - y[both]))
        # np.min, not min: a NaN rho must show, whatever the order of the pairs.
        rows.append({"metric": metric, "rho_min": float(np.min(rhos)),
                     "rho_max": float(np.max(rhos)),
                     "median_abs_diff": float(np.median(diffs)), "pairs": len(rhos)})
    return rows


def criteria_over_seeds(results) -> list[dict]:
    """How often each criterion is met over several seeds of one twin.

    A seed draws the instruments and the force fluctuation anew, never the legs, so a criterion
    near its bound is met on some seeds and not on others; its share of seeds met says how
    firmly the twin meets it (one seed's table does not).

    Parameters
    ----------
    results : sequence of TwinAcceptance
        One per seed, all of the same twin (the criteria in the same order).

    Returns
    -------
    list of dict
        Per criterion, in the tables' order: ``name``, ``metric``, ``met_seeds`` and
        ``unmet_seeds`` (the seeds, sorted), ``value_median``, ``value_min`` and ``value_max`` over
        the seeds, and for the counts (:data:`COUNT_CRITERIA`) ``tests``: source test -> number of
        seeds it is counted on. Last, the row ``name`` "all": the seeds on which every criterion
        is met. Every row has ``met_share_ci``, the Wilson interval (:data:`BOOTSTRAP_LEVEL`) of
        the share of seeds a criterion is met on: the seeds are draws of the twin's noise, and
        20 of them bound that share only loosely.
    """
    results = list(results)
    if not results:
        raise ValueError("criteria over seeds needs at least one seed's results")
    keys = [(c.name, c.metric) for c in results[0].criteria]
    for r in results[1:]:
        if [(c.name, c.metric) for c in r.criteria] != keys:
            raise ValueError(f"seed {r.seed}: its criteria differ from seed {results[0].seed}'s")
    rows = []
    for i, (name, metric) in enumerate(keys):
        cs = [r.criteria[i] for r in results]
        values = np.array([c.value for c in cs], dtype=float)
        row = {"name": name, "metric": metric,
               "met_seeds": sorted(r.seed for r, c in zip(results, cs, strict=True) if c.met),
               "unmet_seeds": sorted(r.seed for r, c in zip(results, cs, strict=True) if not c.met),
               "value_median": float(np.median(values)), "value_min": float(np.min(values)),
               "value_max": float(np.max(values))}
        if name in COUNT_CRITERIA:
            counted: dict[int, int] = {}
            for c in cs:
                for t in c.tests:
                    counted[t] = counted.get(t, 0) + 1
            row["tests"] = dict(sorted(counted.items()))
        rows.append(row)
    every = [all(c.met for c in r.criteria) for r in results]
    rows.append({"name": "all", "metric": "",
                 "met_seeds": sorted(r.seed for r, ok in zip(results, every, strict=True) if ok),
                 "unmet_seeds": sorted(r.seed for r, ok in zip(results, every, strict=True) if not ok)})
    for row in rows:
        ci = binomtest(len(row["met_seeds"]), len(results)).proportion_ci(
            confidence_level=BOOTSTRAP_LEVEL, method="wilson")
        row["met_share_ci"] = (float(ci.low), float(ci.high))
    return rows


#: Metrics whose dependence on each controller setting, the other held, :func:`mechanism`
#: compares (issue 17: "in the simulation first passage is driven by Tc, in the source by Kc").
MECHANISM_METRICS = ("emd_s", "ppm_s", "settling_held_s")
#: The controller settings of ``souza2019_tests.csv``, each measured given the other.
MECHANISM_SETTINGS = ("Kc", "Tc")


def partial_spearman(y, x, z) -> float:
    """Spearman partial correlation of ``y`` and ``x`` given ``z``.

    The Pearson correlation of the residuals of the ranks of ``y`` and of ``x`` (average ranks
    for ties) after a least-squares line on the ranks of ``z``; equal to the first-order partial
    of the Spearman matrix, ``(r_yx - r_yz r_xz) / sqrt((1 - r_yz^2)(1 - r_xz^2))``. Pairs with a
    NaN in any of the three are dropped. NaN when fewer than four remain, or when ``z`` explains
    the ranks of ``y`` or ``x`` entirely (a residual of rounding only).
    """
    from scipy.stats import rankdata

    y, x, z = (np.asarray(v, float) for v in (y, x, z))
    ok = np.isfinite(y) & np.isfinite(x) & np.isfinite(z)
    if ok.sum() < 4:
        return math.nan
    ry, rx, rz = (rankdata(v[ok]) for v in (y, x, z))
    design = np.column_stack([np.ones(rz.size), rz])

    def resid(v):
        return v - design @ np.linalg.lstsq(design, v, rcond=None)[0]

    a, b = resid(ry), resid(rx)
    # a variable that z's ranks explain leaves a residual of rounding only: no estimate
    if any(float(r @ r) <= 1e-18 * float((v - v.mean()) @ (v - v.mean()))
           for r, v in ((a, ry), (b, rx))):
        return math.nan
    return float(a @ b) / math.sqrt(float(a @ a) * float(b @ b))


def mechanism(twin: dict[int, dict], source: dict[int, dict] | None = None, *,
              metrics=MECHANISM_METRICS, resamples: int = BOOTSTRAP_RESAMPLES,
              level: float = BOOTSTRAP_LEVEL, seed: int = 0) -> list[dict]:
    """How each metric depends on Kc given Tc, and on Tc given Kc, in the twin and in the source.

    The twin runs the source's Kc and Tc, so a twin whose metrics follow the source's through
    another mechanism (a first passage driven by Tc where the source's is driven by Kc) shows
    here, where a trial-by-trial Spearman may not.

    Parameters
    ----------
    twin : dict
        Source test -> the twin's metrics (:func:`twin_metrics`).
    source : dict, optional
        Source test -> the row of ``souza2019_tests.csv`` (default: the package's).
    metrics : sequence of str
        Keys of :data:`SOURCE_COLUMNS`.
    resamples, level, seed : int, float, int
        Bootstrap over trials (each interval its own resampling of the trials).

    Returns
    -------
    list of dict
        Per metric and setting: ``metric``, ``setting`` (Kc or Tc), ``given`` (the other),
        ``twin`` and ``source`` (:func:`partial_spearman`), ``twin_ci`` and ``source_ci``
        (percentile intervals), ``n_twin`` and ``n_source`` (trials with every value).
    """
    source = source if source is not None else _source_rows()
    tests = sorted(source)
    settings = {k: np.array([float(source[t][k]) for t in tests]) for k in MECHANISM_SETTINGS}
    rng = np.random.default_rng(seed)
    rows = []
    for metric in metrics:
        ys = {"twin": np.array([np.nan if twin[t].get(metric) is None else twin[t][metric]
                                for t in tests], float),
              "source": _source_values(source, tests, SOURCE_COLUMNS[metric])}
        for setting, given in (MECHANISM_SETTINGS, MECHANISM_SETTINGS[::-1]):
            x, z = settings[setting], settings[given]
            row = {"metric": metric, "setting": setting, "given": given}
            for who, y in ys.items():
                ok = np.flatnonzero(np.isfinite(y))

                def stat(i, y=y, x=x, z=z, ok=ok):
                    return partial_spearman(y[ok[i]], x[ok[i]], z[ok[i]])

                row[who] = stat(np.arange(ok.size))
                row[f"{who}_ci"] = _bootstrap(stat, ok.size, rng, resamples, level)
                row[f"n_{who}"] = int(ok.size)
            rows.append(row)
    return rows


def correlation_diffs(root) -> np.ndarray:
    """|r_twin - r_source| of each pair of ``souza2019_correlations.csv``, on the recorded logs."""
    from pipeline.simulate.calibrate import cohort_correlations

    return pair_diffs(cohort_correlations(root))


def pair_diffs(r_twin: dict[tuple[int, int], float | None]) -> np.ndarray:
    """|r_twin - r_source| of each pair of ``souza2019_correlations.csv`` (NaN where r is None).

    ``r_twin``: (test_a, test_b) -> the twin's correlation factor of that pair.
    """
    from pipeline.simulate.calibrate import source_pairs

    return np.array([abs((math.nan if r_twin[a, b] is None else r_twin[a, b]) - r_source)
                     for a, b, r_source in source_pairs()])


def twin_criteria(twin: dict[int, dict], r_twin: dict[tuple[int, int], float | None], *,
                  resamples: int = BOOTSTRAP_RESAMPLES,
                  level: float = BOOTSTRAP_LEVEL) -> list[Criterion]:
    """Issue 17's 13 criteria of a twin's metrics and correlation factors against the source.

    ``twin``: source test -> metrics (:func:`twin_metrics`); ``r_twin``: as :func:`pair_diffs`
    takes it. :func:`metric_criteria` and the correlation criterion; the generation time is
    not the metrics' and is left to :func:`twin_acceptance`.
    """
    criteria = metric_criteria(_source_rows(), twin, resamples=resamples, level=level)
    criteria.append(correlation_criterion(pair_diffs(r_twin), resamples=resamples, level=level))
    return criteria


def metric_criteria(source: dict[int, dict], twin: dict[int, dict], *,
                    resamples: int = BOOTSTRAP_RESAMPLES,
                    level: float = BOOTSTRAP_LEVEL) -> list[Criterion]:
    """Measure the trial-by-trial criteria: Spearman and median per metric, misses, falling voltage.

    Parameters
    ----------
    source : dict
        Source test -> its row of ``souza2019_tests.csv`` (strings; "" = not recorded).
    twin : dict
        Source test -> the twin's metrics (:func:`twin_metrics`; None = undefined).
    resamples, level
        Bootstrap of the intervals (:func:`metric_agreement`).
    """
    tests = sorted(source)
    if sorted(twin) != tests:
        raise ValueError(f"the twin's tests {sorted(twin)} are not the source's {tests}")

    def pair(name):
        col = SOURCE_COLUMNS[name]
        s = np.array([math.nan if twin[i][name] is None else float(twin[i][name]) for i in tests])
        return s, _source_values(source, tests, col)

    out = []
    for k, name in enumerate(SOURCE_COLUMNS):
        agree = metric_agreement(*pair(name), resamples=resamples, level=level, seed=k)
        out.append(Criterion("spearman", name, agree["rho"], SPEARMAN_TARGET[name],
                             agree["rho"] >= SPEARMAN_TARGET[name], agree["rho_ci"], agree["n"]))
        out.append(Criterion("median", name, agree["median_rel"], MEDIAN_TARGET,
                             abs(agree["median_rel"]) <= MEDIAN_TARGET, agree["median_rel_ci"],
                             agree["n"]))
    ppm, ppm_src = pair("ppm_s")
    missed = tuple(i for i, a, b in zip(tests, ppm, ppm_src, strict=True)
                   if np.isfinite(b) and not np.isfinite(a))
    out.append(Criterion("missed", "", len(missed), 0, not missed,
                         n=int(np.isfinite(ppm_src).sum()), tests=missed))
    dv, dv_src = pair("delta_v_measured_vpp")
    falling = _not_rising(tests, dv, dv_src)
    out.append(Criterion("falling", "", len(falling), 0, not falling,
                         n=int((dv_src > 0).sum()), tests=falling))
    return out


def correlation_criterion(diffs, *, resamples: int = BOOTSTRAP_RESAMPLES,
                          level: float = BOOTSTRAP_LEVEL) -> Criterion:
    """Return the within-leg correlation criterion from the pairs' |r_twin - r_source|."""
    diffs = np.asarray(diffs, float)
    if diffs.size == 0 or not np.isfinite(diffs).all():
        raise ValueError("a within-leg correlation factor is undefined on the twin: "
                         f"|r_twin - r_source| = {np.round(diffs, 3).tolist()}")
    med = float(np.median(diffs))
    rng = np.random.default_rng(len(SOURCE_COLUMNS))
    ci = _bootstrap(lambda i: np.median(diffs[i]), diffs.size, rng, resamples, level)
    return Criterion("correlation", "", med, CORRELATION_TARGET, med <= CORRELATION_TARGET, ci,
                     int(diffs.size))


def twin_acceptance(root, *, seed: int | None = None, law: str | None = None,
                    generation_s: float | None = None, resamples: int = BOOTSTRAP_RESAMPLES,
                    level: float = BOOTSTRAP_LEVEL,
                    metrics: dict[int, dict] | None = None) -> TwinAcceptance:
    """Measure issue 17's acceptance criteria on a simulated souza2019 cohort folder.

    Parameters
    ----------
    root : path-like
        Folder written by ``simulate_cohort("souza2019", root, seed=..., law=...)``.
    seed, law : optional
        Recorded in the result (the cohort's seed and control law).
    generation_s : float, optional
        Time the cohort took to write, s; adds the "generation" criterion.
    resamples, level
        Bootstrap resamples and coverage of the intervals (:func:`metric_agreement`).
    metrics : dict, optional
        :func:`twin_metrics` of ``root`` when the caller has read it already.
    """
    from pipeline.simulate.calibrate import cohort_correlations

    twin = twin_metrics(root) if metrics is None else metrics
    criteria = twin_criteria(twin, cohort_correlations(root), resamples=resamples, level=level)
    if generation_s is not None:
        criteria.append(Criterion("generation", "", float(generation_s), GENERATION_TARGET_S,
                                  generation_s < GENERATION_TARGET_S))
    return TwinAcceptance(tuple(criteria), seed=seed, law=law, generation_s=generation_s,
                          level=level)


def emd_onset_sensitivity(root, thresholds_deg=EMD_ONSET_GRID_DEG, *,
                          resamples: int = BOOTSTRAP_RESAMPLES,
                          level: float = BOOTSTRAP_LEVEL) -> list[dict]:
    """Agreement of the twin's EMD with the source's at fixed movement-onset thresholds.

    The source defines the EMD as the time "from the start of stimulation to the start of the
    movement" without a threshold (values to 0.1 s, read off its plots). Here each twin EMD is
    :func:`pipeline.analysis.metrics.response_metrics`' on the recorded controller log (the
    smoothed recorded angle above its pre-stimulus baseline, held for ``emd_hold_s``) with the
    threshold fixed at ``h`` (``emd_min_deg = h``, ``emd_sigma_mult = 0``), so the comparison
    shows how much of the EMD criterion is the convention.

    Parameters
    ----------
    root : path-like
        A souza2019 cohort folder.
    thresholds_deg : sequence of float
        Onset thresholds, degrees above the baseline.
    resamples, level
        Bootstrap of the intervals (:func:`metric_agreement`).

    Returns
    -------
    list of dict
        Per threshold: ``threshold_deg``, ``median_twin_s``, ``median_source_s`` and the
        :func:`metric_agreement` fields.
    """
    from pipeline.analysis.metrics import response_metrics

    logs = _closed_loop_logs(root)
    src = _source_rows()
    tests = sorted(src)
    source = _source_values(src, tests, "emd_s")
    out = []
    for h in thresholds_deg:
        twin = []
        for i in tests:
            log, tr = logs[i]
            m = response_metrics(log.t_s, log.angle_deg, log.command_vpp, None, tr["stim_on_s"],
                                 tr["stim_off_s"], kind="open_loop", emd_min_deg=float(h),
                                 emd_sigma_mult=0.0)
            twin.append(math.nan if m.emd_s is None else m.emd_s)
        twin = np.array(twin)
        med_twin, med_source = _paired_medians(twin, source)
        out.append({"threshold_deg": float(h), "median_twin_s": med_twin,
                    "median_source_s": med_source,
                    **metric_agreement(twin, source, resamples=resamples, level=level)})
    return out


def settling_reading_sensitivity(metrics: dict[int, dict], readings=SETTLING_READINGS, *,
                                 resamples: int = BOOTSTRAP_RESAMPLES,
                                 level: float = BOOTSTRAP_LEVEL) -> list[dict]:
    """Agreement of the twin's settling with the source's TA under each reading of TA.

    The source defines TA as the time "until the extension reaches 5 % of the target" and reads
    it off plots (souza2019 methods note, section 5.2). It gives a TA for trials it says
    oscillated late (tests 2, 3, 4 and 40: out of the band after stays of 7-16 s), so its TA is
    the start of a stay in the band, not the final entry to the end of stimulation
    (docs/simulation.md, "Which overshoot and settling"). The readings
    (:data:`SETTLING_READINGS`) are truth.json metrics of the twin's trials.

    Parameters
    ----------
    metrics : dict
        :func:`twin_metrics` of one cohort.
    readings : sequence of str
        The twin's settling metrics to compare with the source's TA.
    resamples, level : int, float
        :func:`metric_agreement`'s bootstrap.

    Returns
    -------
    list of dict
        Per reading: ``reading``, ``median_twin_s``, ``median_source_s``, ``unsettled`` (source
        tests with a TA where the twin's reading is undefined) and the :func:`metric_agreement`
        fields.
    """
    unknown = sorted(set(readings) - set(SETTLING_READINGS))
    if unknown:
        raise ValueError(f"unknown settling readings {unknown}; known: {SETTLING_READINGS}")
    src = _source_rows()
    tests = sorted(src)
    source = _source_values(src, tests, "settling_s")
    out = []
    for r in readings:
        twin = np.array([math.nan if (v := metrics[i].get(r)) is None else float(v)
                         for i in tests])
        med_twin, med_source = _paired_medians(twin, source)
        out.append({"reading": r, "median_twin_s": med_twin, "median_source_s": med_source,
                    "unsettled": [i for i, a, b in zip(tests, twin, source, strict=True)
                                  if math.isfinite(b) and not math.isfinite(a)],
                    **metric_agreement(twin, source, resamples=resamples, level=level)})
    return out


def _paired_medians(twin: np.ndarray, source: np.ndarray) -> tuple[float, float]:
    """Medians of the twin's and the source's values over the trials where both are finite."""
    both = np.isfinite(twin) & np.isfinite(source)
    return float(np.median(twin[both])), float(np.median(source[both]))


def _row_at(t_s: np.ndarray, t: float) -> int:
    """Index of the log row whose command is held at time ``t`` (the last row at or before it)."""
    return int(np.searchsorted(t_s, t, side="right")) - 1


def delta_v_reading_sensitivity(root, readings=DELTA_V_READINGS, *,
                                resamples: int = BOOTSTRAP_RESAMPLES,
                                level: float = BOOTSTRAP_LEVEL) -> list[dict]:
    """Agreement of the twin's voltage rise with the source's under each reading of its definition.

    The source defines the rise as "the increase of the voltage, in volts, from when the target
    extension is reached to the end of stimulation"; which voltage "when the target is reached"
    means is not said (souza2019 methods note, section 5.2: its reading V(t_end) - V(t_PPM) is
    marked as an interpretation). On a loop that overshoots, the voltage at the first passage
    still carries the integral's excess, which then falls back. The readings
    (:data:`DELTA_V_READINGS`):

    * ``first_passage``: V(t_end) - V(t_PPM), the analysis' ``delta_v_measured_vpp``;
    * ``lowest_after_first_passage``: V(t_end) - min V over [t_PPM, t_end], the rise the
      voltage makes after the kick has fallen back;
    * ``settled``: V(t_end) - V(t_TA), from the held entry into the settling band, the source's
      TA (trials that settle only).

    V is the recorded command (the controller log, Vpp) times the trial's quadriceps skin scale
    (truth.json), the electrode voltage without the scope's burst sampling; ``first_passage`` on
    it is close to the envelope's reading (truth.json ``measured``). t_PPM and t_TA are the
    twin's own (truth.json).

    Returns
    -------
    list of dict
        Per reading: ``reading``, ``median_twin_v``, ``median_source_v``, ``falling`` (source
        tests whose voltage rose and the twin's, under the reading, did not or is undefined) and
        the :func:`metric_agreement` fields.
    """
    unknown = sorted(set(readings) - set(DELTA_V_READINGS))
    if unknown:
        raise ValueError(f"unknown voltage-rise readings {unknown}; known: {DELTA_V_READINGS}")
    rises: dict[str, dict[int, float]] = {r: {} for r in readings}
    for test, (log, tr) in _closed_loop_logs(root).items():
        v = log.command_vpp * tr["scope"]["skin_scale_quadriceps"]
        on, off = tr["stim_on_s"], tr["stim_off_s"]
        ppm, ta = tr["metrics"]["ppm_s"], tr["metrics"]["settling_held_s"]
        last = int(np.searchsorted(log.t_s, off, side="left")) - 1
        for r in readings:
            if ppm is None or (r == "settled" and ta is None):
                rise = math.nan
            elif r == "first_passage":
                rise = v[last] - v[_row_at(log.t_s, on + ppm)]
            elif r == "lowest_after_first_passage":
                rise = v[last] - v[_row_at(log.t_s, on + ppm):last + 1].min()
            else:
                rise = v[last] - v[_row_at(log.t_s, on + ta)]
            rises[r][test] = float(rise)
    src = _source_rows()
    tests = sorted(src)
    source = _source_values(src, tests, "delta_v_V")
    out = []
    for r in readings:
        twin = np.array([rises[r][i] for i in tests])
        med_twin, med_source = _paired_medians(twin, source)
        out.append({"reading": r, "median_twin_v": med_twin, "median_source_v": med_source,
                    "falling": _not_rising(tests, twin, source),
                    **metric_agreement(twin, source, resamples=resamples, level=level)})
    return out


def main(argv=None) -> int:
    """Command line: write the souza2019 cohort of each seed and print its acceptance table."""
    from pipeline.constants import SOUZA2019_COHORTS
    from pipeline.simulate import simulate_cohort
    from pipeline.simulate.cohorts import souza2019_protocol, write_sessions
    from pipeline.simulate.stimulator import CONTROL_LAWS
    from pipeline.simulate.twin import twin_default_law

    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate.acceptance",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--law", choices=CONTROL_LAWS, default=None,
                    help="control law of the twin (default: the calibration's choice)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1],
                    help="seeds of the cohorts to write and measure (default: 0 1)")
    ap.add_argument("--cohort", choices=SOUZA2019_COHORTS, default=None,
                    help="the package twin to write and measure: its legs per leg (souza2019, "
                         "the default) or a leg per trial (not with --twin or --root)")
    ap.add_argument("--twin", type=Path, default=None,
                    help="a candidate twin JSON (calibrate --out) instead of the package's legs")
    ap.add_argument("--root", type=Path, default=None,
                    help="measure this already written souza2019 cohort instead (no generation)")
    ap.add_argument("--emd-onset-deg", type=float, nargs="*", default=None, metavar="H",
                    help="also the EMD agreement at these fixed onset thresholds, deg (no value: "
                         f"{' '.join(map(str, EMD_ONSET_GRID_DEG))})")
    ap.add_argument("--delta-v-readings", action="store_true",
                    help="also the voltage rise's agreement under each reading of the source's "
                         "definition (delta_v_reading_sensitivity)")
    ap.add_argument("--settling-readings", action="store_true",
                    help="also the settling's agreement with the source's TA under each reading "
                         "of it: held, final and first entry (settling_reading_sensitivity)")
    ap.add_argument("--mechanism", action="store_true",
                    help="also each metric's partial Spearman on Kc given Tc and on Tc given Kc, "
                         "twin beside source (mechanism)")
    ap.add_argument("--retest", action="store_true",
                    help="also the twin against itself: each metric's Spearman between every two "
                         "of --seeds (seed_agreement; at least two seeds, not with --root)")
    ap.add_argument("--resamples", type=int, default=BOOTSTRAP_RESAMPLES,
                    help=f"bootstrap resamples of every interval (default {BOOTSTRAP_RESAMPLES})")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    if args.resamples < 1:
        ap.error(f"--resamples must be at least 1, got {args.resamples}")
    if args.twin is not None and args.root is not None:
        ap.error("--twin writes cohorts, --root measures a written one: give one of them")
    if args.cohort is not None and (args.twin is not None or args.root is not None):
        ap.error(f"--cohort {args.cohort} chooses the package twin to write; --twin and --root "
                 "give the legs or the cohort themselves: drop --cohort")
    cohort = args.cohort or "souza2019"
    if args.retest and (args.root is not None or len(set(args.seeds)) < 2):
        ap.error("--retest compares the cohorts of two or more --seeds; it cannot use --root")
    try:
        candidate = None if args.twin is None else _candidate_legs(args.twin, args.law)
    except ValueError as exc:  # _candidate_legs' errors name the option and the file
        print(f"error: {exc}", file=sys.stderr)
        return 2
    per_trial = cohort == "souza2019-trials"
    law = args.law or (twin_default_law(per_trial) if candidate is None else candidate[0])
    onset = (None if args.emd_onset_deg is None
             else tuple(args.emd_onset_deg) or EMD_ONSET_GRID_DEG)
    results, by_seed, accepted = [], {}, []
    try:
        if args.root is not None:
            results.append(_measure(args.root, f"{args.root}", args.law, None, None, onset,
                                    args.delta_v_readings, args.resamples, args.mechanism,
                                    args.settling_readings))
        for seed in [] if args.root is not None else args.seeds:
            with tempfile.TemporaryDirectory() as root:
                t0 = time.process_time()
                if candidate is None:
                    simulate_cohort(cohort, root, seed=seed, law=law)
                else:
                    _law, legs, ramp_s = candidate
                    write_sessions(souza2019_protocol(law=law, legs=legs, ramp_s=ramp_s),
                                   root, seed=seed, cohort="souza2019")
                gen = time.process_time() - t0
                name = (("souza2019 twin, a leg per trial" if per_trial else "souza2019 twin")
                        if candidate is None else f"{args.twin}")
                results.append(_measure(root, f"{name}, law {law}, seed {seed}", law,
                                        seed, gen, onset, args.delta_v_readings,
                                        args.resamples, args.mechanism,
                                        args.settling_readings, accepted))
                if args.retest:
                    by_seed[seed] = twin_metrics(root)
        if len(accepted) >= 2:
            results.append({"criteria_over_seeds": _print_over_seeds(accepted)})
        if args.retest:
            results.append({"seed_agreement": _print_seed_agreement(by_seed)})
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(results, indent=1))
    return 0


def _candidate_legs(path: Path, law: str | None) -> tuple[str, dict, float]:
    """Return (law, leg key -> params, start ramp s) of a twin JSON written by ``calibrate --out``.

    The law is the file's default unless ``law`` is given; the legs run at the start ramp they
    were calibrated at (the file's ``ramp_s``).
    """
    from pipeline.simulate.calibrate import _file_ramp, read_twin
    from pipeline.simulate.twin import leg_params

    doc = read_twin(path, "--twin")
    law = law or doc.get("selected_law")
    if law is None:
        raise ValueError(f"--twin {path}: the file names no selected_law; give --law")
    if law not in doc["laws"]:
        raise ValueError(f"--twin {path}: no legs for law {law!r}; the file has "
                         f"{sorted(doc['laws'])}")
    return law, leg_params(doc["laws"][law]), _file_ramp(f"--twin {path}", doc)


def _print_seed_agreement(by_seed: dict) -> list[dict]:
    """Print :func:`seed_agreement`'s table; return its rows."""
    rows = seed_agreement(by_seed)
    print(f"## The twin against itself, seeds {' '.join(map(str, sorted(by_seed)))}\n")
    print("| metric | Spearman between seeds (min .. max) | median abs. difference |\n|---|---|---|")
    for r in rows:
        print(f"| {r['metric']} | {r['rho_min']:.3f} .. {r['rho_max']:.3f} | "
              f"{r['median_abs_diff']:.3g} |")
    print()
    return rows


def _print_over_seeds(results) -> list[dict]:
    """Print :func:`criteria_over_seeds`' table; return its rows."""
    rows = criteria_over_seeds(results)
    seeds = " ".join(str(r.seed) for r in results)

    def value(row, key):
        fmt = "{:g}" if row["name"] in COUNT_CRITERIA else _VALUE_FMT.get(row["name"], "{:.3f}")
        return fmt.format(row[key])

    def cells(row):
        lo, hi = row["met_share_ci"]
        met = f"{len(row['met_seeds'])} of {len(results)} ({lo:.0%} .. {hi:.0%})"
        unmet = " ".join(map(str, row["unmet_seeds"])) or "-"
        if row["name"] == "all":
            return f"all | - | {met} | - | - | {unmet}"
        where = "; ".join(f"test {t} on {k}" for t, k in row.get("tests", {}).items())
        return (f"{row['name']} | {row['metric'] or '-'} | {met} | {value(row, 'value_median')} | "
                f"{value(row, 'value_min')} .. {value(row, 'value_max')} | "
                f"{unmet}{f' ({where})' if where else ''}")

    _print_table(f"## Each criterion over seeds {seeds}",
                 f"criterion | metric | seeds met (share, {BOOTSTRAP_LEVEL:.0%} Wilson interval) | "
                 "median value | range | seeds unmet",
                 (cells(r) for r in rows))
    return rows


def _agreement_cells(r: dict) -> str:
    """Return the median-difference and Spearman cells of a :func:`metric_agreement` row."""
    (lo, hi), (rlo, rhi) = r["median_rel_ci"], r["rho_ci"]
    return (f"{r['median_rel']:+.1%} ({lo:+.1%} .. {hi:+.1%}) | "
            f"{r['rho']:.3f} ({rlo:.3f} .. {rhi:.3f})")


def _print_table(title: str, header: str, lines) -> None:
    """Print a titled Markdown table: its header cells, then one row per string of ``lines``."""
    cells = header.split(" | ")
    print(f"{title}\n")
    print(f"| {header} |\n|" + "---|" * len(cells))
    for line in lines:
        print(f"| {line} |")
    print()


def _print_readings(title: str, rows: list[dict], unit: str, digits: str, count: str,
                    count_label: str) -> None:
    """Print a reading-sensitivity table (settling, voltage rise), one row per reading.

    Each row: the reading, its medians ``median_twin_<unit>`` and ``median_source_<unit>`` (to
    ``digits``, "v" shown as V), its agreement and how many tests it lists under ``count``
    (headed ``count_label``).
    """
    shown = unit.upper() if unit == "v" else unit
    _print_table(title, "reading | median twin | median source | median difference | Spearman | "
                        + count_label,
                 (f"{r['reading']} | {r['median_twin_' + unit]:{digits}} {shown} | "
                  f"{r['median_source_' + unit]:{digits}} {shown} | {_agreement_cells(r)} | "
                  f"{len(r[count])}" for r in rows))


def _measure(root, title: str, law, seed, generation_s, onset, readings: bool,
             resamples: int, mechanism_table: bool = False, settling_table: bool = False,
             accepted: list | None = None) -> dict:
    """Measure one cohort folder, print its tables, return its JSON-ready results.

    The :class:`TwinAcceptance` is appended to ``accepted`` when given.
    """
    metrics = twin_metrics(root)
    res = twin_acceptance(root, seed=seed, law=law, generation_s=generation_s,
                          resamples=resamples, metrics=metrics)
    if accepted is not None:
        accepted.append(res)
    gen = "" if generation_s is None else f" (generation {generation_s:.1f} s CPU)"
    print(f"## {title}: {res.n_met} of {len(res.criteria)} criteria met{gen}\n")
    print(res.to_markdown() + "\n")
    out = res.to_dict()
    if onset is not None:
        rows = emd_onset_sensitivity(root, onset, resamples=resamples)
        _print_table("EMD at fixed onset thresholds (recorded logs; the source defines none):",
                     "onset threshold | median twin | median source | median difference | "
                     "Spearman",
                     (f"{r['threshold_deg']:g} deg | {r['median_twin_s']:.2f} s | "
                      f"{r['median_source_s']:.2f} s | {_agreement_cells(r)}" for r in rows))
        out["emd_onset_sensitivity"] = rows
    if readings:
        rows = delta_v_reading_sensitivity(root, resamples=resamples)
        _print_readings("Voltage rise under each reading of the source's definition (recorded "
                        "command x skin scale):", rows, "v", ".1f", "falling", "not rising")
        out["delta_v_reading_sensitivity"] = rows
    if settling_table:
        rows = settling_reading_sensitivity(metrics, resamples=resamples)
        _print_readings("Settling under each reading of the source's TA (truth.json):", rows,
                        "s", ".2f", "unsettled", "unsettled")
        out["settling_reading_sensitivity"] = rows
    if mechanism_table:
        rows = mechanism(metrics, resamples=resamples)
        _print_table("Each metric on one controller setting, the other held (partial Spearman "
                     "over trials):",
                     "metric | setting | given | twin | source",
                     (f"{r['metric']} | {r['setting']} | {r['given']} | "
                      + " | ".join(f"{r[w]:+.2f} ({r[w + '_ci'][0]:+.2f} .. "
                                   f"{r[w + '_ci'][1]:+.2f}; n {r['n_' + w]})"
                                   for w in ("twin", "source")) for r in rows))
        out["mechanism"] = rows
    return out


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
