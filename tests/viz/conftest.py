"""A two-trial Session built directly from the pipeline.store dataclasses, and its analysis doc."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.store import ScopeTrace, Session, Trial

DT = 0.1
START_NS = 1_556_874_000_000_000_000  # 2019-05-03 09:00 UTC
GAP_S = 75.0


def _trial(tid, kind, *, n, start_ns, target, scope, events):
    t = np.round(np.arange(n) * DT, 6)
    on = (t >= 1.0) & (t < (6.0 if kind == "open_loop" else n * DT - 1.0))
    angle = 10.0 + np.where(t > 1.5, 20.0 * (1 - np.exp(-(t - 1.5) / 0.9)), 0.0)
    angle[7] = np.nan  # the log may carry an unreadable sample
    command = np.where(on, np.clip((t - 1.0) * 10, 0, 60), 0.0)
    params = {"muscles": "q", "controller": None if kind == "open_loop" else {"type": "pi", "kc": 2.1, "tc": 3.2},
              "target_deg": target, "antagonist_ratio": 0.0, "start_ns": start_ns,
              "end_ns": start_ns + int(t[-1] * 1e9)}
    envelope = pd.DataFrame({"muscle": ["quadriceps"] * 40, "t_s": 1.0 + np.arange(40) * 0.02,
                             "vpp": np.linspace(5, 60, 40)})
    return Trial(
        id=tid, kind=kind, params=params,
        angle=pd.DataFrame({"t_s": t, "angle_deg": angle, "raw": np.round(angle * 10)}),
        command=pd.DataFrame({"t_s": t, "agonist_vpp": command, "antagonist_vpp": 0.05 * command,
                              "on": on}),
        setpoint=pd.DataFrame({"t_s": t, "target_deg": np.full(n, target if target else 0.0)})
        if target else pd.DataFrame({"t_s": np.array([], float), "target_deg": np.array([], float)}),
        envelope=envelope, scope=scope, events=events,
    )


def make_session() -> Session:
    scope_ol = {"CH1": ScopeTrace(t0_s=0.5, dt_s=0.001, unit="V", samples=np.sin(np.arange(2500) / 7.0)),
                "CH2": ScopeTrace(t0_s=0.5, dt_s=0.002, unit="V",
                                  samples=np.repeat([-1.0, 1.0], 600) * np.tile([1, -1], 600),
                                  peak_detect=True)}
    ev = [{"t_s": 0.0, "level": 2, "name": "trial", "message": "trial start", "file": "", "line": 0},
          {"t_s": 1.0, "level": 2, "name": "stim", "message": "stimulation on", "file": "", "line": 0},
          {"t_s": 3.0, "level": 3, "name": "ol.csv", "message": "row 31: gap of 0.3 s", "file": "ol.csv", "line": 31}]
    trials = {
        "ol": _trial("ol", "open_loop", n=100, start_ns=START_NS, target=None, scope=scope_ol, events=ev),
        "t01": _trial("t01", "closed_loop", n=150, start_ns=START_NS + int(GAP_S * 1e9), target=30.0,
                      scope={}, events=ev[:2]),
    }
    meta = {"volunteer": "V01", "session": "2019-05-03_right", "date": "2019-05-03", "side": "right",
            "joint": "knee", "condition": "tetraplegic", "stimulator": {"max_vpp": 242.0},
            "tool_version": "0.1.0"}
    return Session(path=Path("/nonexistent/V01/2019-05-03_right.mcap"), metadata=meta,
                   trials=trials, attachments=("ol.csv",))


def make_doc() -> dict:
    t = np.round(np.arange(-1.0, 12.0 + DT / 2, DT), 6)
    y = np.where(t > 0.5, 20 * (1 - np.exp(-(t - 0.5) / 0.9)), 0.0)

    def trial(tid, kind, metrics, replay):
        traj = {"t_s": t.tolist(), "angle_deg": y.tolist(), "smoothed_deg": y.tolist(),
                "command_vpp": np.clip(t, 0, None).tolist()}
        if replay:
            traj["replay_deg"] = (0.9 * y).tolist()
            traj["recommended_deg"] = (1.1 * y).tolist()
        return {"trial": tid, "kind": kind, "stim_on_s": 1.0, "target_deg": 30.0 if replay else None,
                "metrics": metrics, "trajectory": traj}

    return {"volunteer": "V01", "session": "2019-05-03_right", "trials": [
        trial("ol", "open_loop", {"emd_s": 0.5, "ppm_s": None, "settling_s": None,
                                  "baseline_deg": 10.0, "reasons": {}}, False),
        trial("t01", "closed_loop", {"emd_s": 0.6, "ppm_s": 2.9, "settling_s": None,
                                     "reasons": {"settling_s": "never settles"}}, True),
    ]}


@pytest.fixture
def session():
    return make_session()


@pytest.fixture
def doc():
    return make_doc()
