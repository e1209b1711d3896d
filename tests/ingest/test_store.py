"""End to end on generated files: session folder -> ingest_session -> MCAP -> read_session.

The folder holds a pt-BR controller log (``;`` and decimal comma, BOM, CRLF, a ``#`` comment,
custom column names), a Tektronix legacy peak-detect CSV and a Rohde & Schwarz peak-detect CSV
with a silent hamstrings channel; the capture clocks are offset from the logs by known amounts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

from pipeline import read_session
from pipeline.errors import FormatError, ManifestError, PipelineWarning
from pipeline.ingest import check_session, ingest_session
from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.envelope import burst_envelope
from pipeline.ingest.scope import read_scope
from pipeline.session import read_manifest

OL_OFFSET_S = 0.9    # trial time of the Tektronix trigger
T01_OFFSET_S = 0.35  # trial time of the Rohde & Schwarz trigger

MANIFEST = """\
schema = "fes-session/1"
volunteer = "V03"
date = 2019-05-03
side = "right"
joint = "knee"
condition = "tetraplegic"

[log_format]
sep = ";"
decimal = ","
columns = { time = "tempo_s", angle = "angulo_graus", command = "tensao_vpp", setpoint = "alvo_graus", stim = "estim" }

[[trials]]
id = "ol"
kind = "open_loop"
muscles = "q"
log = "ol_log.csv"
scope = { file = "ol_CH1.CSV", format = "tektronix", channels = { CH1 = "quadriceps" } }

