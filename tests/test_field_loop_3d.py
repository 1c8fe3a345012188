"""The 3D field loop (Gardiner & Stone 2008): a loop whose axis
a = (1, 0, 2)/sqrt 5 is tilted out of every mesh plane, on hexahedra in the triply periodic
1 x 1 x 2 box, advected with v = (1, 1, 2) (and 5 v, and at rest) to t = 1.

Coarse: 8 x 8 x 16 cells, 2^3 particles per cell, dt = 0.05 (20 steps; Courant number
|v_z| dt / h = 0.8 for v, 4 for 5 v). Runtime of this file: about 9 s serial on a warm JIT
cache and a quiet machine (four 20-step runs); the first run on a fresh cache also compiles
the 3D kernels and forms (about 2 min).

Exact solution: a pure translation; B = curl(A a) = A0 a x e_r is perpendicular to the axis
(B . a = 0). The scene starts the moments from the vector potential A(r_perp) a
(``particles.moments = "auto"``): their deposit is the discrete curl K A, solenoidal and
perpendicular to a. Measured (this set-up, serial; under mpirun -n 2 the energies kept agree
with serial to 15 digits):

* relative div B of every step's projected field <= 1.3e-14 (bound: the required 1e-10);
* grid magnetic energy kept from t = 0 to t = 1: 0.9999985 (moving), 0.9999983 (at rest);
  with A0 = 1e-5 (beta = 2e10, a kinematic loop) to 2e-15: what the A0 = 1e-3 loop loses
  is its own Lorentz force at work, not advection error;
* max_c |B_c . a| / A0 of the grid field: 3.6e-12 at t = 0 (the start's CG tolerance);
  over the run 4.6e-7 (moving), 4.8e-7 (static): the loop's magnetic pressure (beta^-1 =
  A0^2 / 2p = 5e-7) drives flows whose discrete induction on the tilted mesh is not exactly
  perpendicular to a; it scales as A0^2 (static loop at A0 = 1e-4: 4.8e-9). At A0 = 1e-5
  the moving loop keeps it at 8.6e-12: round-off, as the kinematic exact solution.
* Started from B(x_p) V_p instead (``particles.moments = "field"``), the deposit has
  M . a = 0 exactly but is not solenoidal, and the projection's G phi has axial components:
  3.3e-3 A0 at t = 0 (a projection discretization error at the loop's edge; 1.4e-3 / 4.8e-4 /
  2.6e-4 / 8.8e-5 A0 at 8 / 12 / 16 / 24 cells for the smooth profile: order 2.4).
"""

import functools

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.problems import conditions
from flipfem.run import simulation

CASE = ["mesh.cells=[8, 8, 16]", "time.dt=0.05"]
A0 = 1e-3


def _deposit(sim) -> np.ndarray:
    """The magnetization M_c = sum_p mu_p W_c / V_c of the particles' moments."""
    tr = sim.transfer
    return transfer.p2g_cell(tr.lm, sim.store, sim.store.extra["moment"],
                             tr.shape) / tr.volume0[:, None]


def _axis(sim) -> np.ndarray:
    p = sim.scene.initial.params
    return conditions.loop_axis(p["axis"] or conditions.LOOP_AXIS, sim.scene.mesh.size,
                             p["radius"])[0]


def _max_along(sim, field, a) -> float:
    """max_c |field_c . a| over all ranks, in units of the loop strength A0."""
    top = sim.lm.comm.allreduce(float(np.abs(field @ a).max()), op=MPI.MAX)
    return top / sim.scene.initial.params["strength"]


