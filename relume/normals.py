"""Normals and albedo by robust photometric stereo, and shadow labels from shading
(issue 13, points 1 and 4).

- :func:`photometric_stereo`: per pixel, a Lambertian fit ``I_i = rho n.l_i (+ a)`` to the
  luminances of the lights not labelled shadow or highlight, by iteratively re-weighted least
  squares (Tukey's biweight or Cauchy weights on a MAD scale) that also drops the lights facing
  away from the current normal; albedo per channel by weighted least squares given the normal;
  a confidence per pixel. Woodham 1980 ("Photometric method for determining surface orientation
  from multiple images") for the Lambertian model; the robust fit after Wu et al. 2010
  ("Robust photometric stereo via low-rank matrix completion and recovery") and the usual IRLS
  of Holland and Welsch 1977 (scale: 1.4826 MAD).
- :func:`shading_shadow_labels`: attached shadow where ``n.l <= attached_threshold``, cast shadow
  where the measured luminance falls below ``cast_ratio`` of the predicted unshadowed one. This
  is the automatic threshold whose absence the paper lists as its limitation (paper sections 4.2
  and 9): a pixel is shadowed when it is well below its own predicted value, not merely below a
  neighbouring light's.
- :func:`estimate_normals`: labels and normals depend on each other; start from the paper's
  labels (section 4), estimate normals, relabel by shading, re-estimate, until the labels
  settle.

Conventions: light directions and normals as in :mod:`relume.field` (x right, y up, z towards
the camera); images linear float32. Every tunable is in ``Config.normals``
(:class:`relume.config.NormalsConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from relume.color import luminance
from relume.config import DEFAULTS

#: The robust weight functions of the kernel, by ``normals.robust``.
_ROBUST_KINDS = {"tukey": 0, "cauchy": 1}
#: 1 / Phi^-1(3/4): the MAD of unit Gaussian noise is 1 / 1.4826.
_MAD_TO_SIGMA = 1.4826


@dataclass
class PhotometricNormals:
    """What photometric stereo found per pixel.

    Attributes
    ----------
    normals : (H, W, 3) float32 unit normals (x right, y up, z towards the camera, as the
        light directions).
    albedo : (H, W, C) float32 Lambertian albedo per channel (radiance of the surface facing a
        unit light, the renderer's and the capture's unit).
    ambient : (H, W, C) float32 light-independent term per channel (zero unless
        ``normals.fit_ambient``).
    confidence : (H, W) float32 in [0, 1] (:func:`confidence_from`).
    weights : (n, H, W) float32 final IRLS weights (0: left out: labelled, facing away from the
        normal, or rejected).
    rounds : label/normal rounds that produced it (1 for a plain :func:`photometric_stereo`).
    iterations : largest number of IRLS re-weightings any pixel used.
    inliers : (H, W) int16 lights with a weight above ``normals.inlier_weight``.
    smallest_eigenvalue : (H, W) float32 smallest eigenvalue of the weighted light matrix
        ``sum w l l^T / sum w`` (at most 1/3; 0: the lights span a plane).
    residual : (H, W) float32 weighted RMS luminance residual over the albedo luminance.
    """

    normals: np.ndarray
    albedo: np.ndarray
    ambient: np.ndarray
    confidence: np.ndarray
    weights: np.ndarray
    rounds: int = 1
    iterations: int = 0
    inliers: np.ndarray | None = None
    smallest_eigenvalue: np.ndarray | None = None
    residual: np.ndarray | None = None


@dataclass
class ShadowLabels:
    """Per-light labels of every pixel (True where it holds).

    Attributes
    ----------
    lit : (n, H, W) bool, directly lit (neither attached nor cast shadow).
    attached : (n, H, W) bool, ``n.l <= attached_threshold`` (None for the paper's labels).
    highlight : (n, H, W) bool, highlight labels left out of the fit (paper 4.1).
    changed : share of (light, pixel) exclusions that changed in each relabelling round.
    source : ``"paper"`` or ``"shading"``: which test produced ``lit``.
    """

    lit: np.ndarray
    attached: np.ndarray | None
    highlight: np.ndarray
    changed: list[float] = field(default_factory=list)
    source: str = "shading"


# ---------------------------------------------------------------------------------------------
# The per-pixel kernel
# ---------------------------------------------------------------------------------------------

@njit(cache=True)
def _select(values, m, k):  # pragma: no cover - numba
    """The k-th smallest of ``values[:m]`` (Hoare's quickselect, in place)."""
    lo, hi = 0, m - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return values[k]
    return values[k]


@njit(cache=True)
def _solve(a, b, k, x):  # pragma: no cover - numba
    """Solve the symmetric positive ``k x k`` system ``a x = b`` (k <= 4) by Cholesky, with
    a ridge of 1e-9 of the trace; False when it is singular. ``a`` is overwritten."""
    ridge = 0.0
    for i in range(k):
        ridge += a[i, i]
    ridge *= 1e-9
    if ridge <= 0.0:
        return False
    for i in range(k):
        a[i, i] += ridge
    for j in range(k):
        s = a[j, j]
        for m in range(j):
            s -= a[j, m] * a[j, m]
        if s <= ridge * 1e-3:
            return False
        a[j, j] = math.sqrt(s)
        for i in range(j + 1, k):
            s = a[i, j]
            for m in range(j):
                s -= a[i, m] * a[j, m]
            a[i, j] = s / a[j, j]
    for i in range(k):
        s = b[i]
        for m in range(i):
            s -= a[i, m] * x[m]
        x[i] = s / a[i, i]
    for i in range(k - 1, -1, -1):
        s = x[i]
        for m in range(i + 1, k):
            s -= a[m, i] * x[m]
        x[i] = s / a[i, i]
    return True


@njit(cache=True)
def _weighted_fit(lum, dirs, w, k, a, b, g):  # pragma: no cover - numba
    """Weighted LS of ``lum_i ~ g[:3].l_i (+ g[3])`` (k = 3 or 4 unknowns) into ``g``."""
    n = lum.shape[0]
    for r in range(4):
        b[r] = 0.0
        for c in range(4):
            a[r, c] = 0.0
    for i in range(n):
        wi = w[i]
        if wi <= 0.0:
            continue
        f0, f1, f2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        y = lum[i]
        a[0, 0] += wi * f0 * f0
        a[1, 0] += wi * f1 * f0
        a[1, 1] += wi * f1 * f1
        a[2, 0] += wi * f2 * f0
        a[2, 1] += wi * f2 * f1
        a[2, 2] += wi * f2 * f2
        b[0] += wi * f0 * y
        b[1] += wi * f1 * y
        b[2] += wi * f2 * y
        if k == 4:
            a[3, 0] += wi * f0
            a[3, 1] += wi * f1
            a[3, 2] += wi * f2
            a[3, 3] += wi
            b[3] += wi * y
    for r in range(k):
        for c in range(r + 1, k):
            a[r, c] = a[c, r]
    if k == 3:
        g[3] = 0.0
    return _solve(a, b, k, g)


@njit(cache=True)
def _smallest_eigenvalue(m00, m01, m02, m11, m12, m22):  # pragma: no cover - numba
    """Smallest eigenvalue of a symmetric 3x3 matrix (trigonometric closed form)."""
    p1 = m01 * m01 + m02 * m02 + m12 * m12
    q = (m00 + m11 + m22) / 3.0
    if p1 <= 1e-30:
        return min(m00, min(m11, m22))
    d0, d1, d2 = m00 - q, m11 - q, m22 - q
    p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    if p <= 1e-30:
        return q
    b00, b11, b22 = d0 / p, d1 / p, d2 / p
    b01, b02, b12 = m01 / p, m02 / p, m12 / p
    det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    r = min(1.0, max(-1.0, det / 2.0))
    phi = math.acos(r) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


@njit(cache=True, parallel=True)
def _irls_pixels(lum, colour, exclude, dirs, fit_ambient, robust, c, iterations, tolerance,
                 scale_floor, min_inliers, inlier_weight, trim,
                 normals, albedo, ambient, weights, inliers, eigen, residual, used
                 ):  # pragma: no cover - numba
    """Robust Lambertian photometric stereo of the pixels (rows) of ``lum`` (P, n).

    Writes per pixel: ``normals`` (P, 3), ``albedo`` and ``ambient`` (P, C) per channel of
    ``colour`` (P, n, C), the final ``weights`` (P, n), the inlier count, the smallest
    eigenvalue of the weighted light matrix, the relative RMS residual and the IRLS
    iterations ``used``. See :func:`photometric_stereo`.
    """
    npix, n = lum.shape
    channels = colour.shape[2]
    k = 4 if fit_ambient else 3
    cos_tol = math.cos(tolerance)
    for p in prange(npix):
        a = np.zeros((4, 4))
        b = np.zeros(4)
        g = np.zeros(4)
        scratch = np.empty(n)
        w = weights[p]
        y = lum[p]
        count = 0
        for i in range(n):
            if exclude[p, i]:
                w[i] = 0.0
            else:
                w[i] = 1.0
                count += 1
        if count < max(min_inliers, k):     # too few labelled lights: start from all of them
            for i in range(n):
                w[i] = 1.0
        # the first fit leaves out the brightest share of its lights (highlights the labels
        # missed would pull a least-squares start too far for the re-weighting to recover)
        m = 0
        for i in range(n):
            if w[i] > 0.0:
                scratch[m] = y[i]
                m += 1
        drop = int(trim * m)
        if drop > 0 and m - drop >= max(min_inliers, k):
            top = _select(scratch, m, m - drop - 1)
            kept = 0
            for i in range(n):
                if w[i] > 0.0 and y[i] > top and kept < drop:
                    w[i] = 0.0
                    kept += 1
        ok = _weighted_fit(y, dirs, w, k, a, b, g)
        if not ok:
            g[0], g[1], g[2], g[3] = 0.0, 0.0, 0.0, 0.0
        rho = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
        if rho > 0.0:
            nx, ny, nz = g[0] / rho, g[1] / rho, g[2] / rho
        else:
            nx, ny, nz = 0.0, 0.0, 1.0
        steps = 0
        for it in range(iterations):
            if rho <= 0.0:
                break
            # candidates: labelled usable and facing the current normal
            m = 0
            for i in range(n):
                if exclude[p, i] and count >= max(min_inliers, k):
                    continue
                s = nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2]
                if s <= 0.0:
                    continue
                scratch[m] = abs(y[i] - (g[0] * dirs[i, 0] + g[1] * dirs[i, 1]
                                         + g[2] * dirs[i, 2] + g[3]))
                m += 1
            if m < k:
                break
            sigma = _MAD_TO_SIGMA * _select(scratch, m, m // 2)
            sigma = max(sigma, scale_floor * rho)
            limit = c * sigma
            kept = 0
            for i in range(n):
                w[i] = 0.0
                if exclude[p, i] and count >= max(min_inliers, k):
                    continue
                s = nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2]
                if s <= 0.0:
                    continue
                u = (y[i] - (g[0] * dirs[i, 0] + g[1] * dirs[i, 1] + g[2] * dirs[i, 2]
                             + g[3])) / limit
                if robust == 0:
                    if abs(u) < 1.0:
                        t = 1.0 - u * u
                        w[i] = t * t
                else:
                    w[i] = 1.0 / (1.0 + u * u)
                if w[i] > 0.0:
                    kept += 1
            if kept < k:
                break
            g_old0, g_old1, g_old2, g_old3 = g[0], g[1], g[2], g[3]
            if not _weighted_fit(y, dirs, w, k, a, b, g):
                g[0], g[1], g[2], g[3] = g_old0, g_old1, g_old2, g_old3
                break
            steps = it + 1
            rho = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
            if rho <= 0.0:
                break
            mx, my, mz = g[0] / rho, g[1] / rho, g[2] / rho
            moved = mx * nx + my * ny + mz * nz
            nx, ny, nz = mx, my, mz
            if moved >= cos_tol:
                break
        used[p] = steps
        normals[p, 0], normals[p, 1], normals[p, 2] = nx, ny, nz
        # the final weights only keep lights facing the final normal
        sw = 0.0
        m00 = m01 = m02 = m11 = m12 = m22 = 0.0
        ss = s1 = s0 = 0.0
        r2 = 0.0
        good = 0
        for i in range(n):
            s = nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2]
            if s <= 0.0:
                w[i] = 0.0
            wi = w[i]
            if wi <= 0.0:
                continue
            if wi > inlier_weight:
                good += 1
            l0, l1, l2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
            sw += wi
            m00 += wi * l0 * l0
            m01 += wi * l0 * l1
            m02 += wi * l0 * l2
            m11 += wi * l1 * l1
            m12 += wi * l1 * l2
            m22 += wi * l2 * l2
            ss += wi * s * s
            s1 += wi * s
            e = y[i] - (rho * s + g[3])
            r2 += wi * e * e
        inliers[p] = good
        if sw > 0.0:
            eigen[p] = _smallest_eigenvalue(m00 / sw, m01 / sw, m02 / sw, m11 / sw, m12 / sw,
                                            m22 / sw)
            residual[p] = math.sqrt(r2 / sw) / rho if rho > 0.0 else 1.0
        else:
            eigen[p] = 0.0
            residual[p] = 1.0
        # albedo (and ambient) per channel given the normal: LS on [n.l, 1] or on n.l
        det = ss * sw - s1 * s1
        for ch in range(channels):
            sy = 0.0
            s0 = 0.0
            for i in range(n):
                wi = w[i]
                if wi <= 0.0:
                    continue
                s = nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2]
                v = colour[p, i, ch]
                sy += wi * s * v
                s0 += wi * v
            if fit_ambient and det > 1e-12 * max(ss * sw, 1e-30):
                albedo[p, ch] = (sw * sy - s1 * s0) / det
                ambient[p, ch] = (ss * s0 - s1 * sy) / det
            elif ss > 0.0:
                albedo[p, ch] = sy / ss
                ambient[p, ch] = 0.0
            else:
                albedo[p, ch] = 0.0
                ambient[p, ch] = 0.0


