"""Image synthesis (paper section 6): reconstruction from shadow maps, the robust SH
extrapolation, the image-based priors and the whole of section 6 on the analytic scene."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from relume.sphere import barycentric_weights, nearest_directions, real_sh, triangulate
from relume.blurred_shadows import (MeasuredBlurredShadows, blur_neighbours, blurred_shadow,
                                    blurred_shadows, measured_blurred_shadows)
from relume.priors import regularise
from relume.reconstruction import reconstruct
from relume.segmentation import pack_shadow_maps
from relume.synthesis import synthesise
from relume.synthetic import default_scene, dome_directions, render


def _target(directions, k):
    """Triangle and barycentric weights of direction k on the measured triangulation."""
    idx, w = barycentric_weights(triangulate(directions), k)
    return idx[0], w[0]


def _midpoint_of_triangle(directions, face=5):
    tri = triangulate(directions).triangles[face]
    k = directions[tri].sum(axis=0)
    return k / np.linalg.norm(k)


def _sh_field(directions, shape=(6, 5), seed=0):
    """D[j] = an exact two-band SH function of the light direction, per pixel and channel,
    positive on the dome (an affine function of the direction: constant + linear terms)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    coef = rng.uniform(-0.2, 0.2, size=(h, w, 4, 3))
    coef[:, :, 0, :] = rng.uniform(1.5, 2.5, size=(h, w, 3))   # the constant term dominates
    basis = real_sh(directions, 2)                              # (n, 4)
    return np.einsum("ju,hwuc->jhwc", basis, coef).astype(np.float32), coef


# ---------------------------------------------------------------------------------------------
# Reconstruction (paper 6.1)
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("state, low, high, face", [(1.0, 0.0, 1.0, 0), (0.0, 0.0, 0.1, 9)])
def test_reliable_corners_give_barycentric_interpolation(state, low, high, face):
    """All corners reliably lit (Sbar = 1) or reliably shadowed (Sbar = 0): plain interpolation."""
    d = dome_directions(45)
    diffuse = np.random.default_rng(face).uniform(low, high, size=(45, 8, 7, 3)).astype(np.float32)
    k = _midpoint_of_triangle(d, face=face)
    tri, w = _target(d, k)
    sbar = np.full((45, 8, 7), state, np.float32)
    reco = reconstruct(k, tri, w, sbar[0], sbar, diffuse, d)
    expected = sum(wi * diffuse[i] for i, wi in zip(tri, w))
    np.testing.assert_allclose(reco.image, expected, rtol=0, atol=1e-6)
    assert not reco.extrapolated.any() and not reco.uncertain.any()
    assert reco.image.dtype == np.float32


@pytest.mark.parametrize("outlier", [False, True])
def test_lit_hypothesis_extrapolates_the_sh_function(outlier):
    d = dome_directions(50)
    diffuse, coef = _sh_field(d)
    k = _midpoint_of_triangle(d, face=12)
    tri, w = _target(d, k)
    sbar = np.ones((50,) + diffuse.shape[1:3], np.float32)
    shadowed_corner = tri[np.argmax(w)]
    sbar[shadowed_corner] = 0.0                       # one corner saw the pixel in shadow...
    diffuse[shadowed_corner] *= 0.05                  # ...and recorded a shadowed value
    if outlier:                                       # a gross outlier among the lit samples
        _, near = nearest_directions(d, k, 8)
        bad = [j for j in near[0] if j not in tri][0]
        diffuse[bad] += 3.0
    sbar_k = np.ones(diffuse.shape[1:3], np.float32)
    reco = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d)
    truth = np.einsum("u,hwuc->hwc", real_sh(k, 2)[0], coef)
    assert reco.extrapolated.all()
    np.testing.assert_allclose(reco.lit_part, truth, atol=1e-4)
    np.testing.assert_allclose(reco.image, truth, atol=1e-4)
    interp = sum(wi * diffuse[i] for i, wi in zip(tri, w))
    assert np.abs(interp - truth).max() > 0.1        # plain interpolation would be far off
    if outlier:                                       # least squares alone is not robust
        plain = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d, robust="none")
        assert np.abs(plain.image - truth).max() > 1e-2
        huber = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d, robust="huber")
        assert np.abs(huber.image - truth).max() < np.abs(plain.image - truth).max()


