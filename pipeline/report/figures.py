"""Report figures: matplotlib (Agg, no pyplot state) rendered to embedded PNG data URIs.

As ``mne.report`` does (``_fig_to_img``, ``MAX_IMG_RES``, ``MAX_IMG_WIDTH``), every figure is
rendered in memory at a capped resolution and width, its alpha channel removed, and closed
(cleared) once rendered. Figures are built on :class:`matplotlib.figure.Figure` directly, so
nothing touches the global pyplot state and rendering is safe in worker processes.
"""

from __future__ import annotations

import base64
import functools
import io
import math
import textwrap
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image
from scipy import signal

#: Resolution cap of embedded figures, dots per inch.
MAX_DPI = 100
#: Width cap of embedded figures, pixels.
MAX_WIDTH_PX = 1000

#: Fewest values for which a histogram or a box plot is drawn; fewer are shown as dots.
MIN_N_SUMMARY = 5

_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")


def new_figure(width_in: float, height_in: float, *, nrows: int = 1, ncols: int = 1,
               sharex: bool = False, squeeze: bool = True):
    """Create a pyplot-free figure and its axes (``Figure.subplots``)."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=squeeze)
    return fig, axes


def fig_to_data_uri(fig: Figure, *, dpi: int = MAX_DPI, max_width_px: int = MAX_WIDTH_PX) -> str:
    """Render ``fig`` to an RGB PNG ``data:`` URI and close it.

    The figure is drawn once on its Agg canvas on a white background and the RGB pixels are
    encoded once (``savefig`` followed by dropping the alpha channel would encode twice).

    Parameters
    ----------
    fig : Figure
        The figure; it is cleared afterwards and must not be reused.
    dpi : int, default :data:`MAX_DPI`
        Requested resolution, capped so that the image is at most ``max_width_px`` wide.
    max_width_px : int, default :data:`MAX_WIDTH_PX`
        Width cap, pixels.
    """
    width_in = float(fig.get_figwidth())
    dpi = max(20, min(int(dpi), int(max_width_px / width_in)))
    try:
        # tick labels are created at draw time: keep user text plain there too
        with matplotlib.rc_context({"text.parse_math": False}):
            fig.set_dpi(dpi)
            fig.patch.set_facecolor("white")
            fig.patch.set_alpha(1.0)
            canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
            canvas.draw()
            # opaque white background: every pixel has alpha 255, so dropping it is exact
            rgb = np.asarray(canvas.buffer_rgba())[..., :3]
            image = Image.fromarray(np.ascontiguousarray(rgb), mode="RGB")
    finally:
        fig.clear()
    out = io.BytesIO()
    image.save(out, format="PNG")
    return "data:image/png;base64," + base64.b64encode(out.getvalue()).decode("ascii")


def axis_labels(fig: Figure) -> list[str]:
    """Return the labels of every visible axis of ``fig`` (x, y and colour bars), in order.

    The report prints them with each figure (``data-axes``) so that a reader, a screen reader and
    the browser test see every axis and its unit without decoding the image.
    """
    labels = []
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            if label and label not in labels:
                labels.append(label)
    return labels


def drawn_extents(fig: Figure) -> dict[str, list[float]]:
    """Return ``{line label: [first x, last x]}`` of the finite samples of every labelled line.

    Printed with each figure (``data-series``): where a curve starts and stops is part of what
    the figure claims (e.g. the measured voltage ends when stimulation stops).
    """
    out: dict[str, list[float]] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            label = str(line.get_label())
            if label.startswith("_"):
                continue
            x = np.asarray(line.get_xdata(), dtype=float)
            y = np.asarray(line.get_ydata(), dtype=float)
            keep = np.isfinite(x) & np.isfinite(y) if x.shape == y.shape else np.isfinite(x)
            if keep.any():
                out[label] = [round(float(x[keep].min()), 4), round(float(x[keep].max()), 4)]
    return out


def figure_entry(fig: Figure, alt: str) -> dict:
    """Render ``fig`` for a page: ``{"img", "alt", "axes", "series"}``.

    Parameters
    ----------
    fig : Figure
        The figure; closed once rendered.
    alt : str
        Text alternative of the image (what it shows, and N).

    Returns
    -------
    dict
        ``img`` the PNG data URI, ``alt``, ``axes`` (:func:`axis_labels`) and ``series``
        (:func:`drawn_extents`).
    """
    axes, series = axis_labels(fig), drawn_extents(fig)
    return {"img": fig_to_data_uri(fig), "alt": alt, "axes": axes, "series": series}


def _series(traj: Mapping, key: str) -> np.ndarray | None:
    values = traj.get(key)
    if not values:
        return None
    arr = np.array([math.nan if v is None else v for v in values], dtype=float)
    return arr if np.isfinite(arr).any() else None


def _plain_text(builder):
    """Build the figure with mathtext off: ids such as ``V$1`` are user text, not TeX."""

    @functools.wraps(builder)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context({"text.parse_math": False}):
            return builder(*args, **kwargs)

    return wrapper


def _suptitle(fig: Figure, title: str) -> None:
    # Wrapped so that long volunteer/session names stay inside the image.
    fig.suptitle(textwrap.fill(title, width=int(fig.get_figwidth() * 11)), fontsize=10)


def color(i: int) -> str:
    """Return the i-th colour of the report palette."""
    return _COLORS[i % len(_COLORS)]


def _no_data(ax, text: str = "not available") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


@_plain_text
def overlay_figure(trials: Sequence[Mapping], *, title: str) -> Figure:
    """Angle and voltage of several trials overlaid, aligned at stimulation onset.

    Parameters
    ----------
    trials : sequence of dict
        analysis.json trial entries; their ``trajectory`` (``t_s`` from onset, ``smoothed_deg``
        or ``angle_deg`` relative to baseline, ``command_vpp``, ``envelope_vpp``) is drawn, with
        a small cross on the angle at each of their ``slips`` (``t_s`` on the trial clock).
    title : str
        Figure title (rendered as plain text, never as markup).
    """
    fig, (ax_a, ax_v) = new_figure(10, 6, nrows=2, sharex=True)
    drawn = 0
    for i, trial in enumerate(trials):
        traj = trial.get("trajectory") or {}
        t = _series(traj, "t_s")
        if t is None:
            continue
        angle = _series(traj, "smoothed_deg")
        angle = _series(traj, "angle_deg") if angle is None else angle
        label = str(trial.get("trial"))
        if angle is not None and angle.size == t.size:
            ax_a.plot(t, angle, color=color(i), lw=1.2, label=label)
            drawn += 1
            slips = _slip_times(trial)
            if slips.size:
                ax_a.plot(slips, np.interp(slips, t, angle), ls="none", marker="x", ms=7,
                          mew=1.6, color=color(i), label=f"{label} suspected slip")
        command = _series(traj, "command_vpp")
        if command is not None and command.size == t.size:
            ax_v.plot(t, command, color=color(i), lw=1.0, label=f"{label} commanded")
        envelope = _measured_envelope(trial, t, _series(traj, "envelope_vpp"))
        if envelope is not None:
            ax_v.plot(t, envelope, color=color(i), lw=0.8, ls="--", label=f"{label} measured")
        if trial.get("target_deg") is not None:
            ax_a.axhline(trial["target_deg"], color=color(i), lw=0.6, ls=":")
    if not drawn:
        _no_data(ax_a)
    for ax in (ax_a, ax_v):
        ax.axvline(0.0, color="0.3", lw=0.8)
        ax.grid(alpha=0.3)
    ax_a.set_ylabel("angle from baseline (deg)")
    ax_v.set_ylabel("electrode voltage (Vpp)")
    ax_v.set_xlabel("time from stimulation onset (s)")
    if drawn:
        ax_a.legend(fontsize=7, ncols=min(6, drawn), loc="lower right")
    _suptitle(fig, title)
    return fig


def _measured_envelope(trial: Mapping, t: np.ndarray, envelope: np.ndarray | None):
    """Return the measured burst amplitude on the grid, blank once stimulation has stopped.

    analysis.json holds the last burst's amplitude on every later grid point (a zero-order
    hold); after ``stim_off_s`` the capture has no bursts, so nothing is drawn there.
    """
    if envelope is None or envelope.size != t.size:
        return None
    on, off = trial.get("stim_on_s"), trial.get("stim_off_s")
    if isinstance(on, int | float) and isinstance(off, int | float):
        envelope = np.where(t < off - on, envelope, math.nan)
    return envelope if np.isfinite(envelope).any() else None


def _slip_times(trial: Mapping) -> np.ndarray:
    """Suspected goniometer slips of a trial, in seconds from stimulation onset (the overlay's axis)."""
    onset = trial.get("stim_on_s")
    times = [s.get("t_s") for s in trial.get("slips") or () if isinstance(s, Mapping)]
    times = [t for t in times if isinstance(t, int | float)]
    if onset is None or not times:
        return np.empty(0)
    return np.asarray(times, dtype=float) - float(onset)


def correlation_scale(values: np.ndarray) -> tuple[float, float]:
    """Colour limits of a correlation heatmap from its off-diagonal finite values.

    The range of the data, widened to at least 0.02 so that a uniform matrix still has a scale;
    the diagonal (1 by definition) is left out so that it does not stretch the scale.
    """
    values = np.asarray(values, dtype=float)
    off = values[~np.eye(values.shape[0], dtype=bool)] if values.ndim == 2 else values.ravel()
    off = off[np.isfinite(off)]
    if not off.size:
        return -1.0, 1.0
    lo, hi = float(off.min()), float(off.max())
    if hi - lo < 0.02:
        mid = (hi + lo) / 2
        lo, hi = mid - 0.01, mid + 0.01
    return lo, hi


#: Largest matrix whose values are written in the cells of the cohort heatmap.
MAX_ANNOTATED = 20
#: Most trial labels on each axis of the heatmap (every k-th trial is labelled beyond it).
MAX_TICK_LABELS = 60


@_plain_text
def heatmap_figure(labels: Sequence[str], matrix: np.ndarray, *, title: str) -> Figure:
    """Correlation matrix as a heatmap, its colour scale from the data (:func:`correlation_scale`).

    Values are written in the cells (white on dark cells) up to :data:`MAX_ANNOTATED` trials;
    the diagonal is 1 by definition and is painted at the top of the scale. NaN = blank.
    """
    n = len(labels)
    size = min(14.0, max(5.0, 0.5 * n + 2.5))
    fig, ax = new_figure(size, size * 0.85)
    if n == 0:
        _no_data(ax)
        _suptitle(fig, title)
        return fig
    values = np.asarray(matrix, dtype=float)
    lo, hi = correlation_scale(values)
    cmap = matplotlib.colormaps["viridis"]
    im = ax.imshow(np.ma.masked_invalid(np.clip(values, lo, hi)), vmin=lo, vmax=hi, cmap=cmap)
    fontsize = 8 if n <= 12 else 6
    # at most MAX_TICK_LABELS labels per axis: more would overlap (and cost seconds to lay out)
    step = max(1, math.ceil(n / MAX_TICK_LABELS))
    ticks = list(range(0, n, step))
    ax.set_xticks(ticks, labels=[labels[i] for i in ticks], rotation=90, fontsize=fontsize)
    ax.set_yticks(ticks, labels=[labels[i] for i in ticks], fontsize=fontsize)
    ax.set_xlabel("trial (volunteer/session/trial)")
    ax.set_ylabel("trial (volunteer/session/trial)")
    if n <= MAX_ANNOTATED:
        for i, j in zip(*np.nonzero(np.isfinite(values)), strict=True):
            shade = (min(max(values[i, j], lo), hi) - lo) / (hi - lo)
            ax.text(j, i, f"{values[i, j]:.2f}", ha="center", va="center", fontsize=fontsize,
                    color="black" if shade > 0.55 else "white")
    fig.colorbar(im, ax=ax, shrink=0.8, label="correlation factor r (unitless)")
    _suptitle(fig, title)
    return fig


def simulate_first_order(u: np.ndarray, *, kp: float, tp: float, delay_s: float,
                         dt_s: float) -> np.ndarray:
    """Response of ``kp e^(-delay s) / (tp s + 1)`` to ``u`` held between samples (ZOH), y(0) = 0."""
    a = math.exp(-dt_s / tp)
    nd = int(round(delay_s / dt_s))
    u_delayed = np.concatenate([np.zeros(nd), u[: u.size - nd]]) if nd else u
    return signal.lfilter([0.0, kp * (1.0 - a)], [1.0, -a], u_delayed)


def simulate_arx(u: np.ndarray, *, a: Sequence[float], b: Sequence[float], nk: int) -> np.ndarray:
    """Simulate (not predict one step ahead) ``A(q) y = q^-nk B(q) u`` from rest."""
    return signal.lfilter(np.concatenate([np.zeros(int(nk)), np.asarray(b, dtype=float)]),
                          np.asarray(a, dtype=float), u)


@_plain_text
def model_figure(trial: Mapping, plant: Mapping | None, *, title: str) -> Figure:
    """Measured angle of one trial against the first-order and ARX models driven by its command.

    The models are simulated here from the trial's ``command_vpp`` with the parameters stored
    in analysis.json (``plant`` for the first-order model, the trial's ``arx`` entry).
    """
    fig, ax = new_figure(10, 3.6)
    traj = trial.get("trajectory") or {}
    t, u = _series(traj, "t_s"), _series(traj, "command_vpp")
    y = _series(traj, "angle_deg")
    if t is None or y is None:
        _no_data(ax, "no trajectory")
        _suptitle(fig, title)
        return fig
    ax.plot(t, y, color="0.2", lw=1.0, label="measured")
    smoothed = _series(traj, "smoothed_deg")
    if smoothed is not None:
        ax.plot(t, smoothed, color="0.5", lw=0.8, ls=":", label="smoothed")
    dt = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    usable_u = u is not None and u.size == t.size and np.isfinite(u).all() and dt > 0
    plant = plant or {}
    kp, tp, delay = plant.get("kp_deg_per_v"), plant.get("tp_s"), plant.get("delay_s")
    if usable_u and None not in (kp, tp, delay) and tp > 0:
        y_fo = simulate_first_order(u, kp=kp, tp=tp, delay_s=delay, dt_s=dt)
        fit = plant.get("fit_pct")
        ax.plot(t, y_fo, color=color(0), lw=1.2,
                label="first order + delay" + (f" (fit {fit:.1f} %)" if fit is not None else ""))
    arx = trial.get("arx") or {}
    if usable_u and arx.get("a") and arx.get("b") and arx.get("nk") is not None:
        y_arx = simulate_arx(u, a=arx["a"], b=arx["b"], nk=arx["nk"])
        if np.isfinite(y_arx).all() and np.abs(y_arx).max() < 1e6:
            fit = arx.get("fit_pct")
            ax.plot(t, y_arx, color=color(1), lw=1.0, ls="--",
                    label=f"ARX({arx.get('na')},{arx.get('nb')},{arx.get('nk')})"
                    + (f" (fit {fit:.1f} %)" if fit is not None else ""))
    ax.axvline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel("time from stimulation onset (s)")
    ax.set_ylabel("angle from baseline (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    _suptitle(fig, title)
    return fig


@_plain_text
def replay_figure(trials: Sequence[Mapping], *, title: str) -> Figure:
    """Per closed-loop trial: measured angle, recorded controller replayed, recommended controller."""
    n = max(1, len(trials))
    ncols = 2 if n > 1 else 1
    nrows = math.ceil(n / ncols)
    fig, axes = new_figure(10, 2.6 * nrows + 0.6, nrows=nrows, ncols=ncols, squeeze=False)
    flat = list(axes.ravel())
    for ax, trial in zip(flat, trials, strict=False):
        traj = trial.get("trajectory") or {}
        t = _series(traj, "t_s")
        drawn = False
        for key, style, label in (("smoothed_deg", dict(color="0.2", lw=1.2), "measured (smoothed)"),
                                  ("replay_deg", dict(color=color(0), lw=1.0), "recorded controller, replayed"),
                                  ("recommended_deg", dict(color=color(2), lw=1.0, ls="--"), "recommended controller")):
            y = _series(traj, key)
            if t is not None and y is not None and y.size == t.size:
                ax.plot(t, y, label=label, **style)
                drawn = True
        if not drawn:
            _no_data(ax, "no replay")
        elif trial.get("target_deg") is not None:
            ax.axhline(trial["target_deg"], color="0.5", lw=0.6, ls=":")
        ax.set_title(str(trial.get("trial")), fontsize=9)
        ax.grid(alpha=0.3)
        ax.set_xlabel("time from onset (s)", fontsize=8)
        ax.set_ylabel("angle (deg)", fontsize=8)
        if drawn:
            ax.legend(fontsize=6, loc="lower right")
    for ax in flat[len(trials):]:
        ax.set_visible(False)
    _suptitle(fig, title)
    return fig


@_plain_text
def fatigue_figure(labels: Sequence[str], commanded: Sequence[float | None],
                   measured: Sequence[float | None], *, title: str) -> Figure:
    """Voltage rise ΔV per trial in trial order (commanded and, where captured, measured).

    ΔV is the amplitude at the end of stimulation minus the amplitude when the target was
    first reached: below the zero line the controller lowered the amplitude while holding the
    target (no fatigue to compensate, or an overshoot being corrected).
    """
    fig, ax = new_figure(10, 3.2)
    x = np.arange(len(labels))
    cmd = np.array([math.nan if v is None else v for v in commanded], dtype=float)
    meas = np.array([math.nan if v is None else v for v in measured], dtype=float)
    if not len(labels) or not (np.isfinite(cmd).any() or np.isfinite(meas).any()):
        _no_data(ax, "no voltage rise measured")
    else:
        ax.bar(x - 0.2, np.nan_to_num(cmd), width=0.4, color=color(0), label="commanded ΔV")
        ax.bar(x + 0.2, np.nan_to_num(meas), width=0.4, color=color(1), label="measured ΔV")
        for xi, c, m in zip(x, cmd, meas, strict=True):
            if not math.isfinite(c):
                ax.text(xi - 0.2, 0, "n/a", ha="center", va="bottom", fontsize=6, rotation=90)
            if not math.isfinite(m):
                ax.text(xi + 0.2, 0, "n/a", ha="center", va="bottom", fontsize=6, rotation=90)
        ax.axhline(0.0, color="0.2", lw=0.8)
        ax.legend(fontsize=7)
        ax.set_xticks(x, labels=list(labels), rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("ΔV (Vpp)")
    ax.set_xlabel("trial (in recording order)")
    ax.grid(alpha=0.3, axis="y")
    _suptitle(fig, title)
    return fig


@_plain_text
def trends_figure(panels: Sequence[Mapping], *, title: str) -> Figure:
    """Scatter panels of a metric against a controller setting, titled with rho, p and N.

    Parameters
    ----------
    panels : sequence of dict
        Keys ``x``, ``y`` (arrays), ``groups`` (label per point, for colours), ``xlabel``,
        ``ylabel`` (with units), and the statistic of a row of ``OUT/tables/trends.csv``:
        ``method``, ``rho`` (None or NaN when it could not be computed), ``p``, ``n``,
        ``reason``.
    title : str
        Figure title.
    """
    ncols = 2 if len(panels) <= 4 else 3
    nrows = max(1, math.ceil(len(panels) / ncols))
    height = 3.0 * nrows + 0.8
    # Fixed margins instead of the constrained layout: with a dozen panels that layout costs
    # more than drawing them, and equal small panels need no solver.
    fig = Figure(figsize=(10, height))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.7 / height, top=1 - 0.75 / height,
                        wspace=0.32, hspace=0.75)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    for ax, panel in zip(axes.ravel(), panels, strict=False):
        x = np.asarray(panel["x"], dtype=float)
        y = np.asarray(panel["y"], dtype=float)
        groups = list(panel["groups"])
        keep = np.isfinite(x) & np.isfinite(y)
        names = list(dict.fromkeys(g for g, k in zip(groups, keep, strict=True) if k))
        for gi, name in enumerate(names):
            sel = keep & np.array([g == name for g in groups])
            ax.scatter(x[sel], y[sel], s=18, color=color(gi), label=str(name))
        if not keep.any():
            _no_data(ax, "no complete pairs")
        rho, p, n, reason = (panel.get(k) for k in ("rho", "p", "n", "reason"))
        method = panel.get("method", "Spearman")
        if rho is None or not math.isfinite(rho):
            text = f"{method}: n/a ({reason}), N = {n}"
        else:
            p_text = "n/a" if p is None or not math.isfinite(p) else f"{p:.3g}"
            text = f"{method} rho = {rho:.2f}, p (Holm) = {p_text}, N = {n}"
        ax.set_title(textwrap.fill(text, 60), fontsize=7)
        ax.set_xlabel(panel["xlabel"], fontsize=8)
        ax.set_ylabel(panel["ylabel"], fontsize=8)
        ax.grid(alpha=0.3)
        if names:
            ax.legend(fontsize=6)
    _suptitle(fig, title)
    return fig


@_plain_text
def groups_figure(metrics: Sequence[tuple[str, str]], groups: Mapping[str, Mapping[str, np.ndarray]],
                  *, title: str) -> Figure:
    """Compare metrics between muscle groups (e.g. q vs q+i, biceps vs biceps+triceps).

    A group with at least :data:`MIN_N_SUMMARY` values gets a box plot behind its points; a
    smaller group shows its points only (a box of 2-4 values draws quartiles the data cannot
    support).

    Parameters
    ----------
    metrics : sequence of (key, axis label with unit)
    groups : dict group name -> dict metric key -> values (NaN dropped)
    title : str
        Figure title.
    """
    fig, axes = new_figure(10, 3.4, ncols=max(1, len(metrics)), squeeze=False)
    names = list(groups)
    if not metrics:
        _no_data(axes[0, 0], "no closed-loop trials")
    for ax, (key, label) in zip(axes.ravel(), metrics, strict=False):
        data = [np.asarray(groups[g].get(key, []), dtype=float) for g in names]
        data = [d[np.isfinite(d)] for d in data]
        if not any(d.size for d in data):
            _no_data(ax)
        else:
            boxed = [d if d.size >= MIN_N_SUMMARY else [math.nan] for d in data]
            if any(d.size >= MIN_N_SUMMARY for d in data):
                ax.boxplot(boxed, widths=0.5)
            for gi, d in enumerate(data):
                ax.scatter(np.full(d.size, gi + 1.0), d, s=14, color=color(gi), zorder=3)
            ax.set_xticks(range(1, len(names) + 1),
                          labels=[f"{n}\nN={d.size}" for n, d in zip(names, data, strict=True)])
            ax.set_xlim(0.4, len(names) + 0.6)
        ax.set_ylabel(label, fontsize=8)
        ax.set_xlabel("muscle group", fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    _suptitle(fig, title)
    return fig


@_plain_text
def distributions_figure(panels: Sequence[tuple[str, Sequence[float]]], *, title: str) -> Figure:
    """Distribution of each identified parameter: one panel per parameter.

    With at least :data:`MIN_N_SUMMARY` values a histogram with the values marked below it;
    with fewer, the values as dots only (a histogram of 2-4 values shows bins, not a
    distribution).
    """
    fig, axes = new_figure(10, 3.2, ncols=max(1, len(panels)), squeeze=False)
    for ax, (label, values) in zip(axes.ravel(), panels, strict=True):
        v = np.asarray([math.nan if x is None else x for x in values], dtype=float)
        v = v[np.isfinite(v)]
        if not v.size:
            _no_data(ax)
        elif v.size >= MIN_N_SUMMARY:
            ax.hist(v, bins=min(10, max(3, v.size)), color=color(0), alpha=0.6)
            ax.plot(v, np.zeros(v.size), "|", color="k", ms=14)
            ax.set_ylabel("sessions (count)", fontsize=8)
        else:
            ax.plot(v, np.zeros(v.size), "o", color=color(0), ms=7, alpha=0.8)
            ax.set_yticks([])
            ax.set_ylabel("one dot per session", fontsize=8)
        ax.set_xlabel(label, fontsize=8)
        ax.set_title(f"N = {v.size}", fontsize=8)
        ax.grid(alpha=0.3)
    _suptitle(fig, title)
    return fig


#: The figures of a session section, in page order (ids of :func:`session_figures`).
SESSION_FIGURES = ("overlay", "model", "replay", "fatigue")


def session_figures(doc: Mapping, *, label: str) -> dict[str, dict | None]:
    """Render every figure of one session's part of a volunteer page (the ``figures`` stage).

    Parameters
    ----------
    doc : dict
        The session's analysis document (``fes-analysis/1``).
    label : str
        Session label used in the titles ("V01 / 2019-05-03_right (right knee)").

    Returns
    -------
    dict
        :data:`SESSION_FIGURES` id -> :func:`figure_entry` (``None`` where the session has
        nothing to draw: no model source trial, no replay, no closed-loop trial), plus
        ``"model_trial"``: the trial the model figure shows.
    """
    trials = [t for t in doc.get("trials") or () if isinstance(t, Mapping)]
    closed = [t for t in trials if t.get("kind") == "closed_loop"]
    ids = ", ".join(str(t.get("trial")) for t in trials)
    out: dict[str, dict | None] = {"overlay": figure_entry(
        overlay_figure(trials, title=f"{label}: angle and voltage from onset"),
        f"angle and electrode voltage of {len(trials)} trials ({ids}) from stimulation onset")}
    plant = doc.get("plant") if isinstance(doc.get("plant"), Mapping) else {}
    source = next((t for t in trials if t.get("trial") == plant.get("source_trial")), None)
    source = source or next((t for t in trials if t.get("kind") == "open_loop"), None)
    out["model_trial"] = source.get("trial") if source else None
    out["model"] = figure_entry(
        model_figure(source, plant, title=f"{label}: measured vs model on {source.get('trial')}"),
        f"measured angle of trial {source.get('trial')} against the first-order and ARX "
        "models") if source else None
    has_replay = any((t.get("trajectory") or {}).get(k) for t in closed
                     for k in ("replay_deg", "recommended_deg"))
    out["replay"] = figure_entry(
        replay_figure(closed, title=f"{label}: recorded vs recommended controller"),
        f"measured, replayed and recommended-controller angle of {len(closed)} closed-loop "
        "trials") if has_replay else None
    metrics = [t.get("metrics") if isinstance(t.get("metrics"), Mapping) else {} for t in closed]
    out["fatigue"] = figure_entry(fatigue_figure(
        [str(t.get("trial")) for t in closed], [m.get("delta_v_vpp") for m in metrics],
        [m.get("delta_v_measured_vpp") for m in metrics],
        title=f"{label}: voltage rise per trial"),
        f"voltage rise ΔV of {len(closed)} closed-loop trials") if closed else None
    return out


#: Schema id of the figures stage's per-session file ``OUT/figures/<volunteer>/<session>.json``.
FIGURES_SCHEMA = "fes-figures/1"


def session_figures_document(doc: Mapping) -> dict:
    """Return the figures stage's output for one session: its figures and whose they are.

    Parameters
    ----------
    doc : dict
        The session's analysis document.

    Returns
    -------
    dict
        ``{"schema": FIGURES_SCHEMA, "volunteer", "session", "figures": session_figures(...)}``.
    """
    from pipeline.report.session_view import session_label

    return {"schema": FIGURES_SCHEMA, "volunteer": doc.get("volunteer"),
            "session": doc.get("session"),
            "figures": session_figures(doc, label=session_label(doc))}


def figures_from_document(figures_doc: Mapping, *, source: str) -> dict:
    """Return the figures of a :func:`session_figures_document`, checking its schema.

    Parameters
    ----------
    figures_doc : dict
        The decoded ``OUT/figures/<volunteer>/<session>.json``.
    source : str
        Its path, for the error message.
    """
    if figures_doc.get("schema") != FIGURES_SCHEMA or not isinstance(figures_doc.get("figures"),
                                                                      Mapping):
        raise ValueError(f"{source}: expected a {FIGURES_SCHEMA} document with a 'figures' "
                         f"mapping, got schema {figures_doc.get('schema')!r}")
    missing = [k for k in SESSION_FIGURES if k not in figures_doc["figures"]]
    if missing:
        raise ValueError(f"{source}: figures {missing} missing (expected {list(SESSION_FIGURES)})")
    return dict(figures_doc["figures"])
