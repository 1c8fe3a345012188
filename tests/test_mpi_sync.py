"""The synchronisations of one implicit step (flipfem.grid.syncs): per residual evaluation no global
reduction and no all-to-all from flipfem, at most the halo exchanges counted below; a mesh
that tangles on one rank only still stops the solve on every rank; the particle migration
sends only the particles that leave a rank, all their fields intact."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.grid import syncs
from flipfem.particles import store as particles
from flipfem.run import simulation

pytestmark = pytest.mark.mpi

#: scene, overrides; the halo exchanges one residual makes on more than one rank are 4 with the
#: hourglass filter over the deep cell halo (flipfem.grid.halo: the velocity's forward exchange and
#: the force's reverse one, both with the periodic masters, and the filter's two), 8 with the
#: filter's own collective passes (3 + 3; what these small meshes use by default: their ghost
#: cells are many per owned cell); 11 before the exchanges were fused
CASES = {
    "kh_2d": ("kelvin_helmholtz", ["mesh.cells=[16,16]", "particles.per_cell=[2,2]"]),
    "mhd_3d": ("field_loop_3d", ["mesh.cells=[6,6,6]", "particles.per_cell=[1,1,1]"]),
    "walls_3d": ("graded_box_3d", ["mesh.cells=[6,4,4]", "particles.per_cell=[1,1,1]"]),
}


def test_counter_counts_collectives_scatters_and_residuals(comm):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[8,8]", "particles.per_cell=[2,2]", "output.particles=false"]), comm)
    st = sim.step_solver
    grid = sim.transfer.to_grid(sim.store)
    st.begin(grid)
    st.dt = 1e-3
    st.residual(grid.u0[: st.n_owned])  # the first builds the compiled residual (collective)
    with syncs.count() as c:
        comm.allreduce(1, op=MPI.SUM)
        st._u.x.scatter_forward()
        st.residual(grid.u0[: st.n_owned])
        st.residual(grid.u0[: st.n_owned])
    sim.destroy()
    assert c["residuals"] == 2
    assert c["reduction"] >= 1 and c.calls["Intracomm.allreduce"] >= 1
    assert c["halo"] >= 1
    assert c["residual_reduction"] == 0        # the collective above was outside a residual
    assert c["residual_petsc_mult"] == 2       # the consistent mass matrix product
    with syncs.count() as c2:
        pass
    assert sum(c2.values()) == 0


@pytest.mark.parametrize("deep", [True, False])
@pytest.mark.parametrize("case", CASES)
def test_synchronisations_of_one_step(case, deep, comm, monkeypatch):
    from flipfem.grid.physics.fused import FusedResidual

    name, over = CASES[case]
    halo_bound = 4 if deep else 8
    monkeypatch.setattr(FusedResidual, "deep_halo_max_redundant", np.inf if deep else -1.0)
    sim = simulation.Simulation(scn.load(name, [*over, "output.particles=false"]), comm)
    sim.advance()
    if comm.size > 1:
        assert (sim.step_solver._fused.deep is not None) == deep
    with syncs.count() as c:
        info = sim.advance()
    sim.destroy()
    per = c.per("residuals")
    assert c["residuals"] >= info["krylov_iterations"]
    assert per["reduction"] == 0.0, c.calls
    assert per["alltoall"] == 0.0, c.calls
    assert per["petsc_mult"] <= 1.0, c.calls
    if comm.size == 1:
        assert per["halo"] == 0.0, c.calls  # serial: every exchange is skipped
    else:
        assert per["halo"] <= halo_bound, c.calls
    # outside the residuals: a fixed number per step, independent of the Krylov count (13
    # since the energy budget's one reduction per step, flipfem.run.flip.Transfer.budget_row)
    outside = c["reduction"] - c["residual_reduction"]
    assert outside <= 13, c.calls
    # two relocations (move, even-out) and the mass matrix's rows of other ranks
    # (flipfem.grid.assembly), two each
    assert c["alltoall"] <= 6, c.calls


def test_tangling_on_one_rank_stops_every_rank(comm):
    """The residual's tangle check is this rank's only; the NaN rows it writes make PETSc's
    global norm NaN everywhere, and the step's verdict (one reduction in solve) is global."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[8,8]", "particles.per_cell=[2,2]", "output.particles=false"]), comm)
    st = sim.step_solver
    st.begin(sim.transfer.to_grid(sim.store))
    st.dt = 1.0
    u0 = st.grid.u0
    if comm.rank == 0 and st.n_owned:          # one vertex of rank 0 sent far away
        u0[0] += 1e3
    st.x.getArray()[:] = u0[: st.n_owned].ravel()
    st._snes_residual(st.snes, st.x, st.r)
    assert comm.allreduce(int(st.tangled_here), op=MPI.SUM) >= 1
    assert np.isnan(st.r.norm())                 # on every rank
    res = st.solve(1.0)                          # from u^n itself: tangled at once
    assert not res.converged and st.tangled
    assert res.reason == -4                      # SNES_DIVERGED_FNORM_NAN, on every rank
    sim.destroy()


