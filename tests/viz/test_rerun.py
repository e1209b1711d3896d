"""Session recordings: written atomically, verified by the rerun CLI, read back entity by entity."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc

from pipeline.viz.rerun import TIMELINE, write_session_recording

REL = "/analysis/angle_from_baseline"


def _rerun_cli() -> str:
    candidate = Path(sys.executable).with_name("rerun")
    found = str(candidate) if candidate.exists() else shutil.which("rerun")
    if not found:
        pytest.fail("the rerun CLI ships with the rerun-sdk wheel but was not found beside python")
    return found


def _read_back(path: Path):
    """Rows per entity (temporal chunks), the static entities, and the chunks themselves."""
    reader = rc.RrdReader(path)
    recordings = reader.recordings()
    rows, static, chunks = {}, set(), {}
    for chunk in reader.store().stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        assert chunk.timeline_names == [TIMELINE], chunk.entity_path
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    return reader, recordings, rows, static, chunks


def _column(chunks, name):
    """Concatenated values of one column over an entity's chunks (times sorted)."""
    out = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        col = batch.column(batch.schema.get_field_index(name))
        out.extend(col.to_pylist())
    return out


@pytest.fixture
def recording(session, doc, tmp_path):
    out = tmp_path / "rerun" / "V01" / "2019-05-03_right.rrd"
    return write_session_recording(session, doc, out)


def test_written_atomically(recording):
    assert recording.is_file() and recording.stat().st_size > 1000
    assert [p.name for p in recording.parent.iterdir()] == [recording.name]


