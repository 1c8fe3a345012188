"""Implicit FLIP hydrodynamics against analytic references (CI-sized runs).

Reference growth rates are the eigenvalues of the very profile each run initialises, from
flipfem.theory.linmhd (Chebyshev collocation, converged to < 1e-9 at N = 80-160 for these profiles);
the fastest eigenmode itself is seeded, so the fits can start early.
"""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.run import diagnostics, simulation
from flipfem.theory import eigenmode


def run_scene(name, overrides=()):
    return simulation.Simulation(scn.load(name, list(overrides)))


# -- (a) conservation ----------------------------------------------------------------------------
@pytest.mark.mpi
@pytest.mark.parametrize("density, shift", [("cell", 0.0), ("particle_volume", 0.0),
                                            ("particle_volume", 0.3)])
def test_conservation_periodic_box_200_steps(density, shift):
    """Doubly periodic box, a nonlinear oblique sound wave plus a uniform drift, theta = 1/2,
    CFL ~ 1, 200 steps: mass is carried by particles (exact), the momentum is restored
    exactly each step (the solver's uniform shift; tolerance: summation round-off), and
    kinetic + internal energy is conserved by the consistent-mass FLIP cycle to the solver
    tolerance: |dE| <= 10 snes_rtol E_kin (with either equation-of-state density, and with the
    particle shifting, which moves particles only)."""
    sim = run_scene("sound_wave", [f'solver.density="{density}"', f"particles.shift={shift}",
                                   "initial.amplitude=0.05", "initial.modes=[1, 1]",
                                   "mesh.cells=[16, 8]", "mesh.size=[1.0, 0.5]",
                                   "particles.per_cell=[2, 2]", "solver.snes_rtol=1e-10",
                                   "time.cfl=1.0"])
    u = sim.store.velocity
    u += np.array([0.3, -0.2])
    e0 = simulation.totals(sim.store)
    scale = sim.comm.allreduce(float(np.sum(sim.store.mass * np.linalg.norm(u, axis=1))))
    for _ in range(200):
        sim.advance()
    e1 = simulation.totals(sim.store)
    assert e1["mass"] == pytest.approx(e0["mass"], rel=1e-14)
    for c in ("momentum_x", "momentum_y"):
        assert abs(e1[c] - e0[c]) <= 1e-12 * scale
    drift = abs(e1["total"] - e0["total"])
    assert drift <= 10 * 1e-10 * e0["kinetic"], drift / e0["kinetic"]
    sim.destroy()


# -- (b) sound wave --------------------------------------------------------------------------------
def sound_speed_error(n, extra=()):
    """Phase-speed error of the sound wave at n cells per wavelength (``extra``: further
    scene overrides, e.g. another mesh)."""
    gamma = 1.4
    sim = run_scene("sound_wave", [f"mesh.cells=[{n}, 2]", f"mesh.size=[1.0, {2 / n}]",
                                   f"time.dt={0.25 / n}", *extra])
    k = np.array([2 * np.pi, 0.0])
    period = 1.0 / np.sqrt(gamma)
    a = [diagnostics.mode_coefficient(sim.store, k, 0)]
    t = [0.0]
    while sim.t < period * (1 - 1e-12):
        sim.advance(dt_max=period - sim.t)
        t.append(sim.t)
        a.append(diagnostics.mode_coefficient(sim.store, k, 0))
    omega = -np.polyfit(t, np.unwrap(np.angle(a)), 1)[0]
    sim.destroy()
    return omega / (2 * np.pi) / np.sqrt(gamma) - 1.0


def test_sound_wave_phase_speed_and_order():
    """Phase speed over one period at 16, 32, 64 cells per wavelength (dt = h / 4, so the
    time error converges with the space error). Measured: -8.8e-3, -2.2e-3, -5.6e-4."""
    errs = np.array([sound_speed_error(n) for n in (16, 32, 64)])
    assert abs(errs[1]) < 0.01                      # the required bound at 32 cells
    order = np.log2(np.abs(errs[:-1] / errs[1:]))
    assert np.all(order > 1.8), (errs, order)       # a second-order scheme


