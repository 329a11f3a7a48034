"""Exports of a model fitted tile by tile, one tile at a time (issue 14).

An export of the whole image at once holds its samples: ``2 resolution^2`` float32 images at
the grid's nodes (512 at the default resolution 16), 150 GB for a 24 MP capture, so
:func:`relume.export.check_memory` refuses it. A model fitted tile by tile
(:class:`relume.tiled_model.TiledSuperresModel`) is exported a tile at a time instead
(:meth:`~relume.tiled_model.TiledSuperresModel.iter_tiles`): each tile's node values are
rendered on a worker and reduced there to the coefficients the file stores per pixel, and only
those come back. What is global in a format is gathered first:

* ``openlime``: the PCA basis is every pixel's business. Pass 1 renders only the pixels the
  PCA's covariance is computed from, the image's every ``stride``-th row and column
  (:func:`relume.export.openlime.pca_stride`: 10 at 24 MP), through a strided window of each
  tile's model, so about ``1 / stride^2`` of a full render, and adds their moments tile by
  tile (:class:`relume.export.openlime.PixelMoments`). Pass 2 renders every pixel and fits its
  coefficients to the quantised basis. (A model with priors or a mixer synthesises a pixel
  from its neighbourhood, so it has no strided window: pass 1 renders its tiles' crops in
  full, twice the work of one pass.)
* ``ptm``, ``rti``: one pass; the per-pixel fits need nothing global.

Every format then quantises its coefficients over their range in the whole image, so they
wait in a scratch file (:class:`Scratch`) in the export's work folder (``.NAME.relume-work``, float64,
``coefficients x 8`` bytes a pixel: 3.5 GB for 18 planes of 24 MP), removed when the export is
written; the parent process holds the 8-bit result (18 bytes a pixel for 18 planes).

The export equals the one of the whole image at once (what :func:`relume.export.export` wrote
for a tiled model before, through :meth:`~relume.tiled_model.TiledSuperresModel.map_tiles`)
up to float rounding: the PCA's sums are added tile by tile instead of in blocks of image rows
(``tests/test_tiled_model.py`` compares the two).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from relume.export.legacy import (HSH_ORDER, fit_hsh, fit_lrgb_ptm, hsh_codes,
                                  hsh_quantisation, ptm_codes, ptm_quantisation)
from relume.export.openlime import (PixelMoments, PlaneFit, _fit_coefficients, _quantise_basis,
                                    coefficient_bytes, coefficient_quantisation, pca_stride)
from relume.field import window_length

__all__ = ["coefficients_per_pixel", "is_tiled", "scratch_bytes", "tiled_hsh", "tiled_planes", "tiled_ptm"]

#: The folder of the scratch file in the export's work folder.
SCRATCH = "scratch"
#: Rows of the scratch file quantised at a time.
_QUANTISED_ROWS = 256


def is_tiled(model) -> bool:
    """Whether ``model`` is exported a tile at a time (a model fitted tile by tile)."""
    return hasattr(model, "iter_tiles")


def coefficients_per_pixel(to: str, planes: int) -> int:
    """The coefficients a pixel of an export ``to`` a format has: the ``openlime`` planes, the
    PTM's 6 luminance terms, the HSH's terms of each colour."""
    return {"openlime": planes, "ptm": 6, "rti": 3 * HSH_ORDER ** 2}[to]


def scratch_bytes(model, to: str, planes: int) -> int:
    """Disk the scratch file of exporting ``model`` ``to`` a format needs (float64
    coefficients of every pixel)."""
    h, w, _ = model.shape
    return h * w * coefficients_per_pixel(to, planes) * 8


# --------------------------------------------------------------------------------------------
# OpenLIME
# --------------------------------------------------------------------------------------------

def tiled_planes(model, fit_nodes, nodes: int, planes: int, max_pixels: int, work: Path,
                 progress: bool = False) -> PlaneFit:
    """:func:`relume.export.openlime.fit_planes` of the node values ``fit_nodes`` gives
    (:func:`relume.export.sampling.node_fitter`, ``nodes`` of them), a tile at a time (module
    docstring); the scratch file goes into the folder ``work``."""
    h, w, _ = model.shape
    if planes > nodes * 3:
        raise ValueError(f"{planes} planes but only {nodes * 3} values per pixel: use fewer "
                         "planes or a finer grid")
    moments = PixelMoments(nodes * 3)
    lattice = LatticeMoments(fit_nodes, nodes, pca_stride(h, w, max_pixels))
    for _, part in model.iter_tiles(lattice, progress, "PCA pixels", pixelwise=True):
        moments.merge(part)
    mean, vectors = moments.principal_components(planes)
    basis_bytes, ranges, mean_decoded, vectors_decoded = _quantise_basis(mean, vectors)
    reduce = TileReduction(fit_nodes, _PlaneCoefficients(mean_decoded, vectors_decoded))
    with Scratch(work, (h, w, planes)) as scratch:
        for tile, coefficients in model.iter_tiles(reduce, progress, "planes", pixelwise=True):
            scratch.put(tile.core, coefficients)
        scale, bias = coefficient_quantisation(scratch.low, scratch.high)
        plane_bytes = scratch.quantised(lambda values: coefficient_bytes(values, scale, bias))
    return PlaneFit(basis_bytes, ranges, plane_bytes, scale, bias)


class LatticeMoments:
    """The :class:`~relume.export.openlime.PixelMoments` of one tile's node values at the
    PCA's pixels: those of its core whose image row and column are multiples of ``stride``
    (a task of :meth:`~relume.tiled_model.TiledSuperresModel.iter_tiles`)."""

    def __init__(self, fit_nodes, nodes: int, stride: int) -> None:
        self.fit_nodes, self.nodes, self.stride = fit_nodes, nodes, stride

    def __call__(self, model, tile, window) -> PixelMoments:
        rows = lattice_window(tile.core[0], window[0], self.stride)
        cols = lattice_window(tile.core[1], window[1], self.stride)
        if not (window_length(rows) and window_length(cols)):
            return PixelMoments(self.nodes * 3)
        if window[0].start is None:       # the model is the core alone: render only these
            return PixelMoments.of(self.fit_nodes(model.window(rows, cols)))
        return PixelMoments.of(self.fit_nodes(model)[:, rows, cols])


def lattice_window(core: slice, window: slice, stride: int) -> slice:
    """The pixels of a tile model on the image's lattice of every ``stride``-th pixel along
    one axis: ``core`` is where the tile's core lies in the image, ``window`` where it lies
    in the model (``slice(None)``: the model is the core)."""
    first = -(-core.start // stride) * stride          # the first multiple inside the core
    start = (window.start or 0) + first - core.start
    return slice(start, (window.start or 0) + core.stop - core.start, stride)


class _PlaneCoefficients:
    """A tile's coefficients (h, w, planes) against the decoded PCA basis."""

    def __init__(self, mean: np.ndarray, vectors: np.ndarray) -> None:
        self.mean, self.vectors = mean, vectors

    def __call__(self, values: np.ndarray) -> np.ndarray:
        return _fit_coefficients(values, self.mean, self.vectors)


