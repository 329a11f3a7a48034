"""Captures in and out: RTI folders with an ``.lp`` file, photometric-stereo folders, zarr stores.

``load(path)`` returns a :class:`~relume.field.ReflectanceField` (METHOD.md, "Data model"):
linear float32 images, unit light directions, image names, optional mask and metadata.
``load_into_store(path, store)`` decodes the same capture one image at a time into a zarr store
and returns the field with its images left on disk, for captures larger than memory.
``save(field, path)`` writes an RTI folder (``dirs.lp`` plus 16-bit PNG, EXR, TIFF or JPEG images)
or a zarr v3 store with one chunk per light and image tile, for fields larger than memory.

Every problem with the input raises :class:`~relume.errors.CaptureError` naming the file, the
line where there is one, and the fix; nothing is written before all input has been validated,
and every output is written to a temporary sibling and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from relume.errors import CaptureError, OptionError, OutputError
from relume.field import ReflectanceField
from relume.imageio import (LINEAR_EXTENSIONS, READABLE_EXTENSIONS, WRITE_FORMATS, image_shape,
                            parse_encoding, read_image, write_image)
from relume.memory import TILED_IMAGES_AT_ONCE, WORKING_SET_FACTORS, check_fits, field_bytes
from relume.outputs import (NEW, check_free_space, check_output, output_error, remove_if_empty,
                            remove_path, replace_output, work_folder, writing)

NORM_TOLERANCE = 0.01          # warn when |d| is off 1 by more than this
MAX_SCALE = 4.0                # --scale: beyond 4x the images hold no more detail, only memory
DUPLICATE_ANGLE_DEG = 0.01     # two lights closer than this are the same light
SIDECAR = "relume.json"        # written beside saved RTI folders: encoding and metadata
PS_DIRECTIONS = "light_directions.txt"


@dataclass(frozen=True)
class LightEntry:
    """One light of a light file: the image it names, its direction, and where it was said."""

    filename: str
    direction: np.ndarray
    line: int | None   # None for a light of a zarr store (no lines)


# ---------------------------------------------------------------------------------------------
# Light files
# ---------------------------------------------------------------------------------------------

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LP_LINE = re.compile(r"^(?P<name>.*?\S)\s+(?P<x>\S+)\s+(?P<y>\S+)\s+(?P<z>\S+)\s*$")


def read_text_lines(path: Path) -> list[str]:
    """Lines of a text file: UTF-8 with or without BOM, LF or CRLF line ends."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CaptureError(f"cannot read light file ({exc.strerror})", path)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.splitlines()


def _parse_float(token: str, path: Path, line: int, what: str) -> float:
    if re.fullmatch(r"[-+]?\d+,\d+(?:[eE][-+]?\d+)?", token):
        raise CaptureError(f"{what} {token!r} uses a comma as decimal separator", path, line,
                           fix="write decimals with a dot (e.g. 0.5, not 0,5)")
    if not re.fullmatch(_NUMBER, token):
        raise CaptureError(f"{what} {token!r} is not a number", path, line,
                           fix="each light line is 'filename x y z' with numeric x, y, z")
    return float(token)


def parse_lp(path: str | Path) -> list[LightEntry]:
    """Parse an RTI ``.lp`` light file: a count line, then ``filename x y z`` lines.

    Filenames may contain spaces (the last three tokens are the vector) and subfolders
    (backslashes are read as slashes); tabs, CRLF, blank lines, ``#`` comments and a UTF-8 BOM
    are accepted. Directions are returned as written (normalised later).
    """
    path = Path(path)
    numbered = [(i + 1, text.strip()) for i, text in enumerate(read_text_lines(path))]
    numbered = [(i, t) for i, t in numbered if t and not t.startswith("#")]
    if not numbered:
        raise CaptureError("light file is empty", path,
                           fix="first line: the number of lights; then one 'filename x y z' per light")
    count_line, count_text = numbered[0]
    if not re.fullmatch(r"\d+", count_text):
        raise CaptureError(f"first line should be the number of lights, found {count_text!r}",
                           path, count_line,
                           fix="insert a line with the light count before the first light line")
    count = int(count_text)
    entries = [_parse_lp_line(text, path, line) for line, text in numbered[1:]]
    if count != len(entries):
        raise CaptureError(f"the count line says {count} lights but {len(entries)} light lines "
                           f"follow", path, count_line,
                           fix=f"set the first line to {len(entries)}, or add the missing lines")
    _check_repeated_names(entries, path)
    return entries


def _check_repeated_names(entries: list[LightEntry], path: Path) -> None:
    """One image named on two lines would be one photograph under two directions."""
    first_line: dict[str, LightEntry] = {}
    for entry in entries:
        earlier = first_line.setdefault(entry.filename.lower(), entry)
        if earlier is not entry:
            raise CaptureError(f"image {entry.filename!r} is named on line {earlier.line} and "
                               f"again on line {entry.line}", path, entry.line,
                               fix="each image belongs to one light: remove the repeated line or "
                                   "correct its file name")


def _parse_lp_line(text: str, path: Path, line: int) -> LightEntry:
    match = _LP_LINE.match(text)
    if match is None:
        raise CaptureError(f"expected 'filename x y z', found {text!r}", path, line,
                           fix="each light line is an image file name followed by three numbers")
    _check_extra_columns(match["name"], text, path, line)
    values = [_parse_float(match[a], path, line, f"{a} component") for a in "xyz"]
    name = match["name"].strip().strip('"').replace("\\", "/")
    return LightEntry(name, np.array(values, dtype=np.float64), line)


def _check_extra_columns(name: str, text: str, path: Path, line: int) -> None:
    """A name that ends in numbers is a line with more than three numbers: an image file name
    ends in its extension, so ``image04.jpg 0.788 0.1 0.2 0.5`` is a fifth column, not a file
    called ``image04.jpg 0.788`` (which would later be "not found", and with --folder-order
    silently shift every direction by one column)."""
    tokens = name.split()
    extra = 0
    while extra < len(tokens) - 1 and re.fullmatch(_NUMBER, tokens[-1 - extra]):
        extra += 1
    if extra:
        raise CaptureError(f"{3 + extra} numbers after the image name "
                           f"{' '.join(tokens[:-extra])!r}, expected 3 (x y z): {text!r}",
                           path, line, fix="each light line is 'filename x y z': remove the extra "
                                           "column(s) from every line")


