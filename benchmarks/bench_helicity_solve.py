"""The vector-potential solve of flipfem.field.helicity: Jacobi-CG (the shell operator, as used)
against CG preconditioned by PETSc GAMG on the assembled operator (Helicity.assembled_operator,
block size 3, default GAMG options), in the same process.

Right-hand side: C B for a random solenoidal field B = K P a (a standard normal vertex
potential, seed 0, tangential part removed at the walls), from A = 0, rtol 1e-10 (the
diagnostic's setting), at most ``--max-it`` iterations. Meshes: the magnetopause scene at its
16 x 32 x 16 cells (graded in y, cluster ratio 3: aspect ratio up to ~50, walls in y) and at
32 x 64 x 32, and the uniform triply periodic 1 x 1 x 2 box of field_loop_3d (cubic cells) at
16 x 16 x 32 and 32 x 32 x 64.
Columns: iterations, CPU s of the PC setup and of the solve, wall s (setup + solve), the
relative difference of the two A (the null space of the operator, hourglass modes, is not
fixed by the solve: it shows up here), load average.

``--run``: instead, the solve as a run makes it, on field_loop_3d (n x n x 2n cells, dt = 0.4
/ n, ``--sizes``): each step is followed by the diagnostics row (Simulation.totals, whose
helicity solves for A warm-started from the previous row's A, as in a run), and the same B
is then solved again from A = 0 in the same process. Columns: CG iterations and CPU s per
solve warm / cold, the cost per cell over the smallest size's, the step's CPU s (advance +
row) and the helicity's share of it, load average; section "helicity-solve in a run".

Usage::

    .venv/bin/python benchmarks/bench_helicity_solve.py [--quick] [--write] [--max-it N]
    .venv/bin/python benchmarks/bench_helicity_solve.py --run [--sizes 16,32,48] [--write]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _report
import numpy as np
from petsc4py import PETSc

from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.geometry import mesh
from flipfem.grid import operators
from flipfem.run import simulation

CASES = [("magnetopause", "16x32x16", []),
         ("magnetopause", "32x64x32", ["mesh.cells=[32, 64, 32]"]),
         ("field_loop_3d", "16x16x32", []),
         ("field_loop_3d", "32x32x64", ["mesh.cells=[32, 32, 64]"])]


def solve(hel, pmat, pc, max_it):
    ksp = PETSc.KSP().create(hel.comm)
    ksp.setOperators(hel._mat, pmat)
    ksp.setType("cg")
    ksp.getPC().setType(pc)
    ksp.setTolerances(rtol=1e-10, atol=hel.ksp.getTolerances()[1], max_it=max_it)
    x = hel._x.duplicate()
    x.set(0.0)
    c0, t0 = time.process_time(), time.perf_counter()
    ksp.setUp()
    c1 = time.process_time()
    ksp.solve(hel._b, x)
    c2, t2 = time.process_time(), time.perf_counter()
    out = dict(its=ksp.getIterationNumber(), reason=ksp.getConvergedReason(), setup=c1 - c0,
               cpu=c2 - c1, wall=t2 - t0, x=x.getArray().copy())
    ksp.destroy()
    x.destroy()
    return out


def run_case(name, over, max_it):
    lm = mesh.from_scene(scn.load(name, over))
    hel = Helicity(lm)
    rng = np.random.default_rng(0)
    a = hel._set_potential(hel.wall_mask(rng.standard_normal((hel.n, 3)))).copy()
    B = operators.cell_curl(hel.A, hel.V, a, hel.dofs)
    hel._b.getArray()[:] = hel.wall_mask(hel.curl_transpose(B)).ravel()
    hel.nullspace.remove(hel._b)
    hel.ksp.setTolerances(atol=1e-14 * hel._curl_scale(B))
    c0 = time.process_time()
    M = hel.assembled_operator()
    asm = time.process_time() - c0
    # the assembled matrix is the shell operator (slave rows aside)
    x = M.createVecRight()
    x.getArray()[:] = rng.standard_normal(x.getLocalSize())
    x.getArray().reshape(-1, 3)[~hel._once] = 0.0
    y = M.createVecLeft()
    M.mult(x, y)
    ref = hel.apply(x.getArray(readonly=True).reshape(-1, 3))
    got = y.getArray(readonly=True).reshape(-1, 3).copy()
    got[~hel._once] = 0.0
    err = np.abs(got - ref).max() / np.abs(ref).max()
    assert err < 1e-12, err
    if hel._null_vecs:
        M.setNullSpace(hel.nullspace)
    load0 = _report.load_average()
    jac = solve(hel, hel._mat, "jacobi", max_it)
    gamg = solve(hel, M, "gamg", max_it)
    diff = np.linalg.norm(gamg["x"] - jac["x"]) / np.linalg.norm(jac["x"])
    rows = []
    for label, r in (("Jacobi", jac), ("GAMG (assembled)", gamg)):
        rows.append([label, f"{r['its']}" + ("" if r["reason"] > 0 else f" (reason {r['reason']})"),
                     f"{r['setup']:.2f}", f"{r['cpu']:.2f}", f"{r['wall']:.2f}"])
    M.destroy()
    hel.destroy()
    return rows, 3 * lm.comm.allreduce(hel.n), asm, err, diff, load0


def run_sizes(sizes, steps):
    """The in-run solves of field_loop_3d (``--run``); returns the table rows."""
    rows, per_cell = [], {}
    for n in sizes:
        load0 = _report.load_average()
        sim = simulation.Simulation(scn.load("field_loop_3d", [
            f"mesh.cells=[{n}, {n}, {2 * n}]", f"time.dt={0.4 / n!r}"]))
        sim.advance()       # the first step compiles, its row solves from A = 0
        sim.totals()
        hel = sim._fields.helicity
        solve = hel.vector_potential
        warm, cold, step = [], [], []
        for _ in range(steps):
            c0 = time.process_time()
            sim.advance()
            c1 = time.process_time()
            B, wcpu = None, 0.0

            def recorded(field, solve=solve):
                nonlocal B, wcpu
                B = field.copy()
                t = time.process_time()
                a = solve(field)
                wcpu = time.process_time() - t
                return a

            hel.vector_potential = recorded
            sim.totals()
            c2 = time.process_time()
            hel.vector_potential = solve
            warm.append((hel.iterations, wcpu))
            step.append((c1 - c0, c2 - c1))
            x = hel._x.copy()
            hel._x.set(0.0)
            c3 = time.process_time()
            solve(B)
            cold.append((hel.iterations, time.process_time() - c3))
            x.copy(hel._x)          # the run's warm start goes on from its own A
            x.destroy()
        cells = 2 * n**3
        w_cpu = np.mean([c for _, c in warm])
        c_cpu = np.mean([c for _, c in cold])
        per_cell.setdefault("cold", {})[n] = c_cpu / cells
        st = np.mean([a + b for a, b in step])
        rows.append([f"{n}x{n}x{2 * n}",
                     " ".join(str(i) for i, _ in warm), " ".join(str(i) for i, _ in cold),
                     f"{w_cpu:.3f}", f"{c_cpu:.3f}",
                     f"{per_cell['cold'][n] / per_cell['cold'][sizes[0]]:.2f}",
                     f"{st:.3f}", f"{100 * w_cpu / st:.1f}", load0])
        print(" | ".join(rows[-1]), flush=True)
        sim.destroy()
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="the two coarse meshes only")
    ap.add_argument("--write", action="store_true", help="write the RESULTS.md section")
    ap.add_argument("--max-it", type=int, default=20000)
    ap.add_argument("--run", action="store_true", help="the in-run solves (module docstring)")
    ap.add_argument("--sizes", default="16,32,48")
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    if args.run:
        sizes = [int(x) for x in args.sizes.split(",")]
        lines = _report.header("Vector-potential solve in a run (bench_helicity_solve.py --run)")
        lines += ["", f"field_loop_3d, n x n x 2n cells, dt = 0.4 / n, {args.steps} steps after "
                  "the first; per step the diagnostics row's solve for A (Jacobi-CG, rtol 1e-10, "
                  "warm-started from the previous row's A, as in a run) and the same B from A = "
                  "0, in the same process. Per-cell cost: the cold solve's CPU per cell over "
                  f"the n = {sizes[0]} one. Step: advance + row, CPU s.", ""]
        lines += _report.table(["cells", "iterations warm", "iterations cold",
                                "CPU s warm", "CPU s cold", "per-cell cost ratio",
                                "step CPU s", "share of a step %", "load average"],
                               run_sizes(sizes, args.steps))
        lines += ["", f"- load average at end: {_report.load_average()}"]
        print("\n".join(lines))
        if args.write:
            _report.write_section("helicity-solve in a run", lines)
        return
    lines = _report.header("Vector-potential solve: Jacobi-CG against GAMG "
                           "(bench_helicity_solve.py)")
    rows = []
    for name, label, over in CASES:
        if args.quick and "64" in label:
            continue
        r, n, asm, err, diff, load0 = run_case(name, over, args.max_it)
        for row in r:
            rows.append([f"{name} {label}", str(n), *row, f"{diff:.1e}", load0])
        print(f"{name} {label}: rows {n}, assembly {asm:.2f} s CPU, |M x - apply x| "
              f"{err:.1e}", flush=True)
        for row in r:
            print("   ", row, flush=True)
    lines += ["", *_report.table(["mesh", "rows", "PC", "iterations", "setup CPU s",
                                  "solve CPU s", "wall s", "A difference (rel.)",
                                  "load average"], rows),
              "", f"- load average at end: {_report.load_average()}"]
    print("\n".join(lines))
    if args.write:
        _report.write_section("helicity-solve", lines)


if __name__ == "__main__":
    main()
