"""Cost per cell-step: CPU per cell-step, per simulated time, per phase and peak memory per cell.

The reference scenes of the comparison with Athena++ (whose figures were measured on this
kind of machine and are cited, not rebuilt: :data:`ATHENA`), each a whole run:

- the field loop (scene ``field_loop``) 128 x 64 to t = 2 at CFL 1 / 4 / 16,
- Orszag-Tang (scene ``orszag_tang``) 128^2 to t = 0.5,
- the Kelvin-Helmholtz layer (scene ``kelvin_helmholtz``, its time.dt dropped) 64^2 at CFL
  0.5 / 2 / 8 / 32 to t = 0.5,
- the 3D field loop (scene ``field_loop_3d``, CFL 1) at 16^3 / 32^3 / 48^3 for a few steps.

Each run is ``flipfem.run.simulation.run`` (what `flipfem run` does: diagnostics, outputs,
pictures) in a fresh child process, serially, one thread, after an untimed warm-up child of a
short run of the same scene (numba and FFCx compile into their disk caches). The child's
process CPU (``time.process_time``) is split by wrapping, without changing them, the step's
parts; each part's time is exclusive (what it calls that is itself a part is counted there):

- transfer: ``Transfer.to_grid`` / ``to_particles`` / ``move`` / ``even_out`` / ``end_step``
  (P2G, G2P, the relocation, the particle shifting, the moments' update),
- projection: ``Projection.project`` (the field's divergence cleaning),
- solve: ``LagrangianStep.begin`` / ``solve`` (SNES),
- diagnostics: ``Simulation.totals`` (a diagnostics row),
- other: the rest of the step loop (time step, bookkeeping, output writes),
- fixed: before the first step (imports, scene, mesh, seeding, forms, initial moments,
  provenance, the first row) and after the last (pictures, summary).

Reported: steps, cell-steps, CPU (and wall) of the run, microseconds of CPU per cell-step
(the step loop's CPU over cells x steps) and its inverse in M cell-steps per CPU second, CPU
per unit of simulated time, the parts' shares, and the peak resident memory (VmHWM) per cell,
whole and above the process's resident size after its imports. Ratios to Athena++ where the
same run was measured there.

Usage::

    .venv/bin/python benchmarks/bench_cost.py            # the reference runs; RESULTS.md
    .venv/bin/python benchmarks/bench_cost.py --quick    # small sizes and end times, prints
    .venv/bin/python benchmarks/bench_cost.py --only "3D" --tag "3D only"
    git worktree add ../before <rev>   # then this version against that one, alternating:
    .venv/bin/python benchmarks/bench_cost.py --against ../before --repeat 2 --tag "..."
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import _report

#: Athena++ on this kind of machine, one core (cited): whole-run CPU seconds, and the 2D MHD
#: rate; the KH figures are at equal accuracy of the growth rate, not the same run
ATHENA = {"field_loop 128x64 t=2": 6.0, "orszag_tang 128x128 t=0.5": 4.6}
ATHENA_RATE_2D_MHD = 1.5e6     # cell-steps per CPU s (1.4-1.6 M)
ATHENA_NOTES = ("Athena++ (measured on these machines, cited): field loop 128x64 to t = 2: "
                "6.0 CPU s; Orszag-Tang 128^2 to t = 0.5: 4.6 CPU s (1.4-1.6 M cell-steps per "
                "CPU s in 2D MHD); the KH layer at equal accuracy of its growth rate: 0.96 CPU s "
                "at 5 %, 2.1 CPU s at 1 %")
#: flipfem's figures before this benchmark's section (README's cost table then)
BEFORE = {"field_loop 128x64 t=2 CFL 1": "39.4 CPU s (15x per cell-step)",
          "field_loop 128x64 t=2 CFL 4": "16.3 CPU s (25x)",
          "field_loop 128x64 t=2 CFL 16": "8.5 CPU s (51x)",
          "orszag_tang 128x128 t=0.5": "159 CPU s (38x)"}


def _configs(quick: bool):
    """(label, Athena key, scene, overrides, cfl or None) of each run."""
    out = []
    fl = ("64, 32", 0.5) if quick else ("128, 64", 2.0)
    for cfl in ((1, 16) if quick else (1, 4, 16)):
        out.append((f"field_loop {fl[0].replace(', ', 'x')} t={fl[1]:g} CFL {cfl}",
                    f"field_loop {fl[0].replace(', ', 'x')} t={fl[1]:g}", "field_loop",
                    [f"mesh.cells=[{fl[0]}]", f"time.end={fl[1]}"], cfl))
    ot = ("64, 64", 0.1) if quick else ("128, 128", 0.5)
    out.append((f"orszag_tang {ot[0].replace(', ', 'x')} t={ot[1]:g}",
                f"orszag_tang {ot[0].replace(', ', 'x')} t={ot[1]:g}", "orszag_tang",
                [f"mesh.cells=[{ot[0]}]", f"time.end={ot[1]}"], None))
    kh = ("32, 32", 0.2) if quick else ("64, 64", 0.5)
    for cfl in ((0.5, 8) if quick else (0.5, 2, 8, 32)):
        out.append((f"kelvin_helmholtz {kh[0].replace(', ', 'x')} t={kh[1]:g} CFL {cfl:g}",
                    None, "kelvin_helmholtz", [f"mesh.cells=[{kh[0]}]", f"time.end={kh[1]}"],
                    cfl))
    sizes = ((16, 0.05),) if quick else ((16, 0.2), (32, 0.05), (48, 0.03))
    for n, end in sizes:
        out.append((f"field_loop_3d {n}^3 t={end:g} CFL 1", None, "field_loop_3d",
                    [f"mesh.cells=[{n}, {n}, {n}]", f"time.end={end}"], None))
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="small sizes and end times (a few minutes), prints only")
    p.add_argument("--only", default=None,
                   help="the runs whose label contains this (any case)")
    p.add_argument("--skip", default=None,
                   help="leave out the runs whose label contains this (any case)")
    p.add_argument("--against", default=None, metavar="DIR",
                   help="also run each configuration with the flipfem of another checkout "
                        "(e.g. `git worktree add DIR <rev>`), alternating with this one, and "
                        "report this version's CPU over that one's")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs of each configuration (each version); the least CPU is kept")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--tag", default="", help="name of this run's RESULTS.md section")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


# -- child ---------------------------------------------------------------------------------------
def child(spec: dict) -> None:
    """One run with its parts timed (exclusive CPU); print the figures' JSON last."""
    wall0 = time.perf_counter()
    from mpi4py import MPI

    from flipfem import scene as scn
    from flipfem.field import projection
    from flipfem.grid import solver
    from flipfem.run import flip, simulation

    rss_imports = _report.status_kb()["VmRSS"]
    parts = ("transfer", "projection", "solve", "diagnostics")
    acc = dict.fromkeys(parts, 0.0)
    stack: list[float] = []     # CPU of the parts called from the part being timed
    state = {"first": None, "last": None, "steps": 0, "at_last": None, "dt": []}

    def wrap(owner, name, key):
        f = getattr(owner, name)

        def timed(*a, **k):
            stack.append(0.0)
            c0 = time.process_time()
            try:
                return f(*a, **k)
            finally:
                c = time.process_time() - c0
                inner = stack.pop()
                acc[key] += c - inner
                if stack:
                    stack[-1] += c

        setattr(owner, name, timed)

    for name in ("to_grid", "to_particles", "move", "even_out", "end_step"):
        wrap(flip.Transfer, name, "transfer")
    wrap(projection.Projection, "project", "projection")
    wrap(solver.LagrangianStep, "begin", "solve")
    wrap(solver.LagrangianStep, "solve", "solve")
    wrap(simulation.Simulation, "totals", "diagnostics")
    advance = simulation.Simulation.advance

    def timed_advance(self, *a, **k):
        if state["first"] is None:
            state["first"] = (time.process_time(), time.perf_counter() - wall0)
            for key in parts:      # the parts' CPU before the first step is fixed cost
                acc[key] = 0.0
        info = advance(self, *a, **k)
        state["steps"] += 1
        state["dt"].append(float(info.get("dt", 0.0)))
        state["last"] = (time.process_time(), time.perf_counter() - wall0)
        state["at_last"] = dict(acc)
        return info

    simulation.Simulation.advance = timed_advance
    path = scn.resolve(spec["scene"])
    raw = tomllib.loads(path.read_text())
    sets = list(spec["sets"])
    if spec["cfl"] is not None:
        raw.setdefault("time", {}).pop("dt", None)
        sets.append(f"time.cfl={spec['cfl']}")
    origins = scn.apply_overrides(raw, sets)
    scene = scn.validate(raw, str(path), base_dir=path.parent, origins=origins,
                         default_name=path.stem)
    simulation.run(scene, folder=spec["out"], quiet=True, comm=MPI.COMM_WORLD)
    total = (time.process_time(), time.perf_counter() - wall0)
    mem = _report.status_kb()
    # the diagnostics rows after the last step (the end's row) are the fixed cost's
    loop_parts = state["at_last"] or acc
    cells = 1
    for c in scene.mesh.cells:
        cells *= int(c)
    print(json.dumps({"cells": cells, "steps": state["steps"], "t_end": scene.time.end,
                      "dt_mean": sum(state["dt"]) / max(len(state["dt"]), 1),
                      "first": state["first"], "last": state["last"], "total": total,
                      "parts": loop_parts, "peak_kb": mem["VmHWM"],
                      "rss_imports_kb": rss_imports}))


