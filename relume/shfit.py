"""The robust two-band spherical-harmonic fit of one hypothesis (paper 6.1, case 3; METHOD.md
"Synthesis").

Where the corners of a target's triangle do not all reliably see a pixel in the wanted state
(lit or shadowed), the hypothesis is extrapolated from the nearby measured samples observed in
that state: weighted least squares of the 4 two-band SH coefficients, then IRLS with Huber or
Tukey weights (:func:`sh_extrapolate`). The per-pixel work is a numba kernel over the pixels
that need it, chunks of pixels in parallel. Within a chunk the pixels with enough samples for
the two-band fit are fitted 64 side by side: every step of the IRLS (normal equations, the
4x4 solves, residuals, weighted medians, robust weights) is a loop across these lanes, which
the compiler turns into SIMD instructions, with a lane that has stopped masked out. That is
2.3x faster than one pixel after another (``benchmarks/kernel_speed.py``: 0.65 -> 0.28 s for
262,144 pixels). Each lane's selected samples are packed into its first rows, and a chunk's
pixels are grouped by how many they select, so a group's steps loop over about as many rows
as its pixels have samples (11 of the 16 candidates on average in a frame of the analytic
capture), not over all candidates; the sums run over the same samples in the same order, so
packing changes no bit. The 4x4 systems, symmetric positive definite by construction, are
factored ``L D L^T`` without pivoting, each lane's factorisation straight-line code on
scalars; the luminance residuals are ``lum . v - Y (lum . coef)`` with ``lum . v`` taken once
per pixel; and the weighted median is found by counting rather than sorting. So the values
agree with the per-pixel algorithm to about 1e-7 relative, not bit for bit. On the SH fits of
a crop of the 1 MP analytic capture those two forms of the solve and of the residuals took
15 % less time than Gaussian elimination and residuals per channel (docs/decisions.md, "SH
fit kernel").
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


_CHUNK = 512  # pixels per parallel work item of the SH fit
#: Pixels fitted side by side: the inner loops of the IRLS run across them, so the compiler
#: vectorises them. The loops take the lane count from their buffers' shape, not from this
#: constant (LLVM unrolls a loop of known short length and then leaves it scalar), and every
#: per-lane buffer is a 1-D array of its own (rows of a 2-D one are typed non-contiguous).
_LANES = 64
#: ``(Y_0 / Y_1)^2`` of the real SH: a slope coefficient's variance in direction units.
_SLOPE_UNITS = (0.28209479 / 0.48860251) ** 2


@njit(cache=True, nogil=True)
def _count_and_band0(q, pixels, cand, proximity, diffuse, sbar, lit_state, min_weight,
                     min_samples, values, ok, weighted):  # pragma: no cover - numba
    """How many candidates see pixel ``pixels[q]`` in the wanted state; with fewer than
    ``min_samples`` (but some) its band-0 fit, the prior-weighted mean, is written (code 1)
    and with none code 0. ``weighted`` (C,) is scratch."""
    p = pixels[q]
    channels = diffuse.shape[2]
    count = 0
    total = 0.0
    weighted[:] = 0.0
    for j in range(cand.shape[0]):
        s = sbar[cand[j], p]
        w = s if lit_state else 1.0 - s
        if w > min_weight:
            count += 1
            total += w * proximity[j]
            for c in range(channels):
                weighted[c] += w * proximity[j] * diffuse[cand[j], p, c]
    if count == 0:
        ok[q] = 0
    elif count < min_samples:
        for c in range(channels):
            values[q, c] = max(weighted[c] / total, 0.0)
        ok[q] = 1
    return count


@njit(cache=True, nogil=True)
def _gather(group, n, pixels, cand, basis, proximity, diffuse, sbar, lit_state, min_weight,
            prior, selected, samples, lane_basis, count):  # pragma: no cover - numba
    """Lane ``l < n`` gets pixel ``pixels[group[l]]``'s selected candidates, packed in
    candidate order into rows ``0 .. count[l] - 1``: each one's prior weight, its sample and
    its SH basis row; the rows after them (and the lanes from ``n`` on) are zero and not
    selected. Returns the largest count, the rows the IRLS steps then loop over.

    Packing changes no value: every sum of the IRLS runs over the selected candidates in the
    same order as over all of them, and an unselected one only ever added an exact zero (its
    prior weight is 0)."""
    channels = diffuse.shape[2]
    prior[:] = 0.0
    selected[:] = False
    samples[:] = 0.0
    lane_basis[:] = 0.0
    count[:] = 0
    rows = 0
    for lane in range(n):
        p = pixels[group[lane]]
        s = 0
        for j in range(cand.shape[0]):
            w = sbar[cand[j], p] if lit_state else 1.0 - sbar[cand[j], p]
            if w > min_weight:
                prior[s, lane] = w * proximity[j]
                selected[s, lane] = True
                for c in range(channels):
                    samples[s, c, lane] = diffuse[cand[j], p, c]
                for u in range(4):
                    lane_basis[s, u, lane] = basis[j, u]
                s += 1
        count[lane] = s
        rows = max(rows, s)
    return rows


@njit(cache=True, nogil=True)
def _normal_equations(rows, lane_basis, prior, robust_weight, samples, weight, part, a, b,
                      effective):  # pragma: no cover - numba
    """Per lane ``a = Y^T W Y`` (its upper triangle) and ``b = Y^T W V`` over the first
    ``rows`` packed samples, ``W`` the prior times the robust weights; ``effective`` counts
    the samples of positive weight."""
    channels, lanes = samples.shape[1], samples.shape[2]
    a[:] = 0.0
    b[:] = 0.0
    effective[:] = 0
    for j in range(rows):
        for lane in range(lanes):
            weight[lane] = prior[j, lane] * robust_weight[j, lane]
            effective[lane] += weight[lane] > 0.0
        for u in range(4):
            for lane in range(lanes):
                part[lane] = lane_basis[j, u, lane] * weight[lane]
            for v in range(u, 4):
                for lane in range(lanes):
                    a[u, v, lane] += part[lane] * lane_basis[j, v, lane]
            for c in range(channels):
                for lane in range(lanes):
                    b[u, c, lane] += part[lane] * samples[j, c, lane]


@njit(cache=True, nogil=True)
def _slope_ridge(a, slope_ridge, spread_limit):  # pragma: no cover - numba
    """The ridge on the band-1 (slope) coefficients, per lane.

    A well-spread sample set barely feels it, but a degenerate one (a single ring of lights:
    z constant) no longer extrapolates a wild slope across elevations; it falls back to the
    ring's level. It applies per slope axis in proportion to how degenerate the samples are
    along it: their weighted variance in that coordinate against ``spread_limit ** 2``; zero
    for any set that spreads, so exact SH data is still reproduced exactly."""
    lanes = a.shape[2]
    for lane in range(lanes):
        a00 = a[0, 0, lane] + 1e-30
        for u in range(1, 4):
            centred = a[u, u, lane] - a[0, u, lane] * a[0, u, lane] / a00
            variance = centred / a00 * _SLOPE_UNITS        # in direction units
            degenerate = max(0.0, 1.0 - variance / (spread_limit * spread_limit))
            a[u, u, lane] += slope_ridge * a00 * degenerate + 1e-9 * a00
        a[0, 0, lane] += 1e-9 * a00


@njit(cache=True, nogil=True)
def _solve_lanes(a, b, factors, out, good):  # pragma: no cover - numba
    """Solve the symmetric positive definite 4x4 systems ``a x = b`` of all lanes (the upper
    triangle of ``a``) into ``out``: ``a = L D L^T`` without pivoting, which is stable for
    them; ``good`` is False where a pivot is not above 1e-12 of the largest diagonal entry.

    Each lane's factorisation is straight-line code on scalars (one reciprocal per pivot, the
    pivot test a select), so the loop across the lanes vectorises; ``factors`` (10, lanes)
    keeps the six multipliers and four reciprocal pivots for the substitutions, one channel
    after another."""
    channels, lanes = b.shape[1], b.shape[2]
    for lane in range(lanes):
        a00, a01, a02, a03 = a[0, 0, lane], a[0, 1, lane], a[0, 2, lane], a[0, 3, lane]
        a11, a12, a13 = a[1, 1, lane], a[1, 2, lane], a[1, 3, lane]
        a22, a23, a33 = a[2, 2, lane], a[2, 3, lane], a[3, 3, lane]
        tiny = 1e-12 * max(max(abs(a00), abs(a11)), max(abs(a22), abs(a33)))
        ok = tiny > 0.0
        ok = ok and a00 > tiny
        i0 = 1.0 / (a00 if a00 > tiny else 1.0)
        l10, l20, l30 = a01 * i0, a02 * i0, a03 * i0
        a11 -= l10 * a01
        a12 -= l10 * a02
        a13 -= l10 * a03
        a22 -= l20 * a02
        a23 -= l20 * a03
        a33 -= l30 * a03
        ok = ok and a11 > tiny
        i1 = 1.0 / (a11 if a11 > tiny else 1.0)
        l21, l31 = a12 * i1, a13 * i1
        a22 -= l21 * a12
        a23 -= l21 * a13
        a33 -= l31 * a13
        ok = ok and a22 > tiny
        i2 = 1.0 / (a22 if a22 > tiny else 1.0)
        l32 = a23 * i2
        a33 -= l32 * a23
        ok = ok and a33 > tiny
        i3 = 1.0 / (a33 if a33 > tiny else 1.0)
        factors[0, lane], factors[1, lane], factors[2, lane] = l10, l20, l30
        factors[3, lane], factors[4, lane], factors[5, lane] = l21, l31, l32
        factors[6, lane], factors[7, lane], factors[8, lane], factors[9, lane] = i0, i1, i2, i3
        good[lane] = ok
    for c in range(channels):
        for lane in range(lanes):
            l10, l20, l30 = factors[0, lane], factors[1, lane], factors[2, lane]
            l21, l31, l32 = factors[3, lane], factors[4, lane], factors[5, lane]
            r0 = b[0, c, lane]
            r1 = b[1, c, lane] - l10 * r0
            r2 = b[2, c, lane] - l20 * r0 - l21 * r1
            r3 = b[3, c, lane] - l30 * r0 - l31 * r1 - l32 * r2
            x3 = r3 * factors[9, lane]
            x2 = r2 * factors[8, lane] - l32 * x3
            x1 = r1 * factors[7, lane] - l21 * x2 - l31 * x3
            out[0, c, lane] = r0 * factors[6, lane] - l10 * x1 - l20 * x2 - l30 * x3
            out[1, c, lane] = x1
            out[2, c, lane] = x2
            out[3, c, lane] = x3


@njit(cache=True, nogil=True)
def _residuals(rows, lane_basis, luminance, coef, lum, coef_luminance,
               resid):  # pragma: no cover - numba
    """``|lum . (v_j - Y_j coef)|`` of the first ``rows`` packed samples ``j`` of every lane,
    into ``resid``, as ``|lum . v_j - Y_j (lum . coef)|``: ``luminance`` (n, lanes) holds the
    samples' ``lum . v_j`` (fixed over the IRLS), ``coef_luminance`` (4, lanes) is scratch."""
    lanes = luminance.shape[1]
    channels = coef.shape[1]
    coef_luminance[:] = 0.0
    for u in range(4):
        for c in range(channels):
            for lane in range(lanes):
                coef_luminance[u, lane] += lum[c] * coef[u, c, lane]
    for j in range(rows):
        for lane in range(lanes):
            resid[j, lane] = abs(luminance[j, lane]
                                 - lane_basis[j, 0, lane] * coef_luminance[0, lane]
                                 - lane_basis[j, 1, lane] * coef_luminance[1, lane]
                                 - lane_basis[j, 2, lane] * coef_luminance[2, lane]
                                 - lane_basis[j, 3, lane] * coef_luminance[3, lane])


