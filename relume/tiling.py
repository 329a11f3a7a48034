"""Spatial tiles: ``relume upsample`` of a capture larger than one tile (issue 14).

The paper's method works on whole images; a 24 MP x 60-light capture is 17 GB as float32,
more than a laptop holds. Above ``tiling.tile_size`` pixels per side the upsampling runs per
spatial tile instead:

1. ``context``: the parts of the segmentation that look at the whole image are computed
   once, one image in memory at a time, and handed to every tile
   (:func:`relume.segmentation.whole_image_context`): the highlight masks (their
   largest-component rule must see whole components; kept as a zarr array in the work
   folder), the exemplar lights of hole filling and its locality scale. With
   ``tiling.whole_image_fill`` (the default) the holes are then filled over the whole image
   on the executor, each hole group on its crop, the groups gathered in windows that read
   every source once (:func:`relume.segmentation.whole_image_fills`, into a zarr array of
   the work folder): a tile's ``D`` is then the untiled run's, and a hole is filled once
   instead of by every tile that overlaps it.
2. ``tiles``: every tile reads its pixels and a halo of ``tiling.halo`` pixels around them,
   runs segmentation, map upsampling and synthesis on them (paper sections 4-6, the same
   functions as untiled) and writes its core -- the tile without the halo -- into the dense
   zarr store of the work folder. Tiles are the tasks of the executor
   (:mod:`relume.executor`: processes, Dask, a ``dask.distributed`` cluster); each writes only
   its own chunks (chunks are tile-sized), so they never contend. A finished tile leaves a
   small JSON file, and a killed run resumes with only the unfinished tiles recomputed.
3. the dense store becomes the output: the zarr store itself, or EXR / 16-bit PNG images
   written from it one image at a time.

``relume fit`` runs the same two stages but keeps each tile's fitted state instead of
synthesising (:mod:`relume.tiled_model`), and ``relume upsample MODEL`` of such a model only
synthesises, tile by tile: :func:`fit_tile` and :func:`synthesise_tile` are the two halves of
a tile's task.

The dense directions depend only on the light directions
(:func:`relume.upsampling.dense_lights`), so every tile makes the same ones. The random
draws of the patch searches are keyed by the position in the whole image
(:mod:`relume.patches`), so a pixel draws the same numbers in any tile. What still differs
from an untiled run is what a stage sees beyond the halo (the optical flow of a highlight
cluster that reaches the crop's edge, or of every highlight with ``flow.boxes = "union"``; the
level sets' distances; without ``tiling.whole_image_fill``, or for an image one of whose
hole groups would need more memory than a tile, hole filling near the crop's edge): measured by
``benchmarks/scale.py`` (row ``tiled-vs-untiled-1mp``). The flow-trust and sharp-shadow
trust maps and the mixer (``mixing.superres``) are measured per tile, on its own pixels.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from relume.config import Config
from relume.executor import Executor
from relume.field import ReflectanceField

__all__ = ["Tile", "combine_results", "context_stage", "fit_tile", "reported_context_stage",
           "run_tiles", "synthesise_tile", "tile_count", "tile_grid", "tile_memory_bytes",
           "tile_workers", "tiles_at_once", "upsample_tiled"]

#: The dense store, the masks and the hole fills of the work folder.
DENSE_STORE, MASK_STORE, FILL_STORE = "dense.zarr", "masks.zarr", "fills.zarr"
TILE_RESULTS = "tiles"


# ---------------------------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Tile:
    """One spatial tile: ``core`` is what it writes, ``crop`` what it reads (the core and a
    halo around it, clipped to the image); both as (rows, columns) slices of the image."""

    index: int
    core: tuple[slice, slice]
    crop: tuple[slice, slice]

    @property
    def inner(self) -> tuple[slice, slice]:
        """The core in the coordinates of the crop."""
        (rows, cols), (crop_rows, crop_cols) = self.core, self.crop
        return (slice(rows.start - crop_rows.start, rows.stop - crop_rows.start),
                slice(cols.start - crop_cols.start, cols.stop - crop_cols.start))

    @property
    def origin(self) -> tuple[int, int]:
        """The crop's first pixel in the image (row, column)."""
        return self.crop[0].start, self.crop[1].start


