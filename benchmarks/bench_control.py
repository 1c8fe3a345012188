"""Cost of a particle-number control pass against the cost of a step (same run, ratios).

The kelvin_helmholtz scene on 64 x 64 cells with 16 particles per cell; after a warm-up step,
10 % of the cells are disturbed (5 % keep 4 of their 16 particles, 5 % get two jittered
copies of each, 48) so that control has work to do, then one step and one pass
(control(8, 16, 32)) are timed, the pass repeated on a fresh copy. The required bound: a pass
at 16 per cell costs <= 10 % of a step (a pass runs every ``control.interval`` = 10 steps, so
its amortised cost is a tenth of that).

Usage::

    .venv/bin/python benchmarks/bench_control.py [--cells 64,64] [--repeat 3]
"""

from __future__ import annotations

import argparse
import copy
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from flipfem import scene as scn
from flipfem.geometry import natural
from flipfem.particles.control import control
from flipfem.run import simulation


def disturb(sim, rng):
    st, lm = sim.store, sim.lm
    n = lm.num_owned
    cells = rng.permutation(n)
    thin, thick = cells[: n // 20], cells[n // 20: n // 10]
    in_thin = np.isin(st.cell, thin)
    rank = np.zeros(len(st), int)   # order of each particle within its cell
    order = np.lexsort((rng.random(len(st)), st.cell))   # random order within each cell
    first = np.searchsorted(st.cell[order], st.cell[order])
    rank[order] = np.arange(len(st)) - first
    drop = in_thin & (rank >= 4)      # thin cells keep 4 random ones of their 16
    dup = np.repeat(np.flatnonzero(np.isin(st.cell, thick)), 2)   # thick cells get 48
    new = {k: v[dup].copy() for k, v in st.arrays().items()}
    new["xi"] = np.clip(new["xi"] + rng.uniform(-0.05, 0.05, new["xi"].shape), 0.0, 1.0)
    new["x"] = natural.push_forward(lm.vertex_coords, lm.cell_vertices, new["cell"], new["xi"])
    thick_p = np.unique(dup)  # each of them and its two copies carry a third
    new["mass"] /= 3.0
    st.mass[thick_p] /= 3.0
    for k, v in st.extra.items():
        new[k] /= 3.0
        v[thick_p] /= 3.0
    st.keep(~drop)
    st.append(new)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="64,64")
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args(argv)
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [f"mesh.cells=[{a.cells}]"]))
    sim.advance()
    rng = np.random.default_rng(0)
    disturb(sim, rng)
    steps, passes = [], []
    for _ in range(a.repeat):
        st = copy.deepcopy(sim.store)
        t0 = time.perf_counter()
        c = control(sim.lm, st, 8, 16, 32)
        passes.append(time.perf_counter() - t0)
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        sim.advance()
        steps.append(time.perf_counter() - t0)
    step, ctl = min(steps), min(passes)
    print(f"| {a.cells.replace(',', 'x')} x 16 | {step:.3f} s | {ctl:.3f} s "
          f"(split {c['cells_split']}, merged {c['cells_merged']}, skipped {c['skipped']}) | "
          f"{ctl / step:.1%} | {ctl / step / 10:.1%} |")


if __name__ == "__main__":
    main()
