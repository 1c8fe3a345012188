"""Resistive tearing of a Harris sheet: growth rate against the Lundquist number.

The ``tearing`` scene (B_x = tanh(z), k a = 0.5, beta = 5, sheet held by
``physics.sustain_current``) at each S of ``--lundquist`` (eta = 1/S), on the mesh of
``--set`` overrides (default: the scene's). The seeded eigenmode's B_z Fourier coefficient is
recorded every step; ln|b_k| is fitted over the last ``--window`` fraction of the run, which
lasts ``--efolds`` e-folding times of the linear rate (flipfem.theory.linmhd, the same profile and
walls). Reports the fitted rate, its error against linmhd, the fit residual, the local
exponent d ln(gamma) / d ln(S) between neighbouring S (FKR: -3/5; the exact non-constant-psi
value over 1e3..1e4 at k a = 0.5 is about -0.55), and the cost. Where the measured rate stops
falling with S, the code's own (numerical) resistivity takes over. Writes RESULTS.md.

Usage::

    .venv/bin/python benchmarks/bench_tearing.py [--lundquist 100,1000]
        [--set mesh.cells=[16,128] ...] [--efolds 5] [--window 0.5] [--tag NAME]

The seed must stay linear: the island width 4 sqrt(psi / B0') must stay below the resistive
layer's (~0.085 a at S = 1e3, thinner at larger S) to the end of the run, or the Rutherford
(nonlinear) slow-down lowers the fitted rate. The scene's peak v_z of 1e-4 breaks this already
at S = 1e3 (local rates falling over the run); use ``--set initial.amplitude=1e-7``.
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
from flipfem.run import diagnostics, simulation


def run(S, overrides, efolds, window, dt_efold):
    s = scn.load("tearing", [f"physics.eta={1.0 / S}", *overrides])
    sim = simulation.Simulation(s)
    g = conditions.get("tearing").growth(s.initial.params, conditions.context(s, sim.lm))
    end = efolds / g["rate"]
    dt = min(s.time.dt or np.inf, dt_efold / g["rate"])
    t, a = [0.0], [diagnostics.mode_amplitude(sim.store, g)]
    t0, krylov = time.perf_counter(), 0
    while sim.t < end - 1e-9:
        info = sim.advance(dt_max=min(dt, end - sim.t))
        krylov += info["krylov_iterations"]
        t.append(sim.t)
        a.append(diagnostics.mode_amplitude(sim.store, g))
    wall = time.perf_counter() - t0
    sim.destroy()
    fit = diagnostics.fit_growth(np.array(t), np.array(a), (1.0 - window) * end, end)
    return g["rate"], fit, wall, krylov / max(len(t) - 1, 1), len(t) - 1


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lundquist", default="100,1000")
    p.add_argument("--set", action="append", default=[], help="scene override (repeatable)")
    p.add_argument("--efolds", type=float, default=5.0)
    p.add_argument("--window", type=float, default=0.5)
    p.add_argument("--tag", default="", help="name of a separate RESULTS.md section (runs "
                   "in parallel each write their own)")
    p.add_argument("--dt-efold", type=float, default=0.02,
                   help="largest step as a fraction of the e-folding time")
    a = p.parse_args(argv)
    Ss = [float(x) for x in a.lundquist.split(",")]
    rows, rates = [], []
    for S in Ss:
        ref, fit, wall, kry, steps = run(S, a.set, a.efolds, a.window, a.dt_efold)
        rates.append(fit.rate)
        rows.append([f"{S:g}", f"{ref:.4e}", f"{fit.rate:.4e}", f"{fit.rate / ref - 1:+.2%}",
                     f"{fit.residual:.1e}", f"[{fit.t0:.0f}, {fit.t1:.0f}]", str(steps),
                     f"{kry:.0f}", f"{wall:.0f}"])
        print(" | ".join(rows[-1]), flush=True)
    expo = [f"{np.log(rates[i + 1] / rates[i]) / np.log(Ss[i + 1] / Ss[i]):.3f}"
            for i in range(len(Ss) - 1)]
    lines = [*header("Tearing" + (f", {a.tag}" if a.tag else "")), "",
             f"Overrides: {' '.join(a.set) or '(scene defaults)'}; {a.efolds:g} e-folds, fit "
             f"over the last {a.window:.0%}; local exponents d ln gamma / d ln S: "
             f"{', '.join(expo) or '-'}.", ""]
    lines += table(["S", "linmhd rate", "measured", "error", "fit residual", "window",
                    "steps", "Krylov/step", "wall s"], rows)
    write_section("tearing" + (f" {a.tag}" if a.tag else ""), lines)


if __name__ == "__main__":
    main()