def test_mixture_follows_blurred_shadow_of_target():
    d = dome_directions(40)
    diffuse = np.random.default_rng(3).uniform(0.2, 1, size=(40, 5, 5, 3)).astype(np.float32)
    k = _midpoint_of_triangle(d, face=3)
    tri, w = _target(d, k)
    sbar = np.ones((40, 5, 5), np.float32)
    sbar_k = np.full((5, 5), 0.3, np.float32)
    reco = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d)
    np.testing.assert_allclose(reco.image, 0.3 * reco.lit_part + 0.7 * reco.shadow_part,
                               atol=1e-6)
    assert reco.uncertain.all()


def test_never_nan_with_too_few_samples():
    d = dome_directions(40)
    rng = np.random.default_rng(4)
    diffuse = rng.uniform(0, 1, size=(40, 6, 6, 3)).astype(np.float32)
    k = _midpoint_of_triangle(d, face=7)
    tri, w = _target(d, k)
    sbar = np.zeros((40, 6, 6), np.float32)           # almost nothing was ever seen lit
    _, near = nearest_directions(d, k, 3)
    sbar[near[0][:2], :3] = 1.0                       # two lit samples on the top rows only
    sbar_k = np.full((6, 6), 0.6, np.float32)
    reco = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d)
    for image in (reco.image, reco.lit_part, reco.shadow_part):
        assert np.isfinite(image).all() and (image >= 0).all()
    assert reco.fallback[:3].all() and reco.uncertain.all()
    # with no lit sample at all the lit hypothesis falls back onto the shadowed one
    np.testing.assert_allclose(reco.lit_part[3:], reco.shadow_part[3:], atol=1e-6)
    # no sample in either state for the fit: min_samples larger than the candidates
    none = reconstruct(k, tri, w, sbar_k, np.full_like(sbar, 0.5), diffuse, d,
                       min_weight=0.9, sh_neighbours=4)
    assert np.isfinite(none.image).all()
    np.testing.assert_allclose(none.image, sum(wi * diffuse[i] for i, wi in zip(tri, w)),
                               atol=1e-6)


@pytest.mark.parametrize("sparse", [False, True])
def test_several_maps_of_one_target_reconstruct_as_each_alone(sparse):
    """``reconstruct`` of a list of maps (the sharp-shadow validation's two) shares the
    hypotheses and returns, bit for bit, what each map gives alone: the parts, the mix and
    every mask, fallbacks included (``sparse``: few samples lit at all)."""
    d = dome_directions(40)
    rng = np.random.default_rng(11)
    diffuse = rng.uniform(0, 1, size=(40, 12, 10, 3)).astype(np.float32)
    k = _midpoint_of_triangle(d, face=7)
    tri, w = _target(d, k)
    if sparse:
        sbar = np.zeros((40, 12, 10), np.float32)
        _, near = nearest_directions(d, k, 3)
        sbar[near[0][:2], :5] = 1.0
    else:
        sbar = rng.choice(np.array([0.0, 0.5, 1.0], np.float32), size=(40, 12, 10))
    sharp = (rng.uniform(size=(12, 10)) < 0.5).astype(np.float32)
    blurred = np.round(3 * rng.uniform(size=(12, 10))).astype(np.float32) / 3
    maps = [sharp, blurred, np.ones((12, 10), np.float32), np.zeros((12, 10), np.float32)]
    together = reconstruct(k, tri, w, maps, sbar, diffuse, d)
    assert len(together) == len(maps)
    for sbar_k, reco in zip(maps, together):
        alone = reconstruct(k, tri, w, sbar_k, sbar, diffuse, d)
        for name in ("image", "lit_part", "shadow_part", "extrapolated", "uncertain",
                     "fallback"):
            np.testing.assert_array_equal(getattr(reco, name), getattr(alone, name), name)
    assert together[0].fallback.any() and together[1].extrapolated.any()   # every case met
    assert not together[2].shadow_part.any() and not together[3].lit_part.any()


