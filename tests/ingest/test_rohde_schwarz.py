"""Rohde & Schwarz reader: normal and peak-detect captures in every dialect, and bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FormatError
from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv
from pipeline.ingest.scope import read_scope

from .conftest import assert_format_error, write_lines

DT = 1.0e-4
T0 = -0.6


def _signals(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-6, 6, n), rng.uniform(-0.5, 0.5, n)


def rs_lines(n_times=40, *, peak=False, sep=",", decimal=".", seed=0, dt=DT):
    """An RTB2000-style export; times printed with 6 significant digits as the instrument does."""
    t = T0 + dt * np.arange(n_times)
    rows = np.repeat(t, 2) if peak else t
    c1, c2 = _signals(rows.size, seed)
    lines = [sep.join(["in s", "C1 in V", "C2 in V"])]
    for ti, a, b in zip(rows, c1, c2, strict=True):
        lines.append(sep.join(f"{x:.5E}".replace(".", decimal) for x in (ti, a, b)))
    return lines, c1, c2


def exact(values):
    return np.array([float(f"{v:.5E}") for v in values])


@pytest.mark.parametrize("peak", [False, True], ids=["normal", "peak-detect"])
def test_conformance(check_reader, peak):
    def render(sep, decimal):
        return rs_lines(peak=peak, sep=sep, decimal=decimal)[0]

    def extract(cap):
        return {name: getattr(cap.channels[c], name[:-1] if name[-1].isdigit() else name)
                for c in ("C1",) for name in ("samples", "vmin", "vmax")} | {"t": cap.time_s()}

    _, c1, _ = rs_lines(peak=peak)
    cap = check_reader(read_rohde_schwarz_csv, render, extract, first_data_line=2,
                       expected={"samples": exact(c1)})
    assert cap.peak_detect is peak and cap.n_times == 40
    assert cap.format == "rohde_schwarz" and cap.header == {}
    assert [ch.unit for ch in cap.channels.values()] == ["V", "V"]


def test_time_rebuilt_from_first_and_last(tmp_path):
    """Six-digit times have rounded differences; (t_last - t_first)/(n - 1) does not."""
    dt = 1.2 / 9999
    lines, _, _ = rs_lines(10000, dt=dt)
    cap = read_rohde_schwarz_csv(write_lines(tmp_path / "rs.csv", lines))
    printed = np.array([float(ln.split(",")[0]) for ln in lines[1:]])
    assert np.ptp(np.diff(printed)) > 1e-9  # the printed steps really are uneven
    assert cap.t0_s == printed[0]
    assert cap.dt_s == (printed[-1] - printed[0]) / 9999
    assert cap.dt_s == pytest.approx(dt, rel=1e-6)
    assert np.max(np.abs(cap.time_s() - (T0 + dt * np.arange(10000)))) < 1e-9


def test_peak_detect_pairs_in_either_order(tmp_path):
    lines, c1, c2 = rs_lines(30, peak=True, seed=3)
    cap = read_rohde_schwarz_csv(write_lines(tmp_path / "rs.csv", lines))
    assert cap.peak_detect and cap.n_times == 30
    first, second = exact(c1)[0::2], exact(c1)[1::2]
    assert (first > second).any() and (first < second).any()  # both orders occur
    ch = cap.channels["C1"]
    np.testing.assert_array_equal(ch.samples, exact(c1))  # file order kept
    np.testing.assert_array_equal(ch.vmin, np.minimum(first, second))
    np.testing.assert_array_equal(ch.vmax, np.maximum(first, second))
    assert cap.dt_s == pytest.approx(DT, rel=1e-6)
    np.testing.assert_array_equal(cap.channels["C2"].vmax - cap.channels["C2"].vmin,
                                  np.abs(exact(c2)[0::2] - exact(c2)[1::2]))


def test_single_channel_and_read_scope(tmp_path):
    lines = ["in s,C1 in V", "-5.5897164E-01,5.68945E+00", "-5.5897064E-01,5.70000E+00"]
    cap = read_scope(write_lines(tmp_path / "rs.csv", lines), "rohde_schwarz")
    assert list(cap.channels) == ["C1"] and cap.n_times == 2
    assert cap.dt_s == pytest.approx(1e-6)


def test_read_scope_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="format must be one of"):
        read_scope(tmp_path / "x.csv", "lecroy")


# ----------------------------------------------------------------------------- bad input
def _fails(tmp_path, lines, line, *needles):
    path = write_lines(tmp_path / "bad.csv", lines)
    with pytest.raises(FormatError) as exc_info:
        read_rohde_schwarz_csv(path)
    assert_format_error(exc_info, path, line, *needles)


@pytest.mark.parametrize("header", ["time,C1,C2", "in s,C1,C2 in V", "in ms,C1 in V,C2 in V"])
def test_wrong_header(tmp_path, header):
    lines, _, _ = rs_lines(5)
    _fails(tmp_path, [header] + lines[1:], 1, "expected the Rohde & Schwarz header 'in s,C1 in V")


def test_peak_detect_unpaired_last_row(tmp_path):
    lines, _, _ = rs_lines(20, peak=True)
    _fails(tmp_path, lines[:-1], 40, "two rows per timestamp", "appears only once")


def test_peak_detect_broken_pair(tmp_path):
    lines, _, _ = rs_lines(20, peak=True)
    del lines[11]  # row 11 of the data loses its partner: pairs shift from there on
    _fails(tmp_path, lines, 12, "two rows per timestamp", "appears only once")


def test_time_going_backwards(tmp_path):
    lines, _, _ = rs_lines(20)
    lines[7], lines[8] = lines[8], lines[7]
    _fails(tmp_path, lines, 9, "earlier than the previous row")


def test_single_row(tmp_path):
    lines, _, _ = rs_lines(1)
    _fails(tmp_path, lines, 2, "at least two data rows")


def test_empty_file(tmp_path):
    _fails(tmp_path, [], 1, "empty file")
