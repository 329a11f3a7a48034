"""Image synthesis for intermediate light directions (paper section 6; METHOD.md "Synthesis").

For a target direction ``k`` of the upsampled set the image is made in three steps:

1. **Reconstruction based on shadow maps** (paper 6.1, :func:`reconstruct`). Blurred shadow
   maps ``Sbar`` (the mean of the binary shadow maps of the 10 nearest directions of the
   upsampled set, :func:`blurred_shadows`) say how lit pixel ``(x, y)`` is at ``k`` and in
   which state the measured corners ``a, b, c`` of ``k``'s triangle observed it. Two
   hypotheses are built per pixel, ``R_lit`` and ``R_shadowed``: barycentric interpolation of
   the highlight-free images ``D`` where all corners reliably saw the pixel in that state, else
   a robust two-band spherical-harmonic fit to the nearby measured samples observed in that
   state, evaluated at ``k``. They are mixed as ``Sbar_k R_lit + (1 - Sbar_k) R_shadowed``.
2. **Regularisation with image-based priors** (paper 6.2, :func:`regularise`): Wexler-style
   iterations over the uncertain pixels (extrapolated, or ``0 < Sbar_k < 1``) with windows
   matched up to an intensity scale in the ``D`` of neighbouring measured directions.
3. **Highlights**: the warped highlight layer ``H_k`` of the upsampled maps is added
   (:func:`synthesise`).

Where the capture shows that its shadow maps are precise (:func:`sharp_shadow_trust`, our
addition), ``Sbar_k`` leans towards the target's own binary map ``S_k``
(:func:`target_shadow`), which keeps hard shadow edges hard.

The 10 of the blur is the paper's number for its density (two subdivision levels, ~15
upsampled directions per measured one): it covers about two thirds of a measured triangle.
With one level (~4 per measured direction) the same extent is ~3 neighbours; 10 then blurs
over 2-3 measured spacings and loses most of the benefit (measured on the analytic scene).

Everything is per image, arrays in and arrays out; the per-pixel work (the SH fits) is a numba
kernel over the pixels that need it, the patch search is :mod:`relume.patches`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from relume.color import LUMINANCE_WEIGHTS
from relume.config import DEFAULTS
from relume.executor import may_launch_parallel_kernels
from relume.patches import NNF, patchmatch, vote
from relume.sphere import DROP_BELOW, nearest_directions, normalize, real_sh

__all__ = [
    "Reconstruction",
    "blur_neighbours",
    "blurred_shadow",
    "blurred_shadows",
    "interpolate",
    "measured_blurred_shadows",
    "prior_sources",
    "reconstruct",
    "regularise",
    "SynthesisParts",
    "SynthesisStats",
    "sh_extrapolate",
    "sharp_shadow_trust",
    "synthesise",
    "synthesise_parts",
    "target_shadow",
]

#: Robust weight functions of the IRLS fit (kernel codes).
_ROBUST = {"huber": 0, "tukey": 1, "none": 2}
#: The defaults: the configuration's ``synthesis`` and ``priors`` sections.
_SYNTH, _PRIORS = DEFAULTS.synthesis, DEFAULTS.priors


# ---------------------------------------------------------------------------------------------
# Blurred shadow maps (paper 6.1)
# ---------------------------------------------------------------------------------------------

def blur_neighbours(directions: np.ndarray, queries: np.ndarray,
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
    """
    d = normalize(directions)
    k = min(int(neighbours), len(d))
    if k < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    _, idx = cKDTree(d).query(normalize(np.atleast_2d(queries)), k=k)
    return np.asarray(idx, dtype=np.int64).reshape(-1, k)


def _mean_of_maps(maps, nearest: np.ndarray) -> np.ndarray:
    """Mean of the binary shadow maps ``nearest`` (k,) of ``maps``, as (H, W) float32."""
    lit = maps.lit_all(np.asarray(nearest))
    return (lit.sum(axis=0, dtype=np.uint16) / np.float32(len(nearest))).astype(np.float32)