[[trials]]
id = "t01"
kind = "closed_loop"
muscles = "q"
target_deg = 30.0
controller = { type = "pi", kc = 2.11, tc = 3.2 }
start = 2019-05-03T10:15:00
log = "t01_log.csv"
scope = { file = "capturas/t01.csv", format = "rohde_schwarz", channels = { C1 = "quadriceps", C2 = "hamstrings" } }
"""


def command_at(t_log, command, t):
    row = np.searchsorted(t_log, t, side="right") - 1
    return np.where(row >= 0, command[np.maximum(row, 0)], 0.0)


def write_log(path, t, angle, command, setpoint):
    lines = ["\ufeff# exportado do controlador; decimal com virgula",
             "tempo_s;angulo_graus;tensao_vpp;alvo_graus;estim;"]
    for row in zip(t, angle, command, setpoint, (command > 0).astype(int), strict=True):
        lines.append(";".join([f"{row[0]:.2f}", f"{row[1]:.3f}", f"{row[2]:.1f}",
                               f"{row[3]:.1f}", str(row[4])]).replace(".", ",") + ";")
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode("utf-8"))


def write_tektronix_env(path, rng, t_log, command, pulse_train):
    """Legacy TDS/TBS peak-detect (Pt Fmt ENV): 2500 rows alternating min and max, 4 ms apart."""
    interval, trigger, n = 4e-3, 250, 2500
    fine = (np.arange(n // 2 * 800) / 100_000.0) + (-trigger * interval)  # 10 us under each pair
    onsets = np.arange(0.0, 10.0, 0.02) + 0.003
    amp = 0.92 * command_at(t_log, command, onsets)
    wave = pulse_train(fine, onsets - OL_OFFSET_S, amp) + rng.normal(0, 0.05, fine.size)
    blocks = wave.reshape(-1, 800)
    pairs = np.c_[blocks.min(axis=1), blocks.max(axis=1)].ravel()
    keys = [("Record Length", f"{n:.6e}"), ("Sample Interval", f"{interval:.6e}"),
            ("Trigger Point", f"{trigger:.12e}"), ("", ""), ("", ""), ("", ""),
            ("Source", "CH1"), ("Vertical Units", "V"), ("Vertical Scale", "5.000000e+01"),
            ("Vertical Offset", "0.000000e+00"), ("Horizontal Units", "s"),
            ("Horizontal Scale", "1.000000e+00"), ("Pt Fmt", "ENV"), ("Yzero", "0.000000e+00"),
            ("Probe Atten", "1.000000e+01"), ("Model Number", "TBS1062"),
            ("Serial Number", "C012345"), ("Firmware Version", "FV:v4.00")]
    rows = []
    for i in range(n):
        key, value = keys[i] if i < len(keys) else ("", "")
        rows.append(f"{key},{value},,{(i - trigger) * interval:16.12f},{pairs[i]:9.2f},")
    path.write_bytes(("\r\n".join(rows) + "\r\n").encode())


def write_rohde_schwarz_peak(path, rng, t_log, command, pulse_train):
    """RTB peak-detect: two rows per 2 ms timestamp (min/max in either order), C2 silent."""
    n_times, dt, t0 = 10_000, 2e-3, -0.2
    fine = t0 + np.arange(n_times * 200) / 100_000.0
    onsets = np.arange(0.0, 20.0, 0.02) + 0.012
    amp = 1.05 * command_at(t_log, command, onsets)
    wave = (pulse_train(fine, onsets - T01_OFFSET_S, amp) + rng.normal(0, 0.05, fine.size)).reshape(-1, 200)
    lo, hi = wave.min(axis=1), wave.max(axis=1)
    swap = rng.random(n_times) < 0.5
    c1 = np.where(swap[:, None], np.c_[hi, lo], np.c_[lo, hi]).ravel()
    c2 = rng.normal(0, 0.05, 2 * n_times)
    t = np.repeat(t0 + dt * np.arange(n_times), 2)
    rows = ["in s,C1 in V,C2 in V"] + [f"{a:.5E},{b:.5E},{c:.5E}" for a, b, c in zip(t, c1, c2, strict=True)]
    path.write_text("\n".join(rows) + "\n")


def copy_session(src, dst):
    """Copy a session folder; returns ``dst``."""
    for p in src.rglob("*"):
        if p.is_file():
            target = dst / p.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(p.read_bytes())
    return dst


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory, pulse_train):
    rng = np.random.default_rng(7)
    folder = tmp_path_factory.mktemp("cohort") / "V03" / "2019-05-03_right"
    (folder / "capturas").mkdir(parents=True)
    (folder / "session.toml").write_text(MANIFEST)

    t = np.round(np.arange(100) * 0.1, 2)
    cmd = np.where((t >= 1.0) & (t < 6.0), 160.0, 0.0)
    write_log(folder / "ol_log.csv", t, 5.0 + 0.2 * np.cumsum(cmd > 0), cmd, np.zeros(t.size))
    write_tektronix_env(folder / "ol_CH1.CSV", rng, t, cmd, pulse_train)

    t2 = np.round(np.arange(400) * 0.05, 2)
    cmd2 = np.where((t2 >= 0.5) & (t2 < 18.0), np.minimum(10.0 * t2 + 20 * np.sin(t2), 220.0), 0.0)
    cmd2 = np.round(cmd2, 1)
    write_log(folder / "t01_log.csv", t2, 30 * (1 - np.exp(-np.maximum(t2 - 1, 0))), cmd2,
              np.where(t2 >= 0.5, 30.0, 0.0))
    write_rohde_schwarz_peak(folder / "capturas" / "t01.csv", rng, t2, cmd2, pulse_train)
    return folder


@pytest.fixture(scope="module")
def ingested(session_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "mcap" / "V03" / "2019-05-03_right.mcap"
    manifest = read_manifest(session_dir)
    report = ingest_session(manifest, out)
    return manifest, report, read_session(out)


def test_round_trip_equals_what_was_parsed(ingested):
    manifest, report, session = ingested
    assert list(session.trials) == ["ol", "t01"]
    assert session.volunteer == "V03" and session.name == "2019-05-03_right"
    assert session.metadata["condition"] == "tetraplegic"
    for tm in manifest.trials:
        trial = session.trials[tm.id]
        log = read_controller_log(tm.log, manifest.log_format, manifest.goniometer)
        np.testing.assert_array_equal(trial.angle["t_s"], log.t_s)
        np.testing.assert_array_equal(trial.angle["angle_deg"], log.angle_deg)
        assert trial.angle["raw"].isna().all()  # angles in degrees: no ADC count
        np.testing.assert_array_equal(trial.command["agonist_vpp"], log.command_vpp)
        np.testing.assert_array_equal(trial.command["on"], log.stim)
        assert trial.command["on"].dtype == bool
        np.testing.assert_array_equal(trial.command["antagonist_vpp"], 0.0 * log.command_vpp)
        np.testing.assert_array_equal(trial.setpoint["target_deg"], log.setpoint_deg)

        cap = read_scope(tm.scope.file, tm.scope.format)
        offset = trial.params["alignment_offset_s"]
        for name, channel in cap.channels.items():
            trace = trial.scope[name]
            np.testing.assert_array_equal(trace.samples, channel.samples)
            assert trace.peak_detect and trace.dt_s == cap.dt_s and trace.unit == "V"
            assert trace.t0_s == pytest.approx(cap.t0_s + offset, abs=1e-12)
            # one sample interval after the last (min, max) timestamp
            assert trace.end_s == pytest.approx(cap.time_s()[-1] + cap.dt_s + offset, abs=1e-9)
        assert trial.capture_end_s == max(tr.end_s for tr in trial.scope.values())
        env = burst_envelope(cap.time_s(), cap.channels[next(iter(cap.channels))].vmin,
                             cap.channels[next(iter(cap.channels))].vmax)
        quad = trial.envelope[trial.envelope["muscle"] == "quadriceps"]
        np.testing.assert_array_equal(quad["vpp"], env.vpp)
        np.testing.assert_allclose(quad["t_s"], env.t_s + offset, atol=1e-12)
        assert set(trial.envelope["muscle"]) == {"quadriceps"}  # the hamstrings are silent
    assert report.trials[1].n_bursts == {"C1": 875, "C2": 0}


def test_alignment_recovers_the_known_offsets(ingested):
    _, report, session = ingested
    for tid, truth in (("ol", OL_OFFSET_S), ("t01", T01_OFFSET_S)):
        params = session.trials[tid].params
        assert params["alignment_method"] == "onset+xcorr"
        # Within a log period; the peak-detect bins (8 ms, 2 ms) limit the onset timing.
        assert params["alignment_offset_s"] == pytest.approx(truth, abs=0.05)
        assert params["alignment_residual_s"] < 0.05
        assert params["alignment_residual"] == params["alignment_residual_s"]
    assert report.trials[0].alignment_offset_s == session.trials["ol"].params["alignment_offset_s"]


def test_trial_times_and_params(ingested):
    _, _, session = ingested
    ol, t01 = session.trials["ol"], session.trials["t01"]
    day = pd.Timestamp("2019-05-03T09:00:00").value
    assert ol.params["start_ns"] == day  # no start given: 09:00 of the session date
    assert t01.params["start_ns"] == pd.Timestamp("2019-05-03T10:15:00").value
    assert t01.params["end_ns"] == t01.params["start_ns"] + 19_950_000_000
    assert t01.kind == "closed_loop" and t01.target_deg == 30.0
    assert t01.controller == {"type": "pi", "kc": 2.11, "tc": 3.2}
    assert ol.target_deg is None and ol.controller == {}
    assert t01.params["files"] == {"log": "t01_log.csv", "scope": "capturas/t01.csv"}
    assert ol.log_period_s == pytest.approx(0.1)
    names = [e["name"] for e in t01.events]
    assert names[0] == "trial_start" and "stim_on" in names and "stim_off" in names
    assert any(e["name"] == "envelope" and "C2" in e["message"] for e in t01.events)


def test_attachments_equal_the_raw_files(ingested, session_dir):
    _, report, session = ingested
    expected = {"session.toml", "ol_log.csv", "ol_CH1.CSV", "t01_log.csv", "capturas/t01.csv"}
    assert set(session.attachments) == expected
    with open(report.out_path, "rb") as fh:
        for att in make_reader(fh).iter_attachments():
            assert att.data == (session_dir / att.name).read_bytes()


def test_read_one_trial_by_time_window(ingested):
    _, report, session = ingested
    only = read_session(report.out_path, trials=["t01"])
    assert list(only.trials) == ["t01"]
    full = session.trials["t01"]
    pd.testing.assert_frame_equal(only.trials["t01"].angle, full.angle)
    pd.testing.assert_frame_equal(only.trials["t01"].envelope, full.envelope)
    np.testing.assert_array_equal(only.trials["t01"].scope["C1"].samples, full.scope["C1"].samples)
    with pytest.raises(FormatError, match="no trial 'nope'"):
        read_session(report.out_path, trials=["nope"])


def test_check_session_writes_nothing(session_dir, ingested):
    _, report, _ = ingested
    before = sorted(p.relative_to(session_dir) for p in session_dir.rglob("*"))
    checked = check_session(read_manifest(session_dir))
    assert checked.out_path is None and checked.messages == {}
    assert checked.trials == report.trials
    assert checked.warnings == report.warnings
    assert sorted(p.relative_to(session_dir) for p in session_dir.rglob("*")) == before
    assert report.messages["/joint/angle"] == 500


def test_bad_input_propagates_and_leaves_no_file(session_dir, tmp_path):
    broken = copy_session(session_dir, tmp_path / "V03" / "broken")
    log = broken / "t01_log.csv"
    lines = log.read_bytes().split(b"\r\n")
    lines[10] = lines[10].replace(b";", b";abc", 1)  # a non-numeric cell on line 11
    log.write_bytes(b"\r\n".join(lines))
    out = tmp_path / "out" / "broken.mcap"
    with pytest.raises(FormatError) as err:
        ingest_session(read_manifest(broken), out)
    assert err.value.line == 11 and err.value.path.endswith("t01_log.csv")
    assert not out.parent.exists() or list(out.parent.iterdir()) == []


def test_channel_missing_from_the_capture_names_the_manifest_key(session_dir, tmp_path):
    manifest = read_manifest(session_dir)
    text = (session_dir / "session.toml").read_text().replace("C2 = ", "C3 = ")
    folder = copy_session(session_dir, tmp_path / "V03" / "s")
    (folder / "session.toml").write_text(text)
    with pytest.raises(ManifestError) as err:
        check_session(read_manifest(folder))
    assert err.value.key == "trials[1].scope.channels.C3"
    assert "(it has 'C1', 'C2')" in err.value.message
    assert manifest.trials[1].scope.channels == {"C1": "quadriceps", "C2": "hamstrings"}


# Ingests one session in a fresh interpreter, so that anything depending on the hash seed
# (set iteration order) or on the working folder would show up as a byte difference.
INGEST_IN_CHILD = """
import sys
from pipeline.ingest import ingest_session
from pipeline.session import read_manifest
ingest_session(read_manifest(sys.argv[1]), sys.argv[2])
"""


def test_mcap_bytes_depend_only_on_the_input_bytes(session_dir, tmp_path):
    # The session, plus what the shared fixture lacks: a volunteer.toml and a parser warning
    # (a Tektronix time column off by a sample, reported with the reader's absolute path).
    first = copy_session(session_dir, tmp_path / "a" / "V03" / session_dir.name)
    (first.parent / "volunteer.toml").write_text('id = "V03"\nnotes = "copied with its session"\n')
    rows = (first / "ol_CH1.CSV").read_bytes().decode().split("\r\n")
    rows[12] = rows[12].replace("ENV", "Y")
    cells = rows[100].split(",")
    cells[3] = f"{float(cells[3]) + 0.01:16.12f}"
    rows[100] = ",".join(cells)
    (first / "ol_CH1.CSV").write_bytes("\r\n".join(rows).encode())
    out_a = tmp_path / "out_a" / "s.mcap"
    with pytest.warns(PipelineWarning, match="time column"):
        report = ingest_session(read_manifest(first), out_a)

    second = tmp_path / "elsewhere" / "deeper" / "V03" / session_dir.name
    copy_session(first.parent, second.parent)
    for i, p in enumerate(sorted(second.parent.rglob("*"))):
        os.utime(p, ns=(1_000_000_000 * (10 + i), 1_700_000_000_000_000_000 + 7_777 * i))
    assert all(p.stat().st_mtime_ns != q.stat().st_mtime_ns
               for p, q in zip(sorted(first.parent.rglob("*")), sorted(second.parent.rglob("*")),
                               strict=True) if p.is_file())
    out_b = tmp_path / "out_b" / "other-name.mcap"
    subprocess.run([sys.executable, "-c", INGEST_IN_CHILD, str(second), str(out_b)], check=True,
                   cwd=tmp_path, env={**os.environ, "PYTHONHASHSEED": "12345"}, timeout=120)

    assert out_a.read_bytes() == out_b.read_bytes()
    # ...and not vacuously: the copied-in parts are there, relative and timed by the data.
    assert "ol_CH1.CSV:101: time column" in " ".join(report.warnings)
    with open(out_a, "rb") as fh:
        reader = make_reader(fh)
        events = [json.loads(m.data) for _, c, m in reader.iter_messages(topics=["/events"])]
        attachments = {a.name: a for a in reader.iter_attachments()}
    parser = [e for e in events if e["name"] == "parser"]
    assert len(parser) == 1 and parser[0]["message"].startswith("ol_CH1.CSV:101: ")
    assert str(tmp_path) not in json.dumps(events)
    starts = {t.id: t.start_ns for t in report.trials}
    assert {name: (a.create_time, a.log_time) for name, a in attachments.items()} == {
        "session.toml": (starts["ol"],) * 2, "volunteer.toml": (starts["ol"],) * 2,
        "ol_log.csv": (starts["ol"],) * 2, "ol_CH1.CSV": (starts["ol"],) * 2,
        "t01_log.csv": (starts["t01"],) * 2, "capturas/t01.csv": (starts["t01"],) * 2}
