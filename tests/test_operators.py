"""Conjugate operators: exact volume gradients, adjointness, exact Simpson volume change."""

import numpy as np
import pytest

from flipfem.geometry import mesh, natural
from flipfem.grid import operators


def cells_of(lm):
    return lm.vertex_coords[lm.cell_vertices]


def distorted(cells, amp=0.15, seed=0):
    d = len(cells)
    X = mesh.box_vertices(cells, (1.0,) * d, grading=("geometric",) * d, ratio=(2.0,) * d)
    rng = np.random.default_rng(seed)
    h = 1.0 / np.asarray(cells)
    inner = tuple(slice(1, -1) for _ in range(d))
    X[inner] += amp * h * rng.uniform(-1, 1, X[inner].shape)
    return X


@pytest.mark.parametrize("d", [2, 3])
def test_volumes_and_gradients_match_finite_differences(d):
    X = distorted((3,) * d)
    lm = mesh.build(X, comm=__import__("mpi4py").MPI.COMM_SELF)
    xc = cells_of(lm)
    V, A = operators.volume_gradients(xc)
    assert np.allclose(V, natural.cell_volumes(lm.vertex_coords, lm.cell_vertices), rtol=1e-13)
    assert np.allclose(A.sum(axis=1), 0.0, atol=1e-14)          # translation invariance
    h = 1e-6
    for v in range(2**d):
        for i in range(d):
            xp, xm = xc.copy(), xc.copy()
            xp[:, v, i] += h
            xm[:, v, i] -= h
            fd = (operators.volume_gradients(xp)[0] - operators.volume_gradients(xm)[0]) / (2 * h)
            assert np.allclose(A[:, v, i], fd, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("d", [2, 3])
def test_a_step_that_does_not_move_the_mesh_keeps_the_volumes_bit_for_bit(d):
    """V^{n+1} of the step's closed form (operators.step_geometry, and the compiled
    residual's) at u = 0 is the cell volume V^n that volume_gradients gives, bit for bit: a
    ratio V^n / V^{n+1} off 1 by round-off, the same each step, drove a uniform field at rest
    off uniform by 1.3e-15 a step (tests/test_free_stream.py)."""
    X = distorted((3,) * d, seed=3)
    lm = mesh.build(X, comm=__import__("mpi4py").MPI.COMM_SELF)
    xc = cells_of(lm)
    V, A = operators.volume_gradients(xc)
    ut = np.zeros((int(lm.cell_dofs.max()) + 1, d))
    _, v1, _ = operators.step_geometry(xc, A, ut, lm.cell_dofs, 0.1)
    assert np.array_equal(v1, V)


@pytest.mark.parametrize("d", [2, 3])
def test_simpson_average_gives_exact_volume_change(d):
    X = distorted((3,) * d, seed=1)
    lm = mesh.build(X, comm=__import__("mpi4py").MPI.COMM_SELF)
    xc = cells_of(lm)
    rng = np.random.default_rng(2)
    dx = 0.1 / 3 * rng.uniform(-1, 1, xc.shape)
    v0, v1, abar = operators.step_averaged(xc, dx)
    assert np.allclose(np.einsum("cvi,cvi->c", abar, dx), v1 - v0, rtol=0, atol=1e-15)


def test_divergence_of_linear_field_and_adjoint_gradient():
    from mpi4py import MPI

    X = distorted((4, 4), seed=3)
    lm = mesh.build(X, comm=MPI.COMM_SELF)
    xc = cells_of(lm)
    V, A = operators.volume_gradients(xc)
    B = np.array([[0.3, -1.2], [2.0, 0.7]])
    div = operators.divergence(A, V, xc @ B.T)
    assert np.allclose(div, np.trace(B), rtol=1e-13)          # exact for linear u
    rng = np.random.default_rng(4)
    p = rng.standard_normal(lm.num_owned)
    ndof = lm.dof_logical.size
    u = rng.standard_normal((ndof, 2))
    F = np.zeros((ndof, 2))
    operators.cell_to_vertex(A, p, lm.cell_dofs, F)
    lhs = np.sum(V * p * operators.divergence(A, V, u[lm.cell_dofs]))
    assert lhs == pytest.approx(np.sum(u * F), rel=1e-13)     # <p, V div u> = <u, F>


@pytest.mark.parametrize("d", [2, 3])
def test_curl_pair_is_adjoint_and_exact_for_linear_fields(d):
    """The resistive curl pair: cell_curl is exact for a linear vertex field E (curl of
    E = W x is constant), and <E, C b> = <b, V curl E> to round-off on a distorted mesh."""
    from mpi4py import MPI

    X = distorted((4,) * d, seed=5)
    lm = mesh.build(X, comm=MPI.COMM_SELF)
    xc = cells_of(lm)
    V, A = operators.volume_gradients(xc)
    nc = operators.curl_components(d)
    rng = np.random.default_rng(6)
    W = rng.standard_normal((nc, d))
    ndof = lm.dof_logical.size
    # vertex coordinates in dof order
    xdof = np.zeros((ndof, d))
    xdof[lm.cell_dofs.ravel()] = xc.reshape(-1, d)
    E = xdof @ W.T                                              # linear E, (ndof, nc)
    c = operators.cell_curl(A, V, E, lm.cell_dofs)
    if d == 2:   # curl(E_z z) = (dE/dy, -dE/dx)
        exact = np.array([W[0, 1], -W[0, 0]])
    else:        # curl E = eps_ijk dE_k/dx_j
        exact = np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    assert np.allclose(c, exact[None], rtol=0, atol=1e-12)
    b = rng.standard_normal((lm.num_owned, d))
    Er = rng.standard_normal((ndof, nc))
    Cb = np.zeros((ndof, nc))
    operators.vertex_curl(A, b, lm.cell_dofs, Cb)
    lhs = np.sum(Er * Cb)
    rhs = np.sum(V[:, None] * b * operators.cell_curl(A, V, Er, lm.cell_dofs))
    assert lhs == pytest.approx(rhs, rel=1e-12)
    # a uniform field has no current at interior vertices
    Cu = np.zeros((ndof, nc))
    operators.vertex_curl(A, np.tile(rng.standard_normal(d), (lm.num_owned, 1)),
                          lm.cell_dofs, Cu)
    count = np.bincount(lm.cell_dofs.ravel(), minlength=ndof)
    assert np.abs(Cu[count == 2**d]).max() < 1e-13