@functools.cache
def loop_run(velocity, *extra):
    """Run the coarse loop to t = 1 (once per set-up and process: the tests share the
    runs); per step: div B, max |B_c . a| / A0 of the grid field; at the start: max
    |M_c . a| / A0 of the deposit and the start's figures; the retained grid magnetic
    energy."""
    sim = simulation.Simulation(scn.load("field_loop_3d", [*CASE, f"initial.velocity={velocity}",
                                                           *extra]))
    a = _axis(sim)
    tr = sim.transfer

    def axial():
        return _max_along(sim, tr.magnetic_field(sim.store)[0], a)

    deposit = _max_along(sim, _deposit(sim), a)
    ba = [axial()]
    w0 = tr.magnetic_energy
    divb = []
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance(dt_max=sim.scene.time.end - sim.t)
        divb.append(tr.divb)       # the step's own projection
        ba.append(axial())         # the field the next step starts from
    kept = tr.magnetic_energy / w0
    start = dict(sim.moments_start)
    sim.destroy()
    return {"kept": kept, "divb": max(divb), "axial": np.array(ba), "deposit": deposit,
            "steps": len(divb), "start": start}


@pytest.fixture(scope="module")
def loops():
    return {v: loop_run(v) for v in ("[1.0, 1.0, 2.0]", "[5.0, 5.0, 10.0]", "[0.0, 0.0, 0.0]")}


def test_field_loop_3d_solenoidal_and_energy(loops):
    """div B at round-off every step (the required 1e-10; measured <= 1.2e-14) and the moving
    loop's magnetic energy kept to 1e-3 (measured 0.9999992 here; 8, 12 and 16 cells across
    the box width in benchmarks/RESULTS.md all keep > 0.99999: a uniform flow does not deform
    the cells, so the moments are carried unchanged up to the solver's tolerance)."""
    for v, r in loops.items():
        assert r["steps"] == 20
        assert r["divb"] < 1e-10, v
    assert loops["[1.0, 1.0, 2.0]"]["kept"] >= 0.999


def test_field_loop_3d_galilean_invariance(loops):
    """Moving, 5x faster and static loops keep the same energy to 1e-4 relative (measured
    differences ~1e-7; the 2D test's 1 % is the required bound, the 3D loop is held tighter
    because nothing but the solver tolerance separates the three runs)."""
    ref = loops["[1.0, 1.0, 2.0]"]["kept"]
    for v in ("[5.0, 5.0, 10.0]", "[0.0, 0.0, 0.0]"):
        assert loops[v]["kept"] == pytest.approx(ref, rel=1e-4, abs=0)


def test_field_loop_3d_axial_component(loops):
    """B . a with the moments started from the vector potential. The deposit is K A to the
    start's CG tolerance (measured 5e-11 of max |K A|; bound 1e-9) and has M . a = 0 to
    round-off (bound 1e-12 A0), and so does the first projected field (measured 3.6e-12;
    bound 1e-10 A0: the CG tolerance 1e-10). Over the run the loop's own Lorentz force adds
    an axial field of order beta^-1 = A0^2 / 2p = 5e-7 (see the module docstring; measured
    4.6e-7 moving, 4.8e-7 static and 5x faster: not advection); bound
    4 beta^-1 = 2e-6."""
    beta_inv = 1e-3**2 / 2.0
    for v, r in loops.items():
        assert r["start"]["deposit_error"] < 1e-9, v
        assert r["deposit"] < 1e-12, v
        assert r["axial"][0] < 1e-10, v
        assert r["axial"].max() < 4 * beta_inv, v


def test_field_loop_3d_kinematic_loop_keeps_b_dot_a_at_round_off():
    """The moving loop at A0 = 1e-5 (beta = 2e10: the Lorentz force is 1e-4 of the scene's,
    the loop is carried kinematically): max_c |B_c . a| stays at the start's round-off over
    all 20 steps (measured 8.6e-12 A0; bound 1e-10 A0) and the energy is kept to 1e-10
    (measured: to 2e-15). On a uniform periodic grid a uniform translation of a regular
    particle lattice maps the deposit by a translation-invariant operator, which commutes with
    the discrete divergence, so the moving deposit stays solenoidal
    (:func:`test_translated_deposit_stays_solenoidal`)."""
    r = loop_run("[1.0, 1.0, 2.0]", "initial.strength=1e-5")
    assert r["steps"] == 20 and r["divb"] < 1e-10
    assert r["axial"].max() < 1e-10
    assert r["kept"] == pytest.approx(1.0, abs=1e-10)


