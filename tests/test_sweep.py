"""``relume sweep``: a light circling the object, as an MP4 and a GIF preview."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

import relume
from relume.cli import EXIT_BAD_INPUT, main
from relume.sweep import (circle_directions, frames_at_once, pad_to_even, render_sweep,
                          write_gif, write_video)
from relume.synthetic import default_scene, dome_directions, render_field

WIDTH, HEIGHT = 27, 19   # odd on purpose: frames must be padded to even sizes


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def read_video(path: Path) -> tuple[tuple[int, int], int]:
    """(width, height) and frame count of a video, decoded by imageio-ffmpeg's reader."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    return tuple(meta["size"]), sum(1 for _ in reader)


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sweep") / "capture"
    relume.save(render_field(default_scene(width=WIDTH, height=HEIGHT), dome_directions(24)),
                folder)
    return folder


@pytest.mark.parametrize("elevation, frames", [(30.0, 120), (5.0, 7), (90.0, 2)])
def test_circle_directions_keep_elevation_and_count(elevation: float, frames: int) -> None:
    directions = circle_directions(elevation, frames)
    assert directions.shape == (frames, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arcsin(directions[:, 2])), elevation, atol=1e-9)


def test_circle_directions_turn_once_in_equal_steps() -> None:
    directions = circle_directions(30.0, 8)
    azimuth = np.degrees(np.arctan2(directions[:, 1], directions[:, 0])) % 360
    np.testing.assert_allclose(azimuth, np.arange(8) * 45.0, atol=1e-9)


class Constant:
    """A stand-in model whose image is its brightness times the light's z."""

    def __init__(self, brightness: float) -> None:
        self.brightness = brightness

    def render(self, direction) -> np.ndarray:
        return np.full((HEIGHT, WIDTH, 3), self.brightness * direction[2], np.float32)


def test_frames_are_even_srgb8_panels_in_order() -> None:
    frames = render_sweep({"dim": Constant(0.2), "bright": Constant(1.0)},
                          circle_directions(90.0, 3), labels=False)
    assert frames.shape == (3, HEIGHT + 1, 2 * WIDTH, 3) and frames.dtype == np.uint8
    assert np.all(frames[:, :HEIGHT, :WIDTH] == relume.color.to_srgb8(np.float32(0.2)))
    assert np.all(frames[:, :HEIGHT, WIDTH:] == 255)
    assert np.all(frames[:, HEIGHT:] == 0)   # the padding row is black


def test_labels_mark_each_panel() -> None:
    plain, labelled = (render_sweep({"a": Constant(1.0), "b": Constant(1.0)},
                                    circle_directions(90.0, 2), labels=flag)
                       for flag in (False, True))
    changed = np.any(plain != labelled, axis=(0, 3))
    assert changed[:, :WIDTH].any() and changed[:, WIDTH:].any()
    assert not changed[-3:].any()   # the label sits in the top corner


def test_frames_rendered_in_blocks_are_the_frames_rendered_one_by_one(capture: Path) -> None:
    field = relume.load(capture)
    models = {"linear": relume.relight.fit(field, "linear"),
              "rbf": relume.relight.fit(field, "rbf")}
    directions = circle_directions(35.0, 7)
    one_by_one = render_sweep(models, directions)
    for block in (2, 3, 7, 50):             # a remainder, one block, more than the frames
        np.testing.assert_array_equal(render_sweep(models, directions, frames_at_once=block),
                                      one_by_one)
    with pytest.raises(ValueError, match="frames_at_once"):
        render_sweep(models, directions, frames_at_once=0)


def test_frames_at_once_fits_the_memory_budget() -> None:
    frame = 4 * 2 * 100 * 200 * 3                     # two panels of float32 RGB
    assert frames_at_once((100, 200, 3), 2, 10 * frame / 2**20) == 10
    assert frames_at_once((100, 200, 3), 2, 0.5 * frame / 2**20) == 1    # at least one


def test_pad_to_even() -> None:
    assert pad_to_even(np.ones((5, 7, 3), np.uint8)).shape == (6, 8, 3)
    assert pad_to_even(np.ones((4, 6, 3), np.uint8)).shape == (4, 6, 3)