def parse_vector_lines(path: Path, columns: int = 3) -> list[tuple[int, np.ndarray]]:
    """Numeric rows of a whitespace-separated text file (photometric-stereo light files)."""
    rows = []
    for number, text in enumerate(read_text_lines(path), start=1):
        tokens = text.replace(",", " ").split() if "," in text and "." in text else text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) != columns:
            raise CaptureError(f"expected {columns} numbers, found {len(tokens)}", path, number,
                               fix=f"write one line of {columns} numbers per light")
        rows.append((number, np.array([_parse_float(t, path, number, "value") for t in tokens])))
    return rows


def validate_directions(entries: list[LightEntry], path: Path, full_sphere: bool) -> np.ndarray:
    """Unit directions from the light file, checked as METHOD.md and the issue demand.

    Zero or non-finite vectors and duplicate lights are errors; norms off 1 by more than 1% warn
    (and are normalised); directions with z <= 0 are errors unless ``full_sphere``.
    """
    directions = np.empty((len(entries), 3))
    off_norm = []
    for i, entry in enumerate(entries):
        d = entry.direction
        norm = float(np.linalg.norm(d))
        if not np.all(np.isfinite(d)) or norm == 0.0:
            raise CaptureError(f"light direction {tuple(d)} of {entry.filename!r} is zero or "
                               f"not finite", path, entry.line,
                               fix="give a direction vector towards the light")
        if abs(norm - 1.0) > NORM_TOLERANCE:
            off_norm.append(_where(entry))
        # an already-unit vector is kept bit-exact, so directions survive a round trip
        directions[i] = d if abs(norm - 1.0) < 1e-12 else d / norm
        if directions[i, 2] <= 0 and not full_sphere:
            raise CaptureError(f"light direction of {entry.filename!r} is at or below the horizon "
                               f"(z = {d[2]:g})", path, entry.line,
                               fix="check the sign convention (z towards the camera); for a light "
                                   "stage with lights on both hemispheres pass --full-sphere")
    if off_norm:
        warnings.warn(f"{path}: {len(off_norm)} direction(s) are not unit length ("
                      f"{_line_list(off_norm)}); they were normalised", stacklevel=3)
    _check_duplicates(directions, entries, path)
    return directions


def _where(entry: LightEntry) -> str:
    """Where a light was given: its line in a light file, or its name in a store."""
    return f"line {entry.line}" if entry.line is not None else repr(entry.filename)


def _line_list(lines: list, most: int = 8) -> str:
    text = ", ".join(str(n) for n in lines[:most])
    return text + (", ..." if len(lines) > most else "")


def _check_duplicates(directions: np.ndarray, entries: list[LightEntry], path: Path) -> None:
    from scipy.spatial import cKDTree

    if len(directions) < 2:
        return
    chord = 2 * np.sin(np.radians(DUPLICATE_ANGLE_DEG) / 2)
    pairs = sorted(cKDTree(directions).query_pairs(chord))
    if pairs:
        a, b = pairs[0]
        where = [f" ({_where(e)})" if e.line is not None else "" for e in (entries[a], entries[b])]
        raise CaptureError(f"lights {entries[a].filename!r}{where[0]} and "
                           f"{entries[b].filename!r}{where[1]} have the same "
                           f"direction", path, entries[b].line,
                           fix="remove the duplicate light, or correct its direction")


_DRIVE = re.compile(r"^[A-Za-z]:")


def validate_names(names: Iterable, path: str | Path | None = None,
                   what: str = "stored name") -> list[str]:
    """Image names that are data, not paths: each a non-empty relative path that stays inside
    the folder it is written to (no absolute path, drive letter, ``..`` or ``.`` part, no empty
    or hidden part, no backslash, no control character), and no name twice. Applied to the
    names of zarr stores, ``field.json`` and model manifests before anything is read or written
    (the names of a light file are only matched against the files of its folder).

    Raises
    ------
    CaptureError
        naming ``path``, the name and its position (1-based).
    """
    checked, seen = [], {}
    for number, name in enumerate(names, start=1):
        problem = _name_problem(name)
        if problem is None and name in seen:
            problem = f"repeats {what} {seen[name]}"
        if problem is not None:
            raise CaptureError(f"{what} {number} {name!r} {problem}", path,
                               fix="names are file names relative to the capture folder (e.g. "
                                   "'image01.exr' or 'Dome/image01.exr'); write the store again "
                                   "with 'relume convert' from the original capture")
        seen[name] = number
        checked.append(name)
    return checked


def _name_problem(name) -> str | None:
    if not isinstance(name, str):
        return "is not text"
    if not name:
        return "is empty"
    if any(ord(c) < 32 for c in name):
        return "contains a control character"
    if "\\" in name:
        return "contains a backslash (a path separator on Windows)"
    if name.startswith("/") or _DRIVE.match(name):
        return "is an absolute path, which would be written outside the output folder"
    parts = name.split("/")
    if ".." in parts:
        return "climbs out of the folder with '..', which would write outside the output folder"
    if any(part in ("", ".") for part in parts):
        return "has an empty or '.' part"
    if any(part.startswith(".") for part in parts):
        return "is a hidden name (starts with a dot), which loaders skip"
    return None


# ---------------------------------------------------------------------------------------------
# Matching names to files
# ---------------------------------------------------------------------------------------------

def image_files(folder: Path) -> list[Path]:
    """Image files below ``folder`` (recursively), in natural order."""
    found = [p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in READABLE_EXTENSIONS
             and not any(part.startswith(".") for part in p.relative_to(folder).parts)]
    return sorted(found, key=lambda p: _natural_key(p.relative_to(folder).as_posix()))