def test_rerun_cli_verifies(recording, tmp_path):
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "cfg")}
    proc = subprocess.run([_rerun_cli(), "rrd", "verify", str(recording)], capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "verified without error" in proc.stderr + proc.stdout


def test_rerun_cli_rejects_a_damaged_file(recording, tmp_path):
    """The verify step can fail: a truncated recording does not pass."""
    bad = tmp_path / "bad.rrd"
    data = recording.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "cfg")}
    proc = subprocess.run([_rerun_cli(), "rrd", "verify", str(bad)], capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.returncode != 0


def test_entities_and_samples_per_series(recording, session, doc):
    reader, recordings, rows, static, _ = _read_back(recording)
    assert [r.recording_id for r in recordings] == ["V01/2019-05-03_right"]
    assert recordings[0].application_id == "fes_pipeline"
    assert len(reader.blueprints()) == 1
    ol, t01 = session.trials["ol"], session.trials["t01"]
    n_traj = len(doc["trials"][0]["trajectory"]["t_s"])
    expected = {
        "/joint/angle/raw": len(ol.angle) + len(t01.angle),
        "/joint/angle/setpoint": len(t01.setpoint),
        "/joint/angle/smoothed": n_traj,  # only the open-loop trial has a baseline_deg
        "/stim/command/agonist": len(ol.command) + len(t01.command),
        "/stim/command/antagonist": len(ol.command) + len(t01.command),
        "/stim/measured/quadriceps": len(ol.envelope) + len(t01.envelope),
        "/scope/CH1": 2500,
        "/scope/CH2": 600,  # 1200 peak-detect values = 600 (min, max) timestamps
        f"{REL}/measured": 2 * n_traj,
        f"{REL}/smoothed": 2 * n_traj,
        f"{REL}/target": n_traj,
        f"{REL}/replay_recorded": n_traj,
        f"{REL}/replay_recommended": n_traj,
        f"{REL}/markers/stim_onset": 2,
        f"{REL}/markers/movement_onset": 2,
        f"{REL}/markers/first_passage": 1,
        # events: per trial a header line, the MCAP events, and one line per marker
        "/events": (1 + 3 + 2) + (1 + 2 + 3),
    }
    assert rows == expected
    # settling_s and settling_held_s are null in both trials: no settling marker
    assert f"{REL}/markers/settling" not in rows and f"{REL}/markers/settling_held" not in rows
    assert {"/session", "/joint/angle/raw", "/scope/CH2"} <= static


def test_values_and_session_timeline(recording, session):
    *_, chunks = _read_back(recording)
    times = np.array(_column(chunks["/joint/angle/raw"], TIMELINE), dtype="timedelta64[ns]")
    seconds = times.astype(np.int64) / 1e9
    values = np.array([v[0] if v else np.nan for v in _column(chunks["/joint/angle/raw"],
                                                               "Scalars:scalars")], dtype=float)
    ol, t01 = session.trials["ol"], session.trials["t01"]
    expected = np.concatenate([ol.angle["angle_deg"], t01.angle["angle_deg"]])
    np.testing.assert_allclose(values, expected, equal_nan=True)
    # t01 started 75 s after ol: both on one session timeline
    np.testing.assert_allclose(seconds[len(ol.angle)], 75.0, atol=1e-6)
    assert np.all(np.diff(seconds) >= 0)
    pairs = _column(chunks["/scope/CH2"], "Scalars:scalars")
    assert all(len(p) == 2 for p in pairs)
    np.testing.assert_allclose(np.ravel(pairs), session.trials["ol"].scope["CH2"].samples)
    markers = _column(chunks[f"{REL}/markers/first_passage"], TIMELINE)
    # first passage of t01: 75 s offset + stim onset 1.0 s + ppm 2.9 s
    assert np.array(markers, dtype="timedelta64[ns]").astype(np.int64)[0] / 1e9 == pytest.approx(78.9)


def _late_oscillation(doc):
    """``doc`` with t01 replaced by a piecewise-linear response that settles, then oscillates.

    From onset the angle (relative to baseline) ramps at 15 deg/s to the 30 deg target (t = 2 s),
    holds it to 8 s, rises to 34 deg at 9 s and falls back to 30 deg at 10 s, where it stays to
    the end of stimulation (12 s). The 5 % band is 30 +/- 1.5 deg, so in closed form: held entry
    (the first stay of at least 5 s in the band) 28.5 / 15 = 1.9 s, late exit 8 + 1.5 / 4 =
    8.375 s, final entry 10 - 1.5 / 4 = 9.625 s. The knots lie on the 0.1 s grid, so linear
    interpolation of the samples finds these crossings exactly.
    """
    t = np.asarray(doc["trials"][1]["trajectory"]["t_s"])
    y = np.interp(t, [0.0, 2.0, 8.0, 9.0, 10.0], [0.0, 30.0, 30.0, 34.0, 30.0])
    traj = doc["trials"][1]["trajectory"]
    for key in ("angle_deg", "smoothed_deg", "replay_deg", "recommended_deg"):
        traj[key] = y.tolist()
    doc["trials"][1]["metrics"] = {"emd_s": 0.1, "ppm_s": 2.0, "settling_held_s": 1.9,
                                   "settling_s": 9.625, "late_oscillation_s": 8.375,
                                   "reasons": {}}
    return doc, t, y


def test_late_oscillation_closed_form_is_what_the_metric_gives(doc):
    """The trial of the marker test is one where the held and the final entry differ."""
    from pipeline.analysis.metrics import response_metrics

    doc, t, y = _late_oscillation(doc)
    m = response_metrics(t, y, np.where(t >= 0, 50.0, 0.0), 30.0, 0.0, 12.0, smoothed_deg=y,
                         settling_band=0.05, settled_hold_s=5.0)
    want = doc["trials"][1]["metrics"]
    for key in ("settling_held_s", "settling_s", "late_oscillation_s"):
        assert getattr(m, key) == pytest.approx(want[key], abs=1e-9), key


def test_settling_markers_held_and_final_entry(session, doc, tmp_path):
    """settling_held sits at onset + settling_held_s (the TA), settling at onset + settling_s."""
    doc, _, _ = _late_oscillation(doc)
    *_, rows, _, chunks = _read_back(write_session_recording(session, doc, tmp_path / "s.rrd"))
    offset = 75.0 + 1.0  # t01's start on the session timeline + its stimulation onset
    for name, at_s, value_deg in (("settling_held", 1.9, 28.5), ("settling", 9.625, 31.5)):
        entity = f"{REL}/markers/{name}"
        assert rows.get(entity) == 1, name  # t01 only: the open-loop trial has neither
        times = np.array(_column(chunks[entity], TIMELINE), dtype="timedelta64[ns]")
        assert times.astype(np.int64)[0] / 1e9 == pytest.approx(offset + at_s, abs=1e-6), name
        # on the smoothed curve: the lower band edge coming in, the upper one going back in
        assert _column(chunks[entity], "Scalars:scalars")[0] == pytest.approx([value_deg]), name
    texts = [text for (text,) in _column(chunks["/events"], "TextLog:text")]
    assert "t01: settling held (settling, held entry (TA) = 1.9 s)" in texts
    assert "t01: settling (settling, final entry = 9.62 s)" in texts


def test_without_analysis_doc(session, tmp_path):
    path = write_session_recording(session, None, tmp_path / "s.rrd")
    _, _, rows, _, _ = _read_back(path)
    assert not any(e.startswith("/analysis") for e in rows)
    assert rows["/joint/angle/raw"] == 250 and rows["/events"] == (1 + 3) + (1 + 2)


def test_view_session_save_finds_the_analysis_doc(session, doc, tmp_path, monkeypatch):
    """``fes view OUT/mcap/V01/S.mcap --save F`` reads the MCAP and OUT/analysis/V01/S.json."""
    import json

    import pipeline.store
    from pipeline.viz.rerun import view_session

    mcap = tmp_path / "out" / "mcap" / "V01" / "2019-05-03_right.mcap"
    mcap.parent.mkdir(parents=True)
    mcap.write_bytes(b"")
    analysis = tmp_path / "out" / "analysis" / "V01" / "2019-05-03_right.json"
    analysis.parent.mkdir(parents=True)
    analysis.write_text(json.dumps(doc), encoding="utf-8")
    read = []
    monkeypatch.setattr(pipeline.store, "read_session", lambda p: read.append(p) or session)
    saved = view_session(mcap, save=tmp_path / "view.rrd")
    assert read == [mcap] and saved == tmp_path / "view.rrd"
    _, _, rows, _, _ = _read_back(saved)
    assert rows[f"{REL}/smoothed"] == 2 * len(doc["trials"][0]["trajectory"]["t_s"])
    analysis.unlink()
    _, _, rows, _, _ = _read_back(view_session(mcap, save=tmp_path / "bare.rrd"))
    assert not any(e.startswith("/analysis") for e in rows)


def test_recording_properties_name_and_session_start(recording, session):
    reader = rc.RrdReader(recording)
    props = [c for c in reader.store().stream() if c.entity_path == "/__properties"]
    values = {}
    for chunk in props:
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            values.setdefault(name, []).extend(batch.column(name).to_pylist())
    start = [v for k, vs in values.items() if "start_time" in k for v in vs]
    names = [v for k, vs in values.items() if k.endswith("name") for v in vs]
    # the first trial's start_ns (2019-05-03 09:00 UTC) replaces the time of writing
    first = min(t.params["start_ns"] for t in session.trials.values())
    assert start[-1] == [first]
    assert names and names[-1] == ["V01 / 2019-05-03_right"]
