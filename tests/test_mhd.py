"""FLIP MHD: projection, field-loop advection (Galilean invariance), MHD Kelvin-Helmholtz.

The magnetic field is a particle variable (moments mu_p = B V_p), deposited as a
magnetization and projected to a solenoidal B on the grid every step.
"""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.field import projection
from flipfem.geometry import mesh
from flipfem.particles import transfer
from flipfem.problems import conditions
from flipfem.run import diagnostics, simulation
from flipfem.theory import eigenmode


@pytest.mark.mpi
@pytest.mark.parametrize("periodic", [(True, True), (False, True), (False, False)])
def test_projection_is_solenoidal_to_round_off(periodic):
    """D(M - G phi) = 0 at every vertex (walls and periodic faces included), relative to
    |B|/h: the required target is 1e-10; measured ~1e-14."""
    s = scn.load("field_loop", ["mesh.cells=[24, 12]", "initial.velocity=[0.0, 0.0]",
                                f"mesh.periodic=[{str(periodic[0]).lower()}, "
                                f"{str(periodic[1]).lower()}]"])
    X = mesh.box_vertices(s.mesh.cells, s.mesh.size, s.mesh.origin,
                          ("geometric", "cluster"), (2.0, 2.0))
    lm = mesh.build(X, s.mesh.periodic)
    st = conditions.seed(lm, s)
    V = lm.cell_volumes[: lm.num_owned]
    M = transfer.p2g_cell(lm, st, st.extra["moment"]) / V[:, None]
    pr = projection.Projection(lm)
    r = pr.project(M)
    assert pr.relative_divergence(M) > 1e-3          # the deposit is not solenoidal
    assert r.divb < 1e-12
    # projecting again changes nothing (a projection)
    assert np.allclose(pr.project(r.B).B, r.B, rtol=0, atol=1e-12 * np.abs(r.B).max())
    pr.destroy()


def test_orszag_tang_state_and_solenoidal_deposit():
    """The orszag_tang condition: v = (-sin 2 pi y, sin 2 pi x), B = B0 (-sin 2 pi y,
    sin 4 pi x), B0 = 1/sqrt(4 pi), rho = 25/(36 pi), p = 5/(12 pi) at random points; each B
    component depends on the other coordinate only, so on a uniform 16^2 mesh with uniform
    particles the deposited magnetization is already discretely solenoidal (measured relative
    div 9e-16; the field loop's deposit has > 1e-3) and the projection leaves it
    (runtime 1.7 s on a loaded machine).
    """


    s = scn.load("orszag_tang", ["mesh.cells=[16, 16]"])
    ic = conditions.get("orszag_tang")
    assert ic.dims == (2,) and "magnetic" in ic.needs
    x = np.random.default_rng(3).random((50, 2))
    ctx = conditions.Context(physics=s.physics, lo=np.zeros(2), hi=np.ones(2))
    st = ic.state(s.initial.params, x, ctx)
    sx, sy = np.sin(2 * np.pi * x[:, 0]), np.sin(2 * np.pi * x[:, 1])
    assert np.allclose(st["velocity"], np.column_stack([-sy, sx]), rtol=0, atol=1e-14)
    B0 = 1 / np.sqrt(4 * np.pi)
    assert np.allclose(st["magnetic_field"],
                       B0 * np.column_stack([-sy, np.sin(4 * np.pi * x[:, 0])]), rtol=0,
                       atol=1e-14)
    assert np.allclose(st["density"], 25 / (36 * np.pi)) and np.allclose(st["pressure"],
                                                                         5 / (12 * np.pi))
    X = mesh.box_vertices(s.mesh.cells, s.mesh.size, s.mesh.origin)
    lm = mesh.build(X, s.mesh.periodic)
    store = conditions.seed(lm, s)
    M = transfer.p2g_cell(lm, store, store.extra["moment"]) / lm.cell_volumes[: lm.num_owned,
                                                                              None]
    pr = projection.Projection(lm)
    assert pr.relative_divergence(M) < 1e-12
    assert np.allclose(pr.project(M).B, M, rtol=0, atol=1e-12 * np.abs(M).max())
    pr.destroy()