# ---------------------------------------------------------------------------------------------
# Photometric stereo
# ---------------------------------------------------------------------------------------------

def confidence_from(inliers: np.ndarray, eigen: np.ndarray, residual: np.ndarray,
                    config=None) -> np.ndarray:
    """Per-pixel confidence in [0, 1]: the product of three factors, each 1 when that evidence
    is ample (``Config.normals``):

    - inliers: ``(k - min_inliers + 1) / (full_inliers - min_inliers + 1)`` clipped to [0, 1],
      ``k`` the lights with a weight above ``inlier_weight`` (0 below ``min_inliers``);
    - conditioning: smallest eigenvalue of the weighted light matrix over
      ``condition_scale``, clipped (lights that span a plane leave the normal undetermined);
    - residual: ``1 / (1 + (r / residual_scale)^2)`` with ``r`` the weighted RMS residual over
      the albedo (a surface that is not Lambertian where it is used, e.g. a mirror).
    """
    cfg = (config or DEFAULTS).normals
    span = max(cfg.full_inliers - cfg.min_inliers + 1, 1)
    count = np.clip((inliers.astype(np.float32) - cfg.min_inliers + 1) / span, 0.0, 1.0)
    conditioning = np.clip(eigen / np.float32(cfg.condition_scale), 0.0, 1.0)
    fit = 1.0 / (1.0 + (residual / np.float32(cfg.residual_scale)) ** 2)
    return (count * conditioning * fit).astype(np.float32)