# -- (c) Rayleigh-Taylor ---------------------------------------------------------------------------
def rt_rate(overrides=()):
    sim = run_scene("rayleigh_taylor", overrides)
    k = np.array([4 * np.pi, 0.0])
    t, a = diagnostics.mode_history(sim, k, 1, sim.scene.time.end)
    sim.destroy()
    return diagnostics.fit_growth(t, a, 1.0, 4.5)


def rt_eigenvalue():
    delta = 0.02

    def rho(z):
        return 1.5 + 0.5 * np.tanh(z / delta)

    zf = np.linspace(0.0, 0.75, 20001)
    p_top = 2.5 - 0.1 * np.trapz(rho(zf), zf)
    zero = np.zeros_like
    m = eigenmode.fastest(4 * np.pi, 0.75, rho, zero, zero, g=0.1, gamma=1.4, p_top=p_top,
                          N=120, map_c=3.0)
    return m.sigma.real


def test_rayleigh_taylor_growth_rate():
    """16 x 48 cells (delta = 0.02 = 0.64 h), 16 per cell, dt = 0.05 (gamma dt = 0.03):
    measured -1.21 % with the defaults (the scene's solver.well_balanced; -1.19 % without
    it; -1.55 % with the one-pass hourglass filter; -0.66 %
    with the cell density and no hourglass viscosity; 32 x 96 then: -0.07 %). Fit over t in
    [1, 4.5], where the interface displacement stays below 0.05 wavelengths. Bound: the
    required 5 %."""
    ref = rt_eigenvalue()
    assert ref == pytest.approx(0.5843, abs=1e-4)   # validation.md
    fit = rt_rate()
    assert fit.residual < 0.01
    assert fit.rate == pytest.approx(ref, rel=0.05)


# -- (d) Kelvin-Helmholtz --------------------------------------------------------------------------
def kh_rate(boost):
    sim = run_scene("kelvin_helmholtz", [f"initial.boost={boost}"])
    k = np.array([2 * np.pi / sim.scene.mesh.size[0], 0.0])
    t, a = diagnostics.mode_history(sim, k, 1, sim.scene.time.end)
    sim.destroy()
    return diagnostics.fit_growth(t, a, 0.25, 2.5)


def test_kelvin_helmholtz_growth_and_galilean_invariance():
    """16 x 32 cells clustered at the layer, 16 per cell: measured -0.01 % from the
    eigenvalue with the defaults (the seeded-minus-unseeded fit of tests/test_distorted.py:
    -0.33 %, and -0.76 % with the one-pass hourglass filter; -0.30 % with the cell density and
    no hourglass viscosity); boosting the frame by 1 and 5 shear speeds
    (the fluid then crosses the periodic box 3.5 and 18 times) changed the rate by < 1e-4.
    Bounds: 5 % and 2 %."""
    a = 0.05
    k = 2 * np.pi / 0.706611033196
    m = eigenmode.fastest(k, 0.5, lambda z: 1 + 0 * z, lambda z: 0.5 * np.tanh(z / a),
                          np.zeros_like, gamma=5 / 3, p_top=2.4, N=96, map_c=3.0)
    rest = kh_rate(0.0)
    assert rest.rate == pytest.approx(m.sigma.real, rel=0.05)
    for boost in (1.0, 5.0):
        assert kh_rate(boost).rate == pytest.approx(rest.rate, rel=0.02)


def test_solver_failure_retries_then_reports():
    """An absurd time step tangles the mesh: the step is retried at dt/2 and then fails with
    a message naming the SNES reasons (the CLI turns it into exit status 3)."""
    sim = run_scene("kelvin_helmholtz", ["time.dt=50.0", "solver.retries=1",
                                         "initial.amplitude=0.3", "solver.snes_max_it=3"])
    with pytest.raises(simulation.SolverFailure, match="SNES reason"):
        sim.advance()
    sim.destroy()
    assert MPI.COMM_WORLD.size >= 1


# -- (f) ringing (finite-grid) instability -----------------------------------------------------
def ringing_history(overrides=(), every=50):
    """Fluctuation energy 1/2 sum m |u - U|^2 of the ``ringing`` scene every ``every`` steps."""
    sim = run_scene("ringing", overrides)
    t = [sim.t]
    e = [diagnostics.fluctuation_energy(sim.store, sim.comm)]
    while sim.step < sim.scene.time.max_steps:
        sim.advance()
        if sim.step % every == 0:
            t.append(sim.t)
            e.append(diagnostics.fluctuation_energy(sim.store, sim.comm))
    sim.destroy()
    return np.array(t), np.array(e)


