"""The ``relume`` command line: a thin layer over the Python API.

Every command validates its input completely before writing anything. Exit statuses: 2 for
what the user must fix (the capture, the configuration, an option, an output that cannot be
written), with one message naming the file, line or option and the fix; 1 for anything else,
which is a bug in relume, with the traceback; 130 when interrupted (Ctrl-C).
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import sys
import traceback
import warnings
from contextlib import contextmanager
from pathlib import Path

import click
import numpy as np

from relume.demo import DEMO
from relume.errors import OptionError, UserError
from relume.outputs import check_free_space, check_outputs

EXIT_BUG = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what shells report when the reader of a pipe left


def _show_warning(message, category, filename, lineno, file=None, line=None):
    click.echo(f"warning: {message}", err=True)


def handle_errors(command=None, *, interrupted: str = "interrupted: no file was left half-written"):
    """Report how a command failed, by exit status (module docstring).

    A :class:`~relume.errors.UserError` prints ``error: <message>`` and exits 2 (so do click's
    own usage errors); Ctrl-C prints ``interrupted`` and exits 130; any other exception is a bug:
    the traceback, a line saying so, exit 1. Use as ``@handle_errors`` or
    ``@handle_errors(interrupted="...")``.
    """
    if command is None:
        return functools.partial(handle_errors, interrupted=interrupted)

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        warnings.showwarning = _show_warning
        try:
            return command(*args, **kwargs)
        except (click.ClickException, click.exceptions.Exit, click.Abort):
            raise
        except UserError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except KeyboardInterrupt:
            click.echo(f"\n{interrupted}", err=True)
            sys.exit(EXIT_INTERRUPTED)
        except BrokenPipeError:
            # The reader of our standard output went away (``relume info CAP | head -2``):
            # nothing is wrong with the run, and nothing more can be printed to it.
            _silence_stdout()
            sys.exit(EXIT_BROKEN_PIPE)
        except Exception:
            click.echo(traceback.format_exc(), err=True, nl=False)
            click.echo(bug_report_line(), err=True)
            sys.exit(EXIT_BUG)
    return wrapper


def _silence_stdout() -> None:
    """Point standard output at /dev/null, so the interpreter's final flush of a closed pipe
    does not print a second error."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def bug_report_line() -> str:
    """The last line printed for an unexpected exception."""
    from relume import __version__

    return (f"This is a bug in relume {__version__}, not a problem with your input: please report "
            "it with the command you ran and this traceback.")


