"""Trust maps measured on the capture itself: our additions to paper sections 5.1 and 6.1.

The paper assumes that the optical flow always finds a highlight's motion (5.1) and that the
binary shadow maps are imprecise enough to need the blur of ``Sbar`` (6.1). A capture can show
where either holds: every measured direction ``m`` that lies between two of its neighbours
``i, j`` (:func:`validation_triples`) is predicted from them in two ways, and the per-pixel
errors against the photograph, summed over all such ``m`` and blurred
(:func:`validation_error_sums`), give the error of the candidate (the flow; the sharp shadow
map) and of the alternative (the cross-fade; the blurred map). One formula turns them into a
weight in [0, 1] (:func:`trust`):

- :func:`highlight_flow_trust`: the flow's highlight layer against a cross-fade (section 5);
- :func:`sharp_shadow_trust`: the target's own shadow map against ``Sbar`` (section 6).

The validation edges are twice as long as the capture's own, so the test is strict. The choice
of the parameters, with the measurements, is in docs/decisions.md ("flow trust", "sharp shadow
trust").
"""

from __future__ import annotations

import numpy as np

from relume.config import DEFAULTS
from relume.executor import Executor, SerialExecutor
from relume.reconstruction import reconstruct
from relume.sphere import normalize, triangulate

__all__ = ["highlight_flow_trust", "sharp_shadow_trust", "trust", "validation_error_sums",
           "validation_triples"]

_FLOW, _SYNTH = DEFAULTS.flow, DEFAULTS.synthesis


def trust(e_alternative: np.ndarray, e_candidate: np.ndarray, *, sharpness: float,
          margin: float, floor: float, no_evidence: float) -> np.ndarray:
    """Per-pixel weight of a candidate prediction against an alternative, from their errors.

    ``T = (A + z F) / (A + C + F)`` with ``A = E_alt^p``, ``C = (b E_cand)^p``, ``F = e^p``,
    ``p = sharpness``, ``b = margin``, ``e = floor``, ``z = no_evidence``: 1 where the
    candidate is clearly better, 1/2 where its error is ``1 / b`` of the alternative's (given
    enough evidence), 0 where it is worse, and ``z`` where both errors are far below ``e`` (no
    evidence either way). The margin ``b > 1`` favours the alternative.

    Parameters
    ----------
    e_alternative, e_candidate : (H, W) float arrays, summed validation errors (>= 0).
    sharpness : float, exponent ``p`` (a soft step; 4).
    margin : float, factor ``b`` on the candidate's error.
    floor : float, error level ``e`` below which there is no evidence (the per-validation
        evidence times the number of validations).
    no_evidence : float in [0, 1], the trust without evidence (1: the flow, the paper's
        method; 0: the blurred shadow maps, the paper's method).

    Returns
    -------
    (H, W) float32 in [0, 1].

    References
    ----------
    Our addition to paper 5.1 and 6.1; docs/decisions.md, "flow trust" and "sharp shadow trust".
    """
    floor_p = floor ** sharpness
    alternative_p = e_alternative ** sharpness
    candidate_p = (margin * e_candidate) ** sharpness
    return ((alternative_p + no_evidence * floor_p)
            / (alternative_p + candidate_p + floor_p)).astype(np.float32)


