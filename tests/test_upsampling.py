"""The subdivision driver of paper section 5: counts, maps for every direction, reports."""

from __future__ import annotations

import numpy as np
import pytest

from relume.executor import ProcessExecutor
from relume.synthetic import default_scene, dome_directions, render
from relume import upsampling as up
from relume import validation
from relume.upsampling import SparseLayers, edge_strip, upsample_maps


def test_sparse_layers_round_trip() -> None:
    rng = np.random.default_rng(0)
    images = np.where(rng.random((3, 5, 4, 3)) > 0.8, rng.random((3, 5, 4, 3)), 0).astype(np.float32)
    layers = SparseLayers((5, 4, 3))
    layers.extend(images)
    assert len(layers) == 3
    for i in range(3):
        np.testing.assert_array_equal(layers[i], images[i])
    assert layers.nbytes < images.nbytes


def test_a_window_of_the_layers_and_maps_is_their_pixels_there(scene_maps) -> None:
    _, directions, truth = scene_maps
    maps = upsample_maps(directions, truth.lit, truth.specular, levels=1)
    maps.shadow_trust = np.random.default_rng(2).random(maps.image_shape[:2]).astype(np.float32)
    # any window, and one on whole bytes of the packed maps (a tile's core: sliced as bytes)
    # and every s-th pixel (an export's PCA pixels)
    for rows, cols in ((slice(5, 40), slice(17, 58)), (slice(3, 45), slice(8, 56)),
                       (slice(1, 44, 3), slice(8, 56, 4))):
        part = maps.window(rows, cols)
        assert part.image_shape == (len(range(rows.start, rows.stop, rows.step or 1)),
                                    len(range(cols.start, cols.stop, cols.step or 1)), 3)
        assert part.flow_trust is None
        np.testing.assert_array_equal(part.lit_all(), maps.lit_all()[:, rows, cols])
        np.testing.assert_array_equal(part.shadow_trust, maps.shadow_trust[rows, cols])
        assert len(part.highlight) == len(maps.highlight) == len(maps.directions)
        for k in range(len(maps.directions)):
            np.testing.assert_array_equal(part.highlight[k], maps.highlight[k][rows, cols])
        assert sum(len(i) for i in part.highlight.indices) > 0        # highlights inside it
        np.testing.assert_array_equal(part.triangle, maps.triangle)


def test_the_dense_highlight_layers_can_be_released_once_the_maps_hold_them() -> None:
    from relume.config import DEFAULTS
    from relume.segmentation import segment_field
    from relume.synthetic import render_field

    field = render_field(default_scene(width=40, height=30), dome_directions(16))
    config = DEFAULTS.with_overrides({"levels": 1})
    seg = segment_field(field, config)
    kept = up.upsample_segmentation(field, seg, config)
    assert seg.highlight is not None
    released = up.upsample_segmentation(field, seg, config, release_highlights=True)
    assert seg.highlight is None
    np.testing.assert_array_equal(released.lit_packed, kept.lit_packed)
    np.testing.assert_array_equal(released.shadow_trust, kept.shadow_trust)
    for k in range(len(kept.directions)):
        np.testing.assert_array_equal(released.highlight[k], kept.highlight[k])


def test_two_levels_take_230_directions_to_about_3500_and_every_one_has_maps() -> None:
    directions = dome_directions(230)
    lit = np.ones((230, 12, 16), bool)
    lit[:, 4:8, 5:9] = directions[:, None, None, 0] > 0  # a patch shadowed for lights from -x
    highlight = np.zeros((230, 12, 16, 3), np.float32)
    maps = upsample_maps(directions, lit, highlight, levels=2)
    one = int(np.count_nonzero(maps.level <= 1))
    assert 850 <= one <= 950 and 3400 <= len(maps.directions) <= 3700
    assert maps.lit_packed.shape[0] == len(maps.directions) == len(maps.highlight)
    # later levels subdivide edges that end at synthesised directions, like measured ones
    second = maps.parents[maps.level == 2]
    assert np.any(maps.level[second] == 1)
    # every direction knows its triangle of measured directions
    assert maps.triangle.max() < 230
    np.testing.assert_allclose(maps.weights.sum(axis=1), 1.0, atol=1e-9)
    on_self = np.where(maps.triangle[:230] == np.arange(230)[:, None], maps.weights[:230], 0).sum(axis=1)
    np.testing.assert_allclose(on_self, 1.0)
    # a direction from +x keeps the patch lit, one from -x keeps it shadowed
    lit_all = maps.lit_all()
    from_plus_x = maps.directions[:, 0] > 0.2
    assert lit_all[from_plus_x][:, 5, 6].all() and not lit_all[maps.directions[:, 0] < -0.2][:, 5, 6].any()


@pytest.fixture(scope="module")
def scene_maps():
    scene = default_scene(width=64, height=48)
    directions = dome_directions(40)
    truth = render(scene, directions)
    return scene, directions, truth


