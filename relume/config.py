"""The configuration: every parameter of the method in one dataclass that serialises to JSON.

Defaults are the paper's values, or METHOD.md's pick where the paper gives a range. A copy is
written next to every output so that a result can always be traced to the settings that made it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path


@dataclass
class Config:
    """Parameters of the superresolution pipeline (paper sections 4-6; METHOD.md).

    Attributes
    ----------
    reference_quantile : rank quantile of the reference image ``P`` (paper: P_230 of 256).
    f_highlight : highlight threshold factor over ``P`` (paper: 2 or 4; METHOD.md picks 3).
    highlight_dilation : box size of the highlight-mask dilation (paper: 3x3 or 5x5).
    max_highlight_area : largest connected highlight as a share of the image; broader lobes
        stay in ``D`` (our addition, see :func:`relume.segmentation.highlight_masks`).
    f_lit : region-growing factor for lights ~10 deg apart (paper: 0.66-0.9; METHOD.md: 0.75).
    f_lit_spacing_deg : the light spacing ``f_lit`` was tuned for; the test uses
        ``f_lit ** (angle / f_lit_spacing_deg)``.
    shadow_cosine_prior : scale the region-growing test by the matte falloff towards the horizon
        (our addition to METHOD.md; see :func:`relume.segmentation.light_graph`).
    shadow_level_quantile, shadow_level_factor : lit seeds where a light reaches
        ``shadow_level_factor`` of the pixel's typical lit level (its ``shadow_level_quantile``
        rank quantile; our addition, see :func:`relume.segmentation.level_seeds`; factor 0
        turns it off).
    shadow_blur_neighbours : directions averaged into the blurred shadow maps (paper: 10).
    shadow_sharpness_check : measure on the capture where its shadow maps are precise enough
        to mix the hypotheses with the target's own shadow map instead of the blurred one
        (our addition, see :func:`relume.synthesis.sharp_shadow_trust`); False: the blur
        everywhere (paper).
    highlight_flow_check : measure on the capture where the optical flow interpolates the
        highlights better than a cross-fade and mix the two accordingly (our addition, see
        :func:`relume.upsampling.highlight_flow_trust`); False: the flow everywhere (paper).
    levels : subdivision rounds of the light mesh (paper: 2, 230 -> ~3500).
    prior_window_radius : radius L of the image-prior windows (7x7 windows: 3).
    prior_iterations : regularisation iterations (paper: 3).
    seed : seed of every random choice (patch search), for byte-identical reruns.
    """

    reference_quantile: float = 0.9
    f_highlight: float = 3.0
    highlight_dilation: int = 5
    max_highlight_area: float = 0.05
    f_lit: float = 0.75
    f_lit_spacing_deg: float = 10.0
    shadow_cosine_prior: bool = True
    shadow_level_quantile: float = 0.75
    shadow_level_factor: float = 0.75
    shadow_blur_neighbours: int = 10
    shadow_sharpness_check: bool = True
    highlight_flow_check: bool = True
    levels: int = 2
    prior_window_radius: int = 3
    prior_iterations: int = 3
    seed: int = 0

    def to_dict(self) -> dict:
        """The configuration as a plain dictionary."""
        return asdict(self)

    def to_json(self) -> str:
        """The configuration as sorted, indented JSON."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> "Config":
        """Build a configuration; unknown keys are an error that lists the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown configuration key(s) {', '.join(unknown)}; known: "
                             f"{', '.join(sorted(known))}")
        return cls(**values)

    @classmethod
    def from_file(cls, path: str | Path) -> "Config":
        """Read a configuration JSON file."""
        return cls.from_dict(json.loads(Path(path).read_text()))
