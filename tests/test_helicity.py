"""Magnetic helicity H = int A . B (flipfem/field/helicity.py): the Coulomb-gauge vector potential
of the conjugate curl pair, gauge invariance, and the resistive budget dH/dt = -2 eta int J . B.

Runtime (after the first numba-caching run, 2-vCPU VM at load average 2.5): 4.1 s for the file
serially (12 tests; the wall tests add 1.2 s of it), 7.4 s for its mpi tests on 2 ranks.
"""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.field.helicity import Helicity
from flipfem.geometry import mesh
from flipfem.grid import operators
from flipfem.run import diagnostics, io, simulation


def _helix_scene(n=32, end=0.25, overrides=(), walls=False, rho=1.0):
    """The built-in field_helix scene on 2 x 2 x n cubic cells (periodic, or between walls at
    z = 0, 1)."""
    return scn.load("field_helix", [f"mesh.cells=[2, 2, {n}]",
                                    f"mesh.size=[{2.0 / n!r}, {2.0 / n!r}, 1.0]",
                                    f"mesh.periodic=[true, true, {str(not walls).lower()}]",
                                    f"time.end={end!r}", f"initial.density={rho!r}",
                                    *overrides])


def _distorted_cube(n, periodic):
    """The unit cube of n^3 cells with its vertices displaced sinusoidally by 5 % of the
    period / 2 pi (smooth, periodic)."""
    k = 2.0 * np.pi
    X = mesh.box_vertices((n, n, n), (1.0, 1.0, 1.0))
    x = [X[..., i].copy() for i in range(3)]
    for i in range(3):
        X[..., i] += 0.05 * np.sin(k * x[(i + 1) % 3]) * np.sin(k * x[(i + 2) % 3]) / k
    return mesh.build(X, periodic, MPI.COMM_WORLD)


def _rate_error(hel, B, E, j_dot_b):
    """|dH/dt / (-2 J . B) - 1| for dB/dt = -K E (eta = 1), dH/dt by a central difference
    (H is quadratic in B: exact up to round-off)."""
    dB = -operators.cell_curl(hel.A, hel.V, E, hel.dofs)
    eps = 1e-3
    rate = (hel.helicity(B + eps * dB) - hel.helicity(B - eps * dB)) / (2 * eps)
    return abs(rate / (-2.0 * j_dot_b) - 1.0)


def _box(cells, size, periodic=(True, True, True)):
    return mesh.build(mesh.box_vertices(cells, size), periodic, MPI.COMM_WORLD)


def test_helical_field_helicity_converges_at_second_order():
    """B = (sin kz, cos kz, 0) (k = 2 pi, cell averages on 2 x 2 x n cells of a unit-height
    periodic box) has A = B / k (Coulomb) and H = V / k. Measured H errors -9.97 / -2.55 /
    -0.641 / -0.161 % at n = 8 / 16 / 32 / 64 (order 1.99; the vertex A differs from B / k by
    O((k h)^2) too). Bounds: order in [1.8, 2.2], |error| < 0.2 % at n = 64, A within 2.5 %
    of B(x_v) / k at n = 32, and K A = B to the solve's tolerance. ~1 s."""
    k = 2.0 * np.pi
    err = []
    for n in (8, 16, 32, 64):
        lm = _box((2, 2, n), (2.0 / n, 2.0 / n, 1.0))
        hel = Helicity(lm)
        z = lm.vertex_coords[lm.cell_vertices][:, :, 2]
        z0, z1 = z.min(axis=1), z.max(axis=1)
        B = np.zeros((lm.num_owned, 3))
        B[:, 0] = (np.cos(k * z0) - np.cos(k * z1)) / (k * (z1 - z0))
        B[:, 1] = (np.sin(k * z1) - np.sin(k * z0)) / (k * (z1 - z0))
        A = hel.vector_potential(B)
        KA = operators.cell_curl(hel.A, hel.V, A, lm.cell_dofs)
        assert lm.comm.allreduce(float(np.abs(KA - B).max()), op=MPI.MAX) < 1e-8
        if n == 32:
            zv = lm.vertex_coords[lm.dof_logical][:, 2]
            exact = np.column_stack([np.sin(k * zv), np.cos(k * zv), np.zeros_like(zv)]) / k
            dev = lm.comm.allreduce(float(np.abs(A - exact).max()), op=MPI.MAX)
            assert dev < 0.025 / k
        err.append(hel.helicity(B, A) / (hel.total_volume / k) - 1.0)
        hel.destroy()
    order = -np.polyfit(np.log([8, 16, 32, 64]), np.log(np.abs(err)), 1)[0]
    assert 1.8 <= order <= 2.2, err
    assert abs(err[-1]) < 2e-3, err


