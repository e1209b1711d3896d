"""Figure rendering: capped size, RGB PNG, closed afterwards, user text never parsed as TeX."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from PIL import Image

from pipeline.report import figures


def _image(uri: str) -> Image.Image:
    assert uri.startswith("data:image/png;base64,")
    return Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1])))


def test_width_and_resolution_capped_and_figure_closed():
    fig, ax = figures.new_figure(30, 3)  # 30 in at 100 dpi would be 3000 px
    ax.plot([0, 1], [0, 1])
    image = _image(figures.fig_to_data_uri(fig, dpi=300))
    assert image.width <= figures.MAX_WIDTH_PX and image.mode == "RGB"
    assert fig.axes == []  # cleared after rendering


def test_dpi_cap_on_small_figure():
    fig, _ = figures.new_figure(4, 3)  # 4 in at 1000 dpi would be 4000 px
    assert _image(figures.fig_to_data_uri(fig, dpi=1000)).width == figures.MAX_WIDTH_PX


@pytest.mark.parametrize("name", ["V$\\frac{1}$", "V$1$^{x}", "<script>alert(1)</script>"])
def test_user_strings_with_tex_characters_render(name):
    t = np.linspace(-1, 5, 61)
    trial = {"trial": name, "target_deg": 1.0, "trajectory": {
        "t_s": t.tolist(), "smoothed_deg": np.tanh(t).tolist(), "command_vpp": t.tolist()}}
    for fig in (figures.overlay_figure([trial], title=f"{name} / session $x"),
                figures.heatmap_figure([name, "b"], np.eye(2), title=name),
                figures.fatigue_figure([name], [1.0], [None], title=name)):
        assert _image(figures.fig_to_data_uri(fig)).width > 100


def test_first_order_simulation_closed_form():
    """ZOH step of kp/(tp s + 1) with a whole-sample delay: kp (1 - exp(-(t - d)/tp)) at samples."""
    dt, kp, tp, delay = 0.1, 0.5, 0.9, 0.3
    u = np.ones(100)
    y = figures.simulate_first_order(u, kp=kp, tp=tp, delay_s=delay, dt_s=dt)
    k = np.arange(100)
    expected = np.where(k * dt > delay, kp * (1 - np.exp(-(k * dt - delay) / tp)), 0.0)
    np.testing.assert_allclose(y, expected, atol=1e-12)


def test_arx_simulation_matches_first_order():
    dt, kp, tp = 0.1, 0.5, 0.9
    a = np.exp(-dt / tp)
    u = np.r_[np.zeros(5), np.ones(50)]
    y_arx = figures.simulate_arx(u, a=[1.0, -a], b=[kp * (1 - a)], nk=1)
    y_fo = figures.simulate_first_order(u, kp=kp, tp=tp, delay_s=0.0, dt_s=dt)
    np.testing.assert_allclose(y_arx, y_fo, atol=1e-12)


def test_fewer_than_five_values_are_dots_not_histograms_or_boxes():
    from matplotlib.patches import Rectangle

    few = figures.distributions_figure([("Kp (deg/Vpp)", [0.2, 0.3, None, 0.25])], title="few")
    bars = [p for p in few.axes[0].patches if isinstance(p, Rectangle)]
    assert bars == [] and few.axes[0].get_lines()[0].get_marker() == "o"
    many = figures.distributions_figure([("Kp (deg/Vpp)", [0.2, 0.3, 0.25, 0.4, 0.35])],
                                        title="many")
    assert [p for p in many.axes[0].patches if isinstance(p, Rectangle)]  # the histogram
    groups = {"q": {"emd_s": np.arange(6.0)}, "q+i": {"emd_s": np.array([1.0, 2.0])}}
    fig = figures.groups_figure([("emd_s", "EMD (s)")], groups, title="groups")
    ax = fig.axes[0]
    # one box (q, N = 6): its median line spans x = 1 only; q+i (N = 2) has its dots only
    medians = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2
               and ln.get_ydata()[0] == ln.get_ydata()[1] and np.ptp(ln.get_xdata()) > 0]
    assert medians and all(abs(np.mean(ln.get_xdata()) - 1.0) < 0.3 for ln in medians)
    assert ax.get_ylabel() == "EMD (s)"


def test_heatmap_scale_comes_from_the_off_diagonal_values():
    m = np.array([[1.0, 0.89, 0.95], [0.89, 1.0, 0.97], [0.95, 0.97, 1.0]])
    assert figures.correlation_scale(m) == (0.89, 0.97)
    fig = figures.heatmap_figure(["a", "b", "c"], m, title="h")
    assert fig.axes[0].images[0].get_clim() == (0.89, 0.97)
    assert fig.axes[-1].get_ylabel() == "correlation factor r (unitless)"
    # a uniform matrix still gets a scale of 0.02
    lo, hi = figures.correlation_scale(np.full((2, 2), 0.5))
    assert hi - lo == pytest.approx(0.02)


def test_measured_voltage_is_not_held_after_stimulation_stops():
    t = np.round(np.arange(-1.0, 8.0, 0.1), 6)
    envelope = np.where(t < 5.0, 60.0, 80.0)  # analysis.json holds the last burst after 5 s
    trial = {"trial": "t01", "stim_on_s": 1.0, "stim_off_s": 6.0, "trajectory": {
        "t_s": t.tolist(), "smoothed_deg": np.tanh(t).tolist(),
        "command_vpp": np.where((t >= 0) & (t < 5.0), 60.0, 0.0).tolist(),
        "envelope_vpp": envelope.tolist()}}
    fig = figures.overlay_figure([trial], title="stop")
    extents = figures.drawn_extents(fig)
    assert extents["t01 measured"][1] == pytest.approx(4.9)
    assert extents["t01 commanded"][1] == pytest.approx(7.9)
