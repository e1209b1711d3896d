"""End-to-end ``fes run`` on the souza2019 cohort: cold, warm, and 1x/2x/4x copies of the cohort.

Prints seconds per session and how the cost grows with the number of sessions, and the peak
resident memory of every process of the run (the main process and each worker), sampled with
psutil. Targets (issue 8): cold < 60 s, warm < 2 s, growth linear within 10 %, < 1 GB per worker.
No timed assertions: the figures are printed for the report (``make bench``).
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

from pipeline.session import discover_sessions, read_manifest

SCALES = (1, 2, 4)


def _fes(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def _copy_cohort(base: Path, root: Path, copies: int) -> int:
    """``copies`` copies of every session of ``base`` under new volunteer names; returns count."""
    n = 0
    for folder in discover_sessions(base):
        manifest = read_manifest(folder)
        for c in range(copies):
            volunteer = manifest.volunteer if c == 0 else f"{manifest.volunteer}c{c}"
            target = root / volunteer / folder.name
            shutil.copytree(folder, target)
            toml = target / "session.toml"
            toml.write_text(re.sub(r'(?m)^volunteer\s*=\s*".*"$', f'volunteer = "{volunteer}"',
                                   toml.read_text(encoding="utf-8")), encoding="utf-8")
            volunteer_toml = folder.parent / "volunteer.toml"
            if volunteer_toml.is_file() and not (target.parent / "volunteer.toml").exists():
                shutil.copy(volunteer_toml, target.parent / "volunteer.toml")
            n += 1
    return n


def _timed_run(cmd: list[str]) -> tuple[float, int, dict[int, int], int]:
    """Wall time, exit status, peak RSS per process (bytes) and the pid of the fes process."""
    peaks: dict[int, int] = {}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "MPLBACKEND": "Agg"})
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


def test_bench_run(tmp_path):
    base = tmp_path / "souza2019"
    t0 = time.perf_counter()
    subprocess.run(_fes("simulate", "--cohort", "souza2019", "--out", str(base), "-q"), check=True)
    print(f"\nsimulate souza2019: {time.perf_counter() - t0:.1f} s")
    n_trials = sum(len(read_manifest(f).trials) for f in discover_sessions(base))

    rows = []
    for scale in SCALES:
        root = tmp_path / f"x{scale}"
        n = _copy_cohort(base, root, scale)
        out = tmp_path / f"out{scale}"
        cmd = _fes("run", str(root), "--out", str(out), "--quiet")
        load_before = os.getloadavg()[0]
        cold, code, peaks, main_pid = _timed_run(cmd)
        # Best of two warm runs: the first one after the other engineers changed any module
        # also recomputes the config slices (importing the analysis stack, ~1.5 s).
        warm, code_warm, _, _ = min((_timed_run(cmd) for _ in range(2)), key=lambda r: r[0])
        # The machine is shared: the load average says how much other work ran meanwhile, and a
        # warm run that still ran stages (the code changed in between) is not a warm figure.
        load = max(load_before, os.getloadavg()[0])
        record = json.loads((out / "run.json").read_text())
        warm_ran = sum(e["action"] == "ran" for s in record["sessions"] for e in s["log"])
        workers = len(peaks) - 1  # children: pool workers (and multiprocessing's resource tracker)
        worker_peak = max((v for k, v in peaks.items() if k != main_pid), default=0)
        rows.append((scale, n, cold, warm, peaks.get(main_pid, 0), worker_peak, workers, code,
                     code_warm, warm_ran, load))

    print(f"souza2019: {rows[0][1]} sessions, {n_trials} trials; {os.cpu_count()} CPUs")
    print("scale  sessions  cold_s  cold_s/session  warm_s  warm_ran  main_MB  worker_peak_MB  "
          "procs  exit  load")
    for scale, n, cold, warm, main_rss, worker_rss, workers, code, code_warm, ran, load in rows:
        print(f"{scale:>4}x  {n:>8}  {cold:>6.1f}  {cold / n:>14.2f}  {warm:>6.2f}  {ran:>8}  "
              f"{main_rss / 2**20:>7.0f}  {worker_rss / 2**20:>14.0f}  {workers:>5}  "
              f"{code}/{code_warm}  {load:>4.1f}")
    cold1, n1 = rows[0][2], rows[0][1]
    for scale, n, cold, *_ in rows[1:]:
        per_session_ratio = (cold / n) / (cold1 / n1)
        print(f"growth {scale}x vs 1x: cost per session ratio {per_session_ratio:.2f} "
              f"(1.00 = proportional; below 1 when a fixed start-up cost is spread wider)")
    # Linear growth = a constant marginal cost per added session (plus a fixed start-up cost).
    marginals = [(b[2] - a[2]) / (b[1] - a[1]) for a, b in zip(rows[:-1], rows[1:], strict=True)]
    print("marginal s/session between consecutive scales: "
          + ", ".join(f"{m:.2f}" for m in marginals)
          + f" (spread {max(marginals) / min(marginals) - 1:.0%}); "
          f"fixed cost {rows[0][2] - marginals[0] * rows[0][1]:.1f} s")