def field_loop_retained(overrides):
    sim = simulation.Simulation(scn.load("field_loop", overrides))
    sim.transfer.to_grid(sim.store)
    w0 = sim.transfer.magnetic_energy
    divb = []
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance(dt_max=sim.scene.time.end - sim.t)
        divb.append(sim.transfer.divb)
    sim.transfer.to_grid(sim.store)
    w1 = sim.transfer.magnetic_energy
    sim.destroy()
    return w1 / w0, max(divb)


def test_field_loop_is_galilean_invariant():
    """Gardiner & Stone's loop, CI-sized at 64 x 32 (the 128 x 64 figures are in the README
    and demos/demo_field_loop.py): advected with v = (2, 1) to t = 2, five times faster,
    and at rest, with the same dt = 0.02. A uniform flow does not deform the cells, so the
    particles' moments are carried unchanged and the magnetic energy is kept up to the
    sampling of the deposit (measured 1.00000, 1.00000, 0.99999). Bounds: the required
    >= 0.95 and 1 % agreement; div B at round-off (1e-10 target) throughout."""
    kept = {}
    for v in ("[2.0, 1.0]", "[10.0, 5.0]", "[0.0, 0.0]"):
        kept[v], divb = field_loop_retained(["mesh.cells=[64, 32]", "time.dt=0.02",
                                             f"initial.velocity={v}"])
        assert divb < 1e-10
    assert kept["[2.0, 1.0]"] >= 0.95
    for v in ("[10.0, 5.0]", "[0.0, 0.0]"):
        assert kept[v] == pytest.approx(kept["[2.0, 1.0]"], rel=0.01)


@pytest.mark.mpi
def test_moments_from_the_vector_potential():
    """particles.moments: the 2D loop (A_z = A0 (R - r)) started from its potential on a
    graded, partly periodic mesh: the deposit is the discrete curl of the vertex A_z to the
    CG tolerance (measured 6.7e-11 of max |B|; bound 1e-8), so it is solenoidal before any
    projection (relative div 1.8e-11 against 4.0e-2 from B(x_p) V_p; bound 1e-9) and the
    projection leaves it.
    'potential' for a condition that gives none is a scene error (runtime 2 s)."""
    from flipfem.grid import operators

    base = ["mesh.cells=[32, 16]", 'mesh.grading=["geometric", "cluster"]',
            "mesh.grading_ratio=[2.0, 2.0]", "mesh.periodic=[true, false]",
            "initial.velocity=[2.0, 0.0]"]   # along the walls, which the scene refuses crossed
    div = {}
    for moments in ("potential", "field"):
        sim = simulation.Simulation(scn.load("field_loop", [*base,
                                                            f"particles.moments='{moments}'"]))
        lm, tr, st = sim.lm, sim.transfer, sim.store
        M = transfer.p2g_cell(lm, st, st.extra["moment"], tr.shape) / tr.volume0[:, None]
        div[moments] = tr.projection.relative_divergence(M)
        B, _ = tr.magnetic_field(st)
        if moments == "potential":
            assert sim.moments_start["deposit_error"] < 1e-8
            from flipfem.problems import conditions

            ic = conditions.get("field_loop")
            A = ic.potential(sim.scene.initial.params, lm.vertex_coords[lm.dof_logical],
                             conditions.context(sim.scene, lm))
            KA = operators.cell_curl(tr.a0, tr.volume0, A[:, None], lm.cell_dofs)
            scale = lm.comm.allreduce(float(np.abs(KA).max()), op=MPI.MAX)
            assert lm.comm.allreduce(float(np.abs(B - KA).max()), op=MPI.MAX) < 1e-8 * scale
        sim.destroy()
    assert div["potential"] < 1e-9
    assert div["field"] > 1e-3
    with pytest.raises(scn.SceneError, match="no vector potential"):
        scn.load("orszag_tang", ["particles.moments='potential'"])


def mhd_kh(field, boost=0.0, extra=()):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        'physics.terms=["hydro", "magnetic"]', f"initial.field={field}",
        f"initial.boost={boost}", *extra]))
    k = 2 * np.pi / sim.scene.mesh.size[0]
    t, a = diagnostics.mode_history(sim, np.array([k, 0.0]), 1, sim.scene.time.end)
    sim.destroy()
    return t, a


