"""Galilean invariance of the nonlinear MHD Kelvin-Helmholtz layer: peak magnetic energy with
and without a boost of the frame.

The default scene (tanh layer V0 = 1, a = 0.05, B_x = 0.2: Alfven Mach 5, sonic Mach 0.5,
one wavelength k a = 0.4446, walls at |z| = 10 a) seeded at ``--amplitude`` so that the
layer rolls up within the run; the vortex winds up the field, whose energy rises to a peak
and falls as the wound field reconnects. The same run with the whole fluid moving at
``--boost`` V0 along the layer (``initial.boost``; fixed dt, so the boosted flow crosses
several cells per step) must give the same history in a Galilean-invariant method. Athena++
(on these machines) loses 7-14 % of the peak magnetic energy when the frame is boosted.

Per run: the peak of the grid magnetic energy W(t) over W(0), the time of the peak, the final
W over W(0), and the largest difference of W(t)/W(0) between the boosted and the rest-frame
run relative to the rest frame's peak growth; and a PNG of W(t)/W(0) for both frames.

Usage::

    .venv/bin/python benchmarks/bench_kh_boost.py [--cells 24x48,48x96] [--boost 5]
        [--end 6] [--amplitude 1e-2] [--set solver.field_transfer=mass_matrix --tag NAME]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.run import simulation


def run(cells, boost, end, amplitude, dt, extra=()):
    sim = simulation.Simulation(scn.load("default", [
        f"mesh.cells=[{cells[0]}, {cells[1]}]", f"initial.boost={boost!r}",
        f"initial.amplitude={amplitude!r}", f"time.end={end!r}", f"time.dt={dt!r}", *extra]))
    t0 = time.perf_counter()
    tr = sim.transfer
    tr.to_grid(sim.store)
    times, w = [0.0], [tr.magnetic_energy]
    e0 = sim.totals()["total"]
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
        tr.to_grid(sim.store)
        times.append(sim.t)
        w.append(tr.magnetic_energy)
    drift = sim.totals()["total"] / e0 - 1.0
    sim.destroy()
    return np.array(times), np.array(w) / w[0], drift, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", default="24x48,48x96")
    ap.add_argument("--boost", type=float, default=5.0, help="in units of V0")
    ap.add_argument("--end", type=float, default=6.0)
    ap.add_argument("--amplitude", type=float, default=1e-2)
    ap.add_argument("--dt", type=float, default=0.02, help="at the first --cells; halved with h")
    ap.add_argument("--quick", action="store_true", help="24x48 to t = 1, print only")
    ap.add_argument("--set", action="append", default=[], help="scene override (repeatable)")
    ap.add_argument("--tag", default="", help="name of a separate RESULTS.md section")
    a = ap.parse_args()
    grids = [tuple(int(v) for v in c.split("x")) for c in a.cells.split(",")]
    if a.quick:
        grids, a.end = grids[:1], 1.0
    rows, curves = [], {}
    for cells in grids:
        dt = a.dt * grids[0][0] / cells[0]
        res = {}
        for boost in (0.0, a.boost):
            t, w, drift, wall = run(cells, boost, a.end, a.amplitude, dt, a.set)
            res[boost] = (t, w)
            curves[cells, boost] = (t, w)
            i = int(np.argmax(w))
            rows.append([f"{cells[0]} x {cells[1]}", f"{boost:g}", f"{dt:g}", f"{w[i]:.5f}",
                         f"{t[i]:.2f}", f"{w[-1]:.5f}", f"{drift:+.1e}", f"{wall:.0f}"])
            print(" | ".join(rows[-1]), flush=True)
        w0, w1 = res[0.0][1], res[a.boost][1]
        peak0, peak1 = w0.max(), w1.max()
        rows[-1].append(f"{peak1 / peak0 - 1:+.2e}")
        rows[-1].append(f"{np.abs(w1 - w0).max() / (peak0 - 1.0):.2e}")
        rows[-2] += ["", ""]
    if a.quick:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for (cells, boost), (t, w) in curves.items():
        ax.plot(t, w, "-" if boost == 0 else "--",
                label=f"{cells[0]}x{cells[1]}, boost {boost:g} V0")
    ax.set_xlabel("t (code units; the layer time a / V0 is 0.05)")
    ax.set_ylabel("magnetic energy W(t) / W(0)")
    ax.legend()
    fig.tight_layout()
    png = Path(__file__).parent / ("kh_boost.png" if not a.tag else f"kh_boost_{a.tag}.png")
    fig.savefig(png, dpi=120)
    lines = [*header("MHD Kelvin-Helmholtz, peak magnetic energy with a boosted frame "
                     "(bench_kh_boost.py)"), "",
             f"Default scene (Alfven Mach 5, sonic Mach 0.5), seed {a.amplitude:g}, to "
             f"t = {a.end:g}, boost {a.boost:g} V0 along the layer, overrides {a.set}; W: grid "
             "magnetic energy "
             "(projected field of the particles' moments). peak change: boosted peak over the "
             "rest frame's - 1; max dW: largest |W_boost(t) - W_rest(t)| / (peak - W(0)) "
             "over the run. Plot: benchmarks/kh_boost.png. Athena++ on these machines: 7-14 % "
             "loss of the peak when boosted.", "",
             *table(["cells", "boost", "dt", "peak W/W0", "t peak", "final W/W0",
                     "energy drift", "wall s", "peak change", "max dW"], rows)]
    write_section("kh-boost" + (f" {a.tag}" if a.tag else ""), lines)


if __name__ == "__main__":
    main()
