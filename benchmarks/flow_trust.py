"""Does the optical flow interpolate a capture's highlights better than a cross-fade?

Isolates the highlight layer: for every test set, the capture is segmented once, then the maps
are upsampled (2 levels) with the highlight layers from (a) the flow everywhere (the paper),
(b) the cross-fade everywhere, (c) the flow mixed with the cross-fade by the trust map of
:func:`relume.validation.highlight_flow_trust` for each ``margin``. The test images are
``D`` interpolated barycentrically (no shadow reasoning, so only ``H`` differs between the rows)
plus the upsampled ``H``, blended on the dense triangulation as the bench's ``superres`` does.
Linear blending is printed beside them. Level sets are skipped (shadow maps do not enter).

    python benchmarks/flow_trust.py [--sets Multi/Object2/material7,scene,path,gilded-icon]
                                    [--margins 1,1.5,2]

Sets: a SynthRTI case name (``Kind/ObjectN/materialK``), ``scene`` / ``path`` (the analytic
scene of ``benchmarks/scenes.py``), ``gilded-icon`` (every 4th light held out).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def load_set(name: str):
    """(train, test, is_path) of one test set."""
    import relume

    if name in ("scene", "path"):
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from scenes import scene_sets

        (train, test), (_, path) = scene_sets(256, 192, 230, 60, 40)
        return (train, path, True) if name == "path" else (train, test, False)
    if name == "gilded-icon":
        train, test = relume.load(DATA / "real" / "gilded-icon").holdout(4)
        return train, test, False
    case = DATA / "synthrti" / name
    return relume.load(case / "Dome"), relume.load(case / "Test"), False


def predict_with_highlights(train, test, diffuse, maps) -> np.ndarray:
    """Barycentric ``D`` plus the upsampled ``H`` at every dense corner of the test directions,
    blended on the dense triangulation (:func:`relume.reconstruction.interpolate`)."""
    from relume.sphere import barycentric_weights, triangulate
    from relume.reconstruction import interpolate

    corners, weights = barycentric_weights(triangulate(maps.directions, train.full_sphere),
                                           test.directions)
    images = {}
    for k in sorted(set(int(k) for k in corners[weights > 1e-6].ravel())):
        if k < train.n:
            images[k] = train.images[k]
        else:
            images[k] = interpolate(diffuse, maps.triangle[k], maps.weights[k]) + maps.highlight[k]
    return np.stack([interpolate(images, idx, w) for idx, w in zip(corners, weights)])


def run_set(name: str, margins: list[float], workers: int, evidence: float, sigma: float
            ) -> list[tuple[str, float, dict]]:
    from relume import evaluate
    from relume.config import Config
    from relume.executor import executor_from_config
    from relume.relight import fit
    from relume.segmentation import segment_field
    from relume.upsampling import upsample_maps
    from relume.validation import highlight_flow_trust

    train, test, is_path = load_set(name)
    executor = executor_from_config(workers=workers)
    seg = segment_field(train, Config(), executor=executor)
    peak = float(np.percentile(test.images, 99.9))
    highlights = evaluate.highlight_regions(test.images, train)
    edges = evaluate.shadow_edge_regions(train, test.directions)
    score = lambda p: evaluate.score_method(p, test, peak, highlights, edges, is_path)
    rows = [("linear", 0.0, score(fit(train, "linear").render(test.directions)))]
    shape = train.shape[:2]
    variants = [("flow", None), ("cross-fade", np.zeros(shape, np.float32))]
    variants += [(f"trust b={m:g}", highlight_flow_trust(train.directions, seg.diffuse,
                                                         seg.highlight,
                                                         full_sphere=train.full_sphere,
                                                         margin=m, evidence=evidence,
                                                         sigma=sigma, executor=executor))
                 for m in margins]
    for label, trust in variants:
        start = time.time()
        maps = upsample_maps(train.directions, seg.lit, seg.highlight, levels=2,
                             full_sphere=train.full_sphere, executor=executor, flow_trust=trust,
                             levelset_params=dict(max_iterations=1))
        predicted = predict_with_highlights(train, test, seg.diffuse, maps)
        mean_trust = 1.0 if trust is None else float(trust.mean())
        rows.append((label, mean_trust, score(predicted)))
        print(f"  {name} {label}: {time.time() - start:.0f} s", file=sys.stderr)
    return rows


def main(argv: list[str] | None = None) -> int:
    import inspect
    import warnings

    from relume.validation import highlight_flow_trust

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="Multi/Object2/material7,scene,path,gilded-icon")
    parser.add_argument("--margins", default="1,1.5,2")
    parser.add_argument("--evidence", type=float, default=None,
                        help="highlight_flow_trust's evidence (default: its default)")
    parser.add_argument("--sigma", type=float, default=None,
                        help="highlight_flow_trust's sigma (default: its default)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", UserWarning)
    margins = [float(m) for m in args.margins.split(",") if m]
    defaults = inspect.signature(highlight_flow_trust).parameters
    args.evidence = defaults["evidence"].default if args.evidence is None else args.evidence
    args.sigma = defaults["sigma"].default if args.sigma is None else args.sigma
    print(f"trust map: sigma {args.sigma:g} px, evidence {args.evidence:g}")
    print(f"{'set':26s} {'highlights':14s} {'trust':>6s} {'PSNR':>6s} {'PSNR-hl':>8s} "
          f"{'PSNR-se':>8s} {'temporal':>9s}")
    for name in [s for s in args.sets.split(",") if s]:
        for label, trust, r in run_set(name, margins, args.workers, args.evidence, args.sigma):
            hl = r["psnr_highlights"]
            temporal = r.get("temporal_error")
            print(f"{name:26s} {label:14s} {trust:6.2f} {r['psnr']:6.2f} "
                  f"{hl if hl is not None else float('nan'):8.2f} {r['psnr_shadow_edges']:8.2f} "
                  f"{'' if temporal is None else f'{temporal:9.5f}'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
