"""Energy budget of the particle-grid cycle, phase by phase, for a scene (default
``orszag_tang``): the diagnostics' budget columns (:meth:`flipfem.run.flip.Transfer.budget_row`)
summed over the run, with the field's part split further.

E = kinetic + internal + magnetic of the particles (the diagnostics' ``total``). Per step:

    dE_p2g:        the grid's E at the step start minus the particles' (the deposit);
    dE_solve:      the implicit Lagrangian step (theta = 1/2: zero to the solver tolerance);
    dE_g2p:        the particles' kinetic + internal energy after G2P minus the grid's at the
                   step end (with the consistent mass and pure FLIP, minus dE_p2g);
    dE_control:    the particle control (with control.heat zero to round-off);
    dE_field:      the deposit of the next step's magnetization M' minus the grid's field
                   energy at the step end, plus the field heat returned (field_heat), split
                   here into G2P of the field (the deposit at the particles' old positions),
                   the move, the particle shifting and the rest (control, the mean-field fix);
    dE_projection: B' = M' - G phi (the projection removes M''s divergent part).

The field's loss is also summed per cell over the run (the field heating's dW_c), to say how
concentrated it is. The split of dE_field costs one extra deposit before and after the move
and after the shifting; the budget itself is timed against the steps (the "budget" line: its
share of the step time in this process).

Usage::

    .venv/bin/python benchmarks/bench_orszag_energy.py [--scene NAME] [key=value ...]

(``--scene`` another scene than ``orszag_tang``, e.g. ``default``; ``--no-split`` without the
split of dE_field and its extra deposits, for the budget's cost; the rest are overrides.)
"""

from __future__ import annotations

import functools
import os
import sys
import time

import numpy as np

from flipfem import scene as scn
from flipfem.run import flip, simulation

PHASES = ("dE_p2g", "dE_solve", "dE_g2p", "dE_control", "dE_field", "dE_projection")


def _timed(clock, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            clock[0] += time.process_time() - t0
    return wrapper


def main(overrides):
    name = "orszag_tang"
    split_field = "--no-split" not in overrides
    overrides = [o for o in overrides if o != "--no-split"]
    if overrides[:1] == ["--scene"]:
        name, overrides = overrides[1], overrides[2:]
    sim = simulation.Simulation(scn.load(name, overrides))
    tr, comm = sim.transfer, sim.comm
    budget_clock = [0.0]
    # the budget's own work, timed: the particle sums, the grid energies, the reduction
    flip._particle_energies = _timed(budget_clock, flip._particle_energies)
    tr._grid_energies = _timed(budget_clock, tr._grid_energies)
    tr.budget_row = _timed(budget_clock, tr.budget_row)
    split = {"g2p_field": 0.0, "move": 0.0, "shift": 0.0, "rest": 0.0}
    marks = {}

    def deposit_energy():
        M, _ = tr.magnetization(sim.store)
        return comm.allreduce(0.5 * float(tr.volume0 @ np.sum(M * M, axis=1)))

    split_field = split_field and tr.magnetic
    if split_field:
        move, even_out = tr.move, tr.even_out

        def move_marked(*args):
            marks["a"] = deposit_energy()
            out = move(*args)
            marks["b"] = marks["c"] = deposit_energy()
            return out

        def even_out_marked(*args):
            out = even_out(*args)
            marks["c"] = deposit_energy()
            return out

        tr.move, tr.even_out = move_marked, even_out_marked
    # where the field's loss happens: each owned cell's dW_c = W_c^{n+1} - V_c |B'_c|^2 / 2
    # (Transfer._heat_field's), summed over the steps
    cell_loss = np.zeros(len(tr.volume0))
    if tr.magnetic and tr._heats:
        heat_field = tr._heat_field

        def heat_field_marked(store, B, m_c):
            if tr._field_energy_end is not None:
                cell_loss[:] += tr._field_energy_end - 0.5 * tr.volume0 * np.sum(B * B, axis=1)
            return heat_field(store, B, m_c)

        tr._heat_field = heat_field_marked
    e_start = sim.totals()["total"]
    sums = dict.fromkeys(PHASES, 0.0)
    heat = worst_solve = 0.0
    t_end = sim.scene.time.end
    w0, c0 = time.perf_counter(), time.process_time()
    while sim.t < t_end * (1 - 1e-12):
        info = sim.advance(dt_max=t_end - sim.t)
        for k in PHASES:
            sums[k] += info.get(k, 0.0)
        heat += info.get("field_heat", 0.0) + info.get("transfer_heat", 0.0)
        worst_solve = max(worst_solve, abs(info["dE_solve"]) / e_start)
        if split_field:
            w_m = tr.magnetic_energy - info["dE_projection"]        # the deposit M'
            w_g1 = w_m - (info["dE_field"] - info.get("field_heat", 0.0))
            split["g2p_field"] += marks["a"] - w_g1
            split["move"] += marks["b"] - marks["a"]
            split["shift"] += marks["c"] - marks["b"]
            split["rest"] += w_m - marks["c"]
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    e_end = sim.totals()["total"]
    sim.destroy()
    if comm.rank == 0:
        print(f"{name} {' '.join(overrides)}: {sim.step} steps to t = {sim.t:.4g}, wall "
              f"{wall:.1f} s, CPU {cpu:.1f} s, load {os.getloadavg()[0]:.2f}; "
              f"(E_end - E_0) / E_0 = {(e_end - e_start) / e_start:+.4e}")
        for k in PHASES:
            print(f"  {k:14s} sum / E_0 = {sums[k] / e_start:+.4e}")
        print(f"  sum of the phases - (E_end - E_0), / E_0: "
              f"{(sum(sums.values()) - (e_end - e_start)) / e_start:+.1e}")
        print(f"  heat returned / E_0 = {heat / e_start:+.4e}; largest |dE_solve| / E_0 in "
              f"one step {worst_solve:.1e}")
        if split_field:
            print("  dE_field without the heat, split: " + ", ".join(
                f"{k} {v / e_start:+.3e}" for k, v in split.items()))
        if cell_loss.any() and comm.size == 1:
            top = np.sort(np.maximum(cell_loss, 0.0))[::-1]
            n5 = max(1, len(top) // 20)
            print(f"  field loss by cell: net {cell_loss.sum() / e_start:+.3e}, gross "
                  f"{top.sum() / e_start:+.3e} (cells that gained: "
                  f"{np.minimum(cell_loss, 0.0).sum() / e_start:+.3e}); the 5 % of cells that "
                  f"lost most hold {top[:n5].sum() / top.sum():.1%} of the gross, the 25 % "
                  f"{top[:5 * n5].sum() / top.sum():.1%}")
        print(f"  budget: {budget_clock[0]:.2f} CPU s of the steps' {cpu:.1f} "
              f"({100 * budget_clock[0] / cpu:.2f} %"
              + ("; the steps' time includes the split's extra deposits)" if split_field
                 else ")"))


if __name__ == "__main__":
    main(sys.argv[1:])