def method_options(command):
    """``--levels``, ``--no-priors`` and ``--config``: the configuration of the method and the
    two overrides every command that fits it shares (``relume fit``, ``relume upsample``)."""
    options = [
        click.option("--levels", type=int, default=None,
                     help="Subdivision rounds (overrides the configuration's levels; default 2)."),
        click.option("--no-priors", is_flag=True,
                     help="Without the image-based priors (section 6.2; priors.enabled false)."),
        click.option("--config", "config_file", type=click.Path(), default=None,
                     help="Configuration JSON (sections as in relume.config; missing keys keep "
                          "the paper's defaults)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def execution_options(command):
    """``--workers``, ``--executor``, ``--start-method`` and ``--scheduler``: they override the
    configuration's ``execution`` section (:mod:`relume.executor`) and never change a result
    byte."""
    options = [
        click.option("--workers", type=click.IntRange(min=1), default=None,
                     help="Workers, at least 1 (default: the configuration's execution.workers, "
                          "all cores)."),
        click.option("--executor", "backend",
                     type=click.Choice(["serial", "thread", "process", "dask"]),
                     default=None, help="Where tasks run (default: execution.backend, process; "
                                        "dask: dask's local scheduler, or --scheduler)."),
        click.option("--start-method", type=click.Choice(["auto", "spawn", "fork", "forkserver"]),
                     default=None, help="How worker processes start (default: "
                                        "execution.start_method, auto: fork on Linux, else "
                                        "spawn)."),
        click.option("--scheduler", metavar="ADDRESS", default=None,
                     help="Run the tasks on the dask.distributed cluster whose scheduler is at "
                          "ADDRESS (e.g. tcp://host:8786; implies --executor dask; needs "
                          "pip install 'relume[cluster]'), or on dask's local 'threads' or "
                          "'processes' scheduler (default: execution.scheduler)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def executor_for(config, workers, backend, start_method, scheduler=None):
    """The executor of ``config.execution`` with the command-line overrides applied (a
    ``--scheduler`` alone implies ``--executor dask``)."""
    import dataclasses

    from relume.executor import executor_from_config

    if scheduler is not None and backend is None:
        backend = "dask"
    overrides = {key: value for key, value in (("workers", workers), ("backend", backend),
                                               ("start_method", start_method),
                                               ("scheduler", scheduler))
                 if value is not None}
    return executor_from_config(dataclasses.replace(config.execution, **overrides))


def load_options(command):
    """The options every command that reads a capture shares."""
    options = [
        click.option("--encoding", default=None,
                     help="Encoding of 8/16-bit images: srgb (default), linear or gamma:G."),
        click.option("--scale", type=float, default=None, help="Resize factor applied on load."),
        click.option("--crop", default=None, metavar="X,Y,W,H", help="Crop rectangle applied on load."),
        click.option("--full-sphere", is_flag=True,
                     help="Accept lights below the horizon (light stages)."),
        click.option("--folder-order", is_flag=True,
                     help="Match images to lights by folder order instead of by name."),
        click.option("--flip-y", is_flag=True,
                     help="Negate y of photometric-stereo light directions."),
        click.option("--allow-corrupt", is_flag=True,
                     help="Use JPEGs whose decoder reports corrupt data (with a warning)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _load(path, encoding, scale, crop, full_sphere, folder_order, flip_y, allow_corrupt=False,
          progress=True, command="load"):
    """Load a capture with the shared options; ``command`` picks the working-set factor of the
    memory estimate (:data:`relume.memory.WORKING_SET_FACTORS`)."""
    from relume.capture import load
    from relume.memory import WORKING_SET_FACTORS

    field = load(path, encoding=encoding, scale=scale, crop=crop, full_sphere=full_sphere,
                 folder_order=folder_order, flip_y=flip_y, progress=progress,
                 allow_corrupt=allow_corrupt, memory_factor=WORKING_SET_FACTORS[command])
    echo_memory_estimate(field, WORKING_SET_FACTORS[command])
    return field


#: Working sets smaller than this are not worth a line.
MEMORY_LINE_BYTES = 256 * 2 ** 20


def echo_memory_estimate(field, factor: float) -> None:
    """Say before the work starts how much memory the command will need (issue 14, item 5),
    when it is more than :data:`MEMORY_LINE_BYTES`."""
    from relume.memory import GIB, available_bytes, field_bytes

    need = field_bytes(field.n, *field.shape) * factor
    if need < MEMORY_LINE_BYTES:
        return
    available = available_bytes()
    click.echo(f"memory: about {need / GIB:.1f} GiB for this command ({field.n} images of "
               f"{field.shape[1]}x{field.shape[0]}, x{factor:g} working set)"
               + (f", {available / GIB:.1f} GiB available" if available else ""), err=True)


def parse_vector(text: str, what: str = "--light") -> np.ndarray:
    """``"X,Y,Z"`` to a unit vector (OptionError with the fix otherwise)."""
    try:
        vector = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        vector = np.zeros(0)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)) or np.linalg.norm(vector) == 0:
        raise OptionError(f"{what} {text!r} is not a direction X,Y,Z (e.g. {what} 0.3,0.2,0.93)")
    return vector / np.linalg.norm(vector)


@click.group()
@click.version_option(package_name="relume")
def main():
    """relume: superresolution reflectance fields - relight RTI captures at unseen light
    directions."""


@main.command()
@click.argument("capture", type=click.Path())
@load_options
@click.option("--plot", type=click.Path(), default=None, help="Write a polar plot of the directions (PNG).")
@click.option("--overwrite", is_flag=True, help="Replace the --plot file if it exists.")
@handle_errors
def info(capture, plot, overwrite, **load_kw):
    """Print what a capture holds: count, size, encoding, and a plot of its light directions."""
    from relume.imageio import atomic_path
    from relume.outputs import writing
    from relume.sphere import plot_directions

    if plot:
        check_outputs(files=[plot], inputs={"capture": capture}, overwrite=overwrite)
    field = _load(capture, command="info", **load_kw)
    click.echo(describe_field(field))
    click.echo(ascii_direction_plot(field.directions))
    if plot:
        with writing(plot):
            Path(plot).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(plot) as tmp:
            plot_directions(field.directions, path=tmp, title=Path(capture).name)
        click.echo(f"direction plot written to {plot}")


def describe_field(field) -> str:
    """A few lines that summarise a field for ``relume info``."""
    from relume.sphere import nearest_directions

    h, w, c = field.shape
    elevation = np.degrees(np.arcsin(np.clip(field.directions[:, 2], -1, 1)))
    spacing = "-"
    if field.n > 1:
        dist, _ = nearest_directions(field.directions, field.directions, 2)
        spacing = f"{np.degrees(np.median(dist[:, 1])):.1f} deg (median nearest neighbour)"
    lines = [
        f"source      {field.metadata.get('source', '-')}",
        f"lights      {field.n}",
        f"size        {w} x {h}, {c} channel(s), {field.metadata.get('bit_depth', '?')}-bit files",
        f"encoding    {field.metadata.get('encoding', '?')} (decoded to linear float32)",
        f"elevation   {elevation.min():.1f} .. {elevation.max():.1f} deg",
        f"spacing     {spacing}",
        f"hemisphere  {'full sphere' if field.full_sphere else 'upper (dome)'}",
        f"mask        {'yes' if field.mask is not None else 'no'}",
        f"radiance    min {field.images.min():.4g}, max {field.images.max():.4g}",
    ]
    notes = field.metadata.get("notes") or []
    lines += [f"note        {n}" for n in notes[:5]]
    return "\n".join(lines)


def ascii_direction_plot(directions: np.ndarray, radius: int = 10) -> str:
    """The light directions seen from above (x right, y up), orthographic, as text:
    ``o`` a light, ``.`` the horizon circle, ``+`` the zenith."""
    size = 2 * radius + 1
    grid = [[" "] * (2 * size) for _ in range(size)]
    for angle in np.linspace(0, 2 * np.pi, 120, endpoint=False):
        col, row = _grid_cell(np.cos(angle), np.sin(angle), radius)
        grid[row][col] = "."
    col, row = _grid_cell(0.0, 0.0, radius)
    grid[row][col] = "+"
    for x, y, z in directions:
        col, row = _grid_cell(x, y, radius)
        grid[row][col] = "o" if z > 0 else "x"
    return "\n".join("".join(r).rstrip() for r in grid)


def _grid_cell(x: float, y: float, radius: int) -> tuple[int, int]:
    col = int(round((x + 1) * radius * 2))
    row = int(round((1 - y) * radius))
    return min(max(col, 0), 4 * radius + 1), min(max(row, 0), 2 * radius)


@main.command()
@click.argument("source", type=click.Path())
@click.argument("destination", type=click.Path())
@load_options
@click.option("--format", "fmt", type=click.Choice(["exr", "png16", "tiff", "jpg", "zarr"]),
              default="exr", show_default=True, help="Output format.")
@click.option("--out-encoding", default="srgb", show_default=True,
              help="Encoding of png16/jpg output.")
@click.option("--overwrite", is_flag=True,
              help="Replace DESTINATION if it exists (an empty folder needs no --overwrite).")
@handle_errors
def convert(source, destination, fmt, out_encoding, overwrite, **load_kw):
    """Convert a capture between RTI folders (EXR, 16-bit PNG, TIFF, JPEG) and zarr stores."""
    from relume.capture import save

    check_outputs(folders=[destination], inputs={"SOURCE": source}, overwrite=overwrite)
    field = _load(source, command="convert", **load_kw)
    check_free_space(destination, written_bytes(field, BYTES_PER_VALUE[fmt]),
                     f"{field.n} images of {field.shape[1]}x{field.shape[0]} as {fmt}")
    save(field, destination, format=fmt, encoding=out_encoding, overwrite=overwrite, progress=True)
    click.echo(f"wrote {field.n} images to {destination} ({fmt})")


@main.command()
@click.argument("capture", metavar="MODEL|CAPTURE", type=click.Path())
@load_options
@click.option("--light", default="0,0,1", show_default=True, metavar="X,Y,Z",
              help="Light direction (or the centre of the area light).")
@click.option("--area-radius", type=float, default=None, metavar="DEG",
              help="Disc area light of this angular radius around --light.")
@click.option("--envmap", type=click.Path(), default=None, help="Lat-long HDR environment map.")
@click.option("--rotate", type=float, default=0.0, metavar="DEG",
              help="Turn the environment map counter-clockwise about +z.")
@click.option("--method", default=None,
              help="Relighting model of a capture: nearest, linear (default), ptm, hsh2, hsh3, "
                   "rbf, or superres (fitted on the fly; a MODEL is always superres).")
@click.option("--config", "config_file", type=click.Path(), default=None,
              help="Configuration JSON of --method superres (sections as in relume.config).")
@click.option("--exposure", type=float, default=0.0, metavar="EV", help="Exposure in stops.")
@click.option("-o", "--output", required=True, type=click.Path(), help="OUT.png, OUT.exr or OUT.jpg")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT and its OUT.json if they exist.")
@handle_errors
def relight(capture, light, area_radius, envmap, rotate, method, config_file, exposure, output,
            overwrite, **load_kw):
    """Render a MODEL (from 'relume fit') or a CAPTURE under a point light, a disc area light
    or an environment map."""
    from relume import relight as relighting
    from relume.imageio import read_envmap, write_image

    suffix = Path(output).suffix.lower()
    if suffix not in (".png", ".exr", ".jpg", ".jpeg", ".tif", ".tiff"):
        raise OptionError(f"-o {output!r} must end in .png, .exr, .jpg or .tif (e.g. -o relit.png)")
    if area_radius is not None and envmap is not None:
        raise OptionError("choose either --area-radius or --envmap, not both (e.g. --light "
                          "0,0,1 --area-radius 10)")
    if area_radius is not None and not 0 < area_radius <= 90:
        raise OptionError(f"--area-radius {area_radius} must be in (0, 90] degrees (e.g. "
                          "--area-radius 10)")
    check_number("--exposure", exposure, "--exposure 1.5", -MAX_EXPOSURE_EV, MAX_EXPOSURE_EV)
    check_number("--rotate", rotate, "--rotate 90")
    rotate = math.fmod(rotate, 360.0) % 360.0
    check_outputs(files=[output, Path(output).with_suffix(".json")],
                  inputs={"capture": capture, "--envmap": envmap}, overwrite=overwrite)
    direction = parse_vector(light)
    environment = read_envmap(envmap) if envmap else None
    model, method, config = relight_model(capture, method, config_file, load_kw)
    if environment is None and direction[2] <= 0 and not model.full_sphere:
        raise OptionError(f"--light {light!r} is at or below the horizon (z <= 0), where the "
                          "capture has no lights: the image would be black (e.g. --light "
                          "0.3,0.2,0.93; a light stage's capture needs --full-sphere)")
    if environment is not None:
        image = relighting.render_envmap(model, environment, rotate_deg=rotate)
    elif area_radius is not None:
        image = relighting.render_disc(model, direction, area_radius)
    else:
        image = relighting.render_point(model, direction)
    image = image * np.float32(2.0 ** exposure)
    write_image(output, image)
    _write_sidecar(output, {"command": "relight", "capture": str(capture), "method": method,
                            "light": direction.tolist(), "area_radius_deg": area_radius,
                            "envmap": envmap, "rotate_deg": rotate, "exposure_ev": exposure,
                            "load": {k: v for k, v in load_kw.items()}}, config)
    click.echo(f"wrote {output}")


def relight_model(source, method: str | None, config_file, load_kw: dict):
    """``(model, method, config)`` for ``relume relight``: a model folder is loaded (it is
    superres); a capture is loaded and fitted with ``method`` (default linear; superres with
    ``config_file``)."""
    from relume import relight as relighting
    from relume.config import Config
    from relume.model import is_model, load_model

    if is_model(source):
        if method not in (None, "superres"):
            raise OptionError(f"--method {method!r}: {source} is a superres model; relight a "
                              "capture for other methods (e.g. --method linear CAPTURE)")
        model = load_model(source)
        return model, "superres", model.config
    method = method or "linear"
    if method not in CONFIGURED_METHODS and config_file is not None:
        raise OptionError(f"--config applies to --method {', '.join(CONFIGURED_METHODS)} only "
                          "(e.g. --method superres --config config.json)")
    config = Config.from_file(config_file) if config_file else Config()
    if method not in relighting.METHODS:
        relighting.fit(None, method)  # the OptionError naming the known methods
    field = _load_for_relight(source, [method], load_kw)
    return fit_method(field, method, config), method, \
        config if method in CONFIGURED_METHODS else None


def _load_for_relight(source, methods: list[str], load_kw: dict):
    """The capture of ``relume relight`` and ``relume sweep``: a zarr store (a dense field of
    ``relume upsample``) relit only by methods that read the images a light needs
    (:data:`relume.relight.STREAMING_METHODS`) stays on disk; any other capture is loaded
    (with the memory estimate of ``upsample`` when superres is among ``methods``)."""
    from relume.capture import load_zarr
    from relume.relight import STREAMING_METHODS

    if all(m in STREAMING_METHODS for m in methods) and (Path(source) / "zarr.json").is_file():
        return load_zarr(Path(source), lazy=True, full_sphere=load_kw["full_sphere"])
    return _load(source, command="upsample" if "superres" in methods else "relight", **load_kw)


def fit_method(field, method: str, config):
    """``method`` fitted to ``field``, with ``config`` where the method reads one."""
    from relume import relight as relighting

    if method == "superres":
        return relighting.fit(field, "superres", config=config, progress=True)
    if method in CONFIGURED_METHODS:
        return relighting.fit(field, method, config=config)
    return relighting.fit(field, method)


#: Relighting methods that read a configuration (the others have no settings).
CONFIGURED_METHODS = ("superres", "guided", "mixed")


@main.command()
@click.argument("source", metavar="MODEL|CAPTURE", type=click.Path())
@load_options
@click.option("-o", "--output", required=True, type=click.Path(), help="The video (OUT.mp4).")
@click.option("--elevation", type=float, default=30.0, show_default=True, metavar="DEG",
              help="Elevation of the circling light above the horizon, in (0, 90].")
@click.option("--frames", type=int, default=120, show_default=True,
              help="Frames of one turn (azimuth 0..360).")
@click.option("--method", default="superres", show_default=True,
              help="Relighting method of a capture: superres, nearest, linear, ptm, hsh2, hsh3, "
                   "rbf.")
@click.option("--compare", default=None, metavar="METHOD",
              help="A second method shown beside it, each panel labelled.")
@click.option("--gif", is_flag=True, help="Also write a small preview OUT.gif.")
@click.option("--config", "config_file", type=click.Path(), default=None,
              help="Configuration JSON of superres (sections as in relume.config).")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT (and OUT.gif) if they exist.")
@handle_errors
def sweep(source, output, elevation, frames, method, compare, gif, config_file, overwrite,
          **load_kw):
    """A video of a light circling the object at one elevation, optionally beside another
    method."""
    from relume.config import DEFAULTS
    from relume.sweep import (circle_directions, frames_at_once, render_sweep, write_gif,
                              write_video)

    if Path(output).suffix.lower() != ".mp4":
        raise OptionError(f"-o {output!r} must end in .mp4 (e.g. -o sweep.mp4)")
    check_number("--elevation", elevation, "--elevation 30")
    if not 0 < elevation <= 90:
        raise OptionError(f"--elevation {elevation} must be in (0, 90] degrees (e.g. "
                          "--elevation 30)")
    if frames < 2:
        raise OptionError(f"--frames {frames} must be at least 2 (e.g. --frames 120)")
    methods = [method] + ([compare] if compare else [])
    for option, name in zip(("--method", "--compare"), methods):
        check_sweep_method(option, name)
    outputs = [Path(output)] + ([Path(output).with_suffix(".gif")] if gif else [])
    check_outputs(files=outputs, inputs={"source": source, "--config": config_file},
                  overwrite=overwrite)
    models = sweep_models(source, methods, config_file, load_kw)
    superres = models.get("superres")
    budget = (superres.config if superres is not None else DEFAULTS).execution.sweep_memory
    block = frames_at_once(next(iter(models.values())).shape, len(models), budget)
    video = render_sweep(models, circle_directions(elevation, frames), progress=True,
                         frames_at_once=block)
    write_video(video, output)
    if gif:
        write_gif(video, outputs[1])
    click.echo("wrote " + " and ".join(str(p) for p in outputs))


def check_sweep_method(option: str, name: str) -> None:
    """A sweep's method must be one of :data:`relume.relight.METHODS`."""
    from relume.relight import METHODS

    if name not in METHODS:
        raise OptionError(f"{option} {name!r}: unknown relighting method; known: "
                          f"{', '.join(METHODS)} (e.g. {option} linear)")


def sweep_models(source, methods: list[str], config_file, load_kw: dict) -> dict:
    """The models of ``relume sweep`` by method: a model folder is the superres model (and its
    measured images are what another method is fitted to); a capture is fitted with each
    method (superres with the configuration of ``config_file``)."""
    from relume import relight as relighting
    from relume.config import Config
    from relume.model import is_model, load_model

    if is_model(source):
        if methods[0] != "superres":
            raise OptionError(f"--method {methods[0]!r}: {source} is a superres model; sweep a "
                              "capture for other methods (e.g. --method linear CAPTURE)")
        if config_file is not None:
            raise OptionError(f"--config: {source} is a model, fitted with the configuration it "
                              "keeps; give a capture to fit with another (e.g. relume sweep "
                              "CAPTURE --config config.json)")
        model = load_model(source)
        field, models = model.measured_field(), {"superres": model}
    else:
        field, models = _load_for_relight(source, methods, load_kw), {}
    config = Config.from_file(config_file) if config_file else Config()
    for name in methods:
        if name not in models:
            params = {"config": config, "progress": True} if name == "superres" else {}
            models[name] = relighting.fit(field, name, **params)
    return models


MAX_EXPOSURE_EV = 20.0  # 2**20: beyond it every pixel is black or white


def check_number(option: str, value: float, example: str, low: float = -math.inf,
                 high: float = math.inf) -> None:
    """A float option must be finite and in [low, high] (NaN, like 1e999, is refused)."""
    if not (math.isfinite(value) and low <= value <= high):
        bounds = f" in [{low:g}, {high:g}]" if math.isfinite(low) else ""
        raise OptionError(f"{option} {value} must be a finite number{bounds} (e.g. {example})")


def _write_sidecar(output: str | Path, settings: dict, config=None) -> None:
    """The settings that produced ``output``, as JSON next to it (``OUT.json``), with the
    configuration of the method (the defaults when None)."""
    from relume.config import Config
    from relume.imageio import atomic_path

    path = Path(output).with_suffix(".json")
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**settings, "config": (config or Config()).to_dict()},
                                  indent=2, sort_keys=True) + "\n")