@pytest.mark.mpi
def test_helicity_is_gauge_invariant_and_its_resistive_rate_is_exact():
    """A random solenoidal field B = K a (a random vertex potential, 6 x 8 x 10 periodic cells;
    rank-dependent seeds): the compiled vector Laplacian equals its composition from
    flipfem.grid.operators; the Coulomb A (CG, ~50 iterations) reproduces B, and H computed with
    it equals H with the random a (another gauge; measured 5e-12 relative) and with A plus a
    discrete gradient g = -V_v^-1 sum_c psi_c A_cv (K g = 0; measured 1e-15 relative). H is
    quadratic in B, so the central difference along dB = -K J is its exact derivative: it
    equals -2 int J . B (measured 3e-10 relative, the CG tolerance). ~1 s."""
    lm = _box((6, 8, 10), (0.6, 0.8, 1.0))
    hel = Helicity(lm)
    comm = lm.comm
    rng = np.random.default_rng(1 + comm.rank)
    a = hel._set_potential(rng.standard_normal((hel.n, 3))).copy()
    ref = hel.apply_reference(a[: hel.n])
    assert np.allclose(hel.apply(a[: hel.n]), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    B = operators.cell_curl(hel.A, hel.V, a, lm.cell_dofs)
    A = hel.vector_potential(B)
    bmax = comm.allreduce(float(np.abs(B).max()), op=MPI.MAX)
    KA = operators.cell_curl(hel.A, hel.V, A, lm.cell_dofs)
    assert comm.allreduce(float(np.abs(KA - B).max()), op=MPI.MAX) < 1e-8 * bmax
    H = hel.helicity(B, A)
    assert abs(H) > 1e-3          # a random field has helicity: the checks below are not 0 = 0
    assert hel.cell_dot(B, a) == pytest.approx(H, rel=1e-9)
    psi = rng.standard_normal(lm.num_owned)
    y = hel._y.x.array.reshape(-1, 3)
    y[:] = 0.0
    operators.cell_to_vertex(hel.A, psi, lm.cell_dofs, y)
    g = hel._set_potential(-hel._complete(hel._y) / hel.vertex_volume[: hel.n, None]).copy()
    Kg = operators.cell_curl(hel.A, hel.V, g, lm.cell_dofs)
    gmax = comm.allreduce(float(np.abs(g).max()), op=MPI.MAX)
    assert comm.allreduce(float(np.abs(Kg).max()), op=MPI.MAX) < 1e-12 * gmax * 10
    assert hel.cell_dot(B, A + g) == pytest.approx(H, rel=1e-12, abs=1e-12 * abs(H))
    assert abs(hel.cell_dot(B, g)) < 1e-12 * gmax * bmax  # ... though g itself is not small
    dB = -operators.cell_curl(hel.A, hel.V, hel.current(B), lm.cell_dofs)
    eps = 1e-3
    rate = (hel.helicity(B + eps * dB) - hel.helicity(B - eps * dB)) / (2 * eps)
    assert rate == pytest.approx(-2.0 * hel.j_dot_b(B), rel=1e-8)
    hel.destroy()


@pytest.mark.mpi
def test_distorted_mesh_budget_and_gauge_hold_to_truncation_error():
    """The ABC field B = curl a, a = (sin kz + cos ky, sin kx + cos kz, sin ky + cos kx) / k at
    the vertices, on a unit periodic cube whose vertices are displaced sinusoidally by 5 % of
    the period / 2 pi: the symmetry of the helicity form is then only approximate. Measured:
    H(Coulomb A) / H(a) - 1 = 4.8e-7 / 3.2e-8 and the resistive rate against -2 int J . B
    -1.7e-7 / -6.4e-10 at 8^3 / 16^3 cells. Bounds: below 1e-6, and falling by 4x or more
    with h. ~1 s."""
    k = 2.0 * np.pi
    gauge, budget = [], []
    for n in (8, 16):
        lm = _distorted_cube(n, (True, True, True))
        hel = Helicity(lm)
        xv = lm.vertex_coords[lm.dof_logical]
        av = np.column_stack([np.sin(k * xv[:, 2]) + np.cos(k * xv[:, 1]),
                              np.sin(k * xv[:, 0]) + np.cos(k * xv[:, 2]),
                              np.sin(k * xv[:, 1]) + np.cos(k * xv[:, 0])]) / k
        a = hel._set_potential(av[: hel.n]).copy()
        B = operators.cell_curl(hel.A, hel.V, a, lm.cell_dofs)
        H = hel.helicity(B)
        gauge.append(abs(hel.cell_dot(B, a) / H - 1.0))
        budget.append(_rate_error(hel, B, hel.current(B), hel.j_dot_b(B)))
        hel.destroy()
    assert max(gauge + budget) < 1e-6, (gauge, budget)
    assert gauge[1] < gauge[0] / 4 and budget[1] < budget[0] / 4, (gauge, budget)


def _budget(transfer, steps=5, walls=False, rho=1.0):
    """Steps of the resistive helical field: per step Delta H and -2 eta dt (J . B) at the
    midpoint field (B^n + B^{n+1}) / 2 (without the walls' tangential J: the resistive E's
    share), from the grid field of the particles."""
    sim = simulation.Simulation(_helix_scene(overrides=[
        f"solver.field_transfer={transfer}"], walls=walls, rho=rho))
    hel = Helicity(sim.lm)
    eta, dt = sim.scene.physics.eta, sim.scene.time.dt
    B0, _ = sim.transfer.magnetic_field(sim.store)
    h_start = H0 = hel.helicity(B0)
    first = sim.totals()
    assert first["helicity"] == pytest.approx(H0, rel=1e-9)
    assert first["j_dot_b"] == pytest.approx(hel.j_dot_b(B0), rel=1e-12)
    rows = []
    for _ in range(steps):
        sim.advance()
        B1, _ = sim.transfer.magnetic_field(sim.store)
        H1 = hel.helicity(B1)
        rows.append((H1 - H0, -2.0 * eta * dt * hel.conducting_j_dot_b(0.5 * (B0 + B1))))
        B0, H0 = B1, H1
    t = sim.t
    exact = 1e-4 * hel.total_volume / (2.0 * np.pi)
    hel.destroy()
    sim.destroy()
    return np.array(rows), h_start / exact - 1.0, np.log(H0 / h_start) / t


@pytest.mark.mpi
def test_helicity_budget_closes():
    """B = B0 (sin kz, cos kz, 0) at rest, eta = 1e-2, 2 x 2 x 32 cells, dt = 0.05, 5 steps:
    Delta H against -2 eta dt int J . B at the midpoint field (theta = 1/2). With the
    mass-matrix field transfer the particles' re-deposited field is the resistive step's
    B^{n+1}, and the budget is the discrete identity of flipfem/field/helicity.py: measured 1e-13
    per step (serial and 2 ranks). With the default interpolated transfer, which smooths the
    field change, Delta H falls short by 0.97 % (3.8 / 0.97 / 0.24 % at 16 / 32 / 64 cells,
    order 2): within the required 2 %. H decays at 2 eta k^2 (measured -0.32 %), and starts
    1.3 % below B0^2 V / k (the particles' deposit). ~3 s."""
    rows, h0, rate = _budget("mass_matrix")
    closure = rows[:, 0] / rows[:, 1] - 1.0
    assert np.all(rows[:, 1] < 0.0)
    assert np.abs(closure).max() < 1e-8, closure
    assert abs(h0) < 0.02, h0
    assert rate == pytest.approx(-2.0 * 1e-2 * (2 * np.pi) ** 2, rel=0.01)
    rows, _, _ = _budget("interpolate")
    closure = rows[:, 0].sum() / rows[:, 1].sum() - 1.0
    assert 1e-3 < abs(closure) < 0.02, closure    # the transfer's share, measured -0.97 %


@pytest.mark.mpi
@pytest.mark.parametrize("walls", [False, True])
def test_run_writes_the_helicity_column(shared_tmp, walls):
    """A run of the helical field (2 x 2 x 8 cells, 2 steps; periodic, or between walls at
    z = 0, 1) writes the helicity of the particles' grid field to diagnostics.csv (periodic:
    18.8 % below B0^2 V / k at 8 cells per wavelength, the quadratic B-spline deposit),
    decreasing under resistivity; any 3D mesh (walls included: flipfem has no open
    boundaries) has the column, 2D none. 0.05-0.7 s each serially."""
    s = _helix_scene(n=8, end=0.1, walls=walls, overrides=["output.helicity_every=1"])
    out = shared_tmp / f"run{int(walls)}"
    simulation.run(s, str(out), quiet=True)
    MPI.COMM_WORLD.Barrier()
    d = io.read_diagnostics(out / "diagnostics.csv")
    h = d["helicity"]
    assert h.size == 3 and h[0] > 0.0 and np.all(np.diff(h) < 0.0)
    sim = simulation.Simulation(s)
    assert sim.lm.periodic == (True, True, not walls)
    hel = Helicity(sim.lm)
    assert hel.free_constants == ((2,) if walls else (0, 1, 2))
    assert h[0] == pytest.approx(hel.helicity(sim.transfer.magnetic_field(sim.store)[0]),
                                 rel=1e-9)
    hel.destroy()
    sim.destroy()
    walled = _box((2, 2, 4), (1.0, 1.0, 1.0), (True, False, False))
    assert {"helicity", "j_dot_b"} <= set(diagnostics.field_columns(walled))
    flat = mesh.build(mesh.box_vertices((4, 4), (1.0, 1.0)), (True, True), MPI.COMM_WORLD)
    assert "helicity" not in diagnostics.field_columns(flat)
    with pytest.raises(ValueError, match="3D"):
        Helicity(flat)


@pytest.mark.mpi
def test_run_writes_the_helicity_budget(shared_tmp):
    """diagnostics.csv of a resistive 3D run has helicity_resistive, the running sum of the
    steps' -2 dt int E . B: with the mass-matrix transfer (helix, 2 x 2 x 32, 5 steps) the
    helicity column's change equals it row by row (the discrete identity: measured 4e-14
    relative; bound 1e-8; with interpolation -0.95 %), and it is negative and grows in
    size; without resistivity the column is absent (runtime ~1 s)."""
    s = _helix_scene(n=32, overrides=["solver.field_transfer='mass_matrix'",
                                      "output.helicity_every=1"])
    out = shared_tmp / "budget"
    simulation.run(s, str(out), quiet=True)
    MPI.COMM_WORLD.Barrier()
    d = io.read_diagnostics(out / "diagnostics.csv")
    h, src = d["helicity"], d["helicity_resistive"]
    assert src.size == 6 and src[0] == 0.0 and np.all(np.diff(src) < 0.0)
    gap = (h - h[0]) - src
    assert np.abs(gap[1:] / src[1:]).max() < 1e-8, gap / np.where(src != 0, src, 1)
    ideal = _helix_scene(n=8, overrides=['physics.terms=["hydro", "magnetic"]',
                                                   "physics.eta=0.0"])
    lm = mesh.from_scene(ideal, MPI.COMM_WORLD)
    assert "helicity" in diagnostics.field_columns(lm)
    assert "helicity_resistive" not in diagnostics.field_columns(lm)
    assert "helicity_resistive" in diagnostics.field_columns(lm, resistive=True)


# -- perfectly conducting walls -----------------------------------------------------------------
def test_helical_field_between_walls_has_the_wall_gauge_potential():
    """B = (sin(kz + f), cos(kz + f), 0), f = 0.3, k = 2 pi, between walls at z = 0, 1 (cell
    averages on 2 x 2 x n cells, periodic in x and y): with n x A = 0 the potential is
    A = (sin(kz + f) - sin f, cos(kz + f) - cos f, 0) / k, not the periodic box's B / k (the
    tangential constants are fixed by the walls; only A_z's constant is a gauge freedom), and
    H = int A . B = V / k (the -cos f, -sin f terms integrate to zero over a wavelength). The
    vertex values of that A are the exact discrete potential of the cell averages: measured
    |A - A_exact| k <= 6e-14, and H errors -9.97 / -2.55 / -0.641 / -0.161 % at
    n = 8 / 16 / 32 / 64 (order 1.99, the vertex average Pi; the same as in the periodic
    box). Bounds: A within 1e-10 / k, order in [1.8, 2.2], |error| < 0.2 % at n = 64, K A = B
    to the solve's tolerance. 0.04 s."""
    k, f = 2.0 * np.pi, 0.3
    err = []
    for n in (8, 16, 32, 64):
        lm = _box((2, 2, n), (2.0 / n, 2.0 / n, 1.0), (True, True, False))
        hel = Helicity(lm)
        assert hel.free_constants == (2,)
        z = lm.vertex_coords[lm.cell_vertices][:, :, 2]
        z0, z1 = z.min(axis=1), z.max(axis=1)
        B = np.zeros((lm.num_owned, 3))
        B[:, 0] = (np.cos(k * z0 + f) - np.cos(k * z1 + f)) / (k * (z1 - z0))
        B[:, 1] = (np.sin(k * z1 + f) - np.sin(k * z0 + f)) / (k * (z1 - z0))
        A = hel.vector_potential(B)
        KA = operators.cell_curl(hel.A, hel.V, A, lm.cell_dofs)
        assert lm.comm.allreduce(float(np.abs(KA - B).max()), op=MPI.MAX) < 1e-8
        zv = lm.vertex_coords[lm.dof_logical][:, 2]
        exact = np.column_stack([np.sin(k * zv + f) - np.sin(f), np.cos(k * zv + f) - np.cos(f),
                                 np.zeros_like(zv)]) / k
        assert lm.comm.allreduce(float(np.abs(A - exact).max()), op=MPI.MAX) < 1e-10 / k
        err.append(hel.helicity(B, A) / (hel.total_volume / k) - 1.0)
        hel.destroy()
    order = -np.polyfit(np.log([8, 16, 32, 64]), np.log(np.abs(err)), 1)[0]
    assert 1.8 <= order <= 2.2, err
    assert abs(err[-1]) < 2e-3, err


WALLS = [(True, True, False), (True, False, False), (False, False, False)]


@pytest.mark.mpi
@pytest.mark.parametrize("periodic", WALLS, ids=["z", "yz", "xyz"])
def test_helicity_between_walls_is_gauge_invariant_and_its_resistive_rate_is_exact(periodic):
    """A random potential a with n x a = 0 on the walls (6 x 8 x 10 cells, walls along z, along
    y and z, or along all three; rank-dependent seeds) and B = K a: B . n = 0 on the walls
    (the projection's relative div B, 1e-16); the Coulomb A with n x A = 0 reproduces B (CG,
    77-117 iterations) and H with it equals H with a (measured below 4e-11 relative), with
    A + g for the discrete gradient g of a cell field that is zero next to the walls (chi = 0
    on the walls; measured 1e-15) and, with walls along z only, with A + c e_z (chi = c z).
    The rate of H along dB = -K P J (the resistive E = P J, n x E = 0) equals -2 sum V B .
    Pi P J (measured below 4e-11 relative); the unmasked j_dot_b, which keeps the walls'
    surface current, differs from that sum by -1.6 / 2.0 / 2.8 % serially (seed 1; from
    0.04 % to 24 % over seeds 1-6: J . B of a random field is a sum of terms of either sign)
    and by 71 / -38 / 20 % on 2 ranks. 0.05 s each serially."""
    from flipfem.field.projection import Projection

    lm = _box((6, 8, 10), (0.6, 0.8, 1.0), periodic)
    hel = Helicity(lm)
    comm = lm.comm
    assert hel.free_constants == ((2,) if periodic == (True, True, False) else ())
    rng = np.random.default_rng(1 + comm.rank)
    a = hel._set_potential(hel.wall_mask(rng.standard_normal((hel.n, 3)))).copy()
    ref = hel.apply_reference(a[: hel.n])
    assert np.allclose(hel.apply(a[: hel.n]), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    B = operators.cell_curl(hel.A, hel.V, a, lm.cell_dofs)
    proj = Projection(lm)
    assert proj.relative_divergence(B) < 1e-12
    proj.destroy()
    A = hel.vector_potential(B)
    assert np.array_equal(hel.wall_mask(A[: hel.n]), A[: hel.n])   # n x A = 0 exactly
    bmax = comm.allreduce(float(np.abs(B).max()), op=MPI.MAX)
    KA = operators.cell_curl(hel.A, hel.V, A, lm.cell_dofs)
    assert comm.allreduce(float(np.abs(KA - B).max()), op=MPI.MAX) < 1e-8 * bmax
    H = hel.helicity(B, A)
    assert abs(H) > 1e-3
    assert hel.cell_dot(B, a) == pytest.approx(H, rel=1e-9)
    psi = rng.standard_normal(lm.num_owned)
    psi[(lm.wall_lo | lm.wall_hi).any(axis=1)] = 0.0
    y = hel._y.x.array.reshape(-1, 3)
    y[:] = 0.0
    operators.cell_to_vertex(hel.A, psi, lm.cell_dofs, y)
    g = hel._set_potential(-hel._complete(hel._y) / hel.vertex_volume[: hel.n, None]).copy()
    assert np.array_equal(hel.wall_mask(g[: hel.n]), g[: hel.n])   # an admissible gauge
    gmax = comm.allreduce(float(np.abs(g).max()), op=MPI.MAX)
    Kg = operators.cell_curl(hel.A, hel.V, g, lm.cell_dofs)
    assert comm.allreduce(float(np.abs(Kg).max()), op=MPI.MAX) < 1e-11 * gmax
    assert hel.cell_dot(B, A + g) == pytest.approx(H, rel=1e-12, abs=1e-12 * abs(H))
    assert abs(hel.cell_dot(B, g)) < 1e-12 * gmax * bmax
    if hel.free_constants:
        assert hel.cell_dot(B, A + np.array([0.0, 0.0, 3.0])) == pytest.approx(H, rel=1e-12)
    E = hel._set_potential(hel.wall_mask(hel.current(B)[: hel.n]))
    dB = -operators.cell_curl(hel.A, hel.V, E, lm.cell_dofs)
    eps = 1e-3
    rate = (hel.helicity(B + eps * dB) - hel.helicity(B - eps * dB)) / (2 * eps)
    assert rate == pytest.approx(-2.0 * hel.conducting_j_dot_b(B), rel=1e-9)
    surface = hel.j_dot_b(B) / hel.conducting_j_dot_b(B) - 1.0
    assert abs(surface) > 1e-3, surface    # the walls' surface current: the rate is not that
    hel.destroy()


@pytest.mark.mpi
def test_helicity_budget_closes_between_walls():
    """The helical field of test_helicity_budget_closes between walls at z = 0, 1 (2 x 2 x 32
    cells, mass-matrix transfer, 5 steps): the resistive step's wall condition (n x E = 0)
    makes the field near the walls slightly non-force-free, and with density 1 the fluid
    moves (|u| ~ 4e-7): Delta H then differs from -2 eta dt sum V B . Pi P J by the ideal
    step's share, measured 1.1e-7 / 2.6e-8 / 1.8e-8 of Delta H at 16 / 32 / 64 cells (with
    eta = 0 the ideal step alone changes H by |dH / H| <= 2e-9 per step at 16 cells, 1e-10 at
    32). With the density raised to 1e4 (|u| ~ 1e-10) the identity is met to 5e-11 / 7e-12 /
    3e-12 (sum over the 5 steps) and per step below 1.1e-10. Bounds: 1e-9 per step at
    density 1e4, 1e-6 at density 1. The start is 1.26 % below B0^2 V / k (the deposit; -4.85 /
    -1.26 / -0.32 % at 16 / 32 / 64 cells). 0.2 s serially, 0.6 s on 2 ranks."""
    rows, h0, _ = _budget("mass_matrix", walls=True, rho=1e4)
    closure = rows[:, 0] / rows[:, 1] - 1.0
    assert np.all(rows[:, 1] < 0.0)
    assert np.abs(closure).max() < 1e-9, closure
    assert abs(h0) < 0.02, h0
    rows, _, _ = _budget("mass_matrix", walls=True)
    closure = rows[:, 0] / rows[:, 1] - 1.0
    assert np.abs(closure).max() < 1e-6, closure


@pytest.mark.mpi
def test_curved_walls_budget_and_gauge_hold_to_truncation_error():
    """The 5 %-distorted cube of test_distorted_mesh_budget_and_gauge_hold_to_truncation_error
    with walls along z (curved: no constant satisfies n x A = 0, no null space removed) and the
    smooth potential a = sin^2(pi z) (ABC potential), n x a = 0 at the wall vertices. Measured
    at 8^3 / 16^3 cells: CG 75 / 51 iterations, |K A - B| / |B| 8.4e-4 / 2.7e-4 (the gauge
    correction of a is curl-free only to truncation error), H(A) / H(a) - 1 = -2.8e-6 /
    -5.3e-7 and the resistive rate against -2 sum V B . Pi P J -2.2e-7 / -3.6e-8. Bounds: below
    1e-5 and falling by 4x or more with h. (A random potential on the same mesh took 1114 CG
    iterations at 8^3 and did not converge in 5000 at 16^3: not validated.) 0.7 s."""
    k = 2.0 * np.pi
    gauge, budget = [], []
    for n in (8, 16):
        lm = _distorted_cube(n, (True, True, False))
        hel = Helicity(lm)
        assert hel.free_constants == ()
        xv = lm.vertex_coords[lm.dof_logical]
        av = np.column_stack([np.sin(k * xv[:, 2]) + np.cos(k * xv[:, 1]),
                              np.sin(k * xv[:, 0]) + np.cos(k * xv[:, 2]),
                              np.sin(k * xv[:, 1]) + np.cos(k * xv[:, 0])]) / k
        av *= np.sin(np.pi * xv[:, 2:3]) ** 2
        a = hel._set_potential(hel.wall_mask(av[: hel.n])).copy()
        B = operators.cell_curl(hel.A, hel.V, a, lm.cell_dofs)
        A = hel.vector_potential(B)
        KA = operators.cell_curl(hel.A, hel.V, A, lm.cell_dofs)
        bmax = lm.comm.allreduce(float(np.abs(B).max()), op=MPI.MAX)
        assert lm.comm.allreduce(float(np.abs(KA - B).max()), op=MPI.MAX) < 2e-3 * bmax
        H = hel.helicity(B, A)
        gauge.append(abs(hel.cell_dot(B, a) / H - 1.0))
        E = hel._set_potential(hel.wall_mask(hel.current(B)[: hel.n]))
        budget.append(_rate_error(hel, B, E, hel.conducting_j_dot_b(B)))
        hel.destroy()
    assert max(gauge + budget) < 1e-5, (gauge, budget)
    assert gauge[1] < gauge[0] / 4 and budget[1] < budget[0] / 4, (gauge, budget)
