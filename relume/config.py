"""The configuration: every tunable of the method, once, in sections that serialise to JSON.

Defaults are the paper's values, or METHOD.md's pick where the paper gives a range, or the
value our own additions were measured with (the docstrings say which). A copy is written next
to every output so that a result can always be traced to the settings that made it.

Sections (one frozen dataclass each, checked on construction):

============  =========================================================================
key           what it configures
============  =========================================================================
segmentation  the reference image ``P`` and the highlight masks (paper 4, 4.1)
hole_filling  the exemplar-based hole filling that gives ``D`` (paper 4.1, Wexler et al.)
shadows       the shadow maps by region growing (paper 4.2)
flow          the optical flow of the highlight layers and its trust map (paper 5.1)
level_sets    the level-set blending of the shadow maps (paper 5.2)
synthesis     the reconstruction from shadow maps and its sharp-shadow trust (paper 6.1)
priors        the regularisation with image-based priors (paper 6.2)
normals       photometric-stereo normals and shading-based shadow labels (issue 13)
reflectance   the capture's own spatially varying reflectance model (issue 13)
mixing        the per-pixel mixing of predictors by leave-one-out validation (issue 13)
output        what is written (format)
tiling        the spatial tiles a large capture is processed in (issue 14)
execution     how the work is spread over cores; never changes a result byte
============  =========================================================================

plus ``levels`` (subdivision rounds, paper 5) and ``seed`` (every random choice).

The functions of the method keep documented keyword parameters whose defaults are those of
:data:`DEFAULTS`; the pipeline passes the configured values explicitly. Every check failure is
a :class:`relume.errors.ConfigError` naming the dotted key, the value and what is allowed.
"""

from __future__ import annotations

import functools
import json
import math
import numbers
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Mapping

from relume.errors import ConfigError


# ---------------------------------------------------------------------------------------------
# Declaring and checking a setting
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Allowed:
    """What a setting allows beyond its type: a numeric range, a set of choices, and for a
    pair whether it must be ordered (low <= high)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    ordered: bool = False

    def admits(self, value) -> bool:
        if self.choices:
            return value in self.choices
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return False
        return True

    def __str__(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.low is not None and self.high is not None:
            return (("in (" if self.low_open else "in [") + f"{self.low:g}, {self.high:g}"
                    + (")" if self.high_open else "]"))
        if self.low is not None:
            return (">" if self.low_open else ">=") + f" {self.low:g}"
        if self.high is not None:
            return ("<" if self.high_open else "<=") + f" {self.high:g}"
        return "any value"


def setting(default, low=None, high=None, *, low_open: bool = False, high_open: bool = False,
            choices: tuple[str, ...] = (), ordered: bool = False):
    """A dataclass field with its allowed values (see :class:`_Allowed`)."""
    return field(default=default, metadata={"allowed": _Allowed(low, high, low_open, high_open,
                                                                tuple(choices), ordered)})


def _type_name(hint) -> str:
    names = {bool: "true or false (a JSON boolean)", int: "an integer", float: "a finite number",
             str: "a string"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def _checked(key: str, value, hint, setting_field):
    """``value`` converted to the field's type (int -> float, list -> tuple), or ConfigError."""
    allowed = setting_field.metadata.get("allowed")

    def refuse(requirement: str):
        default = setting_field.default
        shown = "" if isinstance(default, type(MISSING)) else f" (default {json.dumps(default)})"
        raise ConfigError(f"{key} = {value!r} is not allowed: must be {requirement}{shown}")

    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        if value is None:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            refuse(f"a list of {len(args)} numbers")
        items = tuple(_checked(f"{key}[{i}]", v, a, setting_field)
                      for i, (v, a) in enumerate(zip(value, args)))
        if allowed is not None and allowed.ordered and list(items) != sorted(items):
            refuse("in increasing order")
        return items
    if isinstance(hint, type) and issubclass(hint, Section):
        if not isinstance(value, hint):
            refuse(f"a {hint.__name__}")
        return value
    if hint is bool:
        if type(value) is not bool:
            refuse(_type_name(bool) + ", not a string or a number")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            refuse(_type_name(int) + (f" {allowed}" if allowed else ""))
        value = int(value)
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                or not math.isfinite(value):
            refuse(_type_name(float) + (f" {allowed}" if allowed else ""))
        value = float(value)
    elif hint is str:
        if not isinstance(value, str):
            refuse(_type_name(str) + (f", {allowed}" if allowed else ""))
    if allowed is not None and not allowed.admits(value):
        refuse(str(allowed))
    return value


class Section:
    """Base of the configuration sections: every field is checked (and normalised) when the
    section is made, so an invalid configuration cannot exist."""

    #: The section's key in :class:`Config` ("" for the top level).
    key: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = _type_hints(type(self))
        for f in fields(self):
            dotted = f"{self.key}.{f.name}" if self.key else f.name
            object.__setattr__(self, f.name, _checked(dotted, getattr(self, f.name),
                                                      hints[f.name], f))

    def options(self, *names: str) -> dict:
        """The named fields as keyword arguments (all fields when none are named)."""
        return {name: getattr(self, name) for name in names or [f.name for f in fields(self)]}


# ---------------------------------------------------------------------------------------------
# The sections
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SegmentationConfig(Section):
    """The reference image and the highlight masks (paper sections 4 and 4.1; METHOD.md
    "Segmentation"; :func:`relume.segmentation.reference_image` and
    :func:`relume.segmentation.highlight_masks`).

    Attributes
    ----------
    reference_quantile : rank quantile (0-1) of the reference image ``P``; the paper's
        P_230 of 256 images is 0.9. Also the quantile of the shadow seeds' ``P_D`` (paper 4.2
        uses the same rank; :func:`relume.segmentation.shadow_seeds`).
    f_highlight : highlight threshold factor over ``P`` (ratio): a pixel is a highlight where
        ``lum(R) > f_highlight * max(P, highlight_p_floor)``. Paper: 2 or 4; METHOD.md picks 3.
    highlight_p_floor : absolute floor under ``P`` in that test (linear radiance). Our
        addition: 0.01 makes a highlight reach at least 0.03 linear (~49/255 sRGB), far above
        the JPEG noise of dark backgrounds and masked pixels, where ``P`` ~ 0 and the relative
        test alone flags every speck of noise.
    saturation : linear value (0-1) at or above which a channel counts as sensor-saturated;
        pixels with all channels saturated are highlights (8-bit 255 -> 1.0, so 0.999). null
        turns the test off (HDR inputs, whose values above 1 are radiance, not clipping).
    highlight_dilation : box size (px) of the dilation of the highlight masks, to take in the
        haze around highlights (paper: 3x3 or 5x5; 5). 0 or 1: no dilation.
    max_highlight_area : largest connected highlight, as a share (0-1) of the image; larger
        lobes stay in ``D`` (our addition: hole filling cannot invent the surface under a lobe
        covering half the image; measured -3 dB on SynthRTI Single/Object1/material6). null
        keeps every component.
    max_area_join : box size (px) of a dilation that joins close highlight components into
        one lobe for ``max_highlight_area``; the lobe's size is its mask pixels (our addition:
        a broad lobe cut into pieces by thin darker lines is still a lobe hole filling would
        have to invent: on the gilded icon tiled to 6 MP one light's lobe fell into ~2,500
        pieces of at most 1.7 % of the image, kept, which made one hole group of 63 %). 5, the
        highlight dilation's box, joins pieces less than about 5 px apart. 0 or 1: each
        component alone (as before).
    """

    key: ClassVar[str] = "segmentation"

    reference_quantile: float = setting(0.9, 0.0, 1.0)
    f_highlight: float = setting(3.0, 0.0, low_open=True)
    highlight_p_floor: float = setting(0.01, 0.0)
    saturation: float | None = setting(0.999, 0.0, low_open=True)
    highlight_dilation: int = setting(5, 0)
    max_highlight_area: float | None = setting(0.05, 0.0, 1.0, low_open=True)
    max_area_join: int = setting(5, 0)

    def mask_options(self) -> dict:
        """The keyword arguments of :func:`relume.segmentation.highlight_masks` (all but the
        images and ``reference``)."""
        return {"f_highlight": self.f_highlight, "p_floor": self.highlight_p_floor,
                "dilation": self.highlight_dilation, "saturation": self.saturation,
                "max_area": self.max_highlight_area, "max_area_join": self.max_area_join}