@pytest.mark.parametrize("cfl", [1.0, 4.0])
def test_ringing_instability_stays_quiet(cfl):
    """Uniform flow at Mach 0.01, 30 degrees, 16^2 x 4 per cell, 2000 steps, seeded with a
    velocity noise of 1e-6 c_s, theta = 1/2 (no implicit damping at all). With the defaults
    (particle-volume pressure, shifting, hourglass viscosity kappa = 3) the fluctuation energy
    never exceeds its seed: measured final / seed 0.72 at CFL 1 and 0.66 at CFL 4 (rates
    -6e-4 and -2e-4 / time over the second half; with the cell density and kappa = 3: 5.7 x
    the seed at CFL 4, 5e-3 / time). Bounds: an order of magnitude above the seed, and a rate
    5 x below the 0.10-0.30 / time of the runs without any remedy (next test)."""
    t, e = ringing_history([f"time.cfl={cfl}"])
    half = len(t) // 2
    fit = diagnostics.fit_growth(t, e, t[half], t[-1])
    assert e.max() < 10 * e[0], e.max() / e[0]
    assert fit.rate < 0.02, fit.rate


def test_ringing_instability_grows_without_hourglass_control():
    """The contrast that makes the test above meaningful: with the classical discretisation
    (cell density, solver.hourglass = 0) the same run (theta = 1/2, CFL 1) grows from 1e-12 of
    the flow energy by ten orders of magnitude (measured 1.5e10 x the seed in 2000 steps,
    0.30 / time over the second half), in a pure hourglass pattern of the grid velocity.
    (The particle-volume pressure alone, without hourglass viscosity, already keeps it at
    0.88 x the seed.) Bound: 1e6 x."""
    _, e = ringing_history(["solver.hourglass=0", "solver.density=cell"])
    assert e[-1] > 1e6 * e[0], e[-1] / e[0]


# -- (e) confined eddy ---------------------------------------------------------------------------
def eddy_kinetic_ratio(overrides, end):
    sim = run_scene("confined_eddy", [*overrides, f"time.end={end}"])
    k0 = sim.totals()["kinetic"]
    while sim.t < end * (1 - 1e-12):
        sim.advance()
    ratio = sim.totals()["kinetic"] / k0
    sim.destroy()
    return ratio


def test_confined_eddy_keeps_kinetic_energy_2_turnovers():
    """The run of the 10-turnover test below (marked slow), for 2 turnovers L/U: measured
    E_k 0.99976 at t = 2 (2026-12-25); bound 0.999, four times the loss. PIC with the
    lumped mass matrix keeps 0.52 after one turnover: the contrast that catches an
    accidental PIC. Bounds: 0.999, and < 0.8."""
    opts = ["solver.density=particle_volume", "particles.shift=0.3"]
    flip = eddy_kinetic_ratio(opts, 2.0)
    assert flip >= 0.999, flip
    pic = eddy_kinetic_ratio([*opts, "solver.flip=0", "solver.mass_matrix=lumped"], 1.0)
    assert pic < 0.8, pic


@pytest.mark.slow
def test_confined_eddy_keeps_kinetic_energy_10_turnovers():
    """32^2 x 16 per cell, Mach 0.077, dt = 0.01, the pressure from the particles' own volumes
    (solver.density = "particle_volume") and particle shifting (particles.shift = 0.3, both
    the defaults, given explicitly here), for 10
    turnovers L/U (t = 10, five rotation periods at the centre): FLIP keeps E_k 0.99924
    (measured; 0.99872 after 10 rotation periods, t = 20, benchmarks/bench_eddy.py: an
    effective viscosity nu = -(1/4 pi^2) d ln E/dt = 1.6e-6). With the cell density the same
    run gains 12 % by t = 6; without the shifting it decays to 0.959 by t = 6. Bound: the
    required 0.99."""
    flip = eddy_kinetic_ratio(["solver.density=particle_volume", "particles.shift=0.3"], 10.0)
    assert flip >= 0.99, flip
