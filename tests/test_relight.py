"""Tests of relume.relight: the classic models and the light kinds, with analytic answers."""

import warnings

import numpy as np
import pytest

import relume
from relume import relight, sphere
from relume.color import srgb_decode_extended
from relume.errors import ModelError
from relume.field import ReflectanceField

H, W, C = 6, 8, 3


def make_field(directions, functions, full_sphere=False, seed=0):
    """A field whose pixel values are ``functions(d) @ coef`` with random per-pixel ``coef``."""
    f = functions(directions)
    coef = np.random.default_rng(seed).uniform(0.0, 1.0, size=(f.shape[1], H, W, C))
    images = np.tensordot(f, coef, axes=(1, 0)).astype(np.float32)
    names = [f"light{i:03d}" for i in range(len(directions))]
    return ReflectanceField(images, directions, names,
                            metadata={"full_sphere": full_sphere}), coef


def ptm_functions(d):
    x, y = d[:, 0], d[:, 1]
    return np.stack([x * x, y * y, x * y, x, y, np.ones_like(x)], axis=-1)


def smooth_functions(d):
    """A smooth, asymmetric function of the light direction."""
    x, y, z = d.T
    return np.stack([0.2 + z, 0.5 * x + 0.5, 0.3 * y * y + 0.2 * x * z], axis=-1)


@pytest.fixture(scope="module")
def dome():
    return sphere.fibonacci_cap(50, np.radians(85))


@pytest.fixture(scope="module")
def dense_dome():
    return sphere.fibonacci_cap(400, np.radians(85))


def unseen(n=20, seed=1):
    d = sphere.fibonacci_cap(n, np.radians(75))
    angle = np.random.default_rng(seed).uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]])
    return d @ rot.T


def truth(functions, coef, d):
    return np.tensordot(functions(np.atleast_2d(d)), coef, axes=(1, 0))


# ---------------------------------------------------------------------------- models

def test_fit_unknown_method_lists_known(dome):
    field, _ = make_field(dome, ptm_functions)
    with pytest.raises(ValueError, match="nearest.*linear.*ptm.*hsh2.*hsh3.*rbf"):
        relight.fit(field, "magic")


@pytest.mark.parametrize("method", list(relight.MODELS))
def test_every_model_shares_the_interface(dome, method):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, method)
    img = model.render([0.2, 0.1, 0.97])
    assert img.shape == (H, W, C) and img.dtype == np.float32
    b = model.basis(unseen(5))
    assert b.shape == (5, model.k) and model.coefficients.shape == (model.k, H, W, C)
    expected = np.tensordot(b, model.coefficients, axes=(1, 0))
    if model.space == "srgb":  # RTI models fit encoded values and decode the rendering
        expected = np.maximum(srgb_decode_extended(expected), 0)
    np.testing.assert_allclose(model.render(unseen(5)), expected, rtol=1e-5, atol=1e-6)
    assert np.all(model.basis([[0.5, 0.5, -0.2], [1.0, 0.0, 0.0]]) == 0)  # dome: below horizon


def test_ptm_is_exact_on_biquadratic_field(dome):
    field, coef = make_field(dome, ptm_functions)
    model = relight.fit(field, "ptm", space="linear")
    assert model.k == 6
    q = unseen()
    np.testing.assert_allclose(model.render(q), truth(ptm_functions, coef, q), atol=1e-4)


def test_srgb_ptm_is_exact_on_field_biquadratic_in_encoded_values(dome):
    encoded, coef = make_field(dome, ptm_functions)
    field = relume.ReflectanceField(srgb_decode_extended(encoded.images).astype(np.float32),
                                    encoded.directions, encoded.names)
    model = relight.fit(field, "ptm")  # default: fits sRGB-encoded values, as RTI tools do
    assert model.space == "srgb"
    q = unseen()
    expected = np.maximum(srgb_decode_extended(truth(ptm_functions, coef, q)), 0)
    np.testing.assert_allclose(model.render(q), expected, atol=1e-4)


