"""Particles: seeding, relocation (walls, periodic wrap, open faces), MPI migration, and the
time-reversal convergence test of the particle push. Rank-agnostic."""

from pathlib import Path

import numpy as np
import pytest
from dolfinx import fem
from mpi4py import MPI

from flipfem.geometry import mesh, natural
from flipfem.particles import store as particles
from flipfem.particles import transfer

pytestmark = pytest.mark.mpi


def distorted(cells, size, periodic, amp=0.2):
    X = mesh.box_vertices(cells, size, grading=("geometric",) + ("uniform",) * (len(cells) - 1),
                          ratio=(2.0,) + (1.0,) * (len(cells) - 1))
    L = np.asarray(size)
    s = np.prod(np.sin(2 * np.pi * X / L), axis=-1)
    X[..., -1] += amp * L[-1] / cells[-1] * s
    return mesh.build(X, periodic)


def fresh(lm, per, seeding="regular"):
    cells, xi, x, vol = particles.place(lm, per, seeding)
    rng = np.random.default_rng(lm.comm.rank)
    return particles.ParticleStore(x=x, cell=cells, xi=xi, mass=vol,
                                   velocity=rng.standard_normal(x.shape),
                                   energy=np.ones(len(vol)))


def global_sum(comm, a):
    return comm.allreduce(np.asarray(a).sum(axis=0), op=MPI.SUM)


def check_located(lm, st):
    x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, st.cell, st.xi)
    assert np.allclose(x, st.x, rtol=0, atol=1e-12)
    assert np.all((st.xi >= 0) & (st.xi <= 1))
    assert np.all((st.cell >= 0) & (st.cell < lm.num_owned))


@pytest.mark.parametrize("d", [2, 3])
def test_seeding_masses_reproduce_density(d):
    cells = (6, 4) if d == 2 else (3, 3, 2)
    lm = distorted(cells, (2.0, 1.0, 1.0)[:d], (False,) * d)
    st = fresh(lm, (2,) * d)
    assert global_sum(lm.comm, st.mass) == pytest.approx(np.prod((2.0, 1.0, 1.0)[:d]), rel=1e-12)
    assert global_sum(lm.comm, len(st)) == np.prod(cells) * 2**d
    check_located(lm, st)


@pytest.mark.parametrize("d", [2, 3])
def test_relocate_random_jumps_periodic(d):
    """Jumps of up to ~3 cells in every direction across a distorted periodic mesh: every
    particle is found, wrapped into the domain; count and totals are unchanged."""
    cells = (8, 6) if d == 2 else (4, 4, 3)
    size = (2.0, 1.0, 1.0)[:d]
    lm = distorted(cells, size, (True,) * d)
    st = fresh(lm, (2,) * d)
    n0 = global_sum(lm.comm, len(st))
    m0 = global_sum(lm.comm, st.mass)
    p0 = global_sum(lm.comm, st.mass[:, None] * st.velocity)
    rng = np.random.default_rng(10 + lm.comm.rank)
    h = np.asarray(size) / np.asarray(cells)
    stats = particles.relocate(lm, st, st.x + rng.uniform(-3, 3, st.x.shape) * h)
    check_located(lm, st)
    assert global_sum(lm.comm, len(st)) == n0
    assert global_sum(lm.comm, st.mass) == pytest.approx(m0, rel=1e-14)
    assert np.allclose(global_sum(lm.comm, st.mass[:, None] * st.velocity), p0, rtol=1e-13)
    assert stats["left"] == 0 and stats["reflected"] == 0
    if lm.comm.size > 1:
        assert stats["migrated"] > 0


