"""Content hashing, atomic writes and per-stage cache records for the runner.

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

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

_CHUNK_BYTES = 1 << 20
# (resolved path) -> ((size, mtime_ns, inode), sha256): saves re-reading a file twice in one process
# (an MCAP is the output of ingest and the input of analyze and rerun).
_HASH_MEMO: dict[str, tuple[tuple[int, int, int], str]] = {}

# Temporary names: ".<stem>.tmp<pid><suffix>" beside the final file (same file system, so
# os.replace is atomic); the suffix is kept because some writers choose a format by extension.
_TEMP_RE = re.compile(r"^\..+\.tmp\d+(\.[^.]+)?$")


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


def temp_path(final: str | Path) -> Path:
    """A temporary name beside ``final``, unique to this process."""
    final = Path(final)
    return final.with_name(f".{final.stem}.tmp{os.getpid()}{final.suffix}")


def is_temp_name(name: str) -> bool:
    """True for names made by :func:`temp_path` (left behind by a killed run)."""
    return bool(_TEMP_RE.match(name))


def commit(tmp: str | Path, final: str | Path) -> None:
    """Rename a finished temporary file onto its final name (atomic on one file system)."""
    os.replace(tmp, final)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary name, so ``path`` is never partial."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text variant of :func:`atomic_write_bytes` (UTF-8, ``\\n`` line ends)."""
    atomic_write_bytes(path, text.encode("utf-8"))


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
    """

    run: bool
    reason: str
    key: str
    inputs: dict
    error: str | None = None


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
        try:
            with open(self.record_path, encoding="utf-8") as fh:
                record = json.load(fh)
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        return record if isinstance(record, dict) else None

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
            raise FileNotFoundError(
                f"stage {self.stage!r}: input file(s) missing: "
                + ", ".join(str(in_files[name]) for name in missing)
            )
        inputs = {name: sha256_file(p) for name, p in sorted(in_files.items())}
        key = sha256_json(
            {"stage": self.stage, "version": self.version, "config": config, "inputs": inputs}
        )

        def decide(run: bool, reason: str) -> Decision:
            return Decision(run=run, reason=reason, key=key, inputs=inputs)

        if force:
            return decide(True, "forced (--force)")
        record = self._load()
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
        return decide(False, "cache hit: inputs, config and version unchanged, outputs verified")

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

    def save(self, decision: Decision, config: dict, out_files: dict, *, seconds: float) -> None:
        """Record a successful run (call after every output was renamed into place)."""
        record = {
            "stage": self.stage,
            "version": self.version,
            "key": decision.key,
            "config": config,
            "inputs": decision.inputs,
            "outputs": {name: sha256_file(p) for name, p in sorted(out_files.items())},
            "output_paths": {name: str(p) for name, p in sorted(out_files.items())},
            "seconds": round(seconds, 3),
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
        self.record_path.unlink(missing_ok=True)