def test_zero_weights_reconstruct_black():
    d = dome_directions(20)
    diffuse = np.ones((20, 3, 3, 3), np.float32)
    sbar = np.ones((20, 3, 3), np.float32)
    reco = reconstruct([1.0, 0.0, -0.2], np.array([0, 1, 2]), np.zeros(3), sbar[0], sbar,
                       diffuse, d)
    assert (reco.image == 0).all() and not reco.uncertain.any()


# ---------------------------------------------------------------------------------------------
# Blurred shadow maps
# ---------------------------------------------------------------------------------------------

class _Maps:
    """A minimal stand-in for UpsampledMaps: directions, lit maps, highlights, triangles."""

    def __init__(self, directions, lit, n_measured):
        self.directions = directions
        self._lit = lit
        self.lit_packed = pack_shadow_maps(lit)[0]
        self.image_shape = lit.shape[1:] + (3,)
        self.level = np.where(np.arange(len(directions)) < n_measured, 0, 1)
        self.n_measured = n_measured
        self.shadow_trust = None

    def lit_all(self, indices=None):
        return self._lit if indices is None else self._lit[np.asarray(indices)]

    def lit(self, i):
        return self._lit[i]


def test_blurred_shadow_is_mean_of_nearest_maps():
    d = dome_directions(60)
    lit = np.random.default_rng(5).uniform(size=(60, 4, 5)) > 0.5
    maps = _Maps(d, lit, 30)
    near = blur_neighbours(d, d[[3, 40]], neighbours=10)
    assert near.shape == (2, 10) and near[0, 0] == 3 and near[1, 0] == 40
    expected = lit[near[1]].mean(axis=0)
    np.testing.assert_allclose(blurred_shadow(maps, 40), expected, atol=1e-6)
    # counted from the packed bits: exactly the float32 mean of the unpacked maps
    exact = (lit[near[1]].sum(axis=0, dtype=np.uint16) / np.float32(10)).astype(np.float32)
    np.testing.assert_array_equal(blurred_shadow(maps, 40), exact)
    many = blurred_shadows(maps, np.array([40]), neighbours=60)[0]   # all 60: under 256
    np.testing.assert_array_equal(many, (lit.sum(axis=0) / np.float32(60)).astype(np.float32))
    np.testing.assert_allclose(blurred_shadow(maps, d[40]), expected, atol=1e-6)
    both = blurred_shadows(maps, np.array([3, 40]))
    np.testing.assert_allclose(both[1], expected, atol=1e-6)
    measured = measured_blurred_shadows(maps)
    assert measured.shape == (30, 4, 5) and measured.dtype == np.float32
    np.testing.assert_allclose(measured[3], both[0])
    lazy = MeasuredBlurredShadows(maps)                # made map by map, the same numbers
    assert lazy.shape == measured.shape and len(lazy) == 30
    np.testing.assert_array_equal(lazy[7], measured[7])
    np.testing.assert_array_equal(lazy[np.array([29, 0, 7])], measured[[29, 0, 7]])
    assert sorted(lazy._maps) == [0, 7, 29]            # only the maps asked for were made
    np.testing.assert_array_equal(lazy[2:5], measured[2:5])
    np.testing.assert_array_equal(np.asarray(lazy), measured)


# ---------------------------------------------------------------------------------------------
# Image-based priors (paper 6.2)
# ---------------------------------------------------------------------------------------------

