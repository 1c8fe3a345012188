"""Cost of one residual evaluation R(u) of the implicit Lagrangian step: compiled against numpy.

Every Krylov iteration of the Jacobian-free Newton solve is one call of
``LagrangianStep.residual`` (flipfem/grid/solver.py). This script times it on real grid states — a
Simulation of the scene takes one step (warm-up: numba compilation, PETSc objects), then the
next step's grid is deposited and ``begin`` run — for

- 2D hydro Kelvin-Helmholtz (built-in ``kelvin_helmholtz``) and 2D MHD Kelvin-Helmholtz
  (``default``) on 64^2, 128^2, 256^2 cells,
- 3D MHD field loop (``field_loop_3d``) on 16^3 and 32^3 cells,

all with the scenes' hourglass viscosity (kappa = 3) and consistent mass matrix, comparing the
compiled residual (flipfem/grid/physics/fused.py, what the solver runs) with the reference, the
terms' numpy methods as the solver evaluated them before (flipfem/grid/physics/reference.py), in the
same process on the same state. Reported per case: evaluations per second and process CPU
microseconds per (owned) vertex of both, the CPU-time ratio reference / compiled, and the
largest difference of the two residuals relative to max |R|.

Then whole steps of the default scene (its own 24 x 48 mesh, 3 x 3 particles per cell,
dt 0.02) and of the 3D field loop (16 x 16 x 32, 2 x 2 x 2 per cell, CFL 1; a third as many
steps): ``Simulation.advance`` from the same seeded particles with the compiled residual and
with the reference patched in, wall and CPU time per step.

With ``--exchanges`` (meant for mpirun) it times instead, on the 2D MHD case at 128^2, each
halo exchange a residual evaluation makes (flipfem/grid/halo.py) — the velocity's forward exchange
with the periodic masters, the hourglass filter's two forward exchanges over the 3-hop cell
halo, the force's reverse exchange with the periodic fold, the mass matrix product (with its
own scatter) — beside the Q1 forward scatter alone and one allreduce, against whole
evaluations.

Usage::

    .venv/bin/python benchmarks/bench_residual.py            # writes its section of RESULTS.md
    .venv/bin/python benchmarks/bench_residual.py --quick    # 64^2 and 16^3 only, prints only
    mpirun -n 2 .venv/bin/python benchmarks/bench_residual.py --exchanges
"""

from __future__ import annotations

import argparse
import os
import time

import _report

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

from flipfem import scene as scn  # noqa: E402
from flipfem.grid.physics import reference  # noqa: E402
from flipfem.particles import store as particles  # noqa: E402
from flipfem.run import simulation  # noqa: E402

#: (label, scene, cells per direction, dimension, target CPU us per vertex)
CASES = [("2D hydro KH", "kelvin_helmholtz", n, 2, 0.25) for n in (64, 128, 256)] + \
        [("2D MHD KH", "default", n, 2, 0.4) for n in (64, 128, 256)] + \
        [("3D MHD field loop", "field_loop_3d", n, 3, 1.0) for n in (16, 32)]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--per-cell", type=int, default=2,
                   help="particles per cell per direction (default 2; the residual's cost "
                        "does not depend on it)")
    p.add_argument("--seconds", type=float, default=0.3,
                   help="minimum time of one timed batch of evaluations (default 0.3)")
    p.add_argument("--repeats", type=int, default=5, help="timed batches (default 5)")
    p.add_argument("--steps", type=int, default=10,
                   help="timed whole steps of the default scene per variant (default 10)")
    p.add_argument("--quick", action="store_true", help="64^2 and 16^3, 3 steps; prints only")
    p.add_argument("--exchanges", action="store_true",
                   help="time the halo exchanges of one evaluation instead (2D MHD 128^2)")
    p.add_argument("--results", default=None,
                   help=f"markdown file for the section (default {_report.RESULTS}; not "
                        "written with --quick)")
    p.add_argument("--no-write", action="store_true", help="print only")
    a = p.parse_args(argv)
    if a.quick:
        a.steps = 3
    return a