def photometric_stereo(images: np.ndarray, directions: np.ndarray, *,
                       exclude: np.ndarray | None = None, config=None,
                       pixels_per_chunk: int = 16384) -> PhotometricNormals:
    """Robust Lambertian photometric stereo per pixel (Woodham 1980; IRLS, Holland and Welsch
    1977), with its confidence.

    Per pixel, on the luminance ``I_i`` of the lights not in ``exclude``: a least-squares fit
    of ``I_i = g.l_i`` (``g = rho n``; with ``normals.fit_ambient`` also a constant ``a``, the
    light-independent term of shadowed pixels) without the brightest ``normals.initial_trim``
    of them, then ``normals.irls_iterations`` re-weightings:
    the lights with ``n.l <= 0`` for the current normal are left out, the rest weighted by
    Tukey's biweight (or Cauchy's) of their residual over ``c`` times a robust scale
    (1.4826 x the median absolute residual, at least ``normals.scale_floor`` of the albedo),
    until the normal moves by less than ``normals.irls_tolerance_deg``. Highlights, cast
    shadows the labels missed and penumbrae are outliers above or below the Lambertian value, so
    they lose their weight. The albedo of each channel is then the weighted least-squares fit
    given the normal (with its own ambient term when fitted).

    A pixel with fewer than ``max(min_inliers, unknowns)`` usable lights starts from all its
    lights (its confidence says how little that is worth).

    Parameters
    ----------
    images : (n, H, W, C) linear images (array-like indexable by light).
    directions : (n, 3) unit light directions.
    exclude : (n, H, W) bool, lights left out from the start (shadow and highlight labels);
        None: none.
    config : relume.config.Config (default :data:`relume.config.DEFAULTS`): ``normals``.
    pixels_per_chunk : pixels transposed to (pixel, light) order at a time (memory).

    Returns
    -------
    :class:`PhotometricNormals`.
    """
    cfg = (config or DEFAULTS).normals
    images = np.asarray(images, dtype=np.float32)
    if images.ndim == 3:
        images = images[..., None]
    n, height, width, channels = images.shape
    dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(dirs) != n:
        raise ValueError(f"{n} images but {len(dirs)} light directions")
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    if exclude is not None and exclude.shape != (n, height, width):
        raise ValueError(f"exclude has shape {exclude.shape}, expected {(n, height, width)}")
    total = height * width
    lum = luminance(images).reshape(n, total)
    flat = images.reshape(n, total, channels)
    flat_exclude = None if exclude is None else np.asarray(exclude, dtype=bool).reshape(n, total)
    normals = np.empty((total, 3), np.float32)
    albedo = np.empty((total, channels), np.float32)
    ambient = np.empty((total, channels), np.float32)
    weights = np.empty((n, total), np.float32)
    inliers = np.empty(total, np.int16)
    eigen = np.empty(total, np.float32)
    residual = np.empty(total, np.float32)
    used = np.empty(total, np.int32)
    for start in range(0, total, pixels_per_chunk):
        sl = slice(start, min(start + pixels_per_chunk, total))
        m = sl.stop - sl.start
        chunk_w = np.empty((m, n), np.float32)
        chunk_ex = (np.zeros((m, n), bool) if flat_exclude is None
                    else np.ascontiguousarray(flat_exclude[:, sl].T))
        _irls_pixels(np.ascontiguousarray(lum[:, sl].T), np.ascontiguousarray(
                         flat[:, sl].transpose(1, 0, 2)), chunk_ex, dirs,
                     bool(cfg.fit_ambient), _ROBUST_KINDS[cfg.robust],
                     float(cfg.tukey_c if cfg.robust == "tukey" else cfg.cauchy_c),
                     int(cfg.irls_iterations), math.radians(cfg.irls_tolerance_deg),
                     float(cfg.scale_floor), int(cfg.min_inliers), float(cfg.inlier_weight),
                     float(cfg.initial_trim),
                     normals[sl], albedo[sl], ambient[sl], chunk_w, inliers[sl], eigen[sl],
                     residual[sl], used[sl])
        weights[:, sl] = chunk_w.T
    confidence = confidence_from(inliers, eigen, residual, config)
    return PhotometricNormals(
        normals=normals.reshape(height, width, 3), albedo=albedo.reshape(height, width, channels),
        ambient=ambient.reshape(height, width, channels),
        confidence=confidence.reshape(height, width), weights=weights.reshape(n, height, width),
        rounds=1, iterations=int(used.max(initial=0)), inliers=inliers.reshape(height, width),
        smallest_eigenvalue=eigen.reshape(height, width),
        residual=residual.reshape(height, width))