@main.command()
@click.argument("capture", type=click.Path())
@load_options
@click.option("--test", "test_capture", type=click.Path(), default=None,
              help="Capture of held-out lights to predict.")
@click.option("--holdout", type=int, default=None, metavar="K",
              help="Hold out the lights of CAPTURE with index i %% K == 0 instead of --test.")
@click.option("--methods", default="nearest,linear,ptm,hsh2,hsh3,rbf", show_default=True)
@click.option("--path", "is_path", is_flag=True,
              help="The test directions are a light path in order: report temporal error.")
@click.option("--json", "json_path", type=click.Path(), default=None, help="Write the results as JSON.")
@click.option("--figures", type=click.Path(), default=None,
              help="Write an error-map figure (error_maps.png) into this folder.")
@click.option("--allow-overlap", is_flag=True,
              help="Score test directions within 0.5 deg of a training direction (reported).")
@click.option("--overwrite", is_flag=True, help="Replace the --json file and the figure if they exist.")
@handle_errors
def evaluate(capture, test_capture, holdout, methods, is_path, json_path, figures, allow_overlap,
             overwrite, **load_kw):
    """Fit methods on CAPTURE and measure them on held-out light directions."""
    from relume import evaluate as bench

    names = bench.parse_methods(methods)
    if (test_capture is None) == (holdout is None):
        raise OptionError("give exactly one of --test TESTCAPTURE or --holdout K (e.g. --holdout 4)")
    check_outputs(files=[json_path, Path(figures) / bench.ERROR_FIGURE if figures else None],
                  inputs={"capture": capture, "--test": test_capture}, overwrite=overwrite)
    if holdout is not None and holdout < 2:
        raise OptionError(f"--holdout {holdout}: holding out every K-th light needs K >= 2 "
                          "(e.g. --holdout 4)")
    field = _load(capture, command="evaluate", **load_kw)
    if holdout is not None:
        train, test = field.holdout(holdout)
    else:
        train, test = field, _load(test_capture, command="evaluate", **load_kw)
    report = bench.evaluate(train, test, names, path=is_path, figures=figures, progress=True,
                            allow_overlap=allow_overlap)
    click.echo(f"{train.n} training lights, {test.n} test lights")
    click.echo(bench.format_table(report))
    if json_path:
        bench.write_json(report, json_path)
        click.echo(f"results written to {json_path}")


