"""Highlight interpolation with optical flow (paper section 5.1).

The paper synthesises the highlight map ``H_k`` of the direction half way along a mesh edge
``(i, j)`` by computing the optical flow of Brox et al. 2004 both ways between ``H_i`` and
``H_j`` on copies with a clamped dynamic range, warping the full-range maps half way with
these flows and blending the two warped maps linearly.

Engine
------
We do not hand-write the Brox et al. solver. OpenCV's ``cv2.DISOpticalFlow`` (dense inverse
search, Kroeger et al. 2016, preset MEDIUM) gives a coarse-to-fine initial flow, and
``cv2.VariationalRefinement`` then minimises, at full resolution, the energy of Brox et al.:
grey-value constancy (weight ``delta``) plus gradient constancy (weight ``gamma``) under the
robust penaliser ``sqrt(s^2 + eps^2)``, plus a robust smoothness term (weight ``alpha``),
solved by fixed-point iterations with inner SOR sweeps. DIS itself runs the same refinement
at every pyramid level, so the whole pipeline is the paper's coarse-to-fine warping scheme
on the paper's energy, in a well-kept, fast library. OpenCV documents both for 8-bit
single-channel input, hence :func:`compress_range` produces ``uint8`` copies.

Settings (:class:`FlowParameters`): the MEDIUM preset (this OpenCV has no FINE preset) with
the finest scale lowered to 0 (full resolution: near-mirror highlights are 3-4 px across),
OpenCV's default Brox weights (``alpha`` 20, ``delta`` 5, ``gamma`` 10), DIS run on copies
blurred with sigma 4 px so that small highlights moving by about their own size still overlap
at the coarse levels, then 10 fixed-point iterations of the refinement on the sharp copies.

Limitation: a highlight that moves by much more than its own width plus the blur has no
overlap with its displaced copy; the flow then fails and the blend shows two half-bright
highlights (as a cross-fade does) and may lose energy. Adjacent input directions of a
reasonably dense dome move highlights by a few pixels, well inside the working range.

Flow convention
---------------
``F_ab = estimate_flow(a, b)`` is defined on the pixel grid of ``a`` and ``a(x) ~ b(x +
F_ab(x))``, with ``F[..., 0]`` the column (x) and ``F[..., 1]`` the row (y) displacement,
as in OpenCV.

Warp to the half-way position
-----------------------------
A point at ``x`` in ``H_i`` is at ``x + t F_ij(x)`` in the intermediate map (``t = 0.5``
half way). Backward warping needs, for every destination pixel ``y``, its source ``x``, the
solution of ``y = x + t F_ij(x)``. Writing ``x = y + D(y)`` gives the fixed point
``D(y) = -t F_ij(y + D(y))``; :func:`destination_flow` solves it by a few iterations
``D_0(y) = -t F_ij(y)``, ``D_{n+1}(y) = -t F_ij(y + D_n(y))``, which converge where
``t |grad F| < 1`` -- always for the smooth fields the variational refinement gives (the
paper relies on exactly this smoothness). ``D_0`` alone is the common "flow at the
destination equals flow at the source" approximation; the iterations remove most of its error
where the flow varies (for instance at the rim of a moving highlight, where the flow falls off
to the zero of the black background). Then

``H_k(y) = (1 - t) H_i(y + D_ij(y)) + t H_j(y + D_ji(y))``

with ``D_ij`` from ``F_ij`` and fraction ``t``, ``D_ji`` from ``F_ji`` and fraction ``1 - t``.

Empty maps
----------
Both maps zero: the result is zero (fast path, no flow). Only one map zero: there is nothing
to match, the flow would be meaningless (everything "matches" the black background), so the
highlight is cross-faded in place, ``H_k = (1 - t) H_i + t H_j``: the highlight keeps its
known position and its energy is the linear interpolation of the two energies, so it fades
out over the subdivision levels instead of jumping to an invented position (a highlight that
vanishes between two lights has been occluded, shadowed or left the object; no motion can be
inferred from one image).

Boxes
-----
Highlight maps are mostly black, so all work is restricted to boxes around the nonzero
pixels plus a margin; outside them the result is zero. ``flow.boxes = "union"`` takes one box
around every highlight of both maps: one flow per pair, as the paper computes it, but the
range compression (its knee and top) and DIS's pyramid then depend on every highlight in the
image, so a dim highlight is matched differently beside a bright one, and a spatial tile,
which sees only the highlights of its crop, computes another flow than the whole image.
``"highlight"`` (the default, our addition) clusters the highlight pixels of both maps (those
within ``2 margin`` of each other, :func:`highlight_clusters`) and gives each cluster its own
box, compression and flow, with the rule of empty maps applied per cluster: a cluster present
in one map only is cross-faded in place. A cluster's result then depends only on the cluster,
so a tile computes what the whole image does for every cluster inside its crop.
"""