def test_walls_reflect_position_and_velocity():
    lm = mesh.build(mesh.box_vertices((5, 4), (1.0, 1.0)), (False, False))
    st = fresh(lm, (2, 2))
    x = st.x.copy()
    v = st.velocity.copy()
    shift = np.array([0.3, -0.45])
    n0 = global_sum(lm.comm, len(st))
    particles.relocate(lm, st, st.x + shift)
    check_located(lm, st)
    assert global_sum(lm.comm, len(st)) == n0
    # exact mirror images: reflected coordinates of all particles, compared as sorted sets
    want = x + shift
    want = np.where(want > 1.0, 2.0 - want, np.where(want < 0.0, -want, want))
    got = np.concatenate(lm.comm.allgather(st.x))
    want = np.concatenate(lm.comm.allgather(want))
    assert np.allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-12)
    # speeds are unchanged by reflections; normal components flipped
    sp = np.sort(np.concatenate(lm.comm.allgather(np.abs(st.velocity))), axis=0)
    assert np.allclose(sp, np.sort(np.concatenate(lm.comm.allgather(np.abs(v))), axis=0))


def test_open_faces_remove_and_count():
    lm = mesh.build(mesh.box_vertices((6, 3), (3.0, 1.0)), (False, True))
    st = fresh(lm, (2, 2))
    n0 = global_sum(lm.comm, len(st))
    stats = particles.relocate(lm, st, st.x + np.array([0.75, 0.1]), open_dirs=(True, False))
    # x + 0.75 > 3 for the particles seeded at x > 2.25: 1.5 of 6 columns x 2 per column
    expect_left = n0 * 0.75 / 3.0
    assert stats["left"] == expect_left
    assert global_sum(lm.comm, len(st)) == n0 - expect_left
    check_located(lm, st)


def test_particles_exactly_on_faces_and_vertices():
    lm = mesh.build(mesh.box_vertices((4, 4), (1.0, 1.0)), (True, True))
    g = np.linspace(0, 1, 9)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    n_here = len(pts) if lm.comm.rank == 0 else 0
    pts = pts[:n_here]
    st = particles.ParticleStore(x=pts.copy(), cell=np.zeros(n_here, np.int32),
                                 xi=np.zeros_like(pts), mass=np.ones(n_here),
                                 velocity=np.zeros_like(pts), energy=np.ones(n_here))
    if lm.num_owned == 0:
        pytest.skip("rank owns no cell")
    particles.relocate(lm, st, pts)
    assert global_sum(lm.comm, len(st)) == 81
    check_located(lm, st)


def swirl(x, L):
    """A divergence-free periodic velocity field on the box [0, L]."""
    k = 2 * np.pi / L
    u = np.sin(k[0] * x[:, 0]) * np.cos(k[1] * x[:, 1]) / k[0]
    v = -np.cos(k[0] * x[:, 0]) * np.sin(k[1] * x[:, 1]) / k[1]
    return np.column_stack([u, v])


def reversal_error(lm, dt, t_half, size):
    """Advect with the midpoint rule through the grid-interpolated swirl (G2P of a Q1 field),
    reverse the flow at t_half, and return the max distance from the start."""
    V = lm.vector_space("Q1")
    u = fem.Function(V)
    xdof = lm.vertex_coords[lm.dof_logical]
    u.x.array[:] = swirl(xdof, np.asarray(size)).ravel()
    st = fresh(lm, (2, 2))
    tag = np.arange(len(st), dtype=np.float64) + 1e6 * lm.comm.rank
    st.extra["tag"] = tag
    st.extra["x0"] = st.x.copy()
    nsteps = round(t_half / dt)
    for sign in (1.0, -1.0):
        for _ in range(nsteps):
            x0 = st.x.copy()
            st.extra["x_start"] = x0
            vel = transfer.g2p_vertex(lm, st, u)
            particles.relocate(lm, st, st.x + 0.5 * sign * dt * vel)
            vel = transfer.g2p_vertex(lm, st, u)
            particles.relocate(lm, st, st.extra.pop("x_start") + sign * dt * vel)
    err = np.linalg.norm(st.x - st.extra["x0"], axis=1).max() if len(st) else 0.0
    return lm.comm.allreduce(err, op=MPI.MAX)


