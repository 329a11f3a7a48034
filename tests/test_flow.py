"""Tests of relume.flow: optical flow and highlight interpolation (paper section 5.1)."""

from __future__ import annotations

import numpy as np
import pytest

from relume import synthetic
from relume.flow import (FlowParameters, compress_range, destination_flow, estimate_flow,
                         interpolate_highlights, support_box, warp)


def highlight_image(shape=(96, 96), shift=(0.0, 0.0)) -> np.ndarray:
    """A highlight-like HDR image translated by ``shift = (dx, dy)``: three Gaussian blobs of
    different sizes and peaks and a textured glossy patch; black (exactly 0) below 0.02."""
    rows, cols = np.indices(shape, dtype=np.float32)
    x, y = cols - shift[0], rows - shift[1]
    out = np.zeros(shape, np.float32)
    for cx, cy, s, a in [(28, 30, 3.0, 5.0), (62, 28, 5.0, 2.0), (30, 68, 2.5, 8.0)]:
        out += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    texture = 0.5 + 0.5 * np.sin(0.7 * x) * np.cos(0.5 * y)
    out += texture * np.exp(-((x - 66) ** 2 + (y - 66) ** 2) / (2 * 10.0 ** 2))
    out[out < 0.02] = 0.0
    return out


def blob(shape, center, sigma=3.0, peak=10.0, cut=0.05) -> np.ndarray:
    """A Gaussian highlight (row, col centre), zero below ``cut * peak`` like a segmented map."""
    rows, cols = np.indices(shape, dtype=np.float32)
    v = peak * np.exp(-((rows - center[0]) ** 2 + (cols - center[1]) ** 2) / (2 * sigma ** 2))
    v[v < cut * peak] = 0.0
    return v


def peak_position(h: np.ndarray) -> np.ndarray:
    """Sub-pixel peak (row, col): centroid of the grey values above half the maximum."""
    grey = h.max(axis=-1) if h.ndim == 3 else h
    weight = np.where(grey >= 0.5 * grey.max(), grey, 0.0)
    rows, cols = np.indices(grey.shape)
    return np.array([(rows * weight).sum(), (cols * weight).sum()]) / weight.sum()


def row_maxima(row: np.ndarray, floor: float = 0.1) -> np.ndarray:
    """Indices of the strict local maxima of a 1-D profile above ``floor``."""
    inner = row[1:-1]
    return np.flatnonzero((inner > row[:-2]) & (inner >= row[2:]) & (inner > floor)) + 1


@pytest.mark.parametrize("shift", [(3.0, -2.0), (0.4, 0.3)])
def test_flow_end_point_error_on_translation(shift):
    a = highlight_image()
    b = highlight_image(shift=shift)
    c_a, c_b = compress_range(np.stack([a, b]))
    flow = estimate_flow(c_a, c_b)
    assert flow.shape == (96, 96, 2) and flow.dtype == np.float32
    # Region with signal: pixels where the first image is above 0.05 (blobs and patch).
    signal = a > 0.05
    epe = np.linalg.norm(flow[signal] - np.array(shift, np.float32), axis=1).mean()
    assert epe < 0.3


def test_compress_range_shares_scale():
    a = np.zeros((8, 8), np.float32)
    a[2, 2] = 100.0
    b = np.zeros((8, 8), np.float32)
    b[5, 5] = 1.0
    c = compress_range(np.stack([a, b]))
    assert c.dtype == np.uint8 and c.max() == 255 and c[0, 2, 2] == 255
    assert 0 < c[1, 5, 5] < 255
    clamped = compress_range(np.stack([a, b]), mode="clamp", clamp_percentile=0.0)
    assert clamped[0, 2, 2] == clamped[1, 5, 5] == 255
    assert not compress_range(np.zeros((2, 4, 4))).any()


def test_warp_direction_and_half_way_inversion():
    image = blob((40, 40), (20, 10))
    flow = np.zeros((40, 40, 2), np.float32)
    flow[..., 0] = 6.0  # content of image at x is found at x + 6 in the other one
    moved = warp(image, destination_flow(flow, t=0.5))
    assert np.unravel_index(moved.argmax(), moved.shape) == (20, 13)
    assert np.unravel_index(warp(image, flow, t=1.0).argmax(), moved.shape) == (20, 4)


