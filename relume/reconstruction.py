"""Reconstruction based on shadow maps, ``R_reco`` (paper 6.1; METHOD.md "Synthesis").

Two hypotheses per pixel, ``R_lit`` and ``R_shadowed``: barycentric interpolation of the
highlight-free images ``D`` where all corners of the target's triangle reliably saw the pixel in
that state (:func:`interpolate`), else the robust two-band SH fit (:mod:`relume.shfit`); mixed
as ``Sbar_k R_lit + (1 - Sbar_k) R_shadowed`` (:func:`reconstruct`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relume.config import DEFAULTS
from relume.field import StoredImages
from relume.shfit import candidate_stacks, sh_candidates, sh_extrapolate
from relume.sphere import DROP_BELOW, normalize

__all__ = ["Reconstruction", "interpolate", "reconstruct"]

#: The defaults: the configuration's ``synthesis`` section.
_SYNTH = DEFAULTS.synthesis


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

    References
    ----------
    Paper 6.1 (cases 1 and 2); METHOD.md "Output and relighting".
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
    c = diffuse.shape[-1]
    sbar_q = sbar_c.reshape(len(corners), -1)[:, pixels]
    in_state = sbar_q > min_weight if lit_state else sbar_q < 1.0 - min_weight
    wk = weights[:, None] * in_state
    total = wk.sum(axis=0)
    has = total > 0
    wk = np.divide(wk, total, out=np.zeros_like(wk), where=has).astype(np.float32)
    samples = np.stack([diffuse[int(k)].reshape(-1, c)[pixels] for k in corners])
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
                                  lit_state=lit_state, **fit_options)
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
                measured_directions: np.ndarray, *, sh_neighbours: int = _SYNTH.sh_neighbours,
                min_samples: int = _SYNTH.min_samples, min_weight: float = _SYNTH.min_weight,
                robust: str = _SYNTH.robust, irls_iterations: int = _SYNTH.irls_iterations,
                max_gain: float = _SYNTH.max_gain, bandwidth: float | None = _SYNTH.bandwidth,
                huber_k: float = _SYNTH.huber_k, tukey_c: float = _SYNTH.tukey_c,
                slope_ridge: float = _SYNTH.slope_ridge, spread_limit: float = _SYNTH.spread_limit,
                irls_tolerance: float = _SYNTH.irls_tolerance,
                left_out: int | None = None) -> Reconstruction:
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
    sbar_k : (H, W) blurred shadow map of ``k`` (:func:`relume.blurred_shadows.blurred_shadow`),
        or a list of such maps of the same target: then a list of Reconstructions, one per
        map, each equal to the one of its map alone. Their hypotheses are computed once,
        where any map needs them: a pixel's hypotheses depend on that pixel only (the SH fit
        does not depend on the other pixels of a call, ``tests/test_shfit.py``), so only the
        masks and the mix differ (the validation of sharp shadow maps reconstructs each of
        its targets with two maps).
    sbar_measured : (n, H, W) blurred shadow maps of the measured directions.
    diffuse : (n, H, W, C) highlight-free measured images ``D`` (an array, or a
        :class:`relume.field.StoredImages` of which only the images used are read).
    measured_directions : (n, 3).
    sh_neighbours, min_samples, min_weight, robust, irls_iterations, max_gain, bandwidth,
    huber_k, tukey_c, slope_ridge, spread_limit, irls_tolerance :
        the SH fit, see :func:`sh_extrapolate` (defaults: the configuration's ``synthesis``).
    left_out : a measured direction whose samples the SH fit never uses (the validation
        reconstructs a measured direction from its neighbours; default None).

    Returns
    -------
    Reconstruction, or a list of them when ``sbar_k`` is a list

    References
    ----------
    Paper 6.1; METHOD.md "Synthesis".
    """
    if not isinstance(diffuse, StoredImages):    # a stored stack is read as needed
        diffuse = np.asarray(diffuse, dtype=np.float32)
    several = isinstance(sbar_k, (list, tuple))
    maps = [np.asarray(m, dtype=np.float32) for m in (sbar_k if several else [sbar_k])]
    weights = np.asarray(weights, dtype=np.float64)
    keep = weights > DROP_BELOW
    corners = np.asarray(triangle)[keep]
    w = weights[keep]
    h, wd, c = diffuse.shape[1:]
    if len(corners) == 0:
        results = [_black(h, wd, c) for _ in maps]
        return results if several else results[0]
    w = w / w.sum()
    interp = interpolate(diffuse, corners, w)
    sbar_c = sbar_measured[corners]
    fit_options = dict(sh_neighbours=sh_neighbours, min_samples=min_samples,
                       min_weight=min_weight, robust=robust, irls_iterations=irls_iterations,
                       max_gain=max_gain, bandwidth=bandwidth, huber_k=huber_k, tukey_c=tukey_c,
                       slope_ridge=slope_ridge, spread_limit=spread_limit,
                       irls_tolerance=irls_tolerance, left_out=left_out)
    direction = normalize(np.asarray(direction, dtype=np.float64))
    need_lit = np.logical_or.reduce([m > 0 for m in maps])
    need_sh = np.logical_or.reduce([m < 1 for m in maps])
    reliable_lit, reliable_sh = np.all(sbar_c >= 1.0, axis=0), np.all(sbar_c <= 0.0, axis=0)
    fits = (need_lit & ~reliable_lit).any() or (need_sh & ~reliable_sh).any()
    if fits and isinstance(diffuse, StoredImages):  # the fit's candidates once for both states
        cand = sh_candidates(direction, measured_directions, sh_neighbours)[1]
        fit_options["stacks"] = candidate_stacks(diffuse, sbar_measured, cand)
    common = (direction, diffuse, sbar_measured, measured_directions, fit_options)
    lit = _hypothesis(True, need_lit, reliable_lit, interp, corners, w, sbar_c, *common)
    shadowed = _hypothesis(False, need_sh, reliable_sh, interp, corners, w, sbar_c, *common)
    results = [_mixed(m, lit, shadowed, interp, restrict=several) for m in maps]
    return results if several else results[0]


