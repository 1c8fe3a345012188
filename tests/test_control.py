"""Particle-number control: grid contributions unchanged to round-off, positivity, untouched
cells, global totals. Rank-agnostic (serial and under mpirun)."""

import numpy as np
import pytest
from dolfinx import fem
from mpi4py import MPI

from flipfem.geometry import mesh, natural
from flipfem.particles import control, transfer
from flipfem.particles import store as particles

pytestmark = pytest.mark.mpi

RTOL = 1e-12


def distorted(cells, size, periodic, amp=0.08):
    """A graded box whose interior vertices are moved by a smooth sine distortion."""
    d = len(cells)
    X = mesh.box_vertices(cells, size, grading=("geometric",) + ("uniform",) * (d - 1),
                          ratio=(1.5,) + (1.0,) * (d - 1))
    L = np.asarray(size)
    s = np.prod(np.sin(2 * np.pi * X / L), axis=-1)
    for a in range(d):
        X[..., a] += amp * L[a] / cells[a] * 3 * s
    return mesh.build(X, periodic)


def random_store(lm, per_cell, seed=0, squeeze=None):
    """Quasi-random particles (a Halton set rotated by a random shift per cell), random positive
    masses, velocities, energies and magnetic moments. The random numbers of a cell depend on
    its logical index only, so serial and parallel runs see the same particles. With
    ``squeeze=(lo, size)`` every cell's particles are packed into the box lo + size * xi."""
    N, d = lm.num_cells_global, lm.dim
    cells, xi, _, vol = particles.place(lm, per_cell, "quasi_random", start=7)
    per = int(np.prod(per_cell))
    rng = np.random.default_rng(seed)
    shift, mass, vel, en, mom = (rng.random((N, d)), rng.random((N, per)),
                                 rng.standard_normal((N, per, d)), rng.random((N, per)),
                                 rng.standard_normal((N, per, 3)))
    g = lm.cell_logical[cells]                     # logical cell and slot of every particle
    k = np.arange(len(cells)) % per
    xi = (xi + shift[g]) % 1.0
    if squeeze is not None:
        xi = squeeze[0] + squeeze[1] * xi
    x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, cells, xi)
    return particles.ParticleStore(
        x=x, cell=cells, xi=xi, mass=vol * (0.5 + mass[g, k]), velocity=vel[g, k],
        energy=0.5 + en[g, k], extra={"moment": mom[g, k] * vol[:, None]})


def deposits(lm, st, cell_shape="quadratic_bspline"):
    """Vertex deposits (mass, momentum) and cell deposits (mass, energy, moment)."""
    d = lm.dim
    f = fem.Function(lm.vector_space("Q1", d + 1))
    transfer.p2g_vertex(lm, st, np.column_stack([st.mass, st.mass[:, None] * st.velocity]), f)
    q = np.column_stack([st.mass, st.mass * st.energy, st.extra["moment"]])
    return f.x.array.reshape(-1, d + 1).copy(), transfer.p2g_cell(lm, st, q, cell_shape)


def assert_same_field(a, b, comm, rtol=RTOL):
    """|a - b| <= rtol * max |a| per column, the maximum taken over all ranks."""
    scale, err = np.empty(a.shape[1]), np.empty(a.shape[1])
    comm.Allreduce(np.abs(a).max(axis=0, initial=0.0), scale, op=MPI.MAX)
    comm.Allreduce(np.abs(a - b).max(axis=0, initial=0.0), err, op=MPI.MAX)
    assert np.all(err <= rtol * scale), err / scale


def totals(lm, st):
    q = np.column_stack([st.mass, st.mass[:, None] * st.velocity, st.mass * st.energy,
                         st.extra["moment"]])
    return lm.comm.allreduce(q.sum(axis=0), op=MPI.SUM)


def counts(lm, st):
    return np.bincount(st.cell, minlength=lm.num_owned)