def test_translated_deposit_stays_solenoidal():
    """The start's deposit K A of the tilted loop, then every particle translated by one
    offset (0.37, 0.21, 0.55) h that is not a lattice vector: the deposit of the same moments
    stays discretely solenoidal (measured relative div 2.0e-12 - the CG tolerance - against
    2.6e-2 when the moments are B(x_p) V_p; bound 1e-9; runtime about 3 s)."""
    from flipfem.field import projection
    from flipfem.particles import store as particles

    out = {}
    for moments in ("potential", "field"):
        sim = simulation.Simulation(scn.load("field_loop_3d", [
            *CASE, f"particles.moments='{moments}'"]))
        lm, st = sim.lm, sim.store
        h = np.array(sim.scene.mesh.size) / np.array(sim.scene.mesh.cells)
        particles.relocate(lm, st, st.x + np.array([0.37, 0.21, 0.55]) * h)
        M = _deposit(sim)
        pr = projection.Projection(lm)
        out[moments] = pr.relative_divergence(M)
        pr.destroy()
        sim.destroy()
    assert out["potential"] < 1e-9
    assert out["field"] > 1e-3


def test_field_loop_3d_field_start_has_a_projection_error():
    """Control: moments B(x_p) V_p (``particles.moments = "field"``). Their deposit has
    M . a = 0 to round-off (bound 1e-12 A0) but is not solenoidal; the projection's G phi on
    a mesh not aligned with a then has axial components: max_c |B_c . a| = 3.3e-3 A0 at
    t = 0 (bound > 1e-3: what the potential start removes; runtime 1 s)."""
    sim = simulation.Simulation(scn.load("field_loop_3d", [*CASE, "particles.moments='field'"]))
    a = _axis(sim)
    deposit = _max_along(sim, _deposit(sim), a)
    axial = _max_along(sim, sim.transfer.magnetic_field(sim.store)[0], a)
    assert sim.moments_start == {}
    sim.destroy()
    assert deposit < 1e-12
    assert axial > 1e-3


@pytest.mark.mpi
def test_field_loop_3d_moving_loop_on_any_number_of_ranks():
    """The moving loop alone, the checks of the three tests above (run serially on all three
    loops), so that `mpirun -n 2` covers the 3D loop at a third of the cost: div B < 1e-10
    every step, energy kept >= 0.999, the start's deposit K A and B . a at round-off, B . a
    below 4 beta^-1 over the run. Serial and 2 ranks agree to 15 digits in the energy kept
    (measured); serially it reuses the fixture's run."""
    r = loop_run("[1.0, 1.0, 2.0]")
    assert r["steps"] == 20 and r["divb"] < 1e-10
    assert r["kept"] >= 0.999
    assert r["start"]["deposit_error"] < 1e-9
    assert r["deposit"] < 1e-12 and r["axial"][0] < 1e-10
    assert r["axial"].max() < 2e-6


@pytest.mark.mpi
def test_field_loop_3d_axial_component_aligned():
    """Control: the loop with its axis along the mesh's z edges (m = (0, 0, 1)), started from
    B(x_p) V_p; the deposit is then z-independent, so is phi, and the projected field keeps
    B_z at round-off (measured 1e-14 A0; bound 1e-12 A0), against 3.3e-3 A0 for the tilted
    axis (runtime 2 s)."""
    sim = simulation.Simulation(scn.load("field_loop_3d", [*CASE,
                                                           "initial.axis=[0.0, 0.0, 1.0]",
                                                           "particles.moments='field'"]))
    B, _ = sim.transfer.magnetic_field(sim.store)
    bz = sim.lm.comm.allreduce(float(np.abs(B[:, 2]).max()), op=MPI.MAX) / A0
    divb = sim.transfer.divb
    sim.destroy()
    assert bz < 1e-12
    assert divb < 1e-10


