"""``relume upsample``: the whole method as a product (paper sections 4-6).

Stages, each finished one kept in a work folder beside the output so a killed run resumes:

1. ``segmentation``: reference image, highlight layers by hole filling, shadow maps (section 4);
2. ``maps``: subdivision of the light mesh with level-set shadow blending and optical-flow
   highlight interpolation (section 5);
3. ``synthesis``: every synthesised direction reconstructed from the shadow maps, regularised
   with image-based priors, plus its highlight layer (section 6), streamed to disk one image
   at a time (the dense field is never held in memory).

The output is a capture in the formats the loader reads (default an RTI folder of EXR images
plus ``dirs.lp``) holding the measured images and the synthesised ones (``sr_00001.exr``...),
and ``field.json`` beside them: every direction marked measured or synthesised, the encoding,
the configuration and the hashes of the inputs. Timings go to the log only, so a rerun with the
same inputs and seed gives byte-identical files.

Resume (``resume=True``): the work folder ``.OUT.relume-work`` records the hash of the inputs,
the hash of the configuration (all of it but its ``execution`` section, which never changes a
byte) and :data:`METHOD_VERSION`; a resumed run reuses the finished stages and the synthesised
images already written, and refuses when any of them differs, so a resumed field never mixes
the results of two versions or two configurations.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path
from typing import Callable

import numpy as np

from relume.config import Config
from relume.errors import CaptureError
from relume.field import ReflectanceField
from relume.outputs import (check_output, remove_if_empty, remove_path, sync_tree, work_folder,
                            writing)
from relume.executor import Executor, SerialExecutor, open_executor

STAGES = ("segmentation", "maps", "synthesis")
FORMATS = {"exr": ".exr", "png16": ".png", "zarr": ".exr"}
#: Version of the method's results and of the work folder's layout. Bump it whenever a change
#: of the code changes a result byte for the same inputs and configuration (or the work
#: folder's files), so that ``--resume`` refuses a work folder of the old code.
#: 2: counter-based random numbers (issue 10), the configuration in sections.
METHOD_VERSION = 2


# ---------------------------------------------------------------------------------------------
# Hashes and the work folder
# ---------------------------------------------------------------------------------------------

def field_hash(field: ReflectanceField) -> str:
    """SHA-256 of what the method sees of a capture: the decoded images and the directions."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(field.directions, dtype=np.float64).tobytes())
    for image in field.images:
        digest.update(np.ascontiguousarray(image, dtype=np.float32).tobytes())
    return digest.hexdigest()


