"""Image synthesis for intermediate light directions (paper section 6; METHOD.md "Synthesis").

For a target direction ``k`` of the upsampled set the image is made in three steps:

1. **Reconstruction based on shadow maps** (paper 6.1,
   :func:`relume.reconstruction.reconstruct`). Blurred shadow maps ``Sbar``
   (:mod:`relume.blurred_shadows`) say how lit pixel ``(x, y)`` is at ``k`` and in which state
   the measured corners ``a, b, c`` of ``k``'s triangle observed it. Two hypotheses are built
   per pixel, ``R_lit`` and ``R_shadowed``: barycentric interpolation of the highlight-free
   images ``D`` where all corners reliably saw the pixel in that state, else a robust two-band
   spherical-harmonic fit (:mod:`relume.shfit`). They are mixed as
   ``Sbar_k R_lit + (1 - Sbar_k) R_shadowed``.
2. **Regularisation with image-based priors** (paper 6.2, :func:`relume.priors.regularise`):
   Wexler-style iterations over the uncertain pixels (extrapolated, or ``0 < Sbar_k < 1``) with
   windows matched up to an intensity scale in the ``D`` of neighbouring measured directions.
3. **Highlights**: the warped highlight layer ``H_k`` of the upsampled maps is added.

This module is the driver (:func:`synthesise`, :func:`synthesise_parts`). Where the capture
shows that its shadow maps are precise (:func:`relume.validation.sharp_shadow_trust`, our
addition), ``Sbar_k`` leans towards the target's own binary map
(:func:`relume.blurred_shadows.target_shadow`), which keeps hard shadow edges hard.

``relume.synthesis.reconstruct``, ``interpolate``, ``regularise``, ``blurred_shadow`` and the
other names this module exported before the split are still importable from here (see
``__all__``); their homes are the modules above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relume.blurred_shadows import (blur_neighbours, blurred_shadow, blurred_shadows,
                                    measured_blurred_shadows, target_shadow)
from relume.config import DEFAULTS
from relume.priors import prior_sources, regularise
from relume.reconstruction import Reconstruction, interpolate, reconstruct
from relume.shfit import sh_extrapolate
from relume.validation import sharp_shadow_trust

__all__ = [
    "SynthesisParts",
    "SynthesisStats",
    "synthesise",
    "synthesise_parts",
    # re-exported from their own modules (documented names before the split):
    "Reconstruction",
    "blur_neighbours",
    "blurred_shadow",
    "blurred_shadows",
    "interpolate",
    "measured_blurred_shadows",
    "prior_sources",
    "reconstruct",
    "regularise",
    "sh_extrapolate",
    "sharp_shadow_trust",
    "target_shadow",
]


@dataclass(frozen=True)
class SynthesisStats:
    """What :func:`synthesise` did to one image: shares of its pixels."""

    extrapolated_share: float   #: a hypothesis with weight came from the SH fit
    regularised_share: float    #: regularised with image-based priors (0 without priors)
    fallback_share: float       #: too few samples for the two-band fit


def synthesise(index: int, maps, diffuse: np.ndarray, sbar_measured: np.ndarray, *,
               priors: bool | None = None, neighbours: int | None = None,
               sbar_k: np.ndarray | None = None, prior_count: int | None = None, config=None,
               reconstruct_options: dict | None = None,
               regularise_options: dict | None = None) -> tuple[np.ndarray, SynthesisStats]:
    """Synthesise the image of direction ``index`` of the upsampled set (paper section 6).

    ``R_reco`` from the shadow maps (:func:`relume.reconstruction.reconstruct`, with the
    target's measured triangle and weights from ``maps``), regularised with image-based priors
    on its uncertain pixels if ``priors`` (:func:`relume.priors.regularise`, sources from
    :func:`relume.priors.prior_sources`), plus the warped highlight layer
    ``H_k = maps.highlight[index]``.

    Parameters
    ----------
    index : the target, an index into ``maps.directions`` (a measured index reproduces its
        own ``D + H`` up to the blurring of ``Sbar``).
    maps : relume.upsampling.UpsampledMaps.
    diffuse : (n, H, W, C) highlight-free measured images ``D``.
    sbar_measured : (n, H, W) from :func:`relume.blurred_shadows.measured_blurred_shadows`
        (with ``config.synthesis.shadow_blur_neighbours``).
    priors : run the regularisation of paper 6.2; default ``config.priors.enabled``.
    neighbours : directions averaged into ``Sbar_k``; default
        ``config.synthesis.shadow_blur_neighbours`` (the paper's 10).
    sbar_k : optional precomputed ``Sbar_k``. Computed here it is the blurred map, mixed with
        the target's own map by ``maps.shadow_trust`` where that is set
        (:func:`relume.validation.sharp_shadow_trust`).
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

    References
    ----------
    Paper section 6 (6.1 reconstruction, 6.2 priors, highlights from section 5).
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
        ``R_shadowed`` (with the sharp-shadow trust applied, :func:`relume.blurred_shadows.target_shadow`).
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


def synthesise_parts(index: int, maps, diffuse: np.ndarray, sbar_measured: np.ndarray, *,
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
        sbar_k = target_shadow(maps, int(index), neighbours=neighbours)
    n = maps.n_measured
    fit_options = {**config.synthesis.fit_options(), **(reconstruct_options or {})}
    reco = reconstruct(maps.directions[index], maps.triangle[index], maps.weights[index],
                       sbar_k, sbar_measured, diffuse, maps.directions[:n], **fit_options)
    image = reco.image
    regularised = 0.0
    if priors and reco.uncertain.any():
        count = config.priors.sources if prior_count is None else prior_count
        sources = diffuse[prior_sources(maps, index, count=count)]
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
