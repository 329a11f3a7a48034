"""What a ``relume upsample`` run did, for the log (never for the files, which must be
byte-identical across reruns)."""

from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field

import numpy as np

__all__ = ["RunSummary", "mean_or_none"]


@dataclass
class RunSummary:
    """What a run did: counts and seconds per stage (for the log, never for the files)."""

    measured: int = 0
    synthesised: int = 0
    seconds: dict = dataclass_field(default_factory=dict)
    resumed: list = dataclass_field(default_factory=list)
    reports: int = 0
    flow_trust: float | None = None
    shadow_trust: float | None = None
    extrapolated_share: float = 0.0
    regularised_share: float = 0.0

    def lines(self) -> list[str]:
        out = [f"{self.measured} measured + {self.synthesised} synthesised directions"]
        for stage, seconds in self.seconds.items():
            note = " (resumed)" if stage in self.resumed else ""
            out.append(f"  {stage:<13}{seconds:8.1f} s{note}")
        if self.flow_trust is not None:
            out.append(f"  highlight flow trusted on {100 * self.flow_trust:.1f}% of the image "
                       f"(mean weight; the rest is cross-faded)")
        if self.shadow_trust is not None:
            out.append(f"  sharp shadow maps trusted on {100 * self.shadow_trust:.1f}% of the image "
                       f"(mean weight; the rest uses the paper's blurred maps)")
        out.append(f"  pixels extrapolated {100 * self.extrapolated_share:.2f}%, regularised by "
                   f"priors {100 * self.regularised_share:.2f}%")
        if self.reports:
            out.append(f"  {self.reports} edges lost a shadow in the level-set blend (paper 7.1); "
                       f"listed in field.json")
        return out


def mean_or_none(image: np.ndarray | None, digits: int | None = None) -> float | None:
    """Mean of an optional trust map (None stays None), rounded for files that must be
    byte-identical across reruns."""
    if image is None:
        return None
    mean = float(np.mean(image))
    return mean if digits is None else round(mean, digits)