@dataclass(frozen=True)
class HoleFillingConfig(Section):
    """Exemplar-based hole filling of the highlight pixels, giving ``D`` (paper 4.1 after
    Wexler, Shechtman and Irani; :func:`relume.inpaint.fill_holes`,
    :func:`relume.segmentation.exemplar_neighbours`).

    Attributes
    ----------
    exemplar_images : images of neighbouring lights lending exemplars to each image's fill
        (count; paper 4.1 "the images for neighbouring light configurations"). 6: the
        first ring of a dense dome.
    exemplar_candidates : nearest directions among which those exemplars are chosen, by how
        little of the hole their own highlights cover (count; our addition: on gold leaf the
        nearest lights put their highlight on the same region). 12: two rings.
    radius : window radius r (px), windows (2r + 1)^2; 3 gives Wexler's 7x7.
    iterations_per_level : search + vote iterations per pyramid level (count; Wexler: a few;
        5 converged on our tests).
    search_iterations : PatchMatch passes per iteration (count; 3, each warm-started).
    sigma_percentile : the vote weights are ``exp(-d / (2 sigma^2))`` with sigma^2 this
        percentile (0-100) of the match distances (Wexler et al.: 75).
    locality : strength of the close-by term relative to the image's variance (ratio; paper
        4.1 favours close-by regions; 1: a window sqrt(H W) px away pays one variance).
    source_margin : crop margin around each hole group (windows); sources are limited to that
        crop (the paper's preference for close-by regions in its strongest form). null: the
        whole image.
    pyramid_levels : levels of the coarse-to-fine pyramid (count, 1 = full resolution only);
        null: halve until the hole is about one window across.
    telea_radius : neighbourhood radius (px) of the Telea fill that starts the coarsest level
        (OpenCV's usual 3; it only needs a rough start).
    """

    key: ClassVar[str] = "hole_filling"

    exemplar_images: int = setting(6, 0)
    exemplar_candidates: int = setting(12, 1)
    radius: int = setting(3, 1)
    iterations_per_level: int = setting(5, 1)
    search_iterations: int = setting(3, 1)
    sigma_percentile: float = setting(75.0, 0.0, 100.0, low_open=True)
    locality: float = setting(1.0, 0.0)
    source_margin: int | None = setting(4, 1)
    pyramid_levels: int | None = setting(None, 1)
    telea_radius: float = setting(3.0, 0.0, low_open=True)

    def fill_options(self) -> dict:
        """The keyword arguments of :func:`relume.inpaint.fill_holes` but the seed."""
        return {"levels": self.pyramid_levels,
                **self.options("radius", "iterations_per_level", "search_iterations",
                               "sigma_percentile", "locality", "source_margin", "telea_radius")}


@dataclass(frozen=True)
class ShadowsConfig(Section):
    """Binary shadow maps by region growing over the graph of light directions (paper 4.2;
    METHOD.md "Segmentation"; :func:`relume.segmentation.shadow_maps`).

    Attributes
    ----------
    f_lit : growth factor (ratio) for lights ``f_lit_spacing_deg`` apart: a shadowed light
        becomes lit when ``L_i > f_lit ** (angle / spacing) * L_j`` for a lit neighbour ``j``
        (paper: 0.66-0.9 for lights ~10 deg apart; METHOD.md: 0.75).
    f_lit_spacing_deg : the light spacing (degrees) ``f_lit`` was tuned for (paper: ~10); the
        exponent keeps the test's meaning on sparser domes.
    cosine_prior : scale the growth factor towards the horizon by the matte falloff
        ``z_i / z_j`` (our addition, :func:`relume.segmentation.light_graph`; without it the
        lowest ring of a matte plane is all shadow). Domes only.
    level_quantile : rank quantile (0-1) of a pixel's typical lit level (our addition,
        :func:`relume.segmentation.level_seeds`; 0.75 lies below the few lights a broad lobe
        covers).
    level_factor : share (ratio) of that level above which a light is a lit seed (0 turns the
        level seeds off: METHOD.md's rule). 0.75: 0.25-0.5 cost 0.5-2 dB on the analytic
        scene, 0.75-1 nothing.
    presmooth_sigma : Gaussian pre-smoothing (px) of ``L = lum(D)`` against camera noise
        (paper 4.2 "a prefiltered version"; 1 px). 0: none.
    labels : which shadow labels the method uses: ``"paper"`` (the region growing above, paper
        4.2) or ``"shading"`` (below the pixel's predicted unshadowed value given its
        photometric-stereo normal, :func:`relume.normals.shading_shadow_labels`; issue 13).
    """

    key: ClassVar[str] = "shadows"

    f_lit: float = setting(0.75, 0.0, 1.0, low_open=True)
    f_lit_spacing_deg: float = setting(10.0, 0.0, 180.0, low_open=True)
    cosine_prior: bool = setting(True)
    level_quantile: float = setting(0.75, 0.0, 1.0)
    level_factor: float = setting(0.75, 0.0)
    presmooth_sigma: float = setting(1.0, 0.0)
    labels: str = setting("paper", choices=("paper", "shading"))

    def map_options(self, quantile: float) -> dict:
        """Keyword arguments of :func:`relume.segmentation.shadow_maps` (``quantile``: the
        seeds' rank quantile, ``segmentation.reference_quantile``)."""
        return dict(self.options("f_lit", "cosine_prior", "level_quantile", "level_factor",
                                 "presmooth_sigma"),
                    spacing_deg=self.f_lit_spacing_deg, quantile=quantile)


