"""Shared pieces of the standing fuzz tests (issue 13): byte mutations, the oracle, a tiny session.

The fuzz tests run with a fixed seed (``derandomize=True``) and a fixed number of cases, so CI
sees the same inputs every run; ``FES_FUZZ_SCALE`` multiplies the case counts for a longer local
hunt (``FES_FUZZ_SCALE=20 pytest tests/fuzz``). The oracle: a reader either returns its result or
raises the project's own error naming the file and a line (or the manifest key); any other
exception fails the test, and so does a message without a place or with raw bytes in it.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from pipeline.errors import (
    MAX_MESSAGE_CHARS,
    FormatError,
    ManifestError,
    PipelineError,
    PipelineWarning,
)

SCALE = float(os.environ.get("FES_FUZZ_SCALE", "1"))


def fuzz_settings(cases: int) -> settings:
    """Fixed seed, fixed count, no deadline (a shared CI machine), no example database."""
    return settings(max_examples=max(1, int(cases * SCALE)), derandomize=True, database=None,
                    deadline=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much,
                                           HealthCheck.function_scoped_fixture])


#: Byte strings that broke or nearly broke readers: line ends, NUL, byte-order marks, separators,
#: number extremes, non-UTF-8 bytes, quotes.
TOKENS = (b"\r", b"\n", b"\r\n", b"\x00", b"\xff\xfe", b"\xfe\xff", b"\xef\xbb\xbf", b"#", b",",
          b";", b"\t", b".", b"-", b"e", b"E+400", b"nan", b"inf", b"-0", b"1e300", b"9" * 400,
          b"\xe2", "ângulo".encode("cp1252"), b'"', b" ", b"", b"\x81", b"\xc3", b"1e-400",
          b"0x1F", b"1_000", b"+", b"\xe2\x80\xa8", b"\x0c", b"\x1a")
OPS = ("insert", "replace", "delete", "truncate", "dup_line", "swap_lines", "drop_line")
mutation = st.tuples(st.sampled_from(OPS), st.integers(0, 1 << 30),
                     st.one_of(st.sampled_from(TOKENS), st.binary(min_size=1, max_size=6)),
                     st.integers(1, 12))
mutations = st.lists(mutation, min_size=1, max_size=3)


def mutate(data: bytes, ops) -> bytes:
    """Apply ``(op, position, payload, length)`` mutations in turn."""
    for op, pos, payload, length in ops:
        n = len(data)
        at = pos % (n + 1)
        if op == "insert":
            data = data[:at] + payload + data[at:]
        elif op == "replace":
            data = data[:at] + payload + data[at + length:]
        elif op == "delete":
            data = data[:at] + data[at + length:]
        elif op == "truncate":
            data = data[:at]
        else:
            lines = data.split(b"\n")
            i, j = pos % len(lines), (pos // 7) % len(lines)
            if op == "dup_line":
                lines.insert(i, lines[i])
            elif op == "swap_lines":
                lines[i], lines[j] = lines[j], lines[i]
            elif len(lines) > 1:
                del lines[i]
            data = b"\n".join(lines)
    return data


_PLACE = re.compile(r"line \d+|: [\w\[\].]+: |problems: |session folder name")


def assert_own_error(err: PipelineError, paths) -> None:
    """The error names one of ``paths`` and a line (a manifest: a key, or a line of the TOML)."""
    text = str(err)
    assert any(err.path == str(p) for p in paths), (err.path, text)
    assert text.isprintable(), text
    assert len(err.message) <= MAX_MESSAGE_CHARS + 60, text
    if isinstance(err, FormatError):
        assert err.line is not None and err.line >= 1, text
    elif isinstance(err, ManifestError):
        assert err.key is not None or _PLACE.search(err.message), text


def outcome(call, *paths):
    """``call()``'s result, or None after checking that it raised the project's own error."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PipelineWarning)
            return call()
    except PipelineError as err:
        assert_own_error(err, paths)
        return None


# ----------------------------------------------------------------------------- a tiny session
LOG_PERIOD_S = 0.05
ON_S, OFF_S, END_S = 1.0, 4.0, 6.0
MANIFEST = """\
schema = "fes-session/1"
volunteer = "F01"
date = 2020-03-02
side = "left"
joint = "knee"
condition = "fuzz"

[stimulator]
max_vpp = 242.0
burst_hz = 50
pulse_us = 300

[log_format]
sep = ","
decimal = "."

[[trials]]
id = "ol"
kind = "open_loop"
muscles = "q"
log = "ol_log.csv"
scope = { file = "ol_scope.csv", format = "rohde_schwarz", channels = { C1 = "quadriceps" } }

[[trials]]
id = "t01"
kind = "closed_loop"
muscles = "q"
target_deg = 20.0
controller = { type = "pi", kc = 2.0, tc = 3.0 }
log = "t01_log.csv"
start = 2020-03-02T09:30:00
"""


