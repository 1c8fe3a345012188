"""Hourglass viscosity: the grid-scale filter and the force on the hourglass patterns."""

from types import SimpleNamespace

import numpy as np
import pytest
from mpi4py import MPI

from flipfem.geometry import mesh
from flipfem.grid import operators
from flipfem.grid.physics.gridscale import GridScaleFilter
from flipfem.grid.physics.hourglass import orthogonal_bases


@pytest.mark.mpi
@pytest.mark.parametrize("periodic", [(True, True), (False, True)])
def test_filter_is_adjoint_and_passes_only_the_grid_scale(periodic):
    """<L f, r> = <f, L^T r> to round-off (collective, so also across ranks); a cell
    checkerboard passes unchanged away from walls (three cells away at order 2), a constant
    gives zero, and a smooth mode passes at p((1 - cos kh) / 4), p(l) = l (order 1) or
    3 l^2 - 2 l^3 (order 2)."""
    comm = MPI.COMM_WORLD
    n = 8
    lm = mesh.build(mesh.box_vertices((n, n), (1.0, 1.0)), periodic=periodic, comm=comm)
    flt = GridScaleFilter(lm)
    xc = lm.vertex_coords[lm.cell_vertices].mean(axis=1)
    rng = np.random.default_rng(comm.rank)
    f, r = rng.standard_normal((len(xc), 3)), rng.standard_normal((len(xc), 3))
    lhs = comm.allreduce(np.sum(flt.apply(f) * r))
    rhs = comm.allreduce(np.sum(f * flt.adjoint(r)))
    assert lhs == pytest.approx(rhs, rel=1e-13)
    assert np.allclose(flt.apply(np.ones(len(xc))), 0.0, atol=1e-15)
    ij = np.floor(xc * n).astype(int)
    interior = np.all(((ij >= 3) & (ij <= n - 4)) | np.asarray(periodic), axis=1)
    board = (-1.0) ** ij.sum(axis=1)
    assert np.allclose(flt.apply(board)[interior], board[interior], rtol=1e-14)
    if periodic[0]:
        k = 2 * np.pi / 1.0
        mode = np.cos(k * xc[:, 0])
        lam = (1 - np.cos(k / n)) / 4
        gain = lam if flt.order == 1 else 3 * lam**2 - 2 * lam**3
        assert np.allclose(flt.apply(mode), gain * mode, atol=1e-14)


@pytest.mark.parametrize("d", [2, 3])
def test_orthogonal_bases_annihilate_linear_fields_on_distorted_cells(d):
    """gamma_kv of Flanagan-Belytschko: sum_v gamma_kv u_v = 0 for every linear field
    u = a + B x (translation, rotation, strain) on distorted quadrilaterals / hexahedra."""
    rng = np.random.default_rng(1)
    X = mesh.box_vertices((3,) * d, (1.0,) * d)
    inner = tuple(slice(1, -1) for _ in range(d))
    X[inner] += 0.08 * rng.uniform(-1, 1, X[inner].shape)
    lm = mesh.build(X, comm=MPI.COMM_SELF)
    x0 = lm.vertex_coords[lm.cell_vertices]
    V, A = operators.volume_gradients(x0)
    g = orthogonal_bases(x0, V, A)
    a, B = rng.standard_normal(d), rng.standard_normal((d, d))
    u = a + x0 @ B.T
    assert np.abs(np.einsum("ckv,cvi->cki", g, u)).max() < 1e-13
    assert np.abs(g).max() > 0.5


@pytest.mark.mpi
@pytest.mark.parametrize("cells, periodic",
                         [((6, 5), (True, False)), ((3, 4, 3), (False, True, True))])