@dataclass(frozen=True)
class FlowConfig(Section):
    """Optical flow of the highlight layers and where to trust it (paper 5.1;
    :mod:`relume.flow`, :func:`relume.validation.highlight_flow_trust`). Also importable as
    ``relume.flow.FlowParameters``.

    The flow is OpenCV's DIS (MEDIUM preset) followed by the variational refinement of the
    Brox et al. energy (see :mod:`relume.flow` for why).

    Attributes
    ----------
    patch_size : DIS patch size (px; 8, the MEDIUM preset).
    patch_stride : DIS patch stride (px; 3, MEDIUM; smaller is denser).
    finest_scale : finest pyramid level DIS works on (0 = full resolution; MEDIUM uses 1, but
        near-mirror highlights are 3-4 px across and vanish at half resolution).
    gradient_descent_iterations : DIS inverse-search iterations per patch (count; 25, MEDIUM).
    dis_refinement_iterations : variational refinement iterations DIS runs per pyramid level
        (count; 5, MEDIUM).
    alpha : weight of the smoothness term of the Brox energy (20, OpenCV's default).
    delta : weight of the grey-value constancy term (5, OpenCV's default).
    gamma : weight of the gradient constancy term (10, OpenCV's default).
    epsilon : shift of the robust penaliser ``sqrt(s^2 + eps^2)`` (grey levels; 0.01).
    iterations : fixed-point iterations of the final full-resolution refinement on the sharp
        images (count; 10; 0 skips it).
    sor_iterations : inner SOR sweeps per fixed-point iteration (count; 5, OpenCV's default).
    compression : range compression of the copies used for matching, ``"log"`` or ``"clamp"``
        (the paper clamps; the log keeps the shape of HDR highlights; :func:`compress_range`).
    compression_log_percentile : percentile (0-100) of the positive values used as the knee
        of the log compression (50, the median).
    compression_clamp_percentile : percentile (0-100) used as the clamp level (95).
    channel : grey image for matching, ``"max"`` (the largest channel, keeps coloured
        highlights) or ``"luminance"``.
    presmooth : Gaussian blur (px) of the images DIS sees (4), so that a small highlight that
        moves by about its own size still overlaps its displaced copy; 0: none.
    inversion_iterations : fixed-point iterations of :func:`destination_flow` (count; 3 remove
        most of the error of "flow at the destination equals flow at the source"; 0: none).
    margin : pixels added around the highlights' bounding box where the flow is computed (24).
    min_box : smallest side (px) of that box, for the DIS pyramid (32).
    boxes : where one flow is computed: ``"union"`` (one box around every highlight of the
        edge's two maps, the paper's one flow per image pair) or ``"highlight"`` (our
        addition: each cluster of highlights, those within ``2 margin`` of each other, in its
        own box with its own range compression, and a cluster present in one map only
        cross-faded in place; a spatial tile then computes what the whole image does for
        every cluster inside its crop; docs/decisions.md, "spatial tiles").
    trust_check : measure on the capture where the flow interpolates its highlights better
        than a cross-fade and mix the two accordingly (our addition,
        :func:`relume.validation.highlight_flow_trust`); false: the flow everywhere (paper).
    trust_sigma : Gaussian blur (px) of the summed validation errors (8).
    trust_sharpness : exponent ``p`` of the trust (4: a soft step).
    trust_margin : factor ``b`` on the flow's error (2; a wrong flow costs more than a right
        one gains; measured with ``benchmarks/flow_trust.py``).
    trust_evidence : per-validation error (sRGB units) below which the flow is kept (1e-4;
        0.02 lost the small highlights of SynthRTI material3).
    trust_min_opposition : how nearly opposite (cosine) the two neighbours of a validation
        direction must lie (0.85; :func:`relume.validation.validation_triples`).
    trust_t_range : positions (0-1) of a validation direction on its edge that count
        ([0.25, 0.75]: near-midpoints).
    """

    key: ClassVar[str] = "flow"

    patch_size: int = setting(8, 1)
    patch_stride: int = setting(3, 1)
    finest_scale: int = setting(0, 0)
    gradient_descent_iterations: int = setting(25, 0)
    dis_refinement_iterations: int = setting(5, 0)
    alpha: float = setting(20.0, 0.0)
    delta: float = setting(5.0, 0.0)
    gamma: float = setting(10.0, 0.0)
    epsilon: float = setting(0.01, 0.0, low_open=True)
    iterations: int = setting(10, 0)
    sor_iterations: int = setting(5, 1)
    compression: str = setting("log", choices=("log", "clamp"))
    compression_log_percentile: float = setting(50.0, 0.0, 100.0, low_open=True)
    compression_clamp_percentile: float = setting(95.0, 0.0, 100.0, low_open=True)
    channel: str = setting("max", choices=("max", "luminance"))
    presmooth: float = setting(4.0, 0.0)
    inversion_iterations: int = setting(3, 0)
    margin: int = setting(24, 0)
    min_box: int = setting(32, 1)
    boxes: str = setting("highlight", choices=("union", "highlight"))
    trust_check: bool = setting(True)
    trust_sigma: float = setting(8.0, 0.0)
    trust_sharpness: float = setting(4.0, 0.0, low_open=True)
    trust_margin: float = setting(2.0, 0.0, low_open=True)
    trust_evidence: float = setting(1e-4, 0.0)
    trust_min_opposition: float = setting(0.85, 0.0, 1.0)
    trust_t_range: tuple[float, float] = setting((0.25, 0.75), 0.0, 1.0, ordered=True)


@dataclass(frozen=True)
class LevelSetConfig(Section):
    """Level-set blending of two shadow maps (paper 5.2, after Whitaker;
    :func:`relume.levelset.blend_shadow_maps`; the field names are its keyword arguments).

    Attributes
    ----------
    presmooth_sigma : Gaussian smoothing (px) of the binary masks before the evolution (1;
        the evolution needs a gradient across the mask edges).
    dt : explicit time step (1.0; capped by :func:`relume.levelset.stable_dt` at
        ``dt max|grad| <= 0.5``, just below the measured stability limit 0.54, which at
        ``presmooth_sigma = 1`` allows 1.39; see docs/decisions.md, "level-set time step").
    tolerance : stop when the mean ``|u - v|`` over the evolving pixels is below it (1e-3).
    max_iterations : hard limit on the time steps (count; 150, twice the 75 in which a disc
        moving 9 px converges at ``dt = 1``). On real captures this cap is what stops the blend, so
        ``dt * max_iterations`` (150) is the evolution time that decides the result: the
        former ``dt = 0.5`` with 300 steps evolves as long, in twice the steps.
    min_decrease : stop when the mean ``|u - v|`` decreases by less than this relative amount
        in one step (1e-5: it stopped decreasing).
    shrink_limit : a shadow whose blended area is below this share of the mean of its two
        input areas is reported as vanished (paper 7.1; 0.5).
    min_component_area : shadow components smaller than this (px, mean input area) are not
        reported (8: noise).
    keep_agreement : where the two inputs agree, keep their value (true); false takes the
        re-quantised meeting image wherever the smoothed inputs differ.
    settle_steps : every this many steps, compare the re-quantised meeting image
        ``(u + v) / 2 >= 0.5`` with the one this many steps before, and stop when no pixel
        changed (count; our addition, issue 14). 0: only ``tolerance``, ``min_decrease``
        and ``max_iterations`` stop a blend (METHOD.md's rule), and on real captures none
        of the first two ever does: on an interior tile of the 1 MP analytic capture every
        sampled blend ran the full 150 steps, though its meeting image last changed after
        111 steps at the median. 10 (the default) took 25 % fewer steps and 16 % less
        level-set time on 73 of that tile's blends, which then differ from the 150-step
        ones in 23 pixels (docs/decisions.md, "level-set settling").
    """

    key: ClassVar[str] = "level_sets"

    presmooth_sigma: float = setting(1.0, 0.0)
    dt: float = setting(1.0, 0.0, low_open=True)
    tolerance: float = setting(1e-3, 0.0, low_open=True)
    max_iterations: int = setting(150, 0)
    min_decrease: float = setting(1e-5, 0.0, 1.0)
    shrink_limit: float = setting(0.5, 0.0, 1.0)
    min_component_area: int = setting(8, 0)
    keep_agreement: bool = setting(True)
    settle_steps: int = setting(10, 0)


