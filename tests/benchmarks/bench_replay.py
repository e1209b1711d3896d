"""Batch replay against the one-at-a-time loop: 60 candidates x 200 plant draws on a 30 s trial.

``replay_batch`` runs every (candidate, draw) loop at once, vectorised over the batch (clip and
anti-windup elementwise). The baseline is :func:`pipeline.replay.replay` called once per pair,
the per-sample loop (itself a little faster than v0.1.0's loop: 10-13 us against 19-20 us per
sample measured side by side on this machine when it was written), so the ratio understates the
gain over today. The loop's cost per pair is constant, so it is timed on an evenly spread subset of
the pairs and scaled to all 12 000 (printed), and every timed pair is checked equal to its batch
element to 1e-9. Also times ``recommend_pi`` over the default 60-row table. Prints, never asserts
a time.

Run with ``make bench`` or ``python tests/benchmarks/bench_replay.py``.
"""

from __future__ import annotations

import numpy as np
from _util import wall_time

from pipeline.controllers import PiController
from pipeline.design.pi import design_pi
from pipeline.design.recommend import recommend_pi
from pipeline.identify.convert import first_order_to_tf
from pipeline.replay import replay, replay_batch

DT, DURATION_S, N_CAND, N_DRAWS, SUBSET, REPEATS = 0.05, 30.0, 60, 200, 240, 3
KP, TP, DELAY = 0.6, 0.9, 0.3


def _draws(rng):
    kp = KP * np.exp(rng.normal(0, 0.1, N_DRAWS))
    tp = TP * np.exp(rng.normal(0, 0.1, N_DRAWS))
    delay = np.clip(DELAY + rng.normal(0, 0.05, N_DRAWS), 0.0, None)
    return [first_order_to_tf(*p, DT, delay_mode="exact") for p in zip(kp, tp, delay, strict=True)]


def run() -> dict:
    rng = np.random.default_rng(0)
    plants = _draws(rng)
    rows = design_pi(KP, TP).rows  # the default 6 x 10 grid
    kc = np.array([r.kc for r in rows])[:, None]
    tc = np.array([r.tc for r in rows])[:, None]
    assert kc.shape[0] == N_CAND
    ref = np.full(int(round(DURATION_S / DT)), 30.0)
    kw = {"dt_s": DT, "max_vpp": 242.0}
    batch_s, res = wall_time(lambda: replay_batch(plants, PiController(kc, tc), ref, **kw),
                             REPEATS)
    pairs = [(int(i // N_DRAWS), int(i % N_DRAWS))
             for i in np.linspace(0, N_CAND * N_DRAWS - 1, SUBSET).round()]

    def loop():
        return [replay(plants[j], {"type": "pi", "kc": float(kc[i, 0]), "tc": float(tc[i, 0])},
                       ref, **kw) for i, j in pairs]
    loop_s, singles = wall_time(loop, 1)
    err = max(float(np.nanmax(np.abs(one.angle_deg - res.angle_deg[i, j])))
              for (i, j), one in zip(pairs, singles, strict=True))
    assert err < 1e-9, err
    loop_all_s = loop_s / SUBSET * N_CAND * N_DRAWS
    g = first_order_to_tf(KP, TP, DELAY, 0.1)
    rec_s, _ = wall_time(lambda: recommend_pi(g, dt_s=0.1, target_deg=30.0, duration_s=30.0,
                                              design=design_pi(KP, TP)), REPEATS)
    return {"batch_s": batch_s, "loop_subset_s": loop_s, "loop_all_s": loop_all_s,
            "ratio": loop_all_s / batch_s, "max_abs_err_deg": err, "recommend_s": rec_s,
            "samples": ref.size}


def test_bench_replay():
    r = run()
    print(f"\nreplay {N_CAND} candidates x {N_DRAWS} draws x {r['samples']} samples: batch "
          f"{r['batch_s']:.2f} s; one at a time {r['loop_subset_s']:.2f} s for {SUBSET} pairs = "
          f"{r['loop_all_s']:.1f} s for all; ratio (loop/batch) {r['ratio']:.0f}x; max |batch - "
          f"loop| {r['max_abs_err_deg']:.1e} deg; recommend_pi over 60 rows x 300 samples: "
          f"{r['recommend_s'] * 1e3:.0f} ms")


if __name__ == "__main__":
    test_bench_replay()