def test_force_and_heat_match_the_cellwise_formula(cells, periodic):
    """The sparse-operator force of :class:`Hourglass` (G, the filter matrix, halo scatters)
    equals F_v = -sum_c gamma_kv (L^T C L q)_ck, q_ck = sum_v gamma_kv u_v, L = p(L1),
    evaluated cell by cell on the whole logical mesh (the neighbours from the cells' logical
    indices), after the solver's reverse scatter and periodic fold; its heat is
    dt C |L q|^2 / m. Distorted cells, walls and periodic wraps, serial and across ranks
    (about 0.3 s)."""
    from dolfinx import fem, la

    from flipfem.grid.physics.hourglass import Hourglass

    comm = MPI.COMM_WORLD
    d = len(cells)
    rng = np.random.default_rng(2)
    X = mesh.box_vertices(cells, (1.0,) * d)
    inner = tuple(slice(1, -1) for _ in range(d))
    X[inner] += 0.05 * rng.uniform(-1, 1, X[inner].shape) / max(cells)
    lm = mesh.build(X, periodic=periodic, comm=comm)

    # reference on the whole mesh, logical numbering
    vdims = tuple(n + 1 for n in cells)
    U = rng.standard_normal((*vdims, d))
    for a in range(d):  # periodic: the max face is the min face
        if periodic[a]:
            idx = [slice(None)] * d
            idx[a] = -1
            src = [slice(None)] * d
            src[a] = 0
            U[tuple(idx)] = U[tuple(src)]
    U = U.reshape(-1, d)
    gcv = lm.global_cell_vertices
    xg = lm.vertex_coords[gcv]
    Vg, Ag = operators.volume_gradients(xg)
    gg = orthogonal_bases(xg, Vg, Ag)
    N = len(gcv)
    q = np.einsum("ckv,cvi->cki", gg, U[gcv])
    ijk = lm.global_cell_ijk
    nbrs = [[] for _ in range(N)]
    for c in range(N):
        for a in range(d):
            for s in (-1, 1):
                j = ijk[c].copy()
                j[a] += s
                if periodic[a]:
                    j[a] %= cells[a]
                elif not 0 <= j[a] < cells[a]:
                    continue
                nbrs[c].append(int(np.ravel_multi_index(tuple(j), cells)))
    def L1(f):
        return np.stack([0.5 * (f[c] - np.mean(f[nbrs[c]], axis=0)) for c in range(N)])

    def L1T(w):
        r = 0.5 * w
        for c in range(N):
            for nb in nbrs[c]:
                r[nb] -= 0.5 * w[c] / len(nbrs[c])
        return r

    def poly(op, f):  # L1 (order 1) or 3 L1^2 - 2 L1^3 (order 2)
        if GridScaleFilter(lm).order == 1:
            return op(f)
        a2 = op(op(f))
        return 3 * a2 - 2 * op(a2)

    Lq = poly(L1, q)
    C = 1.0 + 0.5 * np.sin(3.0 * np.arange(N))
    mass = 1.0 + 0.1 * np.arange(N)
    r = poly(L1T, C[:, None, None] * Lq)
    contrib = -np.einsum("ckv,cki->cvi", gg, r)
    F = np.stack([np.bincount(gcv.ravel(), weights=contrib[:, :, i].ravel(), minlength=len(U))
                  for i in range(d)], axis=1)
    Fw = F.reshape((*vdims, d))
    for a in range(d):  # fold: slave sums onto masters, masters back to the slaves
        if periodic[a]:
            idx = [slice(None)] * d
            idx[a] = -1
            src = [slice(None)] * d
            src[a] = 0
            Fw[tuple(src)] += Fw[tuple(idx)]
            Fw[tuple(idx)] = Fw[tuple(src)]
    dt = 0.01
    heat = dt * C * np.sum(Lq**2, axis=(1, 2)) / mass

    # the term, on this rank's cells
    scene = SimpleNamespace(physics=SimpleNamespace(gamma=5.0 / 3.0))
    hg = Hourglass(scene, lm, 3.0)
    x0 = lm.vertex_coords[lm.cell_vertices]
    V0, A0 = operators.volume_gradients(x0)
    own = lm.cell_logical
    grid = SimpleNamespace(x0=x0, volume0=V0, a0=A0, cell_mass=mass[own],
                           cell_energy=np.ones(len(own)), magnetic_field=None)
    hg.begin(grid)
    hg.C = C[own]
    f = fem.Function(lm.vector_space("Q1"))
    fa = f.x.array.reshape(-1, d)
    fa[:] = 0.0
    hg.cell_force(SimpleNamespace(utheta=U[lm.dof_logical], dt=dt), 0.5, fa)
    f.x.scatter_reverse(la.ScatterMode.add)
    lm.periodic_fold.fold(f.x.array, d)
    n_owned = lm.Q1.dofmap.index_map.size_local
    ref = F[lm.dof_logical[:n_owned]]
    assert np.abs(F).max() > 0.1
    assert np.abs(fa[:n_owned] - ref).max() < 1e-13 * np.abs(F).max()
    assert np.abs(hg.heat - heat[own]).max() < 1e-13 * heat.max()