@njit(cache=True, nogil=True)
def _weighted_medians(rows, x, weights, selected, total, below,
                      out):  # pragma: no cover - numba
    """Per lane the weighted median of the selected ``x`` among the first ``rows``: the
    smallest ``x_i`` for which the weight of the values up to it (ties in candidate order)
    reaches half the total. Counting instead of sorting runs across the lanes."""
    lanes = x.shape[1]
    total[:] = 0.0
    for j in range(rows):
        for lane in range(lanes):
            total[lane] += weights[j, lane]
    out[:] = np.inf
    for i in range(rows):
        for lane in range(lanes):
            below[lane] = weights[i, lane]
        for j in range(i):
            for lane in range(lanes):
                below[lane] += weights[j, lane] if x[j, lane] <= x[i, lane] else 0.0
        for j in range(i + 1, rows):
            for lane in range(lanes):
                below[lane] += weights[j, lane] if x[j, lane] < x[i, lane] else 0.0
        for lane in range(lanes):
            if selected[i, lane] and below[lane] >= 0.5 * total[lane] and x[i, lane] < out[lane]:
                out[lane] = x[i, lane]


@njit(cache=True, nogil=True)
def _robust_weights(rows, resid, selected, sigma, tukey, huber_k, tukey_c, robust_weight,
                    change):  # pragma: no cover - numba
    """Huber (or, with ``tukey``, Tukey biweight) weights of the first ``rows`` residuals at
    the scale ``sigma`` of each lane, into ``robust_weight``; ``change`` the largest move of a
    selected sample's weight per lane."""
    lanes = resid.shape[1]
    change[:] = 0.0
    for j in range(rows):
        for lane in range(lanes):
            r = resid[j, lane]
            if tukey:
                t = r / (tukey_c * sigma[lane])
                keep = 1.0 - t * t
                new = keep * keep if t < 1.0 else 0.0
            else:
                limit = huber_k * sigma[lane]
                new = 1.0 if r <= limit else limit / r
            moved = abs(new - robust_weight[j, lane]) if selected[j, lane] else 0.0
            change[lane] = max(change[lane], moved)
            robust_weight[j, lane] = new


