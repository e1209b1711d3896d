"""One conformance test over every registered scope reader (as scikit-learn's estimator checks),
and a fake scope format added the way a new one is added: a reader, a registry entry (and its
docs section), then seen validated by the manifest and ingested into the MCAP."""

from __future__ import annotations

import dataclasses
import math
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import FormatError, ManifestError
from pipeline.ingest import check_session, ingest_session
from pipeline.ingest._delimited import (
    TextFile,
    header_fields,
    padded_names,
    read_block,
    scope_channel,
)
from pipeline.ingest.model import ScopeCapture, ScopeSample
from pipeline.ingest.scope import SCOPE_FORMATS, ScopeFormat, read_scope, register_scope_format
from pipeline.session import read_manifest, session_schema
from pipeline.store import read_session

REPO = Path(__file__).resolve().parents[2]
DIALECTS = ((",", "."), (";", ","), ("\t", "."), ("\t", ","))
#: name -> how the text of the lines is turned into bytes.
ENCODINGS = {
    "lf": lambda lines: ("\n".join(lines) + "\n").encode(),
    "crlf": lambda lines: ("\r\n".join(lines) + "\r\n").encode(),
    "cr-only": lambda lines: ("\r".join(lines) + "\r").encode(),
    "utf-8-bom": lambda lines: b"\xef\xbb\xbf" + ("\n".join(lines) + "\n").encode(),
    "utf-16-bom": lambda lines: ("\r\n".join(lines) + "\r\n").encode("utf-16"),
    "no-final-newline": lambda lines: "\n".join(lines).encode(),
}


# ----------------------------------------------------------------------------- a fake format
def read_fake_csv(path) -> ScopeCapture:
    """``FAKESCOPE,<normal|peak>`` then ``t,C1,C2...`` then rows: a new format in 20 lines."""
    src = TextFile.open(path)
    first, header = src.header_lines(2) + [None] * (2 - len(src.header_lines(2)))
    magic = src.line(first).replace(";", ",").replace("\t", ",").split(",")
    if magic[0] != "FAKESCOPE" or header is None:
        raise FormatError(src.path, first + 1, "expected 'FAKESCOPE,<normal|peak>' then a header")
    dialect, named, n_fields = header_fields(src, header)
    block = read_block(src, header + 1, padded_names(named, n_fields), dialect, numeric=named,
                       expect=dialect.sep.join(named))
    if block.n_rows < 4:
        raise FormatError(src.path, header + 2, "expected at least four data rows")
    peak = magic[1:2] == ["peak"]
    t = block.columns[named[0]][:: 2 if peak else 1]
    channels = {c: scope_channel(c, "V", block.columns[c], peak) for c in named[1:]}
    return ScopeCapture(path=src.path, format="fake_scope", t0_s=float(t[0]),
                        dt_s=(float(t[-1]) - float(t[0])) / (t.size - 1), n_times=int(t.size),
                        peak_detect=peak, channels=channels, notes=src.notes)


def fake_sample(sep: str = ",", decimal: str = ".") -> ScopeSample:
    values = [0.25 * ((i * 3) % 7 - 3) for i in range(12)]
    lines = [sep.join(["FAKESCOPE", "normal"]), sep.join(["t", "C1"])] + [
        sep.join(f"{x!r}".replace(".", decimal) for x in (i * 0.5, v)) for i, v in enumerate(values)]
    return ScopeSample(tuple(lines), {"C1": tuple(values)}, "V", 0.0, 0.5, 3, 1, sep)


FAKE = ScopeFormat("fake_scope", read_fake_csv, "a test double", (fake_sample,))


@pytest.fixture
def fake_format():
    register_scope_format(FAKE)
    yield FAKE
    del SCOPE_FORMATS[FAKE.name]


# ----------------------------------------------------------------------------- the checks
def _cases():
    return [pytest.param(fmt, render, id=f"{fmt.name}-{render.__name__}")
            for fmt in [*SCOPE_FORMATS.values(), FAKE] for render in fmt.samples]


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _error(read, path: Path) -> FormatError:
    with pytest.raises(FormatError) as exc_info:
        read(path)
    err = exc_info.value
    assert err.path == str(path) and str(err).startswith(f"{path}:"), str(err)
    assert pickle.loads(pickle.dumps(err)).args == err.args
    return err


