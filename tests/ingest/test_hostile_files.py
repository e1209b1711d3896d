"""Issue 13's minimal bad files: each is one FormatError naming the file and line, never a
Python exception, and a message never carries raw file bytes (findings 3, 4 and 5)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import MAX_MESSAGE_CHARS, FormatError
from pipeline.ingest._delimited import MAX_LINE_BYTES
from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv, rohde_schwarz_sample
from pipeline.ingest.tektronix import read_tektronix_csv, tektronix_legacy_sample

from .conftest import assert_format_error

EXPLICIT = {"sep": ",", "decimal": ".", "angle_unit": "deg",
            "columns": {"time": "tempo_s", "angle": "goniometro_adc", "command": "quadriceps_V"}}
LOG = "t_s,angle_deg,command_vpp,stim\n0.0,1.0,0.0,0\n0.1,1.5,20.0,1\n0.2,2.0,25.0,1\n"


def _write(tmp_path, data: bytes | str, name="f.csv"):
    path = tmp_path / name
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    return path


def _fails(read, path, line, *needles):
    with pytest.raises(FormatError) as exc_info:
        read(path)
    assert_format_error(exc_info, path, line, *needles)
    return exc_info.value


# ----------------------------------------------------------------------------- finding 3
@pytest.mark.parametrize("read", [read_tektronix_csv, read_rohde_schwarz_csv, read_controller_log],
                         ids=["tektronix", "rohde_schwarz", "log"])
def test_comment_only_file(tmp_path, read):
    _fails(read, _write(tmp_path, "# exported\n# nothing else\n"), 2, "only comments")


def test_tektronix_fuzz_minimal_stray_cr(tmp_path):
    _fails(read_tektronix_csv, _write(tmp_path, "Record Length;;;0;0;\n;;;0;0;\r;;;0;0;"), 2,
           "carriage return")


def test_log_fuzz_minimal_stray_cr(tmp_path):
    path = _write(tmp_path, "tempo_s,goniometro_adc,quadriceps_V,,,\n0,0,0,,,\r3,5,0,,,")
    _fails(lambda p: read_controller_log(p, EXPLICIT), path, 2, "carriage return")


def test_rohde_schwarz_stray_cr_is_not_an_extra_row(tmp_path):
    lines = list(rohde_schwarz_sample().lines)
    lines[5] = lines[5].replace(",", ",\r", 1)
    _fails(read_rohde_schwarz_csv, _write(tmp_path, "\n".join(lines) + "\n"), 6, "carriage return")


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("Sample Interval", "4e+300", "outside +-1e+12"),
    ("Sample Interval", "4e+4", "puts the capture at -400000 to 1.16e+06 s"),
    ("Trigger Point", "1e400", "outside +-1e+12"),
    ("Record Length", "1e400", "outside +-1e+12"),
], ids=["interval-4e300", "interval-11-hours", "trigger-1e400", "record-length-1e400"])
def test_tektronix_header_extremes(tmp_path, key, value, needle):
    lines = list(tektronix_legacy_sample().lines)
    row = next(i for i, ln in enumerate(lines) if ln.startswith(key))
    cells = lines[row].split(",")
    cells[1] = value
    lines[row] = ",".join(cells)
    _fails(read_tektronix_csv, _write(tmp_path, "\n".join(lines) + "\n"), row + 1, key, needle)


def test_one_absurd_cell_is_named_at_its_line(tmp_path):
    """Finding 3: angle 1e300 at one row failed the session later with a p_value error."""
    path = _write(tmp_path, LOG.replace("0.1,1.5,", "0.1,1e300,"))
    _fails(read_controller_log, path, 3, "'angle_deg'", "1e+300 deg is outside +-360 deg")
    path = _write(tmp_path, LOG.replace("0.2,2.0,25.0", "0.2,2.0,1e30"))
    _fails(read_controller_log, path, 4, "'command_vpp'", "outside +-10000 Vpp")
    path = _write(tmp_path, LOG.replace("0.2,", "1e12,"))
    _fails(read_controller_log, path, 4, "'t_s'", "outside +-86400 s")


def test_absurd_angle_from_counts_is_named_at_its_line(tmp_path):
    path = _write(tmp_path, LOG.replace("0.1,1.5,", "0.1,1e12,"))
    _fails(lambda p: read_controller_log(p, {"angle_unit": "counts"},
                                         {"deg_per_count": 0.26, "zero_count": 512}),
           path, 3, "'angle_deg'", "outside +-1e+09 counts")


def test_absurd_scope_sample(tmp_path):
    lines = list(rohde_schwarz_sample().lines)
    cells = lines[7].split(",")
    cells[1] = "1.0E+300"
    lines[7] = ",".join(cells)
    _fails(read_rohde_schwarz_csv, _write(tmp_path, "\n".join(lines) + "\n"), 8, "'C1'",
           "outside +-10000 V")


# ----------------------------------------------------------------------------- finding 4
HEADER_PT = "tempo_s;ângulo_graus;tensão_V"
PT = {"columns": {"time": "tempo_s", "angle": "ângulo_graus", "command": "tensão_V"}}
ROWS_PT = "0,0;1,0;0,0\n0,1;1,5;20,0\n0,2;2,0;25,0\n"


def test_windows_1252_is_read_and_reported(tmp_path):
    path = _write(tmp_path, (HEADER_PT + "\n" + ROWS_PT).encode("cp1252"))
    log = read_controller_log(path, PT)
    np.testing.assert_array_equal(log.angle_deg, [1.0, 1.5, 2.0])
    assert log.warnings == ()
    assert len(log.notes) == 1 and "read as cp1252 (Windows-1252)" in log.notes[0]
    assert log.notes[0].startswith(f"{path}:1: not UTF-8 (byte 0xe2)")


@pytest.mark.parametrize("codec", ["utf-16", "utf-16-be", "utf-8-sig", "utf-32"])
def test_unicode_with_a_byte_order_mark(tmp_path, codec):
    text = HEADER_PT + "\r\n" + ROWS_PT.replace("\n", "\r\n")
    data = text.encode(codec)
    if codec == "utf-16-be":
        data = b"\xfe\xff" + data
    log = read_controller_log(_write(tmp_path, data), PT)
    np.testing.assert_array_equal(log.command_vpp, [0.0, 20.0, 25.0])
    assert log.notes == ()


def test_explicit_encoding(tmp_path):
    path = _write(tmp_path, (HEADER_PT + "\n" + ROWS_PT).encode("latin-1"))
    log = read_controller_log(path, {**PT, "encoding": "latin-1"})
    assert log.notes == () and log.n_rows == 3
    bad = _write(tmp_path, ("tempo_s;angle_deg;command_vpp\n0;1;0\n0,1;ç;0\n").encode("cp1252"),
                 "bad.csv")
    _fails(lambda p: read_controller_log(p, {"encoding": "utf-8"}), bad, 3, "byte 0xe7 is not UTF-8")
    with pytest.raises(ValueError, match="encoding must be 'auto' or a Python codec name"):
        read_controller_log(bad, {"encoding": "klingon"})


def test_utf16_without_byte_order_mark_is_named(tmp_path):
    path = _write(tmp_path, LOG.encode("utf-16-le"))
    err = _fails(read_controller_log, path, 1, "binary data", "UTF-16 without a byte-order mark")
    assert "\x00" not in str(err)


# ----------------------------------------------------------------------------- finding 5
def test_cr_only_line_ends_read_like_lf(tmp_path):
    lf = read_controller_log(_write(tmp_path, LOG, "lf.csv"))
    cr = read_controller_log(_write(tmp_path, LOG.replace("\n", "\r"), "cr.csv"))
    np.testing.assert_array_equal(cr.angle_deg, lf.angle_deg)
    np.testing.assert_array_equal(cr.line, lf.line)
    sample = rohde_schwarz_sample()
    cap = read_rohde_schwarz_csv(_write(tmp_path, "\r".join(sample.lines) + "\r", "rs.csv"))
    assert cap.channels["C1"].samples.tolist() == list(sample.samples["C1"])


def test_50_mb_single_line_fails_at_line_1(tmp_path):
    path = _write(tmp_path, b"1," * (25 << 20))
    err = _fails(read_controller_log, path, 1, f"at most {MAX_LINE_BYTES} bytes a line")
    assert len(str(err)) < 400


def test_long_line_after_the_first(tmp_path):
    path = _write(tmp_path, LOG + "0.3," + "9" * (2 * MAX_LINE_BYTES) + ",1,1\n")
    _fails(read_controller_log, path, 5, "bytes or more")


@pytest.mark.parametrize("read", [read_tektronix_csv, read_rohde_schwarz_csv, read_controller_log],
                         ids=["tektronix", "rohde_schwarz", "log"])
@pytest.mark.parametrize("seed", range(4))
def test_binary_garbage_gives_a_short_printable_message(tmp_path, read, seed):
    data = np.random.default_rng(seed).integers(0, 256, 8192, dtype=np.uint8).tobytes()
    if seed % 2:
        data = data.replace(b"\x00", b"\x01")  # no NUL: the garbage reaches the parsers
    with pytest.raises(FormatError) as exc_info:
        read(_write(tmp_path, data))
    err = exc_info.value
    assert err.path == str(tmp_path / "f.csv")
    assert len(str(err)) <= MAX_MESSAGE_CHARS + len(err.path) + 80
    assert str(err).isprintable(), str(err)


def test_message_bound_is_idempotent():
    err = FormatError("f.csv", 3, "x" * 10_000)
    assert len(err.message) < MAX_MESSAGE_CHARS + 60
    import pickle
    assert pickle.loads(pickle.dumps(err)).message == err.message