@njit(cache=True, nogil=True)
def _scratch(n_cand, channels, lanes):  # pragma: no cover - numba
    """The buffers of :func:`_fit_group` for one chunk (nothing is allocated per group)."""
    candidates, coefficients = (n_cand, lanes), (4, channels, lanes)
    return (np.zeros(candidates), np.zeros(candidates, np.bool_),        # prior, selected
            np.zeros((n_cand, channels, lanes)), np.zeros(lanes, np.int64),  # samples, count
            np.ones(candidates),                                            # robust_weight
            np.zeros((4, 4, lanes)), np.zeros(coefficients),                # a, b
            np.zeros(coefficients), np.zeros(coefficients),                 # coef, trial
            np.zeros((10, lanes)), np.zeros(lanes, np.bool_),               # factors, good
            np.zeros(lanes, np.int64), np.zeros(candidates),                # effective, resid
            np.zeros(candidates), np.zeros((4, lanes)),            # luminance, coef_luminance
            np.zeros((channels, lanes)),                                    # top
            (np.zeros(lanes), np.zeros(lanes), np.zeros(lanes), np.zeros(lanes),
             np.zeros(lanes), np.zeros(lanes)),                             # per_lane
            np.zeros(lanes, np.bool_), np.zeros(lanes, np.bool_),           # fitting, solved
            np.zeros((n_cand, 4, lanes)))                                   # lane_basis


