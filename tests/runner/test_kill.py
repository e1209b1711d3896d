"""The kill test (issue 13): SIGKILL ``fes run`` at random points, 20 times, then a clean run.

The outputs must then be byte-identical to those of a run never killed (the Rerun recordings
compared through their decoded contents: row ids and the recording's start time are fresh in
every recording; the report pages with their provenance's clock times and stage durations
masked, since the pages say when and how long the stages that made them ran, as run.json does),
and no temporary file may remain anywhere under OUT.

One session of the example cohort with its open-loop and first closed-loop trial keeps a cold
run short. Kill points are drawn (fixed seed) over the reference run's own duration, so the
test scales with the machine's load; each killed run resumes from what the earlier ones
completed, so later kills land in later stages.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline._io import is_temp_name

KILLS = 20


def _canonical(value):
    if isinstance(value, float) and math.isnan(value):
        return "NaN"
    if isinstance(value, list):
        return [_canonical(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


def _decoded_rrd(path: Path) -> list[str]:
    import rerun.chunk as rc

    chunks = []
    for chunk in rc.RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        columns = {name: _canonical(batch.column(name).to_pylist()) for name in batch.schema.names
                   if not name.endswith("RowId") and name != "RecordingInfo:start_time"}
        chunks.append(json.dumps([chunk.entity_path, chunk.is_static, columns], sort_keys=True,
                                 default=str))
    return sorted(chunks)


_CLOCK = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:\.\d+)?(?:[+-]\d\d:\d\d|Z)?")
_DURATION = re.compile(rb"\b(ingest|analyze|rerun|figures|tables|report) \d+(?:\.\d+)? s\b")


def _page(data: bytes) -> bytes:
    """A report page with the provenance's clock times and stage durations masked."""
    return _DURATION.sub(rb"\1 <s> s", _CLOCK.sub(b"<time>", data))


def _outputs(out: Path) -> dict[str, object]:
    """Every output under OUT (not run.json's timings, not the lock or the cache records)."""
    found = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if not path.is_file() or rel in ("run.json", ".lock") or rel.startswith(".cache/"):
            continue
        if path.suffix == ".rrd":
            found[rel] = _decoded_rrd(path)
        elif path.suffix == ".html":
            found[rel] = _page(path.read_bytes())
        else:
            found[rel] = path.read_bytes()
    return found


def _cmd(root: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", "run", str(root), "--out", str(out),
            "--jobs", "2", "--quiet"]


# About 7 cold runs' worth of wall time: ~60 s on a quiet 2-core machine, minutes under load.
@pytest.mark.timeout(1800)
def test_twenty_kills_then_a_clean_run_give_the_outputs_of_a_run_never_killed(
        tmp_path, small_example):
    root = small_example
    env = {**os.environ, "MPLBACKEND": "Agg"}
    t0 = time.perf_counter()
    ref = subprocess.run(_cmd(root, tmp_path / "ref"), env=env, capture_output=True, text=True,
                         timeout=600)
    ref_seconds = time.perf_counter() - t0
    assert ref.returncode == 0, ref.stderr
    expected = _outputs(tmp_path / "ref")
    assert any(name.endswith(".rrd") for name in expected)

    out = tmp_path / "out"
    rng = np.random.default_rng(20261217)
    kills = finished = 0
    t_kills = time.perf_counter()
    while kills < KILLS:
        delay = rng.uniform(0.05, 0.5) * ref_seconds
        proc = subprocess.Popen(_cmd(root, out), env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=delay)
            finished += 1  # done before its kill point: start the next cycle from scratch
            shutil.rmtree(out)
            assert finished < KILLS, "the runs finish before their kill points"
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the run and any worker processes
            proc.wait()
            kills += 1
    print(f"reference run {ref_seconds:.1f} s; {KILLS} kills in {time.perf_counter() - t_kills:.1f} s"
          f" ({finished} runs finished before their kill point)")
    final = subprocess.run(_cmd(root, out), env=env, capture_output=True, text=True, timeout=600)
    assert final.returncode == 0, final.stderr
    assert not [p for p in out.rglob("*") if is_temp_name(p.name)]
    got = _outputs(out)
    assert sorted(got) == sorted(expected)
    for name, value in expected.items():
        assert got[name] == value, name


@pytest.mark.parametrize("name", ["..S.tmp12.mcap.34.tmp", "..S.tmp12.tmp34.mcap",
                                  ".S.mcap.34.tmp"])
def test_the_temp_names_of_issue_13_are_recognised(name):
    # The first is the nested name the 0.1.0 writers made (finding 7), the second the one scheme
    # used now, the third a 0.1.0 writer's own temporary: the cleaner removes them all.
    assert is_temp_name(name)
