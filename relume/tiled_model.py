"""The superresolution model of a capture larger than one spatial tile (issue 14).

``relume fit`` of a capture whose images are larger than ``tiling.tile_size`` fits it tile by
tile, as ``relume upsample`` does (:mod:`relume.tiling`): the whole image's context once,
then per tile its segmentation, maps and mixer on the tile's crop (the tile and its halo).
Each tile's fitted state is kept as it is, halo included, so a frame rendered from the model
is, tile for tile, what the tiled ``relume upsample`` synthesises and blends: rendering never
needs the capture in memory, only one tile's crop at a time.

On disk (``format_version`` 3, the manifest's ``tiling`` names the grid)::

    model.json            the manifest of an untiled model (shape: the whole image) plus
                          "tiling": {"tile_size", "halo", "tiles"}
    data.zarr/images      (n, H, W, C) float32, the measured images of the whole image,
                          one chunk per image and 256-px tile
    data.zarr/directions  (m, 3) the dense directions (every tile has the same ones)
    data.zarr/tiles/NNNNN one group per tile: the arrays of an untiled model's store
                          (:mod:`relume.model`) but ``images``, over the tile's crop; its
                          attributes the crop's shape, position and the tile's edge reports

A tile's crop is read when a render needs it (its measured images only as far as the frame
needs them, when the model mixes in no other predictor) and kept in a small
least-recently-used cache (``execution.cache_tiles``); a model of more tiles than that renders
its tiles on the executor, each worker reading one at a time. The cache never changes a
result. A caller that needs many directions renders tile-major
(:meth:`TiledSuperresModel.map_tiles`, or :meth:`TiledSuperresModel.iter_tiles` to keep only
a reduction of each tile): the export's node values read each tile once for all their
directions (a 4-tile 256x64 model's viewer export went from 52.6 s to 4.5 s), and the export
keeps only each tile's coefficients (:mod:`relume.export.tiles`).
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from relume import sphere
from relume.config import Config
from relume.errors import ModelError
from relume.executor import Executor, open_executor
from relume.field import ReflectanceField
from relume.relight import RelightingModel, _broadcast_channels
from relume.tiling import Tile, tile_grid

__all__ = ["TiledSuperresModel", "fit_tiled", "read_tile_model", "write_tile_state"]

TILES_GROUP = "tiles"


def _tile_group(store: Path, index: int) -> Path:
    return Path(store) / TILES_GROUP / f"{index:05d}"


# ---------------------------------------------------------------------------------------------
# Fitting
# ---------------------------------------------------------------------------------------------

def fit_tiled(field: ReflectanceField, output: str | Path, config: Config, *,
              executor: Executor | None = None, resume: bool = False, overwrite: bool = False,
              progress: bool = False, echo=lambda _: None,
              stop_after: str | None = None) -> "TiledSuperresModel | None":
    """Fit the superres model of ``field`` tile by tile (paper sections 4-5, module
    docstring) and write its folder to ``output``, atomically; a killed fit resumes
    (``resume``) with only its unfinished tiles. ``field.images`` may be a lazy array (a
    zarr store: :func:`relume.capture.load_into_store`); it is read one tile's crop at a time.
    Returns the model, read back from ``output`` (None when ``stop_after="tiles-partial"``
    stopped it after half of the tiles, as tests of resuming do)."""
    from relume.model import MANIFEST, MODEL_FORMAT_VERSION, STORE, _create_root
    from relume.outputs import check_output, replace_output, remove_path
    from relume.report import RunSummary
    from relume.tiling import combine_results, reported_context_stage, run_tiles
    from relume.workfolder import WorkFolder, config_hash, field_hash, file_hashes

    output = check_output(Path(output), overwrite)
    work = WorkFolder.for_output(output)
    input_hash = field_hash(field)     # (reads every image: once)
    work.open(input_hash, config_hash(config), resume)
    folder = work.path / "model"
    store = folder / STORE
    height, width = field.shape[:2]
    tiles = tile_grid(height, width, config.tiling.tile_size, config.tiling.halo)
    summary = RunSummary(measured=field.n)
    with open_executor(executor, config.execution) as executor:
        context = reported_context_stage(field, work, config, progress, executor, summary,
                                         echo, len(tiles))
        if not work.done("measured"):
            root = _create_root(store, MODEL_FORMAT_VERSION)
            root.create_group(TILES_GROUP)
            _copy_measured(field, root)
            work.finish("measured")
        results = run_tiles(field, tiles, context, work, config, executor, progress,
                            stop_after, model_store=store)
    if results is None:
        return None
    directions = np.asarray(_first_tile_directions(store))
    lights = combine_results(results, directions, None, None)
    for stage in ("segmentation", "maps", "mixing"):
        summary.seconds[stage] = sum(r["seconds"].get(stage, 0.0) for r in results)
        echo(f"{stage}: {summary.seconds[stage]:.1f} s (summed over {len(results)} tiles)")
    import zarr

    root = zarr.open_group(str(store), mode="r+")
    root.create_array("directions", data=directions, overwrite=True)
    manifest = _manifest(field, config, lights, tiles, input_hash, file_hashes(field))
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    replace_output(folder, output)
    remove_path(work.path)
    from relume.model import load_model

    return load_model(output, executor=None)


def _copy_measured(field: ReflectanceField, root) -> None:
    """The measured images, one at a time, into the model store's ``images``."""
    from relume.model import create_image_array

    array = create_image_array(root, "images", (field.n,) + tuple(field.shape))
    for i in range(field.n):
        array[i] = np.asarray(field.images[i], np.float32)


