"""Exports into the RTI ecosystem (issue 15): OpenLIME / Relight web folders, RTIViewer's
PTM and HSH files, each a compact field sampled from any relighting model.

Usage::

    from relume.export import export, load_export
    report = export(model, "openlime", "out/icon")        # info.json + plane_N.jpg + viewer
    export(model, "ptm", "out/icon.ptm")                  # RTIViewer PTM_1.2, LRGB
    export(model, "rti", "out/icon.rti")                  # RTIViewer HSH, order 3
    relit = load_export("out/icon")                       # a relighting model again
    image = relit.render([0.3, 0.2, 0.93])

Every format is fitted to the model's own renderings (:mod:`relume.export.sampling`): the
``openlime`` export on the ``export.resolution`` octahedral grid that OpenLIME interpolates,
``ptm`` and ``rti`` on the ``export.fit_resolution`` grid. The paper calls this the
"compression of the dense field" (its future work); the ``openlime`` export at the default
resolution 16 keeps the superres field's moving highlights that Relight's default 8 would
blur away.

An export is written atomically: into the output's work folder, moved into place when
complete; a rerun with the same model and settings writes the same bytes.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relume.config import Config
from relume.errors import OptionError
from relume.export.sampling import node_fitter, node_values
from relume.export.tiles import (coefficients_per_pixel, is_tiled, scratch_bytes, tiled_hsh,
                                 tiled_planes, tiled_ptm)

__all__ = ["ExportReport", "FORMATS", "check_memory", "export", "export_size", "load_export",
           "model_lights"]

#: The export formats: an OpenLIME folder, an RTIViewer PTM file, an RTIViewer HSH file.
FORMATS = ("openlime", "ptm", "rti")
#: The file suffix of the single-file formats.
SUFFIXES = {"ptm": ".ptm", "rti": ".rti"}
MANIFEST = "export.json"
COMPARE = "compare"


@dataclass
class ExportReport:
    """What :func:`export` wrote.

    Attributes
    ----------
    path : the export (a folder for ``openlime``, a file otherwise).
    format : one of :data:`FORMATS`.
    bytes : its size on disk (every file of the folder).
    directions : how many directions the model was sampled at.
    seconds : wall time of the sampling and of the fit and writing.
    """

    path: Path
    format: str
    bytes: int
    directions: int
    seconds: dict = field(default_factory=dict)


def model_lights(model) -> np.ndarray:
    """The measured light directions of a model's capture (a superres model's measured
    lights, not its dense directions)."""
    from relume.model import SuperresModel
    from relume.tiled_model import TiledSuperresModel

    if isinstance(model, (SuperresModel, TiledSuperresModel)):
        return np.asarray(model.measured_field().directions, dtype=np.float64)
    return np.asarray(model.directions, dtype=np.float64)


def export_size(path: str | Path) -> int:
    """Bytes of an export: the file, or every file under the folder."""
    path = Path(path)
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _grid_samples(model, resolution: int, settings, progress: bool
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Where the model is sampled for the octahedral grid and the nodes' sRGB values
    (:func:`relume.export.sampling.node_values` with the ``export`` settings)."""
    return node_values(model, resolution, model_lights(model), fit=settings.node_fit,
                       oversampling=settings.oversampling, ridge=settings.node_ridge,
                       progress=progress)


def check_memory(model, resolution: int, path: Path, to: str = "openlime",
                 planes: int = 18) -> None:
    """Refuse an export whose samples would not fit in memory, before any work: the node
    values and the samples they are fitted from, ``2 resolution^2`` float32 images. A model
    fitted tile by tile is exported a tile at a time (:mod:`relume.export.tiles`): then one
    tile's samples and the 8-bit result of the whole image (for ``openlime`` its ``planes``
    and normals), and the disk for the scratch file of coefficients."""
    from relume.memory import GIB, available_bytes, field_bytes
    from relume.outputs import check_free_space, work_folder

    h, w, _ = model.shape
    images = 2 * resolution ** 2
    if is_tiled(model):
        side = max(max(t.core[0].stop - t.core[0].start, t.core[1].stop - t.core[1].start)
                   for t in model.tiles)
        # the result's bytes, and beside them the openlime normals (float32) or the PTM's RGB
        per_pixel = coefficients_per_pixel(to, planes) + {"openlime": 12, "ptm": 3}.get(to, 0)
        need = field_bytes(images, side, side, 3) + h * w * per_pixel
        how, what = "a tile at a time ", f"a {side}-px tile's {images} float32 samples and " \
            "the 8-bit result"
        fix = "use a smaller --resolution"
    else:
        need = field_bytes(images, h, w, 3)
        how, what = "", f"{images} float32 images"
        fix = ("use a smaller --resolution, or load a part of the capture with --crop "
               "X,Y,W,H or --scale 0.5")
    available = available_bytes()
    if available is not None and need > available:
        raise OptionError(
            f"{path}: exporting {w}x{h} pixels {how}at --resolution {resolution} needs about "
            f"{need / GIB:.1f} GiB of memory ({what}) but {available / GIB:.1f} GiB are "
            f"available; {fix}")
    if is_tiled(model):
        check_free_space(work_folder(path), scratch_bytes(model, to, planes),
                         "the float64 coefficients of every pixel, a scratch file removed "
                         "afterwards")