@main.command()
@click.argument("capture", type=click.Path())
@load_options
@click.option("-o", "--output", required=True, type=click.Path(), help="Output folder.")
@click.option("--config", "config_file", type=click.Path(), default=None,
              help="Configuration JSON (sections as in relume.config, e.g. "
                   '{"segmentation": {"f_highlight": 4}}); missing keys keep the paper\'s '
                   "defaults.")
@execution_options
@click.option("--overwrite", is_flag=True,
              help="Replace OUTPUT if it exists (an empty folder needs no --overwrite).")
@click.option("--strip", default=None, metavar="I,J",
              help="Also write OUTPUT/strip.png: synthesised S and H maps along the edge between "
                   "lights I and J (1-based, as in the light file).")
@click.option("--strip-levels", type=click.IntRange(0, 6), default=3, show_default=True,
              help="Recursive midpoint levels along the strip (2**L + 1 maps).")
@handle_errors
def segment(capture, output, config_file, workers, backend, start_method, scheduler, overwrite,
            strip, strip_levels, **load_kw):
    """Segment CAPTURE into highlights and shadows (paper section 4) and write the maps."""
    import time

    from relume.config import Config
    from relume.figures import describe
    from relume.segmentation import segment_field
    from relume.segmentation_io import write_segmentation

    check_outputs(folders=[output], inputs={"capture": capture, "--config": config_file},
                  overwrite=overwrite)
    config = Config.from_file(config_file) if config_file else Config()
    field = _load(capture, command="segment", **load_kw)
    check_free_space(output, segmentation_bytes(field), f"the maps of {field.n} images")
    ends = parse_strip(strip, field.n) if strip else None
    start = time.perf_counter()
    with executor_for(config, workers, backend, start_method, scheduler) as executor:
        seg = segment_field(field, config, progress=True, executor=executor)
    click.echo(f"segmented {field.n} images in {time.perf_counter() - start:.1f} s", err=True)
    click.echo(describe(seg, field))
    write_segmentation(field, seg, output, config=config, overwrite=overwrite)
    click.echo(f"wrote {output}/ (reference.exr, highlight_mask/, shadow/, diffuse/, highlight/, "
               f"maps.zarr, montage.png)")
    if ends is not None:
        write_edge_strip(field, seg, ends, strip_levels, Path(output) / "strip.png", config)


