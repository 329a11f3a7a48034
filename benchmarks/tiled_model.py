"""A model fitted tile by tile (issue 14): ``relume fit`` of a capture larger than one tile,
then point-light frames from the model in fresh processes (``relume relight MODEL``).

The capture is ``benchmarks/scale.py``'s cached ``analytic-1mp`` (1155 x 866, 60 dome
lights, JPEG; made first when missing), or ``analytic-6mp`` (2828 x 2121, 30 tiles) with
``--megapixels 6``. Measured, with the peak RSS of each command and its
workers (:class:`scale.MemoryPeaks`):

* ``relume fit CAPTURE --levels 1 --no-priors --workers 2`` (6 tiles of 512 px): wall time,
  the stages it prints (summed over tiles), the model's size on disk;
* ``relume relight MODEL --light L -o frame.exr`` in a fresh process for each light of
  :data:`LIGHTS` (one at a measured direction, the others inside triangles of synthesised
  corners): wall time and peak memory;
* the frame against the tiled ``relume upsample`` of the same capture relit with ``linear``
  at the same light (they must agree within 1e-5), when ``--check`` is given (it runs the
  upsampling too, about 9 minutes more).

From the frames' wall time per tile it projects the point-light frame of a 24 MP capture
(108 tiles of 512 px) on the same 2 workers; the issue's target is <= 15 s and <= 2 GB.

    python benchmarks/tiled_model.py [--check] [--megapixels 6] [--frames-only]
                                     [--out out/tiled_model]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scale  # noqa: E402  (the capture cache and the memory poller of the scale benchmark)

GIB = 2.0 ** 30
LIGHTS = {"measured": None,      # the capture's light nearest to the zenith (filled in)
          "synthesised": (0.31, 0.22, 0.925), "low": (-0.62, 0.35, 0.70)}
TARGET_MEGAPIXELS, TARGET_TILE = 24.0, 512


def cli_command(*args) -> list[str]:
    """``relume ARGS`` as a command line of this Python."""
    return [sys.executable, "-m", "relume.cli", *map(str, args)]


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def measured(command: list[str], log: Path) -> dict:
    """:func:`scale.run_measured`, which must succeed."""
    result = scale.run_measured(command, log, [])
    if result["returncode"] != 0:
        raise SystemExit(f"failed: {' '.join(command)}\n{log.read_text()[-2000:]}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=scale.ROOT / "out" / "tiled_model")
    parser.add_argument("--check", action="store_true",
                        help="also upsample the capture and compare the frames with it")
    parser.add_argument("--megapixels", type=float, default=1.0,
                        help="the analytic capture's size (scale.py's cache: 1 or 6 MP)")
    parser.add_argument("--frames-only", action="store_true",
                        help="time the frames of the model an earlier run fitted under --out "
                             "(its fit figures are reprinted from that run's JSON)")
    args = parser.parse_args()
    from relume.capture import parse_lp

    args.out.mkdir(parents=True, exist_ok=True)
    capture = scale.ensure_capture(scale._analytic(args.megapixels), scale.OUT / "captures")
    model = args.out / f"{capture.name}.model"
    results = args.out / f"{capture.name}.json"
    if args.frames_only:
        if not (model / "model.json").is_file() or not results.is_file():
            raise SystemExit(f"--frames-only: no model fitted under {args.out} yet (run "
                             "without --frames-only first)")
        fit = json.loads(results.read_text())["fit"]
    else:
        fit = measured(cli_command("fit", capture, "-o", model, "--levels", 1, "--no-priors",
                                   "--workers", 2, "--overwrite"), args.out / "fit.log")
        fit.update(scale.parse_stages((args.out / "fit.log").read_text()),
                   model_bytes=folder_bytes(model))
    directions = np.array([entry.direction for entry in parse_lp(capture / "dirs.lp")])
    LIGHTS["measured"] = tuple(directions[int(np.argmax(directions[:, 2]))])
    frames = {}
    for name, light in LIGHTS.items():
        text = ",".join(f"{v:.6f}" for v in light)
        frames[name] = measured(cli_command("relight", model, "--light", text, "-o",
                                       args.out / f"{name}.exr", "--overwrite"),
                                args.out / f"relight-{name}.log")
    if args.check:
        check(capture, args.out, frames)
    manifest = json.loads((model / "model.json").read_text())
    tiles = manifest["tiling"]["tiles"]
    report(fit, frames, tiles, manifest["shape"])
    results.write_text(json.dumps({"fit": fit, "frames": frames, "tiles": tiles}, indent=1,
                                  default=float) + "\n")


def check(capture: Path, out: Path, frames: dict) -> None:
    """Each frame against the tiled dense field relit with ``linear`` (max abs difference)."""
    from relume.capture import load_zarr
    from relume.imageio import read_image
    from relume.relight import fit

    dense = out / "dense.zarr"
    measured(cli_command("upsample", capture, "-o", dense, "--levels", 1, "--no-priors",
                         "--workers", 2, "--format", "zarr", "--overwrite"),
             out / "upsample.log")
    linear = fit(load_zarr(dense, lazy=True), "linear")
    for name, light in LIGHTS.items():
        frame = read_image(out / f"{name}.exr")[0]
        frames[name]["max_abs_vs_dense_linear"] = float(
            np.abs(frame - linear.render(np.asarray(light) / np.linalg.norm(light))).max())


def report(fit: dict, frames: dict, tiles: int, shape) -> None:
    """The table and the projection to :data:`TARGET_MEGAPIXELS`."""
    height, width = shape[:2]
    megapixels = height * width / 1e6
    print(f"relume fit of {width}x{height} ({megapixels:.2f} MP), 60 lights, {tiles} tiles, "
          f"2 workers: {fit['wall_seconds']:.0f} s; stages (summed over tiles) "
          + ", ".join(f"{k} {v:.0f} s" for k, v in fit["stage_seconds"].items())
          + f"; largest worker {fit['largest_worker_peak_bytes'] / GIB:.2f} GiB, all "
            f"{fit['all_processes_peak_bytes'] / GIB:.2f} GiB; model "
            f"{fit['model_bytes'] / GIB:.2f} GiB")
    print("| light | wall s | s per tile | peak GiB (all processes) | max abs vs dense+linear |")
    print("|---|---|---|---|---|")
    for name, frame in frames.items():
        difference = frame.get("max_abs_vs_dense_linear")
        print(f"| {name} | {frame['wall_seconds']:.1f} | {frame['wall_seconds'] / tiles:.2f} | "
              f"{frame['all_processes_peak_bytes'] / GIB:.2f} | "
              f"{'-' if difference is None else f'{difference:.1e}'} |")
    target_tiles = math.ceil(math.sqrt(TARGET_MEGAPIXELS * 1e6 * 3 / 4) / TARGET_TILE) * \
        math.ceil(math.sqrt(TARGET_MEGAPIXELS * 1e6 * 4 / 3) / TARGET_TILE)
    worst = max(f["wall_seconds"] for f in frames.values())
    print(f"projection: a point-light frame of a {TARGET_MEGAPIXELS:g} MP model "
          f"({target_tiles} tiles) at the worst frame's wall seconds per tile (its tiles ran "
          f"on 2 workers): about {worst / tiles * target_tiles:.0f} s (target <= 15 s); the "
          f"frame itself is {TARGET_MEGAPIXELS * 1e6 * 3 * 4 / GIB:.2f} GiB of float32")


if __name__ == "__main__":
    main()