def check_store(lm, st):
    assert np.all(st.mass > 0) and np.all(st.energy > 0)
    assert np.all((st.xi >= 0) & (st.xi <= 1))
    x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, st.cell, st.xi)
    assert np.allclose(st.x, x, rtol=0, atol=1e-14)
    for k, v in st.arrays().items():
        assert len(v) == len(st), k
        assert np.all(np.isfinite(v)), k


def run_and_compare(lm, st, *args, **kw):
    v0, c0 = deposits(lm, st)
    t0 = totals(lm, st)
    n0 = lm.comm.allreduce(len(st), op=MPI.SUM)
    stats = control.control(lm, st, *args, **kw)
    v1, c1 = deposits(lm, st)
    assert_same_field(v0, v1, lm.comm)
    assert_same_field(c0, c1, lm.comm)
    assert np.allclose(totals(lm, st), t0, rtol=RTOL, atol=RTOL * np.abs(t0).max())
    assert stats["particles"] == lm.comm.allreduce(len(st), op=MPI.SUM)
    assert stats["particles"] == n0 + stats["created"] - stats["removed"]
    check_store(lm, st)
    return stats


# (d, cells, periodic, per_cell, (min, target, max)): merges 32 -> 9 in 2D (9 = 3^2 is the
# fewest points that can carry the 9 biquadratic moments) and 125 -> 64 in 3D (64 >= 2 * 27:
# a positive solution is guaranteed); splits 8 -> 32 in 2D and 16 -> 32 in 3D (a 3D cell of
# 8 = 2^3 particles only splits into near-coincident children: see the module notes).
CASES = {
    "merge-2d": (2, (7, 5), (True, False), (8, 4), (4, 9, 24)),
    "merge-3d": (3, (4, 3, 3), (False, True, False), (5, 5, 5), (8, 64, 100)),
    "split-2d": (2, (7, 5), (False, True), (2, 4), (12, 32, 40)),
    "split-3d": (3, (4, 3, 3), (True, False, True), (4, 2, 2), (20, 32, 40)),
}


@pytest.mark.parametrize("case", CASES)
def test_control_keeps_grid_contributions(case):
    d, cells, periodic, per, args = CASES[case]
    lm = distorted(cells, (2.0, 1.0, 1.5)[:d], periodic)
    st = random_store(lm, per, seed=len(case))
    stats = run_and_compare(lm, st, *args)
    ncell = int(np.prod(cells))
    kind = "cells_merged" if case.startswith("merge") else "cells_split"
    assert stats[kind] == ncell and stats["skipped"] == 0
    assert np.all(counts(lm, st) == args[1])


@pytest.mark.parametrize("case", ["merge-2d", "split-2d", "merge-3d"])
def test_control_with_heat_keeps_the_total_energy(case):
    """control(heat=True): every controlled cell's kinetic energy change goes into its new
    particles' internal energy, so sum m (|u|^2 / 2 + e) is kept to round-off where without
    it a merge loses the sub-cell velocity fluctuations' energy (these random velocities: 42 %
    of the total in 2D, 51 % in 3D); mass and momentum deposits are still exact, every
    energy stays positive, and a cell's internal energy deposit changes by its heat."""
    d, cells, periodic, per, args = CASES[case]
    lm = distorted(cells, (2.0, 1.0, 1.5)[:d], periodic)

    def energies(st):
        q = np.array([0.5 * np.sum(st.mass * np.sum(st.velocity**2, axis=1)),
                      np.sum(st.mass * st.energy)])
        return lm.comm.allreduce(q, op=MPI.SUM)

    changes = {}
    for heat in (False, True):
        st = random_store(lm, per, seed=len(case))
        (v0, c0), e0 = deposits(lm, st), energies(st)
        control.control(lm, st, *args, heat=heat)
        (v1, c1), e1 = deposits(lm, st), energies(st)
        assert_same_field(v0, v1, lm.comm)
        assert_same_field(c0[:, [0, 2, 3, 4]], c1[:, [0, 2, 3, 4]], lm.comm)
        check_store(lm, st)
        changes[heat] = (e1.sum() - e0.sum()) / e0.sum()
        if heat:
            heat_in = lm.comm.allreduce(float(np.sum(c1[:, 1] - c0[:, 1])), op=MPI.SUM)
            assert heat_in == pytest.approx(e0[0] - e1[0], rel=1e-9)
    print(case, changes)
    assert abs(changes[True]) < 1e-12        # measured 4.6e-15, 1.2e-14, 7.0e-15
    if case.startswith("merge"):
        assert changes[False] < -0.1         # measured -0.42 (2D), -0.51 (3D)


