"""Outputs: refuse to destroy what exists, never touch an input, and say why a path cannot be
written.

Every command calls :func:`check_outputs` before any work, with all its inputs and outputs, so a
run that could not write its result, or would write over its own input, fails at once rather
than after an hour of synthesis. An existing **empty** folder is accepted as a folder output
(the user made it for the result); a non-empty folder or an existing file is replaced only with
``overwrite``; an output that is, contains or lies inside an input is refused even then.

Everything a command writes besides its output lives in the output's **work folder**
``.NAME.relume-work`` beside it (:func:`work_folder`): temporary files, the resume state of
``relume upsample``, the new folder before it is renamed into place and the old one while it is
replaced. The work folder is removed after a success and after a clean failure; a crash between
the two renames of a replace leaves the old output in it, which the next check restores
(:func:`restore_interrupted_replace`).

The operating system's refusals while writing (permission denied, read-only file system, disk
full, a file where a folder should be) are the user's to fix: :func:`writing` turns them into an
:class:`~relume.errors.OutputError` naming the output. Any other ``OSError``, and any ``OSError``
raised while relume reads files it wrote itself, stays what it is: a bug.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Literal, Mapping

from relume.errors import OutputError, UserError

OVERWRITE_FIX = "choose a new path or pass --overwrite"
OVERLAP_FIX = "write the output outside the inputs (e.g. -o out/result)"
WORK_SUFFIX = ".relume-work"
OLD = "old"   # the replaced output, inside the work folder, until the new one is in place
NEW = "new"   # a folder output being written, inside the work folder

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
_LIGHT_FILES = (".lp",)
_LIGHT_FILE_NAMES = ("light_directions.txt",)


def work_folder(path: str | Path) -> Path:
    """The work folder of the output ``path``: ``.NAME.relume-work`` beside it."""
    path = Path(path)
    return path.parent / f".{path.name}{WORK_SUFFIX}"


# ---------------------------------------------------------------------------------------------
# The check every command makes before any work
# ---------------------------------------------------------------------------------------------

def check_outputs(*, folders: Iterable[str | Path | None] = (),
                  files: Iterable[str | Path | None] = (),
                  inputs: Mapping[str, str | Path | None] | None = None,
                  overwrite: bool = False, needed_bytes: int | None = None) -> None:
    """Refuse, before any work, outputs that would touch an input, replace something without
    ``overwrite``, or cannot be written.

    In order: (1) every output and its work folder (:func:`work_folder`), symlinks resolved, must
    neither be, contain nor lie inside an input, and no input may lie inside a work folder;
    (2) :func:`check_output`: an existing file or non-empty folder needs ``overwrite``, and a
    real file is created and removed where the output will be written; (3) with
    ``needed_bytes``, :func:`check_free_space`.

    Parameters
    ----------
    folders : folder outputs (an RTI folder, a zarr store, a map folder); None entries skipped.
    files : file outputs, sidecars included (``out.png`` and ``out.json``); None skipped.
    inputs : what the command reads, by the name the message uses for it (``"capture"``,
        ``"--test"``, ``"--envmap"``, ``"--config"``, ``"model"``); None values skipped. A
        capture given as its light file stands for its folder; symlinks inside an input folder
        count as inputs where they point.
    overwrite : allow replacing existing outputs (never inputs).
    needed_bytes : an estimate of what the command writes, checked against the free space
        (commands that know the size only once the capture is loaded call
        :func:`check_free_space` then, still before any work).

    Example
    -------
    >>> check_outputs(folders=[output], inputs={"capture": capture, "--config": config_file},
    ...               overwrite=overwrite)                                # doctest: +SKIP

    Raises
    ------
    OutputError
        naming the output and, for an overlap, the input.
    """
    outputs = [(Path(p), "folder") for p in folders if p is not None]
    outputs += [(Path(p), "file") for p in files if p is not None]
    named = [(name, Path(p)) for name, p in (inputs or {}).items() if p is not None]
    for path, _ in outputs:
        check_apart(path, named)
    for path, what in outputs:
        check_output(path, overwrite, what)
    if needed_bytes and outputs:
        check_free_space(outputs[0][0], needed_bytes)


def check_apart(output: Path, inputs: list[tuple[str, Path]]) -> None:
    """Refuse an ``output`` (or its work folder) that is, contains or lies inside one of the
    ``inputs`` (``(name, path)`` pairs), with symlinks resolved."""
    targets = [(output, resolved(output)), (work_folder(output), resolved(work_folder(output)))]
    for name, path in inputs:
        for input_path in input_locations(path):
            for shown, target in targets:
                relation = _relation(target, input_path)
                if relation is None and _same_file(shown, input_path):
                    relation = "is"
                if relation is not None:
                    what = f"its work folder {shown} " if shown != output else ""
                    if str(target) != os.path.abspath(shown):
                        what += f"(a link to {target}) "
                    raise OutputError(f"{what}{relation} the input {name} {path}"
                                      + (f" ({input_path})" if str(input_path) != str(path) else "")
                                      + ", which would be overwritten or deleted", output,
                                      fix=OVERLAP_FIX)


def _relation(output: Path, input_path: Path) -> str | None:
    if output == input_path:
        return "is"
    if input_path in output.parents:
        return "lies inside"
    if output in input_path.parents:
        return "contains"
    return None


def _same_file(a: Path, b: Path) -> bool:
    """Whether two existing paths are one file (a hard link, a bind mount)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def resolved(path: str | Path) -> Path:
    """``path`` absolute with every symlink resolved, as far as it exists (a symlink loop is
    left as it is rather than raising)."""
    return Path(os.path.realpath(os.path.abspath(path)))


