"""Read a session MCAP back into pandas: the one type every analysis stage sees.

Analysis never opens raw files: it reads the MCAP written by :mod:`pipeline.ingest.writer`
(DESIGN.md section 4), so a session recorded elsewhere as MCAP with the same topics is analysed
the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class ScopeTrace:
    """One raw oscilloscope channel on the trial clock.

    Attributes
    ----------
    t0_s : float
        Trial-clock time of the first sample (capture time + alignment offset), seconds.
    dt_s : float
        Sample interval, seconds (for peak-detect captures, between distinct timestamps).
    unit : str
        Vertical unit.
    samples : ndarray of shape (n_values,)
        Values exactly as in the file (two per timestamp for peak-detect captures).
    peak_detect : bool
        True when ``samples`` holds (min, max) pairs.
    """

    t0_s: float
    dt_s: float
    unit: str
    samples: np.ndarray
    peak_detect: bool = False


@dataclass(frozen=True)
class Trial:
    """One trial of a session.

    Attributes
    ----------
    id : str
        Trial id from the manifest (``ol``, ``t01``).
    kind : str
        ``open_loop`` or ``closed_loop``.
    params : dict
        The ``trial:<id>`` metadata record, decoded: ``muscles``, ``controller`` (dict),
        ``target_deg`` (float or None), ``antagonist_ratio``, ``start_ns``, ``end_ns``,
        ``alignment_offset_s``, ``alignment_residual``, ``files``.
    angle : DataFrame
        Columns ``t_s``, ``angle_deg``, ``raw`` (ADC count or NaN): one row per log row.
    command : DataFrame
        Columns ``t_s``, ``agonist_vpp``, ``antagonist_vpp``, ``on`` (bool).
    setpoint : DataFrame
        Columns ``t_s``, ``target_deg``.
    envelope : DataFrame
        Measured peak-to-peak amplitude per burst, long format: columns ``muscle``, ``t_s``,
        ``vpp`` (empty when the trial has no capture).
    scope : dict of str to ScopeTrace
        Raw captures keyed by channel name (``CH1``, ``C1``).
    events : list of dict
        ``/events`` messages: ``t_s``, ``level``, ``name``, ``message``.
    """

    id: str
    kind: str
    params: dict
    angle: pd.DataFrame
    command: pd.DataFrame
    setpoint: pd.DataFrame
    envelope: pd.DataFrame
    scope: dict[str, ScopeTrace] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)

    @property
    def target_deg(self) -> float | None:
        return self.params.get("target_deg")

    @property
    def muscles(self) -> str:
        return self.params.get("muscles", "")

    @property
    def controller(self) -> dict:
        return self.params.get("controller") or {}

    @property
    def log_period_s(self) -> float:
        """Median interval between log rows, seconds."""
        t = self.angle["t_s"].to_numpy()
        return float(np.median(np.diff(t))) if t.size > 1 else float("nan")


@dataclass(frozen=True)
class Session:
    """One session read from its MCAP.

    Attributes
    ----------
    path : Path
        The MCAP file.
    metadata : dict
        The ``session`` metadata record, decoded (volunteer, date, side, joint, condition,
        stimulator settings, tool version, session name).
    trials : dict of str to Trial
        In manifest order.
    attachments : tuple of str
        Names of the raw files attached to the MCAP.
    """

    path: Path
    metadata: dict
    trials: dict[str, Trial]
    attachments: tuple[str, ...] = ()

    @property
    def volunteer(self) -> str:
        return self.metadata["volunteer"]

    @property
    def name(self) -> str:
        return self.metadata.get("session", self.path.stem)


def read_session(path: str | Path) -> Session:
    """Read one session MCAP into a :class:`Session`.

    Parameters
    ----------
    path : str or Path
        ``OUT/mcap/<volunteer>/<session>.mcap``.
    """
    raise NotImplementedError("read_session is being written (issue 2)")