def test_merge_to_3d_minimum_target():
    """64 -> 27 in 3D: cells the lattice or a 27-subset cannot serve keep 54 = 2 * 27 particles
    (a subset matching mass and energy moments at once), still exact and positive."""
    lm = distorted((3, 3, 2), (1.0, 1.0, 1.0), (False, False, True))
    st = random_store(lm, (4, 4, 4), seed=3)
    stats = run_and_compare(lm, st, 8, 27, 40)
    assert stats["cells_merged"] == 18 and stats["skipped"] == 0
    assert set(np.unique(counts(lm, st))) <= {27, 54}


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("kind", ["merge", "split"])
def test_positivity_for_concentrated_particles(d, kind):
    """All old particles of every cell packed into one corner (a tenth of the cell)."""
    cells = (6, 5) if d == 2 else (3, 3, 2)
    per = {("merge", 2): (8, 4), ("merge", 3): (4, 4, 4), ("split", 2): (2, 4),
           ("split", 3): (4, 2, 2)}[kind, d]
    args = {"merge": (4, 3**d, 24 if d == 2 else 40), "split": (20, 32, 40)}[kind]
    lm = distorted(cells, (1.0, 2.0, 1.0)[:d], (True,) + (False,) * (d - 1))
    st = random_store(lm, per, seed=5, squeeze=(0.88, 0.1))
    stats = run_and_compare(lm, st, *args)
    assert stats["cells_merged"] + stats["cells_split"] == np.prod(cells)
    # the new particles stay inside the old particles' corner
    assert np.all(st.xi >= 0.88 - 0.05) and np.all(st.xi <= 0.98 + 0.05)


def test_cells_within_bounds_are_untouched():
    """Cells with min <= n <= max (including n = min and n = max) keep their particles
    bitwise and in order; the others end with the target count."""
    lm = distorted((8, 6), (1.0, 1.0), (True, True))
    st = random_store(lm, (4, 4), seed=11)
    g = lm.cell_logical[st.cell]
    keep_n = np.choose(g % 5, [5, 8, 16, 16, 16])         # thin to 5 (split) or 8 (= min)
    st.keep(np.arange(len(st)) % 16 < keep_n)
    more = random_store(lm, (4, 4), seed=12)              # +16: 32 (= max), +48: 64 (merge)
    more2 = random_store(lm, (8, 6), seed=13)
    more.keep(lm.cell_logical[more.cell] % 5 == 2)
    more2.keep(lm.cell_logical[more2.cell] % 5 == 3)
    st.append(more.arrays())
    st.append(more2.arrays())
    st.keep(np.arange(len(st))[::-1])                      # cells not contiguous in the store
    n = counts(lm, st)
    assert set(np.unique(n)) <= {5, 8, 16, 32, 64}
    inside = (n >= 8) & (n <= 32)
    before = {k: v[inside[st.cell]].copy() for k, v in st.arrays().items()}
    stats = run_and_compare(lm, st, 8, 16, 32)
    after = {k: v[inside[st.cell]] for k, v in st.arrays().items()}
    for k in before:
        assert np.array_equal(before[k], after[k]), k      # bitwise, same order
    assert stats["skipped"] == 0
    assert stats["cells_split"] == lm.comm.allreduce(int(np.sum(n < 8)), op=MPI.SUM)
    assert stats["cells_merged"] == lm.comm.allreduce(int(np.sum(n > 32)), op=MPI.SUM)
    assert np.all(counts(lm, st)[~inside] == 16)
    assert np.array_equal(counts(lm, st)[inside], n[inside])