def test_highlight_moves_half_way():
    shape, start, step = (64, 96), (32, 40), 8
    h_i = blob(shape, start, sigma=2.5)
    h_j = blob(shape, (start[0], start[1] + step), sigma=2.5)
    h_k = interpolate_highlights(h_i, h_j)
    half = (start[0], start[1] + step // 2)
    peak = np.unravel_index(h_k.argmax(), shape)
    assert np.hypot(peak[0] - half[0], peak[1] - half[1]) <= 1.0
    energy = h_k.sum() / (0.5 * (h_i.sum() + h_j.sum()))
    assert abs(energy - 1.0) < 0.1
    # The cross-fade keeps the two peaks and is dim half way; the flow result has one peak there.
    cross = 0.5 * (h_i + h_j)
    assert cross[half] < 0.3 * h_k[half]
    assert h_k[half] > 0.9 * h_k.max() > 0.8 * h_i.max()
    assert len(row_maxima(cross[half[0]])) == 2
    assert len(row_maxima(h_k[half[0]])) == 1


def test_rendered_glossy_highlight_half_way():
    scene = synthetic.default_scene(256, 192)
    def direction(elev, azim):
        e, a = np.radians(elev), np.radians(azim)
        return np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
    d_i, d_j = direction(45, 0), direction(45, 60)
    d_k = (d_i + d_j) / np.linalg.norm(d_i + d_j)
    spec = synthetic.render(scene, np.stack([d_i, d_j, d_k]), outputs=("specular",),
                            supersample=1).specular
    glossy = scene.sphere_index("glossy")
    moved = np.linalg.norm(synthetic.highlight_position(scene, glossy, d_i)
                           - synthetic.highlight_position(scene, glossy, d_j))
    assert moved > 5.0
    h_k = interpolate_highlights(spec[0], spec[1])
    want = synthetic.highlight_position(scene, glossy, d_k)
    r0, c0 = np.round(want).astype(int)
    window = np.s_[r0 - 10:r0 + 11, c0 - 10:c0 + 11]
    assert np.linalg.norm(peak_position(h_k[window]) + [r0 - 10, c0 - 10] - want) <= 1.0
    assert abs(h_k.sum() / spec[2].sum() - 1.0) < 0.1


def test_empty_maps_are_fast_zeros():
    zeros = np.zeros((211, 453, 3), np.float32)
    out = interpolate_highlights(zeros, zeros)      # its speed: benchmarks/kernel_speed.py
    assert out.shape == zeros.shape and out.dtype == np.float32 and not out.any()


def test_one_empty_map_fades_in_place():
    h_i = blob((48, 48), (20, 20))
    out = interpolate_highlights(h_i, np.zeros_like(h_i))
    np.testing.assert_allclose(out, 0.5 * h_i)


def test_deterministic_and_box_restricted():
    h_i = np.zeros((120, 160, 3), np.float32)
    h_j = np.zeros_like(h_i)
    h_i[..., :] = blob((120, 160), (60, 70))[..., None] * [1.0, 0.8, 0.6]
    h_j[..., :] = blob((120, 160), (63, 76))[..., None] * [1.0, 0.8, 0.6]
    first = interpolate_highlights(h_i, h_j, FlowParameters())
    second = interpolate_highlights(h_i, h_j, FlowParameters())
    np.testing.assert_array_equal(first, second)
    box = support_box((h_i.max(-1) > 0) | (h_j.max(-1) > 0), margin=24)
    outside = np.ones(first.shape[:2], bool)
    outside[box] = False
    assert not first[outside].any()


HIGHLIGHT_BOXES = FlowParameters(boxes="highlight")
UNION_BOX = FlowParameters(boxes="union")


def test_one_cluster_in_its_own_box_is_the_union_box():
    h_i, h_j = blob((96, 128), (40, 50)), blob((96, 128), (43, 57))
    np.testing.assert_array_equal(interpolate_highlights(h_i, h_j, HIGHLIGHT_BOXES),
                                  interpolate_highlights(h_i, h_j, UNION_BOX))


def test_each_cluster_is_matched_on_its_own():
    """flow.boxes = "highlight": a dim moving highlight keeps its motion beside a bright one
    (its own range compression), and a highlight in one map only fades in place."""
    shape = (96, 256)
    dim_i, dim_j = blob(shape, (48, 40), peak=0.2), blob(shape, (48, 48), peak=0.2)
    bright = blob(shape, (48, 200), peak=50.0, sigma=4.0)
    h_k = interpolate_highlights(dim_i + bright, dim_j, HIGHLIGHT_BOXES)
    left, right = np.s_[:, :128], np.s_[:, 128:]
    np.testing.assert_array_equal(h_k[left], interpolate_highlights(dim_i, dim_j)[left])
    peak = np.unravel_index(h_k[left].argmax(), (96, 128))
    assert np.hypot(peak[0] - 48, peak[1] - 44) <= 1.0          # half way, one highlight
    np.testing.assert_allclose(h_k[right], 0.5 * bright[right])  # in one map only: fades


def test_a_cluster_gives_the_same_flow_in_a_crop_as_in_the_whole_image():
    """What lets a spatial tile compute what the whole image does: the result of a cluster
    depends only on the cluster, not on highlights elsewhere or where the image ends."""
    shape = (128, 320)
    h_i = blob(shape, (64, 60), peak=0.5) + blob(shape, (70, 250), peak=40.0, sigma=5.0)
    h_j = blob(shape, (67, 66), peak=0.5) + blob(shape, (74, 258), peak=40.0, sigma=5.0)
    crop = np.s_[10:120, 0:150]
    whole = interpolate_highlights(h_i, h_j, HIGHLIGHT_BOXES)
    cropped = interpolate_highlights(h_i[crop], h_j[crop], HIGHLIGHT_BOXES)
    np.testing.assert_array_equal(cropped, whole[crop])
    union = interpolate_highlights(h_i, h_j, UNION_BOX)   # one box: the crop changes it
    assert not np.array_equal(interpolate_highlights(h_i[crop], h_j[crop], UNION_BOX),
                              union[crop])
