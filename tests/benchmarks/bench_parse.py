"""Parsing throughput: ``read_rohde_schwarz_csv`` against generic CSV number splitters.

A 1,000,000-row Rohde & Schwarz peak-detect CSV (two channels, ~40 MB) is generated into a temp
folder; our reader (header check, dialect sniffing, peak-detect pairing, time rebuild, line
diagnostics on failure) is timed against the faster of ``pandas.read_csv(engine="c")`` and
``pyarrow.csv.read_csv`` on the same file, which only split numbers. Target: ratio >= 0.5.

Run with ``make bench`` or ``python tests/benchmarks/bench_parse.py``. Prints, never asserts a
time.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from _util import wall_time

N_ROWS = 1_000_000
REPEATS = 3


def write_rs_peak_detect(path: Path, n_rows: int = N_ROWS, seed: int = 0) -> None:
    """Write an R&S peak-detect capture: two rows per timestamp, min/max in random order."""
    rng = np.random.default_rng(seed)
    n_times = n_rows // 2
    t = np.repeat(-0.6 + 1.2 * np.arange(n_times) / (n_times - 1), 2)
    base = 5.0 * np.sin(2 * np.pi * 50 * t)
    c1 = base + rng.uniform(-0.4, 0.4, n_rows)
    c2 = 0.05 * base + rng.uniform(-0.02, 0.02, n_rows)
    with open(path, "w", newline="\n") as fh:
        fh.write("in s,C1 in V,C2 in V\n")
        np.savetxt(fh, np.column_stack((t, c1, c2)), fmt=("%.5E", "%.6E", "%.5E"), delimiter=",")


def run(n_rows: int = N_ROWS) -> dict:
    """Generate the file, time each parser, return MB/s figures and the ratio."""
    import pandas as pd
    import pyarrow.csv as pacsv

    from pipeline.ingest.rohde_schwarz import read_rohde_schwarz_csv

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rs_peak_1M.csv"
        write_rs_peak_detect(path, n_rows)
        mb = path.stat().st_size / 1e6
        capture = read_rohde_schwarz_csv(path)
        assert capture.peak_detect and capture.n_times == n_rows // 2
        ours, _ = wall_time(lambda: read_rohde_schwarz_csv(path), REPEATS)
        pandas_s, _ = wall_time(lambda: pd.read_csv(path, engine="c").to_numpy(), REPEATS)
        arrow_s, _ = wall_time(lambda: pacsv.read_csv(path), REPEATS)
    baseline, name = min((pandas_s, "pandas.read_csv(engine='c')"), (arrow_s, "pyarrow.csv.read_csv"))
    result = {"mb": mb, "ours_mb_s": mb / ours, "pandas_mb_s": mb / pandas_s,
              "pyarrow_mb_s": mb / arrow_s, "baseline": name, "ratio": baseline / ours}
    print(f"\nR&S CSV, {n_rows:,} rows, {mb:.1f} MB (best of {REPEATS}):")
    print(f"  read_rohde_schwarz_csv      {result['ours_mb_s']:7.1f} MB/s")
    print(f"  pandas.read_csv(engine='c') {result['pandas_mb_s']:7.1f} MB/s")
    print(f"  pyarrow.csv.read_csv        {result['pyarrow_mb_s']:7.1f} MB/s")
    print(f"  ratio vs {name}: {result['ratio']:.2f}x (target >= 0.5x)")
    return result


def test_bench_parse_rohde_schwarz():
    result = run()
    assert result["ratio"] > 0  # a number was measured; no timed assertion (COMMON.md)


if __name__ == "__main__":
    run()
