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
``--replicate 24`` measures that frame instead: the frames are rendered from a 24.6 MP model
(5900 x 4169, 108 tiles) assembled from the fitted 6 MP model by repeating its interior tiles
(:func:`replicate_model`: hard links, no fit, no disk), each tile of which does the work of
one of the fitted tiles.

``--profile LIGHT`` renders one frame in this process instead, and prints where a tile's time
goes (:func:`profile_frame`).

``--export openlime,ptm,rti`` times, instead of the frames, ``relume export MODEL --to F``
(the export's defaults: resolution 16, 18 planes, normals) in a fresh process for each
format: a tiled model is exported a tile at a time (:mod:`relume.export.tiles`), and its wall
time, peak memory and output size are printed (:func:`report_exports`).

    python benchmarks/tiled_model.py [--check] [--megapixels 6] [--frames-only]
                                     [--replicate 24] [--profile low] [--out out/tiled_model]
                                     [--export openlime,ptm,rti]
"""

from __future__ import annotations

import argparse
import json
import math
import os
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
    parser.add_argument("--replicate", type=float, metavar="MP",
                        help="time the frames on a model of about MP megapixels assembled "
                             "from the fitted one by repeating its interior tiles "
                             "(replicate_model; needs --megapixels 6)")
    parser.add_argument("--profile", choices=sorted(LIGHTS), metavar="LIGHT",
                        help="instead of timing frames, render LIGHT (measured, synthesised "
                             "or low) tile by tile in this process on one thread, as a worker "
                             "does, and print where a tile's time goes (profile_frame)")
    parser.add_argument("--export", metavar="FORMATS",
                        help="instead of timing frames, time 'relume export MODEL --to F' for "
                             "each comma-separated format F (openlime, ptm, rti)")
    parser.add_argument("--frames-only", action="store_true",
                        help="time the frames of the model an earlier run fitted under --out "
                             "(its fit figures are reprinted from that run's JSON)")
    args = parser.parse_args()
    if args.check and args.replicate:
        parser.error("--check compares with the upsampled capture: not for a --replicate model")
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
    if args.replicate:
        model = replicate_model(model, args.out / f"{capture.name}-x{args.replicate:g}mp.model",
                                args.replicate)
    directions = np.array([entry.direction for entry in parse_lp(capture / "dirs.lp")])
    LIGHTS["measured"] = tuple(directions[int(np.argmax(directions[:, 2]))])
    if args.profile:
        profile_frame(model, np.asarray(LIGHTS[args.profile]))
        return
    if args.export:
        exports = {to: measure_export(model, to, args.out) for to in args.export.split(",")}
        report_exports(exports, json.loads((model / "model.json").read_text()))
        (args.out / f"{model.stem}-exports.json").write_text(
            json.dumps(exports, indent=1, default=float) + "\n")
        return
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
    report(fit, frames, tiles, manifest["shape"], args.replicate)
    record = results if not args.replicate else \
        results.with_name(f"{results.stem}-x{args.replicate:g}mp.json")
    record.write_text(json.dumps({"fit": fit, "frames": frames, "tiles": tiles,
                                  "shape": manifest["shape"], "replicated": args.replicate},
                                 indent=1, default=float) + "\n")


def profile_frame(folder: Path, light: np.ndarray) -> None:
    """Render ``light`` from the tiled model ``folder`` tile by tile in this process, as a
    worker of ``relume relight`` does (each tile's state read and cut to its core, then
    rendered), with numba on one thread (a worker of two on two cores), under cProfile; print
    per tile the seconds of reading the state, of the SH fit's kernel, of reading the images
    (``D`` and the measured ones) and of the rest, and the SH fits (pixels x hypotheses)."""
    import cProfile
    import pstats

    import numba

    from relume import reconstruction
    from relume.executor import SerialExecutor
    from relume.model import load_model
    from relume.tiled_model import core_model, read_tile_model

    numba.set_num_threads(1)
    model = load_model(folder)
    direction = light / np.linalg.norm(light)
    fits = []
    fit = reconstruction.sh_extrapolate

    def counted_fit(direction, pixels, *args, **kwargs):
        fits.append(len(pixels))
        return fit(direction, pixels, *args, **kwargs)

    reconstruction.sh_extrapolate = counted_fit
    warm = model.tiles[0]       # numba's cache and the imports, outside the profile
    core_model(read_tile_model(folder, warm, model.config, SerialExecutor(), model.manifest),
               warm, True)[0].render(direction)
    fits.clear()
    profile = cProfile.Profile()
    state = 0.0
    start = time.perf_counter()
    for tile in model.tiles:
        profile.enable()
        begin = time.perf_counter()
        tile_model = core_model(read_tile_model(folder, tile, model.config, SerialExecutor(),
                                                model.manifest), tile, True)[0]
        state += time.perf_counter() - begin
        tile_model.render(direction)
        profile.disable()
    total = time.perf_counter() - start
    reconstruction.sh_extrapolate = fit
    stats = pstats.Stats(profile).stats
    kernel = sum(v[2] for k, v in stats.items() if k[2].startswith("_sh_fit_kernel"))
    reads = sum(v[3] for k, v in stats.items() if k[2] == "_image" and "field.py" in k[0])
    tiles = len(model.tiles)
    shown = tuple(round(float(v), 3) for v in direction)
    print(f"light {shown}, {tiles} tiles of {folder.name}, one thread: {total:.1f} s "
          f"({total / tiles:.3f} s a tile; under cProfile)")
    print("| per tile | reading the state | SH fit kernel | reading images | rest | SH fits "
          "| us per fit |")
    print("|---|---|---|---|---|---|---|")
    rest = total - state - kernel - reads
    count = sum(fits)
    print(f"| s | {state / tiles:.3f} | {kernel / tiles:.3f} | {reads / tiles:.3f} | "
          f"{rest / tiles:.3f} | {count / tiles:,.0f} | "
          f"{kernel / max(count, 1) * 1e6:.2f} |")
    print(f"share | {state / total:.0%} | {kernel / total:.0%} | {reads / total:.0%} | "
          f"{rest / total:.0%} | |")


def replicated_shape(shape, tiling: dict, megapixels: float) -> tuple[int, int]:
    """(height, width) of about ``megapixels`` whose tile grid repeats the interior tiles of a
    model of ``shape``: whole tiles are added along each axis that has interior tiles (3 or
    more), so the last row and column of tiles are as wide as the model's and every crop has
    the shape of one of the model's crops."""
    size, (height, width) = tiling["tile_size"], shape[:2]
    grows = [math.ceil(v / size) >= 3 for v in (height, width)]
    if not any(grows):
        raise SystemExit(f"--replicate needs a model with interior tiles (3 or more along an "
                         f"axis); this one is {width}x{height} in {size}-px tiles (fit it with "
                         "--megapixels 6)")
    factor = (megapixels * 1e6 / (height * width)) ** (1 / sum(grows))
    return tuple(v + max(0, round(v * (factor - 1) / size)) * size if grow else v
                 for v, grow in zip((height, width), grows))


def source_index(index: int, count: int, source_count: int) -> int:
    """The model's tile row (or column) that row ``index`` of ``count`` repeats: the first and
    the last as they are, the interior ones cycling through the model's interior ones."""
    if index == 0:
        return 0
    if index == count - 1:
        return source_count - 1
    return 1 + (index - 1) % (source_count - 2)


def replicate_model(model: Path, target: Path, megapixels: float) -> Path:
    """A model of about ``megapixels`` assembled from the tiled ``model`` (no fit): its tile
    grid is the model's with the interior tiles repeated, every tile's fitted state and every
    measured image chunk a hard link to the model's (so it takes no disk), the manifest's shape
    and tile count the larger image's. A frame rendered from it does a frame's work of that
    size (what each tile reads and synthesises is one of the model's tiles), so its wall time
    and memory are those of a model fitted on a capture tiled from the model's (as
    ``analytic-24mp-from1`` is); its pixels are that mosaic."""
    import shutil

    from relume.tiling import tile_grid

    manifest = json.loads((model / "model.json").read_text())
    tiling, shape = manifest["tiling"], manifest["shape"]
    size, halo = tiling["tile_size"], tiling["halo"]
    height, width = replicated_shape(shape, tiling, megapixels)
    source_rows, source_cols = (math.ceil(v / size) for v in shape[:2])
    rows, cols = math.ceil(height / size), math.ceil(width / size)
    if target.exists():
        shutil.rmtree(target)
    store, source_store = target / "data.zarr", model / "data.zarr"
    store.mkdir(parents=True)
    shutil.copy(source_store / "zarr.json", store / "zarr.json")
    shutil.copytree(source_store / "directions", store / "directions")
    (store / "tiles").mkdir()
    shutil.copy(source_store / "tiles" / "zarr.json", store / "tiles" / "zarr.json")
    for tile in tile_grid(height, width, size, halo):
        row, col = divmod(tile.index, cols)
        source = source_index(row, rows, source_rows) * source_cols + \
            source_index(col, cols, source_cols)
        group = store / "tiles" / f"{tile.index:05d}"
        shutil.copytree(source_store / "tiles" / f"{source:05d}", group, copy_function=os.link)
        metadata = group / "zarr.json"
        facts = json.loads(metadata.read_text())
        facts["attributes"]["origin"] = list(tile.origin)
        metadata.unlink()          # a link: write a file of its own
        metadata.write_text(json.dumps(facts, indent=2))
    _replicate_images(source_store / "images", store / "images", (height, width),
                      (source_rows, source_cols), size)
    manifest["shape"] = [height, width, shape[2]]
    manifest["tiling"]["tiles"] = rows * cols
    manifest["input"]["source"] = f"{model} replicated to {width}x{height}"
    (target / "model.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return target


def _replicate_images(source: Path, target: Path, shape: tuple[int, int],
                      source_tiles: tuple[int, int], size: int) -> None:
    """The measured images' zarr array of ``shape`` (rows, columns) whose chunks are hard
    links to those of ``source`` under the tile of the model that each tile repeats."""
    metadata = json.loads((source / "zarr.json").read_text())
    chunk = metadata["chunk_grid"]["configuration"]["chunk_shape"]
    if size % chunk[1] or size % chunk[2]:
        _copy_images(source, target, shape, source_tiles, size)
        return
    per_tile = (size // chunk[1], size // chunk[2])
    lights = metadata["shape"][0]
    metadata["shape"] = [lights, shape[0], shape[1], metadata["shape"][3]]
    target.mkdir()
    (target / "zarr.json").write_text(json.dumps(metadata, indent=2))
    rows, cols = (math.ceil(v / size) for v in shape)
    chunk_rows, chunk_cols = (math.ceil(v / c) for v, c in zip(shape, chunk[1:3]))
    for light in range(lights):
        for r in range(chunk_rows):
            tile_row, within_row = divmod(r, per_tile[0])
            r0 = source_index(tile_row, rows, source_tiles[0]) * per_tile[0] + within_row
            folder = target / "c" / str(light) / str(r)
            folder.mkdir(parents=True)
            for c in range(chunk_cols):
                tile_col, within_col = divmod(c, per_tile[1])
                c0 = source_index(tile_col, cols, source_tiles[1]) * per_tile[1] + within_col
                chunk_file = source / "c" / str(light) / str(r0) / str(c0)
                if chunk_file.is_dir():          # the channel axis: one chunk, "0"
                    (folder / str(c)).mkdir()
                    os.link(chunk_file / "0", folder / str(c) / "0")


def _copy_images(source: Path, target: Path, shape: tuple[int, int],
                 source_tiles: tuple[int, int], size: int) -> None:
    """:func:`_replicate_images` for chunks larger than a tile (a small model): the images
    copied tile by tile."""
    import zarr

    from relume.tiling import tile_grid

    images = zarr.open_array(str(source), mode="r")
    out = zarr.create_array(str(target), shape=(images.shape[0],) + tuple(shape) +
                            images.shape[3:], dtype=images.dtype, chunks=images.chunks)
    sources = tile_grid(*images.shape[1:3], size, 0)
    rows, cols = (math.ceil(v / size) for v in shape)
    for tile in tile_grid(*shape, size, 0):
        row, col = divmod(tile.index, cols)
        index = source_index(row, rows, source_tiles[0]) * source_tiles[1] + \
            source_index(col, cols, source_tiles[1])
        out[(slice(None),) + tile.core] = images[(slice(None),) + sources[index].core]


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


def measure_export(model: Path, to: str, out: Path) -> dict:
    """``relume export MODEL --to TO`` in a fresh process: :func:`measured`, the output's
    size and the seconds the CLI prints."""
    import re

    target = out / ("export-openlime" if to == "openlime" else f"export.{to}")
    log = out / f"export-{to}.log"
    result = measured(cli_command("export", model, "--to", to, "-o", target, "--overwrite"), log)
    result["output_bytes"] = folder_bytes(target) if target.is_dir() else target.stat().st_size
    found = re.search(r"sampled (\d+) directions in ([\d.]+) s, fitted and wrote in ([\d.]+) s",
                      log.read_text())
    if found:
        result.update(directions=int(found[1]), sampling_seconds=float(found[2]),
                      writing_seconds=float(found[3]))
    return result


def report_exports(exports: dict, manifest: dict) -> None:
    """The table of :func:`measure_export`'s results."""
    height, width = manifest["shape"][:2]
    print(f"relume export of the {width}x{height} model ({height * width / 1e6:.2f} MP, "
          f"{manifest['tiling']['tiles']} tiles), a fresh process each, the export's defaults:")
    print("| to | wall s | sampling and fit s | writing s | largest process GiB "
          "| all processes GiB | output MB |")
    print("|---|---|---|---|---|---|---|")
    for to, run in exports.items():
        largest = max(run["parent_peak_bytes"], run["largest_worker_peak_bytes"])
        print(f"| {to} | {run['wall_seconds']:.0f} | {run.get('sampling_seconds', 0):.0f} | "
              f"{run.get('writing_seconds', 0):.1f} | {largest / GIB:.2f} | "
              f"{run['all_processes_peak_bytes'] / GIB:.2f} | {run['output_bytes'] / 1e6:.1f} |")


def report(fit: dict, frames: dict, tiles: int, shape, replicated: float | None) -> None:
    """The table, and the projection to :data:`TARGET_MEGAPIXELS` (a model of that size,
    ``--replicate``, is measured instead)."""
    height, width = shape[:2]
    megapixels = height * width / 1e6
    print(f"relume fit, 60 lights, 2 workers: {fit['wall_seconds']:.0f} s; stages (summed over "
          "tiles) " + ", ".join(f"{k} {v:.0f} s" for k, v in fit["stage_seconds"].items())
          + f"; largest worker {fit['largest_worker_peak_bytes'] / GIB:.2f} GiB, all "
            f"{fit['all_processes_peak_bytes'] / GIB:.2f} GiB; model "
            f"{fit['model_bytes'] / GIB:.2f} GiB")
    made = f"replicated from the fitted model's tiles to {replicated:g} MP" if replicated \
        else "the fitted model"
    print(f"frames of {width}x{height} ({megapixels:.2f} MP, {tiles} tiles; {made}), each a "
          "fresh 'relume relight MODEL --light L -o frame.exr':")
    print("| light | wall s | s per tile | largest process GiB | all processes GiB "
          "| max abs vs dense+linear |")
    print("|---|---|---|---|---|---|")
    for name, frame in frames.items():
        difference = frame.get("max_abs_vs_dense_linear")
        largest = max(frame["parent_peak_bytes"], frame["largest_worker_peak_bytes"])
        print(f"| {name} | {frame['wall_seconds']:.1f} | {frame['wall_seconds'] / tiles:.2f} | "
              f"{largest / GIB:.2f} | {frame['all_processes_peak_bytes'] / GIB:.2f} | "
              f"{'-' if difference is None else f'{difference:.1e}'} |")
    if megapixels >= 0.9 * TARGET_MEGAPIXELS:
        print(f"target at {TARGET_MEGAPIXELS:g} MP: <= 15 s and <= 2 GB (measured above)")
        return
    target_tiles = math.ceil(math.sqrt(TARGET_MEGAPIXELS * 1e6 * 3 / 4) / TARGET_TILE) * \
        math.ceil(math.sqrt(TARGET_MEGAPIXELS * 1e6 * 4 / 3) / TARGET_TILE)
    worst = max(f["wall_seconds"] for f in frames.values())
    print(f"projection: a point-light frame of a {TARGET_MEGAPIXELS:g} MP model "
          f"({target_tiles} tiles) at the worst frame's wall seconds per tile (its tiles ran "
          f"on 2 workers): about {worst / tiles * target_tiles:.0f} s (target <= 15 s); the "
          f"frame itself is {TARGET_MEGAPIXELS * 1e6 * 3 * 4 / GIB:.2f} GiB of float32")


if __name__ == "__main__":
    main()
