"""Resistive MHD: the curl pair's diffusion of B, its Joule heat, and the tearing instability.

The resistive step (flipfem/grid/physics/resistive.py) runs on the moved mesh after the ideal
Lagrangian step; these tests check it against exact solutions: the field-energy lost equals
the Joule heat (the grid step conserves total energy), a sinusoidal field decays as
exp(-eta k^2 t) with second-order convergence, and the Harris sheet tears at the rate of its
resistive eigenmode.
"""

import numpy as np
import pytest
from test_mhd import conserving_grid_steps

from flipfem import scene as scn
from flipfem.run import simulation

SINE = """
[scene]
description = "resistive decay of B_x = B0 sin(2 pi z)"
[mesh]
kind = "box"
size = [{w}, 1.0]
origin = [0.0, 0.0]
cells = [4, {n}]
periodic = [true, true]
[physics]
terms = ["hydro", "magnetic", "resistive"]
eta = 1e-2
[initial]
kind = "field_sine"
field = 1e-2
pressure = 1.0
[particles]
per_cell = [2, 2]
[time]
dt = 0.01
end = 1.0
"""


def decay_rate(tmp_path, n):
    """Fitted decay rate of the field amplitude (half that of W) and the whole-cycle energy
    change relative to W0."""
    path = tmp_path / f"sine{n}.toml"
    path.write_text(SINE.format(n=n, w=4.0 / n))
    sim = simulation.Simulation(scn.load(str(path)))
    first = sim.totals()
    t, w = [0.0], [first["magnetic"]]
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance(dt_max=sim.scene.time.end - sim.t)
        last = sim.totals()
        t.append(sim.t)
        w.append(last["magnetic"])
        assert last["divb"] < 1e-12
    sim.destroy()
    rate = -0.5 * np.polyfit(t, np.log(w), 1)[0]
    return rate, (last["total"] - first["total"]) / first["magnetic"]


def test_resistive_decay_of_a_sine_field_converges_at_second_order(tmp_path):
    """B_x = B0 sin(k z), eta = 1e-2, at rest in total-pressure balance: B decays as
    exp(-eta k^2 t) (eta k^2 = 0.3948). Measured rate errors -5.0 % / -1.28 % / -0.32 % at
    16 / 32 / 64 cells per wavelength (order 2.0). Bounds: order within [1.7, 2.3] and the
    64-cell error below 0.5 %. The whole-cycle energy change (+2.1 / 0.52 / 0.13 % of W0,
    reported, bounded at 2x) is the G2P transfer of the field change, not the grid step (see
    the next test)."""
    exact = 1e-2 * (2 * np.pi) ** 2
    err, drift = [], []
    for n in (16, 32, 64):
        rate, d = decay_rate(tmp_path, n)
        err.append(rate / exact - 1.0)
        drift.append(d)
    order = np.polyfit(np.log([16, 32, 64]), np.log(np.abs(err)), 1)[0]
    assert 1.7 <= -order <= 2.3, err
    assert abs(err[-1]) < 5e-3, err
    assert abs(drift[-1]) < 2 * 1.3e-3, drift


