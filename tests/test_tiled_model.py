"""The superres model of a capture larger than one tile (issue 14): fitted tile by tile,
rendered tile by tile, equal to the tiled dense field; through the API and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import run_cli, save_scene_capture
from relume import relight
from relume.capture import load_zarr
from relume.config import Config
from relume.errors import ModelError
from relume.executor import ProcessExecutor, SerialExecutor
from relume.model import LIT_MAPS_PER_CHUNK, MODEL_FORMAT_VERSION, SuperresModel, load_model
from relume.pipeline import upsample, upsample_model
from relume.synthetic import default_scene, dome_directions, render_field
from relume.tiled_model import TiledSuperresModel, fit_tiled

FAST = {"levels": 1, "priors.enabled": False, "output.format": "zarr", "tiling.halo": 64,
        "tiling.tile_size": 64}
QUERY = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])


@pytest.fixture(scope="module")
def config() -> Config:
    return Config().with_overrides(FAST)


@pytest.fixture(scope="module")
def wide_field():
    """256 x 64 pixels: four 64-pixel tiles."""
    return render_field(default_scene(width=256, height=64), dome_directions(12))


@pytest.fixture(scope="module")
def dense(wide_field, config, tmp_path_factory):
    """The tiled ``upsample`` of the capture (the reference the model must reproduce)."""
    output = tmp_path_factory.mktemp("dense") / "dense.zarr"
    upsample(wide_field, output, config, executor=SerialExecutor())
    return load_zarr(output)


@pytest.fixture(scope="module")
def model_folder(wide_field, config, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("model") / "wide.model"
    fit_tiled(wide_field, folder, config, executor=SerialExecutor())
    return folder


@pytest.fixture
def tile_reads(monkeypatch) -> list[int]:
    """The index of every tile read from a tiled model folder from now on, in order
    (``relume.tiled_model.read_tile_model`` counted)."""
    from relume import tiled_model

    reads = []
    read = tiled_model.read_tile_model

    def counting_read(folder, tile, *args, **kwargs):
        reads.append(tile.index)
        return read(folder, tile, *args, **kwargs)

    monkeypatch.setattr(tiled_model, "read_tile_model", counting_read)
    return reads


def test_a_tiled_fit_writes_one_state_per_tile_and_the_images_once(model_folder,
                                                                    wide_field) -> None:
    manifest = json.loads((model_folder / "model.json").read_text())
    assert manifest["format_version"] == MODEL_FORMAT_VERSION == 3
    assert manifest["tiling"] == {"tile_size": 64, "halo": 64, "tiles": 4}
    assert manifest["shape"] == [64, 256, 3] and manifest["counts"]["measured"] == 12
    tiles = sorted(p.name for p in (model_folder / "data.zarr" / "tiles").iterdir()
                   if p.is_dir())
    assert tiles == ["00000", "00001", "00002", "00003"]
    model = load_model(model_folder)
    assert isinstance(model, TiledSuperresModel)
    np.testing.assert_array_equal(np.asarray(model.images), wide_field.images)
    assert not list(model_folder.parent.glob(".*relume-work*"))   # no work folder left
    crop = model.tile_model(1)
    assert crop.shape == (64, 192, 3) and crop.origin == (0, 0)   # the tile and its halo
    assert model.tile_model(2).origin == (0, 64)
    lit = zarr.open_array(str(model_folder / "data.zarr" / "tiles" / "00001" / "lit"), mode="r")
    assert lit.chunks[0] == min(LIT_MAPS_PER_CHUNK, lit.shape[0]) > 1   # read in few chunks


def test_rendering_a_dense_direction_gives_the_tiled_upsampling_bytes(model_folder,
                                                                       dense) -> None:
    model = load_model(model_folder)
    for k in (3, model.n_measured + 2, model.k - 1):             # measured and synthesised
        np.testing.assert_array_equal(model.render(model.directions[k]),
                                      np.asarray(dense.images[k]))


def test_point_disc_and_environment_lights_equal_the_dense_field_relit(model_folder,
                                                                        dense) -> None:
    model, linear = load_model(model_folder), relight.fit(dense, "linear")
    np.testing.assert_allclose(model.render(QUERY), linear.render(QUERY), atol=1e-5)
    np.testing.assert_allclose(relight.render_disc(model, QUERY, 12),
                               relight.render_disc(linear, QUERY, 12), atol=1e-5)
    envmap = np.random.default_rng(3).uniform(0, 1, (8, 16, 3)).astype(np.float32)
    np.testing.assert_allclose(relight.render_envmap(model, envmap),
                               relight.render_envmap(linear, envmap), rtol=1e-4, atol=1e-4)
    below = model.render([0.6, 0.0, -0.8])
    assert below.shape == model.shape and not below.any()          # a dome sees nothing there


def test_a_frame_synthesises_only_the_tiles_cores_with_the_crops_numbers(model_folder,
                                                                         monkeypatch) -> None:
    model = load_model(model_folder)
    near = model.directions[model.n_measured + 2] + [0.02, -0.01, 0.0]   # synthesised corners
    query = near / np.linalg.norm(near)
    crops = [model.tile_model(tile.index) for tile in model.tiles]
    expected = np.zeros(model.shape, np.float32)
    for tile, crop in zip(model.tiles, crops):
        assert crop.pixelwise                     # no priors, no mixer
        expected[tile.core] = crop.render(query)[tile.inner]
    synthesised = []
    synthesise = SuperresModel._synthesise

    def recording(self, batch, executor):
        synthesised.append(self.shape)
        return synthesise(self, batch, executor)

    monkeypatch.setattr(SuperresModel, "_synthesise", recording)
    cores = {tuple(s.stop - s.start for s in tile.core) + (3,) for tile in model.tiles}
    assert cores == {(64, 64, 3)}
    for held, executor in ((len(model.tiles), None), (1, SerialExecutor())):
        # every tile's model held in this process, then each read by a task of the executor
        monkeypatch.setattr(TiledSuperresModel, "tiles_cached", lambda self: held)
        synthesised.clear()
        frame = load_model(model_folder, executor=executor).render(query)
        np.testing.assert_array_equal(frame, expected)
        assert synthesised and set(synthesised) == cores      # no halo synthesised


def test_tiles_on_worker_processes_give_the_same_image(model_folder, monkeypatch) -> None:
    serial = load_model(model_folder).render(QUERY)
    monkeypatch.setattr(TiledSuperresModel, "tiles_cached", lambda self: 1)  # not all held
    with ProcessExecutor(2) as executor:
        model = load_model(model_folder, executor=executor)
        np.testing.assert_array_equal(model.render(QUERY), serial)
        np.testing.assert_array_equal(model.render(np.stack([QUERY, QUERY]))[1], serial)


def test_the_benchmarks_replicated_model_renders_the_repeated_tiles(model_folder,
                                                                    tmp_path) -> None:
    """``benchmarks/tiled_model.py --replicate`` times frames of a large model assembled from
    a small one: every tile of it must render what the tile it repeats renders."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from tiled_model import replicate_model

    source = load_model(model_folder)
    frame = source.render(QUERY)
    same = load_model(replicate_model(model_folder, tmp_path / "same.model", 256 * 64 / 1e6))
    np.testing.assert_array_equal(same.render(QUERY), frame)
    wider = load_model(replicate_model(model_folder, tmp_path / "wider.model", 448 * 64 / 1e6))
    assert wider.shape == (64, 448, 3) and len(wider.tiles) == 7
    repeated = wider.render(QUERY)
    for tile, source_tile in zip(wider.tiles, [0, 1, 2, 1, 2, 1, 3]):
        np.testing.assert_array_equal(repeated[wider.tiles[tile.index].core],
                                      frame[source.tiles[source_tile].core])
    assert (model_folder / "data.zarr" / "images" / "zarr.json").stat().st_nlink == 1
    diffuse = model_folder / "data.zarr" / "tiles" / "00001" / "diffuse" / "c"
    chunk = next(path for path in diffuse.rglob("*") if path.is_file())
    assert chunk.stat().st_nlink > 1     # linked, not copied