def _first_tile_directions(store: Path) -> np.ndarray:
    import zarr

    return np.asarray(zarr.open_group(str(_tile_group(store, 0)), mode="r")["directions"][...])


def _manifest(field, config: Config, lights, tiles: list[Tile], input_hash: str,
              files: dict) -> dict:
    """``model.json`` of a tiled model (the untiled manifest's keys, plus ``tiling``)."""
    from relume import __version__
    from relume.model import MODEL_FORMAT, MODEL_FORMAT_VERSION
    from relume.workfolder import METHOD_VERSION

    return {
        "format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION,
        "relume_version": __version__, "method_version": METHOD_VERSION,
        "config": config.method_dict(),
        "input": {"source": str(field.metadata.get("source", "")), "hash": input_hash,
                  "files": files},
        "names": list(field.names), "full_sphere": bool(field.full_sphere),
        "shape": list(field.shape), "tile": None,
        "counts": {"measured": field.n, "dense": len(lights.directions)},
        "mixing": None if not config.mixing.superres else {"per_tile": True},
        "edge_reports": [r.as_json() for r in lights.reports],
        "tiling": {"tile_size": config.tiling.tile_size, "halo": config.tiling.halo,
                   "tiles": len(tiles)},
    }


def write_tile_state(model, store: Path, tile: Tile) -> None:
    """Write one tile's fitted :class:`relume.model.SuperresModel` (over its crop) into the
    group ``tiles/NNNNN`` of the model store (a task of the executor writes only its own)."""
    import zarr

    from relume.model import write_state

    group = zarr.open_group(str(_tile_group(store, tile.index)), mode="w")
    group.attrs.update({"shape": list(model.shape), "origin": list(tile.origin),
                        **model.state_facts()})
    write_state(model, group, images=False, side=max(model.shape[:2]))


def read_tile_model(folder: Path, tile: Tile, config: Config | None = None,
                    executor: Executor | None = None, manifest: dict | None = None):
    """The :class:`relume.model.SuperresModel` of one tile's crop of the tiled model folder
    ``folder`` (its ``origin`` set, so that it synthesises what the tiled upsampling does),
    under ``config`` when given (:meth:`SuperresModel.with_config`); ``executor`` runs its
    syntheses of many images. ``manifest``: the folder's, already read and checked
    (:func:`relume.model.read_manifest`; read here when None)."""
    import zarr

    from relume.field import StoredImages
    from relume.model import (STORE, SuperresModel, _manifest_config, _read_mixer,
                              read_manifest, read_state)

    manifest = read_manifest(Path(folder)) if manifest is None else manifest
    stored = _manifest_config(manifest, Path(folder))
    group = _tile_group(Path(folder) / STORE, tile.index)
    try:
        facts = dict(zarr.open_group(str(group), mode="r").attrs)
        root = zarr.open_group(str(Path(folder) / STORE), mode="r")
        images = StoredImages(root["images"], tile.crop)
        if facts.get("mixing") is not None:     # the mixer's predictors read every image
            images = images[:]
    except Exception as error:  # zarr raises many kinds for a missing or broken store
        raise ModelError(f"{group}: cannot read tile {tile.index} of the model "
                         f"({type(error).__name__}: {error}); refit the model with "
                         "'relume fit'") from None
    maps, images, diffuse = read_state(group, facts, images=images, lazy=True)
    n = len(images)
    measured = ReflectanceField(images, maps.directions[:n], manifest["names"],
                                metadata={"full_sphere": bool(manifest["full_sphere"])})
    mixer = _read_mixer(group, facts, measured, stored)
    model = SuperresModel(stored, executor).set_fitted(measured, diffuse, maps,
                                                       {"tile": tile.index}, mixer=mixer)
    model.origin = tile.origin
    if config is not None and config.method_dict() != stored.method_dict():
        model = model.with_config(config)
    elif config is not None:
        model.config = config      # its execution section (e.g. cache_images): no result byte
    return model


# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------

class TiledSuperresModel(RelightingModel):
    """A superres model fitted tile by tile (module docstring), read lazily.

    The relighting interface of :class:`relume.model.SuperresModel`: :meth:`render`,
    :meth:`apply` (so disc and environment lights), :meth:`measured_field`,
    :meth:`with_config`. Each call runs per tile on the tile's crop model and keeps the
    tile's core. Made by :func:`relume.model.load_model`.
    """

    name = "superres"
    space = "linear"
    quadrature_spacing_deg = 1.0

    def __init__(self, path: Path, manifest: dict, config: Config,
                 executor: Executor | None = None) -> None:
        import zarr

        from relume.model import STORE

        self.path, self.manifest, self.config, self.executor = Path(path), manifest, config, \
            executor
        try:
            root = zarr.open_group(str(self.path / STORE), mode="r")
            self.images = root["images"]
            dense = np.asarray(root["directions"][...], np.float64)
        except Exception as error:  # zarr raises many kinds for a missing or broken store
            raise ModelError(f"{self.path / STORE}: cannot read the model's arrays "
                             f"({type(error).__name__}: {error}); refit the model with "
                             "'relume fit'") from None
        self.names = list(manifest["names"])
        self.full_sphere = bool(manifest["full_sphere"])
        self.zero_below_horizon = not self.full_sphere
        self.inputs = dict(manifest["input"])
        self.directions = sphere.normalize(dense)
        self.measured_directions = dense[:len(self.names)]
        self.triangulation = sphere.triangulate(dense, self.full_sphere)
        tiling = manifest["tiling"]
        height, width = manifest["shape"][:2]
        self.tiles = tile_grid(height, width, tiling["tile_size"], tiling["halo"])
        if len(self.tiles) != tiling["tiles"]:
            raise ModelError(f"{self.path}: model.json names {tiling['tiles']} tiles, its "
                             f"grid has {len(self.tiles)}; refit the model with 'relume fit'")
        self._tiles: OrderedDict[tuple[int, bool], tuple] = OrderedDict()

    # --- the base class's interface --------------------------------------------------------

    @property
    def n_measured(self) -> int:
        return len(self.names)

    @property
    def k(self) -> int:
        return len(self.directions)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.manifest["shape"])  # type: ignore[return-value]

    def _basis(self, q: np.ndarray):
        return sphere.weight_matrix(self.triangulation, q)

    def render(self, direction: np.ndarray, layers: bool = False) -> np.ndarray:
        """Image under a point light (:meth:`relume.model.SuperresModel.render`), tile by
        tile. ``layers`` is not available for a tiled model (render a crop's tile model,
        :meth:`tile_model`)."""
        if layers:
            raise ModelError(f"{self.path}: layers=True needs one tile's model of a tiled "
                             "model (TiledSuperresModel.tile_model(index).render(d, "
                             "layers=True)), or an untiled fit (--tile-size 0)")
        d = np.asarray(direction, dtype=np.float64)
        queries = sphere.normalize(np.atleast_2d(d))
        out = self._per_tile("render", queries, (len(queries),) + self.shape)
        return out[0] if d.ndim == 1 else out

    def apply(self, coefficient_weights: np.ndarray) -> np.ndarray:
        """Image from weights of the dense images (:meth:`SuperresModel.apply`), tile by
        tile."""
        w = np.asarray(coefficient_weights, dtype=np.float64)
        columns = 1 if w.ndim == 1 else w.shape[1]
        channels = self.shape[2] if columns == 1 else _broadcast_channels(self.shape[2],
                                                                          columns)
        return self._per_tile("apply", w, self.shape[:2] + (channels,))

    def _per_tile(self, method: str, argument: np.ndarray, shape: tuple) -> np.ndarray:
        """``method(argument)`` of every tile's model, its core written into an array of
        ``shape`` (the image axes the last three, or the last two and a channel axis)."""
        return self.map_tiles(TileCall(method, argument), shape, pixelwise=True)

    def map_tiles(self, function, shape: tuple, progress: bool = False,
                  desc: str = "tiles", pixelwise: bool = False) -> np.ndarray:
        """``function(tile_model)`` for every tile, the cores of its results stitched into one
        float32 array of ``shape`` (its last three axes the image's rows, columns and
        channels; ``function`` returns the same leading axes over the tile's crop).

        This is how a caller needing many directions renders tile-major: each tile's state is
        read, and its dense images synthesised, once for all of them (the normals of an
        export, :func:`relume.normals.unit_normals`), instead of once per call of
        :meth:`render`. ``function`` must be picklable (a module-level function, a
        :func:`functools.partial` of one, or a :class:`TileCall`) and must treat every
        pixel independently of the others, so that the stitched cores are what one model of
        the whole image would give. ``pixelwise``: its result at a pixel does not depend on
        the other pixels of the model it is given at all (a render, the export's samples), so
        a tile model that synthesises each pixel from its own state
        (:attr:`relume.model.SuperresModel.pixelwise`) is cut to its core first
        (:func:`core_model`) and no halo is synthesised. ``progress`` and ``desc``: as in
        :meth:`iter_tiles`."""
        out = np.zeros(shape, np.float32)
        spatial = (slice(None),) * (len(shape) - 3)
        for tile, core in self.iter_tiles(CoreOf(function), progress, desc, pixelwise):
            out[spatial + tile.core] = core
        return out

    def iter_tiles(self, function, progress: bool = False, desc: str = "tiles",
                   pixelwise: bool = False):
        """Yield ``(tile, function(tile_model, tile, window))`` for every tile, in the grid's
        order, one tile's result at a time: ``window`` is where the tile's core lies in the
        tile model's pixels (:func:`core_model`; the whole model when ``pixelwise`` cut it
        to its core). The caller keeps what it needs of each result, so that nothing the size
        of the whole image has to be held (the streamed exports,
        :mod:`relume.export.tiles`). ``function`` must be picklable, as for
        :meth:`map_tiles`. A model of more tiles than ``execution.cache_tiles`` runs them on
        the executor; ``progress`` counts the tiles (a bar on a terminal, else log lines
        naming the stage ``desc``)."""
        from relume.executor import counted
        from relume.progress import progress as progress_of

        bar = progress_of(total=len(self.tiles), desc=desc, unit="tile", enabled=progress)
        with bar:
            if len(self.tiles) <= self.tiles_cached():
                for tile in self.tiles:
                    model, window = self._cached_model(tile, pixelwise)
                    yield tile, function(model, tile, window)
                    bar.update()
                return
            inputs = {"folder": str(self.path), "manifest": self.manifest,
                      "config": self.config, "function": function, "pixelwise": pixelwise}
            with open_executor(self.executor, self.config.execution) as executor:
                results = counted(executor.map(_tile_result, self.tiles, inputs, 1), bar)
                for result, tile in zip(results, self.tiles):   # results first: the bar
                    yield tile, result                          # counts the last tile too

    # --- tiles -----------------------------------------------------------------------------

    def tiles_cached(self) -> int:
        """How many tiles' models are kept in this process between calls
        (``execution.cache_tiles``); a model of more tiles renders on the executor."""
        return int(self.config.execution.cache_tiles)

    def tile_model(self, index: int):
        """The :class:`relume.model.SuperresModel` of tile ``index``'s crop (cached)."""
        return self._cached_model(self.tiles[index], False)[0]

    def _cached_model(self, tile: Tile, pixelwise: bool):
        """:func:`core_model` of ``tile``'s model, kept in the cache of tile models (by tile
        and by whether it was cut to its core)."""
        key = (tile.index, pixelwise)
        if key not in self._tiles:
            model = read_tile_model(self.path, tile, self.config, self.executor, self.manifest)
            self._tiles[key] = core_model(model, tile, pixelwise)
            while len(self._tiles) > self.tiles_cached():
                self._tiles.popitem(last=False)
        self._tiles.move_to_end(key)
        return self._tiles[key]

    def measured_field(self) -> ReflectanceField:
        """The measured capture, its images left in the model's store (a lazy array)."""
        from relume.model import measured_field_of

        return measured_field_of(self)

    def with_config(self, config: Config, guided=None) -> "TiledSuperresModel":
        """The same model under another configuration sharing its fit
        (:meth:`relume.model.SuperresModel.with_config`: only the priors, mixing, reflectance,
        output and execution sections may differ; a tile's mixer is refitted on its crop
        when the mixing or reflectance section differs)."""
        from relume.model import _fit_settings

        if _fit_settings(config) != _fit_settings(self.config):
            raise ModelError("this model was fitted with other settings than the new "
                             "configuration's (only its priors, mixing, output and execution "
                             "sections may differ); fit a new model")
        return TiledSuperresModel(self.path, self.manifest, config, self.executor)

    def __repr__(self) -> str:
        return (f"<TiledSuperresModel superres: {self.n_measured} measured + "
                f"{self.k - self.n_measured} synthesised directions of {self.shape}, "
                f"{len(self.tiles)} tiles>")


