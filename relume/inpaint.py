"""Exemplar-based hole filling (Wexler, Shechtman and Irani, "Space-time completion of video",
2004/2007, in 2D), used to remove the highlights from each input image (paper section 4.1).

The hole is filled coarse to fine on a pyramid of 2x2 block means (:func:`downsample`; a
coarse pixel is valid only if its four fine pixels are, and in the hole if any of them is), the
coarsest hole starting from a Telea diffusion fill and each finer level from the bilinearly
upsampled result and NNF of the level below. At every level the current estimate is improved
by a few iterations of: find for every window overlapping the hole its most similar fully valid
window in the source images (PatchMatch, :mod:`relume.patches`), then set every hole pixel to
the similarity-weighted mean of what all windows covering it say (Wexler's voting, paper
eq. 3). The sources are the image itself (its hole pixels invalid) and the images of the
neighbouring light directions (their own highlight pixels invalid). As in the paper, there is
no outlier detection, and a term favours close-by source regions. Defaults: 7x7 windows,
5 search + vote iterations per level (3 PatchMatch passes each, warm-started from the previous
NNF), vote weights ``exp(-d / (2 sigma^2))`` with sigma^2 the 75th percentile of the match
distances (Wexler et al.), and as many levels as it takes to shrink the hole to one window.

Why this is hand-written: no well-kept library offers exemplar-based completion with source
validity masks, several aligned exemplar images and a locality term;
``skimage.restoration.inpaint_biharmonic`` and ``cv2.inpaint`` (Telea, Navier-Stokes) are
diffusion methods that blur texture (``cv2.inpaint`` only initialises the coarsest level here).

Locality and speed: each group of nearby hole pixels is filled on its own crop of the images,
the hole's bounding box plus a margin of ``source_margin`` windows (at least the hole's own
extent). Only that crop serves as source, which is the paper's preference for close-by regions
in its strongest form and keeps the work proportional to the hole area, not the image area.
Within the crop the distance also carries the soft locality term of :func:`relume.patches.
patchmatch`.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from relume.color import all_channels
from relume.config import DEFAULTS
from relume.patches import NNF, candidate_centres, patchmatch, vote

#: The defaults: the configuration's ``hole_filling`` section.
_FILL = DEFAULTS.hole_filling


def fill_holes(image: np.ndarray, hole: np.ndarray, exemplars: np.ndarray | None = None,
               exemplar_valid: np.ndarray | None = None, radius: int = _FILL.radius,
               levels: int | None = _FILL.pyramid_levels,
               iterations_per_level: int = _FILL.iterations_per_level,
               search_iterations: int = _FILL.search_iterations,
               sigma_percentile: float = _FILL.sigma_percentile,
               locality: float = _FILL.locality, source_margin: int | None = _FILL.source_margin,
               seed: int = 0, telea_radius: float = _FILL.telea_radius,
               image_index: int = 0, origin: tuple[int, int] = (0, 0),
               known_variance: float | None = None,
               image_area: int | None = None) -> np.ndarray:
    """Fill ``hole`` with texture from the image and the exemplars (paper section 4.1, after
    Wexler et al. 2004; the iteration is the one of paper section 6.2, eq. 3).

    Parameters
    ----------
    image : (H, W, C) linear float32 image ((H, W) grey images are accepted and returned so).
    hole : (H, W) bool, pixels to fill; all other pixels are returned unchanged, bit for bit.
    exemplars : (S, H, W, C) extra source images aligned with ``image`` (e.g. the images of the
        neighbouring light directions). Default none: the image alone is the source.
    exemplar_valid : (S, H, W) bool, exemplar pixels that may be copied (False on their own
        highlights). Default all valid. Non-finite pixels are never valid.
    radius : window radius r, windows (2r + 1)^2. Default 3 (7x7, Wexler's size).
    levels : pyramid levels (1 = full resolution only). Default: halve until the largest hole
        extent is at most one window, keeping at least two windows of crop per side.
    iterations_per_level : search + vote iterations per level. Default 5.
    search_iterations : PatchMatch passes per iteration. Default 3.
    sigma_percentile : the vote weights are ``exp(-d / (2 sigma^2))`` with sigma^2 this
        percentile of the match distances (Wexler et al. use 75). Default 75.
    locality : strength of the close-by term, relative to the image: the PatchMatch term is
        ``locality * V * (squared pixel offset) / (H * W)`` with ``V`` the summed channel
        variance of the known pixels (half the expected distance of two unrelated windows), so
        a source window ``sqrt(H * W)`` pixels away pays ``locality * V``. Default 1.
    source_margin : crop margin around each hole group, in windows; sources are limited to
        that crop (paper: favour close-by regions). None: whole image. Default 4.
    seed : the run's seed. The randomised search draws numbers keyed by ``seed``,
        ``image_index``, the pixel's position in the image, the pyramid level and the
        iteration (:func:`relume.patches.patchmatch`), so a pixel draws the same numbers
        whichever hole group or crop it is filled in; the result is deterministic for them.
    telea_radius : neighbourhood radius (px) of the Telea fill that starts the coarsest level
        (:func:`diffusion_fill`). Default 3.
    image_index : which image of the capture is filled (in the key of the draws). Default 0.
    origin : where ``image`` starts in the whole image when it is a tile of it (issue 14):
        added to the positions that key the draws, so a pixel draws the same numbers in a
        tile as in the whole image. Default (0, 0).
    known_variance, image_area : the whole image's ``V`` (above) and pixel count when
        ``image`` is a tile of it, so the locality term is the one of the whole image.
        Default: measured on ``image``.

    Returns
    -------
    (H, W, C) float32 image with the hole filled (a new array).
    """
    grey = np.ndim(image) == 2
    image, hole, sources, valid = _check_inputs(image, hole, exemplars, exemplar_valid)
    out = image.copy()
    if not hole.any():
        return out[..., 0] if grey else out
    variance = known_pixel_variance(image, hole) if known_variance is None else known_variance
    groups = hole_groups(hole, radius, source_margin)
    crops = fill_hole_groups(groups, hole, lambda ys, xs: (sources[:, ys, xs], valid[:, ys, xs]),
                             variance, hole.size if image_area is None else image_area,
                             radius=radius, levels=levels,
                             iterations_per_level=iterations_per_level,
                             search_iterations=search_iterations,
                             sigma_percentile=sigma_percentile, locality=locality, seed=seed,
                             telea_radius=telea_radius, image_index=image_index, origin=origin)
    for (ys, xs, own), result in zip(groups, crops):
        region = out[ys, xs]          # a view: writes go to ``out``
        region[own] = result[own]
    return out[..., 0] if grey else out


def fill_hole_groups(groups: list, hole: np.ndarray, read_sources, known_variance: float,
                     image_area: int, radius: int = _FILL.radius,
                     levels: int | None = _FILL.pyramid_levels,
                     iterations_per_level: int = _FILL.iterations_per_level,
                     search_iterations: int = _FILL.search_iterations,
                     sigma_percentile: float = _FILL.sigma_percentile,
                     locality: float = _FILL.locality, seed: int = 0,
                     telea_radius: float = _FILL.telea_radius, image_index: int = 0,
                     origin: tuple[int, int] = (0, 0)):
    """Yield, group by group, the filled crop of each of ``groups`` (:func:`hole_groups` of
    ``hole``): the body of :func:`fill_holes` (paper section 4.1), for a caller that reads
    each crop's sources itself -- from a store too large to hold, as the whole-image hole
    filling of a tiled run does (issue 14).

    ``read_sources(rows, cols)`` returns the crop's ``(sources, valid)``: (S, h, w, C)
    float32 with the image first and (S, h, w) bool (:func:`fill_sources`).
    ``known_variance`` and ``image_area`` are the image's ``V`` and pixel count; ``origin``
    is where ``hole`` starts in the image; the other parameters are those of
    :func:`fill_holes`. Yields (h, w, C) float32 crops, filled on their group's pixels
    (and, for context, on the other groups' pixels inside the crop)."""
    locality_abs = float(locality) * known_variance
    for ys, xs, _ in groups:
        fill = hole[ys, xs]
        loc = locality_abs * fill.size / float(image_area)   # patchmatch divides by crop area
        sources, valid = read_sources(ys, xs)
        yield _fill_crop(sources, valid, fill, radius, levels, iterations_per_level,
                         search_iterations, sigma_percentile, loc, seed, image_index,
                         (origin[0] + ys.start, origin[1] + xs.start),
                         telea_radius=telea_radius)


#: Peak bytes of hole filling per pixel of a crop and source image (the exemplars and the
#: image itself), per channel and beyond the channels: the pyramid of the sources, their
#: validity, its integral image and the PatchMatch fields. Measured (tracemalloc): filling the
#: gilded icon's largest highlight lobe, a 158,790-pixel crop with 7 RGB sources, peaked at
#: 65 MiB, 61 bytes a source pixel.
FILL_BYTES_PER_CHANNEL, FILL_BYTES_BEYOND_CHANNELS = 12, 25


def fill_memory_bytes(pixels: int, sources: int, channels: int) -> int:
    """Estimated peak memory (bytes) of filling the holes of a crop of ``pixels`` pixels from
    ``sources`` images (the image and its exemplars) of ``channels`` channels."""
    return int(pixels * sources * (FILL_BYTES_PER_CHANNEL * channels
                                   + FILL_BYTES_BEYOND_CHANNELS))


def fill_sources(image: np.ndarray, hole: np.ndarray, exemplars: np.ndarray | None = None,
                 exemplar_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The sources of :func:`fill_holes` as :func:`fill_hole_groups` reads them: (S, H, W, C)
    float32, the image first and then the exemplars, and (S, H, W) bool, the pixels that may
    be copied (the image's outside ``hole``, the exemplars' where ``exemplar_valid``; never a
    non-finite one). Arguments as :func:`fill_holes`'s."""
    _, _, sources, valid = _check_inputs(image, hole, exemplars, exemplar_valid)
    return sources, valid


def known_pixel_variance(image: np.ndarray, hole: np.ndarray) -> float:
    """``V`` of :func:`fill_holes`: the summed channel variance of the finite pixels of
    ``image`` (H, W, C) outside ``hole``; 0 when there are none."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    known = ~np.asarray(hole, dtype=bool) & all_channels(np.isfinite(image))
    return float(image[known].var(axis=0).sum()) if known.any() else 0.0


def _check_inputs(image, hole, exemplars, exemplar_valid):
    image = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3:
        raise ValueError(f"image must be (H, W, C), got {image.shape}")
    hole = np.asarray(hole, dtype=bool)
    if hole.shape != image.shape[:2]:
        raise ValueError(f"hole is {hole.shape}, image is {image.shape[:2]}")
    sources = [image[None]]
    valid = [(~hole)[None]]
    if exemplars is not None:
        exemplars = np.asarray(exemplars, dtype=np.float32)
        if exemplars.ndim == 3:
            exemplars = exemplars[None]
        if exemplars.shape[1:] != image.shape:
            raise ValueError(f"exemplars are {exemplars.shape}, expected (S,) + {image.shape}")
        ev = (np.ones(exemplars.shape[:3], bool) if exemplar_valid is None
              else np.asarray(exemplar_valid, bool))
        if ev.shape != exemplars.shape[:3]:
            raise ValueError(f"exemplar_valid is {ev.shape}, expected {exemplars.shape[:3]}")
        sources.append(exemplars)
        valid.append(ev)
    sources = np.concatenate(sources)
    valid = np.concatenate(valid) & all_channels(np.isfinite(sources))
    return image, hole, sources, valid


def hole_groups(hole: np.ndarray, radius: int = _FILL.radius,
                source_margin: int | None = _FILL.source_margin) -> list:
    """Crops around groups of hole pixels (paper 4.1: sources close to the hole): holes
    closer than the margin of ``source_margin`` windows of radius ``radius`` form one group,
    and its crop is the group's bounding box grown by ``max(margin, extent)`` pixels on every
    side. ``source_margin`` None: one group, the whole image.

    Returns a list of ``(rows, cols, own)``: the crop as two slices and the (h, w) bool mask
    of this group's hole pixels inside it (the crop may also hold parts of other groups'
    holes; they are filled there too, for context, but written back only by their own
    group). Groups come in label order (row-major by their first pixel).
    """
    height, width = hole.shape
    if source_margin is None:
        return [(slice(0, height), slice(0, width), hole)]
    margin = max(int(source_margin), 1) * (2 * radius + 1)
    joined = ndimage.binary_dilation(hole, structure=np.ones((3, 3), bool),
                                     iterations=(margin + 1) // 2)
    labels, _ = ndimage.label(joined)
    groups = []
    # each group's pixels lie inside its joined component's box: look there only, so the
    # cost is the image once, not once per group
    for label, box in enumerate(ndimage.find_objects(labels), start=1):
        own = hole[box] & (labels[box] == label)
        rows = np.flatnonzero(own.any(axis=1)) + box[0].start
        cols = np.flatnonzero(own.any(axis=0)) + box[1].start
        pad = max(margin, rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
        ys = slice(max(rows[0] - pad, 0), min(rows[-1] + 1 + pad, height))
        xs = slice(max(cols[0] - pad, 0), min(cols[-1] + 1 + pad, width))
        groups.append((ys, xs, hole[ys, xs] & (labels[ys, xs] == label)))
    return groups


def _fill_crop(sources, valid, fill, radius, levels, iterations, search_iterations,
               sigma_percentile, locality, seed, image_index, origin,
               telea_radius=_FILL.telea_radius):
    """Coarse-to-fine Wexler iteration on one crop; ``sources[0]`` is the image itself and
    ``origin`` the crop's top-left in it. The draws at pyramid level ``level`` are keyed by
    the pixel's position in that level of the image (``origin`` halved ``level`` times, exact
    when the crop starts on that level's grid) and by the pass ``(level, it)``."""
    pyramid = masked_pyramid(sources, valid, fill, radius, levels)
    window = np.ones((2 * radius + 1, 2 * radius + 1), bool)
    estimate = None
    nnf = None
    for level in range(len(pyramid) - 1, -1, -1):
        src, src_valid, fill_l = pyramid[level]
        if estimate is None:
            estimate = diffusion_fill(src[0], fill_l, telea_radius)
        else:
            up = upsample(estimate, fill_l.shape)
            estimate = src[0].copy()
            estimate[fill_l] = up[fill_l]
            nnf = upsample_nnf(nnf, fill_l.shape)
        centres = ndimage.binary_dilation(fill_l, structure=window)   # windows touching the hole
        for it in range(iterations):
            nnf = patchmatch(estimate, src, radius=radius, iterations=search_iterations,
                             target_mask=centres, source_valid=src_valid, locality=locality,
                             seed=seed, image=image_index,
                             origin=(origin[0] >> level, origin[1] >> level),
                             pass_index=level * iterations + it, init=nnf)
            estimate, _ = vote(nnf, src, estimate, fill_l, radius=radius,
                               sigma_percentile=sigma_percentile)
    return estimate


def downsample(images: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Halve a stack of images by 2x2 block means over the valid pixels (paper sec. 4.1's
    multi-scale filling, Wexler et al.); a coarse pixel is valid only if all four are.

    Parameters
    ----------
    images : (S, h, w, C) float32; odd sizes are padded by repeating the last row/column.
    valid : (S, h, w) bool.

    Returns
    -------
    ((S, ceil(h/2), ceil(w/2), C) float32 images, (S, ceil(h/2), ceil(w/2)) bool validity).
    Invalid coarse pixels hold the mean of their valid fine pixels (0 if none).
    """
    s, h, w, c = images.shape
    pad = ((0, 0), (0, h % 2), (0, w % 2))
    weight = np.pad(valid, pad, mode="edge").astype(np.float32)
    data = np.where(weight[..., None] > 0, np.pad(images, pad + ((0, 0),), mode="edge"), 0.0)
    h2, w2 = weight.shape[1] // 2, weight.shape[2] // 2
    wsum = weight.reshape(s, h2, 2, w2, 2).sum(axis=(2, 4))
    dsum = data.reshape(s, h2, 2, w2, 2, c).sum(axis=(2, 4))
    coarse = np.where(wsum[..., None] > 0, dsum / np.maximum(wsum, 1e-30)[..., None], 0.0)
    return np.ascontiguousarray(coarse, dtype=np.float32), wsum == 4.0


def masked_pyramid(sources, valid, fill, radius, levels=None):
    """Pyramid of (sources, validity, hole) triples for the multi-scale filling (paper sec. 4.1,
    Wexler et al.): 2x2 block means (no Gaussian, so no masked pixel leaks into a valid coarse
    pixel), a coarse pixel valid only if all its fine pixels are and in the hole if any is.

    Parameters
    ----------
    sources : (S, h, w, C) float32, ``sources[0]`` the image being filled.
    valid : (S, h, w) bool; ``valid[0]`` is ignored and replaced by ``~fill``.
    fill : (h, w) bool hole.
    radius : window radius, used by the automatic level count.
    levels : number of levels (1 = finest only), or None: halve while the hole's largest extent
        exceeds one window and the crop keeps at least two windows per side; levels whose
        sources hold no fully valid window are dropped.

    Returns
    -------
    list of (sources, valid, fill), finest first.
    """
    window = 2 * radius + 1
    valid = valid.copy()
    valid[0] = ~fill
    if levels is None:
        rows = np.flatnonzero(fill.any(axis=1))
        cols = np.flatnonzero(fill.any(axis=0))
        extent = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
        levels = 1
        while (extent / 2 ** (levels - 1) > window
               and min(fill.shape) / 2 ** levels >= 2 * window):
            levels += 1
    pyramid = [(sources, valid, fill)]
    for _ in range(int(levels) - 1):
        src, val, _ = pyramid[-1]
        src, val = downsample(src, val)
        pyramid.append((src, val, ~val[0]))
    while len(pyramid) > 1 and not candidate_centres(pyramid[-1][1], radius).any():
        pyramid.pop()
    if not candidate_centres(pyramid[0][1], radius).any():
        raise ValueError("no fully valid %dx%d source window near the hole: the hole or the "
                         "masked exemplar pixels cover too much" % (window, window))
    return pyramid


def diffusion_fill(image: np.ndarray, fill: np.ndarray,
                   radius: float = _FILL.telea_radius) -> np.ndarray:
    """Smooth initial guess for the coarsest level (Telea's fast marching, ``cv2.inpaint``,
    channel by channel); Wexler et al. only need a rough start there.

    Parameters
    ----------
    image : (h, w, C) float32.
    fill : (h, w) bool pixels to fill.
    radius : Telea's neighbourhood radius (px).

    Returns
    -------
    (h, w, C) float32 with ``fill`` replaced.
    """
    mask = fill.astype(np.uint8)
    out = image.copy()
    out[fill] = 0.0
    if fill.all():
        return out
    for c in range(image.shape[2]):
        out[..., c] = telea(out[..., c], mask, radius)
    out[~fill] = image[~fill]
    return out


def upsample(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear 2x upsampling aligned with :func:`downsample`'s 2x2 blocks, cropped to
    ``shape``."""
    h, w = image.shape[:2]
    up = cv2.resize(image, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    if up.ndim == 2:
        up = up[..., None]
    return up[:shape[0], :shape[1]]


def upsample_nnf(nnf: NNF, shape: tuple[int, int]) -> NNF:
    """Carry a coarse NNF to the next finer level: pixel (y, x) takes the match of (y//2, x//2)
    at twice its coordinates plus its own parity (a start for PatchMatch's ``init``)."""
    ty, tx = np.indices(shape)
    cy = np.minimum(ty // 2, nnf.index.shape[0] - 1)
    cx = np.minimum(tx // 2, nnf.index.shape[1] - 1)
    index = nnf.index[cy, cx]
    y = np.where(index >= 0, 2 * nnf.y[cy, cx] + ty % 2, -1).astype(np.int32)
    x = np.where(index >= 0, 2 * nnf.x[cy, cx] + tx % 2, -1).astype(np.int32)
    return NNF(index=index.astype(np.int32), y=y, x=x,
               distance=np.full(shape, np.inf, np.float32), scale=np.ones(shape, np.float32))


def telea(channel: np.ndarray, mask: np.ndarray, radius: float = _FILL.telea_radius
          ) -> np.ndarray:
    """``cv2.inpaint(..., INPAINT_TELEA)`` of one float channel, run on values rescaled to
    [0, 255]: OpenCV's float path assumes that range and overshoots badly on [0, 1] data.

    Parameters
    ----------
    channel : (h, w) float image.
    mask : (h, w) bool or uint8, pixels to fill.
    radius : Telea's neighbourhood radius. Default 3.

    Returns
    -------
    (h, w) float32, filled.
    """
    mask = np.asarray(mask).astype(np.uint8)
    known = channel[mask == 0]
    low = float(known.min()) if known.size else 0.0
    span = float(known.max()) - low if known.size else 0.0
    span = span if span > 0 else 1.0
    scaled = np.ascontiguousarray((channel - low) * (255.0 / span), dtype=np.float32)
    scaled[mask > 0] = 0.0
    filled = cv2.inpaint(scaled, mask, radius, cv2.INPAINT_TELEA)
    return (filled * (span / 255.0) + low).astype(np.float32)