def test_result_does_not_depend_on_the_number_of_workers(scene_maps) -> None:
    _, directions, truth = scene_maps
    one = upsample_maps(directions, truth.lit, truth.specular, levels=1)
    two = upsample_maps(directions, truth.lit, truth.specular, levels=1,
                        executor=ProcessExecutor(2))
    np.testing.assert_array_equal(one.lit_packed, two.lit_packed)
    for i in range(len(one.highlight)):
        np.testing.assert_array_equal(one.highlight[i], two.highlight[i])


def test_synthesised_maps_track_the_truth_at_midpoints(scene_maps) -> None:
    scene, directions, truth = scene_maps
    maps = upsample_maps(directions, truth.lit, truth.specular, levels=1)
    new = np.flatnonzero(maps.level == 1)
    true_mid = render(scene, maps.directions[new]).lit
    synthesised = maps.lit_all(new)
    agreement = np.mean(synthesised == true_mid)
    parents = maps.parents[new]
    both = np.mean((truth.lit[parents[:, 0]] & truth.lit[parents[:, 1]]) == true_mid)
    either = np.mean((truth.lit[parents[:, 0]] | truth.lit[parents[:, 1]]) == true_mid)
    # measured at 64x48: level set 0.965 (0.989 off the penumbra), cross-fades 0.913 / 0.931
    assert agreement > 0.95 and agreement > max(both, either) + 0.02


def test_edges_whose_shadow_vanishes_are_reported() -> None:
    azimuth = np.radians(np.arange(6) * 60.0)
    ring = np.stack([0.6 * np.cos(azimuth), 0.6 * np.sin(azimuth), np.full(6, 0.8)], axis=1)
    directions = np.vstack([ring, [[0.0, 0.0, 1.0]]])
    lit = np.ones((7, 40, 40), bool)
    lit[0, 18:24, 4:10] = False   # the shadow jumps 26 px between lights 0 and 1: no overlap
    lit[1, 18:24, 30:36] = False
    maps = upsample_maps(directions, lit, np.zeros((7, 40, 40, 1), np.float32), levels=1)
    ends = {tuple(sorted(r.ends)) for r in maps.reports}
    assert (0, 1) in ends
    assert all(r.message and r.level == 1 for r in maps.reports)


def test_edge_strip_has_all_recursive_midpoints(scene_maps) -> None:
    _, _, truth = scene_maps
    t, lit, high, _ = edge_strip(truth.lit[0], truth.lit[1], truth.specular[0], truth.specular[1], levels=3)
    assert len(t) == 9 and lit.shape[0] == 9 and high.shape[0] == 9
    np.testing.assert_array_equal(lit[0], truth.lit[0])
    np.testing.assert_array_equal(high[-1], truth.specular[1])


# --- where the flow can be trusted ------------------------------------------------------------

def _moving_highlights(teleport: bool, size: int = 64):
    """D = 0.2 everywhere; H a Gaussian blob whose position follows the light smoothly (the
    flow's case) or jumps to a random place for every light (no motion to find)."""
    from relume.synthetic import ring_directions

    directions = ring_directions([30, 45, 60, 75], [12, 12, 12, 12])
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:size, :size].astype(np.float32)
    highlight = np.zeros((len(directions), size, size, 3), np.float32)
    for i, d in enumerate(directions):
        cx, cy = ((rng.uniform(12, size - 12, 2)) if teleport else
                  (size / 2 + 20 * d[0], size / 2 - 20 * d[1]))
        highlight[i] = (2.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 2.5 ** 2)))[..., None]
    diffuse = np.full_like(highlight, 0.2)
    return directions, diffuse, highlight


def test_validation_triples_lie_between_their_ends():
    from relume.sphere import angle_between
    from relume.synthetic import ring_directions

    directions = ring_directions([30, 45, 60, 75], [12, 12, 12, 12])
    triples = validation.validation_triples(directions)
    assert len(triples) >= 40
    for i, m, j, t in triples:
        assert len({i, m, j}) == 3 and 0.25 <= t <= 0.75
        through = angle_between(directions[i], directions[m]) + angle_between(directions[m], directions[j])
        assert through < 1.05 * angle_between(directions[i], directions[j])   # nearly collinear


def test_flow_trusted_where_highlights_move_smoothly_not_where_they_jump():
    smooth = validation.highlight_flow_trust(*_moving_highlights(teleport=False))
    jumping = validation.highlight_flow_trust(*_moving_highlights(teleport=True))
    assert smooth.shape == (64, 64) and 0 <= smooth.min() and smooth.max() <= 1
    centre = np.s_[12:52, 12:52]
    assert smooth[centre].mean() > 0.9
    assert jumping[centre].mean() < 0.3


def test_zero_trust_gives_the_cross_fade():
    directions, diffuse, highlight = _moving_highlights(teleport=False)
    lit = np.ones(highlight.shape[:3], bool)
    maps = up.upsample_maps(directions, lit, highlight, levels=1,
                            flow_trust=np.zeros(highlight.shape[1:3], np.float32))
    for k in range(len(directions), len(maps.directions)):
        a, b = maps.parents[k]
        np.testing.assert_allclose(maps.highlight[k], 0.5 * (highlight[a] + highlight[b]), atol=1e-6)
    assert maps.flow_trust is not None