def _textured(seed, shape=(40, 48)):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.2, 1.0, size=shape + (3,)).astype(np.float32)
    return base


def test_regularise_only_changes_uncertain_pixels_and_is_deterministic():
    truth = _textured(6)
    sources = np.stack([truth * s for s in (0.8, 1.3, 0.6)])
    estimate = truth.copy()
    uncertain = np.zeros(truth.shape[:2], bool)
    uncertain[10:22, 15:30] = True
    estimate[uncertain] += np.random.default_rng(7).normal(0, 0.1, (uncertain.sum(), 3))
    out = regularise(estimate, uncertain, sources, seed=3)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[~uncertain], estimate[~uncertain])
    again = regularise(estimate, uncertain, sources, seed=3)
    np.testing.assert_array_equal(out, again)
    # the sources are the truth up to a scale: the priors pull the noisy pixels back to it
    before = np.abs(estimate - truth)[uncertain].mean()
    after = np.abs(out - truth)[uncertain].mean()
    assert after < 0.5 * before
    np.testing.assert_array_equal(regularise(estimate, np.zeros_like(uncertain), sources),
                                  estimate)


# ---------------------------------------------------------------------------------------------
# End to end on the analytic scene
# ---------------------------------------------------------------------------------------------

def _psnr(a, b, mask=None):
    a, b = np.clip(a, 0, 1), np.clip(b, 0, 1)             # the displayable range
    if mask is not None:
        a, b = a[mask], b[mask]
    return 10 * np.log10(1.0 / np.mean((a - b) ** 2))


@pytest.fixture(scope="module")
def scene_run():
    """96x72 analytic scene under a 50-light dome, segmented and upsampled one level; the
    targets are a subset of the level-1 midpoints, with ground-truth renders.

    One level of subdivision gives ~4 upsampled directions per measured one where the paper's
    two levels give ~15, so the blur of ``Sbar`` uses 3 neighbours instead of the paper's 10:
    the same angular extent relative to the measured spacing."""
    from relume.segmentation import segment_field
    from relume.upsampling import upsample_maps

    scene = default_scene(96, 72)
    d = dome_directions(50)
    measured = render(scene, d, outputs=("images", "lit"))
    seg = segment_field(measured.to_field())
    maps = upsample_maps(d, seg.lit, seg.highlight, levels=1)
    targets = np.flatnonzero(maps.level == 1)[::4]
    truth = render(scene, maps.directions[targets],
                   outputs=("images", "penumbra", "highlight"))
    neighbours = 3
    sbar = measured_blurred_shadows(maps, neighbours=neighbours)
    out = {"linear": [], "noprior": [], "prior": []}
    for k in targets:
        tri, w = maps.triangle[k], maps.weights[k]
        out["linear"].append(sum(wi * measured.images[i] for i, wi in zip(tri, w)))
        out["noprior"].append(synthesise(int(k), maps, seg.diffuse, sbar, priors=False,
                                         neighbours=neighbours)[0])
        out["prior"].append(synthesise(int(k), maps, seg.diffuse, sbar, priors=True,
                                       neighbours=neighbours)[0])
    corners = measured.lit[maps.triangle[targets]]                 # (t, 3, H, W)
    used = (maps.weights[targets] > 1e-6)[:, :, None, None]
    disagree = np.any(corners & used, axis=1) & ~np.all(corners | ~used, axis=1)
    box = np.ones((1, 5, 5), bool)
    region = binary_dilation(truth.penumbra, box) | binary_dilation(disagree, box)
    return {k: np.stack(v) for k, v in out.items()}, truth.images, region


def test_synthesis_beats_linear_blending_at_shadow_boundaries(scene_run):
    images, truth, region = scene_run
    psnr = {k: (_psnr(v, truth), _psnr(v, truth, region)) for k, v in images.items()}
    for method in ("noprior", "prior"):
        assert psnr[method][1] > psnr["linear"][1] + 0.1, psnr       # shadow-boundary region
        assert psnr[method][0] > psnr["linear"][0] - 0.5, psnr       # whole image
    for v in images.values():
        assert np.isfinite(v).all()