@njit(cache=True, nogil=True)
def _fit_group(group, n, pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
               min_weight, iterations, robust, lum, max_gain, tuning, values, ok,
               scratch):  # pragma: no cover - numba
    """The two-band fits of the ``n`` pixels ``pixels[group[:n]]`` (each with at least
    ``min_samples`` selected samples), side by side in lanes: the algorithm of
    :func:`_sh_fit_kernel` per lane. A lane that stops (its weights converged, its system
    singular, fewer than 4 samples of positive weight) keeps its last solution while the
    others go on. Each lane's selected samples are packed (:func:`_gather`), so the steps
    loop over the group's largest count of them, not over every candidate."""
    (prior, selected, samples, count, robust_weight, a, b, coef, trial, factors, good,
     effective, resid, luminance, coef_luminance, top, per_lane, fitting, solved,
     lane_basis) = scratch
    floor, weight, part, median, sigma, change = per_lane
    huber_k, tukey_c, slope_ridge, spread_limit, irls_tolerance = tuning
    channels, lanes = samples.shape[1], samples.shape[2]
    rows = _gather(group, n, pixels, cand, basis, proximity, diffuse, sbar, lit_state,
                   min_weight, prior, selected, samples, lane_basis, count)
    top[:] = 0.0
    floor[:] = 0.0
    for j in range(rows):
        for lane in range(lanes):
            v = 0.0
            for c in range(channels):
                top[c, lane] = max(top[c, lane], samples[j, c, lane])
                v += lum[c] * samples[j, c, lane]
            luminance[j, lane] = v
            floor[lane] += abs(v)     # the rows after a lane's count are 0
    for lane in range(lanes):      # the robust scale's floor: exact data has MAD 0
        floor[lane] = 1e-3 * floor[lane] / max(count[lane], 1) + 1e-9
        fitting[lane] = lane < n
        solved[lane] = False
    robust_weight[:] = 1.0
    for it in range(iterations + 1):
        _normal_equations(rows, lane_basis, prior, robust_weight, samples, weight, part, a, b,
                          effective)
        _slope_ridge(a, slope_ridge, spread_limit)
        _solve_lanes(a, b, factors, trial, good)
        going = False
        for lane in range(lanes):
            if fitting[lane]:
                if effective[lane] < 4 or not good[lane]:
                    fitting[lane] = False
                    continue
                for u in range(4):
                    for c in range(channels):
                        coef[u, c, lane] = trial[u, c, lane]
                solved[lane] = True
                going = True
        if not going or it == iterations or robust == 2:
            break
        _residuals(rows, lane_basis, luminance, coef, lum, coef_luminance, resid)
        _weighted_medians(rows, resid, prior, selected, weight, part, median)
        for lane in range(lanes):
            sigma[lane] = max(1.4826 * median[lane], floor[lane])
        # Tukey after one Huber step (it needs a good start)
        _robust_weights(rows, resid, selected, sigma, robust == 1 and it > 0, huber_k, tukey_c,
                        robust_weight, change)
        for lane in range(lanes):
            if it > 0 and change[lane] < irls_tolerance:
                fitting[lane] = False     # the weights (hence the next solve) no longer move
    for lane in range(n):
        q = group[lane]
        if not solved[lane]:
            ok[q] = 0
            continue
        ok[q] = 2
        for c in range(channels):
            v = 0.0
            for u in range(4):
                v += basis_k[u] * coef[u, c, lane]
            values[q, c] = min(max(v, 0.0), max_gain * top[c, lane])