@pytest.mark.parametrize("profile", ["cone", "smooth"])
@pytest.mark.parametrize("dim", [2, 3])
def test_field_loop_potential_is_the_field_s(profile, dim):
    """The loop's vector potential: curl A by central differences (step 1e-6) equals the
    condition's B at random points away from the cone's kink at r = R and the axis (relative
    1e-7 of A0: the difference quotient's round-off and truncation); the smooth profile's
    peak |B| is A0 at r = R / sqrt 7 and B . a = 0 (runtime < 1 s)."""
    s = scn.load("field_loop_3d" if dim == 3 else "field_loop", [f"initial.profile='{profile}'"])
    p = s.initial.params
    ic = conditions.get("field_loop")
    lo = np.array(s.mesh.origin)
    ctx = conditions.Context(physics=s.physics, lo=lo, hi=lo + np.array(s.mesh.size))
    x = np.random.default_rng(7).random((3000, dim)) * ctx.size + ctx.lo
    B = ic.state(p, x, ctx)["magnetic_field"]
    if dim == 3:
        a, _, r = conditions.fields._loop_offset_3d(p, x, ctx)
        assert np.abs(B @ a).max() < 1e-18
    else:
        r = np.linalg.norm(x - 0.5 * (ctx.lo + ctx.hi), axis=1)
    keep = (np.abs(r - p["radius"]) > 1e-4) & (r > 1e-4)
    eps = 1e-6
    curl = np.zeros_like(B)
    grads = []
    for i in range(dim):
        e = np.zeros(dim)
        e[i] = eps
        grads.append((ic.potential(p, x + e, ctx) - ic.potential(p, x - e, ctx)) / (2 * eps))
    if dim == 2:                  # B = (dA_z/dy, -dA_z/dx)
        curl = np.column_stack([grads[1], -grads[0]])
    else:                         # (curl A)_i = eps_ijk d_j A_k
        g = np.stack(grads)       # g[j, :, k] = d_j A_k
        curl = np.column_stack([g[1, :, 2] - g[2, :, 1], g[2, :, 0] - g[0, :, 2],
                                g[0, :, 1] - g[1, :, 0]])
    assert np.abs(curl - B)[keep].max() < 1e-7 * A0
    if profile == "smooth":
        peak = conditions.loop_field_magnitude(p, np.array([p["radius"] / np.sqrt(7.0)]))[0]
        assert peak == pytest.approx(A0, rel=1e-14)
        assert np.linalg.norm(B, axis=1).max() <= A0 * (1 + 1e-14)


def test_field_loop_3d_initial_condition():
    """The 3D condition at random points: B = A0 a x e_r inside r_perp < R (|B| = A0),
    zero outside, B . a = 0, periodic under the box translations; the loop's volume
    fraction pi R^2 |m L| / V; bad axes and radii are scene errors (runtime < 1 s)."""
    s = scn.load("field_loop_3d")
    p = s.initial.params
    ic = conditions.get("field_loop")
    ctx = conditions.Context(physics=s.physics, lo=np.array([-0.5, -0.5, -1.0]),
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


@pytest.mark.mpi
def test_projection_that_stops_at_its_iteration_cap_goes_on_from_its_phi(monkeypatch):
    """A projection whose Krylov solve stops at its iteration cap above the div B target
    (here the cap held at 5 iterations) continues from its phi, round after round, until B
    is solenoidal (or MAX_ROUNDS are spent): the deposit of a tilted loop's field moments
    (relative div 2.6e-2) needs more than one round of 5 GAMG iterations."""
    from flipfem.field import projection

    sim = simulation.Simulation(scn.load("field_loop_3d", [
        *CASE, "particles.moments='field'"]))
    M = _deposit(sim)
    monkeypatch.setattr(projection, "MAX_IT", 5)
    monkeypatch.setattr(projection, "MAX_ROUNDS", 40)
    pr = projection.Projection(sim.lm)
    r = pr.project(M)
    assert r.divb < projection.DIVB_TOL
    assert r.iterations > 5          # more than one round
    monkeypatch.setattr(projection, "MAX_ROUNDS", 1)
    with pytest.raises(RuntimeError, match="KSP reason -3"):
        pr.project(M)
    pr.destroy()
    sim.destroy()
