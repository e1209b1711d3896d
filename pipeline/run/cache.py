"""Content hashing and per-stage cache records for the runner.

The cache follows MNE-BIDS-Pipeline's ``ConditionalStepMemory`` (STYLE.md section 2.6): the key of
one stage of one session is the SHA-256 of the stage name, the package version, the stage's own
config slice and the SHA-256 of every input file's bytes. Execution settings (``--jobs``,
``--executor``, ``--quiet``) never enter it. On a hit the outputs are re-hashed and the stage runs
again if one is missing or no longer has the bytes it was written with. Every decision carries a
human-readable reason, which the runner logs and stores in ``run.json``.

Records are small JSON files written atomically, always *after* the outputs they describe have
been renamed into place, so a run killed at any point leaves either a valid record or a stale one
that the next run detects.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from pipeline._io import atomic_write_text

_CHUNK_BYTES = 1 << 20
# (resolved path) -> ((size, mtime_ns, inode), sha256): saves re-reading a file twice in one process
# (an MCAP is the output of ingest and the input of analyze and rerun).
_HASH_MEMO: dict[str, tuple[tuple[int, int, int], str]] = {}

def sha256_file(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, memoised on (size, mtime, inode) within this process."""
    path = Path(path)
    st = path.stat()
    stamp = (st.st_size, st.st_mtime_ns, st.st_ino)
    key = str(path.resolve())
    memo = _HASH_MEMO.get(key)
    if memo is not None and memo[0] == stamp:
        return memo[1]
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK_BYTES):
            h.update(chunk)
    digest = h.hexdigest()
    _HASH_MEMO[key] = (stamp, digest)
    return digest