class TileCall:
    """``model.method(argument)``: a picklable call of a tile model's method
    (:meth:`TiledSuperresModel.map_tiles`)."""

    def __init__(self, method: str, argument: np.ndarray) -> None:
        self.method, self.argument = method, argument

    def __call__(self, model) -> np.ndarray:
        return getattr(model, self.method)(self.argument)


class CoreOf:
    """``function(tile_model)`` cut to the tile's core: the per-tile call of
    :meth:`TiledSuperresModel.map_tiles` (picklable when ``function`` is)."""

    def __init__(self, function) -> None:
        self.function = function

    def __call__(self, model, tile: Tile, window: tuple[slice, slice]) -> np.ndarray:
        result = self.function(model)
        spatial = (slice(None),) * (result.ndim - 3)
        return np.ascontiguousarray(result[spatial + window])


def _tile_result(tile: Tile, inputs: dict):
    """``inputs["function"](tile_model, tile, window)`` of one tile (a task of the executor,
    :meth:`TiledSuperresModel.iter_tiles`)."""
    from relume.executor import SerialExecutor

    model = read_tile_model(Path(inputs["folder"]), tile, inputs["config"], SerialExecutor(),
                            inputs["manifest"])
    model, window = core_model(model, tile, inputs["pixelwise"])
    return inputs["function"](model, tile, window)