@dataclass(frozen=True)
class SynthesisConfig(Section):
    """Reconstruction based on shadow maps (paper 6.1; METHOD.md "Synthesis";
    :func:`relume.reconstruction.reconstruct`, :func:`relume.shfit.sh_extrapolate`,
    :func:`relume.validation.sharp_shadow_trust`).

    Attributes
    ----------
    shadow_blur_neighbours : directions of the upsampled set averaged into the blurred shadow
        maps ``Sbar`` (count; paper: 10, about two thirds of a measured triangle at two
        subdivision levels).
    sh_neighbours : candidate samples of the two-band SH fit, the nearest measured directions
        (count; METHOD.md: 12-20; 16).
    min_samples : fewer selected samples than this: band 0 only (count; 6 for 4 unknowns).
    min_weight : prior weight (0-1, from ``Sbar``) a sample needs to be selected (0.5: seen
        more in the state than not).
    robust : robust weights of the IRLS fit: ``"tukey"`` (one Huber step, then Tukey's
        biweight, which rejects misclassified samples completely), ``"huber"`` or ``"none"``.
    irls_iterations : re-weighting steps after the first solve (count; 5).
    max_gain : upper clamp of the fitted value relative to the brightest selected sample
        (ratio; 2 stops a badly conditioned extrapolation from running away).
    bandwidth : angular fall-off of the sample weights, in units of the angle of the
        ``min_samples``-th candidate (1: keeps the fit local whatever the spacing, +0.4 dB at
        shadow boundaries on the analytic scene); null: no fall-off.
    huber_k : Huber's tuning constant (in robust standard deviations; 1.345: 95 % efficiency
        under Gaussian noise).
    tukey_c : Tukey's tuning constant (robust standard deviations; 4.685: 95 % efficiency).
    slope_ridge : relative ridge on degenerate band-1 coefficients (1e-2: a single ring of
        lights falls back to the ring's level instead of a wild slope across elevations).
    spread_limit : standard deviation of the sample directions (per axis, unit-vector units)
        below which a slope counts as unknown (0.02).
    irls_tolerance : IRLS stops once no robust weight moves by more than this (1e-3).
    sharp_shadow_check : measure on the capture where its shadow maps are precise enough to
        mix the hypotheses with the target's own shadow map instead of the blurred one (our
        addition, :func:`relume.validation.sharp_shadow_trust`; +2.5 dB on the analytic scene);
        false: the blur everywhere (paper).
    sharp_trust_sigma : Gaussian blur (px) of the summed validation errors (8).
    sharp_trust_sharpness : exponent ``p`` of the trust (4).
    sharp_trust_margin : factor ``b`` on the sharp map's error (1.5, favouring the paper's
        blur; docs/decisions.md, "sharp shadow trust").
    sharp_trust_evidence : per-validation error (sRGB units) below which the blur is kept
        (1e-4).
    sharp_trust_min_opposition : how nearly opposite (cosine) the two neighbours of a
        validation direction must lie (0.85).
    sharp_trust_t_range : positions (0-1) of a validation direction on its edge that count
        ([0.4, 0.6]: close enough to the midpoint that the level-set blend stands for it).
    """

    key: ClassVar[str] = "synthesis"

    shadow_blur_neighbours: int = setting(10, 1)
    sh_neighbours: int = setting(16, 1)
    min_samples: int = setting(6, 1)
    min_weight: float = setting(0.5, 0.0, 1.0, high_open=True)
    robust: str = setting("tukey", choices=("tukey", "huber", "none"))
    irls_iterations: int = setting(5, 0)
    max_gain: float = setting(2.0, 0.0, low_open=True)
    bandwidth: float | None = setting(1.0, 0.0, low_open=True)
    huber_k: float = setting(1.345, 0.0, low_open=True)
    tukey_c: float = setting(4.685, 0.0, low_open=True)
    slope_ridge: float = setting(1e-2, 0.0)
    spread_limit: float = setting(0.02, 0.0, low_open=True)
    irls_tolerance: float = setting(1e-3, 0.0)
    sharp_shadow_check: bool = setting(True)
    sharp_trust_sigma: float = setting(8.0, 0.0)
    sharp_trust_sharpness: float = setting(4.0, 0.0, low_open=True)
    sharp_trust_margin: float = setting(1.5, 0.0, low_open=True)
    sharp_trust_evidence: float = setting(1e-4, 0.0)
    sharp_trust_min_opposition: float = setting(0.85, 0.0, 1.0)
    sharp_trust_t_range: tuple[float, float] = setting((0.4, 0.6), 0.0, 1.0, ordered=True)

    def fit_options(self) -> dict:
        """The keyword arguments of :func:`relume.reconstruction.reconstruct` (the SH fit)."""
        return self.options("sh_neighbours", "min_samples", "min_weight", "robust",
                            "irls_iterations", "max_gain", "bandwidth", "huber_k", "tukey_c",
                            "slope_ridge", "spread_limit", "irls_tolerance")

    def sharp_trust_options(self) -> dict:
        """The keyword arguments of :func:`relume.validation.sharp_shadow_trust` that this
        section sets (the reconstructions' SH fit among them)."""
        return dict(sigma=self.sharp_trust_sigma, sharpness=self.sharp_trust_sharpness,
                    margin=self.sharp_trust_margin, evidence=self.sharp_trust_evidence,
                    t_range=self.sharp_trust_t_range,
                    min_opposition=self.sharp_trust_min_opposition,
                    reconstruct_options=self.fit_options())


@dataclass(frozen=True)
class PriorsConfig(Section):
    """Regularisation with image-based priors (paper 6.2; METHOD.md "Synthesis";
    :func:`relume.priors.regularise`, :func:`relume.priors.prior_sources`).

    Attributes
    ----------
    enabled : run the regularisation (the paper's method; false gives ``superres-nopriors``).
    window_radius : radius L (px) of the windows (3: 7x7, as in the hole filling).
    iterations : regularisation iterations (count; paper: 3).
    sigma_percentile : the vote weights are ``exp(-d / (2 sigma^2))`` with sigma^2 this
        percentile (0-100) of the match distances (5, not Wexler's 75: the estimate is already
        close, and 75 softened hard shadow edges by 0.5 dB on the analytic scene).
    patch_iterations : PatchMatch passes per iteration (count; 1, the field carries over).
    search_radius : random-search radius (px); null: two window widths, ``2 (2 L + 1)``
        (the images are registered, so the right exemplar is close to the same pixel).
    locality : displacement penalty: a shift of one window radius costs this share of the
        mean squared intensity (0.05).
    samples : random-search tries per radius (count; 1).
    tile : side (px) of the tiles the search works in (64; each tile searches its own box).
    sources : neighbouring measured images used as priors (count; paper 6.2 "neighbouring
        light conditions suffice"; 6: the triangle's corners and the next nearest).
    """

    key: ClassVar[str] = "priors"

    enabled: bool = setting(True)
    window_radius: int = setting(3, 1)
    iterations: int = setting(3, 0)
    sigma_percentile: float = setting(5.0, 0.0, 100.0, low_open=True)
    patch_iterations: int = setting(1, 1)
    search_radius: int | None = setting(None, 1)
    locality: float = setting(0.05, 0.0)
    samples: int = setting(1, 1)
    tile: int = setting(64, 1)
    sources: int = setting(6, 1)

    def regularise_options(self) -> dict:
        """The keyword arguments of :func:`relume.priors.regularise` but the seed."""
        return {"radius": self.window_radius, "iterations": self.iterations,
                **self.options("sigma_percentile", "patch_iterations", "search_radius",
                               "locality", "samples", "tile")}


