"""Segmentation of the input images into highlights and shadows (paper section 4).

- :func:`reference_image`: the reference image ``P`` (per-pixel rank quantile);
- :func:`highlight_masks`: the highlight masks ``M_high`` (section 4.1);
- :func:`shadow_maps`: the binary shadow maps ``S_i`` by region growing over the graph of
  neighbouring light directions (section 4.2), with its parts :func:`light_graph`,
  :func:`smoothed_luminance`, :func:`shadow_seeds`, :func:`level_seeds` and :func:`grow_lit`;
- :func:`pack_shadow_maps` / :func:`unpack_shadow_maps`: 1 bit a pixel storage;
- :func:`shadow_share_per_ring` / :func:`format_ring_report`: the diagnostic of METHOD.md;
- :func:`separate_highlights`: ``D`` by exemplar-based hole filling and ``H = R - D``
  (with ``D <= R``);
- :func:`segment_field`: all of it for a field, as a :class:`Segmentation`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numba import njit, prange

from relume.color import all_channels, luminance
from relume.config import DEFAULTS
from relume.sphere import angle_between, neighbours, triangulate

#: The defaults of the sections of the configuration this module implements.
_SEG, _FILL, _SHADOWS = DEFAULTS.segmentation, DEFAULTS.hole_filling, DEFAULTS.shadows


def reference_image(images: np.ndarray, quantile: float = _SEG.reference_quantile,
                    rows_per_chunk: int = 64, cols_per_chunk: int | None = None,
                    executor=None) -> np.ndarray:
    """The reference image ``P`` of paper section 4: per pixel, the luminance at rank
    ``round(quantile * (n - 1))`` of its sorted luminances over all lights (METHOD.md).

    Computed in blocks of ``rows_per_chunk`` image rows (and ``cols_per_chunk`` columns, the
    whole width when None) with a partial sort, so memory stays at one block of luminances
    per worker, never a sorted copy of the field.

    Parameters
    ----------
    images : (n, H, W, C) linear images (an array or any array-like indexable by rows and
        columns, e.g. a zarr array: blocks of its chunks' size decode each chunk once).
    quantile : rank quantile in [0, 1]; 0.9 is the paper's choice (230 of 256).
    rows_per_chunk, cols_per_chunk : the block size.
    executor : :class:`relume.executor.Executor` the blocks are the tasks of (one after the
        other in this process when None; the same values either way).

    Returns
    -------
    (H, W) float32 luminance image.
    """
    from relume.executor import SerialExecutor

    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    n, height, width = images.shape[:3]
    cols = width if cols_per_chunk is None else cols_per_chunk
    blocks = [(slice(top, top + rows_per_chunk), slice(left, left + cols))
              for top in range(0, height, rows_per_chunk) for left in range(0, width, cols)]
    inputs = dict(images=images, rank=int(round(quantile * (n - 1))))
    out = np.empty((height, width), dtype=np.float32)
    results = (executor or SerialExecutor()).map(_reference_block, blocks, inputs, 1)
    for block, value in zip(blocks, results):
        out[block] = value
    return out


def _reference_block(block: tuple[slice, slice], inputs: dict) -> np.ndarray:
    """:func:`reference_image` over one block of pixels (a task of the executor)."""
    rows, cols = block
    luminances = luminance(np.asarray(inputs["images"][:, rows, cols]))
    return np.partition(luminances, inputs["rank"], axis=0)[inputs["rank"]]


def _reading_block(images) -> tuple[int, int | None]:
    """Rows and columns :func:`reference_image` reads at a time from ``images``: a zarr
    array's chunk (each decoded once; a 512-px chunk of a 60-light store is 0.19 GB of
    float32), else strips of 128 rows."""
    chunks = getattr(images, "chunks", None)
    if chunks is not None and len(chunks) >= 3:
        return int(chunks[1]), int(chunks[2])
    return 128, None


# --------------------------------------------------------------------------------------------
# Highlights (paper section 4.1)
# --------------------------------------------------------------------------------------------

def _box_dilate(mask: np.ndarray, size: int) -> np.ndarray:
    """Dilate a (H, W) bool mask with a ``size`` x ``size`` box (cv2; size <= 1: no-op)."""
    if size <= 1:
        return mask
    kernel = np.ones((size, size), dtype=np.uint8)
    return cv2.dilate(mask.view(np.uint8), kernel).view(bool)


def _drop_large_components(mask: np.ndarray, largest: float, join: int = 0) -> np.ndarray:
    """``mask`` without its lobes of more than ``largest`` pixels. A lobe is an 8-connected
    component of ``mask`` dilated by a ``join`` x ``join`` box (join <= 1: of ``mask`` itself),
    and its size is the count of ``mask``'s own pixels in it."""
    joined = _box_dilate(mask, int(join))
    count, labels = cv2.connectedComponents(joined.view(np.uint8), connectivity=8)
    sizes = np.bincount(labels[mask], minlength=count)
    too_large = np.flatnonzero(sizes[1:] > largest) + 1
    if len(too_large) == 0:
        return mask
    return mask & ~np.isin(labels, too_large)


#: Share of an image a highlight mask may cover before :func:`highlight_masks` warns.
_MASK_WARN_FRACTION = 0.2