def case_state(scene_name, n, d, per_cell, comm):
    """A Simulation after one step, with the next step's grid deposited and begun; dt set to
    the step the scene would take; u = u^n plus a perturbation (a Krylov iterate's size)."""
    cells = ",".join([str(n)] * d)
    if scene_name == "field_loop_3d":
        cells = f"{n},{n},{n}"
    s = scn.load(scene_name, [f"mesh.cells=[{cells}]",
                              f"particles.per_cell=[{','.join([str(per_cell)] * d)}]",
                              "output.particles=false"])
    sim = simulation.Simulation(s, comm)
    sim.advance()
    grid = sim.transfer.to_grid(sim.store)
    st = sim.step_solver
    st.begin(grid)
    st.dt = s.time.dt if s.time.dt is not None else sim.cfl_dt(grid)
    rng = np.random.default_rng(1 + comm.rank)
    u0 = grid.u0[: st.n_owned]
    scale = max(float(np.abs(u0).max()), 1e-3)
    u = u0 + 1e-3 * scale * rng.standard_normal(u0.shape)
    return sim, st, u


def time_evaluations(fn, seconds, repeats, comm):
    """CPU and wall seconds per call of fn (batches of k calls, k for >= ``seconds``)."""
    fn()
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-6)
    k = comm.allreduce(max(1, int(seconds / one)), op=MPI.MAX)

    def batch():
        for _ in range(k):
            fn()

    t = _report.timeit(batch, repeats, warmup=0)
    return t.best_cpu / k, t.best / k, k


def run_case(label, scene_name, n, d, target, args, comm):
    sim, st, u = case_state(scene_name, n, d, args.per_cell, comm)
    try:
        R = st.residual(u).copy()
        Rref = reference.residual(st, u)
        scale = comm.allreduce(float(np.abs(Rref).max()), op=MPI.MAX)
        diff = comm.allreduce(float(np.abs(R - Rref).max()), op=MPI.MAX) / scale
        cpu_new, wall_new, k_new = time_evaluations(lambda: st.residual(u), args.seconds,
                                                    args.repeats, comm)
        cpu_ref, wall_ref, k_ref = time_evaluations(lambda: reference.residual(st, u),
                                                    args.seconds, args.repeats, comm)
        nv = comm.allreduce(st.n_owned, op=MPI.SUM)
        ncell = comm.allreduce(sim.lm.num_owned, op=MPI.SUM)
    finally:
        sim.destroy()
    return {"label": label, "cells": "x".join([str(n)] * d), "vertices": nv, "ncell": ncell,
            "target": target, "diff": diff, "cpu_new": cpu_new, "wall_new": wall_new,
            "cpu_ref": cpu_ref, "wall_ref": wall_ref, "k": (k_new, k_ref)}


def copy_store(store):
    def copy(v):
        if isinstance(v, np.ndarray):
            return v.copy()
        return {n: a.copy() for n, a in v.items()} if isinstance(v, dict) else v
    return particles.ParticleStore(**{k: copy(v) for k, v in vars(store).items()})


def whole_steps(scene_name, steps, comm):
    """Simulation.advance of a scene at its own settings, compiled residual and reference, from
    the same seeded particles: (wall, cpu) seconds per step and SNES / Krylov iterations per
    step."""
    s = scn.load(scene_name, ["output.particles=false"])
    sim0 = simulation.Simulation(s, comm)
    store0 = copy_store(sim0.store)
    lm = sim0.lm
    sim0.destroy()
    out = {}
    for variant in ("compiled", "reference"):
        sim = simulation.Simulation(s, comm, lm=lm, store=copy_store(store0))
        st = sim.step_solver
        if variant == "reference":
            st.residual = lambda u, st=st: reference.residual(st, u)
        sim.advance()  # warm-up
        wall = cpu = 0.0
        its = []
        for _ in range(steps):
            comm.Barrier()
            c0, t0 = time.process_time(), time.perf_counter()
            info = sim.advance()
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            its.append((info["snes_iterations"], info["krylov_iterations"]))
        e = sim.totals()
        sim.destroy()
        out[variant] = {"wall": wall / steps, "cpu": cpu / steps,
                        "its": np.mean(its, axis=0), "total": e["total"]}
    return out, "x".join(map(str, lm.ncells))


