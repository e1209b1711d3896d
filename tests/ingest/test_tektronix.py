"""Tektronix reader: the real TDS1012B capture, generated legacy / re-saved / new-style / ENV
files in every dialect, and bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FormatError, PipelineWarning
from pipeline.ingest.scope import read_scope
from pipeline.ingest.tektronix import read_tektronix_csv

from .conftest import assert_format_error, write_lines

REAL = "reference/formats/tek_tds1012b_TEK0000.CSV"
SI = 2e-6


def _values(n, seed=0):
    """Quantized electrode voltages (0.04 V steps, as the instrument writes them)."""
    rng = np.random.default_rng(seed)
    return np.round(rng.uniform(-6, 6, n) / 0.04) * 0.04


def legacy_lines(values, *, trigger="1.000000000000e+01", interval=SI, pt_fmt="Y", source="CH1",
                 sep=",", decimal=".", paired_times=False):
    """A TDS/TBS legacy per-channel export laid out exactly like the real file."""
    n = values.size
    tp = float(trigger)
    header = [("Record Length", f"{n:.6e}"), ("Sample Interval", f"{interval:.6e}"),
              ("Trigger Point", trigger), ("", ""), ("", ""), ("", ""), ("Source", source),
              ("Vertical Units", "V"), ("Vertical Scale", "1.000000e+00"),
              ("Vertical Offset", "0.000000e+00"), ("Horizontal Units", "s"),
              ("Horizontal Scale", "2.500000e-05"), ("Pt Fmt", pt_fmt), ("Yzero", "0.000000e+00"),
              ("Probe Atten", "1.000000e+01"), ("Model Number", "TBS1052B"),
              ("Serial Number", "C010101"), ("Firmware Version", "FV:v4.00")]
    lines = []
    for i in range(n):
        k = i // 2 if paired_times else i
        t = (k - tp) * interval
        t_text = f"{t:16.12f}" if i < 18 else f"{t:016.12f}"
        key, val = header[i] if i < len(header) else ("", "")
        cells = [key, val.replace(".", decimal), "", t_text.replace(".", decimal),
                 f"{values[i]:9.5f}".replace(".", decimal), ""]
        lines.append(sep.join(cells))
    return lines


def resave(lines):
    """What a spreadsheet makes of a legacy file: ',,,x,y' first, short numbers, no trailing comma."""
    out = [",,,x,y"]
    for line in lines:
        key, val, _, t, v, _ = line.split(",")
        try:
            val = f"{float(val):.2E}" if key in ("Record Length", "Sample Interval") else val
        except ValueError:
            pass
        out.append(",".join([key, val, "", f"{float(t):.6g}", f"{float(v):g}"]))
    return out


def test_real_tds1012b_file(test_data_dir):
    path = test_data_dir / REAL
    cap = read_tektronix_csv(path)
    assert cap.format == "tektronix_legacy"
    assert cap.n_times == 2500 and not cap.peak_detect
    assert cap.dt_s == pytest.approx(2e-6, rel=1e-12)
    assert cap.t0_s == pytest.approx(-0.0021, rel=1e-12)
    assert list(cap.channels) == ["CH2"]
    ch = cap.channels["CH2"]
    assert ch.unit == "V"
    assert cap.header["Model Number"] == "TDS1012B" and cap.header["Trigger Point"] == "1.050000000000e+03"
    rows = [line.split(",") for line in path.read_text().splitlines()]
    np.testing.assert_array_equal(ch.samples, [float(r[4]) for r in rows])  # exactly as written
    np.testing.assert_array_equal(ch.vmin, ch.samples)
    np.testing.assert_allclose(cap.time_s(), [float(r[3]) for r in rows], rtol=0, atol=1e-12)
    assert cap.warnings == ()
    assert read_scope(path, "tektronix").n_times == 2500


def test_legacy_conformance(check_reader):
    values = _values(40)

    def render(sep, decimal):
        return legacy_lines(values, sep=sep, decimal=decimal)

    def extract(cap):
        ch = cap.channels["CH1"]
        return {"samples": ch.samples, "t": cap.time_s()}

    expected = {"samples": [float(f"{v:9.5f}") for v in values]}
    cap = check_reader(read_tektronix_csv, render, extract, first_data_line=1, expected=expected,
                       bad_field=4)
    assert cap.header["Probe Atten"] == "1.000000e+01"
    assert cap.dt_s == SI and cap.t0_s == -10 * SI  # (i - Trigger Point) * Sample Interval


def test_trigger_point_negative_zero(tmp_path):
    path = write_lines(tmp_path / "F0000CH1.CSV", legacy_lines(_values(30), trigger="-0.000000000000e+00"))
    cap = read_tektronix_csv(path)
    assert cap.t0_s == 0.0
    np.testing.assert_allclose(cap.time_s(), np.arange(30) * SI, rtol=0, atol=0)


def test_resaved_variant_equals_the_original(tmp_path):
    values = _values(30, seed=1)
    original = read_tektronix_csv(write_lines(tmp_path / "a.csv", legacy_lines(values)))
    lines = resave(legacy_lines(values))
    assert lines[1].startswith("Record Length,3.00E+01,,")
    resaved = read_tektronix_csv(write_lines(tmp_path / "b.csv", lines, crlf=True))
    assert resaved.format == "tektronix_resaved"
    assert (resaved.t0_s, resaved.dt_s, resaved.n_times) == (original.t0_s, original.dt_s, 30)
    np.testing.assert_array_equal(resaved.channels["CH1"].samples, original.channels["CH1"].samples)


@pytest.mark.parametrize("paired_times", [False, True], ids=["time-per-sample", "time-per-pair"])
def test_legacy_env_peak_detect(tmp_path, paired_times):
    lo = -np.abs(_values(20, seed=2)) - 0.04
    hi = np.abs(_values(20, seed=3))
    values = np.column_stack((lo, hi)).ravel()  # alternating min, max
    lines = legacy_lines(values, pt_fmt="ENV", paired_times=paired_times)
    cap = read_tektronix_csv(write_lines(tmp_path / "env.csv", lines))
    assert cap.peak_detect and cap.n_times == 20
    ch = cap.channels["CH1"]
    np.testing.assert_array_equal(ch.samples, [float(f"{v:9.5f}") for v in values])
    np.testing.assert_array_equal(ch.vmin, [float(f"{v:9.5f}") for v in lo])
    np.testing.assert_array_equal(ch.vmax, [float(f"{v:9.5f}") for v in hi])
    assert cap.t0_s == pytest.approx(-10 * SI)
    assert cap.dt_s == pytest.approx(SI if paired_times else 2 * SI)


NEW_HEADER = ["Model,MSO3012", "Firmware Version,2.40", "", "Waveform Type,ANALOG,",
              "Point Format,{fmt},", "Horizontal Units,s,", "Horizontal Scale,4e-05,",
              "Horizontal Delay,0,", "Sample Interval,4e-08,", "Record Length,{n},",
              "Gating,0.0% to 100.0%,", "Probe Attenuation,1,", "Vertical Units,V,",
              "Vertical Offset,0,", "Vertical Scale,0.05,", "Vertical Position,-0.02,", ",,", ",,",
              ",,", "Label,,", "TIME,CH1,CH2"]


def new_style_lines(n, fmt="Y", *, times=None):
    ch1, ch2 = _values(n, seed=4), _values(n, seed=5)
    times = (np.arange(n) - n // 2) * 4e-8 if times is None else times
    return [h.format(fmt=fmt, n=n) for h in NEW_HEADER] + [
        f"{times[i]:.4e},{ch1[i]:.8f},{ch2[i]:.8f}" for i in range(n)], ch1, ch2


def test_new_style(tmp_path):
    lines, ch1, ch2 = new_style_lines(50)
    cap = read_tektronix_csv(write_lines(tmp_path / "tek0000.csv", lines))
    assert cap.format == "tektronix_new" and not cap.peak_detect
    assert list(cap.channels) == ["CH1", "CH2"]
    assert cap.dt_s == 4e-8 and cap.n_times == 50
    assert cap.t0_s == float(f"{-25 * 4e-8:.4e}")
    np.testing.assert_array_equal(cap.channels["CH2"].samples, [float(f"{v:.8f}") for v in ch2])
    assert cap.header["Model"] == "MSO3012" and cap.header["Label"] == ""


def test_new_style_conformance(check_reader):
    def render(sep, decimal):
        lines, _, _ = new_style_lines(30)
        head, data = lines[: len(NEW_HEADER)], lines[len(NEW_HEADER):]
        head[-1] = sep.join(["TIME", "CH1", "CH2"])
        return head + [sep.join(c.replace(".", decimal) for c in ln.split(",")) for ln in data]

    def extract(cap):
        return {"ch1": cap.channels["CH1"].samples, "ch2": cap.channels["CH2"].samples,
                "t": cap.time_s()}

    check_reader(read_tektronix_csv, render, extract, first_data_line=len(NEW_HEADER) + 1)


def test_new_style_env(tmp_path):
    times = np.repeat((np.arange(20) - 10) * 4e-8, 2)
    lines, ch1, _ = new_style_lines(40, "ENV", times=times)
    cap = read_tektronix_csv(write_lines(tmp_path / "env.csv", lines))
    assert cap.peak_detect and cap.n_times == 20
    assert cap.dt_s == pytest.approx(4e-8)
    exact = np.array([float(f"{v:.8f}") for v in ch1])
    np.testing.assert_array_equal(cap.channels["CH1"].vmax, np.maximum(exact[0::2], exact[1::2]))


# ----------------------------------------------------------------------------- bad input
def _fails(tmp_path, lines, line, *needles, **kw):
    path = write_lines(tmp_path / "bad.csv", lines, **kw)
    with pytest.raises(FormatError) as exc_info:
        read_tektronix_csv(path)
    assert_format_error(exc_info, path, line, *needles)


def test_record_length_mismatch_is_a_truncated_file(tmp_path):
    lines = legacy_lines(_values(30))
    _fails(tmp_path, lines[:-3], 27, "Record Length is 30 but the file has 27 data rows")


def test_missing_header_key(tmp_path):
    lines = legacy_lines(_values(30))
    lines[1] = ",," + lines[1].split(",", 2)[2]  # no Sample Interval key
    _fails(tmp_path, lines, 1, "lacks 'Sample Interval'")


def test_non_numeric_header_value(tmp_path):
    lines = legacy_lines(_values(30))
    lines[2] = lines[2].replace("1.000000000000e+01", "ten")
    _fails(tmp_path, lines, 3, "header 'Trigger Point': expected a number, got 'ten'")


def test_odd_env_capture(tmp_path):
    lines = legacy_lines(_values(31), pt_fmt="ENV")
    _fails(tmp_path, lines, 31, "odd number of samples")


def test_unknown_layout(tmp_path):
    _fails(tmp_path, ["in s,C1 in V", "0,1"], 1, "not a Tektronix CSV", "'Record Length'")


def test_new_style_without_time_row(tmp_path):
    lines, _, _ = new_style_lines(5)
    _fails(tmp_path, [ln for ln in lines if not ln.startswith("TIME")], 1, "'TIME,CH1,...'")


def test_new_style_truncated(tmp_path):
    lines, _, _ = new_style_lines(10)
    _fails(tmp_path, lines[:-1], len(lines) - 1, "Record Length is 10 but the file has 9")


def test_time_column_disagreeing_with_header_warns(tmp_path):
    lines = legacy_lines(_values(30), trigger="1.000000000000e+01")
    lines[2] = lines[2].replace("1.000000000000e+01", "2.000000000000e+01")
    path = write_lines(tmp_path / "w.csv", lines)
    with pytest.warns(PipelineWarning, match="differs from"):
        cap = read_tektronix_csv(path)
    assert cap.t0_s == pytest.approx(-20 * SI) and len(cap.warnings) == 1