def test_time_reversal_converges_at_second_order():
    """Midpoint push: the return error must fall as dt^2 (rate > order - 0.1). Walls are
    avoided (the field is tangential there); the domain is periodic in x."""
    size = (2.0, 1.0)
    lm = distorted((16, 8), size, (True, False), amp=0.1)
    dts = [0.2, 0.1, 0.05]
    errs = [reversal_error(lm, dt, 0.8, size) for dt in dts]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 1.9), (errs, rates)


# -- fast locate paths against the reference Newton walk ------------------------------------
MESHES = Path(__file__).resolve().parents[1] / "meshes"


def locate_case(kind, d):
    """(lm, is_box) for the meshes of the fast-path tests: box lattices (uniform, geometric,
    cluster), a smoothly distorted mesh, gmsh meshes."""
    cells = (9, 7) if d == 2 else (5, 4, 6)
    size = (2.0, 1.0, 1.5)[:d]
    if kind == "uniform":
        return mesh.build(mesh.box_vertices(cells, size), (True,) * d), True
    if kind == "geometric":  # walls in y: reflections
        X = mesh.box_vertices(cells, size, grading=("geometric",) * d, ratio=(3.0, 0.5, 2.0)[:d])
        return mesh.build(X, (True, False, True)[:d]), True
    if kind == "cluster":
        X = mesh.box_vertices(cells, size, grading=("cluster", "uniform", "cluster")[:d],
                              ratio=(3.0, 1.0, 2.0)[:d], centre=(0.7, 0.0, 0.5)[:d])
        return mesh.build(X, (True,) * d), True
    if kind == "sine":
        return distorted(cells, size, (True,) * d), False
    if kind == "gmsh":
        from flipfem.geometry import gmshmesh

        name = "curved_channel_16x8.msh" if d == 2 else "graded_box_8x4x4.msh"
        X = gmshmesh.read_structured(MESHES / name, d)
        return mesh.build(X, (True, False) if d == 2 else (False,) * 3), None
    raise ValueError(kind)


def targets(lm, st, rng):
    """New positions: jumps of up to 1.5 cells (natural units) for a third; vertices of the
    3^d neighbours of the particle's cell for a third; the same with one coordinate off the
    vertex (on a box mesh: points exactly on a face) for the last third."""
    n, d = st.x.shape
    x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, st.cell,
                             st.xi + rng.uniform(-1.5, 1.5, st.xi.shape))
    nb = lm.global_neighbours[lm.cell_logical[st.cell], rng.integers(0, 3**d, n)]
    nb = np.where(nb >= 0, nb, lm.cell_logical[st.cell])
    vert = lm.vertex_coords[lm.global_cell_vertices[nb, rng.integers(0, 2**d, n)]]
    face = vert.copy()
    a = rng.integers(0, d, n)
    face[np.arange(n), a] = x[np.arange(n), a]
    k = rng.integers(0, 3, n)
    return np.where((k == 0)[:, None], x, np.where((k == 1)[:, None], vert, face))


