"""Regularisation with image-based priors (paper 6.2; METHOD.md "Synthesis").

Wexler-style iterations over the uncertain pixels of a reconstruction (extrapolated, or
``0 < Sbar_k < 1``), with windows matched up to an intensity scale in the highlight-free images
``D`` of neighbouring measured directions (:func:`prior_sources`, :func:`regularise`); the patch
search is :mod:`relume.patches`.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_dilation

from relume.config import DEFAULTS
from relume.patches import NNF, patchmatch, vote
from relume.sphere import DROP_BELOW, nearest_directions

__all__ = ["prior_sources", "regularise"]

#: The defaults: the configuration's ``priors`` section.
_PRIORS = DEFAULTS.priors


def _tiles(centres: np.ndarray, tile: int, pad: int):
    """Boxes ``(core, padded)`` of the tiles holding any window centre; slices in image
    coordinates. Each centre lies in exactly one core."""
    h, w = centres.shape
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            y1, x1 = min(y0 + tile, h), min(x0 + tile, w)
            if not centres[y0:y1, x0:x1].any():
                continue
            core = (slice(y0, y1), slice(x0, x1))
            box = (slice(max(y0 - pad, 0), min(y1 + pad, h)),
                   slice(max(x0 - pad, 0), min(x1 + pad, w)))
            yield core, box


def regularise(estimate: np.ndarray, uncertain: np.ndarray, diffuse_neighbours: np.ndarray, *,
               radius: int = _PRIORS.window_radius, iterations: int = _PRIORS.iterations,
               sigma_percentile: float = _PRIORS.sigma_percentile, seed: int = 0,
               patch_iterations: int = _PRIORS.patch_iterations,
               search_radius: int | None = _PRIORS.search_radius,
               locality: float = _PRIORS.locality, samples: int = _PRIORS.samples,
               tile: int = _PRIORS.tile, image: int = 0,
               origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Regularisation with image-based priors (paper 6.2; METHOD.md "Synthesis").

    Wexler et al.'s iterations restricted to ``uncertain``: every window of radius ``radius``
    overlapping an uncertain pixel finds its best window in the highlight-free images
    ``diffuse_neighbours`` of neighbouring measured directions up to an intensity scale
    (``lam = <E, I> / <I, I>``, :func:`relume.patches.patchmatch` with
    ``scale_invariant=True``), weighted by ``exp(-d / (2 sigma^2))`` with ``sigma^2`` the
    ``sigma_percentile`` percentile of the match distances, and each uncertain pixel becomes
    the weighted mean of the scaled candidates of all windows covering it
    (:func:`relume.patches.vote`). Pixels outside ``uncertain`` never change.

    The images of one capture are registered, so the right exemplar is nearly always close to
    the same pixel (what moves with the light is a shadow edge or shading, by a few pixels
    between neighbouring lights). The search therefore starts at the identity (same pixel, the
    first source) and its random search is bounded by ``search_radius`` (default two window
    widths, ``2 (2 radius + 1)`` px), and a locality term penalises displacement: a shift of
    one window radius costs ``locality`` times the mean squared intensity of the estimate over
    the uncertain pixels (so the term is independent of the image's exposure). Work is
    restricted to ``tile`` x ``tile`` tiles holding window centres, each searched within its
    own box padded by ``radius + search_radius``; the votes are cast once over the image. The
    random draws of a pixel are keyed by its position, the iteration, ``seed`` and ``image``
    (:func:`relume.patches.patchmatch`), so they do not depend on the tiling; the result
    still may, as propagation only reaches within a tile and the source box clips the search.

    ``sigma_percentile`` defaults to 5, not Wexler's 75 (see docs/decisions.md, "vote
    sharpness of the priors").

    Parameters
    ----------
    estimate : (H, W, C) the current estimate ``E_0`` (``R_reco``).
    uncertain : (H, W) bool, the pixels to regularise.
    diffuse_neighbours : (S, H, W, C) ``D`` of neighbouring measured directions, nearest first.
    radius : window radius L (7x7 windows: 3).
    iterations : regularisation iterations (paper: 3).
    sigma_percentile : percentile of the distances taken as ``sigma^2`` (Wexler: 75).
    seed : the run's seed; with ``image`` it keys the random draws of the patch search, and
        the result is deterministic for it.
    patch_iterations : PatchMatch passes per regularisation iteration (the field carries over
        between iterations). Default 1.
    search_radius : random-search radius in pixels (default ``2 (2 radius + 1)``).
    locality : displacement penalty, see above. Default 0.05.
    samples : random-search tries per radius (see :func:`relume.patches.patchmatch`).
    tile : tile size of the search.
    image : which image of the synthesised set this is (the key of the random draws).
    origin : where ``estimate`` starts in the whole image when it is a spatial tile of it
        (issue 14): added to the positions that key the draws.

    Returns
    -------
    (H, W, C) float32, equal to ``estimate`` outside ``uncertain``.

    References
    ----------
    Paper 6.2; Wexler, Shechtman and Irani, "Space-time completion of video" (2007).
    """
    estimate = np.ascontiguousarray(np.asarray(estimate, dtype=np.float32))
    uncertain = np.asarray(uncertain, dtype=bool)
    sources = np.ascontiguousarray(np.asarray(diffuse_neighbours, dtype=np.float32))
    if sources.ndim == 3:
        sources = sources[None]
    if not uncertain.any() or len(sources) == 0 or iterations <= 0:
        return estimate.copy()
    h, w = uncertain.shape
    size = 2 * radius + 1
    if search_radius is None:
        search_radius = 2 * size
    centres = binary_dilation(uncertain, np.ones((size, size), bool))
    mean_sq = float(np.mean(np.square(estimate[uncertain]))) + 1e-12
    per_px2 = locality * mean_sq / max(radius, 1) ** 2
    pad = radius + int(search_radius)
    boxes = list(_tiles(centres, tile, pad))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.int32)
    index = np.where(centres, 0, -1).astype(np.int32)
    ys = np.where(centres, yy, -1).astype(np.int32)
    xs = np.where(centres, xx, -1).astype(np.int32)
    current = estimate
    for it in range(int(iterations)):
        dist = np.full((h, w), np.inf, np.float32)
        scale = np.ones((h, w), np.float32)
        for core, box in boxes:
            nnf = _search_tile(current, sources, centres, core, box, index, ys, xs, radius,
                               patch_iterations, per_px2, search_radius, samples, seed, image,
                               it, origin)
            sel = nnf.matched
            oy, ox = box[0].start, box[1].start
            for full, part in ((index, nnf.index), (dist, nnf.distance), (scale, nnf.scale)):
                full[box][sel] = part[sel]
            ys[box][sel] = nnf.y[sel] + oy
            xs[box][sel] = nnf.x[sel] + ox
        field = NNF(index=index, y=ys, x=xs, distance=dist, scale=scale)
        current, _ = vote(field, sources, current, uncertain, radius, sigma_percentile)
    out = estimate.copy()
    out[uncertain] = current[uncertain]
    return out