def sha256_json(obj) -> str:
    """SHA-256 of the canonical JSON of ``obj`` (sorted keys, no whitespace)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class MissingInput(FileNotFoundError):
    """A declared input of a stage does not exist (an earlier stage has not run or failed)."""


@dataclass(frozen=True)
class Decision:
    """Whether one stage must run, and why.

    Attributes
    ----------
    run : bool
        True when the stage must (re)compute its outputs.
    reason : str
        Why it runs or is skipped (logged and stored in ``run.json``).
    key : str
        The cache key (SHA-256 hex) of this stage's inputs, config slice and version.
    inputs : dict of str to str
        Input name -> SHA-256 of its bytes.
    error : str or None
        On a skip: the data error this stage raised before on exactly these inputs (see
        :meth:`StageMemory.save_failure`); the stage is then failed again without running.
    previous_outputs : tuple of Path
        The outputs the last record lists (removed when a new run no longer writes them).
    warnings : tuple of str
        On a skip: the warnings the stage raised when it ran (carried into ``run.json``).
    facts : dict or None
        On a skip: what the worker returned when it ran (e.g. the trials it could not analyse).
    """

    run: bool
    reason: str
    key: str
    inputs: dict
    error: str | None = None
    previous_outputs: tuple[Path, ...] = ()
    warnings: tuple[str, ...] = ()
    facts: dict | None = None


class StageMemory:
    """The cache record of one stage for one session (or for the cohort).

    Parameters
    ----------
    record_path : Path
        ``OUT/.cache/.../<stage>.json``.
    stage : str
        Stage name.
    version : str
        Package version; a different version invalidates every record.
    """

    def __init__(self, record_path: Path, *, stage: str, version: str):
        self.record_path = Path(record_path)
        self.stage = stage
        self.version = version

    def _load(self) -> dict | None:
        # Any unreadable record (missing, corrupt, or a path the OS refuses) is "no record".
        try:
            with open(self.record_path, encoding="utf-8") as fh:
                record = json.load(fh)
        except (OSError, ValueError):
            return None
        return record if isinstance(record, dict) else None

    def recorded_outputs(self) -> list[Path]:
        """Return the output paths of the current record (none when there is no readable record)."""
        record = self._load() or {}
        paths = record.get("output_paths", {})
        return [Path(p) for p in paths.values()] if isinstance(paths, dict) else []

    def check(self, in_files: dict, config: dict, out_files: dict, *, force: bool,
              dynamic_dir: Path | None = None) -> Decision:
        """Decide whether the stage runs.

        Parameters
        ----------
        in_files : dict of str to Path
            Declared inputs (name -> existing file).
        config : dict
            The stage's config slice (JSON-serialisable).
        out_files : dict of str to Path
            Declared outputs (name -> final path).
        force : bool
            Run regardless of the record (``--force``).
        dynamic_dir : Path, optional
            The stage may also write outputs named by the data in this folder: the record's
            extra outputs (inside it) are verified too.
        """
        missing = sorted(name for name, p in in_files.items() if not Path(p).is_file())
        if missing:
            raise MissingInput(
                f"stage {self.stage}: input file(s) missing: "
                + ", ".join(str(in_files[name]) for name in missing)
                + " (written by an earlier stage: run fes run ROOT --out OUT, or the stage "
                "that writes it, first)")
        inputs = {name: sha256_file(p) for name, p in sorted(in_files.items())}
        key = sha256_json(
            {"stage": self.stage, "version": self.version, "config": config, "inputs": inputs}
        )

        record = self._load()
        previous = tuple(self.recorded_outputs()) if record is not None else ()

        def decide(run: bool, reason: str) -> Decision:
            return Decision(run=run, reason=reason, key=key, inputs=inputs,
                            previous_outputs=previous)

        if force:
            return decide(True, "forced (--force)")
        if record is None:
            return decide(True, "no cache record (first run)")
        if record.get("key") != key:
            return decide(True, self._why_changed(record, config, inputs))
        if record.get("error") is not None:
            return Decision(run=False, key=key, inputs=inputs, error=record["error"],
                            reason="failed before on the same inputs, config and version")
        recorded_outputs = record.get("outputs", {})
        recorded_paths = record.get("output_paths", {})
        if dynamic_dir is not None:
            extra = {name: Path(recorded_paths.get(name, "")) for name in recorded_outputs
                     if name not in out_files}
            if any(p.parent != Path(dynamic_dir) for p in extra.values()):
                return decide(True, "the output folder changed")
            out_files = {**out_files, **extra}
        if set(recorded_outputs) != set(out_files):
            return decide(True, "the set of outputs changed")
        for name, path in sorted(out_files.items()):
            if not Path(path).is_file():
                return decide(True, f"output {name} missing ({path})")
            if sha256_file(path) != recorded_outputs[name]:
                return decide(True, f"output {name} changed since it was written ({path})")
        return Decision(run=False, key=key, inputs=inputs, previous_outputs=previous,
                        reason="cache hit: inputs, config and version unchanged, outputs verified",
                        warnings=tuple(record.get("warnings") or ()),
                        facts=record.get("facts") or None)

    def _why_changed(self, record: dict, config: dict, inputs: dict) -> str:
        reasons = []
        if record.get("version") != self.version:
            reasons.append(f"version changed ({record.get('version')} -> {self.version})")
        old_config = record.get("config")
        if sha256_json(old_config) != sha256_json(config):
            if isinstance(old_config, dict):
                keys = sorted(
                    k for k in set(old_config) | set(config)
                    if sha256_json(old_config.get(k)) != sha256_json(config.get(k))
                )
                reasons.append("config changed (" + ", ".join(keys) + ")")
            else:
                reasons.append("config changed")
        old_inputs = record.get("inputs", {})
        changed = sorted(k for k in set(old_inputs) | set(inputs)
                         if old_inputs.get(k) != inputs.get(k))
        if changed:
            more = f" and {len(changed) - 5} more" if len(changed) > 5 else ""
            shown = ", ".join(changed[:5]) + more
            reasons.append(f"inputs changed ({shown})")
        return "; ".join(reasons) or "cache key changed"

    def save(self, decision: Decision, config: dict, out_files: dict, *, seconds: float,
             warnings: list[str] | tuple[str, ...] = (), facts: dict | None = None) -> None:
        """Record a successful run (call after every output was renamed into place).

        ``warnings`` and ``facts`` (what the worker returned) are replayed on a cache hit.
        """
        record = {
            "stage": self.stage,
            "version": self.version,
            "key": decision.key,
            "config": config,
            "inputs": decision.inputs,
            "outputs": {name: sha256_file(p) for name, p in sorted(out_files.items())},
            "output_paths": {name: str(p) for name, p in sorted(out_files.items())},
            "seconds": round(seconds, 3),
            # when the outputs were made (the reports' provenance; not part of the key)
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "warnings": list(warnings),
            "facts": facts,
        }
        self._write(record)

    def save_failure(self, decision: Decision, config: dict, error: str) -> None:
        """Record a data error (bad input file): rerunning on the same bytes cannot succeed."""
        record = {"stage": self.stage, "version": self.version, "key": decision.key,
                  "config": config, "inputs": decision.inputs, "error": error}
        self._write(record)

    def _write(self, record: dict) -> None:
        text = json.dumps(record, indent=1, sort_keys=True, default=str)
        atomic_write_text(self.record_path, text + "\n")

    def forget(self) -> None:
        """Delete the record (the outputs it described are gone or stale)."""
        with contextlib.suppress(OSError, ValueError):  # an unusable path holds no record
            self.record_path.unlink(missing_ok=True)
