"""Outputs: refuse to destroy what exists, and say why a path cannot be written.

Every command checks its outputs with :func:`check_output` before any work, so a run that could
not write its result fails at once rather than after an hour of synthesis. An existing **empty**
folder is accepted as a folder output (the user made it for the result); a non-empty folder or
an existing file is replaced only with ``overwrite``.

The operating system's refusals while writing (permission denied, read-only file system, disk
full, a file where a folder should be) are the user's to fix: :func:`writing` turns them into an
:class:`~relume.errors.OutputError` naming the output. Any other ``OSError``, and any ``OSError``
raised while relume reads files it wrote itself, stays what it is: a bug.
"""

from __future__ import annotations

import errno
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Literal

from relume.errors import OutputError, UserError

OVERWRITE_FIX = "choose a new path or pass --overwrite"

# errno -> the fix for an output the operating system refuses to write
_FIXES = {
    "EACCES": "choose a folder you can write to",
    "EPERM": "choose a folder you can write to",
    "EROFS": "the file system is read-only: choose a folder on a writable disk",
    "ENOSPC": "free some disk space, or write to another disk",
    "EDQUOT": "free some of your disk quota, or write to another disk",
    "EFBIG": "write to a file system that allows larger files",
    "ENOTDIR": "a part of the path is a file, not a folder: choose another path",
    "EISDIR": "a folder is in the way: choose another path",
    "EEXIST": OVERWRITE_FIX,
    "ENAMETOOLONG": "choose a shorter path",
}
OUTPUT_FIXES = {getattr(errno, name): fix for name, fix in _FIXES.items() if hasattr(errno, name)}


def check_output(path: str | Path, overwrite: bool = False,
                 what: Literal["folder", "file"] = "folder") -> Path:
    """Refuse an output that would replace something without ``overwrite``, or that cannot be
    written, before any work is done.

    Parameters
    ----------
    path : the output folder (``what="folder"``: an RTI folder, a zarr store, a map folder) or
        file (``what="file"``: an image, a JSON report).
    overwrite : allow replacing an existing output (a non-empty folder or a file).
    what : the kind of output ``path`` is.

    Raises
    ------
    OutputError
        ``path`` exists (a file, or a folder that is not empty) and ``overwrite`` is False; a
        file output is a folder; or the nearest existing folder above ``path`` is a file or is
        not writable.
    """
    path = Path(path)
    if what == "file" and path.is_dir():
        raise OutputError("is a folder, so a file cannot be written there", path,
                          fix="give a file name (e.g. -o out/relit.png)")
    if path.exists() and not overwrite and not (what == "folder" and _is_empty_folder(path)):
        raise OutputError("output already exists", path, fix=OVERWRITE_FIX)
    _check_writable(path)
    return path


def _is_empty_folder(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _check_writable(path: Path) -> None:
    """The nearest existing folder above ``path`` must be a folder relume can write in (the
    output and its temporary sibling are created there)."""
    existing = path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise OutputError(f"cannot be created: {existing} is a file, not a folder", path,
                          fix=OUTPUT_FIXES[errno.ENOTDIR])
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"cannot be created: no permission to write in {existing} (or it is "
                          "read-only)", path, fix=OUTPUT_FIXES[errno.EACCES])


def output_error(exc: OSError, path: str | Path) -> OutputError | None:
    """The :class:`OutputError` for the operating system's refusal ``exc`` to write the output
    ``path``, or None when ``exc`` is not such a refusal (then it is a bug, not the user's)."""
    if isinstance(exc, UserError) or exc.errno not in OUTPUT_FIXES:
        return None
    return OutputError(f"cannot write ({exc.strerror})", path, fix=OUTPUT_FIXES[exc.errno])


@contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Context: an ``OSError`` that means ``path`` cannot be written becomes an
    :class:`OutputError` naming ``path``; every other exception passes unchanged."""
    try:
        yield
    except OSError as exc:
        error = output_error(exc, path)
        if error is None:
            raise
        raise error from exc