# --------------------------------------------------------------------------------------------
# RTIViewer's PTM and HSH
# --------------------------------------------------------------------------------------------

def tiled_ptm(model, fit_nodes, where: np.ndarray, work: Path, progress: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The LRGB PTM of the node values ``fit_nodes`` gives at ``where``, a tile at a time:
    ``(codes (H, W, 6), scales, biases, rgb (H, W, 3))`` for
    :func:`relume.export.legacy.ptm_bytes`."""
    h, w, _ = model.shape
    rgb = np.zeros((h, w, 3), np.uint8)
    with Scratch(work, (h, w, 6)) as scratch:
        reduce = TileReduction(fit_nodes, _PTMCoefficients(where))
        for tile, (luminance, colour) in model.iter_tiles(reduce, progress, "PTM",
                                                          pixelwise=True):
            scratch.put(tile.core, luminance)
            rgb[tile.core] = colour
        scales, biases = ptm_quantisation(scratch.low, scratch.high)
        codes = scratch.quantised(lambda values: ptm_codes(values, scales, biases))
    return codes, scales, biases, rgb


class _PTMCoefficients:
    """A tile's PTM: luminance coefficients (h, w, 6) and colour bytes (h, w, 3)."""

    def __init__(self, where: np.ndarray) -> None:
        self.where = where

    def __call__(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        luminance, rgb = fit_lrgb_ptm(self.where, values)
        return np.ascontiguousarray(np.moveaxis(luminance, 0, -1)), rgb


def tiled_hsh(model, fit_nodes, where: np.ndarray, order: int, work: Path,
              progress: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The HSH of the node values ``fit_nodes`` gives at ``where``, a tile at a time:
    ``(codes (H, W, 3, k), scales, biases)`` for :func:`relume.export.legacy.rti_bytes`."""
    h, w, _ = model.shape
    with Scratch(work, (h, w, 3, order * order)) as scratch:
        reduce = TileReduction(fit_nodes, _HSHCoefficients(where, order))
        for tile, coefficients in model.iter_tiles(reduce, progress, "HSH", pixelwise=True):
            scratch.put(tile.core, coefficients)
        scales, biases = hsh_quantisation(scratch.low, scratch.high)
        codes = scratch.quantised(lambda values: hsh_codes(values, scales, biases))
    return codes, scales, biases


class _HSHCoefficients:
    """A tile's HSH coefficients (h, w, 3, k)."""

    def __init__(self, where: np.ndarray, order: int) -> None:
        self.where, self.order = where, order

    def __call__(self, values: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(fit_hsh(self.where, values, self.order), 0, -1))


# --------------------------------------------------------------------------------------------
# The parts every format shares
# --------------------------------------------------------------------------------------------

class TileReduction:
    """``reduce(node values of the tile's core)``: what one tile sends back to the export (a
    task of :meth:`~relume.tiled_model.TiledSuperresModel.iter_tiles`)."""

    def __init__(self, fit_nodes, reduce) -> None:
        self.fit_nodes, self.reduce = fit_nodes, reduce

    def __call__(self, model, tile, window):
        values = self.fit_nodes(model)
        if window[0].start is not None:   # a crop model (priors or a mixer): keep the core
            values = values[:, window[0], window[1]]
        return self.reduce(values)


class Scratch:
    """The float64 coefficients (H, W, ..., k) of every pixel in a scratch file in the folder
    ``work/``:data:`SCRATCH`, with each coefficient's lowest and highest value so far; the
    folder is removed on leaving the context (and, left by a killed export, on entering it).

    The file is written and read with plain file calls, a row of a tile at a time, not mapped
    into memory: the pages of a memory map count in the process's resident memory (the 6 MP
    export's CLI held 1.35 GiB, most of it its 0.9 GB scratch map)."""

    def __init__(self, work: Path, shape: tuple[int, ...]) -> None:
        self.work, self.shape = Path(work), tuple(int(v) for v in shape)
        self.per_pixel = int(np.prod(self.shape[2:]))

    def __enter__(self) -> "Scratch":
        self.folder = self.work / SCRATCH
        shutil.rmtree(self.folder, ignore_errors=True)      # left by a killed export
        self.folder.mkdir(parents=True)
        self.file = open(self.folder / "coefficients.f64", "w+b")
        self.file.truncate(int(np.prod(self.shape)) * 8)
        self.low = np.full(self.shape[-1], np.inf)
        self.high = np.full(self.shape[-1], -np.inf)
        return self

    def put(self, core: tuple[slice, slice], values: np.ndarray) -> None:
        """The coefficients of the pixels ``core`` of the image."""
        rows, cols = core
        values = np.ascontiguousarray(values, np.float64)
        width = self.shape[1]
        for row, line in zip(range(rows.start, rows.stop), values):
            self.file.seek((row * width + cols.start) * self.per_pixel * 8)
            self.file.write(line.data)
        axes = tuple(range(values.ndim - 1))
        if values.size:
            self.low = np.minimum(self.low, values.min(axis=axes))
            self.high = np.maximum(self.high, values.max(axis=axes))

    def quantised(self, encode) -> np.ndarray:
        """``encode(values)`` of every pixel (uint8 of the scratch's shape), a block of rows
        at a time."""
        out = np.empty(self.shape, np.uint8)
        row_values = self.shape[1] * self.per_pixel
        for start in range(0, self.shape[0], _QUANTISED_ROWS):
            rows = slice(start, min(start + _QUANTISED_ROWS, self.shape[0]))
            self.file.seek(start * row_values * 8)
            block = np.fromfile(self.file, np.float64, (rows.stop - start) * row_values)
            out[rows] = encode(block.reshape((rows.stop - start,) + self.shape[1:]))
        return out

    def __exit__(self, *exc) -> None:
        self.file.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        try:
            self.work.rmdir()       # the work folder goes too when nothing else is in it
        except OSError:
            pass
