"""Level-set blending of shadow maps (paper section 5.2, Whitaker 2000): analytic shapes and the
synthetic renderer's true cast shadows.

Cross-fade baselines: the average of two *binary* masks thresholded at 0.5 is ambiguous (it is
exactly 0.5 wherever the masks differ), so it is either the intersection or the union of the
shadows; the tests compare with the better of the two, and with the thresholded cross-fade of
the *smoothed* masks ``(G*S_i + G*S_j) / 2 >= 0.5`` (same sigma = 1 as the blend), which finds
the mid-line itself for gaps up to a few sigma and degrades beyond.
"""

from __future__ import annotations

import numpy as np
import pytest

from relume.levelset import (_evolve, blend_shadow_maps, evolve, overlap_ratio,
                             shadow_components, smooth_mask, stable_dt)


def ellipse(shape, cy, cx, rx, ry=None):
    """Bool mask of an axis-aligned ellipse (pixel centres at +0.5)."""
    ry = rx if ry is None else ry
    y, x = np.mgrid[:shape[0], :shape[1]] + 0.5
    return ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 <= 1


def iou(a, b):
    return np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1)


def moved_disc(frac, radius=20.0, shape=(100, 220), ry=None):
    """Shadow masks of an ellipse moved by ``frac`` of its width along x: (i, j, half way)."""
    d = frac * 2 * radius
    si = ellipse(shape, 50, 60, radius, ry)
    sj = ellipse(shape, 50, 60 + d, radius, ry)
    sm = ellipse(shape, 50, 60 + d / 2, radius, ry)
    return si, sj, sm


def crossfades(si, sj, sm):
    """IoU with the half-way shadow of the best binary cross-fade and of the smoothed one."""
    binary = max(iou(si & sj, sm), iou(si | sj, sm))
    smooth = (smooth_mask(~si) + smooth_mask(~sj)) / 2 >= 0.5
    return binary, iou(~smooth, sm)


@pytest.mark.parametrize("frac", [0.1, 0.2, 0.3, 0.4])
@pytest.mark.parametrize("ry", [None, 12.0])
def test_translated_shadow_lands_half_way(frac, ry):
    si, sj, sm = moved_disc(frac, ry=ry)
    out, info = blend_shadow_maps(~si, ~sj, return_info=True)
    ls = iou(~out, sm)
    binary, smooth = crossfades(si, sj, sm)
    assert info.settled and not info.vanished
    # METHOD.md's stopping rule alone converges to the same blend, in 3-5x the steps
    unsettled, reference = blend_shadow_maps(~si, ~sj, return_info=True, settle_steps=0)
    assert reference.converged and not reference.settled
    assert info.iterations < reference.iterations / 2
    np.testing.assert_array_equal(out, unsettled)
    assert ls >= 0.85
    assert ls >= binary + 0.1               # the binary cross-fade is never half way
    assert ls >= smooth - 0.005             # never worse than the smoothed cross-fade ...
    if frac >= 0.3:
        assert ls >= smooth + 0.02          # ... and clearly better once the gap >> sigma


def test_blend_is_the_confocal_ellipse():
    """Why large moves shrink: fronts move along their normals and meet where the distances to
    both boundaries are equal, i.e. on ``|p - c_i| + |p - c_j| = 2 r``: an ellipse with foci at
    the two centres and semi-axes ``r`` and ``sqrt(r^2 - d^2 / 4)`` (area share
    ``sqrt(1 - (d / 2r)^2)``: 0.92 at 0.4 widths, 0.80 at 0.6, 0 at 1.0)."""
    r = 20.0
    for frac in (0.4, 0.6):
        d = frac * 2 * r
        si, sj, _ = moved_disc(frac, radius=r)
        out = blend_shadow_maps(~si, ~sj)
        predicted = ellipse(si.shape, 50, 60 + d / 2, r, np.sqrt(r * r - d * d / 4))
        assert iou(~out, predicted) >= 0.95


def test_one_dimensional_steps_meet_in_the_middle():
    lit_i = np.zeros((9, 80), bool)
    lit_j = np.zeros((9, 80), bool)
    lit_i[:, :20] = True
    lit_j[:, :44] = True
    out = blend_shadow_maps(lit_i, lit_j)
    assert np.all(out[:, :32]) and not np.any(out[:, 32:])