def check_parses_its_sample(fmt: ScopeFormat, render, tmp_path: Path) -> None:
    """Every dialect, encoding and line end of the sample gives the values written, exactly."""
    for sep, decimal in DIALECTS:
        sample = render(sep, decimal)
        for name, encode in ENCODINGS.items():
            path = _write(tmp_path, f"{fmt.name}-{name}.csv", encode(list(sample.lines)))
            cap = fmt.read(path)
            where = f"{fmt.name} {sep!r}/{decimal!r} {name}"
            assert isinstance(cap, ScopeCapture) and cap.path == path, where
            assert list(cap.channels) == list(sample.samples), where
            assert math.isclose(cap.dt_s, sample.dt_s, rel_tol=1e-12) and cap.dt_s > 0, where
            assert math.isclose(cap.t0_s, sample.t0_s, rel_tol=1e-12, abs_tol=1e-15), where
            assert cap.time_s().shape == (cap.n_times,), where
            for channel, values in sample.samples.items():
                ch = cap.channels[channel]
                assert ch.name == channel and ch.unit == sample.unit, where
                np.testing.assert_array_equal(ch.samples, values, err_msg=where)
                assert ch.samples.size == cap.n_times * (2 if cap.peak_detect else 1), where
                assert ch.vmin.shape == ch.vmax.shape == (cap.n_times,), where
                assert np.all(ch.vmin <= ch.vmax), where
            assert cap.warnings == () and cap.notes == (), where
            assert read_scope(path, fmt.name).channels.keys() == cap.channels.keys()


def check_rejects_bad_files(fmt: ScopeFormat, render, tmp_path: Path) -> None:
    """Truncated, non-numeric, comment-only, header-only, stray CR and binary files: one
    FormatError naming the file and a line (and a short, printable message)."""
    sample = render(",", ".")
    lines = list(sample.lines)
    last = lines[-1].split(",")
    cut = lines[:-1] + [",".join(last[: max(1, len(last) - 2)])]
    err = _error(fmt.read, _write(tmp_path, "truncated.csv", "\n".join(cut).encode() + b"\n"))
    assert err.line == len(lines) and "expected" in err.message, str(err)

    bad_line = sample.first_data_line + 1
    cells = lines[bad_line - 1].split(",")
    cells[sample.numeric_field] = "1.2.3x"
    broken = lines[: bad_line - 1] + [",".join(cells)] + lines[bad_line:]
    err = _error(fmt.read, _write(tmp_path, "non_numeric.csv", "\n".join(broken).encode()))
    assert err.line == bad_line and "'1.2.3x'" in err.message, str(err)

    cells[sample.numeric_field] = "nan"
    broken = lines[: bad_line - 1] + [",".join(cells)] + lines[bad_line:]
    err = _error(fmt.read, _write(tmp_path, "nan.csv", "\n".join(broken).encode()))
    assert err.line == bad_line, str(err)

    err = _error(fmt.read, _write(tmp_path, "comments.csv", b"# a\n# b\n\n"))
    assert "only comments" in err.message
    err = _error(fmt.read, _write(tmp_path, "empty.csv", b" \n"))
    assert err.line == 1 and "empty file" in err.message
    head = lines[: sample.first_data_line - 1]
    _error(fmt.read, _write(tmp_path, "header_only.csv", "\n".join(head).encode() + b"\n"))
    stray = lines[:bad_line - 1] + [lines[bad_line - 1].replace(",", ",\r", 1)] + lines[bad_line:]
    err = _error(fmt.read, _write(tmp_path, "stray_cr.csv", "\n".join(stray).encode()))
    assert err.line == bad_line and "carriage return" in err.message
    garbage = np.random.default_rng(0).integers(1, 256, 4096, dtype=np.uint8).tobytes()
    err = _error(fmt.read, _write(tmp_path, "garbage.csv", garbage))
    assert str(err).isprintable() and len(err.message) < 700


@pytest.mark.parametrize(("fmt", "render"), _cases())
def test_every_registered_reader_conforms(fmt, render, tmp_path, request):
    if fmt is FAKE:
        request.getfixturevalue("fake_format")
    check_parses_its_sample(fmt, render, tmp_path)
    check_rejects_bad_files(fmt, render, tmp_path)


