"""MCAP writing throughput: ``write_session`` against a bare ``mcap`` Writer loop.

One parsed trial: a 30 s controller log at 100 Hz (3,000 rows -> /joint/angle, /stim/command,
/controller/setpoint), a 1,000,000-sample capture (245 /scope/CH1 blocks of <= 4096 values) and
its 1,500 measured bursts (/stim/quadriceps/vpp), plus /events, metadata and attachments. Our
writer (column-wise JSON text, atomic temp file + fsync + rename) is timed against the plainest
correct loop over the same messages: one dict and one ``json.dumps`` per message into a default
zstd ``mcap.writer.Writer``, same metadata and attachments, no temp file. Envelope and alignment
are computed once beforehand (they are not writing). Target: ratio >= 0.5.

Run with ``make bench`` or ``python tests/benchmarks/bench_mcap.py``. Prints, never asserts a
time.
"""

from __future__ import annotations

import datetime
import json
import tempfile
from pathlib import Path

import numpy as np
from _util import wall_time

REPEATS = 3
N_ROWS = 3_000
N_SAMPLES = 1_000_000

MANIFEST = """\
schema = "fes-session/1"
volunteer = "B01"
date = 2019-05-03
side = "right"
joint = "knee"

[[trials]]
id = "t01"
kind = "closed_loop"
muscles = "q"
target_deg = 30.0
controller = { type = "pi", kc = 2.11, tc = 3.2 }
log = "t01_log.csv"
scope = { file = "t01_CH1.CSV", format = "tektronix", channels = { CH1 = "quadriceps" } }
"""


def make_trial(folder: Path):
    """A parsed trial (objects as the readers return them) and its manifest."""
    from pipeline.ingest import _to_ns
    from pipeline.ingest.align import align_capture
    from pipeline.ingest.envelope import burst_envelope
    from pipeline.ingest.model import ControllerLog, ScopeCapture, ScopeChannel
    from pipeline.ingest.writer import TrialData
    from pipeline.session import read_manifest

    rng = np.random.default_rng(0)
    (folder / "session.toml").write_text(MANIFEST)
    # Placeholders: the attachments are the same bytes for both writers.
    (folder / "t01_log.csv").write_bytes(rng.bytes(100_000))
    (folder / "t01_CH1.CSV").write_bytes(rng.bytes(100_000))
    manifest = read_manifest(folder)

    t = np.round(np.arange(N_ROWS) * 0.01, 2)
    cmd = np.where((t >= 1.0) & (t < 29.0), np.round(np.minimum(12.0 * t, 220.0), 1), 0.0)
    log = ControllerLog(path=manifest.trials[0].log, t_s=t,
                        angle_deg=np.round(30 * (1 - np.exp(-np.maximum(t - 1.2, 0))), 3),
                        angle_raw=None, command_vpp=cmd, antagonist_vpp=None,
                        setpoint_deg=np.where(t >= 1.0, 30.0, 0.0), stim=cmd > 0,
                        line=np.arange(2, N_ROWS + 2), sep=",", decimal=".")
    dt = 30.0 / N_SAMPLES
    tc = -0.5 + dt * np.arange(N_SAMPLES)
    burst = np.floor((tc + 0.5 - 1.0) / 0.02)
    since = tc + 0.5 - 1.0 - 0.02 * burst
    amp = np.interp(tc + 0.5, t, cmd)
    pulse = np.where(since < 3e-4, 0.5, np.where((since >= 3e-4) & (since < 6e-4), -0.5, 0.0))
    v = np.round(pulse * amp + rng.normal(0, 0.05, N_SAMPLES), 2)
    capture = ScopeCapture(path=manifest.trials[0].scope.file, format="tektronix_new", t0_s=-0.5,
                           dt_s=dt, n_times=N_SAMPLES, peak_detect=False,
                           channels={"CH1": ScopeChannel("CH1", "V", v, v, v)})
    env = burst_envelope(tc, v)
    trial = TrialData(manifest.trials[0], log, capture, {"CH1": env}, align_capture(log, env),
                      _to_ns(datetime.datetime(2019, 5, 3, 9, 0)))
    return manifest, trial