def tile_grid(height: int, width: int, tile_size: int, halo: int) -> list[Tile]:
    """The tiles of an image, row by row: cores of ``tile_size`` pixels (smaller at the right
    and bottom edges; one tile of the whole image when ``tile_size`` is 0), crops grown by
    ``halo`` on every side."""
    if tile_size <= 0:
        tile_size = max(height, width)
    tiles = []
    for top in range(0, height, tile_size):
        for left in range(0, width, tile_size):
            core = (slice(top, min(top + tile_size, height)),
                    slice(left, min(left + tile_size, width)))
            crop = (slice(max(top - halo, 0), min(top + tile_size + halo, height)),
                    slice(max(left - halo, 0), min(left + tile_size + halo, width)))
            tiles.append(Tile(len(tiles), core, crop))
    return tiles


# ---------------------------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------------------------

#: float32 copies of a tile's light stack one tile holds at its peak (``R``, ``D``, ``H``
#: and the trust maps' leave-one-out reconstructions, not all at once). Calibrated on interior
#: tiles (a 640-px crop in a 768-px shadow window; 60 lights, 512-px tiles, levels 1, no
#: priors): the largest worker held 1.83 GiB in ``benchmarks/scale.py --rows analytic-24mp-w2
#: --first-tiles 24`` and 2.00 GiB in the ``relume fit`` of ``benchmarks/tiled_model.py
#: --megapixels 6``, about 4.2 stacks besides the maps and the base; 4.5 leaves a margin for
#: the peaks the 0.2-s polling misses. (3.5, calibrated on the 1 MP rows, whose tiles all lie
#: on the image's edge, estimated 1.80 GiB.)
STACKS_PER_TILE = 4.5

#: A worker process's own memory: Python, numpy, numba, OpenCV and the compiled kernels.
WORKER_BASE_BYTES = 400 * 2 ** 20


def tile_memory_bytes(lights: int, channels: int, config: Config) -> int:
    """Estimated peak memory of one tile's task (bytes): a worker's base, ``STACKS_PER_TILE``
    float32 stacks of the lights over the tile's crop, and per dense direction its shadow
    map (1 bit a pixel), its highlight layer (sparse, counted as a quarter of the pixels) and
    one image being synthesised; with ``tiling.shadow_halo``, the shadow maps over the
    crop's window and the luminance the ring is labelled from (:func:`shadow_window`)."""
    side = (config.tiling.tile_size or 4096) + 2 * config.tiling.halo
    pixels = side * side
    window = (side + 2 * config.tiling.shadow_halo) ** 2 if config.tiling.shadow_halo else 0
    dense = lights * 4 ** config.levels
    stacks = STACKS_PER_TILE * lights * pixels * channels * 4
    maps = dense * pixels * (1 / 8 + channels * 4 / 4)
    shadow_window = dense * window / 8 + lights * window * 4     # (and its luminance, once)
    return int(WORKER_BASE_BYTES + stacks + maps + shadow_window + 4 * pixels * channels * 4)