def test_registry_drives_the_schema_and_the_manifest_model():
    schema = session_schema()
    scope = schema["$defs"]["trial"]["properties"]["scope"]["properties"]
    assert scope["format"]["enum"] == list(SCOPE_FORMATS) == ["tektronix", "rohde_schwarz"]
    with pytest.raises(ValueError, match="already registered"):
        register_scope_format(SCOPE_FORMATS["tektronix"])


def test_format_names_live_in_the_registry_and_their_readers_only():
    """Adding a format touches its reader, its registry entry and docs/formats.md: no other file
    of the package or the schemas names a format (the simulator, which writes these files, is a
    producer of data, not part of reading it)."""
    for name, fmt in SCOPE_FORMATS.items():
        reader = fmt.read.__module__.replace(".", "/") + ".py"
        pattern = re.compile(rf"[\"']{name}[\"']")
        found = sorted(p.relative_to(REPO).as_posix()
                       for p in [*REPO.glob("pipeline/**/*.py"), *REPO.glob("schemas/*.json")]
                       if "simulate" not in p.parts and pattern.search(p.read_text(encoding="utf-8")))
        assert set(found) <= {"pipeline/ingest/scope.py", reader}, (name, found)
        assert f"`{name}`" in (REPO / "docs" / "formats.md").read_text(encoding="utf-8")


# ----------------------------------------------------------------------------- the fake, end to end
def _as_fake(capture: ScopeCapture, path: Path) -> None:
    names = list(capture.channels)
    per = 2 if capture.peak_detect else 1
    t = np.repeat(capture.time_s(), per)
    rows = [",".join(["FAKESCOPE", "peak" if capture.peak_detect else "normal"]),
            ",".join(["t", *names])]
    columns = [capture.channels[n].samples for n in names]
    rows += [",".join(repr(float(x)) for x in (t[i], *(c[i] for c in columns)))
             for i in range(t.size)]
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.usefixtures("fake_format")
def test_a_fake_format_is_validated_and_ingested(example_dir, tmp_path):
    folder = shutil.copytree(example_dir / "V01" / "2019-05-03_right", tmp_path / "V01" / "s1")
    original = read_manifest(folder)
    t01 = original.trial("t01")
    _as_fake(read_scope(t01.scope.file, t01.scope.format), folder / "t01_fake.csv")
    toml = folder / "session.toml"
    text = toml.read_text(encoding="utf-8")
    toml.write_text(text.replace('file = "t01_scope.csv", format = "rohde_schwarz"',
                                 'file = "t01_fake.csv", format = "fake_scope"'), encoding="utf-8")

    manifest = read_manifest(folder)
    assert manifest.trial("t01").scope.format == "fake_scope"
    checked = check_session(manifest)
    before = check_session(original)
    fake_t01 = next(t for t in checked.trials if t.id == "t01")
    real_t01 = next(t for t in before.trials if t.id == "t01")
    assert fake_t01.n_bursts == real_t01.n_bursts and fake_t01.n_bursts["C1"] > 0
    assert fake_t01.alignment_offset_s == pytest.approx(real_t01.alignment_offset_s, abs=1e-9)

    ingest_session(manifest, tmp_path / "out.mcap")
    session = read_session(tmp_path / "out.mcap")
    trial = session.trials["t01"]
    assert trial.params["scope_format"] == "fake_scope"
    assert trial.params["capture_format"] == "fake_scope"
    assert set(trial.scope) == {"C1", "C2"} and not trial.envelope.empty

    toml.write_text(text.replace('format = "rohde_schwarz"', 'format = "fake_scop"'),
                    encoding="utf-8")
    with pytest.raises(ManifestError) as exc_info:
        read_manifest(folder)
    assert "'fake_scop' is not allowed; allowed values: 'tektronix', 'rohde_schwarz', " \
           "'fake_scope'" in str(exc_info.value)


def test_sample_is_a_frozen_value():
    sample = fake_sample()
    with pytest.raises(dataclasses.FrozenInstanceError):
        sample.dt_s = 1.0
