"""Tests of relume.sphere: triangulation, hat weights, subdivision, harmonics, plot."""

import numpy as np
import pytest
import scipy.sparse

from relume import sphere

DOME_HALF_ANGLE = np.radians(85.0)  # lights on z >= sin(5 deg)


@pytest.fixture(scope="module")
def dome230():
    return sphere.fibonacci_cap(230, DOME_HALF_ANGLE)


@pytest.fixture(scope="module")
def tri230(dome230):
    return sphere.triangulate(dome230)


def random_directions(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def upper(v):
    return v[v[:, 2] > 0]


# ---------------------------------------------------------------------------- triangulation

def test_dome_triangulation_is_outward_and_drops_the_pole(tri230):
    t = tri230
    assert t.triangles.max() < t.n and len(t.closure) > 0
    assert np.all(t.closure.max(axis=1) == t.n)  # every closure facet uses the pole
    a, b, c = (t.vertices[t.triangles[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", normal, a + b + c) > 0)
    # a closed dome surface: Euler characteristic of a disc, V - E + F = 1
    assert t.n - len(sphere.edges(t)) + len(t.triangles) == 1


def test_full_sphere_triangulation_is_closed():
    d = sphere.fibonacci_cap(200)
    t = sphere.triangulate(d, full_sphere=True)
    assert len(t.closure) == 0
    assert t.n - len(sphere.edges(t)) + len(t.triangles) == 2


@pytest.mark.parametrize("bad", [
    np.array([[1.0, 0, 0], [0, 1.0, 0]]),  # too few
    np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]),  # duplicate
])
def test_bad_input_raises(bad):
    with pytest.raises(ValueError):
        sphere.triangulate(bad)


def test_coplanar_input_raises():
    phi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    circle = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)  # a great circle
    with pytest.raises(ValueError, match="coplanar|degenerate"):
        sphere.triangulate(circle, full_sphere=True)
    with pytest.raises(ValueError, match="coplanar|degenerate|enclose"):
        sphere.triangulate(circle)  # with the pole: the origin is on the hull
    with pytest.raises(ValueError, match="enclose"):
        sphere.triangulate(sphere.fibonacci_cap(50, np.radians(60)), full_sphere=True)


def test_edges_and_neighbours_agree(tri230):
    e = sphere.edges(tri230)
    assert np.all(e[:, 0] < e[:, 1]) and len(np.unique(e, axis=0)) == len(e)
    nb = sphere.neighbours(tri230)
    assert sum(len(x) for x in nb) == 2 * len(e)
    for i, j in e[::17]:
        assert j in nb[i] and i in nb[j]


# ---------------------------------------------------------------------------- hat weights

def test_weights_sum_to_one_above_and_zero_below(tri230):
    q = random_directions(5000)
    idx, w = sphere.barycentric_weights(tri230, q)
    above = q[:, 2] > 0
    np.testing.assert_allclose(w[above].sum(axis=1), 1.0, atol=1e-12)
    assert np.all(w >= 0)
    assert np.all(w[~above] == 0)
    _, wc = sphere.barycentric_weights(tri230, q, below_horizon="clamp")
    np.testing.assert_allclose(wc.sum(axis=1), 1.0, atol=1e-12)


def test_weights_reconstruct_direction_inside_hull(tri230):
    q = upper(random_directions(2000, seed=1))
    q = q[q[:, 2] > 0.2]  # well inside the lowest ring
    idx, w = sphere.barycentric_weights(tri230, q)
    hit = np.einsum("qk,qkj->qj", w, tri230.vertices[idx])
    hit /= np.linalg.norm(hit, axis=1, keepdims=True)
    np.testing.assert_allclose(hit, q, atol=1e-9)  # the ray hits the planar facet at w


def test_exact_at_vertices(dome230, tri230):
    W = sphere.weight_matrix(tri230, dome230)
    assert scipy.sparse.issparse(W)
    np.testing.assert_allclose(W.toarray(), np.eye(len(dome230)), atol=1e-12)


def test_points_on_an_edge_use_only_its_ends(tri230):
    e = sphere.edges(tri230)[::5]
    a, b = tri230.vertices[e[:, 0]], tri230.vertices[e[:, 1]]
    t = np.linspace(0.2, 0.8, len(e))[:, None]
    q = (1 - t) * a + t * b
    W = sphere.weight_matrix(tri230, q).toarray()
    for row, (i, j), tt in zip(W, e, t[:, 0]):
        assert set(np.flatnonzero(row)) == {i, j}
        np.testing.assert_allclose(row[[i, j]], [1 - tt, tt], atol=1e-9)


def test_below_lowest_ring_clamps_to_nearest_facet(tri230):
    q = sphere.normalize([[1.0, 0.2, 0.02], [-0.3, 1.0, 0.01]])  # below sin(5 deg)
    idx, w = sphere.barycentric_weights(tri230, q)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    low = tri230.vertices[idx][w > 0]
    assert np.all(low[:, 2] < 0.35)  # corners from the lowest rings


def test_full_sphere_weights_cover_the_sphere():
    t = sphere.triangulate(random_directions(300, seed=3), full_sphere=True)
    idx, w = sphere.barycentric_weights(t, random_directions(20000, seed=4))
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)