def test_synthesise_stats_and_config():
    """The pipeline's call: ``synthesise(index, maps, D, sbar, priors, config=...)``."""
    from relume.config import Config
    from relume.upsampling import upsample_maps

    d = dome_directions(12)
    lit = np.ones((12, 16, 16), bool)
    maps = upsample_maps(d, lit, np.zeros((12, 16, 16, 3), np.float32), levels=1)
    diffuse = np.random.default_rng(8).uniform(0.1, 1, (12, 16, 16, 3)).astype(np.float32)
    sbar = measured_blurred_shadows(maps, neighbours=10)
    image, stats = synthesise(len(d) + 2, maps, diffuse, sbar, priors=True, config=Config())
    k = len(d) + 2
    expected = sum(wi * diffuse[i] for i, wi in zip(maps.triangle[k], maps.weights[k]))
    np.testing.assert_allclose(image, expected, atol=1e-6)     # all lit: plain interpolation
    assert stats.extrapolated_share == 0 and stats.regularised_share == 0


# ---------------------------------------------------------------------------------------------
# Where the capture allows sharp shadow maps (our addition to 6.1)
# ---------------------------------------------------------------------------------------------

def _moving_shadow_edge(jump: bool, size: int = 48):
    """A vertical shadow edge: pixels left of ``x0`` are in shadow. ``x0`` follows the light
    (a straight edge that translates, which the level-set midpoint reproduces) or jumps to a
    random place for every light (shadow maps that say nothing about the next light)."""
    from relume.synthetic import ring_directions

    directions = ring_directions([30, 45, 60, 75], [12, 12, 12, 12])
    rng = np.random.default_rng(5)
    xx = np.arange(size, dtype=np.float32)[None, :].repeat(size, axis=0)
    lit = np.zeros((len(directions), size, size), bool)
    diffuse = np.zeros((len(directions), size, size, 3), np.float32)
    for i, d in enumerate(directions):
        x0 = rng.uniform(8, size - 8) if jump else size / 2 + 16 * d[0]
        lit[i] = xx >= x0
        diffuse[i] = np.where(lit[i], 0.3 + 0.5 * d[2], 0.02)[..., None]
    return directions, lit, diffuse


def test_sharp_shadows_trusted_where_the_edge_moves_smoothly_not_where_it_jumps():
    from relume.validation import sharp_shadow_trust

    trust = {}
    for jump in (False, True):
        directions, lit, diffuse = _moving_shadow_edge(jump)
        sbar = np.mean([np.roll(lit, s, axis=0) for s in (-1, 0, 1)], axis=0).astype(np.float32)
        trust[jump] = sharp_shadow_trust(directions, lit, diffuse, sbar)
    assert trust[False].shape == (48, 48) and 0 <= trust[True].min() and trust[False].max() <= 1
    band = np.s_[8:40, 12:36]            # where the edges pass
    assert trust[False][band].mean() > 0.7
    assert trust[True][band].mean() < 0.3


def test_target_shadow_mixes_own_and_blurred_maps_by_the_trust():
    from relume.blurred_shadows import target_shadow

    d = dome_directions(30)
    lit = np.random.default_rng(2).uniform(size=(30, 6, 5)) > 0.5
    maps = _Maps(d, lit, 20)
    blurred = blurred_shadow(maps, 7)
    np.testing.assert_array_equal(target_shadow(maps, 7), blurred)        # no trust: the paper
    maps.shadow_trust = np.zeros((6, 5), np.float32)
    np.testing.assert_allclose(target_shadow(maps, 7), blurred, atol=1e-7)
    maps.shadow_trust = np.ones((6, 5), np.float32)
    np.testing.assert_array_equal(target_shadow(maps, 7), lit[7].astype(np.float32))
