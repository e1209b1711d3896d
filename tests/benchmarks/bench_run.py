"""End-to-end ``fes run`` on 48 and 96 sessions (12 and 24 volunteers of 4 sessions each).

The sessions are those of the simulated souza2019 cohort (16 sessions), dealt out four to a
volunteer under new names, so doubling the sessions doubles the volunteers (issue 11: the report
stage used to grow with the volunteers: 196 s in all for 96 sessions, of which the cohort stages
85 s). Prints, per size: cold and warm wall time, the cohort stages' share of the cold run (from
run.json), the per-session stages' seconds, peak resident memory per process (psutil), and the
ratio of the 96-session run to the 48-session one (target <= 2: doubling the volunteers at most
doubles the run; cohort stages <= 10 % of the run).

Baseline side by side: with ``FES_BENCH_BASELINE=/path/to/an/older/checkout`` the same runs are
made with that checkout's code first (its package on ``PYTHONPATH``) and the ratios printed.
No timed assertions: the figures are printed for the report (``make bench``). A cold run of 96
sessions takes minutes on a 2-core machine, hence the benchmark's own timeout below.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from pipeline.session import discover_sessions

# FES_BENCH_SESSIONS="16,32" runs smaller sizes (a loaded machine); the second doubles the first.
SESSIONS = tuple(int(v) for v in os.environ.get("FES_BENCH_SESSIONS", "48,96").split(","))
PER_VOLUNTEER = 4
BASELINE = os.environ.get("FES_BENCH_BASELINE")


def _fes(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def _deal_cohort(base: Path, root: Path, n: int) -> int:
    """``n`` sessions dealt from ``base``, PER_VOLUNTEER to a new volunteer; returns volunteers."""
    folders = discover_sessions(base)
    for k in range(n):
        folder = Path(folders[k % len(folders)])
        volunteer = f"B{k // PER_VOLUNTEER:02d}"
        target = root / volunteer / f"s{k % PER_VOLUNTEER}_{folder.name}"
        shutil.copytree(folder, target)
        toml = target / "session.toml"
        toml.write_text(re.sub(r'(?m)^volunteer\s*=\s*".*"$', f'volunteer = "{volunteer}"',
                               toml.read_text(encoding="utf-8")), encoding="utf-8")
    return -(-n // PER_VOLUNTEER)


def _timed_run(cmd: list[str], code_dir: str | None = None
               ) -> tuple[float, int, dict[int, int], int]:
    """Wall time, exit status, peak RSS per process (bytes) and the pid of the fes process."""
    peaks: dict[int, int] = {}
    env = {**os.environ, "MPLBACKEND": "Agg"}
    if code_dir is not None:
        env["PYTHONPATH"] = code_dir
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env)
    root = psutil.Process(proc.pid)
    done = threading.Event()

    def sample():
        while not done.is_set():
            try:
                procs = [root, *root.children(recursive=True)]
            except psutil.NoSuchProcess:
                return
            for p in procs:
                try:
                    peaks[p.pid] = max(peaks.get(p.pid, 0), p.memory_info().rss)
                except psutil.NoSuchProcess:
                    pass
            done.wait(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, err = proc.communicate()
    seconds = time.perf_counter() - t0
    done.set()
    sampler.join()
    if proc.returncode != 0:
        print(err[-3000:])
    return seconds, proc.returncode, peaks, proc.pid


def _cohort_seconds(out: Path) -> tuple[float, float]:
    """(cohort stages, per-session stages summed over sessions) seconds from run.json."""
    record = json.loads((out / "run.json").read_text())
    cohort = sum(c.get("seconds") or 0.0 for c in record.get("cohort", {}).values())
    session = sum(sum(s["stages"].values()) for s in record["sessions"])
    return cohort, session


def _measure(root: Path, out: Path, code_dir: str | None) -> dict:
    cmd = _fes("run", str(root), "--out", str(out), "--quiet")
    load_before = os.getloadavg()[0]
    cold, code, peaks, main_pid = _timed_run(cmd, code_dir)
    cohort_s, session_s = _cohort_seconds(out)
    warm, code_warm, _, _ = _timed_run(cmd, code_dir)
    record = json.loads((out / "run.json").read_text())
    return {
        "cold": cold, "warm": warm, "cohort_s": cohort_s, "session_s": session_s,
        "exit": f"{code}/{code_warm}",
        "warm_ran": sum(e["action"] == "ran" for s in record["sessions"] for e in s["log"]),
        "main_mb": peaks.get(main_pid, 0) / 2**20,
        "worker_mb": max((v for k, v in peaks.items() if k != main_pid), default=0) / 2**20,
        # The machine is shared: the load average says how much other work ran meanwhile.
        "load": max(load_before, os.getloadavg()[0]),
    }


@pytest.mark.timeout(3600)
def test_bench_run(tmp_path):
    base = tmp_path / "souza2019"
    t0 = time.perf_counter()
    subprocess.run(_fes("simulate", "--cohort", "souza2019", "--out", str(base), "--seed", "0",
                        "-q"), check=True)
    print(f"\nsimulate souza2019: {time.perf_counter() - t0:.1f} s; {os.cpu_count()} CPUs")
    codes = ([("baseline", BASELINE)] if BASELINE else []) + [("this", None)]
    rows = []
    for n in SESSIONS:
        root = tmp_path / f"n{n}"
        volunteers = _deal_cohort(base, root, n)
        for label, code_dir in codes:
            m = _measure(root, tmp_path / f"out_{label}_{n}", code_dir)
            rows.append((label, n, volunteers, m))
    print("code      sessions  volunteers  cold_s  cohort_s  cohort_%  session_stage_s  "
          "warm_s  warm_ran  main_MB  worker_MB  exit  load")
    for label, n, volunteers, m in rows:
        print(f"{label:<8}  {n:>8}  {volunteers:>10}  {m['cold']:>6.1f}  {m['cohort_s']:>8.1f}  "
              f"{100 * m['cohort_s'] / m['cold']:>7.0f}%  {m['session_s']:>15.1f}  "
              f"{m['warm']:>6.2f}  {m['warm_ran']:>8}  {m['main_mb']:>7.0f}  "
              f"{m['worker_mb']:>9.0f}  {m['exit']:>4}  {m['load']:>4.1f}")
    by = {(label, n): m for label, n, _, m in rows}
    for label, _ in codes:
        small, large = by[(label, SESSIONS[0])], by[(label, SESSIONS[1])]
        print(f"{label}: {SESSIONS[1]} vs {SESSIONS[0]} sessions (volunteers doubled): cold "
              f"ratio {large['cold'] / small['cold']:.2f} (target <= 2), cohort stages "
              f"ratio {large['cohort_s'] / max(small['cohort_s'], 1e-9):.2f}")
    if BASELINE:
        for n in SESSIONS:
            print(f"{n} sessions: this / baseline cold {by[('this', n)]['cold'] / by[('baseline', n)]['cold']:.2f}, "
                  f"cohort stages {by[('this', n)]['cohort_s'] / by[('baseline', n)]['cohort_s']:.2f}")