@pytest.mark.parametrize("frac", [0.6, 1.0, 1.5])
def test_large_moves_shrink_and_are_reported(frac):
    """Paper section 7.1: the blend of a shadow moving by more than about half its width
    shrinks (0.6 widths: to ~80 % of its area, not yet reported); shadows that do not overlap
    blend to nothing (1.0, 1.5 widths), which ``info.vanished`` / ``info.warning`` report."""
    si, sj, sm = moved_disc(frac)
    out, info = blend_shadow_maps(~si, ~sj, return_info=True)
    share = info.area_blend / info.area_i
    if frac < 1.0:
        assert 0.7 < share < 0.9 and not info.vanished
        assert iou(~out, sm) > 0.75
    else:
        assert info.overlap == 0.0
        assert share < 0.01
        assert info.vanished and "section 7.1" in info.warning
        # 1.0 widths: the discs touch (one 8-connected component); 1.5: two, both lost
        assert len(info.components) == (1 if frac == 1.0 else 2)


def test_shadow_only_in_one_input_is_reported():
    si = ellipse((60, 60), 30, 30, 10)
    out, info = blend_shadow_maps(~si, np.ones_like(si), return_info=True)
    assert info.vanished and info.components == [(info.area_i, 0, info.area_blend)]


def test_identical_inputs_take_no_iterations():
    lit = ~ellipse((50, 70), 25, 30, 12)
    lit[5, :] = False                        # a thin shared feature survives untouched
    out, info = blend_shadow_maps(lit, lit.copy(), return_info=True)
    assert np.array_equal(out, lit)
    assert info.iterations == 0 and info.converged and not info.vanished


def test_fixed_structures_are_kept():
    si, sj, _ = moved_disc(0.2)
    line = np.zeros_like(si)
    line[50, :] = True                       # 1 px shadow line in both maps, crossing the move
    out = blend_shadow_maps(~(si | line), ~(sj | line))
    assert not np.any(out[50, :])
    # without keep_agreement the re-quantised smoothing erases the line near the moving edge
    out = blend_shadow_maps(~(si | line), ~(sj | line), keep_agreement=False)
    assert np.any(out[50, :])
    far = np.ones_like(si)
    far[:, :30] = False
    out = blend_shadow_maps(~si & far, ~sj & far)
    assert not np.any(out[:, :30])


def test_symmetric():
    rng = np.random.default_rng(3)
    si = ellipse((80, 120), 40, 50, 18, 11)
    sj = ellipse((80, 120), 45, 62, 14, 15)
    si |= rng.random(si.shape) < 0.01        # salt noise, as in real shadow maps
    sj |= rng.random(sj.shape) < 0.01
    assert np.array_equal(blend_shadow_maps(~si, ~sj), blend_shadow_maps(~sj, ~si))


def test_convergence_and_stall_flags():
    si, sj, _ = moved_disc(0.3)
    u0, v0 = smooth_mask(~si), smooth_mask(~sj)
    _, _, history = evolve(u0, v0, settle_steps=0)
    assert np.all(np.diff(history) < 0) and history[-1] < 1e-3
    _, info = blend_shadow_maps(~si, ~sj, min_decrease=0.5, return_info=True)
    assert info.stalled and not info.converged and not info.settled
    _, info = blend_shadow_maps(~si, ~sj, max_iterations=5, return_info=True)
    assert info.iterations == 5 and not info.converged and not info.stalled
    assert not info.settled


def test_a_blend_stops_once_its_meeting_image_has_settled():
    """``settle_steps``: the evolution stops at the first multiple of ``settle_steps`` at which
    the re-quantised meeting image is what it was ``settle_steps`` steps before, where the
    tolerance is out of reach; the blend is the one of the full evolution."""
    si, sj, _ = moved_disc(0.3)
    unreachable = dict(tolerance=1e-12, min_decrease=0.0, max_iterations=400)
    full, long = blend_shadow_maps(~si, ~sj, return_info=True, settle_steps=0, **unreachable)
    assert long.iterations == 400 and not (long.converged or long.stalled or long.settled)
    for settle in (5, 10, 20):
        out, info = blend_shadow_maps(~si, ~sj, return_info=True, settle_steps=settle,
                                      **unreachable)
        assert info.settled and not info.stalled and not info.converged
        assert info.iterations % settle == 0 and info.iterations < 150
        np.testing.assert_array_equal(out, full)
    u0, v0 = smooth_mask(~si), smooth_mask(~sj)
    steps = [len(evolve(u0, v0, settle_steps=s, **unreachable)[2]) - 1 for s in (10, 0)]
    assert steps[0] < steps[1] == 400


