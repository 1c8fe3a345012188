"""The fused exchanges of the residual (flipfem.grid.halo) against the separate ones they replace:
the vertex halo's forward exchange gives every local dof (owned or ghost) the value of its
periodic master and the owners' values, its reverse exchange the complete sums of the owned
non-slave dofs; the deep cell halo's gather passes give the order-1 and order-2 filters L q
and L^T r of the grid-scale filter's collective passes, to round-off. Serially (no ghosts) the
same identities hold with one rank."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import compat
from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.grid import halo
from flipfem.grid.physics import fused
from flipfem.grid.physics.gridscale import GridScaleFilter

pytestmark = pytest.mark.mpi

MESHES = {
    "kh_2d": ("kelvin_helmholtz", ["mesh.cells=[8,12]"]),          # periodic x, walls in z
    "loop_3d": ("field_loop_3d", ["mesh.cells=[4,4,6]"]),          # triply periodic
    "walls_3d": ("graded_box_3d", ["mesh.cells=[6,4,4]"]),          # walls in x and z
}


def _lm(case, comm):
    name, over = MESHES[case]
    return mesh.from_scene(scn.load(name, [*over, "output.particles=false"]), comm)


def _logical_field(lm, ids, m, seed=7):
    """Values keyed by logical id (the same on every rank count)."""
    rng = np.random.default_rng(seed)
    n_ids = int(np.max(ids)) + 1 if ids.size else 0
    table = rng.standard_normal((max(n_ids, 1) + 4096, m))
    return table[ids]


@pytest.mark.parametrize("case", MESHES)
def test_vertex_halo_forward_and_reverse(case, comm):
    lm = _lm(case, comm)
    d = lm.dim
    V = lm.vector_space("Q1")
    imap = V.dofmap.index_map
    n_owned = imap.size_local
    n_local = n_owned + imap.num_ghosts
    vh = halo.VertexHalo(lm, d)
    pf = lm.periodic_fold
    lv = lm.dof_logical[:n_local]
    u = _logical_field(lm, lv, d)
    # forward: reference = owned slaves from their masters, then the Q1 forward scatter
    from dolfinx import fem

    f = fem.Function(V)
    ref = f.x.array.reshape(-1, d)
    ref[:n_owned] = u[:n_owned]
    if pf.active:
        ref[pf.slaves] = pf.master_values(f.x.array, d)
    f.x.scatter_forward()
    got = np.full((n_local, d), np.nan)
    got[:n_owned] = u[:n_owned]
    vh.forward(got)
    np.testing.assert_array_equal(got, ref[:n_local])
    # reverse: partial sums on every local dof; reference = Q1 reverse scatter, then the fold
    part = _logical_field(lm, lv, d, seed=11) * (1.0 + comm.rank)
    f.x.array[:] = part.ravel()
    f.x.scatter_reverse(compat.ADD)
    pf.fold(f.x.array, d)
    want = f.x.array.reshape(-1, d)[:n_owned]
    mine = part.copy()
    vh.reverse(mine)
    keep = np.ones(n_owned, bool)
    keep[pf.slaves] = False
    np.testing.assert_allclose(mine[:n_owned][keep], want[keep], rtol=1e-13, atol=1e-13)
    assert np.all(mine[pf.slaves] == 0.0)
    nonzero = comm.allreduce(int(np.count_nonzero(mine[:n_owned][keep])), op=MPI.SUM)
    assert nonzero > 0


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("case", MESHES)
def test_deep_cell_halo_filter_equals_collective_passes(case, order, comm):
    lm = _lm(case, comm)
    flt = GridScaleFilter(lm, order)
    m = 3
    n = lm.num_owned
    q = _logical_field(lm, np.asarray(lm.cell_logical), m)
    C = 0.5 + _logical_field(lm, np.asarray(lm.cell_logical), 1, seed=5)[:, 0] ** 2
    want_lq = flt.apply(q)
    want_lt = flt.adjoint(C[:, None] * want_lq)
    dh = halo.DeepCellHalo(lm, 1 if order == 1 else 3, m)
    rows = dh.rows
    a = np.empty((rows[-2] if order == 2 else n, m))
    b = np.empty((rows[1] if order == 2 else 0, m))
    lq, lt = np.empty((n, m)), np.empty((n, m))
    dh.array[:n] = q
    dh.forward()
    fused._deep_poly(False, order, dh.array, dh.faces, dh.half_inv, rows, a, b, lq)
    dh.array[:n] = C[:, None] * lq
    dh.forward()
    fused._deep_poly(True, order, dh.array, dh.faces, dh.half_inv, rows, a, b, lt)
    scale = max(np.abs(want_lt).max(initial=0.0), 1.0)
    np.testing.assert_allclose(lq, want_lq, rtol=0, atol=1e-13)
    np.testing.assert_allclose(lt, want_lt, rtol=0, atol=1e-13 * scale)