from __future__ import annotations

import cv2
import numpy as np

from relume.color import luminance
from relume.config import DEFAULTS, FlowConfig

__all__ = [
    "FlowParameters",
    "compress_range",
    "matching_image",
    "estimate_flow",
    "destination_flow",
    "warp",
    "interpolate_highlights",
    "support_box",
    "highlight_clusters",
]


#: The flow's parameters are the configuration's ``flow`` section (one class, two names).
FlowParameters = FlowConfig


def compress_range(h: np.ndarray, mode: str = DEFAULTS.flow.compression,
                   log_percentile: float = DEFAULTS.flow.compression_log_percentile,
                   clamp_percentile: float = DEFAULTS.flow.compression_clamp_percentile
                   ) -> np.ndarray:
    """Range-compressed 8-bit copies of grey highlight maps, for matching (paper section 5.1).

    The paper clamps the HDR highlights to make matching easier. All maps in ``h`` share one
    scale, so that a pair keeps its relative brightness.

    Parameters
    ----------
    h : (..., H, W) array
        Non-negative grey maps (e.g. ``np.stack([a, b])`` for a pair) sharing one scale.
    mode : str
        ``"log"`` (default): ``log1p(h / s)`` with ``s`` the ``log_percentile`` percentile of
        the positive values, scaled so the maximum is 255. ``"clamp"``: ``min(h, q)`` with ``q``
        the ``clamp_percentile`` percentile of the positive values, scaled so ``q`` is 255.
    log_percentile : float
        Percentile of the positive values used as the knee of the log (default 50).
    clamp_percentile : float
        Percentile of the positive values used as the clamp level (default 95).

    Returns
    -------
    (..., H, W) uint8
        All zeros when ``h`` has no positive value.
    """
    h = np.maximum(np.nan_to_num(np.asarray(h, dtype=np.float32)), 0.0)
    positive = h[h > 0]
    if positive.size == 0:
        return np.zeros(h.shape, dtype=np.uint8)
    if mode == "log":
        v = np.log1p(h / max(float(np.percentile(positive, log_percentile)), 1e-12))
        top = float(v.max())
    elif mode == "clamp":
        top = max(float(np.percentile(positive, clamp_percentile)), 1e-12)
        v = np.minimum(h, top)
    else:
        raise ValueError(f"unknown compression mode {mode!r}: use 'log' or 'clamp'")
    return np.clip(np.rint(v * (255.0 / top)), 0, 255).astype(np.uint8)


def matching_image(h: np.ndarray, channel: str = DEFAULTS.flow.channel) -> np.ndarray:
    """The grey image of a highlight map used for matching.

    Parameters
    ----------
    h : (H, W) or (H, W, C) array
    channel : str
        ``"max"`` (default): the largest channel; ``"luminance"``: Rec. 709 luminance.

    Returns
    -------
    (H, W) float32
    """
    h = np.asarray(h, dtype=np.float32)
    if h.ndim == 2:
        return h
    if channel == "max":     # channel by channel: numpy reduces a short last axis ~10x slower
        grey = h[..., 0].copy()
        for c in range(1, h.shape[-1]):
            np.maximum(grey, h[..., c], out=grey)
        return grey
    if channel == "luminance":
        return luminance(h)
    raise ValueError(f"unknown matching channel {channel!r}: use 'max' or 'luminance'")