def _natural_key(text: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def match_images(entries: list[LightEntry], folder: Path, light_file: Path,
                 folder_order: bool = False) -> list[Path]:
    """The image file of every light: by exact name, then case-insensitively, then by base name
    (RTIBuilder writes absolute paths of the machine that built the file); with
    ``folder_order`` simply the images of the folder in natural order."""
    files = image_files(folder)
    if folder_order:
        if len(files) != len(entries):
            raise CaptureError(f"--folder-order needs one image per light: {len(entries)} lights "
                               f"but {len(files)} images in {folder}", light_file,
                               fix="remove extra images from the folder")
        return files
    by_path = {f.relative_to(folder).as_posix(): f for f in files}
    by_lower = {k.lower(): f for k, f in by_path.items()}
    by_base: dict[str, list[Path]] = {}
    for f in files:
        by_base.setdefault(f.name.lower(), []).append(f)
    matched, missing = [], []
    for entry in entries:
        name = entry.filename
        hit = by_path.get(name) or by_lower.get(name.lower())
        if hit is None:
            candidates = by_base.get(name.rsplit("/", 1)[-1].lower(), [])
            if len(candidates) > 1:
                raise CaptureError(f"image {name!r} is ambiguous: its base name matches "
                                   f"{', '.join(str(c.relative_to(folder)) for c in candidates)}",
                                   light_file, entry.line,
                                   fix="write the image's path relative to the light file")
            hit = candidates[0] if candidates else None
        if hit is None:
            missing.append(entry)
        matched.append(hit)
    if missing:
        first = missing[0]
        hint = ("the folder has the same number of images: if their order matches the light file, "
                "pass --folder-order" if len(files) == len(entries) else
                "put the image next to the light file, or correct its name")
        raise CaptureError(f"image {first.filename!r} not found in {folder}"
                           + (f" ({len(missing)} images missing in all)" if len(missing) > 1 else ""),
                           light_file, first.line, fix=hint)
    _check_same_file(entries, matched, light_file)
    return matched  # type: ignore[return-value]


def _check_same_file(entries: list[LightEntry], files: list[Path], light_file: Path) -> None:
    """Two names (spelt differently, e.g. by case or folder) must not match one file."""
    seen: dict[Path, LightEntry] = {}
    for entry, file in zip(entries, files):
        earlier = seen.setdefault(file, entry)
        if earlier is not entry:
            raise CaptureError(f"lines {earlier.line} ({earlier.filename!r}) and {entry.line} "
                               f"({entry.filename!r}) both name the image {file.name}",
                               light_file, entry.line,
                               fix="each image belongs to one light: correct one of the names")


# ---------------------------------------------------------------------------------------------
# Reading the images
# ---------------------------------------------------------------------------------------------

def parse_crop(text: str | tuple | None) -> tuple[int, int, int, int] | None:
    """``"X,Y,W,H"`` (or a 4-tuple) to a crop rectangle in pixels."""
    if text is None:
        return None
    values = text.split(",") if isinstance(text, str) else list(text)
    try:
        x, y, w, h = (int(v) for v in values)
    except ValueError:
        raise CaptureError(f"--crop {text!r} is not X,Y,W,H in whole pixels",
                           fix="e.g. --crop 100,50,400,300") from None
    if min(x, y) < 0 or min(w, h) <= 0:
        raise CaptureError(f"--crop {text!r} needs X,Y >= 0 and W,H > 0", fix="e.g. --crop 100,50,400,300")
    return x, y, w, h


def _crop_and_scale(image: np.ndarray, path: Path, crop, scale: float | None) -> np.ndarray:
    import cv2

    if crop is not None:
        x, y, w, h = crop
        if x + w > image.shape[1] or y + h > image.shape[0]:
            raise CaptureError(f"--crop {x},{y},{w},{h} reaches outside the {image.shape[1]}x"
                               f"{image.shape[0]} image", path,
                               fix="choose a rectangle inside the image")
        image = image[y:y + h, x:x + w]
    if scale is not None and scale != 1.0:
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        channels = image.shape[2]
        image = cv2.resize(np.ascontiguousarray(image), size, interpolation=interpolation)
        image = image.reshape(size[1], size[0], channels)
    return np.ascontiguousarray(image, dtype=np.float32)


def check_scale(scale: float | None) -> None:
    """``--scale`` must be a finite number in (0, MAX_SCALE]."""
    if scale is None:
        return
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or \
            not (np.isfinite(scale) and 0 < scale <= MAX_SCALE):
        raise OptionError(f"--scale {scale!r} must be a number in (0, {MAX_SCALE:g}] (e.g. "
                          "--scale 0.5)")


def read_images(paths: list[Path], encoding: str | None, crop=None, scale: float | None = None,
                progress: bool = False, allow_corrupt: bool = False,
                allocate: Callable[[tuple], Any] | None = None) -> tuple[Any, dict]:
    """Read and check all images of a capture into one ``(n, H, W, C)`` float32 array.

    Every image must have the size and channel count of the first; NaN/Inf pixels are errors;
    negative pixels of float images (EXR, HDR, float TIFF) are clamped to 0 with one warning that
    counts them (radiance is never negative: they are the noise of a compressed file).
    EXIF orientation is applied to every image alike; the returned facts say how many were turned.

    ``allocate(shape)`` makes the array the images are written into, one ``array[i] = image`` at
    a time, once the first image's shape is known (default: a numpy array, ``np.empty``); a
    zarr array keeps only one decoded image in memory (:func:`load_into_store`).
    """
    check_scale(scale)
    allocate = allocate or _allocate_in_memory
    stack = None
    facts = {"encodings": set(), "bit_depths": set(), "oriented": [], "notes": []}
    negative = {}
    for i, path in enumerate(_progress(paths, progress, "reading images")):
        image, info = read_image(path, encoding, allow_corrupt=allow_corrupt)
        image = _crop_and_scale(image, path, crop, scale)
        if stack is None:
            stack = allocate((len(paths),) + image.shape)
            first = path
        elif image.shape != stack.shape[1:]:
            raise CaptureError(f"image is {_describe(image.shape)} but {first.name} is "
                               f"{_describe(stack.shape[1:])}", path,
                               fix="all images of a capture must have the same size and channels")
        bad = np.count_nonzero(~np.isfinite(image))
        if bad:
            raise CaptureError(f"image has {bad} NaN or Inf pixel values", path,
                               fix="repair or re-export the image")
        if info.bit_depth == "float" and (below := int(np.count_nonzero(image < 0))):
            negative[path.name] = below
            np.maximum(image, 0, out=image)
        stack[i] = image
        facts["encodings"].add(info.encoding)
        facts["bit_depths"].add(info.bit_depth)
        if info.orientation != 1:
            facts["oriented"].append(path.name)
        facts["notes"].extend(f"{path.name}: {n}" for n in info.notes)
    if facts["oriented"]:
        warnings.warn(f"EXIF orientation tags rotated {len(facts['oriented'])} image(s) "
                      f"(e.g. {facts['oriented'][0]}); all images are shown upright", stacklevel=3)
    if negative:
        first = next(iter(negative))
        warnings.warn(f"{sum(negative.values())} negative pixel values in {len(negative)} "
                      f"image(s) (e.g. {first}: {negative[first]}) were clamped to 0", stacklevel=3)
        facts["notes"].append(f"{sum(negative.values())} negative pixel values clamped to 0")
    return stack, facts


def _allocate_in_memory(shape: tuple) -> np.ndarray:
    return np.empty(shape, dtype=np.float32)


def _describe(shape) -> str:
    return f"{shape[1]}x{shape[0]} with {shape[2]} channel(s)"


def _progress(items: list, enabled: bool, label: str) -> Iterable:
    from relume.progress import progress

    return progress(items, desc=label, unit="img") if enabled else items


# ---------------------------------------------------------------------------------------------
# Where the decoded images go: memory, or a zarr store on disk
# ---------------------------------------------------------------------------------------------

class MemorySink:
    """Decoded images go into one numpy array; a capture whose working set (``factor`` times
    its float32 size, :data:`relume.memory.WORKING_SET_FACTORS`) would not fit in memory is
    refused before any image is decoded."""

    def __init__(self, factor: float = WORKING_SET_FACTORS["load"]) -> None:
        self.factor = factor

    def check(self, shape: tuple[int, int, int, int] | None, source: Path) -> None:
        """Refuse ``shape`` (``(n, H, W, C)``, None when unknown) if it does not fit."""
        if shape is not None:
            check_fits(*shape, self.factor, source)

    def allocate(self, shape: tuple) -> np.ndarray:
        """The float32 array of all images."""
        return _allocate_in_memory(shape)


class StoreSink:
    """Decoded images go into the ``images`` array of a new zarr store written in ``folder``
    (the temporary folder of an :class:`atomic_directory` of ``store``), one image at a time:
    chunks of one light and ``tile`` x ``tile`` pixels, one shard per light
    (:func:`light_shards`). A capture larger than the free disk space of ``store`` is refused
    before any image is decoded; memory is not checked (one image is held at a time)."""

    def __init__(self, folder: Path, store: Path, tile: int) -> None:
        self.folder, self.store, self.tile = Path(folder), Path(store), tile
        self.root = None

    def check(self, shape: tuple[int, int, int, int] | None, source: Path) -> None:
        """Refuse ``shape`` if its float32 size exceeds the free space where ``store`` goes,
        or if :data:`relume.memory.TILED_IMAGES_AT_ONCE` of its images do not fit in memory."""
        if shape is not None:
            n, h, w, c = shape
            check_fits(TILED_IMAGES_AT_ONCE, h, w, c, 1.0, source)
            check_free_space(self.store, field_bytes(*shape),
                             f"{n} images of {w}x{h}x{c} float32 before compression")

    def allocate(self, shape: tuple) -> "_StoreImages":
        """The store's ``images`` array, created empty (writes report disk errors as an
        :class:`OutputError` naming ``store``)."""
        import zarr

        with writing(self.store):
            self.root = zarr.open_group(str(self.folder), mode="w")
            images = _create_store_images(self.root, shape, self.tile,
                                          light_shards(shape, self.tile))
        return _StoreImages(images, self.store)


class _StoreImages:
    """A zarr array whose reads and writes turn the operating system's refusals into an
    :class:`OutputError` naming the store (:func:`relume.outputs.writing`), so that they are
    not taken for an unreadable capture."""

    def __init__(self, array, store: Path) -> None:
        self.array, self.store = array, store

    shape = property(lambda self: self.array.shape)
    ndim = property(lambda self: self.array.ndim)

    def __len__(self) -> int:
        return self.array.shape[0]

    def __getitem__(self, key):
        with writing(self.store):
            return self.array[key]

    def __setitem__(self, key, value) -> None:
        with writing(self.store):
            self.array[key] = value


# ---------------------------------------------------------------------------------------------
# load
# ---------------------------------------------------------------------------------------------

def load(path: str | Path, encoding: str | None = None, scale: float | None = None,
         crop: str | tuple | None = None, full_sphere: bool = False, folder_order: bool = False,
         flip_y: bool = False, progress: bool = False, allow_corrupt: bool = False,
         memory_factor: float = WORKING_SET_FACTORS["load"]) -> ReflectanceField:
    """Load a capture as a :class:`ReflectanceField`.

    Parameters
    ----------
    path : an RTI folder (with ``dirs.lp`` or one ``*.lp``), an ``.lp`` file, a photometric-
        stereo folder (``light_directions.txt``), or a zarr store written by :func:`save`.
    encoding : ``srgb`` (default for 8/16-bit files), ``linear`` (default for photometric-stereo
        folders, whose 16-bit images are radiometrically linear) or ``gamma:G``.
    scale : resize factor applied on load (area averaging in linear light).
    crop : ``"X,Y,W,H"`` rectangle cut out before scaling.
    full_sphere : accept lights below the horizon (light stages; see METHOD.md).
    folder_order : match images to lights by folder order instead of by name.
    flip_y : negate the y component of photometric-stereo light directions (for rigs whose
        y axis points down the image).
    progress : show a progress bar.
    allow_corrupt : use JPEGs whose decoder reports corrupt data, with a warning (by default
        they are errors).
    memory_factor : the caller's working set as a multiple of the field's float32 size
        (:data:`relume.memory.WORKING_SET_FACTORS`); before any image is decoded, a capture
        whose working set would exceed the available memory is refused.
    """
    path = Path(path)
    options = _load_options(path, encoding, scale, crop, full_sphere, folder_order, progress,
                            allow_corrupt)
    with _reading_capture(path):
        return _load_existing(path, flip_y, dict(options, memory_factor=memory_factor))


def _load_options(path: Path, encoding, scale, crop, full_sphere, folder_order, progress,
                  allow_corrupt) -> dict:
    """The options of :func:`load_rti` and :func:`load_photometric_stereo`, checked, for a
    capture ``path`` that must exist."""
    if encoding is not None:
        parse_encoding(encoding)
    check_scale(scale)
    if not path.exists():
        raise CaptureError("no such file or folder", path, fix="check the capture path")
    return dict(encoding=encoding, scale=scale, crop=parse_crop(crop), full_sphere=full_sphere,
                folder_order=folder_order, progress=progress, allow_corrupt=allow_corrupt)


@contextmanager
def _reading_capture(path: Path) -> Iterator[None]:
    """Context: an ``OSError`` while reading the capture ``path`` (a folder or file the user
    cannot read) becomes a :class:`CaptureError`; an :class:`OutputError` (a store that cannot
    be written, :func:`load_into_store`) passes unchanged."""
    try:
        yield
    except OutputError:
        raise
    except OSError as exc:
        raise CaptureError(f"cannot read the capture ({exc.strerror or exc})", exc.filename or path,
                           fix="check that its folder and files are readable") from exc


def _load_existing(path: Path, flip_y: bool, options: dict) -> ReflectanceField:
    if _is_zarr_store(path):
        return load_zarr(path, memory_factor=options["memory_factor"],
                         full_sphere=options["full_sphere"])
    if path.is_file():
        if path.suffix.lower() != ".lp":
            raise CaptureError("not a light file", path,
                               fix="pass the capture folder, its .lp file, or a zarr store")
        return load_rti(path, **options)
    light_file = find_light_file(path)
    if light_file.name == PS_DIRECTIONS:
        return load_photometric_stereo(path, flip_y=flip_y, **options)
    return load_rti(light_file, **options)


def find_light_file(folder: Path) -> Path:
    """The light file of a capture folder: ``dirs.lp``, the only ``*.lp``, or
    ``light_directions.txt``."""
    if not any(folder.iterdir()):
        raise CaptureError("the capture folder is empty", folder,
                           fix="point to the folder that holds the images and the .lp file")
    if (folder / "dirs.lp").is_file():
        return folder / "dirs.lp"
    lps = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".lp" and p.is_file())
    if len(lps) == 1:
        return lps[0]
    if len(lps) > 1:
        raise CaptureError(f"several light files: {', '.join(p.name for p in lps)}", folder,
                           fix="pass the .lp file itself instead of the folder")
    if (folder / PS_DIRECTIONS).is_file():
        return folder / PS_DIRECTIONS
    raise CaptureError("no light file (.lp or light_directions.txt) in the folder", folder,
                       fix="add the dome's .lp file (first line the count, then 'filename x y z')")


