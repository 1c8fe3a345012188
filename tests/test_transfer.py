"""Particle-grid transfer: conservation of deposited totals, exactness, the mass matrix.

Rank-agnostic; serial and parallel deposits are compared through logical vertex/cell ids.
"""

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from flipfem.geometry import mesh
from flipfem.particles import store as particles
from flipfem.particles import transfer

pytestmark = pytest.mark.mpi


def distorted(cells, size, amp=0.08, comm=MPI.COMM_WORLD, periodic=None):
    """A graded box whose interior vertices are moved by a smooth, periodic distortion."""
    X = mesh.box_vertices(cells, size, grading=("geometric",) + ("uniform",) * (len(cells) - 1),
                          ratio=(1.5,) + (1.0,) * (len(cells) - 1))
    d = len(cells)
    L = np.asarray(size)
    s = np.prod(np.sin(2 * np.pi * X / L), axis=-1)
    for a in range(d):
        X[..., a] += amp * L[a] / cells[a] * 3 * s
    return mesh.build(X, periodic, comm)


def store_for(lm, per_cell, seeding="quasi_random", rng_seed=0, ncomp=None):
    cells, xi, x, vol = particles.place(lm, per_cell, seeding, start=7)
    rng = np.random.default_rng(rng_seed + lm.comm.rank)
    n, d = x.shape
    return particles.ParticleStore(x=x, cell=cells, xi=xi, mass=vol * (1 + rng.random(n)),
                                   velocity=rng.standard_normal((n, ncomp or d)),
                                   energy=rng.random(n))


def owned_total(lm, f, bs):
    """Sum of a Q1 function over owned, non-slave dofs (each periodic vertex once)."""
    pf = lm.periodic_fold
    v = f.x.array[: pf.n_owned * bs].reshape(-1, bs).copy()
    v[pf.slaves] = 0.0
    return lm.comm.allreduce(v.sum(axis=0), op=MPI.SUM)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
def test_deposited_totals_equal_particle_totals(d, periodic):
    cells = (6, 5) if d == 2 else (4, 3, 3)
    lm = distorted(cells, (2.0, 1.0, 1.5)[:d], periodic=(periodic,) * d)
    st = store_for(lm, (3,) * d)
    mom = st.mass[:, None] * st.velocity
    f = fem.Function(lm.vector_space("Q1"))
    transfer.p2g_vertex(lm, st, mom, f)
    want = lm.comm.allreduce(mom.sum(axis=0), op=MPI.SUM)
    assert np.allclose(owned_total(lm, f, d), want, rtol=1e-13, atol=1e-13)
    m = fem.Function(lm.Q1)
    transfer.lumped_mass(lm, st, m)
    total_mass = lm.comm.allreduce(st.mass.sum(), op=MPI.SUM)
    assert owned_total(lm, m, 1)[0] == pytest.approx(total_mass, rel=1e-13)
    for shape in ("quadratic_bspline", "ngp"):
        q = np.column_stack([st.mass, st.mass * st.energy])
        cell = transfer.p2g_cell(lm, st, q, shape)
        got = lm.comm.allreduce(cell.sum(axis=0), op=MPI.SUM)
        assert np.allclose(got, lm.comm.allreduce(q.sum(axis=0), op=MPI.SUM), rtol=1e-13)


@pytest.mark.parametrize("d", [2, 3])
def test_linear_velocity_round_trip_is_exact(d):
    """Consistent-mass P2G of a linear field followed by G2P returns it exactly (distorted
    cells: the isoparametric Q1 space contains linear functions)."""
    cells = (5, 4) if d == 2 else (3, 3, 2)
    lm = distorted(cells, (1.0, 1.0, 1.0)[:d])
    st = store_for(lm, (3,) * d)
    A = np.arange(1, d * d + 1).reshape(d, d) / 7.0
    st.velocity = st.x @ A.T + 0.3
    V = lm.vector_space("Q1")
    rhs = fem.Function(V)
    transfer.p2g_vertex(lm, st, st.mass[:, None] * st.velocity, rhs)
    M = transfer.mass_matrix(lm, st, bs=d)
    u = fem.Function(V)
    ksp = PETSc.KSP().create(lm.comm)
    ksp.setOperators(M)
    ksp.setType("cg")
    ksp.getPC().setType("jacobi")
    ksp.setTolerances(rtol=1e-14, atol=1e-15, max_it=2000)
    ksp.solve(rhs.vector, u.vector)
    assert ksp.getConvergedReason() > 0
    u.x.scatter_forward()
    back = transfer.g2p_vertex(lm, st, u)
    assert np.allclose(back, st.velocity, rtol=0, atol=1e-11)
    ksp.destroy()


