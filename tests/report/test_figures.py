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