@pytest.mark.parametrize("d", [2, 3])
def test_positivity_for_bimodal_cells(d):
    """Two clusters in opposite corners of every cell, masses and energies spread over two
    decades: the plain minimum-norm lattice solution has negative masses in most cells;
    control still gives positive masses and energies (or keeps a cell's particles)."""
    cells = (6, 5) if d == 2 else (3, 3, 2)
    lm = distorted(cells, (1.0, 1.0, 1.0)[:d], (False,) * d)
    per = (8, 8) if d == 2 else (4, 4, 4)
    st = random_store(lm, per, seed=21)
    rng = np.random.default_rng(22)
    corner = np.arange(len(st)) % 2 == 0
    st.xi = np.where(corner[:, None], 0.02 + 0.12 * st.xi, 0.86 + 0.12 * st.xi)
    st.x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, st.cell, st.xi)
    st.mass *= 10.0 ** rng.uniform(-1, 1, len(st))
    st.energy = 10.0 ** rng.uniform(-1, 1, len(st))
    # the plain minimum-norm masses on a 3^d lattice of the cell
    lat = particles.lattice((3,) * d)
    A = control._bernstein(lat, 2).T
    phi = control._bernstein(st.xi, 2) * st.mass[:, None]
    b = np.stack([phi[st.cell == c].sum(axis=0) for c in range(lm.num_owned)])
    naive = b @ np.linalg.pinv(A).T
    assert np.mean(naive.min(axis=1) <= 0) > 0.5
    stats = run_and_compare(lm, st, 4, 3**d, 32)
    assert stats["cells_merged"] + stats["skipped"] == np.prod(cells)
    assert stats["cells_merged"] >= 0.5 * np.prod(cells)


def test_one_particle_cells_and_empty_cells_are_reported():
    lm = distorted((5, 4), (1.0, 1.0), (False, False))
    st = random_store(lm, (2, 2), seed=2)
    slot = np.arange(len(st)) % 4
    g = lm.cell_logical[st.cell]
    st.keep(((g % 2 == 0) | (slot == 0)) & (g % 7 != 3))
    n = counts(lm, st)
    stats = control.control(lm, st, 3, 9, 20)
    assert stats["skipped"] == lm.comm.allreduce(int(np.sum(n == 1)), op=MPI.SUM)
    assert stats["empty"] == lm.comm.allreduce(int(np.sum(n == 0)), op=MPI.SUM)


def test_ngp_cell_shape():
    """With NGP cell sums only the bilinear moments matter: 4 particles per cell suffice."""
    lm = distorted((6, 5), (1.0, 1.0), (True, False))
    st = random_store(lm, (4, 4), seed=4)
    v0, c0 = deposits(lm, st, "ngp")
    stats = control.control(lm, st, 1, 4, 8, cell_shape="ngp")
    v1, c1 = deposits(lm, st, "ngp")
    assert stats["cells_merged"] == 30 and np.all(counts(lm, st) == 4)
    assert_same_field(v0, v1, lm.comm)
    assert_same_field(c0, c1, lm.comm)
    check_store(lm, st)


def test_invalid_targets():
    lm = distorted((3, 3), (1.0, 1.0), (False, False))
    st = random_store(lm, (2, 2))
    with pytest.raises(ValueError, match="fewer new particles than moments"):
        control.control(lm, st, 4, 8, 16)
    with pytest.raises(ValueError, match="min_per_cell <= target"):
        control.control(lm, st, 12, 9, 16)
    with pytest.raises(ValueError, match="cell shape"):
        control.control(lm, st, 4, 9, 16, cell_shape="cubic")
    assert control.lattice_shape(32, 2) == (4, 8)
    assert control.lattice_shape((3, 4), 2) == (3, 4)
    assert control.lattice_shape(36, 3) == (3, 3, 4)
    with pytest.raises(ValueError, match="nearby feasible"):
        control.lattice_shape(32, 3)
