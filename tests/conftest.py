"""Shared fixtures: tiny captures written to a temporary folder (never files from ../shared)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest


def ring_directions(count: int = 8, elevation_deg: float = 40.0, zenith: bool = True) -> np.ndarray:
    """A ring of lights at one elevation, plus the zenith."""
    azimuth = np.linspace(0, 2 * np.pi, count, endpoint=False)
    e = np.radians(elevation_deg)
    ring = np.stack([np.cos(azimuth) * np.cos(e), np.sin(azimuth) * np.cos(e),
                     np.full(count, np.sin(e))], axis=1)
    return np.vstack([ring, [[0.0, 0.0, 1.0]]]) if zenith else ring


def write_png8(path: Path, image: np.ndarray) -> None:
    """Write an 8-bit RGB (or grey) PNG from uint8 values."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = image[..., ::-1] if image.ndim == 3 else image
    assert cv2.imwrite(str(path), np.ascontiguousarray(data))


def make_rti_folder(folder: Path, directions: np.ndarray | None = None, size=(8, 6),
                    names: list[str] | None = None, lp_text: str | None = None,
                    seed: int = 0) -> Path:
    """An RTI folder: one small PNG per light and a ``dirs.lp`` (or the given text)."""
    directions = ring_directions() if directions is None else directions
    names = names or [f"image{i + 1:02d}.png" for i in range(len(directions))]
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        write_png8(folder / name, rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    if lp_text is None:
        lp_text = f"{len(names)}\n" + "".join(
            f"{n} {x:.6f} {y:.6f} {z:.6f}\n" for n, (x, y, z) in zip(names, directions))
    (folder / "dirs.lp").write_text(lp_text)
    return folder


@pytest.fixture
def rti_folder(tmp_path: Path) -> Path:
    """A valid 9-light RTI folder of 8x6 PNG images."""
    return make_rti_folder(tmp_path / "capture")


# Tasks of the executor tests (module-level, so that worker processes can unpickle them)

def weighted_row(item, inputs):
    """A task over numpy inputs: one row of a matrix, scaled, plus a column of a Fortran array."""
    row, scale = item
    return inputs["matrix"][row] * scale + inputs["columns"][:, row % 3].sum()


def fail_at_seven(item, inputs):
    if item == 7:
        raise ValueError(f"item {item} is bad")
    return item * inputs["factor"]


def run_cli(*args):
    """``relume ARGS`` in this process (click's runner; stderr mixed into ``output``)."""
    from click.testing import CliRunner

    from relume.cli import main

    return CliRunner().invoke(main, [str(a) for a in args])


def save_scene_capture(folder, width: int, height: int, lights: int):
    """A small capture of the analytic scene saved as an RTI folder; returns ``folder``."""
    import relume
    from relume.synthetic import default_scene, dome_directions, render_field

    relume.save(render_field(default_scene(width=width, height=height),
                             dome_directions(lights)), folder)
    return folder


@pytest.fixture
def counted_tiles(monkeypatch) -> list:
    """The indices of the tiles whose task runs (:mod:`relume.tiling`), in order."""
    from relume import tiling

    computed = []
    tile_task = tiling._tile_task

    def counting_task(tile, inputs):
        computed.append(tile.index)
        return tile_task(tile, inputs)

    monkeypatch.setattr(tiling, "_tile_task", counting_task)
    return computed