def highlight_masks(images: np.ndarray, reference: np.ndarray | None = None,
                    f_highlight: float = _SEG.f_highlight,
                    p_floor: float = _SEG.highlight_p_floor,
                    dilation: int = _SEG.highlight_dilation,
                    saturation: float | None = _SEG.saturation,
                    max_area: float | None = _SEG.max_highlight_area,
                    max_area_join: int = _SEG.max_area_join,
                    warn_fraction: float = _MASK_WARN_FRACTION) -> np.ndarray:
    """Highlight masks ``M_high`` of paper section 4.1 (METHOD.md, "Segmentation").

    A pixel of image ``i`` is a highlight when ``lum(R[i]) > f_highlight * max(P, p_floor)``, or
    when all its channels are sensor-saturated; the mask is then dilated with a
    ``dilation`` x ``dilation`` box to take in the haze around highlights. Image by image, so
    memory stays at one image.

    Broad lobes are not highlights here (our addition to the paper, which assumes small
    highlights): a connected component of the dilated mask larger than ``max_area`` of the
    image is dropped, so the lobe stays in ``D``; components closer than about
    ``max_area_join`` px count as one. Hole filling cannot invent the surface
    under a lobe that covers a large part of the image (measured on SynthRTI
    Single/Object1/material6, whose zenith lobe covers 49 % of the image: the invented ``D``
    cost 3 dB against linear blending at 60 deg, and ``H = R - D`` carried the invented
    patch outlines wherever the flow moved it), and a lobe that broad is smooth, which is
    what interpolation handles well.

    Parameters
    ----------
    images : (n, H, W, C) linear images ``R`` (array or array-like indexable by image).
    reference : (H, W) reference luminance ``P`` (:func:`reference_image`); None computes it.
    f_highlight : threshold factor over ``P`` (paper: 2 or 4; METHOD.md picks 3).
    p_floor : absolute floor under ``P`` (linear), so black backgrounds and masked pixels never
        become highlights (see ``segmentation.highlight_p_floor`` in :mod:`relume.config`).
    dilation : box size of the dilation (paper: 3x3 or 5x5; default 5).
    saturation : linear value at or above which a channel counts as saturated; pixels with all
        channels saturated are highlights. None disables the test (HDR inputs, whose values
        above 1 are real radiance, not clipping).
    max_area : largest connected highlight, as a share of the image (default 0.05); larger
        components are left out of the mask. None keeps every component.
    max_area_join : box size (px) of the dilation that joins close components into one lobe
        for ``max_area`` (default 5; a lobe's size is still counted in the mask's own
        pixels). 0 or 1: each component alone.
    warn_fraction : warn (naming the image) when more than this share of an image is masked.

    Returns
    -------
    (n, H, W) bool: True where image ``i`` holds highlight (to be hole-filled).
    """
    n, height, width = images.shape[:3]
    if reference is None:
        reference = reference_image(images)
    threshold = np.float32(f_highlight) * np.maximum(np.asarray(reference, np.float32),
                                                     np.float32(p_floor))
    out = np.empty((n, height, width), dtype=bool)
    for i in range(n):
        image = np.asarray(images[i])
        mask = luminance(image) > threshold
        if saturation is not None:
            mask |= all_channels(image >= saturation)
        out[i] = _box_dilate(mask, int(dilation))
        if max_area is not None:
            out[i] = _drop_large_components(out[i], max_area * height * width, max_area_join)
        _warn_if_mostly_masked(out[i], i, warn_fraction)
    return out


def _warn_if_mostly_masked(mask: np.ndarray, index: int, warn_fraction: float) -> None:
    """Warn (naming image ``index``) when ``mask`` covers more than ``warn_fraction``."""
    share = mask.mean()
    if share > warn_fraction:
        warnings.warn(f"highlight mask of image {index} covers {100 * share:.0f}% of the image "
                      f"(> {100 * warn_fraction:.0f}%): hole filling will invent most of it; "
                      "check the exposure or raise f_highlight", stacklevel=3)


# --------------------------------------------------------------------------------------------
# Shadows (paper section 4.2)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LightGraph:
    """The neighbour graph of the light directions in CSR form, with per-edge growth factors.

    Attributes
    ----------
    indptr : (n + 1,) int64; the neighbours of light ``i`` are ``indices[indptr[i]:indptr[i+1]]``.
    indices : (2 e,) int64 neighbour indices (each edge in both directions).
    factors : (2 e,) float32 ``f_lit ** (angle(i, j) / spacing)`` of each directed edge.
    """

    indptr: np.ndarray
    indices: np.ndarray
    factors: np.ndarray

    @property
    def n(self) -> int:
        """Number of lights."""
        return len(self.indptr) - 1


def light_graph(directions: np.ndarray, f_lit: float = _SHADOWS.f_lit,
                spacing_deg: float = _SHADOWS.f_lit_spacing_deg, full_sphere: bool = False,
                cosine_prior: bool = _SHADOWS.cosine_prior) -> LightGraph:
    """The graph of neighbouring light directions (the triangulation's edges; METHOD.md) with the
    region-growing factor ``f_lit ** (angle / spacing_deg)`` on every edge (paper section 4.2).

    ``cosine_prior`` (our addition, on by default for domes): the factor of the edge from a lit
    light ``j`` to a neighbour ``i`` nearer the horizon is also multiplied by ``z_i / z_j``, the
    brightness ratio of a matte surface facing the camera. Without it the angle-scaled test of
    METHOD.md labels the lowest ring of a matte plane as shadow (measured: 100 % of the plane at
    10 deg on a SynthRTI-like dome, since sin 10 / sin 30 = 0.35 < 0.75 ** 2.05 = 0.55), and the
    synthesis then extrapolates every grazing direction from wrong labels. Cast shadows (a drop
    to the ambient level) are still found. Light stages (``full_sphere``) keep METHOD.md's rule.

    Parameters
    ----------
    directions : (n, 3) light directions.
    f_lit : growth factor for lights ``spacing_deg`` apart (paper: 0.66-0.9; METHOD.md: 0.75).
    spacing_deg : the light spacing ``f_lit`` was tuned for (paper: ~10 deg).
    full_sphere : triangulate as a light stage (plain hull) instead of a dome.
    cosine_prior : scale the factor by the matte falloff towards the horizon (see above).
    """
    tri = triangulate(directions, full_sphere=full_sphere)
    adjacency = neighbours(tri)
    indptr = np.zeros(tri.n + 1, dtype=np.int64)
    indptr[1:] = np.cumsum([len(a) for a in adjacency])
    indices = np.concatenate(adjacency).astype(np.int64)
    source = np.repeat(np.arange(tri.n), np.diff(indptr))
    angle = np.degrees(angle_between(tri.vertices[source], tri.vertices[indices]))
    factors = np.power(float(f_lit), angle / float(spacing_deg))
    if cosine_prior and not full_sphere:
        z = np.maximum(tri.vertices[:, 2], 1e-3)
        factors = factors * np.minimum(z[indices] / z[source], 1.0)
    return LightGraph(indptr, indices, factors.astype(np.float32))


def smoothed_luminance(images: np.ndarray, sigma: float = _SHADOWS.presmooth_sigma
                       ) -> np.ndarray:
    """``L = lum(D)`` with each image pre-smoothed by a Gaussian of ``sigma`` px (paper 4.2:
    "a prefiltered version" against camera noise). Accepts (n, H, W, C) images or (n, H, W)
    luminances; returns (n, H, W) float32."""
    n = images.shape[0]
    out = np.empty(images.shape[:3], dtype=np.float32)
    for i in range(n):
        image = np.asarray(images[i])
        lum = luminance(image) if image.ndim == 3 else image.astype(np.float32)
        out[i] = cv2.GaussianBlur(lum, (0, 0), sigma) if sigma > 0 else lum
    return out


