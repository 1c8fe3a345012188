"""Cost of the projection B = M - grad phi (L phi = D M) by preconditioner, 2D and 3D.

The magnetization M of a real step is taken from a run of the scene (one step of the FLIP
cycle, so M has left the seeded, nearly solenoidal state), then the same L phi = D M is solved
by a fresh :class:`flipfem.field.projection.Projection` for each preconditioner, in one process:

- ``gamg``: PETSc smoothed aggregation (the 3D default),
- ``hypre``: BoomerAMG as flipfem sets it up (2D: hypre's defaults; 3D: HMIS, ext+i, P_max 4),
- ``hypre, P_max 0`` (3D): BoomerAMG with untruncated ext+i interpolation (the 3D default
  before GAMG).

Reported: GMRES iterations to the projection's tolerance (1e-12 relative), process CPU and
wall seconds of the first solve (includes the preconditioner's set-up) and of a repeated
solve (set-up kept), and the relative div B reached.

Usage::

    .venv/bin/python benchmarks/bench_projection.py            # writes its section of RESULTS.md
    .venv/bin/python benchmarks/bench_projection.py --quick    # 16^3 and 128^2 only, prints only
"""

from __future__ import annotations

import argparse
import time

import _report
from petsc4py import PETSc

from flipfem import scene as scn
from flipfem.field.projection import Projection
from flipfem.run import simulation

PREFIX = "flipfem_projection_"
VARIANTS = {
    "gamg": {"pc_type": "gamg"},
    "hypre": {"pc_type": "hypre"},
    "hypre, P_max 0": {"pc_type": "hypre", "pc_hypre_boomeramg_P_max": "0"},
}


def magnetization(name: str, cells: list[int]):
    """The mesh and the magnetization M (num_owned, d) of the scene after one step."""
    over = [f"mesh.cells={cells}"]
    if name == "field_loop_3d":
        over.append(f"time.dt={0.4 / cells[0]!r}")
    sim = simulation.Simulation(scn.load(name, over))
    sim.advance()
    from flipfem.particles import transfer

    tr = sim.transfer
    M = transfer.p2g_cell(sim.lm, sim.store, sim.store.extra["moment"], tr.shape)
    M /= tr.volume0[:, None]
    return sim, M


def solve(lm, M, options: dict) -> dict:
    opts = PETSc.Options()
    for k, v in options.items():
        opts[PREFIX + k] = v
    try:
        proj = Projection(lm)
    finally:
        for k in options:
            del opts[PREFIX + k]
    out = {}
    for label in ("first", "again"):
        c0, w0 = time.process_time(), time.perf_counter()
        r = proj.project(M)
        out[label] = (r.iterations, time.process_time() - c0, time.perf_counter() - w0, r.divb)
    proj.destroy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    cases = [("default", [128, 128])] + [("field_loop_3d", [n, n, 2 * n]) for n in (16, 24, 32)]
    if args.quick:
        cases = cases[:2]
    lines = _report.header("Projection solve in 3D and 2D (bench_projection.py)")
    lines += ["", "L phi = D M of the scene's magnetization after one step; GMRES to 1e-12 "
              "relative; the first solve includes the preconditioner's set-up. CPU = process "
              "CPU seconds, wall in parentheses.", ""]
    rows = []
    for name, cells in cases:
        sim, M = magnetization(name, cells)
        variants = VARIANTS if len(cells) == 3 else {k: VARIANTS[k] for k in ("hypre", "gamg")}
        for label, options in variants.items():
            r = solve(sim.lm, M, options)
            (i1, c1, w1, _), (i2, c2, w2, d2) = r["first"], r["again"]
            row = [name, "x".join(map(str, cells)), label, str(i1), f"{c1:.3f} ({w1:.3f})",
                   str(i2), f"{c2:.3f} ({w2:.3f})", f"{d2:.1e}"]
            print(" | ".join(row), flush=True)
            rows.append(row)
        sim.destroy()
    lines += _report.table(["scene", "cells", "preconditioner", "its (first)",
                            "CPU s (first)", "its (again)", "CPU s (again)", "div B"], rows)
    lines += ["", f"- load average at end: {_report.load_average()}"]
    if not args.quick:
        _report.write_section("bench_projection", lines)


if __name__ == "__main__":
    main()