def test_hsh3_is_exact_on_hsh_field(dome):
    field, coef = make_field(dome, lambda d: sphere.hsh(d, 3))
    model = relight.fit(field, "hsh3", space="linear")
    assert model.k == 9
    q = unseen()
    np.testing.assert_allclose(model.render(q), truth(lambda d: sphere.hsh(d, 3), coef, q),
                               atol=1e-4)
    assert relight.fit(field, "hsh2").k == 4


@pytest.mark.parametrize("method", ["nearest", "linear", "rbf"])
def test_interpolating_models_are_exact_at_the_samples(dome, method):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, method)
    expected = np.maximum(field.images, 0) if model.space == "srgb" else field.images
    np.testing.assert_allclose(model.render(dome), expected, atol=1e-4)


def test_linear_is_exact_for_linear_functions_inside_facets(dome):
    # x, y, z are linear in the hit point, not in the unit query: use a function of the hit
    # point instead, i.e. test the weights reproduce the corners' mix.
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, "linear")
    q = unseen(5)
    idx, w = sphere.barycentric_weights(model.triangulation, q)
    expected = np.einsum("qk,qkhwc->qhwc", w, field.images[idx])
    np.testing.assert_allclose(model.render(q), expected, rtol=1e-5, atol=1e-6)


def test_rbf_is_smooth_between_samples(dense_dome):
    field, coef = make_field(dense_dome, smooth_functions)
    model = relight.fit(field, "rbf", space="linear")
    q = unseen()
    np.testing.assert_allclose(model.render(q), truth(smooth_functions, coef, q), atol=0.05)


def test_nearest_picks_the_nearest(dome):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, "nearest")
    q = sphere.normalize(dome[7] + [0.01, -0.01, 0.0])
    np.testing.assert_array_equal(model.render(q), field.images[7])


@pytest.mark.parametrize("method", ["ptm", "hsh2", "hsh3"])
def test_hemispherical_models_refuse_full_sphere(method):
    field, _ = make_field(sphere.fibonacci_cap(60), smooth_functions, full_sphere=True)
    with pytest.raises(ModelError, match="hemispherical"):
        relight.fit(field, method)


def test_full_sphere_linear_lights_from_below():
    d = sphere.fibonacci_cap(60)
    field, _ = make_field(d, smooth_functions, full_sphere=True)
    model = relight.fit(field, "linear")
    np.testing.assert_allclose(model.basis([[0.1, 0.2, -0.97]]).sum(), 1.0)


# ---------------------------------------------------------------------------- light kinds

def test_small_disc_equals_point_light(dome):
    field, _ = make_field(dome, smooth_functions)
    for method in ("linear", "hsh3"):
        model = relight.fit(field, method)
        centre = sphere.normalize([0.3, -0.2, 0.8])
        np.testing.assert_allclose(relight.render_disc(model, centre, 0.5),
                                   relight.render_point(model, centre), rtol=1e-3, atol=1e-5)


def test_disc_converges(dense_dome):
    field, _ = make_field(dense_dome, smooth_functions)
    model = relight.fit(field, "linear")
    a = relight.render_disc(model, [0, 0, 1], 30.0)
    b = relight.render_disc(model, [0, 0, 1], 30.0, samples=4 * relight.disc_samples(30.0))
    np.testing.assert_allclose(a, b, rtol=5e-3)


@pytest.mark.parametrize("method", ["hsh3", "linear"])
def test_constant_envmap_is_hemisphere_integral(dome, method):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, method)
    c = 0.7
    env = relight.render_envmap(model, np.full((64, 128, 3), c))
    disc = relight.render_disc(model, [0, 0, 1], 90.0) * (2 * np.pi * c)
    np.testing.assert_allclose(env, disc, rtol=1e-2)


