"""Segmentation (paper section 4; METHOD.md "Segmentation"), checked against the analytic
renderer, which knows the true highlights and visibility."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from relume import synthetic
from relume.color import all_channels, luminance
from relume.segmentation import (format_ring_report, grow_lit, highlight_masks, level_seeds,
                                 light_graph, pack_shadow_maps, reference_image,
                                 separate_highlight, shadow_maps, shadow_seeds,
                                 shadow_share_per_ring, smoothed_luminance, unpack_shadow_maps)

WIDTH, HEIGHT = 96, 72
SYNTHRTI_RINGS = ([10, 30, 50, 70, 90], [18, 12, 10, 8, 1])   # the 49-light SynthRTI dome


@pytest.fixture(scope="module")
def dome():
    """The default scene under a 120-light dome, with the ground truth."""
    scene = synthetic.default_scene(WIDTH, HEIGHT)
    return synthetic.render(scene, synthetic.dome_directions(120),
                            outputs=("images", "diffuse", "specular", "highlight", "cast_shadow",
                                     "penumbra"))


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_all_channels_is_numpys_all_over_the_last_axis(channels) -> None:
    test = np.random.default_rng(channels).random((5, 9, channels)) > 0.3
    np.testing.assert_array_equal(all_channels(test), test.all(axis=-1))
    assert all_channels(test[0]).shape == (9,)


def test_reference_image_by_blocks_is_the_per_pixel_rank(tmp_path) -> None:
    """P in blocks of a zarr store's chunks (uneven at the edges) equals the rank computed on
    the whole stack at once."""
    import zarr

    images = np.random.default_rng(3).random((7, 45, 38, 3), dtype=np.float32)
    rank = int(round(0.9 * 6))
    whole = np.sort(luminance(images), axis=0)[rank]
    store = zarr.create_array(str(tmp_path / "images.zarr"), shape=images.shape,
                              dtype="float32", chunks=(1, 16, 16, 3))
    store[...] = images
    np.testing.assert_array_equal(reference_image(images), whole)
    np.testing.assert_array_equal(reference_image(store, rows_per_chunk=16, cols_per_chunk=16),
                                  whole)
    np.testing.assert_array_equal(reference_image(images, rows_per_chunk=10, cols_per_chunk=7),
                                  whole)


@pytest.fixture(scope="module")
def dome_masks(dome):
    return highlight_masks(dome.images, reference_image(dome.images))


@pytest.fixture(scope="module")
def dome_lit(dome):
    return shadow_maps(dome.diffuse, dome.directions)


@pytest.fixture(scope="module")
def matte_rings():
    """A plane without spheres (matte, no cast shadow) under the SynthRTI-like dome, with noise."""
    scene = synthetic.default_scene(WIDTH, HEIGHT)
    scene.spheres = []
    directions = synthetic.ring_directions(*SYNTHRTI_RINGS)
    return synthetic.render(scene, directions, outputs=("images",), noise_sigma=0.003)


# --- highlights ------------------------------------------------------------------------------

def test_highlight_masks_cover_true_specular(dome, dome_masks):
    clear = luminance(dome.specular) > 0.5 * luminance(dome.albedo)[None]
    assert clear.sum() > 1000
    assert dome_masks[clear].mean() >= 0.95
    assert dome_masks[dome.highlight].mean() >= 0.95


def test_highlight_masks_few_false_positives_on_plane(dome, dome_masks):
    plane = dome.surface_id == -1
    # the dilation may legitimately spill 2 px from a sphere's highlight onto the plane
    near = np.stack([cv2.dilate(h.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
                     for h in dome.highlight])
    false = dome_masks & plane[None] & ~near
    assert false.sum() / (plane.sum() * len(dome_masks)) < 0.01


def test_black_background_never_highlight(dome):
    images = dome.images.copy()
    rng = np.random.default_rng(0)
    images[:, :, :12] = np.abs(rng.normal(0, 0.004, images[:, :, :12].shape))  # dark, noisy
    images[:, 30:40, 4:8] = 0.0                                               # masked
    masks = highlight_masks(images, reference_image(images))
    assert not masks[:, :, :10].any()


def test_saturated_pixel_is_highlight():
    images = np.full((6, 16, 16, 3), 0.9, np.float32)     # P = 0.9: 1.0 is no highlight by ratio
    images[2, 4, 4] = 1.0                                 # all channels clipped
    images[3, 4, 4] = (1.0, 1.0, 0.5)                     # two channels only: not saturated
    masks = highlight_masks(images, reference_image(images), max_area=None)
    assert masks[2, 2:7, 2:7].all() and masks[2].sum() == 25   # the pixel, dilated 5x5
    assert not masks[3].any()
    assert not highlight_masks(images, reference_image(images), saturation=None).any()


def test_highlight_warns_naming_the_image(dome):
    images = dome.images[:12].copy()
    images[3] *= 20.0
    with pytest.warns(UserWarning, match="image 3 "):
        highlight_masks(images, reference_image(dome.images), max_area=None)


def test_broad_lobe_stays_in_diffuse_small_glint_is_masked():
    images = np.full((8, 100, 100, 3), 0.1, np.float32)
    yy, xx = np.mgrid[:100, :100]
    lobe = (yy - 30) ** 2 + (xx - 30) ** 2 < 20 ** 2          # 12.6 % of the image
    glint = (yy - 80) ** 2 + (xx - 80) ** 2 < 2 ** 2
    images[0][lobe] = 1.0
    images[0][glint] = 1.0
    masks = highlight_masks(images, np.full((100, 100), 0.1, np.float32), max_area=0.05)
    assert not masks[0][lobe].any()
    assert masks[0][glint].all()
    everything = highlight_masks(images, np.full((100, 100), 0.1, np.float32), max_area=None)
    assert everything[0][lobe].all()


def _squares(gap: int) -> np.ndarray:
    """8 images of a 200 x 200 matte plane whose first image holds two bright 30 x 30
    squares (2.25 % of the image each) ``gap`` px apart."""
    images = np.full((8, 200, 200, 3), 0.1, np.float32)
    images[0, 20:50, 20:50] = 1.0
    images[0, 20:50, 50 + gap:80 + gap] = 1.0
    return images


def test_close_lobes_count_as_one_for_max_area_far_ones_do_not():
    reference = np.full((200, 200), 0.1, np.float32)
    close = _squares(gap=6)       # dilated by 5 px, 2 px apart: one lobe of 2 x 2.9 %
    assert not highlight_masks(close, reference, max_area=0.05)[0].any()
    apart = highlight_masks(close, reference, max_area=0.05, max_area_join=0)[0]
    assert apart[20:50, 20:50].all() and apart[20:50, 56:86].all()
    far = highlight_masks(_squares(gap=60), reference, max_area=0.05)[0]
    assert far[20:50, 20:50].all() and far[20:50, 110:140].all()


def test_diffuse_never_brighter_than_the_photograph(dome):
    masks = highlight_masks(dome.images, reference_image(dome.images))
    index = int(np.argmax(masks.sum(axis=(1, 2))))
    diffuse, highlight = separate_highlight(dome.images, masks, index, np.array([index - 1]))
    assert np.all(diffuse <= dome.images[index])
    np.testing.assert_allclose(diffuse + highlight, dome.images[index], atol=1e-6)
    assert np.all(highlight >= 0) and not highlight[~masks[index]].any()


# --- shadows ---------------------------------------------------------------------------------

def _lobe_luminance():
    """(49, 1, 3) luminances on the SynthRTI-like rings: a matte pixel under a broad zenith lobe,
    the same with a cast shadow on the rings at 10 and 30 deg, and a plain matte pixel."""
    directions = synthetic.ring_directions(*SYNTHRTI_RINGS)
    z = directions[:, 2]
    off_zenith = np.degrees(np.arccos(np.clip(z, -1, 1)))
    lobe = 0.1 * z + 2.0 * np.exp(-0.5 * (off_zenith / 12.0) ** 2)     # 9 lights in the lobe
    shadowed = lobe.copy()
    elevation = np.degrees(np.arcsin(z))
    cast = elevation < 40
    shadowed[cast] = 0.003
    lum = np.stack([lobe, shadowed, 0.1 * z], axis=1)[:, None, :].astype(np.float32)
    return directions, lum, cast


def test_broad_lobe_is_not_a_shadow_but_cast_shadows_are():
    directions, lum, cast = _lobe_luminance()
    plain = shadow_maps(lum, directions, presmooth_sigma=0, level_factor=None)
    assert not plain[:, 0, 0].all()                       # METHOD.md's rule: the lobe's rings "shadow"
    lit = shadow_maps(lum, directions, presmooth_sigma=0)
    assert lit[:, 0, 0].all()                             # lit-level seeds: the whole dome lit
    np.testing.assert_array_equal(lit[:, 0, 1], ~cast)    # the cast shadow is still found
    assert lit[:, 0, 2].all()


def test_level_seeds_threshold():
    lum = np.array([1.0, 1.0, 1.0, 0.6, 0.4, 0.01], np.float32)[:, None, None]
    seeds = level_seeds(lum, quantile=0.75, factor=0.5)[:, 0, 0]
    np.testing.assert_array_equal(seeds, [True, True, True, True, False, False])

def test_shadow_maps_match_true_cast_shadows(dome, dome_lit):
    elevation = np.degrees(np.arcsin(dome.directions[:, 2]))
    # evaluation region: plane pixels away from shadow boundaries, lights above 20 deg
    region = ((dome.surface_id == -1)[None] & ~dome.penumbra
              & (elevation > 20)[:, None, None])
    found = ~dome_lit & region
    truth = dome.cast_shadow & region
    assert truth.sum() > 5000
    iou = (found & truth).sum() / (found | truth).sum()
    assert iou >= 0.9


def test_shadow_maps_order_independent(dome, dome_lit):
    order = np.random.default_rng(1).permutation(len(dome.directions))
    permuted = shadow_maps(dome.diffuse[order], dome.directions[order])
    np.testing.assert_array_equal(permuted, dome_lit[order])


def test_grow_lit_is_a_fixed_point(dome, dome_lit):
    lum = smoothed_luminance(dome.diffuse)
    graph = light_graph(dome.directions)
    seeds = shadow_seeds(lum)
    assert (dome_lit >= seeds).all()                        # growth only adds lit labels
    np.testing.assert_array_equal(grow_lit(dome_lit, lum, graph), dome_lit)
    np.testing.assert_array_equal(shadow_maps(dome.diffuse, dome.directions, initial=dome_lit),
                                  dome_lit)


def test_brightest_direction_is_always_lit():
    lum = np.zeros((5, 2, 3), np.float32)
    lum[2, 0, 0] = 1.0
    seeds = shadow_seeds(lum, quantile=1.0)
    assert seeds[2, 0, 0] and seeds.sum(axis=0).min() >= 1


def test_matte_plane_has_no_shadow_above_grazing(matte_rings):
    lit = shadow_maps(matte_rings.images, matte_rings.directions)
    rings = shadow_share_per_ring(lit, matte_rings.directions)
    assert [r[:3] for r in rings] == [(5.0, 15.0, 18), (25.0, 35.0, 12), (45.0, 55.0, 10),
                                      (65.0, 75.0, 8), (85.0, 90.0, 1)]
    for lo, _, _, share in rings:
        if lo > 10:                                         # above the grazing 10 deg ring
            assert share < 0.02, format_ring_report(rings)
    assert "shadow share" in format_ring_report(rings)


def test_pack_unpack_round_trip():
    lit = np.random.default_rng(0).random((4, 7, 5)) > 0.5    # 35 px: not a multiple of 8
    packed, shape = pack_shadow_maps(lit)
    assert packed.dtype == np.uint8 and packed.shape == (4, 5)
    np.testing.assert_array_equal(unpack_shadow_maps(packed, shape), lit)


def test_cosine_prior_keeps_the_grazing_ring_of_a_matte_plane_lit(matte_rings):
    """METHOD.md's angle-scaled test alone calls the whole 10 deg ring of a matte plane shadow
    (sin 10 / sin 30 = 0.35 < 0.75 ** 2.05); the matte cosine prior keeps it lit."""
    plain = shadow_maps(matte_rings.images, matte_rings.directions, cosine_prior=False)
    prior = shadow_maps(matte_rings.images, matte_rings.directions)
    grazing = np.degrees(np.arcsin(matte_rings.directions[:, 2])) < 15
    assert (~plain[grazing]).mean() > 0.9
    assert (~prior[grazing]).mean() < 0.02


def test_unfilled_shadow_maps_are_those_of_the_images_where_nothing_is_masked() -> None:
    from relume.segmentation import shadow_maps, unfilled_shadow_maps
    from relume.synthetic import default_scene, dome_directions, render

    directions = dome_directions(12)
    images = render(default_scene(width=48, height=32), directions).images
    masks = np.zeros(images.shape[:3], bool)
    from relume.config import DEFAULTS as config
    expected = shadow_maps(images, directions,
                           **config.shadows.map_options(config.segmentation.reference_quantile))
    assert np.array_equal(unfilled_shadow_maps(images, masks, directions), expected)
    # a masked light is a lit seed however dark its image is there
    dark = images.copy()
    dark[3, 5, 7] = 0.0
    masks[3, 5, 7] = True
    assert unfilled_shadow_maps(dark, masks, directions)[3, 5, 7]