def load_rti(light_file: Path, encoding=None, scale=None, crop=None, full_sphere=False,
             folder_order=False, progress=False, allow_corrupt=False,
             memory_factor=WORKING_SET_FACTORS["load"], sink=None) -> ReflectanceField:
    """Load an RTI capture described by an ``.lp`` light file (options as :func:`load`).
    ``sink`` says where the decoded images go (default :class:`MemorySink` of
    ``memory_factor``; :class:`StoreSink` for :func:`load_into_store`)."""
    sink = sink or MemorySink(memory_factor)
    folder = light_file.parent
    entries = parse_lp(light_file)
    directions = validate_directions(entries, light_file, full_sphere)
    sink.check(capture_shape(entries, folder, light_file, folder_order, crop, scale), light_file)
    files = match_images(entries, folder, light_file, folder_order)
    sidecar = _read_sidecar(folder)
    if encoding is None and sidecar.get("encoding") and all(
            f.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff") for f in files):
        encoding = sidecar["encoding"]
    images, facts = read_images(files, encoding, crop, scale, progress, allow_corrupt,
                                sink.allocate)
    names = [f.relative_to(folder).as_posix() for f in files]
    mask = _read_mask(folder / "mask.png", images.shape[1:3], crop, scale)
    metadata = dict(sidecar.get("metadata", {}))
    metadata.update(_metadata(light_file, facts, full_sphere, "rti"))
    return ReflectanceField(images, directions, names, mask, metadata)


def check_memory(entries: list[LightEntry], folder: Path, light_file: Path, folder_order: bool,
                 crop, scale: float | None, factor: float) -> None:
    """Refuse, before decoding, a capture whose working set would not fit in memory: estimated
    from the light count and the first image's header (:mod:`relume.memory`)."""
    MemorySink(factor).check(capture_shape(entries, folder, light_file, folder_order, crop, scale),
                             light_file)


def capture_shape(entries: list[LightEntry], folder: Path, light_file: Path, folder_order: bool,
                  crop, scale: float | None) -> tuple[int, int, int, int] | None:
    """The ``(n, H, W, C)`` the capture will load as, from the light count and the first
    image's header, before any image is decoded; None when the header cannot tell."""
    try:
        first = (image_files(folder)[:1] if folder_order else
                 match_images(entries[:1], folder, light_file))
    except CaptureError:  # reported with all the other names when the images are matched
        return None
    shape = image_shape(first[0]) if first else None
    if shape is None:
        return None
    height, width, channels = shape
    if crop is not None:
        width, height = min(crop[2], width), min(crop[3], height)
    if scale is not None:
        width, height = max(1, round(width * scale)), max(1, round(height * scale))
    return len(entries), height, width, channels


def shape_on_load(path: str | Path, scale: float | None = None, crop=None,
                  folder_order: bool = False) -> tuple[int, int, int, int] | None:
    """The ``(n, H, W, C)`` an RTI capture (folder or ``.lp`` file) or a zarr store will load
    as, read from its light file and first image header (or the store's array) without
    decoding an image; None when that cannot be told cheaply (a photometric-stereo folder, an
    unreadable header, a broken capture: :func:`load` then reports what is wrong)."""
    path = Path(path)
    try:
        if _is_zarr_store(path):
            import zarr

            return tuple(zarr.open_group(str(path), mode="r")["images"].shape)
        light_file = path if path.is_file() else find_light_file(path)
        if light_file.suffix.lower() != ".lp":
            return None
        return capture_shape(parse_lp(light_file), light_file.parent, light_file, folder_order,
                             parse_crop(crop), scale)
    except (CaptureError, OSError, KeyError, ValueError):
        return None


def load_photometric_stereo(folder: Path, encoding=None, scale=None, crop=None, full_sphere=False,
                            folder_order=False, progress=False, flip_y=False, allow_corrupt=False,
                            memory_factor=WORKING_SET_FACTORS["load"],
                            sink=None) -> ReflectanceField:
    """Load a DiLiGenT-style folder: ``light_directions.txt``, optional ``light_intensities.txt``
    (per-light RGB scale, divided out), ``filenames.txt`` and ``mask.png``. Images default to
    linear encoding: photometric-stereo 16-bit images are radiometrically linear. ``sink`` as
    for :func:`load_rti`."""
    sink = sink or MemorySink(memory_factor)
    light_file = folder / PS_DIRECTIONS
    rows = parse_vector_lines(light_file)
    if flip_y:
        rows = [(n, v * np.array([1.0, -1.0, 1.0])) for n, v in rows]
    names_file = folder / "filenames.txt"
    if names_file.is_file():
        names = [t.strip() for t in read_text_lines(names_file) if t.strip()]
        if len(names) != len(rows):
            raise CaptureError(f"{len(names)} file names but {len(rows)} light directions in "
                               f"{light_file.name}", names_file,
                               fix="give one file name per light direction, in the same order")
        entries = [LightEntry(name, v, n) for name, (n, v) in zip(names, rows)]
    else:
        files = [f for f in image_files(folder) if f.name.lower() != "mask.png"]
        if len(files) != len(rows):
            raise CaptureError(f"{len(rows)} light directions but {len(files)} images and no "
                               f"filenames.txt", light_file,
                               fix="add filenames.txt with one image name per line")
        entries = [LightEntry(f.relative_to(folder).as_posix(), v, n)
                   for f, (n, v) in zip(files, rows)]
    directions = validate_directions(entries, light_file, full_sphere)
    sink.check(capture_shape(entries, folder, light_file, folder_order, crop, scale), light_file)
    files = match_images(entries, folder, light_file, folder_order)
    images, facts = read_images(files, encoding or "linear", crop, scale, progress, allow_corrupt,
                                sink.allocate)
    intensities = folder / "light_intensities.txt"
    if intensities.is_file():
        images = _divide_intensities(images, intensities)
    names = [f.relative_to(folder).as_posix() for f in files]
    mask = _read_mask(folder / "mask.png", images.shape[1:3], crop, scale)
    metadata = _metadata(light_file, facts, full_sphere, "photometric-stereo")
    return ReflectanceField(images, directions, names, mask, metadata)


def _divide_intensities(images, path: Path):
    """Divide each image by its light's intensity, one image at a time (so that images on disk,
    a :class:`StoreSink`'s, are read and written once more, never all held)."""
    rows = parse_vector_lines(path)
    if len(rows) != len(images):
        raise CaptureError(f"{len(rows)} intensity lines for {len(images)} lights", path,
                           fix="give one 'r g b' line per light")
    scale = np.stack([v for _, v in rows]).astype(np.float32)
    for (line, v) in rows:
        if np.any(v <= 0) or not np.all(np.isfinite(v)):
            raise CaptureError(f"light intensity {tuple(v)} must be positive", path, line,
                               fix="write positive per-channel intensities")
    if images.shape[3] == 1:
        scale = scale.mean(axis=1, keepdims=True)
    for i, light_scale in enumerate(scale):
        images[i] /= light_scale
    return images


def _read_mask(path: Path, shape, crop, scale) -> np.ndarray | None:
    if not path.is_file():
        return None
    mask, _ = read_image(path, encoding="linear")
    mask = _crop_and_scale(mask[..., :1], path, crop, scale)[..., 0]
    if mask.shape != tuple(shape):
        raise CaptureError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the images are "
                           f"{shape[1]}x{shape[0]}", path, fix="make the mask the size of the images")
    return mask > 0.5


