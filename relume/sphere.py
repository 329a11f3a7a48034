"""Light-direction geometry on the unit sphere (METHOD.md, "Light-direction geometry").

Directions are unit vectors with x to the image right, y to the image top and z towards the
camera; z > 0 is the upper hemisphere (the dome). This module provides

- the spherical Delaunay triangulation of a set of light directions (:func:`triangulate`), its
  edges and neighbour graph (:func:`edges`, :func:`neighbours`);
- barycentric "hat" interpolation weights for query directions (:func:`barycentric_weights`,
  :func:`weight_matrix`);
- nearest-direction search (:func:`nearest_directions`) and angles (:func:`angle_between`);
- subdivision by edge midpoints (:func:`subdivide`, :func:`subdivide_directions`);
- real spherical harmonics (:func:`real_sh`) and the hemispherical harmonics of RTI
  (:func:`hsh`);
- deterministic, uniform-in-solid-angle point sets on a spherical cap (:func:`fibonacci_cap`);
- a polar plot of a light layout (:func:`plot_directions`).

All functions are pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse
from scipy.spatial import ConvexHull, QhullError, cKDTree

from relume.errors import CaptureError

__all__ = [
    "Triangulation",
    "angle_between",
    "barycentric_weights",
    "edges",
    "fibonacci_cap",
    "hsh",
    "nearest_directions",
    "neighbours",
    "normalize",
    "plot_directions",
    "real_sh",
    "subdivide",
    "subdivide_directions",
    "triangulate",
    "weight_matrix",
]

#: The virtual south pole added to dome captures before taking the convex hull.
SOUTH_POLE = np.array([0.0, 0.0, -1.0])

#: Barycentric corners below this weight are dropped (METHOD.md: "a direction on an edge or a
#: vertex").
DROP_BELOW = 1e-6

_INSIDE_TOL = 1e-10  # tolerance of the "ray hits the planar facet" test
_SHORTLIST = 12  # facets tested per query before the exhaustive fallback
_CHUNK = 256  # queries per block in the exhaustive fallback


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------

def normalize(vectors: np.ndarray) -> np.ndarray:
    """Scale vectors to unit length.

    Parameters
    ----------
    vectors : array_like, shape (..., 3)
        Non-zero vectors.

    Returns
    -------
    ndarray, shape (..., 3), float64
        The unit vectors ``v / |v|``.
    """
    v = np.asarray(vectors, dtype=np.float64)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("cannot normalise a zero vector to a direction")
    return v / norm


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in radians between directions (broadcasting over leading axes).

    Uses ``atan2(|a x b|, a . b)``, accurate for small and for near-opposite angles.

    Parameters
    ----------
    a, b : array_like, shape (..., 3)
        Directions (need not be unit length).

    Returns
    -------
    ndarray
        Angles in ``[0, pi]``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.arctan2(cross, np.sum(a * b, axis=-1))


def _rotation_to(axis: np.ndarray) -> np.ndarray:
    """A rotation matrix that takes +z to the unit vector ``axis`` (Rodrigues' formula)."""
    axis = normalize(axis)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, axis))
    if c < -1.0 + 1e-12:  # +z to -z: half turn about x
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, axis)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def fibonacci_cap(n: int, half_angle: float = np.pi, centre=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``n`` well-spread directions, uniform in solid angle, on a spherical cap.

    A Fibonacci (golden-angle) spiral: point ``i`` has ``cos`` of its angle to the centre equal
    to ``1 - (1 - cos(half_angle)) (i + 0.5) / n``, so every point stands for the same solid
    angle ``2 pi (1 - cos(half_angle)) / n``. Used as the deterministic quadrature of disc lights
    (METHOD.md, "Output and relighting") and to make synthetic domes.

    Parameters
    ----------
    n : int
        Number of directions (>= 1).
    half_angle : float, default pi
        Angular radius of the cap in radians; ``pi`` gives the whole sphere, ``pi / 2`` the
        hemisphere around ``centre``.
    centre : array_like, shape (3,), default (0, 0, 1)
        Axis of the cap.

    Returns
    -------
    ndarray, shape (n, 3)
        Unit vectors, nearest the centre first.
    """
    i = np.arange(n, dtype=np.float64) + 0.5
    cos_t = 1.0 - (1.0 - np.cos(half_angle)) * i / n
    sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, None))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)
    return local @ _rotation_to(np.asarray(centre, dtype=np.float64)).T


# --------------------------------------------------------------------------------------------
# Triangulation
# --------------------------------------------------------------------------------------------

@dataclass
class Triangulation:
    """A triangulation of light directions on the unit sphere.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3)
        The unit light directions, in input order.
    triangles : ndarray, shape (m, 3), int
        Vertex indices of each spherical triangle, counter-clockwise seen from outside (the
        normal ``(b - a) x (c - a)`` points away from the origin).
    full_sphere : bool
        True for a plain convex hull (light stage); False for a dome triangulated with the
        virtual south pole.
    closure : ndarray, shape (p, 3), int
        Dome only: the dropped hull facets that use the virtual pole, which is vertex index
        ``n``. Together with ``triangles`` they cover the whole sphere; a query inside one of
        them is outside the captured directions. Empty for full-sphere triangulations.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    full_sphere: bool = False
    closure: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))

    @property
    def n(self) -> int:
        """Number of vertices (light directions)."""
        return len(self.vertices)

    @cached_property
    def _inverse(self) -> np.ndarray:
        """(m, 3, 3): inverse of the matrix whose columns are each triangle's corners."""
        corners = self.vertices[self.triangles]  # (m, 3 corners, 3 xyz)
        return np.linalg.inv(np.transpose(corners, (0, 2, 1)))

    @cached_property
    def _closure_inverse(self) -> np.ndarray:
        points = np.vstack([self.vertices, SOUTH_POLE])
        corners = points[self.closure]
        if len(corners) == 0:
            return np.zeros((0, 3, 3))
        return np.linalg.inv(np.transpose(corners, (0, 2, 1)))

    @cached_property
    def _centroid_tree(self) -> cKDTree:
        return cKDTree(normalize(self.vertices[self.triangles].mean(axis=1)))


