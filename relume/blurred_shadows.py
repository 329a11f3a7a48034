"""Blurred shadow maps ``Sbar`` (paper 6.1; METHOD.md "Synthesis").

``Sbar`` of a direction is the mean of the binary shadow maps (1 = lit) of the 10 nearest
directions of the upsampled set: it says how reliably lit a pixel is around that direction, and
it is the per-pixel weight of the lit hypothesis against the shadowed one in the reconstruction
(:mod:`relume.reconstruction`). Where the capture's shadow maps are precise
(:func:`relume.validation.sharp_shadow_trust`, our addition) the target's ``Sbar_k`` leans
towards its own binary map (:func:`target_shadow`).

The 10 is the paper's number for its density; see docs/decisions.md, "shadow blur".
"""

from __future__ import annotations

import sys

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from relume.config import DEFAULTS
from relume.sphere import normalize

__all__ = ["MeasuredBlurredShadows", "blur_neighbours", "blurred_shadow", "blurred_shadows",
           "measured_blurred_shadows", "target_shadow"]

#: The defaults: the configuration's ``synthesis`` section.
_SYNTH = DEFAULTS.synthesis


def blur_neighbours(directions: np.ndarray, queries: np.ndarray, *,
                    neighbours: int = _SYNTH.shadow_blur_neighbours) -> np.ndarray:
    """Indices of the ``neighbours`` nearest directions of the upsampled set for each query.

    One kd-tree shared by all queries (paper 6.1: "averaging over the 10 nearest light
    directions"). A query that is itself in the set counts as its own nearest neighbour.

    Parameters
    ----------
    directions : (m, 3) the upsampled direction set (``UpsampledMaps.directions``).
    queries : (q, 3) or (3,) query directions.
    neighbours : number of directions averaged (paper: 10).

    Returns
    -------
    (q, neighbours) int indices into ``directions``.

    References
    ----------
    Paper 6.1 ("averaging over the 10 nearest light directions").
    """
    d = normalize(directions)
    k = min(int(neighbours), len(d))
    if k < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    _, idx = cKDTree(d).query(normalize(np.atleast_2d(queries)), k=k)
    return np.asarray(idx, dtype=np.int64).reshape(-1, k)


def _mean_of_maps(maps, nearest: np.ndarray) -> np.ndarray:
    """Mean of the binary shadow maps ``nearest`` (k,) of ``maps``, as (H, W) float32:
    counted from their packed bits (:func:`_mean_of_packed`), the same numbers as unpacking
    them and averaging, without the (k, H, W) unpacked stack."""
    h, w = maps.image_shape[:2]
    rows = np.ascontiguousarray(nearest, dtype=np.int64)
    if len(rows) > 255 or sys.byteorder != "little":    # the byte counters' limits
        lit = maps.lit_all(rows)
        return (lit.sum(axis=0, dtype=np.uint16) / np.float32(len(rows))).astype(np.float32)
    return _mean_of_packed(maps.lit_packed, rows, h * w, _SPREAD_BITS).reshape(h, w)


def _spread_bits() -> np.ndarray:
    """For each byte value, the 8 bytes (as one little-endian uint64) holding its bits in
    ``np.packbits`` order (the highest bit first): adding them counts 8 pixels at once."""
    bits = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1)   # (256, 8)
    return np.ascontiguousarray(bits).view("<u8").reshape(256)


_SPREAD_BITS = _spread_bits()


@njit(cache=True, nogil=True)
def _mean_of_packed(packed, rows, pixels, spread):  # pragma: no cover - numba
    """Per pixel the share of the bit-packed maps ``packed[rows]`` (at most 255 of them)
    that are lit, float32 ``count / len(rows)``: the counts of 8 pixels kept in the bytes of
    one uint64 and a map's byte added through ``spread``."""
    counts = np.zeros(packed.shape[1], np.uint64)
    for row in rows:
        for byte in range(packed.shape[1]):
            counts[byte] += spread[packed[row, byte]]
    per_pixel = counts.view(np.uint8)
    out = np.empty(pixels, np.float32)
    total = np.float32(len(rows))
    for p in range(pixels):
        out[p] = np.float32(per_pixel[p]) / total
    return out


