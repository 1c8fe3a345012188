"""Cost of the projection B = M - grad phi (L phi = D M) in 3D against the mesh size, before
and after the plane-family preconditioner, in one process.

For each size n the scene field_loop_3d (n x n x 2n cells, dt = 0.4 / n) runs ``--steps``
steps with the default projection (``solver="planes"``): the step's process CPU and wall
seconds and those of its projection are recorded, and the magnetizations M of the last
``--solves`` steps are kept. Those M are then projected again, in the same process, by a
fresh :class:`flipfem.field.projection.Projection` per configuration:

- ``before``: ``solver="amg"``, the configuration before (GMRES left-preconditioned by GAMG
  with Chebyshev/Jacobi smoothing, tolerance on the preconditioned residual),
- ``right + SOR``: the same GAMG with Gauss-Seidel (SOR) smoothing and GMRES right
  preconditioned (tolerance on the true residual D B), without the plane families,
- ``after``: ``solver="planes"`` (the default: the plane families, then GAMG with SOR),
- ``after, warm``: the same, each solve started from the previous M's phi.

Reported per configuration: GMRES iterations per solve, process CPU and wall seconds per solve
(set-up not included; it is its own column), the cost per cell relative to the smallest size,
and the largest relative div B. The projection's share of a step: the step's CPU without its
projection (measured in the run) plus each configuration's CPU per solve. Then the same for
single magnetizations on distorted and anisotropic meshes (the first deposit, or a few
steps): mesh.jitter, mesh.distortion and the magnetopause scene.

Usage::

    .venv/bin/python benchmarks/bench_projection.py                    # 16, 32, 48: RESULTS.md
    .venv/bin/python benchmarks/bench_projection.py --sizes 16,24 --no-write
    .venv/bin/python benchmarks/bench_projection.py --quick            # 8 and 16, prints only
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
from flipfem.field import projection
from flipfem.particles import transfer
from flipfem.run import simulation

PREFIX = "flipfem_projection_"
#: label -> (Projection keywords, options database entries under PREFIX)
CONFIGS = {
    "before": ({"solver": "amg"}, {}),
    "right + SOR": ({"solver": "amg"}, {"ksp_pc_side": "right", "mg_levels_pc_type": "sor",
                                       "mg_levels_ksp_chebyshev_esteig_noise": "true"}),
    "after": ({"solver": "planes"}, {}),
    "after, warm": ({"solver": "planes", "warm_start": True}, {}),
}
#: meshes other than the uniform box: (label, scene, overrides, steps before M is taken)
OTHERS = [
    ("field_loop_3d 16x16x32, jitter 0.1", "field_loop_3d", ["mesh.jitter=0.1"], 0),
    ("field_loop_3d 16x16x32, distortion 0.3", "field_loop_3d", ["mesh.distortion=0.3"], 0),
    ("field_loop_3d 32x32x64, jitter 0.1", "field_loop_3d",
     ["mesh.jitter=0.1", "mesh.cells=[32, 32, 64]"], 0),
    ("field_loop_3d 32x32x64, distortion 0.3", "field_loop_3d",
     ["mesh.distortion=0.3", "mesh.cells=[32, 32, 64]"], 0),
    ("magnetopause 16x32x16 (graded, walls), step 4", "magnetopause", [], 4),
]


def _clock():
    return time.process_time(), time.perf_counter()


def _since(t0):
    c, w = _clock()
    return c - t0[0], w - t0[1]


def run_scene(name: str, over: list[str], steps: int, keep: int):
    """Run ``steps`` steps; returns the LogicalMesh, the last ``keep`` magnetizations and the
    per-step (step CPU, step wall, projection CPU, projection wall, iterations)."""
    sim = simulation.Simulation(scn.load(name, over))
    tr = sim.transfer
    records, Ms = [], []
    orig = tr.projection.project

    def timed(M):
        t0 = _clock()
        r = orig(M)
        c, w = _since(t0)
        records[-1] += np.array([c, w, r.iterations])
        Ms.append(M.copy())
        return r

    tr.projection.project = timed
    rows = []
    for _ in range(steps):
        records.append(np.zeros(3))
        t0 = _clock()
        sim.advance()
        rows.append([*_since(t0), records[-1][0], records[-1][1], int(records[-1][2])])
    if not Ms:      # no step: the first deposit
        M = transfer.p2g_cell(sim.lm, sim.store, sim.store.extra["moment"], tr.shape)
        Ms.append(M / tr.volume0[:, None])
    lm = sim.lm
    tr.projection.project = orig
    return sim, lm, Ms[-keep:], rows


def solve_all(lm, Ms, keywords: dict, options: dict, repeats: int = 1) -> dict:
    """Project every M with a fresh Projection, the sequence ``repeats`` times; set-up and
    per-solve figures (iterations of the first pass, the least CPU and wall seconds of each
    M over the passes: the machine is shared, and contention only adds time)."""
    opts = PETSc.Options()
    for k, v in options.items():
        opts[PREFIX + k] = v
    t0 = _clock()
    try:
        proj = projection.Projection(lm, **keywords)
        proj.ksp.setUp()        # the "amg" solver's hierarchy too (else in its first solve)
        setup = _since(t0)
        its, cpu, wall, divb, failed = [], [], [], [], 0
        for k in range(repeats):
            for j, M in enumerate(Ms):
                t0 = _clock()
                try:
                    r = proj.project(M)
                except RuntimeError as e:
                    failed += k == 0
                    divb.append(float(str(e).rsplit(" ", 1)[-1]))
                    continue
                c, w = _since(t0)
                if k == 0:
                    its.append(r.iterations)
                    cpu.append(c)
                    wall.append(w)
                else:
                    cpu[j], wall[j] = min(cpu[j], c), min(wall[j], w)
                divb.append(r.divb)
        proj.destroy()
    finally:
        for k in options:
            del opts[PREFIX + k]
    return dict(setup=setup, its=its, cpu=cpu, wall=wall, divb=divb, failed=failed)


def matvec_cpu(lm, repeats: int = 20) -> float:
    """CPU seconds of one product L x (the least of ``repeats``): the memory-bound reference
    for the per-cell cost."""
    proj = projection.Projection(lm, solver="amg")
    x, y = proj.L.createVecs()
    x.set(1.0)
    proj.L.mult(x, y)
    cpu = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        proj.L.mult(x, y)
        cpu = min(cpu, time.process_time() - t0)
    x.destroy()
    y.destroy()
    proj.destroy()
    return cpu


def _mean(x):
    return float(np.mean(x)) if x else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,32,48", help="n of the n x n x 2n meshes")
    ap.add_argument("--steps", type=int, default=8, help="steps of each run")
    ap.add_argument("--solves", type=int, default=3, help="magnetizations re-projected")
    ap.add_argument("--repeats", type=int, default=3, help="passes over them (least time)")
    ap.add_argument("--quick", action="store_true", help="8 and 16, 4 steps, no other meshes")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args()
    sizes = [8, 16] if args.quick else [int(s) for s in args.sizes.split(",")]
    steps = 4 if args.quick else args.steps
    lines = _report.header("Projection solve in 3D against the mesh size (bench_projection.py)")
    lines += ["", f"field_loop_3d, n x n x 2n cells, dt = 0.4 / n, {steps} steps with the "
              "default projection; the magnetizations of the last "
              f"{args.solves} steps projected again by each configuration in the same "
              "process (module docstring of benchmarks/bench_projection.py), "
              f"{args.repeats} times: CPU = the least process CPU seconds per solve over the "
              "passes, wall in parentheses; set-up (assembly, AMG hierarchy, "
              "plane factorisations) separate. Per-cell cost: CPU per solve per cell over the "
              f"same configuration's at n = {sizes[0]}.", ""]
    rows, per_cell, shares, loads, summary = [], {}, [], [], {}
    for n in sizes:
        load0 = _report.load_average()
        over = [f"mesh.cells=[{n}, {n}, {2 * n}]", f"time.dt={0.4 / n!r}"]
        sim, lm, Ms, steprows = run_scene("field_loop_3d", over, steps, args.solves)
        cells = n * n * 2 * n
        later = steprows[1:] or steprows
        step_cpu = _mean([r[0] for r in later])
        step_wall = _mean([r[1] for r in later])
        proj_cpu = _mean([r[2] for r in later])
        proj_wall = _mean([r[3] for r in later])
        print(f"n = {n}: step {step_cpu:.3f} CPU-s ({step_wall:.3f}), its projection "
              f"{proj_cpu:.3f} ({proj_wall:.3f}), iterations "
              f"{[r[4] for r in steprows]}", flush=True)
        results = {}
        for label, (kw, opts) in CONFIGS.items():
            r = results[label] = solve_all(lm, Ms, kw, opts, args.repeats)
            c = _mean(r["cpu"])
            per_cell.setdefault(label, {})[n] = c / cells
            ratio = per_cell[label][n] / per_cell[label][sizes[0]]
            rest = step_cpu - proj_cpu
            share = c / (rest + c)
            row = [f"{n}x{n}x{2 * n}", label,
                   " ".join(str(i) for i in r["its"]) + (f" ({r['failed']} failed)"
                                                          if r["failed"] else ""),
                   f"{r['setup'][0]:.2f}", f"{c:.4f} ({_mean(r['wall']):.4f})",
                   f"{ratio:.2f}", f"{100 * share:.1f}",
                   f"{max(r['divb']):.1e}" if r["divb"] else "-"]
            print(" | ".join(row), flush=True)
            rows.append(row)
            summary.setdefault(label, {})[n] = (_mean(r["its"]), ratio, share)
        mv = per_cell.setdefault("L x", {})[n] = matvec_cpu(lm) / cells
        shares.append([f"{n}x{n}x{2 * n}", f"{step_cpu:.3f} ({step_wall:.3f})",
                       f"{proj_cpu:.4f} ({proj_wall:.4f})",
                       f"{100 * proj_cpu / step_cpu:.1f}",
                       " ".join(str(r[4]) for r in steprows),
                       f"{mv * cells * 1e3:.3f}", f"{mv / per_cell['L x'][sizes[0]]:.2f}"])
        sim.destroy()
        loads.append(f"n = {n}: {load0} at start, {_report.load_average()} at end")
    lines += _report.table(["cells", "configuration", "iterations per solve",
                            "set-up CPU s", "CPU s per solve", "per-cell cost ratio",
                            "share of a step %", "div B"], rows)
    first, last = sizes[0], sizes[-1]
    lines += [""] + [
        f"- {label}: mean iterations {first}: {v[first][0]:.1f}, {last}: {v[last][0]:.1f} "
        f"({v[last][0] / v[first][0]:.2f}x for {(last / first) ** 3:.0f}x the cells); "
        "per-cell cost ratio " + ", ".join(f"{n}: {v[n][1]:.2f}" for n in sizes[1:])
        + "; share of a step " + ", ".join(f"{n}: {100 * v[n][2]:.1f} %" for n in sizes)
        for label, v in summary.items()]
    lines += ["", "The runs themselves (default projection, steps after the first): step and "
              "projection CPU seconds per step (wall), the projection's share, its iterations "
              "per step; and one product L x (CPU ms) with its cost per cell over the smallest "
              "size's: the part of the per-cell cost ratio that is the memory hierarchy, not "
              "the iteration count.", ""]
    lines += _report.table(["cells", "step CPU s", "projection CPU s", "share %",
                            "iterations by step", "L x CPU ms", "L x per-cell ratio"], shares)
    others = []
    if not args.quick:
        for label, name, over, nsteps in OTHERS:
            sim, lm, Ms, _ = run_scene(name, over, nsteps, 1)
            for conf in ("before", "after"):
                kw, opts = CONFIGS[conf]
                r = solve_all(lm, Ms, kw, opts)
                its = (" ".join(str(i) for i in r["its"])
                       + ("failed (the KSP stopped above DIVB_TOL)" if r["failed"] else ""))
                row = [label, conf, its, f"{_mean(r['cpu']):.3f}" if r["cpu"] else "-",
                       f"{max(r['divb']):.1e}" if r["divb"] else "-"]
                print(" | ".join(row), flush=True)
                others.append(row)
            sim.destroy()
        lines += ["", "Distorted and anisotropic meshes: one magnetization each (the first "
                  "deposit, or after the steps named).", ""]
        lines += _report.table(["mesh", "configuration", "iterations", "CPU s per solve",
                                "div B"], others)
    lines += ["", "- load average (1, 5, 15 min): " + "; ".join(loads),
              f"- load average at end: {_report.load_average()}"]
    print("\n".join(lines))
    if not (args.quick or args.no_write):
        _report.write_section("bench_projection", lines)


if __name__ == "__main__":
    main()
