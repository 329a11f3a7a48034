"""Exemplar-based hole filling: beats diffusion on texture, never copies masked pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage.restoration import inpaint_biharmonic

from relume.inpaint import (downsample, fill_hole_groups, fill_holes, fill_memory_bytes, fill_sources,
                            hole_groups, known_pixel_variance, telea)

MARKER = 100.0


@pytest.fixture(scope="module")
def textured():
    """64x64 periodic checker (period 8) in three channels with a little noise, a 10x10 square
    hole and a disc hole of radius 6."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:64, :64]
    checker = np.sign(np.sin(2 * np.pi * (xx + 0.5) / 8) * np.sin(2 * np.pi * (yy + 0.5) / 8))
    base = 0.5 + 0.3 * checker
    image = np.stack([base, 0.5 * base + 0.2, 1.0 - 0.5 * base], axis=-1).astype(np.float32)
    image += rng.normal(0, 0.02, image.shape).astype(np.float32)
    hole = np.zeros((64, 64), bool)
    hole[20:30, 12:22] = True
    hole[(yy - 44) ** 2 + (xx - 42) ** 2 <= 36] = True
    return image, hole


def test_beats_telea_and_biharmonic(textured):
    image, hole = textured
    damaged = image.copy()
    damaged[hole] = MARKER                          # the hole's own pixels must not leak
    filled = fill_holes(damaged, hole, seed=0)
    ours = np.abs(filled - image)[hole].mean()
    mask8 = hole.astype(np.uint8)
    cv_telea = np.stack([telea(damaged[..., c], mask8) for c in range(3)], axis=-1)
    biharmonic = inpaint_biharmonic(np.where(hole[..., None], 0.0, damaged), hole,
                                    channel_axis=-1)
    err_telea = np.abs(cv_telea - image)[hole].mean()
    err_biharmonic = np.abs(biharmonic - image)[hole].mean()
    assert ours < 0.8 * min(err_telea, err_biharmonic)
    assert filled.max() < 2.0


def test_telea_helper_matches_opencv_on_8bit_range(textured):
    image, hole = textured
    channel = np.clip(image[..., 0], 0, 1) * 255
    ref = cv2.inpaint(channel.astype(np.float32), hole.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    ours = telea(channel, hole)
    assert np.abs(ours - ref)[hole].mean() < 2.0


def test_never_copies_masked_exemplar_pixels(textured):
    image, hole = textured
    damaged = image.copy()
    damaged[hole] = MARKER
    exemplars = np.stack([image * 0.9, image * 1.1])
    exemplar_valid = np.ones((2, 64, 64), bool)
    exemplar_valid[0, 18:34, 10:26] = False         # covers the square hole's position
    exemplar_valid[1, 36:52, 34:50] = False         # covers the disc's position
    exemplar_valid[1, 0:10, 0:64] = False
    exemplars[~exemplar_valid] = MARKER
    filled = fill_holes(damaged, hole, exemplars, exemplar_valid, seed=1)
    assert np.isfinite(filled).all()
    assert filled[hole].max() < 2.0
    np.testing.assert_array_equal(filled[~hole], damaged[~hole])


def test_outside_unchanged_and_deterministic(textured):
    image, hole = textured
    exemplars = (image * 0.8)[None]
    a = fill_holes(image, hole, exemplars, seed=3)
    b = fill_holes(image, hole, exemplars, seed=3)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[~hole], image[~hole])
    assert a.dtype == np.float32 and a.shape == image.shape


def test_whole_image_source_and_fixed_levels(textured):
    image, hole = textured
    filled = fill_holes(image, hole, source_margin=None, levels=2, iterations_per_level=3,
                        seed=0)
    assert np.abs(filled - image)[hole].mean() < 0.1
    np.testing.assert_array_equal(filled[~hole], image[~hole])


def test_empty_hole_and_bad_shapes(textured):
    image, hole = textured
    out = fill_holes(image, np.zeros_like(hole))
    np.testing.assert_array_equal(out, image)
    assert out is not image
    with pytest.raises(ValueError):
        fill_holes(image, hole[:10])
    with pytest.raises(ValueError):
        fill_holes(image, hole, exemplars=np.zeros((2, 10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="no fully valid"):
        fill_holes(image, np.ones_like(hole))


def test_downsample_is_conservative():
    images = np.arange(2 * 5 * 4 * 1, dtype=np.float32).reshape(2, 5, 4, 1)
    valid = np.ones((2, 5, 4), bool)
    valid[0, 0, 0] = False
    images[0, 0, 0] = MARKER
    coarse, coarse_valid = downsample(images, valid)
    assert coarse.shape == (2, 3, 2, 1) and coarse_valid.shape == (2, 3, 2)
    assert not coarse_valid[0, 0, 0] and coarse_valid[0, 0, 1] and coarse_valid[1].all()
    assert coarse.max() < MARKER
    np.testing.assert_allclose(coarse[1, 0, 0, 0], images[1, :2, :2, 0].mean())


def test_groups_fill_as_fill_holes_does_from_crops_read_one_by_one(textured):
    """:func:`fill_hole_groups` fed crop by crop (as a tiled run's whole-image fill reads a
    store) gives :func:`fill_holes`'s pixels, and its memory estimate bounds the peak."""
    import tracemalloc

    image, hole = textured
    exemplars = np.stack([np.roll(image, 1, axis=1), np.roll(image, -2, axis=0)])
    valid = np.ones(exemplars.shape[:3], bool)
    valid[0, 30:40, 30:40] = False
    expected = fill_holes(image, hole, exemplars, valid, seed=3, image_index=2,
                          source_margin=1)
    groups = hole_groups(hole, source_margin=1)
    assert len(groups) == 2                         # the square and the disc, 1 window apart
    read = []

    def read_sources(rows, cols):
        read.append((rows, cols))
        return fill_sources(image[rows, cols], hole[rows, cols], exemplars[:, rows, cols],
                            valid[:, rows, cols])

    tracemalloc.start()
    crops = list(fill_hole_groups(groups, hole, read_sources, known_pixel_variance(image, hole),
                                  hole.size, seed=3, image_index=2))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert read == [(ys, xs) for ys, xs, _ in groups]
    out = image.copy()
    for (ys, xs, own), crop in zip(groups, crops):
        out[ys, xs][own] = crop[own]
    np.testing.assert_array_equal(out, expected)
    largest = max((ys.stop - ys.start) * (xs.stop - xs.start) for ys, xs, _ in groups)
    assert peak <= 2 * fill_memory_bytes(largest, 3, 3)
