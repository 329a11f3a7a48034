"""Tests of the analytic renderer (relume.synthetic)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relume.field import ReflectanceField
from relume.synthetic import (
    OUTPUTS,
    default_scene,
    dome_directions,
    highlight_position,
    midpoint_directions,
    path_directions,
    random_directions,
    render,
    render_field,
    ring_directions,
)


def _dir(elev_deg: float, azim_deg: float) -> np.ndarray:
    e, a = math.radians(elev_deg), math.radians(azim_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _alone(scene, sph):
    """The scene with only sphere ``sph`` (so no other sphere's shadow interferes)."""
    return dataclasses.replace(scene, spheres=[sph])


def _pixel(scene, x: float, y: float) -> tuple[int, int]:
    """(row, col) of the pixel containing world point (x, y)."""
    return int(math.floor(scene.height / 2.0 - y)), int(math.floor(x + scene.width / 2.0))


@pytest.fixture(scope="module")
def small():
    scene = default_scene(64, 48, seed=0)
    dirs = np.stack([_dir(90, 0), _dir(30, 0), _dir(40, 135), _dir(60, 250), _dir(15, 300)])
    return scene, dirs, render(scene, dirs)


def test_images_finite_nonnegative_float32(small):
    scene, dirs, r = small
    assert r.images.shape == (len(dirs), 48, 64, 3)
    assert r.images.dtype == np.float32
    assert np.all(np.isfinite(r.images))
    assert r.images.min() >= 0.0
    for name in OUTPUTS:
        assert getattr(r, name) is not None and len(getattr(r, name)) == len(dirs)
    np.testing.assert_allclose(r.images, r.diffuse + r.specular, rtol=1e-6, atol=1e-6)
    assert r.normals.shape == (48, 64, 3) and r.surface_id.shape == (48, 64)


def test_masks_partition_and_are_consistent():
    scene = default_scene(64, 48, seed=1)
    scene.ambient = 0.0
    dirs = np.stack([_dir(35, 20), _dir(50, 200), _dir(20, 100)])
    r = render(scene, dirs)
    total = r.lit.astype(int) + r.cast_shadow.astype(int) + r.attached_shadow.astype(int)
    assert np.all(total == 1)
    lum = r.diffuse @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    assert np.all(lum[r.lit] > 0)
    assert np.all(lum[r.visibility == 0] == 0)
    # away from the penumbra, the lit mask is exactly "all samples lit"
    inner = ~r.penumbra
    assert np.all(r.visibility[inner & r.lit] == 1)
    assert np.all(r.visibility[inner & ~r.lit] == 0)
    # every image has both cast shadows and a penumbra band
    assert all(r.cast_shadow[i].any() and r.penumbra[i].any() for i in range(len(dirs)))


def test_overhead_light_has_no_cast_shadow(small):
    scene, dirs, r = small
    assert not r.cast_shadow[0].any()
    plane = r.surface_id == -1
    assert r.lit[0][plane].all()


def test_low_light_shadow_on_far_side():
    scene = default_scene(64, 48, seed=0)
    for azim in (0.0, 90.0, 180.0, 270.0):
        l = _dir(30, azim)
        for sph in scene.spheres:
            r = render(_alone(scene, sph), l[None])
            cx, cy = sph.center_xy
            # the line through the centre along -l meets the plane here: inside the shadow
            t = sph.radius / l[2]
            far = _pixel(scene, cx - t * l[0], cy - t * l[1])
            near = _pixel(scene, cx + t * l[0], cy + t * l[1])
            assert r.cast_shadow[0][far], (sph.kind, azim)
            assert r.lit[0][near], (sph.kind, azim)


def test_light_from_plus_x_shadow_at_minus_x():
    scene = default_scene(64, 48, seed=0)
    for sph in scene.spheres:
        cast = render(_alone(scene, sph), _dir(35, 0)[None]).cast_shadow[0]
        row, col = _pixel(scene, *sph.center_xy)
        rad = int(math.ceil(sph.radius))
        left = cast[row, max(0, col - 3 * rad):col - rad].sum()
        right = cast[row, col + rad + 1:col + 3 * rad].sum()
        assert left > 0 and right == 0, sph.kind


@pytest.mark.parametrize("kind", ["glossy", "mirror"])
def test_highlight_centroid_matches_half_vector(kind):
    scene = default_scene(128, 96, seed=0)
    idx = scene.sphere_index(kind)
    dirs = np.stack([_dir(60, 0), _dir(60, 90), _dir(55, 200), _dir(70, 300)])
    r = render(scene, dirs)
    rows, cols = np.mgrid[0:96, 0:128]
    on = r.surface_id == idx
    centroids = []
    for i, l in enumerate(dirs):
        w = (r.specular[i] @ np.array([0.2126, 0.7152, 0.0722])) * (r.highlight[i] & on)
        assert w.sum() > 0
        c = np.array([(w * rows).sum(), (w * cols).sum()]) / w.sum()
        expect = highlight_position(scene, idx, l)
        assert np.linalg.norm(c - expect) < 1.5, (kind, i, c, expect)
        centroids.append(c)
    # moving the light from +x to +y moves the highlight right-of-centre to above-centre
    sph = scene.spheres[idx]
    crow, ccol = _pixel(scene, *sph.center_xy)
    assert centroids[0][1] > ccol + 1 and abs(centroids[0][0] - (crow + 0.5)) < 1.5
    assert centroids[1][0] < crow - 1


def test_highlight_mask_ignores_bright_texture(small):
    scene, dirs, r = small
    plane = r.surface_id == -1
    assert not r.highlight[:, plane].any()  # the plane is diffuse by default
    assert r.highlight.any()


# The renderer's chunk invariance is toleranced, not exact (docs/reproducibility.md): numpy's
# vectorised kernels and BLAS may group a sum differently for another chunk shape, which moves
# float32 values by a few ulps (seen: 81 of 32,256 values by up to 7.7e-7 on one CPU).
CHUNK_RTOL, CHUNK_ATOL = 1e-5, 1e-6
CHUNK_MASK_SHARE = 1e-3   # boolean maps thresholded from those floats may flip at exact ties


def test_deterministic_and_chunk_invariant():
    dirs = dome_directions(7)
    a = render(default_scene(48, 32, seed=3), dirs, noise_sigma=0.01, noise_seed=5, chunk=3)
    again = render(default_scene(48, 32, seed=3), dirs, noise_sigma=0.01, noise_seed=5, chunk=3)
    b = render(default_scene(48, 32, seed=3), dirs, noise_sigma=0.01, noise_seed=5, chunk=8)
    for name in OUTPUTS:
        first, rerun, other = getattr(a, name), getattr(again, name), getattr(b, name)
        np.testing.assert_array_equal(first, rerun)          # same call: exact
        if first.dtype == bool:
            assert np.mean(first != other) <= CHUNK_MASK_SHARE, name
        else:
            np.testing.assert_allclose(first, other, rtol=CHUNK_RTOL, atol=CHUNK_ATOL, err_msg=name)
    c = render(default_scene(48, 32, seed=4), dirs, outputs=("images",))
    assert not np.array_equal(c.images, render(default_scene(48, 32, seed=3), dirs,
                                               outputs=("images",)).images)
    assert c.lit is None and c.specular is None


def test_render_field():
    dirs = ring_directions([30, 60], [6, 4])
    f = render_field(default_scene(40, 30), dirs)
    assert isinstance(f, ReflectanceField)
    assert f.n == 10 and f.shape == (30, 40, 3)
    assert f.names[0] == "light_000.exr" and len(set(f.names)) == 10
    assert f.metadata["source"] == "synthetic" and f.metadata["encoding"] == "linear"
    assert isinstance(f.metadata["scene"], str) and not f.full_sphere
    np.testing.assert_allclose(np.linalg.norm(f.directions, axis=1), 1.0)


def test_direction_sets():
    d = dome_directions(50, min_elevation_deg=10)
    assert d.shape == (50, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert d[:, 2].min() >= math.sin(math.radians(10)) - 1e-12
    # well spread: every nearest-neighbour angle is in a narrow band
    cos = np.clip(d @ d.T, -1, 1) - 2 * np.eye(50)
    nn = np.degrees(np.arccos(cos.max(axis=1)))
    assert nn.min() > 0.5 * nn.max()
    np.testing.assert_array_equal(dome_directions(50), dome_directions(50))
    assert not np.allclose(dome_directions(50, seed=1), d)

    rings = ring_directions([90, 45, 20], [1, 8, 12])
    assert rings.shape == (21, 3)
    np.testing.assert_allclose(rings[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arcsin(rings[1:9, 2])), 45.0)

    r = random_directions(30, seed=2, min_elevation_deg=20)
    assert r[:, 2].min() >= math.sin(math.radians(20)) - 1e-12
    np.testing.assert_array_equal(r, random_directions(30, seed=2, min_elevation_deg=20))

    p = path_directions(_dir(30, 0), _dir(30, 90), 5)
    np.testing.assert_allclose(p[0], _dir(30, 0), atol=1e-12)
    np.testing.assert_allclose(p[-1], _dir(30, 90), atol=1e-12)
    steps = np.arccos(np.clip(np.sum(p[1:] * p[:-1], axis=1), -1, 1))
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)

    m = midpoint_directions(rings)
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0)
    assert len(m) > len(rings) and m[:, 2].min() > 0
    assert len(midpoint_directions(rings, count=7)) == 7
