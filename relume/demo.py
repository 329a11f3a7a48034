"""The built-in example (``relume demo`` / ``make demo``).

Renders the analytic scene of :mod:`relume.synthetic` (a textured plane with diffuse, glossy and
mirror-like spheres) under ~120 sparse dome lights and ~30 held-out in-between lights, runs the
evaluation bench on it, and writes to the output folder:

- ``capture/`` and ``test/``: the two captures as RTI folders (EXR + ``dirs.lp``), so every other
  command can be tried on them;
- ``table.txt`` and ``results.json``: the bench's results;
- ``comparison.png``: ground truth beside each method for the worst-predicted test light, and
  ``error_maps.png``; ``directions.png``: where the training and test lights are;
- ``config.json``: the settings of the run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from relume.evaluate import CLASSIC_METHODS, evaluate, format_table, write_json


def run_demo(output: Path, lights: int = 120, test_lights: int = 30, width: int = 256,
             height: int = 192, methods=CLASSIC_METHODS, echo: Callable[[str], None] = print) -> dict:
    """Render, evaluate and write the demo (see the module docstring); returns the report."""
    from relume.capture import save
    from relume.imageio import atomic_path
    from relume.outputs import writing
    from relume.sphere import plot_directions
    from relume.synthetic import default_scene, dome_directions, midpoint_directions, render_field

    scene = default_scene(width=width, height=height)
    train_dirs = dome_directions(lights)
    test_dirs = midpoint_directions(train_dirs, test_lights, seed=1)
    echo(f"rendering {lights} training and {len(test_dirs)} test lights at {width}x{height} ...")
    train = render_field(scene, train_dirs)
    test = render_field(scene, test_dirs, names=[f"test_{i:03d}.exr" for i in range(len(test_dirs))])
    with writing(output):
        output.mkdir(parents=True, exist_ok=True)
    save(train, output / "capture", overwrite=True)
    save(test, output / "test", overwrite=True)
    echo("evaluating " + ", ".join(methods) + " ...")
    report = evaluate(train, test, list(methods), figures=output, progress=True)
    table = format_table(report)
    echo(table)
    with atomic_path(output / "table.txt") as tmp:
        tmp.write_text(table + "\n")
    write_json(report, output / "results.json")
    write_comparison(output / "comparison.png", train, test, report)
    with atomic_path(output / "directions.png") as tmp:
        plot_directions(np.vstack([train_dirs, test_dirs]), path=tmp,
                        title=f"{lights} training + {len(test_dirs)} test lights")
    settings = {"lights": lights, "test_lights": len(test_dirs), "width": width, "height": height,
                "methods": list(methods), "scene": "relume.synthetic.default_scene(seed=0)"}
    with atomic_path(output / "config.json") as tmp:
        tmp.write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n")
    echo(f"wrote {output}/: comparison.png, error_maps.png, table.txt, results.json, capture/, test/")
    return report


def write_comparison(path: Path, train, test, report: dict) -> None:
    """Ground truth and every method at the test light where linear blending does worst,
    with a zoom on the region of largest error."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from relume.color import to_srgb8
    from relume.imageio import atomic_path
    from relume.relight import fit

    methods = list(report["methods"])
    reference = "linear" if "linear" in methods else methods[0]
    worst = int(np.argmin([r["psnr"] for r in report["methods"][reference]["per_image"]]))
    direction = test.directions[worst]
    images = {"ground truth": test.images[worst]}
    images.update({m: fit(train, m).render(direction) for m in methods})
    fig, axes = plt.subplots(1, len(images), figsize=(2.6 * len(images), 2.6), squeeze=False)
    for ax, (name, image) in zip(axes[0], images.items()):
        ax.imshow(to_srgb8(image))
        psnr = "" if name == "ground truth" else \
            f"\n{report['methods'][name]['per_image'][worst]['psnr']:.1f} dB"
        ax.set_title(f"{name}{psnr}", fontsize=8)
        ax.axis("off")
    elevation = np.degrees(np.arcsin(direction[2]))
    fig.suptitle(f"held-out light {test.names[worst]} (elevation {elevation:.0f} deg)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