@pytest.mark.parametrize("d", [2, 3])
def test_constant_cell_field_and_uniform_density(d):
    cells = (6, 4) if d == 2 else (4, 3, 3)
    size = (2.0, 1.0, 0.5)[:d]
    lm = mesh.build(mesh.box_vertices(cells, size), (True,) + (False,) * (d - 1))
    cells_, xi, x, vol = particles.place(lm, (2,) * d, "regular")
    st = particles.ParticleStore(x=x, cell=cells_, xi=xi, mass=3.0 * vol,
                                 velocity=np.zeros_like(x), energy=np.ones(len(x)))
    rho = transfer.p2g_cell(lm, st, st.mass)[:, 0] / lm.cell_volumes[: lm.num_owned]
    assert np.allclose(rho, 3.0, rtol=1e-13)             # walls folded, periodic wrapped
    for shape in ("quadratic_bspline", "ngp"):
        back = transfer.g2p_cell(lm, st, np.full(lm.num_owned, 2.5), shape)
        assert np.allclose(back, 2.5, rtol=1e-14)


@pytest.mark.parametrize("d", [2, 3])
def test_symmetric_mass_matrix_is_the_full_one_in_half_the_entries(d):
    """The SBAIJ mass matrix (the upper triangle, as the step holds it) gives the AIJ one's
    product to round-off, on a periodic distorted mesh (folded slave rows), and stores
    (nnz + n) / 2 of its entries: 14 of 27 per 3D row."""
    cells = (5, 4) if d == 2 else (4, 3, 3)
    lm = distorted(cells, (1.0, 2.0, 1.0)[:d], periodic=(True,) + (False,) * (d - 1))
    st = store_for(lm, (2,) * d)
    full = transfer.mass_matrix(lm, st, bs=d)
    sym = transfer.mass_matrix(lm, st, bs=d, symmetric=True)
    assert sym.getType() in ("seqsbaij", "mpisbaij")
    x, y = full.createVecs()
    z = y.duplicate()
    x.setArray(np.random.default_rng(lm.comm.rank).standard_normal(x.getLocalSize()))
    full.mult(x, y)
    sym.mult(x, z)
    assert np.allclose(z.getArray(), y.getArray(), rtol=0, atol=1e-14 * y.norm(3))
    assert z.getArray().std() > 0
    info_full, info_sym = full.getInfo(), sym.getInfo()
    n = full.getSize()[0]
    if lm.comm.size == 1:
        assert info_sym["nz_used"] == (info_full["nz_used"] + n) // 2
        for info in (info_sym, info_full):      # serial: the count is exact
            assert info["nz_allocated"] == info["nz_used"]
    sym2 = transfer.mass_matrix(lm, st, bs=d, mat=sym, symmetric=True)   # a refill
    sym2.mult(x, z)
    assert np.allclose(z.getArray(), y.getArray(), rtol=0, atol=1e-14 * y.norm(3))
    for obj in (x, y, z, full, sym):
        obj.destroy()


@pytest.mark.parametrize("d", [2, 3])
def test_mass_matrix_from_gauss_points_is_the_fe_mass_matrix(d):
    """With 2^d Gauss points per cell as particles, m_p = w_q |J|, the particle-weighted
    matrix equals the exactly integrated Q1 mass matrix."""
    cells = (5, 4) if d == 2 else (3, 3, 2)
    lm = distorted(cells, (1.0, 2.0, 1.0)[:d])
    g = 0.5 + np.array([-1, 1]) / (2 * np.sqrt(3))
    xi_cell = np.stack(np.meshgrid(*[g] * d, indexing="ij"), -1).reshape(-1, d)
    from flipfem.geometry import natural

    n = lm.num_owned
    cells_ = np.repeat(np.arange(n, dtype=np.int32), len(xi_cell))
    xi = np.tile(xi_cell, (n, 1))
    detj = np.linalg.det(natural.jacobian(lm.vertex_coords, lm.cell_vertices, cells_, xi))
    st = particles.ParticleStore(x=np.zeros_like(xi), cell=cells_, xi=xi,
                                 mass=detj / len(xi_cell), velocity=np.zeros_like(xi),
                                 energy=np.zeros(len(xi)))
    P = transfer.mass_matrix(lm, st)
    u, v = ufl.TrialFunction(lm.Q1), ufl.TestFunction(lm.Q1)
    import dolfinx.fem.petsc as fpetsc

    M = fpetsc.assemble_matrix(fem.form(u * v * ufl.dx))
    M.assemble()
    M.axpy(-1.0, P)
    assert M.norm() < 1e-14 * P.norm()