def _search_tile(current, sources, centres, core, box, index, ys, xs, radius, iterations,
                 per_px2, search_radius, samples, seed, image, pass_index,
                 origin=(0, 0)) -> NNF:
    """PatchMatch of the centres in one tile core, within the tile's padded box (draws keyed
    by the box's origin in the image, so a pixel draws the same numbers in any tiling)."""
    oy, ox = box[0].start, box[1].start
    target = current[box]
    bh, bw = target.shape[:2]
    mask = np.zeros((bh, bw), bool)
    mask[core[0].start - oy:core[0].stop - oy, core[1].start - ox:core[1].stop - ox] = True
    mask &= centres[box]
    init = NNF(index=index[box].copy(), y=ys[box] - oy, x=xs[box] - ox,
               distance=np.zeros((bh, bw), np.float32), scale=np.ones((bh, bw), np.float32))
    return patchmatch(target, sources[:, box[0], box[1]], radius=radius,
                      iterations=iterations, target_mask=mask, locality=per_px2 * bh * bw,
                      scale_invariant=True, search_radius=int(search_radius), seed=seed,
                      init=init, samples=samples, image=image,
                      origin=(origin[0] + oy, origin[1] + ox),
                      pass_index=pass_index)



def prior_sources(maps, index: int, *, count: int = _PRIORS.sources) -> np.ndarray:
    """Measured directions whose ``D`` serve as image-based priors for target ``index``
    (paper 6.2: "using only input images for neighbouring light conditions is sufficient"):
    the corners of its triangle (largest weight first), then the nearest other measured
    directions, ``count`` in all."""
    n = maps.n_measured
    tri, w = maps.triangle[index], maps.weights[index]
    order = np.argsort(-w)
    first = [int(tri[i]) for i in order if w[i] > DROP_BELOW]
    _, near = nearest_directions(maps.directions[:n], maps.directions[index], min(n, count + 3))
    chosen = list(dict.fromkeys(first + [int(j) for j in near[0]]))
    return np.asarray(chosen[:max(count, len(first))], dtype=np.int64)
