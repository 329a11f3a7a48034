"""Which layer makes a tiled fit differ from an untiled one (issue 14)?

A 512 x 512 crop of ``benchmarks/scale.py``'s cached 1 MP analytic capture (60 JPEG lights;
made first when missing), around the worst spot of the ``tiled-vs-untiled-1mp`` row, is fitted
untiled and in 4 tiles of 256 px (``--levels 1 --no-priors``; 2 worker processes). Printed:
the largest difference of one dense image (``--image``, 185: the row's worst) and, per tile,
how many core pixels of each fitted layer differ (shadow map, sharp-shadow trust, flow trust,
highlight layer, one ``D``). ``--set KEY=VALUE`` overrides the configuration of both fits
(e.g. ``--set tiling.halo=128``).

    python benchmarks/tiling_layers.py [--set tiling.halo=128] [--image 185]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scale  # noqa: E402  (the capture cache of the scale benchmark)

CROP = "298,256,512,512"     # X,Y,W,H: the tile corner (512, 512) of the 1 MP capture inside
TILE = 256


def layers(model, k: int, where) -> dict[str, np.ndarray]:
    """The fitted layers of ``model`` compared between the fits, over ``where``."""
    maps = model.maps
    return {"shadow map": maps.lit(k)[where], "sharp-shadow trust": maps.shadow_trust[where],
            "flow trust": maps.flow_trust[where], "highlight": maps.highlight[k][where],
            "D of light 5": np.asarray(model.diffuse[5])[where]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a configuration override of both fits (JSON value)")
    parser.add_argument("--image", type=int, default=185, help="the dense image compared")
    args = parser.parse_args()
    import relume
    from relume.config import Config
    from relume.executor import ProcessExecutor
    from relume.model import fit_superres
    from relume.tiled_model import fit_tiled

    overrides = {"levels": 1, "priors.enabled": False}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    capture = scale.ensure_capture(scale._analytic(1), scale.OUT / "captures")
    field = relume.load(capture, crop=CROP)
    with ProcessExecutor(2) as executor, tempfile.TemporaryDirectory() as tmp:
        untiled = fit_superres(field, Config().with_overrides({**overrides,
                                                               "tiling.tile_size": 0}),
                               executor=executor)
        tiled = fit_tiled(field, Path(tmp) / "tiled.model",
                          Config().with_overrides({**overrides, "tiling.tile_size": TILE}),
                          executor=executor)
        k = args.image
        difference = np.abs(untiled.render(untiled.directions[k])
                            - tiled.render(tiled.directions[k])).max(axis=-1)
        print(f"overrides {overrides}; dense image {k}: largest difference "
              f"{difference.max():.4f}, {int((difference > 1e-3).sum())} pixels above 1e-3")
        names = list(layers(untiled, k, np.s_[:1, :1]))
        print("| tile | " + " | ".join(f"{n}: px differing (max)" for n in names) + " |")
        print("|---|" + "---|" * len(names))
        for tile in tiled.tiles:
            ours = layers(untiled, k, tile.core)
            theirs = layers(tiled.tile_model(tile.index), k, tile.inner)
            cells = []
            for name in names:
                d = np.abs(np.asarray(ours[name], np.float32) - np.asarray(theirs[name],
                                                                           np.float32))
                cells.append(f"{int((d > 1e-4).sum())} ({d.max():.3g})")
            print(f"| {tile.index} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