def blurred_shadows(maps, queries, neighbours: int = _SYNTH.shadow_blur_neighbours,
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
    """
    if nearest is None:
        q = np.asarray(queries)
        query_dirs = maps.directions[q] if q.dtype.kind in "iu" else q
        nearest = blur_neighbours(maps.directions, query_dirs, neighbours)
    h, w = maps.image_shape[:2]
    out = np.empty((len(nearest), h, w), dtype=np.float32)
    for i, row in enumerate(nearest):
        out[i] = _mean_of_maps(maps, row)
    return out


def blurred_shadow(maps, direction_or_index,
                   neighbours: int = _SYNTH.shadow_blur_neighbours) -> np.ndarray:
    """Blurred shadow map ``Sbar`` of one direction (index into ``maps`` or a (3,) vector).

    See :func:`blurred_shadows`. Returns (H, W) float32.
    """
    q = np.asarray(direction_or_index)
    query = q.reshape(1) if q.ndim == 0 else q.reshape(1, 3)
    return blurred_shadows(maps, query, neighbours)[0]


def target_shadow(maps, index: int, neighbours: int = _SYNTH.shadow_blur_neighbours
                  ) -> np.ndarray:
    """``Sbar_k`` of upsampled direction ``index``: the blurred map, and where
    ``maps.shadow_trust`` (:func:`sharp_shadow_trust`) trusts the capture's shadow maps,
    ``T S_k + (1 - T) Sbar_k`` with ``S_k`` the direction's own binary map. (H, W) float32."""
    blurred = blurred_shadow(maps, index, neighbours)
    if maps.shadow_trust is None:
        return blurred
    own = maps.lit(index).astype(np.float32)
    return (maps.shadow_trust * own + (1.0 - maps.shadow_trust) * blurred).astype(np.float32)


def measured_blurred_shadows(maps, neighbours: int = _SYNTH.shadow_blur_neighbours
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
    """
    return blurred_shadows(maps, np.arange(maps.n_measured), neighbours)


# ---------------------------------------------------------------------------------------------
# Robust two-band SH fit (numba)
# ---------------------------------------------------------------------------------------------

@njit(cache=True)
def _solve4(a, b, out, m, r):  # pragma: no cover - numba
    """Solve the symmetric 4x4 system ``a x = b`` (b: (4, C)) by Gaussian elimination with
    partial pivoting, into ``out``; False if a pivot is (relatively) tiny. ``m`` (4, 4) and
    ``r`` (4, C) are scratch buffers (no allocation in the per-pixel loop)."""
    m[:, :] = a
    r[:, :] = b
    n, c = r.shape
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(m[i, i]))
    if scale <= 0.0:
        return False
    for col in range(n):
        piv = col
        for row in range(col + 1, n):
            if abs(m[row, col]) > abs(m[piv, col]):
                piv = row
        if abs(m[piv, col]) <= 1e-12 * scale:
            return False
        if piv != col:
            for j in range(n):
                m[col, j], m[piv, j] = m[piv, j], m[col, j]
            for j in range(c):
                r[col, j], r[piv, j] = r[piv, j], r[col, j]
        for row in range(col + 1, n):
            f = m[row, col] / m[col, col]
            for j in range(col, n):
                m[row, j] -= f * m[col, j]
            for j in range(c):
                r[row, j] -= f * r[col, j]
    for col in range(n - 1, -1, -1):
        for j in range(c):
            s = r[col, j]
            for k in range(col + 1, n):
                s -= m[col, k] * out[k, j]
            out[col, j] = s / m[col, col]
    return True


@njit(cache=True)
def _weighted_median(x, weights, n, order):  # pragma: no cover - numba
    """Weighted median of ``x[:n]`` (insertion sort of indices into ``order``; n ~ 20)."""
    total = 0.0
    for i in range(n):
        total += weights[i]
        j = i - 1
        while j >= 0 and x[order[j]] > x[i]:
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = i
    acc = 0.0
    for i in range(n):
        acc += weights[order[i]]
        if acc >= 0.5 * total:
            return x[order[i]]
    return x[order[n - 1]]


@njit(cache=True)
def _fit_pixel(p, cand, basis, basis_k, proximity, diffuse, sbar, lit_state, min_weight,
               min_samples, iterations, robust, lum, max_gain, tuning, out, yy, vv, prior, rw,
               resid, order, a, b, coef, top, work_a, work_b):  # pragma: no cover - numba
    """The fit of one pixel ``p`` (see :func:`_sh_fit_kernel`); returns the code, writes
    ``out`` (C,). ``tuning`` is ``(huber_k, tukey_c, slope_ridge, spread_limit,
    irls_tolerance)``; the arguments after it are scratch buffers."""
    huber_k, tukey_c, slope_ridge, spread_limit, irls_tolerance = tuning
    n_cand = cand.shape[0]
    channels = diffuse.shape[2]
    count = 0
    for j in range(n_cand):             # select and gather the samples seen in the state
        s = sbar[cand[j], p]
        w = s if lit_state else 1.0 - s
        if w > min_weight:
            for u in range(4):
                yy[count, u] = basis[j, u]
            for c in range(channels):
                vv[count, c] = diffuse[cand[j], p, c]
            prior[count] = w * proximity[j]
            rw[count] = 1.0
            count += 1
    if count == 0:
        return 0
    if count < min_samples:             # too few for 4 coefficients: band 0 only (a constant)
        total = 0.0
        for i in range(count):
            total += prior[i]
        for c in range(channels):
            v = 0.0
            for i in range(count):
                v += prior[i] * vv[i, c]
            out[c] = max(v / total, 0.0)
        return 1
    mean_lum = 0.0
    for c in range(channels):
        top[c] = 0.0
    for i in range(count):
        v = 0.0
        for c in range(channels):
            top[c] = max(top[c], vv[i, c])
            v += lum[c] * vv[i, c]
        mean_lum += abs(v)
    floor = 1e-3 * mean_lum / count + 1e-9      # robust scale floor: exact data has MAD 0
    solved = False
    for it in range(iterations + 1):
        a[:, :] = 0.0
        b[:, :] = 0.0
        effective = 0
        for i in range(count):
            w = prior[i] * rw[i]
            if w <= 0.0:
                continue
            effective += 1
            for u in range(4):
                yu = yy[i, u] * w
                for v in range(4):
                    a[u, v] += yu * yy[i, v]
                for c in range(channels):
                    b[u, c] += yu * vv[i, c]
        if effective < 4:
            break
        # ridge on the band-1 (slope) coefficients only: a well-spread sample set barely
        # feels it, but a degenerate one (a single ring of lights: z constant) no longer
        # extrapolates a wild slope across elevations; it falls back to the ring's level
        # (applied per slope axis in proportion to how degenerate the samples are along it:
        # their weighted variance in that coordinate against spread_limit ** 2; zero for any
        # set that spreads, so exact SH data is still reproduced exactly)
        a00 = a[0, 0] + 1e-30
        for u in range(1, 4):
            centred = a[u, u] - a[0, u] * a[0, u] / a00
            variance = centred / a00 * (0.28209479 / 0.48860251) ** 2   # in direction units
            degenerate = max(0.0, 1.0 - variance / (spread_limit * spread_limit))
            a[u, u] += slope_ridge * a00 * degenerate + 1e-9 * a00
        a[0, 0] += 1e-9 * a00
        if not _solve4(a, b, coef, work_a, work_b):
            break
        solved = True
        if it == iterations or robust == 2:
            break
        for i in range(count):          # luminance residuals -> weights shared by channels
            r = 0.0
            for c in range(channels):
                pred = 0.0
                for u in range(4):
                    pred += yy[i, u] * coef[u, c]
                r += lum[c] * (vv[i, c] - pred)
            resid[i] = abs(r)
        sigma = max(1.4826 * _weighted_median(resid, prior, count, order), floor)
        tukey = robust == 1 and it > 0  # Tukey after one Huber step (it needs a good start)
        change = 0.0
        for i in range(count):
            r = resid[i]
            if tukey:
                t = r / (tukey_c * sigma)
                new = (1.0 - t * t) ** 2 if t < 1.0 else 0.0
            else:
                lim = huber_k * sigma
                new = 1.0 if r <= lim else lim / r
            change = max(change, abs(new - rw[i]))
            rw[i] = new
        if it > 0 and change < irls_tolerance:
            break                       # the weights (hence the next solve) no longer move
    if not solved:
        return 0
    for c in range(channels):
        v = 0.0
        for u in range(4):
            v += basis_k[u] * coef[u, c]
        out[c] = min(max(v, 0.0), max_gain * top[c])
    return 2


_CHUNK = 512  # pixels per parallel work item of the SH fit


@njit(cache=True, parallel=True, nogil=True)
def _sh_fit_kernel(pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state, min_weight,
                   min_samples, iterations, robust, lum, max_gain, tuning, values,
                   ok):  # pragma: no cover - numba
    """Per pixel of ``pixels``: robust weighted least squares of the 4 two-band SH
    coefficients to the samples ``cand`` seen in the wanted state, evaluated at ``k``.

    diffuse (n, P, C), sbar (n, P); basis (J, 4) SH of the candidate directions, basis_k (4,).
    Writes values (Q, C) and ok (Q,): 2 = two-band fit, 1 = fewer than ``min_samples``
    samples, their weighted mean (band 0 only), 0 = no sample or a singular system. Chunks of
    pixels run in parallel, each with its own scratch buffers.
    """
    for chunk in prange((pixels.shape[0] + _CHUNK - 1) // _CHUNK):
        _sh_fit_chunk(chunk, pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                      min_weight, min_samples, iterations, robust, lum, max_gain, tuning, values,
                      ok)


@njit(cache=True, nogil=True)
def _sh_fit_kernel_serial(pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                          min_weight, min_samples, iterations, robust, lum, max_gain, tuning,
                          values, ok):  # pragma: no cover - numba
    """:func:`_sh_fit_kernel` chunk after chunk in the calling thread (the same numbers), for
    worker threads: numba's workqueue layer aborts when two threads launch parallel kernels."""
    for chunk in range((pixels.shape[0] + _CHUNK - 1) // _CHUNK):
        _sh_fit_chunk(chunk, pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                      min_weight, min_samples, iterations, robust, lum, max_gain, tuning, values,
                      ok)


@njit(cache=True, nogil=True)
def _sh_fit_chunk(chunk, pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                  min_weight, min_samples, iterations, robust, lum, max_gain, tuning, values,
                  ok):  # pragma: no cover - numba
    """Pixels ``chunk * _CHUNK`` to ``(chunk + 1) * _CHUNK`` of :func:`_sh_fit_kernel`, with
    their own scratch buffers."""
    n_cand = cand.shape[0]
    channels = diffuse.shape[2]
    yy = np.empty((n_cand, 4))
    vv = np.empty((n_cand, channels))
    prior = np.empty(n_cand)
    rw = np.empty(n_cand)
    resid = np.empty(n_cand)
    order = np.empty(n_cand, np.int64)
    a = np.empty((4, 4))
    b = np.empty((4, channels))
    coef = np.zeros((4, channels))
    top = np.empty(channels)
    out = np.zeros(channels)
    work_a = np.empty((4, 4))
    work_b = np.empty((4, channels))
    for q in range(chunk * _CHUNK, min((chunk + 1) * _CHUNK, pixels.shape[0])):
        code = _fit_pixel(pixels[q], cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                          min_weight, min_samples, iterations, robust, lum, max_gain, tuning,
                          out, yy, vv, prior, rw, resid, order, a, b, coef, top, work_a,
                          work_b)
        ok[q] = code
        if code > 0:
            for c in range(channels):
                values[q, c] = out[c]


def _luminance_weights(channels: int) -> np.ndarray:
    if channels == 3:
        return LUMINANCE_WEIGHTS.astype(np.float64)
    return np.full(channels, 1.0 / channels)


def sh_extrapolate(direction: np.ndarray, pixels: np.ndarray, diffuse: np.ndarray,
                   sbar_measured: np.ndarray, measured_directions: np.ndarray, lit_state: bool,
                   sh_neighbours: int = _SYNTH.sh_neighbours,
                   min_samples: int = _SYNTH.min_samples, min_weight: float = _SYNTH.min_weight,
                   robust: str = _SYNTH.robust, irls_iterations: int = _SYNTH.irls_iterations,
                   max_gain: float = _SYNTH.max_gain, bandwidth: float | None = _SYNTH.bandwidth,
                   huber_k: float = _SYNTH.huber_k, tukey_c: float = _SYNTH.tukey_c,
                   slope_ridge: float = _SYNTH.slope_ridge,
                   spread_limit: float = _SYNTH.spread_limit,
                   irls_tolerance: float = _SYNTH.irls_tolerance
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Robust two-band SH extrapolation of one hypothesis at ``direction`` (paper 6.1 case 3).

    Sample selection (METHOD.md: "nearby measured directions observed in that state"): the
    ``sh_neighbours`` measured directions nearest to ``direction``; per pixel, sample ``j`` has
    the prior weight ``w_j = Sbar_j`` for the lit hypothesis and ``1 - Sbar_j`` for the
    shadowed one, and only samples with ``w_j > min_weight`` enter the fit, with the weight
    ``w_j exp(-(theta_j / theta_s)^2)``: ``theta_j`` is the angle to ``k`` and ``theta_s`` is
    ``bandwidth`` times the angle of the ``min_samples``-th nearest candidate, so the fit stays
    local whatever the light spacing (on the 50-light analytic test scene this gains ~0.4 dB
    at shadow boundaries over unweighted samples; ``bandwidth=None`` switches it off).

    The model is the two-band real SH (4 coefficients: a constant and the three linear terms,
    which is exact for a lit Lambertian point and for a constant shadowed one), fitted by
    weighted least squares and then IRLS: residuals are taken on luminance, their scale is the
    MAD (``1.4826`` times the weighted median of ``|r|``, floored at 1e-3 of the mean sample
    luminance so that exact data stays solvable), and the robust weights, shared by all
    channels (one 4x4 normal system per pixel and IRLS step, three right-hand sides), are
    Huber's (``k = 1.345``) or, for ``robust="tukey"``, one Huber step followed by Tukey's
    biweight (``c = 4.685``, which rejects gross outliers such as misclassified samples
    completely).

    The value is clamped to ``[0, max_gain * max(sample)]`` per channel: radiance is never
    negative, and the cap stops a badly conditioned extrapolation from running away.

    Parameters
    ----------
    direction : (3,) target direction ``k``.
    pixels : (Q,) flat pixel indices to fit.
    diffuse : (n, H, W, C) highlight-free measured images ``D``.
    sbar_measured : (n, H, W) their blurred shadow maps.
    measured_directions : (n, 3).
    lit_state : True for ``R_lit``, False for ``R_shadowed``.
    sh_neighbours : candidate samples (METHOD.md: 12-20; default 16).
    min_samples : fewer selected samples than this: no fit (default 6 for 4 unknowns).
    min_weight : prior weight a sample needs to be selected (default 0.5).
    robust : "tukey" (default), "huber" or "none".
    irls_iterations : IRLS re-weighting steps after the first solve (default 5).
    max_gain : upper clamp relative to the brightest selected sample (default 2).
    bandwidth : angular fall-off of the sample weights, see above (default 1; None: none).
    huber_k, tukey_c : tuning constants of the Huber and Tukey weights, in robust standard
        deviations (defaults 1.345 and 4.685: 95 % efficiency under Gaussian noise).
    slope_ridge : relative ridge on the band-1 coefficients of a degenerate sample set
        (default 1e-2).
    spread_limit : standard deviation of the sample directions (per axis) below which the
        slope along that axis counts as unknown and the ridge applies (default 0.02).
    irls_tolerance : IRLS stops once no robust weight moves by more than this (default 1e-3).

    With fewer than ``min_samples`` (but at least one) selected samples only band 0 is fitted:
    the prior-weighted mean of the samples.

    Returns
    -------
    values (Q, C) float32 and code (Q,) int8: 2 two-band fit, 1 band-0 fit (too few samples),
    0 nothing (no sample in that state, or a singular system; value 0).
    """
    if robust not in _ROBUST:
        raise ValueError(f"robust must be one of {sorted(_ROBUST)}, got {robust!r}")
    n, h, w, c = diffuse.shape
    pixels = np.ascontiguousarray(pixels, dtype=np.int64)
    values = np.zeros((len(pixels), c), dtype=np.float64)
    ok = np.zeros(len(pixels), dtype=np.int8)
    if len(pixels) == 0:
        return values.astype(np.float32), ok
    angles, cand = nearest_directions(measured_directions, direction, min(int(sh_neighbours), n))
    cand = np.ascontiguousarray(cand[0], dtype=np.int64)
    angles = angles[0]
    if bandwidth is None:
        proximity = np.ones(len(cand))
    else:
        scale = bandwidth * max(angles[min(int(min_samples), len(angles)) - 1], 1e-6)
        proximity = np.exp(-(angles / scale) ** 2)
    basis = np.ascontiguousarray(real_sh(measured_directions[cand], 2))
    basis_k = np.ascontiguousarray(real_sh(direction, 2)[0])
    kernel = _sh_fit_kernel if may_launch_parallel_kernels() else _sh_fit_kernel_serial
    kernel(pixels, cand, basis, basis_k, proximity, diffuse.reshape(n, h * w, c),
           sbar_measured.reshape(n, h * w), bool(lit_state), float(min_weight),
           int(min_samples), int(irls_iterations), _ROBUST[robust], _luminance_weights(c),
           float(max_gain), (float(huber_k), float(tukey_c), float(slope_ridge),
                             float(spread_limit), float(irls_tolerance)), values, ok)
    return values.astype(np.float32), ok


# ---------------------------------------------------------------------------------------------
# Reconstruction based on shadow maps (paper 6.1)
# ---------------------------------------------------------------------------------------------

@dataclass
class Reconstruction:
    """The diffuse reconstruction ``R_reco`` of one target (paper 6.1).

    Attributes
    ----------
    image : (H, W, C) float32, ``Sbar_k R_lit + (1 - Sbar_k) R_shadowed``.
    lit_part, shadow_part : (H, W, C) float32, the hypotheses ``R_lit`` and ``R_shadowed``
        (0 where the hypothesis has no weight and was not computed).
    extrapolated : (H, W) bool, a hypothesis with weight came from the SH fit.
    uncertain : (H, W) bool, ``extrapolated`` or ``0 < Sbar_k < 1`` or a fallback: the pixels
        the image-based priors regularise (paper 6.2).
    fallback : (H, W) bool, a hypothesis with weight needed the SH fit but had too few samples
        and took the other hypothesis or plain barycentric interpolation instead.
    """

    image: np.ndarray
    lit_part: np.ndarray
    shadow_part: np.ndarray
    extrapolated: np.ndarray
    uncertain: np.ndarray
    fallback: np.ndarray


def interpolate(images: np.ndarray, corners: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Barycentric interpolation ``sum_i w_i images[corner_i]`` (H, W, C) float32 (paper 6.1:
    the interpolation of ``D`` where every corner saw a pixel in the same state; the relit
    field on a triangulation, METHOD.md "Output and relighting").

    Parameters
    ----------
    images : (n, H, W, C) array, or any mapping from a corner index to its (H, W, C) image.
    corners : (k,) int, the corners.
    weights : (k,) their weights; corners of weight at most ``DROP_BELOW`` are skipped.

    Returns
    -------
    (H, W, C) float32, accumulated in float32 in the order of ``corners``.
    """
    out = None
    for i, wi in zip(corners, weights):
        if wi <= DROP_BELOW:
            continue
        term = np.float32(wi) * images[int(i)]
        out = term if out is None else out + term
    if out is None:   # no corner has weight (below a dome's horizon): black
        if len(corners) == 0:
            raise ValueError("interpolate needs at least one corner")
        return np.zeros(np.shape(images[int(corners[0])]), np.float32)
    return out.astype(np.float32, copy=False)


def _restricted(diffuse, corners, weights, sbar_c, lit_state, min_weight, pixels):
    """Barycentric interpolation at the flat ``pixels`` over the corners observed in the state
    only (their Sbar above ``min_weight`` for lit, below ``1 - min_weight`` for shadowed),
    weights renormalised; returns the values (Q, C) and where at least one corner qualifies."""
    n, c = diffuse.shape[0], diffuse.shape[-1]
    sbar_q = sbar_c.reshape(len(corners), -1)[:, pixels]
    in_state = sbar_q > min_weight if lit_state else sbar_q < 1.0 - min_weight
    wk = weights[:, None] * in_state
    total = wk.sum(axis=0)
    has = total > 0
    wk = np.divide(wk, total, out=np.zeros_like(wk), where=has).astype(np.float32)
    samples = diffuse.reshape(n, -1, c)[np.asarray(corners)[:, None], pixels[None, :]]
    return np.einsum("kq,kqc->qc", wk, samples), has


def _hypothesis(lit_state: bool, needed: np.ndarray, reliable: np.ndarray, interp: np.ndarray,
                corners, weights, sbar_c, direction, diffuse, sbar_measured,
                measured_directions, fit_options):
    """One hypothesis (paper 6.1 cases 1-3) where it is ``needed``: interpolation where the
    corners reliably agree with the state, else the two-band SH fit; where the fit has too few
    samples, the interpolation over the corners seen in that state, else the band-0 fit.

    Returns the part, and (H, W) masks of the pixels that have a value (``done``), that came
    from a fit (``extrapolated``) and that lacked samples for the two-band fit (``short``)."""
    part = np.zeros_like(interp)
    direct = needed & reliable
    np.copyto(part, interp, where=direct[..., None])
    todo = np.flatnonzero(needed & ~reliable)
    values, code = sh_extrapolate(direction, todo, diffuse, sbar_measured, measured_directions,
                                  lit_state, **fit_options)
    two_band = code == 2
    short = todo[~two_band]
    restricted, has = _restricted(diffuse, corners, weights, sbar_c, lit_state,
                                  fit_options["min_weight"], short)
    band0 = ~has & (code[~two_band] == 1)
    flat = part.reshape(-1, part.shape[-1])
    flat[todo[two_band]] = values[two_band]
    flat[short[has]] = restricted[has]
    flat[short[band0]] = values[~two_band][band0]
    fitted = np.concatenate([todo[two_band], short[band0]])
    done, extrapolated, short_mask = (np.zeros(needed.size, bool) for _ in range(3))
    done[fitted] = True
    done[short[has]] = True
    extrapolated[fitted] = True
    short_mask[short] = True
    shape = needed.shape
    return (part, direct | done.reshape(shape), extrapolated.reshape(shape),
            short_mask.reshape(shape))


def _fall_back(part, missing, other, other_done, interp) -> None:
    """Fill the pixels of a hypothesis that could not be fitted (too few samples), in place:
    with the other hypothesis where it has a value (the data nearby say nothing about this
    state, so the mix renormalises onto the state that was observed), else with plain
    barycentric interpolation."""
    use_other = missing & other_done
    part[use_other] = other[use_other]
    rest = missing & ~other_done
    part[rest] = interp[rest]


def reconstruct(direction: np.ndarray, triangle: np.ndarray, weights: np.ndarray,
                sbar_k: np.ndarray, sbar_measured: np.ndarray, diffuse: np.ndarray,
                measured_directions: np.ndarray, sh_neighbours: int = _SYNTH.sh_neighbours,
                min_samples: int = _SYNTH.min_samples, min_weight: float = _SYNTH.min_weight,
                robust: str = _SYNTH.robust, irls_iterations: int = _SYNTH.irls_iterations,
                max_gain: float = _SYNTH.max_gain, bandwidth: float | None = _SYNTH.bandwidth,
                huber_k: float = _SYNTH.huber_k, tukey_c: float = _SYNTH.tukey_c,
                slope_ridge: float = _SYNTH.slope_ridge, spread_limit: float = _SYNTH.spread_limit,
                irls_tolerance: float = _SYNTH.irls_tolerance) -> Reconstruction:
    """Reconstruction based on shadow maps, ``R_reco`` (paper 6.1; METHOD.md "Synthesis").

    Per pixel and per hypothesis (lit, shadowed), computed only where it has weight
    (``Sbar_k > 0`` for lit, ``Sbar_k < 1`` for shadowed):

    * all corners ``a, b, c`` (those with weight > 1e-6) reliably in that state (``Sbar == 1``
      for lit, ``== 0`` for shadowed): barycentric interpolation of ``D``;
    * otherwise a robust two-band SH fit to nearby measured samples observed in that state,
      evaluated at ``k`` (:func:`sh_extrapolate`, where the choices are documented);
    * too few samples for the fit: the other hypothesis where it has a value, else plain
      barycentric interpolation of ``D`` (flagged in ``fallback``); never NaN.

    Then ``R_reco = Sbar_k R_lit + (1 - Sbar_k) R_shadowed``. A target with all-zero weights
    (below a dome's horizon) has no information and reconstructs to black.

    Parameters
    ----------
    direction : (3,) the target direction ``k``.
    triangle : (3,) int, measured directions of the triangle containing ``k``.
    weights : (3,) its barycentric weights.
    sbar_k : (H, W) blurred shadow map of ``k`` (:func:`blurred_shadow`).
    sbar_measured : (n, H, W) blurred shadow maps of the measured directions.
    diffuse : (n, H, W, C) highlight-free measured images ``D``.
    measured_directions : (n, 3).
    sh_neighbours, min_samples, min_weight, robust, irls_iterations, max_gain, bandwidth,
    huber_k, tukey_c, slope_ridge, spread_limit, irls_tolerance :
        the SH fit, see :func:`sh_extrapolate` (defaults: the configuration's ``synthesis``).

    Returns
    -------
    Reconstruction
    """
    diffuse = np.asarray(diffuse, dtype=np.float32)
    sbar_k = np.asarray(sbar_k, dtype=np.float32)
    weights = np.asarray(weights, dtype=np.float64)
    keep = weights > DROP_BELOW
    corners = np.asarray(triangle)[keep]
    w = weights[keep]
    h, wd, c = diffuse.shape[1:]
    if len(corners) == 0:
        zero = np.zeros((h, wd, c), np.float32)
        none = np.zeros((h, wd), bool)
        return Reconstruction(zero, zero.copy(), zero.copy(), none, none.copy(), none.copy())
    w = w / w.sum()
    interp = interpolate(diffuse, corners, w)
    sbar_c = sbar_measured[corners]
    fit_options = dict(sh_neighbours=sh_neighbours, min_samples=min_samples,
                       min_weight=min_weight, robust=robust, irls_iterations=irls_iterations,
                       max_gain=max_gain, bandwidth=bandwidth, huber_k=huber_k, tukey_c=tukey_c,
                       slope_ridge=slope_ridge, spread_limit=spread_limit,
                       irls_tolerance=irls_tolerance)
    direction = normalize(np.asarray(direction, dtype=np.float64))
    common = (direction, diffuse, sbar_measured, measured_directions, fit_options)
    need_lit, need_sh = sbar_k > 0, sbar_k < 1
    lit_part, done_lit, ext_lit, short_lit = _hypothesis(
        True, need_lit, np.all(sbar_c >= 1.0, axis=0), interp, corners, w, sbar_c, *common)
    shadow_part, done_sh, ext_sh, short_sh = _hypothesis(
        False, need_sh, np.all(sbar_c <= 0.0, axis=0), interp, corners, w, sbar_c, *common)
    fallback = short_lit | short_sh
    _fall_back(lit_part, need_lit & ~done_lit, shadow_part, done_sh, interp)
    _fall_back(shadow_part, need_sh & ~done_sh, lit_part, done_lit, interp)
    s = sbar_k[..., None]
    image = (s * lit_part + (1.0 - s) * shadow_part).astype(np.float32)
    extrapolated = ext_lit | ext_sh
    uncertain = extrapolated | fallback | ((sbar_k > 0) & (sbar_k < 1))
    return Reconstruction(image, lit_part, shadow_part, extrapolated, uncertain, fallback)


# ---------------------------------------------------------------------------------------------
# Regularisation with image-based priors (paper 6.2)
# ---------------------------------------------------------------------------------------------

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


def regularise(estimate: np.ndarray, uncertain: np.ndarray, diffuse_neighbours: np.ndarray,
               radius: int = _PRIORS.window_radius, iterations: int = _PRIORS.iterations,
               sigma_percentile: float = _PRIORS.sigma_percentile, seed: int = 0,
               patch_iterations: int = _PRIORS.patch_iterations,
               search_radius: int | None = _PRIORS.search_radius,
               locality: float = _PRIORS.locality, samples: int = _PRIORS.samples,
               tile: int = _PRIORS.tile, image: int = 0) -> np.ndarray:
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

    ``sigma_percentile`` defaults to 5, not Wexler's 75: here the estimate is already close,
    and with 75 the vote mixes in poorly matching windows and softens hard shadow edges
    (analytic 50-light scene, shadow-boundary region: -0.5 dB against no priors at 75,
    about -0.1 dB at 5).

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

    Returns
    -------
    (H, W, C) float32, equal to ``estimate`` outside ``uncertain``.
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
                               it)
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
                 per_px2, search_radius, samples, seed, image, pass_index) -> NNF:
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
                      init=init, samples=samples, image=image, origin=(oy, ox),
                      pass_index=pass_index)


# ---------------------------------------------------------------------------------------------
# Where the capture allows sharp shadow maps (our addition to paper 6.1)
# ---------------------------------------------------------------------------------------------

def _sharpness_errors(triple, inputs: dict):
    """Per-pixel sRGB luminance errors at one validation direction ``m`` of the reconstruction
    from its two neighbours with the sharp and with the blurred predicted shadow map (a task
    of the executor)."""
    from relume.color import linear_to_srgb as encode, luminance
    from relume.levelset import blend_shadow_maps

    i, m, j, t = triple
    s = inputs
    lit, diffuse, directions = s["lit"], s["diffuse"], s["directions"]
    sharp = blend_shadow_maps(lit[i], lit[j], **s["levelset_options"]).astype(np.float32)
    blurred = (lit[i].astype(np.float32) + sharp + lit[j]) / 3.0
    truth = encode(luminance(np.asarray(diffuse[m], np.float32)))
    sbar = s["sbar"].copy()   # the inputs are shared by all tasks, so read-only
    sbar[m] = 0.5        # m's own samples are neither lit nor shadowed enough to be fitted
    errors = []
    for sbar_m in (sharp, blurred):
        reco = reconstruct(directions[m], np.array([i, j, i]), np.array([1.0 - t, t, 0.0]),
                           sbar_m, sbar, diffuse, directions, **s["options"])
        errors.append(np.abs(encode(luminance(reco.image)) - truth))
    return errors


def sharp_shadow_trust(directions: np.ndarray, lit: np.ndarray, diffuse: np.ndarray,
                       sbar_measured: np.ndarray, full_sphere: bool = False,
                       sigma: float = _SYNTH.sharp_trust_sigma,
                       sharpness: float = _SYNTH.sharp_trust_sharpness,
                       margin: float = _SYNTH.sharp_trust_margin,
                       evidence: float = _SYNTH.sharp_trust_evidence,
                       t_range: tuple[float, float] = _SYNTH.sharp_trust_t_range,
                       executor=None, reconstruct_options: dict | None = None,
                       min_opposition: float = _SYNTH.sharp_trust_min_opposition,
                       levelset_options: dict | None = None) -> np.ndarray:
    """Where this capture's shadow maps are precise enough to be used without the blur.

    Our addition to paper 6.1. The paper mixes the two hypotheses with ``Sbar_k``, the mean
    shadow map of the 10 nearest upsampled directions, because "the shadow maps are binary and
    possibly imprecise". Where they are precise the blur only softens hard shadow edges: on
    the analytic scene (230 lights, shadow maps 1.5 % wrong against the renderer's truth)
    ``Sbar_k = S_k`` gives +2.5 dB PSNR and a 25 % lower temporal error on the light path,
    while on SynthRTI Multi/Object2 (49 lights) it loses 0.3-0.5 dB against the blur. The
    capture can tell which: every measured ``m`` between two neighbours ``i, j``
    (:func:`relume.upsampling.validation_triples` with ``t`` in ``t_range``, so that the
    level-set midpoint stands for ``m``) gets the predicted shadow map
    ``S = blend(S_i, S_j)`` (:func:`relume.levelset.blend_shadow_maps`), and ``D_m`` is
    reconstructed from ``i, j`` (:func:`reconstruct`, ``m``'s own samples excluded) twice:
    with ``Sbar_m = S`` (sharp) and with ``(S_i + S + S_j) / 3`` (the blur: at the validation
    edges, twice the capture's spacing, the 10 nearest upsampled directions reach about as
    far as the two ends). The sRGB luminance errors against ``D_m``, summed over all ``m`` and
    blurred with a Gaussian of ``sigma`` px, give ``E_sharp`` and ``E_blur``; the trust is

        ``T = E_blur^p / (E_blur^p + (b E_sharp)^p + e^p)``,  ``p = sharpness``, ``b = margin``,

    1 where the sharp map is clearly better, 0 (the paper's blur) where it is worse or where
    there is no evidence (both errors below ``e = evidence * count``). Synthesis then uses
    ``Sbar_k = T S_k + (1 - T) Sbar_k`` (:func:`target_shadow`). The margin ``b`` favours the
    paper's blur. Measured without priors (``superres-nopriors``; PSNR, shadow-edge PSNR, and
    the temporal error on the path; linear blending: path 28.28 / 20.49 / 0.00309,
    material3 26.17 / 24.41, material7 23.38 / 22.92):

    ==================  =====================  ==================  ==================
    b                   analytic path          SynthRTI M/O2/m3    SynthRTI M/O2/m7
    ==================  =====================  ==================  ==================
    blur everywhere     31.18 / 23.57 / .00258  26.72 / 25.23       23.60 / 23.17
    sharp everywhere    33.69 / 26.12 / .00194  26.22 / 24.37       23.31 / 22.72
    1   (T .90/.56/.52) 33.72 / 26.16 / .00196  26.58 / 24.99       23.52 / 23.05
    1.5 (T .68/.20/.18) 33.41 / 25.84 / .00205  26.70 / 25.18       23.59 / 23.15
    2   (T .43/.08/.07) 32.69 / 25.11 / .00221  26.72 / 25.22       23.60 / 23.17
    ==================  =====================  ==================  ==================

    Parameters
    ----------
    directions : (n, 3) measured light directions.
    lit : (n, H, W) bool shadow maps of the segmentation.
    diffuse : (n, H, W, C) highlight-free measured images ``D``.
    sbar_measured : (n, H, W) :func:`measured_blurred_shadows` of the upsampled maps.
    full_sphere : light-stage triangulation.
    sigma, sharpness, margin, evidence : see above (defaults 8 px, 4, 1.5, 1e-4).
    t_range : positions of ``m`` on its validation edge that count.
    executor : runs the validation reconstructions (:mod:`relume.executor`; serial when None).
    reconstruct_options : keyword arguments of :func:`reconstruct`.
    min_opposition : how nearly opposite the neighbours of ``m`` must lie
        (:func:`relume.upsampling.validation_triples`).
    levelset_options : keyword arguments of :func:`relume.levelset.blend_shadow_maps`.

    Returns (H, W) float32 in [0, 1].
    """
    from relume.upsampling import validation_error_sums, validation_triples

    triples = [tr for tr in validation_triples(directions, full_sphere, min_opposition, t_range)
               if (lit[tr[0]] != lit[tr[2]]).any()]
    shape = np.asarray(lit[0]).shape
    if not triples:
        return np.zeros(shape, np.float32)
    e_sharp, e_blur = validation_error_sums(
        _sharpness_errors, triples, shape, sigma, executor,
        dict(lit=np.asarray(lit, bool), sbar=np.asarray(sbar_measured, np.float32),
             diffuse=np.asarray(diffuse, np.float32),
             directions=np.asarray(directions, np.float64),
             options=dict(reconstruct_options or {}),
             levelset_options=dict(levelset_options or {})))
    floor = (evidence * len(triples)) ** sharpness
    blur_p = e_blur ** sharpness
    return (blur_p / (blur_p + (margin * e_sharp) ** sharpness + floor)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The whole of section 6 for one target
# ---------------------------------------------------------------------------------------------

def prior_sources(maps, index: int, count: int = _PRIORS.sources) -> np.ndarray:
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


@dataclass(frozen=True)
class SynthesisStats:
    """What :func:`synthesise` did to one image: shares of its pixels."""

    extrapolated_share: float   #: a hypothesis with weight came from the SH fit
    regularised_share: float    #: regularised with image-based priors (0 without priors)
    fallback_share: float       #: too few samples for the two-band fit


def synthesise(index: int, maps, diffuse: np.ndarray, sbar_measured: np.ndarray,
               priors: bool | None = None, neighbours: int | None = None,
               sbar_k: np.ndarray | None = None, prior_count: int | None = None, config=None,
               reconstruct_options: dict | None = None,
               regularise_options: dict | None = None) -> tuple[np.ndarray, SynthesisStats]:
    """Synthesise the image of direction ``index`` of the upsampled set (paper section 6).

    ``R_reco`` from the shadow maps (:func:`reconstruct`, with the target's measured triangle
    and weights from ``maps``), regularised with image-based priors on its uncertain pixels if
    ``priors`` (:func:`regularise`, sources from :func:`prior_sources`), plus the warped
    highlight layer ``H_k = maps.highlight[index]``.

    Parameters
    ----------
    index : the target, an index into ``maps.directions`` (a measured index reproduces its
        own ``D + H`` up to the blurring of ``Sbar``).
    maps : relume.upsampling.UpsampledMaps.
    diffuse : (n, H, W, C) highlight-free measured images ``D``.
    sbar_measured : (n, H, W) from :func:`measured_blurred_shadows` (with
        ``config.synthesis.shadow_blur_neighbours``).
    priors : run the regularisation of paper 6.2; default ``config.priors.enabled``.
    neighbours : directions averaged into ``Sbar_k``; default
        ``config.synthesis.shadow_blur_neighbours`` (the paper's 10).
    sbar_k : optional precomputed ``Sbar_k``. Computed here it is the blurred map, mixed with
        the target's own map by ``maps.shadow_trust`` where that is set
        (:func:`sharp_shadow_trust`).
    prior_count : number of neighbouring measured images used as priors; default
        ``config.priors.sources``.
    config : relume.config.Config (defaults when None): its ``synthesis`` section (the SH fit),
        its ``priors`` section and ``seed`` (the patch search of target ``index`` draws keyed
        by ``seed`` and ``index``, so every image is reproducible on its own).
    reconstruct_options, regularise_options : extra keyword arguments of :func:`reconstruct`
        and :func:`regularise` (they override the configuration).

    Returns
    -------
    image (H, W, C) float32 and its :class:`SynthesisStats`.
    """
    parts = synthesise_parts(index, maps, diffuse, sbar_measured, priors=priors,
                             neighbours=neighbours, sbar_k=sbar_k, prior_count=prior_count,
                             config=config, reconstruct_options=reconstruct_options,
                             regularise_options=regularise_options)
    return parts.image, parts.stats


@dataclass(frozen=True)
class SynthesisParts:
    """The layers of one synthesised image (paper section 6), for diagnostics and figures.

    Attributes
    ----------
    sbar : (H, W) float32, ``Sbar_k``: the per-pixel weight of ``R_lit`` against
        ``R_shadowed`` (with the sharp-shadow trust applied, :func:`target_shadow`).
    reconstruction : the :class:`Reconstruction` ``R_reco`` (both hypotheses in it).
    diffuse : (H, W, C) float32, ``R_reco`` regularised with image-based priors (paper 6.2;
        ``R_reco`` itself without priors).
    highlight : (H, W, C) float32, the upsampled highlight layer ``H_k``.
    image : (H, W, C) float32, ``diffuse + highlight``.
    stats : :class:`SynthesisStats`.
    """

    sbar: np.ndarray
    reconstruction: Reconstruction
    diffuse: np.ndarray
    highlight: np.ndarray
    image: np.ndarray
    stats: SynthesisStats


def synthesise_parts(index: int, maps, diffuse: np.ndarray, sbar_measured: np.ndarray,
                     priors: bool | None = None, neighbours: int | None = None,
                     sbar_k: np.ndarray | None = None, prior_count: int | None = None,
                     config=None, reconstruct_options: dict | None = None,
                     regularise_options: dict | None = None) -> SynthesisParts:
    """:func:`synthesise` keeping its layers (paper section 6; same parameters): ``Sbar_k``,
    ``R_reco`` with its lit and shadowed hypotheses, the regularised diffuse image and the
    highlight layer. Returns :class:`SynthesisParts`."""
    config = config or DEFAULTS
    priors = config.priors.enabled if priors is None else priors
    if neighbours is None:
        neighbours = config.synthesis.shadow_blur_neighbours
    if sbar_k is None:
        sbar_k = target_shadow(maps, int(index), neighbours)
    n = maps.n_measured
    fit_options = {**config.synthesis.fit_options(), **(reconstruct_options or {})}
    reco = reconstruct(maps.directions[index], maps.triangle[index], maps.weights[index],
                       sbar_k, sbar_measured, diffuse, maps.directions[:n], **fit_options)
    image = reco.image
    regularised = 0.0
    if priors and reco.uncertain.any():
        count = config.priors.sources if prior_count is None else prior_count
        sources = diffuse[prior_sources(maps, index, count)]
        options = dict(config.priors.regularise_options(), seed=int(config.seed),
                       image=int(index))
        options.update(regularise_options or {})
        image = regularise(image, reco.uncertain, sources, **options)
        regularised = float(reco.uncertain.mean())
    highlight = maps.highlight[index]
    stats = SynthesisStats(extrapolated_share=float(reco.extrapolated.mean()),
                           regularised_share=regularised,
                           fallback_share=float(reco.fallback.mean()))
    return SynthesisParts(sbar=np.asarray(sbar_k, np.float32), reconstruction=reco,
                          diffuse=np.asarray(image, np.float32), highlight=highlight,
                          image=(image + highlight).astype(np.float32), stats=stats)
