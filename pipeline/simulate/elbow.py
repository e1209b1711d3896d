"""Elbow variant: the second-order-plus-delay plants of Barbosa (2014), biceps and triceps.

``barbosa2014-elbow.md`` identifies the arm as a black box from stimulation current (mA) to elbow
angle (deg): ``H(s) = b e^{-tau s} / (a2 s^2 + a1 s + a0)`` (printed, non-monic coefficients, Tables
1-3). The stimulator here controls a voltage, so the current is ``vpp / 2 / load_kohm`` (peak
current into the electrode load). Below ``i_th_ma`` nothing moves (recruitment threshold); the
triceps subtracts ``triceps_gain`` times its own effective current; fatigue scales the biceps
input like the knee's. Runs in :func:`pipeline.simulate.engine.run_batch` like the knee.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["BARBOSA_PLANTS", "ElbowParams", "ElbowBatch"]

# (current mA, subject) -> (b, a2, a1, a0), as printed in Barbosa (2014) Tables 1-3
BARBOSA_PLANTS = {
    (36, 1): (0.019, 0.43, 0.13, 0.01), (36, 2): (0.018, 0.53, 0.07, 0.02),
    (36, 3): (0.013, 0.46, 0.29, 0.007), (40, 1): (0.016, 0.43, 0.12, 0.01),
    (40, 2): (0.016, 0.52, 0.06, 0.013), (40, 3): (0.017, 0.33, 0.1, 0.001),
    (50, 1): (0.018, 0.43, 0.11, 0.013), (50, 2): (0.019, 0.43, 0.13, 0.014),
    (50, 3): (0.012, 0.33, 0.09, 0.005),
}


@dataclass(frozen=True)
class ElbowParams:
    """One arm: Barbosa plant coefficients (input mA, output deg), delay, threshold, load.

    Attributes
    ----------
    b, a2, a1, a0 : float
        ``H(s) = b / (a2 s^2 + a1 s + a0)``; DC gain ``b/a0`` deg/mA.
    delay_s : float
        Dead time (Table 4: 0.2-0.5 s).
    i_th_ma : float
        Current below which the biceps does not respond, mA.
    load_kohm : float
        Electrode-skin load converting Vpp to peak current.
    triceps_gain : float
        Triceps effect per effective mA, relative to the biceps.
    """

    b: float = 0.019
    a2: float = 0.43
    a1: float = 0.13
    a0: float = 0.01
    delay_s: float = 0.3
    i_th_ma: float = 10.0
    load_kohm: float = 1.0
    triceps_gain: float = 0.8

    @classmethod
    def from_barbosa(cls, current_ma: int, subject: int, **kw) -> ElbowParams:
        """Build the arm of one Barbosa 2014 plant (``BARBOSA_PLANTS`` key), extra fields in ``kw``."""
        b, a2, a1, a0 = BARBOSA_PLANTS[(current_ma, subject)]
        return cls(b=b, a2=a2, a1=a1, a0=a0, **kw)

    @property
    def dc_gain_deg_per_ma(self) -> float:
        """Static gain b / a0, deg per mA."""
        return self.b / self.a0

    @property
    def wn_rad_s(self) -> float:
        """Natural frequency sqrt(a0 / a2), rad/s."""
        return math.sqrt(self.a0 / self.a2)

    @property
    def zeta(self) -> float:
        """Damping ratio a1 / (2 sqrt(a2 a0))."""
        return self.a1 / (2 * math.sqrt(self.a2 * self.a0))

    def to_dict(self) -> dict:
        """Return the fields as a plain dict (JSON-ready)."""
        return asdict(self)


class ElbowBatch:
    """Batched elbow plant (state: angle above rest in degrees and its rate)."""

    def __init__(self, arms: list[ElbowParams]):
        def col(name):
            return np.array([getattr(p, name) for p in arms], float)

        self.arms = tuple(arms)
        self.b, self.a2, self.a1, self.a0 = col("b"), col("a2"), col("a1"), col("a0")
        self.i_th = col("i_th_ma")
        self.load = col("load_kohm")
        self.k_tri = col("triceps_gain")
        self.y = np.zeros(len(arms))
        self.v = np.zeros(len(arms))

    def angle_deg(self) -> np.ndarray:
        """Angle above rest per arm, degrees."""
        return self.y.copy()

    def drive(self, agonist_vpp, antagonist_vpp, fatigue):
        """Effective currents (mA above threshold) of biceps and triceps."""
        i_b = np.maximum(agonist_vpp / 2 / self.load - self.i_th, 0.0) * fatigue
        i_t = np.maximum(antagonist_vpp / 2 / self.load - self.i_th, 0.0) * self.k_tri
        return i_b, i_t

    def step(self, drive_b, drive_t, dt_s: float) -> None:
        """Advance every arm by ``dt_s`` seconds (semi-implicit Euler) under the two drives."""
        acc = (self.b * (drive_b - drive_t) - self.a1 * self.v - self.a0 * self.y) / self.a2
        self.v = self.v + dt_s * acc
        self.y = self.y + dt_s * self.v