def _metadata(light_file: Path, facts: dict, full_sphere: bool, kind: str) -> dict:
    encodings = sorted(facts["encodings"])
    return {
        "source": str(light_file),
        "kind": kind,
        "encoding": encodings[0] if len(encodings) == 1 else ",".join(encodings),
        "bit_depth": ",".join(sorted(facts["bit_depths"])),
        "full_sphere": bool(full_sphere),
        "notes": facts["notes"][:20],
    }


def _read_sidecar(folder: Path) -> dict:
    path = folder / SIDECAR
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        warnings.warn(f"{path}: unreadable, ignored", stacklevel=3)
        return {}


# ---------------------------------------------------------------------------------------------
# zarr stores
# ---------------------------------------------------------------------------------------------

ZARR_TAG = "relume-reflectance-field"


def _is_zarr_store(path: Path) -> bool:
    return path.is_dir() and (path / "zarr.json").is_file()


def load_zarr(path: Path, lazy: bool = False,
              memory_factor: float = WORKING_SET_FACTORS["load"],
              full_sphere: bool = False) -> ReflectanceField:
    """Load a zarr v3 store written by :func:`save_zarr`; ``lazy`` keeps the images on disk
    (otherwise a store whose working set, ``memory_factor`` times its size, would not fit in
    memory is refused before it is read).

    The store's names and directions get the checks of a light file's (names that stay
    inside a folder, unit directions above the horizon unless ``full_sphere``, no duplicates),
    and its pixels those of image files (no NaN or Inf; not checked when ``lazy``)."""
    path = Path(path)
    try:
        return _read_zarr(path, lazy, memory_factor, full_sphere)
    except CaptureError:
        raise
    except Exception as exc:  # a damaged store: zarr and its codecs raise many kinds of errors
        raise CaptureError(f"cannot read the zarr store ({exc.__class__.__name__}: {exc})", path,
                           fix="write it again with 'relume convert'") from exc


