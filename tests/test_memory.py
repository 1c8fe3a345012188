"""Memory regression at CI size: the peak resident set of a small 3D MHD run, per cell.

A child process (so that its peak is its own) imports flipfem, runs a tiny warm-up run
(field_loop_3d at 4^3 cells, one step: every library, compiled kernel and FFCx form is then
loaded) and records its peak RSS as the baseline; then it runs field_loop_3d at 12^3 cells,
2^3 particles per cell, two steps, and records the peak again. The difference over the cells
is the memory a run needs per cell: particle arrays, mesh tables, the mass matrix and the
preconditioner, the step's arrays and temporaries (benchmarks/bench_memory.py gives the
breakdown at larger sizes, where the fixed costs that 12^3 still carries cancel).

Measured 2026-12-24: 6.7 KB per cell (three runs: 6.70, 6.59, 6.70; 9.1 before the second
memory work of that date, 14.5 before the first). The bound is that figure with a 1.25x
margin: a regression of more than 1.7 KB per cell fails it, e.g. sixteen full-length
(cells, 8, 3) float arrays held through the steps (3 KB per cell,
:func:`test_the_bound_fails_when_a_run_holds_more`); smaller ones each stay within it (the
step's Krylov basis held between the solves again: 1.0 KB per cell in 3D MHD; the d-block
AIJ mass matrix instead of its symmetric half: 0.5).
"""
import json
import os
import subprocess
import sys
import textwrap

import pytest
from mpi4py import MPI

#: measured peak growth of the 12^3 run over the warm-up, KB per cell: 6.7 on 2026-12-24
#: (6.70, 6.59, 6.70 in three runs; see the module doc)
MEASURED_KB_PER_CELL = 6.7
MARGIN = 1.25

CHILD = textwrap.dedent("""
    import json
    from flipfem import scene as scn
    from flipfem.run import simulation

    def run(cells, per_cell, steps):
        s = scn.load("field_loop_3d", [f"mesh.cells=[{cells},{cells},{cells}]",
                                       f"particles.per_cell=[{per_cell},{per_cell},{per_cell}]",
                                       "output.particles=false"])
        sim = simulation.Simulation(s)
        n_cells = sim.lm.num_owned
        held = []  # INJECT
        for _ in range(steps):
            sim.advance()
        n = sim.lm.num_owned
        sim.destroy()
        return n

    def peak_kb():
        # VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork and exec, so a child of a
        # big pytest process starts with its parent's peak
        with open("/proc/self/status") as f:
            return next(int(x.split()[1]) for x in f if x.startswith("VmHWM:"))

    run(4, 2, 1)
    base = peak_kb()
    cells = run(12, 2, 2)
    print("MEMORY " + json.dumps({"base_kb": base, "peak_kb": peak_kb(), "cells": cells}))
""")


def measure(inject: str = "") -> dict:
    """Run the child; ``inject`` replaces the ``held = []`` line of its run (the code that
    checks the bound can fail: e.g. hold a copy of the mass matrix)."""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    code = CHILD.replace("held = []  # INJECT", inject) if inject else CHILD
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("MEMORY "))
    return json.loads(line[len("MEMORY "):])


def per_cell(m: dict) -> float:
    return (m["peak_kb"] - m["base_kb"]) / m["cells"]


@pytest.fixture(scope="module")
def plain():
    """The measurement of the run as it is (shared by the two tests), after one child run
    that is not measured: on a checkout whose kernels are not compiled yet, the first
    child compiles them and its warm-up's peak is the compiler's."""
    measure()
    return measure()


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="a serial child process")
def test_peak_memory_per_cell_of_a_small_3d_mhd_run(plain):
    m = plain
    kb_per_cell = per_cell(m)
    assert m["cells"] == 12**3
    assert kb_per_cell > 0.0  # the run does need memory: the measurement sees it
    assert kb_per_cell < MARGIN * MEASURED_KB_PER_CELL, (
        f"{kb_per_cell:.2f} KB/cell above the run's peak before it started, bound "
        f"{MARGIN * MEASURED_KB_PER_CELL:.2f} ({m})")


#: held through the steps by the injected run: sixteen (cells, 8, 3) float arrays, written
#: (so resident), 16 x 192 = 3072 B per cell
INJECT = "import numpy as np; held = [np.ones((n_cells, 8, 3)) for _ in range(16)]"


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="a serial child process")
def test_the_bound_fails_when_a_run_holds_more(plain):
    """The same run holding 3 KB per cell more (above the margin's 1.7 KB) exceeds the
    bound, and the measurement sees what was added."""
    m = measure(INJECT)
    kb_per_cell = per_cell(m)
    assert kb_per_cell - per_cell(plain) > 0.8 * 3.0, (m, plain)
    assert kb_per_cell > MARGIN * MEASURED_KB_PER_CELL, (
        f"{kb_per_cell:.2f} KB/cell with 3 KB/cell more held, within the bound "
        f"{MARGIN * MEASURED_KB_PER_CELL:.2f}: the run needs less memory than "
        f"MEASURED_KB_PER_CELL says ({per_cell(plain):.2f}): measure it anew ({m})")
