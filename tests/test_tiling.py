"""Spatial tiles (issue 14): the grid, the memory bound, and a tiled run against an untiled
one, resumed, on several executors and through the CLI."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, save_scene_capture
from relume.capture import load_zarr
from relume.config import Config
from relume.errors import ConfigError
from relume.executor import ProcessExecutor, SerialExecutor
from relume.field import ReflectanceField
from relume.pipeline import upsample
from relume.segmentation import segment_field, whole_image_context, whole_image_fills
from relume.synthetic import default_scene, dome_directions, render_field
from relume.tiling import tile_grid, tile_memory_bytes, tiles_at_once

FAST = {"levels": 1, "priors.enabled": False, "output.format": "zarr", "tiling.halo": 64}


def tiled_config(tile_size: int, **overrides) -> Config:
    return Config().with_overrides(dict(FAST, **{"tiling.tile_size": tile_size}, **overrides))


@pytest.fixture(scope="module")
def wide_field():
    """A 256 x 64 capture: four 64-pixel tiles whose 64-pixel halos do not reach across it."""
    return render_field(default_scene(width=256, height=64), dome_directions(12))


@pytest.fixture(scope="module")
def untiled_images(wide_field, tmp_path_factory) -> np.ndarray:
    output = tmp_path_factory.mktemp("untiled") / "dense.zarr"
    upsample(wide_field, output, tiled_config(0), executor=SerialExecutor())
    return np.asarray(load_zarr(output).images)


def psnr(reference: np.ndarray, image: np.ndarray) -> float:
    mse = float(np.mean((reference.astype(np.float64) - image) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(float(reference.max()) ** 2 / mse)


# ---------------------------------------------------------------------------------------------
# The grid, the configuration and the memory bound
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("height, width, size, halo", [(200, 130, 64, 64), (64, 64, 64, 0),
                                                       (100, 300, 128, 64), (50, 70, 0, 64)])
def test_cores_cover_every_pixel_once_and_crops_hold_them(height, width, size, halo) -> None:
    covered = np.zeros((height, width), int)
    for tile in tile_grid(height, width, size, halo):
        covered[tile.core] += 1
        rows, cols = tile.crop
        assert rows.start >= 0 and cols.start >= 0 and rows.stop <= height and cols.stop <= width
        for core, crop, side in zip(tile.core, tile.crop, (height, width)):
            assert crop.start == max(core.start - halo, 0)
            assert crop.stop == min(core.stop + halo, side)
        inner_rows, inner_cols = tile.inner
        assert inner_rows.stop - inner_rows.start == tile.core[0].stop - tile.core[0].start
        assert tile.origin == (rows.start, cols.start)
    assert np.all(covered == 1)


def test_tile_sizes_off_the_grid_are_refused_with_the_fix() -> None:
    with pytest.raises(ConfigError, match=r"tiling.tile_size = 100 must be a multiple of 64 "
                                          r"\(e.g. 128\)"):
        Config().with_overrides({"tiling.tile_size": 100})
    with pytest.raises(ConfigError, match="tiling.halo"):
        Config().with_overrides({"tiling.halo": 10})
    tiling_config = Config().with_overrides({"tiling.tile_size": 256}).tiling
    assert tiling_config.tiles_image(256, 257) and not tiling_config.tiles_image(256, 256)
    assert not Config().with_overrides({"tiling.tile_size": 0}).tiling.tiles_image(9000, 9000)


def test_tile_size_is_part_of_the_hash_and_memory_limit_is_not() -> None:
    from relume.workfolder import config_hash

    base = config_hash(Config())
    assert config_hash(Config().with_overrides({"tiling.tile_size": 256})) != base
    assert config_hash(Config().with_overrides({"execution.memory_limit": 4096})) == base


def test_memory_limit_bounds_the_tiles_at_once_not_below_one() -> None:
    config = Config().with_overrides({"levels": 1})
    each = tile_memory_bytes(60, 3, config)
    assert tiles_at_once(60, 3, config, 8) == 8                       # no limit
    for fitting in (1, 2, 3):
        limited = config.with_overrides({"execution.memory_limit": fitting * each // 2 ** 20 + 1})
        assert tiles_at_once(60, 3, limited, 8) == fitting
    tiny = config.with_overrides({"execution.memory_limit": 1})
    assert tiles_at_once(60, 3, tiny, 8) == 1
    # the estimate grows with the tile and the lights, never with the image
    assert tile_memory_bytes(60, 3, config.with_overrides({"tiling.tile_size": 1024})) > each
    assert tile_memory_bytes(120, 3, config) > each


# ---------------------------------------------------------------------------------------------
# Tiled against untiled
# ---------------------------------------------------------------------------------------------

def test_one_tile_of_the_whole_image_is_the_paper_path(tmp_path: Path) -> None:
    """Tiles whose halo reaches across the image see what the untiled run sees: same bytes."""
    field = render_field(default_scene(width=128, height=64), dome_directions(12))
    upsample(field, tmp_path / "whole.zarr", tiled_config(0), executor=SerialExecutor())
    upsample(field, tmp_path / "tiled.zarr", tiled_config(64), executor=SerialExecutor())
    whole, tiled = load_zarr(tmp_path / "whole.zarr"), load_zarr(tmp_path / "tiled.zarr")
    np.testing.assert_array_equal(np.asarray(whole.images), np.asarray(tiled.images))
    np.testing.assert_array_equal(whole.directions, tiled.directions)
    assert whole.names == tiled.names


@pytest.mark.parametrize("whole_image_fill, shadow_halo",
                         [(False, 64), (True, 64), (False, 0)])
def test_tiles_beyond_the_halo_stay_close_to_untiled(wide_field, untiled_images,
                                                     tmp_path: Path, whole_image_fill,
                                                     shadow_halo) -> None:
    output = tmp_path / "tiled.zarr"
    lines = []
    config = tiled_config(64, **{"tiling.whole_image_fill": whole_image_fill,
                                 "tiling.shadow_halo": shadow_halo})
    upsample(wide_field, output, config, executor=ProcessExecutor(2), echo=lines.append)
    tiled = load_zarr(output)
    assert tiled.n == len(untiled_images) > wide_field.n
    assert psnr(untiled_images, np.asarray(tiled.images)) >= 50
    np.testing.assert_array_equal(np.asarray(tiled.images[:wide_field.n]), wide_field.images)
    assert any(line.startswith("context:") and "4 tiles of 64 px" in line for line in lines)
    filling = [line for line in lines if line.startswith("hole filling:")
               and f"{wide_field.n} of {wide_field.n} images" in line]
    assert len(filling) == int(whole_image_fill)
    assert ("  hole filling" in "\n".join(lines)) == whole_image_fill   # the summary's stage
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())   # work folder removed
    reports = tiled.metadata["field"]["edge_reports"]
    edges = [(r["level"], tuple(r["ends"])) for r in reports]
    assert len(edges) == len(set(edges))             # one report per edge, naming its tiles


def test_a_tiles_shadow_window_is_its_own_maps_inside_a_ring_labelled_from_the_images(
        wide_field) -> None:
    from types import SimpleNamespace

    from relume.segmentation import unfilled_shadow_maps
    from relume.tiling import shadow_window

    images, directions = wide_field.images, wide_field.directions
    masks = np.zeros(images.shape[:3], bool)
    masks[:, 10:20, 100:120] = True
    inputs = dict(images=images, directions=directions, context=SimpleNamespace(masks=masks))
    tile = tile_grid(64, 256, 64, 64)[1]                 # crop columns 0-192 of 256
    rows, cols = tile.crop
    lit = np.random.default_rng(0).random((len(images), 64, 192)) < 0.5
    assert shadow_window(tile, inputs, lit,
                         tiled_config(64, **{"tiling.shadow_halo": 0})) is None
    window = shadow_window(tile, inputs, lit, tiled_config(64, **{"tiling.shadow_halo": 128}))
    assert (window.top, window.left, window.shape) == (0, 0, (64, 256))    # clipped
    ring = unfilled_shadow_maps(images, masks, directions)
    for i in (0, 5):
        np.testing.assert_array_equal(window.lit(i)[:, :192], lit[i])
        np.testing.assert_array_equal(window.lit(i)[:, 192:], ring[i][:, 192:])
    whole = tile_grid(64, 256, 256, 64)[0]               # a crop of the whole image
    assert shadow_window(whole, inputs, lit, tiled_config(256, **{"tiling.shadow_halo": 128})) \
        is None


def _tile_diffuse(field, config, context, tile) -> np.ndarray:
    """``D`` of one tile's crop, segmented with ``context`` cropped to it."""
    rows, cols = tile.crop
    crop = ReflectanceField(field.images[:, rows, cols], field.directions, field.names)
    return segment_field(crop, config, workers=1, context=context.crop(rows, cols)).diffuse


