"""The tensor artificial viscosity (solver.viscosity_form = "tensor",
flipfem/grid/physics/pressure.py) against the scalar q: its work is its heat, it vanishes on
rigid motions, it exerts no force tangential to a planar compression on a distorted mesh, and
a Sod tube with it is close to one with the scalar q."""

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.grid import operators
from flipfem.grid.physics.pressure import Pressure
from flipfem.grid.state import Geometry
from flipfem.run import shocks, simulation

VISC = ["solver.viscosity_linear=0.5", "solver.viscosity_quadratic=1.0"]


def _pressure(form, seed=1):
    """The hydro term of an 8 x 8 Kelvin-Helmholtz step on a mesh whose interior vertices are
    moved by up to 20 % of a cell, every cell flagged shocked, and the vertex coordinates of
    the local dofs (the term's ``begin`` is left to the caller, after u^n is set)."""
    s = scn.load("kelvin_helmholtz", ["mesh.cells=[8,8]", "output.particles=false", *VISC,
                                      f'solver.viscosity_form="{form}"'])
    sim = simulation.Simulation(s)
    grid = sim.transfer.to_grid(sim.store)
    lm = sim.lm
    X = lm.vertex_coords.copy()
    vdims = tuple(n + 1 for n in lm.ncells)
    ijk = np.stack(np.unravel_index(np.arange(X.shape[0]), vdims), axis=-1)
    inner = np.all((ijk > 0) & (ijk < np.asarray(lm.ncells)), axis=1)
    h = np.min([np.diff(np.unique(X[:, a])).min() for a in range(2)])
    X[inner] += 0.2 * h * np.random.default_rng(seed).uniform(-1, 1, (inner.sum(), 2))
    grid.x0 = X[lm.cell_vertices]
    grid.volume0, grid.a0 = operators.volume_gradients(grid.x0)
    grid.shocked = np.ones(lm.num_owned, dtype=bool)
    grid.signal_speed = np.full(lm.num_owned, 2.0)
    P = next(t for t in sim.step_solver.terms if t.name == "hydro")
    xd = X[lm.dof_logical[: grid.u0.shape[0]]]
    return sim, grid, P, xd, h


def _linear_step(B, xd, a=(0.0, 0.0), dt=0.01):
    """u^theta = a + B x^{n+1/2} at every vertex (x^{n+1/2} = x^n + dt u^theta / 2, theta =
    1/2): the field whose discrete gradient on the step's geometry is exactly B."""
    B = np.asarray(B, dtype=float)
    M = np.eye(2) - 0.5 * dt * B
    return np.linalg.solve(M, (xd @ B.T + np.asarray(a)).T).T, dt


def _force(P, grid, ut, dt, tensor=True):
    """F_v of the hydro term (n_dofs, 2) at u^theta = ``ut``, with or without the tensor
    viscosity's stress, and the geometry."""
    dx, v1, abar = operators.step_geometry(grid.x0, grid.a0, ut, P.cell_dofs, dt)
    geo = Geometry(dx=dx, v1=v1, abar=abar, dt=dt, utheta=ut)
    tv = P.tv
    if not tensor:
        P.tv = None
    out = np.zeros_like(ut)
    try:
        P.cell_force(geo, 0.5, out)
    finally:
        P.tv = tv
    return out, geo


@pytest.mark.parametrize("lag", [False, True])
def test_tensor_viscosity_work_is_its_heat(lag, monkeypatch):
    """A step with a random u^theta about a compression: the forces' work over the step,
    sum_v F_v . dt u^theta_v, is exactly the internal energy the cells lose,
    -sum_c m_c (e^{n+1} - e^n) (the pressure's p* dV and the stress's dt sigma : H, which
    is >= 0 in every cell), to round-off: kinetic + internal energy is conserved to the
    solver's tolerance at theta = 1/2. With mu from u^theta (the default) and lagged at u^n
    (Pressure.tensor_lag)."""
    monkeypatch.setattr(Pressure, "tensor_lag", lag)
    sim, grid, P, xd, _ = _pressure("tensor")
    try:
        ut, dt = _linear_step([[-0.8, 0.3], [0.1, -0.4]], xd)
        ut = ut + 0.02 * np.random.default_rng(2).standard_normal(ut.shape)
        grid.u0 = ut.copy()
        P.begin(grid)
        assert P.tv is not None and P.tv.max() > 0      # the cells compressed at u^n
        F, geo = _force(P, grid, ut, dt)
        work = dt * float(np.sum(F * ut))
        heat = -float(np.sum(P.m * (P.e1 - P.e0)))
        assert abs(work) > 0
        assert abs(work - heat) <= 1e-13 * np.sum(np.abs(P.m * (P.e1 - P.e0)))
        sigma, H = P.stress(geo)
        dissipation = np.einsum("cij,cij->c", sigma, H)
        assert dissipation.min() >= 0.0 and dissipation.max() > 0.0
        F0, _ = _force(P, grid, ut, dt, tensor=False)   # the stress does work: -dt sigma : H
        assert dt * np.sum((F - F0) * ut) == pytest.approx(-dt * dissipation.sum(), rel=1e-12)
    finally:
        sim.destroy()