def gathered(lm, st):
    """Every rank's (tag, logical cell, xi, x, velocity), sorted by tag."""
    parts = lm.comm.allgather((st.extra["tag"], lm.cell_logical[st.cell], st.xi, st.x,
                               st.velocity))
    tag, cell, xi, x, v = (np.concatenate(p) for p in zip(*parts, strict=True))
    o = np.argsort(tag)
    return tag[o], cell[o], xi[o], x[o], v[o]


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("kind", ["uniform", "geometric", "cluster", "sine", "gmsh"])
def test_fast_locate_matches_newton_walk(kind, d):
    """The default locate (box kernel on box lattices, else the tracking walk) and, on boxes,
    the tracking walk give the reference walk's cells (box: exactly, faces and corners
    included; tracking: up to ties on a shared face), natural coordinates to 1e-12, the same
    wrapped / reflected positions and velocities, and the same migration."""
    lm, is_box = locate_case(kind, d)
    if is_box is not None:
        assert (lm.box_axes is not None) == is_box
    st0 = fresh(lm, (2,) * d, "quasi_random")
    st0.extra["tag"] = np.arange(len(st0), dtype=np.float64) + 1e6 * lm.comm.rank
    x_new = targets(lm, st0, np.random.default_rng(30 + lm.comm.rank))
    runs = {}
    for method in ("walk", "auto", "track"):
        st = particles.ParticleStore(**{k: v.copy() for k, v in st0.arrays().items()
                                        if k != "tag"}, extra={"tag": st0.extra["tag"].copy()})
        stats = particles.relocate(lm, st, x_new.copy(), method=method)
        check_located(lm, st)
        runs[method] = (gathered(lm, st), stats)
    (tag, cell, xi, x, v), stats = runs["walk"]
    assert len(tag) == lm.comm.allreduce(len(st0), op=MPI.SUM)
    assert stats["searched"] == 0
    for method in ("auto", "track"):
        (tag2, cell2, xi2, x2, v2), stats2 = runs[method]
        assert np.array_equal(tag2, tag)
        np.testing.assert_allclose(v2, v, rtol=0, atol=1e-12)
        assert stats2["reflected"] == stats["reflected"]
        same = cell2 == cell
        if method == "auto" and lm.box_axes is not None:
            assert np.all(same)
            assert stats2 == stats
        assert np.mean(same) > 0.95
        np.testing.assert_allclose(xi2[same], xi[same], rtol=0, atol=1e-12)
        np.testing.assert_allclose(x2[same], x[same], rtol=0, atol=1e-12)
        # ties: the point on the shared boundary of both cells, at the same place
        for e in (xi2, xi):
            on_face = np.any((e[~same] < 1e-12) | (e[~same] > 1 - 1e-12), axis=1)
            assert np.all(on_face)
        back = [natural.push_forward(lm.vertex_coords, lm.global_cell_vertices, c[~same],
                                     e[~same]) for c, e in ((cell2, xi2), (cell, xi))]
        np.testing.assert_allclose(back[0], x2[~same], rtol=0, atol=1e-12)
        np.testing.assert_allclose(back[1], x[~same], rtol=0, atol=1e-12)
    if kind == "geometric":
        assert stats["reflected"] > 0


