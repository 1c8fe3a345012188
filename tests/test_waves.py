"""Linear MHD waves (validation.md "Linear MHD waves", the Athena++ linear-wave test).

Each run seeds one exact ideal-MHD eigenmode (:func:`flipfem.problems.conditions.linear_wave`) with
k oblique to the mesh on a quiet (lattice) start, amplitude |du| = 1e-4, and fits the phase and
log-modulus of the projected Fourier coefficient a(t) of the velocity along the eigenvector
(:mod:`flipfem.run.waves`), every step over the run. Default solver settings (theta = 1/2). The full
three-resolution study (8 to 32 cells per wavelength, one period, every wave) is
``benchmarks/bench_waves.py`` (RESULTS.md, "Linear MHD waves"); here the waves run over half a
period, at 32 cells per wavelength for the 1 % checks, and the Alfven wave at 3.6, 7.2 and 14.3
cells per wavelength for a cheap order check. Load average 8.4 during the timing below.

Runtime serially: 112 s wall, 60 s CPU on the shared 2-core machine under load (the 32-cell
Alfven run is 47 s wall of it), so about 60 s on an idle core; the 3D test (6 s) also runs on
2 ranks.
"""

import functools
from types import SimpleNamespace

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.options import SceneError
from flipfem.problems import conditions
from flipfem.run import simulation, waves


@functools.lru_cache(maxsize=8)
def run(kind, n, geometry, steps_per_period, periods=0.5, extra=()):
    """Measure one wave; the end time is ``periods`` of its exact period (cached: the
    convergence and the left/right tests share a run)."""
    over = waves.box(kind, n, geometry, steps_per_period)
    sc = scn.load(f"{kind}_wave", [*over, *extra])
    sim = simulation.Simulation(sc)
    try:
        w = conditions.linear_wave(kind, sc.initial.params, conditions.context(sc, sim.lm))
        m = waves.measure(sim, kind, t_end=periods * w.period)
    finally:
        sim.destroy()
    print(f"{kind} {geometry} {' '.join(extra)}: {m.cells_per_wavelength:.1f} cells/wavelength,"
          f" {m.steps} steps: speed {m.speed:.5f} (exact {m.speed_exact:.5f}, error "
          f"{m.speed_error:+.3e}), loss per period {m.loss_per_period:.3e}, phase residual "
          f"{m.phase_residual:.1e} rad, {m.seconds:.1f} s")
    return m


def _jacobian(rho, p, gamma, B):
    """1D linearised ideal MHD along x, primitive (rho, u_x, u_y, u_z, B_y, B_z, p):
    dq/dt + J dq/dx = 0."""
    Bx, By, Bz = B
    J = np.zeros((7, 7))
    J[0, 1] = rho
    J[1, 4], J[1, 5], J[1, 6] = By / rho, Bz / rho, 1.0 / rho
    J[2, 4] = J[3, 5] = -Bx / rho
    J[4, 1], J[4, 2] = By, -Bx
    J[5, 1], J[5, 3] = Bz, -Bx
    J[6, 1] = gamma * p
    return J