def report(args, rows, step_runs, comm):
    lines = [f"- load average (1, 5, 15 min) at start: {args.load_start}"
             if line.startswith("- load average") else line
             for line in _report.header("Residual evaluation of the implicit step "
                                        "(bench_residual.py)")]
    lines += [f"- ranks: {comm.size}; per case: a Simulation at {args.per_cell} particles per "
              "cell per direction takes one step, then the next step's grid is deposited and "
              "`begin` run; u = u^n + 1e-3 max|u^n| noise; hourglass kappa = 3, consistent mass "
              "matrix (the scenes' defaults)",
              f"- timing: best of {args.repeats} batches (each >= {args.seconds:g} s) of "
              "evaluations; CPU = `time.process_time` of the process, per evaluation, divided "
              "by the owned vertices; `compiled` = `LagrangianStep.residual` "
              "(flipfem/grid/physics/fused.py), `reference` = the terms' numpy methods "
              "(flipfem/grid/physics/reference.py, the previous implementation), same process and "
              "state; `max dR / max R`: the largest difference of the two "
              "residuals relative to the largest residual entry (absolute values)", ""]
    head = ["case", "cells", "vertices", "compiled evals/s", "compiled CPU us/vertex",
            "compiled wall us/vertex", "reference evals/s", "reference CPU us/vertex",
            "CPU ratio ref/compiled", "target us/vertex", "max dR / max R"]
    body = []
    for r in rows:
        nv = r["vertices"]
        body.append([r["label"], r["cells"], f"{nv:,}", f"{1.0 / r['wall_new']:.0f}",
                     f"{1e6 * r['cpu_new'] / nv:.3f}", f"{1e6 * r['wall_new'] / nv:.3f}",
                     f"{1.0 / r['wall_ref']:.0f}", f"{1e6 * r['cpu_ref'] / nv:.3f}",
                     f"{r['cpu_ref'] / r['cpu_new']:.2f}", f"{r['target']:g}",
                     f"{r['diff']:.1e}"])
    lines += [*_report.table(head, body), ""]
    for name, nsteps, (steps, mesh) in step_runs:
        c, ref = steps["compiled"], steps["reference"]
        lines += [f"Whole steps of the `{name}` scene ({mesh} cells, its own settings), "
                  f"mean of {nsteps} after one warm-up step, from the same particles:", ""]
        head = ["residual", "wall ms/step", "CPU ms/step", "SNES its/step", "Krylov its/step",
                "total energy after"]
        body = [[k, f"{1e3 * v['wall']:.1f}", f"{1e3 * v['cpu']:.1f}", f"{v['its'][0]:.1f}",
                 f"{v['its'][1]:.1f}", f"{v['total']:.12g}"] for k, v in steps.items()]
        lines += [*_report.table(head, body),
                  "", f"- step CPU ratio reference / compiled: {ref['cpu'] / c['cpu']:.2f}", ""]
    lines += [f"- load average at end: {_report.load_average()}", ""]
    return lines


