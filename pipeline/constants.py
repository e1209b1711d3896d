"""Facts every stage shares, written once: MCAP topics and metadata keys, muscle codes, defaults.

The session MCAP (DESIGN.md section 4) is the contract between ingest and analysis, so its topic
names and metadata keys live here and both sides import them. The trial ``muscles`` codes of
``session.toml`` (DESIGN.md section 3) say which muscles a trial stimulates, agonist first; the
manifest schema's enum, the silent-channel rule of the ingest, the agonist of a trial and the
report's spelled-out names are all read from :data:`MUSCLE_CODES`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ANGLE_LIMIT_DEG",
    "COHORTS",
    "DEFAULT_BURST_HZ",
    "DEFAULT_COLUMNS",
    "DEFAULT_MAX_VPP",
    "DEFAULT_PULSE_US",
    "DEFAULT_STIMULATOR",
    "KNOWN_MUSCLES",
    "MCAP_SCHEMA",
    "MUSCLE_CODES",
    "SESSION_RECORD",
    "SESSION_STRING_KEYS",
    "SOUZA2019_COHORTS",
    "STIMULATED",
    "TOPIC_ANGLE",
    "TOPIC_COMMAND",
    "TOPIC_EVENTS",
    "TOPIC_SETPOINT",
    "TRIAL_LIMIT_S",
    "TRIAL_RECORD_PREFIX",
    "TRIAL_STRING_KEYS",
    "VOLTAGE_LIMIT_V",
    "MuscleCode",
    "agonist_channel",
    "envelope_muscle",
    "envelope_topic",
    "normalise_muscle",
    "scope_channel_name",
    "scope_topic",
    "topic_part",
    "trial_record",
]

# ----------------------------------------------------------------------------- simulated cohorts
#: The cohorts ``fes simulate --cohort`` writes (:func:`pipeline.simulate.simulate_cohort`); here,
#: not in the simulator, so that the command line names them without importing it.
COHORTS = ("souza2019", "souza2019-trials", "example", "elbow")
#: The cohorts of the source's protocol, which take a control law (``--law``): the twin with its
#: legs calibrated per leg, and with a leg per trial (docs/simulation.md, "A leg per trial").
SOUZA2019_COHORTS = ("souza2019", "souza2019-trials")

# ----------------------------------------------------------------------------- logs
#: Log column names used when ``[log_format].columns`` omits a key (the simulator writes these).
DEFAULT_COLUMNS = {
    "time": "t_s",
    "angle": "angle_deg",
    "command": "command_vpp",
    "setpoint": "setpoint_deg",
    "antagonist": "antagonist_vpp",
    "stim": "stim",
}

# ----------------------------------------------------------------------------- plausibility
#: Largest joint angle or setpoint a log may hold, degrees: beyond a full turn a value is not an
#: angle but a typing or export error (a 1e300 cell would overflow the identification).
ANGLE_LIMIT_DEG = 360.0
#: Largest voltage (command or oscilloscope sample) a file may hold, volts (the stimulator's own
#: limit is 242 Vpp; a 10x probe shows at most a few hundred volts).
VOLTAGE_LIMIT_V = 1e4
#: Longest trial, and largest time a log or capture may hold, seconds (one day).
TRIAL_LIMIT_S = 86400.0

# ----------------------------------------------------------------------------- stimulator
#: Stimulator output limit when ``[stimulator].max_vpp`` is not given, volts peak-to-peak (the
#: stimulator of the source works, souza2019; DESIGN.md section 3).
DEFAULT_MAX_VPP = 242.0
#: Burst (envelope) frequency when ``[stimulator].burst_hz`` is not given, Hz.
DEFAULT_BURST_HZ = 50.0
#: Pulse width when ``[stimulator].pulse_us`` is not given, microseconds.
DEFAULT_PULSE_US = 300.0
#: ``[stimulator]`` defaults, filled in by :func:`pipeline.session.read_manifest`.
DEFAULT_STIMULATOR = {"max_vpp": DEFAULT_MAX_VPP, "burst_hz": DEFAULT_BURST_HZ,
                      "pulse_us": DEFAULT_PULSE_US}


# ----------------------------------------------------------------------------- muscles
@dataclass(frozen=True)
class MuscleCode:
    """One trial ``muscles`` code of ``session.toml``.

    Attributes
    ----------
    code : str
        As written in the manifest (``q+i``).
    stimulated : tuple of str
        The muscles the trial stimulates, agonist first (``("quadriceps", "hamstrings")``).
    label : str
        Spelled out for headings (``quadriceps + hamstrings``).
    """

    code: str
    stimulated: tuple[str, ...]
    label: str

    @property
    def agonist(self) -> str:
        """The muscle that drives the joint angle (the first stimulated one)."""
        return self.stimulated[0]


#: Every trial ``muscles`` code ("i": isquiotibiais, the hamstrings), in manifest-schema order.
MUSCLE_CODES: dict[str, MuscleCode] = {c.code: c for c in (
    MuscleCode("q", ("quadriceps",), "quadriceps"),
    MuscleCode("q+i", ("quadriceps", "hamstrings"), "quadriceps + hamstrings"),
    MuscleCode("biceps", ("biceps",), "biceps"),
    MuscleCode("triceps", ("triceps",), "triceps"),
    MuscleCode("biceps+triceps", ("biceps", "triceps"), "biceps + triceps"),
)}
#: Muscles stimulated per ``muscles`` code, agonist first.
STIMULATED: dict[str, tuple[str, ...]] = {c: m.stimulated for c, m in MUSCLE_CODES.items()}
#: Every muscle some code stimulates.
KNOWN_MUSCLES = frozenset(m for group in STIMULATED.values() for m in group)


def normalise_muscle(name: str) -> str:
    """Return a channel's muscle name as compared with :data:`KNOWN_MUSCLES` (blanks, case ignored)."""
    return name.strip().lower()


