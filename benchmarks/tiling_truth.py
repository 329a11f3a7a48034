"""Tiled against untiled against the ground truth (issue 14): does tiling cost quality?

``benchmarks/scale.py`` (row ``tiled-vs-untiled-1mp``) measures how far a tiled run is from
an untiled one; this measures both against the truth. The analytic scene is rendered (float,
no JPEG) at ``--size`` under ``--lights`` dome lights, upsampled untiled (``tiling.tile_size``
0) and with ``--tile-size``, and the synthesised images of both are scored (8-bit sRGB PSNR,
:func:`relume.metrics.psnr_srgb8`) against the scene rendered at the same dense directions.
Prints a table: PSNR against the truth, the per-image difference tiled - untiled, and the PSNR
of tiled against untiled.

    python benchmarks/tiling_truth.py                          # 577x433, 60 lights, tiles of 256
    python benchmarks/tiling_truth.py --size 320x240 --lights 30 --tile-size 128
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from relume.capture import load_zarr
from relume.config import Config
from relume.metrics import psnr_srgb8
from relume.pipeline import upsample
from relume.synthetic import default_scene, dome_directions, render_field


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", default="577x433", help="WxH of the rendered capture")
    parser.add_argument("--lights", type=int, default=60)
    parser.add_argument("--tile-size", type=int, default=256, help="a multiple of 64")
    parser.add_argument("--levels", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    return parser.parse_args()


def dense_run(field, folder: Path, tile_size: int, levels: int, workers: int):
    """The dense field of ``field`` upsampled with ``tile_size`` (0: untiled), no priors, and
    the wall seconds it took."""
    config = Config().with_overrides({"levels": levels, "priors.enabled": False,
                                      "output.format": "zarr", "tiling.tile_size": tile_size})
    start = time.perf_counter()
    upsample(field, folder / f"tiles-{tile_size}.zarr", config, workers=workers)
    return load_zarr(folder / f"tiles-{tile_size}.zarr"), time.perf_counter() - start


def main() -> None:
    args = parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    scene = default_scene(width=width, height=height)
    field = render_field(scene, dome_directions(args.lights))
    folder = Path(tempfile.mkdtemp(prefix="relume-tiling-truth-"))
    try:
        untiled, untiled_s = dense_run(field, folder, 0, args.levels, args.workers)
        tiled, tiled_s = dense_run(field, folder, args.tile_size, args.levels, args.workers)
        truth = render_field(scene, untiled.directions[field.n:]).images
        a = np.asarray(untiled.images[field.n:])
        b = np.asarray(tiled.images[field.n:])
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    vs_truth_a = np.array([psnr_srgb8(x, t) for x, t in zip(a, truth)])
    vs_truth_b = np.array([psnr_srgb8(x, t) for x, t in zip(b, truth)])
    between = np.array([psnr_srgb8(y, x) for x, y in zip(a, b)])
    difference = vs_truth_b - vs_truth_a
    print(f"# python benchmarks/tiling_truth.py --size {args.size} --lights {args.lights} "
          f"--tile-size {args.tile_size} --levels {args.levels} --workers {args.workers}")
    print(f"{len(a)} synthesised images of {width}x{height}; 8-bit sRGB PSNR")
    print("| run | tile size | wall s | vs truth mean | vs truth min |")
    print("|---|---|---|---|---|")
    print(f"| untiled | 0 | {untiled_s:.0f} | {vs_truth_a.mean():.3f} | {vs_truth_a.min():.3f} |")
    print(f"| tiled | {args.tile_size} | {tiled_s:.0f} | {vs_truth_b.mean():.3f} | "
          f"{vs_truth_b.min():.3f} |")
    print(f"per image, tiled - untiled against the truth: mean {difference.mean():+.3f}, "
          f"min {difference.min():+.3f}, max {difference.max():+.3f} dB")
    print(f"tiled against untiled: mean {between.mean():.2f}, min {between.min():.2f} dB")


if __name__ == "__main__":
    main()
