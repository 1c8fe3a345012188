"""Checkpoint cost: size, write and read time against one step and one particle dump.

For 3D field-loop runs (magnetic: moments carried; ``--cases`` cells:per_cell) it runs two
steps, then times (best of ``--repeats``, wall and process CPU) :func:`flipfem.run.checkpoint.write`
of the whole state, :func:`flipfem.run.checkpoint.read`, a particle dump
(:func:`flipfem.run.io.write_particles`) and one step (``Simulation.advance``), and reports the
file size per particle, the ratios checkpoint / step and checkpoint / dump, and the linear
extrapolation of size and write time to 1e6 particles. It also times one XDMF field frame
written the way runs do now (the file opened in append mode and closed per frame, so that a
killed run leaves it readable) against frames into a file held open, and the copy of the
particle arrays each step makes so that a failed try can be undone (copy / step).

Usage::

    .venv/bin/python benchmarks/bench_checkpoint.py [--cases 8:2,16:2,8:5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from flipfem import compat
from flipfem import scene as scn
from flipfem.run import checkpoint, io
from flipfem.run.simulation import Simulation, grid_fields


def timed(fn, repeats):
    """(best wall, CPU of that call) of ``repeats`` calls."""
    best = (np.inf, np.inf)
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best = min(best, (time.perf_counter() - w, time.process_time() - c))
    return best


def case(cells, per, repeats, tmp):
    s = scn.load("field_loop_3d", [f"mesh.cells=[{cells}, {cells}, {cells}]",
                                   f"particles.per_cell=[{per}, {per}, {per}]", "time.dt=0.01"])
    sim = Simulation(s)
    sim.advance()
    sim.totals()
    n = len(sim.store)
    folder = Path(tmp) / f"c{cells}_{per}"
    folder.mkdir()
    scalars, arrays = sim.state()
    per_rank = {"particles": sim.store.arrays(), "arrays": arrays}

    def write():
        checkpoint.write(folder, sim.step, {"time": sim.t, "scene": s.to_toml(),
                                            "state": {"sim": scalars}}, per_rank, keep=1)

    w = timed(write, repeats)
    path = checkpoint.path_for(folder, sim.step)
    size = path.stat().st_size
    r = timed(lambda: checkpoint.read(path), repeats)
    k = [0]

    def dump():
        k[0] += 1
        io.write_particles(folder / "p.h5", k[0], sim.t, sim.store.arrays())

    d = timed(dump, repeats)
    st = timed(sim.advance, 1)
    # what every step now pays to be undone on a failure: a copy of the particle arrays
    cp = timed(lambda: {k: v.copy() for k, v in sim.store.arrays().items()}, repeats)
    fields = grid_fields(sim, ("density", "velocity", "pressure"))
    fw = io.FieldWriter(folder / "f.xdmf", sim.lm.msh)
    t = [0.0]

    def reopen():
        t[0] += 1.0
        fw.write(fields, t[0])

    fr = timed(reopen, repeats)
    x = compat.XDMFFile(sim.lm.comm, str(folder / "g.xdmf"), "w")
    x.write_mesh(sim.lm.msh)

    def held():
        t[0] += 1.0
        for f in fields:
            x.write_function(f, t[0])

    fh = timed(held, repeats)
    x.close()
    sim.destroy()
    return dict(cells=f"{cells}^3", particles=n, size_mb=size / 1e6, bytes_pp=size / n,
                write=w, read=r, dump=d, step=st, frame_reopen=fr, frame_held=fh, copy=cp)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="8:2,16:2,8:5")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}")
    print("| cells | particles | size MB | B/particle | write s (CPU) | read s | dump s | "
          "step s | write/step | write/dump | frame reopen s | frame held s | copy/step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in a.cases.split(","):
            cells, per = map(int, c.split(":"))
            r = case(cells, per, a.repeats, tmp)
            rows.append(r)
            print(f"| {r['cells']} | {r['particles']} | {r['size_mb']:.3g} | "
                  f"{r['bytes_pp']:.0f} | {r['write'][0]:.4f} ({r['write'][1]:.4f}) | "
                  f"{r['read'][0]:.4f} | {r['dump'][0]:.4f} | {r['step'][0]:.3f} | "
                  f"{r['write'][0] / r['step'][0]:.3f} | {r['write'][0] / r['dump'][0]:.2f} | "
                  f"{r['frame_reopen'][0]:.4f} | {r['frame_held'][0]:.4f} | "
                  f"{r['copy'][0] / r['step'][0]:.4f} |", flush=True)
    big = max(rows, key=lambda r: r["particles"])
    rate = big["write"][0] / big["particles"]
    print(f"1e6 particles (from {big['cells']}, {big['particles']}): about "
          f"{big['bytes_pp'] * 1e6 / 1e6:.0f} MB and {rate * 1e6:.2f} s per checkpoint")
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}")


if __name__ == "__main__":
    main()