def _black(h: int, w: int, c: int) -> Reconstruction:
    """The reconstruction of a target no corner has weight for."""
    zero = np.zeros((h, w, c), np.float32)
    none = np.zeros((h, w), bool)
    return Reconstruction(zero, zero.copy(), zero.copy(), none, none.copy(), none.copy())


def _restricted_to(hypothesis: tuple, needed: np.ndarray) -> tuple:
    """A hypothesis of :func:`_hypothesis` as if computed only where ``needed``: its part
    zero and its masks false elsewhere (a new part: the fallback fills it in place)."""
    part, done, extrapolated, short = hypothesis
    part = np.where(needed[..., None], part, np.float32(0)).astype(np.float32, copy=False)
    return part, done & needed, extrapolated & needed, short & needed


def _mixed(sbar_k: np.ndarray, lit: tuple, shadowed: tuple, interp: np.ndarray,
           restrict: bool) -> Reconstruction:
    """``Sbar_k R_lit + (1 - Sbar_k) R_shadowed`` of the hypotheses, the unfitted pixels
    filled (:func:`_fall_back`); ``restrict``: the hypotheses were computed for several maps,
    so are first cut to where ``sbar_k`` needs them (else they are used, and filled, in
    place)."""
    need_lit, need_sh = sbar_k > 0, sbar_k < 1
    if restrict:
        lit, shadowed = _restricted_to(lit, need_lit), _restricted_to(shadowed, need_sh)
    lit_part, done_lit, ext_lit, short_lit = lit
    shadow_part, done_sh, ext_sh, short_sh = shadowed
    fallback = short_lit | short_sh
    _fall_back(lit_part, need_lit & ~done_lit, shadow_part, done_sh, interp)
    _fall_back(shadow_part, need_sh & ~done_sh, lit_part, done_lit, interp)
    s = sbar_k[..., None]
    image = (s * lit_part + (1.0 - s) * shadow_part).astype(np.float32)
    extrapolated = ext_lit | ext_sh
    uncertain = extrapolated | fallback | ((sbar_k > 0) & (sbar_k < 1))
    return Reconstruction(image, lit_part, shadow_part, extrapolated, uncertain, fallback)

