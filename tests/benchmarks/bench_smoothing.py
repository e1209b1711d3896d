"""Kalman/RTS smoothing throughput: ``smooth_angle(method="fast")`` against filterpy.

The baseline is filterpy 2.0's ``KalmanFilter.batch_filter`` followed by ``rts_smoother`` on the
same data with the same model, q, r, prior and step-0 convention (``Fs[0] = I``, ``Qs[0] = 0``),
called directly (no wrapper of ours in its timing). Records are regularly sampled at 100 Hz
(a smoothed step train plus 0.1 deg white noise).

- 10^5 samples: both timed (best of ``REPEATS`` for ours, one filterpy run); target ratio >= 100x.
- 10^6 samples: filterpy (~3e4 samples/s) is timed on the first 10^5 samples and extrapolated
  linearly (it is a per-sample Python loop); ours is timed on all 10^6.
- Max abs difference of the smoothed angle, ours vs filterpy, on the 10^5 record.
- Peak memory of ours on 10^7 samples (tracemalloc peak of traced allocations, which includes
  NumPy's buffers; target < 2 GB).

Run with ``make bench`` or ``python tests/benchmarks/bench_smoothing.py``. Prints, never asserts
a time.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
from _util import wall_time

REPEATS = 3
DT_S = 0.01
Q = 20.0  # deg^2/s^3
R = 0.01  # deg^2


def make_record(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_S
    phase = (t % 40.0) - 5.0
    y = 30.0 * (1 - np.exp(-np.clip(phase, 0, None) / 0.8)) * (phase < 25.0)
    return t, y + rng.normal(0, np.sqrt(R), n)


def filterpy_smooth(y: np.ndarray) -> np.ndarray:
    from filterpy.kalman import KalmanFilter

    from pipeline.analysis.smoothing import _process_noise, _transition

    n = y.size
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([[y[0]], [0.0]])
    kf.P = np.diag([10.0, 100.0]) ** 2
    kf.R = np.array([[R]])
    kf.H = np.array([[1.0, 0.0]])
    F, Qm = _transition(DT_S, 2), _process_noise(DT_S, 2, Q)
    Fs = [np.eye(2)] + [F] * (n - 1)
    Qs = [np.zeros((2, 2))] + [Qm] * (n - 1)
    means, covs, _, _ = kf.batch_filter(list(y), Fs=Fs, Qs=Qs)
    xs, _, _, _ = kf.rts_smoother(means, covs, Fs=Fs, Qs=Qs)
    return xs[:, 0, 0]


def run() -> dict:
    from pipeline.analysis.smoothing import smooth_angle

    def ours(t, y):
        return smooth_angle(t, y, q=Q, r_deg2=R, method="fast")

    result = {}
    t5, y5 = make_record(10**5)
    fp5, ref5 = wall_time(lambda: filterpy_smooth(y5))
    ours5, _ = wall_time(lambda: ours(t5, y5), REPEATS)
    result["diff_deg"] = float(np.max(np.abs(ours(t5, y5).angle - ref5)))
    result["ratio_1e5"] = fp5 / ours5

    t6, y6 = make_record(10**6)
    ours6, _ = wall_time(lambda: ours(t6, y6), REPEATS)
    result["ratio_1e6"] = 10 * fp5 / ours6
    q_search6, sm = wall_time(lambda: smooth_angle(t6, y6, r_deg2=R, method="fast"))

    t7, y7 = make_record(10**7)
    tracemalloc.start()
    ours7, _ = wall_time(lambda: ours(t7, y7))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    result["peak_gb_1e7"] = peak / 1e9

    print("\nKalman CV + RTS smoothing, regular 100 Hz record, same q and r:")
    print(f"  10^5: filterpy {fp5:7.2f} s ({1e5 / fp5:9.0f} samples/s)")
    print(f"        ours     {ours5:7.4f} s ({1e5 / ours5:9.0f} samples/s)")
    print(
        f"        ratio {result['ratio_1e5']:.0f}x (target >= 100x); max |diff| "
        f"{result['diff_deg']:.2e} deg"
    )
    print(
        f"  10^6: ours {ours6:.3f} s; filterpy extrapolated from 10^5 x 10 = {10 * fp5:.1f} s; "
        f"ratio {result['ratio_1e6']:.0f}x"
    )
    print(f"        with the q search (max likelihood): {q_search6:.2f} s, q = {sm.q:.3g}")
    print(
        f"  10^7: ours {ours7:.2f} s, peak traced memory {result['peak_gb_1e7']:.2f} GB "
        "(target < 2 GB)"
    )
    return result


def test_bench_smoothing():
    result = run()
    assert result["ratio_1e5"] > 0  # a number was measured; no timed assertion (COMMON.md)


if __name__ == "__main__":
    run()