_MORE_LIGHTS = "the lights must surround the object: add lights at other azimuths and elevations"


def _check_directions(directions: np.ndarray) -> np.ndarray:
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (n, 3), got {d.shape}")
    if len(d) < 3:
        raise CaptureError(f"need at least 3 light directions to triangulate, got {len(d)}",
                           fix=_MORE_LIGHTS)
    d = normalize(d)
    dist, _ = cKDTree(d).query(d, k=2)
    if np.any(dist[:, 1] < 1e-9):
        raise CaptureError("duplicate light directions: each light must have its own direction",
                           fix="remove the repeated lights from the light file")
    return d


def _oriented(points: np.ndarray, simplices: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Swap corners so that every facet's right-hand normal agrees with the hull's outward one."""
    a, b, c = (points[simplices[:, k]] for k in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), normals) < 0
    out = simplices.copy()
    out[flip, 1], out[flip, 2] = simplices[flip, 2], simplices[flip, 1]
    return out


def triangulate(directions: np.ndarray, full_sphere: bool = False) -> Triangulation:
    """Spherical Delaunay triangulation of light directions (METHOD.md, "Light-direction
    geometry").

    Dome (default): the convex hull of the unit vectors plus a virtual south pole ``(0, 0, -1)``,
    dropping the facets that use the pole (kept as ``closure``). Full sphere: the plain convex
    hull. The convex hull of points on a sphere is their spherical Delaunay triangulation.

    Parameters
    ----------
    directions : array_like, shape (n, 3)
        Light directions (normalised here).
    full_sphere : bool, default False
        True for captures whose lights cover both hemispheres (light stages).

    Returns
    -------
    Triangulation

    Raises
    ------
    ValueError
        ``directions`` is not of shape (n, 3).
    CaptureError
        Fewer than 3 directions, duplicates, directions that are all coplanar (e.g. on one great
        circle) or that do not surround the origin in full-sphere mode (a ValueError too).
    """
    d = _check_directions(directions)
    n = len(d)
    points = d if full_sphere else np.vstack([d, SOUTH_POLE])
    if not full_sphere and np.any(angle_between(d, SOUTH_POLE) < 1e-6):
        raise CaptureError("a dome capture cannot have a light at the south pole (0, 0, -1)",
                           fix="pass --full-sphere (full_sphere=True) for a light stage")
    try:
        hull = ConvexHull(points)
    except QhullError as exc:
        raise CaptureError(
            "light directions are degenerate (coplanar or too few distinct directions): "
            f"cannot triangulate them ({str(exc).splitlines()[0]})", fix=_MORE_LIGHTS) from exc
    if np.any(hull.equations[:, 3] > -1e-9):
        where = "" if full_sphere else " together with the virtual south pole"
        raise CaptureError(
            f"the hull of the light directions{where} does not enclose the origin: the lights "
            "are (nearly) coplanar or, for full_sphere=True, all on one side of the sphere",
            fix=_MORE_LIGHTS)
    missing = np.setdiff1d(np.arange(n), hull.vertices)
    if len(missing):
        raise CaptureError(f"light directions {missing.tolist()} are not on the hull "
                           "(degenerate)", fix=_MORE_LIGHTS)
    simplices = _oriented(points, hull.simplices, hull.equations[:, :3])
    if full_sphere:
        return Triangulation(d, simplices.astype(np.int64), True)
    uses_pole = np.any(simplices == n, axis=1)
    return Triangulation(d, simplices[~uses_pole].astype(np.int64), False,
                         simplices[uses_pole].astype(np.int64))


def edges(tri: Triangulation) -> np.ndarray:
    """Unique edges of a triangulation (METHOD.md: the "neighbouring directions").

    Parameters
    ----------
    tri : Triangulation

    Returns
    -------
    ndarray, shape (e, 2), int
        Each edge once, as ``(i, j)`` with ``i < j``, in lexicographic order. For a dome this
        includes the boundary edges around the lowest ring.
    """
    t = tri.triangles
    pairs = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    return np.unique(np.sort(pairs, axis=1), axis=0)


def neighbours(tri: Triangulation) -> list[np.ndarray]:
    """Adjacency lists of the neighbour graph (the triangulation's edges).

    Parameters
    ----------
    tri : Triangulation

    Returns
    -------
    list of ndarray
        ``result[i]`` holds the sorted indices of the directions sharing an edge with ``i``.
    """
    e = edges(tri)
    both = np.concatenate([e, e[:, ::-1]])
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    starts = np.searchsorted(both[:, 0], np.arange(tri.n + 1))
    return [both[starts[i]:starts[i + 1], 1] for i in range(tri.n)]


# --------------------------------------------------------------------------------------------
# Barycentric ("hat") weights
# --------------------------------------------------------------------------------------------

def _coords(inverse: np.ndarray, facets: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Unnormalised barycentric coordinates: ``u`` with ``queries = sum_k u_k corner_k``.

    ``facets`` is (q, s) facet indices per query; returns (q, s, 3). A ray from the origin along
    the query hits the facet's planar triangle iff all three are >= 0, and ``u / sum(u)`` are the
    barycentric coordinates of the hit point.
    """
    return np.einsum("qsij,qj->qsi", inverse[facets], queries)


def _best_containing(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per query, the candidate with the largest smallest coordinate, and whether it contains."""
    score = u.min(axis=2)
    best = np.argmax(score, axis=1)
    return best, score[np.arange(len(u)), best] >= -_INSIDE_TOL


def _locate(tri: Triangulation, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle containing each query (or -1) and its unnormalised coordinates (q, 3)."""
    m = len(tri.triangles)
    facet = np.full(len(q), -1, dtype=np.int64)
    coords = np.zeros((len(q), 3))
    if len(q) == 0:
        return facet, coords
    k = min(_SHORTLIST, m)
    _, cand = tri._centroid_tree.query(q, k=k)
    cand = cand.reshape(len(q), k)
    u = _coords(tri._inverse, cand, q)
    best, inside = _best_containing(u)
    rows = np.arange(len(q))
    facet[inside] = cand[rows, best][inside]
    coords[inside] = u[rows, best][inside]
    missed = np.flatnonzero(~inside)
    if len(missed) and tri.closure.size:  # dome: drop queries that fall in a pole facet
        in_closure = _in_any(tri._closure_inverse, q[missed])
        missed = missed[~in_closure]
    for start in range(0, len(missed), _CHUNK):  # exhaustive fallback, blockwise
        block = missed[start:start + _CHUNK]
        allf = np.broadcast_to(np.arange(m), (len(block), m))
        u = _coords(tri._inverse, allf, q[block])
        best, inside = _best_containing(u)
        facet[block[inside]] = best[inside]
        coords[block[inside]] = u[np.arange(len(block)), best][inside]
    return facet, coords


def _in_any(inverse: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether each query lies in any of the facets whose corner-matrix inverses are given."""
    out = np.zeros(len(q), dtype=bool)
    for start in range(0, len(q), _CHUNK):
        u = np.einsum("fij,qj->qfi", inverse, q[start:start + _CHUNK])
        out[start:start + _CHUNK] = np.any(u.min(axis=2) >= -_INSIDE_TOL, axis=1)
    return out


def _nearest_clamped(tri: Triangulation, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest facet for queries outside the triangulation, with clamped, renormalised weights.

    Among the facets with the nearest centroids, the one whose clamped weights reconstruct the
    direction closest (in angle) to the query.
    """
    k = min(_SHORTLIST, len(tri.triangles))
    _, cand = tri._centroid_tree.query(q, k=k)
    cand = cand.reshape(len(q), k)
    w = np.clip(_coords(tri._inverse, cand, q), 0.0, None)
    w /= np.maximum(w.sum(axis=2, keepdims=True), 1e-300)
    corners = tri.vertices[tri.triangles[cand]]  # (q, k, 3, 3)
    recon = np.einsum("qki,qkij->qkj", w, corners)
    best = np.argmin(angle_between(recon, q[:, None, :]), axis=1)
    rows = np.arange(len(q))
    return cand[rows, best], w[rows, best]


def barycentric_weights(tri: Triangulation, queries: np.ndarray, below_horizon: str = "zero",
                        drop_below: float = DROP_BELOW) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric "hat" weights of query directions on a spherical triangulation.

    Implements METHOD.md, "Light-direction geometry": the triangle containing a query is the one
    whose planar facet the ray from the origin along the query hits; the weights are the
    barycentric coordinates of the hit point. A query outside the triangulated directions but
    above the horizon uses the nearest facet with weights clamped to >= 0 and renormalised.
    Below the horizon (z <= 0) a dome capture has no information: zero weights.

    Parameters
    ----------
    tri : Triangulation
        From :func:`triangulate`.
    queries : array_like, shape (q, 3) or (3,)
        Query directions (normalised here).
    below_horizon : {"zero", "clamp"}, default "zero"
        Dome only: "zero" gives below-horizon queries all-zero weights; "clamp" treats them like
        any query outside the hull (nearest facet, clamped weights).
    drop_below : float, default 1e-6
        Corners with a smaller weight are set to zero and the rest renormalised (METHOD.md: a
        direction on an edge or a vertex uses only that edge's or vertex's directions).

    Returns
    -------
    idx : ndarray, shape (q, 3), int
        Vertex indices of the three corners (0 where the weights are all zero).
    w : ndarray, shape (q, 3), float64
        Weights, summing to 1 except for zero rows below the horizon.
    """
    if below_horizon not in ("zero", "clamp"):
        raise ValueError(f"below_horizon must be 'zero' or 'clamp', got {below_horizon!r}")
    q = normalize(np.atleast_2d(queries))
    idx = np.zeros((len(q), 3), dtype=np.int64)
    w = np.zeros((len(q), 3))
    active = np.ones(len(q), dtype=bool)
    if not tri.full_sphere and below_horizon == "zero":
        active = q[:, 2] > 0
    act = np.flatnonzero(active)
    facet, coords = _locate(tri, q[act])
    found = facet >= 0
    idx[act[found]] = tri.triangles[facet[found]]
    w[act[found]] = coords[found]
    outside = act[~found]
    if len(outside):
        f_out, w_out = _nearest_clamped(tri, q[outside])
        idx[outside] = tri.triangles[f_out]
        w[outside] = w_out
    return idx, _clean(w, drop_below)


def _clean(w: np.ndarray, drop_below: float) -> np.ndarray:
    """Clamp to >= 0, normalise rows to sum 1, drop corners below ``drop_below``, renormalise."""
    w = np.clip(w, 0.0, None)
    total = w.sum(axis=1, keepdims=True)
    w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    w[w < drop_below] = 0.0
    total = w.sum(axis=1, keepdims=True)
    return np.divide(w, total, out=np.zeros_like(w), where=total > 0)


def weight_matrix(tri: Triangulation, queries: np.ndarray, **kwargs) -> scipy.sparse.csr_matrix:
    """Barycentric weights as a sparse matrix (METHOD.md, "Output and relighting").

    Parameters
    ----------
    tri : Triangulation
    queries : array_like, shape (q, 3)
    **kwargs
        Passed to :func:`barycentric_weights` (``below_horizon``, ``drop_below``).

    Returns
    -------
    scipy.sparse.csr_matrix, shape (q, n)
        Row ``j`` holds the weights of query ``j`` on the ``n`` vertices; ``W @ images`` is the
        linearly interpolated field.
    """
    idx, w = barycentric_weights(tri, queries, **kwargs)
    rows = np.repeat(np.arange(len(idx)), 3)
    m = scipy.sparse.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(len(idx), tri.n))
    m.eliminate_zeros()
    return m


# --------------------------------------------------------------------------------------------
# Nearest directions and subdivision
# --------------------------------------------------------------------------------------------

def nearest_directions(directions: np.ndarray, queries: np.ndarray,
                       k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest directions of each query (kd-tree on unit vectors).

    Parameters
    ----------
    directions : array_like, shape (n, 3)
    queries : array_like, shape (q, 3) or (3,)
    k : int, default 1
        Number of neighbours (at most ``n``).

    Returns
    -------
    angles : ndarray, shape (q, k)
        Angles in radians to the neighbours, nearest first.
    idx : ndarray, shape (q, k), int
        Their indices into ``directions``.
    """
    d = normalize(directions)
    q = normalize(np.atleast_2d(queries))
    k = int(k)
    if not 1 <= k <= len(d):
        raise ValueError(f"k must be between 1 and {len(d)}, got {k}")
    chord, idx = cKDTree(d).query(q, k=k)
    chord = np.asarray(chord).reshape(len(q), k)
    idx = np.asarray(idx).reshape(len(q), k)
    return 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0)), idx


def subdivide(tri: Triangulation) -> np.ndarray:
    """One level of subdivision (METHOD.md, "Light-direction geometry").

    Inserts the normalised midpoint of every edge (boundary edges of a dome included).
    Re-triangulating the result is the caller's job (or use :func:`subdivide_directions`).

    Parameters
    ----------
    tri : Triangulation

    Returns
    -------
    ndarray, shape (n + e, 3)
        The old vertices first, in order, then the midpoints in :func:`edges` order.
    """
    e = edges(tri)
    mid = normalize(tri.vertices[e[:, 0]] + tri.vertices[e[:, 1]])
    return np.vstack([tri.vertices, mid])


def subdivide_directions(directions: np.ndarray, levels: int = 1,
                         full_sphere: bool = False) -> np.ndarray:
    """Subdivide and re-triangulate ``levels`` times (~230 -> ~880 -> ~3500 -> ~14000).

    Parameters
    ----------
    directions : array_like, shape (n, 3)
    levels : int, default 1
        Number of subdivision levels (0 returns the normalised input).
    full_sphere : bool, default False
        Triangulation mode, see :func:`triangulate`.

    Returns
    -------
    ndarray, shape (n', 3)
        The input directions first, then each level's midpoints.
    """
    d = normalize(directions)
    for _ in range(int(levels)):
        d = subdivide(triangulate(d, full_sphere=full_sphere))
    return d


# --------------------------------------------------------------------------------------------
# Spherical and hemispherical harmonics
# --------------------------------------------------------------------------------------------

def real_sh(directions: np.ndarray, bands: int = 4) -> np.ndarray:
    """Real spherical harmonics of bands ``0 .. bands-1``, orthonormal on the sphere.

    The graphics convention (no Condon-Shortley phase), polar axis +z, ordered by band ``l`` and
    then ``m = -l .. l``: ``Y00; Y1-1 (y), Y10 (z), Y11 (x); Y2-2 .. Y22; Y3-3 .. Y33``. Used by
    the synthesis step's two-band fit (METHOD.md, "Synthesis": 4 coefficients).

    Parameters
    ----------
    directions : array_like, shape (q, 3) or (3,)
        Directions (normalised here).
    bands : int, default 4
        1 to 4 bands; ``bands ** 2`` functions.

    Returns
    -------
    ndarray, shape (q, bands ** 2)
    """
    if not 1 <= bands <= 4:
        raise ValueError(f"real_sh supports 1 to 4 bands, got {bands}")
    x, y, z = normalize(np.atleast_2d(directions)).T
    pi = np.pi
    c1 = np.sqrt(3 / (4 * pi))
    c2 = 0.5 * np.sqrt(15 / pi)
    c3a = 0.25 * np.sqrt(35 / (2 * pi))
    c3b = 0.5 * np.sqrt(105 / pi)
    c3c = 0.25 * np.sqrt(21 / (2 * pi))
    functions = [
        np.full_like(x, 0.5 / np.sqrt(pi)),
        c1 * y, c1 * z, c1 * x,
        c2 * x * y, c2 * y * z, 0.25 * np.sqrt(5 / pi) * (3 * z**2 - 1), c2 * x * z,
        0.5 * c2 * (x**2 - y**2),
        c3a * y * (3 * x**2 - y**2), c3b * x * y * z, c3c * y * (5 * z**2 - 1),
        0.25 * np.sqrt(7 / pi) * z * (5 * z**2 - 3), c3c * x * (5 * z**2 - 1),
        0.5 * c3b * z * (x**2 - y**2), c3a * x * (x**2 - 3 * y**2),
    ]
    return np.stack(functions[:bands**2], axis=-1)


def hsh(directions: np.ndarray, order: int = 3) -> np.ndarray:
    """Hemispherical harmonics (Gautron et al. 2004) as fitted by RTI tools.

    The shifted associated Legendre functions of ``2 cos(theta) - 1`` in the form and order of
    Relight / RTIBuilder (``Rti::lightWeightsHsh`` in cnr-isti-vclab/relight), with
    ``t = cos(theta) = z`` and ``phi = atan2(y, x)``:

    ============  =====================================================
    H0            1 / sqrt(2 pi)
    H1            sqrt(6 / pi) cos(phi) sqrt(t - t^2)
    H2            sqrt(3 / (2 pi)) (2 t - 1)
    H3            sqrt(6 / pi) sin(phi) sqrt(t - t^2)
    H4            sqrt(30 / pi) cos(2 phi) (t^2 - t)
    H5            sqrt(30 / pi) cos(phi) (2 t - 1) sqrt(t - t^2)
    H6            sqrt(5 / (2 pi)) (6 t^2 - 6 t + 1)
    H7            sqrt(30 / pi) sin(phi) (2 t - 1) sqrt(t - t^2)
    H8            sqrt(30 / pi) sin(2 phi) (t^2 - t)
    ============  =====================================================

    They are orthonormal over the upper hemisphere (solid-angle measure). Order 2 is the first 4
    (the RTI "HSH 4" model), order 3 all 9. Directions below the horizon are evaluated at the
    horizon (``t`` clamped to 0); callers decide whether such directions count at all.

    Parameters
    ----------
    directions : array_like, shape (q, 3) or (3,)
    order : int, default 3
        1, 2 or 3; ``order ** 2`` functions.

    Returns
    -------
    ndarray, shape (q, order ** 2)
    """
    if not 1 <= order <= 3:
        raise ValueError(f"hsh supports order 1 to 3, got {order}")
    x, y, z = normalize(np.atleast_2d(directions)).T
    t = np.clip(z, 0.0, 1.0)
    phi = np.arctan2(y, x)
    s = np.sqrt(np.clip(t - t * t, 0.0, None))
    u = 2.0 * t - 1.0
    pi = np.pi
    c = np.sqrt(30 / pi)
    functions = [
        np.full_like(t, 1.0 / np.sqrt(2 * pi)),
        np.sqrt(6 / pi) * np.cos(phi) * s,
        np.sqrt(3 / (2 * pi)) * u,
        np.sqrt(6 / pi) * np.sin(phi) * s,
        c * np.cos(2 * phi) * (t * t - t),
        c * np.cos(phi) * u * s,
        np.sqrt(5 / (2 * pi)) * (6 * t * t - 6 * t + 1),
        c * np.sin(phi) * u * s,
        c * np.sin(2 * phi) * (t * t - t),
    ]
    return np.stack(functions[:order**2], axis=-1)


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------

def _polar_coords(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth (radians) and polar angle (degrees) of directions (..., 3)."""
    return np.arctan2(d[..., 1], d[..., 0]), np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))


def _edge_paths(tri: Triangulation, steps: int = 8) -> np.ndarray:
    """Great-circle edges sampled at ``steps`` points, as (e, steps, 2) (azimuth, polar angle)."""
    e = edges(tri)
    t = np.linspace(0.0, 1.0, steps)[None, :, None]
    a = tri.vertices[e[:, 0]][:, None, :]
    b = tri.vertices[e[:, 1]][:, None, :]
    arc = normalize((1 - t) * a + t * b)
    phi, theta = _polar_coords(arc)
    return np.stack([np.unwrap(phi, axis=1), theta], axis=-1)


def plot_directions(directions: np.ndarray, path=None, ax=None, title: str | None = None,
                    triangulation: bool = True, full_sphere: bool | None = None):
    """Polar plot of a light layout (azimuth as angle, polar angle as radius).

    The zenith is the centre, the horizon the 90 degree ring; rings are labelled with their
    elevation. Lights below the horizon (full-sphere captures) are drawn as crosses.

    Parameters
    ----------
    directions : array_like, shape (n, 3)
    path : str or Path, optional
        Save the figure as a PNG there.
    ax : matplotlib polar Axes, optional
        Draw into it instead of a new figure.
    title : str, optional
    triangulation : bool, default True
        Draw the triangulation's edges lightly (skipped if the directions cannot be
        triangulated).
    full_sphere : bool, optional
        Triangulation mode; default: True if any light is below the horizon.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    d = normalize(np.atleast_2d(directions))
    below = d[:, 2] <= 0
    if full_sphere is None:
        full_sphere = bool(np.any(below))
    if ax is None:
        fig = Figure(figsize=(6, 6))
        ax = fig.add_subplot(projection="polar")
    fig = ax.figure
    if triangulation and len(d) >= 3:
        try:
            paths = _edge_paths(triangulate(d, full_sphere=full_sphere))
            ax.add_collection(LineCollection(paths, colors="0.6", linewidths=0.5, zorder=1))
        except ValueError:
            pass
    phi, theta = _polar_coords(d)
    ax.scatter(phi[~below], theta[~below], s=14, c="tab:blue", zorder=2, label="upper")
    if np.any(below):
        ax.scatter(phi[below], theta[below], s=18, c="tab:red", marker="x", zorder=2,
                   label="below horizon")
        ax.legend(loc="lower right", fontsize="small")
    rmax = 180.0 if full_sphere or np.any(below) else 90.0
    ax.set_ylim(0.0, rmax)
    rings = np.arange(30.0, rmax + 1, 30.0)
    ax.set_yticks(rings)
    ax.set_yticklabels([f"{90 - r:g}\N{DEGREE SIGN}" for r in rings], fontsize="small")
    ax.set_rlabel_position(67.5)
    if title:
        ax.set_title(title)
    if path is not None:
        if fig.canvas is None or type(fig.canvas).__name__ == "FigureCanvasBase":
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            FigureCanvasAgg(fig)
        fig.savefig(path, dpi=120, format="png")
    return fig