def test_time_step_stability():
    """Central differences, sigma = 1 (max |grad| 0.36): dt up to 1.5 stays in [0, 1] with a
    monotone decrease and the same blend as dt = 0.1; dt = 2 blows up (unless capped by
    ``stable_dt``, which ``evolve`` applies)."""
    si, sj, _ = moved_disc(0.3)
    u0, v0 = smooth_mask(~si), smooth_mask(~sj)
    active = u0 != v0
    reference = None
    for dt in (0.1, 0.5, 1.0, 1.5):
        u, v, _, h = _evolve(u0.copy(), v0.copy(), active, np.float32(dt), 1e-3, 5000, -1.0)
        assert np.all(np.diff(h) <= 0)
        assert min(u.min(), v.min()) > -1e-3 and max(u.max(), v.max()) < 1 + 1e-3
        blend = (u + v) / 2 >= 0.5
        reference = blend if reference is None else reference
        assert np.count_nonzero(blend != reference) <= 4
    u, v, _, _ = _evolve(u0.copy(), v0.copy(), active, np.float32(2.0), 1e-3, 5000, -1.0)
    assert max(u.max(), v.max()) > 2                      # unstable
    assert stable_dt(u0, v0, 2.0) < 1.5
    u, v, _ = evolve(u0, v0, dt=2.0)
    assert max(u.max(), v.max()) < 1 + 1e-3               # capped, stable


def test_overlap_ratio():
    a = ellipse((40, 80), 20, 20, 8)
    assert overlap_ratio(a, a) == 1.0
    assert overlap_ratio(a, np.roll(a, 30, axis=1)) == 0.0
    assert overlap_ratio(a, np.zeros_like(a)) == 1.0
    assert 0 < overlap_ratio(a, np.roll(a, 5, axis=1)) < 1


def test_rendered_cast_shadows_at_the_midpoint_direction():
    """True cast shadows of the synthetic scene for two lights 10 degrees apart: the blend of
    the two end masks matches the true mask at the normalised mid direction on the plane."""
    from relume.synthetic import default_scene, render

    def direction(elevation, azimuth):
        e, a = np.radians(elevation), np.radians(azimuth)
        return [np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)]

    ends = np.array([direction(35, 120), direction(35, 130)])
    mid = ends.sum(axis=0) / np.linalg.norm(ends.sum(axis=0))
    r = render(default_scene(192, 144), np.vstack([ends, mid]), outputs=("lit",))
    lit_i, lit_j, lit_k = r.lit
    plane = r.surface_id == -1
    out, info = blend_shadow_maps(lit_i, lit_j, return_info=True)
    truth = ~lit_k & plane
    ls = iou(~out & plane, truth)
    binary = max(iou(~(lit_i | lit_j) & plane, truth), iou(~(lit_i & lit_j) & plane, truth))
    assert (info.converged or info.settled) and not info.vanished
    assert ls >= 0.85 and ls >= binary + 0.05


def test_differences_that_cannot_reach_a_region_are_dropped_and_its_blend_kept() -> None:
    from relume.levelset import blend_margin, differences_reaching

    lit_i = np.ones((96, 160), bool)
    lit_j = lit_i.copy()
    lit_i[20:60, 10:40] = False           # a shadow that moves into the region
    lit_j[20:60, 30:70] = False
    lit_i[70:90, 120:150] = False         # one far from it
    region = (slice(10, 70), slice(60, 100))
    reduced = differences_reaching(lit_i, lit_j, region, blend_margin())
    assert np.array_equal(reduced[:, :80], lit_j[:, :80])
    assert np.array_equal(reduced[:, 110:], lit_i[:, 110:])
    np.testing.assert_array_equal(blend_shadow_maps(lit_i, reduced)[region],
                                  blend_shadow_maps(lit_i, lit_j)[region])


