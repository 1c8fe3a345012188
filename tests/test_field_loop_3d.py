"""The 3D field loop (issue 5, validation item (h); Gardiner & Stone 2008): a loop whose axis
a = (1, 0, 2)/sqrt 5 is tilted out of every mesh plane, on hexahedra in the triply periodic
1 x 1 x 2 box, advected with v = (1, 1, 2) (and 5 v, and at rest) to t = 1.

Coarse: 8 x 8 x 16 cells, 2^3 particles per cell, dt = 0.05 (20 steps; Courant number
|v_z| dt / h = 0.8 for v, 4 for 5 v). Runtime of this file: 33 s serial on a warm JIT cache
with the 2-core machine shared (load 2.9; 30 s of it the three runs); the first run on a fresh
cache also compiles the 3D kernels and forms (about 2 min).

Exact solution: a pure translation; B = curl(A a) = A0 a x e_r is perpendicular to the axis
(B . a = 0). Measured (this set-up, serial; under mpirun -n 2 the energies kept agree with
serial to 15 digits and max |B . a| to 11; the 2-rank file took 90 s on the loaded
machine when it ran all three loops, and now runs the moving loop only):

* relative div B of every step's projected field <= 1.2e-14 serial, 1.3e-14 on 2 ranks
  (bound: the issue's 1e-10);
* grid magnetic energy kept from t = 0 to t = 1: 0.9999992 (moving), 0.9999991 (at rest);
* the deposited magnetization M_c = sum_p mu_p W_c / V_c has M . a = 0 exactly at the start
  (mu_p = B(x_p) V_p, and B(x_p) . a is 0 in floating point);
* the projected grid field B = M - G phi does NOT keep B . a at round-off: max_c |B_c . a| =
  3.3e-3 A0 at t = 0 (G phi of a mesh not aligned with a has axial components; the axial part
  holds 1.5e-5 of the magnetic energy), 3.3e-3 to 4.0e-3 A0 as the loop moves through the
  cells. It is a projection error that depends on the loop's position relative to the mesh,
  not created by the advection: at mesh-equivalent positions it repeats its t = 0 value.
  With the axis along a mesh edge it is at round-off (1e-14 A0).
"""

import functools

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import initial, simulation, transfer
from flipfem import scene as scn

CASE = ["mesh.cells=[8, 8, 16]", "time.dt=0.05"]
A0 = 1e-3


@functools.cache
def loop_run(velocity):
    """Run the coarse loop to t = 1 (once per velocity and process: the tests share the
    runs); per step: div B, max |B_c . a| / A0 of the grid field; at the start: max
    |M_c . a| / A0 of the deposit; the retained grid magnetic energy."""
    sim = simulation.Simulation(scn.load("field_loop_3d", [*CASE,
                                                           f"initial.velocity={velocity}"]))
    comm = sim.lm.comm
    p = sim.scene.initial.params
    a = initial.loop_axis(p["axis"] or initial.LOOP_AXIS, sim.scene.mesh.size, p["radius"])[0]
    tr = sim.transfer

    def axial():
        B, _ = tr.magnetic_field(sim.store)
        return comm.allreduce(float(np.abs(B @ a).max()), op=MPI.MAX) / A0

    M = transfer.p2g_cell(tr.lm, sim.store, sim.store.extra["moment"], tr.shape)
    M /= tr.volume0[:, None]
    deposit = comm.allreduce(float(np.abs(M @ a).max()), op=MPI.MAX) / A0
    ba = [axial()]
    w0 = tr.magnetic_energy
    divb = []
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance(dt_max=sim.scene.time.end - sim.t)
        divb.append(tr.divb)       # the step's own projection
        ba.append(axial())         # the field the next step starts from
    kept = tr.magnetic_energy / w0
    sim.destroy()
    return {"kept": kept, "divb": max(divb), "axial": np.array(ba), "deposit": deposit,
            "steps": len(divb)}


@pytest.fixture(scope="module")
def loops():
    return {v: loop_run(v) for v in ("[1.0, 1.0, 2.0]", "[5.0, 5.0, 10.0]", "[0.0, 0.0, 0.0]")}


def test_field_loop_3d_solenoidal_and_energy(loops):
    """div B at round-off every step (the issue's 1e-10; measured <= 1.2e-14) and the moving
    loop's magnetic energy kept to 1e-3 (measured 0.9999992 here; 8, 12 and 16 cells across
    the box width in benchmarks/RESULTS.md all keep > 0.99999: a uniform flow does not deform
    the cells, so the moments are carried unchanged up to the solver's tolerance)."""
    for v, r in loops.items():
        assert r["steps"] == 20
        assert r["divb"] < 1e-10, v
    assert loops["[1.0, 1.0, 2.0]"]["kept"] >= 0.999


def test_field_loop_3d_galilean_invariance(loops):
    """Moving, 5x faster and static loops keep the same energy to 1e-4 relative (measured
    differences ~1e-7; the 2D test's 1 % is the issue's bound, the 3D loop is held tighter
    because nothing but the solver tolerance separates the three runs)."""
    ref = loops["[1.0, 1.0, 2.0]"]["kept"]
    for v in ("[5.0, 5.0, 10.0]", "[0.0, 0.0, 0.0]"):
        assert loops[v]["kept"] == pytest.approx(ref, rel=1e-4, abs=0)