def _manifest(model, to: str, config: Config, extra: dict) -> str:
    from relume import __version__

    values = {"format": to, "relume_version": __version__, "method": model.name,
              "shape": list(model.shape), "config": config.to_dict(), **extra}
    return json.dumps(values, indent=1, sort_keys=True) + "\n"


def export(model, to: str, path: str | Path, config: Config | None = None, *,
           overwrite: bool = False, progress: bool = False, normals: np.ndarray | None = None,
           compare=None, envmap: np.ndarray | None = None, viewer: bool = True) -> ExportReport:
    """Export a relighting model (issue 15).

    Parameters
    ----------
    model : relume.relight.RelightingModel
        Any model (a superres model, a loaded model folder, linear, ...).
    to : str
        One of :data:`FORMATS`.
    path : path
        The output: a folder for ``openlime``, a ``.ptm`` / ``.rti`` file otherwise.
    config : Config, optional
        Its ``export`` section sets the resolution, planes, quality, deepzoom and tile size.
    overwrite : bool, default False
        Replace an existing output.
    progress : bool, default False
        Progress bars on a terminal.
    normals : ndarray, shape (H, W, 3), optional
        Unit normals for the ``openlime`` export's ``normals.jpg`` (and the viewer's normals
        view).
    compare : RelightingModel, optional
        A second model exported beside the first (``openlime`` only: ``OUT/compare/``), shown
        side by side in the viewer with a split slider (e.g. linear blending).
    envmap : ndarray, shape (Hm, Wm, 3), optional
        A linear lat-long environment map the viewer offers (``openlime`` only).
    viewer : bool, default True
        Write the web viewer (``index.html``) into an ``openlime`` export.

    Returns
    -------
    ExportReport
    """
    from relume.capture import atomic_directory
    from relume.outputs import check_output, work_folder

    config = config or Config()
    if to not in FORMATS:
        raise OptionError(f"--to {to!r}: unknown export format; known: {', '.join(FORMATS)} "
                          "(e.g. --to openlime)")
    if getattr(model, "full_sphere", False):
        warnings.warn("the capture covers the full sphere; the export keeps the upper "
                      "hemisphere only (OpenLIME's and RTIViewer's models are hemispherical)",
                      stacklevel=2)
    path = Path(path)
    if to != "openlime":
        if (compare is not None or envmap is not None):
            raise OptionError(f"--compare and --envmap belong to --to openlime (the viewer), "
                              f"not --to {to}")
        return _export_file(model, to, path, config, overwrite, progress)
    check_output(path, overwrite)
    check_memory(model, config.export.resolution, path, to, config.export.planes)
    if compare is not None:       # (a tiled model's capture can be far larger than memory)
        check_memory(compare, config.export.resolution, path, to, config.export.planes)
    seconds = {}
    with atomic_directory(path) as tmp:
        count = _write_layer(model, tmp, config, progress, normals, seconds,
                             work_folder(path))
        layers = [(model.name, ".")]
        if compare is not None:
            (tmp / COMPARE).mkdir()
            count += _write_layer(compare, tmp / COMPARE, config, progress, None, {},
                                  work_folder(path))
            layers.append((compare.name, COMPARE))
        if viewer:
            from relume.export.viewer import write_viewer

            write_viewer(tmp, layers, envmap=envmap,
                         normals="normals.jpg" if normals is not None else None)
        (tmp / MANIFEST).write_text(_manifest(model, to, config, {
            "layers": [{"name": name, "path": where} for name, where in layers]}))
    return ExportReport(path, to, export_size(path), count, seconds)


