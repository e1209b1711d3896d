"""Shared conformance test of every ingest reader (STYLE.md section 4), after MNE's
``_test_raw_reader``.

``check_reader`` is a fixture (the suite runs with ``--import-mode=importlib``, so test modules
cannot import this file). A reader test gives it a ``render(sep, decimal)`` function returning
the lines of a fixture file written in that dialect, and an ``extract(result)`` function
returning the arrays the reader produced. It then checks that

- the comma, semicolon/decimal-comma, tab, UTF-8 BOM and CRLF variants give identical arrays
  (and, when given, exactly the ``expected`` values written in the file);
- a truncated last row (its last two fields cut off) fails naming that line;
- a non-numeric cell fails naming its line.

``pulse_train`` is the electrode voltage of biphasic stimulation bursts, shared by the envelope,
writer and end-to-end tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import FormatError


@dataclass(frozen=True)
class Variant:
    name: str
    sep: str
    decimal: str
    bom: bool = False
    crlf: bool = False


VARIANTS = (
    Variant("comma", ",", "."),
    Variant("semicolon-decimal-comma", ";", ","),
    Variant("semicolon-decimal-point", ";", "."),
    Variant("tab", "\t", "."),
    Variant("tab-decimal-comma", "\t", ","),
    Variant("bom", ",", ".", bom=True),
    Variant("crlf", ",", ".", crlf=True),
    Variant("semicolon-bom-crlf", ";", ",", bom=True, crlf=True),
)


def num(x: float | str, decimal: str = ".") -> str:
    """A number's text in the dialect's decimal mark."""
    text = x if isinstance(x, str) else repr(float(x))
    return text.replace(".", decimal)


def write_lines(path: Path, lines: list[str], *, bom: bool = False, crlf: bool = False,
                final_newline: bool = True) -> Path:
    end = "\r\n" if crlf else "\n"
    text = end.join(lines) + (end if final_newline else "")
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8"))
    return path


def assert_format_error(exc_info, path: Path, line: int | None, *needles: str) -> None:
    """The error names the file, the 1-based line, and says what was expected."""
    err = exc_info.value
    assert isinstance(err, FormatError)
    assert err.path == str(path)
    assert err.line == line, str(err)
    where = f"{path}:{line}: " if line is not None else f"{path}: "
    assert str(err).startswith(where), str(err)
    for needle in needles:
        assert needle in str(err), str(err)


def _check_reader(read, tmp_path: Path, render, extract, *, first_data_line: int,
                  expected: dict | None = None, variants=VARIANTS, bad_field: int = -1):
    """Run the conformance checks; returns the baseline result.

    Parameters
    ----------
    read : callable(path) -> result
    render : callable(sep, decimal) -> list of str
        Lines of the fixture file in that dialect (no line ends).
    extract : callable(result) -> dict of str to ndarray
    first_data_line : int
        1-based line of the first data row (the non-numeric check uses the row after it).
    expected : dict or None
        Arrays that the baseline must equal exactly (the values as written in the file).
    bad_field : int
        Index of a numeric field of a data row, for the non-numeric cell check.
    """
    baseline = None
    for v in variants:
        path = write_lines(tmp_path / f"{v.name}.csv", render(v.sep, v.decimal), bom=v.bom, crlf=v.crlf)
        arrays = extract(read(path))
        if baseline is None:
            baseline, first_result = arrays, read(path)
            if expected is not None:
                for key, value in expected.items():
                    np.testing.assert_array_equal(arrays[key], value, err_msg=f"{v.name}: {key}")
            continue
        assert arrays.keys() == baseline.keys(), v.name
        for key in baseline:
            if baseline[key] is None:
                assert arrays[key] is None, (v.name, key)
            else:
                np.testing.assert_array_equal(arrays[key], baseline[key], err_msg=f"{v.name}: {key}")

    lines = render(",", ".")
    fields = lines[-1].split(",")
    truncated = lines[:-1] + [",".join(fields[: max(1, len(fields) - 2)])]
    path = write_lines(tmp_path / "truncated.csv", truncated)
    with pytest.raises(FormatError) as exc_info:
        read(path)
    assert_format_error(exc_info, path, len(lines), "expected")

    bad_line = first_data_line + 1
    fields = lines[bad_line - 1].split(",")
    fields[bad_field] = "1.2.3x"
    broken = lines[: bad_line - 1] + [",".join(fields)] + lines[bad_line:]
    path = write_lines(tmp_path / "non_numeric.csv", broken)
    with pytest.raises(FormatError) as exc_info:
        read(path)
    assert_format_error(exc_info, path, bad_line, "'1.2.3x'", "expected a number")
    return first_result


PULSE_S = 300e-6       # each phase of a biphasic pulse
PULSE_PERIOD_S = 1e-3  # in-burst pulse rate 1 kHz


def _pulse_train(t_s, onsets_s, vpp, *, n_pulses=5):
    """Electrode voltage: at each onset a burst of ``n_pulses`` biphasic pulses of +-vpp/2."""
    vpp = np.asarray(vpp)
    k = np.searchsorted(onsets_s, t_s, side="right") - 1
    since = t_s - onsets_s[np.maximum(k, 0)]
    in_burst = (k >= 0) & (since < n_pulses * PULSE_PERIOD_S)
    phase = np.mod(since, PULSE_PERIOD_S)
    sign = np.where(phase < PULSE_S, 1.0, np.where(phase < 2 * PULSE_S, -1.0, 0.0))
    return np.where(in_burst, sign * 0.5 * vpp[np.maximum(k, 0)], 0.0)


@pytest.fixture(scope="session")
def pulse_train():
    """``pulse_train(t_s, onsets_s, vpp, n_pulses=5)``: +-vpp/2 phases of 300 us, 1 ms apart."""
    return _pulse_train


@pytest.fixture
def check_reader(tmp_path):
    """``check_reader(read, render, extract, first_data_line=..., expected=...)``."""

    def run(read, render, extract, **kwargs):
        return _check_reader(read, tmp_path, render, extract, **kwargs)

    return run
