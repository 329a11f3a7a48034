"""Speed of ``relume upsample`` (paper Table 1) on the paper's image size, stage by stage.

Renders the 453x211, 230-light analytic capture and runs the whole pipeline
(:func:`relume.pipeline.upsample`, ``--levels 2``, ~3500 images) without and with image-based
priors, printing the per-stage table beside the paper's figures and our targets:

    reconstruction of one image without priors   paper 50 s       target <= 0.1 s
    reconstruction of one image with priors      paper < 15 min   target <= 0.5 s
    whole run without priors                                      target <= 5 min
    whole run with priors                                         target <= 15 min

    python benchmarks/upsample_speed.py [--variants nopriors,priors] [--workers 2] [--levels 2]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from relume.config import DEFAULTS
    from relume.pipeline import upsample
    from relume.synthetic import default_scene, dome_directions, render_field

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default="nopriors,priors")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--levels", type=int, default=2)
    parser.add_argument("--lights", type=int, default=230)
    parser.add_argument("--size", default="453x211")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    field = render_field(default_scene(width=width, height=height), dome_directions(args.lights))
    rows = []
    for variant in [v for v in args.variants.split(",") if v]:
        priors = variant == "priors"
        folder = Path(tempfile.mkdtemp(prefix="relume-speed-"))
        try:
            start = time.perf_counter()
            config = DEFAULTS.with_overrides({"levels": args.levels, "priors.enabled": priors})
            summary = upsample(field, folder / "dense", config, workers=args.workers)
            total = time.perf_counter() - start
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        rows.append((variant, summary, total))
    print(f"capture: {field.n} lights, {width}x{height}, {args.levels} levels, {args.workers} workers")
    print(f"{'variant':<10}{'images':>8}{'segment':>10}{'maps':>9}{'synthesis':>11}{'per image':>11}"
          f"{'total':>9}{'extrap':>8}{'priors':>8}")
    for variant, s, total in rows:
        per_image = s.seconds["synthesis"] / max(s.synthesised, 1)
        print(f"{variant:<10}{s.synthesised:>8}{s.seconds['segmentation']:>9.1f}s{s.seconds['maps']:>8.1f}s"
              f"{s.seconds['synthesis']:>10.1f}s{per_image:>10.3f}s{total:>8.0f}s"
              f"{100 * s.extrapolated_share:>7.2f}%{100 * s.regularised_share:>7.2f}%")
    print("targets: per image <= 0.1 s (no priors) / <= 0.5 s (priors); whole run <= 300 s / <= 900 s")
    print("paper (Table 1): 50 s per image without priors, < 15 min with priors")
    print(f"peak resident memory of this process: "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; of the largest worker: "
          f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