def exchanges(args, comm):
    """Wall and CPU microseconds (rank 0) per call of each exchange of an evaluation."""
    lines = _report.header("Halo exchanges of one residual evaluation (bench_residual.py "
                           f"--exchanges, {comm.size} rank(s))")
    sim, st, u = case_state("default", 128, 2, args.per_cell, comm)
    try:
        st.residual(u)
        fz = st._fused
        ua = st._u.x.array.reshape(-1, st.d).copy()
        fa = st._f.x.array.reshape(-1, st.d).copy()

        def run(fn, k):
            fn()
            comm.Barrier()
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(k):
                fn()
            comm.Barrier()
            return 1e6 * (time.perf_counter() - t0) / k, 1e6 * (time.process_time() - c0) / k

        rows = [("residual, compiled", run(lambda: st.residual(u), 50)),
                ("residual, reference", run(lambda: reference.residual(st, u), 20))]
        if fz.vhalo is not None:
            rows += [("velocity forward, periodic masters included (VertexHalo)",
                      run(lambda: fz.vhalo.forward(ua), 500)),
                     ("force reverse, periodic fold included (VertexHalo)",
                      run(lambda: fz.vhalo.reverse(fa), 500))]
        if fz.deep is not None:
            rows += [("hourglass q or C L q forward (3-hop cell halo), each of 2",
                      run(fz.deep.forward, 500))]
        rows += [("Q1 ghosts forward alone (for comparison)", run(st._u.x.scatter_forward, 500)),
                 ("mass matrix product (PETSc)",
                  run(lambda: st.grid.mass_matrix.mult(st._mx, st._my), 200)),
                 ("one allreduce (for comparison)",
                  run(lambda: comm.allreduce(0, op=MPI.MAX), 500))]
        info = {"vertices": comm.allreduce(st.n_owned, op=MPI.SUM),
                "halo": comm.allreduce(sim.lm.halo_map.num_ghosts, op=MPI.SUM),
                "fold": fz.fold_remote,
                "deep": comm.allreduce(fz.deep.map.num_ghosts if fz.deep is not None else 0,
                                       op=MPI.SUM)}
    finally:
        sim.destroy()
    lines += [f"- 2D MHD KH (`default`) at 128 x 128, {info['vertices']:,} vertices, "
              f"{info['halo']} cells in the one-cell halo in all, {info['deep']} in the "
              f"3-hop halo, periodic masters on other ranks: {info['fold']}; one residual "
              "makes the velocity forward, two 3-hop halo forwards, the force reverse and the "
              "mass matrix product; mean over repeated calls between barriers, rank 0's wall "
              "and process CPU time", ""]
    body = [[name, f"{w:.1f}", f"{c:.1f}"] for name, (w, c) in rows]
    lines += [*_report.table(["operation", "wall us/call", "CPU us/call"], body), "",
              f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = parse_args()
    args.load_start = _report.load_average()
    comm = MPI.COMM_WORLD
    if args.exchanges:
        lines = exchanges(args, comm)
        if comm.rank == 0:
            print("\n".join(lines))
            if not args.no_write:
                path = _report.Path(args.results) if args.results else _report.RESULTS
                _report.write_section(f"bench_residual exchanges {comm.size} ranks", lines,
                                      path)
                print(f"written to {path}")
        return
    cases = [c for c in CASES if not args.quick or c[2] in (64, 16)]
    rows = []
    for label, name, n, d, target in cases:
        r = run_case(label, name, n, d, target, args, comm)
        rows.append(r)
        if comm.rank == 0:
            nv = r["vertices"]
            print(f"{label} {r['cells']}: compiled {1e6 * r['cpu_new'] / nv:.3f} us/vertex "
                  f"CPU, reference {1e6 * r['cpu_ref'] / nv:.3f} "
                  f"(x{r['cpu_ref'] / r['cpu_new']:.2f}), |dR|/|R| {r['diff']:.1e}", flush=True)
    step_runs = []
    if args.steps > 0:
        step_runs.append(("default", args.steps, whole_steps("default", args.steps, comm)))
        if not args.quick:
            n3 = max(1, args.steps // 3)
            step_runs.append(("field_loop_3d", n3, whole_steps("field_loop_3d", n3, comm)))
    if comm.rank == 0:
        lines = report(args, rows, step_runs, comm)
        print("\n".join(lines))
        if not args.no_write and (args.results is not None or not args.quick):
            path = _report.Path(args.results) if args.results else _report.RESULTS
            _report.write_section("bench_residual" + (f" {comm.size} ranks"
                                                      if comm.size > 1 else ""), lines, path)
            print(f"written to {path}")


if __name__ == "__main__":
    main()