@pytest.mark.parametrize("direction", ["right", "left"])
@pytest.mark.parametrize("kind,modes,perp2,speed", [
    ("alfven", [1, 1, 0], 0.5, 1.0), ("alfven", [1, 1, 1], 0.5, 1.0),
    ("fast", [1, 1, 1], 0.5, 2.0), ("slow", [1, 1, 1], 0.5, 0.5),
    ("fast", [1, 1, 0], 0.5, 2.0), ("slow", [1, 1, 0], 0.5, 0.5),
    ("fast", [1, 1], 0.0, np.sqrt(2 + np.sqrt(3))), ("slow", [1, 1], 0.0, np.sqrt(2 - np.sqrt(3))),
])
def test_eigenvectors_solve_linearised_ideal_mhd(kind, modes, perp2, speed, direction):
    """J r = c r to round-off in the wave's own frame, |du| = 1, dB . k = 0 (div-free), and the
    phase speeds: Athena++'s 1, 2, 0.5 with B = (1, sqrt 2, 0.5); in 2D (B_perp2 = 0)
    c^2 = 2 -+ sqrt 3."""
    d = len(modes)
    gamma = 5.0 / 3.0
    ctx = conditions.Context(physics=SimpleNamespace(gamma=gamma), lo=np.zeros(d),
                          hi=np.array([3.0, 1.5, 1.5][:d]))
    p = {"density": 1.0, "pressure": None, "field_parallel": 1.0, "field_perp1": np.sqrt(2.0),
         "field_perp2": perp2, "modes": modes, "amplitude": 1e-4, "direction": direction}
    w = conditions.linear_wave(kind, p, ctx)
    sign = 1.0 if direction == "right" else -1.0
    assert w.speed == pytest.approx(sign * speed, rel=1e-14)
    F = np.eye(3)
    F[:d, :d] = w.frame
    pad = np.zeros(3 - d)
    u, b, B0 = (F @ np.concatenate([v, pad]) for v in (w.du, w.dB, w.B0))
    r = np.concatenate([[w.drho], u, b[1:], [w.dp]])
    assert np.abs(_jacobian(1.0, 1.0 / gamma, gamma, B0) @ r - w.speed * r).max() < 1e-14
    assert np.linalg.norm(w.du) == pytest.approx(1.0, rel=1e-14)
    assert abs(w.k @ w.dB) < 1e-14 * np.linalg.norm(w.k)
    assert B0 == pytest.approx([1.0, np.sqrt(2.0), perp2], rel=1e-14)


def _params(**kw):
    p = {"density": 1.0, "pressure": None, "field_parallel": 1.0, "field_perp1": np.sqrt(2.0),
         "field_perp2": 0.0, "modes": None, "amplitude": 1e-4, "direction": "right"}
    return p | kw


def test_invalid_wave_set_ups_are_rejected():
    """2D has no out-of-plane field and no Alfven mode; with B along k the magnetosonic mode at
    c = b_par is transverse (degenerate with the Alfven wave); a scene asks for 3D Alfven."""
    ctx2 = conditions.Context(physics=SimpleNamespace(gamma=5 / 3), lo=np.zeros(2),
                           hi=np.array([2.0, 1.0]))
    with pytest.raises(ValueError, match="in-plane"):
        conditions.linear_wave("fast", _params(field_perp2=0.5), ctx2)
    with pytest.raises(ValueError, match="3D mesh"):
        conditions.linear_wave("alfven", _params(), ctx2)
    with pytest.raises(ValueError, match="transverse"):   # c_fast = b_par = 2 > a = 1
        conditions.linear_wave("fast", _params(field_parallel=2.0, field_perp1=0.0), ctx2)
    w = conditions.linear_wave("slow", _params(field_parallel=2.0, field_perp1=0.0), ctx2)
    assert w.speed == pytest.approx(1.0) and w.dB == pytest.approx([0.0, 0.0])  # sound wave
    with pytest.raises(SceneError, match="not 2D"):
        scn.load("alfven_wave", ["mesh.cells=[8, 4]", "mesh.size=[2.0, 1.0]",
                                 "mesh.periodic=[true, true]", "initial.modes=[1, 1]"])


def test_perpendicular_magnetosonic_wave():
    """k along x, B = sqrt 2 along y (mesh-aligned), 32 cells per wavelength: the fast speed
    sqrt(a^2 + b^2) = sqrt 3 within 1 % (measured -0.50 %, 32 steps per period, half a
    period). This is the test of the G2P of the
    magnetic moment: adding V_p dB to mu_p without the volume factor counted the compression
    twice and ran this wave at 2.235 (+29 %; sqrt(a^2 + 2 b^2) = 2.236)."""
    sc = scn.load("fast_wave", ["mesh.cells=[32, 2]", "mesh.size=[1.0, 0.0625]",
                                "initial.field_parallel=0.0", "initial.modes=[1, 0]",
                                f"time.dt={1 / np.sqrt(3) / 32!r}"])
    sim = simulation.Simulation(sc)
    m = waves.measure(sim, "fast", t_end=0.5 / np.sqrt(3.0))
    sim.destroy()
    print(f"perpendicular fast wave: speed {m.speed:.5f}, error {m.speed_error:+.3e}")
    assert m.speed_exact == pytest.approx(np.sqrt(3.0), rel=1e-14)
    assert abs(m.speed_error) < 0.01


