"""Element matrices into a distributed PETSc matrix (flipfem.grid.assembly.add_elements): the same
matrix as PETSc's own off-process route (to round-off), and the same bits on every assembly.
PETSc's route adds off-process entries in message-arrival order, which changes the last bits
only when the messages happen to arrive in another order: the repeat check here rarely sees
that; the check that did, every time, is tests/test_checkpoint.py on 3 ranks (a restart bit
for bit), in the Makefile's 3-rank list."""

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.grid.assembly import add_elements
from flipfem.particles import transfer

pytestmark = pytest.mark.mpi


def _product(mat, seed):
    x, y = mat.createVecs()
    lo, hi = x.getOwnershipRange()
    x.getArray()[:] = np.sin(0.37 * np.arange(lo, hi) + seed)
    mat.mult(x, y)
    return y.getArray().copy()


@pytest.mark.parametrize("bs", [1, 2])
@pytest.mark.parametrize("symmetric", [False, True])
def test_add_elements_is_petscs_matrix_in_a_fixed_order(symmetric, bs, comm):
    lm = mesh.from_scene(scn.load("kelvin_helmholtz", ["mesh.cells=[8,12]"]), comm)
    g = transfer._folded_global_dofs(lm)
    rng = np.random.default_rng(11 + comm.rank)
    a = rng.standard_normal((g.shape[0], g.shape[1], g.shape[1]))
    ae = a + a.transpose(0, 2, 1)                           # symmetric element matrices
    ref = transfer._create_matrix(lm, bs, symmetric)
    for a in range(bs):
        r = (g.astype(np.int64) * bs + a).astype(PETSc.IntType)
        ref.setValuesRCV(r, r, ae.reshape(g.shape[0], -1), addv=PETSc.InsertMode.ADD_VALUES)
    ref.assemble()
    want = _product(ref, 1.0)
    got = []
    for _ in range(6):
        mat = transfer._create_matrix(lm, bs, symmetric)
        add_elements(mat, g, ae, bs)
        mat.assemble()
        got.append(_product(mat, 1.0))
        mat.destroy()
    ref.destroy()
    scale = comm.allreduce(float(np.abs(want).max()), op=MPI.MAX)
    err = comm.allreduce(float(np.abs(got[0] - want).max(initial=0.0)), op=MPI.MAX)
    assert scale > 0 and err <= 1e-13 * scale
    for y in got[1:]:
        assert np.array_equal(y, got[0])
