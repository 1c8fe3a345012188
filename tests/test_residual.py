"""The compiled residual of the implicit step (flipfem.grid.physics.fused) against the terms' own
numpy methods (flipfem.grid.physics.reference): the same equations, equal to round-off, on small
distorted meshes with walls and periodic directions, hydro and MHD, hourglass viscosity on."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.grid import operators
from flipfem.grid.physics import reference
from flipfem.grid.physics.fused import FusedResidual
from flipfem.grid.physics.pressure import Pressure
from flipfem.run import simulation

pytestmark = pytest.mark.mpi

_KH_2D = ("kelvin_helmholtz", ["mesh.cells=[8,12]"])
_LOOP_3D = ("field_loop_3d", ["mesh.cells=[4,4,6]", "particles.per_cell=[2,2,2]"])


def _viscous(case, form):
    """``case`` (scene, overrides) with the artificial viscosity c1 = 0.5, c2 = 1.5 of
    ``form``."""
    scene, over = case
    return scene, [*over, "solver.viscosity_linear=0.5", "solver.viscosity_quadratic=1.5",
                   f'solver.viscosity_form="{form}"']


CASES = {
    # 2D: periodic x, walls in z, graded; hydro; MHD (field along x) with gravity, lumped mass
    # and the cell density (r = 1)
    "hydro_2d": ("kelvin_helmholtz", ["mesh.cells=[8,12]"]),
    "mhd_2d": ("default", ["mesh.cells=[8,12]"]),
    "mhd_gravity_lumped_2d": ("rayleigh_taylor", [
        "mesh.cells=[8,12]", 'physics.terms=["hydro", "gravity", "magnetic"]',
        "initial.field=0.3", "solver.mass_matrix=\"lumped\"", "solver.density=\"cell\"",
        "particles.shift=0.0"]),
    # 3D: triply periodic MHD; graded box with walls in x and z, hydro
    "mhd_3d": ("field_loop_3d", ["mesh.cells=[4,4,6]", "particles.per_cell=[2,2,2]"]),
    "hydro_walls_3d": ("graded_box_3d", ["mesh.cells=[6,4,4]"]),
    # the artificial viscosity in the cells a random half of which is taken as shocked: the
    # scalar q, and the tensor sigma = mu sym(grad u) (mu at u^theta, or lagged at u^n)
    "viscosity_2d": _viscous(_KH_2D, "scalar"),
    "mhd_viscosity_3d": _viscous(_LOOP_3D, "scalar"),
    "tensor_2d": _viscous(_KH_2D, "tensor"),
    "tensor_lagged_2d": _viscous(_KH_2D, "tensor"),
    "mhd_tensor_3d": _viscous(_LOOP_3D, "tensor"),
}


def _distorted_step(name, overrides, seed=3, comm=MPI.COMM_WORLD):
    """A LagrangianStep after begin() on a grid whose interior vertices are displaced by up to
    ~15 % of a cell, with a random velocity about u^n."""
    s = scn.load(name, [*overrides, "output.particles=false"])
    sim = simulation.Simulation(s, comm)
    grid = sim.transfer.to_grid(sim.store)
    lm = sim.lm
    d = lm.dim
    rng = np.random.default_rng(seed)  # the same on every rank: keyed by logical vertex
    X = lm.vertex_coords.copy()
    vdims = tuple(n + 1 for n in lm.ncells)
    ijk = np.stack(np.unravel_index(np.arange(X.shape[0]), vdims), axis=-1)
    inner = np.all((ijk > 0) & (ijk < np.asarray(lm.ncells)), axis=1)
    h = np.min([np.diff(np.unique(X[:, a])).min() for a in range(d)])
    X[inner] += 0.15 * h * rng.uniform(-1, 1, (inner.sum(), d))
    grid.x0 = X[lm.cell_vertices]
    grid.volume0, grid.a0 = operators.volume_gradients(grid.x0)
    if s.solver.viscosity_linear > 0.0:     # shocked cells (the sensor is off in the scene)
        grid.shocked = np.random.default_rng(seed).random(lm.num_owned) < 0.5
        grid.signal_speed = np.full(lm.num_owned, 2.0)
    st = sim.step_solver
    st.begin(grid)
    st.dt = 0.05 * h
    du = rng.standard_normal((X.shape[0], d))[lm.dof_logical[: st.n_owned]]
    u = grid.u0[: st.n_owned] + 0.3 * du
    return sim, st, u


def _states(st):
    """The terms' step state after an evaluation."""
    out = {"v1": st.geo.v1.copy()}
    for t in st.terms:
        if t.name == "hydro":
            out["e1"], out["p_star"] = t.e1.copy(), t.p_star.copy()
        elif t.name == "magnetic":
            out["B1"] = t.B1.copy()
        elif t.name == "hourglass":
            out["heat"] = t.heat.copy()
    return out


