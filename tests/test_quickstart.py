"""The README's quick start, followed literally: the session.toml it shows, the commands it gives.

Two recordings are generated for it (an open-loop pulse and a closed-loop PI trial on a known
first-order-plus-delay plant, 0.20 deg/Vpp, 2.0 s, 0.40 s, in the pt-BR dialect the README's
manifest declares, saved as Excel does on a Brazilian Windows: Windows-1252, accented headers), then ``fes validate`` and ``fes run`` run exactly as written, in a subprocess,
and the identified plant is compared with the one that made the data.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

KP, TP, DELAY = 0.20, 2.0, 0.40  # deg/Vpp, s, s
DT = 0.05                        # log period, s
BASE = 8.0                       # resting angle, deg


def _readme_blocks(readme: Path, lang: str) -> list[str]:
    text = readme.read_text(encoding="utf-8")
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.findall(rf"```{lang}\n(.*?)```", quick, flags=re.S)


def _plant(u: np.ndarray) -> np.ndarray:
    """Exact ZOH response of KP e^{-DELAY s}/(TP s + 1) to the held commands ``u`` (DELAY = 8 DT)."""
    lag = round(DELAY / DT)
    a = np.exp(-DT / TP)
    y = np.zeros(u.size)
    for k in range(1, u.size):
        uk = u[k - 1 - lag] if k - 1 - lag >= 0 else 0.0
        y[k] = a * y[k - 1] + KP * (1 - a) * uk
    return y


def _write_log(path: Path, t, angle, command, setpoint, stim) -> None:
    rows = ["tempo_s;ângulo_graus;tensão_V;alvo_graus;estimulo"]
    rows += [f"{a:.3f};{b:.4f};{c:.2f};{d:.2f};{int(e)}".replace(".", ",")
             for a, b, c, d, e in zip(t, angle, command, setpoint, stim, strict=True)]
    path.write_bytes(("\r\n".join(rows) + "\r\n").encode("cp1252"))


def _open_loop(folder: Path, rng) -> None:
    t = np.arange(0, 12, DT)
    stim = (t >= 1.0) & (t < 9.0)
    u = np.where(stim, 100.0, 0.0)
    y = BASE + _plant(u) + rng.normal(0, 0.05, t.size)
    _write_log(folder / "ol_log.csv", t, y, u, np.zeros(t.size), stim)


def _closed_loop(folder: Path, rng, kc: float, tc: float, target: float) -> None:
    """The I-P law C(s) = Kc (Tc s + 1)/s with the set-point on the integral only (Tustin-free
    backward-Euler increments, as the source's stimulator runs it), clipped to 0..242 Vpp."""
    t = np.arange(0, 25, DT)
    on = (t >= 1.0) & (t < 23.0)
    lag, a = round(DELAY / DT), np.exp(-DT / TP)
    y, u = np.zeros(t.size), np.zeros(t.size)
    for k in range(1, t.size):
        uk = u[k - 1 - lag] if k - 1 - lag >= 0 else 0.0
        y[k] = a * y[k - 1] + KP * (1 - a) * uk
        if on[k]:
            u[k] = np.clip(u[k - 1] + kc * DT * (target - y[k]) - kc * tc * (y[k] - y[k - 1]),
                           0.0, 242.0)
    meas = BASE + y + rng.normal(0, 0.05, t.size)
    _write_log(folder / "t01_log.csv", t, meas, u, np.where(on, target, 0.0), on)


@pytest.mark.timeout(600)
def test_readme_quick_start(repo_dir, tmp_path):
    (manifest,) = _readme_blocks(repo_dir / "README.md", "toml")
    folder = tmp_path / "my-study" / "V07" / "2024-03-12_right"
    folder.mkdir(parents=True)
    (folder / "session.toml").write_text(manifest, encoding="utf-8")
    ctrl = re.search(r"kc = ([\d.]+), tc = ([\d.]+)", manifest)
    target = float(re.search(r"target_deg = ([\d.]+)", manifest).group(1))
    rng = np.random.default_rng(7)
    _open_loop(folder, rng)
    _closed_loop(folder, rng, float(ctrl.group(1)), float(ctrl.group(2)), target)

    fes = str(Path(sys.executable).with_name("fes"))
    commands = [line for block in _readme_blocks(repo_dir / "README.md", "sh")
                for line in block.splitlines() if line.startswith("fes ")]
    assert [c.split()[:2] for c in commands] == [["fes", "validate"], ["fes", "run"]], commands
    for command in commands:
        done = subprocess.run([fes, *shlex.split(command)[1:]], cwd=tmp_path, capture_output=True,
                              text=True, env={**__import__("os").environ, "MPLBACKEND": "Agg"},
                              timeout=500, check=False)
        assert done.returncode == 0, (command, done.stdout, done.stderr)
        assert "Traceback" not in done.stderr

    doc = json.loads((tmp_path / "my-study-out" / "analysis" / "V07" /
                      "2024-03-12_right.json").read_text(encoding="utf-8"))
    (ol,) = [t for t in doc["trials"] if t["trial"] == "ol"]
    fit = ol["first_order"]
    assert fit["kp_deg_per_v"] == pytest.approx(KP, rel=0.03)
    assert fit["tp_s"] == pytest.approx(TP, rel=0.05)
    assert abs(fit["delay_s"] - DELAY) <= DT
    (cl,) = [t for t in doc["trials"] if t["trial"] == "t01"]
    assert cl["metrics"]["ppm_s"] is not None  # the closed-loop trial reaches its target
    assert (tmp_path / "my-study-out" / "reports" / "index.html").is_file()
