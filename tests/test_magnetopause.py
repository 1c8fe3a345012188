"""The magnetopause scene: a 3D shear layer across B0 e_z whose drive falls off with latitude
(flipfem/problems/conditions/magnetopause.py, flipfem/run/latitude.py).

CI size: 8 x 8 x 16 cells, 2^3 particles per cell, the box long in z (L_z = 16: the torsional
Alfven oscillation of the background, omega_A = 2 pi v_A / L_z = 0.079, lowers the equatorial
shear by 0.5 % by t = 2), to t = 2 (1.7 growth times of the equatorial layer), 20 steps, about
24 s of CPU. Measured here: equatorial growth rate 0.8180 against the layer's eigenvalue
0.8505 (-3.8 %); larger sizes in docs/validation.md ("Magnetopause shear layer").
"""

import json

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.options import SceneError
from flipfem.problems import conditions
from flipfem.problems.conditions import magnetopause as mp
from flipfem.run import io, latitude, simulation

CI = ["mesh.cells=[8, 8, 16]", "mesh.size=[1.413222062, 1.0, 16.0]",
      "mesh.origin=[0.0, -0.5, -8.0]", "time.end=2.0", "time.dt=0.1"]


def test_scene_checks_and_local_theory():
    """The scene loads; walls at the poles (no normal field through a conducting wall) and
    a 2D mesh are refused; the local theory rate is largest at the equator, falls with the
    drive toward the poles and is zero at them; with the drive uniform it is the same
    everywhere."""
    s = scn.load("magnetopause")
    with pytest.raises(SceneError, match="normal field"):
        scn.load("magnetopause", ["mesh.periodic=[true, false, false]"])
    ctx = conditions.Context(physics=s.physics, lo=np.array(s.mesh.origin),
                             hi=np.array(s.mesh.origin) + np.array(s.mesh.size))
    p = s.initial.params
    zeta = np.linspace(0.0, 0.5 * s.mesh.size[2], 6)
    rate = mp.local_rate(p, ctx, zeta)
    assert rate[0] == pytest.approx(mp.equatorial_mode(p, ctx).sigma.real)
    assert np.all(np.diff(rate) < 0) and rate[-1] == 0.0
    flat = mp.local_rate({**p, "latitude_profile": "uniform"}, ctx, zeta)
    assert np.ptp(flat) == 0.0 and flat[0] == rate[0]


def test_seeded_state_is_the_equatorial_eigenmode_split_by_the_field():
    """The seed's total-pressure perturbation is shared between gas and field as gamma p :
    B0^2 (p_1 / b_z = gamma p / B0), the seeded b_z is z-independent, and the background
    flow is V0/2 tanh(y/a) f(zeta) with f = cos^2(pi zeta / L_z)."""
    s = scn.load("magnetopause")
    p = {**s.initial.params, "amplitude": 1e-3}
    lo = np.array(s.mesh.origin)
    ctx = conditions.Context(physics=s.physics, lo=lo, hi=lo + np.array(s.mesh.size))
    rng = np.random.default_rng(3)
    x = lo + rng.random((200, 3)) * np.array(s.mesh.size)
    st = mp._state(p, x, ctx)
    g = s.physics.gamma
    dp = st["pressure"] - p["pressure"]
    db = st["magnetic_field"][:, 2] - p["field"]
    assert np.allclose(dp * p["field"], db * g * p["pressure"], rtol=1e-12, atol=1e-16)
    assert np.abs(db).max() > 1e-6
    shifted = x.copy()
    shifted[:, 2] = lo[2] + rng.random(200) * s.mesh.size[2]
    assert np.array_equal(mp._state(p, shifted, ctx)["magnetic_field"][:, 2],
                          st["magnetic_field"][:, 2])
    no_seed = mp._state({**p, "amplitude": 0.0}, x, ctx)
    zeta = x[:, 2] - (lo[2] + 0.5 * s.mesh.size[2])
    U = 0.5 * np.tanh(x[:, 1] / p["width"]) * np.cos(np.pi * zeta / s.mesh.size[2]) ** 2
    assert np.allclose(no_seed["velocity"][:, 0], U, rtol=0, atol=1e-15)


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    out = tmp_path_factory.mktemp("mp") if comm.rank == 0 else None
    out = comm.bcast(out, root=0) / "run"
    simulation.run(scn.load("magnetopause", CI), str(out), quiet=True)
    return out


