"""The Newton iteration's initial guess (``solver.predictor``,
:meth:`flipfem.grid.solver.LagrangianStep.predict`): extrapolating the last step's change
starts the iteration closer to u^{n+1}, so fewer Newton steps reach the same absolute
residual, and the answer is the default's to the solver tolerance."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.run import simulation

KH = ["mesh.cells=[16, 16]", "particles.per_cell=[2, 2]", "output.particles=false"]


def newton_counts(predictor, extra=(), steps=4):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz",
                                         [*KH, f'solver.predictor="{predictor}"', *extra]))
    counts = [sim.advance()["snes_iterations"] for _ in range(steps)]
    sim.destroy()
    return counts


def test_the_predictor_saves_newton_steps():
    """KH 16^2 at dt = 0.01 (CFL ~ 0.6) with loose tolerances (ksp_rtol 1e-2, snes_rtol
    1e-3): from u^n every step needs 2 Newton steps (the first one's linear solve leaves
    ~1e-2 of |R(u^n)|); the extrapolated guess starts at ~5e-2 of |R(u^n)| and one Newton step
    reaches 3e-4 of it (measured [2, 1, 1, 1] against [2, 2, 2, 2]). The first step has no
    history and is the default's. Bound: 2 Newton steps saved in the three steps after it."""
    extra = ["time.dt=0.01", "solver.ksp_rtol=1e-2", "solver.snes_rtol=1e-3"]
    base = newton_counts("none", extra)
    pred = newton_counts("extrapolate", extra)
    assert pred[0] == base[0]
    assert sum(pred[1:]) <= sum(base[1:]) - 2, (pred, base)


@pytest.mark.mpi
def test_the_predicted_step_is_the_default_step():
    """KH 16^2 at dt = 0.035 (CFL ~ 2), default tolerances: the fourth step solved from the
    same state from u^n and from the extrapolated guess. Both meet the default's absolute
    threshold max(snes_atol, snes_rtol |R(u^n)|) (the predictor does not loosen the
    stopping test), and the two u^{n+1} agree to 7e-7 of the step's change max |u^{n+1} -
    u^n| (measured; each is within 4e-7 / 6e-7 of a solve to snes_rtol 1e-13). Bound: 1e-5."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [*KH, "time.dt=0.035"]))
    for _ in range(3):
        sim.advance()
    st = sim.step_solver
    grid = sim._to_grid("test")
    st.begin(grid)
    history = st.history
    n = st.n_owned
    u0 = grid.u0[:n].copy()
    R0 = st.residual(u0)
    r0 = np.sqrt(MPI.COMM_WORLD.allreduce(float(np.sum(R0 * R0)), op=MPI.SUM))
    rtol, atol = st._tolerances[:2]
    out = {}
    for predictor in ("extrapolate", "none"):
        st.predictor, st._step_history = predictor, history
        out[predictor] = res = st.solve(0.035)
        assert res.converged
        assert res.residual_norm < max(atol, rtol * r0), (predictor, res.residual_norm)
    sim.destroy()
    change = MPI.COMM_WORLD.allreduce(float(np.abs(out["none"].u1[:n] - u0).max()),
                                      op=MPI.MAX)
    diff = MPI.COMM_WORLD.allreduce(
        float(np.abs(out["extrapolate"].u1[:n] - out["none"].u1[:n]).max()), op=MPI.MAX)
    assert 0.0 < diff <= 1e-5 * change, (diff, change)


def test_a_failed_solve_from_the_prediction_is_solved_again_from_the_step_start():
    """A history that moves the vertices by ~10 cell widths at random extrapolates to a guess
    that inverts cells (SNES stops at its NaN residual): the step is solved again from u^n,
    converges, and is the default's step."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [*KH, "time.dt=0.01"]))
    sim.advance()
    st = sim.step_solver
    grid = sim._to_grid("test")
    st.begin(grid)
    du, dt = st.history
    n = st.n_owned
    wild = np.random.default_rng(1).standard_normal(du.shape) * 10 * (1 / 16) / dt
    st._step_history = (wild, dt)
    st.residual(st.predict(dt))
    tangled = MPI.COMM_WORLD.allreduce(st.tangled_here, op=MPI.LOR)
    rescued = st.solve(dt)
    st.predictor = "none"
    plain = st.solve(dt)
    sim.destroy()
    assert tangled
    assert rescued.converged and plain.converged
    assert rescued.snes_iterations == plain.snes_iterations
    change = float(np.abs(plain.u1[:n] - grid.u0[:n]).max())
    assert float(np.abs(rescued.u1[:n] - plain.u1[:n]).max()) <= 1e-8 * change