def _blob_map(direction, height=64, width=128, rgb=(1.0, 1.0, 1.0)):
    """A map with a small Gaussian blob at ``direction`` whose total power is 1 (per channel)."""
    dirs, solid = relight.envmap_directions(height, width)
    angle = sphere.angle_between(dirs, direction)
    blob = np.exp(-0.5 * (angle / np.radians(2.0)) ** 2)
    blob /= np.sum(blob * solid)
    return blob[..., None] * np.asarray(rgb)


def test_delta_envmap_is_point_light(dense_dome):
    field, _ = make_field(dense_dome, smooth_functions)
    model = relight.fit(field, "linear")
    d = sphere.normalize([0.4, 0.3, 0.6])
    env = relight.render_envmap(model, _blob_map(d, 128, 256))  # downsampled to 64 x 128
    np.testing.assert_allclose(env, relight.render_point(model, d), rtol=0.03)
    full = relight.render_envmap(model, _blob_map(d, 128, 256), size=None)
    np.testing.assert_allclose(full, relight.render_point(model, d), rtol=0.03)


def test_rotation_moves_blob_from_x_to_y(dense_dome):
    field, _ = make_field(dense_dome, smooth_functions)
    model = relight.fit(field, "linear")
    elev = np.radians(40.0)
    at_x = np.array([np.cos(elev), 0.0, np.sin(elev)])
    at_y = np.array([0.0, np.cos(elev), np.sin(elev)])
    env = _blob_map(at_x)
    rotated = relight.render_envmap(model, env, rotate_deg=90.0)
    np.testing.assert_allclose(rotated, relight.render_point(model, at_y), rtol=0.03)
    assert not np.allclose(rotated, relight.render_point(model, at_x), rtol=0.03)
    np.testing.assert_allclose(relight.render_envmap(model, env),
                               relight.render_point(model, at_x), rtol=0.03)


def test_lower_hemisphere_of_envmap_is_ignored_by_dome(dome):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, "ptm")
    env = np.zeros((32, 64, 3))
    env[20:] = 5.0  # light only below the horizon
    np.testing.assert_array_equal(relight.render_envmap(model, env), 0.0)


def test_negative_envmap_pixels_warn_and_clamp(dome):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, "hsh2")
    env = np.full((32, 64, 3), 0.5)
    env[3, 4] = -10.0
    with pytest.warns(UserWarning, match="negative"):
        out = relight.render_envmap(model, env)
    clean = env.copy()
    clean[3, 4] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_allclose(out, relight.render_envmap(model, clean))


def test_envmap_channels_broadcast(dome):
    grey, _ = make_field(dome, lambda d: smooth_functions(d)[:, :1])
    grey = ReflectanceField(grey.images[..., :1], grey.directions, grey.names)
    model = relight.fit(grey, "linear")
    d = sphere.normalize([0.2, 0.1, 0.9])
    rgb = relight.render_envmap(model, _blob_map(d, rgb=(1.0, 0.5, 0.25)))
    assert rgb.shape == (H, W, 3)
    np.testing.assert_allclose(rgb[..., 1], 0.5 * rgb[..., 0], rtol=1e-5)
    mono = relight.render_envmap(model, _blob_map(d)[..., 0])
    assert mono.shape == (H, W, 1)
    np.testing.assert_allclose(mono[..., 0], rgb[..., 0], rtol=1e-5)
    colour, _ = make_field(dome, smooth_functions)
    out = relight.render_envmap(relight.fit(colour, "linear"), _blob_map(d, rgb=(1.0, 0.0, 2.0)))
    assert out.shape == (H, W, 3) and np.all(out[..., 1] == 0)


def test_expose():
    img = np.ones((2, 2, 3), dtype=np.float32)
    out = relight.expose(img, -1.0)
    assert out.dtype == np.float32 and np.all(out == 0.5)
    assert np.all(relight.expose(img, 2) == 4.0)


