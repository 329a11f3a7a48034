"""The built-in example (``relume demo`` / ``make demo``): the paper's method beside the
baselines, on a scene whose every light direction has a ground truth.

Renders the analytic scene of :mod:`relume.synthetic` (a textured plane with diffuse, glossy and
mirror-like spheres) under 230 dome lights about 10 degrees apart (the count of the paper's
sphere scene, section 7) and held-out lights half-way between them, fits ``superres`` (paper
sections 4-6) beside ``linear`` and ``rbf``, and writes to the output folder:

- ``capture/`` and ``test/``: the two captures as RTI folders (EXR + ``dirs.lp``), so every other
  command can be tried on them;
- ``table.txt`` and ``results.json``: the bench's results (:mod:`relume.evaluate`);
- ``comparison.png``: the held-out lights with the worst shadow edge and the worst highlight,
  ground truth beside each method, with zooms and the PSNR of every panel; ``error_maps.png``;
- ``sweep.mp4`` and ``sweep.gif``: a light circling the scene, superres | linear | ground truth
  (the analytic renderer gives ground truth at any direction);
- ``directions.png``: where the training and test lights are; ``config.json``: the settings.

The demo's scale (:data:`DEMO`) keeps ``make demo`` within five minutes on two cores, numba's
compilation included: one subdivision level instead of the paper's two (230 -> 904 directions)
gives 31.3 dB against linear's 27.0 on the held-out lights (two levels: 32.2 dB, in 1.8 times the
fitting time).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class DemoScale:
    """The size of the demo.

    Attributes
    ----------
    lights, test_lights : training lights on the dome (count) and held-out lights between them.
    width, height : image size (px).
    levels : subdivision rounds of superres's light mesh (paper section 5).
    methods : the methods fitted and scored, in the table's order.
    sweep_frames, sweep_elevation_deg : the circling light of ``sweep.mp4``.
    """

    lights: int = 230
    test_lights: int = 30
    width: int = 256
    height: int = 192
    levels: int = 1
    methods: tuple[str, ...] = ("superres", "linear", "rbf")
    sweep_frames: int = 120
    sweep_elevation_deg: float = 30.0


DEMO = DemoScale()
#: Side of the square zoom windows, as a share of the image's shorter side: shadow edges are
#: long, highlights on the small spheres a few pixels wide.
ZOOM_SHARE = {"shadow edge": 0.25, "highlight": 0.125}
#: The method whose worst shadow edge and worst highlight the comparison zooms on.
ZOOM_REFERENCE = "linear"
#: Panels of the sweep, left to right (those the demo fitted; ground truth always).
SWEEP_PANELS = ("superres", "linear")


class GroundTruth:
    """The analytic scene as a model: ``render(direction)`` is the exact image."""

    def __init__(self, scene) -> None:
        self.scene = scene

    def render(self, direction) -> np.ndarray:
        from relume.synthetic import render

        directions = np.asarray(direction, dtype=np.float64)
        images = render(self.scene, directions.reshape(-1, 3), outputs=("images",)).images
        return images[0] if directions.ndim == 1 else images


def run_demo(output: Path, scale: DemoScale = DEMO, echo: Callable[[str], None] = print,
             **overrides) -> dict:
    """Render, fit, evaluate and write the demo (module docstring); returns the bench's report.

    ``overrides`` replace fields of ``scale`` (e.g. ``lights=40, width=48, height=36``).
    """
    from relume.capture import save
    from relume.evaluate import evaluate
    from relume.outputs import writing

    scale = replace(scale, **overrides)
    start = time.perf_counter()
    echo(f"rendering {scale.lights} training and {scale.test_lights} test lights at "
         f"{scale.width}x{scale.height} ...")
    scene, train, test = demo_captures(scale)
    with writing(output):
        output.mkdir(parents=True, exist_ok=True)
    save(train, output / "capture", overwrite=True)
    save(test, output / "test", overwrite=True)

    models, fit_seconds = fit_models(train, scale, echo)
    echo("evaluating " + ", ".join(scale.methods) + " on the held-out lights ...")
    report = evaluate(train, test, list(scale.methods), figures=output, progress=True,
                      models=models)
    for name, seconds in fit_seconds.items():   # the table's time: fit and render
        report["methods"][name]["fit_seconds"] = seconds
        report["methods"][name]["seconds"] += seconds
    write_results(output, report, echo)
    write_comparison(output / "comparison.png", train, test, models, report)
    echo(f"rendering the sweep ({scale.sweep_frames} frames) ...")
    write_demo_sweep(output, scene, models, scale)
    seconds = time.perf_counter() - start
    write_settings(output, scale, train, test, seconds)
    echo(f"wrote {output}/: comparison.png, sweep.mp4, sweep.gif, error_maps.png, table.txt, "
         f"results.json, capture/, test/ ({seconds:.0f} s)")
    return report


def demo_captures(scale: DemoScale):
    """``(scene, train, test)``: the analytic scene, its capture under ``scale.lights`` dome
    lights and under ``scale.test_lights`` held-out lights half-way between them."""
    from relume.synthetic import default_scene, dome_directions, midpoint_directions, render_field

    scene = default_scene(width=scale.width, height=scale.height)
    train_dirs = dome_directions(scale.lights)
    test_dirs = midpoint_directions(train_dirs, scale.test_lights, seed=1)
    test_names = [f"test_{i:03d}.exr" for i in range(len(test_dirs))]
    return scene, render_field(scene, train_dirs), render_field(scene, test_dirs, names=test_names)


def write_results(output: Path, report: dict, echo: Callable[[str], None]) -> None:
    """``table.txt`` (also echoed) and ``results.json``."""
    from relume.evaluate import format_table, write_json
    from relume.imageio import atomic_path

    table = format_table(report)
    echo(table)
    with atomic_path(output / "table.txt") as tmp:
        tmp.write_text(table + "\n")
    write_json(report, output / "results.json")


def write_settings(output: Path, scale: DemoScale, train, test, seconds: float) -> None:
    """``directions.png`` (training and test lights) and ``config.json`` (the scale, the
    scene and the run's seconds)."""
    from relume.imageio import atomic_path
    from relume.sphere import plot_directions

    with atomic_path(output / "directions.png") as tmp:
        plot_directions(np.vstack([train.directions, test.directions]), path=tmp,
                        title=f"{train.n} training + {test.n} test lights")
    settings = {**asdict(scale), "test_lights": test.n,
                "scene": "relume.synthetic.default_scene(seed=0)", "seconds": round(seconds, 1)}
    with atomic_path(output / "config.json") as tmp:
        tmp.write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n")


def fit_models(train, scale: DemoScale, echo: Callable[[str], None]):
    """Every method of ``scale`` fitted once on ``train`` (superres with ``scale.levels``), and
    the seconds each fit took."""
    from relume.config import DEFAULTS
    from relume.relight import fit

    models, seconds = {}, {}
    for name in scale.methods:
        start = time.perf_counter()
        if name == "superres":
            echo(f"fitting superres (segmentation, {scale.levels} level(s) of upsampled maps) ...")
            config = DEFAULTS.with_overrides({"levels": scale.levels})
            models[name] = fit(train, name, config=config, progress=True)
        else:
            models[name] = fit(train, name)
        seconds[name] = time.perf_counter() - start
    return models, seconds


def write_demo_sweep(output: Path, scene, models: dict, scale: DemoScale) -> None:
    """``sweep.mp4`` and ``sweep.gif``: the fitted methods of :data:`SWEEP_PANELS` beside the
    ground truth, under a light circling at ``scale.sweep_elevation_deg``."""
    from relume.sweep import circle_directions, render_sweep, write_gif, write_video

    panels = {name: models[name] for name in SWEEP_PANELS if name in models}
    panels["ground truth"] = GroundTruth(scene)
    frames = render_sweep(panels, circle_directions(scale.sweep_elevation_deg, scale.sweep_frames),
                          progress=True)
    write_video(frames, output / "sweep.mp4")
    write_gif(frames, output / "sweep.gif")


# ---------------------------------------------------------------------------------------------
# The comparison figure
# ---------------------------------------------------------------------------------------------

def squared_errors(images: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per test light and pixel, the squared 8-bit sRGB error averaged over the channels:
    (n, H, W) float64."""
    from relume.color import to_srgb8

    difference = to_srgb8(images).astype(np.float64) - to_srgb8(truth).astype(np.float64)
    return (difference ** 2).mean(axis=-1)


def worst_window(errors: np.ndarray, region: np.ndarray, size: int) -> tuple[int, int, int]:
    """The ``size`` x ``size`` window inside the image with the largest summed error over the
    pixels of ``region``, over all test lights: ``(light, top, left)``.

    Parameters
    ----------
    errors : (n, H, W) float, the error of every pixel (:func:`squared_errors`).
    region : (n, H, W) bool, the pixels that count (shadow edges or highlights).
    size : side of the window (px), at most the image's shorter side.
    """
    from scipy.ndimage import uniform_filter

    masked = np.where(region, errors, 0.0)
    # uniform_filter's mean over a window centred at (r, c); only centres whose window fits
    # inside the image are candidates.
    means = uniform_filter(masked, size=(1, size, size), mode="constant")
    half = size // 2
    height, width = errors.shape[1:]
    valid = means[:, half:height - size + half + 1, half:width - size + half + 1]
    light, top, left = np.unravel_index(int(np.argmax(valid)), valid.shape)
    return int(light), int(top), int(left)


def write_comparison(path: Path, train, test, models: dict, report: dict) -> None:
    """Ground truth and every method at two held-out lights, the one with the worst shadow edge
    and the one with the worst highlight, each above a zoom on that window; every panel gives
    its PSNR (8-bit sRGB) against the ground truth.

    "Worst" is :func:`worst_window` of the errors of :data:`ZOOM_REFERENCE` (linear blending,
    whose double shadow contours and split highlights the paper's method is to remove; the
    first method when linear is not fitted), so the zooms show where the baseline fails,
    whichever method does better there.
    """
    from relume.evaluate import highlight_regions, shadow_edge_regions

    predictions = {name: models[name].render(test.directions) for name in report["methods"]}
    reference = ZOOM_REFERENCE if ZOOM_REFERENCE in predictions else next(iter(predictions))
    errors = squared_errors(predictions[reference], test.images)
    regions = {"shadow edge": shadow_edge_regions(train, test.directions),
               "highlight": highlight_regions(test.images, train)}
    cases = []
    for what, region in regions.items():
        size = max(4, round(ZOOM_SHARE[what] * min(test.shape[:2])))
        cases.append((f"{reference}'s worst {what}", worst_window(errors, region, size), size))
    draw_comparison(path, test, predictions, cases)


def draw_comparison(path: Path, test, predictions: dict, cases) -> None:
    """The figure of :func:`write_comparison`: per case ``(title, (light, top, left), size)`` a
    row of whole images (the window outlined) and a row of zooms."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from relume.color import to_srgb8
    from relume.imageio import atomic_path
    from relume.metrics import psnr_srgb8

    names = ["ground truth", *predictions]
    height, width = test.shape[:2]
    fig, axes = plt.subplots(2 * len(cases), len(names), squeeze=False,
                             figsize=(2.4 * len(names), 2.4 * len(cases) * (height / width + 1)),
                             gridspec_kw={"height_ratios": [height / width, 1] * len(cases)})
    for row, (what, (light, top, left), size) in enumerate(cases):
        truth = test.images[light]
        window = (slice(top, top + size), slice(left, left + size))
        elevation = np.degrees(np.arcsin(test.directions[light][2]))
        for col, name in enumerate(names):
            image = truth if name == "ground truth" else predictions[name][light]
            whole, zoom = axes[2 * row, col], axes[2 * row + 1, col]
            whole.imshow(to_srgb8(image))
            whole.add_patch(Rectangle((left - 0.5, top - 0.5), size, size, fill=False,
                                      edgecolor="yellow", linewidth=1))
            zoom.imshow(to_srgb8(image[window]), interpolation="nearest")
            if name == "ground truth":
                whole.set_title(f"ground truth\n{test.names[light]} (elev. {elevation:.0f} deg)",
                                fontsize=8)
                zoom.set_title(what, fontsize=8)
            else:
                whole.set_title(f"{name}\n{psnr_srgb8(image, truth):.1f} dB", fontsize=8)
                zoom.set_title(f"{psnr_srgb8(image[window], truth[window]):.1f} dB", fontsize=8)
            for ax in (whole, zoom):
                ax.set_xticks([])
                ax.set_yticks([])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