@njit(cache=True, nogil=True)
def _by_count(found, counts, most):  # pragma: no cover - numba
    """``found`` reordered by ``counts`` (0 .. ``most``), keeping the order of equal counts (a
    counting sort). A lane's fit does not depend on the other lanes of its group, so the order
    changes no value, only how many packed rows a group loops over."""
    starts = np.zeros(most + 2, np.int64)
    for i in range(found.shape[0]):
        starts[counts[i] + 1] += 1
    for c in range(most + 1):
        starts[c + 1] += starts[c]
    ordered = np.empty_like(found)
    for i in range(found.shape[0]):
        ordered[starts[counts[i]]] = found[i]
        starts[counts[i]] += 1
    return ordered


@njit(cache=True, nogil=True)
def _sh_fit_chunk(chunk, pixels, cand, basis, basis_k, proximity, diffuse, sbar, lit_state,
                  min_weight, min_samples, iterations, robust, lum, max_gain, tuning, values,
                  ok):  # pragma: no cover - numba
    """Pixels ``chunk * _CHUNK`` to ``(chunk + 1) * _CHUNK`` of :func:`_sh_fit_kernel`: the
    band-0 and empty ones one by one, then the two-band fits in groups of ``_LANES``, the
    pixels ordered by how many samples they select (:func:`_by_count`) so that a group's
    lanes loop over about as many packed samples as each of them has."""
    start, stop = chunk * _CHUNK, min((chunk + 1) * _CHUNK, pixels.shape[0])
    found = np.empty(stop - start, np.int64)
    counts = np.empty(stop - start, np.int64)
    weighted = np.empty(diffuse.shape[2])
    n_todo = 0
    for q in range(start, stop):
        count = _count_and_band0(q, pixels, cand, proximity, diffuse, sbar, lit_state,
                                 min_weight, min_samples, values, ok, weighted)
        if count >= min_samples:
            found[n_todo] = q
            counts[n_todo] = count
            n_todo += 1
    if n_todo == 0:
        return
    todo = _by_count(found[:n_todo], counts[:n_todo], cand.shape[0])
    scratch = _scratch(cand.shape[0], diffuse.shape[2], min(_LANES, n_todo))
    for g in range(0, n_todo, _LANES):
        _fit_group(todo[g:], min(_LANES, n_todo - g), pixels, cand, basis, basis_k, proximity,
                   diffuse, sbar, lit_state, min_weight, iterations, robust, lum, max_gain,
                   tuning, values, ok, scratch)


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


