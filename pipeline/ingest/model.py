"""The objects the format readers return (one type per kind of file)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ControllerLog:
    """One controller log, parsed; every data row of the file is kept, in file order.

    Attributes
    ----------
    path : Path
        The file read.
    t_s : ndarray of shape (n_rows,)
        Time from trial start, seconds.
    angle_deg : ndarray of shape (n_rows,)
        Joint angle in degrees (converted from ADC counts when the log holds counts).
    angle_raw : ndarray of shape (n_rows,) or None
        The ADC count as written in the file when ``angle_unit = "counts"``, else None.
    command_vpp : ndarray of shape (n_rows,)
        Agonist amplitude the stimulator output, volts peak-to-peak.
    antagonist_vpp : ndarray of shape (n_rows,) or None
        Antagonist amplitude, Vpp, when the log has that column.
    setpoint_deg : ndarray of shape (n_rows,) or None
        Controller setpoint, degrees, when the log has that column.
    stim : ndarray of bool, shape (n_rows,) or None
        Stimulation on flag, when the log has that column.
    line : ndarray of int, shape (n_rows,)
        1-based line number of each data row in the file (for error messages downstream).
    sep, decimal : str
        The dialect that was used (sniffed or from ``[log_format]``).
    warnings : tuple of str
        Parser warnings (``file:line: message``), also written to the MCAP ``/events`` topic.
    notes : tuple of str
        How the file was read, when worth saying (the encoding ``"auto"`` fell back to), as
        ``file:line: message``; info events in ``/events``.
    """

    path: Path
    t_s: np.ndarray
    angle_deg: np.ndarray
    angle_raw: np.ndarray | None
    command_vpp: np.ndarray
    antagonist_vpp: np.ndarray | None
    setpoint_deg: np.ndarray | None
    stim: np.ndarray | None
    line: np.ndarray
    sep: str
    decimal: str
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        n = self.t_s.shape[0]
        for name in ("angle_deg", "angle_raw", "command_vpp", "antagonist_vpp", "setpoint_deg",
                     "stim", "line"):
            value = getattr(self, name)
            if value is not None and value.shape != (n,):
                raise ValueError(f"ControllerLog.{name} has shape {value.shape}, expected ({n},)")

    @property
    def n_rows(self) -> int:
        """Number of data rows."""
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class ScopeChannel:
    """One oscilloscope channel.

    Attributes
    ----------
    name : str
        Channel name as in the file (``CH1``, ``C2``).
    unit : str
        Vertical unit as in the file (``V``).
    samples : ndarray of shape (n_values,)
        Every value exactly as in the file, in file order. For peak-detect captures this holds
        two values per timestamp (``n_values == 2 * n_times``), in the order the file gives them.
    vmin, vmax : ndarray of shape (n_times,)
        Per-timestamp minimum and maximum. For a normal capture both equal ``samples``.
    """

    name: str
    unit: str
    samples: np.ndarray
    vmin: np.ndarray
    vmax: np.ndarray


@dataclass(frozen=True)
class ScopeCapture:
    """One oscilloscope export (any vendor), parsed.

    Attributes
    ----------
    path : Path
        The file read.
    format : str
        ``tektronix_legacy``, ``tektronix_resaved``, ``tektronix_new`` or ``rohde_schwarz``.
    t0_s : float
        Time of the first timestamp relative to the trigger, seconds (negative before trigger).
    dt_s : float
        Interval between consecutive timestamps, seconds (rebuilt from the header or from
        first/last time, never from rounded differences).
    n_times : int
        Number of distinct timestamps.
    peak_detect : bool
        True when each timestamp carries a (min, max) pair.
    channels : dict of str to ScopeChannel
        Keyed by channel name as in the file.
    header : dict of str to str
        Header key/value pairs as in the file (empty for Rohde & Schwarz).
    warnings : tuple of str
        Parser warnings (``file:line: message``).
    notes : tuple of str
        How the file was read, when worth saying (as :attr:`ControllerLog.notes`).
    """

    path: Path
    format: str
    t0_s: float
    dt_s: float
    n_times: int
    peak_detect: bool
    channels: dict[str, ScopeChannel]
    header: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def time_s(self) -> np.ndarray:
        """Timestamps, seconds from the trigger, shape (n_times,)."""
        return self.t0_s + self.dt_s * np.arange(self.n_times)


@dataclass(frozen=True)
class ScopeSample:
    """A small file in one oscilloscope format and dialect, and what its reader must return.

    Each registered scope format renders samples of its own layouts
    (:class:`pipeline.ingest.scope.ScopeFormat`); the conformance test writes them in every
    dialect, encoding and line end, parses them and compares.

    Attributes
    ----------
    lines : tuple of str
        The file's lines, without line ends.
    samples : dict of str to tuple of float
        Per channel, the values exactly as written (file order).
    unit : str
        Vertical unit of every channel.
    t0_s, dt_s : float
        Time of the first timestamp and the interval the reader must find, seconds.
    first_data_line : int
        1-based line of the first data row.
    numeric_field : int
        0-based index of a field that must be a number in every data row.
    sep : str
        The separator the lines use.
    """

    lines: tuple[str, ...]
    samples: dict[str, tuple[float, ...]]
    unit: str
    t0_s: float
    dt_s: float
    first_data_line: int
    numeric_field: int
    sep: str
