"""The two G2P transfers of the magnetization change (``solver.field_transfer``), measured.

(a) Resistive decay of a sinusoidal field (``field_sine_decay.toml`` beside this script: B_x =
    B0 sin(k z), k = 2 pi, eta = 1e-2, hydro + magnetic + resistive, periodic 4 x n box of
    n cells per wavelength, 2 x 2 particles per cell, dt = 0.01 to t = 1). The field energy
    decays as W0 exp(-2 eta k^2 t); the rate is the least-squares slope of log W over all
    steps (W from Simulation.totals()["magnetic"], the particles' re-deposited and projected
    field), and the whole-cycle total-energy drift is (E(1) - E(0)) / W0, E = kinetic +
    internal + magnetic from the particles (the grid step alone conserves it to ~1e-13, Joule
    heat = field energy lost).
(b) MHD Kelvin-Helmholtz, the default scene (24 x 48 cells, 3 x 3 per cell, dt = 0.02,
    theta = 1/2; the mass matrix at each CG tolerance of ``--kh-rtols``): total-energy drift
    (E - E0) / E0 and / W0 after ``--kh-steps`` (200) steps,
    whole cycle (transfers, relocation, shifting included).
(c) Cost: median process-CPU ms per step of each run (the first step left out; on a shared
    machine the better one-core figure than wall time), and of the part spent in the field G2P
    (Transfer._moments_to_particles); the mass matrix's CG iterations per step.

Writes its section of RESULTS.md.

Usage::

    .venv/bin/python benchmarks/bench_field_transfer.py [--cells 16,32,64] [--kh-steps 200]
    .venv/bin/python benchmarks/bench_field_transfer.py --quick     # smoke check, prints only
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from _report import header, load_average, table, write_section

from flipfem import scene as scn
from flipfem.run import simulation

HERE = Path(__file__).resolve().parent
TRANSFERS = ("interpolate", "mass_matrix")


def _timed(sim):
    """Wrap the field G2P of ``sim`` to accumulate its CPU time in sim.field_seconds."""
    tr = sim.transfer
    inner = tr._moments_to_particles
    sim.field_seconds = 0.0

    def wrapped(*args):
        t0 = time.process_time()
        inner(*args)
        sim.field_seconds += time.process_time() - t0
    tr._moments_to_particles = wrapped
    return sim


def _per_step(cpu):
    """Median CPU ms per step and of its field G2P, the first step (numba, setup) left out."""
    w = np.array(cpu[1:] if len(cpu) > 1 else cpu)
    return 1e3 * np.median(w[:, 0]), 1e3 * np.median(w[:, 1])


def decay(n: int, transfer: str, end: float = 1.0, dt: float = 0.01) -> dict:
    s = scn.load(str(HERE / "field_sine_decay.toml"),
                 [f"mesh.cells=[4, {n}]", f"mesh.size=[{4 / n}, 1.0]", f"time.dt={dt}",
                  f"time.end={end}", f"solver.field_transfer={transfer}"])
    sim = _timed(simulation.Simulation(s))
    r = sim.totals()
    ts, ws, e0, divb, its, cpu = [0.0], [r["magnetic"]], r["total"], [r["divb"]], [], []
    while sim.t < end - 1e-9:
        t0, f0 = time.process_time(), sim.field_seconds
        info = sim.advance(dt_max=end - sim.t)
        cpu.append((time.process_time() - t0, sim.field_seconds - f0))
        its.append(info.get("field_iterations", 0))
        r = sim.totals()
        ts.append(sim.t)
        ws.append(r["magnetic"])
        divb.append(r["divb"])
    step_ms, field_ms = _per_step(cpu)
    k = 2.0 * np.pi
    rate = -np.polyfit(ts, np.log(ws), 1)[0] / (2.0 * k * k)   # eta measured
    out = {"n": n, "transfer": transfer, "eta_rel": rate / s.physics.eta - 1.0,
           "drift": (r["total"] - e0) / ws[0], "divb": max(divb), "its": np.mean(its),
           "ms": step_ms, "field_ms": field_ms, "steps": sim.step}
    sim.destroy()
    return out


def kh(transfer: str, steps: int, cells=None, rtol=None) -> dict:
    over = [f"solver.field_transfer={transfer}", "solver.theta=0.5", "time.end=1e9"]
    if rtol is not None:
        over.append(f"solver.field_transfer_rtol={rtol}")
    if cells:
        over.append(f"mesh.cells={cells}")
    s = scn.load("default", over)
    sim = _timed(simulation.Simulation(s))
    r = sim.totals()
    e0, w0, its, cpu = r["total"], r["magnetic"], [], []
    for _ in range(steps):
        t0, f0 = time.process_time(), sim.field_seconds
        info = sim.advance()
        cpu.append((time.process_time() - t0, sim.field_seconds - f0))
        its.append(info.get("field_iterations", 0))
    step_ms, field_ms = _per_step(cpu)
    r = sim.totals()
    out = {"transfer": transfer, "steps": sim.step, "t": sim.t,
           "drift_E": (r["total"] - e0) / e0, "drift_W": (r["total"] - e0) / w0,
           "W_ratio": r["magnetic"] / w0, "its": np.mean(its), "its_max": max(its),
           "ms": step_ms, "field_ms": field_ms}
    sim.destroy()
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="16,32,64", help="cells per wavelength of (a)")
    p.add_argument("--kh-steps", type=int, default=200)
    p.add_argument("--kh-rtols", default="1e-12,1e-10,1e-8",
                   help="solver.field_transfer_rtol values of the mass-matrix runs of (b)")
    p.add_argument("--quick", action="store_true", help="tiny sizes, print only")
    a = p.parse_args(argv)
    head = header("Field transfer: interpolation against the cell mass matrix "
                  "(bench_field_transfer.py)")
    cells = [8] if a.quick else [int(c) for c in a.cells.split(",")]
    end = 0.1 if a.quick else 1.0
    rows_a = []
    for n in cells:
        for tr in TRANSFERS:
            r = decay(n, tr, end=end)
            rows_a.append([str(n), tr, f"{100 * r['eta_rel']:+.3f} %",
                           f"{100 * r['drift']:+.4f} %", f"{r['divb']:.1e}", f"{r['its']:.1f}",
                           f"{r['ms']:.1f}", f"{r['field_ms']:.2f}"])
            print(" | ".join(rows_a[-1]), flush=True)
    rows_b = []
    variants = [("interpolate", None)] + [("mass_matrix", float(x))
                                          for x in a.kh_rtols.split(",")]
    for tr, rtol in variants:
        r = kh(tr, 3 if a.quick else a.kh_steps, "[8, 16]" if a.quick else None, rtol)
        name = tr if rtol is None else f"{tr}, rtol {rtol:g}"
        rows_b.append([name, str(r["steps"]), f"{r['t']:.2f}", f"{r['drift_E']:+.3e}",
                       f"{r['drift_W']:+.3e}", f"{r['W_ratio']:.4f}",
                       f"{r['its']:.1f} ({r['its_max']})", f"{r['ms']:.0f}",
                       f"{r['field_ms']:.1f}"])
        print(" | ".join(rows_b[-1]), flush=True)
    if a.quick:
        return
    lines = [*head, "",
             "(a) Resistive decay of B_x = B0 sin(2 pi z), eta = 1e-2 (field_sine_decay.toml), "
             "4 x n periodic cells, 2 x 2 particles per cell, dt = 0.01, t = 0..1. eta error: "
             "the fitted decay rate of W (least squares of log W over all steps, / 2 k^2) "
             "against eta. Energy drift: (E(1) - E(0)) / W0, whole cycle. div B: the largest "
             "relative discrete divergence. CG: mass-matrix iterations per step (the default "
             "solver.field_transfer_rtol = 1e-10, Jacobi, from y = dM). ms/step: median CPU "
             "time of the steps after the first, whole step; field ms: the field G2P alone.",
             "",
             *table(["n", "transfer", "eta error", "energy drift / W0", "max div B", "CG its",
                     "CPU ms/step", "field ms/step"], rows_a), "",
             f"(b) MHD Kelvin-Helmholtz, the `default` scene (24 x 48, 3 x 3 per cell, dt 0.02, "
             f"theta = 1/2), {a.kh_steps} steps, whole cycle. E = kinetic + internal + magnetic "
             "from the particles; W0 the initial field energy.", "",
             *table(["transfer", "steps", "t", "(E - E0) / E0", "(E - E0) / W0", "W / W0",
                     "CG its/step (max)", "CPU ms/step", "field ms/step"], rows_b), "",
             f"- load average at end: {load_average()}"]
    write_section("field-transfer", lines)


if __name__ == "__main__":
    main()
