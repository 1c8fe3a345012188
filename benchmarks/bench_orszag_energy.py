"""Energy budget of the Orszag-Tang vortex (scene ``orszag_tang``), step by step.

Each FLIP cycle is split into its three parts and the change of the total energy
E = kinetic + internal + magnetic is summed over the run for each:

    P2G:     E of the grid at the step start (u^n with the consistent mass matrix M,
             1/2 u.M u; cell internal energy; sum V |B|^2 / 2 of the projected field)
             minus E of the particles (sum m u^2 / 2 + m e, and the field energy of their
             re-deposited, projected moments);
    solver:  E of the grid at the end of the implicit Lagrangian step minus at its start
             (theta = 1/2: zero to the solver tolerance);
    G2P:     E of the particles after the FLIP update, the move and the field transfer
             minus E of the grid at the step end.

Usage::

    .venv/bin/python benchmarks/bench_orszag_energy.py [--scene NAME] [key=value ...]

(``--scene`` another scene than ``orszag_tang``, e.g. ``default``; the rest are overrides.)
The cycle is driven here step by step; :meth:`flipfem.run.flip.Transfer.end_step` is called
at each step's end as the driver does, so the field heating (``solver.field_heating``) shows
as the internal energy of G2P.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.grid.solver import grid_energies
from flipfem.run import simulation

KINDS = ("kinetic", "internal", "magnetic")


def particle_energy(sim):
    row = sim.totals()
    return np.array([row[k] for k in KINDS])


def main(overrides):
    name = "orszag_tang"
    if overrides[:1] == ["--scene"]:
        name, overrides = overrides[1], overrides[2:]
    sim = simulation.Simulation(scn.load(name, overrides))
    sc, step = sim.scene, sim.step_solver
    t_end = sc.time.end
    e_start = sim.totals()["total"]
    parts = {"P2G": np.zeros(3), "solver": np.zeros(3), "G2P": np.zeros(3)}
    worst_solver = 0.0
    t0 = time.perf_counter()
    while sim.t < t_end * (1 - 1e-12):
        e_particles = particle_energy(sim)
        grid = sim.transfer.to_grid(sim.store)
        dt = min(sc.time.dt if sc.time.dt is not None else sim.cfl_dt(grid), t_end - sim.t)
        step.begin(grid)
        res = step.solve(dt)
        if not res.converged:
            raise RuntimeError(f"step {sim.step + 1}: SNES reason {res.reason}")
        g0, g1 = grid_energies(step, grid, res)
        sim.transfer.to_particles(sim.store, grid, res)
        sim.transfer.move(sim.store, res, dt)
        if sc.particles.shift > 0.0 and "volume" in sim.store.extra:
            sim.transfer.even_out(sim.store, sc.particles.shift)
        sim.transfer.end_step(sim.store)
        sim.t += dt
        sim.step += 1
        e_after = particle_energy(sim)
        parts["P2G"] += g0 - e_particles
        parts["solver"] += g1 - g0
        parts["G2P"] += e_after - g1
        worst_solver = max(worst_solver, abs(g1.sum() - g0.sum()) / g0.sum())
    e_end = sim.totals()["total"]
    sim.destroy()
    if MPI.COMM_WORLD.rank == 0:
        print(f"{name} {' '.join(overrides)}: {sim.step} steps to t = {sim.t:.4g} in "
              f"{time.perf_counter() - t0:.1f} s; (E_end - E_0) / E_0 = "
              f"{(e_end - e_start) / e_start:+.4e}")
        for k, v in parts.items():
            print(f"  {k:7s} sum of changes / E_0 = {v.sum() / e_start:+.4e}  ("
                  + ", ".join(f"{n} {x / e_start:+.3e}" for n, x in zip(KINDS, v, strict=True))
                  + ")")
        print(f"  largest |solver change| / E in one step: {worst_solver:.2e}")


if __name__ == "__main__":
    main(sys.argv[1:])
