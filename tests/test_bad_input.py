"""Every row of ``../shared/reliability/cases.md`` (bad or awkward inputs through the command
line) as a case: its exit status, that the message names the offending file, line or option,
and that no input file changed (every file below the inputs folder hashed before and after).

Inputs are built here from one small synthetic RTI folder (17 lights of 12x10 PNGs), copied per
case; commands run in-process through click's ``CliRunner``, except where the case is about a
process (signals, the environment, another user).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import relume
from conftest import make_rti_folder, ring_directions, write_png8
from relume.cli import EXIT_BAD_INPUT, main
from relume.imageio import write_image

GIB = 2 ** 30
OK, BAD = 0, EXIT_BAD_INPUT

DIRECTIONS = ring_directions(16)   # 16 lights at 40 deg elevation and the zenith
NAMES = [f"image{i + 1:02d}.png" for i in range(len(DIRECTIONS))]


def lp_line(name: str, d) -> str:
    return f"{name} {d[0]:.6f} {d[1]:.6f} {d[2]:.6f}"


def lp_text(lines: list[str], count: int | None = None) -> str:
    return "\n".join([str(len(lines) if count is None else count)] + lines) + "\n"


LINES = [lp_line(n, d) for n, d in zip(NAMES, DIRECTIONS)]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The valid capture every case copies, and a zarr store of it."""
    root = tmp_path_factory.mktemp("base")
    make_rti_folder(root / "cap", directions=DIRECTIONS, size=(12, 10))
    relume.save(relume.load(root / "cap"), root / "store.zarr", format="zarr")
    return root


@pytest.fixture(autouse=True)
def known_memory(monkeypatch) -> None:
    """The memory estimate sees 16 GiB available, whatever the machine has."""
    monkeypatch.setattr("relume.memory.available_bytes", lambda: 16 * GIB)


