"""Strong and weak scaling of whole FLIP steps on 1 and 2 ranks (the machine has 2 cores).

For each rank count the script starts itself under ``mpirun`` (``--worker``), builds the scene,
takes one warm-up step and then ``--steps`` timed steps. Per step it records the wall time
(the slowest rank's), the CPU time of each rank (``time.process_time``: a rank that waits in a
collective on a busy machine shows wall >> CPU), the Newton and Krylov iterations (identical
on any rank count when the numerics are right) and the load average before and after.

- strong scaling: the same mesh on 1 and 2 ranks; efficiency = T1 / (2 T2);
- weak scaling (unless ``--no-weak``): the box and its cells doubled along the first direction
  on 2 ranks (twice the cells and particles, the same cell size and step); efficiency =
  T1 / T2;
- the machine's own ceiling (unless ``--no-pair``): two independent serial runs at once, no
  MPI; T1 / T1' is what two processes sharing the memory bus, the caches and the machine get
  without any communication, the best a weak-scaling run can reach here. Weak efficiency
  below it is the cost of the parallel algorithm (halo exchanges, waits, migration).

Efficiencies mean something only on an otherwise idle machine: the load average is printed
beside every figure.

Usage::

    .venv/bin/python benchmarks/bench_mpi.py                          # KH 128^2, strong + weak
    .venv/bin/python benchmarks/bench_mpi.py --scene field_loop_3d --cells 32,32,32 \\
        --per-cell 2,2,2 --tag "3D MHD 32^3"
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import _report

HERE = Path(__file__).resolve().parent


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="kelvin_helmholtz")
    p.add_argument("--cells", default="128,128")
    p.add_argument("--per-cell", default="4,4")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--no-weak", action="store_true", help="strong scaling only")
    p.add_argument("--no-pair", action="store_true",
                   help="skip the reference of two serial runs at once")
    p.add_argument("--tag", default="", help="RESULTS.md section name suffix")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args(argv)


#: PETSc events whose time per step is reported (PETSc's log, inclusive times: KSPSolve holds
#: PCApply and the Krylov method's MatMult; SNESFunctionEval is flipfem's residual)
PETSC_EVENTS = ("SNESSolve", "SNESFunctionEval", "KSPSolve", "PCSetUp", "PCApply", "MatMult",
                "VecMDot", "VecNorm", "MatAssemblyEnd", "MatMatMultSym", "MatTranspose")

#: the phases of a step timed on each rank: (label, object attribute path, method)
PHASES = (("P2G (deposits, mass matrix + solve, projection)", "transfer", "to_grid"),
          ("  of which projection (magnetic)", "transfer", "magnetic_field"),
          ("implicit solve (SNES)", "step_solver", "solve"),
          ("G2P", "transfer", "to_particles"),
          ("move + relocate/migrate", "transfer", "move"),
          ("even-out (particle shifting) + relocate", "transfer", "even_out"))


def _timed(fn, acc: list) -> callable:
    """fn, adding its wall and process CPU time of every call to acc[0], acc[1]."""
    def wrapper(*a, **k):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*a, **k)
        finally:
            acc[0] += time.perf_counter() - t0
            acc[1] += time.process_time() - c0
    return wrapper


def worker(args) -> None:
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from mpi4py import MPI
    from petsc4py import PETSc

    from flipfem import scene as scn
    from flipfem.grid import syncs
    from flipfem.run import simulation

    comm = MPI.COMM_WORLD
    PETSc.Log.begin()   # PETSc's own event times (PETSC_EVENTS), for the table of PETSc's part
    over = [f"mesh.cells=[{args.cells}]", f"particles.per_cell=[{args.per_cell}]",
            "output.particles=false", *args.set]
    sim = simulation.Simulation(scn.load(args.scene, over), comm)
    sim.advance()
    events0 = {e: PETSc.Log.Event(e).getPerfInfo() for e in PETSC_EVENTS}
    phase_acc = {label: [0.0, 0.0] for label, _, _ in PHASES}
    for label, obj, meth in PHASES:
        target = getattr(sim, obj)
        setattr(target, meth, _timed(getattr(target, meth), phase_acc[label]))
    walls, cpus, infos = [], [], []
    for _ in range(args.steps):
        comm.Barrier()
        t0, c0 = time.perf_counter(), time.process_time()
        info = sim.advance()
        wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        cpu = comm.allgather(time.process_time() - c0)
        walls.append(wall)
        cpus.append(cpu)
        infos.append(info)
    phases = comm.gather({k: [v[0] / args.steps, v[1] / args.steps]
                          for k, v in phase_acc.items()}, root=0)
    events = {}
    for e in PETSC_EVENTS:
        a, b = events0[e], PETSc.Log.Event(e).getPerfInfo()
        events[e] = [(b["time"] - a["time"]) / args.steps, (b["count"] - a["count"]) / args.steps,
                     (b["numReductions"] - a["numReductions"]) / args.steps]
    events = comm.gather(events, root=0)
    # one more step with the synchronisations counted (slow: not timed)
    with syncs.count() as c:
        cinfo = sim.advance()
    counted = comm.gather({"counts": dict(c), "calls": dict(c.calls),
                           "krylov": cinfo["krylov_iterations"],
                           "snes": cinfo["snes_iterations"]}, root=0)
    n = comm.allreduce(len(sim.store), op=MPI.SUM)
    sim.destroy()
    if comm.rank == 0:
        print("RESULT " + json.dumps({
            "ranks": comm.size, "cells": args.cells, "particles": n,
            "wall": sum(walls) / len(walls),
            "cpu": [sum(c[r] for c in cpus) / len(cpus) for r in range(comm.size)],
            "snes": sum(i["snes_iterations"] for i in infos) / len(infos),
            "krylov": sum(i["krylov_iterations"] for i in infos) / len(infos),
            "phases": phases, "events": events, "syncs": counted}), flush=True)


def _command(args, ranks: int, cells: str, extra=()) -> list[str]:
    cmd = [sys.executable, "-m", "mpi4py", str(Path(__file__).resolve()), "--worker",
           "--scene", args.scene, "--cells", cells, "--per-cell", args.per_cell,
           "--steps", str(args.steps)]
    for s in [*args.set, *extra]:
        cmd += ["--set", s]
    if ranks > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", str(ranks), *cmd]
    return cmd


def launch(args, ranks: int, cells: str, extra=(), copies: int = 1) -> dict:
    """Run the worker on ``ranks`` ranks; with ``copies`` > 1 that many independent runs at
    once (the result is the slowest one's, the others' wall times in ``walls``)."""
    cmds = [_command(args, ranks, cells, extra) for _ in range(copies)]
    env = dict(os.environ, OMPI_MCA_mpi_yield_when_idle="1", NUMBA_NUM_THREADS="1")
    load0 = _report.load_average()
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env, cwd=HERE.parent) for c in cmds]
    outs = []
    for cmd, pr in zip(cmds, procs, strict=True):
        stdout, stderr = pr.communicate()
        if pr.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{stderr[-3000:]}")
        line = next(x for x in stdout.splitlines() if x.startswith("RESULT "))
        outs.append(json.loads(line[len("RESULT "):]))
    out = max(outs, key=lambda o: o["wall"])
    out["walls"] = [o["wall"] for o in outs]
    out["load"] = f"{load0} -> {_report.load_average()}"
    return out


def main():
    args = parse_args()
    if args.worker:
        worker(args)
        return
    from flipfem import scene as scn

    cells = [int(c) for c in args.cells.split(",")]
    weak_cells = ",".join(map(str, [2 * cells[0], *cells[1:]]))
    # weak scaling keeps the cells' size (and so dt): the box is doubled along the first
    # direction too (a periodic direction holds two wavelengths then)
    size = list(scn.load(args.scene, [f"mesh.cells=[{args.cells}]", *args.set]).mesh.size)
    weak_size = "mesh.size=[" + ", ".join(map(repr, [2 * size[0], *size[1:]])) + "]"
    runs = [("1 rank", launch(args, 1, args.cells)), ("2 ranks, same mesh",
                                                      launch(args, 2, args.cells))]
    if not args.no_weak:
        runs.append(("2 ranks, twice the mesh", launch(args, 2, weak_cells, [weak_size])))
    if not args.no_pair:
        runs.append(("2 serial runs at once (no MPI)", launch(args, 1, args.cells, copies=2)))
    t1 = runs[0][1]["wall"]
    head = ["run", "cells", "particles", "wall ms/step", "CPU ms/step per rank", "SNES/step",
            "Krylov/step", "efficiency", "load average (1, 5, 15 min) before -> after"]
    body = []
    for name, r in runs:
        if r["ranks"] > 1:
            eff = (f"{t1 / (2 * r['wall']):.2f} (strong)" if r["cells"] == args.cells
                   else f"{t1 / r['wall']:.2f} (weak)")
        else:
            eff = "1" if len(r["walls"]) == 1 else f"{t1 / r['wall']:.2f} (shared machine)"
        walls = " / ".join(f"{1e3 * w:.0f}" for w in r["walls"])
        body.append([name, r["cells"].replace(",", "x"), f"{r['particles']:,}",
                     walls, " / ".join(f"{1e3 * c:.0f}" for c in r["cpu"]),
                     f"{r['snes']:.1f}", f"{r['krylov']:.1f}", eff, r["load"]])
    title = "Strong and weak scaling, 1 -> 2 ranks (bench_mpi.py)"
    lines = _report.header(title + (f", {args.tag}" if args.tag else ""))
    lines += [f"- scene `{args.scene}`, {args.per_cell.replace(',', ' x ')} particles per cell, "
              f"{args.steps} timed steps after one warm-up; overrides: "
              f"{', '.join(args.set) or 'none'}", "", *_report.table(head, body), ""]
    lines += phase_table(runs) + event_table(runs) + sync_table(runs)
    print("\n".join(lines))
    if not args.no_write:
        _report.write_section("bench_mpi" + (f" {args.tag}" if args.tag else ""), lines)


def phase_table(runs) -> list[str]:
    """Wall and process CPU time per phase and rank, ms per step."""
    head = ["phase"] + [f"{name}: wall / CPU ms per rank" for name, _ in runs]
    body = []
    for label, _, _ in PHASES:
        row = [label]
        for _, r in runs:
            row.append(" ; ".join(f"{1e3 * p[label][0]:.0f} / {1e3 * p[label][1]:.0f}"
                                  for p in r["phases"]))
        body.append(row)
    row = ["whole step"]
    for _, r in runs:
        row.append(" ; ".join(f"{1e3 * r['wall']:.0f} / {1e3 * c:.0f}" for c in r["cpu"]))
    body.append(row)
    return ["### Phases of one step (wall / process CPU ms per step, rank 0 ; rank 1)", "",
            *_report.table(head, body, align="l" + "r" * len(runs)), ""]


def event_table(runs) -> list[str]:
    """PETSc's own events per step and rank: ms (calls)."""
    head = ["PETSc event"] + [f"{name}: ms (calls) per rank" for name, _ in runs]
    body = []
    for e in PETSC_EVENTS:
        row = [e]
        for _, r in runs:
            row.append(" ; ".join(f"{1e3 * ev[e][0]:.1f} ({ev[e][1]:.0f})"
                                  for ev in r["events"]))
        body.append(row)
    return ["### PETSc's part of a step (its log: inclusive times, ms per step (calls), rank 0 "
            "; rank 1)", "", *_report.table(head, body, align="l" + "r" * len(runs)), ""]