def blurred_shadows(maps, queries, *, neighbours: int = _SYNTH.shadow_blur_neighbours,
                    nearest: np.ndarray | None = None) -> np.ndarray:
    """Blurred shadow maps ``Sbar`` of several directions (paper 6.1; METHOD.md "Synthesis").

    ``Sbar`` is the mean of the binary shadow maps (1 = lit) of the ``neighbours`` nearest
    directions of the upsampled set: 1 where the pixel is reliably lit around the direction,
    0 where it is reliably shadowed, in between near a shadow boundary.

    Parameters
    ----------
    maps : relume.upsampling.UpsampledMaps.
    queries : (q,) int indices into ``maps.directions``, or (q, 3) float directions.
    neighbours : number of directions averaged (paper: 10).
    nearest : optional precomputed (q, neighbours) table from :func:`blur_neighbours`.

    Returns
    -------
    (q, H, W) float32 in [0, 1].

    References
    ----------
    Paper 6.1; METHOD.md "Synthesis".
    """
    if nearest is None:
        q = np.asarray(queries)
        query_dirs = maps.directions[q] if q.dtype.kind in "iu" else q
        nearest = blur_neighbours(maps.directions, query_dirs, neighbours=neighbours)
    h, w = maps.image_shape[:2]
    out = np.empty((len(nearest), h, w), dtype=np.float32)
    for i, row in enumerate(nearest):
        out[i] = _mean_of_maps(maps, row)
    return out


def blurred_shadow(maps, direction_or_index, *,
                   neighbours: int = _SYNTH.shadow_blur_neighbours) -> np.ndarray:
    """Blurred shadow map ``Sbar`` of one direction (index into ``maps`` or a (3,) vector).

    See :func:`blurred_shadows`. Returns (H, W) float32.
    """
    q = np.asarray(direction_or_index)
    query = q.reshape(1) if q.ndim == 0 else q.reshape(1, 3)
    return blurred_shadows(maps, query, neighbours=neighbours)[0]


def target_shadow(maps, index: int, *, neighbours: int = _SYNTH.shadow_blur_neighbours
                  ) -> np.ndarray:
    """``Sbar_k`` of upsampled direction ``index``: the blurred map, and where
    ``maps.shadow_trust`` (:func:`relume.validation.sharp_shadow_trust`) trusts the capture's shadow maps,
    ``T S_k + (1 - T) Sbar_k`` with ``S_k`` the direction's own binary map. (H, W) float32."""
    blurred = blurred_shadow(maps, index, neighbours=neighbours)
    if maps.shadow_trust is None:
        return blurred
    own = maps.lit(index).astype(np.float32)
    return (maps.shadow_trust * own + (1.0 - maps.shadow_trust) * blurred).astype(np.float32)


class MeasuredBlurredShadows:
    """The ``Sbar`` of every measured direction (:func:`measured_blurred_shadows`) as an
    (n, H, W) float32 array-like whose maps are computed on first use and kept: a point light
    rendered from a stored model needs those of its triangle's corners and of the SH fit's
    candidates, not all n. Indexing with a light, a sequence of lights or a slice gives
    numpy arrays with the same numbers as the whole stack; ``np.asarray`` computes them all.
    """

    def __init__(self, maps, *, neighbours: int = _SYNTH.shadow_blur_neighbours) -> None:
        self.maps = maps
        self.nearest = blur_neighbours(maps.directions, maps.directions[:maps.n_measured],
                                       neighbours=neighbours)
        self.shape = (maps.n_measured,) + tuple(maps.image_shape[:2])
        self.dtype = np.dtype(np.float32)
        self.ndim = 3
        self._maps: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.shape[0]

    def _map(self, light: int) -> np.ndarray:
        if light not in self._maps:
            self._maps[light] = _mean_of_maps(self.maps, self.nearest[light])
        return self._maps[light]

    def __getitem__(self, index):
        if isinstance(index, (int, np.integer)):
            return self._map(int(index) % len(self))
        lights = np.arange(len(self))[index]
        return np.stack([self._map(int(i)) for i in lights]) if len(lights) else \
            np.zeros((0,) + self.shape[1:], np.float32)

    def __array__(self, dtype=None, copy=None):
        stack = self[:]
        return stack if dtype is None else stack.astype(dtype)


def measured_blurred_shadows(maps, *, neighbours: int = _SYNTH.shadow_blur_neighbours
                             ) -> np.ndarray:
    """``Sbar`` of every measured direction (the ``Sbar_a, Sbar_b, Sbar_c`` of paper 6.1 that
    every target needs; compute once per field).

    Parameters
    ----------
    maps : relume.upsampling.UpsampledMaps (measured directions first).
    neighbours : number of directions averaged (paper: 10).

    Returns
    -------
    (n, H, W) float32.

    References
    ----------
    Paper 6.1 (``Sbar_a, Sbar_b, Sbar_c``).
    """
    return blurred_shadows(maps, np.arange(maps.n_measured), neighbours=neighbours)