def core_model(model, tile: Tile, pixelwise: bool):
    """``(model, window)``: a tile's crop ``model`` and where the tile's core lies in what it
    gives; cut to the core (:meth:`relume.model.SuperresModel.window`, the window then its
    whole) when the caller's function and the model treat each pixel alone (``pixelwise``
    and :attr:`~relume.model.SuperresModel.pixelwise`), so that its halo is not
    synthesised."""
    if pixelwise and model.pixelwise:
        return model.window(*tile.inner), (slice(None), slice(None))
    return model, tile.inner


def disk_estimate_of(shape: tuple[int, int, int, int], config: Config) -> tuple[int, str]:
    """An upper estimate of the disk space a tiled fit (:func:`fit_tiled`) of a capture of
    ``shape`` (n, H, W, C) needs, and what it counts: the measured images, every tile's state
    over its crop (``D``, at most ``n * 4**levels`` shadow maps of a bit a pixel and
    highlight layers counted as a quarter of their pixels, trust maps and the mixer's
    arrays), the work folder's highlight masks and the decoded capture."""
    n, h, w, c = shape
    dense = n * 4 ** config.levels
    crops = sum((t.crop[0].stop - t.crop[0].start) * (t.crop[1].stop - t.crop[1].start)
                for t in tile_grid(h, w, config.tiling.tile_size, config.tiling.halo))
    states = crops * (n * c * 4 + dense * (1 / 8 + c * 4 / 4) + MIXER_BYTES_PER_PIXEL)
    work = n * h * w * (1 + c * 4)
    return int(n * h * w * c * 4 + states + work), (
        f"the model of {n} images of {w}x{h} with {dense} dense directions at most, the "
        "highlight masks and the decoded capture")


#: Bytes a pixel of the mixer's arrays (weights, errors, the reflectance model's normals,
#: coefficients and labels; an upper figure).
MIXER_BYTES_PER_PIXEL = 256