def test_a_sweep_in_blocks_reads_each_tile_once_per_block(model_folder, tile_reads,
                                                         monkeypatch) -> None:
    from relume.sweep import circle_directions, render_sweep

    monkeypatch.setattr(TiledSuperresModel, "tiles_cached", lambda self: 1)  # not all held
    model = load_model(model_folder, executor=SerialExecutor())
    directions = circle_directions(40.0, 8)
    one_by_one = render_sweep({"superres": model}, directions)
    assert len(tile_reads) == 8 * 4                       # every tile for every frame
    tile_reads.clear()
    in_blocks = render_sweep({"superres": model}, directions, frames_at_once=4)
    assert sorted(tile_reads) == sorted(2 * [0, 1, 2, 3])  # every tile once per block
    np.testing.assert_array_equal(in_blocks, one_by_one)


def test_an_openlime_export_of_a_tiled_model_is_that_of_the_dense_field_relit(
        model_folder, dense, tmp_path: Path) -> None:
    """``relume export MODEL`` renders the tiled model block by block; its planes are those
    of the tiled dense field relit with ``linear`` (the same renderings within 1e-5)."""
    from PIL import Image

    from relume.export import export

    settings = Config().with_overrides({"export.resolution": 6, "export.planes": 6})
    tiled = export(load_model(model_folder, executor=SerialExecutor()), "openlime",
                   tmp_path / "tiled", settings, viewer=False)
    reference = export(relight.fit(dense, "linear"), "openlime", tmp_path / "dense", settings,
                       viewer=False)
    planes = sorted(p.name for p in tiled.path.glob("plane_*"))
    assert planes == sorted(p.name for p in reference.path.glob("plane_*")) and planes
    for name in planes:
        a, b = (np.asarray(Image.open(folder / name), np.int16)
                for folder in (tiled.path, reference.path))
        assert a.shape == (64, 256, 3) and np.abs(a - b).mean() < 0.05, name


