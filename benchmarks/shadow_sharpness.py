"""Choosing the sharp-shadow trust (:func:`relume.validation.sharp_shadow_trust`).

For each set, ``superres-nopriors`` with the same segmentation and upsampled maps and only
``Sbar_k`` changed: the paper's blur everywhere, the target's own shadow map everywhere, and the
trust map with each margin ``b``. Prints PSNR, shadow-edge PSNR and (on the path) the temporal
error, beside linear blending.

    python benchmarks/shadow_sharpness.py [--sets path,Multi/Object2/material3,...]
                                          [--margins 1,1.5,2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SYNTHRTI = ROOT.parent / "shared" / "data" / "synthrti"


def load_set(name: str):
    """(train, test, is_path) for ``scene``, ``path`` or a SynthRTI case name."""
    import relume

    if name in ("scene", "path"):
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from scenes import scene_sets

        (train, test), (_, path) = scene_sets(256, 192, 230, 60, 40)
        return train, (path if name == "path" else test), name == "path"
    return relume.load(SYNTHRTI / name / "Dome"), relume.load(SYNTHRTI / name / "Test"), False


def main(argv: list[str] | None = None) -> int:
    from relume.config import Config
    from relume.evaluate import PREDICTORS, highlight_regions, score_method, shadow_edge_regions
    from relume.metrics import linear_peak
    from relume.executor import executor_from_config
    import dataclasses

    from relume.model import SuperresModel
    from relume.validation import sharp_shadow_trust

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="path,Multi/Object2/material3,Multi/Object2/material7")
    parser.add_argument("--margins", default="1,1.5,2")
    args = parser.parse_args(argv)
    # The model is fitted once per set without the check; each row then renders with the
    # trust map set on its maps.
    config = Config().with_overrides({"synthesis.sharp_shadow_check": False,
                                      "priors.enabled": False})
    print(f"{'set':<26}{'Sbar_k':<18}{'trust':>7}{'PSNR':>8}{'PSNR-se':>9}{'temporal':>10}{'s':>6}")
    for name in [s for s in args.sets.split(",") if s]:
        train, test, is_path = load_set(name)
        peak = linear_peak(test.images)
        highlights = highlight_regions(test.images, train)
        edges = shadow_edge_regions(train, test.directions)

        def row(label, images, trust, seconds=0.0):
            r = score_method(images, test, peak, highlights, edges, is_path)
            temporal = f"{r['temporal_error']:.5f}" if is_path else "-"
            print(f"{name:<26}{label:<18}{trust:>7}{r['psnr']:>8.2f}{r['psnr_shadow_edges']:>9.2f}"
                  f"{temporal:>10}{seconds:>6.0f}", flush=True)

        row("linear", PREDICTORS["linear"](train, test.directions), "-")
        executor = executor_from_config(workers=2)
        model = SuperresModel(config, executor).fit(train)
        maps, sbar = model.maps, model.sbar_measured
        variants = [("blur (paper)", None), ("sharp", np.ones(maps.image_shape[:2], np.float32))]
        for margin in [float(b) for b in args.margins.split(",") if b]:
            start = time.perf_counter()
            trust = sharp_shadow_trust(train.directions, maps.lit_all(range(train.n)),
                                       model.diffuse, sbar,
                                       full_sphere=train.full_sphere, margin=margin,
                                       executor=executor)
            variants.append((f"trust b={margin:g}", trust, time.perf_counter() - start))
        for label, trust, *seconds in variants:
            variant = SuperresModel(config, executor).set_fitted(
                train, model.diffuse, dataclasses.replace(maps, shadow_trust=trust))
            images = variant.render(test.directions)
            row(label, images, "-" if trust is None else f"{trust.mean():.2f}", *seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
