"""Upsampling of the shadow and highlight maps over the light mesh (paper section 5).

The driver of section 5: ``levels`` rounds of "insert the midpoint of every edge of the light
mesh, compute its shadow map ``S`` by level-set blending (:mod:`relume.levelset`) and its
highlight layer ``H`` by optical flow (:mod:`relume.flow`) from the two ends of the edge, then
re-triangulate". Later rounds use synthesised maps exactly like measured ones (METHOD.md).

The result, :class:`UpsampledMaps`, holds for every direction of the upsampled set its shadow
map (bit-packed, 1 bit a pixel) and its highlight layer (sparse: highlight layers are mostly
black), and the triangle of MEASURED directions that contains it with its barycentric weights
(what the synthesis of section 6 interpolates from).

Edges are independent within a level, so they are tasks of an executor
(:mod:`relume.executor`) that receive the maps of the level as their inputs; each edge's result
depends only on its two ends, so the result does not depend on the backend or the number of
workers. Edges whose shadow blending lost a shadow (paper section 7.1: too little overlap
between the two shadows) are reported in ``UpsampledMaps.reports``, never hidden.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from relume.executor import Executor, SerialExecutor, counted
from relume.config import DEFAULTS
from relume.segmentation import pack_shadow_maps, unpack_shadow_maps
from relume.sphere import barycentric_weights, edges, normalize, triangulate


# ---------------------------------------------------------------------------------------------
# Compact storage
# ---------------------------------------------------------------------------------------------

@dataclass
class SparseLayers:
    """A stack of mostly-black images stored as (flat pixel index, value) pairs per image.

    Parameters
    ----------
    shape : (H, W, C) of every image.
    """

    shape: tuple[int, int, int]
    indices: list[np.ndarray] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def append(self, image: np.ndarray) -> None:
        """Add one image (H, W, C); only its pixels with any non-zero channel are kept."""
        flat = np.asarray(image, dtype=np.float32).reshape(-1, self.shape[2])
        nonzero = np.flatnonzero(np.any(flat != 0, axis=1)).astype(np.int32)
        self.indices.append(nonzero)
        self.values.append(flat[nonzero].copy())

    def extend(self, images: Iterable[np.ndarray]) -> None:
        """Add several images."""
        for image in images:
            self.append(image)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> np.ndarray:
        """Image ``i`` as a dense (H, W, C) float32 array."""
        out = np.zeros((self.shape[0] * self.shape[1], self.shape[2]), dtype=np.float32)
        out[self.indices[i]] = self.values[i]
        return out.reshape(self.shape)

    @property
    def nbytes(self) -> int:
        """Memory held by the stored pixels."""
        return sum(a.nbytes + b.nbytes for a, b in zip(self.indices, self.values))


@dataclass
class EdgeReport:
    """An edge whose maps could not be interpolated faithfully (paper section 7.1)."""

    level: int
    ends: tuple[int, int]
    direction: int
    message: str


@dataclass
class UpsampledMaps:
    """Shadow maps and highlight layers for every direction of the upsampled light set.

    Attributes
    ----------
    directions : (m, 3) unit vectors: the n measured ones first, then the synthesised ones.
    level : (m,) int, 0 for measured directions, else the subdivision round that made it.
    parents : (m, 2) int, the ends of the edge a synthesised direction is the midpoint of
        (-1 for measured ones).
    lit_packed : (m, ceil(H*W/8)) uint8, bit-packed shadow maps (1 = lit).
    highlight : SparseLayers of the m highlight layers.
    image_shape : (H, W, C).
    triangle : (m, 3) int, the measured directions of the triangle containing each direction.
    weights : (m, 3) float, its barycentric weights (corners below 1e-6 have weight 0).
    reports : the edges whose shadows vanished or shrank in the blend.
    flow_trust : (H, W) float32 weight of the flow against the cross-fade of the highlight
        layers (:func:`highlight_flow_trust`), or None when the flow was used everywhere.
    shadow_trust : (H, W) float32 weight of the sharp shadow maps against the blurred ones in
        synthesis (:func:`relume.synthesis.sharp_shadow_trust`), or None for the blur
        everywhere.
    """

    directions: np.ndarray
    level: np.ndarray
    parents: np.ndarray
    lit_packed: np.ndarray
    highlight: SparseLayers
    image_shape: tuple[int, int, int]
    triangle: np.ndarray
    weights: np.ndarray
    reports: list[EdgeReport]
    flow_trust: np.ndarray | None = None
    shadow_trust: np.ndarray | None = None

    @property
    def n_measured(self) -> int:
        """Number of measured directions (they come first)."""
        return int(np.count_nonzero(self.level == 0))

    def lit(self, i: int) -> np.ndarray:
        """Shadow map ``i`` as an (H, W) bool array (True = lit)."""
        h, w = self.image_shape[:2]
        return unpack_shadow_maps(self.lit_packed[i:i + 1], (1, h, w))[0]

    def lit_all(self, indices=None) -> np.ndarray:
        """Shadow maps of ``indices`` (default all) as (k, H, W) bool."""
        h, w = self.image_shape[:2]
        packed = self.lit_packed if indices is None else self.lit_packed[np.asarray(indices)]
        return unpack_shadow_maps(packed, (len(packed), h, w))


# ---------------------------------------------------------------------------------------------
# One edge
# ---------------------------------------------------------------------------------------------

def midpoint_maps(lit_a: np.ndarray, lit_b: np.ndarray, highlight_a: np.ndarray,
                  highlight_b: np.ndarray, flow_params=None, levelset_params: dict | None = None,
                  flow_trust: np.ndarray | None = None):
    """Shadow map and highlight layer at the midpoint of one edge (paper 5.1 and 5.2).

    ``flow_trust`` (H, W) in [0, 1] (:func:`highlight_flow_trust`) mixes the flow's highlight
    layer with the cross-fade ``(H_a + H_b) / 2`` per pixel; None uses the flow everywhere.

    Returns ``(lit_k (H, W) bool, highlight_k (H, W, C) float32, info)`` where ``info`` is the
    level-set :class:`~relume.levelset.BlendInfo`.
    """
    from relume.flow import interpolate_highlights
    from relume.levelset import blend_shadow_maps

    lit_k, info = blend_shadow_maps(lit_a, lit_b, return_info=True, **(levelset_params or {}))
    highlight_k = interpolate_highlights(highlight_a, highlight_b, flow_params)
    if flow_trust is not None:
        highlight_k = mix_with_cross_fade(highlight_k, highlight_a, highlight_b, 0.5, flow_trust)
    return lit_k, highlight_k.astype(np.float32), info


def mix_with_cross_fade(flowed: np.ndarray, highlight_a: np.ndarray, highlight_b: np.ndarray,
                        t: float, trust: np.ndarray) -> np.ndarray:
    """``trust * flowed + (1 - trust) * ((1 - t) H_a + t H_b)``, (H, W, C) float32."""
    w = np.asarray(trust, dtype=np.float32)[..., None]
    fade = (1.0 - t) * np.asarray(highlight_a, np.float32) + t * np.asarray(highlight_b, np.float32)
    return (w * flowed + (1.0 - w) * fade).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Where the flow can be trusted: measured on the capture itself
# ---------------------------------------------------------------------------------------------

def validation_triples(directions: np.ndarray, full_sphere: bool = False,
                       min_opposition: float = DEFAULTS.flow.trust_min_opposition,
                       t_range: tuple[float, float] = DEFAULTS.flow.trust_t_range
                       ) -> list[tuple[int, int, int, float]]:
    """Measured directions that lie between two of their neighbours, as ``(i, m, j, t)``.

    For every measured ``m``, the pair of its neighbours ``(i, j)`` whose great-circle
    directions leave ``m`` most nearly opposite (cosine of the angle between the tangents below
    ``-min_opposition``), with ``m`` at fraction ``t = angle(i, m) / (angle(i, m) +
    angle(m, j))`` inside ``t_range``: ``m`` then plays the midpoint of an edge ``(i, j)``
    twice as long as the capture's own edges.
    """
    from relume.sphere import angle_between, neighbours

    d = normalize(np.asarray(directions, dtype=np.float64))
    adjacency = neighbours(triangulate(d, full_sphere=full_sphere))
    triples = []
    for m, nbrs in enumerate(adjacency):
        if len(nbrs) < 2:
            continue
        tangent = d[nbrs] - (d[nbrs] @ d[m])[:, None] * d[m]
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        cosine = tangent @ tangent.T
        a, b = np.unravel_index(np.argmin(cosine), cosine.shape)
        if cosine[a, b] > -min_opposition:
            continue
        i, j = int(nbrs[a]), int(nbrs[b])
        t = float(angle_between(d[i], d[m]) / (angle_between(d[i], d[m]) + angle_between(d[m], d[j])))
        if t_range[0] <= t <= t_range[1]:
            triples.append((i, m, j, t))
    return triples


def validation_error_sums(task, triples, shape: tuple[int, int], sigma: float,
                          executor: Executor | None, inputs: dict) -> tuple[np.ndarray, np.ndarray]:
    """Run ``task(triple, inputs)`` (-> two (H, W) per-pixel error maps of two ways to predict
    the validation direction) over ``triples`` on ``executor`` (serial when None); returns
    both error maps summed over the triples in their order and blurred with a Gaussian of
    ``sigma`` px (float64)."""
    import cv2

    sums = [np.zeros(shape, np.float64), np.zeros(shape, np.float64)]
    for errors in (executor or SerialExecutor()).map(task, triples, inputs, chunksize=4):
        for total, error in zip(sums, errors):
            total += error
    return tuple(cv2.GaussianBlur(total, (0, 0), sigma) for total in sums)


def _validation_errors(triple, inputs: dict):
    """Per-pixel sRGB errors of the flow and of the cross-fade at one validation direction."""
    from relume.color import linear_to_srgb as encode, luminance
    from relume.flow import interpolate_highlights

    i, m, j, t = triple
    diffuse, highlight, params = inputs["diffuse"], inputs["highlight"], inputs["params"]
    h_i, h_j = np.asarray(highlight[i], np.float32), np.asarray(highlight[j], np.float32)
    d_m = np.asarray(diffuse[m], np.float32)
    truth = encode(luminance(d_m + np.asarray(highlight[m], np.float32)))
    flowed = interpolate_highlights(h_i, h_j, params, t=t)
    fade = (1.0 - t) * h_i + t * h_j
    return (np.abs(encode(luminance(d_m + flowed)) - truth),
            np.abs(encode(luminance(d_m + fade)) - truth))


def highlight_flow_trust(directions: np.ndarray, diffuse: np.ndarray, highlight: np.ndarray,
                         full_sphere: bool = False, flow_params=None,
                         sigma: float = DEFAULTS.flow.trust_sigma,
                         sharpness: float = DEFAULTS.flow.trust_sharpness,
                         margin: float = DEFAULTS.flow.trust_margin,
                         evidence: float = DEFAULTS.flow.trust_evidence,
                         min_opposition: float = DEFAULTS.flow.trust_min_opposition,
                         t_range: tuple[float, float] = DEFAULTS.flow.trust_t_range,
                         executor: Executor | None = None) -> np.ndarray:
    """Where the optical flow interpolates this capture's highlights better than a cross-fade.

    Our addition to paper 5.1, which assumes the flow always finds the highlight's motion. At
    sparse domes it often does not (mirror-like metal whose highlights move by more than their
    size between lights 20 deg apart; measured on SynthRTI Multi/Object2/material7: the flowed
    highlights cost 2.5 dB against the cross-fade). The capture can tell: every measured
    direction ``m`` that lies between two of its neighbours (:func:`validation_triples`) is
    predicted from them, ``D_m + H`` with ``H`` once from the flow and once from the
    cross-fade, and both are compared with the photograph ``R_m`` (luminance, sRGB-encoded,
    like the 8-bit metrics). The per-pixel errors summed over all such ``m`` and blurred with a
    Gaussian of ``sigma`` px give ``E_flow`` and ``E_fade``; the trust is

        ``T = (E_fade^p + e^p) / (E_fade^p + (b E_flow)^p + e^p)``,  ``p = sharpness``,
        ``b = margin``,

    1 where the flow is much better, 1/2 where the flow's error is ``1 / b`` of the
    cross-fade's, 0 where the flow is worse, and 1 (the paper's method) where there is no
    evidence at all (both errors far below ``e = evidence * count``, with ``count`` the number
    of validation directions; without highlights ``H`` is zero either way). The validation
    edges are twice as long as the capture's own, so the test is strict: where the flow is
    only right over short distances the cross-fade takes over. The margin is there because a
    wrong flow costs more than a right one gains (a misplaced highlight is counted twice, where
    it is and where it should be). Measured with ``benchmarks/flow_trust.py`` (``D``
    interpolated, only ``H`` differs; 8-bit PSNR in the highlight region):

    ===========================  =====  ==========  ===================  ===================
    set                          flow   cross-fade  b = 1.5              b = 2 (default)
    ===========================  =====  ==========  ===================  ===================
    SynthRTI M/O2/material3      17.90  21.77       21.23                21.66
    analytic scene (230 lights)  20.93  19.41       20.15                19.85
    analytic path                16.96  18.61       17.08                17.30
    ===========================  =====  ==========  ===================  ===================

    (evidence 1e-4; with evidence 0.02 the small highlights of material3 fell below the
    floor after the blur and kept the flow: 18.93.) On SynthRTI material7 ``b = 1`` lost
    0.6 dB overall against the cross-fade, ``b = 1.5`` 0.1 dB.

    Parameters
    ----------
    directions : (n, 3) measured light directions.
    diffuse, highlight : (n, H, W, C) ``D`` and ``H`` of the segmentation.
    full_sphere : light-stage triangulation.
    flow_params : :class:`relume.flow.FlowParameters` (defaults when None).
    sigma : Gaussian blur (px) of the summed errors (default 8).
    sharpness : exponent ``p`` (default 4).
    margin : factor ``b`` on the flow's error (default 2).
    evidence : per-validation error (sRGB units) below which the flow is kept (default 1e-4).
    min_opposition, t_range : which measured directions validate (:func:`validation_triples`).
    executor : runs the validation flows (:mod:`relume.executor`; serial when None).

    Returns (H, W) float32 in [0, 1].
    """
    triples = validation_triples(directions, full_sphere, min_opposition, t_range)
    shape = np.asarray(diffuse[0]).shape[:2]
    if not triples:
        return np.ones(shape, np.float32)
    e_flow, e_fade = validation_error_sums(
        _validation_errors, triples, shape, sigma, executor,
        dict(diffuse=diffuse, highlight=highlight, params=flow_params))
    floor = (evidence * len(triples)) ** sharpness
    fade_p = e_fade ** sharpness
    flow_p = (margin * e_flow) ** sharpness
    return ((fade_p + floor) / (fade_p + flow_p + floor)).astype(np.float32)



def _edge_task(edge: tuple[int, int], inputs: dict):
    """One edge of the current level (a task of the executor; ``inputs``: the level's maps
    and the parameters)."""
    a, b = edge
    maps = inputs["maps"]
    lit_k, highlight_k, info = midpoint_maps(maps.lit(a), maps.lit(b), maps.highlight[a],
                                             maps.highlight[b], inputs["flow"], inputs["levelset"],
                                             maps.flow_trust)
    packed, _ = pack_shadow_maps(lit_k[None])
    flat = highlight_k.reshape(-1, highlight_k.shape[-1])
    nonzero = np.flatnonzero(np.any(flat != 0, axis=1)).astype(np.int32)
    warning = info.warning if info.vanished else None
    return packed[0], nonzero, flat[nonzero].copy(), warning


# ---------------------------------------------------------------------------------------------
# The subdivision driver
# ---------------------------------------------------------------------------------------------

def upsample_maps(directions: np.ndarray, lit: np.ndarray, highlight: np.ndarray,
                  levels: int = DEFAULTS.levels,
                  full_sphere: bool = False, flow_params=None, levelset_params: dict | None = None,
                  executor: Executor | None = None, progress: bool = False, only_edges=None,
                  flow_trust: np.ndarray | None = None) -> UpsampledMaps:
    """Subdivide the light mesh ``levels`` times, synthesising the maps of every midpoint.

    Paper section 5 with METHOD.md: each level inserts the normalised midpoint of every edge of
    the current triangulation (measured and earlier synthesised directions alike), computes its
    shadow map by level-set blending and its highlight layer by optical flow between the two ends,
    and re-triangulates. Two levels take ~230 directions to ~3500.

    Parameters
    ----------
    directions : (n, 3) measured light directions.
    lit : (n, H, W) bool shadow maps ``S`` (True = lit).
    highlight : (n, H, W, C) highlight layers ``H``.
    levels : subdivision rounds (the paper's 2).
    full_sphere : triangulate as a light stage (no virtual pole).
    flow_params : :class:`relume.flow.FlowParameters` (defaults when None).
    levelset_params : keyword arguments of :func:`relume.levelset.blend_shadow_maps`.
    executor : runs the edges of a level (:mod:`relume.executor`; serial when None).
    progress : show a progress bar per level.
    only_edges : optional function ``(level, edges (e, 2), directions) -> bool mask`` choosing
        which edges to subdivide (for synthesising only what a rendering needs); default all.
    flow_trust : optional (H, W) weights of the flow against the cross-fade of the highlight
        layers (:func:`highlight_flow_trust`); None uses the flow everywhere (the paper).
    """
    n, h, w = lit.shape
    layers = SparseLayers(tuple(highlight.shape[1:]))
    layers.extend(highlight)
    packed, _ = pack_shadow_maps(lit)
    maps = UpsampledMaps(
        directions=normalize(np.asarray(directions, dtype=np.float64)), level=np.zeros(n, int),
        parents=-np.ones((n, 2), int), lit_packed=packed, highlight=layers,
        image_shape=tuple(highlight.shape[1:]), triangle=np.zeros((0, 3), int),
        weights=np.zeros((0, 3)), reports=[],
        flow_trust=None if flow_trust is None else np.asarray(flow_trust, np.float32))
    for level in range(1, levels + 1):
        _subdivide_once(maps, level, full_sphere, flow_params, levelset_params,
                        executor or SerialExecutor(), progress, only_edges)
    measured = triangulate(maps.directions[:n], full_sphere=full_sphere)
    maps.triangle, maps.weights = barycentric_weights(measured, maps.directions)
    return maps


def _subdivide_once(maps: UpsampledMaps, level: int, full_sphere: bool, flow_params,
                    levelset_params, executor: Executor, progress: bool, only_edges) -> None:
    from tqdm import tqdm

    tri = triangulate(maps.directions, full_sphere=full_sphere)
    pairs = edges(tri)
    if only_edges is not None:
        pairs = pairs[np.asarray(only_edges(level, pairs, maps.directions), dtype=bool)]
    start = len(maps.directions)
    midpoints = normalize(maps.directions[pairs[:, 0]] + maps.directions[pairs[:, 1]])
    inputs = dict(maps=maps, flow=flow_params, levelset=levelset_params)
    bar = tqdm(total=len(pairs), desc=f"level {level} edges", unit="edge", leave=False,
               disable=None if progress else True)
    new_packed = []
    try:
        for k, (packed, index, values, warning) in enumerate(
                counted(executor.map(_edge_task, [tuple(p) for p in pairs], inputs, 16), bar)):
            new_packed.append(packed)
            maps.highlight.indices.append(index)
            maps.highlight.values.append(values)
            if warning:
                maps.reports.append(EdgeReport(level, (int(pairs[k, 0]), int(pairs[k, 1])),
                                               start + k, warning))
    finally:
        bar.close()
    if new_packed:
        maps.lit_packed = np.concatenate([maps.lit_packed, np.stack(new_packed)])
    maps.directions = np.concatenate([maps.directions, midpoints])
    maps.level = np.concatenate([maps.level, np.full(len(pairs), level)])
    maps.parents = np.concatenate([maps.parents, pairs.astype(int)])


def edge_strip(lit_a: np.ndarray, lit_b: np.ndarray, highlight_a: np.ndarray,
               highlight_b: np.ndarray, levels: int = 3, flow_params=None,
               levelset_params: dict | None = None):
    """Maps along one edge by recursive midpoints: ``2**levels + 1`` samples from ``a`` to
    ``b`` (t = 0, 1/2**levels, ..., 1), each inner one the midpoint of its two neighbours at
    the level that made it, exactly as the subdivision makes them (``flow_params`` and
    ``levelset_params`` as in :func:`upsample_maps`).

    Returns ``(t (k,), lit (k, H, W) bool, highlight (k, H, W, C), warnings list)``.
    """
    count = 2 ** levels + 1
    lit = [None] * count
    high = [None] * count
    lit[0], lit[-1], high[0], high[-1] = lit_a, lit_b, highlight_a, highlight_b
    warnings = []
    step = count - 1
    while step > 1:
        for left in range(0, count - 1, step):
            mid, right = left + step // 2, left + step
            lit[mid], high[mid], info = midpoint_maps(lit[left], lit[right], high[left], high[right],
                                                      flow_params, levelset_params)
            if info.vanished:
                warnings.append(f"t={mid / (count - 1):.3f}: {info.warning}")
        step //= 2
    return np.linspace(0, 1, count), np.stack(lit), np.stack(high), warnings


# ---------------------------------------------------------------------------------------------
# On disk (for resuming a run)
# ---------------------------------------------------------------------------------------------

def save_upsampled(maps: UpsampledMaps, path) -> None:
    """Write ``maps`` to one ``.npz`` file, atomically (highlight layers stay sparse)."""
    import json

    from relume.imageio import atomic_path

    offsets = np.cumsum([0] + [len(i) for i in maps.highlight.indices])
    reports = [{"level": r.level, "ends": list(r.ends), "direction": r.direction,
                "message": r.message} for r in maps.reports]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, directions=maps.directions, level=maps.level, parents=maps.parents,
                     lit_packed=maps.lit_packed, image_shape=np.asarray(maps.image_shape),
                     triangle=maps.triangle, weights=maps.weights, offsets=offsets,
                     highlight_indices=_concat(maps.highlight.indices, np.int32, (0,)),
                     highlight_values=_concat(maps.highlight.values, np.float32,
                                              (0, maps.image_shape[2])),
                     reports=np.asarray(json.dumps(reports)),
                     flow_trust=_optional_map(maps.flow_trust),
                     shadow_trust=_optional_map(maps.shadow_trust))


def _optional_map(image: np.ndarray | None) -> np.ndarray:
    return np.zeros((0, 0), np.float32) if image is None else image


def _read_optional_map(data, name: str) -> np.ndarray | None:
    image = data[name] if name in data.files else np.zeros((0, 0))
    return image if image.size else None


def _concat(parts: list[np.ndarray], dtype, empty_shape) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)


def load_upsampled(path) -> UpsampledMaps:
    """Read maps written by :func:`save_upsampled`."""
    import json

    with np.load(path) as data:
        shape = tuple(int(v) for v in data["image_shape"])
        offsets = data["offsets"]
        indices, values = data["highlight_indices"], data["highlight_values"]
        layers = SparseLayers(shape, [indices[a:b] for a, b in zip(offsets[:-1], offsets[1:])],
                              [values[a:b] for a, b in zip(offsets[:-1], offsets[1:])])
        reports = [EdgeReport(r["level"], tuple(r["ends"]), r["direction"], r["message"])
                   for r in json.loads(str(data["reports"]))]
        return UpsampledMaps(data["directions"], data["level"], data["parents"], data["lit_packed"],
                             layers, shape, data["triangle"], data["weights"], reports,
                             _read_optional_map(data, "flow_trust"),
                             _read_optional_map(data, "shadow_trust"))