@main.command("normals")
@click.argument("capture", type=click.Path())
@load_options
@click.option("-o", "--output", required=True, type=click.Path(), help="Output folder.")
@click.option("--config", "config_file", type=click.Path(), default=None,
              help="Configuration JSON (sections as in relume.config, e.g. "
                   '{"normals": {"max_rounds": 1}}); missing keys keep the defaults.')
@click.option("--overwrite", is_flag=True,
              help="Replace OUTPUT if it exists (an empty folder needs no --overwrite).")
@handle_errors
def normals_command(capture, output, config_file, overwrite, **load_kw):
    """Normals, albedo and confidence of CAPTURE by robust photometric stereo, with shadow
    labels from shading (relume.normals): writes normals.png (16-bit, (n+1)/2, OpenGL: green
    up), normals.exr, albedo.png, albedo.exr, confidence.png and normals.json into OUTPUT."""
    import time

    from relume.config import Config
    from relume.normals import estimate_normals, write_normals

    check_outputs(folders=[output], inputs={"capture": capture, "--config": config_file},
                  overwrite=overwrite)
    config = Config.from_file(config_file) if config_file else Config()
    field = _load(capture, command="segment", **load_kw)
    h, w, c = field.shape
    check_free_space(output, h * w * (3 * 2 + 3 * 4 + c * (2 + 4) + 2) + 6 * 4096,
                     f"the normal, albedo and confidence maps of {w}x{h}")
    start = time.perf_counter()
    result, labels = estimate_normals(field, config=config, progress=True,
                                      echo=lambda line: click.echo(line, err=True))
    seconds = time.perf_counter() - start
    click.echo(f"normals of {field.n} images in {seconds:.1f} s: {result.rounds} round(s), mean "
               f"confidence {float(result.confidence.mean()):.2f}", err=True)
    # no timing in normals.json: a rerun with the same inputs writes the same bytes
    write_normals(result, labels, output, config,
                  extra={"capture": str(capture), "lights": field.n})
    click.echo(f"wrote {output}/ (normals.png, normals.exr, albedo.png, albedo.exr, "
               "confidence.png, normals.json)")