def test_field_loop_3d_axial_component(loops):
    """B . a. Exactly 0 in the deposit (bound 1e-12 A0: round-off). On the projected grid
    field it is the projection's discretization error, not round-off: G phi of a mesh not
    aligned with a has axial components (with a along z instead, max |B_c . a| = 1e-14 A0,
    :func:`test_field_loop_3d_axial_component_aligned`). It depends on where the loop sits
    within a cell, not on time: the moving loop advances 0.4 cell per step and returns to a
    mesh-equivalent position (2, 2, 4 cells) every 5 steps; the fast loop advances exactly
    2, 2, 4 cells per step. Measured max_c |B_c . a| / A0 = 3.33e-3 at those positions (the
    t = 0 value, reproduced to < 3e-7 A0 after 20 steps), 4.03e-3 at worst between them.
    Bounds: the t = 0 value reproduced at the mesh-equivalent positions to 1e-5 A0 (the
    advection adds no axial field), and max over the run < 5e-3 A0 (0.5 % of the loop field;
    measured maximum 4.03e-3 at this resolution)."""
    period = {"[1.0, 1.0, 2.0]": 5, "[5.0, 5.0, 10.0]": 1, "[0.0, 0.0, 0.0]": 1}
    for v, r in loops.items():
        assert r["deposit"] < 1e-12, v
        ax = r["axial"]
        assert ax.max() < 5e-3, v
        assert np.abs(ax[::period[v]] - ax[0]).max() < 1e-5, v


@pytest.mark.mpi
def test_field_loop_3d_moving_loop_on_any_number_of_ranks():
    """The moving loop alone, the checks of the three tests above (run serially on all three
    loops), so that `mpirun -n 2` covers the 3D loop at a third of the cost: div B < 1e-10
    every step, energy kept >= 0.999, B . a of the deposit at round-off and of the grid field
    below 5e-3 A0. Serial and 2 ranks agree to 15 digits in the energy kept and 11 in max
    |B . a| (measured); serially it reuses the fixture's run."""
    r = loop_run("[1.0, 1.0, 2.0]")
    assert r["steps"] == 20 and r["divb"] < 1e-10
    assert r["kept"] >= 0.999
    assert r["deposit"] < 1e-12 and r["axial"].max() < 5e-3


@pytest.mark.mpi
def test_field_loop_3d_axial_component_aligned():
    """Control: the same loop with its axis along the mesh's z edges (m = (0, 0, 1)); the
    deposit is then z-independent, so is phi, and the projected field keeps B_z at round-off
    (measured 1e-14 A0; bound 1e-12 A0), against 3.3e-3 A0 for the tilted axis (runtime 2 s)."""
    sim = simulation.Simulation(scn.load("field_loop_3d", [*CASE,
                                                           "initial.axis=[0.0, 0.0, 1.0]"]))
    B, _ = sim.transfer.magnetic_field(sim.store)
    bz = sim.lm.comm.allreduce(float(np.abs(B[:, 2]).max()), op=MPI.MAX) / A0
    divb = sim.transfer.divb
    sim.destroy()
    assert bz < 1e-12
    assert divb < 1e-10


def test_field_loop_3d_initial_condition():
    """The 3D condition at random points: B = A0 a x e_r inside r_perp < R (|B| = A0),
    zero outside, B . a = 0, periodic under the box translations; the loop's volume
    fraction pi R^2 |m L| / V; bad axes and radii are scene errors (runtime < 1 s)."""
    s = scn.load("field_loop_3d")
    p = s.initial.params
    ic = initial.get("field_loop")
    ctx = initial.Context(physics=s.physics, lo=np.array([-0.5, -0.5, -1.0]),
                          hi=np.array([0.5, 0.5, 1.0]))
    x = np.random.default_rng(5).random((40000, 3)) * ctx.size + ctx.lo
    B = ic.state(p, x, ctx)["magnetic_field"]
    a = np.array([1.0, 0.0, 2.0]) / np.sqrt(5.0)
    assert np.abs(B @ a).max() < 1e-18
    mag = np.linalg.norm(B, axis=1)
    inside = mag > 0
    assert np.allclose(mag[inside], A0, rtol=1e-12, atol=0)
    # volume fraction of the loop: pi R^2 sqrt 5 / 2 = 0.3161 (binomial sigma 0.0023)
    assert inside.mean() == pytest.approx(np.pi * 0.09 * np.sqrt(5.0) / 2.0, abs=0.01)
    for shift in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0], [-1.0, 1.0, -2.0]):
        B2 = ic.state(p, x + np.array(shift), ctx)["magnetic_field"]
        assert np.abs(B2 - B).max() < 1e-15
    # an axis point is at r_perp = 0 and the loop is centred on it: e_r flips across the line
    c = np.zeros(3)
    e = np.array([0.0, 1.0, 0.0])
    Bpm = ic.state(p, np.array([c + 0.1 * e, c - 0.1 * e]), ctx)["magnetic_field"]
    assert np.allclose(Bpm[0], -Bpm[1], rtol=0, atol=1e-18)
    assert np.allclose(Bpm[0], A0 * np.cross(a, e), rtol=0, atol=1e-18)
    with pytest.raises(scn.SceneError, match="not periodic"):
        scn.load("field_loop_3d", ["initial.axis=[1.0, 0.3, 2.0]"])
    with pytest.raises(scn.SceneError, match="overlap"):
        scn.load("field_loop_3d", ["initial.radius=0.46"])
    with pytest.raises(scn.SceneError, match="periodic there"):
        scn.load("field_loop_3d", ["mesh.periodic=[false, true, true]"])
    with pytest.raises(scn.SceneError, match="only for 3D"):
        scn.load("field_loop", ["initial.axis=[0.0, 0.0, 1.0]"])
    # an axis along a box edge is periodic (m = (0, 0, 1))
    assert scn.load("field_loop_3d", ["initial.axis=[0.0, 0.0, 1.0]"]).initial.params["axis"]