def shadow_seeds(lum: np.ndarray, quantile: float = _SEG.reference_quantile,
                 rows_per_chunk: int = 64) -> np.ndarray:
    """Seeds of the lit regions (METHOD.md): ``S[i] = L[i] >= P_D``, with ``P_D`` the rank
    quantile of ``L`` per pixel, plus each pixel's brightest direction.

    Parameters
    ----------
    lum : (n, H, W) float luminance ``L``.
    quantile : rank quantile of ``P_D`` (same as for ``P``; paper: 230 of 256).

    Returns
    -------
    (n, H, W) bool.
    """
    n, height, _ = lum.shape
    rank = int(round(quantile * (n - 1)))
    seeds = np.empty(lum.shape, dtype=bool)
    for top in range(0, height, rows_per_chunk):
        strip = lum[:, top:top + rows_per_chunk]
        p_d = np.partition(strip, rank, axis=0)[rank]
        s = strip >= p_d
        np.put_along_axis(s, np.argmax(strip, axis=0)[None], True, axis=0)
        seeds[:, top:top + rows_per_chunk] = s
    return seeds


def level_seeds(lum: np.ndarray, quantile: float = _SHADOWS.level_quantile,
                factor: float = _SHADOWS.level_factor, elevation_scale: np.ndarray | None = None,
                rows_per_chunk: int = 64) -> np.ndarray:
    """Lit seeds from the pixel's typical lit level (our addition to METHOD.md's seeds).

    A light is also a seed where ``L[i] / z_i >= factor * Q(L / z)``, with ``Q`` the rank
    quantile ``quantile`` over the lights of the pixel and ``z_i`` the elevation sine of light
    ``i`` (``elevation_scale``; the matte falloff of the cosine prior; None: no scaling).

    Why: the growth test compares a light with its lit neighbours. Under a glossy lobe that
    is too broad to be a highlight (it stays in ``D``) the lights near the lobe are several
    times brighter than the ones one ring away, so METHOD.md's rule labels every ring below the
    lobe shadow and the synthesis then extrapolates the lobe into them (measured on SynthRTI
    Single/Object1/material6: 18.7 % of the pixels "shadow" on each of the rings 10, 30 and
    50 deg, identically, and -4 dB against linear blending at 60 deg). ``Q`` at 0.75 lies below
    the few lights a lobe covers, and a cast shadow (a drop to the ambient level) stays far
    below it, so real shadows are still found. The factor (8-bit PSNR of ``superres-nopriors``):
    on the analytic scene (cast shadows over an ambient of 0.02) 0.5 cost 0.5 dB against no
    level seeds (29.71 vs 30.25), 0.25 cost 2 dB, 0.75 and 1.0 nothing (30.25); on SynthRTI
    material6, material3 and material7 0.5 and 0.75 give the same PSNR within 0.01 dB.

    Parameters
    ----------
    lum : (n, H, W) float luminance ``L``.
    quantile : rank quantile of the lit level (default 0.75).
    factor : share of the lit level above which a light is a seed (default 0.75).
    elevation_scale : (n,) positive scale per light (``z`` of the direction), or None.

    Returns
    -------
    (n, H, W) bool.
    """
    n, height, _ = lum.shape
    rank = int(round(quantile * (n - 1)))
    scale = (np.ones(n, np.float32) if elevation_scale is None else
             np.maximum(np.asarray(elevation_scale, np.float32), np.float32(1e-3)))
    seeds = np.empty(lum.shape, dtype=bool)
    for top in range(0, height, rows_per_chunk):
        strip = lum[:, top:top + rows_per_chunk] / scale[:, None, None]
        level = np.partition(strip, rank, axis=0)[rank]
        seeds[:, top:top + rows_per_chunk] = strip >= np.float32(factor) * level
    return seeds


