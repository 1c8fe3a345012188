"""Magnetic helicity budget of the helical field between perfectly conducting walls.

B = B0 (sin kz, cos kz, 0), B0 = 1e-2, k = 2 pi, at rest between walls at z = 0, 1 (periodic in
x and y, 2 x 2 x n cells of a (2/n) x (2/n) x 1 box, 2 x 2 x 2 particles per cell), hydro +
magnetic + resistive, eta = 1e-2, dt = 0.05, 5 steps, for both ``solver.field_transfer``s and
densities 1 and 1e4 (the heavier fluid barely moves, which separates the resistive identity from
the ideal step's change of H). Per step Delta H of the particles' grid field against
-2 eta dt sum_c V_c B . Pi P J at the midpoint field (flipfem.field.helicity, the part of J the
resistive E = eta P J sees); closure = sum Delta H / sum prediction - 1 and the largest
per-step |closure|; H(0) / (B0^2 V / k) - 1 (the deposit); the ideal step's share alone from
a run with eta = 0 (max |Delta H / H| per step); max |u| at the end.

Usage::

    .venv/bin/python benchmarks/bench_helicity_walls.py [--cells 16,32,64]

Prints a markdown table (recorded by hand in RESULTS.md, "Helicity between walls").
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.run import simulation


def run(n, transfer, rho, eta, steps=5):
    physics = (["physics.eta=0.0", 'physics.terms=["hydro", "magnetic"]'] if eta == 0 else
               [f"physics.eta={eta!r}"])
    sim = simulation.Simulation(scn.load("field_helix", [
        f"mesh.cells=[2, 2, {n}]", f"mesh.size=[{2.0 / n!r}, {2.0 / n!r}, 1.0]",
        "mesh.periodic=[true, true, false]", "time.end=1.0", f"initial.density={rho!r}",
        f"solver.field_transfer={transfer}", *physics]))
    hel = Helicity(sim.lm)
    dt = sim.scene.time.dt
    B0, _ = sim.transfer.magnetic_field(sim.store)
    H0 = h_start = hel.helicity(B0)
    rows = []
    for _ in range(steps):
        sim.advance()
        B1, _ = sim.transfer.magnetic_field(sim.store)
        H1 = hel.helicity(B1)
        rows.append((H1 - H0, -2.0 * eta * dt * hel.conducting_j_dot_b(0.5 * (B0 + B1)), H0))
        B0, H0 = B1, H1
    umax = float(np.abs(sim.store.velocity).max())
    start = h_start / (1e-4 * hel.total_volume / (2.0 * np.pi)) - 1.0
    hel.destroy()
    sim.destroy()
    return np.array(rows), start, umax


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", default="16,32,64")
    args = ap.parse_args()
    cells = [int(c) for c in args.cells.split(",")]
    print("| cells | transfer | density | closure (5 steps) | max per-step closure | H(0) error "
          "| ideal share, eta = 0: max dH/H per step | max abs(u) |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for transfer in ("mass_matrix", "interpolate"):
        for rho in (1.0, 1e4):
            for n in cells:
                r, start, umax = run(n, transfer, rho, 1e-2)
                ideal, _, _ = run(n, transfer, rho, 0.0)
                closure = r[:, 0].sum() / r[:, 1].sum() - 1.0
                step = np.abs(r[:, 0] / r[:, 1] - 1.0).max()
                share = np.abs(ideal[:, 0] / ideal[:, 2]).max()
                print(f"| {n} | {transfer} | {rho:g} | {closure:.3e} | {step:.2e} | "
                      f"{100 * start:+.2f} % | {share:.1e} | {umax:.1e} |", flush=True)


if __name__ == "__main__":
    main()