def test_mhd_kelvin_helmholtz_growth_stability_and_boost():
    """Field along the flow: B = 0.1 (Alfven Mach number 10, sub-critical): growth within
    5 % of the eigenvalue (measured -0.82 % with the defaults since the moment G2P follows
    the particle volume (-0.47 % before); boosted by 5 V0 the rate changes by < 2 % (measured
    1.3e-5); B = 0.6 (Alfven Mach 1.7 < 2: stable, seeded with the simple shape): the mode
    does not grow (measured: its amplitude falls from 1.1e-5 to 7.3e-7). Seeded instead with
    the eigenvalue solve's neutral mode, whose growth rate is +-3e-12 by the machine's
    rounding, it started at the noise level and the verdict was a coin toss."""
    a, L = 0.05, 0.706611033196
    k = 2 * np.pi / L
    m = eigenmode.fastest(k, 0.5, lambda z: 1 + 0 * z, lambda z: 0.5 * np.tanh(z / a),
                          lambda z: 0.1 + 0 * z, gamma=5 / 3, p_top=2.4, N=96, map_c=3.0)
    t, amp = mhd_kh(0.1)
    rest = diagnostics.fit_growth(t, amp, 0.25, 2.5).rate
    assert rest == pytest.approx(m.sigma.real, rel=0.05)
    t, amp = mhd_kh(0.1, boost=5.0)
    assert diagnostics.fit_growth(t, amp, 0.25, 2.5).rate == pytest.approx(rest, rel=0.02)
    t, amp = mhd_kh(0.6)
    assert amp[-1] < amp[0]


def test_a_neutral_mode_is_not_seeded_as_a_growing_one():
    """The seeding's and the growth diagnostic's test of growth: the eigenvalue solve returns a
    stable layer's fastest mode with a growth rate at its rounding (+2.7e-12 for the B = 0.6
    layer above, |sigma| 1083; the sign depends on the machine), which must count as stable;
    a growing mode and a mode without a finite normalization are told apart."""
    from types import SimpleNamespace

    from flipfem.problems.conditions.base import growing

    assert not growing(SimpleNamespace(scale=1.0, sigma=complex(2.7e-12, 1082.5)))
    assert not growing(SimpleNamespace(scale=1.0, sigma=complex(-2.7e-12, 1082.5)))
    assert growing(SimpleNamespace(scale=1.0, sigma=complex(1.6826, 2e-14)))
    assert not growing(SimpleNamespace(scale=np.inf, sigma=complex(1.6826, 0.0)))


def grid_energy(step, grid, res):
    """Total grid energy at both ends of one Lagrangian step and the final kinetic energy."""
    from flipfem.grid.solver import grid_energies

    e = grid_energies(step, grid, res)
    return e[0].sum(), e[1].sum(), e[1, 0]