def _read_zarr(path: Path, lazy: bool, memory_factor: float,
               full_sphere: bool = False) -> ReflectanceField:
    import zarr

    root = zarr.open_group(str(path), mode="r")
    attrs = dict(root.attrs)
    if attrs.get("format") != ZARR_TAG:
        raise CaptureError("zarr store was not written by relume (no reflectance-field tag)", path,
                           fix="convert the capture with 'relume convert'")
    names, directions = _store_lights(attrs, root["images"].shape, path / "zarr.json",
                                      full_sphere)
    if not lazy:
        check_fits(*root["images"].shape, memory_factor, path)
    images = root["images"] if lazy else np.asarray(root["images"][...], dtype=np.float32)
    if not lazy:
        _check_finite_pixels(images, names, path)
    mask = np.asarray(root["mask"][...], dtype=bool) if "mask" in root else None
    metadata = dict(attrs.get("metadata", {}))
    metadata["source"] = str(path)
    metadata["full_sphere"] = bool(full_sphere)
    return ReflectanceField(images, directions, names, mask, metadata)


def _store_lights(attrs: dict, shape: tuple, path: Path,
                  full_sphere: bool) -> tuple[list[str], np.ndarray]:
    """The names and directions of a store, checked as a light file's are: one per image,
    names that stay inside a folder (:func:`validate_names`), directions by
    :func:`validate_directions`."""
    names, raw = attrs.get("names"), attrs.get("directions")
    count = shape[0] if len(shape) == 4 else None
    if count is None or not isinstance(names, list) or not isinstance(raw, list) or \
            len(names) != count or len(raw) != count:
        raise CaptureError(f"the store's images, names and directions do not match (images "
                           f"{tuple(shape)}, {_length(names)} names, {_length(raw)} directions)",
                           path, fix="write the store again with 'relume convert'")
    names = validate_names(names, path)
    try:
        vectors = np.asarray(raw, dtype=np.float64).reshape(count, 3)
    except (TypeError, ValueError):
        raise CaptureError("the store's directions are not a list of x, y, z numbers", path,
                           fix="write the store again with 'relume convert'") from None
    entries = [LightEntry(name, vector, None) for name, vector in zip(names, vectors)]
    return names, validate_directions(entries, path, full_sphere)


