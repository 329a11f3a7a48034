"""Area-light rendering of the real gilded icon: linear blending of the 72 measured lights
beside the same light on the upsampled field (paper Figure 1).

Runs ``relume upsample`` on ``../shared/data/real/gilded-icon`` (kept in ``OUT/dense`` for
reuse), then renders a disc area light with the ``linear`` model on both fields and writes
``OUT/gilded_area_light.png``: the two renderings, a zoom on the gold halo, and the absolute
difference.

    python benchmarks/gilded_area_light.py [-o out] [--levels 2] [--radius 8] [--light X,Y,Z]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GILDED = ROOT.parent / "shared" / "data" / "real" / "gilded-icon"


def main(argv: list[str] | None = None) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import relume
    from relume.color import to_srgb8
    from relume.config import DEFAULTS
    from relume.pipeline import upsample
    from relume.relight import fit, render_disc

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", default=str(ROOT / "out"))
    parser.add_argument("--levels", type=int, default=2)
    parser.add_argument("--radius", type=float, default=8.0)
    parser.add_argument("--light", default="0.36,0.01,0.93",
                        help="disc centre (default: where the gold halo mirrors the light)")
    parser.add_argument("--percentile", type=float, default=99.9,
                        help="the percentile of the linear rendering mapped to 0.9 (one exposure)")
    parser.add_argument("--no-priors", action="store_true")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    centre = np.array([float(v) for v in args.light.split(",")])
    centre /= np.linalg.norm(centre)

    sparse = relume.load(GILDED)
    dense_path = out / "gilded-dense"
    if not dense_path.exists():
        start = time.perf_counter()
        config = DEFAULTS.with_overrides({"levels": args.levels,
                                          "priors.enabled": not args.no_priors})
        upsample(sparse, dense_path, config, workers=args.workers, echo=print)
        print(f"upsample: {time.perf_counter() - start:.0f} s")
    dense = relume.load(dense_path)
    images = {}
    for label, field in ((f"linear, {sparse.n} measured lights", sparse),
                         (f"superres, {dense.n} lights", dense)):
        start = time.perf_counter()
        images[label] = render_disc(fit(field, "linear"), centre, args.radius)
        print(f"{label}: area light rendered in {time.perf_counter() - start:.1f} s")
    (a_label, a), (b_label, b) = images.items()
    scale = 0.9 / max(np.percentile(a, args.percentile), 1e-6)  # one exposure for both
    diff = np.abs(to_srgb8(a * scale).astype(float) - to_srgb8(b * scale).astype(float)).mean(axis=-1)
    fig, axes = plt.subplots(2, 3, figsize=(13, 9))
    h, w = a.shape[:2]
    zoom = (slice(h // 8, h // 2), slice(w // 2, 7 * w // 8))
    for col, (label, image) in enumerate(images.items()):
        axes[0, col].imshow(to_srgb8(image * scale))
        axes[0, col].set_title(label, fontsize=9)
        axes[1, col].imshow(to_srgb8(image * scale)[zoom])
        axes[1, col].set_title("zoom", fontsize=8)
    axes[0, 2].imshow(diff, cmap="inferno")
    axes[0, 2].set_title("|difference| (8-bit sRGB)", fontsize=9)
    axes[1, 2].imshow(diff[zoom], cmap="inferno")
    for ax in axes.ravel():
        ax.axis("off")
    fig.suptitle(f"gilded icon, disc area light of {args.radius:g} deg around {np.round(centre, 2)}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "gilded_area_light.png", dpi=100)
    print(f"wrote {out / 'gilded_area_light.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