def validation_triples(directions: np.ndarray, *, full_sphere: bool = False,
                       min_opposition: float = _FLOW.trust_min_opposition,
                       t_range: tuple[float, float] = _FLOW.trust_t_range
                       ) -> list[tuple[int, int, int, float]]:
    """Measured directions that lie between two of their neighbours, as ``(i, m, j, t)``.

    For every measured ``m``, the pair of its neighbours ``(i, j)`` whose great-circle
    directions leave ``m`` most nearly opposite (cosine of the angle between the tangents below
    ``-min_opposition``), with ``m`` at fraction ``t = angle(i, m) / (angle(i, m) +
    angle(m, j))`` inside ``t_range``: ``m`` then plays the midpoint of an edge ``(i, j)``
    twice as long as the capture's own edges.

    Parameters
    ----------
    directions : (n, 3) float array, the measured light directions.
    full_sphere : bool, light-stage triangulation (no virtual pole).
    min_opposition : float in [0, 1], how nearly opposite the two neighbours must lie.
    t_range : (float, float), positions of ``m`` on its edge that count.

    Returns
    -------
    list of ``(i, m, j, t)``, in the order of ``m``.

    References
    ----------
    Our addition to paper 5.1 and 6.1 (the capture as its own validation set).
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


def validation_error_sums(task, triples, inputs: dict, *, shape: tuple[int, int], sigma: float,
                          executor: Executor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The two error maps of a validation, summed over the triples and blurred.

    Parameters
    ----------
    task : callable ``task(triple, inputs)`` returning two (H, W) per-pixel error maps of two
        ways to predict the validation direction (a task of the executor).
    triples : list of ``(i, m, j, t)`` from :func:`validation_triples`.
    inputs : dict, the read-only inputs of the tasks.
    shape : (H, W).
    sigma : float, Gaussian blur (px) of the sums.
    executor : :class:`relume.executor.Executor` running the tasks (serial when None).

    Returns
    -------
    Both error maps summed over the triples in their order and blurred, (H, W) float64 each.

    References
    ----------
    Our addition to paper 5.1 and 6.1.
    """
    import cv2

    sums = [np.zeros(shape, np.float64), np.zeros(shape, np.float64)]
    for errors in (executor or SerialExecutor()).map(task, triples, inputs, chunksize=4):
        for total, error in zip(sums, errors):
            total += error
    return tuple(cv2.GaussianBlur(total, (0, 0), sigma) for total in sums)


# ---------------------------------------------------------------------------------------------
# The flow's highlight layers against a cross-fade (paper 5.1)
# ---------------------------------------------------------------------------------------------

def _flow_errors(triple, inputs: dict):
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


def highlight_flow_trust(directions: np.ndarray, diffuse: np.ndarray, highlight: np.ndarray, *,
                         full_sphere: bool = False, flow_params=None,
                         sigma: float = _FLOW.trust_sigma,
                         sharpness: float = _FLOW.trust_sharpness,
                         margin: float = _FLOW.trust_margin,
                         evidence: float = _FLOW.trust_evidence,
                         min_opposition: float = _FLOW.trust_min_opposition,
                         t_range: tuple[float, float] = _FLOW.trust_t_range,
                         executor: Executor | None = None) -> np.ndarray:
    """Where the optical flow interpolates this capture's highlights better than a cross-fade.

    Every measured direction ``m`` between two of its neighbours (:func:`validation_triples`)
    is predicted from them as ``D_m + H``, with ``H`` once from the flow and once from the
    cross-fade, and both are compared with the photograph ``R_m`` (luminance, sRGB-encoded,
    like the 8-bit metrics). The per-pixel errors summed over all such ``m`` and blurred with a
    Gaussian of ``sigma`` px give ``E_flow`` and ``E_fade``; the trust is
    :func:`trust` ``(E_fade, E_flow)``,

        ``T = (E_fade^p + e^p) / (E_fade^p + (b E_flow)^p + e^p)``,

    1 where the flow is much better, 0 where it is worse, and 1 (the paper's method) where
    there is no evidence at all (both errors far below ``e = evidence * count``, ``count`` the
    number of validation directions; without highlights ``H`` is zero either way). The margin
    is there because a wrong flow costs more than a right one gains (a misplaced highlight is
    counted twice, where it is and where it should be). See docs/decisions.md, "flow trust".

    Parameters
    ----------
    directions : (n, 3) float array, the measured light directions.
    diffuse, highlight : (n, H, W, C) float arrays, ``D`` and ``H`` of the segmentation.
    full_sphere : bool, light-stage triangulation.
    flow_params : :class:`relume.flow.FlowParameters` (defaults when None).
    sigma : float, Gaussian blur (px) of the summed errors (default 8).
    sharpness : float, exponent ``p`` (default 4).
    margin : float, factor ``b`` on the flow's error (default 2).
    evidence : float, per-validation error (sRGB units) below which the flow is kept
        (default 1e-4).
    min_opposition, t_range : which measured directions validate (:func:`validation_triples`).
    executor : :class:`relume.executor.Executor` running the validation flows (serial when
        None).

    Returns
    -------
    (H, W) float32 in [0, 1].

    References
    ----------
    Our addition to paper 5.1 (highlight interpolation by optical flow).
    """
    triples = validation_triples(directions, full_sphere=full_sphere,
                                 min_opposition=min_opposition, t_range=t_range)
    shape = np.asarray(diffuse[0]).shape[:2]
    if not triples:
        return np.ones(shape, np.float32)
    e_flow, e_fade = validation_error_sums(
        _flow_errors, triples, dict(diffuse=diffuse, highlight=highlight, params=flow_params),
        shape=shape, sigma=sigma, executor=executor)
    return trust(e_fade, e_flow, sharpness=sharpness, margin=margin,
                 floor=evidence * len(triples), no_evidence=1.0)