def test_many_queries_on_the_dense_mesh():
    """50,000 queries on the 230 -> ~3500 mesh (its speed is a row of
    benchmarks/kernel_speed.py): every query above the horizon gets a convex combination of one facet."""
    d = sphere.subdivide_directions(sphere.fibonacci_cap(230, DOME_HALF_ANGLE), 2)
    t = sphere.triangulate(d)
    q = sphere.fibonacci_cap(50000)
    idx, w = sphere.barycentric_weights(t, q)
    assert idx.shape == (50000, 3) and np.all(w >= -1e-9)
    total = w.sum(axis=1)
    above = q[:, 2] > 1e-6                        # on the horizon a dome contributes nothing
    np.testing.assert_allclose(total[above], 1.0, atol=1e-9)


def test_nearest_directions(dome230):
    angles, idx = sphere.nearest_directions(dome230, dome230[:10], k=3)
    assert angles.shape == (10, 3) and np.all(idx[:, 0] == np.arange(10))
    np.testing.assert_allclose(angles[:, 0], 0.0, atol=1e-7)
    np.testing.assert_allclose(angles[:, 1], sphere.angle_between(dome230[:10], dome230[idx[:, 1]]))


def test_angle_between():
    assert sphere.angle_between([1, 0, 0], [0, 2, 0]) == pytest.approx(np.pi / 2)
    assert sphere.angle_between([0, 0, 1], [0, 0, -1]) == pytest.approx(np.pi)


# ---------------------------------------------------------------------------- subdivision

def test_subdivision_counts(dome230, tri230):
    one = sphere.subdivide(tri230)
    assert len(one) == 230 + len(sphere.edges(tri230))
    np.testing.assert_array_equal(one[:230], tri230.vertices)
    np.testing.assert_allclose(np.linalg.norm(one, axis=1), 1.0)
    assert 840 <= len(one) <= 930
    t1 = sphere.triangulate(one)
    two = sphere.subdivide(t1)
    assert len(two) == len(one) + len(sphere.edges(t1))
    assert 3300 <= len(two) <= 3700
    np.testing.assert_allclose(sphere.subdivide_directions(dome230, 2), two)


# ---------------------------------------------------------------------------- harmonics

def _latlong(n_theta, n_phi, theta_max):
    theta = (np.arange(n_theta) + 0.5) * theta_max / n_theta
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)
    weight = np.sin(t) * (theta_max / n_theta) * (2 * np.pi / n_phi)
    return d.reshape(-1, 3), weight.ravel()


def test_real_sh_orthonormal():
    d, w = _latlong(200, 400, np.pi)
    Y = sphere.real_sh(d, bands=4)
    assert Y.shape == (len(d), 16)
    np.testing.assert_allclose((Y * w[:, None]).T @ Y, np.eye(16), atol=1e-3)
    np.testing.assert_allclose(sphere.real_sh(d[:5], bands=2), Y[:5, :4])


@pytest.mark.parametrize("order", [2, 3])
def test_hsh_orthonormal_on_hemisphere(order):
    d, w = _latlong(200, 400, np.pi / 2)
    H = sphere.hsh(d, order)
    assert H.shape == (len(d), order**2)
    np.testing.assert_allclose((H * w[:, None]).T @ H, np.eye(order**2), atol=1e-3)


def test_fibonacci_cap_is_on_the_cap():
    d = sphere.fibonacci_cap(500, np.radians(20), centre=[1.0, 0, 0])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.all(np.degrees(sphere.angle_between(d, [1.0, 0, 0])) <= 20 + 1e-9)


# ---------------------------------------------------------------------------- plot

def test_plot_directions(tmp_path, dome230):
    path = tmp_path / "lights.png"
    fig = sphere.plot_directions(dome230, path=path, title="dome")
    assert path.stat().st_size > 1000 and fig is not None
    fig = sphere.plot_directions(random_directions(60), path=tmp_path / "full.png")
    assert (tmp_path / "full.png").exists()