def _length(value) -> str:
    return str(len(value)) if isinstance(value, list) else "no list of"


def _check_finite_pixels(images: np.ndarray, names: list[str], path: Path) -> None:
    """NaN or Inf pixels of a store are an error naming the first image that has them."""
    for name, image in zip(names, images):
        bad = int(np.count_nonzero(~np.isfinite(image)))
        if bad:
            raise CaptureError(f"image {name!r} has {bad} NaN or Inf pixel values", path,
                               fix="repair the source capture and write the store again")


def save_zarr(field: ReflectanceField, path: Path, tile: int = 256,
              shards: tuple[int, int, int, int] | None = None) -> None:
    """Write a zarr v3 store: ``images`` (n, H, W, C) float32, one chunk per light and
    ``tile`` x ``tile`` image tile; directions, names and metadata as attributes.

    ``shards`` (e.g. :func:`light_shards`) groups the chunks into shard files (zarr v3
    sharding; each a multiple of the chunk shape); by default every chunk is its own file."""
    import zarr

    with atomic_directory(path) as tmp:
        root = zarr.open_group(str(tmp), mode="w")
        _write_store_attributes(root, field)
        images = _create_store_images(root, (field.n,) + field.shape, tile, shards)
        for i in range(field.n):
            images[i] = np.asarray(field.images[i], dtype=np.float32)
        _write_store_mask(root, field.mask)


def store_chunks(shape: tuple, tile: int) -> tuple[int, int, int, int]:
    """The chunk of a store's ``images`` of ``shape`` (n, H, W, C): one light, ``tile`` x
    ``tile`` pixels (less for a smaller image), all channels."""
    n, h, w, c = shape
    return 1, min(tile, h), min(tile, w), c


def light_shards(shape: tuple, tile: int) -> tuple[int, int, int, int]:
    """One shard per light image: the image's size rounded up to whole chunks
    (:func:`store_chunks`), so a store of ``n`` images is ``n`` shard files. zarr (3.1) accepts
    shards larger than the array; the edge chunks are stored like those of unsharded arrays."""
    _, chunk_h, chunk_w, c = store_chunks(shape, tile)
    h, w = shape[1], shape[2]
    return 1, math.ceil(h / chunk_h) * chunk_h, math.ceil(w / chunk_w) * chunk_w, c


def _create_store_images(root, shape: tuple, tile: int, shards: tuple | None):
    """The empty float32 ``images`` array of a store (chunks :func:`store_chunks`)."""
    return root.create_array("images", shape=tuple(shape), dtype="float32",
                             chunks=store_chunks(shape, tile), shards=shards)


def _write_store_attributes(root, field: ReflectanceField) -> None:
    """The attributes that make a zarr group a relume store: tag, version, directions, names,
    metadata."""
    root.attrs.update({"format": ZARR_TAG, "version": 1,
                       "directions": field.directions.tolist(), "names": field.names,
                       "metadata": _json_safe(field.metadata)})


def _write_store_mask(root, mask: np.ndarray | None) -> None:
    if mask is not None:
        root.create_array("mask", data=np.asarray(mask, dtype=bool))