def test_an_export_reads_each_tile_once_and_samples_what_rendering_gives(model_folder,
                                                                          tile_reads) -> None:
    """The export's node values are rendered tile-major (every direction of a tile at once):
    each tile is read once, not once per block of directions, and the values are those of
    the stitched renderings (the least-squares fit per tile within float rounding)."""
    from relume.export.sampling import node_values

    class RenderOnly:
        """The model seen only through ``render`` (so rendered call by call)."""

        def __init__(self, model):
            self.model, self.shape = model, model.shape

        def render(self, directions):
            return self.model.render(directions)

    model = load_model(model_folder, executor=SerialExecutor())
    lights = model.measured_directions
    for fit in ("sample", "least_squares"):
        tile_reads.clear()
        where, values = node_values(model, 4, lights, fit=fit)
        assert sorted(tile_reads) == [0, 1, 2, 3], fit
        same_where, stitched = node_values(RenderOnly(model), 4, lights, fit=fit)
        assert len(tile_reads) > 8                    # per block of directions, every tile
        np.testing.assert_array_equal(where, same_where)
        assert values.shape == (16, 64, 256, 3) and values.std() > 0.01
        if fit == "sample":
            np.testing.assert_array_equal(values, stitched)
        else:
            np.testing.assert_allclose(values, stitched, atol=1e-5)


def test_a_strided_window_of_a_tile_model_renders_every_sth_pixel(model_folder) -> None:
    """A stored tile's model (its ``D`` and images read as needed) cut to every s-th pixel
    renders those pixels of the whole crop: what an export's PCA pass renders."""
    crop = load_model(model_folder, executor=SerialExecutor()).tile_model(1)
    rows, cols = slice(1, 64, 3), slice(2, 190, 4)
    strided = crop.window(rows, cols)
    assert strided.shape == (21, 47, 3) and crop.shape == (64, 192, 3)
    queries = np.stack([QUERY, [0.0, 0.6, 0.8], [-0.5, -0.2, 0.84]])
    np.testing.assert_array_equal(strided.render(queries), crop.render(queries)[:, rows, cols])


