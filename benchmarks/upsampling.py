"""Map upsampling timings (paper section 5, Table 1) on the paper's image size.

Renders the 453x211, 230-light analytic capture, segments it (section 4), then times

    stage                                   paper      target
    optical flow + warp, per edge           10 s       <= 0.1 s
    level-set blending, per edge            20 s       <= 0.1 s
    two subdivision levels, all maps        -          <= 5 min on 2 cores

and reports the peak memory and the edges whose shadows vanished (paper section 7.1).

    python benchmarks/upsampling.py [--lights 230] [--size 453x211] [--levels 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import numpy as np


def per_edge_timings(seg, directions, count: int = 60) -> tuple[float, float, float, float]:
    """Mean and median seconds per edge of flow+warp and of level-set blending, over ``count``
    edges of the measured mesh (the edges with highlights first, so the flow is not idle)."""
    from relume.flow import interpolate_highlights
    from relume.levelset import blend_shadow_maps
    from relume.sphere import edges, triangulate

    pairs = edges(triangulate(directions))
    energy = seg.highlight.sum(axis=(1, 2, 3))
    pairs = pairs[np.argsort(-(energy[pairs[:, 0]] + energy[pairs[:, 1]]))][:count]
    interpolate_highlights(seg.highlight[pairs[0, 0]], seg.highlight[pairs[0, 1]])  # warm up
    blend_shadow_maps(seg.lit[pairs[0, 0]], seg.lit[pairs[0, 1]])
    flow, level = [], []
    for a, b in pairs:
        start = time.perf_counter()
        interpolate_highlights(seg.highlight[a], seg.highlight[b])
        flow.append(time.perf_counter() - start)
        start = time.perf_counter()
        blend_shadow_maps(seg.lit[a], seg.lit[b])
        level.append(time.perf_counter() - start)
    return float(np.mean(flow)), float(np.median(flow)), float(np.mean(level)), float(np.median(level))


def main(argv: list[str] | None = None) -> int:
    from relume.executor import executor_from_config
    from relume.segmentation import segment_field
    from relume.synthetic import default_scene, dome_directions, render_field
    from relume.upsampling import upsample_maps

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lights", type=int, default=230)
    parser.add_argument("--size", default="453x211")
    parser.add_argument("--levels", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))

    field = render_field(default_scene(width=width, height=height), dome_directions(args.lights))
    start = time.perf_counter()
    seg = segment_field(field, workers=args.workers)
    segment_seconds = time.perf_counter() - start
    flow_mean, flow_median, level_mean, level_median = per_edge_timings(seg, field.directions)

    start = time.perf_counter()
    maps = upsample_maps(field.directions, seg.lit, seg.highlight, levels=args.levels,
                         executor=executor_from_config(workers=args.workers))
    upsample_seconds = time.perf_counter() - start
    synthesised = len(maps.directions) - field.n
    print(f"capture: {field.n} lights, {width}x{height}; segmentation {segment_seconds:.1f} s")
    print(f"{'stage':<42}{'mean':>9}{'median':>9}{'paper':>9}{'target':>10}")
    print(f"{'optical flow + warp, per edge':<42}{flow_mean:>8.3f}s{flow_median:>8.3f}s{'10 s':>9}{'<= 0.1 s':>10}")
    print(f"{'level-set blending, per edge':<42}{level_mean:>8.3f}s{level_median:>8.3f}s{'20 s':>9}{'<= 0.1 s':>10}")
    print(f"{f'{args.levels} levels, {synthesised} new directions, {args.workers} workers':<42}"
          f"{upsample_seconds:>8.1f}s{'':>9}{'-':>9}{'<= 300 s':>10}")
    print(f"{'  per synthesised direction (edge)':<42}{upsample_seconds / max(synthesised, 1):>8.3f}s")
    counts = [int(np.count_nonzero(maps.level == k)) for k in range(args.levels + 1)]
    print(f"directions per level: {counts} (total {len(maps.directions)})")
    print(f"stored maps: shadow {maps.lit_packed.nbytes / 2**20:.1f} MB bit-packed, highlight "
          f"{maps.highlight.nbytes / 2**20:.1f} MB sparse")
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print(f"edges whose shadows vanished or shrank (paper 7.1): {len(maps.reports)} of {synthesised}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