def test_shadow_components_count_each_maps_shadow_per_component_of_the_union():
    """The areas of ``shadow_i``, ``shadow_j`` and the blend in every 8-connected component of
    ``shadow_i | shadow_j``, against a count per component; small components are left out."""
    from scipy import ndimage

    rng = np.random.default_rng(4)
    shadow_i = ndimage.gaussian_filter(rng.normal(size=(90, 130)), 3) > 0.05
    shadow_j = np.roll(shadow_i, 2, axis=1)
    blend = np.roll(shadow_i, 1, axis=1) & ~(rng.random(shadow_i.shape) < 0.1)
    labels, n = ndimage.label(shadow_i | shadow_j, structure=np.ones((3, 3), bool))
    want = []
    for label in range(1, n + 1):
        inside = labels == label
        areas = tuple(int(np.count_nonzero(s & inside)) for s in (shadow_i, shadow_j, blend))
        if 0.5 * (areas[0] + areas[1]) >= 20:
            want.append(areas)
    assert 3 < len(want) < n
    assert shadow_components(shadow_i, shadow_j, blend, min_area=20) == want


def sweep_evolve(u, v, active, dt, tolerance, max_iterations, min_decrease, settle_steps):
    """The evolution as a whole-window sweep in numpy, every step over every pixel (clamped
    central differences in float64 of float32 differences, images stored as float32, the
    mean summed in raster order): what ``_evolve``'s runs and border pixels must give."""
    h, w = u.shape
    right, left = np.minimum(np.arange(w) + 1, w - 1), np.maximum(np.arange(w) - 1, 0)
    below, above = np.minimum(np.arange(h) + 1, h - 1), np.maximum(np.arange(h) - 1, 0)

    def speed(a):
        gx = 0.5 * (a[:, right] - a[:, left]).astype(np.float64)
        gy = 0.5 * (a[below] - a[above]).astype(np.float64)
        return np.float64(dt) * np.sqrt(gx * gx + gy * gy)

    def mean(a, b):
        terms = np.abs(a - b)[active].astype(np.float64)
        return (np.cumsum(terms)[-1] if terms.size else 0.0) / max(int(active.sum()), 1)

    history = [mean(u, v)]
    if history[0] < tolerance:
        return u, v, history
    meeting = u + v >= 1.0
    for step in range(1, max_iterations + 1):
        d = (v - u).astype(np.float64)
        u, v = (u + speed(u) * d).astype(np.float32), (v - speed(v) * d).astype(np.float32)
        history.append(mean(u, v))
        if history[-1] < tolerance or history[-1] > history[-2] * (1.0 - min_decrease):
            break
        if settle_steps and step % settle_steps == 0:
            now = u + v >= 1.0
            if np.array_equal(now, meeting):
                break
            meeting = now
    return u, v, history


@pytest.mark.parametrize("shape", [(1, 40), (2, 30), (3, 3), (37, 53)])
@pytest.mark.parametrize("run_gap", [1, 8, 64])
def test_the_evolution_of_runs_is_a_sweep_of_the_whole_window_bit_for_bit(shape, run_gap):
    """``_evolve`` steps only the moving pixels, as runs along rows and the border pixels one
    by one; it gives the bits of a sweep over the whole window (:func:`sweep_evolve`), with
    moving pixels on every border, still pixels inside runs and windows too thin for a run."""
    rng = np.random.default_rng(sum(shape) + run_gap)
    u0 = smooth_mask(rng.random(shape) < 0.5)
    v0 = smooth_mask(rng.random(shape) < 0.5)
    keep = rng.random(shape) < 0.2
    v0[keep] = u0[keep]                                     # still pixels among moving ones
    active = (u0 != v0) & (rng.random(shape) < 0.8)         # a mean over part of them
    for settle in (0, 5):
        args = (np.float32(0.9), 1e-4, 60, 1e-5, settle)
        u, v, steps, history = _evolve(u0.copy(), v0.copy(), active, *args, run_gap)
        want_u, want_v, want_history = sweep_evolve(u0.copy(), v0.copy(), active, *args)
        assert steps == len(want_history) - 1 > 0
        assert u.tobytes() == want_u.tobytes() and v.tobytes() == want_v.tobytes()
        assert history.tobytes() == np.array(want_history).tobytes()
