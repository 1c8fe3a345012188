"""The energy budget of the particle-grid cycle (flipfem.run.flip.Transfer.budget_row): each
phase's change of E = kinetic + internal + magnetic per step, written to diagnostics.csv; the
phases sum to the step's change of the total, and measuring them changes nothing."""

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.run import io, simulation

PHASES = ("dE_p2g", "dE_solve", "dE_g2p", "dE_control")
FIELD = ("dE_field", "dE_projection")

#: a small MHD layer seeded at 1e-2 (the default scene on 8 x 16 cells), with particle control
#: every step (its splits and merges, control.heat) and a shock sensor that flags no cell
SMALL_MHD = ["mesh.cells=[8, 16]", "particles.per_cell=[3, 3]", "time.dt=0.05",
             "initial.amplitude=1e-2", "control.enabled=true", "control.interval=1",
             "control.target_per_cell=10", "control.min_per_cell=10"]


def _steps(sim, n):
    """The budget rows of ``n`` steps and the total energy before and after each."""
    e = [sim.totals()["total"]]
    rows = []
    for _ in range(n):
        info = sim.advance()
        rows.append(info)
        e.append(sim.totals()["total"])
    return rows, np.array(e)


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["mhd", "hydro_lumped"])
def test_the_phases_sum_to_the_step_change_of_the_total(case):
    """Per step, on Orszag-Tang (12^2, control every step) and on the hydro KH layer with
    the lumped mass and a FLIP/PIC blend of 0.9: the phases sum to the change of the total
    energy to round-off (measured 5e-15 of E); the grid step conserves it to the solver
    tolerance (theta = 1/2: measured 4e-14); with the consistent mass and pure FLIP, G2P
    gives back exactly what P2G's deposit did not see (dE_p2g + dE_g2p: measured 1e-16), and
    the particle control with its heat keeps the energy; the projection never gains (it
    removes the deposit's divergent part); the lumped mass and the blend lose energy in
    G2P (here without solver.transfer_heating, which returns it)."""
    if case == "mhd":
        # periodic: no wall removes a normal velocity from u^n (which dE_p2g + dE_g2p holds)
        sim = simulation.Simulation(scn.load("orszag_tang", [
            "mesh.cells=[12, 12]", *SMALL_MHD[1:2], *SMALL_MHD[4:]]))
        names = PHASES + FIELD
    else:
        sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
            "mesh.cells=[8, 16]", "particles.per_cell=[2, 2]", "time.dt=0.05",
            "initial.amplitude=1e-2", "solver.mass_matrix=lumped", "solver.flip=0.9",
            "solver.transfer_heating=false"]))
        names = PHASES
    rows, e = _steps(sim, 4)
    sim.destroy()
    e0 = e[0]
    for row, de in zip(rows, np.diff(e), strict=True):
        assert set(names) <= set(row)
        assert abs(sum(row[k] for k in names) - de) < 1e-12 * e0
        assert abs(row["dE_solve"]) < 1e-10 * e0
        assert abs(row["dE_control"]) < 1e-12 * e0
        if case == "mhd":
            assert row["control_created"] + row["control_removed"] > 0
            assert abs(row["dE_p2g"] + row["dE_g2p"]) < 1e-12 * e0
            assert row["dE_p2g"] < 0.0
            assert row["dE_projection"] <= 1e-15 * e0
        else:
            assert "dE_field" not in row
            assert row["dE_p2g"] + row["dE_g2p"] < -1e-9 * e0


def test_the_budget_changes_nothing():
    """The same three steps with the budget measured and not: the particles are bit for bit
    the same (the budget only reads the step's arrays)."""
    arrays = []
    for budgeting in (True, False):
        sim = simulation.Simulation(scn.load("default", SMALL_MHD))
        sim.transfer.budgeting = budgeting
        for _ in range(3):
            info = sim.advance()
        assert ("dE_g2p" in info) == budgeting
        arrays.append({k: v.copy() for k, v in sim.store.arrays().items()})
        sim.destroy()
    assert arrays[0].keys() == arrays[1].keys()
    for k in arrays[0]:
        assert np.array_equal(arrays[0][k], arrays[1][k]), k


@pytest.mark.mpi
def test_the_budget_columns_of_diagnostics_csv(shared_tmp):
    """A run folder's diagnostics.csv holds the budget columns (the same set serially and on
    2 ranks), and in each row they sum to the change of its total from the row before."""
    out = shared_tmp / "budget"
    simulation.run(scn.load("default", [*SMALL_MHD, "time.max_steps=3",
                                        "output.snapshot_times=[]"]), str(out), quiet=True)
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert set(PHASES + FIELD) <= set(d)
    total = np.asarray(d["total"])
    budget = sum(np.asarray(d[k]) for k in PHASES + FIELD)
    assert len(total) == 4
    assert np.abs(budget[1:] - np.diff(total)).max() < 1e-12 * total[0]


@pytest.mark.mpi
def test_transfer_heating_keeps_the_energy_of_a_lumped_pic_run():
    """The hydro KH layer seeded at 1e-2 (8 x 16 cells, 6 steps) with the lumped mass and a
    FLIP/PIC blend of 0.9: G2P loses 3.65e-4 of the total energy without
    solver.transfer_heating; with it the loss returns as heat and the total is kept to 1e-12
    (measured 3.5e-14), the heat equal to the loss without it to 1 %."""
    out = {}
    for heat in (False, True):
        sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
            "mesh.cells=[8, 16]", "particles.per_cell=[2, 2]", "time.dt=0.05",
            "initial.amplitude=1e-2", "solver.mass_matrix=lumped", "solver.flip=0.9",
            f"solver.transfer_heating={str(heat).lower()}"]))
        e0 = sim.totals()["total"]
        returned = sum(sim.advance().get("transfer_heat", 0.0) for _ in range(6))
        out[heat] = ((sim.totals()["total"] - e0) / e0, returned / e0)
        sim.destroy()
    assert out[False][0] < -1e-4 and out[False][1] == 0.0
    assert abs(out[True][0]) < 1e-12
    assert out[True][1] == pytest.approx(-out[False][0], rel=0.01)
