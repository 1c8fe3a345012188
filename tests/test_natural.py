"""Tests of flipfem.geometry.natural: cell maps, Jacobians, volumes, Newton inversion, walk
location."""

import itertools

import numpy as np
import pytest

from flipfem.geometry.natural import (
    FAILED,
    FOUND,
    LEFT_CELLS,
    cell_volumes,
    jacobian,
    pull_back,
    push_forward,
    walk_locate,
)

DIMS = (2, 3)


# --------------------------------------------------------------------------------------------
# independent reference computations (plain numpy)
# --------------------------------------------------------------------------------------------
def bits(d):
    """(2**d, d) bit pattern of the vertices in tensor-product order v = a + 2b + 4c."""
    return np.array([[(v >> a) & 1 for a in range(d)] for v in range(2**d)])


def ref_map(X, xi):
    """x = sum_v N_v(xi) X_v with X (n, 2**d, d) cell vertices, xi (n, d)."""
    B = bits(xi.shape[1])
    N = np.prod(np.where(B[None], xi[:, None, :], 1.0 - xi[:, None, :]), axis=2)
    return np.einsum("pv,pvi->pi", N, X)


def corner_dets(X):
    """det J at the 2^d corners of cells X (n, 2**d, d), from the edge vectors at each corner."""
    d = X.shape[2]
    B = bits(d)
    dets = []
    for v in range(2**d):
        cols = []
        for a in range(d):
            w = v ^ (1 << a)
            sign = 1.0 if B[v, a] == 0 else -1.0
            cols.append(sign * (X[:, w] - X[:, v]))
        dets.append(np.linalg.det(np.stack(cols, axis=2)))
    return np.stack(dets, axis=1)


def random_cells(rng, n, d, amp=0.3):
    """n unit cells with every vertex coordinate perturbed by up to amp, det J > 0 at corners."""
    X = np.empty((0, 2**d, d))
    while len(X) < n:
        Y = bits(d)[None].astype(float) + rng.uniform(-amp, amp, (2 * n, 2**d, d))
        X = np.concatenate([X, Y[np.all(corner_dets(Y) > 0.0, axis=1)]])
    return X[:n]


def as_mesh(X):
    """Disconnected mesh (vertex_coords, cell_vertices) of cells X (n, 2**d, d)."""
    n, nv, d = X.shape
    return X.reshape(-1, d).copy(), np.arange(n * nv, dtype=np.int32).reshape(n, nv)


def graded(rng, X, ratio=100.0):
    """Thin, rotated versions of cells X: direction 1 scaled by 1/ratio, shifted off 0."""
    n, _, d = X.shape
    scale = np.ones(d)
    scale[1] = 1.0 / ratio
    Q = np.linalg.qr(rng.normal(size=(n, d, d)))[0]
    return np.einsum("pij,pvj->pvi", Q, X * scale) + 1.0