def tiles_at_once(lights: int, channels: int, config: Config, workers: int) -> int:
    """How many tiles may run at once: ``workers``, or fewer when ``execution.memory_limit``
    (MiB) is set and that many tiles would need more (at least one)."""
    limit = config.execution.memory_limit
    if limit <= 0:
        return workers
    fitting = int(limit * 2 ** 20 // tile_memory_bytes(lights, channels, config))
    return max(1, min(workers, fitting))


def tile_workers(lights: int, channels: int, config: Config, workers: int | None = None) -> int:
    """The local workers of a tiled run: ``workers`` (else ``execution.workers``; 0 means
    every core) bounded by :func:`tiles_at_once`."""
    from relume.executor import available_cores

    count = config.execution.workers if workers is None else workers
    return tiles_at_once(lights, channels, config, int(count) or available_cores())


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------

def upsample_tiled(field: ReflectanceField, work, config: Config, executor: Executor,
                   summary, progress: bool = False, echo=lambda _: None,
                   stop_after: str | None = None, model=None):
    """Stages ``context`` and ``tiles`` of the tiled upsampling (module docstring) into the
    work folder ``work`` (:class:`relume.workfolder.WorkFolder`); fills ``summary``
    (:class:`relume.report.RunSummary`) and returns the :class:`DenseLights` of the dense
    field, whose images are then in ``work.path / DENSE_STORE``. With ``model``, a
    :class:`relume.tiled_model.TiledSuperresModel` of ``field`` under ``config``, the tiles
    are read from it and only synthesised.

    ``stop_after="tiles-partial"`` stops after half of the tiles (tests of resuming)."""
    from relume.upsampling import dense_lights

    height, width = field.shape[:2]
    tiles = tile_grid(height, width, config.tiling.tile_size, config.tiling.halo)
    directions, level, parents = dense_lights(field.directions, config.levels, field.full_sphere)
    context = None
    if model is None:
        context = reported_context_stage(field, work, config, progress, executor, summary,
                                         echo, len(tiles))
    _create_dense_store(work.path / DENSE_STORE, len(directions), field.shape, config)
    results = run_tiles(field, tiles, context, work, config, executor, progress, stop_after,
                        dense=work.path / DENSE_STORE,
                        fitted=None if model is None else model.path)
    if results is None:
        return None
    lights = combine_results(results, directions, level, parents)
    for stage in ("segmentation", "maps", "mixing", "synthesis"):
        summary.seconds[stage] = sum(r["seconds"].get(stage, 0.0) for r in results)
        echo(f"{stage}: {summary.seconds[stage]:.1f} s (summed over {len(results)} tiles)")
    summary.synthesised = len(directions) - field.n
    summary.reports = len(lights.reports)
    summary.flow_trust, summary.shadow_trust = lights.flow_trust, lights.shadow_trust
    pixels = sum(r["pixels"] for r in results)
    summary.extrapolated_share = sum(r["extrapolated"] for r in results) / pixels
    summary.regularised_share = sum(r["regularised"] for r in results) / pixels
    return lights


@dataclass
class DenseLights:
    """The dense directions of a tiled run and what the tiles reported about them: what
    :func:`relume.dense_output.field_description` reads of :class:`UpsampledMaps` (the trust
    maps as their means over the image)."""

    directions: np.ndarray
    level: np.ndarray
    parents: np.ndarray
    reports: list
    flow_trust: float | None
    shadow_trust: float | None


def reported_context_stage(field, work, config: Config, progress: bool, executor: Executor | None,
                           summary, echo, tiles: int):
    """:func:`context_stage`, its seconds in ``summary`` (:class:`relume.report.RunSummary`)
    as two stages, ``context`` (the highlight masks and exemplars) and ``hole filling`` (the
    whole-image fill, when it ran), each echoed: the fill is segmentation work moved out of
    the tiles, and a benchmark must be able to count it as such."""
    start, seconds = time.perf_counter(), {}
    context = context_stage(field, work, config, progress, executor, seconds)
    fill = seconds.get("hole filling")
    summary.seconds["context"] = time.perf_counter() - start - (fill or 0.0)
    echo(f"context: {summary.seconds['context']:.1f} s (highlight masks and exemplars of "
         f"the whole image; {tiles} tiles of {config.tiling.tile_size} px with a "
         f"{config.tiling.halo} px halo)")
    if fill is not None:
        summary.seconds["hole filling"] = fill
        echo(f"hole filling: {fill:.1f} s (over the whole image: {int(context.filled.sum())} "
             f"of {field.n} images; the tiles fill the others' holes on their crops)")
    return context


def context_stage(field, work, config: Config, progress: bool, executor: Executor | None = None,
                  seconds: dict | None = None):
    """The whole image's :class:`relume.segmentation.SegmentationContext`, its masks and
    (with ``tiling.whole_image_fill``) its hole fills in zarr arrays of the work folder
    (computed once, the fills with ``executor``; read back on resume). When the fills are
    computed, their wall seconds go into ``seconds["hole filling"]``."""
    import zarr

    from relume.segmentation import SegmentationContext, whole_image_context

    path, facts = work.path / MASK_STORE, work.path / "context.json"
    if work.done("context"):
        values = json.loads(facts.read_text())
        context = SegmentationContext(zarr.open_array(str(path), mode="r"),
                                      [np.asarray(e, np.int64) for e in values["exemplars"]],
                                      np.asarray(values["variances"]), values["image_area"])
        if values.get("filled") is None:
            return context
        return replace(context, fills=zarr.open_array(str(work.path / FILL_STORE), mode="r"),
                       filled=np.asarray(values["filled"], bool))
    n, (height, width) = field.n, field.shape[:2]
    side = config.tiling.tile_size
    masks = zarr.create_array(str(path), shape=(n, height, width), dtype=bool,
                              chunks=(1, min(side, height), min(side, width)), overwrite=True)
    context = whole_image_context(field.images, field.directions, config, field.full_sphere,
                                  masks_out=masks, progress=progress, executor=executor)
    if config.tiling.whole_image_fill:
        start = time.perf_counter()
        context = _fill_stage(field, work, context, config, executor, progress)
        if seconds is not None:
            seconds["hole filling"] = time.perf_counter() - start
    filled = None if context.filled is None else context.filled.tolist()
    facts.write_text(json.dumps({"exemplars": [e.tolist() for e in context.exemplars],
                                 "variances": context.variances.tolist(),
                                 "image_area": context.image_area, "filled": filled}))
    work.finish("context")
    return context


def _fill_stage(field, work, context, config: Config, executor: Executor | None,
                progress: bool):
    """The whole-image hole filling of the context stage
    (:func:`relume.segmentation.whole_image_fills`) into the work folder's fill array, one
    chunk per image and tile; no task holding more than a tile's task
    (:func:`tile_memory_bytes`, :func:`relume.inpaint.fill_memory_bytes`). Returns the context
    holding the fills and which images they hold."""
    import zarr

    from relume.executor import SerialExecutor
    from relume.inpaint import fill_memory_bytes
    from relume.outputs import sync_tree
    from relume.segmentation import whole_image_fills

    (height, width, channels), side = field.shape, config.tiling.tile_size
    chunks = (1, min(side, height), min(side, width), channels)
    fills = zarr.create_array(str(work.path / FILL_STORE), shape=(field.n, height, width,
                                                                 channels),
                              dtype="float32", chunks=chunks, overwrite=True)
    # a fill task may hold what a tile task holds
    sources = 1 + config.hole_filling.exemplar_images
    largest = (tile_memory_bytes(field.n, channels, config)
               // fill_memory_bytes(1, sources, channels))
    filled = whole_image_fills(field.images, context, fills, config, largest_crop=largest,
                               executor=executor or SerialExecutor(), progress=progress)
    sync_tree(work.path / FILL_STORE)     # the workers' writes, before the stage counts as done
    return replace(context, fills=fills, filled=filled)


def _create_dense_store(path: Path, count: int, shape, config: Config) -> None:
    """The dense field's array, one chunk per image and tile (created once per run)."""
    import zarr

    if path.exists():
        return
    height, width, channels = shape
    side = config.tiling.tile_size
    dtype = config.output.dtype if config.output.format == "zarr" else "float32"
    tmp = path.with_name(path.name + ".tmp")
    root = zarr.open_group(str(tmp), mode="w")
    root.create_array("images", shape=(count, height, width, channels), dtype=dtype,
                      chunks=(1, min(side, height), min(side, width), channels))
    tmp.rename(path)


def run_tiles(field, tiles: list[Tile], context, work, config: Config, executor: Executor,
              progress: bool, stop_after: str | None, dense: Path | None = None,
              model_store: Path | None = None, fitted: Path | None = None):
    """Every tile not finished yet as a task of ``executor`` (:func:`_tile_task`, which is
    told where to write by ``dense``, ``model_store`` and where to read a fitted tile by
    ``fitted``); the results of all tiles in tile order (None when stopped early)."""
    from relume.executor import counted
    from relume.outputs import sync_tree
    from relume.progress import progress as progress_of

    folder = work.path / TILE_RESULTS
    folder.mkdir(exist_ok=True)
    todo = [t for t in tiles if not (folder / f"{t.index:05d}.json").is_file()]
    if stop_after == "tiles-partial":
        todo = todo[: len(todo) // 2]
    inputs = dict(images=field.images, directions=field.directions, names=field.names,
                  mask=field.mask, metadata=dict(field.metadata), context=context,
                  config=config, dense=None if dense is None else str(dense),
                  model_store=None if model_store is None else str(model_store),
                  fitted=None if fitted is None else str(fitted))
    bar = progress_of(total=len(todo), desc="tiles", unit="tile", enabled=progress)
    try:
        # (the results first: zip then asks them once more, and the bar counts the last tile)
        for result, tile in zip(counted(executor.map(_tile_task, todo, inputs, 1), bar), todo):
            for store in (dense, model_store):
                if store is not None:
                    sync_tree(store)
            _write_json(folder / f"{tile.index:05d}.json", result)
    finally:
        bar.close()
    if stop_after == "tiles-partial":
        return None
    work.finish("tiles")
    return [json.loads((folder / f"{t.index:05d}.json").read_text()) for t in tiles]


def _write_json(path: Path, value) -> None:
    from relume.imageio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(value, sort_keys=True))


def _tile_task(tile: Tile, inputs: dict) -> dict:
    """One tile (a task of the executor): fitted (:func:`fit_tile`) or read from the tiled
    model ``inputs["fitted"]``; its state written into the model store
    ``inputs["model_store"]`` and its dense images' cores into the dense store
    ``inputs["dense"]``, where those are given. Returns what the run reports: seconds per
    stage, edge reports, the trust maps' sums over the core and the shares of extrapolated
    pixels."""
    from relume.tiled_model import read_tile_model, write_tile_state

    if inputs["fitted"] is not None:
        start = time.perf_counter()
        model = read_tile_model(Path(inputs["fitted"]), tile, inputs["config"])
        seconds = {"segmentation": 0.0, "maps": 0.0, "mixing": time.perf_counter() - start}
    else:
        model, seconds = fit_tile(tile, inputs)
    if inputs["model_store"] is not None:
        write_tile_state(model, Path(inputs["model_store"]), tile)
    extrapolated = regularised = 0.0
    if inputs["dense"] is not None:
        start = time.perf_counter()
        extrapolated, regularised = synthesise_tile(model, tile, inputs["dense"])
        seconds["synthesis"] = time.perf_counter() - start
    maps, inner = model.maps, tile.inner
    pixels = (tile.core[0].stop - tile.core[0].start) * (tile.core[1].stop - tile.core[1].start)
    return {"index": tile.index, "seconds": seconds, "pixels": pixels,
            "extrapolated": extrapolated * pixels, "regularised": regularised * pixels,
            "flow_trust": _core_sum(maps.flow_trust, inner),
            "shadow_trust": _core_sum(maps.shadow_trust, inner),
            "reports": [r.as_json() for r in maps.reports],
            "directions": len(maps.directions)}


def fit_tile(tile: Tile, inputs: dict):
    """Segment one tile's crop (paper section 4, with the whole image's context), upsample
    its maps (section 5) and fit its mixer (issue 13). Returns the crop's
    :class:`relume.model.SuperresModel` (its ``origin`` the crop's) and the seconds of each
    stage. ``inputs`` are those of :func:`run_tiles`."""
    from relume.executor import SerialExecutor
    from relume.model import SuperresModel, fit_superres_mixer
    from relume.segmentation import segment_field
    from relume.upsampling import upsample_segmentation

    config, (rows, cols) = inputs["config"], tile.crop
    images = np.asarray(inputs["images"][:, rows, cols], dtype=np.float32)
    mask = None if inputs["mask"] is None else np.asarray(inputs["mask"])[rows, cols]
    field = ReflectanceField(images, inputs["directions"], inputs["names"], mask,
                             inputs["metadata"])
    serial, seconds = SerialExecutor(), {}
    start = time.perf_counter()
    ring = ring_shadow_maps(tile, inputs, config, field.full_sphere)
    seconds["maps"] = time.perf_counter() - start
    start = time.perf_counter()
    seg = segment_field(field, config, executor=serial, context=inputs["context"].crop(rows, cols))
    seconds["segmentation"] = time.perf_counter() - start
    start = time.perf_counter()
    window = window_with_crop_maps(ring, seg.lit)
    del ring
    maps = upsample_segmentation(field, seg, config, executor=serial, release_highlights=True,
                                 shadow_window=window)
    seconds["maps"] += time.perf_counter() - start
    start = time.perf_counter()
    mixer = fit_superres_mixer(field, config)
    model = SuperresModel(config, serial).set_fitted(field, seg.diffuse, maps,
                                                     {"tile": tile.index}, mixer=mixer)
    model.origin = tile.origin
    seconds["mixing"] = time.perf_counter() - start
    return model, seconds


def shadow_window(tile: Tile, inputs: dict, lit: np.ndarray, config: Config,
                  full_sphere: bool = False):
    """The :class:`relume.upsampling.ShadowWindow` of one tile: its crop's shadow maps ``lit``
    inside the ring of ``config.tiling.shadow_halo`` pixels around the crop (clipped to the
    image), the ring labelled from the capture's images and the whole image's highlight masks
    (:func:`ring_shadow_maps`, then :func:`window_with_crop_maps`). None when the halo is 0
    or the crop is the whole image.

    Why: a level-set blend moves a shadow's boundary half way to where the other light puts
    it, so a pixel's blended label depends on boundaries as far away as the shadow moves
    between two neighbouring lights (at most one pixel per time step,
    ``level_sets.max_iterations`` of them); on the 1 MP analytic capture that is more than
    the 64-px halo: its tiles of 256 px differed from the untiled run by 43.8 dB PSNR in the
    16-px band along their borders, 57.0 dB with a 64- or 128-px ring (``benchmarks/scale.py``,
    row ``tiled-vs-untiled-1mp``). Labelling the ring from the images instead of the untiled
    run's maps changed that by less than 0.01 dB. Paper section 5.2 on a spatial tile."""
    return window_with_crop_maps(ring_shadow_maps(tile, inputs, config, full_sphere), lit)


@dataclass
class RingMaps:
    """Shadow maps over a tile's shadow window (:func:`ring_shadow_maps`), the crop at row
    ``top``, column ``left`` of it."""

    lit: np.ndarray     # (n, H_w, W_w) bool
    top: int
    left: int


def ring_shadow_maps(tile: Tile, inputs: dict, config: Config,
                     full_sphere: bool = False) -> RingMaps | None:
    """The shadow maps over the window of ``config.tiling.shadow_halo`` pixels around a tile's
    crop (clipped to the image), labelled from the capture's images ``inputs["images"]`` and
    the whole image's highlight masks (:func:`relume.segmentation.unfilled_shadow_maps`);
    None when the halo is 0 or the crop is the whole image.

    They depend on neither the tile's segmentation nor its maps, so a tile labels them before
    it segments: the window's luminance stack (60 lights over a 768-px window: 0.14 GB) then
    never coexists with the segmentation's ``D`` and ``H``, which put a tile's peak 0.24 GiB
    higher (docs/decisions.md, "spatial tiles")."""
    from relume.segmentation import unfilled_shadow_maps

    ring = config.tiling.shadow_halo
    height, width = inputs["images"].shape[1:3]
    rows, cols = tile.crop
    window_rows = slice(max(rows.start - ring, 0), min(rows.stop + ring, height))
    window_cols = slice(max(cols.start - ring, 0), min(cols.stop + ring, width))
    if ring == 0 or (window_rows, window_cols) == (rows, cols):
        return None
    lit = unfilled_shadow_maps(_Window(inputs["images"], window_rows, window_cols),
                               inputs["context"].masks[:, window_rows, window_cols],
                               inputs["directions"], full_sphere, config)
    return RingMaps(lit, rows.start - window_rows.start, cols.start - window_cols.start)


def window_with_crop_maps(ring: RingMaps | None, lit: np.ndarray):
    """The :class:`relume.upsampling.ShadowWindow` of ``ring`` with the crop's own shadow maps
    ``lit`` (n, H, W) inside it (None without a ring). Writes ``lit`` into ``ring.lit``."""
    from relume.upsampling import ShadowWindow

    if ring is None:
        return None
    window = ring.lit
    window[:, ring.top:ring.top + lit.shape[1], ring.left:ring.left + lit.shape[2]] = lit
    return ShadowWindow.of(window, ring.top, ring.left)


class _Window:
    """Images ``[i]`` of a (lazy) stack read over one window only."""

    def __init__(self, images, rows: slice, cols: slice) -> None:
        self.images, self.rows, self.cols = images, rows, cols

    def __getitem__(self, i: int) -> np.ndarray:
        return np.asarray(self.images[i, self.rows, self.cols])


def synthesise_tile(model, tile: Tile, dense: str | Path) -> tuple[float, float]:
    """Write the cores of every dense image of one tile's ``model`` into the dense store
    (the measured images copied, the others synthesised, paper section 6; only the core's
    pixels when the model synthesises each pixel from its own state,
    :func:`relume.tiled_model.core_model`). Returns the mean shares of extrapolated and
    regularised pixels over the synthesised images."""
    import zarr

    from relume.model import synthesise_direction

    from relume.tiled_model import core_model

    images = zarr.open_group(str(dense), mode="r+")["images"]
    model, inner = core_model(model, tile, pixelwise=True)
    for k in range(model.n_measured):
        images[(k,) + tile.core] = model.images[k][inner]
    synthesis = model.synthesis_inputs()
    extrapolated = regularised = 0.0
    for k in range(model.n_measured, model.k):
        image, (extrapolated_share, regularised_share) = synthesise_direction(k, synthesis)
        images[(k,) + tile.core] = image[inner]
        extrapolated += extrapolated_share
        regularised += regularised_share
    synthesised = max(model.k - model.n_measured, 1)
    return extrapolated / synthesised, regularised / synthesised


def _core_sum(trust: np.ndarray | None, inner) -> float | None:
    return None if trust is None else float(np.asarray(trust, np.float64)[inner].sum())


def combine_results(results: list[dict], directions, level, parents) -> DenseLights:
    """The tiles' results as one :class:`DenseLights`."""
    for r in results:
        if r["directions"] != len(directions):
            raise RuntimeError(f"tile {r['index']} made {r['directions']} directions, the "
                               f"light mesh {len(directions)}")
    pixels = sum(r["pixels"] for r in results)
    return DenseLights(directions, level, parents, _merge_reports(results),
                       _mean(results, "flow_trust", pixels), _mean(results, "shadow_trust", pixels))


def _merge_reports(results: list[dict]) -> list:
    """One :class:`relume.upsampling.EdgeReport` per edge, naming the tiles that reported it
    (a shadow lost on an edge is usually lost in every tile it covers)."""
    from relume.upsampling import EdgeReport

    tiles_of, first = {}, {}
    for r in results:
        for e in r["reports"]:
            key = (e["level"], tuple(e["ends"]), e["direction"])
            tiles_of.setdefault(key, []).append(r["index"])
            first.setdefault(key, e["message"])
    return [EdgeReport(*key, f"{first[key]} (tiles {', '.join(map(str, tiles_of[key]))})")
            for key in sorted(tiles_of)]


def _mean(results: list[dict], key: str, pixels: int) -> float | None:
    if any(r[key] is None for r in results):
        return None
    return sum(r[key] for r in results) / pixels


def tile_count(height: int, width: int, config: Config) -> int:
    """Number of tiles of an image under ``config.tiling``."""
    side = config.tiling.tile_size or max(height, width)
    return math.ceil(height / side) * math.ceil(width / side)
