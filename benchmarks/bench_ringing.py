"""The ringing (finite-grid) instability: growth of the fluctuation energy vs Mach and theta.

The ``ringing`` scene (uniform flow at 30 degrees, doubly periodic, 4 particles per cell, seeded
with a velocity noise of 1e-6 c_s) at acoustic CFL ``--cfl`` for ``--steps`` steps, for every
Mach number, theta and hourglass coefficient kappa given. For each run: the fluctuation energy
1/2 sum m |u - U|^2 at the end over its seed value, and its exponential rate fitted over the
second half of the run (per unit time, and per step). Writes the table to RESULTS.md.

Usage::

    .venv/bin/python benchmarks/bench_ringing.py [--cells 16] [--steps 2000] [--cfl 1]
        [--mach 0.01,0.1,1] [--theta 0.5,0.6,1] [--kappa 0,3] [--density cell]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.run import diagnostics, simulation


def run(cells, steps, cfl, mach, theta, kappa, density):
    sim = simulation.Simulation(scn.load("ringing", [
        f"mesh.cells=[{cells},{cells}]", f"time.max_steps={steps}", f"time.cfl={cfl}",
        f"initial.mach={mach}", f"solver.theta={theta}", f"solver.hourglass={kappa}",
        f"solver.density={density}"]))
    t, e = [0.0], [diagnostics.fluctuation_energy(sim.store)]
    krylov = 0
    t0 = time.perf_counter()
    while sim.step < steps:
        krylov += sim.advance()["krylov_iterations"]
        if sim.step % max(steps // 40, 1) == 0:
            t.append(sim.t)
            e.append(diagnostics.fluctuation_energy(sim.store))
    wall = time.perf_counter() - t0
    sim.destroy()
    t, e = np.array(t), np.array(e)
    fit = diagnostics.fit_growth(t, e, t[len(t) // 2], t[-1])
    return e[-1] / e[0], fit.rate, fit.rate * t[-1] / steps, krylov / steps, wall


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", type=int, default=16)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--cfl", type=float, default=1.0)
    p.add_argument("--mach", default="0.01,0.1,1")
    p.add_argument("--theta", default="0.5,0.6,1")
    p.add_argument("--kappa", default="0,3")
    p.add_argument("--density", default="cell", choices=("cell", "particle_volume"),
                   help="equation-of-state density (cell: the classical discretisation)")
    a = p.parse_args(argv)
    lines = [*header("Ringing instability"), "",
             f"{a.cells}^2 cells x 4 per cell, {a.steps} steps at acoustic CFL {a.cfl}, "
             f"solver.density = {a.density}; "
             "fluctuation energy at the end / seed, and its rate fitted over the second half.",
             ""]
    rows = []
    for kappa in a.kappa.split(","):
        for mach in a.mach.split(","):
            for theta in a.theta.split(","):
                r = run(a.cells, a.steps, a.cfl, float(mach), float(theta), float(kappa),
                        a.density)
                row = [kappa, mach, theta, f"{r[0]:.3g}", f"{r[1]:+.3g}", f"{r[2]:+.2e}",
                       f"{r[3]:.0f}", f"{r[4]:.0f} s"]
                print(" | ".join(row), flush=True)
                rows.append(row)
    lines += table(["hourglass kappa", "Mach", "theta", "E_end / E_seed", "rate / time",
                    "rate / step", "Krylov / step", "wall"], rows)
    write_section(f"ringing-cfl{a.cfl:g}-{a.density}", lines)


if __name__ == "__main__":
    main()
