"""What a diagnostics row costs against a step in 3D, and what the warm starts of the field
solves save: field_loop_3d (triply periodic, v = (1, 1, 2)) at n x n x n cells, ``--steps``
steps after a first one (numba compiles, solves from zero), all in one process.

Per step, on the same particle state:

- step: ``Simulation.advance`` (its one projection, for the next step, included);
- cheap row: ``Simulation.totals(helicity=False)``, the row of the steps off the
  ``output.helicity_every`` cadence (the step's projected field, no solve);
- helicity row: ``totals()`` with the helicity (the row of the cadence's steps): the cheap
  row plus the Jacobi-CG solve for the vector potential, warm-started from the previous
  step's A (as a run with helicity_every = 1);
- old row: what every row cost before: the cheap row, a second projection of the particles'
  field and the helicity solve (the projection and the solve timed here on their own);
- the projection of the same M from phi = 0 and from the last step's phi
  (``Projection(warm_start=True)``, as the run's projection), two projectors beside the
  run's, their GMRES iterations and the largest difference of the two B over max |B|;
- the helicity solve from the previous step's A (the run's) and from A = 0 (a second
  Helicity), their CG iterations and the largest difference of the two A over max |A|.

Columns: CPU s (process time; wall s beside the step's), means over the steps; "row / step
%" at helicity_every = N is (cheap row + (helicity row - cheap row) / N) / step. Load average
at the start of each size.

Usage::

    .venv/bin/python benchmarks/bench_diagnostics_cost.py [--sizes 16,32] [--steps 6]
        [--scene magnetopause] [--write]

``--scene``: one more row, that scene at its own mesh and time step.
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

from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.field.projection import Projection
from flipfem.run import simulation


def _timed(fn, *args):
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn(*args)
    return out, time.process_time() - c0, time.perf_counter() - t0


def run_size(n: int | None, steps: int, every: int, name: str = "field_loop_3d"):
    """One size's table row and means; ``n`` None: the scene's own mesh."""
    load0 = _report.load_average()
    sc = scn.load(name, [f"mesh.cells=[{n}, {n}, {n}]"] if n else [])
    sim = simulation.Simulation(sc)
    lm, tr = sim.lm, sim.transfer
    # the same solves beside the run's (which would change its warm start): from zero, and
    # from the last step's phi (as the run's own projection)
    cold_proj, warm_proj = (Projection(lm, sc.solver.projection_rtol,
                                       geometry=(tr.volume0, tr.a0), warm_start=w)
                            for w in (False, True))
    cold_hel = Helicity(lm)
    sim.advance()
    sim.totals()
    warm_proj.project(tr.magnetization(sim.store)[0])
    hel = sim._fields.helicity
    rec = {k: [] for k in ("step", "step_wall", "cheap", "full", "proj", "proj_warm",
                           "its", "its_warm", "dB", "hel", "hel_cold", "hits", "hits_cold",
                           "dA")}
    for _ in range(steps):
        _, c, w = _timed(sim.advance)
        rec["step"].append(c)
        rec["step_wall"].append(w)
        rec["cheap"].append(_timed(sim.totals, False)[1])
        B = sim.last_field
        x = hel._x.copy()           # the warm start the row's solve goes on from
        row, c, _ = _timed(sim.totals)
        rec["full"].append(c)
        x.copy(hel._x)
        x.destroy()
        a, c, _ = _timed(hel.vector_potential, B)   # the row's solve again, alone
        rec["hel"].append(c)
        rec["hits"].append(hel.iterations)
        cold_hel._x.set(0.0)
        ac, c, _ = _timed(cold_hel.vector_potential, B)
        rec["hel_cold"].append(c)
        rec["hits_cold"].append(cold_hel.iterations)
        rec["dA"].append(float(np.abs(a - ac).max() / np.abs(ac).max()))
        h = hel.cell_dot(B, a)
        M = tr.magnetization(sim.store)[0]
        r, c, _ = _timed(cold_proj.project, M)
        rec["proj"].append(c)
        rec["its"].append(r.iterations)
        rw, c, _ = _timed(warm_proj.project, M)
        rec["proj_warm"].append(c)
        rec["its_warm"].append(rw.iterations)
        rec["dB"].append(float(np.abs(rw.B - r.B).max() / np.abs(r.B).max()))
        assert np.abs(r.B - B).max() < 1e-10 * np.abs(B).max() and row["helicity"] == h
    sim.destroy()
    cold_proj.destroy()
    warm_proj.destroy()
    cold_hel.destroy()
    m = {k: float(np.mean(v)) for k, v in rec.items()}
    solve = m["full"] - m["cheap"]
    old = m["cheap"] + m["proj"] + m["hel"]
    share = 100 * (m["cheap"] + solve / every) / m["step"]
    its = " ".join(str(i) for i in rec["its"])
    its_w = " ".join(str(i) for i in rec["its_warm"])
    hits = " ".join(str(i) for i in rec["hits"])
    hits_c = " ".join(str(i) for i in rec["hits_cold"])
    label = f"{n}^3" if n else f"{name} {'x'.join(str(c) for c in sc.mesh.cells)}"
    row = [label, f"{m['step']:.3f} ({m['step_wall']:.3f})", f"{m['cheap']:.3f}",
           f"{m['full']:.3f}", f"{old:.3f}", f"{100 * old / m['step']:.0f}",
           f"{100 * m['cheap'] / m['step']:.1f}", f"{share:.1f}",
           f"{its} / {its_w}", f"{m['proj']:.3f} / {m['proj_warm']:.3f}",
           f"{max(rec['dB']):.0e}", f"{hits} / {hits_c}",
           f"{m['hel']:.3f} / {m['hel_cold']:.3f}", f"{max(rec['dA']):.0e}", load0]
    return row, m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="16,32")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--every", type=int, default=None,
                    help="helicity_every for the share column (default: the scene option's)")
    ap.add_argument("--write", action="store_true", help="write the RESULTS.md section")
    ap.add_argument("--scene", default=None,
                    help="also this scene at its own mesh (e.g. magnetopause)")
    args = ap.parse_args()
    every = args.every or scn.load("field_loop_3d").output.helicity_every
    c0, t0 = time.process_time(), time.perf_counter()
    lines = _report.header("Diagnostics cost in 3D (bench_diagnostics_cost.py)")
    lines += ["", f"field_loop_3d at n^3 cells (2^3 particles per cell, cfl 1), {args.steps} "
              "steps after the first, means over them; CPU s (process time), the step's wall "
              "s in brackets. Cheap row: totals(helicity=False), the step's projected field "
              "reused; helicity row: with the vector-potential solve; old row: the cheap row, "
              "a second projection and the solve (every row before output.helicity_every). "
              f"Row / step % at helicity_every = {every}: (cheap + (helicity - cheap) / "
              f"{every}) / step. Projection and helicity columns: cold (from zero) / "
              "warm (from the last step's phi or A, as the run's projection and helicity), "
              "per step's iterations, CPU s; dB = max |B_warm - B_cold| / max |B|, dA the same "
              "for the vector potentials.", ""]
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        row, _ = run_size(n, args.steps, every)
        rows.append(row)
        print(" | ".join(row), flush=True)
    if args.scene:
        row, _ = run_size(None, args.steps, every, args.scene)
        rows.append(row)
        print(" | ".join(row), flush=True)
    lines += _report.table(["cells", "step CPU (wall) s", "cheap row s", "helicity row s",
                            "old row s", "old row / step %", "cheap / step %",
                            f"row / step % at N={every}", "projection its cold / warm",
                            "projection CPU s cold / warm", "dB",
                            "helicity its warm / cold", "helicity CPU s warm / cold", "dA",
                            "load average"], rows)
    lines += ["", f"- total: {time.process_time() - c0:.0f} CPU s, "
              f"{time.perf_counter() - t0:.0f} wall s; load average at end: "
              f"{_report.load_average()}"]
    print("\n".join(lines))
    if args.write:
        _report.write_section("diagnostics-cost", lines)


if __name__ == "__main__":
    main()
