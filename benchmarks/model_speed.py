"""How fast a fitted superres model relights (issue 11): ``relume relight MODEL --light ...``.

Renders the 453x211, 230-light analytic capture (:mod:`relume.synthetic`), fits the model with
``relume fit`` (2 workers), then measures in one process: loading the model, the first
point-light frame after loading (target <= 10 s), a warm point-light frame at another
direction (target <= 1 s) and the same direction again (a cache hit), and an environment-map
frame (every dense direction the map lights, synthesised on the executor); and, as a user
sees it, ``relume relight MODEL --light ...`` as a command. Last it writes the dense field
from the model (``relume upsample MODEL``) and checks that the frame equals that field relit
with linear blending within 1e-5 (linear float32).

    python benchmarks/model_speed.py [--no-priors] [--workers 2]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

LIGHT = np.array([0.31, 0.22, 0.925])
NEARBY = np.array([0.35, 0.18, 0.92])


def relume_command(*args: str) -> float:
    """Seconds of one ``relume`` command (it must succeed)."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "relume.cli", *args], check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def relit_from_dense_field(folder: Path, direction: np.ndarray) -> np.ndarray:
    """The dense field relit with linear blending at ``direction``, reading only the images
    of the triangle it falls in (the same weights as ``relight.fit(dense, "linear")``)."""
    from relume.capture import parse_lp
    from relume.imageio import read_image
    from relume.sphere import barycentric_weights, triangulate
    from relume.reconstruction import interpolate

    entries = parse_lp(folder / "dirs.lp")
    directions = np.array([e.direction for e in entries])
    corners, weights = barycentric_weights(triangulate(directions), direction[None])
    images = {int(k): read_image(folder / entries[int(k)].filename)[0]
              for k, w in zip(corners[0], weights[0]) if w > 1e-6}
    return interpolate(images, corners[0], weights[0])


def main(argv: list[str] | None = None) -> int:
    import relume
    from relume import relight
    from relume.synthetic import default_scene, dome_directions, render_field

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-priors", action="store_true",
                        help="fit without image-based priors (a faster run)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    workers = str(args.workers)
    folder = Path(tempfile.mkdtemp(prefix="relume-model-speed-"))
    try:
        relume.save(render_field(default_scene(width=453, height=211), dome_directions(230)),
                    folder / "capture", format="exr")
        priors = ["--no-priors"] if args.no_priors else []
        fit_s = relume_command("fit", str(folder / "capture"), "-o", str(folder / "model"),
                               "--workers", workers, *priors)
        rows = [("relume fit (segmentation, maps, trust)", fit_s, None)]

        start = time.perf_counter()
        model = relume.load_model(folder / "model")
        rows.append(("load the model", time.perf_counter() - start, None))
        start = time.perf_counter()
        first = model.render(LIGHT)
        rows.append(("first point-light frame after loading", time.perf_counter() - start, 10.0))
        start = time.perf_counter()
        model.render(NEARBY)
        rows.append(("warm point-light frame, another direction", time.perf_counter() - start,
                     1.0))
        start = time.perf_counter()
        model.render(LIGHT)
        rows.append(("warm point-light frame, same direction", time.perf_counter() - start, 1.0))
        envmap = np.ones((32, 64, 3), np.float32)
        start = time.perf_counter()
        relight.render_envmap(model, envmap)
        rows.append(("environment-map frame (32x64 sky, cold)", time.perf_counter() - start,
                     None))
        cli_s = relume_command("relight", str(folder / "model"), "--light",
                               ",".join(f"{v:.17g}" for v in LIGHT), "-o",
                               str(folder / "relit.exr"))
        rows.append(("relume relight MODEL --light (whole command)", cli_s, None))

        dense_s = relume_command("upsample", str(folder / "model"), "-o", str(folder / "dense"),
                                 "--workers", workers)
        rows.append(("relume upsample MODEL (the whole dense field)", dense_s, None))
        expected = relit_from_dense_field(folder / "dense", LIGHT / np.linalg.norm(LIGHT))
        difference = float(np.abs(first - expected).max())
        from relume.imageio import read_image

        cli_difference = float(np.abs(read_image(folder / "relit.exr")[0] - expected).max())
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"capture: 230 lights, 453x211, 2 levels, {workers} workers, "
          f"priors {'off' if args.no_priors else 'on'}")
    print(f"{'step':<50}{'seconds':>9}{'target':>9}")
    for label, seconds, target in rows:
        print(f"{label:<50}{seconds:9.2f}{'' if target is None else f'{target:9.1f}'}")
    print(f"frame vs the written dense field relit with linear: max |difference| "
          f"{difference:.2e} (model), {cli_difference:.2e} (command); target <= 1e-5")
    return 0 if max(difference, cli_difference) <= 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