def input_locations(path: Path) -> list[Path]:
    """Where an input lives on disk: the path resolved; for a light file, its folder (the
    images beside it are the capture); for a folder, also the targets of the symlinks in it."""
    path = Path(path)
    places = [resolved(path)]
    folder = path if path.is_dir() else None
    if path.is_file() and (path.suffix.lower() in _LIGHT_FILES or path.name in _LIGHT_FILE_NAMES):
        folder = path.parent
        places.append(resolved(folder))
    if folder is not None:
        places += _linked_files(folder)
    return places


def _linked_files(folder: Path, most: int = 100_000) -> list[Path]:
    """The resolved targets of the symlinks to files below ``folder`` (what a loader reads
    through them; symlinked folders are not followed, as the loaders do not follow them)."""
    targets, seen = [], 0
    for root, _, names in os.walk(folder, followlinks=False):
        for name in names:
            entry = Path(root) / name
            if entry.is_symlink() and entry.is_file():
                targets.append(resolved(entry))
        seen += len(names)
        if seen > most:
            break
    return targets


def check_output(path: str | Path, overwrite: bool = False,
                 what: Literal["folder", "file"] = "folder") -> Path:
    """Refuse an output that would replace something without ``overwrite``, or that cannot be
    written, before any work is done. An interrupted replace of ``path`` is first restored
    (:func:`restore_interrupted_replace`).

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
        file output is a folder; the nearest existing folder above ``path`` is a file; or a file
        cannot be created there.
    """
    path = Path(path)
    restore_interrupted_replace(path)
    if what == "file" and path.is_dir():
        raise OutputError("is a folder, so a file cannot be written there", path,
                          fix="give a file name (e.g. -o out/relit.png)")
    if path.exists() and not overwrite and not (what == "folder" and _is_empty_folder(path)):
        raise OutputError("output already exists", path, fix=OVERWRITE_FIX)
    _check_writable(path)
    return path


def _is_empty_folder(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _nearest_existing(path: Path) -> Path:
    existing = Path(os.path.abspath(path)).parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    return existing


def _check_writable(path: Path) -> None:
    """The nearest existing folder above ``path`` must be a folder where relume can create the
    output and its work folder: checked with ``os.access``, then by creating a file there (the
    only truthful test as root, and on read-only mounts), removed at once."""
    existing = _nearest_existing(path)
    if not existing.is_dir():
        raise OutputError(f"cannot be created: {existing} is a file, not a folder", path,
                          fix=OUTPUT_FIXES[errno.ENOTDIR])
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"cannot be created: no permission to write in {existing} (or it is "
                          "read-only)", path, fix=OUTPUT_FIXES[errno.EACCES])
    _probe(path, existing)


def _probe(path: Path, existing: Path) -> None:
    """Create and remove a file in the folder the output's work folder will be made in (the
    work folder itself, or the first folder of ``path`` still to be created)."""
    abspath = Path(os.path.abspath(path))
    work = work_folder(abspath)
    folder = work if work.parent == existing else \
        next(p for p in [abspath, *abspath.parents] if p.parent == existing)
    made = not folder.exists()
    try:
        if made:
            folder.mkdir()
        try:
            fd, name = tempfile.mkstemp(prefix=".relume-probe.", dir=folder)
            os.close(fd)
            os.unlink(name)
        finally:
            if made:
                folder.rmdir()
    except OSError as exc:
        error = output_error(exc, path)
        if error is None:
            raise
        raise OutputError(f"cannot be written: creating a file in {existing} failed "
                          f"({exc.strerror})", path, fix=error.fix) from exc


