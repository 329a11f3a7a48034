"""Segmentation timings (paper section 4, Table 1) on the paper's image size.

Renders a 453x211, 230-light capture of the analytic scene (:mod:`relume.synthetic`) and times
each stage of the segmentation on this machine, beside the paper's figures and our targets:

    stage                          paper       target
    initial sort (P)               60 s        <= 2 s
    shadow maps, all lights        60 s        <= 5 s
    highlight separation           130 s/img   <= 1 s/img

Peak memory: the process's peak resident set (``ru_maxrss``) and the peak of numpy's traced
allocations during each stage (``tracemalloc``).

    python benchmarks/segmentation.py [--lights 230] [--size 453x211] [--workers 2]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
import tracemalloc

import numpy as np


def timed(label: str, rows: list, function, *args, **kwargs):
    """Run ``function``, record (label, seconds, traced peak MB), return its result."""
    tracemalloc.start()
    start = time.perf_counter()
    result = function(*args, **kwargs)
    seconds = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rows.append((label, seconds, peak / 2**20))
    return result


def main(argv: list[str] | None = None) -> int:
    from relume.executor import executor_from_config
    from relume.segmentation import (highlight_masks, reference_image, separate_highlights,
                                     shadow_maps, shadow_share_per_ring, format_ring_report)
    from relume.synthetic import default_scene, dome_directions, render_field

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lights", type=int, default=230)
    parser.add_argument("--size", default="453x211")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))

    rows: list = []
    field = timed("render the capture (not a stage)", rows, render_field,
                  default_scene(width=width, height=height), dome_directions(args.lights))
    # warm the numba kernels on a tiny copy so compile time is not counted
    small = field.subset(range(20))
    small.images = np.ascontiguousarray(small.images[:, :40, :40])
    warm_masks = highlight_masks(small.images, reference_image(small.images))
    separate_highlights(small.images, warm_masks, small.directions)
    shadow_maps(small.images, small.directions)

    reference = timed("initial sort (P)", rows, reference_image, field.images)
    masks = timed("highlight masks", rows, highlight_masks, field.images, reference)
    diffuse, _ = timed(f"highlight separation, {args.workers} workers", rows, separate_highlights,
                       field.images, masks, field.directions,
                       executor=executor_from_config(workers=args.workers))
    lit = timed("shadow maps, all lights", rows, shadow_maps, diffuse, field.directions)

    with_holes = int(np.count_nonzero(masks.any(axis=(1, 2))))
    separation = rows[3][1]
    paper = {"initial sort (P)": "60 s", "shadow maps, all lights": "60 s"}
    target = {"initial sort (P)": "<= 2 s", "shadow maps, all lights": "<= 5 s"}
    print(f"capture: {field.n} lights, {width}x{height}; {with_holes} images have highlights "
          f"({100 * masks.mean():.2f}% of pixels masked)")
    print(f"{'stage':<38}{'time':>10}{'peak MB':>10}{'paper':>12}{'target':>10}")
    for label, seconds, peak in rows:
        print(f"{label:<38}{seconds:>9.2f}s{peak:>10.0f}{paper.get(label, ''):>12}{target.get(label, ''):>10}")
    print(f"{'highlight separation per image':<38}{separation / field.n:>9.3f}s{'':>10}{'130 s':>12}{'<= 1 s':>10}")
    if with_holes:
        print(f"{'  per image with highlights':<38}{separation / with_holes:>9.3f}s")
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print("\nshadow share per ring (matte plane and spheres; METHOD.md's first diagnostic):")
    print(format_ring_report(shadow_share_per_ring(lit, field.directions)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
