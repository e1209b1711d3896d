"""Exceptions and warnings shared by every stage.

Every error that reaches ``run.json`` renders as ``file:line: message`` (or ``file: key: message``
for manifests), so a researcher can open the file at the right place.
"""

from __future__ import annotations

from pathlib import Path

#: Longest message an error keeps, characters: a message quotes at most short excerpts of a file,
#: so a longer one would be file content (binary garbage) dumped into ``run.json``.
MAX_MESSAGE_CHARS = 600


def _bounded(message: str) -> str:
    """``message`` cut to :data:`MAX_MESSAGE_CHARS` (idempotent, so pickling keeps it)."""
    if len(message) <= MAX_MESSAGE_CHARS + 40:
        return message
    return f"{message[:MAX_MESSAGE_CHARS]}... (message of {len(message)} characters cut)"


class PipelineError(Exception):
    """Base class of the errors this package raises on bad input."""


class FormatError(PipelineError, ValueError):
    """A data file does not follow its format.

    Parameters
    ----------
    path : str or Path
        The file that is wrong.
    line : int or None
        1-based line number in that file, or None when the problem is the whole file.
    message : str
        What was found and what was expected.
    """

    def __init__(self, path: str | Path, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.message = _bounded(str(message))
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        return f"{where}: {self.message}"

    def __reduce__(self):
        return (type(self), (self.path, self.line, self.message))


class ManifestError(PipelineError, ValueError):
    """A ``session.toml`` (or ``volunteer.toml``) is invalid.

    Parameters
    ----------
    path : str or Path
        The manifest file.
    key : str or None
        Dotted key path (``trials[1].scope.format``), or None for file-level problems.
    message : str
        What was found and what was expected.
    """

    def __init__(self, path: str | Path, key: str | None, message: str):
        self.path = str(path)
        self.key = key
        self.message = _bounded(str(message))
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.path if self.key is None else f"{self.path}: {self.key}"
        return f"{where}: {self.message}"

    def __reduce__(self):
        return (type(self), (self.path, self.key, self.message))


class PipelineWarning(UserWarning):
    """A data-quality warning (silent channel, poor alignment, poorly exciting input...).

    The test suite turns these into errors (``-W error::pipeline.errors.PipelineWarning``), so a
    test that expects one must say so with ``pytest.warns``.
    """
