"""Confined eddy: kinetic energy kept over time by FLIP and PIC, and where the density noise is.

The ``confined_eddy`` scene (32^2 x 16 per cell, dt = 0.01, Mach 0.077) to ``--end`` for each
variant (``--variants``: semicolon-separated variants, each a shell-quoted list of ``--set``
overrides, "" the defaults).
Every ``--every`` time units: E_k / E_k(0), and the rms relative deviation of the cell density
from its mean in the wall cells and in the interior (the exact flow is incompressible up to
O(Mach^2) = 6e-3; with ``solver.density = "particle_volume"``, the default, the pressure sees
m_c / V*_c instead, so m_c / V_c is then the particle arrangement's noise, not a pressure
error). A run
whose solve fails is reported with the time of the failure.
Writes the table to RESULTS.md.

Usage::

    .venv/bin/python benchmarks/bench_eddy.py [--end 2] [--every 0.5]
        [--variants ';particles.shift=0;solver.density=cell;solver.flip=0']
"""

from __future__ import annotations

import argparse
import os
import shlex
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.run import simulation


def density_noise(sim):
    g = sim.transfer.to_grid(sim.store)
    rho = g.cell_mass / g.volume0
    dev = rho / rho.mean() - 1.0
    wall = np.any(sim.lm.neighbours < 0, axis=1)
    return np.sqrt(np.mean(dev[wall] ** 2)), np.sqrt(np.mean(dev[~wall] ** 2))


def run(overrides, end, every):
    sim = simulation.Simulation(scn.load("confined_eddy", [*overrides, f"time.end={end}"]))
    k0 = sim.totals()["kinetic"]
    rows, t0, failed = [], time.perf_counter(), None
    mark = every
    while sim.t < end - 1e-9:
        try:
            sim.advance()
        except simulation.SolverFailure:
            failed = sim.t
            break
        if sim.t >= mark - 1e-9:
            wall, inner = density_noise(sim)
            rows.append((sim.t, sim.totals()["kinetic"] / k0, wall, inner))
            mark += every
    sim.destroy()
    return rows, failed, time.perf_counter() - t0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--end", type=float, default=2.0)
    p.add_argument("--every", type=float, default=0.5)
    p.add_argument("--variants",
                   default=";particles.shift=0;solver.density=cell;"
                           "solver.flip=0 solver.mass_matrix=lumped")
    a = p.parse_args(argv)
    lines = [*header("Confined eddy"), "",
             "E_k / E_k(0); rms relative density deviation in the wall cells / interior.", ""]
    out = []
    for v in a.variants.split(";"):
        overrides = shlex.split(v)
        rows, failed, wall = run(overrides, a.end, a.every)
        name = ", ".join(overrides) or "defaults (FLIP, particle volume, shift 0.3, hourglass 3)"
        for t, ek, dw, di in rows:
            out.append([name, f"{t:.2f}", f"{ek:.5f}", f"{dw:.2e}", f"{di:.2e}"])
            print(" | ".join(out[-1]), flush=True)
        if failed is not None:
            out.append([name, f"{failed:.2f}", "solve failed", "", ""])
            print(" | ".join(out[-1]), flush=True)
        print(f"{name}: {wall:.0f} s", flush=True)
    lines += table(["variant", "t", "E_k / E_k(0)", "density rms, wall cells", "interior"], out)
    write_section("confined-eddy", lines)


if __name__ == "__main__":
    main()