# ---------------------------------------------------------------------------------------------
# The target's own shadow map against the blurred one (paper 6.1)
# ---------------------------------------------------------------------------------------------

def _sharpness_errors(triple, inputs: dict):
    """Per-pixel sRGB luminance errors at one validation direction ``m`` of the reconstruction
    from its two neighbours with the sharp and with the blurred predicted shadow map (a task
    of the executor)."""
    from relume.color import linear_to_srgb as encode, luminance
    from relume.levelset import blend_shadow_maps

    i, m, j, t = triple
    s = inputs
    lit, diffuse, directions, window = s["lit"], s["diffuse"], s["directions"], s["window"]
    if window is None:
        sharp = blend_shadow_maps(lit[i], lit[j], **s["levelset_options"])
    else:
        shape = lit.shape[1:]
        sharp = window.crop(blend_shadow_maps(*window.pair(i, j, shape, s["levelset_options"]),
                                              **s["levelset_options"]), shape)
    sharp = sharp.astype(np.float32)
    blurred = (lit[i].astype(np.float32) + sharp + lit[j]) / 3.0
    truth = encode(luminance(np.asarray(diffuse[m], np.float32)))
    recos = reconstruct(directions[m], np.array([i, j, i]), np.array([1.0 - t, t, 0.0]),
                        [sharp, blurred], s["sbar"], diffuse, directions, left_out=m,
                        **s["options"])      # m's own samples would give the answer away
    return [np.abs(encode(luminance(reco.image)) - truth) for reco in recos]