def bare_loop(path: Path, manifest, trial) -> int:
    """The same topics and messages, one ``json.dumps`` per dict, straight into a Writer."""
    from mcap.writer import Writer

    from pipeline._resources import load_schema
    from pipeline.ingest.writer import (
        BLOCK_VALUES,
        _raw_inputs,
        _rel,
        _session_metadata,
        _trial_metadata,
        trial_events,
    )

    log, cap, env = trial.log, trial.capture, trial.envelopes["CH1"]
    start, off, tid = trial.start_ns, trial.offset_s, trial.id
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="bare loop")
        cids = {}
        for topic, schema in (("/joint/angle", "fes.JointAngle"), ("/stim/command", "fes.StimCommand"),
                              ("/controller/setpoint", "fes.Setpoint"),
                              ("/stim/quadriceps/vpp", "fes.StimEnvelope"),
                              ("/scope/CH1", "fes.WaveformBlock"), ("/events", "foxglove.Log")):
            sid = w.register_schema(name=schema, encoding="jsonschema",
                                    data=json.dumps(load_schema(schema)).encode())
            cids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        n = 0

        def add(topic, t_s, msg):
            nonlocal n
            ns = start + round(t_s * 1e9)
            w.add_message(channel_id=cids[topic], log_time=ns, data=json.dumps(msg).encode(),
                          publish_time=ns)
            n += 1

        rows = zip(log.t_s.tolist(), log.angle_deg.tolist(), log.command_vpp.tolist(),
                   log.stim.tolist(), log.setpoint_deg.tolist(), strict=True)
        for t, a, c, on, sp in rows:
            add("/joint/angle", t, {"trial": tid, "t_s": t, "angle_deg": a, "raw": None})
            add("/stim/command", t, {"trial": tid, "t_s": t, "agonist_vpp": c,
                                     "antagonist_vpp": 0.0 * c, "on": on})
            add("/controller/setpoint", t, {"trial": tid, "t_s": t, "target_deg": sp})
        for t, vpp in zip((env.t_s + off).tolist(), env.vpp.tolist(), strict=True):
            add("/stim/quadriceps/vpp", t, {"trial": tid, "t_s": t, "vpp": vpp, "channel": "CH1"})
        samples = cap.channels["CH1"].samples.tolist()
        for s in range(0, len(samples), BLOCK_VALUES):
            t0 = cap.t0_s + off + cap.dt_s * s
            add("/scope/CH1", t0, {"trial": tid, "t0_s": t0, "dt_s": cap.dt_s, "unit": "V",
                                   "peak_detect": False, "samples": samples[s:s + BLOCK_VALUES]})
        for e in trial_events(trial, manifest.folder):
            ns = start + round(e.t_s * 1e9)
            add("/events", e.t_s, {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
                                   "level": e.level, "message": e.message, "name": e.name,
                                   "file": e.file, "line": e.line, "trial": tid, "t_s": e.t_s})
        w.add_metadata("session", _session_metadata(manifest, [trial]))
        w.add_metadata(f"trial:{tid}", _trial_metadata(trial, manifest.folder, (start, start)))
        for p, ns in _raw_inputs(manifest, [trial]):
            w.add_attachment(create_time=ns, log_time=ns, name=_rel(p, manifest.folder),
                             media_type="text/csv", data=p.read_bytes())
        w.finish()
    return n


def run() -> dict:
    from pipeline.ingest.writer import write_session

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "B01" / "s"
        folder.mkdir(parents=True)
        manifest, trial = make_trial(folder)
        ours_path, bare_path = Path(tmp) / "ours.mcap", Path(tmp) / "bare.mcap"
        counts = write_session(ours_path, manifest, [trial])
        n_bare = bare_loop(bare_path, manifest, trial)
        assert sum(counts.values()) == n_bare, (counts, n_bare)
        ours, _ = wall_time(lambda: write_session(ours_path, manifest, [trial]), REPEATS)
        bare, _ = wall_time(lambda: bare_loop(bare_path, manifest, trial), REPEATS)
        sizes = ours_path.stat().st_size / 1e6, bare_path.stat().st_size / 1e6
    result = {"messages": n_bare, "ours_s": ours, "bare_s": bare, "ratio": bare / ours}
    print(f"\nMCAP writing, one trial: {N_ROWS:,} log rows, {N_SAMPLES:,} scope samples, "
          f"{n_bare:,} messages (best of {REPEATS}):")
    print(f"  write_session        {ours * 1e3:7.1f} ms  {n_bare / ours:9,.0f} msg/s  {sizes[0]:.1f} MB")
    print(f"  bare Writer loop     {bare * 1e3:7.1f} ms  {n_bare / bare:9,.0f} msg/s  {sizes[1]:.1f} MB")
    print(f"  ratio (our throughput / bare loop's): {result['ratio']:.2f}x (target >= 0.5x)")
    return result


def test_bench_mcap_writer():
    result = run()
    assert result["ratio"] > 0  # a number was measured; no timed assertion (COMMON.md)


if __name__ == "__main__":
    run()