def test_whole_image_fills_give_every_tile_the_untiled_highlight_free_images(wide_field) -> None:
    """Filled over the whole image, a tile's ``D`` is the untiled one bit for bit; filled on
    the tile's crop alone, the holes near the crop's edge come out otherwise."""
    config = tiled_config(64)
    untiled = segment_field(wide_field, config, workers=1).diffuse
    context = whole_image_context(wide_field.images, wide_field.directions, config)
    fills = np.zeros(wide_field.images.shape, np.float32)
    filled = whole_image_fills(wide_field.images, context, fills, config,
                               executor=ProcessExecutor(2))
    assert filled.all() and np.asarray(context.masks).any()
    with_fills = replace(context, fills=fills, filled=filled)
    differ_alone = 0
    for tile in tile_grid(64, 256, 64, 64):
        rows, cols = tile.crop
        np.testing.assert_array_equal(_tile_diffuse(wide_field, config, with_fills, tile),
                                      untiled[:, rows, cols])
        alone = _tile_diffuse(wide_field, config, context, tile)
        differ_alone += np.count_nonzero(alone != untiled[:, rows, cols])
    assert differ_alone > 0


def test_the_whole_image_context_on_worker_processes_is_the_serial_one(wide_field) -> None:
    """The reference image's blocks and the images' masks run as tasks of an executor: the
    same masks, variances and exemplars, and a warning about a mask that covers most of its
    image names that image, from a worker process too."""
    from relume.segmentation import reference_image

    config = tiled_config(64, **{"segmentation.max_highlight_area": None})
    images = wide_field.images.copy()
    images[7] *= 40.0           # image 7 all highlight
    with pytest.warns(UserWarning, match="highlight mask of image 7 covers"):
        serial = whole_image_context(images, wide_field.directions, config)
    with pytest.warns(UserWarning, match="highlight mask of image 7 covers"):
        with ProcessExecutor(2) as executor:
            parallel = whole_image_context(images, wide_field.directions, config,
                                           executor=executor)
            blocks = reference_image(images, rows_per_chunk=16, cols_per_chunk=64,
                                     executor=executor)
    np.testing.assert_array_equal(np.asarray(parallel.masks), np.asarray(serial.masks))
    np.testing.assert_array_equal(parallel.variances, serial.variances)
    assert all(np.array_equal(a, b) for a, b in zip(parallel.exemplars, serial.exemplars))
    assert np.asarray(serial.masks).any() and np.asarray(serial.masks)[7].mean() > 0.2
    np.testing.assert_array_equal(blocks, reference_image(images))