def _whole_image_openlime(model, settings: Config, folder: Path):
    """The OpenLIME export of ``model`` with every node value of the image in memory."""
    from relume.export import model_lights
    from relume.export.openlime import write_openlime
    from relume.export.sampling import node_values

    e = settings.export
    _, samples = node_values(model, e.resolution, model_lights(model), fit=e.node_fit,
                             oversampling=e.oversampling, ridge=e.node_ridge)
    folder.mkdir()
    return write_openlime(folder, samples, e.resolution, planes=e.planes,
                          max_pixels=e.pca_pixels)


def test_an_openlime_export_of_a_tiled_model_streams_the_tiles(model_folder, tile_reads,
                                                               tmp_path: Path) -> None:
    """Exported a tile at a time (relume.export.tiles): each tile is read twice (the PCA's
    every 4th pixel, then every pixel), nothing but the export is left, and the planes are
    those of the export with the whole image's node values in memory: the same basis bytes,
    the planes within one level."""
    from PIL import Image

    from relume.export import export

    settings = Config().with_overrides({"export.resolution": 6, "export.planes": 6,
                                        "export.pca_pixels": 1024})   # stride 4 here
    model = load_model(model_folder, executor=SerialExecutor())
    report = export(model, "openlime", tmp_path / "streamed", settings, viewer=False)
    assert tile_reads == [0, 1, 2, 3, 0, 1, 2, 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["streamed"]   # no scratch left
    whole = _whole_image_openlime(model, settings, tmp_path / "whole")
    info = json.loads((report.path / "info.json").read_text())
    assert info["basis"] == [int(v) for v in whole.basis_bytes]
    np.testing.assert_allclose(info["materials"][0]["scale"], whole.scale, rtol=1e-6)
    for j in range(2):
        plane = np.asarray(Image.open(report.path / f"plane_{j}.jpg"), np.int16)
        reference = np.asarray(Image.open(tmp_path / "whole" / f"plane_{j}.jpg"), np.int16)
        assert plane.shape == (64, 256, 3) and np.abs(plane - reference).max() <= 1, j


def test_ptm_and_rti_exports_of_a_tiled_model_stream_the_tiles(model_folder, tile_reads,
                                                               tmp_path: Path) -> None:
    """The PTM and HSH of a tiled model, a tile at a time (one read of each tile), are the
    files fitted to the whole image's samples at once."""
    from relume.export import export, model_lights
    from relume.export import legacy
    from relume.export.sampling import node_values

    settings = Config().with_overrides({"export.fit_resolution": 6})
    model = load_model(model_folder, executor=SerialExecutor())
    where, samples = node_values(model, 6, model_lights(model), fit="sample")
    for to, write in (("ptm", legacy.write_ptm), ("rti", legacy.write_rti)):
        tile_reads.clear()
        report = export(model, to, tmp_path / f"streamed.{to}", settings)
        assert tile_reads == [0, 1, 2, 3], to
        write(tmp_path / f"whole.{to}", where, samples)
        streamed, whole = (np.frombuffer((tmp_path / f"{name}.{to}").read_bytes(), np.uint8)
                           for name in ("streamed", "whole"))
        assert report.bytes == len(whole) and np.mean(streamed == whole) > 0.999, to
        assert np.abs(streamed.astype(np.int16) - whole).max() <= 1, to
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "streamed.ptm", "streamed.rti", "whole.ptm", "whole.rti"]


def test_a_tile_by_tile_stage_logs_every_tile_it_did(model_folder, capsys,
                                                     monkeypatch) -> None:
    """Off a terminal a stage over the tiles (here normals on the executor, 4 tiles) ends
    with a log line that counts all of them (log lines every 10 ms here, not 30 s)."""
    from functools import partial

    from relume import progress
    from relume.normals import unit_normals

    monkeypatch.setattr(progress, "progress", partial(progress.progress, interval=0.01))
    unit_normals(load_model(model_folder, executor=SerialExecutor()), progress=True)
    assert "normals: 4/4 tile done" in capsys.readouterr().err


