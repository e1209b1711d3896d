"""Which sessions a run processes, and which outputs in ``OUT`` no longer belong to any.

:func:`plan_from_root` reads every manifest under ``ROOT`` (a bad one becomes a failed session,
never an exception); :func:`plan_from_out` lists the MCAP files already in ``OUT/mcap``.
:func:`orphans` finds what ``OUT`` holds for sessions that are no longer in ``ROOT``, so that
``OUT`` mirrors ``ROOT`` (and ``fes report`` cannot bring a removed session back).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from pipeline._io import is_temp_name
from pipeline.errors import ManifestError
from pipeline.run.cache import sha256_file, sha256_json
from pipeline.run.record import SessionResult, StageLogEntry, describe_error


@dataclass(frozen=True)
class SessionTask:
    """Everything a worker needs to process one session (picklable).

    Attributes
    ----------
    out : Path
        The output root.
    volunteer, session : str
        Output names.
    path : Path
        Session folder, or MCAP file when starting from ``OUT``.
    manifest : SessionManifest or None
        Parsed manifest (None when starting from an MCAP).
    stages : tuple of str
        Session stages to run, in order.
    slices : dict of str to dict
        Each stage's config slice (``Stage.stage_config`` of the run's parameters).
    force : bool
        Ignore the cache.
    registry : mapping of str to Stage, or None
        Stage implementations; None means :data:`pipeline.run.stages.STAGES`.
    dry : bool
        Only check the cache (used by the parent to avoid starting workers for nothing).
    """

    out: Path
    volunteer: str
    session: str
    path: Path
    manifest: object | None
    stages: tuple[str, ...]
    slices: dict
    force: bool = False
    registry: Mapping | None = None
    dry: bool = False


class UnreadableFolderError(OSError):
    """A folder under ROOT that could not be listed: a session in it would be lost silently."""

    def __init__(self, folder: Path, reason: str):
        super().__init__(f"{folder}: cannot list this folder ({reason}); a session in it would "
                         "be skipped: fix its permissions (chmod u+rx) and run again")


def _failed_manifest(folder: Path, exc: Exception) -> SessionResult:
    error, frames = describe_error(exc)
    toml = folder / "session.toml"
    try:
        toml_hash = sha256_json({"session.toml": sha256_file(toml)})
    except OSError:
        toml_hash = None
    return SessionResult(
        volunteer=folder.parent.name, session=folder.name, path=str(folder), status="failed",
        error=error, traceback=frames or None, input_hash=toml_hash,
        log=[StageLogEntry("manifest", "failed", error, 0.0).to_dict()],
    )


def plan_from_root(root: Path) -> tuple[list[dict], list[SessionResult]]:
    """Read every manifest under ``root``: session descriptions, and failures for bad manifests.

    Nothing a manifest holds raises: any error becomes that session's failed result.
    """
    from pipeline.session import read_manifest, scan_sessions

    planned: list[dict] = []
    failed: list[SessionResult] = []
    seen: dict[tuple[str, str], Path] = {}
    scan = scan_sessions(root)
    for folder, reason in scan.unreadable:
        failed.append(_failed_manifest(folder, UnreadableFolderError(folder, reason)))
    for folder in scan.folders:
        folder = Path(folder)
        try:
            # read_manifest checks that the volunteer id and folder name can name outputs
            manifest = read_manifest(folder)
            name = manifest.name
            key = (manifest.volunteer, name)
            if key in seen:
                raise ManifestError(
                    manifest.path, "volunteer",
                    f"session {manifest.volunteer}/{name} also defined by {seen[key]}; output "
                    "names must be unique (rename one folder)",
                )
            seen[key] = folder
            planned.append({"volunteer": manifest.volunteer, "session": name, "path": folder,
                            "manifest": manifest})
        except Exception as exc:
            failed.append(_failed_manifest(folder, exc))
    return planned, failed


def plan_from_out(out: Path) -> list[dict]:
    """Sessions already ingested: ``OUT/mcap/<volunteer>/<session>.mcap``."""
    from pipeline.session import _name_problem  # the manifest's one naming rule

    return [
        {"volunteer": p.parent.name, "session": p.stem, "path": p, "manifest": None}
        for p in sorted((out / "mcap").glob("*/*.mcap"))
        if not is_temp_name(p.name) and _name_problem(p.parent.name) is None
        and _name_problem(p.stem) is None
    ]


def output_kinds(registry: Mapping, out: Path) -> tuple[str, ...]:
    """Return the per-session output folders of the session stages (``OUT/<kind>/<v>/<s>.*``)."""
    from pipeline.run.stages import SessionContext

    probe = SessionContext(out, "volunteer", "session", out)
    kinds = []
    for stage in registry.values():
        if stage.scope == "session":
            for path in stage.outputs(probe).values():
                kind = Path(path).relative_to(out).parts[0]
                kinds += [kind] if kind not in kinds else []
    return tuple(kinds)


def orphans(out: Path, keep: set[tuple[str, str]], kinds: tuple[str, ...]) -> list[Path]:
    """List the outputs and cache records under ``out`` of sessions not in ``keep`` (sorted).

    ``keep`` holds ``(volunteer, session)`` pairs; a session output is
    ``OUT/<kind>/<volunteer>/<session>.<ext>`` for each of ``kinds`` and its records
    ``OUT/.cache/sessions/<volunteer>/<session>/``.
    """
    found = []
    for kind in kinds:
        for path in (out / kind).glob("*/*"):
            if (path.is_file() and not is_temp_name(path.name)
                    and (path.parent.name, path.stem) not in keep):
                found.append(path)
    records = out / ".cache" / "sessions"
    for folder in records.glob("*/*"):
        if folder.is_dir() and (folder.parent.name, folder.name) not in keep:
            found.extend(p for p in folder.iterdir() if p.is_file())
    return sorted(found)


def prune_empty_dirs(out: Path, kinds: tuple[str, ...]) -> None:
    """Remove empty per-volunteer folders (left by removed or failed sessions)."""
    for top in (*kinds, ".cache/sessions"):
        base = out / top
        if not base.is_dir():
            continue
        for dirpath, _, _ in sorted(os.walk(base), key=lambda d: -len(d[0])):
            if Path(dirpath) != base and not os.listdir(dirpath):
                os.rmdir(dirpath)