def test_migration_sends_only_leaving_particles(comm):
    """Particles shifted by one cell: exactly those whose new cell another rank owns are
    migrated (the global count), every field arrives bit for bit with its particle."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[12,8]", "particles.per_cell=[2,2]", "output.particles=false"]), comm)
    lm, st = sim.lm, sim.store
    st.extra["tag"] = np.ascontiguousarray(st.x[:, 0] * 1e3 + st.x[:, 1])  # a float label
    h = lm.vertex_coords[:, 0].ptp() / lm.ncells[0]
    x_new = st.x.copy()
    x_new[:, 0] += 1.01 * h                     # periodic in x: one cell to the right
    before = {k: comm.allgather(v.copy()) for k, v in st.arrays().items()}
    shift_x = x_new.copy()
    n_total = comm.allreduce(len(st), op=MPI.SUM)
    # the owner of each particle's new cell, found by the same locate serially
    cells, _, _, _ = particles._locator(lm, "auto")(st.cell, st.xi, x_new, local=True)
    expect = comm.allreduce(int(np.sum(lm.owner[cells] != comm.rank)), op=MPI.SUM)
    counts = particles.relocate(lm, st, x_new)
    assert counts["migrated"] == expect
    assert comm.allreduce(len(st), op=MPI.SUM) == n_total
    assert np.all(lm.owner[lm.cell_logical[st.cell]] == comm.rank)
    old = {k: np.concatenate(v) for k, v in before.items()}
    new = {k: np.concatenate(comm.allgather(v)) for k, v in st.arrays().items()}
    i_old = np.argsort(old["tag"])
    i_new = np.argsort(new["tag"])
    for k in ("mass", "velocity", "energy", "tag", *[e for e in st.extra if e != "tag"]):
        assert np.array_equal(old[k][i_old], new[k][i_new]), k
    xs = np.concatenate(comm.allgather(shift_x))[i_old]
    period = lm.vertex_coords[:, 0].ptp()
    dxw = np.abs(new["x"][i_new] - xs)
    dxw[:, 0] = np.minimum(dxw[:, 0], np.abs(dxw[:, 0] - period))
    assert dxw.max() < 1e-12
    sim.destroy()


def test_a_rank_without_walls_takes_part_in_the_step(comm):
    """KH 8 x 12 on 3 ranks gives the middle rank no wall vertex; the step's start (the wall
    constraint on u^n and its forward exchange) is collective all the same (it hung there)."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[8,12]", "output.particles=false"]), comm)
    walls = comm.allgather(sim.step_solver.wall_dofs.size)
    if comm.size == 3:
        assert min(walls) == 0 < max(walls)  # the case this test is for
    info = sim.advance()
    sim.destroy()
    assert info["snes_iterations"] >= 1


def test_a_step_failing_after_the_migration_leaves_the_particles_as_they_were(comm):
    """The migration exchanges particles in place; a step that fails after it (here: the
    particle shifting, every try) must still leave every particle array as before the step."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[16,16]", "particles.per_cell=[2,2]", "output.particles=false",
        "solver.retries=1"]), comm)
    sim.advance()
    before = {k: v.copy() for k, v in sim.store.arrays().items()}
    migrated = []
    move = sim.transfer.move

    def counted_move(store, *a, **k):
        # the step's move, then a third of the periodic box along x and mirrored across the
        # walls in z: particles change rank, whichever way the mesh is partitioned
        out = move(store, *a, **k)
        x = store.x.copy()
        x[:, 0] += sim.lm.period[0][0] / 3.0
        zs = sim.lm.X[..., 1]
        x[:, 1] = zs.min() + zs.max() - x[:, 1]
        out2 = particles.relocate(sim.lm, store, x)
        migrated.append(out["migrated"] + out2["migrated"])
        return out

    def failing_even_out(*a, **k):
        raise RuntimeError("injected failure after the move")

    sim.transfer.move = counted_move
    sim.transfer.even_out = failing_even_out
    with pytest.raises(simulation.SolverFailure, match="injected"):
        sim.advance()
    after = sim.store.arrays()
    sim.destroy()
    assert set(after) == set(before)
    for k in before:
        assert np.array_equal(after[k], before[k]), k
    if comm.size > 1:
        assert max(migrated) > 0  # the case this test is for: particles did change rank