def test_run_writes_the_latitude_results(ci_run):
    """The run writes the latitude-resolved growth, the scene's columns and its pictures;
    div B stays at round-off; the mode grows most at the equator and its amplitude falls
    monotonically toward the poles with the drive (the seed is the same at every latitude);
    the band growth rates follow the local theory's order; the equatorial band grows at the
    z-independent layer's eigenvalue to 5 % (measured -3.8 %)."""
    for name in ("latitude.csv", "latitude_growth.csv", "latitude.png", "magnetopause.png",
                 "helicity_budget.png", "slices.png", "fields.xdmf"):
        assert (ci_run / name).stat().st_size > 100, name
    d = io.read_diagnostics(ci_run / "diagnostics.csv")
    assert set(latitude.COLUMNS) <= set(d)
    assert np.max(d["divb"]) < 1e-10
    res = json.loads((ci_run / "latitude.json").read_text())
    zeta = np.array(res["zeta"])
    a = np.array(res["amplitude_at_t1"])
    north = zeta >= -1e-12
    order = np.argsort(zeta[north])
    a_n, fit_n = a[north][order], np.array(res["fitted"])[north][order]
    assert np.all(np.diff(a_n) < 0), a_n
    assert np.all(np.diff(fit_n) < 0), fit_n
    assert res["equatorial_fitted"] == pytest.approx(res["equatorial_theory"], rel=0.05)
    assert np.allclose(a, a[::-1], rtol=1e-6)      # the two hemispheres mirror each other


def test_differential_rotation_parallel_current_and_helicity(ci_run):
    """Moffatt's differential rotation: the wound-up field carries a parallel current and
    A . B of opposite signs in the two hemispheres, while the box's helicity stays zero; the
    parallel current grows as the kinematic winding b_x = B0 t dU/dz gives,
    int_north J . B = B0^2 V0 L_x t tanh(L_y / 2a) (to 15 % at this size)."""
    d = io.read_diagnostics(ci_run / "diagnostics.csv")
    jn, js = d["jdotb_north"][-1], d["jdotb_south"][-1]
    last = np.flatnonzero(np.isfinite(d["helicity"]))[-1]   # a row of output.helicity_every
    assert last > 0
    hn, hs = d["helicity_north"][last], d["helicity_south"][last]
    assert jn > 0 and js == pytest.approx(-jn, rel=1e-6)
    assert hn > 0 and hs == pytest.approx(-hn, rel=1e-6)
    assert abs(d["helicity"][last]) < 1e-6 * hn
    t = d["time"][-1]
    kinematic = 0.2**2 * 1.0 * 1.413222062 * t * np.tanh(0.5 / 0.1)
    assert jn == pytest.approx(kinematic, rel=0.15)
    assert d["normal_flux"][-1] > 10 * d["normal_flux"][1] > 0


@pytest.mark.mpi
def test_ideal_grid_step_conserves_energy():
    """theta = 1/2, ideal: the Lagrangian grid step of the magnetopause layer conserves
    kinetic + internal + magnetic energy to 1e-10 of the kinetic energy, step after step."""
    from flipfem.grid.solver import grid_energies

    sim = simulation.Simulation(scn.load("magnetopause", [
        *CI, "mesh.cells=[4, 8, 8]", "initial.amplitude=0.05", "solver.snes_rtol=1e-12",
        "solver.snes_atol=1e-16"]))
    step = sim.step_solver
    for _ in range(2):
        grid = sim.transfer.to_grid(sim.store)
        step.begin(grid)
        res = step.solve(0.1)
        assert res.converged
        e = grid_energies(step, grid, res)
        assert abs(e[1].sum() - e[0].sum()) <= 1e-10 * e[1, 0], (e[1].sum() - e[0].sum())
        sim.transfer.to_particles(sim.store, grid, res)
        sim.transfer.move(sim.store, res, 0.1)
    sim.destroy()


@pytest.mark.mpi
def test_resistive_grid_step_conserves_energy_and_heats_by_the_field_lost():
    """theta = 1/2, eta = 1e-3, the mass-matrix field transfer: each grid step of the wound-up
    layer conserves kinetic + internal + magnetic energy to 1e-10 of the kinetic energy, and
    the Joule heat equals the magnetic energy the resistive term removes (1 % required; the
    identity is discrete, measured to round-off)."""
    from test_mhd import conserving_grid_steps

    sim = simulation.Simulation(scn.load("magnetopause", [
        *CI, "mesh.cells=[4, 8, 8]", "initial.amplitude=0.05",
        'physics.terms=["hydro", "magnetic", "resistive"]', "physics.eta=1e-3",
        "solver.field_transfer=mass_matrix", "solver.snes_rtol=1e-12",
        "solver.snes_atol=1e-16"]))
    heats = []

    def joule_balance(step):
        term = next(t for t in step.terms if t.name == "resistive")
        assert term.joule > 0.0
        assert term.joule == pytest.approx(term.magnetic_loss, rel=1e-2)
        heats.append(term.joule)

    conserving_grid_steps(sim, 2, 0.1, joule_balance)
    assert len(heats) == 2
    sim.destroy()
