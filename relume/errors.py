"""Errors that explain themselves: what is wrong, where (file and line) and the fix.

Every error a user can fix derives from :class:`UserError`; the command line prints its message
and exits with status 2. Anything else is a bug in relume: exit status 1 with the traceback.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Something the user must fix: the capture, the configuration, an option or an output
    path. The command line prints the message as it is and exits with status 2."""


def _explain(problem: str, path: str | None, line: int | None, fix: str | None) -> str:
    """``PATH, line N: problem`` followed by ``fix: ...`` on its own line."""
    where = ""
    if path is not None:
        where = path + (f", line {line}" if line is not None else "") + ": "
    return where + problem + (f"\n  fix: {fix}" if fix else "")


class CaptureError(UserError, ValueError):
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
        super().__init__(_explain(problem, self.path, line, fix))


class ModelError(UserError, ValueError):
    """A relighting model cannot be used with this capture (e.g. PTM on a full sphere)."""


class ConfigError(UserError, ValueError):
    """A configuration value or file is not valid. The message names the key, the value and
    what is allowed (and the file, when the value came from one)."""


class OptionError(UserError, ValueError):
    """A command-line option (or the equivalent API argument) has a value that cannot be used;
    the message names the option and an example of a valid value."""


class OutputError(UserError, OSError):
    """An output cannot be written where it was asked for: it exists (and ``overwrite`` was not
    given), its folder cannot be created, permission is denied, the disk is full. The message
    names the path, the reason and the fix. Also an :class:`OSError`, so ``except OSError``
    still catches a write that failed."""

    def __init__(self, problem: str, path: str | Path | None = None,
                 fix: str | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else str(path)
        self.fix = fix
        super().__init__(_explain(problem, self.path, None, fix))