def test_linear_clamp_option_lights_from_below_the_horizon(dome):
    field, _ = make_field(dome, smooth_functions)
    model = relight.fit(field, "linear", below_horizon="clamp")
    np.testing.assert_allclose(model.basis([[1.0, 0.0, -0.1]]).sum(), 1.0)
    with pytest.raises(ValueError, match="below_horizon"):
        relight.fit(field, "linear", below_horizon="maybe")


def test_rbf_parameters(dome):
    field, _ = make_field(dome, smooth_functions)
    default = relight.fit(field, "rbf")
    wide = relight.fit(field, "rbf", sigma_factor=2.0)
    assert wide.sigma == pytest.approx(2 * default.sigma)
    assert relight.fit(field, "rbf", sigma=0.3).sigma == 0.3


# --------------------------------------------------------------------------------------------
# A capture left on disk (issue 14): interpolating models read only the images a light needs
# --------------------------------------------------------------------------------------------

def _stored_field(tmp_path):
    from relume.capture import load_zarr
    from relume.synthetic import default_scene, dome_directions, render_field

    field = render_field(default_scene(width=40, height=30), dome_directions(14))
    relume.save(field, tmp_path / "field.zarr", format="zarr")
    return field, load_zarr(tmp_path / "field.zarr", lazy=True)


@pytest.mark.parametrize("method", relight.STREAMING_METHODS)
def test_streaming_models_render_a_lazy_store_as_in_memory(tmp_path, method) -> None:
    field, stored = _stored_field(tmp_path)
    in_memory, streamed = relight.fit(field, method), relight.fit(stored, method)
    assert not isinstance(streamed.coefficients, np.ndarray)
    assert streamed.k == in_memory.k and streamed.shape == in_memory.shape
    direction = np.array([0.3, 0.2, 0.93])
    envmap = np.random.default_rng(0).uniform(0, 1, (16, 32, 3)).astype(np.float32)
    for render in (lambda m: relight.render_point(m, direction),
                   lambda m: m.render(np.array([direction, [0.0, 0.0, 1.0]])),
                   lambda m: relight.render_disc(m, direction, 12.0),
                   lambda m: relight.render_envmap(m, envmap)):
        np.testing.assert_allclose(render(streamed), render(in_memory), rtol=1e-5, atol=1e-6)


def test_a_point_light_reads_only_its_three_corner_images(tmp_path) -> None:
    _, stored = _stored_field(tmp_path)
    model = relight.fit(stored, "linear")
    reads = []

    class Counting:
        shape = stored.images.shape

        def __getitem__(self, index):
            reads.append(index)
            return stored.images[index]

    model.coefficients = Counting()
    relight.render_point(model, [0.3, 0.2, 0.93])
    assert 1 <= len(reads) <= 3


def test_cli_relights_a_dense_store_without_loading_it(tmp_path, monkeypatch) -> None:
    from conftest import run_cli

    from relume.imageio import read_image

    field, _ = _stored_field(tmp_path)
    expected = relight.render_point(relight.fit(field, "linear"), [0.3, 0.2, 0.93])
    monkeypatch.setattr("relume.memory.available_bytes", lambda: 1000)   # no room for the field
    result = run_cli("relight", str(tmp_path / "field.zarr"), "--light", "0.3,0.2,0.93",
                     "-o", str(tmp_path / "relit.exr"))
    assert result.exit_code == 0, result.output
    image, _ = read_image(tmp_path / "relit.exr")
    np.testing.assert_allclose(image, expected, rtol=1e-3, atol=1e-5)


def test_cli_sweeps_a_dense_store_without_loading_it(tmp_path, monkeypatch) -> None:
    from conftest import run_cli

    _stored_field(tmp_path)
    monkeypatch.setattr("relume.memory.available_bytes", lambda: 1000)
    result = run_cli("sweep", str(tmp_path / "field.zarr"), "--method", "linear", "--compare",
                     "nearest", "--frames", "4", "-o", str(tmp_path / "sweep.mp4"))
    assert result.exit_code == 0, result.output
    assert (tmp_path / "sweep.mp4").stat().st_size > 0
