"""The assembled preconditioners of the implicit step (:mod:`flipfem.grid.preconditioner`).

The Krylov iteration runs on the true (Jacobian-free) operator whatever the preconditioner, so
every preconditioner must give the same step to the solver tolerance; the assembled
approximation P = D + C^T W C (+ the hourglass viscosity) must be close to the Jacobian (an
exact solve with it leaves a handful of Krylov iterations at any CFL), and the scalable
(Schur complement + AMG) inverse must beat the vertex-local one where the step is large.
"""

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from flipfem import scene as scn
from flipfem.run import simulation

SCENES = {
    "kelvin_helmholtz": ["mesh.cells=[12, 16]", "particles.per_cell=[2, 2]"],
    "default": ["mesh.cells=[12, 16]", "particles.per_cell=[2, 2]"],
    "rayleigh_taylor": ["mesh.cells=[8, 16]", "particles.per_cell=[2, 2]"],
    "field_loop": ["mesh.cells=[16, 8]", "particles.per_cell=[2, 2]"],
    "field_loop_3d": ["mesh.cells=[4, 4, 8]", "particles.per_cell=[2, 2, 2]"],
    "orszag_tang": ["mesh.cells=[24, 24]"],
}


def one_step(name, preconditioner, extra=(), steps=1):
    """Run ``steps`` steps of a small version of a built-in scene with its time.dt replaced by
    time.cfl; returns the grid velocity u^{n+1} of the last step, ordered by logical vertex
    (the same on any rank count and partition, unlike the particle arrays), and the last
    step's info."""
    raw_overrides = [*SCENES[name], f'solver.preconditioner="{preconditioner}"',
                     "solver.snes_rtol=1e-10", "output.particles=false", *extra]
    sim = simulation.Simulation(scn.load(name, raw_overrides))
    for _ in range(steps):
        info = sim.advance()
    st = sim.step_solver
    u = st.x.getArray(readonly=True).reshape(-1, st.d)
    ids = sim.lm.dof_logical[: st.n_owned]
    # by logical vertex: the dof layout depends on the mesh partition, made anew per run
    pairs = MPI.COMM_WORLD.allgather((ids.copy(), u.copy()))
    ids_all = np.concatenate([p[0] for p in pairs])
    u_all = np.concatenate([p[1] for p in pairs])[np.argsort(ids_all, kind="stable")]
    sim.destroy()
    return u_all, info


def _same_step_as_block_jacobi(name, options=()):
    """One step at CFL 4 with the Schur preconditioner (and the PETSc ``options``, set for
    that run only) against the block-Jacobi step: equal to the Newton tolerance (snes_rtol
    1e-10: the grid velocities agree to 1e-6 of their scale, far below any physical change
    in a step)."""
    extra = ["time.cfl=4.0"]
    u_ref, info_ref = one_step(name, "block_jacobi", extra)
    opts = PETSc.Options()
    for key, value in options:
        opts.setValue(key, value)
    try:
        u, info = one_step(name, "schur_hypre", extra)
    finally:
        for key, _ in options:
            opts.delValue(key)
    assert info["snes_iterations"] >= 1 and info_ref["snes_iterations"] >= 1
    scale = float(np.abs(u_ref).max())
    diff = float(np.abs(u - u_ref).max())
    assert diff <= 1e-6 * scale, (diff, scale)


@pytest.mark.mpi
@pytest.mark.parametrize("name", list(SCENES))
def test_schur_preconditioner_gives_the_same_step(name):
    """Walls, periodic faces, gravity, the field (2D and 3D): one step at CFL 4 with the Schur
    preconditioner equals the block-Jacobi step to the Newton tolerance."""
    _same_step_as_block_jacobi(name)


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["kelvin_helmholtz", "default"])
def test_schur_preconditioner_with_the_smoother_gives_the_same_step(name):
    """``-flipfem_step_smooth_ksp_max_it 1`` (Chebyshev sweeps on the assembled P, consistent
    mass included, around the V-cycle): the same step as block Jacobi at CFL 4 (as above; the
    option's path used to fail in its set-up, on a name deleted before it was used)."""
    _same_step_as_block_jacobi(name, [("flipfem_step_smooth_ksp_max_it", "1")])


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["kelvin_helmholtz", "default", "field_loop_3d"])
def test_schur_preconditioner_with_the_mass_sweeps_gives_the_same_step(name):
    """``-flipfem_step_mass_sweeps 1`` (damped Jacobi sweeps with the consistent mass around
    the Woodbury inverse, P applied unassembled): walls, the field, 3D, the same step as block
    Jacobi at CFL 4."""
    _same_step_as_block_jacobi(name, [("flipfem_step_mass_sweeps", "1")])


