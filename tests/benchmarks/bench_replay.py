"""Closed-loop replay: ``replay`` (per-sample Python loop with the stimulator's nonlinear limits)
against python-control's ``forced_response`` of the same loop as one linear system.

The linear closed loop (I-P PI on a first-order-plus-delay plant, no saturation) is what
``forced_response`` can do; ``replay`` must loop because clipping, windup and ramps make the loop
nonlinear. Both trajectories are checked equal to 1e-8. Also times ``recommend_pi`` over the
default 60-row tuning table (one session's recommendation). Prints, never asserts a time.

Run with ``make bench`` or ``python tests/benchmarks/bench_replay.py``.
"""

from __future__ import annotations

import control as ct
import numpy as np
from _util import wall_time

from pipeline.design.pi import design_pi
from pipeline.identify.convert import first_order_to_tf
from pipeline.replay import recommend_pi, replay

DT, N, KC, TC, REPEATS = 0.05, 3000, 2.0, 1.5, 5


def run() -> dict:
    g = first_order_to_tf(0.6, 0.9, 0.3, DT)
    t = np.arange(N) * DT
    ref = np.full(N, 30.0)
    ours_s, res = wall_time(lambda: replay(g, {"type": "pi", "kc": KC, "tc": TC}, ref, dt_s=DT,
                                           max_vpp=1e9, reference_before_deg=0.0), REPEATS)
    c = ct.c2d(ct.tf([KC * TC, KC], [1.0, 0.0]), DT, method="tustin")
    ci = ct.c2d(ct.tf([KC], [1.0, 0.0]), DT, method="tustin")
    base_s, y = wall_time(lambda: ct.forced_response(ct.feedback(g, c) * ci, t, ref).outputs, REPEATS)
    assert np.max(np.abs(res.angle_deg - y)) < 1e-8
    g10 = first_order_to_tf(0.6, 0.9, 0.3, 0.1)
    rec_s, _ = wall_time(lambda: recommend_pi(g10, dt_s=0.1, target_deg=30.0, duration_s=30.0,
                                              design=design_pi(0.6, 0.9)), REPEATS)
    return {"replay_s": ours_s, "forced_response_s": base_s, "ratio": base_s / ours_s,
            "recommend_s": rec_s}


def test_bench_replay():
    r = run()
    print(f"\nreplay {N} samples: {r['replay_s'] * 1e3:.1f} ms; python-control forced_response of "
          f"the linear loop: {r['forced_response_s'] * 1e3:.1f} ms; ratio (baseline/ours) "
          f"{r['ratio']:.2f}x; recommend_pi over 60 rows x 300 samples: "
          f"{r['recommend_s'] * 1e3:.0f} ms")


if __name__ == "__main__":
    test_bench_replay()