def check_free_space(path: str | Path, needed_bytes: int, detail: str = "") -> None:
    """Refuse an output whose estimated size ``needed_bytes`` exceeds the free space of the disk
    it goes to. The estimate is the caller's, taken on the high side, and the message says so
    (``detail`` says what it counts)."""
    existing = _nearest_existing(Path(path))
    try:
        free = shutil.disk_usage(existing).free
    except OSError:
        return  # no free-space figure on this file system: the write itself will tell
    if needed_bytes > free:
        raise OutputError(f"needs up to {_size(needed_bytes)} of disk space (an upper estimate"
                          + (f": {detail}" if detail else "") + f") but {existing} has only "
                          f"{_size(free)} free", path,
                          fix="free some disk space, write to another disk, or make the output "
                              "smaller (--scale, --crop, fewer --levels)")


def _size(count: float) -> str:
    if count < 1024:
        return f"{int(count)} bytes"
    for unit in ("KiB", "MiB", "GiB", "TiB"):
        count /= 1024
        if count < 1024 or unit == "TiB":
            return f"{count:.1f} {unit}"


# ---------------------------------------------------------------------------------------------
# Replacing an output: the old one is kept in the work folder until the new one is in place
# ---------------------------------------------------------------------------------------------

def restore_interrupted_replace(path: str | Path) -> bool:
    """Clean up after a run that was killed while writing the folder output ``path``: the
    new folder it was writing (``new`` in the work folder) is removed; if it died between the
    two renames of :func:`replace_output`, the old output is in the work folder and ``path``
    is missing: the old one is put back (with a warning naming it). When ``path`` exists too,
    the replace had completed and the backup is removed. Returns whether an old output was
    restored."""
    path = Path(path)
    work = work_folder(path)
    backup = work / OLD
    if not os.path.isdir(work):
        return False
    remove_path(work / NEW)
    if not os.path.lexists(backup) or os.path.lexists(path):
        remove_path(backup)
        remove_if_empty(work)
        return False
    with writing(path):
        os.replace(backup, path)
    remove_if_empty(work)
    warnings.warn(f"{path}: restored the previous output from {backup}, left there when a run "
                  "that was replacing it stopped half-way", stacklevel=3)
    return True


def replace_output(source: Path, destination: Path) -> None:
    """Move ``source`` (a complete new output, synced) to ``destination``. An existing
    ``destination`` (a folder, empty or not, or a file) is first moved into the work folder
    and removed only once the new one is in place; if the second rename fails it is moved
    back."""
    source, destination = Path(source), Path(destination)
    with writing(destination):
        sync_tree(source)
        if not os.path.lexists(destination):
            os.replace(source, destination)
            sync_folder(destination.parent)
            return
        work = work_folder(destination)
        work.mkdir(exist_ok=True)
        backup = work / OLD
        remove_path(backup)
        os.replace(destination, backup)
        try:
            os.replace(source, destination)
        except OSError:
            os.replace(backup, destination)
            raise
        sync_folder(destination.parent)
        remove_path(backup)
        remove_if_empty(work)


def remove_path(path: Path) -> None:
    """Delete a file, a symlink or a folder tree, if it exists."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        path.unlink(missing_ok=True)


def remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` if it exists and is empty (a work folder nothing else uses)."""
    try:
        Path(folder).rmdir()
    except OSError:
        pass


# ---------------------------------------------------------------------------------------------
# Durability: data on disk before the rename that publishes it
# ---------------------------------------------------------------------------------------------

def sync_file(path: str | Path) -> None:
    """Flush a written file to the disk (before it is renamed into place)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_folder(path: str | Path) -> None:
    """Flush a folder's entries (after a rename in it); a no-op where folders cannot be
    opened (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sync_tree(path: str | Path) -> None:
    """Flush every file and folder below ``path`` (a new output before its rename)."""
    path = Path(path)
    if not path.is_dir():
        sync_file(path)
        return
    for root, _, names in os.walk(path):
        for name in names:
            entry = Path(root) / name
            if not entry.is_symlink():
                sync_file(entry)
        sync_folder(root)


# ---------------------------------------------------------------------------------------------
# The operating system's refusals
# ---------------------------------------------------------------------------------------------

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
