"""The 3D projection's cost against the mesh: the plane-family preconditioner of
flipfem/field/projection.py keeps the GMRES count of B = M - G phi nearly flat, on uniform,
distorted and graded meshes, and its B is the projection's (the same B as the configuration
before, whose count grew with the mesh)."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.field import projection
from flipfem.geometry import mesh
from flipfem.particles import transfer
from flipfem.run import simulation


def _noise(lm, seed=1):
    """A white-noise magnetization of the owned cells, the same on any number of ranks."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((int(np.prod(lm.ncells)), 3))[lm.cell_logical[: lm.num_owned]]


def _deposit(sim):
    tr = sim.transfer
    M = transfer.p2g_cell(sim.lm, sim.store, sim.store.extra["moment"], tr.shape)
    return M / tr.volume0[:, None]


@pytest.mark.mpi
def test_projection_iterations_do_not_grow_with_the_mesh():
    """field_loop_3d at 8 x 8 x 16 and 16 x 16 x 32 cells (dt = 0.4 / n), 4 steps: the
    projection of the 4th step takes at most 15 GMRES iterations at both sizes. Measured
    5 / 7 serially, 7 / 12 on 2 ranks, 8 / 12 on 3 (Gauss-Seidel smoothing is rank-local);
    the configuration before (solver "amg": left-preconditioned GMRES, GAMG with Jacobi
    smoothing) took 15 / 46 serially, and 111 / 195 at 32 x 32 x 64 / 48 x 48 x 96, where the
    planes take 8 / 8 (benchmarks/RESULTS.md, "Projection solve in 3D against the mesh size")."""
    its = {}
    for n in (8, 16):
        sim = simulation.Simulation(scn.load("field_loop_3d", [
            f"mesh.cells=[{n}, {n}, {2 * n}]", f"time.dt={0.4 / n!r}"]))
        record = []
        project = sim.transfer.projection.project

        def counted(M, project=project, record=record):
            r = project(M)
            record.append((r.iterations, r.divb))
            return r

        sim.transfer.projection.project = counted
        for _ in range(4):
            sim.advance()
        its[n], divb = record[-1]
        assert divb < projection.DIVB_TOL
        sim.destroy()
    assert its[8] <= 15 and its[16] <= 15, its


@pytest.mark.mpi
@pytest.mark.parametrize("over", [["mesh.jitter=0.1"], ["mesh.distortion=0.3"]],
                         ids=["jitter", "sine"])
def test_projection_is_solenoidal_on_a_distorted_3d_mesh(over):
    """The first deposit of field_loop_3d (16 x 16 x 32) on a jittered and on a
    sine-distorted box: B is solenoidal below DIVB_TOL in at most 60 GMRES iterations
    (measured jitter 27 / sine 25 serially, 39 / 35 on 2 ranks, 40 / 41 on 3). Before the
    plane families the solve did not get there: GAMG took 3000 to 3500 iterations a step on
    the jittered box and stopped at div B 6.8e-9 after 4000 on the sine-distorted one (KSP
    reason -3, a failed run)."""
    sim = simulation.Simulation(scn.load("field_loop_3d", over))
    M = _deposit(sim)
    pr = sim.transfer.projection
    assert pr.relative_divergence(M) > 1e-8         # the deposit is not solenoidal there
    r = pr.project(M)
    assert r.divb < projection.DIVB_TOL
    assert r.iterations <= 60, r.iterations
    sim.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("name, over", [
    ("field_loop_3d", ["mesh.cells=[8, 8, 16]"]),
    ("field_loop_3d", ["mesh.cells=[6, 6, 10]", "mesh.jitter=0.1"]),
    ("magnetopause", ["mesh.cells=[9, 15, 7]"]),        # walls in y, odd periodic x and z
    ("alfven_wave", ["mesh.cells=[16, 8, 1]"]),        # one cell across z (periodic)
    ("graded_box_3d", ["mesh.jitter=0.15"]),            # walls in x and z, graded
], ids=["box", "jitter", "odd", "one-cell", "graded-walls"])
def test_plane_preconditioner_gives_the_projection(name, over):
    """A white-noise M (the hardest right-hand side: every mode) on uniform, graded and
    distorted boxes with walls, odd periodic lengths and a one-cell direction: the "planes"
    solver's B is solenoidal below DIVB_TOL and is the projection, within 1e-10 |M| of the
    B of a solve to rtol 1e-15 (measured 7e-13 to 5e-12 |M|), in fewer iterations than the
    "amg" solver (measured 15 to 25 against 40 to 4000 serially). The "amg" solver stops at
    its iteration cap on most of these meshes with div B below DIVB_TOL but B off by 2e-9 to
    1.2e-7 |M| (near-null modes of L carry little divergence); on the uniform box it converges,
    and its B agrees with the planes' (measured 3e-13 |M|)."""
    lm = mesh.from_scene(scn.load(name, over))
    M = _noise(lm)
    mmax = lm.comm.allreduce(float(np.abs(M).max()), op=MPI.MAX)
    out = {}
    for key, kw in (("planes", {}), ("reference", {"rtol": 1e-15}), ("amg", {"solver": "amg"})):
        pr = projection.Projection(lm, **kw)
        try:
            out[key] = pr.project(M)
        except RuntimeError:
            # the "amg" solve can fail outright: on 2 ranks on the graded box with walls
            # it ended above DIVB_TOL (5.4e-10 after its rounds) in 2 runs of 3 and passed in
            # the third, the same input (GAMG's parallel set-up does not repeat itself)
            if key != "amg":
                raise
            out[key] = None
        finally:
            pr.destroy()

    def off(key):
        return lm.comm.allreduce(float(np.abs(out[key].B - out["reference"].B).max()),
                                 op=MPI.MAX) / mmax

    assert out["planes"].divb < projection.DIVB_TOL
    assert off("planes") < 1e-10
    assert out["amg"] is None or out["planes"].iterations < out["amg"].iterations
    if name == "field_loop_3d" and len(over) == 1:
        assert out["amg"] is not None and off("amg") < 1e-10


def test_projection_solver_is_a_3d_choice():
    """solver = "planes" needs the 3D logical grid; in 2D the default stays BoomerAMG."""
    lm = mesh.from_scene(scn.load("field_loop", ["mesh.cells=[8, 4]"]))
    with pytest.raises(ValueError, match="planes"):
        projection.Projection(lm, solver="planes")
    pr = projection.Projection(lm)
    assert pr.solver == "amg"
    pr.destroy()