def test_alfven_wave_oblique_32_cells_per_wavelength():
    """2.5D Alfven wave (k at 63.4 degrees to x in the x-y plane, u and B along
    (0, -0.5, sqrt 2)/1.5 in (k, e_perp1, z)), 72 x 36 x 1 cells = 32.2 cells per wavelength,
    32 steps per period (fast Courant 2), half a period. Phase speed within 1 % of c_A = 1:
    measured -0.59 % (benchmarks/bench_waves.py: -0.35 % at Courant 1 over a full period,
    second order in the resolution, 1.96). Amplitude loss per period (fitted ln|a| slope over
    the run, times the period) below 1 %: measured 0.22 %. theta = 1/2 conserves energy, so
    the loss is the smoothing of the transfers and the hourglass viscosity; it falls with dt
    (bench: 2.1, 1.1, 0.54, 0.27 % at Courant 2, 1, 0.5, 0.25 and 16 cells per wavelength).
    With theta = 1 the same run loses 28 % per period (measured over one period), so the
    bound tells the time centring apart."""
    m = run("alfven", 36, "2.5d", 32)
    assert m.cells_per_wavelength > 32.0
    assert abs(m.speed_error) < 0.01
    assert 0.0 <= m.loss_per_period < 0.01
    # the phase advances linearly: one wave, not a mixture (measured residual 1.7e-4 rad)
    assert m.phase_residual < 1e-2


def test_alfven_wave_converges_at_second_order():
    """2.5D Alfven wave at 3.6, 7.2, 14.3 cells per wavelength (n = 4, 8, 16), 4 n steps per
    period (fast Courant 0.45), half a period: the least-squares order of the phase-speed
    error and of the mode error |a(t)/a(0) - exp(-i omega t)| over the three is at least 1.3
    (measured 1.87 and 1.84: errors -19 %, -5.6 %, -1.4 %; the full study, 8 to 32 cells per
    wavelength over a period, benchmarks/bench_waves.py: 1.96 and 1.95)."""
    ms = [run("alfven", n, "2.5d", 4 * n) for n in (4, 8, 16)]
    cpw = np.log([m.cells_per_wavelength for m in ms])
    order_speed = -np.polyfit(cpw, np.log([abs(m.speed_error) for m in ms]), 1)[0]
    order_mode = -np.polyfit(cpw, np.log([m.mode_error for m in ms]), 1)[0]
    print(f"Alfven 2.5D orders: phase speed {order_speed:.2f}, mode error {order_mode:.2f}")
    assert all(m.speed_error < 0 for m in ms)   # lagging, as every resolution of the study
    assert order_speed >= 1.3
    assert order_mode >= 1.3


def test_alfven_left_and_right_going_waves_agree():
    """The left-going wave is the right-going one under x -> -x (u -> -u, B -> B), which maps
    the periodic box and the cell-centred particle lattice onto themselves: the scheme should
    give the same speed error and damping (Athena++'s regression asks identical errors).
    Tolerance 1e-6 absolute on both: the Newton and Krylov tolerances (1e-8, 1e-6 relative)
    leave differences far below it. 7.2 cells per wavelength, half a period."""
    right = run("alfven", 8, "2.5d", 32)
    left = run("alfven", 8, "2.5d", 32, extra=("initial.direction=left",))
    assert right.speed_exact == -left.speed_exact == 1.0
    assert abs(right.speed_error - left.speed_error) < 1e-6
    assert abs(right.loss_per_period - left.loss_per_period) < 1e-6


