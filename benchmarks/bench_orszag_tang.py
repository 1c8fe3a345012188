"""Orszag-Tang at t = 0.5 against Athena++'s 512^2 solution (benchmarks/data/README.md).

Runs the ``orszag_tang`` scene at n x n cells (2 x 2 particles per cell, the scene's CFL) with
the defaults, with the field heating in every step (``solver.field_heating = "always"``) and
with the shock sensor and the heating off (as before both), and reports the
relative L1 density error mean |rho - rho_ref| / mean rho_ref against the reference averaged
onto n^2 cells (Athena++ itself at 128^2: 2.46 %), the kinetic and magnetic energies against
the reference's, the total energy drift over the run, the steps, Newton and Krylov iterations,
and CPU seconds. The density is the particles' cell deposit m_c / V_c in logical order (axis 0
x, as the reference). Writes RESULTS.md "Orszag-Tang against Athena++" and, with ``--plot``,
docs/orszag_tang.png (a row per n: the runs beside the reference).

Usage::

    .venv/bin/python benchmarks/bench_orszag_tang.py [--cells 128] [--variants defaults,off]
    .venv/bin/python benchmarks/bench_orszag_tang.py --cells 128:defaults,off 256:defaults
    # the step preconditioner's consistent-mass smoothing, in one process, its own section
    .venv/bin/python benchmarks/bench_orszag_tang.py --variants defaults,mass_jacobi,\
        mass_jacobi2 --tag "mass smoothing"

A variant's entries are scene overrides, or PETSc options (``-name=value``) set for its run
only.
"""

from __future__ import annotations

import argparse
import os
import textwrap
import time
from pathlib import Path

if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section
from mpi4py import MPI
from petsc4py import PETSc

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.run import simulation

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "data" / "orszag_tang_athena_t0.5.npz"
VARIANTS = {"defaults": (), "always": ("solver.field_heating=always",),
            "off": ("solver.shock_compression=0", "solver.field_heating=never"),
            "no_viscosity": ("solver.viscosity_quadratic=0",),
            "linear_viscosity": ("solver.viscosity_linear=0.5", "solver.viscosity_quadratic=1"),
            "interpolate": ("solver.field_transfer=interpolate",),
            "scaled": ("solver.shock_volumes=scaled",),
            "control_3x3": ("particles.per_cell=[3, 3]", "control.enabled=true"),
            "no_mass_sweeps": ("solver.mass_sweeps=0",),
            "mass_jacobi": ("-flipfem_step_mass_sweeps=1",),
            "mass_jacobi2": ("-flipfem_step_mass_sweeps=2",),
            "pc_lag": ("-flipfem_step_pc_lag=true",)}
LABEL = {"defaults": "defaults (shock sensor, viscosity c2 = 0.5, heating in shocked steps, "
                     "field transfer flux)",
         "always": "heating in every step",
         "off": "shock sensor and heating off (as before both)",
         "no_viscosity": "no artificial viscosity (the scene's c2 = 0.5 set to 0)",
         "linear_viscosity": "artificial viscosity c1 = 0.5, c2 = 1",
         "interpolate": "field transfer interpolate (the default before flux)",
         "scaled": "the shocked cells' particle volumes scaled, not from the cell density",
         "control_3x3": "3 x 3 particles per cell and particle control (every 10 steps)",
         "no_mass_sweeps": "step preconditioner without the consistent-mass smoothing (the "
                           "scene's solver.mass_sweeps = 1 set to 0)",
         "mass_jacobi": "step preconditioner with the consistent-mass smoothing, 1 sweep each "
                        "side (the scene's default since 2026-12-25)",
         "mass_jacobi2": "step preconditioner with the consistent-mass smoothing, 2 sweeps "
                         "each side",
         "pc_lag": "step preconditioner built once a step (at u^n), not at every Newton "
                   "iterate"}


def run(n: int, extra=()) -> dict:
    """One run to t = 0.5 and its figures (collective; the density on every rank)."""
    petsc = dict(e[1:].split("=", 1) for e in extra if e.startswith("-"))
    opts = PETSc.Options()
    for k, v in petsc.items():
        opts[k] = v
    try:
        return _run(n, [e for e in extra if not e.startswith("-")])
    finally:
        for k in petsc:
            opts.delValue(k)