def file_hashes(field: ReflectanceField) -> dict[str, str]:
    """SHA-256 of the capture's source files (light file and images), where they exist (or
    those recorded in ``field.metadata["file_hashes"]``, as a model records them)."""
    if "file_hashes" in field.metadata:
        return dict(field.metadata["file_hashes"])
    source = field.metadata.get("source")
    if not source:
        return {}
    source = Path(source)
    folder = source.parent if source.is_file() else source
    out = {}
    for name in ([source.name] if source.is_file() else []) + list(field.names):
        path = folder / name
        if path.is_file():
            out[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def config_hash(config: Config) -> str:
    """SHA-256 of every setting that changes the output: the whole configuration but its
    ``execution`` section (the backend, worker count and start method never change a byte),
    and :data:`METHOD_VERSION`."""
    settings = {"method_version": METHOD_VERSION, "config": config.method_dict()}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


@dataclass
class WorkFolder:
    """The folder beside the output where finished stages are kept until the run completes."""

    path: Path
    state: dict = dataclass_field(default_factory=dict)

    @classmethod
    def for_output(cls, output: Path) -> "WorkFolder":
        return cls(work_folder(output))

    @property
    def temp(self) -> Path:
        """Where files are written before they are renamed into ``capture/`` (never swept into
        the result: a killed run's partial files stay here and are removed on resume)."""
        return self.path / "tmp"

    def open(self, inputs: str, settings: str, resume: bool) -> None:
        """Start fresh, or (``resume``) continue a run of the same inputs and settings by the
        same :data:`METHOD_VERSION`; anything else is a CaptureError naming the work folder."""
        state_file = self.path / "state.json"
        if resume and state_file.is_file():
            state = self._read_state(state_file)
            if state.get("method_version") != METHOD_VERSION:
                raise CaptureError(
                    f"cannot resume: the interrupted run was made by relume method version "
                    f"{state.get('method_version', 'before 2')}, this is version "
                    f"{METHOD_VERSION}, whose results differ", self.path,
                    fix="rerun without --resume to start over (the work folder is replaced)")
            if state.get("inputs") != inputs:
                raise CaptureError("cannot resume: the input capture changed since the interrupted "
                                   "run", self.path, fix="rerun without --resume to start over")
            if state.get("settings") != settings:
                raise CaptureError("cannot resume: the configuration changed since the interrupted "
                                   "run", self.path, fix="rerun without --resume, or with the "
                                                         "configuration of the first run")
            self.state = state
            self._remove_partial_files()
            return
        with writing(self.path):
            if self.path.exists():
                shutil.rmtree(self.path)
            (self.path / "capture").mkdir(parents=True)
        self.state = {"method_version": METHOD_VERSION, "inputs": inputs, "settings": settings,
                      "done": []}
        self.save()

    def _remove_partial_files(self) -> None:
        """Drop what a killed run was writing: its temporary files (and, from older versions,
        temporary files inside ``capture/``, whose names start with a dot)."""
        remove_path(self.temp)
        capture = self.path / "capture"
        if capture.is_dir():
            for entry in capture.iterdir():
                if entry.name.startswith("."):
                    remove_path(entry)

    def _read_state(self, state_file: Path) -> dict:
        """The state of an interrupted run, or a CaptureError when it cannot be read."""
        try:
            state = json.loads(state_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CaptureError(f"cannot resume: the state of the interrupted run cannot be read "
                               f"({error})", state_file,
                               fix="rerun without --resume to start over") from None
        if not isinstance(state, dict) or not isinstance(state.get("done"), list):
            raise CaptureError("cannot resume: the state of the interrupted run is not a relume "
                               "work-folder state", state_file,
                               fix="rerun without --resume to start over")
        return state

    def save(self) -> None:
        from relume.imageio import atomic_path

        with atomic_path(self.path / "state.json") as tmp:
            tmp.write_text(json.dumps(self.state, indent=2, sort_keys=True))

    def done(self, stage: str) -> bool:
        return stage in self.state["done"]

    def finish(self, stage: str) -> None:
        self.state["done"].append(stage)
        self.save()


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------

@dataclass
class RunSummary:
    """What a run did: counts and seconds per stage (for the log, never for the files)."""

    measured: int = 0
    synthesised: int = 0
    seconds: dict = dataclass_field(default_factory=dict)
    resumed: list = dataclass_field(default_factory=list)
    reports: int = 0
    flow_trust: float | None = None
    shadow_trust: float | None = None
    extrapolated_share: float = 0.0
    regularised_share: float = 0.0

    def lines(self) -> list[str]:
        out = [f"{self.measured} measured + {self.synthesised} synthesised directions"]
        for stage, seconds in self.seconds.items():
            note = " (resumed)" if stage in self.resumed else ""
            out.append(f"  {stage:<13}{seconds:8.1f} s{note}")
        if self.flow_trust is not None:
            out.append(f"  highlight flow trusted on {100 * self.flow_trust:.1f}% of the image "
                       f"(mean weight; the rest is cross-faded)")
        if self.shadow_trust is not None:
            out.append(f"  sharp shadow maps trusted on {100 * self.shadow_trust:.1f}% of the image "
                       f"(mean weight; the rest uses the paper's blurred maps)")
        out.append(f"  pixels extrapolated {100 * self.extrapolated_share:.2f}%, regularised by "
                   f"priors {100 * self.regularised_share:.2f}%")
        if self.reports:
            out.append(f"  {self.reports} edges lost a shadow in the level-set blend (paper 7.1); "
                       f"listed in field.json")
        return out


def upsample(field: ReflectanceField, output: str | Path, config: Config | None = None,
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
        6.2) and ``output.format`` (``exr`` linear float, ``png16`` sRGB 16-bit, or ``zarr``);
        the CLI's ``--levels``, ``--no-priors`` and ``--format`` override them
        (:meth:`relume.config.Config.with_overrides`).
    resume : continue an interrupted run of the same inputs and configuration.
    overwrite : replace an existing ``output`` (an empty folder is replaced without it).
    workers : workers for hole filling, map upsampling and synthesis (overrides
        ``config.execution.workers``).
    executor : runs those tasks (:mod:`relume.executor`); default one made from
        ``config.execution`` (and ``workers``) for this run.
    stop_after : stop after this stage (tests use it to simulate an interruption).
    model : a fitted :class:`relume.model.SuperresModel` of ``field`` under ``config``
        (:func:`upsample_model`): its segmentation and maps stand for the first two stages.
    """
    config = config or Config()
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
    validate_names(field.names, what="image name")  # they become file names in the output
    work = WorkFolder.for_output(output)
    work.open(field_hash(field), config_hash(config), resume)
    summary = RunSummary(measured=field.n)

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
    summary.flow_trust = _mean_or_none(maps.flow_trust)
    summary.shadow_trust = _mean_or_none(maps.shadow_trust)
    if stop_after == "maps":
        return summary
    start = time.perf_counter()
    stats = synthesise_all(field, seg, maps, work.path / "capture", config, executor, progress,
                           stop_after, temp_dir=work.temp)
    summary.seconds["synthesis"] = time.perf_counter() - start
    summary.extrapolated_share, summary.regularised_share = stats
    if stop_after == "synthesis-partial":
        return summary
    work.finish("synthesis")
    _finalise(field, maps, work, output, config, overwrite)
    for line in summary.lines():
        echo(line)
    return summary


def _mean_or_none(image: np.ndarray | None, digits: int | None = None) -> float | None:
    """Mean of an optional trust map (None stays None), rounded for files that must be
    byte-identical across reruns."""
    if image is None:
        return None
    mean = float(np.mean(image))
    return mean if digits is None else round(mean, digits)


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
    from relume.maps import save_maps
    from relume.segmentation import segment_field

    seg = segment_field(field, config, progress=progress, executor=executor)
    tmp = work.path / "segmentation.zarr.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    save_maps(field, seg, tmp)
    sync_tree(tmp)
    shutil.rmtree(work.path / "segmentation.zarr", ignore_errors=True)
    os.replace(tmp, work.path / "segmentation.zarr")
    return seg


def _load_segmentation(work: WorkFolder):
    from relume.maps import load_maps

    return load_maps(work.path / "segmentation.zarr")[1]


def _upsample_maps(field, seg, config, executor, progress, work: WorkFolder):
    from relume.upsampling import save_upsampled

    maps = upsample_segmentation(field, seg, config, executor, progress)
    save_upsampled(maps, work.path / "maps.npz")
    return maps


def upsample_segmentation(field: ReflectanceField, seg, config: Config,
                          executor: Executor | None = None, progress: bool = False):
    """Paper section 5 on a segmented field: the flow-trust map of the highlight layers (when
    ``config.flow.trust_check``), ``config.levels`` rounds of map upsampling, then the trust in
    sharp shadow maps for synthesis (when ``config.synthesis.sharp_shadow_check``); their
    tasks run on ``executor`` (serial when None)."""
    from relume.synthesis import measured_blurred_shadows, sharp_shadow_trust
    from relume.upsampling import highlight_flow_trust, upsample_maps

    flow, synthesis, level_sets = config.flow, config.synthesis, config.level_sets.options()
    trust = None
    if flow.trust_check:
        trust = highlight_flow_trust(
            field.directions, seg.diffuse, seg.highlight, full_sphere=field.full_sphere,
            flow_params=flow, sigma=flow.trust_sigma, sharpness=flow.trust_sharpness,
            margin=flow.trust_margin, evidence=flow.trust_evidence,
            min_opposition=flow.trust_min_opposition, t_range=flow.trust_t_range,
            executor=executor)
    maps = upsample_maps(field.directions, seg.lit, seg.highlight, levels=config.levels,
                         full_sphere=field.full_sphere, flow_params=flow,
                         levelset_params=level_sets, executor=executor, progress=progress,
                         flow_trust=trust)
    if synthesis.sharp_shadow_check:
        sbar = measured_blurred_shadows(maps, synthesis.shadow_blur_neighbours)
        maps.shadow_trust = sharp_shadow_trust(
            field.directions, seg.lit, seg.diffuse, sbar, full_sphere=field.full_sphere,
            sigma=synthesis.sharp_trust_sigma, sharpness=synthesis.sharp_trust_sharpness,
            margin=synthesis.sharp_trust_margin, evidence=synthesis.sharp_trust_evidence,
            t_range=synthesis.sharp_trust_t_range,
            min_opposition=synthesis.sharp_trust_min_opposition,
            reconstruct_options=synthesis.fit_options(), levelset_options=level_sets,
            executor=executor)
    return maps


def _load_maps(work: WorkFolder):
    from relume.upsampling import load_upsampled

    return load_upsampled(work.path / "maps.npz")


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
    write_image(path, image, encoding=inputs["encoding"], temp_dir=inputs["temp_dir"])
    return share


def synthesise_all(field, seg, maps, folder: Path, config: Config,
                   executor: Executor | None = None, progress: bool = False,
                   stop_after: str | None = None,
                   temp_dir: Path | None = None) -> tuple[float, float]:
    """Write every image of the dense field into ``folder`` that is not there yet, in
    ``config.output.format``: measured images as they are, synthesised ones by
    :func:`relume.synthesis.synthesise` (with priors when ``config.priors.enabled``), as the
    tasks of ``executor`` (serial when None). Returns the mean shares of extrapolated and
    regularised pixels of the images synthesised now.

    Each image is written in ``temp_dir`` (default the work folder of ``folder``), synced, then
    renamed into ``folder``, so ``folder`` only ever holds complete images."""
    from tqdm import tqdm

    from relume.imageio import write_image
    from relume.synthesis import measured_blurred_shadows

    suffix = FORMATS[config.output.format]
    encoding = _encoding(config)
    names = output_names(field, len(maps.directions) - field.n, suffix)
    temp_dir = Path(temp_dir) if temp_dir is not None else work_folder(folder)
    for i in range(field.n):
        if not (folder / names[i]).is_file():
            write_image(folder / names[i], field.images[i], encoding=encoding, temp_dir=temp_dir)
    todo = [k for k in range(field.n, len(maps.directions)) if not (folder / names[k]).is_file()]
    if stop_after == "synthesis-partial":
        todo = todo[: len(todo) // 2]
    if not todo:
        remove_if_empty(temp_dir)
        return 0.0, 0.0
    inputs = dict(folder=folder, names=names, maps=maps, diffuse=seg.diffuse, config=config,
                  encoding=encoding, temp_dir=temp_dir,
                  sbar=measured_blurred_shadows(maps, config.synthesis.shadow_blur_neighbours))
    bar = tqdm(total=len(todo), desc="synthesis", unit="img", leave=False,
               disable=None if progress else True)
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
        "highlight_flow_trust": _mean_or_none(maps.flow_trust, 6),
        "sharp_shadow_trust": _mean_or_none(maps.shadow_trust, 6),
        "edge_reports": [{"level": r.level, "ends": [int(e) for e in r.ends],
                          "direction": int(r.direction), "message": r.message} for r in maps.reports],
        "lights": lights,
    }


def disk_estimate(field: ReflectanceField, config: Config) -> tuple[int, str]:
    """An upper estimate of the disk space ``upsample`` needs, and what it counts: at most
    ``n * 4**levels`` directions (a subdivision round adds one direction per edge, and a
    triangulation has fewer than 3 edges per direction), each an uncompressed image (4 bytes a
    value for EXR, 2 for 16-bit PNG, twice for zarr, which is made from an EXR folder), plus the
    work folder's maps (about 4 bytes a pixel per direction and 8 a value per measured light)."""
    h, w, c = field.shape
    dense = field.n * 4 ** config.levels
    fmt = config.output.format
    image = h * w * c * (2 if fmt == "png16" else 4) + 4096
    images = dense * image * (2 if fmt == "zarr" else 1)
    work = dense * h * w * 4 + field.n * h * w * c * 8
    return images + work, (f"at most {dense} images of {w}x{h} as {fmt}, and the maps of the "
                           "work folder")


def _finalise(field, maps, work: WorkFolder, output: Path, config: Config, overwrite):
    from relume.capture import replace_directory, write_lp

    folder = work.path / "capture"
    names = output_names(field, len(maps.directions) - field.n, FORMATS[config.output.format])
    description = field_description(field, maps, config, names)
    write_lp(folder / "dirs.lp", names, maps.directions)
    (folder / "field.json").write_text(json.dumps(description, indent=1, sort_keys=True) + "\n")
    (folder / "relume.json").write_text(json.dumps(
        {"encoding": description["encoding"], "metadata": {"upsampled": True}}, indent=2,
        sort_keys=True) + "\n")
    if config.output.format == "zarr":
        _exr_folder_to_zarr(folder, output, overwrite)
    else:
        replace_directory(folder, output)
    shutil.rmtree(work.path, ignore_errors=True)


def _exr_folder_to_zarr(folder: Path, output: Path, overwrite: bool) -> None:
    """Stream an EXR capture folder into a zarr store, one image at a time."""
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
        images = root.create_array("images", shape=(len(entries),) + first.shape, dtype="float32",
                                   chunks=(1, min(256, first.shape[0]), min(256, first.shape[1]),
                                           first.shape[2]))
        for i, entry in enumerate(entries):
            images[i] = read_image(folder / entry.filename)[0]


# ---------------------------------------------------------------------------------------------
# The bench's superres method: only the dense directions the test lights need
# ---------------------------------------------------------------------------------------------

def predict_superres(train: ReflectanceField, directions: np.ndarray,
                     config: Config | None = None, workers: int | None = None,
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