def tree_hashes(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` (links as their target text) and its SHA-256."""
    out = {}
    for path in sorted(folder.rglob("*")):
        key = path.relative_to(folder).as_posix()
        if path.is_symlink():
            out[key] = "link:" + os.readlink(path)
        elif path.is_file():
            out[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


# ---------------------------------------------------------------------------------------------
# Building the inputs: each function changes the copied capture ``c`` (in ``c.parent``, the
# inputs folder, other inputs may be written too)
# ---------------------------------------------------------------------------------------------

def set_lp(text: str):
    return lambda c: (c / "dirs.lp").write_text(text)


def set_line(index: int, text: str):
    lines = list(LINES)
    lines[index] = text
    return set_lp(lp_text(lines))


def with_image(index: int, name: str, write: Callable[[Path], None]):
    """Replace light ``index``'s image by a new file ``name`` (and its line)."""
    def build(c: Path) -> None:
        (c / NAMES[index]).unlink()
        write(c / name)
        lines = list(LINES)
        lines[index] = lp_line(name, DIRECTIONS[index])
        (c / "dirs.lp").write_text(lp_text(lines))
    return build


def jpeg_bytes(image: np.ndarray | None = None) -> bytes:
    image = np.full((10, 12, 3), 128, np.uint8) if image is None else image
    image = image.copy()
    image[::2, ::3] = 30
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buffer.tobytes()


def corrupt_jpeg(path: Path) -> None:
    """A JPEG whose scan data ends early (a restart marker in the middle of it): libjpeg says
    'Corrupt JPEG data: premature end of data segment' and decodes the rest as grey."""
    data = bytearray(jpeg_bytes(np.random.default_rng(1).integers(0, 256, (10, 12, 3), np.uint8)))
    scan = data.find(b"\xff\xda")
    scan += 2 + int.from_bytes(data[scan + 2:scan + 4], "big")
    data[scan + 20:scan + 20] = b"\xff\xd3"
    path.write_bytes(bytes(data))


def write_png16(path: Path, values: np.ndarray) -> None:
    assert cv2.imwrite(str(path), np.ascontiguousarray(values[..., ::-1].astype(np.uint16)))


def exr_capture(pixel: Callable[[np.ndarray], None] | None = None, mask_size=None):
    """The capture as EXR images; ``pixel`` spoils image05's pixels, ``mask_size`` adds a mask."""
    def build(c: Path) -> None:
        for i, name in enumerate(NAMES):
            (c / name).unlink()
            image = np.full((10, 12, 3), 0.25 + 0.02 * i, np.float32)
            if pixel is not None and i == 4:
                pixel(image)
            write_image(c / name.replace(".png", ".exr"), image)
        (c / "dirs.lp").write_text(lp_text(LINES).replace(".png", ".exr"))
        if mask_size is not None:
            write_png8(c / "mask.png", np.full(mask_size[::-1], 255, np.uint8))
    return build


def lights(directions: np.ndarray):
    """Keep only as many lights as ``directions`` has, with those directions."""
    def build(c: Path) -> None:
        for name in NAMES[len(directions):]:
            (c / name).unlink()
        (c / "dirs.lp").write_text(lp_text([lp_line(n, d) for n, d in zip(NAMES, directions)]))
    return build


def many_lights(count: int):
    """``count`` distinct light lines; only the first image exists, 400x400 (the estimate reads
    its header only): 192 GB as float32."""
    def build(c: Path) -> None:
        i = np.arange(count) + 0.5
        z = 0.05 + 0.95 * i / count
        phi = np.pi * (1 + 5 ** 0.5) * i
        r = np.sqrt(1 - z * z)
        names = [f"img{k:06d}.png" for k in range(count)]
        text = lp_text([f"{n} {x:.7f} {y:.7f} {w:.7f}" for n, x, y, w in
                        zip(names, r * np.cos(phi), r * np.sin(phi), z)])
        (c / "dirs.lp").write_text(text)
        write_png8(c / names[0], np.zeros((400, 400, 3), np.uint8))
    return build


def big_first_image(c: Path) -> None:
    """A 4000x4000 first image: at --scale 4 the field is 17 x 16000 x 16000 x 3 float32."""
    write_png8(c / NAMES[0], np.zeros((4000, 4000, 3), np.uint8))


def ambiguous_windows_path(c: Path) -> None:
    for sub in ("a", "b"):
        (c / sub).mkdir()
        shutil.copy(c / NAMES[0], c / sub / NAMES[0])
    (c / NAMES[0]).unlink()
    lines = list(LINES)
    lines[0] = lp_line("C:\\rti\\image01.png", DIRECTIONS[0])
    (c / "dirs.lp").write_text(lp_text(lines))


def renamed(index: int, name: str):
    def build(c: Path) -> None:
        (c / NAMES[index]).rename(c / name)
        lines = list(LINES)
        lines[index] = lp_line(name, DIRECTIONS[index])
        (c / "dirs.lp").write_text(lp_text(lines))
    return build


def encoded_lp(encoding: str, newline: str, separator: str = " "):
    def build(c: Path) -> None:
        text = lp_text([line.replace(" ", separator) for line in LINES])
        (c / "dirs.lp").write_bytes(text.replace("\n", newline).encode(encoding))
    return build


def symlink_loop(c: Path) -> None:
    (c / "loop").symlink_to(c)


def beside(name: str, text: str):
    """Another input file in the inputs folder, beside the capture."""
    return lambda c: (c.parent / name).write_text(text)


def other_test_capture(size=(12, 10)):
    """A test capture in ``inputs/test``: of another size, or at the midpoints of the lights."""
    def build(c: Path) -> None:
        d = np.array([[0.3, 0.1, 0.95], [-0.2, 0.3, 0.93], [0.1, -0.3, 0.95]])
        make_rti_folder(c.parent / "test", directions=d / np.linalg.norm(d, axis=1, keepdims=True),
                        size=size, seed=3)
    return build


def config(value) -> Callable[[Path], None]:
    return beside("config.json", value if isinstance(value, str) else json.dumps(value))


def zarr_attrs(change: Callable[[dict], None]):
    """The capture's zarr store (``inputs/store.zarr``) with its attributes changed."""
    def build(c: Path) -> None:
        shutil.copytree(_BASE / "store.zarr", c.parent / "store.zarr")
        meta_path = c.parent / "store.zarr" / "zarr.json"
        meta = json.loads(meta_path.read_text())
        change(meta["attributes"])
        meta_path.write_text(json.dumps(meta))
    return build


def names_to(name: str):
    return zarr_attrs(lambda a: a.__setitem__("names", [name] + a["names"][1:]))


def direction_to(direction):
    return zarr_attrs(lambda a: a.__setitem__("directions", [direction] + a["directions"][1:]))


def all_of(*builds):
    def build(c: Path) -> None:
        for b in builds:
            b(c)
    return build


# ---------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------

@dataclass
class Case:
    """One row of cases.md (or one variant of it). ``args`` and ``says`` are formatted with
    ``cap`` (the capture), ``inputs`` (its folder) and ``out`` (a path beside, not inside)."""

    row: int
    name: str
    args: list[str]
    rc: int
    says: tuple[str, ...] = ()
    build: Callable[[Path], None] | None = None
    check: Callable[[Path, str], None] | None = None   # (outputs root, output) after the run
    marks: list = field(default_factory=list)


INFO = ["info", "{cap}"]
RELIGHT = ["relight", "{cap}", "-o", "{out}.png"]
EVALUATE = ["evaluate", "{cap}", "--methods", "nearest,linear"]


def no_backup(root: Path, output: str) -> None:
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == [], output


def no_temp_files(root: Path, output: str) -> None:
    assert sorted(p.name for p in root.iterdir()) == ["inputs", "out.png"], output


def wrote(path: str):
    def check(root: Path, output: str) -> None:
        assert (root / path).exists(), output
    return check


CASES = [
    # -- light files ---------------------------------------------------------------------------
    Case(1, "count disagrees", INFO, BAD, ("dirs.lp, line 1", "says 70 lights but 17"),
         set_lp(lp_text(LINES, 70))),
    Case(1, "huge count", INFO, BAD, ("dirs.lp, line 1", "99999999999999999999"),
         set_lp(lp_text(LINES, 99999999999999999999))),
    Case(1, "empty light file", INFO, BAD, ("dirs.lp", "empty"), set_lp("")),
    Case(1, "count line only", INFO, BAD, ("dirs.lp, line 1", "says 17 lights but 0"),
         set_lp("17\n")),
    Case(2, "comma decimals", INFO, BAD, ("dirs.lp, line 4", "comma"),
         set_line(2, "image03.png 0,5 0,0 0,866")),
    Case(2, "missing z", INFO, BAD, ("dirs.lp, line 4", "filename x y z"),
         set_line(2, "image03.png 0.5 0.1")),
    Case(2, "CSV separators", INFO, BAD, ("dirs.lp, line 2",),
         lambda c: (c / "dirs.lp").write_text(lp_text([line.replace(" ", ",") for line in LINES]))),
    Case(3, "extra column on one line", INFO, BAD, ("dirs.lp, line 5", "expected 3", "image04.png"),
         set_line(3, LINES[3] + " 0.5")),
    Case(4, "extra column on every line, --folder-order", INFO + ["--folder-order"], BAD,
         ("dirs.lp, line 2", "expected 3"), set_lp(lp_text([line + " 1.0" for line in LINES]))),
    Case(5, "negative z", INFO, BAD, ("dirs.lp, line 7", "below the horizon", "--full-sphere"),
         set_line(5, "image06.png 0.6 0.0 -0.8")),
    Case(6, "vectors of length 2", INFO, OK, ("not unit length", "line 9"),
         set_line(7, lp_line("image08.png", 2 * DIRECTIONS[7]))),
    Case(7, "nan", INFO, BAD, ("dirs.lp, line 10",), set_line(8, "image09.png 0.1 0.2 nan")),
    Case(7, "inf", INFO, BAD, ("dirs.lp, line 10",), set_line(8, "image09.png inf 0.2 0.9")),
    Case(7, "1e999", INFO, BAD, ("dirs.lp, line 10", "not finite"),
         set_line(8, "image09.png 0.1 0.2 1e999")),
    Case(8, "duplicate direction", INFO, BAD, ("line 11", "image01.png", "image10.png",
                                               "same direction"),
         set_line(9, lp_line("image10.png", DIRECTIONS[0]))),
    Case(9, "same image on two lines", INFO, BAD, ("image10.png", "line 11", "line 12"),
         set_line(10, lp_line("image10.png", DIRECTIONS[10]))),
    Case(10, "missing image", INFO, BAD, ("dirs.lp, line 14", "'nothere.png' not found"),
         set_line(12, lp_line("nothere.png", DIRECTIONS[12]))),
    Case(10, "the name is a folder", INFO, BAD, ("dirs.lp, line 14", "'sub.png' not found"),
         all_of(set_line(12, lp_line("sub.png", DIRECTIONS[12])),
                lambda c: (c / "sub.png").mkdir())),
    # -- image files ---------------------------------------------------------------------------
    Case(11, "truncated JPEG", INFO, BAD, ("image03.jpg",),
         with_image(2, "image03.jpg", lambda p: p.write_bytes(jpeg_bytes()[:120]))),
    Case(11, "text as .jpg", INFO, BAD, ("image03.jpg", "cannot decode"),
         with_image(2, "image03.jpg", lambda p: p.write_text("not a photograph"))),
    Case(11, "zero-byte PNG", INFO, BAD, ("image03.png", "cannot decode"),
         lambda c: (c / "image03.png").write_bytes(b"")),
    Case(12, "JPEG with corrupt scan data", INFO, BAD, ("image03.jpg", "corrupt", "--allow-corrupt"),
         with_image(2, "image03.jpg", corrupt_jpeg)),
    Case(12, "corrupt JPEG with --allow-corrupt", INFO + ["--allow-corrupt"], OK,
         ("warning", "image03.jpg", "corrupt"), with_image(2, "image03.jpg", corrupt_jpeg)),
    Case(13, "other size", INFO, BAD, ("image05.png", "11x10", "12x10", "same size"),
         lambda c: write_png8(c / "image05.png", np.zeros((10, 11, 3), np.uint8))),
    Case(13, "rotated", INFO, BAD, ("image05.png", "10x12"),
         lambda c: write_png8(c / "image05.png", np.zeros((12, 10, 3), np.uint8))),
    Case(13, "gray among RGB", INFO, BAD, ("image05.png", "1 channel(s)", "3 channel(s)"),
         lambda c: write_png8(c / "image05.png", np.zeros((10, 12), np.uint8))),
    Case(14, "16-bit PNG among 8-bit ones", INFO, OK, ("16,8-bit",),
         lambda c: write_png16(c / "image05.png", np.full((10, 12, 3), 30000))),
    Case(15, "16-bit PNG holding 0-255 values", INFO, OK, ("image05.png", "0..255"),
         lambda c: write_png16(c / "image05.png", np.full((10, 12, 3), 200))),
    # -- finding the light file and the images -------------------------------------------------
    Case(16, "no light file", INFO, BAD, ("no light file",), lambda c: (c / "dirs.lp").unlink()),
    Case(16, "two light files", INFO, BAD, ("a.lp, b.lp",),
         lambda c: [(c / "dirs.lp").rename(c / "a.lp"), (c / "b.lp").write_text(lp_text(LINES))]),
    Case(16, "dirs.lp next to an old .lp", INFO, OK, ("dirs.lp",),
         lambda c: (c / "old.lp").write_text("3\nx.png 0 0 1\n")),
    Case(17, "spaces and unicode in names", INFO, OK, ("lights      17",),
         renamed(3, "photo ünïcode 04.png")),
    Case(17, "latin-1 with CRLF", INFO, OK, ("lights      17",),
         all_of(renamed(3, "photo_é.png"), lambda c: (c / "dirs.lp").write_bytes(
             (c / "dirs.lp").read_text().replace("\n", "\r\n").encode("latin-1")))),
    Case(17, "BOM with tabs", INFO, OK, ("lights      17",), encoded_lp("utf-8-sig", "\n", "\t")),
    Case(18, "../../etc/passwd", INFO, BAD, ("dirs.lp, line 2", "not found"),
         set_line(0, lp_line("../../../../../../etc/passwd", DIRECTIONS[0]))),
    Case(18, "../x.png beside the capture", INFO, BAD, ("dirs.lp, line 2", "not found"),
         all_of(set_line(0, lp_line("../x.png", DIRECTIONS[0])),
                lambda c: shutil.copy(c / NAMES[0], c.parent / "x.png"),
                lambda c: (c / NAMES[0]).unlink())),
    Case(18, "absolute path", INFO, BAD, ("dirs.lp, line 2", "not found"),
         set_line(0, lp_line("/etc/hostname.png", DIRECTIONS[0]))),
    Case(19, "Windows path whose base name matches 2 files", INFO, BAD,
         ("dirs.lp, line 2", "ambiguous", "a/image01.png", "b/image01.png"), ambiguous_windows_path),
    Case(20, "symlink loop inside", INFO, OK, ("lights      17",), symlink_loop),
    Case(20, "capture path is a loop", ["info", "{inputs}/loop"], BAD, ("no such file",),
         lambda c: (c.parent / "loop").symlink_to(c.parent / "loop")),
    Case(21, "100 000 light lines", INFO, BAD,
         ("dirs.lp", "100000 images of 400x400x3", "GiB", "--scale", "--crop"), many_lights(100_000)),
    Case(22, "NaN and Inf EXR pixels", INFO, BAD, ("image05.exr", "2 NaN or Inf"),
         exr_capture(lambda im: im.__setitem__((slice(0, 1), slice(0, 2), 0), [np.nan, np.inf]))),
    Case(22, "mask of the wrong size", INFO, BAD, ("mask.png", "5x4", "12x10"),
         exr_capture(mask_size=(5, 4))),
    Case(23, "negative EXR pixels", INFO, OK, ("3 negative pixel values", "image05.exr",
                                               "clamped to 0"),
         exr_capture(lambda im: im.__setitem__((0, slice(0, 3), 1), -0.5))),
    # -- capture that the models cannot use -----------------------------------------------------
    Case(24, "one light", RELIGHT, BAD, ("{cap}/dirs.lp", "at least 3"), lights(DIRECTIONS[-1:])),
    Case(24, "three coplanar lights", RELIGHT, BAD, ("{cap}/dirs.lp", "surround"),
         lights(np.array([[0.5, 0.0, 0.866], [0.0, 0.5, 0.866], [-0.5, 0.0, 0.866]]))),
    Case(24, "5 lights for ptm", RELIGHT + ["--method", "ptm"], BAD, ("{cap}/dirs.lp", "ptm", "6"),
         lights(DIRECTIONS[[0, 4, 8, 12, 16]])),
    # -- load options ---------------------------------------------------------------------------
    Case(25, "--crop outside", INFO + ["--crop", "4,4,10,10"], BAD, ("--crop", "outside")),
    Case(25, "--crop negative", INFO + ["--crop", "-1,0,4,4"], BAD, ("--crop",)),
    Case(25, "--crop of size 0", INFO + ["--crop", "0,0,0,4"], BAD, ("--crop",)),
    Case(25, "--crop in floats", INFO + ["--crop", "0.5,0,4,4"], BAD, ("--crop",)),
    Case(25, "--crop of 3 values", INFO + ["--crop", "0,0,4"], BAD, ("--crop",)),
    Case(26, "--scale 0", INFO + ["--scale", "0"], BAD, ("--scale", "(0, 4]")),
    Case(26, "--scale -1", INFO + ["--scale", "-1"], BAD, ("--scale",)),
    Case(26, "--scale nan", INFO + ["--scale", "nan"], BAD, ("--scale",)),
    Case(27, "--scale 16", INFO + ["--scale", "16"], BAD, ("--scale", "(0, 4]")),
    Case(27, "--scale 4 of large images", ["upsample", "{cap}", "-o", "{out}", "--scale", "4",
                                           "--tile-size", "0"], BAD,
         ("dirs.lp", "GiB of memory", "--scale", "--crop"), big_first_image),
    Case(27, "--scale 4 of large images, tiled", ["upsample", "{cap}", "-o", "{out}", "--scale",
                                                  "4"], BAD,
         ("{out}", "of disk space", "--scale", "--crop"), big_first_image),
    # -- relight --------------------------------------------------------------------------------
    Case(28, "--light of 2 values", RELIGHT + ["--light", "0.3,0.2"], BAD, ("--light",)),
    Case(28, "--light 0,0,0", RELIGHT + ["--light", "0,0,0"], BAD, ("--light",)),
    Case(28, "--light nan,0,1", RELIGHT + ["--light", "nan,0,1"], BAD, ("--light",)),
    Case(29, "--light below the horizon", RELIGHT + ["--light", "0,0,-1"], BAD,
         ("--light", "horizon")),
    Case(30, "--envmap that is text", RELIGHT + ["--envmap", "{inputs}/map.exr"], BAD, ("map.exr",),
         beside("map.exr", "not an image")),
    Case(30, "junk .hdr", RELIGHT + ["--envmap", "{inputs}/map.hdr"], BAD, ("map.hdr",),
         beside("map.hdr", "#?RADIANCE\njunk")),
    Case(30, "missing --envmap", RELIGHT + ["--envmap", "{inputs}/none.exr"], BAD, ("none.exr",)),
    Case(30, "--envmap that is a .lp", RELIGHT + ["--envmap", "{cap}/dirs.lp"], BAD, ("dirs.lp",)),
    Case(31, "--area-radius -5", RELIGHT + ["--area-radius", "-5"], BAD, ("--area-radius",)),
    Case(31, "--area-radius 200", RELIGHT + ["--area-radius", "200"], BAD, ("--area-radius",)),
    Case(31, "--area-radius with --envmap", RELIGHT + ["--area-radius", "5", "--envmap", "x.hdr"],
         BAD, ("--area-radius", "--envmap")),
    Case(32, "--exposure 1e6", RELIGHT + ["--exposure", "1e6"], BAD, ("--exposure", "20")),
    Case(33, "--exposure nan", RELIGHT + ["--exposure", "nan"], BAD, ("--exposure",)),
    Case(33, "--rotate nan", RELIGHT + ["--rotate", "nan"], BAD, ("--rotate",)),
    Case(34, "--method foo", RELIGHT + ["--method", "foo"], BAD, ("--method", "foo")),
    Case(34, "--encoding gamma:-2", RELIGHT + ["--encoding", "gamma:-2"], BAD,
         ("gamma:-2", "--encoding")),
    Case(34, "-o x.txt", ["relight", "{cap}", "-o", "{out}.txt"], BAD, ("-o", ".txt")),
    # -- outputs --------------------------------------------------------------------------------
    Case(35, "convert into an empty folder", ["convert", "{cap}", "{out}"], OK, (),
         lambda c: (c.parent.parent / "out").mkdir(), wrote("out/dirs.lp")),
    Case(35, "segment into an empty folder", ["segment", "{cap}", "-o", "{out}", "--workers", "1"],
         OK, (), lambda c: (c.parent.parent / "out").mkdir(), wrote("out/maps.zarr")),
    Case(35, "convert into a folder that holds files", ["convert", "{cap}", "{out}"], BAD,
         ("already exists", "--overwrite"), lambda c: (c.parent.parent / "out").mkdir() or
         (c.parent.parent / "out" / "keep.txt").write_text("mine")),
    Case(35, "upsample into a folder that holds files", ["upsample", "{cap}", "-o", "{out}"], BAD,
         ("already exists", "--overwrite"), lambda c: (c.parent.parent / "out").mkdir() or
         (c.parent.parent / "out" / "keep.txt").write_text("mine")),
    Case(36, "segment -o the input --overwrite", ["segment", "{cap}", "-o", "{cap}", "--overwrite"],
         BAD, ("{cap}",)),
    Case(36, "convert into the input's parent --overwrite",
         ["convert", "{cap}", "{inputs}", "--overwrite"], BAD, ("{inputs}",)),
    Case(37, "relight -o an image of the capture", ["relight", "{cap}", "-o", "{cap}/image01.png",
                                                    "--overwrite"], BAD, ("image01.png",)),
    Case(37, "relight onto a file that exists", ["relight", "{cap}", "-o", "{inputs}/keep.png"], BAD,
         ("keep.png", "--overwrite"), beside("keep.png", "keep me")),
    Case(38, "evaluate --json the light file", EVALUATE + ["--holdout", "4", "--json", "{cap}/dirs.lp"],
         BAD, ("dirs.lp",)),
    Case(38, "evaluate --json the light file --overwrite",
         EVALUATE + ["--holdout", "4", "--json", "{cap}/dirs.lp", "--overwrite"], BAD, ("dirs.lp",)),
    Case(40, "relight -o X.png where X.png is a folder", ["relight", "{cap}", "-o", "{out}.png",
                                                         "--overwrite"], BAD,
         ("out.png", "is a folder"), lambda c: (c.parent.parent / "out.png").mkdir(), no_temp_files),
    # -- zarr stores ----------------------------------------------------------------------------
    Case(41, "zarr name ../../../x.exr", ["convert", "{inputs}/store.zarr", "{out}"], BAD,
         ("store.zarr", "../../../x.exr"), names_to("../../../x.exr")),
    Case(41, "zarr absolute name", ["convert", "{inputs}/store.zarr", "{out}"], BAD,
         ("store.zarr", "/tmp/x.exr"), names_to("/tmp/x.exr")),
    Case(42, "zarr direction below the horizon", ["info", "{inputs}/store.zarr"], BAD,
         ("store.zarr", "horizon"), direction_to([0.6, 0.0, -0.8])),
    Case(42, "zarr zero direction", ["info", "{inputs}/store.zarr"], BAD,
         ("store.zarr", "zero or not finite"), direction_to([0.0, 0.0, 0.0])),
    Case(42, "zarr NaN direction", ["info", "{inputs}/store.zarr"], BAD,
         ("store.zarr", "zero or not finite"), direction_to([float("nan"), 0.0, 1.0])),
    # -- evaluate -------------------------------------------------------------------------------
    Case(43, "--holdout 1", EVALUATE + ["--holdout", "1"], BAD, ("--holdout 1", "K >= 2")),
    Case(43, "--holdout 0", EVALUATE + ["--holdout", "0"], BAD, ("--holdout 0",)),
    Case(43, "--holdout -3", EVALUATE + ["--holdout", "-3"], BAD, ("--holdout -3",)),
    Case(44, "--holdout 100 on 17 lights", EVALUATE + ["--holdout", "100"], BAD,
         ("--holdout 100", "1 test lights", "at least 3")),
    Case(45, "--test capture of another size", EVALUATE + ["--test", "{inputs}/test"], BAD,
         ("{inputs}/test", "10x8", "12x10"), other_test_capture(size=(10, 8))),
    Case(46, "--test equal to the training capture", EVALUATE + ["--test", "{cap}"], BAD,
         ("17 of 17 test directions", "0.5 deg", "--allow-overlap")),
    Case(46, "--test equal, --allow-overlap", EVALUATE + ["--test", "{cap}", "--allow-overlap"], OK,
         ("17 of 17 test directions", "warning")),
    Case(46, "--test of other directions", EVALUATE + ["--test", "{inputs}/test"], OK,
         ("3 test lights",), other_test_capture()),
    # -- upsample, segment and their configuration ----------------------------------------------
    Case(47, "--levels 5", ["upsample", "{cap}", "-o", "{out}", "--levels", "5"], BAD, ("--levels 5",)),
    Case(47, "--levels -1", ["upsample", "{cap}", "-o", "{out}", "--levels", "-1"], BAD,
         ("--levels -1",)),
    Case(48, "config with an unknown key", ["segment", "{cap}", "-o", "{out}", "--config",
                                            "{inputs}/config.json"], BAD, ("config.json", "f_hilight"),
         config({"segmentation": {"f_hilight": 3}})),
    Case(48, "missing config file", ["segment", "{cap}", "-o", "{out}", "--config",
                                     "{inputs}/none.json"], BAD, ("none.json",)),
    Case(49, "config value that is not a number", ["segment", "{cap}", "-o", "{out}", "--config",
                                                   "{inputs}/config.json"], BAD,
         ("config.json", "f_highlight", "three"), config({"segmentation": {"f_highlight": "three"}})),
    Case(49, "config that is not JSON", ["segment", "{cap}", "-o", "{out}", "--config",
                                         "{inputs}/config.json"], BAD, ("config.json", "line 1"),
         config("{levels: 2")),
    Case(50, "config levels as a string", ["upsample", "{cap}", "-o", "{out}", "--config",
                                           "{inputs}/config.json"], BAD, ("config.json", "levels"),
         config({"levels": "2"})),
    Case(50, "config that is a list", ["segment", "{cap}", "-o", "{out}", "--config",
                                       "{inputs}/config.json"], BAD, ("config.json",), config([1, 2])),
    Case(51, "config f_highlight -1", ["segment", "{cap}", "-o", "{out}", "--config",
                                       "{inputs}/config.json"], BAD, ("config.json", "f_highlight"),
         config({"segmentation": {"f_highlight": -1}})),
    Case(51, "config radius -3", ["segment", "{cap}", "-o", "{out}", "--config",
                                  "{inputs}/config.json"], BAD, ("config.json", "radius"),
         config({"hole_filling": {"radius": -3}})),
    Case(51, "config f_lit NaN", ["segment", "{cap}", "-o", "{out}", "--config",
                                  "{inputs}/config.json"], BAD, ("config.json", "f_lit"),
         config('{"shadows": {"f_lit": NaN}}')),
    Case(51, "config 'false' for a boolean", ["segment", "{cap}", "-o", "{out}", "--config",
                                              "{inputs}/config.json"], BAD,
         ("config.json", "cosine_prior"), config({"shadows": {"cosine_prior": "false"}})),
    Case(52, "--workers 0", ["segment", "{cap}", "-o", "{out}", "--workers", "0"], BAD, ("--workers",)),
    Case(52, "--workers -2", ["segment", "{cap}", "-o", "{out}", "--workers", "-2"], BAD,
         ("--workers",)),
    Case(57, "--strip 1,99", ["segment", "{cap}", "-o", "{out}", "--strip", "1,99"], BAD,
         ("--strip", "1..17")),
    Case(57, "--strip 3,3", ["segment", "{cap}", "-o", "{out}", "--strip", "3,3"], BAD, ("--strip",)),
    Case(58, "--strip-levels -1", ["segment", "{cap}", "-o", "{out}", "--strip", "1,2",
                                   "--strip-levels", "-1"], BAD, ("--strip-levels",)),
    Case(58, "--strip-levels 30", ["segment", "{cap}", "-o", "{out}", "--strip", "1,2",
                                   "--strip-levels", "30"], BAD, ("--strip-levels",)),
    Case(59, "demo --size 0x0", ["demo", "-o", "{out}", "--size", "0x0"], BAD, ("--size", "16")),
    Case(59, "demo --size abc", ["demo", "-o", "{out}", "--size", "abc"], BAD, ("--size",)),
    Case(59, "demo --size 5000x16", ["demo", "-o", "{out}", "--size", "5000x16"], BAD,
         ("--size", "4096")),
    Case(60, "convert onto a file that exists, --overwrite",
         ["convert", "{cap}", "{out}", "--overwrite"], OK, (),
         lambda c: (c.parent.parent / "out").write_text("old"), no_backup),
]


def _param(case: Case):
    return pytest.param(case, id=f"{case.row:02d} {case.name}", marks=list(case.marks))


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_case(case: Case, base: Path, tmp_path: Path) -> None:
    inputs = tmp_path / "inputs"
    cap = inputs / "cap"
    shutil.copytree(base / "cap", cap, symlinks=True)
    if case.build is not None:
        _build(case.build, cap, base)
    before = tree_hashes(inputs)
    names = {"cap": cap, "inputs": inputs, "out": tmp_path / "out"}
    result = CliRunner().invoke(main, [a.format(**names) for a in case.args])
    output = result.output
    assert result.exit_code == case.rc, output
    assert "Traceback" not in output, output
    if case.rc == BAD:  # ours, or click's usage error
        assert output.startswith("error:") or "\nError: " in output, output
    for fragment in case.says:
        assert fragment.format(**names) in output, f"{fragment!r} not in {output!r}"
    assert tree_hashes(inputs) == before, "an input file changed"
    if case.check is not None:
        case.check(tmp_path, output)


def _build(build: Callable[[Path], None], cap: Path, base: Path) -> None:
    """Run a case's builder; zarr builders find the base store through ``base``."""
    global _BASE
    _BASE = base
    build(cap)


_BASE: Path | None = None


def test_every_row_of_the_case_list_is_a_case() -> None:
    rows = {c.row for c in CASES} | {row for row, _ in PROCESS_ROWS}
    assert rows == set(range(1, 61))


# ---------------------------------------------------------------------------------------------
# Rows that need a process of their own: signals, the environment, another user
# ---------------------------------------------------------------------------------------------

PROCESS_ROWS = [(39, "read-only output folder"), (53, "SIGINT then --resume"),
                (54, "resume after a changed input"), (55, "SIGKILL then --resume"),
                (56, "NUMBA_THREADING_LAYER=omp")]


@pytest.fixture
def capture(base: Path, tmp_path: Path) -> Path:
    cap = tmp_path / "inputs" / "cap"
    shutil.copytree(base / "cap", cap)
    return cap


UPSAMPLE = ["upsample", "{cap}", "-o", "{out}", "--levels", "1", "--no-priors", "--workers", "1"]


def _args(template: list[str], cap: Path, out: Path) -> list[str]:
    return [a.format(cap=cap, out=out) for a in template]


def test_row_39_read_only_output_folder(capture: Path) -> None:
    """As it happens to users: a folder they may not write, for an unprivileged user (CI runs
    as root, which writes anywhere, so root runs the commands as ``nobody`` via setpriv). All
    five commands refuse before loading the capture."""
    root = Path(tempfile.mkdtemp(prefix="relume-ro-"))
    try:
        shutil.copytree(capture, root / "cap")
        (root / "ro").mkdir()
        (root / "home").mkdir()
        for path in [root, root / "cap", *(root / "cap").iterdir()]:
            path.chmod(0o755 if path.is_dir() else 0o644)
        (root / "home").chmod(0o777)
        (root / "ro").chmod(0o555)
        script = (
            "import sys\nfrom click.testing import CliRunner\nimport relume.cli as cli\n"
            "cli._load = lambda *a, **k: sys.exit('loaded the capture before checking the output')\n"
            f"cap, ro = {str(root / 'cap')!r}, {str(root / 'ro')!r}\n"
            "commands = [['convert', cap, ro + '/conv'], ['segment', cap, '-o', ro + '/seg'],\n"
            "            ['relight', cap, '-o', ro + '/r.png'], ['upsample', cap, '-o', ro + '/up'],\n"
            "            ['evaluate', cap, '--holdout', '4', '--json', ro + '/e.json']]\n"
            "for args in commands:\n"
            "    r = CliRunner().invoke(cli.main, args)\n"
            "    print(r.exit_code, r.output.replace('\\n', ' '))\n")
        command = [sys.executable, "-c", script]
        if os.geteuid() == 0:
            if shutil.which("setpriv") is None:
                pytest.skip("root without setpriv cannot run as an unprivileged user")
            command = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"] + command
        env = {**os.environ, "HOME": str(root / "home"), "MPLCONFIGDIR": str(root / "home"),
               "NUMBA_CACHE_DIR": str(root / "home")}
        done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
        assert done.returncode == 0, done.stderr
        lines = done.stdout.strip().splitlines()
        assert len(lines) == 5, done.stdout + done.stderr
        for line in lines:
            assert line.startswith(f"{BAD} error:") and str(root / "ro") in line, line
            assert "permission" in line or "read-only" in line, line
        assert list((root / "ro").iterdir()) == []
    finally:
        (root / "ro").chmod(0o755)
        shutil.rmtree(root, ignore_errors=True)


def test_rows_53_54_interrupt_then_resume(capture: Path, tmp_path: Path, monkeypatch) -> None:
    """Row 53: Ctrl-C during synthesis exits 130 and keeps the finished stages; row 54: a
    resume after a changed image, or other --levels, is refused naming the change; the same
    command with --resume then finishes."""
    out = tmp_path / "dense"
    args = _args(UPSAMPLE, capture, out)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    with monkeypatch.context() as patch:
        patch.setattr("relume.pipeline.synthesise_all", interrupted)
        result = CliRunner().invoke(main, args)
    assert result.exit_code == 130 and "--resume" in result.output, result.output
    before = tree_hashes(capture)
    levels = CliRunner().invoke(main, [a if a != "1" else "2" for a in args] + ["--resume"])
    assert levels.exit_code == BAD and "cannot resume" in levels.output, levels.output
    changed = tmp_path / "changed"
    shutil.copytree(capture, changed)
    write_png8(changed / "image05.png", np.zeros((10, 12, 3), np.uint8))
    image = CliRunner().invoke(main, _args(UPSAMPLE, changed, out) + ["--resume"])
    assert image.exit_code == BAD and "cannot resume" in image.output, image.output
    resumed = CliRunner().invoke(main, args + ["--resume"])
    assert resumed.exit_code == 0 and "(resumed)" in resumed.output, resumed.output
    assert relume.load(out).n > 17 and tree_hashes(capture) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["changed", "dense", "inputs"]


def test_row_55_sigkill_then_resume(capture: Path, tmp_path: Path) -> None:
    """SIGKILL while synthesised images are being written (after a temporary file is complete,
    before its rename), then --resume: a clean output, no temporary file left anywhere."""
    out = tmp_path / "dense"
    script = (
        "import os, signal, sys\nimport relume.cli\n"
        "replace = os.replace\n"
        "def killing_replace(src, dst, *a, **k):\n"
        "    if os.path.basename(str(src)).startswith('.') and str(dst).endswith('.exr') \\\n"
        "            and 'relume-work' in str(dst):\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return replace(src, dst, *a, **k)\n"
        "os.replace = killing_replace\n"
        "sys.argv = ['relume'] + sys.argv[1:]\nrelume.cli.main()\n")
    killed = subprocess.run([sys.executable, "-c", script, *_args(UPSAMPLE, capture, out)],
                            capture_output=True, text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    resumed = CliRunner().invoke(main, _args(UPSAMPLE, capture, out) + ["--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dense", "inputs"]
    assert [p for p in out.rglob(".*")] == []
    assert relume.load(out).n > 17


def test_row_56_numba_threading_layer_in_the_environment(capture: Path, tmp_path: Path) -> None:
    env = {**os.environ, "NUMBA_THREADING_LAYER": "omp", "OMP_NUM_THREADS": "100000"}
    done = subprocess.run([sys.executable, "-m", "relume.cli", "segment", str(capture), "-o",
                           str(tmp_path / "seg"), "--workers", "2"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "seg" / "maps.zarr").is_dir()