def sync_table(runs) -> list[str]:
    """The synchronisations flipfem calls in one step (flipfem.grid.syncs), rank 0's."""
    head = ["run", "residuals", "Krylov", "halo exchanges / residual",
            "reductions / residual", "all-to-all / residual", "PETSc mat-mults / residual",
            "halo exchanges / step", "reductions / step", "all-to-all / step"]
    body = []
    runs = [(name, r) for name, r in runs if len(r["walls"]) == 1]
    for name, r in runs:
        s = r["syncs"][0]
        c, n = s["counts"], max(s["counts"].get("residuals", 0), 1)

        def g(k, c=c):
            return c.get(k, 0)
        body.append([name, str(g("residuals")), str(s["krylov"]),
                     f"{g('residual_halo') / n:.1f}", f"{g('residual_reduction') / n:.1f}",
                     f"{g('residual_alltoall') / n:.1f}", f"{g('residual_petsc_mult') / n:.1f}",
                     str(g("halo")), str(g("reduction")), str(g("alltoall"))])
    calls = runs[-1][1]["syncs"][0]["calls"]  # the last MPI run's
    detail = ", ".join(f"`{k}` {v}" for k, v in sorted(calls.items()))
    return ["### Synchronisations of one step (flipfem.grid.syncs; PETSc's own inside SNES/KSP not "
            "counted)", "", *_report.table(head, body), "",
            f"- calls in the last run's counted step (rank 0): {detail}", ""]


if __name__ == "__main__":
    main()
