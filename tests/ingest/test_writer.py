"""write_session: the MCAP of DESIGN.md section 4, checked with the official reader and jsonschema,
then with two independent readers (@mcap/core under node, rerun's CLI and MCAP reader).

The trials are built from ControllerLog / ScopeCapture objects (what the readers return), so
these tests exercise the writer alone; tests/ingest/test_store.py goes through real files.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline import __version__
from pipeline._resources import load_schema
from pipeline.ingest import TRIAL_GAP_S, _to_ns
from pipeline.ingest.align import align_capture
from pipeline.ingest.envelope import burst_envelope
from pipeline.ingest.model import ControllerLog, ScopeCapture, ScopeChannel
from pipeline.ingest.writer import (
    BLOCK_VALUES,
    TrialData,
    silence_expected,
    trial_events,
    write_session,
)
from pipeline.session import read_manifest

MANIFEST = """\
schema = "fes-session/1"
volunteer = "V09"
date = 2020-02-03
side = "left"
joint = "knee"

[goniometer]
deg_per_count = 0.25
zero_count = 500

[log_format]
angle_unit = "counts"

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
antagonist_ratio = 0.05
controller = { type = "pi", kc = 2.11, tc = 3.2 }
log = "t01_log.csv"
scope = { file = "scope/t01.csv", format = "rohde_schwarz", channels = { C1 = "quadriceps", C2 = "hamstrings" } }
"""
TOPICS = {"/joint/angle": "fes.JointAngle", "/stim/command": "fes.StimCommand",
          "/controller/setpoint": "fes.Setpoint", "/stim/quadriceps/vpp": "fes.StimEnvelope",
          "/scope/CH1": "fes.WaveformBlock", "/scope/C1": "fes.WaveformBlock",
          "/scope/C2": "fes.WaveformBlock", "/events": "foxglove.Log"}


def make_log(path, t, command, *, counts=None, setpoint=None, antagonist=None):
    return ControllerLog(path=path, t_s=t, angle_deg=(counts - 500) * 0.25, angle_raw=counts,
                         command_vpp=command, antagonist_vpp=antagonist, setpoint_deg=setpoint,
                         stim=command > 0, line=np.arange(2, t.size + 2), sep=";", decimal=",")


@pytest.fixture(scope="module")
def session(tmp_path_factory, pulse_train):
    folder = tmp_path_factory.mktemp("cohort") / "V09" / "2020-02-03_left"
    (folder / "scope").mkdir(parents=True)
    (folder / "session.toml").write_text(MANIFEST)
    (folder.parent / "volunteer.toml").write_text('id = "V09"\ncondition = "paraplegic"\n')
    rng = np.random.default_rng(0)
    for name in ("ol_log.csv", "ol_CH1.CSV", "t01_log.csv", "scope/t01.csv"):
        (folder / name).write_bytes(b"raw bytes of " + name.encode() + rng.bytes(64) + b"\r\n")
    manifest = read_manifest(folder)
    ol, t01 = manifest.trials

    # Open loop: 10 s at 100 ms, 150 Vpp from 1 s to 6 s; Tektronix-like capture at 10 kHz whose
    # trigger is 1.2 s into the trial (so capture time = trial time - 1.2).
    t = np.round(np.arange(100) * 0.1, 10)
    cmd = np.where((t >= 1.0) & (t < 6.0), 150.0, 0.0)
    log_ol = make_log(ol.log, t, cmd, counts=np.round(500 + 40 * (cmd > 0)).astype(float))
    tc = -0.5 + np.arange(60_000) / 10_000.0
    onsets = 1.0 + 0.004 + 0.02 * np.arange(250) - 1.2
    v = pulse_train(tc, onsets, np.full(onsets.size, 140.0))
    cap_ol = ScopeCapture(path=ol.scope.file, format="tektronix_legacy", t0_s=-0.5, dt_s=1e-4,
                          n_times=tc.size, peak_detect=False,
                          channels={"CH1": ScopeChannel("CH1", "V", v, v, v)})

    # Closed loop: 20 s at 50 ms with a setpoint column; R&S peak-detect capture at 2 ms bins,
    # C2 (hamstrings) silent; capture time = trial time - 0.3.
    t2 = np.round(np.arange(400) * 0.05, 10)
    cmd2 = np.where((t2 >= 0.5) & (t2 < 18.0), np.round(np.minimum(8.0 * t2, 200.0), 1), 0.0)
    log_t01 = make_log(t01.log, t2, cmd2, counts=np.round(500 + 0.5 * cmd2),
                       setpoint=np.where(t2 >= 0.5, 30.0, 0.0))
    fine = -0.2 + np.arange(2_000_000) / 100_000.0
    on2 = 0.5 + 0.01 + 0.02 * np.arange(875)
    amp2 = np.minimum(8.0 * on2, 200.0)
    wave = pulse_train(fine, on2 - 0.3, amp2).reshape(-1, 200)
    vmin, vmax = wave.min(axis=1), wave.max(axis=1)
    swap = rng.random(vmin.size) < 0.5  # min/max order in the file is not guaranteed
    pairs = np.where(swap[:, None], np.c_[vmax, vmin], np.c_[vmin, vmax]).ravel()
    noise = rng.normal(0.0, 0.05, 2 * vmin.size)
    nmin, nmax = np.minimum(noise[0::2], noise[1::2]), np.maximum(noise[0::2], noise[1::2])
    cap_t01 = ScopeCapture(
        path=t01.scope.file, format="rohde_schwarz", t0_s=-0.2, dt_s=0.002, n_times=vmin.size,
        peak_detect=True, channels={"C1": ScopeChannel("C1", "V", pairs, vmin, vmax),
                                    "C2": ScopeChannel("C2", "V", noise, nmin, nmax)})

    start = _to_ns(datetime.datetime(2020, 2, 3, 9, 0))
    trials = []
    for tm, log, cap in ((ol, log_ol, cap_ol), (t01, log_t01, cap_t01)):
        envs = {ch: burst_envelope(cap.time_s(), cap.channels[ch].vmin, cap.channels[ch].vmax)
                for ch in tm.scope.channels}
        al = align_capture(log, envs[next(iter(tm.scope.channels))])
        trials.append(TrialData(tm, log, cap, envs, al, start))
        start = trials[-1].end_ns + int(TRIAL_GAP_S * 1e9)
    return manifest, trials


def read_all(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = [(schema, channel, message) for schema, channel, message in reader.iter_messages(
            log_time_order=False)]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    return summary, msgs, metadata, attachments


class Mcap(NamedTuple):
    path: Path
    counts: dict  # messages per topic, as write_session reported them
    contents: tuple  # read_all(path)


@pytest.fixture(scope="module")
def mcap(session, tmp_path_factory) -> Mcap:
    """The fixture session written once, and what the official reader reads back."""
    manifest, trials = session
    out = tmp_path_factory.mktemp("written") / "s.mcap"
    counts = write_session(out, manifest, trials)
    return Mcap(out, counts, read_all(out))


def test_topics_schemas_and_every_message_valid(mcap):
    counts = mcap.counts
    summary, msgs, _, _ = mcap.contents

    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == TOPICS  # the silent hamstrings channel has no /stim/hamstrings/vpp
    for c in summary.channels.values():
        schema = summary.schemas[c.schema_id]
        assert c.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == load_schema(schema.name)
    assert sum(counts.values()) == len(msgs) == summary.statistics.message_count

    validators = {name: jsonschema.Draft202012Validator(load_schema(name))
                  for name in set(TOPICS.values())}
    last = defaultdict(int)
    for schema, channel, message in msgs:
        doc = json.loads(message.data)
        validators[schema.name].validate(doc)
        assert doc["trial"] in ("ol", "t01")
        assert message.log_time >= last[channel.topic] > -1  # monotone per channel, >= 0
        assert message.publish_time == message.log_time
        last[channel.topic] = message.log_time


def test_rows_blocks_and_times(session, mcap):
    _, trials = session
    _, msgs, _, _ = mcap.contents
    by = defaultdict(list)
    for _, channel, message in msgs:
        doc = json.loads(message.data)
        by[(channel.topic, doc["trial"])].append((message.log_time, doc))

    for trial in trials:
        log = trial.log
        rows = by[("/joint/angle", trial.id)]
        assert len(rows) == log.n_rows  # every row, none dropped
        np.testing.assert_array_equal([d["t_s"] for _, d in rows], log.t_s)
        np.testing.assert_array_equal([d["angle_deg"] for _, d in rows], log.angle_deg)
        np.testing.assert_array_equal([d["raw"] for _, d in rows], log.angle_raw)
        assert [ns for ns, _ in rows] == (trial.start_ns + np.round(log.t_s * 1e9).astype(np.int64)).tolist()
        cmd = by[("/stim/command", trial.id)]
        np.testing.assert_array_equal([d["agonist_vpp"] for _, d in cmd], log.command_vpp)
        assert [d["on"] for _, d in cmd] == (log.command_vpp > 0).tolist()

        for name, channel in trial.capture.channels.items():
            blocks = by[(f"/scope/{name}", trial.id)]
            assert all(len(d["samples"]) <= BLOCK_VALUES for _, d in blocks)
            samples = np.concatenate([d["samples"] for _, d in blocks])
            np.testing.assert_array_equal(samples, channel.samples)  # bit for bit, file order
            first = blocks[0][1]
            assert first["t0_s"] == pytest.approx(trial.capture.t0_s + trial.alignment.offset_s)
            assert first["dt_s"] == trial.capture.dt_s
            assert first["peak_detect"] == trial.capture.peak_detect

    # Antagonist: no log column, so antagonist_ratio x agonist.
    t01 = by[("/stim/command", "t01")]
    np.testing.assert_allclose([d["antagonist_vpp"] for _, d in t01],
                               0.05 * trials[1].log.command_vpp)
    # Open loop has no setpoint column and no target: no setpoint messages for it.
    assert ("/controller/setpoint", "ol") not in by
    assert len(by[("/controller/setpoint", "t01")]) == trials[1].log.n_rows
    # Envelope on the trial clock: the open-loop bursts start 4 ms after the 1.0 s onset.
    env = by[("/stim/quadriceps/vpp", "ol")]
    assert len(env) == 250
    assert env[0][1]["t_s"] == pytest.approx(1.004, abs=0.02)
    assert env[0][1]["vpp"] == pytest.approx(140.0)


def test_alignment_recovers_the_injected_offsets(session):
    _, trials = session
    assert trials[0].alignment.offset_s == pytest.approx(1.2, abs=0.02)
    assert trials[1].alignment.offset_s == pytest.approx(0.3, abs=0.02)


def test_events(session, mcap):
    _, trials = session
    _, msgs, _, _ = mcap.contents
    events = [json.loads(m.data) for _, c, m in msgs if c.topic == "/events"]
    names = [(e["trial"], e["name"]) for e in events]
    for tid in ("ol", "t01"):
        for name in ("trial_start", "stim_on", "stim_off", "trial_end"):
            assert (tid, name) in names
    on = next(e for e in events if e["trial"] == "ol" and e["name"] == "stim_on")
    assert on["t_s"] == 1.0 and on["level"] == 2 and on["file"] == "ol_log.csv"
    assert on["line"] == 12  # row 11 (t = 1.0 s) of the log, after the header line
    ns = trials[0].start_ns + 1_000_000_000
    assert on["timestamp"] == {"sec": ns // 10**9, "nsec": ns % 10**9}
    # C2 (hamstrings) is silent in a quadriceps-only trial: expected, so info, not a warning.
    silent = [e for e in events if e["name"] == "envelope"]
    assert len(silent) == 1 and silent[0]["level"] == 2 and "C2" in silent[0]["message"]
    assert "expected" in silent[0]["message"] and silent[0]["file"] == "scope/t01.csv"


@pytest.mark.parametrize("muscle, muscles, expected", [
    ("hamstrings", "q", True),
    ("Hamstrings", "q", True),
    ("hamstrings", "q+i", False),
    ("quadriceps", "q", False),
    ("quadriceps", "q+i", False),
    ("triceps", "biceps", True),
    ("biceps", "biceps", False),
    ("biceps", "triceps", True),
    ("triceps", "biceps+triceps", False),
    ("vastus lateralis", "q", False),  # not a muscle of the table: silence is unexplained
])
def test_which_silent_channels_are_expected(muscle, muscles, expected):
    assert silence_expected(muscle, muscles) is expected


@pytest.mark.parametrize("muscles, levels", [
    ("q+i", {"C1": 3, "C2": 3}),  # both stimulated: both silences unexpected
    ("q", {"C1": 3, "C2": 2}),    # the agonist must not be silent; the hamstrings may
])
def test_unexpected_silence_is_a_warning(session, muscles, levels):
    manifest, trials = session
    t01 = trials[1]
    cap = t01.capture
    quiet = replace(cap, channels={"C1": replace(cap.channels["C2"], name="C1"),
                                   "C2": cap.channels["C2"]})
    envs = {ch: burst_envelope(quiet.time_s(), quiet.channels[ch].vmin, quiet.channels[ch].vmax)
            for ch in quiet.channels}
    trial = replace(t01, manifest=replace(t01.manifest, muscles=muscles), capture=quiet,
                    envelopes=envs, alignment=align_capture(t01.log, envs["C1"]))
    events = [e for e in trial_events(trial, manifest.folder) if e.name == "envelope"]
    assert {ch: e.level for e in events for ch in levels if f"channel {ch}" in e.message} == levels
    warned = [e.message for e in events if e.level == 3]
    assert "scope/t01.csv: channel C1 (quadriceps): no burst train above" in warned[0]


def test_metadata_records(session, mcap):
    _, trials = session
    _, _, metadata, _ = mcap.contents
    assert set(metadata) == {"session", "trial:ol", "trial:t01"}
    s = metadata["session"]
    assert {k: s[k] for k in ("volunteer", "session", "date", "side", "joint", "condition",
                              "tool_version")} == {
        "volunteer": "V09", "session": "2020-02-03_left", "date": "2020-02-03", "side": "left",
        "joint": "knee", "condition": "paraplegic", "tool_version": __version__}
    assert json.loads(s["stimulator"]) == {"max_vpp": 242.0, "burst_hz": 50.0, "pulse_us": 300.0}
    assert json.loads(s["log_format"])["angle_unit"] == "counts"
    assert json.loads(s["trials"]) == ["ol", "t01"]

    t = metadata["trial:t01"]
    required = {"kind", "muscles", "controller", "target_deg", "antagonist_ratio",
                "hamstring_ratio", "start_ns", "end_ns", "alignment_offset_s",
                "alignment_residual_s", "log_file", "scope_file", "scope_format", "channels"}
    assert required <= set(t)
    assert all(isinstance(v, str) for v in t.values())
    assert t["kind"] == "closed_loop" and t["muscles"] == "q"
    assert json.loads(t["controller"]) == {"type": "pi", "kc": 2.11, "tc": 3.2}
    assert json.loads(t["target_deg"]) == 30.0
    assert json.loads(t["antagonist_ratio"]) == json.loads(t["hamstring_ratio"]) == 0.05
    assert json.loads(t["start_ns"]) == trials[1].start_ns
    assert json.loads(t["end_ns"]) == trials[1].start_ns + 19_950_000_000
    # laid end to end: t01 starts 60 s after the last open-loop row
    assert trials[1].start_ns == trials[0].start_ns + int((9.9 + 60.0) * 1e9)
    assert json.loads(t["alignment_offset_s"]) == trials[1].alignment.offset_s
    assert json.loads(t["alignment_residual_s"]) == trials[1].alignment.residual_s
    assert t["log_file"] == "t01_log.csv" and t["scope_file"] == "scope/t01.csv"
    assert t["scope_format"] == "rohde_schwarz"
    assert json.loads(t["channels"]) == {"C1": "quadriceps", "C2": "hamstrings"}
    assert metadata["trial:ol"]["target_deg"] == "null"
    detection = json.loads(t["envelope_detection"])
    assert set(detection) == {"C1", "C2"}
    env = trials[1].envelopes["C2"]
    assert detection["C2"] == {"detect_v": env.detect_v, "noise_level_v": env.noise_level_v,
                               "noise_v": env.noise_v, "resolution_v": env.resolution_v,
                               "n_isolated": env.n_isolated, "params": env.params}
    assert detection["C1"]["params"]["noise_k"] == 10.0


def raw_files(folder):
    """Attachment name -> (file, media type, trial whose start is its time) of the fixture."""
    return {"session.toml": (folder / "session.toml", "application/toml", "ol"),
            "volunteer.toml": (folder.parent / "volunteer.toml", "application/toml", "ol"),
            "ol_log.csv": (folder / "ol_log.csv", "text/csv", "ol"),
            "ol_CH1.CSV": (folder / "ol_CH1.CSV", "text/csv", "ol"),
            "t01_log.csv": (folder / "t01_log.csv", "text/csv", "t01"),
            "scope/t01.csv": (folder / "scope" / "t01.csv", "text/csv", "t01")}


def test_attachments_byte_for_byte(session, mcap):
    manifest, trials = session
    _, _, _, attachments = mcap.contents
    expected = raw_files(manifest.folder)
    starts = {t.id: t.start_ns for t in trials}
    assert set(attachments) == set(expected)
    for name, (path, media, trial) in expected.items():
        assert attachments[name].data == path.read_bytes()
        assert attachments[name].media_type == media
        # times from the data, not the file system (see test_store's byte-identity test)
        assert attachments[name].log_time == attachments[name].create_time == starts[trial]


def test_failure_leaves_nothing_under_the_final_name(session, tmp_path):
    manifest, trials = session
    out = tmp_path / "s.mcap"
    out.write_bytes(b"previous version")
    # A raw input that vanished: the attachment step, at the very end, fails.
    gone = replace(trials[1], manifest=replace(trials[1].manifest,
                                               log=manifest.folder / "missing.csv"))
    with pytest.raises(FileNotFoundError):
        write_session(out, manifest, [trials[0], gone])
    assert out.read_bytes() == b"previous version"
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]


# ----------------------------------------------------------------------------- independent readers
# The official Python reader above shares nothing with these: @mcap/core is the TypeScript
# reader Foxglove is built on, and rerun reads MCAP with its own Rust crate (re_mcap). Each one
# must see exactly what the writer reports: messages per topic, schemas, metadata, attachments.

#: Pinned so that a new release cannot change what the test checks.
NPM_PACKAGES = ("@mcap/core@2.2.2", "@foxglove/wasm-zstd@1.0.1")
TS_SUMMARY = Path(__file__).with_name("mcap_ts_summary.mjs")


class Written(NamedTuple):
    path: Path
    counts: dict  # messages per topic, as write_session reported them
    view: dict  # what the official Python reader sees, in the shape of mcap_ts_summary.mjs
    starts: dict  # trial id -> start_ns
    folder: Path  # the session folder


@pytest.fixture(scope="module")
def written(session, mcap) -> Written:
    manifest, trials = session
    out, counts = mcap.path, mcap.counts
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        messages = defaultdict(list)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            messages[channel.topic].append((message.log_time, _sha256(message.data)))
        view = {
            "library": reader.get_header().library,
            "channels": {c.topic: {
                "message_encoding": c.message_encoding, "metadata": dict(c.metadata),
                "schema_name": summary.schemas[c.schema_id].name,
                "schema_encoding": summary.schemas[c.schema_id].encoding,
                "schema_data": summary.schemas[c.schema_id].data.decode()}
                for c in summary.channels.values()},
            "messages": {t: sorted(v) for t, v in messages.items()},
            "metadata": {m.name: dict(m.metadata) for m in reader.iter_metadata()},
            "attachments": {a.name: {"media_type": a.media_type, "log_time": a.log_time,
                                     "create_time": a.create_time, "sha256": _sha256(a.data)}
                            for a in reader.iter_attachments()},
        }
    return Written(out, counts, view, {t.id: t.start_ns for t in trials}, manifest.folder)


def _sha256(data) -> str:
    return hashlib.sha256(data).hexdigest()


def check_against_writer(seen: dict, written: Written) -> None:
    """``seen`` (channels, messages, metadata, attachments as an independent reader decoded
    them) equals what the writer reported and what the Python reader sees."""
    counts, view, starts = written.counts, written.view, written.starts
    assert {t: len(m) for t, m in seen["messages"].items()} == counts
    assert set(seen["channels"]) == set(counts)
    for topic, channel in seen["channels"].items():
        assert channel["schema_name"] == TOPICS[topic], topic
        assert channel["schema_encoding"] == "jsonschema" and channel["message_encoding"] == "json"
        assert json.loads(channel["schema_data"]) == load_schema(TOPICS[topic]), topic
    assert seen["channels"] == view["channels"]
    for topic, messages in seen["messages"].items():
        assert sorted(messages) == view["messages"][topic], topic  # same times, same bytes
    assert set(seen["metadata"]) == {"session", "trial:ol", "trial:t01"}
    assert seen["metadata"] == view["metadata"]
    assert seen["metadata"]["session"]["tool_version"] == __version__
    files = raw_files(written.folder)
    assert set(seen["attachments"]) == set(files)
    for name, (path, media, trial) in files.items():
        assert seen["attachments"][name] == {
            "media_type": media, "log_time": starts[trial], "create_time": starts[trial],
            "sha256": _sha256(path.read_bytes())}, name


def _node_with_modules() -> tuple[str, Path]:
    """``node`` and a node_modules holding NPM_PACKAGES, installed once into the user's cache
    (never into the repository); skips, saying why, when node or npm is missing or too old, or
    the install fails."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"@mcap/core reader test: {'node' if node is None else 'npm'} is not on PATH "
                    "(install Node.js >= 18 to run it)")
    version = subprocess.run([node, "--version"], capture_output=True, text=True, timeout=30)
    major = re.match(r"v(\d+)", version.stdout.strip())
    if major is None or int(major[1]) < 18:
        pytest.skip(f"@mcap/core reader test: needs Node.js >= 18, found {version.stdout.strip()!r}")
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fes-pipeline-tests"
    target = root / ("npm-" + "-".join(re.sub(r"[^A-Za-z0-9.]+", "_", p).strip("_")
                               for p in NPM_PACKAGES))
    if (target / "node_modules" / "@mcap" / "core" / "package.json").is_file():
        return node, target / "node_modules"
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=root))
    (staging / "package.json").write_text('{"private": true}\n')
    try:
        done = subprocess.run(
            [npm, "install", "--prefix", str(staging), "--no-audit", "--no-fund", "--ignore-scripts",
             "--no-package-lock", "--loglevel=error", "--fetch-retries=1",
             "--fetch-retry-mintimeout=2000",
             "--fetch-retry-maxtimeout=5000", "--fetch-timeout=60000", *NPM_PACKAGES],
            capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        shutil.rmtree(staging, ignore_errors=True)
        pytest.skip(f"@mcap/core reader test: 'npm install {' '.join(NPM_PACKAGES)}' did not finish "
                    "in 300 s (is the npm registry reachable?)")
    if done.returncode != 0:
        shutil.rmtree(staging, ignore_errors=True)
        pytest.skip(f"@mcap/core reader test: 'npm install {' '.join(NPM_PACKAGES)}' failed "
                    f"(exit {done.returncode}): {textwrap.shorten(done.stderr, 300)}")
    try:
        staging.rename(target)
    except OSError:  # another run installed it first
        shutil.rmtree(staging, ignore_errors=True)
    return node, target / "node_modules"


def test_foxglove_typescript_reader(written):
    node, modules = _node_with_modules()
    done = subprocess.run([node, str(TS_SUMMARY), str(modules), str(written.path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, textwrap.shorten(done.stderr, 1000)
    ts = json.loads(done.stdout)
    seen = dict(ts, messages={t: [(int(ns), h) for ns, h in v] for t, v in ts["messages"].items()},
                attachments={n: dict(a, log_time=int(a["log_time"]),
                                     create_time=int(a["create_time"]))
                             for n, a in ts["attachments"].items()})
    check_against_writer(seen, written)
    counts = written.counts
    assert ts["header"]["library"] == written.view["library"] == f"fes-pipeline {__version__}"
    stats = ts["statistics"]
    assert {t: int(n) for t, n in stats["channel_message_counts"].items()} == counts
    assert int(stats["message_count"]) == sum(counts.values())
    assert (stats["attachment_count"], stats["metadata_count"]) == (6, 3)
    # the linear pass (no summary used) finds the same records
    records = ts["stream_records"]
    assert (records["Message"], records["Attachment"], records["Metadata"]) == (
        sum(counts.values()), 6, 3)


def _rerun_cli() -> str:
    beside = Path(sys.executable).with_name("rerun")
    cli = str(beside) if beside.is_file() else shutil.which("rerun")
    if cli is None:
        pytest.skip(f"rerun CLI test: no 'rerun' beside {sys.executable} nor on PATH "
                    "(it ships in the rerun-sdk wheel)")
    return cli


def test_rerun_cli_check_and_info(written):
    cli = _rerun_cli()
    out, counts = written.path, written.counts
    check = subprocess.run([cli, "mcap", "check", str(out)], capture_output=True, text=True,
                           timeout=120)
    assert check.returncode == 0, textwrap.shorten(check.stdout + check.stderr, 1000)
    status = {topic: state for state, topic in re.findall(r"^(\w+)\s+\d+\s+\d+\s+(/\S+)",
                                                          check.stdout, re.M)}
    assert status == dict.fromkeys(counts, "ok"), check.stdout

    info = subprocess.run([cli, "mcap", "info", str(out)], capture_output=True, text=True,
                          timeout=120)
    assert info.returncode == 0, textwrap.shorten(info.stdout + info.stderr, 1000)
    rows = re.findall(r"^\s*\d+\s+(/\S+)\s+(\d+)\s+.*?\s(\S+)\s+jsonschema / json\s*$",
                      info.stdout, re.M)
    assert {t: (int(n), schema) for t, n, schema in rows} == {
        t: (n, TOPICS[t]) for t, n in counts.items()}, info.stdout
    fields = dict(re.findall(r"^\s+(Messages|Attachments|Metadata|Library)\s+(.+?)\s*$",
                             info.stdout, re.M))
    assert fields == {"Messages": str(sum(counts.values())), "Attachments": "6",
                      "Metadata": "3", "Library": f"fes-pipeline {__version__}"}, info.stdout


def test_rerun_mcap_reader(written):
    chunk = pytest.importorskip("rerun.chunk", reason="rerun MCAP reader test: rerun-sdk is not "
                                "importable (pip install rerun-sdk)")
    import pyarrow as pa

    def blobs(column):  # list<list<uint8>>, one blob per row -> bytes
        return [bytes(b.values.to_numpy(zero_copy_only=False)) for b in column.flatten()]

    def pairs(cell):  # rerun KeyValuePairs -> dict
        return {p["first"]: p["second"] for p in cell}

    counts = written.counts
    reader = chunk.McapReader(written.path, decoders=["schema", "raw", "metadata", "attachments"])
    seen = {"channels": {}, "messages": defaultdict(list), "metadata": {}, "attachments": {}}
    for piece in reader.stream():
        batch = piece.to_record_batch()
        col = {name: batch.column(name) for name in batch.schema.names}
        if piece.entity_path == "/__mcap_metadata":
            for name in batch.schema.names[1:]:
                seen["metadata"][name] = pairs(col[name].to_pylist()[0][0])
        elif piece.entity_path == "/__mcap_attachments":
            for meta, data in zip(col["metadata"].to_pylist()[0], blobs(col["data"]), strict=True):
                a = pairs(meta)
                seen["attachments"][a["name"]] = {
                    "media_type": a["media_type"], "log_time": int(a["log_time"]),
                    "create_time": int(a["create_time"]), "sha256": _sha256(data)}
        elif "McapSchema:data" in col:
            topic, = col["McapChannel:topic"].to_pylist()[0]
            seen["channels"][topic] = {
                "message_encoding": col["McapChannel:message_encoding"].to_pylist()[0][0],
                "metadata": pairs(col["McapChannel:metadata"].to_pylist()[0][0]),
                "schema_name": col["McapSchema:name"].to_pylist()[0][0],
                "schema_encoding": col["McapSchema:encoding"].to_pylist()[0][0],
                "schema_data": blobs(col["McapSchema:data"])[0].decode()}
        elif "McapMessage:data" in col:
            times = col["message_log_time"].cast(pa.int64()).to_pylist()
            seen["messages"][piece.entity_path].extend(
                zip(times, map(_sha256, blobs(col["McapMessage:data"])), strict=True))
    check_against_writer(dict(seen, messages=dict(seen["messages"])), written)
    info = reader.info()
    assert {c.topic: c.message_count for c in info.channels} == counts
    assert (info.library, info.message_count, info.attachment_count, info.metadata_count) == (
        f"fes-pipeline {__version__}", sum(counts.values()), 6, 3)


def test_mcap_cli_doctor(written):
    cli = shutil.which("mcap")
    if cli is None:
        pytest.skip("Go 'mcap' CLI test: 'mcap' is not on PATH (it is on neither PyPI nor npm; "
                    "the @mcap/core and rerun tests read the file independently)")
    result = subprocess.run([cli, "doctor", str(written.path)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, textwrap.shorten(result.stdout + result.stderr, 500)


def test_events_of_stimulation_on_from_the_first_to_the_last_row(session):
    manifest, trials = session
    t = np.arange(5) * 0.1
    log = make_log(trials[0].log.path, t, np.full(5, 50.0), counts=np.full(5, 500.0))
    events = trial_events(TrialData(trials[0].manifest, log, None, {}, None, 0), manifest.folder)
    named = [(e.name, e.t_s, e.level) for e in events]
    assert ("stim_on", 0.0, 2) in named
    still_on = [e for e in events if e.name == "stim_off"]
    assert len(still_on) == 1 and still_on[0].level == 3 and still_on[0].line == 6
    assert still_on[0].message == "ol_log.csv:6: stimulation still on at the last log row"