@main.command("view")
@click.argument("source", metavar="MODEL|EXPORT", type=click.Path())
@click.option("--port", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Port on 127.0.0.1 (0: a free one).")
@click.option("-o", "--output", type=click.Path(), default=None,
              help="A MODEL is exported here first (default: a temporary folder, removed when "
                   "the viewer stops).")
@click.option("--compare", default=None, metavar="METHOD",
              help="A MODEL's measured lights fitted with METHOD beside it (e.g. linear).")
@click.option("--envmap", type=click.Path(), default=None,
              help="A lat-long HDR environment map the viewer of a MODEL offers.")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@handle_errors(interrupted="stopped the viewer")
def view_command(source, port, output, compare, envmap, overwrite):
    """Serve the web viewer of an EXPORT (a folder with viewer.json, as 'relume export --to
    openlime' writes) or of a MODEL (exported first) on 127.0.0.1 only, and print its URL;
    Ctrl-C stops it."""
    import tempfile

    from relume.export.viewer import serve
    from relume.model import is_model

    if not is_model(source):
        if output or compare or envmap:
            raise OptionError("-o, --compare and --envmap apply to a MODEL; an EXPORT is served "
                              "as it is")
        return serve_until_stopped(serve, viewer_folder_of(source), port)
    with tempfile.TemporaryDirectory(prefix="relume-view-") as scratch:
        folder = output or Path(scratch) / "export"
        export_for_viewing(source, folder, compare, envmap, overwrite)
        serve_until_stopped(serve, folder, port)


def serve_until_stopped(serve, folder, port: int) -> None:
    """Serve ``folder`` and wait for Ctrl-C."""
    server = serve(folder, port=port, echo=click.echo)
    try:
        server.wait()
    finally:
        server.close()


def export_for_viewing(model_folder, folder, compare: str | None, envmap, overwrite: bool
                       ) -> None:
    """``relume export MODEL --to openlime`` with the model's own settings, for the viewer."""
    from relume.export import export
    from relume.imageio import read_envmap

    check_outputs(folders=[folder], inputs={"model": model_folder, "--envmap": envmap},
                  overwrite=overwrite)
    model, field, config = export_models(model_folder, "superres", None, {})
    other = fit_method(field, compare, config) if compare else None
    report = export(model, "openlime", folder, config, overwrite=overwrite, progress=True,
                    normals=estimate_unit_normals(field, config, model), compare=other,
                    envmap=read_envmap(envmap) if envmap else None)
    click.echo(f"exported {model_folder} to {folder} ({report.bytes / 1e6:.2f} MB)", err=True)


def viewer_folder_of(source) -> Path:
    """The export folder whose viewer ``relume view SOURCE`` serves: SOURCE itself when it holds
    a viewer.json (else a UserError saying so)."""
    from relume.export.viewer import check_viewer_folder

    return check_viewer_folder(source)


#: Bytes per pixel value of each output format (uncompressed; compressed formats take less).
BYTES_PER_VALUE = {"exr": 4, "tiff": 4, "zarr": 4, "png16": 2, "jpg": 1}


def written_bytes(field, bytes_per_value: int) -> int:
    """The uncompressed size of every image of ``field`` at ``bytes_per_value``, plus 4 KiB of
    headers each: an upper estimate for the free-space check
    (:func:`relume.outputs.check_free_space`)."""
    h, w, c = field.shape
    return field.n * (h * w * c * bytes_per_value + 4096)


def segmentation_bytes(field) -> int:
    """An upper estimate of what ``relume segment`` writes: per light a diffuse and a highlight
    EXR, two 8-bit masks, and the same again in ``maps.zarr``."""
    h, w, c = field.shape
    return 2 * field.n * (h * w * (2 * 4 * c + 2) + 4 * 4096)


def parse_strip(text: str, n: int) -> tuple[int, int]:
    """``"I,J"`` (1-based light numbers) to 0-based indices, checked."""
    try:
        i, j = (int(v) for v in text.split(","))
    except ValueError:
        raise OptionError(f"--strip {text!r} must be two light numbers I,J (e.g. --strip 3,7)") from None
    if not (1 <= i <= n and 1 <= j <= n) or i == j:
        raise OptionError(f"--strip {text!r}: light numbers must differ and lie in 1..{n} "
                          f"(e.g. --strip 1,{n})")
    return i - 1, j - 1


def write_edge_strip(field, seg, ends: tuple[int, int], levels: int, path: Path,
                     config=None) -> None:
    """Synthesise and draw the maps along one edge (paper section 5) with the flow and level-set
    settings of ``config`` (default the paper's)."""
    from relume.config import DEFAULTS
    from relume.figures import write_strip
    from relume.sphere import angle_between
    from relume.upsampling import edge_strip

    config = config or DEFAULTS
    a, b = ends
    t, lit, high, warnings_ = edge_strip(seg.lit[a], seg.lit[b], seg.highlight[a], seg.highlight[b],
                                         levels=levels, flow_params=config.flow,
                                         levelset_params=config.level_sets.options())
    angle = float(np.degrees(angle_between(field.directions[a], field.directions[b])))
    write_strip(path, t, lit, high, title=f"{field.names[a]} -> {field.names[b]} ({angle:.1f} deg apart)")
    for text in warnings_:
        click.echo(f"warning: strip {text}", err=True)
    click.echo(f"wrote {path}")


@main.command("export")
@click.argument("source", metavar="MODEL|CAPTURE", type=click.Path())
@load_options
@click.option("--to", "to", type=click.Choice(["openlime", "ptm", "rti"]), required=True,
              help="openlime: a Relight/OpenLIME web folder (info.json, plane_N.jpg) with a "
                   "viewer; ptm: RTIViewer PTM_1.2 (LRGB); rti: RTIViewer HSH (.rti).")
@click.option("-o", "--output", required=True, type=click.Path(),
              help="The folder (openlime) or file (OUT.ptm, OUT.rti) to write.")
@click.option("--method", default=None,
              help="Relighting model of a CAPTURE (default superres; a MODEL is superres).")
@click.option("--config", "config_file", type=click.Path(), default=None,
              help="Configuration JSON (its export section and the method's settings).")
@click.option("--resolution", type=int, default=None,
              help="Octahedral grid of light directions per side (export.resolution; 16).")
@click.option("--planes", type=int, default=None,
              help="PCA coefficient planes, a multiple of 3 (export.planes; 18).")
@click.option("--quality", type=int, default=None, help="JPEG quality (export.quality; 95).")
@click.option("--deepzoom", is_flag=True, help="Also write deepzoom tiles (export.deepzoom).")
@click.option("--compare", default=None, metavar="METHOD",
              help="Export a second method beside it for the viewer's split view (openlime; "
                   "e.g. --compare linear).")
@click.option("--envmap", type=click.Path(), default=None,
              help="Lat-long HDR environment map the viewer offers (openlime).")
@click.option("--normals/--no-normals", default=True, show_default=True,
              help="normals.jpg by photometric stereo (openlime).")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@handle_errors
def export_command(source, to, output, method, config_file, resolution, planes, quality,
                   deepzoom, compare, envmap, normals, overwrite, **load_kw):
    """Export a MODEL (from 'relume fit') or a CAPTURE (fitted with --method) for OpenLIME,
    Relight or RTIViewer (relume.export)."""
    from relume.export import export
    from relume.imageio import read_envmap

    check_outputs(**({"folders": [output]} if to == "openlime" else {"files": [output]}),
                  inputs={"capture": source, "--config": config_file, "--envmap": envmap},
                  overwrite=overwrite)
    if to != "openlime" and (compare or envmap):
        raise OptionError("--compare and --envmap belong to --to openlime (the web viewer)")
    overrides = {f"export.{key}": value for key, value in (
        ("resolution", resolution), ("planes", planes), ("quality", quality),
        ("deepzoom", deepzoom or None)) if value is not None}
    model, field, config = export_models(source, method or "superres", config_file, load_kw)
    config = config.with_overrides(overrides)
    other = fit_method(field, compare, config) if compare else None
    unit_normals = (estimate_unit_normals(field, config, model)
                    if normals and to == "openlime" else None)
    environment = read_envmap(envmap) if envmap else None
    report = export(model, to, output, config, overwrite=overwrite, progress=True,
                    normals=unit_normals, compare=other, envmap=environment)
    click.echo(f"sampled {report.directions} directions in {report.seconds['sampling']:.1f} s, "
               f"fitted and wrote in {report.seconds['fit_and_write']:.1f} s", err=True)
    click.echo(f"wrote {output} ({report.bytes / 1e6:.2f} MB)"
               + (f"; look at it with: relume view {output}" if to == "openlime" else ""))


def export_models(source, method: str, config_file, load_kw: dict):
    """``(model, measured field, config)`` of ``relume export``: a model folder is loaded, a
    capture fitted with ``method``."""
    from relume import relight as relighting
    from relume.config import Config
    from relume.model import is_model

    if is_model(source):
        model, _, config = relight_model(source, method, config_file, load_kw)
        if config_file:
            config = Config.from_file(config_file)
        return model, model.measured_field(), config
    if method not in relighting.METHODS:
        relighting.fit(None, method)  # the OptionError naming the known methods
    config = Config.from_file(config_file) if config_file else Config()
    field = _load(source, command="relight", **load_kw)
    return fit_method(field, method, config), field, config


def estimate_unit_normals(field, config, model=None):
    """Photometric-stereo normals of the capture (relume.normals), or None when it has too few
    lights; tile by tile when ``model`` was fitted tile by tile
    (:func:`relume.normals.unit_normals`)."""
    from relume.normals import estimate_normals, unit_normals

    if hasattr(model, "map_tiles"):
        return unit_normals(model, config, progress=True)
    if field.n < 3:
        return None
    result, _ = estimate_normals(field, config=config)
    return result.normals


def tiling_options(command):
    """``--tile-size`` and ``--memory-limit`` (``relume fit`` and ``relume upsample``)."""
    command = click.option(
        "--memory-limit", default=None, metavar="SIZE",
        help="Memory the tiles may use together, e.g. 8G or 1500M (overrides "
             "execution.memory_limit): bounds how many tiles run at once, never the "
             "result.")(command)
    return click.option(
        "--tile-size", type=int, default=None,
        help="Side in pixels of the spatial tiles a larger capture is processed in, a "
             "multiple of 64 (overrides tiling.tile_size, default 512; 0 = whole images, "
             "the paper). Part of the result.")(command)


@main.command("fit")
@click.argument("capture", type=click.Path())
@load_options
@click.option("-o", "--output", required=True, type=click.Path(),
              help="The model folder to write (model.json and data.zarr).")
@method_options
@tiling_options
@click.option("--resume", is_flag=True,
              help="Continue an interrupted tiled fit of the same inputs (its finished tiles "
                   "are kept).")
@click.option("--overwrite", is_flag=True,
              help="Replace OUTPUT if it exists (an empty folder needs no --overwrite).")
@execution_options
@handle_errors(interrupted="interrupted: a tiled fit continues from its finished tiles when "
                           "rerun with --resume")
def fit_command(capture, output, levels, no_priors, tile_size, memory_limit, resume,
                config_file, overwrite, workers, backend, start_method, scheduler, **load_kw):
    """Fit the superresolution model to CAPTURE (paper sections 4-5) and write it to a folder
    that 'relume relight MODEL' renders at any light. A capture larger than one tile is fitted
    tile by tile, never held in memory whole."""
    from relume.model import fit_superres
    from relume.tiled_model import disk_estimate_of, fit_tiled
    from relume.tiling import tile_workers

    check_outputs(folders=[output], inputs={"capture": capture, "--config": config_file},
                  overwrite=overwrite)
    config = method_config(config_file, levels, no_priors)
    config = config.with_overrides(_tiling_overrides(None, tile_size, memory_limit))
    with loaded_for_upsample(capture, output, config, load_kw, disk_estimate_of) as field:
        if not config.tiling.tiles_image(*field.shape[:2]):
            with executor_for(config, workers, backend, start_method, scheduler) as executor:
                model = fit_superres(field, config, executor, progress=True)
            model.save(output, overwrite=overwrite)
        else:
            if scheduler is None:
                workers = tile_workers(field.n, field.shape[2], config, workers)
            with executor_for(config, workers, backend, start_method, scheduler) as executor:
                echo_tile_estimate(field, config, executor.workers)
                model = fit_tiled(field, output, config, executor=executor, resume=resume,
                                  overwrite=overwrite, progress=True,
                                  echo=lambda line: click.echo(line, err=True))
    click.echo(f"wrote {output} ({model.n_measured} measured + "
               f"{model.k - model.n_measured} dense directions)")


@main.command()
@click.argument("capture", metavar="MODEL|CAPTURE", type=click.Path())
@load_options
@click.option("-o", "--output", required=True, type=click.Path(),
              help="The dense capture to write (a folder, or a .zarr store with --format zarr).")
@method_options
@click.option("--format", "fmt", type=click.Choice(["exr", "png16", "zarr"]), default=None,
              help="Output format (overrides the configuration's output.format; default auto: "
                   "zarr for images larger than one tile, else exr).")
@click.option("--dtype", type=click.Choice(["float32", "float16"]), default=None,
              help="Floats of the exr and zarr output (overrides output.dtype; float16 halves "
                   "the size, the error it costs is printed).")
@tiling_options
@click.option("--resume", is_flag=True, help="Continue an interrupted run of the same inputs.")
@click.option("--overwrite", is_flag=True,
              help="Replace OUTPUT if it exists (an empty folder needs no --overwrite).")
@execution_options
@handle_errors(interrupted="interrupted: rerun the same command with --resume to continue "
                           "from the finished stages (and, tiled, the finished tiles)")
def upsample(capture, output, levels, no_priors, fmt, dtype, tile_size, memory_limit,
             config_file, resume, overwrite, workers, backend, start_method, scheduler,
             **load_kw):
    """Upsample CAPTURE (or a MODEL from 'relume fit') to a dense reflectance field (paper
    sections 4-6)."""
    from relume.model import is_model, load_model

    check_outputs(folders=[output], inputs={"capture": capture, "--config": config_file},
                  overwrite=overwrite)
    model = load_model(capture) if is_model(capture) else None
    config = method_config(config_file, levels, no_priors, fmt,
                           base=None if model is None else model.config)
    config = config.with_overrides(_tiling_overrides(dtype, tile_size, memory_limit))
    if model is not None:   # a fitted model: only the synthesis is left to do
        model = model.with_config(config)
        run_upsample(model.measured_field(), output, config, resume, overwrite, model,
                     (workers, backend, start_method, scheduler))
    else:
        with loaded_for_upsample(capture, output, config, load_kw) as field:
            run_upsample(field, output, config, resume, overwrite, None,
                         (workers, backend, start_method, scheduler))
    click.echo(f"wrote {output}")


def run_upsample(field, output, config, resume, overwrite, model, execution) -> None:
    """The run of ``relume upsample`` once the capture is loaded: the disk check, the tiles'
    memory estimate and the executor (``execution``: the CLI's workers, backend, start method
    and scheduler)."""
    from relume.dense_output import disk_estimate
    from relume.pipeline import upsample as run
    from relume.tiling import tile_workers

    if config.output.format == "auto":
        config = config.for_image(*field.shape[:2])
        if config.output.format == "zarr":
            click.echo(f"output: a zarr store, the images being larger than one "
                       f"{config.tiling.tile_size}-px tile (output.format auto; --format exr "
                       "for EXR images)", err=True)
    check_free_space(output, *disk_estimate(field, config))
    workers, backend, start_method, scheduler = execution
    tiled = model is None and config.tiling.tiles_image(*field.shape[:2])
    if tiled and scheduler is None:
        workers = tile_workers(field.n, field.shape[2], config, workers)
    with executor_for(config, workers, backend, start_method, scheduler) as executor:
        if tiled:
            echo_tile_estimate(field, config, executor.workers)
        run(field, output, config, resume=resume, overwrite=overwrite, progress=True,
            echo=lambda line: click.echo(line, err=True), executor=executor, model=model)


def _tiling_overrides(dtype, tile_size, memory_limit) -> dict:
    """The configuration keys of ``--dtype``, ``--tile-size`` and ``--memory-limit``."""
    overrides = {}
    if dtype is not None:
        overrides["output.dtype"] = dtype
    if tile_size is not None:
        overrides["tiling.tile_size"] = tile_size
    if memory_limit is not None:
        overrides["execution.memory_limit"] = parse_memory_size(memory_limit)
    return overrides


MEMORY_UNITS = {"K": 2 ** -10, "M": 1, "G": 2 ** 10, "T": 2 ** 20}


def parse_memory_size(text: str) -> int:
    """``--memory-limit`` text (``8G``, ``1500M``, ``2GiB``, ``512MB``; binary units) in MiB."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMGT])(?:i?B)?\s*", text, re.IGNORECASE)
    if match is None or float(match.group(1)) <= 0:
        raise OptionError(f"--memory-limit {text!r} is not a memory size (e.g. --memory-limit 8G "
                          "or --memory-limit 1500M)")
    return max(1, int(float(match.group(1)) * MEMORY_UNITS[match.group(2).upper()]))


def echo_tile_estimate(field, config, workers: int) -> None:
    """Say before a tiled run how it is split and how much memory its tiles need (issue 14,
    item 5): the estimate depends on the tile size and the tiles at once (``workers``, the
    executor's: on a dask cluster its worker threads), not the image."""
    from relume.memory import GIB
    from relume.tiling import tile_count, tile_memory_bytes

    each = tile_memory_bytes(field.n, field.shape[2], config)
    at_once = max(int(workers), 1)
    click.echo(f"tiles: {tile_count(*field.shape[:2], config)} of "
               f"{config.tiling.tile_size} px with a {config.tiling.halo} px halo; about "
               f"{each / GIB:.1f} GiB each, {at_once} at once: about "
               f"{each * at_once / GIB:.1f} GiB in all", err=True)


@contextmanager
def loaded_for_upsample(capture, output, config, load_kw: dict, disk_estimate=None):
    """The capture of ``relume upsample`` and ``relume fit``: in memory, or -- when it is
    larger than one tile (``config.tiling``) -- decoded one image at a time into a zarr store
    beside the output (:func:`relume.capture.load_into_store`), so that memory never holds the
    whole field; the store is removed when the run ends, however it ends (a resumed run
    decodes again). Before the decoding the free disk space is checked against
    ``disk_estimate(shape, config)`` (default the dense field's,
    :func:`relume.dense_output.disk_estimate_of`)."""
    from relume.capture import load_into_store, shape_on_load
    from relume.dense_output import disk_estimate_of
    from relume.outputs import remove_path, work_folder

    shape = shape_on_load(capture, load_kw.get("scale"), load_kw.get("crop"),
                          load_kw.get("folder_order", False))
    if shape is None or not config.tiling.tiles_image(*shape[1:3]):
        yield _load(capture, command="upsample", **load_kw)
        return
    estimate = disk_estimate or disk_estimate_of
    check_free_space(output, *estimate(shape, config.for_image(*shape[1:3])))
    # (before the decoding, which takes minutes at 24 MP)
    store = work_folder(output).with_name(work_folder(output).name + "-capture.zarr")
    remove_path(store)
    try:
        yield load_into_store(capture, store, tile=config.tiling.tile_size, progress=True,
                              **load_kw)
    finally:
        remove_path(store)


def method_config(config_file, levels: int | None, no_priors: bool, fmt: str | None = None,
                  base=None):
    """The configuration of ``relume fit`` / ``relume upsample``: ``--config FILE`` (else
    ``base``, a model's own, else the defaults) with ``--levels``, ``--no-priors`` and
    ``--format`` applied on top."""
    from relume.config import Config

    if levels is not None and not 0 <= levels <= 4:
        raise OptionError(f"--levels {levels} must be between 0 and 4 (e.g. --levels 2)")
    if config_file:
        config = Config.from_file(config_file)
    else:
        config = base if base is not None else Config()
    return config.with_overrides(upsample_overrides(levels, no_priors, fmt))


def upsample_overrides(levels: int | None, no_priors: bool, fmt: str | None) -> dict:
    """The configuration keys that ``relume upsample``'s options set (only those given)."""
    overrides = {}
    if levels is not None:
        overrides["levels"] = levels
    if no_priors:
        overrides["priors.enabled"] = False
    if fmt is not None:
        overrides["output.format"] = fmt
    return overrides


@main.command()
@click.option("-o", "--output", default="out/demo", show_default=True, type=click.Path())
@click.option("--lights", type=click.IntRange(min=16), default=None,
              help=f"Sparse training lights (default {DEMO.lights}).")
@click.option("--test-lights", type=click.IntRange(min=1), default=None,
              help=f"Held-out lights (default {DEMO.test_lights}).")
@click.option("--size", default=None, help=f"Image size WxH (default {DEMO.width}x{DEMO.height}).")
@click.option("--levels", type=click.IntRange(0, 4), default=None,
              help=f"Subdivision rounds of superres (default {DEMO.levels}).")
@click.option("--frames", type=click.IntRange(min=2), default=None,
              help=f"Frames of the sweep (default {DEMO.sweep_frames}).")
@click.option("--overwrite", is_flag=True,
              help="Write into OUTPUT even if it holds files (an empty folder needs no --overwrite).")
@handle_errors
def demo(output, lights, test_lights, size, levels, frames, overwrite):
    """Render the built-in synthetic scene, fit superres beside linear and RBF, write the
    comparison figure, the sweep video and the table."""
    from relume.demo import run_demo

    overrides = {"lights": lights, "test_lights": test_lights, "levels": levels,
                 "sweep_frames": frames}
    if size is not None:
        overrides["width"], overrides["height"] = parse_size(size)
    check_outputs(folders=[output], overwrite=overwrite)
    run_demo(Path(output), echo=click.echo,
             **{key: value for key, value in overrides.items() if value is not None})


def parse_size(text: str, smallest: int = 16, largest: int = 4096) -> tuple[int, int]:
    """``"WxH"`` to (width, height) in pixels, each in [smallest, largest]."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        width = height = 0
    if not (smallest <= min(width, height) and max(width, height) <= largest):
        raise OptionError(f"--size {text!r} must be WxH with W and H from {smallest} to {largest} "
                          "pixels (e.g. --size 256x192)")
    return width, height


if __name__ == "__main__":
    main()