@pytest.mark.mpi
def test_mhd_grid_step_conserves_energy():
    """theta = 1/2, ideal MHD: the Lagrangian grid step conserves kinetic + internal +
    magnetic energy to the solver tolerance, step after step (a strongly magnetised KH layer,
    B = 0.3, with a large seed so that the field lines are bent)."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        'physics.terms=["hydro", "magnetic"]', "initial.field=0.3", "initial.amplitude=0.05",
        "solver.snes_rtol=1e-12", "solver.snes_atol=1e-16"]))
    conserving_grid_steps(sim, 5, 0.02)
    sim.destroy()


def conserving_grid_steps(sim, steps, dt, after_step=None):
    """Run ``steps`` FLIP steps by hand, asserting that each Lagrangian grid step conserves
    kinetic + internal + magnetic energy to 1e-10 of the kinetic energy (theta = 1/2, tight
    solver tolerances); ``after_step(step_solver)`` runs after each grid step."""
    step = sim.step_solver
    for _ in range(steps):
        grid = sim.transfer.to_grid(sim.store)
        step.begin(grid)
        res = step.solve(dt)
        assert res.converged
        e0, e1, ke1 = grid_energy(step, grid, res)
        assert abs(e1 - e0) <= 1e-10 * ke1, (e1 - e0) / ke1
        if after_step is not None:
            after_step(step)
        sim.transfer.to_particles(sim.store, grid, res)
        sim.transfer.move(sim.store, res, dt)


def test_magnetic_rayleigh_taylor_growth_and_stabilisation():
    """The validation RT layer (delta = 0.02) with a field along the interface, k along B:
    B_c = sqrt(g (rho_h - rho_l) / (2 k)). At 0.5 B_c the rate is within 5 % of the profile's
    eigenvalue (measured +0.64 % of 0.4842); at 1.2 B_c the seeded mode does not grow
    (measured: amplitude x 0.42 by t = 4.5)."""


    Bc = np.sqrt(0.1 * (2.0 - 1.0) / (2 * 4 * np.pi))
    for f in (0.5, 1.2):
        s = scn.load("rayleigh_taylor", ['physics.terms=["hydro", "gravity", "magnetic"]',
                                         f"initial.field={f * Bc}"])
        sim = simulation.Simulation(s)
        t, a = diagnostics.mode_history(sim, np.array([4 * np.pi, 0.0]), 1, s.time.end)
        ref = conditions.get("rayleigh_taylor").growth(s.initial.params,
                                                    conditions.context(s, sim.lm))["rate"]
        sim.destroy()
        if f < 1:
            assert diagnostics.fit_growth(t, a, 1.0, s.time.end).rate == pytest.approx(
                ref, rel=0.05)
        else:
            assert ref == 0.0 and a[-1] < a[0]


def _kh_magnetic_history(boost):
    sim = simulation.Simulation(scn.load("default", [
        "mesh.cells=[16, 32]", "time.dt=0.03", "time.end=4.5", "initial.amplitude=1e-2",
        f"initial.boost={boost}"]))
    tr = sim.transfer
    w = []
    while True:
        tr.to_grid(sim.store)
        w.append(tr.magnetic_energy)
        if sim.t >= sim.scene.time.end * (1 - 1e-12):
            break
        sim.advance(dt_max=sim.scene.time.end - sim.t)
    sim.destroy()
    return np.array(w) / w[0]


def test_mhd_kelvin_helmholtz_nonlinear_peak_is_galilean_invariant():
    """The default scene's layer (Alfven Mach 5) seeded at 1e-2 rolls up and winds its field:
    the grid magnetic energy peaks at 1.375 W(0) near t = 3.4 and falls as the wound field
    reconnects (16 x 32 cells, dt = 0.03, to t = 4.5; benchmarks/bench_kh_boost.py has 24 x 48
    and 48 x 96). Boosted by 5 V0 along the layer (the boosted flow crosses 3.4 cells per
    step) the peak changes by -6.6e-4 relative and the whole history by at most 2.4e-3 of the
    peak's rise (measured 2026-12-25; an earlier version measured -8.5e-5 and 2.2e-3).
    Athena++ loses 7-14 % of the peak when boosted (the mission's bar). Bounds:
    the peak rises above 1.3 W(0) (the nonlinear phase is reached), boosted peak within 1e-3,
    history within 1 % of the rise (runtime about 16 s)."""
    rest, boosted = _kh_magnetic_history(0.0), _kh_magnetic_history(5.0)
    assert rest.max() > 1.3
    assert boosted.max() == pytest.approx(rest.max(), rel=1e-3)
    assert np.abs(boosted - rest).max() < 0.01 * (rest.max() - 1.0)


def test_cfl_step_uses_the_fast_magnetosonic_speed():
    """time.cfl in a magnetic scene: dt = cfl h / (c_f + |u|), c_f^2 = c_s^2 + |B|^2 / rho
    (the fast speed across the field). The fast-wave scene at rest (amplitude 0, beta 0.6:
    c_f = 1.64 c_s), 8 x 8 cells of width h: dt = 0.5 h / c_f to round-off, where the sound
    speed alone gave 0.5 h / c_s, 1.64 times longer."""
    from flipfem.run import waves

    sim = simulation.Simulation(scn.load("fast_wave", [
        *[o for o in waves.box("fast", 8, "2d", 16) if not o.startswith("time.dt")],
        "initial.amplitude=0", "time.cfl=0.5"]))
    grid = sim.transfer.to_grid(sim.store)
    rho = grid.cell_mass / grid.volume0
    cs2 = sim.scene.physics.gamma * (sim.scene.physics.gamma - 1.0) * grid.cell_energy
    cf = np.sqrt(cs2 + np.sum(grid.magnetic_field**2, axis=1) / rho)
    h = sim.comm.allreduce(float(sim.h.min()), op=MPI.MIN)
    cf_max = sim.comm.allreduce(float(cf.max()), op=MPI.MAX)
    dt = sim.cfl_dt(grid)
    speed = sim.comm.allreduce(float(np.abs(grid.u0).max()) if grid.u0.size else 0.0,
                               op=MPI.MAX)
    sim.destroy()
    assert speed < 1e-12
    assert dt == pytest.approx(0.5 * h / cf_max, rel=1e-6)
    assert cf_max > 1.5 * np.sqrt(cs2.max())


@pytest.mark.parametrize("magnetic", [True, False])
def test_the_compiled_cfl_bound_is_the_formula(magnetic):
    """The compiled min_c h_c / (c_c + max_v |u_v|) of :meth:`Simulation.cfl_dt` against
    its numpy form on random cells, with empty cells (m = 0: no field term), negative
    energies (clipped at 0) and without a field: equal to round-off (measured: bit for
    bit); a NaN energy gives a NaN bound, as numpy's min does."""
    rng = np.random.default_rng(7)
    n, d = 400, 2
    dofs = rng.integers(0, 300, size=(n, 4))
    h, e, m, v0 = rng.random(n) + 0.1, rng.standard_normal(n), rng.random(n), rng.random(n)
    m[::7] = 0.0
    u0 = rng.standard_normal((300, d))
    B = rng.standard_normal((n, d)) if magnetic else np.zeros((0, 1))
    g1 = (5 / 3) * (2 / 3)
    c2 = g1 * np.maximum(e, 0.0)
    if magnetic:
        c2 = c2 + np.sum(B**2, axis=1) * v0 / np.where(m > 0, m, np.inf)
    speed = np.linalg.norm(u0[dofs], axis=2).max(axis=1)
    ref = np.min(h / np.maximum(np.sqrt(c2) + speed, 1e-300))
    got = simulation._cfl_min(h, e, m, v0, B, u0, dofs, g1)
    assert got == pytest.approx(ref, rel=1e-14)
    e[5] = np.nan
    assert np.isnan(simulation._cfl_min(h, e, m, v0, B, u0, dofs, g1))


@pytest.mark.mpi
def test_the_cycle_returns_its_field_energy_loss_as_heat():
    """Orszag-Tang, 32^2, to t = 0.25 (shocks form): kinetic + internal + magnetic energy of
    the particles is kept to 1e-9 of its start (measured 5.9e-11) with the field heating in
    every step (solver.field_heating = "always"), where without it the particle-grid cycle
    loses 5.6e-3 of it (the field transfer's smoothing and the projection; 6.8e-3 without the
    scene's artificial viscosity); the heat returned equals that loss to 2 % (measured
    5.61e-3). The default, heating in the steps with shocked cells, returns all but the loss
    before the first shock: at least 90 % of it (measured drift -1.08e-4, 1.9 % of the
    loss)."""
    out = {}
    for heating in ("always", "never", "shocks"):
        sim = simulation.Simulation(scn.load("orszag_tang", [
            "mesh.cells=[32, 32]", "time.end=0.25", f"solver.field_heating={heating}"]))
        e0 = sim.totals()["total"]
        heat = 0.0
        while sim.t < 0.25 * (1 - 1e-12):
            heat += sim.advance(dt_max=0.25 - sim.t).get("field_heat", 0.0)
        out[heating] = ((sim.totals()["total"] - e0) / e0, heat / e0)
        sim.destroy()
    print("energy drift, heat:", out)
    assert abs(out["always"][0]) < 1e-9
    assert out["never"][0] < -3e-3
    assert out["always"][1] == pytest.approx(-out["never"][0], rel=0.02)
    assert abs(out["shocks"][0]) < 0.1 * abs(out["never"][0])