def _krylov_per_step(name, options, steps=3):
    opts = PETSc.Options()
    for key, value in options:
        opts.setValue(key, value)
    try:
        sim = simulation.Simulation(scn.load(name, [*SCENES[name], "output.particles=false"]))
        krylov = sum(sim.advance()["krylov_iterations"] for _ in range(steps))
        sim.destroy()
    finally:
        for key, _ in options:
            opts.delValue(key)
    return krylov / steps


@pytest.mark.mpi
def test_mass_sweeps_hold_the_consistent_mass():
    """Orszag-Tang at 24^2, its own CFL (shocks forming, MHD, periodic): the Krylov count a
    step is mostly the lumped diagonal standing in for the consistent mass; one sweep each side
    cuts it (measured 15.3 -> 8.0 a step over three steps; 128^2, the whole run: 46.9 ->
    28.0). Limit 0.75 of the count without. The scene's ``solver.mass_sweeps = 1`` is what
    its runs use: the same count as the option's."""
    without = _krylov_per_step("orszag_tang", [("flipfem_step_mass_sweeps", "0")])
    with_sweeps = _krylov_per_step("orszag_tang", [("flipfem_step_mass_sweeps", "1")])
    scene_default = _krylov_per_step("orszag_tang", [])
    assert with_sweeps <= 0.75 * without, (with_sweeps, without)
    assert scene_default == with_sweeps


@pytest.mark.mpi
def test_schur_preconditioner_needs_fewer_krylov_iterations_at_large_steps():
    """KH at CFL 16 on 16 x 16 cells: the Schur-complement AMG preconditioner needs at most half
    the Krylov iterations of block Jacobi (measured 19.5 against 115.5 at CFL 8; block Jacobi's
    count grows ~ CFL^0.8, the Schur one's ~ CFL^0.3)."""
    extra = ["mesh.cells=[16, 16]", "time.cfl=16.0"]
    _, bj = one_step("kelvin_helmholtz", "block_jacobi", extra)
    _, sc = one_step("kelvin_helmholtz", "schur_hypre", extra)
    assert sc["krylov_iterations"] <= 0.5 * bj["krylov_iterations"], (sc, bj)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="PETSc's own LU is serial")
@pytest.mark.parametrize("name, limit", [("kelvin_helmholtz", 10), ("default", 11),
                                         ("field_loop_3d", 3)])
def test_assembled_jacobian_approximation_is_close(name, limit):
    """An exact solve with the assembled P (pressure, Maxwell-stress and hourglass stiffness,
    consistent mass, walls, periodic folds) leaves at most a few Krylov iterations per Newton
    step at CFL 32, where block Jacobi needs hundreds: P is the Jacobian up to what the Krylov
    iteration fixes cheaply. Measured (Krylov iterations per Newton step, flexible GMRES, i.e.
    the true residual down by ksp_rtol = 1e-6): KH 8.7, MHD KH 9.7, tilted 3D field loop 1.5,
    against block Jacobi's 184 / 182 / 19.5. Each limit sits below the nearest wrong model:
    the hourglass rows without their grid-scale filter 12.3 / 12.0 / 7.0, the Maxwell-stress
    rows dropped 8.7 / 14.0 / 1.5, the volume gradients of x^n instead of the moved mesh
    200 / 200 / 1.5."""
    opts = PETSc.Options()
    opts.setValue("flipfem_step_vamg_pc_type", "lu")
    try:
        _, info = one_step(name, "vertex_gamg", ["time.cfl=32.0"])
    finally:
        opts.delValue("flipfem_step_vamg_pc_type")
    per_newton = info["krylov_iterations"] / max(info["snes_iterations"], 1)
    assert per_newton <= limit, info

