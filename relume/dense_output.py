"""The dense field that ``relume upsample`` writes (paper section 6, METHOD.md "Output and
relighting").

A capture in the formats the loader reads (default an RTI folder of EXR images plus
``dirs.lp``) holding the measured images and the synthesised ones (``sr_00001.exr``...), streamed
to disk one image at a time (:func:`synthesise_all`; the dense field is never held in memory),
and ``field.json`` beside them (:func:`field_description`): every direction marked measured or
synthesised, the encoding, the configuration and the hashes of the inputs. ``zarr`` output is
made from the finished EXR folder (:func:`exr_folder_to_zarr`).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from relume.config import Config
from relume.executor import Executor, SerialExecutor
from relume.field import ReflectanceField
from relume.outputs import remove_if_empty, work_folder
from relume.report import mean_or_none
from relume.workfolder import METHOD_VERSION, WorkFolder, field_hash, file_hashes

__all__ = ["FORMATS", "disk_estimate", "disk_estimate_of", "exr_folder_to_zarr", "field_description",
           "finalise", "finalise_store", "output_names", "synthesise_all",
           "synthesised_names"]

FORMATS = {"exr": ".exr", "png16": ".png", "zarr": ".exr"}
#: Rows of one image the float16 check reads at a time (:func:`float16_error`).
FLOAT16_CHECK_ROWS = 256


# ---------------------------------------------------------------------------------------------
# Synthesis, streamed to disk
# ---------------------------------------------------------------------------------------------

def synthesised_names(count: int, suffix: str = ".exr") -> list[str]:
    """``sr_00001.exr``, ... for the synthesised directions, in the order of the maps."""
    width = max(5, len(str(count)))
    return [f"sr_{i + 1:0{width}d}{suffix}" for i in range(count)]


def output_names(field: ReflectanceField, count: int, suffix: str) -> list[str]:
    """Names of every image of the dense field: the measured ones, then ``sr_*``."""
    from relume.capture import output_names as measured_names

    return measured_names(field.names, suffix) + synthesised_names(count, suffix)


def _synthesise_task(index: int, inputs: dict):
    """Synthesise direction ``index`` of the maps and write it (a task of the executor)."""
    from relume.imageio import write_image
    from relume.model import synthesise_direction

    path = inputs["folder"] / inputs["names"][index]
    image, share = synthesise_direction(index, inputs)
    write_image(path, image, encoding=inputs["encoding"], temp_dir=inputs["temp_dir"],
                exr_half=inputs["half"])
    return share


def synthesise_all(field, seg, maps, folder: Path, config: Config,
                   executor: Executor | None = None, progress: bool = False,
                   stop_after: str | None = None,
                   temp_dir: Path | None = None, mixer=None) -> tuple[float, float]:
    """Write every image of the dense field into ``folder`` that is not there yet, in
    ``config.output.format``: measured images as they are, synthesised ones by
    :func:`relume.synthesis.synthesise` (with priors when ``config.priors.enabled``), as the
    tasks of ``executor`` (serial when None), mixed with the other predictors by ``mixer``
    (:class:`relume.mixing.Mixer`, None: the paper's images). Returns the mean shares of extrapolated and
    regularised pixels of the images synthesised now.

    Each image is written in ``temp_dir`` (default the work folder of ``folder``), synced, then
    renamed into ``folder``, so ``folder`` only ever holds complete images."""
    from relume.imageio import write_image
    from relume.model import synthesis_inputs
    from relume.progress import progress as progress_of

    config = config.for_image(*field.shape[:2])   # output.format "auto" made concrete
    suffix = FORMATS[config.output.format]
    encoding = _encoding(config)
    names = output_names(field, len(maps.directions) - field.n, suffix)
    temp_dir = Path(temp_dir) if temp_dir is not None else work_folder(folder)
    half = config.output.dtype == "float16"
    for i in range(field.n):
        if not (folder / names[i]).is_file():
            write_image(folder / names[i], field.images[i], encoding=encoding, temp_dir=temp_dir,
                        exr_half=half)
    todo = [k for k in range(field.n, len(maps.directions)) if not (folder / names[k]).is_file()]
    if stop_after == "synthesis-partial":
        todo = todo[: len(todo) // 2]
    if not todo:
        remove_if_empty(temp_dir)
        return 0.0, 0.0
    inputs = dict(synthesis_inputs(maps, seg.diffuse, config, mixer), folder=folder,
                  names=names, encoding=encoding, temp_dir=temp_dir, half=half)
    bar = progress_of(total=len(todo), desc="synthesis", unit="img", enabled=progress)
    shares = []
    try:
        for share in (executor or SerialExecutor()).map(_synthesise_task, todo, inputs):
            shares.append(share)
            bar.update()
    finally:
        bar.close()
    remove_if_empty(temp_dir)
    shares = np.asarray(shares)
    return float(shares[:, 0].mean()), float(shares[:, 1].mean())


# ---------------------------------------------------------------------------------------------
# The output capture
# ---------------------------------------------------------------------------------------------

def _encoding(config: Config) -> str:
    """How the output's images are encoded: 16-bit PNGs hold sRGB, everything else linear."""
    return "srgb" if config.output.format == "png16" else "linear"


def field_description(field, maps, config: Config, names: list[str]) -> dict:
    """The content of ``field.json``: every direction, measured or synthesised, and how. The
    configuration is written once (``levels``, ``priors.enabled`` and ``output.format`` are in
    it), without its ``execution`` section, so that reruns with any worker count give the same
    bytes."""
    lights = []
    for k, name in enumerate(names):
        entry = {"name": name, "direction": [float(v) for v in maps.directions[k]],
                 "measured": bool(k < field.n), "level": int(maps.level[k])}
        if k >= field.n:
            entry["parents"] = [int(v) for v in maps.parents[k]]
        lights.append(entry)
    return {
        "format": "relume-upsampled-field", "version": 2, "method_version": METHOD_VERSION,
        "encoding": _encoding(config),
        "counts": {"measured": field.n, "synthesised": len(names) - field.n},
        "config": config.method_dict(),
        "input": {"source": str(field.metadata.get("source", "")), "hash": field_hash(field),
                  "files": file_hashes(field)},
        "highlight_flow_trust": mean_or_none(maps.flow_trust, 6),
        "sharp_shadow_trust": mean_or_none(maps.shadow_trust, 6),
        "edge_reports": [r.as_json() for r in maps.reports],
        "lights": lights,
    }


def float16_error(images: np.ndarray, headroom: float = 1.0) -> tuple[float, float]:
    """``(largest relative error, largest absolute error)`` of storing ``images`` as float16
    (relative over the values of at least 2^-14, where float16 is normal).

    Raises
    ------
    ConfigError
        A value times ``headroom`` (a synthesised image may be up to ``synthesis.max_gain``
        times the brightest measurement) is beyond float16's range (65504).
    """
    from relume.errors import ConfigError

    if not hasattr(images, "ndim"):
        images = np.asarray(images)
    stack = images if images.ndim > 1 else images[None]   # a lazy zarr stack stays on disk
    largest = relative = absolute = 0.0
    for part in _image_parts(stack.shape):
        image = np.asarray(stack[part], dtype=np.float32)
        magnitude = np.abs(image)
        largest = max(largest, float(magnitude.max()))
        if largest * headroom > float(np.finfo(np.float16).max):
            raise ConfigError(f"output.dtype = 'float16' cannot hold this field: its largest "
                              f"value is {largest:g}, and synthesised images may reach "
                              f"{headroom:g} times that, above float16's 65504 (use "
                              "output.dtype float32)")
        error = np.abs(image.astype(np.float16).astype(np.float32) - image)
        normal = magnitude >= 2.0 ** -14
        if normal.any():
            relative = max(relative, float(np.max(error[normal] / magnitude[normal])))
        absolute = max(absolute, float(error.max()))
    return relative, absolute


def _image_parts(shape: tuple, rows: int = FLOAT16_CHECK_ROWS) -> Iterator[tuple]:
    """Index tuples that cover a stack of ``shape`` (two axes or more) one image and ``rows``
    rows at a time (the check's temporaries are about eight times the part it reads; a whole
    24 MP image at once held 1.7 GB)."""
    for index in range(shape[0]):
        for start in range(0, shape[1], rows):
            yield index, slice(start, start + rows)


def disk_estimate(field: ReflectanceField, config: Config) -> tuple[int, str]:
    """:func:`disk_estimate_of` the field's light count and image shape."""
    return disk_estimate_of((field.n,) + field.shape, config)


def disk_estimate_of(shape: tuple[int, int, int, int], config: Config) -> tuple[int, str]:
    """An upper estimate of the disk space ``upsample`` needs, and what it counts: at most
    ``n * 4**levels`` directions (a subdivision round adds one direction per edge, and a
    triangulation has fewer than 3 edges per direction), each an uncompressed image (4 bytes a
    value for EXR, 2 for 16-bit PNG and float16, twice for zarr, which is made from an EXR folder), plus the
    work folder's maps (about 4 bytes a pixel per direction and 8 a value per measured light).
    A tiled run (:mod:`relume.tiling`) keeps no maps but its zarr stores instead. ``shape``
    is the capture's (n, H, W, C)."""
    n, h, w, c = shape
    config = config.for_image(h, w)
    dense = n * 4 ** config.levels
    fmt = config.output.format
    value = 2 if fmt == "png16" or config.output.dtype == "float16" else 4
    image = h * w * c * value + 4096
    if config.tiling.tiles_image(h, w):
        # the tiles write one zarr store (the output, or the source of the EXR/PNG images),
        # the highlight masks (1 byte a pixel and light) and the decoded capture's store
        store_value = value if fmt == "zarr" else 4
        images = dense * (h * w * c * store_value + 4096) + (0 if fmt == "zarr" else
                                                               dense * image)
        work = n * h * w * (1 + c * 4)
        return images + work, (f"at most {dense} images of {w}x{h} as {fmt}, the tiles' "
                               "store, the highlight masks and the decoded capture")
    images = dense * image * (2 if fmt == "zarr" else 1)
    work = dense * h * w * 4 + n * h * w * c * 8
    return images + work, (f"at most {dense} images of {w}x{h} as {fmt}, and the maps of the "
                           "work folder")


def finalise(field: ReflectanceField, maps, work: WorkFolder, output: Path, config: Config,
             overwrite: bool) -> None:
    """Complete the dense field in ``work``'s ``capture/`` folder (``dirs.lp``,
    ``field.json``, ``relume.json``), move it to ``output`` (as a zarr store when
    ``config.output.format`` is ``zarr``) and remove the work folder."""
    from relume.capture import replace_directory, write_lp

    config = config.for_image(*field.shape[:2])
    folder = work.path / "capture"
    names = output_names(field, len(maps.directions) - field.n, FORMATS[config.output.format])
    description = field_description(field, maps, config, names)
    write_lp(folder / "dirs.lp", names, maps.directions)
    (folder / "field.json").write_text(json.dumps(description, indent=1, sort_keys=True) + "\n")
    (folder / "relume.json").write_text(json.dumps(
        {"encoding": description["encoding"], "metadata": {"upsampled": True}}, indent=2,
        sort_keys=True) + "\n")
    if config.output.format == "zarr":
        exr_folder_to_zarr(folder, output, overwrite, dtype=config.output.dtype)
    else:
        replace_directory(folder, output)
    shutil.rmtree(work.path, ignore_errors=True)


def finalise_store(field: ReflectanceField, lights, work: WorkFolder, store: Path,
                   output: Path, config: Config, overwrite: bool) -> None:
    """Complete the dense field of a tiled run (:mod:`relume.tiling`), whose images are in
    the zarr ``store`` of the work folder: with ``output.format`` ``zarr`` the store itself
    becomes ``output`` (its attributes those :func:`exr_folder_to_zarr` writes); otherwise
    its images are written into ``capture/`` one at a time and :func:`finalise` completes it
    as for an untiled run. ``lights`` is the run's :class:`relume.tiling.DenseLights`."""
    import zarr

    from relume.capture import ZARR_TAG
    from relume.imageio import write_image
    from relume.outputs import replace_output, sync_tree

    config = config.for_image(*field.shape[:2])
    count = len(lights.directions) - field.n
    if config.output.format != "zarr":
        folder, suffix = work.path / "capture", FORMATS[config.output.format]
        names = output_names(field, count, suffix)
        images = zarr.open_group(str(store), mode="r")["images"]
        half = config.output.dtype == "float16"
        for k, name in enumerate(names):
            if not (folder / name).is_file():
                image = field.images[k] if k < field.n else images[k]
                write_image(folder / name, np.asarray(image, np.float32),
                            encoding=_encoding(config), temp_dir=work.temp, exr_half=half)
        remove_if_empty(work.temp)
        finalise(field, lights, work, output, config, overwrite)
        return
    names = output_names(field, count, FORMATS["zarr"])
    description = field_description(field, lights, config, names)
    root = zarr.open_group(str(store), mode="r+")
    root.attrs.update({"format": ZARR_TAG, "version": 1,
                       "directions": np.asarray(lights.directions).tolist(), "names": names,
                       "metadata": {"encoding": "linear", "upsampled": True,
                                    "field": {k: v for k, v in description.items()
                                              if k != "lights"}}})
    sync_tree(store)
    replace_output(store, output)
    shutil.rmtree(work.path, ignore_errors=True)


def exr_folder_to_zarr(folder: Path, output: Path, overwrite: bool, dtype: str = "float32"
                       ) -> None:
    """Stream an EXR capture folder into a zarr store of ``dtype`` floats, one image at a
    time."""
    import zarr

    from relume.capture import ZARR_TAG, atomic_directory, parse_lp, validate_directions
    from relume.imageio import read_image

    entries = parse_lp(folder / "dirs.lp")
    directions = validate_directions(entries, folder / "dirs.lp", full_sphere=True)
    first, _ = read_image(folder / entries[0].filename)
    description = json.loads((folder / "field.json").read_text())
    with atomic_directory(output) as tmp:
        root = zarr.open_group(str(tmp), mode="w")
        root.attrs.update({"format": ZARR_TAG, "version": 1, "directions": directions.tolist(),
                           "names": [e.filename for e in entries],
                           "metadata": {"encoding": "linear", "upsampled": True,
                                        "field": {k: v for k, v in description.items() if k != "lights"}}})
        images = root.create_array("images", shape=(len(entries),) + first.shape, dtype=dtype,
                                   chunks=(1, min(256, first.shape[0]), min(256, first.shape[1]),
                                           first.shape[2]))
        for i, entry in enumerate(entries):
            images[i] = read_image(folder / entry.filename)[0]