@pytest.mark.mpi
def test_joule_heat_balances_the_field_energy_lost():
    """theta = 1/2, eta = 1e-2, a bent field (KH layer, B = 0.3, large seed): the grid step
    conserves kinetic + internal + magnetic energy to the solver tolerance, and the Joule heat
    equals the field energy the resistive step removes (measured to 1e-13; 1 % required)."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        'physics.terms=["hydro", "magnetic", "resistive"]', "physics.eta=1e-2",
        "initial.field=0.3", "initial.amplitude=0.05", "initial.seed=simple",
        "solver.snes_rtol=1e-12", "solver.snes_atol=1e-16"]))

    def joule_balance(step):
        term = next(t for t in step.terms if t.name == "resistive")
        assert term.joule > 0.0
        assert term.joule == pytest.approx(term.magnetic_loss, rel=1e-8)

    conserving_grid_steps(sim, 3, 0.02, joule_balance)
    sim.destroy()


def test_current_density_diagnostic_matches_the_sine_field(tmp_path):
    """B_x = B0 sin(k z) has J_z = -B0 k cos(k z): rms B0 k / sqrt 2, max B0 k (k = 2 pi,
    B0 = 1e-2). The vertex current of the conjugate curl, at 32 cells per wavelength, is
    within 1 % of both (the cell deposit and J's stencil smooth at O((k h)^2) = 4 %, measured
    -0.6 %); the field is at rest, so the vorticity is zero."""
    path = tmp_path / "sine.toml"
    path.write_text(SINE.format(n=32, w=0.125))
    sim = simulation.Simulation(scn.load(str(path)))
    row = sim.totals()
    sim.destroy()
    k = 2 * np.pi
    assert row["current_rms"] == pytest.approx(1e-2 * k / np.sqrt(2), rel=0.01)
    assert row["current_max"] == pytest.approx(1e-2 * k, rel=0.01)
    assert row["vorticity_rms"] == 0.0


def test_tearing_mode_grows_at_the_resistive_eigenvalue():
    """Harris sheet B_x = tanh(z), k a = 0.5, beta = 5, S = 100 (eta = 1e-2; the benchmark
    bench_tearing.py runs S = 1e3..1e4 on the scene's mesh), walls at |z| = 7.5 (linmhd: the
    rate 0.03825 differs from that with walls at 15 by 0.3 %), 24 x 48 cells clustered at the
    sheet, the mass-matrix field transfer, dt = 2, the scene's seed (peak v_z 1e-7: linear to
    the end). The B_z Fourier coefficient of the seeded eigenmode is fitted over t in
    [40, 100] (2.3 e-folds, after the start-up transient). Measured with a 1e-6 seed: +2.4 %
    (+2.4 % over [80, 100] as well: the local rate is flat); dt = 1: +1.4 %. A 1e-4 seed
    (island as wide as the layer) gave -5.5 % at dt = 1 and local rates falling through the
    run; the interpolated field transfer -13.5 % (16 x 64). Bound: the required 10 %."""
    fit, g = tearing_fit()
    assert g["quantity"] == "field" and g["rate"] == pytest.approx(0.03825, rel=1e-3)
    assert fit.rate == pytest.approx(g["rate"], rel=0.10), fit


def tearing_fit(extra=()):
    """The tearing test's run (``extra``: further scene overrides, e.g. another mesh): the
    fit of the seeded B_z coefficient over t in [40, 100] and the condition's growth()."""
    from flipfem.problems import conditions
    from flipfem.run import diagnostics

    s = scn.load("tearing", ["physics.eta=1e-2", "mesh.size=[12.566370614359172, 15.0]",
                             "mesh.origin=[0.0, -7.5]", "mesh.cells=[24, 48]",
                             "mesh.grading_ratio=[1.0, 6.0]", "time.dt=2.0", "time.end=100",
                             *extra])
    sim = simulation.Simulation(s)
    g = conditions.get("tearing").growth(s.initial.params, conditions.context(s, sim.lm))
    t, a = diagnostics.mode_history(sim, g["k"], g["component"], s.time.end, quantity="field")
    sim.destroy()
    return diagnostics.fit_growth(t, a, 40.0, 100.0), g


@pytest.mark.mpi
def test_resistive_increment_keeps_b_normal_zero_at_walls_and_edges():
    """3D box with walls along y and z (6 x 8 x 10 cells, edges where they meet): the
    resistive increment curl_c(eta P J) of a random field has no normal component on the
    walls, i.e. zero conjugate divergence at every vertex including the wall vertices
    (measured 1e-16 relative; keeping the span of the two normals at the edge vertices, as
    before, gave 5.1e-2 for this field). E is zero at the edge vertices and normal on the
    faces. 0.1 s."""
    from types import SimpleNamespace

    from mpi4py import MPI

    from flipfem.field.projection import Projection
    from flipfem.geometry import mesh
    from flipfem.grid.physics.resistive import Resistive

    lm = mesh.build(mesh.box_vertices((6, 8, 10), (0.6, 0.8, 1.0)), (True, False, False),
                    MPI.COMM_WORLD)
    scene = SimpleNamespace(physics=SimpleNamespace(eta=0.1, sustain_current=False),
                            solver=SimpleNamespace(theta=0.5))
    term = Resistive(scene, lm)
    term._set_mesh(lm.vertex_coords[lm.cell_vertices])
    B = np.random.default_rng(5 + lm.comm.rank).standard_normal((lm.num_owned, 3))
    E = term.electric_field(term.current(B))
    wd, Q = lm.wall_constraints
    edge = np.trace(Q, axis1=1, axis2=2) > 1.5
    assert edge.any() or lm.comm.size > 1
    assert np.all(E[wd[edge]] == 0.0)
    face = wd[~edge]
    assert np.allclose(np.einsum("nij,nj->ni", Q[~edge], E[face]), E[face], rtol=0, atol=1e-14)
    proj = Projection(lm)
    assert proj.relative_divergence(B) > 0.1            # the random B itself is not solenoidal
    assert proj.relative_divergence(term.apply_k(B)) < 1e-13
    proj.destroy()
    term.destroy()
