"""ARX that carries the plant's delay: delay first, then orders by cross-validated simulation fit.

Why the **recorded** angle (or a causal filter of it), never the RTS-smoothed one: the
Rauch-Tung-Striebel smoother is non-causal. Its estimate at time t uses samples after t, so the
smoothed angle starts to move *before* the stimulus can have reached the leg, and the input delay
that best explains it comes out short (on a synthetic 0.40 s plant at 50 ms rows: nk = 4 on the
smoothed angle, nk = 9, right, on the recorded one). The smoothed angle stays for the metrics.

Steps (MATLAB conventions: ``nk`` is the total input delay in samples, SIPPY's is ``nk - 1``):

1. **Delay** (after MATLAB's ``delayest``): the loss of a low-order ARX (``delay_na``,
   ``delay_nb``) over every candidate ``nk``; the smallest loss wins (the defaults differ from
   ``delayest``'s where it measurably falls short, see :func:`select_arx_delay_first`). It is cross-checked against the first-order
   fit's delay (``nk = floor(delay/dt) + 1``); a disagreement of more than one sample is a warning.
2. **Orders** at that ``nk``: every ``(na, nb)`` is estimated by least squares on the estimation
   trials and *simulated* on another trial of the session (the validation trials, from rest). An
   unstable ``A`` is never selected: it is listed with the reason. Among the stable candidates the
   smallest model (fewest parameters, then smallest na) within ``parsimony_pct`` fit points of the
   best is chosen. AIC and FPE are reported as options (their choices are named), not used.
3. The chosen model's **one-step** prediction fit is reported and always labelled one-step: it is
   close to 100 % for any model on a smooth angle and says nothing about simulation.

Several estimation trials are pooled by stacking their regression rows; each trial's first
``n0 = max(na, nk + nb - 1)`` samples are its own initial conditions (no lag reaches across
trials).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from .arx import _ONE_BLAS_THREAD, DELAY_CONVENTION
from .plant import ArxPlant, root_radius
from .pooled import Experiment, as_experiments
from .validation import fit_percent

__all__ = ["ArxDelaySelection", "arx_design", "select_arx_delay_first"]


@dataclass(frozen=True)
class ArxDelaySelection:
    """Result of :func:`select_arx_delay_first`.

    Attributes
    ----------
    plant : ArxPlant or None
        The chosen stable model with its coefficient covariance; None when no candidate is stable
        (``reasons["plant"]``).
    nk : int
        Total input delay, samples (MATLAB).
    arx_delay_s : float
        ``(nk - 1) dt``: the dead time beyond the hold's one sample, s.
    nk_first_order : int or None
        ``floor(delay / dt) + 1`` from the first-order fit's delay (the cross-check).
    delay_scan : tuple of (int, float)
        ``(nk, loss)`` of the low-order ARX over the candidates (loss = residual variance).
    candidates : tuple of dict
        Every ``(na, nb)`` at ``nk``: ``val_fit_pct`` (simulation on the validation trials),
        ``fit_pct`` (simulation on the estimation trials), ``fit_pred_pct`` (one-step, estimation),
        ``aic``, ``fpe``, ``stable`` and ``reason`` (why it cannot be selected, or None).
    val_fit_pct, fit_pct, fit_pred_pct : float or None
        The chosen model's simulation fit on the validation trials, simulation fit on the
        estimation trials, and **one-step** prediction fit on the estimation trials.
    aic_choice, fpe_choice : tuple of (int, int) or None
        The (na, nb) AIC and FPE would have chosen (reported options).
    dt_s : float
    warnings : tuple of str
    reasons : dict
    params : dict
    delay_convention : str
    """

    plant: ArxPlant | None
    nk: int
    arx_delay_s: float
    nk_first_order: int | None
    delay_scan: tuple
    candidates: tuple
    val_fit_pct: float | None
    fit_pct: float | None
    fit_pred_pct: float | None
    aic_choice: tuple | None
    fpe_choice: tuple | None
    dt_s: float
    warnings: tuple[str, ...] = ()
    reasons: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    delay_convention: str = DELAY_CONVENTION

    def to_dict(self) -> dict:
        """Plain-JSON form (the per-trial ``arx`` object of ``analysis.json``)."""
        p = self.plant
        return {"na": None if p is None else p.a.size - 1, "nb": None if p is None else p.b.size,
                "nk": self.nk, "arx_delay_s": self.arx_delay_s,
                "nk_first_order": self.nk_first_order,
                "a": None if p is None else p.a.tolist(), "b": None if p is None else p.b.tolist(),
                "se": None if p is None else [p.se[n] for n in p.names],
                "dt_s": self.dt_s, "val_fit_pct": self.val_fit_pct, "fit_pct": self.fit_pct,
                "validation": {"trial": self.params.get("validation_trials"),
                               "fit_pct": self.val_fit_pct},
                "fit_pred_pct_one_step": self.fit_pred_pct,
                "selection": f"cross-validated simulation fit, smallest within "
                             f"{self.params.get('parsimony_pct')} points of the best",
                "aic_choice": None if self.aic_choice is None else list(self.aic_choice),
                "fpe_choice": None if self.fpe_choice is None else list(self.fpe_choice),
                "delay_scan": [list(r) for r in self.delay_scan],
                "candidates": [dict(c) for c in self.candidates],
                "delay_convention": self.delay_convention, "warnings": list(self.warnings),
                "reasons": dict(self.reasons)}


def arx_design(exps: list[Experiment], na: int, nb: int, nk: int):
    """Stacked regressor and target of ``A(q) y = B(q) u(t - nk)`` over several trials.

    Returns ``(phi, y)`` with rows ``t = n0 .. N-1`` of every trial, ``n0 = max(na, nk + nb - 1)``.
    """
    n0 = max(na, nk + nb - 1)
    phis, ys = [], []
    for e in exps:
        rows = np.arange(n0, e.y_deg.size)
        if rows.size == 0:
            continue
        lags_y, lags_u = np.arange(1, na + 1), nk + np.arange(nb)
        phis.append(np.hstack([-e.y_deg[rows[:, None] - lags_y], e.u_vpp[rows[:, None] - lags_u]]))
        ys.append(e.y_deg[rows])
    if not phis:
        raise ValueError(f"every trial is shorter than n0 = {n0} samples")
    return np.vstack(phis), np.concatenate(ys)


def _ls(phi, y):
    """Least squares through the column-scaled normal equations (d <= 8 columns, N rows).

    Far cheaper than an SVD of the N x d regressor; falls back to ``lstsq`` when the scaled
    Gram matrix is ill-conditioned (its condition number is the regressor's squared).
    """
    norms = np.linalg.norm(phi, axis=0)
    if np.all(norms > 0):
        ps = phi / norms
        gram = ps.T @ ps
        if np.linalg.cond(gram) < 1e12:
            theta = np.linalg.solve(gram, ps.T @ y) / norms
            resid = y - phi @ theta
            return theta, float(resid @ resid)
    theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
    resid = y - phi @ theta
    return theta, float(resid @ resid)


class _SharedRegression:
    """Every candidate's normal equations from one lagged matrix per trial, built once.

    Each trial's rows ``t >= n0_max`` (``n0_max`` of the largest lags over every candidate)
    are put once into ``X = [-y(t-1) .. -y(t-ly) | u(t-u_lo) .. u(t-u_hi) | y(t)]`` and its
    augmented Gram matrix ``X' X``. A candidate ``(na, nb, nk)`` regresses on a column subset
    of ``X`` over those rows plus its own first rows ``n0 .. n0_max - 1`` (at most a few, built
    directly), so its Gram matrix is a sub-block of ``X' X`` plus those rows' products: the same
    rows and the same normal equations as :func:`arx_design` / :func:`_ls`, without rebuilding an
    N x d regressor per candidate (``tests/benchmarks/bench_arx_scan.py``).
    """

    def __init__(self, exps, ly: int, u_lo: int, u_hi: int):
        self.ly, self.u_lo, self.n0 = ly, u_lo, max(ly, u_hi)
        self.width = ly + u_hi - u_lo + 2
        self.tails = {}
        for e in exps:
            n = e.y_deg.size
            if id(e) in self.tails or n <= self.n0:
                continue
            # Column-major: each lag is one contiguous column, and a candidate's lags of y
            # (and of u) are a contiguous column block, read without a copy.
            x = np.empty((n - self.n0, self.width), order="F")
            for i in range(ly):
                x[:, i] = -e.y_deg[self.n0 - 1 - i: n - 1 - i]
            for j, lag in enumerate(range(u_lo, u_hi + 1)):
                x[:, ly + j] = e.u_vpp[self.n0 - lag: n - lag]
            x[:, -1] = e.y_deg[self.n0:]
            self.tails[id(e)] = (x, x.T @ x, e.y_deg[self.n0:])

    def _columns(self, na, nb, nk):
        u0 = self.ly + nk - self.u_lo
        return [*range(na), *range(u0, u0 + nb), self.width - 1]

    def _parts(self, exps, na, nb, nk):
        """Per trial ``(head, tail)``: its first rows ``[phi | y]`` and the shared tail.

        ``head`` is built directly (rows ``n0 .. n0_max - 1``, or all rows of a trial too short
        for the shared matrix); ``tail`` is None or ``(X, X'X)``.
        """
        n0 = max(na, nk + nb - 1)
        parts = []
        for e in exps:
            stop = min(e.y_deg.size, self.n0) if id(e) in self.tails else e.y_deg.size
            rows = np.arange(n0, stop)
            head = np.hstack([-e.y_deg[rows[:, None] - np.arange(1, na + 1)],
                              e.u_vpp[rows[:, None] - nk - np.arange(nb)],
                              e.y_deg[rows, None]])
            parts.append((head, self.tails.get(id(e))))
        return parts

    def fit(self, exps, na, nb, nk, *, with_rss: bool = True):
        """Least squares of ``(na, nb, nk)`` on ``exps``, as :func:`_ls` on :func:`arx_design`.

        Returns ``(theta, gram, n, rss, fit_pred)``: ``gram = Phi' Phi``, ``n`` rows; ``rss``
        and the one-step fit percent (:func:`fit_percent` of ``Phi theta`` against the stacked
        target) are None unless ``with_rss``.
        Raises ValueError like :func:`arx_design` when no trial has a row.
        """
        cols = self._columns(na, nb, nk)
        d = na + nb
        parts = self._parts(exps, na, nb, nk)
        g = np.zeros((d + 1, d + 1))
        n = 0
        for head, tail in parts:
            g += head.T @ head
            n += head.shape[0]
            if tail is not None:
                g += tail[1][np.ix_(cols, cols)]
                n += tail[0].shape[0]
        if n == 0:
            raise ValueError(f"every trial is shorter than n0 = {max(na, nk + nb - 1)} samples")
        gram, gy = g[:d, :d], g[:d, d]
        theta = None
        norms = np.sqrt(np.diag(gram))
        if np.all(norms > 0):
            scaled = gram / np.outer(norms, norms)
            if np.linalg.cond(scaled) < 1e12:
                theta = np.linalg.solve(scaled, gy / norms) / norms
        if theta is None:  # ill-conditioned: the SVD path of _ls on the explicit regressor
            phi, y = arx_design(exps, na, nb, nk)
            theta, rss = _ls(phi, y)
            return theta, gram, n, rss, fit_percent(y, phi @ theta)
        if not with_rss:
            return theta, gram, n, None, None
        w_head = np.r_[-theta, 1.0]
        u0 = cols[na] if nb else 0
        # The stacked target and residual, part by part (no N-row copy per candidate).
        ys = [head[:, -1] for head, _ in parts] + [t[2] for _, t in parts if t is not None]
        resids = [head @ w_head for head, _ in parts] + [
            t[2] - t[0][:, :na] @ theta[:na] - t[0][:, u0:u0 + nb] @ theta[na:]
            for _, t in parts if t is not None]
        rss = sum(float(r @ r) for r in resids)
        return theta, gram, n, rss, _fit_from_rss(rss, _centered_ss(ys))


def _centered_ss(ys) -> float:
    """Sum of squares about the mean of the stacked parts ``ys`` (the fit's denominator)."""
    mean = sum(float(y.sum()) for y in ys) / sum(y.size for y in ys)
    return sum(float((y - mean) @ (y - mean)) for y in ys)


def _fit_from_rss(rss: float, denom: float) -> float:
    """:func:`fit_percent` from the error sum of squares and :func:`_centered_ss`."""
    if denom == 0.0:
        return float("nan")
    with np.errstate(over="ignore", invalid="ignore"):
        fit = 100.0 * (1.0 - math.sqrt(rss / denom)) if math.isfinite(rss) else math.nan
    return fit if math.isfinite(fit) else float("nan")


def _simulate(a, b, nk, u):
    """``B(q) / A(q) u(t - nk)`` from rest: the undelayed filter, shifted by ``nk`` samples.

    The same output as ``lfilter([0] * nk + b, a, u)`` without filtering the ``nk`` zero
    coefficients at every sample.
    """
    y = np.zeros(u.size)
    if nk < u.size:
        y[nk:] = signal.lfilter(b, a, u[:u.size - nk])
    return y


def _simulate_fit(a, b, nk, exps, denom) -> float:
    """Return the simulation fit from rest over all the trials' samples (NaN if it diverges).

    ``denom`` is the trials' :func:`_centered_ss` (computed once per selection).
    """
    with np.errstate(over="ignore", invalid="ignore"):
        errs = [e.y_deg - _simulate(a, b, nk, e.u_vpp) for e in exps]
        rss = sum(float(r @ r) for r in errs)
    return _fit_from_rss(rss, denom)


def _finite(v):
    return v if v is not None and math.isfinite(v) else None


def _delay_scan(shared, exps, nks, na, nb, loss):
    """Return ``(nk, loss)`` per candidate delay.

    The loss is the low-order ARX's residual variance (``"one_step"``, MATLAB's ``delayest``) or
    its simulation error variance (``"simulation"``).
    """
    scan = []
    for k in nks:
        try:
            theta, _, n, rss, _ = shared.fit(exps, na, nb, k, with_rss=loss == "one_step")
        except ValueError:
            continue
        if n <= na + nb:
            continue
        if loss == "simulation":
            a = np.concatenate([[1.0], theta[:na]])
            if root_radius(a) >= 1.0:
                continue
            with np.errstate(over="ignore", invalid="ignore"):
                rss = sum(float(r @ r) for r in
                          (_simulate(a, theta[na:], k, e.u_vpp) - e.y_deg for e in exps))
            if not math.isfinite(rss):
                continue
        scan.append((int(k), rss / (n - na - nb)))
    return scan


def _candidate(shared, est, val, na, nb, nk, denoms):
    theta, gram, n, rss, fit_pred = shared.fit(est, na, nb, nk)
    d = na + nb
    a = np.concatenate([[1.0], theta[:na]])
    b = theta[na:]
    radius = root_radius(a)
    stable = radius < 1.0
    v = max(rss / n, np.finfo(float).tiny)
    row = {"na": na, "nb": nb, "nk": nk, "aic": n * math.log(v) + 2 * d,
           "fpe": v * (1 + d / n) / (1 - d / n) if n > d else None,
           "fit_pred_pct": _finite(fit_pred), "stable": stable,
           "fit_pct": None, "val_fit_pct": None, "reason": None}
    if not stable:
        row["reason"] = (f"unstable A(q): largest root modulus {radius:.4f}"
                         " >= 1 (its simulation diverges or drifts)")
        return row, None
    row["fit_pct"] = _finite(_simulate_fit(a, b, nk, est, denoms[0]))
    row["val_fit_pct"] = _finite(_simulate_fit(a, b, nk, val, denoms[1]))
    if row["val_fit_pct"] is None:
        row["reason"] = "simulation on the validation trials is not finite"
    sigma2 = rss / (n - d) if n > d else math.nan
    cov = None
    if math.isfinite(sigma2) and np.linalg.cond(gram) < 1e20:
        cov = sigma2 * np.linalg.inv(gram)
    return row, (a, b, cov)


@_ONE_BLAS_THREAD
def select_arx_delay_first(estimation, validation=None, *, dt_s: float | None = None,
                           na=range(1, 5), nb=range(1, 5), nk=None, max_delay_s: float = 2.0,
                           delay_na: int = 2, delay_nb: int = 1, delay_loss: str = "simulation",
                           delay_data: str = "all",
                           parsimony_pct: float = 1.0,
                           first_order_delay_s: float | None = None) -> ArxDelaySelection:
    """Delay first (``delayest``), then ARX orders by cross-validated simulation fit.

    Parameters
    ----------
    estimation : Experiment or list of Experiment or list of (u, y, dt_s)
        Trials to estimate on (the **recorded** angle relative to baseline; module docstring).
    validation : Experiment or list, optional
        Another trial (or trials) of the session to choose the orders on, simulated from rest.
        None uses the estimation trials' simulation fit (said in ``warnings``).
    dt_s : float, optional
        Sample period, s (default: the trials'; they must share one).
    na, nb : iterable of int
        Candidate orders (``na >= 1``, ``nb >= 1``).
    nk : iterable of int, optional
        Candidate total delays, samples; default ``1 .. 1 + ceil(max_delay_s / dt)``.
    max_delay_s : float, default 2.0
        Largest delay of the default nk range, s.
    delay_na, delay_nb : int, default 2 and 1
        Orders of the delay scan's ARX. MATLAB ``delayest`` uses nb = 2; with a fractional delay
        the hold spreads the response over two lags, both windows ``nk - 1`` and ``nk`` of two
        coefficients hold the heavier lag, and the scan falls a sample short on noisy records.
        One coefficient picks the heavier lag: within one sample of ``1 + delay/dt``.
    delay_loss : {"simulation", "one_step"}, default "simulation"
        The scan's loss: the low-order ARX's simulation error or its one-step residual (MATLAB).
        On closed-loop records the one-step loss picks short delays in 8-23 % of synthetic
        sessions (a PI ramp barely distinguishes a delay from a smaller gain); the simulation loss
        in none of 400 (``docs/identification.md``).
    delay_data : {"all", "estimation"}, default "all"
        Trials the delay is scanned on: the estimation and validation trials together (the delay
        is the plant's, and an open-loop step carries most of the information about it), or the
        estimation trials only.
    parsimony_pct : float, default 1.0
        The smallest stable model within this many fit points of the best validation fit wins.
    first_order_delay_s : float, optional
        The first-order fit's delay, for the cross-check.

    Returns
    -------
    ArxDelaySelection
    """
    est = as_experiments(estimation)
    val = as_experiments(validation) if validation is not None else est
    dts = {round(e.dt_s, 12) for e in est + val}
    dt = float(dt_s if dt_s is not None else est[0].dt_s)
    if len(dts) > 1 or not math.isclose(next(iter(dts)), dt, rel_tol=1e-6):
        raise ValueError(f"ARX trials must share one sample period, got {sorted(dts)}")
    nks = list(nk) if nk is not None else list(range(1, 2 + math.ceil(max_delay_s / dt)))
    if delay_data not in ("all", "estimation"):
        raise ValueError(f"delay_data must be 'all' or 'estimation', got {delay_data!r}")
    if delay_loss not in ("simulation", "one_step"):
        raise ValueError(f"delay_loss must be 'simulation' or 'one_step', got {delay_loss!r}")
    params = {"na": list(na), "nb": list(nb), "nk": nks, "delay_na": delay_na,
              "delay_loss": delay_loss, "delay_data": delay_data,
              "delay_nb": delay_nb, "parsimony_pct": parsimony_pct,
              "data": "recorded angle relative to baseline (never the RTS-smoothed angle)",
              "validation": "another trial, simulation from rest" if validation is not None
              else "estimation trials, simulation from rest",
              "delay_convention": DELAY_CONVENTION,
              "validation_trials": ", ".join(e.label for e in val) if validation is not None
              else None}
    warnings = [] if validation is not None else [
        "no other trial to validate on: orders chosen on the estimation trials' simulation fit"]
    scan_data = (est + [e for e in val if all(e is not x for x in est)] if delay_data == "all"
                 else est)
    na_set, nb_set = sorted(set(na)), sorted(set(nb))
    shared = _SharedRegression(
        scan_data + [e for e in est if all(e is not x for x in scan_data)],
        ly=max([delay_na, *na_set]), u_lo=min(nks, default=1),
        u_hi=max(nks, default=1) + max([delay_nb, *nb_set]) - 1)
    scan = _delay_scan(shared, scan_data, nks, delay_na, delay_nb, delay_loss)
    if not scan and delay_loss == "simulation":
        warnings.append("every delay-scan ARX is unstable (an integrating or drifting record): "
                        "delay chosen by the one-step loss")
        scan = _delay_scan(shared, scan_data, nks, delay_na, delay_nb, "one_step")
    if not scan:
        raise ValueError("no candidate delay fits in the trials (records too short)")
    k_best = min(scan, key=lambda r: r[1])[0]
    nk_fo = None
    if first_order_delay_s is not None and math.isfinite(first_order_delay_s):
        nk_fo = int(math.floor(first_order_delay_s / dt + 1e-9)) + 1
        if abs(nk_fo - k_best) > 1:
            warnings.append(f"ARX delay scan nk = {k_best} disagrees with the first-order fit's "
                            f"delay {first_order_delay_s:.3f} s (nk = {nk_fo}) by more than one "
                            "sample")
    rows, models = [], {}
    denoms = (_centered_ss([e.y_deg for e in est]), _centered_ss([e.y_deg for e in val]))
    for ia in na_set:
        for ib in nb_set:
            try:
                row, model = _candidate(shared, est, val, ia, ib, k_best, denoms)
            except ValueError as exc:
                rows.append({"na": ia, "nb": ib, "nk": k_best, "stable": None,
                             "reason": str(exc)})
                continue
            rows.append(row)
            if model is not None and row["val_fit_pct"] is not None:
                models[(ia, ib)] = (row, model)
    return _choose(rows, models, k_best, nk_fo, scan, dt, parsimony_pct, warnings, params)


def _choose(rows, models, nk, nk_fo, scan, dt, parsimony_pct, warnings, params):
    ok = [r for r in rows if r.get("aic") is not None]
    aic = min(ok, key=lambda r: r["aic"]) if ok else None
    fpe = min((r for r in ok if r["fpe"] is not None), key=lambda r: r["fpe"], default=None)
    common = {"nk": nk, "arx_delay_s": (nk - 1) * dt, "nk_first_order": nk_fo,
              "delay_scan": tuple(scan), "candidates": tuple(rows),
              "aic_choice": None if aic is None else (aic["na"], aic["nb"]),
              "fpe_choice": None if fpe is None else (fpe["na"], fpe["nb"]), "dt_s": dt,
              "params": params}
    if not models:
        why = "no stable candidate with a finite validation simulation"
        return ArxDelaySelection(plant=None, val_fit_pct=None, fit_pct=None, fit_pred_pct=None,
                                 warnings=tuple(warnings), reasons={"plant": why}, **common)
    best = max(r["val_fit_pct"] for r, _ in models.values())
    near = [k for k, (r, _) in models.items() if r["val_fit_pct"] >= best - parsimony_pct]
    key = min(near, key=lambda k: (k[0] + k[1], k[0]))
    row, (a, b, cov) = models[key]
    plant = ArxPlant(a, b, nk, dt, cov=cov)
    return ArxDelaySelection(plant=plant, val_fit_pct=row["val_fit_pct"], fit_pct=row["fit_pct"],
                             fit_pred_pct=row["fit_pred_pct"], warnings=tuple(warnings),
                             **common)
