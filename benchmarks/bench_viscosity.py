"""Artificial viscosity: the scalar q against the tensor stress (``solver.viscosity_form``).

Runs each shock problem of :mod:`flipfem.run.shocks` with the scene's viscosity coefficients
(c1 = 0, c2 = 0.5 in sod, noh_planar, saltzman and orszag_tang; the cylindrical ``noh`` scene
has none, so both forms get c2 = 0.5 there) once with ``solver.viscosity_form = "scalar"`` and
once with ``"tensor"`` (flipfem/grid/physics/pressure.py), and for Sod 200 and Noh 50^2 the
tensor form again without its preconditioner row (``Pressure.tensor_pc = False``, to measure
that row; Sod 200 also with c1 = 0.5, c2 = 1, where the row is larger), and every problem but
Orszag-Tang with mu and the compression switch lagged at u^n (``Pressure.tensor_lag``):
Sod 100 / 200 / 400 (L1 density, plateau, shock position), Noh's planar problem (n x 2)
and Saltzman's piston (n x n/10, skew 1: the rows' shock spread and the worst plateau
cell), Noh's cylindrical implosion n^2 (plateau, the axis density: wall heating, the shock
radius), Orszag-Tang n^2 (L1 density against Athena++, benchmarks/bench_orszag_tang.py); with
the steps, Newton and Krylov iterations per step and CPU / wall seconds of each run. One run at
a time, in one process. Writes the RESULTS.md section "Artificial viscosity: scalar against
tensor" (``--results`` another file).

Usage::

    .venv/bin/python benchmarks/bench_viscosity.py [--sod 100,200,400] [--planar 100]
        [--saltzman 100] [--noh 50] [--ot 64] [--results benchmarks/RESULTS.md]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import RESULTS, header, table, write_section

from flipfem.grid.physics.pressure import Pressure
from flipfem.run import shocks, simulation

SECTION = "Artificial viscosity: scalar against tensor"
FORMS = {"scalar": ('solver.viscosity_form="scalar"',),
         "tensor": ('solver.viscosity_form="tensor"',),
         "tensor, no pc row": ('solver.viscosity_form="tensor"',),
         "tensor, lagged": ('solver.viscosity_form="tensor"',)}
#: Sod 200 again with a linear term, where the preconditioner row is larger
LINEAR = ("solver.viscosity_linear=0.5", "solver.viscosity_quadratic=1.0")


class Counter:
    """Newton and Krylov iterations of every Simulation.advance while installed."""

    def __init__(self):
        self.newton = self.krylov = self.steps = 0
        self._orig = simulation.Simulation.advance
        counter = self

        def advance(sim, *a, **k):
            out = counter._orig(sim, *a, **k)
            counter.newton += out["snes_iterations"]
            counter.krylov += out["krylov_iterations"]
            counter.steps += 1
            return out

        simulation.Simulation.advance = advance

    def close(self):
        simulation.Simulation.advance = self._orig


def measured(fn, form):
    """fn() under ``form`` (the preconditioner row off for "no pc row", mu at u^n for
    "lagged"), its iterations and CPU / wall seconds."""
    Pressure.tensor_pc = form != "tensor, no pc row"
    Pressure.tensor_lag = form == "tensor, lagged"
    c = Counter()
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        res = fn()
    finally:
        c.close()
        Pressure.tensor_pc, Pressure.tensor_lag = True, False
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    it = (f"{c.steps}", f"{c.newton / max(c.steps, 1):.2f}", f"{c.krylov / max(c.steps, 1):.1f}",
          f"{cpu:.1f} / {wall:.1f}")
    return res, it


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sod", default="100,200,400")
    ap.add_argument("--planar", default="100")
    ap.add_argument("--saltzman", default="100")
    ap.add_argument("--noh", default="50")
    ap.add_argument("--ot", default="64")
    ap.add_argument("--results", default=str(RESULTS))
    a = ap.parse_args(argv)
    ints = lambda s: [int(x) for x in s.split(",") if x]   # noqa: E731
    lines = header(SECTION)
    tubes, planar, noh, ot = [], [], [], []
    for n in ints(a.sod):
        for form in FORMS:
            if form == "tensor, no pc row" and n != 200:
                continue
            for label, coef in ((f"Sod {n}", ()), (f"Sod {n}, c1 = 0.5, c2 = 1", LINEAR)):
                if coef and n != 200:
                    continue
                r, it = measured(lambda n=n, form=form, coef=coef: shocks.run_tube(
                    shocks.SOD, n, extra=(*FORMS[form], *coef)), form)
                tubes.append([label, form, f"{r.l1_density:.3e}",
                              f"{100 * r.plateau_error:+.2f} %",
                              f"{100 * r.plateau_worst:.2f} %", f"{r.shock_error_cells:+.2f}",
                              f"{r.energy_drift:+.1e}", *it])
                print(tubes[-1], flush=True)
    for kind, cells in (("planar Noh", ints(a.planar)), ("Saltzman", ints(a.saltzman))):
        for n in cells:
            for form in ("scalar", "tensor", "tensor, lagged"):
                if kind == "planar Noh":
                    fn = lambda n=n, form=form: shocks.run_noh_planar(  # noqa: E731
                        n, extra=FORMS[form])
                    label = f"planar Noh {n} x 2"
                else:
                    fn = lambda n=n, form=form: shocks.run_saltzman(  # noqa: E731
                        n, extra=FORMS[form])
                    label = f"Saltzman {n} x {max(n // 10, 1)}"
                r, it = measured(fn, form)
                planar.append([label, form, f"{100 * r.plateau:+.2f} %",
                               f"{100 * r.plateau_worst:.1f} %", f"{r.wall_density:.3f}",
                               f"{r.shock_error_cells:+.2f}", f"{r.shock_spread_cells:.2f}",
                               f"{r.velocity_y:.1e}", f"{r.energy_drift:+.1e}", *it])
                print(planar[-1], flush=True)
    for n in ints(a.noh):
        for form in FORMS:
            r, it = measured(lambda n=n, form=form: shocks.run_noh(
                n, extra=(*FORMS[form], "solver.viscosity_quadratic=0.5")), form)
            noh.append([f"Noh {n}^2", form, f"{100 * r.plateau:+.2f} %",
                        f"{100 * r.plateau_worst:.1f} %", f"{r.axis_density:.3f}",
                        f"{r.shock_radius:.3f}", f"{r.energy_drift:+.1e}", *it])
            print(noh[-1], flush=True)
    if ints(a.ot):
        import bench_orszag_tang as bot

        ref = np.load(bot.REFERENCE)
        for n in ints(a.ot):
            for form in ("scalar", "tensor"):
                r, it = measured(lambda n=n, form=form: bot.run(n, FORMS[form]), form)
                rref = ref[f"rho_{n}"]
                err = float(np.mean(np.abs(r["rho"] - rref)) / np.mean(rref))
                e0, e1 = r["e0"], r["e1"]
                ot.append([f"Orszag-Tang {n}^2", form, f"{100 * err:.2f} %",
                           f"{100 * (e1['kinetic'] / float(ref['kinetic']) - 1):+.1f} %",
                           f"{(e1['total'] - e0['total']) / e0['total']:+.2e}",
                           str(r["max_shocked"]), *it])
                print(ot[-1], flush=True)
    it_head = ["steps", "Newton / step", "Krylov / step", "CPU / wall s"]
    lines += ["", "Each problem with the scalar q and with the tensor stress "
              "(solver.viscosity_form), the scene's coefficients c1 = 0, c2 = 0.5 (cylindrical "
              "Noh: c2 = 0.5 set for both); \"no pc row\": the tensor form without its "
              "theta dt (mu + mu' x) / V row in the preconditioner; \"lagged\": mu and the "
              "compression switch from u^n (Pressure.tensor_lag), the stress linear in u. "
              "Iterations per step over the run."]
    parts = (
        (tubes, "Sod (n x 2 cells, 4 x 4 particles per cell, CFL 0.5): L1 density, post-shock "
                "plateau (mean, worst cell), shock position in cells, energy drift.",
         ["L1", "plateau", "worst", "shock", "dE / E"]),
        (planar, "Planar Noh and Saltzman's piston (skew 1) at t = 0.6: plateau density / 4 - 1 "
                 "(mean, worst cell), the wall column / 4 (wall heating), the rows' mean shock "
                 "position and spread in cells, the largest |v| / U.",
         ["plateau", "worst", "wall", "shock", "spread", "|v| / U", "dE / E"]),
        (noh, "Cylindrical Noh at t = 0.6: plateau (mean, worst radial bin), the axis cells' "
              "density / 16 (wall heating), the shock radius / exact.",
         ["plateau", "worst", "axis", "radius", "dE / E"]),
        (ot, "Orszag-Tang at t = 0.5 against Athena++ 512^2 averaged onto n^2: L1 density, "
             "kinetic energy against the reference's, total energy drift, the most shocked "
             "cells in a step.", ["L1", "kinetic", "dE / E", "shocked"]))
    for rows, caption, head in parts:
        if rows:
            lines += ["", caption, ""]
            lines += table(["case", "form", *head, *it_head], rows)
    write_section(SECTION, lines, Path(a.results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