def test_a_tile_model_runs_under_the_execution_settings_it_was_loaded_with(model_folder
                                                                           ) -> None:
    """``execution`` changes no result byte, so a tile's model takes the loading
    configuration's (here the cache of synthesised images) without any refit."""
    model = load_model(model_folder, executor=SerialExecutor())
    small = model.with_config(model.config.with_overrides({"execution.cache_images": 3}))
    assert model.tile_model(0).cache_size == 256 and small.tile_model(0).cache_size == 3
    assert small.tile_model(0).maps is not None
    np.testing.assert_array_equal(small.render(QUERY), model.render(QUERY))


def test_a_tiled_export_checks_a_tiles_memory_and_the_scratch_disk(model_folder, tmp_path,
                                                                   monkeypatch) -> None:
    """The memory check of a tiled model's export counts one tile's samples and the 8-bit
    result (not the whole image's samples), and the disk its scratch file needs; a model
    exported beside it for comparison is checked as the whole image it holds."""
    from relume import memory, outputs
    from relume.errors import OptionError, OutputError
    from relume.export import export

    model = load_model(model_folder, executor=SerialExecutor())
    settings = Config().with_overrides({"export.resolution": 6, "export.planes": 6})
    tile_samples = 2 * 36 * 64 * 64 * 3 * 4
    monkeypatch.setattr(memory, "available_bytes", lambda: tile_samples + 64 * 256 * 18 + 10)
    monkeypatch.setattr(outputs.shutil, "disk_usage",
                        lambda path: shutil._ntuple_diskusage(1 << 40, 0, 1000))
    with pytest.raises(OutputError, match="scratch file"):
        export(model, "openlime", tmp_path / "out", settings, viewer=False)
    monkeypatch.setattr(outputs.shutil, "disk_usage",
                        lambda path: shutil._ntuple_diskusage(1 << 40, 0, 1 << 40))
    with pytest.raises(OptionError, match="256x64 pixels at --resolution 6 needs"):
        export(model, "openlime", tmp_path / "out", settings, viewer=False,   # a linear
               compare=relight.fit(model.measured_field(), "linear"))       # model in memory
    monkeypatch.setattr(memory, "available_bytes", lambda: tile_samples)
    with pytest.raises(OptionError, match="a tile at a time .* 64-px tile"):
        export(model, "openlime", tmp_path / "out", settings, viewer=False)
    assert not any(tmp_path.iterdir())


def test_an_exports_normals_are_estimated_tile_by_tile(model_folder, wide_field,
                                                     tile_reads) -> None:
    """``normals.jpg`` of a tiled model's export: photometric stereo on each tile's crop, read
    one tile at a time, close to the whole image's estimate (the labels' highlight components
    see the crop)."""
    from relume.normals import estimate_normals, unit_normals

    tiled = unit_normals(load_model(model_folder, executor=SerialExecutor()))
    assert sorted(tile_reads) == [0, 1, 2, 3]
    whole = estimate_normals(wide_field)[0].normals
    assert tiled.shape == whole.shape == (64, 256, 3)
    np.testing.assert_allclose(np.linalg.norm(tiled, axis=-1), 1.0, atol=1e-5)
    angle = np.degrees(np.arccos(np.clip(np.sum(tiled * whole, axis=-1), -1.0, 1.0)))
    assert angle.max() < 1.0 and np.mean(angle == 0) > 0.9, (angle.max(), np.mean(angle == 0))


def test_upsampling_a_tiled_model_gives_the_tiled_upsampling_bytes(model_folder, dense,
                                                                   tmp_path: Path) -> None:
    output = tmp_path / "from-model.zarr"
    summary = upsample_model(load_model(model_folder), output, executor=SerialExecutor())
    assert summary.seconds["segmentation"] == 0.0                  # nothing fitted again
    np.testing.assert_array_equal(np.asarray(load_zarr(output).images),
                                  np.asarray(dense.images))


def test_a_killed_fit_resumes_with_only_the_unfinished_tiles(wide_field, config, model_folder,
                                                             tmp_path: Path,
                                                             request) -> None:
    output = tmp_path / "resumed.model"
    assert fit_tiled(wide_field, output, config, executor=SerialExecutor(),
                     stop_after="tiles-partial") is None
    assert not output.exists()
    computed = request.getfixturevalue("counted_tiles")   # counting from here on
    model = fit_tiled(wide_field, output, config, executor=SerialExecutor(), resume=True)
    assert computed == [2, 3]
    np.testing.assert_array_equal(model.render(QUERY), load_model(model_folder).render(QUERY))


