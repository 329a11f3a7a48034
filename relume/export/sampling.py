"""Sampling a relighting model for an export (issue 15).

Every export is fitted to the model's own renderings at a set of light directions. The
OpenLIME ``bilinear`` export stores them on Relight's octahedral grid: ``resolution x
resolution`` nodes over the upper hemisphere, node ``(x, y)`` at index ``x + y * resolution``
(Relight ``src/cli/rtibuilder.cpp``, ``fromOcta``), looked up by OpenLIME with bilinear weights
of the four nodes around a direction (``src/ShaderRTI.js``, ``BLN.lightWeights``).

The outer ring of the grid lies on the horizon, where a dome capture has no light: a dome
model renders black there, and every direction below the lowest node ring would blend towards
black. Those nodes are therefore *sampled* at the capture's lowest elevation (same azimuth),
:func:`sampling_directions`; the grid itself, and so the viewer's lookup, stays Relight's.

Node values (:func:`node_values`). Relight resamples the capture's lights onto the nodes and
OpenLIME interpolates bilinearly between them; a node that is the model's value at its own
direction makes the export exact at the nodes, but between them the bilinear blend of a
moving highlight is two ghosts. With ``export.node_fit = "least_squares"`` (our addition, the
default) the node values are instead the ones whose bilinear interpolation best matches the
model over ``export.oversampling`` times as many directions spread over the dome (a Fibonacci
spiral down to the lowest light), with a small ridge ``export.node_ridge`` towards the node's
own sample: off the grid this is 2-3 dB closer to the model (the analytic scene 30.6 -> 33.4
dB, the gilded icon 37.8 -> 40.0, linear model, res 16, before the PCA). ``"sample"`` keeps
Relight's point samples.

The samples are display-encoded: OpenLIME, RTIViewer and Relight all model the sRGB values of
the photographs, so the fits here are of sRGB values clipped to [0, 1] as an 8-bit display
shows them.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import scipy.sparse

from relume import sphere
from relume.color import linear_to_srgb

__all__ = ["lowest_elevation_deg", "node_fitter", "node_values", "octahedral_directions",
           "octahedral_lookup", "sample_srgb", "sampling_directions"]


def octahedral_directions(resolution: int) -> np.ndarray:
    """The nodes of Relight's octahedral grid of light directions.

    Relight ``rtibuilder.cpp`` ``fromOcta``: node ``(x, y)`` has square coordinates
    ``o = 2 (x, y) / (res - 1) - 1``, rotated by 45 degrees onto the diamond
    ``X = (ox - oy) / 2, Y = (ox + oy) / 2``, lifted to ``z = 1 - |X| - |Y|`` (0 at the
    square's border: the horizon) and normalised.

    Parameters
    ----------
    resolution : int
        Nodes per side (>= 2).

    Returns
    -------
    ndarray, shape (resolution * resolution, 3), float64
        Unit vectors, row ``x + y * resolution``.
    """
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    y, x = np.mgrid[0:resolution, 0:resolution].astype(np.float64)
    ox = 2.0 * x.ravel() / (resolution - 1) - 1.0
    oy = 2.0 * y.ravel() / (resolution - 1) - 1.0
    big_x, big_y = (ox - oy) / 2.0, (ox + oy) / 2.0
    z = np.maximum(1.0 - np.abs(big_x) - np.abs(big_y), 0.0)
    return sphere.normalize(np.stack([big_x, big_y, z], axis=-1))


def octahedral_lookup(directions: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """The four grid nodes around each direction and their bilinear weights.

    OpenLIME ``ShaderRTI.js`` ``BLN.lightWeights``: ``s = |x| + |y| + |z|``, square coordinates
    ``((x + y) / s + 1) / 2 (res - 1)`` and ``((y - x) / s + 1) / 2 (res - 1)``, the cell's
    corner clamped to ``[0, res - 2]``; the exact inverse of :func:`octahedral_directions` at
    the nodes (Relight's ``toOcta`` is the same map).

    Parameters
    ----------
    directions : array_like, shape (q, 3) or (3,)
    resolution : int

    Returns
    -------
    nodes : ndarray, shape (q, 4), int64
        Node indices ``x + y * resolution`` in the order (x0, y0), (x0 + 1, y0), (x0, y0 + 1),
        (x0 + 1, y0 + 1).
    weights : ndarray, shape (q, 4), float64
        Bilinear weights, summing to 1.
    """
    d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    s = np.abs(d).sum(axis=1)
    s = np.where(s > 0, s, 1.0)
    gx = ((d[:, 0] + d[:, 1]) / s + 1.0) / 2.0 * (resolution - 1.0)
    gy = ((d[:, 1] - d[:, 0]) / s + 1.0) / 2.0 * (resolution - 1.0)
    x0 = np.clip(np.floor(gx), 0, resolution - 2).astype(np.int64)
    y0 = np.clip(np.floor(gy), 0, resolution - 2).astype(np.int64)
    dx, dy = gx - x0, gy - y0
    nodes = np.stack([x0 + y0 * resolution, x0 + 1 + y0 * resolution,
                      x0 + (y0 + 1) * resolution, x0 + 1 + (y0 + 1) * resolution], axis=1)
    weights = np.stack([(1 - dx) * (1 - dy), dx * (1 - dy), (1 - dx) * dy, dx * dy], axis=1)
    return nodes, weights


def sampling_directions(grid: np.ndarray, lowest_elevation_deg: float) -> np.ndarray:
    """Where each grid node is sampled: the node itself, lifted to ``lowest_elevation_deg`` if
    it lies lower (same azimuth; module docstring).

    Parameters
    ----------
    grid : ndarray, shape (q, 3)
        Unit directions (e.g. :func:`octahedral_directions`).
    lowest_elevation_deg : float
        The capture's lowest light elevation (degrees above the horizon).

    Returns
    -------
    ndarray, shape (q, 3), float64
    """
    lowest = np.radians(max(float(lowest_elevation_deg), 0.0))
    elevation = np.arcsin(np.clip(grid[:, 2], -1.0, 1.0))
    lift = elevation < lowest
    azimuth = np.arctan2(grid[:, 1], grid[:, 0])
    lifted = np.stack([np.cos(lowest) * np.cos(azimuth), np.cos(lowest) * np.sin(azimuth),
                       np.full(len(grid), np.sin(lowest))], axis=-1)
    return np.where(lift[:, None], lifted, grid)


def lowest_elevation_deg(directions: np.ndarray) -> float:
    """Elevation in degrees of the lowest light above the horizon among ``directions``."""
    d = sphere.normalize(np.atleast_2d(directions))
    upper = d[d[:, 2] > 0, 2]
    return float(np.degrees(np.arcsin(upper.min()))) if len(upper) else 0.0


def sample_srgb(model, directions: np.ndarray, progress: bool = False,
                block: int = 8) -> np.ndarray:
    """The model's renderings at ``directions``, display-encoded.

    Parameters
    ----------
    model : relume.relight.RelightingModel
        Any relighting model (``render`` of (q, 3) directions).
    directions : array_like, shape (q, 3)
    progress : bool, default False
        A progress bar on a terminal.
    block : int, default 8
        Directions rendered per call (a superres model synthesises the dense images a block
        needs together).

    Returns
    -------
    ndarray, shape (q, H, W, 3), float32
        sRGB values clipped to [0, 1]; a single-channel model is repeated to 3 channels.
    """
    from relume.progress import progress as progress_of

    d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    h, w, _ = model.shape
    out = np.empty((len(d), h, w, 3), dtype=np.float32)
    starts = range(0, len(d), block)
    bar = progress_of(total=len(d), desc="sampling", unit="dir", enabled=progress)
    with bar:
        for start in starts:
            images = np.asarray(model.render(d[start:start + block]), dtype=np.float32)
            if images.ndim == 3:
                images = images[None]
            if images.shape[-1] == 1:
                images = np.repeat(images, 3, axis=-1)
            out[start:start + len(images)] = linear_to_srgb(images[..., :3])
            bar.update(len(images))
    return out


def bilinear_matrix(directions: np.ndarray, resolution: int) -> scipy.sparse.csr_matrix:
    """(q, resolution^2) sparse weights of the grid nodes in OpenLIME's interpolation at
    ``directions`` (:func:`octahedral_lookup` as a matrix)."""
    nodes, weights = octahedral_lookup(directions, resolution)
    rows = np.repeat(np.arange(len(nodes)), 4)
    return scipy.sparse.csr_matrix((weights.ravel(), (rows, nodes.ravel())),
                                   shape=(len(nodes), resolution ** 2))


def node_values(model, resolution: int, lights: np.ndarray, fit: str = "least_squares",
                oversampling: int = 4, ridge: float = 0.01, progress: bool = False,
                block: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The sRGB values of the grid's nodes an export stores (module docstring).

    Parameters
    ----------
    model : relume.relight.RelightingModel
    resolution : int
        Nodes per side.
    lights : ndarray, shape (n, 3)
        The capture's light directions: nodes below the lowest are sampled at its elevation,
        the fit's directions reach down to it.
    fit : {"least_squares", "sample"}, default "least_squares"
        ``export.node_fit``.
    oversampling : int, default 4
        Fitting directions per node (``export.oversampling``).
    ridge : float, default 0.01
        Pull towards each node's own sample, relative to the mean diagonal of the normal
        equations (``export.node_ridge``).
    progress : bool, default False
        A progress bar on a terminal: of directions, or of tiles for a model fitted tile by
        tile (:class:`relume.tiled_model.TiledSuperresModel`, which renders tile-major).
    block : int, default 8
        Directions rendered per call.

    Returns
    -------
    where : ndarray, shape (resolution^2, 3)
        Where each node was sampled.
    values : ndarray, shape (resolution^2, H, W, 3), float32
    """
    where, fit_nodes = node_fitter(resolution, lights, fit, oversampling, ridge, block)
    if hasattr(model, "map_tiles"):
        # a model fitted tile by tile: each tile renders every direction at once, reading its
        # state and synthesising its dense images once (every step below is per pixel)
        h, w, _ = model.shape
        return where, model.map_tiles(fit_nodes, (len(where), h, w, 3), progress=progress,
                                      desc="sampling", pixelwise=True)
    return where, fit_nodes(model, progress=progress)


def node_fitter(resolution: int, lights: np.ndarray, fit: str = "least_squares",
                oversampling: int = 4, ridge: float = 0.01, block: int = 8):
    """``(where, fit_nodes)``: where the grid's nodes are sampled, and the picklable function
    giving a model's node values over all of its pixels, ``fit_nodes(model)`` of shape
    (resolution^2, H, W, 3) (the parameters of :func:`node_values`; every step is per pixel,
    so a caller may give it one spatial tile's model at a time, :mod:`relume.export.tiles`)."""
    if fit not in ("least_squares", "sample"):
        raise ValueError(f"node fit must be 'least_squares' or 'sample', got {fit!r}")
    lowest = lowest_elevation_deg(lights) if len(lights) else 0.0
    where = sampling_directions(octahedral_directions(resolution), lowest)
    return where, partial(_fitted_node_values, where=where, resolution=resolution,
                          lowest=lowest, fit=fit, oversampling=oversampling, ridge=ridge,
                          block=block)


def _fitted_node_values(model, where: np.ndarray, resolution: int, lowest: float, fit: str,
                        oversampling: int, ridge: float, block: int,
                        progress: bool = False) -> np.ndarray:
    """The node values of :func:`node_values` over the whole of ``model``'s image: its samples
    at ``where``, least-squares fitted (``fit``) over the spread of directions down to
    ``lowest`` degrees."""
    samples = sample_srgb(model, where, progress=progress, block=block)
    if fit == "sample":
        return samples
    spread = sphere.fibonacci_cap(oversampling * len(where), np.radians(90.0 - lowest))
    # rendered cell by cell, so that a superres model's cache of dense images keeps the few
    # a block needs (the sum below does not depend on the order)
    spread = spread[np.argsort(octahedral_lookup(spread, resolution)[0][:, 0], kind="stable")]
    design = bilinear_matrix(spread, resolution)
    normal = (design.T @ design).toarray()
    pull = ridge * float(np.mean(np.diag(normal)))
    # (A^T A + pull I)^-1 (A^T spread_samples + pull samples), A^T applied block by block;
    # in place and a few columns at a time, so that a 512-px tile at resolution 16 holds one
    # stack of node values (0.8 GB), not three (its float64 products were 1.6 GB)
    right = samples.reshape(len(where), -1)
    right *= pull
    for start in range(0, len(spread), 4 * block):
        rendered = sample_srgb(model, spread[start:start + 4 * block], block=block)
        transposed = design[start:start + 4 * block].T
        values = rendered.reshape(len(rendered), -1)
        for columns in _column_blocks(values.shape[1]):
            right[:, columns] += transposed @ values[:, columns]
    inverse = np.linalg.inv(normal + pull * np.eye(len(where))).astype(np.float32)
    for columns in _column_blocks(right.shape[1]):
        right[:, columns] = inverse @ right[:, columns]
    return samples


#: Values per row of a block of :func:`_column_blocks` (a 256-node block: 64 MiB of float64).
_COLUMN_BLOCK = 1 << 15


def _column_blocks(count: int) -> list[slice]:
    return [slice(c, min(c + _COLUMN_BLOCK, count)) for c in range(0, count, _COLUMN_BLOCK)]