# -- parent --------------------------------------------------------------------------------------
def run_child(spec: dict, source: str | None = None) -> dict:
    """One run in a fresh child process; ``source``: a checkout of flipfem (a git worktree
    of another version) that the child imports instead of this one."""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1")
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(source).resolve()), *filter(None, [env.get("PYTHONPATH")])])
    cmd = [sys.executable, __file__, "--child", json.dumps(spec)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env,
                       cwd=None if source is None else str(Path(source).resolve()))
    if p.returncode:
        sys.exit(f"{spec} failed:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def figures(r: dict) -> dict:
    loop_cpu = r["last"][0] - r["first"][0]
    loop_wall = r["last"][1] - r["first"][1]
    cell_steps = r["cells"] * r["steps"]
    parts = dict(r["parts"])
    parts["other"] = loop_cpu - sum(parts.values())
    parts["fixed"] = r["total"][0] - loop_cpu
    return {"cpu": r["total"][0], "wall": r["total"][1], "loop_cpu": loop_cpu,
            "loop_wall": loop_wall, "cell_steps": cell_steps,
            "us_per_cell_step": 1e6 * loop_cpu / cell_steps,
            "rate": cell_steps / loop_cpu, "rate_whole": cell_steps / r["total"][0],
            "cpu_per_time": r["total"][0] / r["t_end"], "parts": parts,
            "peak_kb_per_cell": r["peak_kb"] / r["cells"],
            "above_imports_kb_per_cell": (r["peak_kb"] - r["rss_imports_kb"]) / r["cells"]}


PART_NAMES = ("transfer", "solve", "projection", "diagnostics", "other", "fixed")


def report(args, rows_in, lines) -> list[str]:
    """``lines`` (the header, made before the runs) and the table."""
    lines = list(lines)
    lines += ["- each run: `flipfem.run.simulation.run` of the scene with the overrides (the "
              "whole run: diagnostics, outputs, pictures) in a fresh child process after an "
              "untimed warm-up child; CPU = the child's process CPU seconds; per cell-step "
              "and M cell-steps / CPU s from the step loop's CPU (first step to last), "
              "'whole' from the run's CPU; parts exclusive, % of the run's CPU; peak memory "
              "VmHWM per cell (and above the RSS after the imports)",
              f"- {ATHENA_NOTES}"]
    if args.against:
        rev = subprocess.run(["git", "-C", args.against, "log", "-1", "--format=%h %s"],
                             capture_output=True, text=True).stdout.strip()[:90]
        rev = rev or "not a git checkout"
        lines += [f"- other version: the flipfem of `{args.against}` ({rev}), each "
                  "configuration run alternately with this one "
                  f"{args.repeat} time(s); the least step-loop CPU of each is kept"]
    lines += [""]
    head = ["run", "cells", "steps", "CPU s (wall)", "load before / after", "us CPU / cell-step",
            "M cell-steps / CPU s (whole run)", "CPU s / sim. time",
            *(f"{p} %" for p in PART_NAMES), "peak KB / cell (above imports)",
            "Athena++ CPU ratio (per cell-step)", "before"]
    if args.against:
        head += ["other version: CPU s, us / cell-step", "this / other (step loop CPU)"]
    body = []
    for label, athena, f, load, other in rows_in:
        cpu = f["cpu"]
        ratio = ""
        if athena in ATHENA:
            ratio = (f"{cpu / ATHENA[athena]:.1f}x "
                     f"({ATHENA_RATE_2D_MHD / f['rate']:.0f}x)")
        elif "field_loop_3d" not in label and "kelvin" not in label:
            ratio = f"({ATHENA_RATE_2D_MHD / f['rate']:.0f}x)"
        body.append([label, f"{f['cell_steps'] // max(f['steps'], 1):,}"
                     if "steps" in f else "", f"{f['steps']}",
                     f"{cpu:.1f} ({f['wall']:.1f})", load,
                     f"{f['us_per_cell_step']:.2f}",
                     f"{f['rate'] / 1e6:.3f} ({f['rate_whole'] / 1e6:.3f})",
                     f"{f['cpu_per_time']:.1f}",
                     *(f"{100 * f['parts'][p] / cpu:.0f}" for p in PART_NAMES),
                     f"{f['peak_kb_per_cell']:.1f} ({f['above_imports_kb_per_cell']:.1f})",
                     ratio, BEFORE.get(label, "")])
        if args.against:
            body[-1] += [f"{other['cpu']:.1f}, {other['us_per_cell_step']:.2f}",
                         f"{f['loop_cpu'] / other['loop_cpu']:.3f}"]
    lines += [*_report.table(head, body), "",
              f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = parse_args()
    if args.child is not None:
        child(json.loads(args.child))
        return
    rows = []
    warmed = set()
    header = _report.header("Cost per cell-step (bench_cost.py)"
                            + (f", {args.tag}" if args.tag else ""))
    with tempfile.TemporaryDirectory(prefix="flipfem-cost-") as tmp:
        for k, (label, athena, scene, sets, cfl) in enumerate(_configs(args.quick)):
            low = label.lower()   # --only 3D matches field_loop_3d
            if ((args.only and args.only.lower() not in low)
                    or (args.skip and args.skip.lower() in low)):
                continue
            sources = [None] + ([args.against] if args.against else [])
            if scene not in warmed:     # compile: a short run of the scene at this size
                warm = [s for s in sets if not s.startswith("time.end")]
                for src in sources:
                    run_child({"scene": scene, "sets": [*warm, "time.end=1e-3"], "cfl": cfl,
                               "out": str(Path(tmp) / f"warm_{k}_{src is None}")}, src)
                warmed.add(scene)
            load0 = _report.load_average()
            t0 = time.perf_counter()
            best = {}
            for rep in range(max(args.repeat, 1)):     # alternating: the same conditions
                for src in sources:
                    r = run_child({"scene": scene, "sets": sets, "cfl": cfl,
                                   "out": str(Path(tmp) / f"run_{k}_{rep}_{src is None}")},
                                  src)
                    f = figures(r)
                    f["steps"] = r["steps"]
                    if src not in best or f["loop_cpu"] < best[src]["loop_cpu"]:
                        best[src] = f
            f = best[None]
            load = f"{load0} / {_report.load_average()}"
            rows.append((label, athena, f, load, best.get(args.against)))
            print(f"{label}: {f['steps']} steps, {f['cpu']:.1f} CPU s ({f['wall']:.1f} wall, "
                  f"{time.perf_counter() - t0:.1f} with the children's start), "
                  f"{f['us_per_cell_step']:.2f} us/cell-step, load {load}"
                  + (f"; other version {best[args.against]['us_per_cell_step']:.2f} us/cell-step"
                     if args.against else ""), flush=True)
    lines = report(args, rows, header)
    print("\n".join(lines))
    if not args.no_write and not args.quick:
        _report.write_section("bench_cost" + (f" {args.tag}" if args.tag else ""), lines)
        print(f"written to {_report.RESULTS}")


if __name__ == "__main__":
    main()