def write_tiny_session(folder: Path) -> Path:
    """A session small enough to check in a few milliseconds: two 6 s trials, one capture.

    The open-loop log steps 60 Vpp from 1 s to 4 s and the angle follows a first-order lag; the
    capture (Rohde & Schwarz peak detect, 2 ms) holds the 50 Hz bursts 0.3 s late on its clock.
    """
    from pipeline.simulate.writers import write_controller_log, write_rohde_schwarz_csv

    folder.mkdir(parents=True, exist_ok=True)
    t = np.round(np.arange(0.0, END_S + 1e-9, LOG_PERIOD_S), 3)
    on = (t >= ON_S) & (t < OFF_S)
    command = np.where(on, 60.0, 0.0)
    angle = 5.0 + 25.0 * np.clip(1 - np.exp(-(t - ON_S) / 0.8), 0, None) * (t >= ON_S)
    write_controller_log(folder / "ol_log.csv", t_s=t, angle=angle, command_vpp=command,
                         stim=on, sep=",", decimal=".")
    write_controller_log(folder / "t01_log.csv", t_s=t, angle=angle, command_vpp=command,
                         setpoint_deg=np.full(t.size, 20.0), stim=on, sep=",", decimal=".")
    ts = np.arange(-0.5, END_S, 2e-3)
    bursts = np.arange(ON_S, OFF_S, 0.02) - 0.3
    in_burst = np.min(np.abs(ts[:, None] - bursts[None, :]), axis=1) < 1.5e-3
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 0.02, ts.size)
    vmax = np.where(in_burst, 27.0, 0.05) + noise
    vmin = np.where(in_burst, -27.0, -0.05) + noise
    write_rohde_schwarz_csv(folder / "ol_scope.csv", t_s=ts, channels={"C1": (vmin, vmax)},
                            max_first=rng.random(ts.size) < 0.5)
    (folder / "session.toml").write_text(MANIFEST, encoding="utf-8")
    return folder


@pytest.fixture(scope="session")
def tiny_session(tmp_path_factory) -> Path:
    """The tiny session's folder (``.../F01/2020-03-02_left``), written once."""
    return write_tiny_session(tmp_path_factory.mktemp("fuzz") / "F01" / "2020-03-02_left")


#: TOML values to put where a manifest value was: number extremes, dates out of range or where
#: strings belong, unusable names and paths, wrong types.
TOML_VALUES = ("nan", "inf", "-inf", "1e300", "1" + "0" * 400, "-0", "0", "true", "2019-05-03",
               "1019-05-03", "9999-12-31T23:59:59", "09:00:00", "1969-12-31T23:59:59Z",
               "2300-01-01T00:00:00-05:00", '""', '"\\u0000"', '"' + "a" * 300 + '"', '"../x"',
               '"/etc/passwd"', '"ol_log.csv"', '"t01_log.csv"', "[]", '[1, "a"]', "{}",
               '{ type = "lqr" }', '"V01/x"', '"' + "é" * 40 + '"', '"<script>"', '"q+i"',
               '"rohde_schwarz"', "'C:\\x'", '"auto"', '"utf-16"', '"klingon"', '"counts"',
               '"hamstrings"', "-1", "1e-320", "[[1]]")
value_text = st.one_of(st.sampled_from(TOML_VALUES),
                       st.text(max_size=12).map(json.dumps),
                       st.floats(allow_nan=False).map(repr), st.integers().map(str))


@st.composite
def manifests(draw) -> bytes:
    """The tiny session's manifest with values replaced, lines dropped or added, bytes mutated."""
    lines = MANIFEST.encode().split(b"\n")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        line = lines[i]
        action = draw(st.sampled_from(["value", "value", "value", "drop", "add", "bytes"]))
        if action == "value" and b" = " in line:
            key = line.split(b" = ")[0]
            lines[i] = key + b" = " + draw(value_text).encode("utf-8", "surrogatepass")
        elif action == "drop":
            del lines[i]
        elif action == "add":
            key = draw(st.sampled_from([b"encoding", b"angle_unit", b"colour", b"start", b"scope",
                                        b"zero_count", b"channels"]))
            lines.insert(i, key + b" = " + draw(value_text).encode("utf-8", "surrogatepass"))
        else:
            lines[i] = mutate(line, draw(mutations))
    return b"\n".join(lines)