@pytest.mark.parametrize("d", [2, 3])
def test_box_locate_long_jumps(d):
    """Jumps of up to 20 cells (the box kernel's binary search), onto vertices and faces too,
    across the periodic faces and beyond the walls: the reference walk's statuses, cells and
    shifts, natural coordinates to 1e-12, except that a point on a face shared by two cells
    may land in either (far from its cell the walk steps by exact face planes, not by the eps
    window, so its choice on a face depends on the path)."""
    from flipfem.geometry import locate

    cells = (24, 20, 22)[:d]
    X = mesh.box_vertices(cells, (2.0, 1.0, 1.5)[:d], grading=("geometric", "cluster",
                                                                "uniform")[:d],
                          ratio=(3.0, 2.0, 1.0)[:d], centre=(0.0, 0.4, 0.0)[:d])
    periodic = (True, False, True)[:d]
    lm = mesh.build(X, periodic, MPI.COMM_SELF)
    rng = np.random.default_rng(40)
    n = 3000
    start = rng.integers(0, lm.num_cells_global, n).astype(np.int32)
    ijk = lm.global_cell_ijk[start] + rng.integers(-20, 21, (n, d))
    xi = rng.uniform(0, 1, (n, d))
    xi[: n // 3] = rng.integers(0, 2, (n // 3, d))                        # vertices
    xi[n // 3: 2 * n // 3, 0] = rng.integers(0, 2, n - n // 3 - n // 3)  # faces
    x = np.empty((n, d))
    for a in range(d):  # exact lattice coordinates (periodic images beyond the box)
        ax, na = lm.box_axes[a], cells[a]
        wraps, i = np.divmod(ijk[:, a], na)
        L = ax[-1] - ax[0] if periodic[a] else 0.0
        i = i if periodic[a] else np.clip(ijk[:, a], -3, na + 2) % na
        x[:, a] = ax[i] + xi[:, a] * (ax[i + 1] - ax[i]) + (wraps * L if periodic[a] else 0)
        if not periodic[a]:  # some beyond the walls
            out = rng.random(n) < 0.1
            x[out, a] = np.where(rng.random(out.sum()) < 0.5, ax[0] - 0.3, ax[-1] + 0.2)
    args = (lm.vertex_coords, lm.global_cell_vertices, lm.global_neighbours,
            lm.global_cell_ijk, np.asarray(lm.ncells), lm.period)
    ref = natural.walk_locate(*args, start, x)
    got = locate.box_locate(lm.box_axes, periodic, lm.period, start, x)
    assert np.mean(ref[3] == natural.FOUND) > 0.7 and np.any(ref[3] == natural.LEFT_CELLS)
    assert np.array_equal(got[3], ref[3])
    same = got[0] == ref[0]
    assert np.mean(same) > 0.95
    found = ref[3] == natural.FOUND
    np.testing.assert_allclose(got[1][found & same], ref[1][found & same], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[2][same], ref[2][same], rtol=0, atol=1e-12)
    # ties: in each direction where the cells differ, the point is on the face between them
    gi, ri = lm.global_cell_ijk[got[0][~same]], lm.global_cell_ijk[ref[0][~same]]
    for a in range(d):
        diff = gi[:, a] != ri[:, a]
        step = np.abs(gi[diff, a] - ri[diff, a])
        assert np.all((step == 1) | (periodic[a] & (step == cells[a] - 1)))
        for res in (got, ref):
            t = res[1][~same][diff, a]
            assert np.all((np.abs(t) < 1e-12) | (np.abs(t - 1) < 1e-12))


@pytest.mark.parametrize("n_in", [0, 5, 40, 120])
def test_exchange_in_place_is_keep_then_append(n_in):
    """The migration's in-place exchange leaves the same particles as keep + append (as a
    set: the order of a few changes), whether fewer, as many or more arrive than leave, and
    a second exchange after a growth reuses the spare rows."""
    rng = np.random.default_rng(3)

    def store(n, start):
        r = np.random.default_rng(start)
        ids = np.arange(start, start + n, dtype=np.float64)
        return particles.ParticleStore(
            x=np.stack([ids, -ids], axis=1), cell=(ids % 97).astype(np.int32),
            xi=r.random((n, 2)), mass=ids.copy(), velocity=r.random((n, 2)),
            energy=r.random(n), extra={"moment": r.random((n, 3))})

    def rows(st):
        a = st.arrays()
        key = np.argsort(st.mass)
        return {k: v[key] for k, v in a.items()}

    for _ in range(2):  # twice: the second time into the spare rows of the first
        a = store(500, 0)
        ref = store(500, 0)
        holes = np.sort(rng.choice(len(a), 60, replace=False))
        incoming = store(n_in, 10_000).arrays()
        mask = np.ones(len(ref), bool)
        mask[holes] = False
        ref.keep(mask)
        ref.append({k: v.copy() for k, v in incoming.items()})
        a.exchange(holes, incoming)
        assert len(a) == len(ref) == 500 - 60 + n_in
        got, want = rows(a), rows(ref)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        assert np.all(a.x[:, 0] == a.mass)  # rows stay whole across fields
    grown = store(100, 0)
    grown.exchange(np.array([0]), store(3, 500).arrays())
    base = grown.x.base
    grown.exchange(np.array([1]), store(3, 600).arrays())
    assert grown.x.base is base and len(grown) == 104
