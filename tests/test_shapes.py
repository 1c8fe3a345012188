"""Tests of flipfem.particles.shapes: partition of unity, moments, wall folding, ordering,
gradients."""

import itertools

import numpy as np
import pytest

from flipfem.geometry.natural import push_forward
from flipfem.particles.shapes import SHAPES, get_shape, trilinear_grad_natural

DIMS = (2, 3)


def random_xi(rng, n, d):
    """Random natural coordinates, a quarter of the rows with entries exactly 0 or 1."""
    xi = rng.uniform(0, 1, (n, d))
    xi[: n // 4] = rng.integers(0, 2, (n // 4, d))
    xi[n // 4 : n // 2, 0] = rng.integers(0, 2, n // 2 - n // 4)
    return xi


def bspline2(t):
    """Uniform quadratic b-spline of the distance t (cell units), written independently."""
    t = np.abs(t)
    return np.where(t < 0.5, 0.75 - t**2, np.where(t < 1.5, 0.5 * (1.5 - t) ** 2, 0.0))


def stencil(d, width):
    """(width**d, d) 1D indices of every weight, direction 0 fastest."""
    return np.array([k[::-1] for k in itertools.product(range(width), repeat=d)])


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_partition_of_unity(name, d):
    rng = np.random.default_rng(10)
    shape = SHAPES[name]
    n = 2000
    xi = random_xi(rng, n, d)
    lo = rng.random((n, d)) < 0.3
    hi = rng.random((n, d)) < 0.3
    for walls in ((None, None), (lo, None), (None, hi), (lo, hi)):
        w = shape.weights(xi, *walls)
        assert w.shape == (n, shape.support(d))
        assert np.all(w >= 0.0)
        np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-14)


@pytest.mark.parametrize("d", DIMS)
def test_quadratic_bspline_matches_independent_formula(d):
    rng = np.random.default_rng(11)
    xi = random_xi(rng, 500, d)
    w = get_shape("quadratic_bspline").weights(xi)
    o = stencil(d, 3) - 1  # offsets, in neighbour-table order (o0 fastest)
    # cell at offset o has its centre at o + 1/2 in units of the particle's cell
    ref = np.prod(bspline2(xi[:, None, :] - (o[None] + 0.5)), axis=2)
    np.testing.assert_allclose(w, ref, rtol=0, atol=1e-15)
    # explicitly: column (o0+1) + 3 (o1+1) + ... of the +x neighbour is centre + 1, of the -y
    # neighbour centre - 3; weights s^2/2 and (1-s)^2/2 times 3/4 - (s - 1/2)^2 elsewhere
    centre = (3**d - 1) // 2
    mid = 0.75 - (xi - 0.5) ** 2
    np.testing.assert_allclose(
        w[:, centre + 1], 0.5 * xi[:, 0] ** 2 * np.prod(mid[:, 1:], axis=1), rtol=1e-14
    )
    rest = np.prod(np.delete(mid, 1, axis=1), axis=1)
    np.testing.assert_allclose(w[:, centre - 3], 0.5 * (1 - xi[:, 1]) ** 2 * rest, rtol=1e-14)


@pytest.mark.parametrize("d", DIMS)
def test_quadratic_bspline_first_moment(d):
    """sum_o w_o (i + o + 1/2) = i + s: a linear function of the cell centres is reproduced."""
    rng = np.random.default_rng(12)
    n = 1000
    xi = random_xi(rng, n, d)
    i = rng.integers(1, 50, (n, d))  # logical index of the particle's cell, away from walls
    w = get_shape("quadratic_bspline").weights(xi)
    centres = i[:, None, :] + (stencil(d, 3)[None] - 1) + 0.5  # (n, 3**d, d)
    np.testing.assert_allclose(np.einsum("pk,pka->pa", w, centres), i + xi, rtol=0, atol=1e-13)


@pytest.mark.parametrize("d", DIMS)
def test_wall_folding(d):
    rng = np.random.default_rng(13)
    n = 600
    xi = random_xi(rng, n, d)
    lo = rng.random((n, d)) < 0.5
    hi = rng.random((n, d)) < 0.5
    k = stencil(d, 3)  # (27, d) 1D indices 0, 1, 2 = offsets -1, 0, +1
    for name in ("quadratic_bspline", "ngp"):
        shape = get_shape(name)
        free = shape.weights(xi)
        w = shape.weights(xi, lo, hi)
        # no weight on the ghost cells outside a wall
        ghost = (lo[:, None, :] & (k[None] == 0)) | (hi[:, None, :] & (k[None] == 2))
        assert np.all(w[ghost.any(axis=2)] == 0.0)
        # folding = mirroring the ghost cell onto the particle's own cell: sum the free weights
        # over the images of each stencil cell
        image = np.where(ghost, 1, k[None])  # (n, 27, d)
        col = np.einsum("pka,a->pk", image, 3 ** np.arange(d))
        ref = np.zeros_like(free)
        np.add.at(ref, (np.arange(n)[:, None], col), free)
        np.testing.assert_allclose(w, ref, rtol=0, atol=1e-15)
    # vertex-centred shapes ignore walls
    tri = get_shape("trilinear")
    np.testing.assert_array_equal(tri.weights(xi, lo, hi), tri.weights(xi))


@pytest.mark.parametrize("d", DIMS)
def test_ngp_is_own_cell(d):
    xi = random_xi(np.random.default_rng(14), 100, d)
    shape = get_shape("ngp")
    w = shape.weights(xi)
    assert shape.centring == "cell" and shape.support(d) == 3**d
    expected = np.zeros_like(w)
    expected[:, (3**d - 1) // 2] = 1.0
    np.testing.assert_array_equal(w, expected)


@pytest.mark.parametrize("d", DIMS)
def test_trilinear_reproduces_positions(d):
    """sum_v N_v(xi) X_v == push_forward(xi) on random distorted cells (vertex ordering)."""
    rng = np.random.default_rng(15)
    n = 500
    corners = stencil(d, 2).astype(float)  # vertex v = a + 2 b + 4 c at (a, b, c)
    X = corners[None] + rng.uniform(-0.3, 0.3, (n, 2**d, d))
    vc = X.reshape(-1, d)
    cv = np.arange(n * 2**d, dtype=np.int32).reshape(n, 2**d)
    xi = random_xi(rng, n, d)
    shape = get_shape("trilinear")
    assert shape.centring == "vertex" and shape.support(d) == 2**d
    w = shape.weights(xi)
    x = push_forward(vc, cv, np.arange(n, dtype=np.int32), xi)
    np.testing.assert_allclose(np.einsum("pv,pvi->pi", w, X), x, rtol=0, atol=1e-14)
    # the weights are the vertex products prod_a (xi_a or 1 - xi_a)
    ref = np.prod(np.where(corners[None] == 1.0, xi[:, None], 1 - xi[:, None]), axis=2)
    np.testing.assert_allclose(w, ref, rtol=0, atol=1e-15)


@pytest.mark.parametrize("d", DIMS)
def test_trilinear_gradient_vs_finite_differences(d):
    rng = np.random.default_rng(16)
    xi = rng.uniform(0, 1, (300, d))
    G = trilinear_grad_natural(xi)
    assert G.shape == (300, 2**d, d)
    shape = get_shape("trilinear")
    h = 1e-6  # weights are linear in each xi_j separately: central differences are exact
    for j in range(d):
        e = np.zeros(d)
        e[j] = h
        fd = (shape.weights(xi + e) - shape.weights(xi - e)) / (2 * h)
        np.testing.assert_allclose(G[:, :, j], fd, rtol=0, atol=1e-9)
    np.testing.assert_allclose(G.sum(axis=1), 0.0, atol=1e-15)  # gradient of sum_v N_v = 1


def test_registry_and_errors():
    assert {"trilinear", "quadratic_bspline", "ngp"} <= set(SHAPES)
    for name, shape in SHAPES.items():
        assert get_shape(name) is shape and shape.name == name
        assert shape.centring in ("vertex", "cell")
    with pytest.raises(ValueError, match="quadratic_bspline") as err:
        get_shape("cubic")
    assert all(name in str(err.value) for name in SHAPES)
    with pytest.raises(ValueError):
        SHAPES["ngp"].weights(np.zeros((3, 4)))
    with pytest.raises(ValueError):
        SHAPES["ngp"].weights(np.zeros((3, 2)), wall_lo=np.zeros((3, 3), bool))
