"""Memory per cell: peak RSS against cells and particles, 2D and 3D, hydro and MHD.

Each configuration runs in a fresh child process (so that its peak is its own), serially, one
thread: the scene's mesh, then ``Simulation`` (seeding, the transfer, the Lagrangian solver,
the moments' start), then ``--steps`` FLIP steps. The child records the resident set (VmRSS)
and its peak (VmHWM, from /proc/self/status) after each stage, numpy's own allocations
(tracemalloc: the live total after each stage and the peak within the steps), and, at the end,
an inventory of what holds the bytes:

- particle arrays (``store.arrays()``) and mesh tables (the numpy arrays of the LogicalMesh,
  its replicated structured tables and caches);
- PETSc matrices reachable from the simulation (AIJ/BAIJ: allocated nonzeros x 12 B, values
  and column indices) and numpy / DOLFINx arrays held by the transfer, the solver and its terms;
- numpy temporaries of a step: the tracemalloc peak within a step above the live total;
- the rest of the RSS growth (not numpy): PETSc/DOLFINx objects that keep their memory in C++
  (DOLFINx meshes, dofmaps, function spaces, PETSc vectors, the KSP/PC set-ups such as the
  projection's AMG hierarchy), glibc arena slack.

A warm-up child runs first (numba and FFCx compile into their disk caches, which the
measured runs then load). The bytes per cell are the slope between the two sizes of a
configuration (fixed costs: libraries, compiled code, cancel), and the peak RSS over the cells
of the larger size.

Usage::

    .venv/bin/python benchmarks/bench_memory.py           # writes RESULTS.md
    .venv/bin/python benchmarks/bench_memory.py --quick   # small sizes, prints only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import _report

#: name -> (scene, overrides per size (small, large)); per-cell particle counts as the scenes
CONFIGS = {
    "2D hydro (kelvin_helmholtz, 4x4/cell)": (
        "kelvin_helmholtz", (["mesh.cells=[64, 64]"], ["mesh.cells=[128, 128]"])),
    "2D MHD (orszag_tang, scene's per-cell)": (
        "orszag_tang", (["mesh.cells=[64, 64]"], ["mesh.cells=[128, 128]"])),
    "3D hydro (graded_box_3d, walls, 2^3/cell)": (
        "graded_box_3d", (["mesh.cells=[16, 8, 8]"], ["mesh.cells=[32, 16, 16]"])),
    "3D MHD (field_loop_3d, 2^3/cell)": (
        "field_loop_3d", (["mesh.cells=[8, 8, 16]"], ["mesh.cells=[16, 16, 32]"])),
}
QUICK = {k: (s, (o[0], o[0])) for k, (s, o) in CONFIGS.items()}
TARGET_KB_PER_CELL = 5.0  # 3D MHD


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the small sizes only, no RESULTS.md")
    p.add_argument("--steps", type=int, default=2, help="FLIP steps per run (default 2)")
    p.add_argument("--only", default=None, help="run the configurations whose name contains this")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--no-write", action="store_true", help="print only")
    return p.parse_args(argv)


# -- child ---------------------------------------------------------------------------------------
def _walk(obj, path, seen, depth=0):
    """(path, object) of everything reachable from ``obj`` through flipfem objects' attributes,
    dicts, lists and tuples."""
    if id(obj) in seen or depth > 5:
        return
    seen.add(id(obj))
    yield path, obj
    if isinstance(obj, dict):
        children = [(f"{path}[{k!r}]", v) for k, v in obj.items()]
    elif isinstance(obj, list | tuple):
        children = [(f"{path}[{i}]", v) for i, v in enumerate(obj)]
    elif hasattr(obj, "__dict__") and type(obj).__module__.startswith("flipfem"):
        children = [(f"{path}.{k}", v) for k, v in vars(obj).items()]
    else:
        children = []
    for p, c in children:
        yield from _walk(c, p, seen, depth + 1)


def child(spec: str) -> None:
    import tracemalloc

    os.environ["NUMBA_NUM_THREADS"] = "1"
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc

    from flipfem import scene as scn
    from flipfem.geometry import mesh
    from flipfem.run import simulation

    name, overrides, steps = json.loads(spec)
    sc = scn.load(name, overrides)
    rec = {"stages": {}}
    rec["stages"]["imports"] = _report.status_kb()
    tracemalloc.start()
    lm = mesh.from_scene(sc, MPI.COMM_WORLD)
    rec["stages"]["mesh"] = _report.status_kb() | {"numpy": tracemalloc.get_traced_memory()[0]}
    sim = simulation.Simulation(sc, lm=lm)
    rec["stages"]["simulation"] = (_report.status_kb()
                                   | {"numpy": tracemalloc.get_traced_memory()[0]})
    step_peak = 0
    for k in range(steps):
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        sim.advance()
        cur, peak = tracemalloc.get_traced_memory()
        step_peak = max(step_peak, peak - before)
        rec["stages"][f"step {k + 1}"] = _report.status_kb() | {"numpy": cur}
    # inventory
    store = sim.store
    inv = {"particle arrays": sum(a.nbytes for a in store.arrays().values())}
    mesh_arrays = [v for v in list(vars(lm).values()) + list(lm._cache.values())
                   if isinstance(v, np.ndarray)]
    mesh_arrays += [a for v in vars(lm).values() if isinstance(v, tuple)
                    for a in v if isinstance(a, np.ndarray)]
    inv["mesh tables (replicated structured + caches)"] = sum(a.nbytes for a in mesh_arrays)
    counted = {id(a) for a in mesh_arrays} | {id(a) for a in store.arrays().values()}
    mats, arrays, big = 0, 0, {}
    for path, o in _walk({"transfer": sim.transfer, "solver": sim.step_solver}, "sim", set()):
        if isinstance(o, PETSc.Mat) and o.handle and o.getType() in ("seqaij", "seqbaij",
                                                                      "mpiaij", "mpibaij"):
            nz = int(o.getInfo()["nz_allocated"])
            size = nz * 12 + o.getSize()[0] * 4
            mats += size
            big[f"PETSc Mat {path.removeprefix('sim')} ({o.getType()}, {o.getSize()[0]} "
                f"rows, block {o.getBlockSize()}, {nz:,} nonzeros allocated)"] = size
            continue
        a = o if isinstance(o, np.ndarray) else (
            o.x.array if hasattr(o, "x") and hasattr(o.x, "array") else None)
        if a is not None and id(a) not in counted:
            counted.add(id(a))
            arrays += a.nbytes
            if a.nbytes > 2**19:
                big[f"array {path.removeprefix('sim')} {a.shape}"] = a.nbytes
    inv["PETSc matrices (AIJ/BAIJ, values + indices)"] = mats
    inv["numpy / DOLFINx arrays of transfer and solver"] = arrays
    inv["numpy temporaries within a step (peak)"] = step_peak
    rec["inventory"] = inv
    rec["largest"] = dict(sorted(big.items(), key=lambda kv: -kv[1])[:10])
    rec["cells"] = lm.num_cells_global
    rec["particles"] = len(store)
    rec["numpy_live"] = tracemalloc.get_traced_memory()[0]
    print("RESULT " + json.dumps(rec), flush=True)


# -- parent --------------------------------------------------------------------------------------
def run_child(name, overrides, steps):
    cmd = [sys.executable, __file__, "--child", json.dumps([name, overrides, steps])]
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"child failed ({name} {overrides}):\n{out.stderr[-3000:]}")


def kb(x):
    return f"{x / 1024:.0f}"


def report(results, args):
    lines = _report.header("Memory per cell (bench_memory.py)")
    lines += ["- each run a fresh serial process, one thread; RSS and its peak (VmHWM) from "
              "/proc/self/status, numpy allocations from tracemalloc; "
              f"{args.steps} FLIP steps after the set-up; KB = 1024 B",
              "- per cell: the slope between the two sizes (fixed costs cancel); `peak / cell` "
              "is the larger size's peak RSS over its cells (fixed costs included)", ""]
    head = ["configuration", "cells", "particles", "RSS after imports MB", "peak RSS MB",
            "peak / cell KB", "slope: peak KB/cell", "slope: numpy live KB/cell"]
    body = []
    for name, (small, large) in results.items():
        for r in (small, large):
            last = list(r["stages"].values())[-1]
            slope = ""
            if r is large and large["cells"] != small["cells"]:
                dc = large["cells"] - small["cells"]
                hs = list(small["stages"].values())[-1]["VmHWM"]
                slope_num = (large["numpy_live"] - small["numpy_live"]) / dc / 1024
                slope = (f"{(last['VmHWM'] - hs) / dc:.2f}", f"{slope_num:.2f}")
            body.append([name if r is small else "", f"{r['cells']:,}", f"{r['particles']:,}",
                         f"{r['stages']['imports']['VmRSS'] / 1024:.0f}",
                         f"{last['VmHWM'] / 1024:.0f}",
                         f"{last['VmHWM'] / r['cells']:.1f}", *(slope or ("", ""))])
    lines += [*_report.table(head, body), ""]
    for name, (small, large) in results.items():
        r = large
        dc = large["cells"] - small["cells"]
        lines += [f"### {name}: breakdown at {r['cells']:,} cells, {r['particles']:,} particles",
                  ""]
        head = ["where", "MB", "B/cell", "slope B/cell" if dc else "-"]
        body = []
        for key, val in r["inventory"].items():
            sl = f"{(val - small['inventory'][key]) / dc:.0f}" if dc else ""
            body.append([key, f"{val / 2**20:.1f}", f"{val / r['cells']:.0f}", sl])
        st = r["stages"]
        growth = {"set-up: mesh": st["mesh"]["VmRSS"] - st["imports"]["VmRSS"],
                  "set-up: Simulation (seed, transfer, solver, moments)":
                      st["simulation"]["VmRSS"] - st["mesh"]["VmRSS"],
                  "first step (first solves: KSP/PC set-up, AMG)":
                      st["step 1"]["VmHWM"] - st["simulation"]["VmRSS"]}
        for key, val in growth.items():
            s = small["stages"]
            sval = {"set-up: mesh": s["mesh"]["VmRSS"] - s["imports"]["VmRSS"],
                    "set-up: Simulation (seed, transfer, solver, moments)":
                        s["simulation"]["VmRSS"] - s["mesh"]["VmRSS"],
                    "first step (first solves: KSP/PC set-up, AMG)":
                        s["step 1"]["VmHWM"] - s["simulation"]["VmRSS"]}[key]
            sl = f"{(val - sval) * 1024 / dc:.0f}" if dc else ""
            body.append([f"RSS growth, {key}", f"{val / 1024:.1f}",
                         f"{val * 1024 / r['cells']:.0f}", sl])
        last = list(st.values())[-1]
        other = last["VmHWM"] * 1024 - st["imports"]["VmRSS"] * 1024 - r["numpy_live"] \
            - r["inventory"]["numpy temporaries within a step (peak)"]
        body.append(["peak RSS - imports - numpy live - step temporaries (C/C++: PETSc, "
                     "DOLFINx, hypre, compiled code, arena slack)", f"{other / 2**20:.1f}",
                     f"{other / r['cells']:.0f}", ""])
        lines += [*_report.table(head, body), "", "Largest single holders (of the rows above):",
                  ""]
        lines += [f"- {k}: {v / 2**20:.1f} MB, {v / r['cells']:.0f} B/cell"
                  for k, v in r["largest"].items()]
        lines += [""]
    lines += [f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = parse_args()
    if args.child:
        child(args.child)
        return
    configs = QUICK if args.quick else CONFIGS
    results = {}
    for name, (scene, sizes) in configs.items():
        if args.only and args.only not in name:
            continue
        run_child(scene, sizes[0], 1)  # warm-up: numba and FFCx caches filled, not measured
        res = [run_child(scene, o, args.steps) for o in sizes]
        results[name] = tuple(res)
        print(f"{name}: done", flush=True)
    lines = report(results, args)
    print("\n".join(lines))
    if not args.no_write and not args.quick:
        _report.write_section("bench_memory", lines)
        print(f"written to {_report.RESULTS}")


if __name__ == "__main__":
    main()
