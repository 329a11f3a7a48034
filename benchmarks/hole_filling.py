"""Hole filling's cost against its quality, for the search and vote iteration counts (paper
section 4.1 after Wexler et al.; ``hole_filling.iterations_per_level`` and
``hole_filling.search_iterations``).

Quality is measured where the truth is known: each light of the gilded icon (the real capture
of ``../shared/data/real/gilded-icon``, the 30 lights ``benchmarks/scale.py`` spreads over its
dome) has another light's highlight lobes filled where its own image shows none, and the fill
is compared with its photograph (linear PSNR over the filled pixels, peak the image's 99.9th
percentile). The holes are the realistic shapes of the capture's own lobes, as large as the
masks of ``--max-area`` make them (``segmentation.max_highlight_area``; ``none`` keeps every
lobe, as a tiled capture whose lobes are small shares of a large image does); at most 20 % of
an image. Cost: the seconds of those fills, and of the whole segmentation of the 30 lights
(:func:`relume.segmentation.segment_field`, one worker) per megapixel and light.

    python benchmarks/hole_filling.py [--settings 5x3,5x1] [--max-area none]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scale  # noqa: E402  (the gilded icon's path and the light choice of the scale rows)

LIGHTS = scale.GILDED_LIGHTS
#: Offsets (in the spread order) of the lights whose lobes a light borrows, first that fits.
BORROW_FROM = (15, 5, 10, 20, 25)
SMALLEST_HOLE, LARGEST_SHARE = 200, 0.2


def load_icon():
    """The icon's field of :data:`LIGHTS` spread lights."""
    import relume
    from relume.field import ReflectanceField

    field = relume.load(str(scale.GILDED / "dirs.lp"))
    chosen = scale.spread_lights(field.directions, LIGHTS)
    return ReflectanceField(field.images[chosen], field.directions[chosen],
                            [field.names[i] for i in chosen])


def borrowed_holes(masks: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``(light, hole)``: for each light the first other light's lobes (by
    :data:`BORROW_FROM`) that fall where this light has no highlight and make a hole of
    :data:`SMALLEST_HOLE` pixels to :data:`LARGEST_SHARE` of the image."""
    n = len(masks)
    holes = []
    for i in range(n):
        for offset in BORROW_FROM:
            hole = masks[(i + offset) % n] & ~masks[i]
            if SMALLEST_HOLE <= hole.sum() <= LARGEST_SHARE * hole.size:
                holes.append((i, hole))
                break
    return holes


def fill_quality(field, masks, holes, iterations: int, search: int) -> tuple[float, float]:
    """(seconds, mean PSNR in dB) of filling ``holes`` with ``iterations`` search + vote
    iterations per level of ``search`` PatchMatch passes each."""
    from relume.inpaint import fill_holes
    from relume.segmentation import exemplar_neighbours

    seconds, scores = 0.0, []
    for i, hole in holes:
        with_hole = masks.copy()
        with_hole[i] |= hole
        exemplars = exemplar_neighbours(field.directions, with_hole)[i]
        start = time.perf_counter()
        filled = fill_holes(field.images[i], with_hole[i], exemplars=field.images[exemplars],
                            exemplar_valid=~with_hole[exemplars], image_index=i,
                            iterations_per_level=iterations, search_iterations=search)
        seconds += time.perf_counter() - start
        truth = field.images[i][hole]
        peak = float(np.percentile(field.images[i], 99.9))
        mse = float(np.mean((filled[hole] - truth) ** 2))
        scores.append(10 * np.log10(peak ** 2 / mse))
    return seconds, float(np.mean(scores))


def segmentation_seconds(field, config) -> float:
    """Seconds of the whole segmentation of ``field`` under ``config`` (one worker)."""
    from relume.segmentation import segment_field

    start = time.perf_counter()
    segment_field(field, config, workers=1)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", default="5x3,5x2,5x1,3x3,3x1",
                        help="comma-separated ITERATIONSxSEARCH pairs (the default first)")
    parser.add_argument("--max-area", default="none",
                        help="segmentation.max_highlight_area of the masks (a share or none)")
    args = parser.parse_args()
    import warnings

    from relume.config import DEFAULTS
    from relume.segmentation import highlight_masks, reference_image

    max_area = None if args.max_area == "none" else float(args.max_area)
    field = load_icon()
    seg = DEFAULTS.segmentation
    reference = reference_image(field.images, seg.reference_quantile)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the lobes kept by --max-area none are large
        masks = highlight_masks(field.images, reference,
                                **{**seg.mask_options(), "max_area": max_area})
    holes = borrowed_holes(masks)
    megapixels = field.images.shape[1] * field.images.shape[2] / 1e6
    print(f"# python benchmarks/hole_filling.py --settings {args.settings} --max-area "
          f"{args.max_area}")
    print(f"gilded icon, {field.n} lights, {megapixels:.2f} MP; {len(holes)} borrowed holes, "
          f"{sum(int(h.sum()) for _, h in holes)} px; hole share of the masks "
          f"{masks.mean():.3f}")
    print("| iterations x passes | fill s | fill PSNR dB | segmentation s | s per MP and light |")
    print("|---|---|---|---|---|")
    for setting in args.settings.split(","):
        iterations, search = (int(v) for v in setting.split("x"))
        seconds, psnr = fill_quality(field, masks, holes, iterations, search)
        config = DEFAULTS.with_overrides({"segmentation.max_highlight_area": max_area,
                                          "hole_filling.iterations_per_level": iterations,
                                          "hole_filling.search_iterations": search})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            whole = segmentation_seconds(field, config)
        print(f"| {iterations} x {search} | {seconds:.1f} | {psnr:.2f} | {whole:.1f} | "
              f"{whole / megapixels / field.n:.2f} |", flush=True)


if __name__ == "__main__":
    main()