def sh_candidates(direction: np.ndarray, measured_directions: np.ndarray,
                  sh_neighbours: int = _SYNTH.sh_neighbours) -> tuple[np.ndarray, np.ndarray]:
    """The candidate samples of :func:`sh_extrapolate` at ``direction``: the angles to and the
    indices of the ``sh_neighbours`` nearest measured directions, nearest first."""
    count = min(int(sh_neighbours), len(measured_directions))
    angles, cand = nearest_directions(measured_directions, direction, count)
    return angles[0], np.ascontiguousarray(cand[0], dtype=np.int64)


def candidate_stacks(diffuse, sbar_measured, cand: np.ndarray):
    """The kernel's flat (n, P, C) samples, (n, P) states and the rows of the candidates in
    them: the arrays themselves, or for stacks made on demand
    (:class:`relume.field.StoredImages`,
    :class:`relume.blurred_shadows.MeasuredBlurredShadows`) the candidates' alone (the same
    numbers)."""
    n, h, w, c = diffuse.shape
    if isinstance(diffuse, np.ndarray) and isinstance(sbar_measured, np.ndarray):
        return diffuse.reshape(n, h * w, c), sbar_measured.reshape(n, h * w), cand
    samples = np.ascontiguousarray(diffuse[cand], np.float32).reshape(len(cand), h * w, c)
    states = np.ascontiguousarray(sbar_measured[cand], np.float32).reshape(len(cand), h * w)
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
                   irls_tolerance: float = _SYNTH.irls_tolerance, stacks: tuple | None = None,
                   left_out: int | None = None) -> tuple[np.ndarray, np.ndarray]:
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
    left_out : a measured direction whose samples never enter the fit (the validation's own
        target, :mod:`relume.validation`): it still counts among the ``sh_neighbours``
        nearest and for the bandwidth, then it is dropped (default None: none).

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
    samples, states, rows = stacks or candidate_stacks(diffuse, sbar_measured, cand)
    if left_out is not None:
        kept = cand != left_out
        cand, proximity, rows = cand[kept], proximity[kept], rows[kept]
    basis = np.ascontiguousarray(real_sh(measured_directions[cand], 2))
    basis_k = np.ascontiguousarray(real_sh(direction, 2)[0])
    kernel = _sh_fit_kernel if may_launch_parallel_kernels() else _sh_fit_kernel_serial
    kernel(pixels, rows, basis, basis_k, proximity, samples, states, bool(lit_state),
           float(min_weight), int(min_samples), int(irls_iterations), _ROBUST[robust],
           _luminance_weights(c), float(max_gain),
           (float(huber_k), float(tukey_c), float(slope_ridge), float(spread_limit),
            float(irls_tolerance)), values, ok)
    return values.astype(np.float32), ok

