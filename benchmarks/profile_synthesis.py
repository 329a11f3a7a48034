"""Profile of the synthesis stage of ``relume upsample`` (paper section 6), one process.

Renders the 453x211, 230-light analytic capture, fits the superres model (the upsampled maps,
``--levels 2``), then synthesises and writes every ``--every``-th synthesised direction under
cProfile and prints the seconds per image and the functions that take the time.

    python benchmarks/profile_synthesis.py [--priors] [--every 56] [--top 20]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    import relume
    from relume.config import Config
    from relume.executor import executor_from_config
    from relume.imageio import write_image
    from relume.synthesis import synthesise
    from relume.synthetic import default_scene, dome_directions, render_field

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--priors", action="store_true")
    parser.add_argument("--every", type=int, default=56)
    parser.add_argument("--top", type=int, default=20)
    args = parser.parse_args(argv)
    field = render_field(default_scene(width=453, height=211), dome_directions(230))
    folder = Path(tempfile.mkdtemp(prefix="relume-profile-"))
    try:
        config = Config().with_overrides({"levels": 2, "priors.enabled": args.priors})
        with executor_from_config(config.execution, workers=2) as executor:
            model = relume.fit(field, "superres", config=config, executor=executor)
        maps, diffuse, sbar = model.maps, model.diffuse, model.sbar_measured
        targets = list(range(field.n, len(maps.directions), args.every))

        def one(k):
            image, _ = synthesise(k, maps, diffuse, sbar, config=config)
            write_image(folder / f"sr_{k:05d}.exr", image, encoding="linear")

        one(targets[0])                                   # compile the kernels outside the profile
        profile = cProfile.Profile()
        start = time.perf_counter()
        profile.enable()
        for k in targets:
            one(k)
        profile.disable()
        seconds = (time.perf_counter() - start) / len(targets)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"{len(targets)} images, priors={args.priors}: {seconds:.3f} s per image (one process); "
          f"mean trust: flow {_mean(maps.flow_trust)}, sharp shadows {_mean(maps.shadow_trust)}")
    pstats.Stats(profile).sort_stats("tottime").print_stats(args.top)
    return 0


def _mean(image) -> str:
    return "-" if image is None else f"{float(image.mean()):.2f}"


if __name__ == "__main__":
    sys.exit(main())
