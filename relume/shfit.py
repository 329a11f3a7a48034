"""The robust two-band spherical-harmonic fit of one hypothesis (paper 6.1, case 3; METHOD.md
"Synthesis").

Where the corners of a target's triangle do not all reliably see a pixel in the wanted state
(lit or shadowed), the hypothesis is extrapolated from the nearby measured samples observed in
that state: weighted least squares of the 4 two-band SH coefficients, then IRLS with Huber or
Tukey weights (:func:`sh_extrapolate`). The per-pixel work is a numba kernel over the pixels
that need it, chunks of pixels in parallel.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from relume.color import LUMINANCE_WEIGHTS
from relume.config import DEFAULTS
from relume.executor import may_launch_parallel_kernels
from relume.sphere import nearest_directions, real_sh

__all__ = ["sh_extrapolate"]

#: Robust weight functions of the IRLS fit (kernel codes).
_ROBUST = {"huber": 0, "tukey": 1, "none": 2}
#: The defaults: the configuration's ``synthesis`` section.
_SYNTH = DEFAULTS.synthesis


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


def sh_candidates(direction: np.ndarray, measured_directions: np.ndarray,
                  sh_neighbours: int = _SYNTH.sh_neighbours) -> tuple[np.ndarray, np.ndarray]:
    """The candidate samples of :func:`sh_extrapolate` at ``direction``: the angles to and the
    indices of the ``sh_neighbours`` nearest measured directions, nearest first."""
    count = min(int(sh_neighbours), len(measured_directions))
    angles, cand = nearest_directions(measured_directions, direction, count)
    return angles[0], np.ascontiguousarray(cand[0], dtype=np.int64)


def candidate_stacks(diffuse, sbar_measured, cand: np.ndarray):
    """The kernel's flat (n, P, C) samples, (n, P) states and the rows of the candidates in
    them: the arrays themselves, or for a stack read on demand
    (:class:`relume.field.StoredImages`) the candidates' images alone (the same numbers)."""
    n, h, w, c = diffuse.shape
    if isinstance(diffuse, np.ndarray):
        return (diffuse.reshape(n, h * w, c), np.asarray(sbar_measured).reshape(n, h * w),
                cand)
    samples = np.ascontiguousarray(diffuse[cand], np.float32).reshape(len(cand), h * w, c)
    states = np.ascontiguousarray(np.asarray(sbar_measured)[cand]).reshape(len(cand), h * w)
    return samples, states, np.arange(len(cand), dtype=np.int64)


def _luminance_weights(channels: int) -> np.ndarray:
    if channels == 3:
        return LUMINANCE_WEIGHTS.astype(np.float64)
    return np.full(channels, 1.0 / channels)


def sh_extrapolate(direction: np.ndarray, pixels: np.ndarray, diffuse: np.ndarray,
                   sbar_measured: np.ndarray, measured_directions: np.ndarray, *,
                   lit_state: bool, sh_neighbours: int = _SYNTH.sh_neighbours,
                   min_samples: int = _SYNTH.min_samples, min_weight: float = _SYNTH.min_weight,
                   robust: str = _SYNTH.robust, irls_iterations: int = _SYNTH.irls_iterations,
                   max_gain: float = _SYNTH.max_gain, bandwidth: float | None = _SYNTH.bandwidth,
                   huber_k: float = _SYNTH.huber_k, tukey_c: float = _SYNTH.tukey_c,
                   slope_ridge: float = _SYNTH.slope_ridge,
                   spread_limit: float = _SYNTH.spread_limit,
                   irls_tolerance: float = _SYNTH.irls_tolerance, stacks: tuple | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Robust two-band SH extrapolation of one hypothesis at ``direction`` (paper 6.1 case 3).

    Sample selection (METHOD.md: "nearby measured directions observed in that state"): the
    ``sh_neighbours`` measured directions nearest to ``direction``; per pixel, sample ``j`` has
    the prior weight ``w_j = Sbar_j`` for the lit hypothesis and ``1 - Sbar_j`` for the
    shadowed one, and only samples with ``w_j > min_weight`` enter the fit, with the weight
    ``w_j exp(-(theta_j / theta_s)^2)``: ``theta_j`` is the angle to ``k`` and ``theta_s`` is
    ``bandwidth`` times the angle of the ``min_samples``-th nearest candidate, so the fit stays
    local whatever the light spacing (``bandwidth=None`` switches it off; see
    docs/decisions.md, "SH fit bandwidth").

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
    diffuse : (n, H, W, C) highlight-free measured images ``D``: an array, or a
        :class:`relume.field.StoredImages` (only the candidates' images are read).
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
    stacks : :func:`candidate_stacks` of these candidates (:func:`sh_candidates`), when the
        caller fits both hypotheses of one direction from a stored stack (gathered once).

    With fewer than ``min_samples`` (but at least one) selected samples only band 0 is fitted:
    the prior-weighted mean of the samples.

    Returns
    -------
    values (Q, C) float32 and code (Q,) int8: 2 two-band fit, 1 band-0 fit (too few samples),
    0 nothing (no sample in that state, or a singular system; value 0).

    References
    ----------
    Paper 6.1, case 3 (extrapolation by a two-band SH fit); METHOD.md "Synthesis".
    """
    if robust not in _ROBUST:
        raise ValueError(f"robust must be one of {sorted(_ROBUST)}, got {robust!r}")
    n, h, w, c = diffuse.shape
    pixels = np.ascontiguousarray(pixels, dtype=np.int64)
    values = np.zeros((len(pixels), c), dtype=np.float64)
    ok = np.zeros(len(pixels), dtype=np.int8)
    if len(pixels) == 0:
        return values.astype(np.float32), ok
    angles, cand = sh_candidates(direction, measured_directions, sh_neighbours)
    if bandwidth is None:
        proximity = np.ones(len(cand))
    else:
        scale = bandwidth * max(angles[min(int(min_samples), len(angles)) - 1], 1e-6)
        proximity = np.exp(-(angles / scale) ** 2)
    basis = np.ascontiguousarray(real_sh(measured_directions[cand], 2))
    basis_k = np.ascontiguousarray(real_sh(direction, 2)[0])
    samples, states, rows = stacks or candidate_stacks(diffuse, sbar_measured, cand)
    kernel = _sh_fit_kernel if may_launch_parallel_kernels() else _sh_fit_kernel_serial
    kernel(pixels, rows, basis, basis_k, proximity, samples, states, bool(lit_state),
           float(min_weight), int(min_samples), int(irls_iterations), _ROBUST[robust],
           _luminance_weights(c), float(max_gain),
           (float(huber_k), float(tukey_c), float(slope_ridge), float(spread_limit),
            float(irls_tolerance)), values, ok)
    return values.astype(np.float32), ok

