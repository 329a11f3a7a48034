"""The robust two-band SH fit (paper 6.1, case 3): the lane kernel of :mod:`relume.shfit`
against a plain per-pixel implementation of the same algorithm, and its independence of
which other pixels share a call (what spatial tiles rely on)."""

from __future__ import annotations

import numpy as np
import pytest

from relume.color import LUMINANCE_WEIGHTS
from relume.shfit import sh_candidates, sh_extrapolate
from relume.sphere import real_sh
from relume.synthetic import dome_directions


def _weighted_median(x, weights):
    order = np.argsort(x, kind="stable")
    acc = np.cumsum(weights[order])
    return x[order[np.argmax(acc >= 0.5 * acc[-1])]]


def _reference_fit(prior, basis, basis_k, samples, lum, robust, iterations, max_gain,
                   min_samples, huber_k=1.345, tukey_c=4.685, slope_ridge=1e-2,
                   spread_limit=0.02, tolerance=1e-3):
    """One pixel, the algorithm of ``sh_extrapolate``'s docstring written out with numpy:
    ``prior`` (J,) the selected samples' weights, ``samples`` (J, C) their values."""
    count = len(prior)
    if count == 0:
        return None, 0
    if count < min_samples:
        return np.maximum(prior @ samples / prior.sum(), 0.0), 1
    floor = 1e-3 * np.abs(samples @ lum).sum() / count + 1e-9
    robust_weight = np.ones(count)
    coef = None
    for it in range(iterations + 1):
        w = prior * robust_weight
        if np.count_nonzero(w > 0) < 4:
            break
        a = basis.T @ (w[:, None] * basis)
        b = basis.T @ (w[:, None] * samples)
        a00 = a[0, 0] + 1e-30
        for u in range(1, 4):
            variance = (a[u, u] - a[0, u] ** 2 / a00) / a00 * (0.28209479 / 0.48860251) ** 2
            a[u, u] += slope_ridge * a00 * max(0.0, 1 - variance / spread_limit ** 2) + 1e-9 * a00
        a[0, 0] += 1e-9 * a00
        coef = np.linalg.solve(a, b)
        if it == iterations or robust == "none":
            break
        resid = np.abs((samples - basis @ coef) @ lum)
        sigma = max(1.4826 * _weighted_median(resid, prior), floor)
        if robust == "tukey" and it > 0:
            t = resid / (tukey_c * sigma)
            new = np.where(t < 1, (1 - t * t) ** 2, 0.0)
        else:
            new = np.where(resid <= huber_k * sigma, 1.0, huber_k * sigma / np.maximum(resid, 1e-300))
        change = np.abs(new - robust_weight).max()
        robust_weight = new
        if it > 0 and change < tolerance:
            break
    if coef is None:
        return None, 0
    return np.clip(basis_k @ coef, 0.0, max_gain * samples.max(axis=0)), 2


def _field(n=40, shape=(9, 23), channels=3, seed=1):
    """A dome of ``n`` lights over ``shape`` pixels: two-band SH values with noise and gross
    outliers, and blurred shadow maps with every level from 0 to 1, so that the selected
    samples (and their number) differ from pixel to pixel."""
    rng = np.random.default_rng(seed)
    d = dome_directions(n)
    coef = rng.uniform(-0.3, 0.3, size=shape + (4, channels))
    coef[..., 0, :] = rng.uniform(1.5, 2.5, size=shape + (channels,))
    diffuse = np.einsum("ju,hwuc->jhwc", real_sh(d, 2), coef)
    diffuse += rng.normal(0, 0.02, diffuse.shape)
    outliers = rng.random(diffuse.shape[:3]) < 0.08
    diffuse[outliers] += 2.0
    sbar = rng.choice([0.0, 0.2, 0.45, 0.55, 0.8, 1.0], size=(n,) + shape)
    return d, diffuse.astype(np.float32), sbar.astype(np.float32)


