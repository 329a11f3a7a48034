"""Errors that explain themselves: what is wrong, where (file and line) and the fix."""

from __future__ import annotations

from pathlib import Path


class CaptureError(ValueError):
    """A capture (light file, images, store) cannot be used as it is.

    The message names the file, the line where there is one, what is wrong and how to fix it,
    so the CLI can print it as it is and exit non-zero.
    """

    def __init__(self, problem: str, path: str | Path | None = None, line: int | None = None,
                 fix: str | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else str(path)
        self.line = line
        self.fix = fix
        where = ""
        if self.path is not None:
            where = self.path + (f", line {line}" if line is not None else "") + ": "
        message = where + problem
        if fix:
            message += f"\n  fix: {fix}"
        super().__init__(message)


class ModelError(ValueError):
    """A relighting model cannot be used with this capture (e.g. PTM on a full sphere)."""
