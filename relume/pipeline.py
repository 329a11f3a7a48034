"""``relume upsample``: the whole method as a product (paper sections 4-6).

Stages, each finished one kept in a work folder beside the output so a killed run resumes
(:mod:`relume.workfolder`):

1. ``segmentation``: reference image, highlight layers by hole filling, shadow maps (section 4;
   :func:`relume.segmentation.segment_field`);
2. ``maps``: subdivision of the light mesh with level-set shadow blending and optical-flow
   highlight interpolation, and the trust maps (section 5;
   :func:`relume.upsampling.upsample_segmentation`);
3. ``synthesis``: every synthesised direction reconstructed from the shadow maps, regularised
   with image-based priors, plus its highlight layer (section 6), streamed to disk one image
   at a time (:func:`relume.dense_output.synthesise_all`).

A capture larger than one spatial tile (``config.tiling``) runs the three stages tile by tile
instead (:mod:`relume.tiling`), its work folder holding zarr stores and one result file per
finished tile.

What is written is described in :mod:`relume.dense_output`; what the run did
(:class:`relume.report.RunSummary`) goes to the log only, so a rerun with the same inputs and
seed gives byte-identical files. This module also holds the bench's ``superres`` predictor
(:func:`predict_superres`).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from relume.config import Config
from relume.dense_output import finalise, float16_error, synthesise_all
from relume.model import fit_superres_mixer
from relume.executor import Executor, open_executor
from relume.field import ReflectanceField
from relume.outputs import check_output, sync_tree
from relume.report import RunSummary, mean_or_none
from relume.workfolder import WorkFolder, config_hash, field_hash
from relume.tiling import tile_workers

__all__ = ["STAGES", "predict_superres", "upsample", "upsample_model"]

STAGES = ("segmentation", "maps", "synthesis")


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------

def upsample(field: ReflectanceField, output: str | Path, config: Config | None = None, *,
             resume: bool = False, overwrite: bool = False, workers: int | None = None,
             progress: bool = False, echo: Callable[[str], None] = lambda _: None,
             stop_after: str | None = None, executor: Executor | None = None,
             model=None) -> RunSummary:
    """Upsample ``field`` and write the dense field to ``output`` (module docstring).

    Parameters
    ----------
    field : the measured capture.
    output : folder (RTI capture) or zarr store to create.
    config : parameters of the method (the paper's defaults), among them ``levels`` (the
        subdivision rounds), ``priors.enabled`` (regularise with image-based priors, section
        6.2) and ``output.format`` (``exr`` linear float, ``png16`` sRGB 16-bit, ``zarr``,
        or ``auto``: zarr above one spatial tile, else exr, :meth:`Config.for_image`);
        the CLI's ``--levels``, ``--no-priors`` and ``--format`` override them
        (:meth:`relume.config.Config.with_overrides`).
    resume : continue an interrupted run of the same inputs and configuration.
    overwrite : replace an existing ``output`` (an empty folder is replaced without it).
    workers : workers for hole filling, map upsampling and synthesis (overrides
        ``config.execution.workers``); for a capture larger than one tile
        (``config.tiling``), at most as many as ``config.execution.memory_limit`` allows
        (:func:`relume.tiling.tile_workers`).
    executor : runs those tasks (:mod:`relume.executor`); default one made from
        ``config.execution`` (and ``workers``) for this run.
    stop_after : stop after this stage (tests use it to simulate an interruption).
    model : a fitted :class:`relume.model.SuperresModel` of ``field`` under ``config``
        (:func:`upsample_model`): its segmentation and maps stand for the first two stages.
    """
    config = (config or Config()).for_image(*field.shape[:2])
    if executor is None and _tiled(field, config, model):
        workers = tile_workers(field.n, field.shape[2], config, workers)
    with open_executor(executor, config.execution, workers) as executor:
        return _upsample(field, output, config, resume, overwrite, executor, progress, echo,
                         stop_after, model)


def upsample_model(model, output: str | Path, config: Config | None = None,
                   **options) -> RunSummary:
    """Write the dense field of a fitted :class:`relume.model.SuperresModel` to ``output``:
    every dense direction synthesised (paper section 6), the same files as :func:`upsample`
    of the capture the model was fitted to. ``config`` may change the model's ``priors``,
    ``output`` and ``execution`` sections (:meth:`SuperresModel.with_config`); ``options``
    are those of :func:`upsample`."""
    if config is not None:
        model = model.with_config(config)
    return upsample(model.measured_field(), output, model.config, model=model, **options)


def _upsample(field, output, config: Config, resume, overwrite, executor: Executor,
              progress, echo, stop_after, model=None) -> RunSummary:
    from relume.capture import validate_names

    output = Path(output)
    check_output(output, overwrite)
    if config.output.dtype == "float16":   # before any work: a field float16 cannot hold
        relative, absolute = float16_error(field.images, headroom=config.synthesis.max_gain)
        echo(f"float16 output: on the measured images a relative error of at most "
             f"{relative:.2g} (absolute {absolute:.2g})")
    validate_names(field.names, what="image name")  # they become file names in the output
    work = WorkFolder.for_output(output)
    work.open(field_hash(field), config_hash(config), resume)
    summary = RunSummary(measured=field.n)
    if _tiled(field, config, model):
        return _upsample_tiled(field, output, config, executor, progress, echo, stop_after,
                               work, summary, overwrite, model)

    seg = model if model is not None else _stage(   # the model holds the segmentation's D
        work, "segmentation", summary, echo,
        lambda: _segment(field, config, executor, progress, work),
        lambda: _load_segmentation(work))
    if stop_after == "segmentation":
        return summary
    maps = model.maps if model is not None else _stage(
        work, "maps", summary, echo,
        lambda: _upsample_maps(field, seg, config, executor, progress, work),
        lambda: _load_maps(work))
    summary.synthesised = len(maps.directions) - field.n
    summary.reports = len(maps.reports)
    summary.flow_trust = mean_or_none(maps.flow_trust)
    summary.shadow_trust = mean_or_none(maps.shadow_trust)
    if stop_after == "maps":
        return summary
    start = time.perf_counter()
    mixer = model.mixer if model is not None else fit_superres_mixer(field, config)
    summary.seconds["mixing"] = time.perf_counter() - start
    start = time.perf_counter()
    stats = synthesise_all(field, seg, maps, work.path / "capture", config, executor, progress,
                           stop_after, temp_dir=work.temp, mixer=mixer)
    summary.seconds["synthesis"] = time.perf_counter() - start
    summary.extrapolated_share, summary.regularised_share = stats
    if stop_after == "synthesis-partial":
        return summary
    work.finish("synthesis")
    finalise(field, maps, work, output, config, overwrite)
    for line in summary.lines():
        echo(line)
    return summary


def _tiled(field, config: Config, model) -> bool:
    """Whether the run goes tile by tile: a capture larger than one tile, or a model fitted
    so (:class:`relume.tiled_model.TiledSuperresModel`)."""
    from relume.tiled_model import TiledSuperresModel

    if model is not None:
        return isinstance(model, TiledSuperresModel)
    return config.tiling.tiles_image(*field.shape[:2])


def _upsample_tiled(field, output, config, executor, progress, echo, stop_after, work,
                    summary, overwrite, model=None) -> RunSummary:
    """Stages 1-3 per spatial tile (:mod:`relume.tiling`), for a capture larger than one
    tile (or only the synthesis, per tile, of a tiled ``model``)."""
    from relume.dense_output import finalise_store
    from relume.tiling import DENSE_STORE, upsample_tiled

    lights = upsample_tiled(field, work, config, executor, summary, progress, echo, stop_after,
                            model=model)
    if lights is None:
        return summary
    finalise_store(field, lights, work, work.path / DENSE_STORE, output, config, overwrite)
    for line in summary.lines():
        echo(line)
    return summary


def _stage(work: WorkFolder, name: str, summary: RunSummary, echo, compute, load):
    start = time.perf_counter()
    if work.done(name):
        result = load()
        summary.resumed.append(name)
    else:
        result = compute()
        work.finish(name)
    summary.seconds[name] = time.perf_counter() - start
    echo(f"{name}: {summary.seconds[name]:.1f} s" + (" (resumed)" if name in summary.resumed else ""))
    return result


def _segment(field, config, executor, progress, work: WorkFolder):
    from relume.segmentation import segment_field
    from relume.segmentation_io import save_maps

    seg = segment_field(field, config, progress=progress, executor=executor)
    tmp = work.path / "segmentation.zarr.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    save_maps(field, seg, tmp)
    sync_tree(tmp)
    shutil.rmtree(work.path / "segmentation.zarr", ignore_errors=True)
    os.replace(tmp, work.path / "segmentation.zarr")
    return seg


def _load_segmentation(work: WorkFolder):
    from relume.segmentation_io import load_maps

    return load_maps(work.path / "segmentation.zarr")[1]


def _upsample_maps(field, seg, config, executor, progress, work: WorkFolder):
    from relume.upsampling import save_upsampled, upsample_segmentation

    maps = upsample_segmentation(field, seg, config, executor=executor, progress=progress)
    save_upsampled(maps, work.path / "maps.npz")
    return maps


def _load_maps(work: WorkFolder):
    from relume.upsampling import load_upsampled

    return load_upsampled(work.path / "maps.npz")


# ---------------------------------------------------------------------------------------------
# The bench's superres method: only the dense directions the test lights need
# ---------------------------------------------------------------------------------------------

def predict_superres(train: ReflectanceField, directions: np.ndarray,
                     config: Config | None = None, *, workers: int | None = None,
                     executor: Executor | None = None):
    """Predict images at ``directions`` from the upsampled field of ``train`` (paper sections
    4-6), with image-based priors when ``config.priors.enabled``: fits a
    :class:`relume.model.SuperresModel` and renders the directions with it (only the dense
    directions the queries need are synthesised, and the result equals the full upsampled
    field relit with ``linear``).

    ``workers`` overrides ``config.execution.workers``; ``executor`` runs the tasks
    (:mod:`relume.executor`; default one made from ``config.execution`` for this call).

    Returns ``(images (q, H, W, C), info)`` with the shares of pixels extrapolated and
    regularised over the synthesised images used (:meth:`SuperresModel.predict`).
    """
    from relume.model import SuperresModel

    config = config or Config()
    with open_executor(executor, config.execution, workers) as executor:
        return SuperresModel(config, executor).fit(train).predict(directions)