def _presmooth(images: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of 8-bit grey images with a shared rescale to [0, 255]."""
    if sigma <= 0:
        return images
    blurred = np.stack([cv2.GaussianBlur(im.astype(np.float32), (0, 0), sigma) for im in images])
    top = float(blurred.max())
    if top <= 0:
        return images
    return np.clip(np.rint(blurred * (255.0 / top)), 0, 255).astype(np.uint8)


def _dis(params: FlowParameters) -> cv2.DISOpticalFlow:
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setPatchSize(int(params.patch_size))
    dis.setPatchStride(int(params.patch_stride))
    dis.setFinestScale(int(params.finest_scale))
    dis.setGradientDescentIterations(int(params.gradient_descent_iterations))
    dis.setVariationalRefinementIterations(int(params.dis_refinement_iterations))
    dis.setVariationalRefinementAlpha(float(params.alpha))
    dis.setVariationalRefinementDelta(float(params.delta))
    dis.setVariationalRefinementGamma(float(params.gamma))
    dis.setVariationalRefinementEpsilon(float(params.epsilon))
    return dis


def _refinement(params: FlowParameters) -> cv2.VariationalRefinement:
    ref = cv2.VariationalRefinement_create()
    ref.setAlpha(float(params.alpha))
    ref.setDelta(float(params.delta))
    ref.setGamma(float(params.gamma))
    ref.setEpsilon(float(params.epsilon))
    ref.setFixedPointIterations(int(params.iterations))
    ref.setSorIterations(int(params.sor_iterations))
    return ref


def estimate_flow(a: np.ndarray, b: np.ndarray, params: FlowParameters | None = None) -> np.ndarray:
    """Dense optical flow from ``a`` to ``b``: DIS, then Brox-energy variational refinement.

    Parameters
    ----------
    a, b : (H, W) uint8
        Grey images of equal size (e.g. from :func:`compress_range`).
    params : FlowParameters, optional
        Defaults to ``FlowParameters()``.

    Returns
    -------
    (H, W, 2) float32
        ``F`` with ``a(x) ~ b(x + F(x))``; ``F[..., 0]`` along columns, ``F[..., 1]`` rows.
    """
    params = params or FlowParameters()
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"need two grey images of one size, got {a.shape} and {b.shape}")
    a_smooth, b_smooth = _presmooth(np.stack([a, b]), params.presmooth)
    flow = _dis(params).calc(a_smooth, b_smooth, None)
    if params.iterations > 0:
        flow = _refinement(params).calc(a, b, flow)
    return np.ascontiguousarray(flow, dtype=np.float32)


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.indices(shape, dtype=np.float32)
    return cols, rows


def warp(image: np.ndarray, flow: np.ndarray, t: float = 1.0) -> np.ndarray:
    """Backward warp: sample ``image`` at ``x + t * flow(x)`` (bilinear, zero outside).

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    flow : (H, W, 2) array
        Displacements ``(dx, dy)`` defined on the output grid.
    t : float
        Scale of the displacement (default 1).

    Returns
    -------
    float32 array of the shape of ``image``
    """
    image = np.asarray(image, dtype=np.float32)
    flow = np.asarray(flow, dtype=np.float32)
    cols, rows = _grid(flow.shape[:2])
    map_x = cols + np.float32(t) * flow[..., 0]
    map_y = rows + np.float32(t) * flow[..., 1]
    channels = image.shape[2] if image.ndim == 3 else 0
    if channels > 4:  # cv2.remap takes at most 4 channels
        return np.stack([warp(image[..., c], flow, t) for c in range(channels)], axis=-1)
    out = cv2.remap(np.ascontiguousarray(image), map_x, map_y, interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(image.shape)


def destination_flow(flow: np.ndarray, t: float = 0.5,
                     iterations: int = DEFAULTS.flow.inversion_iterations) -> np.ndarray:
    """Backward displacement, on the intermediate grid, of a forward flow moved by ``t``.

    A source point ``x`` moves to ``y = x + t F(x)``. Returns ``D`` with ``x = y + D(y)``,
    the fixed point of ``D(y) = -t F(y + D(y))``, starting from ``D_0(y) = -t F(y)``
    (see the module docstring).

    Parameters
    ----------
    flow : (H, W, 2) array
        Forward flow ``F`` on the source grid.
    t : float
        Fraction of the motion (default 0.5, half way).
    iterations : int
        Fixed-point iterations (default 3; 0 returns ``D_0``).

    Returns
    -------
    (H, W, 2) float32
        For use as ``warp(source, D, 1.0)``.
    """
    flow = np.asarray(flow, dtype=np.float32)
    d = -np.float32(t) * flow
    cols, rows = _grid(flow.shape[:2])
    for _ in range(int(iterations)):
        sampled = cv2.remap(flow, cols + d[..., 0], rows + d[..., 1],
                            interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        d = -np.float32(t) * sampled
    return d


def support_box(mask: np.ndarray, margin: int = DEFAULTS.flow.margin,
                min_size: int = DEFAULTS.flow.min_box) -> tuple[slice, slice] | None:
    """Bounding box of the true pixels of ``mask`` grown by ``margin``, at least ``min_size``
    on a side (as far as the image allows); ``None`` when ``mask`` has no true pixel.

    Returns
    -------
    (row slice, column slice) or None
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return _grown_box((rows[0], rows[-1]), (cols[0], cols[-1]), mask.shape[:2], margin,
                      min_size)


def _grown_box(rows: tuple[int, int], cols: tuple[int, int], shape: tuple[int, int],
               margin: int, min_size: int) -> tuple[slice, slice]:
    """The box of :func:`support_box` around the pixels ``rows[0]..rows[1]`` x
    ``cols[0]..cols[1]`` (inclusive) of an image of ``shape``."""

    def grow(lo: int, hi: int, size: int) -> slice:
        lo, hi = lo - margin, hi + 1 + margin
        short = max(min_size - (hi - lo), 0)
        lo, hi = lo - short // 2, hi + short - short // 2
        if lo < 0:
            lo, hi = 0, hi - lo
        if hi > size:
            lo, hi = lo - (hi - size), size
        return slice(max(lo, 0), min(hi, size))

    return grow(int(rows[0]), int(rows[1]), shape[0]), grow(int(cols[0]), int(cols[1]), shape[1])


def highlight_clusters(on: np.ndarray, margin: int = DEFAULTS.flow.margin,
                       min_size: int = DEFAULTS.flow.min_box):
    """The clusters of highlight pixels ``on`` (H, W) bool for ``flow.boxes = "highlight"``:
    pixels within ``2 margin`` of each other (8-connected after a square dilation by
    ``margin``) form one. Yields ``(box, member)`` per cluster, in raster order of their
    first pixel: the :func:`support_box` of its pixels and the (box-shaped) mask of the
    cluster's dilated pixels in it, which leaves out any other cluster the box overlaps."""
    from scipy import ndimage

    size = 2 * int(margin) + 1
    grown = cv2.dilate(on.astype(np.uint8), np.ones((size, size), np.uint8)) if margin else \
        on.astype(np.uint8)
    labels, _ = ndimage.label(grown, structure=np.ones((3, 3), bool))
    for label, region in enumerate(ndimage.find_objects(labels), start=1):
        inside = (labels[region] == label) & on[region]
        rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
        top, left = region[0].start, region[1].start
        box = _grown_box((top + rows[0], top + rows[-1]), (left + cols[0], left + cols[-1]),
                         on.shape, margin, min_size)
        yield box, labels[box] == label


def interpolate_highlights(h_i: np.ndarray, h_j: np.ndarray, params: FlowParameters | None = None,
                           t: float = 0.5) -> np.ndarray:
    """Highlight map of the direction at fraction ``t`` along the edge ``(i, j)`` (paper 5.1).

    Flow both ways between range-compressed grey copies, backward warp of the full-range maps
    to the intermediate position (:func:`destination_flow`), linear blend
    ``(1 - t) * warped H_i + t * warped H_j``. Work is restricted to the bounding box of the
    nonzero pixels of both maps plus ``params.margin`` (``params.boxes = "union"``) or to one
    such box per cluster of highlights (``"highlight"``; module docstring, "Boxes").

    Parameters
    ----------
    h_i, h_j : (H, W) or (H, W, C) arrays
        Non-negative (HDR) highlight maps of the two ends, zero where there is no highlight.
    params : FlowParameters, optional
        Defaults to ``FlowParameters()``.
    t : float
        Position along the edge, 0 at ``i``, 1 at ``j`` (default 0.5, the midpoint).

    Returns
    -------
    float32 array of the shape of ``h_i``
        Zeros when both maps are zero; the in-place cross-fade ``(1 - t) H_i + t H_j`` when
        exactly one is zero (with ``"highlight"`` boxes: where a cluster is in one map only;
        see the module docstring).
    """
    params = params or FlowParameters()
    h_i = np.asarray(h_i, dtype=np.float32)
    h_j = np.asarray(h_j, dtype=np.float32)
    if h_i.shape != h_j.shape:
        raise ValueError(f"highlight maps differ in shape: {h_i.shape} vs {h_j.shape}")
    g_i = matching_image(h_i, params.channel)
    g_j = matching_image(h_j, params.channel)
    on_i, on_j = g_i > 0, g_j > 0
    out = np.zeros(h_i.shape, dtype=np.float32)
    if params.boxes == "highlight":
        for box, member in highlight_clusters(on_i | on_j, params.margin, params.min_box):
            spread = member if h_i.ndim == 2 else member[..., None]
            out[box] += _flowed_blend(np.where(spread, h_i[box], 0), np.where(spread, h_j[box], 0),
                                      g_i[box] * member, g_j[box] * member, params, t)
        return out
    box = support_box(on_i | on_j, params.margin, params.min_box)
    if box is None:
        return out
    out[box] = _flowed_blend(h_i[box], h_j[box], g_i[box], g_j[box], params, t)
    return out


def _flowed_blend(h_i: np.ndarray, h_j: np.ndarray, g_i: np.ndarray, g_j: np.ndarray,
                  params: FlowParameters, t: float) -> np.ndarray:
    """``(1 - t) H_i + t H_j`` warped to ``t`` by the flows between the range-compressed grey
    copies ``g_i``, ``g_j`` (one box of :func:`interpolate_highlights`); cross-faded in place
    when either has no highlight pixel."""
    if not (g_i > 0).any() or not (g_j > 0).any():
        return ((1.0 - t) * h_i + t * h_j).astype(np.float32)
    c_i, c_j = compress_range(np.stack([g_i, g_j]), params.compression,
                              params.compression_log_percentile,
                              params.compression_clamp_percentile)
    d_ij = destination_flow(estimate_flow(c_i, c_j, params), t, params.inversion_iterations)
    d_ji = destination_flow(estimate_flow(c_j, c_i, params), 1.0 - t, params.inversion_iterations)
    return (1.0 - t) * warp(h_i, d_ij) + t * warp(h_j, d_ji)