def _run(n: int, extra) -> dict:
    c0, w0 = time.process_time(), time.perf_counter()
    sim = simulation.Simulation(scn.load("orszag_tang", [f"mesh.cells=[{n}, {n}]",
                                                         "output.fields_every=0", *extra]))
    e0 = sim.totals()
    newton = krylov = shocked = 0
    stopped = None
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        try:
            out = sim.advance(dt_max=sim.scene.time.end - sim.t)
        except simulation.STEP_ERRORS as exc:
            stopped = f"stops at step {sim.step + 1}, t = {sim.t:.3f}: {exc}"
            break
        newton += out["snes_iterations"]
        krylov += out["krylov_iterations"]
        shocked = max(shocked, out.get("shocked_cells", 0))
    e1 = sim.totals()
    lm, st = sim.lm, sim.store
    rho = transfer.p2g_cell(lm, st, st.mass)[:, 0] / lm.cell_volumes[: lm.num_owned]
    field = np.zeros(n * n)
    field[lm.cell_ijk[:, 0] * n + lm.cell_ijk[:, 1]] = rho
    field = sim.comm.allreduce(field, op=MPI.SUM).reshape(n, n)
    steps = sim.step
    sim.destroy()
    return {"rho": field, "e0": e0, "e1": e1, "steps": steps, "newton": newton,
            "stopped": stopped, "krylov": krylov, "max_shocked": shocked,
            "cpu": sim.comm.allreduce(time.process_time() - c0, op=MPI.SUM),
            "wall": time.perf_counter() - w0}


def ripple(rho: np.ndarray, rref: np.ndarray, y: float = 0.3125) -> float:
    """The largest grid-scale ripple of the density along the line y = ``y`` (the mean of the
    two rows of cells beside it): the error rho - rho_ref minus its 5-cell running mean
    (periodic), more than 3 cells from the reference's jumps (cells whose neighbour differs
    by more than 0.02), where a shock's own displacement would count."""
    n = rho.shape[1]
    j = round(y * n)
    f, g = 0.5 * (rho[:, j - 1] + rho[:, j]), 0.5 * (rref[:, j - 1] + rref[:, j])
    e = f - g
    high = e - np.convolve(np.r_[e[-2:], e, e[:2]], np.ones(5) / 5, "valid")
    jump = np.abs(np.roll(g, -1) - g) > 0.02
    near = np.zeros(e.size, dtype=bool)
    for k in range(-3, 4):
        near |= np.roll(jump, k)
    return float(np.abs(high[~near]).max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default=["128"], nargs="+",
                    help="n[,n...] (with --variants) or n:variant[,variant...], one per n")
    ap.add_argument("--variants", default="defaults,always,off")
    ap.add_argument("--plot", action="store_true")
    ap.add_argument("--save", help="write each run's density to this .npz")
    ap.add_argument("--tag", default="",
                    help="name of this run's RESULTS.md section (default: the main one)")
    a = ap.parse_args(argv)
    runs = []
    for item in a.cells:
        cells, _, variants = item.partition(":")
        runs += [(int(n), (variants or a.variants).split(",")) for n in cells.split(",")]
    ref = np.load(REFERENCE)
    rows, kept = [], {}
    for n, variants in runs:
        rref = ref[f"rho_{n}"]
        for v in variants:
            r = run(n, VARIANTS[v])
            kept[(n, v)] = r
            if r["stopped"]:
                rows.append([f"{n}^2", LABEL[v], r["stopped"], *["-"] * 4, str(r["steps"]),
                             f"{r['newton'] / max(r['steps'], 1):.2f}",
                             f"{r['krylov'] / max(r['steps'], 1):.1f}", str(r["max_shocked"]),
                             f"{r['cpu']:.1f} / {r['wall']:.1f}"])
                print(rows[-1], flush=True)
                continue
            err = float(np.mean(np.abs(r["rho"] - rref)) / np.mean(rref))
            e0, e1 = r["e0"], r["e1"]
            rows.append([f"{n}^2", LABEL[v], f"{100 * err:.2f} %",
                         f"{100 * (e1['kinetic'] / float(ref['kinetic']) - 1):+.1f} %",
                         f"{100 * (e1['magnetic'] / float(ref['magnetic']) - 1):+.1f} %",
                         f"{(e1['total'] - e0['total']) / e0['total']:+.2e}",
                         f"{ripple(r['rho'], rref):.4f}", str(r["steps"]),
                         f"{r['newton'] / r['steps']:.2f}",
                         f"{r['krylov'] / r['steps']:.1f}", str(r["max_shocked"]),
                         f"{r['cpu']:.1f} / {r['wall']:.1f}"])
            print(rows[-1], flush=True)
    if MPI.COMM_WORLD.rank == 0:
        title = "Orszag-Tang against Athena++" + (f" ({a.tag})" if a.tag else "")
        lines = header(title)
        lines += ["", "The `orszag_tang` scene at n^2 cells, 2 x 2 particles per cell, to "
                  "t = 0.5, against Athena++'s 512^2 solution averaged onto n^2 "
                  "(benchmarks/data/README.md; Athena++ at 128^2: 2.46 %, kinetic -2.4 %, "
                  "magnetic -2.6 %, 4.6 CPU s). L1: mean |rho - rho_ref| / mean rho_ref; "
                  "kinetic, magnetic: at t = 0.5 against the reference's; dE: the total "
                  "energy's drift over the run; ripple: the largest grid-scale ripple of the "
                  "density along y = 0.3125 (`ripple`: the error minus its 5-cell running "
                  "mean, more than 3 cells from the reference's jumps; target 0.005); "
                  "shocked: the most cells the shock sensor flagged in a step.", ""]
        lines += table(["cells", "variant", "L1 density", "kinetic", "magnetic", "dE / E",
                        "ripple", "steps", "Newton / step", "Krylov / step", "shocked",
                        "CPU / wall s"], rows)
        write_section(title, lines)
        if a.save:
            np.savez(a.save, **{f"rho_{n}_{v}": r["rho"] for (n, v), r in kept.items()})
        if a.plot:
            _plot(kept, ref)
    return 0