# ---------------------------------------------------------------------------------------------
# Shadow labels from shading (issue 13, point 4)
# ---------------------------------------------------------------------------------------------

def shading_shadow_labels(images: np.ndarray, directions: np.ndarray, normals: np.ndarray,
                          albedo: np.ndarray, *, ambient: np.ndarray | None = None,
                          config=None) -> tuple[np.ndarray, np.ndarray]:
    """Shadow labels from the predicted unshadowed shading (issue 13 point 4; the automatic
    threshold the paper lists as its limitation, sections 4.2 and 9).

    For light ``i`` at a pixel with normal ``n``, albedo luminance ``rho`` and ambient
    luminance ``a``: **attached** shadow where ``n.l_i <= normals.attached_threshold``;
    **cast** shadow where the direct part of the measured luminance, ``I_i - a``, is below
    ``normals.cast_ratio`` times the predicted one, ``rho max(n.l_i, 0)`` (the prediction at
    least ``normals.min_direct``, so a pixel too dark to tell counts as shadow). The ratio is
    the share of the pixel that the light reaches: 0.4 calls a pixel shadowed when most of it
    is, with a margin for the fitting error (the renderer's truth is the majority of a pixel's
    samples, a tie lit). A highlight is brighter than predicted, so it is never a shadow here.

    Parameters
    ----------
    images : (n, H, W, C) linear images.
    directions : (n, 3) light directions.
    normals : (H, W, 3) unit normals; albedo : (H, W, C) Lambertian albedo;
    ambient : (H, W, C) light-independent term (None: zero).
    config : relume.config.Config (default :data:`relume.config.DEFAULTS`): ``normals``.

    Returns
    -------
    lit : (n, H, W) bool, True where directly lit.
    attached : (n, H, W) bool, True in attached shadow.
    """
    cfg = (config or DEFAULTS).normals
    images = np.asarray(images, dtype=np.float32)
    if images.ndim == 3:
        images = images[..., None]
    n, height, width = images.shape[:3]
    dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rho = luminance(np.asarray(albedo, np.float32))
    base = np.zeros((height, width), np.float32) if ambient is None else \
        luminance(np.asarray(ambient, np.float32))
    normals = np.asarray(normals, np.float32)
    lit = np.empty((n, height, width), bool)
    attached = np.empty((n, height, width), bool)
    for i in range(n):
        shade = normals @ dirs[i].astype(np.float32)
        attached[i] = shade <= cfg.attached_threshold
        predicted = np.maximum(rho * np.maximum(shade, 0.0), np.float32(cfg.min_direct))
        direct = luminance(images[i]) - base
        lit[i] = ~attached[i] & (direct >= np.float32(cfg.cast_ratio) * predicted)
    return lit, attached


