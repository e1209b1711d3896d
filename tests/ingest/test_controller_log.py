"""Controller log reader: every dialect of DESIGN.md section 3, and every kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FormatError
from pipeline.ingest.controller_log import read_controller_log

from .conftest import assert_format_error, num, write_lines

T = np.round(np.arange(8) * 0.05, 2)
ANGLE = np.array([0.0, 0.25, 1.5, 4.125, 8.0, 12.5, 15.75, 17.0])
COMMAND = np.array([0.0, 0.0, 20.5, 30.0, 40.25, 45.0, 45.0, 44.5])
STIM = np.array([0, 0, 1, 1, 1, 1, 1, 0])
HEADER = ["t_s", "angle_deg", "command_vpp", "stim"]


def render(sep: str, decimal: str, *, comments: bool = True, trailing: bool = False) -> list[str]:
    """A log: a comment line, the header, 8 rows, a comment line inside the data."""
    end = sep if trailing else ""
    lines = ["# FES controller log, exported by the lab's LabVIEW VI"] if comments else []
    lines.append(sep.join(HEADER) + end)
    for i in range(T.size):
        lines.append(sep.join([num(T[i], decimal), num(ANGLE[i], decimal), num(COMMAND[i], decimal),
                               str(STIM[i])]) + end)
        if comments and i == 3:
            lines.append("# stimulator ramp reached")
    return lines


def extract(log):
    return {"t_s": log.t_s, "angle_deg": log.angle_deg, "command_vpp": log.command_vpp,
            "stim": log.stim, "line": log.line, "angle_raw": log.angle_raw}


EXPECTED_LINES = np.array([3, 4, 5, 6, 8, 9, 10, 11])  # comment + header first, comment after row 4


def test_conformance(check_reader):
    log = check_reader(read_controller_log, render, extract, first_data_line=3,
                       expected={"t_s": T, "angle_deg": ANGLE, "command_vpp": COMMAND,
                                 "stim": STIM == 1, "line": EXPECTED_LINES},
                       bad_field=1)
    assert log.sep == "," and log.decimal == "."
    assert log.setpoint_deg is None and log.antagonist_vpp is None


@pytest.mark.parametrize("sep,decimal", [(",", "."), (";", ","), ("\t", ","), (";", ".")],
                         ids=["comma", "semicolon-comma", "tab-comma", "semicolon-point"])
def test_trailing_empty_columns_and_sniffed_dialect(tmp_path, sep, decimal):
    path = write_lines(tmp_path / "log.csv", render(sep, decimal, trailing=True))
    log = read_controller_log(path)
    assert (log.sep, log.decimal) == (sep, decimal)
    np.testing.assert_array_equal(log.angle_deg, ANGLE)


def test_data_rows_longer_than_header_by_empty_fields(tmp_path):
    lines = render(";", ",", comments=False)
    lines = [lines[0]] + [ln + ";;" for ln in lines[1:]]
    log = read_controller_log(write_lines(tmp_path / "log.csv", lines))
    np.testing.assert_array_equal(log.command_vpp, COMMAND)


def test_explicit_dialect_is_used(tmp_path):
    path = write_lines(tmp_path / "log.csv", render(";", ","))
    log = read_controller_log(path, {"sep": ";", "decimal": ","})
    np.testing.assert_array_equal(log.t_s, T)


def test_wrong_explicit_separator(tmp_path):
    path = write_lines(tmp_path / "log.csv", render(";", ","))
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path, {"sep": ","})
    assert_format_error(exc_info, path, 2, "from [log_format]", "looks ';'-separated")


def test_wrong_explicit_decimal(tmp_path):
    path = write_lines(tmp_path / "log.csv", render(";", ","))
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path, {"decimal": "."})
    assert_format_error(exc_info, path, 3, "decimal mark '.' (from [log_format])", "use ','")


def test_wrong_explicit_decimal_deep_in_file(tmp_path):
    """Sniffing sees only the first rows; a later cell in the other mark is still named."""
    lines = render(";", ".", comments=False) + [f"{0.05 * i:.2f};1;2;0" for i in range(8, 80)]
    lines.append("4,00;1;2;0")
    path = write_lines(tmp_path / "log.csv", lines)
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path, {"decimal": "."})
    assert_format_error(exc_info, path, len(lines), "'4,00' is not a number with decimal mark '.'")


def test_mixed_decimal_marks_are_ambiguous(tmp_path):
    lines = ["t_s;angle_deg;command_vpp", "0.0;1,5;0", "0.1;2,5;1"]
    path = write_lines(tmp_path / "log.csv", lines)
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path)
    assert_format_error(exc_info, path, 2, "both '.' and ','", "[log_format].decimal")


def test_column_mapping_optional_columns_and_extra_columns(tmp_path):
    lines = ["time;ang;u_V;ref;ham_V;on;note"]
    for i in range(T.size):
        lines.append(";".join([num(T[i], ","), num(ANGLE[i], ","), num(COMMAND[i], ","), "30",
                               num(COMMAND[i] * 0.1, ","), str(STIM[i]), "free text"]))
    columns = {"time": "time", "angle": "ang", "command": "u_V", "setpoint": "ref",
               "antagonist": "ham_V", "stim": "on"}
    log = read_controller_log(write_lines(tmp_path / "log.csv", lines), {"columns": columns})
    np.testing.assert_array_equal(log.setpoint_deg, np.full(T.size, 30.0))
    np.testing.assert_array_equal(log.antagonist_vpp, [float(num(c * 0.1)) for c in COMMAND])
    np.testing.assert_array_equal(log.stim, STIM == 1)


def test_angle_in_adc_counts(tmp_path):
    counts = np.array([512, 520, 560, 600, 640, 660, 671, 675])
    lines = ["t_s,angle_deg,command_vpp"] + [f"{num(T[i])},{counts[i]},{num(COMMAND[i])}" for i in range(T.size)]
    gonio = {"deg_per_count": 0.2637, "zero_count": 512}
    log = read_controller_log(write_lines(tmp_path / "log.csv", lines), {"angle_unit": "counts"}, gonio)
    np.testing.assert_array_equal(log.angle_raw, counts)
    np.testing.assert_allclose(log.angle_deg, (counts - 512) * 0.2637, rtol=0, atol=1e-12)
    assert log.angle_deg[0] == 0.0


def test_counts_without_goniometer_is_a_parameter_error(tmp_path):
    path = write_lines(tmp_path / "log.csv", render(",", "."))
    with pytest.raises(ValueError, match="goniometer"):
        read_controller_log(path, {"angle_unit": "counts"})


# ----------------------------------------------------------------------------- bad input
def _fails(tmp_path, lines, line, *needles, log_format=None, **kw):
    path = write_lines(tmp_path / "bad.csv", lines, **kw)
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path, log_format)
    assert_format_error(exc_info, path, line, *needles)


def test_truncated_last_row_without_newline(tmp_path):
    lines = render(",", ".")
    lines[-1] = lines[-1][: lines[-1].index(",", 5)]
    _fails(tmp_path, lines, len(lines), "truncated row? expected 4 fields", final_newline=False)


def test_non_numeric_cell_is_named_with_its_column(tmp_path):
    lines = render(",", ".")
    lines[5] = lines[5].replace(lines[5].split(",")[2], "n/a")
    _fails(tmp_path, lines, 6, "column 'command_vpp': 'n/a' is not a number")


def test_empty_cell(tmp_path):
    lines = render(";", ",")
    cells = lines[4].split(";")
    cells[1] = ""
    lines[4] = ";".join(cells)
    _fails(tmp_path, lines, 5, "column 'angle_deg': empty cell is not a number")


def test_nan_cell(tmp_path):
    lines = render(",", ".")
    lines[7] = ",".join([lines[7].split(",")[0], "nan"] + lines[7].split(",")[2:])
    _fails(tmp_path, lines, 8, "column 'angle_deg': 'nan' is not a finite number")


def test_missing_column(tmp_path):
    lines = [ln.rsplit(",", 2)[0] + "," + ln.rsplit(",", 1)[1] for ln in render(",", ".", comments=False)]
    _fails(tmp_path, lines, 1, "missing column 'command_vpp' (command, [log_format].columns.command)",
           "header has 't_s', 'angle_deg', 'stim'")


def test_wrong_header_is_numbers(tmp_path):
    _fails(tmp_path, render(",", ".", comments=False)[1:], 1, "expected a header row")


@pytest.mark.parametrize("content", [b"", b"\xef\xbb\xbf", b"\r\n\n  \n"], ids=["empty", "bom-only", "blank"])
def test_empty_file(tmp_path, content):
    path = tmp_path / "empty.csv"
    path.write_bytes(content)
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(path)
    assert_format_error(exc_info, path, 1, "empty file")


def test_only_comments(tmp_path):
    _fails(tmp_path, ["# one", "# two"], 2, "only comments")


def test_header_without_rows(tmp_path):
    _fails(tmp_path, ["# c", "t_s,angle_deg,command_vpp"], 3, "no data rows")


def test_time_not_increasing(tmp_path):
    lines = render(",", ".", comments=False)
    a, b = lines[4], lines[5]
    lines[4], lines[5] = b, a
    _fails(tmp_path, lines, 6, "does not increase", "line 5")


def test_stim_not_binary(tmp_path):
    lines = render(",", ".")
    lines[3] = lines[3][:-1] + "2"
    _fails(tmp_path, lines, 4, "column 'stim': expected 0 or 1, got 2.0")


def test_duplicate_header_column(tmp_path):
    _fails(tmp_path, ["t_s,angle_deg,angle_deg,command_vpp", "0,1,2,3"], 1, "appears twice")


def test_missing_file(tmp_path):
    with pytest.raises(FormatError) as exc_info:
        read_controller_log(tmp_path / "nope.csv")
    assert_format_error(exc_info, tmp_path / "nope.csv", None, "file not found")


def test_separator_only_rows_are_not_data(tmp_path):
    """Spreadsheets pad exports with empty rows (';;;'); they hold nothing and are skipped, and
    the line numbers of the rows after them stay right."""
    lines = render(";", ",", comments=False, trailing=True)
    lines = lines[:4] + [";;;;", "  "] + lines[4:] + [";;;;", ";;;;"]
    log = read_controller_log(write_lines(tmp_path / "log.csv", lines))
    np.testing.assert_array_equal(log.angle_deg, ANGLE)
    np.testing.assert_array_equal(log.line, [2, 3, 4, 7, 8, 9, 10, 11])
    lines[9] = lines[9].replace(";1;", ";x;")
    _fails(tmp_path, lines, 10, "column 'stim': 'x' is not a number")