def _plot(kept: dict, ref) -> None:
    """docs/orszag_tang.png: a row per resolution, its runs (``kept``: (n, variant) -> the
    run's figures) beside Athena++'s 512^2 averaged onto n^2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({n for n, _ in kept})
    rows = [[(LABEL[v], kept[(n, v)]["rho"]) for v in VARIANTS
             if (n, v) in kept and not kept[(n, v)]["stopped"]] for n in sizes]
    ncol = 1 + max(len(r) for r in rows)
    fig, axes = plt.subplots(len(sizes), ncol, figsize=(3.2 * ncol, 3.4 * len(sizes)),
                             squeeze=False)
    for n, row, line in zip(sizes, rows, axes, strict=True):
        rref = ref[f"rho_{n}"]
        lo, hi = float(rref.min()), float(rref.max())
        for k, ax in enumerate(line):
            if k > len(row):
                ax.axis("off")
                continue
            title, rho = row[k] if k < len(row) else ("Athena++ 512^2, averaged", rref)
            im = ax.imshow(rho.T, origin="lower", extent=(0, 1, 0, 1), vmin=lo, vmax=hi,
                           cmap="viridis")
            label = f"{n}^2: " + textwrap.fill(title, 26)
            if k < len(row):
                err = np.mean(np.abs(rho - rref)) / np.mean(rref)
                label += f"\nL1 {100 * err:.2f} %"
            ax.set_title(label, fontsize=8)
            ax.set_xticks([0, 0.5, 1])
            ax.set_yticks([0, 0.5, 1])
        fig.colorbar(im, ax=line.tolist(), shrink=0.8, label="density")
    fig.suptitle("Orszag-Tang, density at t = 0.5", fontsize=11)
    fig.savefig(HERE.parent / "docs" / "orszag_tang.png", dpi=90, bbox_inches="tight")


if __name__ == "__main__":
    raise SystemExit(main())