def test_the_whole_image_fill_gives_the_same_values_in_windows_of_any_size(wide_field) -> None:
    """The whole-image fill gathers the hole groups of all images in windows that read each
    source once (:func:`relume.segmentation.fill_windows`): every group lands in one window
    that holds its crop, and its filled values do not depend on the window it was read in."""
    from relume.inpaint import hole_groups
    from relume.segmentation import _fill_window_task, fill_windows

    config = tiled_config(64)
    fill = config.hole_filling
    context = whole_image_context(wide_field.images, wide_field.directions, config)
    masks = np.asarray(context.masks)
    groups = [hole_groups(m, fill.radius, fill.source_margin) if m.any() else [] for m in masks]
    count = sum(len(g) for g in groups)
    assert count > 8
    inputs = dict(images=wide_field.images, masks=masks, variances=context.variances,
                  image_area=context.image_area, seed=int(config.seed),
                  options={k: v for k, v in fill.fill_options().items() if k != "source_margin"})
    values = {}
    for budget in (None, 0):
        tasks = fill_windows(groups, context.exemplars, 64, budget)
        held = [(i, ys.start, ys.stop, xs.start, xs.stop)
                for rows, cols, items in tasks for i, _, found in items
                for ys, xs, _ in found
                if rows.start <= ys.start and ys.stop <= rows.stop
                and cols.start <= xs.start and xs.stop <= cols.stop]
        assert len(held) == len(set(held)) == count          # each group once, inside its window
        assert len(tasks) == count if budget == 0 else len(tasks) < count
        pieces = [piece for task in tasks for piece in _fill_window_task(task, inputs)]
        values[budget] = {(i, ys.start, xs.start): v for i, ys, xs, _, v in pieces}
    assert values[None].keys() == values[0].keys()
    for key, value in values[None].items():
        np.testing.assert_array_equal(value, values[0][key])


def test_an_image_whose_hole_needs_a_crop_above_the_bound_is_left_to_the_tiles(
        wide_field) -> None:
    config = tiled_config(64)
    context = whole_image_context(wide_field.images, wide_field.directions, config)
    fills = np.zeros(wide_field.images.shape, np.float32)
    filled = whole_image_fills(wide_field.images, context, fills, config, largest_crop=40 * 40)
    with_holes = np.asarray(context.masks).reshape(wide_field.n, -1).any(axis=1)
    assert with_holes.any()
    np.testing.assert_array_equal(filled, ~with_holes)   # every group's crop is above 40 x 40
    assert not fills.any()
    tile = tile_grid(64, 256, 64, 64)[1]
    np.testing.assert_array_equal(
        _tile_diffuse(wide_field, config, replace(context, fills=fills, filled=filled), tile),
        _tile_diffuse(wide_field, config, context, tile))


