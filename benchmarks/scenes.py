"""Quality of every method on held-out light directions, beside the baselines, in one run.

Three test sets:

1. ``scene``: the analytic scene (:mod:`relume.synthetic`) with 230 sparse dome lights and 60
   held-out directions between them (edge midpoints of the sparse triangulation);
2. ``path``: the same training lights and a dense light path (an arc at constant elevation,
   in order), for the temporal error;
3. ``gilded-icon``: the real capture in ``../shared/data/real/gilded-icon`` with every 4th light
   held out (index i % 4 == 0).

    python benchmarks/scenes.py [--sets scene,path,gilded-icon] [--methods ...] [--size 256x192]
                                [--json out/scenes.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GILDED = ROOT.parent / "shared" / "data" / "real" / "gilded-icon"
METHODS = "nearest,linear,ptm,hsh2,hsh3,rbf,superres-nopriors,superres"


def scene_sets(width: int, height: int, lights: int, held_out: int, path_steps: int):
    """(train, test) of the analytic scene, and (train, path) for the temporal error."""
    from relume.synthetic import (default_scene, dome_directions, midpoint_directions,
                                  path_directions, render_field)

    scene = default_scene(width=width, height=height)
    train_dirs = dome_directions(lights)
    train = render_field(scene, train_dirs)
    test = render_field(scene, midpoint_directions(train_dirs, held_out, seed=1),
                        names=[f"held_{i:03d}" for i in range(held_out)])
    elevation = np.radians(35.0)
    start = [np.cos(elevation), 0.0, np.sin(elevation)]
    end = [np.cos(elevation) * np.cos(2.0), np.cos(elevation) * np.sin(2.0), np.sin(elevation)]
    path = render_field(scene, path_directions(start, end, path_steps),
                        names=[f"path_{i:03d}" for i in range(path_steps)])
    return (train, test), (train, path)


def main(argv: list[str] | None = None) -> int:
    import relume
    from relume.evaluate import format_table

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="scene,path,gilded-icon")
    parser.add_argument("--methods", default=METHODS)
    parser.add_argument("--size", default="256x192")
    parser.add_argument("--lights", type=int, default=230)
    parser.add_argument("--held-out", type=int, default=60)
    parser.add_argument("--path-steps", type=int, default=40)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    sets = [s for s in args.sets.split(",") if s]
    width, height = (int(v) for v in args.size.split("x"))
    reports = {}
    if "scene" in sets or "path" in sets:
        (train, test), (_, path) = scene_sets(width, height, args.lights, args.held_out, args.path_steps)
        if "scene" in sets:
            reports["scene"] = _run("scene", train, test, methods, False)
        if "path" in sets:
            reports["path"] = _run("path", train, path, methods, True)
    if "gilded-icon" in sets:
        train, test = relume.load(GILDED).holdout(4)
        reports["gilded-icon"] = _run("gilded-icon", train, test, methods, False)
    for name, report in reports.items():
        print(f"\n== {name}: {report['test']['train_count']} training lights, "
              f"{report['test']['count']} test lights")
        print(format_table(report))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(reports, indent=1) + "\n")
    return 0


def _run(name: str, train, test, methods, path: bool) -> dict:
    from relume.evaluate import evaluate

    start = time.perf_counter()
    # The light path is a curve across the dome: it passes close to some training lights (one
    # direction is 0.16 deg from one), which is what a user's path does too, so it is scored
    # with them and the overlap printed; the held-out sets must not overlap.
    report = evaluate(train, test, methods, path=path, allow_overlap=path)
    for near in report["test"]["overlap"]:
        print(f"  {name}: test {near['test']} is {near['angle_deg']:.2f} deg from training "
              f"light {near['train']}", file=sys.stderr)
    print(f"  {name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return report


if __name__ == "__main__":
    sys.exit(main())