@njit(cache=True, parallel=True)
def _grow_pixels(lum, lit, indptr, indices, factors, block):  # pragma: no cover - numba
    """Per pixel (rows of ``lum``/``lit``, shape (m, n)), grow the lit set over the light graph
    by a worklist: every lit light ``j`` is visited once and lights up each shadowed neighbour
    ``i`` with ``lum[i] > factor(j, i) * lum[j]``. In place on ``lit``."""
    m, n = lum.shape
    for b in prange((m + block - 1) // block):
        queue = np.empty(n, dtype=np.int64)
        for p in range(b * block, min(m, (b + 1) * block)):
            head = 0
            tail = 0
            for i in range(n):
                if lit[p, i]:
                    queue[tail] = i
                    tail += 1
            while head < tail:
                j = queue[head]
                head += 1
                limit_base = lum[p, j]
                for e in range(indptr[j], indptr[j + 1]):
                    i = indices[e]
                    if not lit[p, i] and lum[p, i] > factors[e] * limit_base:
                        lit[p, i] = True
                        queue[tail] = i
                        tail += 1


def grow_lit(seeds: np.ndarray, lum: np.ndarray, graph: LightGraph,
             pixels_per_chunk: int = 16384) -> np.ndarray:
    """Region growing of the lit regions over the light graph (paper section 4.2).

    Repeats until nothing changes: a shadowed light ``i`` of a pixel with a lit neighbour ``j``
    becomes lit when ``L[i] > f_lit ** (angle(i, j) / spacing) * L[j]``. Implemented per pixel as
    a worklist over the graph (numba, parallel over pixels); the rule is monotone, so the result
    is the least fixed point containing the seeds, independent of the visiting order, and
    ``grow_lit(grow_lit(s)) == grow_lit(s)``.

    Parameters
    ----------
    seeds : (n, H, W) bool initial lit labels.
    lum : (n, H, W) float luminance ``L``.
    graph : :class:`LightGraph` of the n lights.
    pixels_per_chunk : pixels transposed to (pixel, light) order at a time (memory).

    Returns
    -------
    (n, H, W) bool lit map ``S`` (True = lit).
    """
    n = lum.shape[0]
    if seeds.shape != lum.shape or graph.n != n:
        raise ValueError(f"seeds {seeds.shape}, luminance {lum.shape} and the graph of "
                         f"{graph.n} lights must agree")
    flat_lum = lum.reshape(n, -1)
    flat_seeds = seeds.reshape(n, -1)
    out = np.empty(flat_seeds.shape, dtype=bool)
    for start in range(0, flat_lum.shape[1], pixels_per_chunk):
        sl = slice(start, start + pixels_per_chunk)
        chunk_lum = np.ascontiguousarray(flat_lum[:, sl].T, dtype=np.float32)
        chunk_lit = np.ascontiguousarray(flat_seeds[:, sl].T)
        _grow_pixels(chunk_lum, chunk_lit, graph.indptr, graph.indices, graph.factors, 256)
        out[:, sl] = chunk_lit.T
    return out.reshape(seeds.shape)


def shadow_maps(diffuse: np.ndarray, directions: np.ndarray, f_lit: float = _SHADOWS.f_lit,
                spacing_deg: float = _SHADOWS.f_lit_spacing_deg,
                quantile: float = _SEG.reference_quantile,
                presmooth_sigma: float = _SHADOWS.presmooth_sigma, full_sphere: bool = False,
                initial: np.ndarray | None = None, cosine_prior: bool = _SHADOWS.cosine_prior,
                level_quantile: float = _SHADOWS.level_quantile,
                level_factor: float | None = _SHADOWS.level_factor) -> np.ndarray:
    """Binary shadow maps ``S_i`` of paper section 4.2 (METHOD.md, "Segmentation").

    Per pixel, region growing of the lit regions over the graph of neighbouring light
    directions, on ``L = lum(D)`` pre-smoothed with a Gaussian: seeds ``L[i] >= P_D`` (``P_D``
    the rank quantile of ``L``) and each pixel's brightest direction; a shadowed ``i`` with a lit
    neighbour ``j`` becomes lit when ``L[i] > f_lit ** (angle(i, j) / spacing_deg) * L[j]``,
    until nothing changes. Use the highlight-free images ``D``, not ``R``, so that a highlight at
    ``j`` does not mark ``i`` as shadow.

    Parameters
    ----------
    diffuse : (n, H, W, C) highlight-free linear images ``D``, or their (n, H, W) luminance.
    directions : (n, 3) light directions.
    f_lit : growth factor for lights ``spacing_deg`` apart (paper: 0.66-0.9; METHOD.md: 0.75).
    spacing_deg : light spacing ``f_lit`` refers to (paper: ~10 deg); the exponent keeps the
        test's meaning on sparser domes.
    quantile : rank quantile of the seeds' threshold ``P_D`` (paper: 230 of 256).
    presmooth_sigma : Gaussian pre-smoothing of ``L`` in pixels (0: none).
    full_sphere : the lights cover both hemispheres (light stage triangulation).
    initial : optional (n, H, W) bool labels added to the seeds (e.g. a previous result).
    cosine_prior : see :func:`light_graph` (domes only).
    level_quantile, level_factor : the lit-level seeds of :func:`level_seeds` (our addition;
        ``level_factor`` None or 0 turns them off and gives METHOD.md's rule).

    Returns
    -------
    (n, H, W) bool: True = lit, False = shadow.
    """
    lum = smoothed_luminance(diffuse, presmooth_sigma)
    if len(directions) != lum.shape[0]:
        raise ValueError(f"{lum.shape[0]} images but {len(directions)} light directions")
    seeds = shadow_seeds(lum, quantile)
    if level_factor is not None and level_factor > 0:
        scale = None if full_sphere or not cosine_prior else np.asarray(directions)[:, 2]
        seeds |= level_seeds(lum, level_quantile, level_factor, scale)
    if initial is not None:
        seeds |= np.asarray(initial, dtype=bool)
    graph = light_graph(directions, f_lit, spacing_deg, full_sphere, cosine_prior)
    return grow_lit(seeds, lum, graph)


def unfilled_shadow_maps(images, masks, directions: np.ndarray, full_sphere: bool = False,
                         config=None) -> np.ndarray:
    """Shadow maps of pixels whose highlights were not separated (no ``D``): those of
    :func:`shadow_maps` on ``L = lum(R)``, each highlight-masked entry of ``L`` replaced by
    the pixel's seed threshold ``P_D`` (a highlight lies on a lit surface: it stays a lit seed,
    and its brightness does not make the lights around it shadow). A spatial tile labels the
    ring of pixels around its crop so (:func:`relume.tiling.shadow_window`): a level-set blend
    there only needs where the shadow boundaries lie.

    Parameters
    ----------
    images : (n, H, W, C) linear images ``R`` (a lazy array is read one image at a time).
    masks : (n, H, W) bool highlight masks (:func:`highlight_masks`).
    directions : (n, 3) light directions.
    full_sphere : the lights cover both hemispheres.
    config : :class:`relume.config.Config` (its ``shadows`` and the seeds' quantile
        ``segmentation.reference_quantile``); defaults when None.

    Returns
    -------
    (n, H, W) bool: True = lit.

    References
    ----------
    Paper section 4.2 on the unseparated images; our addition for spatial tiles (issue 14).
    """
    config = config or DEFAULTS
    shadows, quantile = config.shadows, config.segmentation.reference_quantile
    n = len(directions)
    lum = np.empty((n,) + tuple(masks.shape[1:]), np.float32)
    for i in range(n):
        lum[i] = smoothed_luminance(np.asarray(images[i], np.float32)[None],
                                    shadows.presmooth_sigma)[0]
    rank, masks = int(round(quantile * (n - 1))), np.asarray(masks, bool)
    for top in range(0, lum.shape[1], 64):     # in strips: no second copy of the stack
        strip, masked = lum[:, top:top + 64], masks[:, top:top + 64]
        level = np.partition(strip, rank, axis=0)[rank]
        np.copyto(strip, np.broadcast_to(level, strip.shape), where=masked)
    options = dict(shadows.map_options(quantile), presmooth_sigma=0.0)
    return shadow_maps(lum, directions, full_sphere=full_sphere, **options)


def pack_shadow_maps(lit: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    """Pack (n, H, W) bool maps to bits (``np.packbits`` along the pixel axis): 1 bit a pixel.

    Returns
    -------
    packed : (n, ceil(H * W / 8)) uint8.
    shape : the original shape, for :func:`unpack_shadow_maps`.
    """
    lit = np.asarray(lit, dtype=bool)
    return np.packbits(lit.reshape(lit.shape[0], -1), axis=1), tuple(lit.shape)


def unpack_shadow_maps(packed: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`pack_shadow_maps`: (n, H, W) bool."""
    count = int(np.prod(shape[1:]))
    return np.unpackbits(packed, axis=1, count=count).reshape(shape).view(bool)


def shadow_share_per_ring(lit: np.ndarray, directions: np.ndarray, ring_width_deg: float = 10.0,
                          mask: np.ndarray | None = None) -> list[tuple[float, float, int, float]]:
    """Share of pixels labelled shadow per elevation ring of the lights (METHOD.md: the first
    thing to look at when results are poor).

    Parameters
    ----------
    lit : (n, H, W) bool shadow maps (True = lit).
    directions : (n, 3) light directions.
    ring_width_deg : width ``w`` of the elevation bins. Bins are centred on multiples of ``w``,
        ``[(k - 1/2) w, (k + 1/2) w)``, so that nominal rings (10, 30, 50 deg), which light files
        give as 9.998 or 30.001, fall mid-bin.
    mask : optional (H, W) bool: count only these pixels (e.g. the object, not the background).

    Returns
    -------
    list of ``(elevation_lo, elevation_hi, count, share_shadow)`` for the non-empty rings, from
    the lowest up; ``count`` is the number of lights in the ring.
    """
    d = np.asarray(directions, dtype=np.float64)
    elevation = np.degrees(np.arcsin(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))
    w = float(ring_width_deg)
    ring = np.floor(elevation / w + 0.5).astype(int)
    flat = lit.reshape(lit.shape[0], -1)
    if mask is not None:
        flat = flat[:, np.asarray(mask, dtype=bool).ravel()]
    shadow = 1.0 - flat.mean(axis=1) if flat.shape[1] else np.zeros(len(flat))
    report = []
    for k in np.unique(ring):
        sel = ring == k
        lo, hi = max((k - 0.5) * w, -90.0), min((k + 0.5) * w, 90.0)
        report.append((lo, hi, int(sel.sum()), float(shadow[sel].mean())))
    return report


def format_ring_report(rings: list[tuple[float, float, int, float]]) -> str:
    """A text table of :func:`shadow_share_per_ring`."""
    lines = ["elevation (deg)  lights  shadow share"]
    for lo, hi, count, share in rings:
        lines.append(f"  {lo:5.1f} - {hi:5.1f}  {count:6d}  {100 * share:10.1f}%")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The whole segmentation of a field (paper section 4)
# ---------------------------------------------------------------------------------------------

@dataclass
class Segmentation:
    """What the segmentation decided for every input image (paper section 4).

    Attributes
    ----------
    reference : (H, W) float32, the reference luminance ``P``.
    highlight_mask : (n, H, W) bool, the dilated highlight masks ``M_high``.
    diffuse : (n, H, W, C) float32, the highlight-free images ``D`` (hole-filled).
    highlight : (n, H, W, C) float32, the highlight layers ``H = R - D`` (with ``D <= R``),
        zero outside the masks.
    lit : (n, H, W) bool, the shadow maps ``S`` (True = lit).
    """

    reference: np.ndarray
    highlight_mask: np.ndarray
    diffuse: np.ndarray
    highlight: np.ndarray
    lit: np.ndarray


def exemplar_neighbours(directions: np.ndarray, masks: np.ndarray,
                        most: int = _FILL.exemplar_images,
                        candidates: int = _FILL.exemplar_candidates) -> list[np.ndarray]:
    """For every light, the directions whose images lend exemplars to its hole filling (paper
    4.1: "the images for neighbouring light configurations", their highlights removed).

    Of the ``candidates`` nearest directions, the ``most`` whose own highlight masks cover the
    least of this image's hole (nearest first among equals). On a flat glossy surface (gold
    leaf) the nearest lights often put their highlight on the same region; an exemplar that
    sees that region without highlight is then the only source of its true appearance.
    (Measured on the gilded icon: with the graph neighbours alone, images 10 and 15 had no
    exemplar of the unlit halo and the fill copied the face into it.)
    """
    from relume.sphere import nearest_directions

    k = min(candidates + 1, len(directions))
    angles, order = nearest_directions(directions, directions, k)
    out = []
    for i in range(len(directions)):
        others = [int(j) for j in order[i] if j != i][:candidates]
        hole = masks[i]
        if not hole.any():
            out.append(np.asarray(others[:most], dtype=np.int64))
            continue
        covered = [np.count_nonzero(masks[j] & hole) / np.count_nonzero(hole) for j in others]
        ranked = sorted(range(len(others)), key=lambda r: (round(covered[r], 2), r))
        out.append(np.asarray([others[r] for r in ranked[:most]], dtype=np.int64))
    return out


def separate_highlight(images: np.ndarray, masks: np.ndarray, index: int, exemplars: np.ndarray,
                       fill_options: dict | None = None, seed: int = 0,
                       filled: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``D[i]`` and ``H[i]`` of one image (paper 4.1): the masked pixels are hole-filled from the
    image itself and from the images ``exemplars`` (their own highlight pixels excluded),
    clamped to ``D[i] <= R[i]``, and ``H[i] = R[i] - D[i]`` inside the mask, so that
    ``D[i] + H[i] = R[i]`` exactly. ``fill_options``: keyword arguments of
    :func:`relume.inpaint.fill_holes` (default the configuration's ``hole_filling``).
    ``filled``: the image with its hole already filled (by :func:`whole_image_fills`, for a
    spatial tile), which is then only clamped and split."""
    from relume.inpaint import fill_holes

    image, hole = np.asarray(images[index], dtype=np.float32), masks[index]
    if not hole.any():
        return image.copy(), np.zeros_like(image)
    if filled is None:
        filled = fill_holes(image, hole,
                            exemplars=np.asarray(images[exemplars], dtype=np.float32),
                            exemplar_valid=~masks[exemplars], seed=seed, image_index=int(index),
                            **(_FILL.fill_options() if fill_options is None else fill_options))
    # A highlight only adds light, so the highlight-free image is never brighter than the
    # photograph. Clamping keeps R = D + H exact: an invented patch that is brighter than R
    # would otherwise survive in D (and in every interpolation of D) with H clipped to zero.
    diffuse = np.minimum(filled, image).astype(np.float32)
    highlight = np.where(hole[..., None], image - diffuse, 0.0).astype(np.float32)
    return diffuse, highlight


def _separate_task(task: tuple, inputs: dict) -> tuple[np.ndarray, np.ndarray]:
    """:func:`separate_highlight` of one image (a task of the executor)."""
    index, exemplars, seed, whole_image = task
    context = inputs["context"]
    filled = None if context is None else context.filled_image(index, inputs["images"][index])
    return separate_highlight(inputs["images"], inputs["masks"], index, exemplars,
                              {**inputs["fill_options"], **whole_image}, seed, filled)


def separate_highlights(images: np.ndarray, masks: np.ndarray, directions: np.ndarray,
                        full_sphere: bool = False, fill_options: dict | None = None,
                        seed: int = 0, executor=None, progress: bool = False,
                        exemplar_images: int = _FILL.exemplar_images,
                        exemplar_candidates: int = _FILL.exemplar_candidates,
                        context: "SegmentationContext | None" = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """``D`` and ``H`` of every image (paper 4.1), image by image, as the tasks of
    ``executor`` (:mod:`relume.executor`; serial when None).

    Image ``i``'s hole filling draws numbers keyed by ``seed``, ``i`` and the pixel
    (:func:`relume.inpaint.fill_holes`), so the result does not depend on the executor.
    ``fill_options`` are keyword arguments of :func:`relume.inpaint.fill_holes` (default the
    configuration's ``hole_filling``); ``exemplar_images`` and ``exemplar_candidates`` those of
    :func:`exemplar_neighbours`. ``context`` (:class:`SegmentationContext`): ``images`` are a
    spatial tile of the capture, and the exemplars, the locality scale and the position of
    the draws are the whole image's; the images it holds filled already
    (:func:`whole_image_fills`) are only split.
    """
    diffuse = np.empty(images.shape, dtype=np.float32)
    highlight = np.empty(images.shape, dtype=np.float32)
    if context is None:
        exemplars = exemplar_neighbours(directions, masks, exemplar_images, exemplar_candidates)
        whole = [{} for _ in exemplars]
    else:
        exemplars, whole = context.exemplars, context.fill_options()
    tasks = [(i, nbrs, seed, whole[i]) for i, nbrs in enumerate(exemplars)]
    from relume.executor import SerialExecutor

    inputs = dict(images=images, masks=masks, context=context,
                  fill_options=_FILL.fill_options() if fill_options is None else fill_options)
    bar = _progress_bar(len(tasks), progress, "highlight separation")
    try:
        results = (executor or SerialExecutor()).map(_separate_task, tasks, inputs, chunksize=4)
        for (i, *_), (d, h) in zip(tasks, results):
            diffuse[i], highlight[i] = d, h
            bar.update()
    finally:
        bar.close()
    return diffuse, highlight


# --------------------------------------------------------------------------------------------
# What a spatial tile takes from the whole image (issue 14)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SegmentationContext:
    """The parts of the segmentation that look at the whole image, computed once over it and
    handed to every spatial tile (issue 14), so that a tile segments its pixels as the whole
    image would.

    Attributes
    ----------
    masks : (n, h, w) bool highlight masks (:func:`highlight_masks` of the whole image: its
        largest-component rule sees whole components), cropped to the tile (any array-like
        indexable by image, e.g. a zarr array, for the whole image).
    exemplars : for every light, the lights lending it exemplars (:func:`exemplar_neighbours`
        over the whole masks).
    variances : (n,) the whole image's known-pixel variance ``V`` of each light (the scale of
        hole filling's locality term, :func:`relume.inpaint.known_pixel_variance`).
    image_area : pixels of the whole image.
    origin : (row, column) of the tile's first pixel in the whole image.
    fills : (n, H, W, C) array-like over the whole image (a zarr array), or None: the images
        hole-filled over the whole image (:func:`whole_image_fills`), valid on their hole
        pixels.
    filled : (n,) bool, the images whose holes ``fills`` holds (the others are filled by each
        tile on its crop); None when there are no ``fills``.
    window : (rows, cols) of the tile in the whole image, where ``fills`` is read; None for
        the whole image.
    """

    masks: object
    exemplars: list
    variances: np.ndarray
    image_area: int
    origin: tuple[int, int] = (0, 0)
    fills: object = None
    filled: np.ndarray | None = None
    window: tuple[slice, slice] | None = None

    def crop(self, rows: slice, cols: slice) -> "SegmentationContext":
        """The context of the tile ``rows`` x ``cols`` of the whole image (masks read now,
        ``fills`` image by image as the tile's segmentation asks)."""
        masks = np.asarray(self.masks[:, rows, cols], dtype=bool)
        return replace(self, masks=masks, origin=(rows.start or 0, cols.start or 0),
                       window=(rows, cols))

    def filled_image(self, index: int, image: np.ndarray) -> np.ndarray | None:
        """Image ``index`` (``image``, this context's crop of it) with its hole filled as over
        the whole image: ``fills`` on the hole pixels, the image elsewhere; None when the
        tile must fill it itself (not in :attr:`filled`) or has no hole pixel here."""
        hole = np.asarray(self.masks[index], dtype=bool)
        if self.fills is None or not self.filled[index] or not hole.any():
            return None
        # read the fills only over the hole's bounding box: a chunk decoded is a tile's
        hole_rows, hole_cols = np.flatnonzero(hole.any(axis=1)), np.flatnonzero(hole.any(axis=0))
        box = (slice(hole_rows[0], hole_rows[-1] + 1), slice(hole_cols[0], hole_cols[-1] + 1))
        top, left = self.origin if self.window is not None else (0, 0)
        fill = np.asarray(self.fills[index, top + box[0].start:top + box[0].stop,
                                     left + box[1].start:left + box[1].stop], dtype=np.float32)
        out = np.array(image, dtype=np.float32)
        np.copyto(out[box], fill, where=hole[box][..., None])
        return out

    def fill_options(self) -> list[dict]:
        """Per light, the keyword arguments of :func:`relume.inpaint.fill_holes` that make a
        tile's hole filling the whole image's."""
        return [{"origin": tuple(int(v) for v in self.origin), "known_variance": float(v),
                 "image_area": int(self.image_area)} for v in self.variances]


def whole_image_context(images, directions: np.ndarray, config=None, full_sphere: bool = False,
                        masks_out=None, progress: bool = False,
                        executor=None) -> SegmentationContext:
    """:class:`SegmentationContext` of a whole capture, one image in memory at a time per
    worker: the reference ``P`` in blocks, the highlight masks image by image (written into
    ``masks_out``, an (n, H, W) bool array-like such as a zarr array; default a new array),
    the exemplar choice and the known-pixel variances (paper 4.1 with METHOD.md; issue 14).

    ``images`` is (n, H, W, C), an array or a lazy array-like (a zarr array). The blocks of
    ``P`` and the images' masks are the tasks of ``executor`` (:mod:`relume.executor`; one
    after the other in this process when None): the same context either way, and a warning
    names the image whose mask covers most of it as without one.
    """
    from relume.executor import SerialExecutor, counted
    from relume.progress import progress as progress_of

    config = config or DEFAULTS
    executor = executor or SerialExecutor()
    seg, fill = config.segmentation, config.hole_filling
    n, height, width = images.shape[:3]
    rows, cols = _reading_block(images)
    reference = reference_image(images, seg.reference_quantile, rows_per_chunk=rows,
                                cols_per_chunk=cols, executor=executor)
    masks = np.empty((n, height, width), bool) if masks_out is None else masks_out
    variances = np.zeros(n)
    inputs = dict(images=images, reference=reference, options=seg.mask_options())
    bar = progress_of(total=n, desc="highlight masks", unit="img", enabled=progress)
    try:
        results = executor.map(_highlight_mask_task, list(range(n)), inputs, 1)
        for i, (mask, variance) in enumerate(counted(results, bar)):
            masks[i] = mask
            variances[i] = variance
            _warn_if_mostly_masked(mask, i, _MASK_WARN_FRACTION)
    finally:
        bar.close()
    exemplars = exemplar_neighbours(directions, _ImageByImage(masks), fill.exemplar_images,
                                    fill.exemplar_candidates)
    return SegmentationContext(masks, exemplars, variances, height * width)


def _highlight_mask_task(index: int, inputs: dict) -> tuple[np.ndarray, float]:
    """Image ``index``'s highlight mask over the whole image and its known-pixel variance (a
    task of the executor; the caller warns about a mask that covers most of the image, so
    that the warning reaches the user from a worker process too)."""
    from relume.inpaint import known_pixel_variance

    image = np.asarray(inputs["images"][index], dtype=np.float32)
    mask = highlight_masks(image[None], inputs["reference"], warn_fraction=1.0,
                           **inputs["options"])[0]
    return mask, float(known_pixel_variance(image, mask))


def whole_image_fills(images, context: SegmentationContext, fills_out, config=None,
                      largest_crop: int | None = None, executor=None,
                      progress: bool = False) -> np.ndarray:
    """Hole-fill every image of a capture over the whole image (paper 4.1; issue 14), so that
    a spatial tile's ``D`` is the untiled run's, bit for bit, and no hole is filled twice by
    the tiles it overlaps.

    Image ``i``'s hole groups (:func:`relume.inpaint.hole_groups` of ``context.masks[i]``)
    are filled one by one, each on its crop of the image and of its exemplar images
    (``context.exemplars[i]``), with the whole image's locality scale and draws: what
    :func:`relume.inpaint.fill_holes` of the whole image does. The groups of all images are
    gathered by the block of ``tiling.tile_size`` pixels their crop starts in
    (:func:`fill_windows`), and a task reads the window around one block's groups from
    ``images`` (an (n, H, W, C) array-like, such as a zarr array) once per image it needs:
    a group's crop is a few thousand pixels, a chunk of the store a tile's, so reading each
    crop on its own decoded a tile's chunk of every source for each group. The filled values
    are written here, by the caller's process, into ``fills_out`` (an (n, H, W, C) array or
    zarr array) on the hole pixels; the others keep what they held, and only the hole pixels
    are meant to be read back (:meth:`SegmentationContext.filled_image`). An image one of
    whose crops exceeds ``largest_crop`` pixels is left to the tiles (which fill it on their
    crops, with what they hold), and a window holds at most ``largest_crop`` pixels of every
    source of a fill (the image and its exemplars), so no task holds more than a tile's
    worth of pixels. Images (finding their groups) and then windows are the tasks of
    ``executor`` (serial when None).

    Returns the (n,) bool :attr:`SegmentationContext.filled`.
    """
    from relume.executor import SerialExecutor

    config = config or DEFAULTS
    executor = executor or SerialExecutor()
    options = config.hole_filling.fill_options()
    margin = options.pop("source_margin")
    found = dict(masks=context.masks, radius=options["radius"], margin=margin,
                 largest_crop=largest_crop)
    groups = list(executor.map(_hole_groups_task, list(range(len(context.exemplars))), found, 1))
    budget = None if largest_crop is None else largest_crop * (1 + config.hole_filling.exemplar_images)
    tasks = fill_windows(groups, context.exemplars, config.tiling.tile_size or 512, budget)
    inputs = dict(images=images, masks=context.masks, variances=context.variances,
                  image_area=context.image_area, options=options, seed=int(config.seed))
    bar = _progress_bar(len(tasks), progress, "hole filling", unit="window")
    try:
        for pieces in executor.map(_fill_window_task, tasks, inputs, 1):
            for i, rows, cols, own, values in pieces:
                region = np.asarray(fills_out[i, rows, cols], dtype=np.float32)
                region[own] = values
                fills_out[i, rows, cols] = region
            bar.update()
    finally:
        bar.close()
    return np.asarray([g is not None for g in groups], dtype=bool)


def _hole_groups_task(index: int, inputs: dict) -> list | None:
    """Image ``index``'s hole groups (:func:`relume.inpaint.hole_groups`, a task of the
    executor): ``[]`` without a hole, None when one group's crop exceeds
    ``inputs["largest_crop"]`` pixels (the image is left to the tiles)."""
    from relume.inpaint import hole_groups

    hole = np.asarray(inputs["masks"][index], dtype=bool)
    if not hole.any():
        return []
    groups = hole_groups(hole, inputs["radius"], inputs["margin"])
    largest = inputs["largest_crop"]
    if largest is not None and any(_area(ys, xs) > largest for ys, xs, _ in groups):
        return None
    return groups


def _area(rows: slice, cols: slice) -> int:
    return (rows.stop - rows.start) * (cols.stop - cols.start)


def fill_windows(groups: list, exemplars: list, block: int, budget: int | None = None) -> list:
    """The tasks of :func:`whole_image_fills`: per task a window ``(rows, cols)`` of the image
    and its ``[(image, exemplars, groups)]``, the hole groups (``groups[i]``, as
    :func:`relume.inpaint.hole_groups` gives them; None or [] for an image without any to
    fill) whose crops start in one ``block`` x ``block`` block of the image, the window the
    union of their crops. A task reads the window of every image it fills and of their
    exemplars; when that exceeds ``budget`` pixels (None: no bound) the block's groups are
    split over several tasks, in order, so a task holds at most ``budget`` source pixels or
    a single group's crop of its sources."""
    members = sorted(((ys.start // block, xs.start // block, i, k), (ys, xs, own))
                     for i, found in enumerate(groups)
                     for k, (ys, xs, own) in enumerate(found or []))
    tasks, window = [], None
    for (row, col, i, _), group in members:
        if window is not None and (window.block != (row, col)
                                   or not window.fits(i, group, exemplars, budget)):
            tasks.append(window.task(exemplars))
            window = None
        window = window or _FillWindow((row, col))
        window.add(i, group, exemplars)
    if window is not None:
        tasks.append(window.task(exemplars))
    return tasks


class _FillWindow:
    """The hole groups of one task of :func:`fill_windows` as they are gathered: the union
    of their crops and the images it must read."""

    def __init__(self, block: tuple[int, int]) -> None:
        self.block, self.groups, self.images = block, {}, set()
        self.bounds = None          # (top, bottom, left, right)

    def _grown(self, group) -> tuple[int, int, int, int]:
        ys, xs, _ = group
        if self.bounds is None:
            return ys.start, ys.stop, xs.start, xs.stop
        top, bottom, left, right = self.bounds
        return min(top, ys.start), max(bottom, ys.stop), min(left, xs.start), max(right, xs.stop)

    def fits(self, image: int, group, exemplars: list, budget: int | None) -> bool:
        if budget is None:
            return True
        top, bottom, left, right = self._grown(group)
        images = self.images | {image} | {int(j) for j in exemplars[image]}
        return (bottom - top) * (right - left) * len(images) <= budget

    def add(self, image: int, group, exemplars: list) -> None:
        self.bounds = self._grown(group)
        self.images |= {image} | {int(j) for j in exemplars[image]}
        self.groups.setdefault(image, []).append(group)

    def task(self, exemplars: list) -> tuple:
        top, bottom, left, right = self.bounds
        return (slice(top, bottom), slice(left, right),
                [(i, np.asarray(exemplars[i], np.int64), found) for i, found in self.groups.items()])


def _fill_window_task(task: tuple, inputs: dict) -> list:
    """The hole groups of one window (:func:`fill_windows`, a task of the executor), each
    filled as :func:`relume.inpaint.fill_holes` of the whole image fills it, from the window
    of every source read once. Returns per group ``(image, rows, cols, own, values)``: its
    crop in the image, its pixels there and their filled values (the caller writes them, so
    a task never writes to shared storage)."""
    from relume.inpaint import fill_hole_groups, fill_sources

    rows, cols, items = task
    images, masks = inputs["images"], inputs["masks"]
    top, left = rows.start, cols.start
    needed = sorted({i for i, _, _ in items}.union(*(set(e.tolist()) for _, e, _ in items)))
    pixels = {j: np.asarray(images[j, rows, cols], dtype=np.float32) for j in needed}
    holes = {j: np.asarray(masks[j, rows, cols], dtype=bool) for j in needed}
    out = []
    for i, exemplars, groups in items:
        local = [(slice(ys.start - top, ys.stop - top), slice(xs.start - left, xs.stop - left),
                  own) for ys, xs, own in groups]

        def read_sources(ys, xs, i=i, exemplars=exemplars):
            others = (np.stack([pixels[j][ys, xs] for j in exemplars]) if len(exemplars)
                      else None)
            valid = None if others is None else ~np.stack([holes[j][ys, xs] for j in exemplars])
            return fill_sources(pixels[i][ys, xs], holes[i][ys, xs], others, valid)

        crops = fill_hole_groups(local, holes[i], read_sources, float(inputs["variances"][i]),
                                 int(inputs["image_area"]), seed=inputs["seed"],
                                 image_index=int(i), origin=(top, left), **inputs["options"])
        out += [(i, ys, xs, own, result[own]) for (ys, xs, own), result in zip(groups, crops)]
    return out


class _ImageByImage:
    """An (n, ...) array-like read one image at a time as numpy (zarr arrays give numpy per
    index already; this keeps :func:`exemplar_neighbours` independent of the store)."""

    def __init__(self, array):
        self.array = array

    def __getitem__(self, index):
        return np.asarray(self.array[index], dtype=bool)

    def __len__(self):
        return len(self.array)


def _progress_bar(total: int, enabled: bool, label: str, unit: str = "img"):
    from relume.progress import progress

    return progress(total=total, desc=label, unit=unit, enabled=enabled)


def segment_field(field, config=None, workers: int | None = None, progress: bool = False,
                  executor=None, context: SegmentationContext | None = None) -> Segmentation:
    """Segment a reflectance field (paper section 4, METHOD.md "Segmentation").

    ``P`` (rank quantile), highlight masks (``f_highlight`` over ``max(P, p_floor)``, dilated),
    hole-filled ``D`` and ``H = R - D`` (with ``D <= R``), then shadow maps by region growing on
    ``lum(D)`` over the neighbour graph of light directions; with ``shadows.labels`` "shading"
    those maps start :func:`relume.normals.estimate_normals`, whose shading labels replace them
    (issue 13).

    Parameters
    ----------
    field : ReflectanceField
    config : relume.config.Config, optional (the paper's defaults): its ``segmentation``,
        ``hole_filling`` and ``shadows`` sections and ``seed``.
    workers : workers for the hole filling (overrides ``config.execution.workers``)
    progress : show progress bars
    executor : runs the hole filling (:mod:`relume.executor`); default one made from
        ``config.execution`` (and ``workers``) for this call
    context : ``field`` is a spatial tile of a larger capture, and this
        :class:`SegmentationContext` (:meth:`SegmentationContext.crop` of
        :func:`whole_image_context`) holds the highlight masks and what hole filling takes
        from the whole image (issue 14); the reference ``P`` returned is then the tile's own.
    """
    from relume.executor import open_executor

    config = config or DEFAULTS
    seg, fill, shadows = config.segmentation, config.hole_filling, config.shadows
    reference = reference_image(field.images, seg.reference_quantile)
    if context is not None:
        masks = np.asarray(context.masks, dtype=bool)
    else:
        masks = highlight_masks(field.images, reference, **seg.mask_options())
    with open_executor(executor, config.execution, workers) as executor:
        diffuse, highlight = separate_highlights(field.images, masks, field.directions,
                                                 field.full_sphere, fill.fill_options(),
                                                 seed=config.seed, executor=executor,
                                                 progress=progress,
                                                 exemplar_images=fill.exemplar_images,
                                                 exemplar_candidates=fill.exemplar_candidates,
                                                 context=context)
    lit = shadow_maps(diffuse, field.directions, full_sphere=field.full_sphere,
                      **shadows.map_options(seg.reference_quantile))
    if shadows.labels == "shading":   # issue 13: relabel by shading, from these labels
        from relume.normals import estimate_normals

        _, labels = estimate_normals(field, config=config, initial_labels=(lit, masks))
        lit = labels.lit
    return Segmentation(reference, masks, diffuse, highlight, lit)
