"""Random numbers by position, not by order (issue 10, point 2): the counter-based generator of
:mod:`relume.patches`, and PatchMatch, hole filling and the priors drawing the same numbers for
a pixel however the image is split into calls."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from relume.inpaint import fill_holes
from relume.patches import candidate_centres, patchmatch, random_int, random_key
from relume.priors import regularise

CHI2_9_DOF_999 = 27.88          # 99.9th percentile of chi-square with 9 degrees of freedom


def _texture(rng, height, width, sigma=1.0):
    return cv2.GaussianBlur(rng.random((height, width, 3)).astype(np.float32), (0, 0), sigma)


def _chi2_10_bins(values):
    counts = np.bincount(values, minlength=10)
    expected = len(values) / 10.0
    return float(((counts - expected) ** 2 / expected).sum())


# ---------------------------------------------------------------------------------------------
# the generator
# ---------------------------------------------------------------------------------------------

def test_keys_and_draws_are_pure_functions_of_the_key():
    key = random_key(7, image=3, pass_index=2, iteration=1, y=10, x=20)
    assert key == random_key(7, image=3, pass_index=2, iteration=1, y=10, x=20)
    assert [random_int(key, d, 0, 100) for d in range(20)] == \
        [random_int(key, d, 0, 100) for d in range(20)]


def test_every_part_of_the_key_changes_the_stream():
    base = dict(seed=7, image=3, pass_index=2, iteration=1, y=10, x=20)
    streams = {tuple(random_int(random_key(**base), d, 0, 1 << 30) for d in range(4))}
    for part in base:
        for delta in (1, 2):
            changed = dict(base, **{part: base[part] + delta})
            streams.add(tuple(random_int(random_key(**changed), d, 0, 1 << 30)
                              for d in range(4)))
    assert len(streams) == 1 + 2 * len(base)
    keys = {random_key(0, iteration=it, y=y, x=x)
            for it in range(3) for y in range(40) for x in range(40)}
    assert len(keys) == 3 * 40 * 40                     # no two pixels share a key
    assert random_key(-1) == random_key((1 << 64) - 1)   # the seed is taken modulo 2^64


def test_draws_are_roughly_uniform_along_a_stream_and_across_pixels():
    key = random_key(0, y=5, x=9)
    along = np.array([random_int(key, d, 0, 10) for d in range(5000)])
    across = np.array([random_int(random_key(0, y=y, x=x), 0, 0, 10)
                       for y in range(70) for x in range(70)])
    assert _chi2_10_bins(along) < CHI2_9_DOF_999
    assert _chi2_10_bins(across) < CHI2_9_DOF_999
    # neighbouring pixels' first draws are not correlated (the kernel draws once per pixel)
    grid = across.reshape(70, 70).astype(float)
    assert abs(np.corrcoef(grid[:, 1:].ravel(), grid[:, :-1].ravel())[0, 1]) < 0.05


@pytest.mark.parametrize("low, high", [(0, 1), (5, 6), (-3, 4), (0, 2), (-7, -2),
                                       (0, 3 << 32)])
def test_draws_stay_in_range_and_reach_both_ends(low, high):
    key = random_key(1, y=2, x=3)
    values = np.array([random_int(key, d, low, high) for d in range(400)])
    assert values.min() >= low and values.max() < high
    if high - low <= 8:
        assert values.min() == low and values.max() == high - 1
    else:
        assert values.max() >= 1 << 32          # the large-range path uses all 64 bits
    with pytest.raises(ValueError, match="empty range"):
        random_int(key, 0, 4, 4)


# ---------------------------------------------------------------------------------------------
# PatchMatch: draws keyed by the pixel of the whole image
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    sources = np.stack([_texture(rng, 48, 40), _texture(rng, 48, 40)])
    target = 0.5 * sources[0, 4:44, 2:34] + 0.5 * _texture(rng, 40, 32)
    return target, sources


def test_random_initialisation_of_a_crop_equals_that_of_the_whole_target(scene):
    target, sources = scene
    whole = patchmatch(target, sources, iterations=0, seed=4, image=2, pass_index=1)
    rows, cols = slice(9, 31), slice(5, 27)
    crop = patchmatch(target[rows, cols], sources, iterations=0, seed=4, image=2, pass_index=1,
                      origin=(9, 5))
    for field in ("index", "y", "x"):
        np.testing.assert_array_equal(getattr(crop, field), getattr(whole, field)[rows, cols])
    unplaced = patchmatch(target[rows, cols], sources, iterations=0, seed=4, image=2,
                          pass_index=1)
    assert (unplaced.y != crop.y).mean() > 0.9     # the origin is what makes them agree


def test_random_initialisation_draws_the_documented_key(scene):
    target, sources = scene
    radius = 3
    candidates = np.flatnonzero(candidate_centres(np.ones(sources.shape[:3], bool), radius))
    nnf = patchmatch(target[5:15, 7:19], sources, radius=radius, iterations=0, seed=4, image=2,
                     pass_index=1, origin=(5, 7))
    plane = sources.shape[1] * sources.shape[2]
    for y, x in ((0, 0), (3, 8), (9, 11)):
        key = random_key(4, image=2, pass_index=1, iteration=0, y=5 + y, x=7 + x)
        flat = candidates[random_int(key, 0, 0, candidates.size)]
        assert (nnf.index[y, x], nnf.y[y, x] * sources.shape[2] + nnf.x[y, x]) == \
            (flat // plane, flat % plane)


def test_random_search_of_a_crop_equals_that_of_the_whole_target(scene):
    """Isolated target pixels (no masked neighbour to propagate from) depend on their own draws
    only: in a crop that holds their whole windows they end on the same match."""
    target, sources = scene
    mask = np.zeros(target.shape[:2], bool)
    mask[3::5, 3::5] = True
    whole = patchmatch(target, sources, radius=2, iterations=3, target_mask=mask, seed=9,
                       image=1, pass_index=3)
    rows, cols = slice(10, 36), slice(6, 31)        # masked pixels >= 2 px from the crop edge
    crop = patchmatch(target[rows, cols], sources, radius=2, iterations=3,
                      target_mask=mask[rows, cols], seed=9, image=1, pass_index=3,
                      origin=(10, 6))
    inner = mask[rows, cols]
    assert inner.sum() >= 16
    for field in ("index", "y", "x", "distance"):
        np.testing.assert_array_equal(getattr(crop, field)[inner],
                                      getattr(whole, field)[rows, cols][inner])


def test_seed_image_and_pass_change_the_draws(scene):
    target, sources = scene
    base = patchmatch(target, sources, iterations=0, seed=4, image=2, pass_index=1)
    for change in (dict(seed=5), dict(image=3), dict(pass_index=2)):
        options = dict(dict(seed=4, image=2, pass_index=1), **change)
        other = patchmatch(target, sources, iterations=0, **options)
        assert (other.y != base.y).mean() > 0.9, change
    with pytest.raises(ValueError, match="origin"):
        patchmatch(target, sources, iterations=0, origin=(-1, 0))


# ---------------------------------------------------------------------------------------------
# callers: hole groups and tiles
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def wide_texture():
    rng = np.random.default_rng(2)
    return _texture(rng, 64, 128, sigma=1.5)


def test_a_hole_group_fills_the_same_with_or_without_other_groups(wide_texture):
    """Two holes far apart are two groups with disjoint crops; the second one (in scan order)
    must not fill differently because another group was filled before it. (``locality=0``:
    the locality term is scaled by the variance of all known pixels of the image, which the
    other hole changes.)"""
    image = wide_texture
    first = np.zeros(image.shape[:2], bool)
    first[5:13, 100:108] = True
    second = np.zeros(image.shape[:2], bool)
    second[30:38, 12:20] = True
    both = fill_holes(image, first | second, locality=0.0, seed=3, image_index=4)
    alone = fill_holes(image, second, locality=0.0, seed=3, image_index=4)
    np.testing.assert_array_equal(both[second], alone[second])
    np.testing.assert_array_equal(both, fill_holes(image, first | second, locality=0.0, seed=3,
                                                   image_index=4))
    other_image = fill_holes(image, second, locality=0.0, seed=3, image_index=5)
    assert not np.array_equal(other_image[second], alone[second])


def test_regularise_is_the_same_in_tiles_of_32_and_64_when_tiles_change_nothing_else():
    """Two uncertain blobs in different 32-tiles of one 64-tile. The tiling changes neither
    which pixels are searched together (the blobs are far apart, so nothing propagates between
    them) nor what the search can reach (search radius 3: the matches move at most 4 px per
    pass, 12 px in 3 passes, which stays inside the smaller tile boxes). So only the draws
    could differ, and they are keyed by position."""
    rng = np.random.default_rng(8)
    truth = _texture(rng, 64, 64, sigma=1.5) + 0.2
    sources = np.stack([truth * s for s in (0.8, 1.2, 0.9)])
    sources += rng.normal(0, 0.02, sources.shape).astype(np.float32)
    uncertain = np.zeros((64, 64), bool)
    uncertain[12:18, 12:18] = True                 # centres 9:21 x 9:21, tile (0:32, 0:32)
    uncertain[12:18, 45:51] = True                 # centres 9:21 x 42:54, tile (0:32, 32:64)
    estimate = truth.copy()
    estimate[uncertain] += rng.normal(0, 0.1, (uncertain.sum(), 3)).astype(np.float32)
    options = dict(search_radius=3, iterations=3, image=6)
    small = regularise(estimate, uncertain, sources, seed=1, tile=32, **options)
    large = regularise(estimate, uncertain, sources, seed=1, tile=64, **options)
    np.testing.assert_array_equal(small, large)
    reseeded = regularise(estimate, uncertain, sources, seed=2, tile=64, **options)
    assert not np.array_equal(reseeded, large)     # the draws do matter to the result