def test_saved_maps_keep_both_trust_maps(tmp_path):
    directions, diffuse, highlight = _moving_highlights(teleport=False)
    lit = np.ones(highlight.shape[:3], bool)
    lit[:, :, :20] = False
    flow_trust = np.linspace(0, 1, 64 * 64, dtype=np.float32).reshape(64, 64)
    maps = up.upsample_maps(directions, lit, highlight, levels=1, flow_trust=flow_trust)
    maps.shadow_trust = flow_trust[::-1].copy()
    up.save_upsampled(maps, tmp_path / "maps.npz")
    loaded = up.load_upsampled(tmp_path / "maps.npz")
    np.testing.assert_array_equal(loaded.flow_trust, flow_trust)
    np.testing.assert_array_equal(loaded.shadow_trust, maps.shadow_trust)
    np.testing.assert_array_equal(loaded.lit_packed, maps.lit_packed)
    np.testing.assert_array_equal(loaded.directions, maps.directions)
    maps.flow_trust = maps.shadow_trust = None
    up.save_upsampled(maps, tmp_path / "none.npz")
    loaded = up.load_upsampled(tmp_path / "none.npz")
    assert loaded.flow_trust is None and loaded.shadow_trust is None


def _far_moving_shadows(size: int = 160):
    """Shadow maps of 12 dome lights whose one cast shadow, a band left of a vertical edge,
    moves by more than 40 px between neighbouring lights (the edge's column follows the
    light's azimuth)."""
    directions = dome_directions(12)
    columns = np.arange(size)[None, :]
    azimuth = np.arctan2(directions[:, 1], directions[:, 0])
    edge = (size / 2 + 0.35 * size * np.cos(azimuth)).astype(int)
    lit = np.broadcast_to(columns >= edge[:, None, None], (12, size, size)).copy()
    return directions, lit


def test_a_shadow_window_blends_a_crop_as_the_whole_image_does() -> None:
    """A crop whose shadows move further than its own width gets the whole image's blends
    when its maps are blended over a window holding it (a spatial tile's ring)."""
    directions, lit = _far_moving_shadows()
    empty = np.zeros(lit.shape + (1,), np.float32)
    whole = upsample_maps(directions, lit, empty, levels=1)
    rows, cols = slice(48, 112), slice(48, 112)
    crop = (len(lit), 64, 64, 1)
    window = up.ShadowWindow.of(lit, rows.start, cols.start)
    windowed = upsample_maps(directions, lit[:, rows, cols], np.zeros(crop, np.float32),
                             levels=1, shadow_window=window)
    alone = upsample_maps(directions, lit[:, rows, cols], np.zeros(crop, np.float32), levels=1)
    expected = whole.lit_all()[:, rows, cols]
    assert np.array_equal(windowed.lit_all(), expected)
    assert len(window.lit_packed) == len(whole.directions)   # the window grew with the maps
    assert not np.array_equal(alone.lit_all(), expected)     # what the window is for


def test_the_validation_ring_switch_keeps_the_windowed_maps_and_crops_the_validation() -> None:
    """``tiling.validation_ring`` false: the dense maps are still blended over the tile's
    window, and the sharp-shadow trust is the one validated on the crop alone."""
    from types import SimpleNamespace

    from relume.blurred_shadows import measured_blurred_shadows
    from relume.config import DEFAULTS
    from relume.field import ReflectanceField

    directions, lit = _far_moving_shadows()
    rows, cols = slice(48, 112), slice(48, 112)
    crop = lit[:, rows, cols]
    diffuse = np.repeat((0.1 + 0.7 * crop)[..., None], 3, axis=3).astype(np.float32)
    field = ReflectanceField(diffuse, directions, [f"{i}.png" for i in range(len(crop))])

    def fitted(validation_ring: bool):
        config = DEFAULTS.with_overrides({"levels": 1, "flow.trust_check": False,
                                          "tiling.validation_ring": validation_ring})
        seg = SimpleNamespace(lit=crop, diffuse=diffuse,
                              highlight=np.zeros_like(diffuse))
        window = up.ShadowWindow.of(lit, rows.start, cols.start)
        return up.upsample_segmentation(field, seg, config, shadow_window=window), config

    ring, _ = fitted(True)
    cropped, config = fitted(False)
    whole = upsample_maps(directions, lit, np.zeros(lit.shape + (1,), np.float32), levels=1)
    assert np.array_equal(cropped.lit_all(), whole.lit_all()[:, rows, cols])
    assert np.array_equal(cropped.lit_all(), ring.lit_all())
    synthesis = config.synthesis
    on_the_crop = validation.sharp_shadow_trust(
        directions, crop, diffuse,
        measured_blurred_shadows(cropped, neighbours=synthesis.shadow_blur_neighbours),
        **synthesis.sharp_trust_options(), levelset_options=config.level_sets.options())
    assert np.array_equal(cropped.shadow_trust, on_the_crop)
    assert not np.array_equal(cropped.shadow_trust, ring.shadow_trust)