def test_what_a_tiled_model_cannot_do_is_refused_with_the_way_round(model_folder,
                                                                     tmp_path: Path) -> None:
    model = load_model(model_folder)
    with pytest.raises(ModelError, match="layers=True needs one tile's model"):
        model.render(QUERY, layers=True)
    assert model.tile_model(0).render(QUERY, layers=True).image.shape == (64, 128, 3)
    with pytest.raises(ModelError, match="fitted with other settings"):
        model.with_config(model.config.with_overrides({"tiling.tile_size": 128}))
    assert model.with_config(model.config.with_overrides({"priors.enabled": True})).config \
        .priors.enabled
    broken = tmp_path / "broken.model"
    shutil.copytree(model_folder, broken)
    shutil.rmtree(broken / "data.zarr" / "tiles" / "00002")
    with pytest.raises(ModelError, match=r"00002: cannot read tile 2 of the model .*relume fit"):
        load_model(broken).render(QUERY)


def test_cli_fits_tile_by_tile_and_relights_and_upsamples_the_model(tmp_path: Path) -> None:
    capture = save_scene_capture(tmp_path / "capture", 160, 64, 10)
    options = ["--levels", "1", "--no-priors", "--tile-size", "64", "--workers", "1"]
    fitted = run_cli("fit", capture, "-o", tmp_path / "m.model", *options)
    assert fitted.exit_code == 0, fitted.output
    assert "tiles: 3 of 64 px with a 64 px halo" in fitted.output
    assert not list(tmp_path.glob(".*"))              # neither work folder nor decoded store
    relit = run_cli("relight", tmp_path / "m.model", "--light", "0.3,0.2,0.93",
                    "-o", tmp_path / "relit.exr")
    assert relit.exit_code == 0, relit.output
    from relume.imageio import read_image

    model = load_model(tmp_path / "m.model")
    np.testing.assert_allclose(read_image(tmp_path / "relit.exr")[0], model.render(QUERY),
                               rtol=1e-6, atol=1e-6)
    from_model = run_cli("upsample", tmp_path / "m.model", "-o", tmp_path / "a.zarr",
                         "--workers", "1")
    from_capture = run_cli("upsample", capture, "-o", tmp_path / "b.zarr", *options)
    assert from_model.exit_code == 0 and from_capture.exit_code == 0, from_model.output
    np.testing.assert_array_equal(np.asarray(load_zarr(tmp_path / "a.zarr").images),
                                  np.asarray(load_zarr(tmp_path / "b.zarr").images))


def test_cli_refuses_a_tiled_fit_the_disk_cannot_hold_before_decoding(tmp_path: Path,
                                                                       monkeypatch) -> None:
    capture = save_scene_capture(tmp_path / "capture", 160, 64, 6)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr("shutil.disk_usage", lambda path: usage._replace(free=1000))
    refused = run_cli("fit", capture, "-o", tmp_path / "m.model", "--tile-size", "64")
    assert refused.exit_code != 0
    assert "disk space" in refused.output and "the model of 6 images of 160x64" in refused.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]


def test_a_mixing_model_keeps_each_tiles_mixer_and_renders_the_tiled_upsampling(
        tmp_path: Path) -> None:
    field = render_field(default_scene(width=128, height=64), dome_directions(12))
    config = Config().with_overrides(dict(FAST, **{"mixing.superres": True}))
    upsample(field, tmp_path / "dense.zarr", config, executor=SerialExecutor())
    fit_tiled(field, tmp_path / "mixed.model", config, executor=SerialExecutor())
    model = load_model(tmp_path / "mixed.model")
    assert model.tile_model(1).mixer is not None
    k = model.n_measured + 1
    np.testing.assert_array_equal(model.render(model.directions[k]),
                                  np.asarray(load_zarr(tmp_path / "dense.zarr").images[k]))