@pytest.mark.parametrize("motion", ["rotation", "translation"])
def test_tensor_viscosity_vanishes_in_rigid_motion(motion):
    """u^theta a rigid rotation (omega = 3) or a uniform flow on the distorted mesh, every cell
    flagged and mu > 0: sym(H) = 0, so no force and no heat (to round-off against the
    pressure's force)."""
    sim, grid, P, xd, h = _pressure("tensor")
    try:
        compress, _ = _linear_step([[-1.0, 0.0], [0.0, -1.0]], xd)
        grid.u0 = compress           # mu from a compression at u^n: the stress is on
        P.begin(grid)
        assert P.tv.min() > 0
        B, a = (([[0.0, -3.0], [3.0, 0.0]], (0.0, 0.0)) if motion == "rotation"
                else (np.zeros((2, 2)), (0.7, -0.4)))
        ut, dt = _linear_step(B, xd, a)
        F, geo = _force(P, grid, ut, dt)
        F0, _ = _force(P, grid, ut, dt, tensor=False)
        sigma, H = P.stress(geo)
        assert np.abs(H).max() > 0 or motion == "translation"
        scale = (P.tv[:, 0] + P.tv[:, 1]).max() * max(np.abs(H).max(), h * h)
        assert np.abs(sigma).max() <= 1e-12 * scale
        assert np.abs(F - F0).max() <= 1e-12 * np.abs(F0).max()
    finally:
        sim.destroy()


def test_tensor_viscosity_has_no_force_tangential_to_a_planar_compression():
    """u^theta = (-x, 0) on the distorted mesh, every cell shocked: the tensor stress has
    only its xx entry, so no vertex feels a y force from it; the scalar q (a pressure, varying
    from cell to cell with the cells' sizes h_c) pushes the vertices along y (measured: its
    largest y force 0.59 of its largest x force)."""
    forces = {}
    for form in ("tensor", "scalar"):
        sim, grid, P, xd, _ = _pressure(form)
        try:
            ut, dt = _linear_step([[-1.0, 0.0], [0.0, 0.0]], xd)
            grid.u0 = ut.copy()
            P.begin(grid)
            F, _ = _force(P, grid, ut, dt)
            P.qa = P.qb = P.tv = None        # the pressure's own force, without viscosity
            F0, _ = _force(P, grid, ut, dt)
            forces[form] = F - F0
        finally:
            sim.destroy()
    ft, fs = forces["tensor"], forces["scalar"]
    print("y / x force: tensor", np.abs(ft[:, 1]).max() / np.abs(ft[:, 0]).max(),
          "scalar", np.abs(fs[:, 1]).max() / np.abs(fs[:, 0]).max())
    assert np.abs(ft[:, 0]).max() > 0 and np.abs(fs[:, 0]).max() > 0
    assert np.abs(ft[:, 1]).max() <= 1e-12 * np.abs(ft[:, 0]).max()
    assert np.abs(fs[:, 1]).max() > 1e-2 * np.abs(fs[:, 0]).max()


def test_sod_with_the_tensor_viscosity_is_close_to_the_scalar_one():
    """Sod on 50 cells, c1 = 0.5, c2 = 1: in 1D sigma_xx is the scalar q (mu from u^theta:
    mu div u = -rho (c1 c Du + c2 Du^2)), and on the tube's rectangular cells neither form
    pushes along y, so the profiles agree (to 1e-6; L1 density within 1 %, the shocks within a
    cell of each other), the total energy is kept to the solver's tolerance (drift < 1e-8) and no
    energy goes negative; the stress does act (the profile differs from the one without
    viscosity)."""
    off = shocks.run_tube(shocks.SOD, 50, extra=("solver.viscosity_quadratic=0",))
    scalar = shocks.run_tube(shocks.SOD, 50, extra=VISC)
    tensor = shocks.run_tube(shocks.SOD, 50, extra=(*VISC, 'solver.viscosity_form="tensor"'))
    print(f"L1 off {off.l1_density:.3e} scalar {scalar.l1_density:.3e} "
          f"tensor {tensor.l1_density:.3e}, dE {tensor.energy_drift:+.1e}, profiles "
          f"{np.abs(tensor.profile - scalar.profile).max():.1e} apart")
    assert abs(tensor.energy_drift) < 1e-8 and tensor.negative_energies == 0
    assert abs(tensor.l1_density / scalar.l1_density - 1.0) < 0.01
    # measured 5.6e-11 apart: the same equations up to round-off (in another order)
    assert np.abs(tensor.profile - scalar.profile).max() < 1e-6 * scalar.profile.max()
    # the shock position is that of a cell centre: the two differ by whole cells
    assert abs(tensor.shock_error_cells - scalar.shock_error_cells) < 1.5
    assert np.abs(tensor.profile - off.profile).max() > 1e-3
