"""Kinematic differential rotation against its exact solution: orders of convergence.

The built-in scene ``differential_rotation`` (flipfem/problems/kinematic.py): B(0) = B0 e_z, B0 = 1,
in the box [-0.5, 0.5]^2 x [0, 1] (walls at x, y = +-0.5, periodic along z), prescribed u = Omega0
sin(2 pi z) (1 - r^2 / R^2)^3 e_z x (x - x_c), Omega0 = 1, R = 0.45, n^3 cells, 2^3 particles per
cell, dt = 0.05 to t = 0.2 (4 steps). Exact: B_phi = r B0 t d_z Omega. Per run: field_error = ||B -
<B_ex>|| / ||<B_ex> - B0 e_z|| (cell L2, <.> exact cell averages), the relative error of the rms
parallel current rms(J . B) against the exact B0^2 Omega0 t k sqrt(6 pi R^2 / (35 Lx Ly)), the
identities int J . B = 0, H = int A . B = 0 and int B . omega = 0 (relative to rms(J . B) V, rms(A .
B) V and B0 rms(omega) V), and the time per step (wall and process CPU). Variants: the default
(mass-matrix field transfer, grid velocity at the time-centred position); solver.field_transfer =
interpolate; the grid velocity at the step's start (u(x_v, t^n)); and a time-step study at n = 16
(dt = 0.1, 0.05, 0.025 to t = 0.4) for the time order.

Usage::

    .venv/bin/python benchmarks/bench_kinematic.py [--cells 8,12,16,24] [--write]

Prints markdown tables; --write replaces the generated section of RESULTS.md
("Kinematic differential rotation").
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.run import simulation


def run(n, end=0.2, dt=0.05, overrides=(), centring="midpoint"):
    sim = simulation.Simulation(scn.load("differential_rotation", [
        f"mesh.cells=[{n}, {n}, {n}]", f"time.end={end!r}", f"time.dt={dt!r}", *overrides]))
    sim.kinematic.centring = centring
    c0, t0 = time.process_time(), time.perf_counter()
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    row = sim.totals()
    B, _ = sim.transfer.magnetic_field(sim.store)
    hel = Helicity(sim.lm)
    A = hel.vector_potential(B)
    ab = np.sum(B * A[sim.lm.cell_dofs].mean(axis=1), axis=1)
    V = sim.transfer.volume0
    vol = V.sum()
    out = {"n": n, "steps": sim.step, "field_error": row["field_error"],
           "jb_error": row["parallel_current_rms"] / row["parallel_current_exact"] - 1.0,
           "jb_rel": abs(row["j_dot_b"]) / (row["parallel_current_rms"] * vol),
           "h_rel": abs(row["helicity"]) / (np.sqrt(np.sum(V * ab**2) / vol) * vol),
           "bw_rel": abs(row["b_dot_omega"]) / (row["vorticity_rms"] * vol),
           "wall": wall / sim.step, "cpu": cpu / sim.step}
    hel.destroy()
    sim.destroy()
    return out


def orders(rows, key, h):
    e = np.array([abs(r[key]) for r in rows])
    return np.log(e[1:] / e[:-1]) / np.log(h[1:] / h[:-1])


def table(title, rows, h):
    fe, je = orders(rows, "field_error", h), orders(rows, "jb_error", h)
    lines = [f"**{title}**", "",
             "| cells | steps | field_error | order | rms(J.B) error | order | "
             "|int J.B| rel | |H| rel | |int B.w| rel | wall s/step | cpu s/step |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        o1 = f"{fe[i - 1]:.2f}" if i else "-"
        o2 = f"{je[i - 1]:.2f}" if i else "-"
        lines.append(f"| {r['n']}^3 | {r['steps']} | {r['field_error']:.4g} | {o1} | "
                     f"{r['jb_error']:+.4g} | {o2} | {r['jb_rel']:.1e} | {r['h_rel']:.1e} | "
                     f"{r['bw_rel']:.1e} | {r['wall']:.3g} | {r['cpu']:.3g} |")
    return [*lines, ""]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", default="8,12,16,24")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    from _report import header, write_section

    ns = [int(c) for c in args.cells.split(",")]
    h = 1.0 / np.array(ns, dtype=float)
    lines = [*header("Kinematic differential rotation (bench_kinematic.py)"), ""]
    run(ns[0], end=0.05)    # warm-up (numba)
    for title, over, cen in (
            ("default: mass-matrix field transfer, time-centred grid velocity", (), "midpoint"),
            ("solver.field_transfer = interpolate", ("solver.field_transfer=interpolate",),
             "midpoint"),
            ("grid velocity at the step's start, u(x_v, t^n)", (), "start")):
        rows = [run(n, overrides=over, centring=cen) for n in ns]
        lines += table(title, rows, h)
        print("\n".join(lines[-len(rows) - 5:]), flush=True)
    # time order: n = 16, t = 0.4
    trows = []
    for dt in (0.1, 0.05, 0.025):
        for cen in ("midpoint", "start"):
            r = run(16, end=0.4, dt=dt, centring=cen)
            trows.append((dt, cen, r["field_error"]))
    lines += ["**time step at 16^3, t = 0.4 (field_error)**", "",
              "| dt | time-centred | at the start |", "|---|---|---|"]
    for dt in (0.1, 0.05, 0.025):
        a = next(e for d, c, e in trows if d == dt and c == "midpoint")
        b = next(e for d, c, e in trows if d == dt and c == "start")
        lines.append(f"| {dt:g} | {a:.5g} | {b:.5g} |")
    lines.append("")
    print("\n".join(lines[-6:]), flush=True)
    if args.write:
        write_section("kinematic", lines)


if __name__ == "__main__":
    main()
