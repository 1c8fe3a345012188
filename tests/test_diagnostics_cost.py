"""The cost of the 3D diagnostics (flipfem/run/diagnostics.py): the helicity, whose vector
potential is a global CG solve, only on the rows of ``output.helicity_every`` (NaN on the
others, which every reader takes); the rows reuse the step's projected field instead of a
second projection; and a solve warm-started from the last solution (the projection's phi, the
helicity's A) gives the cold start's field."""

import numpy as np
import pytest

import flipfem
from flipfem import cli
from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.field.projection import DIVB_TOL, Projection
from flipfem.grid import operators
from flipfem.run import diagnostics, io, simulation

TINY = ["mesh.cells=[4, 4, 4]", "particles.per_cell=[1, 1, 1]"]


@pytest.mark.mpi
def test_helicity_only_on_its_rows(shared_tmp, comm):
    """field_loop_3d 4^3, 3 steps, helicity_every = 2: the helicity is finite at steps 0 and
    2 and NaN (written "nan") at 1 and 3, the other field columns finite in every row; the
    readers (io.read_diagnostics, flipfem.read) give the NaN back, and the run ends without a
    health warning."""
    out = shared_tmp / "cadence"
    over = [a for s in [*TINY, "time.max_steps=3", "output.helicity_every=2",
                        "output.particles=false"] for a in ("--set", s)]
    assert cli.main(["run", "field_loop_3d", "--quiet", "--out", str(out), *over]) == 0
    comm.Barrier()
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert list(d["step"]) == [0, 1, 2, 3]
    due = d["step"] % 2 == 0
    assert np.all(np.isfinite(d["helicity"][due])) and np.all(np.isnan(d["helicity"][~due]))
    for k in (*diagnostics.FIELD_COLUMNS, "divb", "magnetic"):
        assert np.all(np.isfinite(d[k])), k
    if comm.rank == 0:
        lines = (out / "diagnostics.csv").read_text().splitlines()
        col = lines[0].split(",").index("helicity")
        assert [line.split(",")[col] == "nan" for line in lines[1:]] == list(~due)
    run = flipfem.read(out)
    assert np.array_equal(np.isnan(run.diagnostics["helicity"]), ~due)
    assert run.summary["status"] == "finished" and not run.summary.get("warnings")
    comm.Barrier()


def test_helicity_cadence_with_sparser_rows():
    """With rows every 2 steps and the helicity every 3, the helicity rows are the first of
    each 3 steps (0, 4, 6, 10, 12); with rows every 5 steps, every row has it."""
    rows = range(0, 14, 2)
    assert [s for s in rows if diagnostics.helicity_due(s, 3, 2)] == [0, 4, 6, 10, 12]
    assert all(diagnostics.helicity_due(s, 3, 5) for s in range(0, 30, 5))
    assert [s for s in range(7) if diagnostics.helicity_due(s, 2)] == [0, 2, 4, 6]


def test_rows_reuse_the_steps_projection():
    """After a step the row's field is the projection the step made for the next one (no
    solve in the row; projecting the particles again gives it to 1e-10); helicity=False
    leaves the helicity NaN and the vector potential to a scene's recorder None; with it the
    helicity is that of the field (a fresh solve, to 1e-9), and the recorder gets the row's
    A, not a second solve."""
    sim = simulation.Simulation(scn.load("field_helix", TINY))
    sim.totals()
    sim.advance()
    off = sim.totals(helicity=False)
    B = sim.last_field
    assert B is sim.transfer._field_cache[1]
    tr = sim.transfer
    cold = Projection(sim.lm, sim.scene.solver.projection_rtol, geometry=(tr.volume0, tr.a0))
    fresh = cold.project(tr.magnetization(sim.store)[0]).B
    cold.destroy()
    assert np.abs(B - fresh).max() < 1e-10 * np.abs(fresh).max()
    assert np.isnan(off["helicity"]) and np.isfinite(off["j_dot_b"])
    fd = sim._fields
    assert fd.potential_dot(B, "potential") is None
    row = sim.totals()
    assert sim.last_field is B and row["j_dot_b"] == off["j_dot_b"]
    hel = Helicity(sim.lm)
    assert row["helicity"] == pytest.approx(hel.helicity(B), rel=1e-9)
    # the helix has helicity (B0^2 V / k): the check is not 0 = 0
    assert abs(row["helicity"]) > 1e-2 * hel.total_volume * np.abs(B).max() ** 2
    solves = fd.helicity.ksp.getIterationNumber(), fd.helicity.iterations
    a = fd.potential_dot(B, "potential")
    assert a is fd._last[1] and fd.potential_dot(B, None) == row["helicity"]
    assert (fd.helicity.ksp.getIterationNumber(), fd.helicity.iterations) == solves
    hel.destroy()
    sim.destroy()


def test_warm_starts_give_the_cold_starts_field():
    """Over 3 steps of field_loop_3d (4^3), the projection from the last step's phi
    (warm_start, as the run's own: its field too) gives the B of the projection from zero to
    1e-10 of max |B|, both solenoidal to DIVB_TOL; the helicity's solve from the last step's
    A (as the run's) gives the curl of the cold solve's A to 1e-10 of max |B| and its
    helicity."""
    sim = simulation.Simulation(scn.load("field_loop_3d", TINY))
    tr = sim.transfer
    cold_p, warm = (Projection(sim.lm, sim.scene.solver.projection_rtol,
                               geometry=(tr.volume0, tr.a0), warm_start=w) for w in (False, True))
    hot, cold = Helicity(sim.lm), Helicity(sim.lm)
    for _ in range(3):
        sim.advance()
        assert tr.projection.warm_start and tr.projection.last_guess is not None
        M, _ = tr.magnetization(sim.store)
        rc, rw = cold_p.project(M), warm.project(M)
        scale = np.abs(rc.B).max()
        assert np.abs(rw.B - rc.B).max() < 1e-10 * scale
        assert np.abs(sim.field() - rc.B).max() < 1e-10 * scale
        assert rc.divb < DIVB_TOL and rw.divb < DIVB_TOL
        cold._x.set(0.0)
        aw, ac = hot.vector_potential(rc.B), cold.vector_potential(rc.B)
        cw, cc = (operators.cell_curl(hot.A, hot.V, a, hot.dofs) for a in (aw, ac))
        assert np.abs(cw - cc).max() < 1e-10 * scale
        hw, hc = hot.cell_dot(rc.B, aw), cold.cell_dot(rc.B, ac)
        assert abs(hw - hc) <= 1e-10 * hot.total_volume * scale**2
    assert hot.iterations > 0 and warm._warm
    for obj in (cold_p, warm, hot, cold):
        obj.destroy()
    sim.destroy()
