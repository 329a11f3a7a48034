"""Speed of the small kernels whose time budgets used to be asserted in tests.

Tests never assert wall-clock times (a loaded CI machine would fail them at random); these rows
are measured here instead, best of ``--repeats`` runs after a warm-up call (numba compilation
and cache loading excluded), beside the target each kernel was designed for:

    level-set blend of one edge, 453 x 211 maps (paper 5.2)         target <= 0.1 s
    50,000 barycentric queries on the 230 -> ~3500 light mesh        target <= 5 s
    highlight interpolation of two empty 453 x 211 maps (paper 5.1)  target <= 0.05 s

    python benchmarks/kernel_speed.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def ellipse(shape, cy, cx, radius):
    """Bool mask of a disc (pixel centres at +0.5)."""
    y, x = np.mgrid[:shape[0], :shape[1]] + 0.5
    return ((x - cx) / radius) ** 2 + ((y - cy) / radius) ** 2 <= 1


def level_set_edge():
    """A 40 px shadow moving 10 px plus two fixed shadows, on 453 x 211 maps."""
    from relume.levelset import blend_shadow_maps

    shape = (211, 453)
    fixed = ellipse(shape, 40, 60, 15) | ellipse(shape, 150, 380, 15)
    lit_i = ~ellipse(shape, 100, 200, 20) & ~fixed
    lit_j = ~ellipse(shape, 100, 210, 20) & ~fixed
    return lambda: blend_shadow_maps(lit_i, lit_j, return_info=True)


def dense_mesh_queries():
    from relume import sphere

    dome = sphere.subdivide_directions(sphere.fibonacci_cap(230, np.radians(85.0)), 2)
    mesh = sphere.triangulate(dome)
    queries = sphere.fibonacci_cap(50000)
    return lambda: sphere.barycentric_weights(mesh, queries)


def empty_highlights():
    from relume.flow import interpolate_highlights

    zeros = np.zeros((211, 453, 3), np.float32)
    return lambda: interpolate_highlights(zeros, zeros)


CASES = (("level-set blend, one edge 453x211", level_set_edge, 0.1),
         ("50,000 queries, 230->3500 mesh", dense_mesh_queries, 5.0),
         ("empty highlight maps 453x211", empty_highlights, 0.05))


def best_time(call, repeats: int) -> float:
    call()                                   # warm-up: numba cache, first-touch pages
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"{'kernel':<38}{'best s':>10}{'target s':>10}  met")
    print("-" * 63)
    for label, make, target in CASES:
        seconds = best_time(make(), args.repeats)
        print(f"{label:<38}{seconds:10.4f}{target:10.2f}  {'yes' if seconds <= target else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