def agonist_channel(code: str, channels: dict[str, str]) -> tuple[str | None, str | None]:
    """Find the scope channel that records a trial's agonist.

    Parameters
    ----------
    code : str
        The trial's ``muscles`` code.
    channels : dict of str to str
        Channel name (``C1``) -> muscle, as in the manifest's ``scope.channels``.

    Returns
    -------
    channel : str or None
        The first channel whose muscle is the code's agonist; None when none is.
    reason : str or None
        Why ``channel`` is None (None when it is not).
    """
    if code not in MUSCLE_CODES:
        return None, f"unknown muscles code {code!r} (known: {', '.join(MUSCLE_CODES)})"
    agonist = MUSCLE_CODES[code].agonist
    for channel, muscle in channels.items():
        if normalise_muscle(str(muscle)) == agonist:
            return channel, None
    if not channels:
        return None, "the trial has no scope channel"
    return None, (f"no scope channel records the agonist {agonist!r} of muscles {code!r} "
                  f"(channels: {', '.join(f'{c} = {m!r}' for c, m in channels.items())})")


# ----------------------------------------------------------------------------- MCAP layout
#: ``schema`` value of the ``session`` metadata record.
MCAP_SCHEMA = "fes-mcap/1"
#: One message per log row: ``t_s, angle_deg, raw``.
TOPIC_ANGLE = "/joint/angle"
#: One message per log row: ``t_s, agonist_vpp, antagonist_vpp, on``.
TOPIC_COMMAND = "/stim/command"
#: One message per log row: ``t_s, target_deg``.
TOPIC_SETPOINT = "/controller/setpoint"
#: foxglove.Log messages: trial start/end, stimulation on/off, warnings.
TOPIC_EVENTS = "/events"
_ENVELOPE = re.compile(r"^/stim/(?P<muscle>[^/]+)/vpp$")
_SCOPE = re.compile(r"^/scope/(?P<channel>[^/]+)$")

#: Name of the session's metadata record.
SESSION_RECORD = "session"
#: Prefix of a trial's metadata record (``trial:<id>``).
TRIAL_RECORD_PREFIX = "trial:"
#: Keys of the ``session`` metadata record stored as plain strings; every other value is JSON.
SESSION_STRING_KEYS = frozenset({"schema", "volunteer", "session", "date", "side", "joint",
                                 "condition", "tool_version"})
#: Keys of a ``trial:<id>`` metadata record stored as plain strings; every other value is JSON.
TRIAL_STRING_KEYS = frozenset({"id", "kind", "muscles", "log_file", "scope_file", "scope_format",
                               "capture_format", "alignment_method", "antagonist_source",
                               "setpoint_source"})


def trial_record(trial_id: str) -> str:
    """Name of the metadata record of trial ``trial_id``."""
    return TRIAL_RECORD_PREFIX + trial_id


def topic_part(name: str) -> str:
    """Return a channel or muscle name usable as one topic level (``/`` and spaces replaced)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def envelope_topic(muscle: str) -> str:
    """Topic of the measured burst amplitudes of ``muscle`` (``/stim/quadriceps/vpp``)."""
    return f"/stim/{topic_part(muscle)}/vpp"


def scope_topic(channel: str) -> str:
    """Topic of the raw samples of scope channel ``channel`` (``/scope/C1``)."""
    return f"/scope/{topic_part(channel)}"


def envelope_muscle(topic: str) -> str | None:
    """Return the muscle of an envelope topic, or None when ``topic`` is not one."""
    m = _ENVELOPE.match(topic)
    return m["muscle"] if m else None


def scope_channel_name(topic: str) -> str | None:
    """Return the channel of a raw scope topic, or None when ``topic`` is not one."""
    m = _SCOPE.match(topic)
    return m["channel"] if m else None