def _write_layer(model, folder: Path, config: Config, progress: bool, normals, seconds: dict,
                 work: Path) -> int:
    """One OpenLIME export of ``model`` into ``folder`` (a model fitted tile by tile: a tile
    at a time, its scratch file in ``work``); returns the directions sampled."""
    from relume.export.openlime import write_openlime, write_planes

    settings = config.export
    start = time.perf_counter()
    if is_tiled(model):
        where, fit_nodes = node_fitter(settings.resolution, model_lights(model),
                                       settings.node_fit, settings.oversampling,
                                       settings.node_ridge)
        fit = tiled_planes(model, fit_nodes, len(where), settings.planes, settings.pca_pixels,
                           work, progress)
        seconds["sampling"] = time.perf_counter() - start     # and the fit, tile by tile
        start = time.perf_counter()
        write_planes(folder, fit, settings.resolution, quality=settings.quality,
                     lights=model_lights(model), normals=normals, deepzoom=settings.deepzoom,
                     tile_size=settings.tile_size)
        seconds["fit_and_write"] = time.perf_counter() - start
        return len(where)
    grid, samples = _grid_samples(model, settings.resolution, settings, progress)
    seconds["sampling"] = time.perf_counter() - start
    start = time.perf_counter()
    write_openlime(folder, samples, settings.resolution, planes=settings.planes,
                   quality=settings.quality, lights=model_lights(model), normals=normals,
                   deepzoom=settings.deepzoom, tile_size=settings.tile_size,
                   max_pixels=settings.pca_pixels)
    seconds["fit_and_write"] = time.perf_counter() - start
    return len(grid)


def _export_file(model, to: str, path: Path, config: Config, overwrite: bool,
                 progress: bool) -> ExportReport:
    """The ``ptm`` and ``rti`` exports: one file, written atomically by its writer."""
    from relume.export import legacy
    from relume.outputs import check_output

    if path.suffix.lower() != SUFFIXES[to]:
        raise OptionError(f"-o {str(path)!r}: a --to {to} export is one file ending in "
                          f"{SUFFIXES[to]} (e.g. -o out/object{SUFFIXES[to]})")
    check_output(path, overwrite, what="file")
    check_memory(model, config.export.fit_resolution, path, to)
    if is_tiled(model):
        return _export_file_tiled(model, to, path, config, progress)
    start = time.perf_counter()
    # PTM and HSH are least-squares fits of their own bases: to point samples of the model
    where, samples = node_values(model, config.export.fit_resolution, model_lights(model),
                                 fit="sample", progress=progress)
    seconds = {"sampling": time.perf_counter() - start}
    start = time.perf_counter()
    writer = legacy.write_ptm if to == "ptm" else legacy.write_rti
    writer(path, where, samples)
    seconds["fit_and_write"] = time.perf_counter() - start
    return ExportReport(path, to, export_size(path), len(where), seconds)


def _export_file_tiled(model, to: str, path: Path, config: Config, progress: bool
                       ) -> ExportReport:
    """:func:`_export_file` of a model fitted tile by tile, a tile at a time
    (:mod:`relume.export.tiles`)."""
    from relume.export import legacy
    from relume.outputs import work_folder

    start = time.perf_counter()
    where, fit_nodes = node_fitter(config.export.fit_resolution, model_lights(model), "sample")
    if to == "ptm":
        codes, scales, biases, rgb = tiled_ptm(model, fit_nodes, where, work_folder(path),
                                               progress)
        content = legacy.ptm_bytes(codes, scales, biases, rgb)
    else:
        codes, scales, biases = tiled_hsh(model, fit_nodes, where, legacy.HSH_ORDER,
                                          work_folder(path), progress)
        content = legacy.rti_bytes(codes, scales, biases)
    seconds = {"sampling": time.perf_counter() - start}      # and the fit, tile by tile
    start = time.perf_counter()
    legacy._write_atomically(path, content)
    seconds["fit_and_write"] = time.perf_counter() - start
    return ExportReport(path, to, export_size(path), len(where), seconds)


def load_export(path: str | Path):
    """The relighting model of an export: an OpenLIME folder (``info.json``), a ``.ptm`` or a
    ``.rti`` file. Its ``render`` shows what the viewer shows, decoded to linear light."""
    from relume.errors import CaptureError

    path = Path(path)
    if path.is_dir():
        from relume.export.openlime import read_openlime

        return read_openlime(path)
    suffix = path.suffix.lower()
    if suffix in (".ptm", ".rti"):
        from relume.export import legacy

        return legacy.read_ptm(path) if suffix == ".ptm" else legacy.read_rti(path)
    raise CaptureError("not an export: expected an OpenLIME folder (with info.json), a .ptm "
                       "or a .rti file", path)