@pytest.mark.parametrize("robust", ["tukey", "huber", "none"])
@pytest.mark.parametrize("lit_state", [True, False])
@pytest.mark.parametrize("channels", [3, 1])
def test_the_lane_kernel_is_the_per_pixel_fit(robust, lit_state, channels):
    d, diffuse, sbar = _field(channels=channels)
    k = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    pixels = np.arange(diffuse.shape[1] * diffuse.shape[2])   # 207: three groups and a part
    values, code = sh_extrapolate(k, pixels, diffuse, sbar, d, lit_state=lit_state,
                                  robust=robust)
    angles, cand = sh_candidates(k, d)
    proximity = np.exp(-(angles / angles[5]) ** 2)
    basis, basis_k = real_sh(d[cand], 2), real_sh(k, 2)[0]
    lum = LUMINANCE_WEIGHTS.astype(np.float64) if channels == 3 else np.ones(1)
    flat = diffuse.reshape(len(d), -1, channels).astype(np.float64)
    states = sbar.reshape(len(d), -1)[cand].astype(np.float64)
    seen = states if lit_state else 1.0 - states
    codes = []
    for q, p in enumerate(pixels):
        use = seen[:, p] > 0.5
        want, want_code = _reference_fit(seen[use, p] * proximity[use], basis[use], basis_k,
                                         flat[cand[use], p], lum, robust, 5, 2.0, 6)
        codes.append(want_code)
        assert code[q] == want_code, q
        if want is not None:
            np.testing.assert_allclose(values[q], want, rtol=1e-5, atol=1e-6, err_msg=str(q))
    assert codes.count(2) > 50 and codes.count(1) > 0


def test_a_pixel_fits_the_same_whoever_shares_its_call():
    """Lanes are independent: a pixel's value does not depend on the other pixels of the call
    (their number, order or neighbours), bit for bit; spatial tiles rely on it."""
    d, diffuse, sbar = _field(shape=(16, 40))
    k = np.array([-0.25, 0.1, 0.96]) / np.linalg.norm([-0.25, 0.1, 0.96])
    everything = np.arange(16 * 40)
    whole, whole_code = sh_extrapolate(k, everything, diffuse, sbar, d, lit_state=True)
    rng = np.random.default_rng(3)
    for pixels in (everything[::7], everything[101:166], rng.permutation(everything)[:77]):
        part, part_code = sh_extrapolate(k, pixels, diffuse, sbar, d, lit_state=True)
        np.testing.assert_array_equal(part, whole[pixels])
        np.testing.assert_array_equal(part_code, whole_code[pixels])


@pytest.mark.parametrize("lit_state", [True, False])
def test_a_left_out_direction_never_enters_the_fit(lit_state):
    """``left_out`` (the validation's own target) drops a measured direction after the
    candidates and the bandwidth are chosen: with the default ``min_weight`` that is the fit,
    bit for bit, of giving the direction ``Sbar = 0.5`` (selected in neither state), and with
    any ``min_weight`` its samples, however wrong, do not change the fit."""
    d, diffuse, sbar = _field(shape=(12, 20))
    m = 17
    pixels = np.arange(12 * 20)
    undecided = sbar.copy()
    undecided[m] = 0.5
    want = sh_extrapolate(d[m], pixels, diffuse, undecided, d, lit_state=lit_state)
    got = sh_extrapolate(d[m], pixels, diffuse, sbar, d, lit_state=lit_state, left_out=m)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert (got[1] == 2).sum() > 50
    wrong = diffuse.copy()
    wrong[m] += 5.0
    for min_weight in (0.1, 0.5):
        kept = sh_extrapolate(d[m], pixels, diffuse, sbar, d, lit_state=lit_state,
                              left_out=m, min_weight=min_weight)
        spoilt = sh_extrapolate(d[m], pixels, wrong, sbar, d, lit_state=lit_state,
                                left_out=m, min_weight=min_weight)
        np.testing.assert_array_equal(spoilt[0], kept[0])
    used = sh_extrapolate(d[m], pixels, wrong, sbar, d, lit_state=lit_state, min_weight=0.1)
    assert not np.array_equal(used[0], kept[0])     # without left_out it would be used