def test_video_of_the_same_frames_is_the_same_file(tmp_path: Path) -> None:
    frames = render_sweep({"a": Constant(1.0)}, circle_directions(40.0, 5))
    write_video(frames, tmp_path / "a.mp4")
    write_video(frames, tmp_path / "b.mp4")
    assert (tmp_path / "a.mp4").read_bytes() == (tmp_path / "b.mp4").read_bytes()
    assert read_video(tmp_path / "a.mp4") == ((WIDTH + 1, HEIGHT + 1), 5)


def test_gif_preview_is_shrunk_and_subsampled(tmp_path: Path) -> None:
    frames = np.stack([np.full((40, 100, 3), 10 * i, np.uint8) for i in range(12)])
    write_gif(frames, tmp_path / "p.gif", max_width=50, max_frames=4)
    with Image.open(tmp_path / "p.gif") as gif:
        assert gif.size == (50, 20) and gif.n_frames == 4


def test_sweep_of_a_capture_writes_mp4_and_gif(capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.mp4"
    result = run_cli("sweep", capture, "--method", "linear", "--frames", "6", "--gif", "-o", out)
    assert result.exit_code == 0, result.output
    assert read_video(out) == ((WIDTH + 1, HEIGHT + 1), 6)
    with Image.open(out.with_suffix(".gif")) as gif:
        assert gif.size == (WIDTH + 1, HEIGHT + 1) and gif.n_frames >= 2


def test_compare_doubles_the_width(capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.mp4"
    result = run_cli("sweep", capture, "--method", "linear", "--compare", "nearest",
                     "--frames", "4", "-o", out)
    assert result.exit_code == 0, result.output
    assert read_video(out) == ((2 * WIDTH, HEIGHT + 1), 4)


def test_sweep_refuses_to_replace_without_overwrite(capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.mp4"
    out.write_bytes(b"keep")
    result = run_cli("sweep", capture, "--method", "linear", "--frames", "2", "-o", out)
    assert result.exit_code == EXIT_BAD_INPUT and out.read_bytes() == b"keep"


@pytest.mark.parametrize("option, value", [("--elevation", "0"), ("--elevation", "-10"),
                                           ("--elevation", "91"), ("--elevation", "nan"),
                                           ("--elevation", "inf"), ("--frames", "1"),
                                           ("--frames", "-3"), ("--method", "foo"),
                                           ("--compare", "foo")])
def test_bad_option_exits_2_naming_it(capture: Path, tmp_path: Path, option: str,
                                      value: str) -> None:
    out = tmp_path / "sweep.mp4"
    extra = [] if option == "--method" else ["--method", "linear"]
    result = run_cli("sweep", capture, *extra, option, value, "-o", out)
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    assert result.output.startswith("error:") and option in result.output, result.output
    assert "e.g." in result.output and not out.exists()


def test_output_must_be_mp4(capture: Path, tmp_path: Path) -> None:
    result = run_cli("sweep", capture, "--method", "linear", "-o", tmp_path / "sweep.avi")
    assert result.exit_code == EXIT_BAD_INPUT and "-o" in result.output


@pytest.fixture(scope="module")
def model_folder(capture: Path, tmp_path_factory) -> Path:
    """A superres model of the capture, written as ``relume fit`` does."""
    from relume.config import DEFAULTS

    config = DEFAULTS.with_overrides({"levels": 1, "execution.workers": 1,
                                      "priors.enabled": False})
    folder = tmp_path_factory.mktemp("model") / "capture.model"
    relume.fit(relume.load(capture), "superres", config=config).save(folder)
    return folder


def test_sweep_of_a_model_beside_linear(model_folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.mp4"
    result = run_cli("sweep", model_folder, "--compare", "linear", "--frames", "3", "-o", out)
    assert result.exit_code == 0, result.output
    assert read_video(out) == ((2 * WIDTH, HEIGHT + 1), 3)


@pytest.mark.parametrize("option, value", [("--method", "linear"), ("--config", "{cfg}")])
def test_a_model_sweeps_as_it_was_fitted(model_folder: Path, tmp_path: Path, option: str,
                                         value: str) -> None:
    config = tmp_path / "config.json"
    config.write_text('{"levels": 2}')
    result = run_cli("sweep", model_folder, option, value.format(cfg=config),
                     "-o", tmp_path / "sweep.mp4")
    assert result.exit_code == EXIT_BAD_INPUT and option in result.output, result.output
    assert not (tmp_path / "sweep.mp4").exists()