@dataclass(frozen=True)
class NormalsConfig(Section):
    """Normals and albedo by robust photometric stereo, and shadow labels from shading
    (issue 13; :mod:`relume.normals`).

    Attributes
    ----------
    robust : weight function of the IRLS, ``"tukey"`` (biweight: outliers get weight 0) or
        ``"cauchy"`` (never quite 0).
    tukey_c : Tukey's tuning constant (robust standard deviations; 4.685: 95 % efficiency
        under Gaussian noise).
    cauchy_c : Cauchy's tuning constant (robust standard deviations; 2.385: 95 % efficiency).
    irls_iterations : re-weightings after the first least-squares fit (count; 10; each also
        leaves out the lights with ``n.l <= 0`` for the current normal).
    irls_tolerance_deg : the IRLS stops once the normal moves by less than this (degrees; 0.01).
    scale_floor : lower bound of the robust scale as a share of the pixel's albedo (ratio;
        0.01: on noise-free data the median residual is 0, and with Tukey's 4.685 this rejects
        residuals above ~5 % of the albedo: highlights, cast shadows, penumbrae).
    initial_trim : share (0-1) of a pixel's usable lights, the brightest, left out of the first
        least-squares fit that starts the IRLS (0.1; a highlight the labels missed, several times
        the Lambertian value, would pull that start so far that the re-weighting converges to a
        wrong normal; the re-weighting then takes the trimmed lights back where they fit).
    fit_ambient : fit a light-independent term per pixel besides ``rho n.l`` (the ambient
        level of shadowed pixels; the analytic scene has 0.02 times the albedo, which biases
        a pure Lambertian fit towards the mean light direction).
    min_inliers : fewest lights a pixel must keep (count, at least the 3 or 4 unknowns); a pixel
        with fewer labelled usable lights starts from all of them, and fewer inliers than this
        give confidence 0.
    full_inliers : inlier lights at which the count factor of the confidence reaches 1 (count).
    inlier_weight : IRLS weight above which a light counts as an inlier (0-1; 0.5).
    condition_scale : smallest eigenvalue of ``sum w l l^T / sum w`` at which the conditioning
        factor of the confidence reaches 1 (at most 1/3, lights all round; 0.05).
    residual_scale : weighted RMS residual over the albedo at which the residual factor of the
        confidence is 1/2 (ratio; 0.05).
    attached_threshold : attached shadow where ``n.l`` is at or below this (cosine; 0).
    cast_ratio : cast shadow where the measured direct luminance is below this share of the
        predicted ``rho n.l`` (ratio; 0.4: most of the pixel is shadowed. The renderer calls a
        pixel lit when at least half of its samples are, a tie lit; at 0.5 the fitting error
        split those ties: on the analytic scene with 49 lights shadow IoU 0.987 and 0.12 %
        false shadow, at 0.4 0.995 and 0.001 %; 0.3-0.45 alike).
    min_direct : floor of that prediction (linear luminance; 1e-3): a pixel too dark to tell
        is shadow.
    initial_labels : the paper's labels that start the label/normal iteration:
        ``"fast"`` (highlight masks, and shadow maps grown on the photographs ``R``) or
        ``"segmentation"`` (the whole section 4, with hole filling; ~10x slower).
    max_rounds : most photometric-stereo estimates of the label/normal iteration (count;
        1: normals from the paper's labels alone).
    label_tolerance : the iteration stops once less than this share of the (light, pixel)
        labels changed in a round (ratio; 0.001).
    """

    key: ClassVar[str] = "normals"

    robust: str = setting("tukey", choices=("tukey", "cauchy"))
    tukey_c: float = setting(4.685, 0.0, low_open=True)
    cauchy_c: float = setting(2.385, 0.0, low_open=True)
    irls_iterations: int = setting(10, 0)
    irls_tolerance_deg: float = setting(0.01, 0.0)
    scale_floor: float = setting(0.01, 0.0, low_open=True)
    initial_trim: float = setting(0.1, 0.0, 1.0, high_open=True)
    fit_ambient: bool = setting(True)
    min_inliers: int = setting(4, 3)
    full_inliers: int = setting(12, 3)
    inlier_weight: float = setting(0.5, 0.0, 1.0, high_open=True)
    condition_scale: float = setting(0.05, 0.0, 1.0 / 3.0, low_open=True)
    residual_scale: float = setting(0.05, 0.0, low_open=True)
    attached_threshold: float = setting(0.0, -1.0, 1.0)
    cast_ratio: float = setting(0.4, 0.0, 1.0, low_open=True, high_open=True)
    min_direct: float = setting(1e-3, 0.0)
    initial_labels: str = setting("fast", choices=("fast", "segmentation"))
    max_rounds: int = setting(5, 1)
    label_tolerance: float = setting(1e-3, 0.0, 1.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.full_inliers < self.min_inliers:
            raise ConfigError(f"normals.full_inliers = {self.full_inliers} is not allowed: must "
                              f"be >= normals.min_inliers ({self.min_inliers})")


@dataclass(frozen=True)
class OutputConfig(Section):
    """What ``relume upsample`` writes (:func:`relume.pipeline.upsample`).

    Attributes
    ----------
    format : ``"exr"`` (linear float EXR images: no loss), ``"png16"`` (sRGB 16-bit PNG),
        ``"zarr"`` (one linear float store) or ``"auto"`` (the default): ``zarr`` for a
        capture larger than one spatial tile (:meth:`TilingConfig.tiles_image`: above 512
        pixels a side by default, where a dense field is thousands of large images and the
        tiles write a zarr store anyway; issue 14), ``exr`` otherwise
        (:meth:`Config.for_image`).
    dtype : the floats of ``exr`` and ``zarr``: ``"float32"`` (default) or ``"float16"`` (half
        the size; a relative error up to 2^-11 = 4.9e-4 where values are at least 2^-14, an
        absolute one of 3e-8 below; values above 65504 cannot be held and are refused). Issue
        14, item 2.
    """

    key: ClassVar[str] = "output"

    format: str = setting("auto", choices=("auto", "exr", "png16", "zarr"))
    dtype: str = setting("float32", choices=("float32", "float16"))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dtype == "float16" and self.format == "png16":
            raise ConfigError("output.dtype = 'float16' applies to the exr and zarr formats; "
                              "png16 holds 16-bit integers (choose output.format exr or zarr)")


@dataclass(frozen=True)
class TilingConfig(Section):
    """The spatial tiles ``relume upsample`` processes a large capture in (issue 14; our
    addition: the paper works on whole images). Part of a result's hash: a tile sees only its
    own pixels and a halo around them, so the tile grid can change a result (measured by
    ``benchmarks/scale.py``, row ``tiled-vs-untiled-1mp``); how many tiles run at once
    (``execution.memory_limit``, ``--memory-limit``) never does.

    Attributes
    ----------
    tile_size : side of a tile in pixels, a multiple of 64; 0 processes the whole image at
        once (the paper). Default 512: a tile of a 60-light capture then needs about 1.5 GiB
        (measured at ``--levels 1 --no-priors``, ``benchmarks/scale.py``), and a capture of
        up to 512 x 512 pixels (every SynthRTI case, the gilded icon) is one tile, computed
        exactly as untiled.
    halo : pixels read around a tile on every side, a multiple of 64 (default 64). It
        must cover the reach of every stage at the tile's border: hole filling's source margin
        (4 windows of 7 px) around a highlight, the priors' window plus search radius (17 px),
        the level sets' narrow band and the optical flow's displacement between neighbouring
        lights. The parts of a stage that look further (the highlight masks with their
        largest-component rule, the exemplar choice of hole filling and its locality scale)
        are computed once over the whole image and handed to every tile.
    whole_image_fill : hole-fill the highlights over the whole image before the tiles
        (``relume.segmentation.whole_image_fills``), so that every tile's ``D``
        is the untiled run's bit for bit and a hole is filled once, not by every tile it
        overlaps. An image one of whose hole groups would need more memory to fill than a
        tile's task (``relume.tiling.tile_memory_bytes``) is still filled by the tiles, so
        that no task holds more. true (the default since issue 14, session 17): a tile's
        halo overlaps its neighbours' (1.54 crop pixels per image pixel at 24 MP), so tiles
        filling their own crops fill 1.5x the hole pixels of the image and the segmentation
        per megapixel grew with the tile count (1.61x from 1 to 24 MP on the analytic
        capture). false: every tile fills its crop's holes with the pixels it holds, which
        clips a large lobe's sources at the crop's edge (cheaper for it, unlike the untiled
        run). Measured the same day (``benchmarks/scale.py``): the 1 MP analytic capture
        264 s false, 244 s true; the gilded icon tiled to 6 MP 482 s false, 409 s true
        (docs/decisions.md, "spatial tiles").
    shadow_halo : pixels around a tile's crop, a multiple of 64, over which the shadow maps
        are level-set blended (section 5.2 and the sharp-shadow validation): the tile's own
        maps inside, the ring labelled from the capture's images and the whole image's
        highlight masks (``relume.segmentation.unfilled_shadow_maps``). A blend moves a
        boundary half way to where the other light puts it, at most one pixel per time step,
        so a pixel's label depends on boundaries up to ``level_sets.max_iterations`` (150) px
        away; on sparse domes shadows move further than ``halo`` between two lights
        (``relume.tiling.shadow_window``). On the 1 MP analytic capture in 256-px tiles the
        16-px band along the tile borders is 43.8 dB PSNR from the untiled run at its worst
        image with 0 (the crop alone; 320 s), 57.0 dB with 64 (390 s) and with 128 (445 s;
        docs/decisions.md, "spatial tiles"). Default 64.
    validation_ring : whether the sharp-shadow validation
        (``relume.validation.sharp_shadow_trust``) blends its shadow maps over the same window
        as the dense maps (true, the default) or over the tile's crop alone (false: it then
        costs what it cost before the ring, and a tile's trust can differ from the untiled
        run's where shadows cross its crop's edge). Ignored when ``shadow_halo`` is 0.
    """

    key: ClassVar[str] = "tiling"

    tile_size: int = setting(512, 0)
    halo: int = setting(64, 0)
    whole_image_fill: bool = setting(True)
    shadow_halo: int = setting(64, 0)
    validation_ring: bool = setting(True)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("tile_size", "halo", "shadow_halo"):
            value = getattr(self, name)
            if value % TILE_ALIGNMENT:
                raise ConfigError(f"tiling.{name} = {value} must be a multiple of "
                                  f"{TILE_ALIGNMENT} (e.g. {TILE_ALIGNMENT * max(1, round(value / TILE_ALIGNMENT))}): "
                                  "tiles start on the grid the coarse levels of the patch "
                                  "searches draw their random numbers on")

    def tiles_image(self, height: int, width: int) -> bool:
        """Whether an image of this size is split into more than one tile."""
        return self.tile_size > 0 and max(height, width) > self.tile_size


#: Tiles and halos are multiples of this (the hole filling's pyramid keys its random draws
#: by position on each level's grid, and the priors search 64-pixel boxes).
TILE_ALIGNMENT = 64


@dataclass(frozen=True)
class ExecutionConfig(Section):
    """How the work is spread over cores (our addition; :mod:`relume.executor`). None of it
    changes a result byte, so it is left out of the resume hash and of ``field.json``.

    Attributes
    ----------
    backend : ``"serial"``, ``"thread"``, ``"process"`` or ``"dask"``: the executor that maps
        the per-image and per-edge tasks.
    workers : workers of that executor (count); 0 means all cores (on a dask cluster its
        worker threads count instead).
    start_method : how worker processes start: ``"auto"``, ``"spawn"``, ``"fork"`` or
        ``"forkserver"``.
    scheduler : where the ``"dask"`` backend runs: null (dask's local scheduler, processes),
        ``"processes"`` or ``"threads"`` (dask's local schedulers by name), or the address of a
        ``dask.distributed`` scheduler (``"tcp://host:8786"``; needs ``pip install
        'relume[cluster]'``). Every worker computes the same bytes, so it changes no result.
    cache_images : synthesised images a :class:`relume.model.SuperresModel` keeps for the next
        frames (count; least recently used dropped first; 0 keeps none). A runtime setting
        like the others here: every image depends only on its own direction, so the cache
        changes the speed and the memory (about ``H W C 4`` bytes an image: 256 images of
        453x211 RGB are 290 MB), never a result byte.
    memory_limit : memory (MiB) the tiles of ``relume upsample`` may use together; it bounds
        how many tiles run at once (at least one; 0: as many as there are workers). Never
        changes a result byte (issue 14, ``--memory-limit``).
    cache_tiles : tiles' fitted states a model fitted tile by tile
        (:class:`relume.tiled_model.TiledSuperresModel`) keeps in this process between frames
        (count, at least 1; each about :func:`relume.tiling.tile_memory_bytes`' stacks). A
        model of more tiles renders them on the executor, each worker reading one tile at a
        time, so one frame's memory stays that of a few tiles whatever the image size.
    sweep_memory : memory (MiB) of the float32 frames ``relume sweep`` renders in one call
        (at least one frame; :func:`relume.sweep.frames_at_once`): a tiled model reads each
        tile once per call, and the frames of a call share their dense images. Never changes
        a frame.
    """

    key: ClassVar[str] = "execution"

    backend: str = setting("process", choices=("serial", "thread", "process", "dask"))
    workers: int = setting(0, 0)
    start_method: str = setting("auto", choices=("auto", "spawn", "fork", "forkserver"))
    scheduler: str | None = setting(None)
    cache_images: int = setting(256, 0)
    memory_limit: int = setting(0, 0)
    cache_tiles: int = setting(2, 1)
    sweep_memory: int = setting(512, 1)


# ---------------------------------------------------------------------------------------------
# The whole configuration
# ---------------------------------------------------------------------------------------------

#: Old flat keys (before the sections) and where they live now, for the error message.
_RENAMED = {
    "shadow_cosine_prior": "shadows.cosine_prior",
    "shadow_level_quantile": "shadows.level_quantile",
    "shadow_level_factor": "shadows.level_factor",
    "highlight_flow_check": "flow.trust_check",
    "shadow_sharpness_check": "synthesis.sharp_shadow_check",
    "prior_window_radius": "priors.window_radius",
    "prior_iterations": "priors.iterations",
    "priors": "priors.enabled",
    "format": "output.format",
    "workers": "execution.workers",
}


@dataclass(frozen=True)
class ReflectanceConfig(Section):
    """The spatially varying reflectance model fitted to the capture (issue 13; our addition
    beyond the paper; :func:`relume.reflectance.fit_reflectance`).

    Attributes
    ----------
    materials : basis lobes, found by k-means over the first pass's bank weights (count; 3).
    initial_exponents : Blinn-Phong exponents of the first pass's bank of lobes
        (``cos(theta_h)^e``; 4, 16, 64, 256 span broad gloss to a sharp highlight).
    fields_of_view_deg : candidate full fields of view of the camera (degrees; 0: orthographic);
        the fit keeps the one with the least error (a single value: no search).
    view_subsample : pixel stride of the field-of-view search (4: 1/16 of the pixels).
    view_holdout_every : the search holds out every k-th light and scores each candidate by
        its prediction of them (4: a quarter of the lights).
    lobe_nodes : nodes of each tabulated lobe over ``sqrt(theta_h / 90 deg)`` (count; 32).
    rounds : alternations of lobe tables and per-pixel fits after the first pass (count; 2).
    normal_search_start_deg : first step of the per-pixel normal search (degrees; 4).
    normal_search_steps : halvings of the step (count; 3: down to 1 degree; 0: keep the
        photometric-stereo normals).
    normal_search_moves : accepted moves per step size at most (count; 100: the normal may
        need to travel far from photometric stereo on glossy material, 4 loses 4.7 dB there).
    normal_max_deviation_deg : the searched normal stays this close to the photometric-stereo
        normal (degrees; 20: on Single/Object1/material6, a broad glossy lobe, 99 % of the
        pixels move less than 17.3 degrees, while on Multi/Object2/material7 the tail reached
        100 degrees, normals bent to fit a single bright sample).
    cast_ratio : a sample whose luminance is below this share of the model's prediction is
        taken as cast shadow and left out of the second pass (ratio; 0.5; 0: keep every sample).
    lobe_smoothness : weight of the second-difference smoothness of the lobe tables, relative
        to the mean diagonal of their normal equations (1e-3).
    monotone_lobes : make each lobe non-increasing in ``theta_h`` (true: no bumps from noise
        in bins few samples fall into).
    max_gain : the model predicts at most this times a pixel's brightest measurement (ratio;
        2, like ``synthesis.max_gain``: a lobe whose peak none of the pixel's lights sampled
        can otherwise take any amplitude and light up a false highlight).
    """

    key: ClassVar[str] = "reflectance"

    materials: int = setting(3, 1, 8)
    initial_exponents: tuple[float, float, float, float] = setting((4.0, 16.0, 64.0, 256.0),
                                                                   0.0, low_open=True,
                                                                   ordered=True)
    fields_of_view_deg: tuple[float, float, float, float] = setting((0.0, 20.0, 35.0, 50.0),
                                                                    0.0, 120.0, ordered=True)
    view_subsample: int = setting(4, 1)
    view_holdout_every: int = setting(4, 2)
    lobe_nodes: int = setting(32, 4, 256)
    rounds: int = setting(2, 0, 10)
    normal_search_start_deg: float = setting(4.0, 0.0, 45.0, low_open=True)
    normal_search_steps: int = setting(3, 0, 10)
    normal_search_moves: int = setting(100, 1, 1000)
    normal_max_deviation_deg: float = setting(20.0, 0.0, 180.0, low_open=True)
    cast_ratio: float = setting(0.5, 0.0, 1.0, high_open=True)
    lobe_smoothness: float = setting(1e-3, 0.0)
    monotone_lobes: bool = setting(True)
    max_gain: float = setting(2.0, 0.0, low_open=True)


@dataclass(frozen=True)
class MixingConfig(Section):
    """Per-pixel mixing of predictors by leave-one-out validation on the capture's own lights
    (issue 13; our addition; :mod:`relume.mixing`, the ``mixed`` relighting method).

    Attributes
    ----------
    superres : mix the superres field's synthesised images with the other predictors (the
        paper's image takes the ``linear`` slot, validated as linear blending). False by
        default: on the seven public SynthRTI cases (49 lights) it lifts superres from 31.22
        to 34.07 dB and on the gilded icon from 33.46 to 34.19, but on the 230-light analytic
        scene it costs 2.9 dB (32.22 -> 29.33; path 33.46 -> 30.52), where the paper's method
        is 5 dB better than linear blending and the validation cannot see it
        (benchmarks/results/scenes_issue13.txt). For domes of 40-80 lights use the method
        ``mixed`` or set this true.
    query_direction : a superres render evaluates the guided predictor at the query direction
        itself instead of blending it from the dense corners (false: a render is the blend of
        its dense corners and equals the written dense field; true: equal at the dense
        directions only; point lights only, area and environment lights use the dense field).
    guided, linear, rbf : which predictors take part (model-guided interpolation,
        :mod:`relume.guided`; linear blending; RBF interpolation); at least one.
    sigma_px : Gaussian smoothing of the summed validation errors (px; 2: a neighbourhood's
        lights decide, not one noisy pixel).
    sharpness : exponent ``p`` of the weights ``E^-p`` (1: over the seven public SynthRTI
        cases, p = 1 / 2 gave a mean of 33.93 / 33.80 dB; a softer mixture averages the
        predictors' errors, a sharper one picks; benchmarks/results/synthrti_mixing_sweep.txt).
    floor : share of the mean error added to every error, so that predictors with equal,
        near-zero errors share evenly (0.01).
    """

    key: ClassVar[str] = "mixing"

    superres: bool = setting(False)
    query_direction: bool = setting(False)
    guided: bool = setting(True)
    linear: bool = setting(True)
    rbf: bool = setting(True)
    sigma_px: float = setting(2.0, 0.0)
    sharpness: float = setting(1.0, 0.0, low_open=True)
    floor: float = setting(0.01, 0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.guided or self.linear or self.rbf):
            raise ConfigError("mixing.guided, mixing.linear and mixing.rbf are all false: "
                              "switch at least one predictor on")


@dataclass(frozen=True)
class ExportConfig(Section):
    """What ``relume export`` writes (issue 15; :mod:`relume.export`). Like ``execution`` it
    changes no fitted byte, so it is left out of :meth:`Config.method_dict`; every export
    records it in its own ``export.json``.

    Attributes
    ----------
    resolution : nodes per side of the octahedral grid of light directions the ``openlime``
        export samples (count; 16: nodes about 12 degrees apart. Relight's default 8 puts
        them ~25 degrees apart, as far as a 49-light dome's lights, which gives back linear
        blending's ghosting; see the issue-15 note for 8, 16 and 24).
    planes : PCA coefficient planes of the ``openlime`` export (count, a multiple of 3: three
        per JPEG; 18 as Relight; at most 45: OpenLIME's shader and relume's viewer bind one
        texture unit per JPEG plus one more, and WebGL2 guarantees only 16).
    quality : JPEG quality of the planes (1-100; 95).
    deepzoom : also write deepzoom tiles of every plane (``plane_N.dzi`` and
        ``plane_N_files/LEVEL/X_Y.jpg``, Relight's layout: level 0 is the first that fits one
        tile) for web delivery of large images.
    tile_size : side of a deepzoom tile (px; 256).
    node_fit : how the grid's nodes get their values: ``"least_squares"`` (our addition: the
        values whose bilinear interpolation best matches the model over ``oversampling`` times
        as many directions; 2-3 dB closer to the model between the nodes) or ``"sample"``
        (Relight's: the model at each node's own direction; exact at the nodes).
    oversampling : fitting directions per node of the least-squares node fit (count; 4: 9
        gains 0.1-0.2 dB more).
    node_ridge : pull of each fitted node towards its own sample, relative to the mean
        diagonal of the normal equations (0.01; 0.001-0.1 are within 0.3 dB).
    pca_pixels : pixels the PCA's covariance is computed from at most (count; a regular
        subsample of larger images; the coefficients of every pixel are then fitted).
    fit_resolution : the octahedral grid the ``ptm`` and ``rti`` fits sample the model on
        (count; 16).
    """

    key: ClassVar[str] = "export"

    resolution: int = setting(16, 2, 64)
    planes: int = setting(18, 3, 45)
    quality: int = setting(95, 1, 100)
    deepzoom: bool = setting(False)
    tile_size: int = setting(256, 16, 4096)
    node_fit: str = setting("least_squares", choices=("least_squares", "sample"))
    oversampling: int = setting(4, 1, 64)
    node_ridge: float = setting(0.01, 0.0, low_open=True)
    pca_pixels: int = setting(262144, 1024)
    fit_resolution: int = setting(16, 2, 64)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.planes % 3:
            raise ConfigError(f"export.planes = {self.planes} is not allowed: must be a "
                              "multiple of 3 (three coefficient planes per JPEG, e.g. 18)")


@dataclass(frozen=True)
class Config(Section):
    """Every parameter of the superresolution method (paper sections 4-6; METHOD.md).

    Attributes
    ----------
    levels : subdivision rounds of the light mesh (count; paper: 2, ~230 -> ~3500 directions;
        0 synthesises nothing new; at most 4, ~60 000 directions).
    seed : seed of every random choice (the patch searches of hole filling and priors), for
        byte-identical reruns; 0-2^32-1.
    segmentation, hole_filling, shadows, flow, level_sets, synthesis, priors, normals,
    reflectance, mixing, output, tiling, execution, export : the sections (see their classes).
    """

    levels: int = setting(2, 0, 4)
    seed: int = setting(0, 0, 2 ** 32 - 1)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    hole_filling: HoleFillingConfig = field(default_factory=HoleFillingConfig)
    shadows: ShadowsConfig = field(default_factory=ShadowsConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    level_sets: LevelSetConfig = field(default_factory=LevelSetConfig)
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    normals: NormalsConfig = field(default_factory=NormalsConfig)
    reflectance: ReflectanceConfig = field(default_factory=ReflectanceConfig)
    mixing: MixingConfig = field(default_factory=MixingConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    tiling: TilingConfig = field(default_factory=TilingConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    export: ExportConfig = field(default_factory=ExportConfig)

    def to_dict(self) -> dict:
        """The configuration as plain nested dictionaries (pairs as tuples)."""
        return asdict(self)

    def method_dict(self) -> dict:
        """Everything that can change a result byte: :meth:`to_dict` without ``execution`` and
        ``export`` (what the resume hash covers and ``field.json`` records)."""
        values = self.to_dict()
        del values["execution"], values["export"]
        return values

    def to_json(self) -> str:
        """The configuration as sorted, indented JSON (:meth:`from_dict` reads it back)."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "Config":
        """Build a configuration from nested dictionaries; missing keys keep their defaults,
        unknown keys (at any level) are a ConfigError listing the valid ones."""
        return _build(cls, values)

    @classmethod
    def from_file(cls, path: str | Path) -> "Config":
        """Read a configuration JSON file; every error message starts with the file name (and
        the line, for a syntax error)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as error:
            reason = getattr(error, "strerror", None) or str(error)
            raise ConfigError(f"{path}: cannot read the configuration file ({reason})") from None
        try:
            values = json.loads(text, object_pairs_hook=_without_duplicates)
        except json.JSONDecodeError as error:
            raise ConfigError(f"{path}, line {error.lineno}, column {error.colno}: not valid "
                              f"JSON ({error.msg})") from None
        except ConfigError as error:
            raise ConfigError(f"{path}: {error}") from None
        try:
            return cls.from_dict(values)
        except ConfigError as error:
            raise ConfigError(f"{path}: {error}") from None

    def for_image(self, height: int, width: int) -> "Config":
        """This configuration with ``output.format`` ``"auto"`` made concrete for a capture
        of ``height`` x ``width`` pixels: ``zarr`` when it is larger than one tile, else
        ``exr`` (:class:`OutputConfig`)."""
        if self.output.format != "auto":
            return self
        chosen = "zarr" if self.tiling.tiles_image(height, width) else "exr"
        return self.with_overrides({"output.format": chosen})

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Config":
        """A copy with some settings replaced, by dotted key, checked like a file:
        ``config.with_overrides({"levels": 1, "priors.enabled": False})``."""
        values = self.to_dict()
        for key, value in overrides.items():
            *sections, name = key.split(".")
            target = values
            for part in sections:
                target = target.get(part) if isinstance(target, dict) else None
            if not isinstance(target, dict) or name not in target \
                    or isinstance(target[name], dict):
                section = (sections or [name])[0] + "."
                valid = [k for k in _leaf_keys(type(self)) if k.startswith(section)]
                raise ConfigError(f"unknown configuration key {key!r}; valid keys: "
                                  f"{', '.join(valid or _leaf_keys(type(self)))}")
            target[name] = value
        return type(self).from_dict(values)


@functools.cache
def _type_hints(cls) -> dict[str, typing.Any]:
    """``typing.get_type_hints`` of a configuration class, once per class: resolving the
    annotations took 7 of the 8 ms of building a configuration, which a tiled model's frame
    pays for every tile it reads."""
    return typing.get_type_hints(cls)


def _section_types(cls) -> dict[str, type]:
    hints = _type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)
            if isinstance(hints[f.name], type) and issubclass(hints[f.name], Section)}


def _leaf_keys(cls, prefix: str = "") -> list[str]:
    sections = _section_types(cls)
    keys = []
    for f in fields(cls):
        if f.name in sections:
            keys += _leaf_keys(sections[f.name], f"{prefix}{f.name}.")
        else:
            keys.append(prefix + f.name)
    return keys


def _build(cls, values, prefix: str = ""):
    """``cls(**values)`` with the sections built from their dictionaries, recursively."""
    where = prefix.rstrip(".") or "the configuration"
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where} must be a JSON object {{...}}, got {values!r}")
    names = [f.name for f in fields(cls)]
    unknown = [key for key in values if key not in names]
    if unknown:
        hints = [f"{key} is now {_moved(key)}" for key in unknown if prefix == "" and _moved(key)]
        raise ConfigError(f"unknown configuration key(s) {', '.join(prefix + k for k in unknown)}"
                          + (f" ({'; '.join(hints)})" if hints else "")
                          + f"; valid keys in {where}: {', '.join(names)}")
    sections = _section_types(cls)
    kwargs = {key: _build(sections[key], value, f"{prefix}{key}.") if key in sections else value
              for key, value in values.items()}
    return cls(**kwargs)


def _moved(key: str) -> str | None:
    """Where an old flat key lives now, if anywhere."""
    if key in _RENAMED:
        return _RENAMED[key]
    for name, section in _section_types(Config).items():
        if key in {f.name for f in fields(section)}:
            return f"{name}.{key}"
    return None


def _without_duplicates(pairs):
    keys = [key for key, _ in pairs]
    repeated = sorted({key for key in keys if keys.count(key) > 1})
    if repeated:
        raise ConfigError(f"key(s) {', '.join(repeated)} given twice in one object")
    return dict(pairs)


#: The default configuration; the functions of the method take their defaults from it.
DEFAULTS = Config()