def sharp_shadow_trust(directions: np.ndarray, lit: np.ndarray, diffuse: np.ndarray,
                       sbar_measured: np.ndarray, *, full_sphere: bool = False,
                       sigma: float = _SYNTH.sharp_trust_sigma,
                       sharpness: float = _SYNTH.sharp_trust_sharpness,
                       margin: float = _SYNTH.sharp_trust_margin,
                       evidence: float = _SYNTH.sharp_trust_evidence,
                       t_range: tuple[float, float] = _SYNTH.sharp_trust_t_range,
                       executor: Executor | None = None, reconstruct_options: dict | None = None,
                       min_opposition: float = _SYNTH.sharp_trust_min_opposition,
                       levelset_options: dict | None = None, shadow_window=None) -> np.ndarray:
    """Where this capture's shadow maps are precise enough to be used without the blur.

    The paper mixes the two hypotheses with ``Sbar_k``, the mean shadow map of the 10 nearest
    upsampled directions, because "the shadow maps are binary and possibly imprecise". Where
    they are precise the blur only softens hard shadow edges. Every measured ``m`` between two
    neighbours ``i, j`` (:func:`validation_triples` with ``t`` in ``t_range``, so that the
    level-set midpoint stands for ``m``) gets the predicted shadow map ``S = blend(S_i, S_j)``
    (:func:`relume.levelset.blend_shadow_maps`), and ``D_m`` is reconstructed from ``i, j``
    (:func:`relume.reconstruction.reconstruct`, ``m``'s own samples excluded) twice: with
    ``Sbar_m = S`` (sharp) and with ``(S_i + S + S_j) / 3`` (the blur: at the validation edges,
    twice the capture's spacing, the 10 nearest upsampled directions reach about as far as the
    two ends). The sRGB luminance errors against ``D_m``, summed over all ``m`` and blurred
    with a Gaussian of ``sigma`` px, give ``E_sharp`` and ``E_blur``; the trust is
    :func:`trust` ``(E_blur, E_sharp)`` without evidence meaning the blur,

        ``T = E_blur^p / (E_blur^p + (b E_sharp)^p + e^p)``,  ``e = evidence * count``,

    1 where the sharp map is clearly better, 0 (the paper's blur) where it is worse or where
    there is no evidence. Synthesis then uses ``Sbar_k = T S_k + (1 - T) Sbar_k``
    (:func:`relume.blurred_shadows.target_shadow`). See docs/decisions.md, "sharp shadow trust".

    Parameters
    ----------
    directions : (n, 3) float array, the measured light directions.
    lit : (n, H, W) bool array, the shadow maps of the segmentation.
    diffuse : (n, H, W, C) float array, the highlight-free measured images ``D``.
    sbar_measured : (n, H, W) float array,
        :func:`relume.blurred_shadows.measured_blurred_shadows` of the upsampled maps.
    full_sphere : bool, light-stage triangulation.
    sigma, sharpness, margin, evidence : float, see above (defaults 8 px, 4, 1.5, 1e-4).
    t_range : (float, float), positions of ``m`` on its validation edge that count.
    executor : :class:`relume.executor.Executor` running the validation reconstructions
        (serial when None).
    reconstruct_options : dict, keyword arguments of :func:`relume.reconstruction.reconstruct`.
    min_opposition : float, how nearly opposite the neighbours of ``m`` must lie
        (:func:`validation_triples`).
    levelset_options : dict, keyword arguments of :func:`relume.levelset.blend_shadow_maps`.
    shadow_window : optional :class:`relume.upsampling.ShadowWindow` of ``lit`` and a ring
        around it, for a spatial tile. The level-set blends are made there and cropped: a blend's fronts meet half way between
        the two maps' boundaries, so a pixel's blend depends on boundaries as far away as the
        shadow moves between ``i`` and ``j``, twice the capture's spacing
        (:func:`relume.tiling.shadow_window`). The triples counted are then those whose
        two maps differ somewhere in the window.

    Returns
    -------
    (H, W) float32 in [0, 1].

    References
    ----------
    Our addition to paper 6.1 (reconstruction based on shadow maps).
    """
    def differ(i: int, j: int) -> bool:
        if shadow_window is None:
            return bool((lit[i] != lit[j]).any())
        return shadow_window.differ(i, j)

    triples = [tr for tr in validation_triples(directions, full_sphere=full_sphere,
                                               min_opposition=min_opposition, t_range=t_range)
               if differ(tr[0], tr[2])]
    shape = np.asarray(lit[0]).shape
    if not triples:
        return np.zeros(shape, np.float32)
    e_sharp, e_blur = validation_error_sums(
        _sharpness_errors, triples,
        dict(lit=np.asarray(lit, bool), sbar=np.asarray(sbar_measured, np.float32),
             diffuse=np.asarray(diffuse, np.float32),
             directions=np.asarray(directions, np.float64),
             options=dict(reconstruct_options or {}),
             levelset_options=dict(levelset_options or {}),
             window=shadow_window),
        shape=shape, sigma=sigma, executor=executor)
    return trust(e_blur, e_sharp, sharpness=sharpness, margin=margin,
                 floor=evidence * len(triples), no_evidence=0.0)
