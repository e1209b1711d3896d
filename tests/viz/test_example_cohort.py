"""Rerun recordings of the example cohort (datasets/example) through the real ingest and analyze."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import rerun.chunk as rc

from pipeline.viz.rerun import write_session_recording

REL = "/analysis/angle_from_baseline"


@pytest.fixture(scope="module")
def recordings(example_analyzed):
    out, analyzed = example_analyzed
    made = []
    for session, doc in analyzed:
        rrd = write_session_recording(
            session, doc, out / "rerun" / session.volunteer / f"{session.name}.rrd")
        made.append((session, doc, rrd))
    return made


def test_rerun_verify_each_recording(recordings, tmp_path):
    cli = Path(sys.executable).with_name("rerun")
    env = {**os.environ, "HOME": str(tmp_path)}
    for _, _, rrd in recordings:
        proc = subprocess.run([str(cli), "rrd", "verify", str(rrd)], capture_output=True, text=True,
                              timeout=120, env=env)
        assert proc.returncode == 0, proc.stderr


def test_entities_and_samples_per_series(recordings):
    for session, doc, rrd in recordings:
        rows = {}
        for chunk in rc.RrdReader(rrd).store().stream():
            if not chunk.is_static:
                rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        trials = list(session.trials.values())
        assert rows["/joint/angle/raw"] == sum(len(t.angle) for t in trials)
        assert rows["/stim/command/agonist"] == sum(len(t.command) for t in trials)
        assert rows["/joint/angle/setpoint"] == sum(len(t.setpoint) for t in trials)
        muscles = {m for t in trials for m in t.envelope["muscle"]}
        for muscle in muscles:
            assert rows[f"/stim/measured/{muscle}"] == sum(
                int((t.envelope["muscle"] == muscle).sum()) for t in trials)
        channels = {c for t in trials for c in t.scope}
        for channel in channels:
            expected = sum(t.scope[channel].samples.size // (2 if t.scope[channel].peak_detect else 1)
                           for t in trials if channel in t.scope)
            assert rows[f"/scope/{channel}"] == expected, channel
        n_traj = sum(len(t["trajectory"]["t_s"]) for t in doc["trials"])
        assert rows[f"{REL}/smoothed"] == n_traj
        assert rows["/joint/angle/smoothed"] == n_traj
        closed = [t for t in doc["trials"] if t["kind"] == "closed_loop"]
        assert rows[f"{REL}/replay_recorded"] == sum(
            len(t["trajectory"]["replay_deg"]) for t in closed if t["trajectory"].get("replay_deg"))
        assert rows[f"{REL}/markers/stim_onset"] == len(doc["trials"])
        for name, key in (("first_passage", "ppm_s"), ("settling_held", "settling_held_s"),
                          ("settling", "settling_s")):
            assert rows.get(f"{REL}/markers/{name}", 0) == sum(
                t["metrics"][key] is not None for t in doc["trials"]), name