# ---------------------------------------------------------------------------------------------
# Labels and normals together
# ---------------------------------------------------------------------------------------------

def paper_labels(field, config=None, segmentation=None, executor=None,
                 progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The paper's labels ``(lit, highlight)`` (section 4) that start :func:`estimate_normals`.

    ``segmentation`` (a :class:`relume.segmentation.Segmentation`) is used as it is. Else, by
    ``normals.initial_labels``: ``"segmentation"`` runs :func:`relume.segmentation.segment_field`
    (hole filling and the region growing on ``D``; 11.6 s on the 256x192 230-light analytic
    scene); ``"fast"`` grows the shadow maps on the photographs ``R`` instead of the
    hole-filled ``D`` (1.2 s there; a highlight can then label its neighbouring lights shadow,
    which only leaves more lights out of the first fit, and the shading labels repair it).
    """
    from relume.segmentation import highlight_masks, reference_image, segment_field, shadow_maps

    config = config or DEFAULTS
    if segmentation is None and config.normals.initial_labels == "segmentation":
        segmentation = segment_field(field, config, progress=progress, executor=executor)
    if segmentation is not None:
        return np.asarray(segmentation.lit, bool), np.asarray(segmentation.highlight_mask, bool)
    seg, shadows = config.segmentation, config.shadows
    reference = reference_image(field.images, seg.reference_quantile)
    highlight = highlight_masks(field.images, reference, **seg.mask_options())
    lit = shadow_maps(field.images, field.directions, f_lit=shadows.f_lit,
                      spacing_deg=shadows.f_lit_spacing_deg, quantile=seg.reference_quantile,
                      presmooth_sigma=shadows.presmooth_sigma, full_sphere=field.full_sphere,
                      cosine_prior=shadows.cosine_prior, level_quantile=shadows.level_quantile,
                      level_factor=shadows.level_factor)
    return lit, highlight


def estimate_normals(source, directions: np.ndarray | None = None, *, config=None,
                     initial_labels: tuple[np.ndarray, np.ndarray] | None = None,
                     segmentation=None, executor=None, progress: bool = False,
                     echo=None) -> tuple[PhotometricNormals, ShadowLabels]:
    """Normals, albedo and shadow labels that agree with each other (issue 13, points 1 and 4).

    Start from the paper's labels (section 4: ``initial_labels`` ``(lit, highlight)``, else
    :func:`paper_labels`), leave the shadowed and highlight lights out of
    :func:`photometric_stereo`, relabel the shadows by :func:`shading_shadow_labels`, and
    re-estimate, until the share of (light, pixel) exclusions that changed in a round is below
    ``normals.label_tolerance`` or after ``normals.max_rounds`` estimates. The highlight labels
    stay the paper's (the IRLS weights reject what they miss).

    Parameters
    ----------
    source : a :class:`relume.field.ReflectanceField`, or (n, H, W, C) images with
        ``directions``.
    directions : (n, 3) light directions when ``source`` is images.
    config : relume.config.Config (default :data:`relume.config.DEFAULTS`).
    initial_labels : ``(lit, highlight)`` (n, H, W) bool each, instead of the paper's.
    segmentation : a :class:`relume.segmentation.Segmentation` already made for ``source``.
    executor, progress : for the segmentation (``normals.initial_labels = "segmentation"``).
    echo : called with a line of progress per round (None: silent).

    Returns
    -------
    (:class:`PhotometricNormals` with ``rounds`` the estimates made, :class:`ShadowLabels`:
    the shading labels of the last normals, or the paper's when ``max_rounds`` is 1).
    """
    from relume.field import ReflectanceField

    config = config or DEFAULTS
    cfg = config.normals
    if isinstance(source, ReflectanceField):
        field_ = source
    else:
        if directions is None:
            raise ValueError("give the light directions with the images")
        field_ = ReflectanceField(np.asarray(source, np.float32), directions,
                                  [str(i) for i in range(len(directions))])
    images, dirs = field_.images, field_.directions
    if initial_labels is None:
        if echo is not None:
            echo("normals: the paper's labels")
        lit, highlight = paper_labels(field_, config, segmentation, executor, progress)
    else:
        lit, highlight = (np.asarray(a, bool) for a in initial_labels)
    exclude = ~lit | highlight
    labels = ShadowLabels(lit, None, highlight, [], "paper")
    result = None
    for round_ in range(1, cfg.max_rounds + 1):
        result = photometric_stereo(images, dirs, exclude=exclude, config=config)
        result.rounds = round_
        if round_ == cfg.max_rounds:
            break
        new_lit, attached = shading_shadow_labels(images, dirs, result.normals, result.albedo,
                                                  ambient=result.ambient, config=config)
        new_exclude = ~new_lit | highlight
        changed = float(np.mean(new_exclude != exclude))
        labels = ShadowLabels(new_lit, attached, highlight, labels.changed + [changed],
                              "shading")
        if echo is not None:
            echo(f"normals round {round_}: {100 * changed:.3f}% of the labels changed")
        exclude = new_exclude
        if changed < cfg.label_tolerance:
            break
    if labels.source == "shading" and result.rounds == cfg.max_rounds and cfg.max_rounds > 1:
        # the last estimate used the last labels; label once more so they match its normals
        new_lit, attached = shading_shadow_labels(images, dirs, result.normals, result.albedo,
                                                  ambient=result.ambient, config=config)
        changed = float(np.mean((~new_lit | highlight) != exclude))
        labels = ShadowLabels(new_lit, attached, highlight, labels.changed + [changed],
                              "shading")
    return result, labels


def unit_normals(model, config=None, progress: bool = False) -> np.ndarray | None:
    """Unit normals (H, W, 3) of a fitted model's measured capture (:func:`estimate_normals`),
    for an export's ``normals.jpg``; None when it has fewer than 3 lights.

    A model fitted tile by tile (:class:`relume.tiled_model.TiledSuperresModel`) is estimated
    tile by tile, on each tile's crop of the measured images, and the cores stitched
    (:meth:`~relume.tiled_model.TiledSuperresModel.map_tiles`): the whole capture never has to
    fit in memory (a 6 MP, 60-light capture held 7.9 GB and was still estimating after three
    minutes). Every step is per pixel but the labels' highlight components and the rounds'
    stopping test, which then see the crop: near a tile's border the normals may differ a
    little from a whole-image estimate. ``progress`` counts the tiles on a terminal (log lines
    elsewhere)."""
    if model.n_measured < 3:
        return None
    if hasattr(model, "map_tiles"):
        return model.map_tiles(_CropNormals(config), model.shape[:2] + (3,),
                               progress=progress, desc="normals")
    return estimate_normals(model.measured_field(), config=config)[0].normals


class _CropNormals:
    """:func:`estimate_normals` of one tile model's crop (a picklable task of
    :meth:`relume.tiled_model.TiledSuperresModel.map_tiles`)."""

    def __init__(self, config) -> None:
        self.config = config

    def __call__(self, tile_model) -> np.ndarray:
        from relume.field import ReflectanceField

        measured = tile_model.measured_field()
        crop = ReflectanceField(np.asarray(measured.images[:], np.float32),
                                measured.directions, measured.names,
                                metadata={"full_sphere": measured.full_sphere})
        return estimate_normals(crop, config=self.config)[0].normals


# ---------------------------------------------------------------------------------------------
# Writing (``relume normals``)
# ---------------------------------------------------------------------------------------------

def normals_to_rgb(normals: np.ndarray) -> np.ndarray:
    """The usual normal-map colours ``(n + 1) / 2`` in [0, 1] (OpenGL convention: y up, so
    green is up), float32 (H, W, 3)."""
    return np.clip((np.asarray(normals, np.float32) + 1.0) * 0.5, 0.0, 1.0)


def rgb_to_normals(rgb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normals_to_rgb` (renormalised to unit length)."""
    n = np.asarray(rgb, np.float32) * 2.0 - 1.0
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