def test_serial_and_parallel_deposits_agree():
    """The same particles deposited on COMM_WORLD and on one rank give the same vertex and
    cell sums (compared by logical id)."""
    comm = MPI.COMM_WORLD
    cells, size, per = (7, 5), (1.0, 1.0), (2, 2)
    lm = distorted(cells, size, periodic=(True, False))
    st = store_for(lm, per)
    f = fem.Function(lm.Q1)
    transfer.p2g_vertex(lm, st, st.mass * st.energy, f)
    cq = transfer.p2g_cell(lm, st, st.mass)[:, 0]

    ls = distorted(cells, size, comm=MPI.COMM_SELF, periodic=(True, False))
    # gather all particles on every rank, expressed by logical cell
    logical = comm.allgather(lm.cell_logical[st.cell])
    xis = comm.allgather(st.xi)
    q = comm.allgather(st.mass * st.energy)
    ms = comm.allgather(st.mass)
    logical, xis, q, ms = (np.concatenate(a) for a in (logical, xis, q, ms))
    local = ls.local_of_logical[logical]
    ss = particles.ParticleStore(x=np.zeros_like(xis), cell=local.astype(np.int32), xi=xis,
                                 mass=ms, velocity=np.zeros_like(xis), energy=np.zeros(len(ms)))
    fs = fem.Function(ls.Q1)
    transfer.p2g_vertex(ls, ss, q, fs)
    by_vertex = np.empty(fs.x.array.size)
    by_vertex[ls.dof_logical] = fs.x.array
    assert np.allclose(f.x.array, by_vertex[lm.dof_logical], rtol=1e-13, atol=1e-15)
    cs = transfer.p2g_cell(ls, ss, ms)[:, 0]
    by_cell = np.empty(cs.size)
    by_cell[ls.cell_logical] = cs
    assert np.allclose(cq, by_cell[lm.cell_logical], rtol=1e-13)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("shape", ["quadratic_bspline", "ngp"])
def test_squared_cell_deposit_is_the_sum_of_squared_weights(d, shape):
    """p2g_cell_squared gives sum_p q_p W_c(x_p)^2 (the cell mass operator's diagonal): the
    deposit of q_p W_c(x_p) with every weight squared, here against the particle-by-neighbour
    numpy evaluation of the same shape (walls folded, one direction periodic)."""
    from flipfem.particles.shapes import get_shape

    cells = (6, 4) if d == 2 else (4, 3, 3)
    lm = distorted(cells, (2.0, 1.0, 0.5)[:d], periodic=(True,) + (False,) * (d - 1))
    st = store_for(lm, (2,) * d)
    q = st.mass * (1.0 + st.energy)
    got = transfer.p2g_cell_squared(lm, st, q, shape)
    w = get_shape(shape).weights(st.xi, lm.wall_lo[st.cell], lm.wall_hi[st.cell])
    nb = lm.neighbours[st.cell]
    hit = w != 0.0
    halo = transfer.compat.vector(lm.halo_map, 1)
    halo.array[:] = np.bincount(nb[hit], weights=(q[:, None] * w * w)[hit],
                                minlength=halo.array.size)
    halo.scatter_reverse(transfer.compat.ADD)
    want = halo.array[: lm.num_owned]
    assert np.allclose(got, want, rtol=1e-13, atol=0.0)
    plain = transfer.p2g_cell(lm, st, q, shape)[:, 0]
    if shape == "ngp":      # weights 0 or 1: squared they are the same
        assert np.allclose(got, plain, rtol=1e-13)
    else:                   # 0 <= W < 1: the squares are smaller
        assert np.all(got[want > 0] < plain[want > 0])
