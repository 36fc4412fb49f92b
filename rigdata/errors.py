"""Errors that the CLI turns into a clear message and a non-zero exit (never a traceback)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["RigdataError", "InputError", "StageError"]


class RigdataError(Exception):
    """Base class. ``exit_code`` is what the CLI exits with."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class InputError(RigdataError):
    """Bad user input: a missing/corrupt file, a bad manifest, a schema violation."""


class StageError(RigdataError):
    """A stage could not produce a trustworthy result (e.g. SfM registered too few views)."""
