"""Fixed costs of a run (start-up, initial moments, end of run) as ratios to one step.

Each configuration runs `flipfem run` (``flipfem.cli.main``, exactly what the command does) in
a fresh child process, serially, one thread, after an untimed warm-up child of the same run
(numba and FFCx compile into their disk caches, which the measured child loads: the figures
are those of a run "once compiled"). The child wraps, without changing what they do:

- ``flipfem.scene.load`` (reading and validating the scene; the trial evaluation of the
  initial condition, for a layer instability its eigenmode solve),
- ``Simulation.__init__`` (mesh, seeding, transfer, solver) and within it
  ``Transfer.moments_from_cell_field`` (the initial moments' mass-matrix CG),
- ``flipfem.run.io.write_provenance`` (scene.toml, versions.json),
- ``Simulation.totals`` (the diagnostics of a row: energies, helicity),
- ``Simulation.advance`` (one FLIP step; the first one separately),
- the end of the run's pictures (``plot.run_pictures``, ``plot.write_growth``),

and reports process CPU seconds (``time.process_time``, the child's own) beside wall seconds:
the CPU spent before the first step (from the interpreter's start: imports, scene, mesh,
forms, moments, provenance, the first diagnostics row), the moments and the end of the run,
each also as a ratio to the median CPU of the steps after the first, measured in the same
process. Targets: the moments at most one step; at most 1.5 CPU s before the first step
apart from the moments.

Usage::

    .venv/bin/python benchmarks/bench_startup.py           # writes its RESULTS.md section
    .venv/bin/python benchmarks/bench_startup.py --quick   # short runs, prints only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _report

#: name -> (scene, overrides, overrides of --quick)
CONFIGS = {
    "default scene (MHD KH 24x48), whole run": ("default", [], ["time.end=0.2"]),
    "field_loop_3d 16^3, CFL 1": (
        "field_loop_3d", ["mesh.cells=[16, 16, 16]", "time.end=0.1"],
        ["mesh.cells=[16, 16, 16]", "time.end=0.06"]),
    "field_loop_3d 32^3, CFL 1": (
        "field_loop_3d", ["mesh.cells=[32, 32, 32]", "time.end=0.05"],
        ["mesh.cells=[32, 32, 32]", "time.end=0.03"]),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short runs, prints only")
    p.add_argument("--only", default=None, help="the configurations whose name contains this")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--tag", default="", help="name of this run's RESULTS.md section")
    p.add_argument("--child", nargs=argparse.REMAINDER, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


# -- child ---------------------------------------------------------------------------------------
def child(argv) -> None:
    """Run ``flipfem run`` with ``argv`` and the phases timed; print their JSON last."""
    # CPU: process_time() counts from the process's start (the interpreter's start is in
    # it); wall from here
    wall0 = time.perf_counter()
    from flipfem import cli
    from flipfem import scene as scn
    from flipfem.run import flip, io, plot, simulation

    acc: dict = {"steps": [], "steps_wall": []}
    marks: dict = {}

    def wrap(owner, name, key, first=None):
        f = getattr(owner, name)

        def timed(*a, **k):
            if first and first not in marks:
                marks[first] = (time.process_time(), time.perf_counter() - wall0)
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                c, w = time.process_time() - c0, time.perf_counter() - t0
                if key == "steps":
                    acc["steps"].append(c)
                    acc["steps_wall"].append(w)
                    marks["last_step"] = (time.process_time(), time.perf_counter() - wall0)
                else:
                    cw = acc.setdefault(key, [0.0, 0.0])
                    cw[0] += c
                    cw[1] += w

        setattr(owner, name, timed)

    wrap(scn, "load", "scene")
    wrap(simulation.Simulation, "__init__", "simulation")
    wrap(flip.Transfer, "moments_from_cell_field", "moments")
    wrap(io, "write_provenance", "provenance")
    wrap(simulation.Simulation, "totals", "diagnostics")
    wrap(simulation.Simulation, "advance", "steps", first="first_step")
    wrap(plot, "run_pictures", "pictures")
    wrap(plot, "write_growth", "growth_picture")
    rc = cli.main(["run", *argv, "--quiet"])
    nan = (float("nan"),) * 2
    out = {"rc": rc, "total": [time.process_time(), time.perf_counter() - wall0],
           "before_first_step": list(marks.get("first_step", nan)),
           "after_last_step": list(marks.get("last_step", nan)), **acc}
    print(json.dumps(out))


# -- parent --------------------------------------------------------------------------------------
def run_child(scene, sets, folder) -> dict:
    cmd = [sys.executable, __file__, "--child", scene, "--out", str(folder)]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1")
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def median(xs):
    xs = sorted(xs)
    k = len(xs) // 2
    return xs[k] if len(xs) % 2 else 0.5 * (xs[k - 1] + xs[k])


def summarise(r: dict) -> dict:
    steps = r["steps"]
    later = steps[1:] or steps
    step = median(later)
    before = r["before_first_step"][0]
    moments = r.get("moments", [0.0, 0.0])[0]
    end_of_run = r["total"][0] - r["after_last_step"][0]
    pictures = r.get("pictures", [0.0])[0] + r.get("growth_picture", [0.0])[0]
    return {"step": step, "first_step": steps[0], "n_steps": len(steps), "before": before,
            "before_wall": r["before_first_step"][1], "moments": moments,
            "before_less_moments": before - moments, "scene": r.get("scene", [0.0])[0],
            "simulation": r.get("simulation", [0.0])[0],
            "provenance": r.get("provenance", [0.0])[0],
            "diagnostics_row": r.get("diagnostics", [0.0])[0] / max(r["n_rows"], 1),
            "pictures": pictures, "end": end_of_run, "total": r["total"][0],
            "total_wall": r["total"][1]}


def main():
    args = parse_args()
    if args.child is not None:
        child(args.child)
        return
    rows, results = [], []
    lines = _report.header("Fixed costs against one step (bench_startup.py)"
                           + (f", {args.tag}" if args.tag else ""))
    with tempfile.TemporaryDirectory(prefix="flipfem-startup-") as tmp:
        for name, (scene, sets, quick) in CONFIGS.items():
            if args.only and args.only not in name:
                continue
            sets = quick if args.quick else sets
            run_child(scene, sets, Path(tmp) / f"warm_{len(rows)}")
            load0 = _report.load_average()
            r = run_child(scene, sets, Path(tmp) / f"run_{len(rows)}")
            diag = Path(tmp) / f"run_{len(rows)}" / "diagnostics.csv"
            r["n_rows"] = max(len(diag.read_text().splitlines()) - 1, 1)
            s = summarise(r)
            results.append((name, s))
            rows.append([name, f"{s['n_steps']}", f"{s['step']:.3f}", f"{s['first_step']:.3f}",
                         f"{s['before']:.2f} ({s['before_wall']:.2f})",
                         f"{s['before_less_moments']:.2f}", f"{s['scene']:.2f}",
                         f"{s['provenance']:.2f}", f"{s['diagnostics_row']:.3f}",
                         f"{s['moments']:.2f}", f"{s['moments'] / s['step']:.2f}",
                         f"{s['end']:.2f}", f"{s['pictures']:.2f}",
                         f"{s['end'] / s['step']:.1f}",
                         f"{s['total']:.1f} ({s['total_wall']:.1f})",
                         f"{load0} / {_report.load_average()}"])
            print(json.dumps({"config": name, **s}), flush=True)
    head = ["run", "steps", "CPU s/step (median after the first)", "first step",
            "CPU before the first step (wall)", "of it not the moments", "scene load",
            "provenance", "diagnostics row", "initial moments", "moments / step",
            "end of run", "of it pictures", "end / step", "total CPU (wall)",
            "load before / after"]
    lines += ["- each run: an untimed warm-up child, then the measured child (`flipfem run`, "
              "wrapped phases); CPU seconds of the child process; 'CPU before the first step' "
              "counts from the interpreter's start (imports, scene load, mesh, seeding, forms, "
              "moments, provenance, the first diagnostics row)", "",
              *_report.table(head, rows), "",
              "- targets: initial moments / step <= 1; CPU before the first step, less the "
              "moments, <= 1.5 s", f"- load average at end: {_report.load_average()}", ""]
    print("\n".join(lines))
    if not args.no_write and not args.quick:
        _report.write_section("bench_startup" + (f" {args.tag}" if args.tag else ""), lines)
        print(f"written to {_report.RESULTS}")


if __name__ == "__main__":
    main()
