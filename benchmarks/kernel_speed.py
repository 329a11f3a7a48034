"""Speed of the small kernels whose time budgets used to be asserted in tests.

Tests never assert wall-clock times (a loaded CI machine would fail them at random); these rows
are measured here instead, best of ``--repeats`` runs after a warm-up call (numba compilation
and cache loading excluded), beside the target each kernel was designed for:

    level-set blend of one edge, 453 x 211 maps (paper 5.2)         target <= 0.1 s
    50,000 barycentric queries on the 230 -> ~3500 light mesh        target <= 5 s
    highlight interpolation of two empty 453 x 211 maps (paper 5.1)  target <= 0.05 s
    level-set blend of 48 shadows moving 8 px on 1024 x 1024 maps   (no target)
    SH fit (paper 6.1 case 3) of 262,144 pixels, 60 lights, lit     (no target)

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


def many_moving_shadows():
    """48 discs and bars, each moving 8 px, over 1024 x 1024 maps: the differing pixels are
    thin bands in a window that spans the whole map (as on a real capture's edges)."""
    from relume.levelset import blend_shadow_maps

    shape = (1024, 1024)
    lit_i, lit_j = np.ones(shape, bool), np.ones(shape, bool)
    for row in range(6):
        for col in range(8):
            cy, cx = 80 + 160 * row, 60 + 125 * col
            lit_i &= ~ellipse(shape, cy, cx, 25)
            lit_j &= ~ellipse(shape, cy + 5, cx + 6, 25)
    return lambda: blend_shadow_maps(lit_i, lit_j, return_info=True)


def sh_fit():
    """The lit hypothesis fitted at every pixel of a 512 x 512, 60-light dome whose blurred
    shadow maps take every level, so that the samples each pixel selects differ."""
    from relume.shfit import sh_extrapolate
    from relume.sphere import real_sh
    from relume.synthetic import dome_directions

    rng = np.random.default_rng(0)
    d, shape = dome_directions(60), (512, 512)
    coef = rng.uniform(-0.3, 0.3, size=shape + (4, 3))
    coef[..., 0, :] += 2.0
    diffuse = np.einsum("ju,hwuc->jhwc", real_sh(d, 2), coef).astype(np.float32)
    diffuse += rng.normal(0, 0.02, diffuse.shape).astype(np.float32)
    sbar = rng.choice(np.array([0.0, 0.3, 0.7, 1.0], np.float32), size=(60,) + shape,
                      p=[0.1, 0.1, 0.1, 0.7])
    k = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    pixels = np.arange(shape[0] * shape[1])
    return lambda: sh_extrapolate(k, pixels, diffuse, sbar, d, lit_state=True)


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
         ("empty highlight maps 453x211", empty_highlights, 0.05),
         ("level-set blend, 48 shadows 1024x1024", many_moving_shadows, None),
         ("SH fit, 262,144 px, 60 lights", sh_fit, None))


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
        if target is None:
            print(f"{label:<38}{seconds:10.4f}{'-':>10}  -")
        else:
            print(f"{label:<38}{seconds:10.4f}{target:10.2f}  {'yes' if seconds <= target else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
