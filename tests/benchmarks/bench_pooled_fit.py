"""A pooled fit of a four-trial session against the four single-trial fits, side by side.

Four trials of one synthetic session (a 5 s open-loop step and three 30 s closed-loop trials,
50 ms rows, the simulator's noise and ADC step), second order plus delay and first order: ours
fits them together (``fit_pooled``: one discretisation per evaluation shared by the trials), the
baseline fits each trial alone with the same function. Target: pooled / sum of singles <= 2.

Run with ``make bench`` or ``python tests/benchmarks/bench_pooled_fit.py``. Prints, never asserts a
time.
"""

from __future__ import annotations

from _util import wall_time

from pipeline.identify.plant import SecondOrderPlant
from pipeline.identify.pooled import fit_pooled
from pipeline.identify.synthetic import simulate_sessions

REPEATS = 3


def run() -> dict:
    plant = SecondOrderPlant(0.35, 2.2, 0.5, 0.27)
    session = simulate_sessions([plant], seed=7, closed_loop=((1.5, 0.45, 30.0),
                                                              (1.2, 0.45, 25.0),
                                                              (1.8, 0.45, 35.0)))[0]
    out = {}
    for model in ("first_order", "second_order"):
        t_pooled, fit = wall_time(lambda m=model: fit_pooled(session, m), REPEATS)
        t_single, _ = wall_time(lambda m=model: [fit_pooled([e], m) for e in session], REPEATS)
        out[model] = {"pooled_s": t_pooled, "singles_s": t_single, "ratio": t_pooled / t_single,
                      "fit_pct": fit.fit_pct}
    return out


def test_bench_pooled_fit():
    for model, r in run().items():
        print(f"\npooled {model} fit of 4 trials: {r['pooled_s'] * 1e3:.0f} ms; 4 single fits "
              f"{r['singles_s'] * 1e3:.0f} ms; ratio {r['ratio']:.2f} (target <= 2); pooled "
              f"fit {r['fit_pct']:.1f} %")


if __name__ == "__main__":
    test_bench_pooled_fit()