@pytest.mark.parametrize("deep", [False, True])
@pytest.mark.parametrize("case", CASES)
def test_compiled_residual_equals_reference(case, deep, comm, monkeypatch):
    """In parallel with the hourglass filter over the deep cell halo or by its own collective
    passes (serially both are the local gather passes)."""
    if deep and comm.size == 1:
        pytest.skip("the deep cell halo is a parallel path")
    monkeypatch.setattr(FusedResidual, "deep_halo_max_redundant", np.inf if deep else -1.0)
    monkeypatch.setattr(Pressure, "tensor_lag", "lagged" in case)   # mu at u^n (measuring)
    sim, st, u = _distorted_step(*CASES[case])
    try:
        if "lumped" in case:  # the lumped mass and r = 1 paths are the ones taken
            hydro = next(t for t in st.terms if t.name == "hydro")
            assert st.grid.mass_matrix is None and not isinstance(hydro.r, np.ndarray)
        if "viscosity" in case:   # q is on in compressed shocked cells
            hydro = next(t for t in st.terms if t.name == "hydro")
            assert hydro.qa is not None and hydro.qa.max() > 0
        if "tensor" in case:   # sigma is on in the shocked cells compressed at u^n
            hydro = next(t for t in st.terms if t.name == "hydro")
            assert hydro.qa is None
            assert comm.allreduce(int(np.count_nonzero(hydro.tv)), op=MPI.SUM) > 0
        R = st.residual(u)
        assert isinstance(st._fused, FusedResidual)
        if "viscosity" in case:
            q = hydro.viscosity(st.geo.v1, st.dt)
            assert comm.allreduce(int(np.count_nonzero(q)), op=MPI.SUM) > 0
        if comm.size > 1:
            assert (st._fused.deep is not None) == deep
        got = _states(st)
        dx, abar = st.geo.dx.copy(), st.geo.abar.copy()
        Rref = reference.residual(st, u)
        ref = _states(st)
        scale = comm.allreduce(float(np.abs(Rref).max()), op=MPI.MAX)
        err = comm.allreduce(float(np.abs(R - Rref).max()), op=MPI.MAX)
        assert scale > 0
        assert err <= 1e-12 * scale, (case, err / scale)
        # the residual is not dominated by u - u^n: the forces are tested too
        force = comm.allreduce(float(np.abs(Rref - reference.mass_times(
            st, u - st.grid.u0[: st.n_owned])).max()), op=MPI.MAX)
        assert force > 1e-3 * scale
        for key in ref:
            a, b = got[key], ref[key]
            tol = 1e-12 * comm.allreduce(float(np.abs(b).max()), op=MPI.MAX)
            assert tol > 0, key
            assert np.abs(a - b).max(initial=0.0) <= tol, (case, key)
        for a, b in ((dx, st.geo.dx), (abar, st.geo.abar)):
            assert np.abs(a - b).max(initial=0.0) <= 1e-12 * np.abs(b).max(initial=1.0)
        assert set(ref) >= {"v1", "heat"} and (("B1" in ref) == ("mhd" in case))
    finally:
        sim.destroy()


def test_step_geometry_closed_form_3d():
    """The closed-form hexahedron volume and Simpson-averaged A against the Gauss rule, on
    strongly distorted cells: V1 - V0 = sum_v Abar . dx to round-off in both."""
    rng = np.random.default_rng(0)
    n = 200
    v = np.arange(8)
    corners = np.stack([(v >> a) & 1 for a in range(3)], axis=1).astype(float)
    x0 = corners[None] + 0.2 * rng.standard_normal((n, 8, 3))
    V0, A0 = operators.volume_gradients(x0)
    dofs = np.arange(8 * n, dtype=np.int32).reshape(n, 8)
    ut = 0.5 * rng.standard_normal((8 * n, 3))
    new = operators.step_geometry(x0, A0, ut, dofs, 0.4)
    old = operators.step_geometry_quadrature(x0, A0, ut, dofs, 0.4)
    for a, b in zip(new, old, strict=True):
        assert np.abs(a - b).max() <= 1e-14 * np.abs(b).max()
    dx, v1, abar = new
    assert np.abs(np.einsum("cvi,cvi->c", abar, dx) - (v1 - V0)).max() < 1e-14


@pytest.mark.parametrize("case", ["mhd_2d", "mhd_3d"])
def test_parallel_residual_equals_serial(case, comm):
    """Under mpirun: the distributed compiled residual (halo scatters, remote periodic
    masters) equals the one of the whole mesh on each rank alone (COMM_SELF)."""
    if comm.size == 1:
        pytest.skip("needs mpirun")
    name, overrides = CASES[case]
    results = []
    for c in (comm, MPI.COMM_SELF):
        sim, st, u = _distorted_step(name, overrides, comm=c)
        try:
            R = st.residual(u)
            lm = sim.lm
            full = np.zeros((np.prod([n + 1 for n in lm.ncells]), lm.dim))
            full[lm.dof_logical[: st.n_owned]] = R
            results.append(c.allreduce(full, op=MPI.SUM))
        finally:
            sim.destroy()
    par, ser = results
    assert np.abs(ser).max() > 0
    assert np.abs(par - ser).max() <= 1e-11 * np.abs(ser).max()
