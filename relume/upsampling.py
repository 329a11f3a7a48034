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

from relume.config import DEFAULTS, Config
from relume.executor import Executor, SerialExecutor, counted
from relume.field import ReflectanceField, window_length
from relume.segmentation import pack_shadow_maps, unpack_shadow_maps
from relume.sphere import barycentric_weights, edges, normalize, triangulate


# ---------------------------------------------------------------------------------------------
# Compact storage
# ---------------------------------------------------------------------------------------------

def nonzero_pixels(flat: np.ndarray) -> np.ndarray:
    """Indices (int32) of the rows of ``flat`` (N, C) with any non-zero channel, compared
    channel by channel (numpy's reduction over a short last axis is several times slower)."""
    any_channel = flat[:, 0] != 0
    for c in range(1, flat.shape[1]):
        any_channel |= flat[:, c] != 0
    return np.flatnonzero(any_channel).astype(np.int32)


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
        nonzero = nonzero_pixels(flat)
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

    def window(self, rows: slice, cols: slice) -> "SparseLayers":
        """The layers of the pixels ``[rows, cols]`` (slices with explicit bounds, steps
        allowed), each layer's pixels in the same order."""
        _, w, c = self.shape
        window_rows, window_cols = window_length(rows), window_length(cols)
        row_step, col_step = rows.step or 1, cols.step or 1
        out = SparseLayers((window_rows, window_cols, c))
        if not self.indices:
            return out
        # all layers in one pass (most are small: a loop over them is numpy's call overhead)
        index = np.concatenate(self.indices)
        row, col = np.divmod(index, w)
        inside = (row >= rows.start) & (row < rows.stop) & (col >= cols.start) & \
            (col < cols.stop)
        if row_step > 1:
            inside &= (row - rows.start) % row_step == 0
        if col_step > 1:
            inside &= (col - cols.start) % col_step == 0
        kept = ((row[inside] - rows.start) // row_step * window_cols
                + (col[inside] - cols.start) // col_step).astype(np.int32)
        values = np.concatenate(self.values).reshape(-1, c)[inside]
        kept_before = np.concatenate([[0], np.cumsum(inside)])   # per pixel of ``index``
        bounds = kept_before[np.cumsum([0] + [len(i) for i in self.indices])]
        out.indices = [kept[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        out.values = [values[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        return out


@dataclass
class EdgeReport:
    """An edge whose maps could not be interpolated faithfully (paper section 7.1)."""

    level: int
    ends: tuple[int, int]
    direction: int
    message: str

    def as_json(self) -> dict:
        """The report as plain JSON values (``field.json``, model manifests, tile results)."""
        return {"level": int(self.level), "ends": [int(e) for e in self.ends],
                "direction": int(self.direction), "message": self.message}

    @classmethod
    def from_json(cls, value: dict) -> "EdgeReport":
        """The report :meth:`as_json` wrote."""
        return cls(int(value["level"]), tuple(int(e) for e in value["ends"]),
                   int(value["direction"]), value["message"])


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
        layers (:func:`relume.validation.highlight_flow_trust`), or None when the flow was used
        everywhere.
    shadow_trust : (H, W) float32 weight of the sharp shadow maps against the blurred ones in
        synthesis (:func:`relume.validation.sharp_shadow_trust`), or None for the blur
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

    def _packed_window(self, rows: slice, cols: slice) -> np.ndarray:
        """:attr:`lit_packed` of the pixels ``[rows, cols]``: its bytes sliced when every row
        and the window's columns start and end on a byte (a tile's core in its crop: 64-px
        halos), else the maps unpacked, cut and packed again, 32 at a time."""
        h, w = self.image_shape[:2]
        if w % 8 == 0 and cols.start % 8 == 0 and cols.stop % 8 == 0 and \
                (cols.step or 1) == 1:
            rows_of_bytes = self.lit_packed.reshape(len(self.lit_packed), h, w // 8)
            return np.ascontiguousarray(
                rows_of_bytes[:, rows, cols.start // 8:cols.stop // 8]).reshape(
                len(self.lit_packed), -1)
        count, step = len(self.lit_packed), 32
        return np.concatenate(
            [pack_shadow_maps(self.lit_all(np.arange(first, min(first + step, count)))
                              [:, rows, cols])[0] for first in range(0, count, step)])

    def window(self, rows: slice, cols: slice) -> "UpsampledMaps":
        """The maps of the pixels ``[rows, cols]`` alone (slices with explicit bounds, steps
        allowed): the same directions, triangles and reports, every per-pixel map cut to the
        window."""
        size = (window_length(rows), window_length(cols))
        packed = self._packed_window(rows, cols)
        cut = [None if trust is None else np.ascontiguousarray(trust[rows, cols])
               for trust in (self.flow_trust, self.shadow_trust)]
        return UpsampledMaps(self.directions, self.level, self.parents, packed,
                             self.highlight.window(rows, cols), size + self.image_shape[2:],
                             self.triangle, self.weights, list(self.reports), *cut)


# ---------------------------------------------------------------------------------------------
# One edge
# ---------------------------------------------------------------------------------------------

def midpoint_maps(lit_a: np.ndarray, lit_b: np.ndarray, highlight_a: np.ndarray,
                  highlight_b: np.ndarray, flow_params=None, levelset_params: dict | None = None,
                  flow_trust: np.ndarray | None = None):
    """Shadow map and highlight layer at the midpoint of one edge (paper 5.1 and 5.2).

    ``flow_trust`` (H, W) in [0, 1] (:func:`relume.validation.highlight_flow_trust`) mixes the
    flow's highlight layer with the cross-fade ``(H_a + H_b) / 2`` per pixel; None uses the
    flow everywhere.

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


@dataclass
class ShadowWindow:
    """The shadow maps of every direction over a window larger than the maps' image, which
    lies in it at row ``top``, column ``left`` (a spatial tile's crop and the ring of its
    neighbours' pixels around it): level-set blends are made over the window and cropped, so
    that a front that travels further than the crop's halo is blended as in the whole image
    (paper section 5.2 on a spatial tile; :mod:`relume.tiling`, ``tiling.shadow_halo``)."""

    lit_packed: np.ndarray      # (k, H_w, ceil(W_w / 8)) uint8
    shape: tuple[int, int]      # (H_w, W_w)
    top: int
    left: int

    @classmethod
    def of(cls, lit: np.ndarray, top: int, left: int) -> "ShadowWindow":
        """The window of the measured maps ``lit`` (n, H_w, W_w) bool."""
        packed, _ = pack_shadow_maps(np.asarray(lit, bool))
        return cls(packed, tuple(lit.shape[1:]), int(top), int(left))

    def lit(self, i: int) -> np.ndarray:
        """Shadow map ``i`` over the window, (H_w, W_w) bool."""
        return unpack_shadow_maps(self.lit_packed[i:i + 1], (1,) + self.shape)[0]

    def pair(self, a: int, b: int, shape: tuple[int, int], levelset_options: dict | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Maps ``a`` and ``b`` over the window to blend for the image of ``shape``: ``b``'s
        differences from ``a`` that cannot reach the image dropped, so that the blend evolves
        only those that can (:func:`relume.levelset.differences_reaching`)."""
        from relume.levelset import blend_margin, differences_reaching

        sigma = (levelset_options or {}).get("presmooth_sigma",
                                             DEFAULTS.level_sets.presmooth_sigma)
        region = (slice(self.top, self.top + shape[0]), slice(self.left, self.left + shape[1]))
        lit_a = self.lit(a)
        return lit_a, differences_reaching(lit_a, self.lit(b), region, blend_margin(sigma))

    def differ(self, a: int, b: int) -> bool:
        """Whether maps ``a`` and ``b`` differ anywhere in the window."""
        return bool((self.lit_packed[a] != self.lit_packed[b]).any())

    def crop(self, lit: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """The part of a window map ``lit`` that is the image of ``shape``."""
        return lit[self.top:self.top + shape[0], self.left:self.left + shape[1]]


def _edge_task(edge: tuple[int, int], inputs: dict):
    """One edge of the current level (a task of the executor; ``inputs``: the level's maps
    and the parameters; with ``inputs["window"]``, a :class:`ShadowWindow`, the shadow map is
    blended over the window and returned packed over the window too)."""
    a, b = edge
    maps, window = inputs["maps"], inputs["window"]
    if window is None:
        lit_a, lit_b = maps.lit(a), maps.lit(b)
    else:
        lit_a, lit_b = window.pair(a, b, maps.image_shape[:2], inputs["levelset"])
    lit_k, highlight_k, info = midpoint_maps(lit_a, lit_b, maps.highlight[a],
                                             maps.highlight[b], inputs["flow"], inputs["levelset"],
                                             maps.flow_trust)
    window_packed = None
    if window is not None:
        window_packed = pack_shadow_maps(lit_k[None])[0][0]
        lit_k = window.crop(lit_k, maps.image_shape[:2])
    packed, _ = pack_shadow_maps(lit_k[None])
    flat = highlight_k.reshape(-1, highlight_k.shape[-1])
    nonzero = nonzero_pixels(flat)
    warning = info.warning if info.vanished else None
    return packed[0], nonzero, flat[nonzero].copy(), warning, window_packed


# ---------------------------------------------------------------------------------------------
# The subdivision driver
# ---------------------------------------------------------------------------------------------

def upsample_maps(directions: np.ndarray, lit: np.ndarray, highlight: np.ndarray,
                  levels: int = DEFAULTS.levels,
                  full_sphere: bool = False, flow_params=None, levelset_params: dict | None = None,
                  executor: Executor | None = None, progress: bool = False, only_edges=None,
                  flow_trust: np.ndarray | None = None,
                  shadow_window: "ShadowWindow | None" = None) -> UpsampledMaps:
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
        layers (:func:`relume.validation.highlight_flow_trust`); None uses the flow everywhere
        (the paper).
    shadow_window : optional :class:`ShadowWindow` of the measured maps over a window that
        holds ``lit`` (a spatial tile's crop and a ring around it): every level's shadow maps
        are blended over the window and cropped (the window's maps of the new directions are
        added to it). None blends over ``lit``'s own image.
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
                        executor or SerialExecutor(), progress, only_edges, shadow_window)
    measured = triangulate(maps.directions[:n], full_sphere=full_sphere)
    maps.triangle, maps.weights = barycentric_weights(measured, maps.directions)
    return maps


def upsample_segmentation(field: ReflectanceField, seg, config: Config, *,
                          executor: Executor | None = None, progress: bool = False,
                          release_highlights: bool = False,
                          shadow_window: ShadowWindow | None = None) -> UpsampledMaps:
    """Paper section 5 on a segmented field, with the trust maps measured on the capture.

    The flow-trust map of the highlight layers (when ``config.flow.trust_check``;
    :func:`relume.validation.highlight_flow_trust`), ``config.levels`` rounds of map upsampling
    (:func:`upsample_maps`), then the trust in sharp shadow maps for synthesis (when
    ``config.synthesis.sharp_shadow_check``; :func:`relume.validation.sharp_shadow_trust`).

    Parameters
    ----------
    field : :class:`relume.field.ReflectanceField`, the measured capture.
    seg : :class:`relume.segmentation.Segmentation` of ``field`` (``D``, ``H``, ``S``).
    config : :class:`relume.config.Config`, its ``levels``, ``flow``, ``level_sets`` and
        ``synthesis`` sections.
    executor : :class:`relume.executor.Executor` running the tasks (serial when None).
    progress : bool, show a progress bar per level.
    release_highlights : bool, set ``seg.highlight`` to None once the maps hold the highlight
        layers sparse, before the shadow validation (a spatial tile's dense ``H`` is 0.3 GiB
        of a 640 x 640, 60-light crop).
    shadow_window : optional :class:`ShadowWindow` of ``seg.lit`` and a ring around it (a
        spatial tile's, :func:`relume.tiling.shadow_window`): the level-set blends of the maps
        are made over the window, and so are those of the sharp-shadow validation when
        ``config.tiling.validation_ring`` (it then counts the triples whose maps differ in
        the window; else it works on the crop alone).

    Returns
    -------
    :class:`UpsampledMaps` with ``flow_trust`` and ``shadow_trust`` set where checked.

    References
    ----------
    Paper section 5 (5.1 highlights, 5.2 shadows); the trust maps are our additions
    (docs/decisions.md, "flow trust" and "sharp shadow trust").
    """
    from relume.blurred_shadows import measured_blurred_shadows
    from relume.validation import highlight_flow_trust, sharp_shadow_trust

    flow, synthesis, level_sets = config.flow, config.synthesis, config.level_sets.options()
    trust = None
    if flow.trust_check:
        trust = highlight_flow_trust(
            field.directions, seg.diffuse, seg.highlight, full_sphere=field.full_sphere,
            flow_params=flow, sigma=flow.trust_sigma, sharpness=flow.trust_sharpness,
            margin=flow.trust_margin, evidence=flow.trust_evidence,
            min_opposition=flow.trust_min_opposition, t_range=flow.trust_t_range,
            executor=executor)
    maps = upsample_maps(field.directions, seg.lit, seg.highlight, levels=config.levels,
                         full_sphere=field.full_sphere, flow_params=flow,
                         levelset_params=level_sets, executor=executor, progress=progress,
                         flow_trust=trust, shadow_window=shadow_window)
    if release_highlights:
        seg.highlight = None
    if synthesis.sharp_shadow_check:
        sbar = measured_blurred_shadows(maps, neighbours=synthesis.shadow_blur_neighbours)
        maps.shadow_trust = sharp_shadow_trust(
            field.directions, seg.lit, seg.diffuse, sbar, full_sphere=field.full_sphere,
            **synthesis.sharp_trust_options(), levelset_options=level_sets, executor=executor,
            shadow_window=shadow_window if config.tiling.validation_ring else None)
    return maps


def _subdivide_once(maps: UpsampledMaps, level: int, full_sphere: bool, flow_params,
                    levelset_params, executor: Executor, progress: bool, only_edges,
                    window: ShadowWindow | None = None) -> None:
    from relume.progress import progress as progress_of

    pairs, midpoints = _next_level(maps.directions, full_sphere, level, only_edges)
    start = len(maps.directions)
    inputs = dict(maps=maps, flow=flow_params, levelset=levelset_params, window=window)
    bar = progress_of(total=len(pairs), desc=f"level {level} edges", unit="edge",
                      enabled=progress)
    new_packed, new_window = [], []
    try:
        for k, (packed, index, values, warning, window_packed) in enumerate(
                counted(executor.map(_edge_task, [tuple(p) for p in pairs], inputs, 16), bar)):
            new_packed.append(packed)
            new_window.append(window_packed)
            maps.highlight.indices.append(index)
            maps.highlight.values.append(values)
            if warning:
                maps.reports.append(EdgeReport(level, (int(pairs[k, 0]), int(pairs[k, 1])),
                                               start + k, warning))
    finally:
        bar.close()
    if new_packed:
        maps.lit_packed = np.concatenate([maps.lit_packed, np.stack(new_packed)])
        if window is not None:
            window.lit_packed = np.concatenate([window.lit_packed, np.stack(new_window)])
    maps.directions = np.concatenate([maps.directions, midpoints])
    maps.level = np.concatenate([maps.level, np.full(len(pairs), level)])
    maps.parents = np.concatenate([maps.parents, pairs.astype(int)])


def _next_level(directions: np.ndarray, full_sphere: bool, level: int, only_edges=None):
    """The edges of the triangulation of ``directions`` that subdivision round ``level``
    splits (all, or those ``only_edges`` chooses) and their normalised midpoints."""
    pairs = edges(triangulate(directions, full_sphere=full_sphere))
    if only_edges is not None:
        pairs = pairs[np.asarray(only_edges(level, pairs, directions), dtype=bool)]
    return pairs, normalize(directions[pairs[:, 0]] + directions[pairs[:, 1]])


def dense_lights(directions: np.ndarray, levels: int = DEFAULTS.levels,
                 full_sphere: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The directions :func:`upsample_maps` makes, without any maps (paper section 5): the
    measured ones, then the midpoints of every round in the order the rounds make them.

    Returns ``(directions (m, 3), level (m,), parents (m, 2))`` as in :class:`UpsampledMaps`.
    """
    out = normalize(np.asarray(directions, dtype=np.float64))
    level = np.zeros(len(out), int)
    parents = -np.ones((len(out), 2), int)
    for round_ in range(1, levels + 1):
        pairs, midpoints = _next_level(out, full_sphere, round_)
        out = np.concatenate([out, midpoints])
        level = np.concatenate([level, np.full(len(pairs), round_)])
        parents = np.concatenate([parents, pairs.astype(int)])
    return out, level, parents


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
    reports = [r.as_json() for r in maps.reports]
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
        reports = [EdgeReport.from_json(r) for r in json.loads(str(data["reports"]))]
        return UpsampledMaps(data["directions"], data["level"], data["parents"], data["lit_packed"],
                             layers, shape, data["triangle"], data["weights"], reports,
                             _read_optional_map(data, "flow_trust"),
                             _read_optional_map(data, "shadow_trust"))