@pytest.mark.parametrize("whole_image_fill", [False, True])
def test_a_killed_run_resumes_with_only_the_unfinished_tiles(wide_field, untiled_images,
                                                             tmp_path: Path, request,
                                                             whole_image_fill) -> None:
    output = tmp_path / "tiled.zarr"
    config = tiled_config(64, **{"tiling.whole_image_fill": whole_image_fill})
    upsample(wide_field, output, config, executor=SerialExecutor(), stop_after="tiles-partial")
    assert not output.exists()
    finished = sorted(p.name for p in (tmp_path / f".{output.name}.relume-work" / "tiles")
                      .iterdir())
    assert finished == ["00000.json", "00001.json"]

    computed = request.getfixturevalue("counted_tiles")   # counting from here on
    summary = upsample(wide_field, output, config, executor=SerialExecutor(), resume=True)
    assert computed == [2, 3]
    assert summary.synthesised == len(untiled_images) - wide_field.n
    fresh = tmp_path / "fresh.zarr"
    upsample(wide_field, fresh, config, executor=SerialExecutor())
    np.testing.assert_array_equal(np.asarray(load_zarr(output).images),
                                  np.asarray(load_zarr(fresh).images))


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

def test_cli_tiles_a_capture_into_exr_through_a_store_it_removes(tmp_path: Path) -> None:
    capture = save_scene_capture(tmp_path / "capture", 160, 64, 12)
    before = sorted(p.name for p in capture.iterdir())
    result = run_cli("upsample", str(capture), "-o", str(tmp_path / "dense"), "--levels", "1",
                     "--no-priors", "--tile-size", "64", "--memory-limit", "1M",
                     "--workers", "2", "--format", "exr")
    assert result.exit_code == 0, result.output
    assert "tiles: 3 of 64 px with a 64 px halo; about" in result.output
    assert "1 at once" in result.output
    dense = tmp_path / "dense"
    exrs = sorted(dense.glob("*.exr"))
    lp_lines = (dense / "dirs.lp").read_text().split("\n")
    assert int(lp_lines[0]) == len(exrs) > 12
    assert sorted(p.name for p in capture.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture", "dense"]


def test_cli_writes_zarr_by_default_above_one_tile(tmp_path: Path) -> None:
    from relume.capture import load_zarr

    capture = save_scene_capture(tmp_path / "capture", 96, 64, 10)
    result = run_cli("upsample", str(capture), "-o", str(tmp_path / "dense"), "--levels", "1",
                     "--no-priors", "--tile-size", "64", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "output: a zarr store" in result.output and "--format exr" in result.output
    dense = load_zarr(tmp_path / "dense")
    assert dense.n > 10 and dense.shape == (64, 96, 3)


def test_auto_format_is_exr_for_one_tile_and_zarr_above() -> None:
    config = Config().with_overrides({"tiling.tile_size": 256})
    assert config.output.format == "auto"
    assert config.for_image(256, 256).output.format == "exr"
    assert config.for_image(257, 100).output.format == "zarr"
    assert config.with_overrides({"output.format": "png16"}).for_image(900, 900) \
        .output.format == "png16"
    untiled = config.with_overrides({"tiling.tile_size": 0})
    assert untiled.for_image(9000, 9000).output.format == "exr"


@pytest.mark.parametrize("text, mib", [("8G", 8192), ("1500M", 1500), ("2GiB", 2048),
                                       ("512mb", 512), ("1.5G", 1536), ("1T", 2 ** 20)])
def test_memory_sizes_parse_in_binary_units(text, mib) -> None:
    from relume.cli import parse_memory_size

    assert parse_memory_size(text) == mib


@pytest.mark.parametrize("text", ["8", "lots", "-1G", "0M", "8X"])
def test_bad_memory_size_is_refused_with_an_example(tmp_path: Path, text) -> None:
    capture = save_scene_capture(tmp_path / "capture", 16, 16, 6)
    result = run_cli("upsample", str(capture), "-o", str(tmp_path / "dense"),
                     "--memory-limit", text)
    assert result.exit_code != 0
    assert "--memory-limit 8G" in result.output
    assert not (tmp_path / "dense").exists()
