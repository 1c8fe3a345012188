"""Linear MHD waves: phase-speed error, damping per period and convergence order vs resolution.

The Athena++ linear-wave test (docs/validation.md) on flipfem's boxes (:mod:`flipfem.run.waves`):
rho = 1, p = 1/gamma (gamma = 5/3), B = (1, sqrt 2, 0.5) along (k, e_perp1, e_perp2), one
exact eigenmode of amplitude |du| = 1e-4 on a quiet lattice start, one period, default solver
settings (theta = 1/2, hourglass 3, particle-volume density, shift 0.3):

* Alfven, 2.5D: k = 2 pi (1/2, 1, 0) in a 2 x 1 x 1/n box of 2n x n x 1 cells, c_A = 1, both
  directions (left and right should give the same error);
* fast and slow, 2D (B_perp2 = 0): c = sqrt(2 +- sqrt 3) = 1.93185, 0.51764;
* Alfven, 3D: k = 2 pi (1/3, 2/3, 2/3) in 3 x 1.5 x 1.5, 2n x n x n cells (coarse).

The time step is a fixed fast-wave Courant number ``--courant`` (c_fast dt / h, h the cell
width), so space and time errors fall together. For each run: the phase speed fitted to the
unwrapped phase of a(t) (every step), its relative error, the amplitude loss per period
1 - exp(rate T) (fitted ln|a| slope) and the mode error |a(T)/a(0) - exp(-i omega T)| (phase
and amplitude together, the analogue of Athena's L1 error norm relative to the amplitude). The
order between successive resolutions is log(e1/e2)/log(cpw2/cpw1); the last column fits all.

A second table (``--steps``) varies the step at fixed resolution (n = ``--steps-n``).

Usage::

    .venv/bin/python benchmarks/bench_waves.py [--n 9,18,36] [--n3d 6,8,12] [--courant 1]
        [--steps 16,32,64,128] [--quick]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.problems import conditions
from flipfem.run import simulation, waves

CASES = [("alfven", "2.5d", "right"), ("alfven", "2.5d", "left"), ("fast", "2d", "right"),
         ("slow", "2d", "right")]


def periods_steps(kind, n, geometry, courant):
    """Steps per period for a fast-wave Courant number: T c_fast / (courant h)."""
    d3 = geometry != "2d"
    B = np.array([1.0, np.sqrt(2.0), 0.5 if d3 else 0.0])[:3 if d3 else 2]
    s = conditions.wave_speeds(1.0, 0.6, B, 5.0 / 3.0)
    lam, h = (1.0, 1.5 / n) if geometry == "3d" else (2.0 / np.sqrt(5.0), 1.0 / n)
    return max(8, round(lam / s[kind] * s["fast"] / (courant * h)))


def run(kind, geometry, direction, n, steps):
    over = [*waves.box(kind, n, geometry, steps), f"initial.direction={direction}"]
    sim = simulation.Simulation(scn.load(f"{kind}_wave", over))
    t0 = time.perf_counter()
    m = waves.measure(sim, kind)
    sim.destroy()
    return m, time.perf_counter() - t0


def orders(cpw, err):
    e = np.abs(np.asarray(err))
    c = np.asarray(cpw)
    pair = [np.log(e[i] / e[i + 1]) / np.log(c[i + 1] / c[i]) for i in range(len(e) - 1)]
    fit = -np.polyfit(np.log(c), np.log(e), 1)[0] if len(e) > 2 else float("nan")
    return pair, fit


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", default="9,18,36", help="resolutions n of the 2D / 2.5D boxes")
    p.add_argument("--n3d", default="6,8,12", help="resolutions n of the 3D box")
    p.add_argument("--courant", type=float, default=1.0)
    p.add_argument("--steps", default="16,32,64,128", help="steps per period, second table")
    p.add_argument("--steps-n", type=int, default=18)
    p.add_argument("--quick", action="store_true", help="tiny sizes, print only")
    a = p.parse_args(argv)
    ns = [4, 6] if a.quick else [int(x) for x in a.n.split(",")]
    n3 = [3] if a.quick else [int(x) for x in a.n3d.split(",")]
    steps_list = [8] if a.quick else [int(x) for x in a.steps.split(",")]
    steps_n = 4 if a.quick else a.steps_n

    rows, summary = [], []
    cases = [*CASES, ("alfven", "3d", "right")]
    for kind, geometry, direction in cases:
        res = []
        for n in (n3 if geometry == "3d" else ns):
            steps = periods_steps(kind, n, geometry, a.courant)
            m, wall = run(kind, geometry, direction, n, steps)
            res.append(m)
            rows.append([f"{kind} {geometry} {direction}", f"{m.cells_per_wavelength:.1f}",
                         str(m.steps), f"{m.speed_exact:+.5f}", f"{m.speed:+.5f}",
                         f"{m.speed_error:+.3e}", f"{m.loss_per_period:.3e}",
                         f"{m.mode_error:.3e}", f"{m.phase_residual:.1e}", f"{wall:.0f}"])
            print(" | ".join(rows[-1]), flush=True)
        if len(res) > 1:
            cpw = [m.cells_per_wavelength for m in res]
            ps, fs = orders(cpw, [m.speed_error for m in res])
            pm, fm = orders(cpw, [m.mode_error for m in res])
            summary.append([f"{kind} {geometry} {direction}", ", ".join(f"{x:.2f}" for x in ps),
                            f"{fs:.2f}", ", ".join(f"{x:.2f}" for x in pm), f"{fm:.2f}"])
            print(" | ".join(summary[-1]), flush=True)

    steps_rows = []
    for kind, geometry, _ in [CASES[0], CASES[2], CASES[3]]:
        for s in steps_list:
            m, wall = run(kind, geometry, "right", steps_n, s)
            d3 = geometry != "2d"
            B = np.array([1.0, np.sqrt(2.0), 0.5 if d3 else 0.0])[:3 if d3 else 2]
            c_fast = conditions.wave_speeds(1.0, 0.6, B, 5.0 / 3.0)["fast"]
            courant = c_fast * (m.times[1] - m.times[0]) * steps_n   # h = 1/n
            steps_rows.append([f"{kind} {geometry}", f"{m.cells_per_wavelength:.1f}", str(s),
                               f"{courant:.2f}", f"{m.speed_error:+.3e}",
                               f"{m.loss_per_period:.3e}", f"{wall:.0f}"])
            print(" | ".join(steps_rows[-1]), flush=True)
    if a.quick:
        return
    lines = [*header("Linear MHD waves (bench_waves.py)"), "",
             f"One period; fast-wave Courant number {a.courant:g} (steps per period below); "
             "amplitude 1e-4; default solver settings (theta = 1/2).", "",
             *table(["wave", "cells/wavelength", "steps", "exact speed", "measured",
                     "speed error", "loss/period", "mode error", "phase rms (rad)", "s"], rows),
             "", "Convergence orders (successive pairs; least-squares fit over all):", "",
             *table(["wave", "speed error: pairs", "fit", "mode error: pairs", "fit"], summary),
             "", f"Time step at n = {steps_n} (one period):", "",
             *table(["wave", "cells/wavelength", "steps/period", "fast Courant", "speed error",
                     "loss/period", "s"], steps_rows)]
    write_section("linear-waves", lines)


if __name__ == "__main__":
    main()