def logical_indices(shape):
    """(prod(shape), d) logical index of every entry of a grid numbered with index 0 fastest."""
    ids = np.arange(np.prod(shape))
    strides = np.cumprod([1, *shape[:-1]])
    return np.stack([(ids // strides[a]) % shape[a] for a in range(len(shape))], axis=1)


def make_grid(shape, periodic_x=True, amp=0.2, ratio=1.3, seed=0):
    """Distorted, graded structured grid of [0, L_0] x ... with logical neighbour tables.

    Cell sizes grow geometrically by ``ratio`` along every direction; interior vertices are
    moved randomly by up to ``amp`` times the smaller adjacent spacing per coordinate, so the
    boundaries stay planar (and periodic in x when asked).
    """
    rng = np.random.default_rng(seed)
    d = len(shape)
    lengths = np.array([2.0, 1.0, 1.5][:d])
    edges = []
    for a, n in enumerate(shape):
        e = np.concatenate([[0.0], np.cumsum(ratio ** np.arange(n))])
        edges.append(e * lengths[a] / e[-1])
    vidx = logical_indices([n + 1 for n in shape])  # vertex id = i + (nx+1) j + ...
    X = np.stack([edges[a][vidx[:, a]] for a in range(d)], axis=1)
    interior = np.all((vidx > 0) & (vidx < np.array(shape)), axis=1)
    for a in range(d):
        h = np.diff(edges[a])
        hloc = np.minimum(h[np.maximum(vidx[:, a] - 1, 0)], h[np.minimum(vidx[:, a], shape[a] - 1)])
        X[interior, a] += amp * hloc[interior] * rng.uniform(-1, 1, interior.sum())

    cidx = logical_indices(shape)  # cell id = i + nx j + ...
    vstride = np.cumprod([1, *(n + 1 for n in shape[:-1])])
    cstride = np.cumprod([1, *shape[:-1]])
    cell_vertices = np.stack(
        [(cidx + bits(d)[v]) @ vstride for v in range(2**d)], axis=1
    ).astype(np.int32)
    neighbours = np.full((len(cidx), 3**d), -1, dtype=np.int32)
    for col, off in enumerate(itertools.product((-1, 0, 1), repeat=d)):
        j = cidx + np.array(off[::-1])  # product varies the last entry fastest; o0 is fastest
        if periodic_x:
            j[:, 0] %= shape[0]
        ok = np.all((j >= 0) & (j < np.array(shape)), axis=1)
        neighbours[ok, col] = j[ok] @ cstride
    period = np.zeros((d, d))
    if periodic_x:
        period[0, 0] = lengths[0]
    assert np.all(corner_dets(X[cell_vertices]) > 0.0)
    return dict(
        vertex_coords=X,
        cell_vertices=cell_vertices,
        neighbours=neighbours,
        cell_ijk=cidx.astype(np.int32),
        ncells=np.array(shape, dtype=np.int64),
        period=period,
        lengths=lengths,
    )


def walk(g, cells, x, **kw):
    keys = ("vertex_coords", "cell_vertices", "neighbours", "cell_ijk", "ncells", "period")
    return walk_locate(*(g[k] for k in keys), cells, x, **kw)


def cell_at(g, ijk):
    ncells = g["ncells"]
    return (ijk @ np.cumprod(np.concatenate([[1], ncells[:-1]]))).astype(np.int32)


GRIDS = {2: (7, 6), 3: (5, 4, 4)}
GRIDS_BIG = {2: (20, 16), 3: (10, 8, 9)}


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d", DIMS)
def test_grid_helper_neighbours(d):
    g = make_grid(GRIDS[d])
    nb, ijk = g["neighbours"], g["cell_ijk"]
    centre = (3**d - 1) // 2
    assert np.array_equal(nb[:, centre], np.arange(len(ijk)))
    # +x neighbour: i + 1 modulo nx (periodic), same j, k
    e = ijk[nb[:, centre + 1]]
    assert np.array_equal(e[:, 0], (ijk[:, 0] + 1) % GRIDS[d][0])
    assert np.array_equal(e[:, 1:], ijk[:, 1:])
    # -y neighbour missing exactly on the low wall
    assert np.array_equal(nb[:, centre - 3] < 0, ijk[:, 1] == 0)


@pytest.mark.parametrize("d", DIMS)
def test_push_forward_matches_reference(d):
    rng = np.random.default_rng(1)
    X = random_cells(rng, 200, d)
    vc, cv = as_mesh(X)
    xi = rng.uniform(-0.5, 1.5, (200, d))
    cells = np.arange(200, dtype=np.int32)
    np.testing.assert_allclose(push_forward(vc, cv, cells, xi), ref_map(X, xi), atol=1e-14)
    # vertices map to themselves
    for v, corner in enumerate(bits(d)):
        xv = push_forward(vc, cv, cells, np.tile(corner.astype(float), (200, 1)))
        np.testing.assert_allclose(xv, X[:, v], atol=1e-15)


@pytest.mark.parametrize("d", DIMS)
def test_jacobian_vs_finite_differences(d):
    rng = np.random.default_rng(2)
    X = random_cells(rng, 100, d)
    vc, cv = as_mesh(X)
    cells = np.arange(100, dtype=np.int32)
    xi = rng.uniform(0, 1, (100, d))
    J = jacobian(vc, cv, cells, xi)
    h = 1e-6  # the map is linear in each xi_j separately: central differences are exact
    for j in range(d):
        dxi = np.zeros(d)
        dxi[j] = h
        fd = (ref_map(X, xi + dxi) - ref_map(X, xi - dxi)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-9)


def test_cell_volumes_single_cells():
    rng = np.random.default_rng(3)
    # quads: exact area = shoelace polygon area (edges are straight), vertex order 0, 1, 3, 2
    X = random_cells(rng, 300, 2)
    P = X[:, [0, 1, 3, 2]]
    shoelace = 0.5 * np.sum(
        P[:, :, 0] * np.roll(P[:, :, 1], -1, axis=1) - np.roll(P[:, :, 0], -1, axis=1) * P[:, :, 1],
        axis=1,
    )
    np.testing.assert_allclose(cell_volumes(*as_mesh(X)), shoelace, rtol=1e-13)
    # hexes: compare with a 4^3-point Gauss rule of det J (independent quadrature)
    X = random_cells(rng, 50, 3)
    vc, cv = as_mesh(X)
    t, w = np.polynomial.legendre.leggauss(4)
    t, w = 0.5 * (t + 1), 0.5 * w
    q = np.array(list(itertools.product(t, t, t)))
    wq = np.prod(np.array(list(itertools.product(w, w, w))), axis=1)
    cells = np.repeat(np.arange(50, dtype=np.int32), len(q))
    dets = np.linalg.det(jacobian(vc, cv, cells, np.tile(q, (50, 1)))).reshape(50, -1)
    np.testing.assert_allclose(cell_volumes(vc, cv), dets @ wq, rtol=1e-13)
    # an affine cell: |det A|
    A = np.array([[2.0, 0.3, 0.1], [0.2, 1.0, -0.4], [0.0, 0.5, 3.0]])
    Xa = (bits(3) @ A.T)[None]
    np.testing.assert_allclose(cell_volumes(*as_mesh(Xa)), [np.linalg.det(A)], rtol=1e-14)


@pytest.mark.parametrize("d", DIMS)
def test_cell_volumes_sum_to_domain(d):
    g = make_grid(GRIDS[d], periodic_x=False)
    vol = cell_volumes(g["vertex_coords"], g["cell_vertices"])
    assert np.all(vol > 0)
    assert abs(vol.sum() - np.prod(g["lengths"])) < 1e-12


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", ["distorted", "graded"])
def test_pull_back_inverts_push_forward(d, kind):
    rng = np.random.default_rng(4)
    n = 4000
    X = random_cells(rng, n, d)
    if kind == "graded":
        X = graded(rng, X, ratio=100.0)
    vc, cv = as_mesh(X)
    cells = np.arange(n, dtype=np.int32)
    xi = rng.uniform(0, 1, (n, d))
    xi[: n // 4] = rng.integers(0, 2, (n // 4, d))  # corners
    xi[n // 4 : n // 2, 0] = rng.integers(0, 2, n // 4)  # faces
    x = push_forward(vc, cv, cells, xi)
    xi2, ok = pull_back(vc, cv, cells, x)
    assert ok.all()
    np.testing.assert_allclose(xi2, xi, rtol=0, atol=1e-12)


@pytest.mark.parametrize("d", DIMS)
def test_pull_back_outside_is_not_clamped(d):
    rng = np.random.default_rng(5)
    n = 500
    X = random_cells(rng, n, d, amp=0.1)
    vc, cv = as_mesh(X)
    cells = np.arange(n, dtype=np.int32)
    xi = rng.uniform(-0.5, 1.5, (n, d))
    xi2, ok = pull_back(vc, cv, cells, push_forward(vc, cv, cells, xi))
    assert ok.all()
    np.testing.assert_allclose(xi2, xi, rtol=0, atol=1e-12)
    # and an affine cell far outside: one exact answer
    A = np.array([[1.0, 0.4, 0.0], [0.0, 2.0, 0.3], [0.1, 0.0, 0.5]])[:d, :d]
    vc, cv = as_mesh((bits(d) @ A.T)[None])
    target = np.full((1, d), 7.25)
    xi3, ok = pull_back(vc, cv, np.zeros(1, np.int32), target @ A.T)
    assert ok.all()
    np.testing.assert_allclose(xi3, target, atol=1e-12)


def test_pull_back_reports_failure():
    # a degenerate (zero-area) quad: J singular everywhere
    vc = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    cv = np.array([[0, 1, 2, 3]], np.int32)
    _, ok = pull_back(vc, cv, np.zeros(1, np.int32), np.array([[0.5, 0.5]]))
    assert not ok.any()
    _, ok = pull_back(*as_mesh(bits(2)[None].astype(float)), [0], [[0.3, 0.6]], max_iter=0)
    assert not ok.any()


def assert_same_modulo_period(g, x_new, x):
    """x_new == x + k L e_0 for integers k (the grids are periodic in x only)."""
    shift = (x_new - x) / g["lengths"][0]
    np.testing.assert_array_equal(x_new[:, 1:], x[:, 1:])
    np.testing.assert_allclose(shift[:, 0], np.round(shift[:, 0]), rtol=0, atol=1e-14)


def check_found(g, cells, xi, x_new, status):
    assert np.all(status == FOUND)
    assert np.all((xi >= 0.0) & (xi <= 1.0))
    x_back = push_forward(g["vertex_coords"], g["cell_vertices"], cells, xi)
    np.testing.assert_allclose(x_back, x_new, rtol=0, atol=1e-12)


@pytest.mark.parametrize("d", DIMS)
def test_walk_locate_from_far_cells(d):
    g = make_grid(GRIDS[d])
    rng = np.random.default_rng(6)
    ncells = g["ncells"]
    n = 3000
    true = rng.integers(0, len(g["cell_ijk"]), n).astype(np.int32)
    xi = rng.uniform(0, 1, (n, d))
    x = push_forward(g["vertex_coords"], g["cell_vertices"], true, xi)
    # first guess 2 to 4 cells away per direction, without crossing the periodic face
    off = rng.integers(2, 5, (n, d)) * rng.choice([-1, 1], (n, d))
    start = cell_at(g, np.clip(g["cell_ijk"][true] + off, 0, ncells - 1))
    assert np.mean(start != true) > 0.95
    cells, xi2, x_new, status = walk(g, start, x)
    check_found(g, cells, xi2, x_new, status)
    assert np.array_equal(cells, true)
    np.testing.assert_allclose(xi2, xi, atol=1e-10)
    np.testing.assert_allclose(x_new, x, rtol=0, atol=1e-14)  # +-period round-off if wrapped


@pytest.mark.parametrize("d", DIMS)
def test_walk_locate_from_anywhere(d):
    """Random first guesses anywhere on a strongly distorted grid: far from the guess the
    extrapolated map folds, the walk must still find the cell (face planes, cycle search)."""
    g = make_grid(GRIDS_BIG[d], amp=0.3 if d == 2 else 0.2, ratio=1.15, seed=3)
    rng = np.random.default_rng(17)
    n = 20000
    nc = len(g["cell_ijk"])
    true = rng.integers(0, nc, n).astype(np.int32)
    xi = rng.uniform(0, 1, (n, d))
    x = push_forward(g["vertex_coords"], g["cell_vertices"], true, xi)
    cells, xi2, x_new, status = walk(g, rng.integers(0, nc, n).astype(np.int32), x)
    check_found(g, cells, xi2, x_new, status)
    assert np.array_equal(cells, true)
    assert_same_modulo_period(g, x_new, x)


@pytest.mark.parametrize("d", DIMS)
def test_walk_locate_vertices_and_faces(d):
    g = make_grid(GRIDS[d])
    rng = np.random.default_rng(7)
    vc, cv = g["vertex_coords"], g["cell_vertices"]
    nc = len(cv)
    # every vertex, reached from each cell that owns it and from a random cell
    owner = np.repeat(np.arange(nc, dtype=np.int32), 2**d)
    x_v = vc[cv.ravel()]
    # face points: one natural coordinate exactly 0 or 1
    m = 2000
    fc = rng.integers(0, nc, m).astype(np.int32)
    fxi = rng.uniform(0, 1, (m, d))
    fxi[np.arange(m), rng.integers(0, d, m)] = rng.integers(0, 2, m)
    x_f = push_forward(vc, cv, fc, fxi)
    x = np.concatenate([x_v, x_v, x_f, x_f])
    start = np.concatenate(
        [owner, rng.integers(0, nc, len(owner)), fc, rng.integers(0, nc, m)]
    ).astype(np.int32)
    cells, xi, x_new, status = walk(g, start, x, max_steps=32)
    check_found(g, cells, xi, x_new, status)
    assert_same_modulo_period(g, x_new, x)
    # without any margin, round-off ping-pong across faces ends by relaxing eps (off the walls,
    # where a point would count as outside)
    inner = np.all((x[:, 1:] > 1e-9) & (x[:, 1:] < g["lengths"][1:] - 1e-9), axis=1)
    cells, xi, x_new, status = walk(g, start[inner], x[inner], eps=0.0)
    check_found(g, cells, xi, x_new, status)


@pytest.mark.parametrize("d", DIMS)
def test_walk_locate_periodic_wrap(d):
    g = make_grid(GRIDS[d])
    rng = np.random.default_rng(8)
    nx = g["ncells"][0]
    ijk = g["cell_ijk"]
    n = 500
    L = g["period"][0]
    for lo_side in (True, False):
        # points in the first (last) column of cells, pushed across the far periodic face
        column = np.flatnonzero(ijk[:, 0] == (0 if lo_side else nx - 1)).astype(np.int32)
        true = rng.choice(column, n).astype(np.int32)
        xi = rng.uniform(0, 1, (n, d))
        x = push_forward(g["vertex_coords"], g["cell_vertices"], true, xi)
        x_out = x + L if lo_side else x - L
        sijk = ijk[true].copy()
        sijk[:, 0] = nx - 1 - rng.integers(0, 2, n) if lo_side else rng.integers(0, 2, n)
        cells, xi2, x_new, status = walk(g, cell_at(g, sijk), x_out)
        check_found(g, cells, xi2, x_new, status)
        assert np.array_equal(cells, true)
        np.testing.assert_allclose(x_new, x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(xi2, xi, atol=1e-10)


@pytest.mark.parametrize("d", DIMS)
def test_walk_locate_beyond_wall(d):
    g = make_grid(GRIDS[d])
    rng = np.random.default_rng(9)
    n = 500
    ny = g["ncells"][1]
    x = rng.uniform(0, 1, (n, d)) * g["lengths"]
    x[: n // 2, 1] = g["lengths"][1] * (1.0 + rng.uniform(1e-6, 0.5, n // 2))  # above
    x[n // 2 :, 1] = -g["lengths"][1] * rng.uniform(1e-6, 0.5, n - n // 2)  # below
    start = rng.integers(0, len(g["cell_ijk"]), n).astype(np.int32)
    cells, xi, x_new, status = walk(g, start, x)
    assert np.all(status == LEFT_CELLS)
    assert_same_modulo_period(g, x_new, x)  # walking there may have crossed the periodic face
    j = g["cell_ijk"][cells, 1]
    assert np.all(j[: n // 2] == ny - 1) and np.all(j[n // 2 :] == 0)
    assert np.all(xi[: n // 2, 1] > 1.0) and np.all(xi[n // 2 :, 1] < 0.0)


def test_walk_locate_max_steps():
    g = make_grid(GRIDS[2])
    x = push_forward(g["vertex_coords"], g["cell_vertices"], [0], [[0.5, 0.5]])
    far = cell_at(g, np.array([[3, 5]]))
    _, _, _, status = walk(g, far, x, max_steps=2)
    assert status[0] == FAILED
    cells, _, _, status = walk(g, far, x)
    assert status[0] == FOUND and cells[0] == 0


# --------------------------------------------------------------------------------------------
# track_locate (flipfem.geometry.locate): the walk with Newton from the old xi, against walk_locate
# --------------------------------------------------------------------------------------------
def track(g, cells, xi_old, x, **kw):
    from flipfem.geometry.locate import track_locate

    keys = ("vertex_coords", "cell_vertices", "neighbours", "cell_ijk", "ncells", "period")
    return track_locate(*(g[k] for k in keys), cells, xi_old, x, **kw)


def assert_same_locate(a, b):
    """Same status, cells and periodic shifts; natural coordinates of the points found to
    1e-12 (the Newton tolerance; the fast path stops on an error estimate of tol / 10)."""
    assert np.array_equal(a[3], b[3])
    assert np.array_equal(a[0], b[0])
    found = b[3] == FOUND
    np.testing.assert_allclose(a[1][found], b[1][found], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[2], b[2], rtol=0, atol=1e-14)


@pytest.mark.parametrize("d", DIMS)
def test_track_locate_matches_walk(d):
    """Jumps of up to 3 cells from the old cell, and vertices and face points reached from a
    neighbouring cell (ties on faces: the first cell the walk meets), on a distorted, graded
    grid periodic in x; xi_old random in [0, 1]^d (any start gives the same answer)."""
    g = make_grid(GRIDS_BIG[d], amp=0.3 if d == 2 else 0.2, ratio=1.15, seed=3)
    rng = np.random.default_rng(21)
    vc, cv = g["vertex_coords"], g["cell_vertices"]
    nc = len(cv)
    n = 4000
    start = rng.integers(0, nc, n).astype(np.int32)
    x = push_forward(vc, cv, start, rng.uniform(-2.0, 3.0, (n, d)))
    # vertices and face points of the neighbours of the start cell
    fc = rng.integers(0, nc, n).astype(np.int32)
    fxi = rng.uniform(0, 1, (n, d))
    fxi[np.arange(n), rng.integers(0, d, n)] = rng.integers(0, 2, n)
    fxi[: n // 4] = rng.integers(0, 2, (n // 4, d))  # corners
    nb = g["neighbours"][fc, rng.integers(0, 3**d, n)]
    ok = nb >= 0
    x = np.concatenate([x, push_forward(vc, cv, fc, fxi)[ok]])
    start = np.concatenate([start, nb[ok]]).astype(np.int32)
    xi_old = rng.uniform(0, 1, (len(x), d))
    ref = walk(g, start, x)
    assert np.mean(ref[3] == FOUND) > 0.8  # the others beyond the walls in y
    got = track(g, start, xi_old, x)
    assert_same_locate([r[:n] for r in got], [r[:n] for r in ref])
    assert_same_or_tied(g, got, ref)
    # in place, with the outputs aliasing the inputs, and from xi = 1/2
    out = (start.copy(), xi_old.copy(), x.copy(), np.empty(len(x), np.int8))
    got2 = track(g, out[0], out[1], out[2], out=out)
    assert all(o is r for o, r in zip(out, got2, strict=True))
    assert_same_locate(got2, got)
    assert_same_or_tied(g, track(g, start, np.full_like(xi_old, 0.5), x), ref)


def assert_same_or_tied(g, a, b):
    """As assert_same_locate, except that a point on a face or vertex shared by two cells may
    land in either (which one depends on the round-off of Newton's iterates on the way):
    then both cells hold it on their boundary, at logical distance at most 1."""
    differ = a[0] != b[0]
    assert np.mean(differ) < 0.05
    keep = ~differ
    assert_same_locate([r[keep] for r in a], [r[keep] for r in b])
    assert_same_modulo_period(g, a[2][differ], b[2][differ])  # a tie across the periodic face
    for cells, xi, x, status in (a, b):
        assert np.all(status[differ] == FOUND)
        on_face = np.any((xi[differ] < 1e-12) | (xi[differ] > 1.0 - 1e-12), axis=1)
        assert np.all(on_face)
        x_back = push_forward(g["vertex_coords"], g["cell_vertices"], cells[differ], xi[differ])
        np.testing.assert_allclose(x_back, x[differ], rtol=0, atol=1e-12)
    step = np.abs(g["cell_ijk"][a[0][differ]] - g["cell_ijk"][b[0][differ]])
    step[:, 0] = np.minimum(step[:, 0], g["ncells"][0] - step[:, 0])  # periodic in x
    assert np.all(step <= 1)


@pytest.mark.parametrize("d", DIMS)
def test_track_locate_beyond_wall_and_far(d):
    """Points beyond a wall end next to it (LEFT_CELLS) as in walk_locate; a walk that runs
    out of steps fails the same way."""
    g = make_grid(GRIDS[d])
    rng = np.random.default_rng(22)
    n = 500
    x = rng.uniform(0, 1, (n, d)) * g["lengths"]
    x[: n // 2, 1] = g["lengths"][1] * (1.0 + rng.uniform(1e-6, 0.5, n // 2))
    x[n // 2 :, 1] = -g["lengths"][1] * rng.uniform(1e-6, 0.5, n - n // 2)
    start = rng.integers(0, len(g["cell_ijk"]), n).astype(np.int32)
    xi_old = rng.uniform(0, 1, (n, d))
    got, ref = track(g, start, xi_old, x), walk(g, start, x)
    assert np.all(ref[3] == LEFT_CELLS)
    assert np.array_equal(got[3], ref[3]) and np.array_equal(got[0], ref[0])
    np.testing.assert_allclose(got[2], ref[2], rtol=0, atol=1e-14)
    far = cell_at(g, np.array([[3, 5] + [0] * (d - 2)]))
    x0 = push_forward(g["vertex_coords"], g["cell_vertices"], [0], [[0.5] * d])
    assert track(g, far, [[0.5] * d], x0, max_steps=2)[3][0] == FAILED