#: What ``relume normals`` writes into its output folder.
NORMAL_FILES = ("normals.png", "normals.exr", "albedo.png", "albedo.exr", "confidence.png",
                "normals.json")


def write_normals(result: PhotometricNormals, labels: ShadowLabels | None, outdir,
                  config=None, extra: dict | None = None) -> None:
    """Write :data:`NORMAL_FILES` into the folder ``outdir``, atomically (the folder appears
    complete or not at all, an existing one is replaced; :class:`relume.capture.atomic_directory`).

    ``normals.png``: 16-bit ``(n + 1) / 2``, OpenGL convention (green up); ``normals.exr``:
    float32 normals; ``albedo.png`` (16-bit sRGB) and ``albedo.exr`` (linear float32);
    ``confidence.png``: 16-bit grey, 0-1 linear; ``normals.json``: the configuration, the rounds,
    the label changes per round, the mean confidence and ``extra`` (e.g. timing).
    """
    import json
    from pathlib import Path

    from relume.capture import atomic_directory
    from relume.imageio import write_image

    config = config or DEFAULTS
    summary = {"rounds": int(result.rounds), "irls_iterations": int(result.iterations),
               "label_changes": [] if labels is None else [float(c) for c in labels.changed],
               "mean_confidence": float(np.mean(result.confidence)),
               "convention": "x right, y up, z towards the camera; png = (n + 1) / 2",
               **(extra or {}), "config": config.to_dict()}
    with atomic_directory(outdir) as tmp:
        tmp = Path(tmp)
        write_image(tmp / "normals.png", normals_to_rgb(result.normals), encoding="linear",
                    temp_dir=tmp)
        write_image(tmp / "normals.exr", result.normals, temp_dir=tmp)
        write_image(tmp / "albedo.png", result.albedo, encoding="srgb", temp_dir=tmp)
        write_image(tmp / "albedo.exr", result.albedo, temp_dir=tmp)
        write_image(tmp / "confidence.png", result.confidence, encoding="linear", temp_dir=tmp)
        (tmp / "normals.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")