@pytest.mark.parametrize("kind,steps", [("fast", 32), ("slow", 64)])
def test_fast_and_slow_waves_oblique_2d(kind, steps):
    """2D fast and slow waves, B in the plane (1, sqrt 2) along (k, e_perp1): c_fast =
    sqrt(2 + sqrt 3) = 1.93185, c_slow = sqrt(2 - sqrt 3) = 0.51764; 72 x 36 cells = 32.2 per
    wavelength, half a period. Phase speeds within 1 %. The slow wave needs 64 steps per
    period: at 32 its step is 3.9 fast-wave Courant numbers and the error is -1.8 % (the
    study in benchmarks/bench_waves.py). Measured: fast -0.49 %, slow -0.74 %. The damping
    over half a period is fitted through the |a| modulation at twice the wave frequency (see
    the demo's plot): measured 0.22 % (fast) and -0.004 % (slow) per period; bounds
    -0.5 % <= loss < 2 %."""
    m = run(kind, 36, "2d", steps)
    assert abs(m.speed_error) < 0.01
    assert -0.005 <= m.loss_per_period < 0.02


@pytest.mark.mpi
def test_alfven_wave_truly_oblique_3d():
    """3D Alfven wave with k = 2 pi (1/3, 2/3, 2/3) (oblique to every mesh plane) in Athena++'s
    3 x 1.5 x 1.5 box, 16 x 8 x 8 cells = 5.3 cells per wavelength, 16 steps per period,
    half a period (serial and on 2 ranks: the same figures to 1e-13).

    Tolerances from the 3D series of benchmarks/bench_waves.py (4, 5.3, 8 cells per
    wavelength, fast Courant 1, one period: speed errors -26 %, -15.7 %, -7.5 %, order 1.8;
    losses 46 %, 22 %, 7.8 % per period). This run measures -14.6 % and 12 % per period. At
    5.3 cells per wavelength the error is the resolution's (the 2.5D wave at 5.4 cells per
    wavelength: -11 %): |speed error| < 20 % (the measured 15 % with a margin for the shorter
    fit window), damping 0 < loss < 25 % per period. A wrong 3D eigenvector or frame would
    excite the slow (0.5) or fast (2.0) waves and miss the speed by far more; the serial and
    the 2-rank run must agree (conftest runs this under mpirun in CI).
    """
    m = run("alfven", 8, "3d", 16)
    assert m.cells_per_wavelength == pytest.approx(16 / 3, rel=1e-12)
    assert abs(m.speed_error) < 0.20
    assert 0.0 < m.loss_per_period < 0.25


def _amplitude_at_periods(n, periods, moments):
    """|a(mT)| / |a(0)| at whole periods m of the 2.5D Alfven wave, mass-matrix transfer."""
    over = waves.box("alfven", n, "2.5d", 2 * n)
    sc = scn.load("alfven_wave", [*over, "solver.field_transfer='mass_matrix'",
                                  f"particles.moments='{moments}'"])
    sim = simulation.Simulation(sc)
    try:
        w = conditions.linear_wave("alfven", sc.initial.params, conditions.context(sc, sim.lm))
        m = waves.measure(sim, "alfven", t_end=periods * w.period)
        start = dict(sim.moments_start)
    finally:
        sim.destroy()
    return m.amplitude_at(w.period * np.arange(periods + 1)), start


def test_alfven_wave_without_the_start_mismatch_does_not_beat():
    """The 2.5D Alfven wave at 7.2 cells per wavelength, mass-matrix field transfer, 10
    periods (runtime about 7 s). Moments B(x_p) V_p deposit B times the quadratic B-spline's
    smoothing (0.91 at this resolution), so the grid field does not match the particles'
    velocity: the mismatch launches a counter-propagating wave, and the velocity mode sampled
    at whole periods beats (down to 0.904 at period 9, a beat of about 17.5 periods: twice the
    phase error; benchmarks/RESULTS.md "Alfven wave over many periods"). Moments whose deposit
    is B at the cell centres (particles.moments = "cell_centres") start the discrete wave
    matched: the amplitude then falls steadily, by 5e-4 per period (measured 0.9948 after 10
    periods, every period below the last). Bounds: the field start dips below 0.95, the
    matched start stays above 0.99 and decreases monotonically; its deposit is B to the CG
    tolerance (bound 1e-8)."""
    field, _ = _amplitude_at_periods(8, 10, "field")
    matched, start = _amplitude_at_periods(8, 10, "cell_centres")
    assert field.min() < 0.95
    assert start["deposit_error"] < 1e-8
    assert matched.min() > 0.99
    assert np.all(np.diff(matched) < 0.0)
