"""Alfven wave over many periods with the two field transfers: where the wave's energy goes.

The 2.5D Alfven wave of bench_waves.py (:func:`flipfem.run.waves.box`: k = 2 pi (1/2, 1, 0) in a
2 x 1 x 1/n box of 2n x n x 1 cells, rho = 1, p = 1/gamma, B0 = (1, sqrt 2, 0.5) along
(k, e_perp1, e_perp2), |du| = 1e-4, 2n steps per period, theta = 1/2) run for ``--periods``
periods with ``solver.field_transfer`` = interpolate and mass_matrix. Per run:

* |a(mT)| / |a(0)|: the velocity mode coefficient (:func:`flipfem.run.diagnostics.wave_coefficient`,
  the particles' velocity projected on the eigenmode) sampled at whole periods m;
* the wave's kinetic energy K(t) / K(0) and magnetic energy W'(t) / W'(0),
  W' = W - |B0|^2 V / 2 (the grid field's energy less the uniform background's);
* the change of the total energy (kinetic + internal + magnetic) and of the internal energy,
  both relative to the wave's energy K(0) + W'(0).

A one-period fit of ln|a| (bench_waves.py's "loss per period") cannot tell a slow exchange
between the wave's kinetic and magnetic energy from damping or gain; this script can.

Usage::

    .venv/bin/python benchmarks/bench_alfven_transfer.py [--n 8,18,36] [--periods 10]
        [--every-period] [--tag NAME]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.run import simulation, waves

B0_SQUARED = 1.0 + 2.0 + 0.25          # |B0|^2 of the wave's background field


def run(n: int, periods: int, field_transfer: str, moments: str = "auto") -> dict:
    over = waves.box("alfven", n, "2.5d", 2 * n)
    period = float(next(o for o in over if o.startswith("time.end=")).split("=")[1])
    sim = simulation.Simulation(scn.load("alfven_wave", [
        *over, f"solver.field_transfer='{field_transfer}'", f"particles.moments='{moments}'"]))
    volume = 2.0 * 1.0 / n
    background = 0.5 * B0_SQUARED * volume
    e0 = sim.totals()
    t0 = time.perf_counter()
    m = waves.measure(sim, "alfven", t_end=periods * period)
    seconds = time.perf_counter() - t0
    e1 = sim.totals()
    sim.destroy()
    at = m.amplitude_at(period * np.arange(periods + 1)).tolist()
    wave0 = e0["kinetic"] + e0["magnetic"] - background
    return {"cpw": m.cells_per_wavelength, "amp": at, "fit_loss": m.loss_per_period,
            "kinetic": e1["kinetic"] / e0["kinetic"],
            "magnetic": (e1["magnetic"] - background) / (e0["magnetic"] - background),
            "total": (e1["total"] - e0["total"]) / wave0,
            "internal": (e1["internal"] - e0["internal"]) / wave0,
            "speed": m.speed_error, "steps": m.steps, "seconds": seconds}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", default="8,18,36", help="cells across the box height")
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="n = 8, 2 periods, print only")
    ap.add_argument("--tag", default="", help="name of a separate RESULTS.md section")
    ap.add_argument("--moments", default="auto", choices=("auto", "cell_centres"),
                    help="particles.moments: B(x_p) V_p (auto: the wave gives no potential) "
                         "or moments whose deposit is B at the cell centres")
    ap.add_argument("--every-period", action="store_true",
                    help="also list |a| at every whole period (the slow beat)")
    a = ap.parse_args()
    ns = [8] if a.quick else [int(x) for x in a.n.split(",")]
    periods = 2 if a.quick else a.periods
    rows, series = [], []
    for n in ns:
        for ft in ("interpolate", "mass_matrix"):
            r = run(n, periods, ft, a.moments)
            series.append(f"- {r['cpw']:.1f} cells, {ft}: "
                          + ", ".join(f"{v:.4f}" for v in r["amp"]))
            half = periods // 2
            rows.append([f"{r['cpw']:.1f}", ft, f"{r['speed']:+.3%}", f"{r['fit_loss']:+.2e}",
                         f"{r['amp'][1]:.6f}", f"{r['amp'][half]:.6f}", f"{r['amp'][-1]:.6f}",
                         f"{r['kinetic'] - 1:+.2e}", f"{r['magnetic'] - 1:+.2e}",
                         f"{r['total']:+.1e}", f"{r['internal']:+.1e}", str(r["steps"]),
                         f"{r['seconds']:.0f}"])
            print(" | ".join(rows[-1]), flush=True)
    if a.quick:
        return
    half = periods // 2
    lines = [*header("Alfven wave over many periods, by field transfer "
                     "(bench_alfven_transfer.py)" + (f", {a.tag}" if a.tag else "")), "",
             f"2.5D Alfven wave (bench_waves.py's box), 2n steps per period, {periods} periods, "
             f"particles.moments = {a.moments}. "
             "fit loss: bench_waves.py's one-fit loss per period 1 - exp(rate T) over the whole "
             "run; amp(m): velocity mode amplitude |a| at period m over its start; dK, dW': "
             "change "
             "of the wave's kinetic and magnetic (less background) energy over the run, "
             "relative; d total, d internal: change over the run relative to the wave's "
             "energy.", "",
             *table(["cells/wl", "transfer", "phase error", "fit loss", "amp(1)",
                     f"amp({half})", f"amp({periods})", "dK", "dW'", "d total",
                     "d internal", "steps", "wall s"], rows)]
    if a.every_period:
        lines += ["", "amp(m) = |a(mT)| / |a(0)| at every whole period m = 0, 1, ...:", "", *series]
    title = "alfven-transfer" + (f" {a.tag}" if a.tag else "")
    write_section(title, lines)


if __name__ == "__main__":
    main()