def load_into_store(path: str | Path, store: str | Path, tile: int = 512,
                    encoding: str | None = None, scale: float | None = None,
                    crop: str | tuple | None = None, full_sphere: bool = False,
                    folder_order: bool = False, flip_y: bool = False, progress: bool = False,
                    allow_corrupt: bool = False) -> ReflectanceField:
    """Load a capture into a new zarr v3 store at ``store``, one image at a time, and return it
    as a field whose ``images`` stay on disk (the lazy zarr array of ``load_zarr(store,
    lazy=True)``): for captures larger than memory (``relume upsample`` works on it tile by
    tile).

    ``path`` and the options are those of :func:`load`, with the same checks and errors; only
    the memory check is for :data:`relume.memory.TILED_IMAGES_AT_ONCE` images, not all of
    them (one decoded image is held at a time); and a capture
    whose float32 size exceeds the free disk space at ``store`` is refused
    (:class:`OutputError`) before any image is decoded. The store is the one :func:`save_zarr`
    writes, with ``tile`` x ``tile`` chunks and one shard file per light
    (:func:`light_shards`); it appears complete or not at all. ``store`` must not exist (or be
    an empty folder): an existing one is refused with an :class:`OutputError`, the caller
    removes it. The returned metadata is the capture's, as :func:`load` gives it (``source``
    is the capture's light file, not the store).

    A ``path`` that is already a relume zarr store is returned as ``load_zarr(path,
    lazy=True)`` and nothing is written (``store`` and the image options are not used).
    """
    path = Path(path)
    options = _load_options(path, encoding, scale, crop, full_sphere, folder_order, progress,
                            allow_corrupt)
    if _is_zarr_store(path):
        return load_zarr(path, lazy=True, full_sphere=full_sphere)
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 1:
        raise OptionError(f"tile {tile!r} must be a whole number of pixels >= 1 (e.g. 512)")
    store = check_output(store)
    with atomic_directory(store) as folder:
        sink = StoreSink(folder, store, int(tile))
        with _reading_capture(path):
            field = _load_existing(path, flip_y, dict(options, sink=sink))
        validate_names(field.names, what="image name")
        with writing(store):
            _write_store_attributes(sink.root, field)
            _write_store_mask(sink.root, field.mask)
    stored = load_zarr(store, lazy=True, full_sphere=full_sphere)
    stored.metadata = field.metadata
    return stored


def _json_safe(value):
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


# ---------------------------------------------------------------------------------------------
# save
# ---------------------------------------------------------------------------------------------

def save(field: ReflectanceField, path: str | Path, format: str = "exr", encoding: str = "srgb",
         overwrite: bool = False, progress: bool = False) -> Path:
    """Write ``field`` as an RTI folder (``format`` exr, png16, tiff or jpg, plus ``dirs.lp``)
    or as a zarr store (``format="zarr"``). The folder appears complete or not at all.

    ``encoding`` applies to png16 and jpg (EXR and TIFF are linear float). Directions are written
    with 17 significant digits so they survive the round trip exactly. An existing empty folder
    at ``path`` is replaced; anything else there needs ``overwrite``
    (:func:`relume.outputs.check_output`).
    """
    path = check_output(path, overwrite)
    validate_names(field.names, what="image name")
    if format == "zarr":
        save_zarr(field, path)
        return path
    if format not in WRITE_FORMATS:
        raise OptionError(f"--format {format!r} is not a capture format: use exr, png16, tiff, "
                          "jpg or zarr (e.g. --format png16)")
    parse_encoding(encoding)
    suffix = WRITE_FORMATS[format]
    names = output_names(field.names, suffix)
    with atomic_directory(path) as tmp:
        for i in _progress(list(range(field.n)), progress, "writing images"):
            write_image(tmp / names[i], np.asarray(field.images[i]), encoding=encoding)
        write_lp(tmp / "dirs.lp", names, field.directions)
        if field.mask is not None:
            write_image(tmp / "mask.png", field.mask.astype(np.float32), encoding="linear")
        sidecar = {"encoding": "linear" if suffix in LINEAR_EXTENSIONS + (".tif",) else encoding,
                   "metadata": _json_safe({k: v for k, v in field.metadata.items()
                                           if k not in ("source", "encoding", "notes")})}
        (tmp / SIDECAR).write_text(json.dumps(sidecar, indent=2, sort_keys=True) + "\n")
    return path


def output_names(names: list[str], suffix: str) -> list[str]:
    """File names for writing: each name with its extension replaced by ``suffix``."""
    out = [str(Path(name).with_suffix(suffix).as_posix()) for name in names]
    if len(set(out)) != len(out):
        out = [f"image{i + 1:04d}{suffix}" for i in range(len(names))]
    return out


def write_lp(path: Path, names: list[str], directions: np.ndarray) -> None:
    """Write an ``.lp`` light file (count line, then ``filename x y z``)."""
    lines = [str(len(names))]
    lines += [f"{name} {x!r} {y!r} {z!r}" for name, (x, y, z) in
              zip(names, np.asarray(directions, dtype=np.float64).tolist())]
    path.write_text("\n".join(lines) + "\n")


class atomic_directory:
    """Context manager: yields a new folder ``new`` inside the work folder of ``path``
    (:func:`relume.outputs.work_folder`); on success its files are synced and it replaces
    ``path`` (an existing one is kept in the work folder until the new one is in place,
    :func:`relume.outputs.replace_output`), on failure it is deleted; either way the work
    folder goes when nothing else is in it. The operating system's refusals to write are
    reported as an :class:`~relume.errors.OutputError` naming ``path``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.work = work_folder(self.path)

    def __enter__(self) -> Path:
        self.tmp = self.work / NEW
        with writing(self.path):
            self.work.mkdir(parents=True, exist_ok=True)
            remove_path(self.tmp)  # left by a killed run
            self.tmp.mkdir()
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                with writing(self.path):
                    os.chmod(self.tmp, 0o755)
                    replace_output(self.tmp, self.path)
        finally:
            remove_path(self.tmp)
            remove_if_empty(self.work)
        if isinstance(exc, OSError) and (error := output_error(exc, self.path)) is not None:
            raise error from exc


#: Move a finished folder into place, keeping an existing one until then (an alias of
#: :func:`relume.outputs.replace_output`).
replace_directory = replace_output


def convert(source: str | Path, destination: str | Path, format: str = "exr",
            encoding: str = "srgb", overwrite: bool = False,
            loader: Callable[..., ReflectanceField] = load, **load_options) -> Path:
    """Load ``source`` and save it as ``destination`` in ``format`` (``relume convert``)."""
    field = loader(source, **load_options)
    return save(field, destination, format=format, encoding=encoding, overwrite=overwrite)
