"""Magnetic helicity H = int A . B (flipfem/helicity.py): the Coulomb-gauge vector potential of
the conjugate curl pair, gauge invariance, and the resistive budget dH/dt = -2 eta int J . B.

Runtime (idle machine, after the first numba-caching run): 6.6 s for the file serially, 13 s
for its mpi tests on 2 ranks.
"""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import diagnostics, io, mesh, operators, simulation
from flipfem import scene as scn
from flipfem.helicity import Helicity

HELIX = """
[mesh]
kind = "box"
size = [{w}, {w}, 1.0]
cells = [2, 2, {n}]
periodic = [true, true, true]
[physics]
terms = ["hydro", "magnetic", "resistive"]
eta = 1e-2
[initial]
kind = "field_helix"
field = 1e-2
pressure = 1.0
[particles]
per_cell = [2, 2, 2]
[time]
dt = 0.05
end = {end}
"""


def _helix_scene(tmp_path, n=32, end=0.25, overrides=()):
    path = tmp_path / f"helix{n}.toml"
    path.write_text(HELIX.format(w=2.0 / n, n=n, end=end))
    return scn.load(str(path), list(overrides))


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
    flipfem.operators; the Coulomb A (CG, ~50 iterations) reproduces B, and H computed with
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
        X = mesh.box_vertices((n, n, n), (1.0, 1.0, 1.0))
        x = [X[..., i].copy() for i in range(3)]
        for i in range(3):
            X[..., i] += 0.05 * np.sin(k * x[(i + 1) % 3]) * np.sin(k * x[(i + 2) % 3]) / k
        lm = mesh.build(X, (True, True, True), MPI.COMM_WORLD)
        hel = Helicity(lm)
        xv = lm.vertex_coords[lm.dof_logical]
        av = np.column_stack([np.sin(k * xv[:, 2]) + np.cos(k * xv[:, 1]),
                              np.sin(k * xv[:, 0]) + np.cos(k * xv[:, 2]),
                              np.sin(k * xv[:, 1]) + np.cos(k * xv[:, 0])]) / k
        a = hel._set_potential(av[: hel.n]).copy()
        B = operators.cell_curl(hel.A, hel.V, a, lm.cell_dofs)
        H = hel.helicity(B)
        gauge.append(abs(hel.cell_dot(B, a) / H - 1.0))
        dB = -operators.cell_curl(hel.A, hel.V, hel.current(B), lm.cell_dofs)
        eps = 1e-3
        rate = (hel.helicity(B + eps * dB) - hel.helicity(B - eps * dB)) / (2 * eps)
        budget.append(abs(rate / (-2.0 * hel.j_dot_b(B)) - 1.0))
        hel.destroy()
    assert max(gauge + budget) < 1e-6, (gauge, budget)
    assert gauge[1] < gauge[0] / 4 and budget[1] < budget[0] / 4, (gauge, budget)


def _budget(tmp_path, transfer, steps=5):
    """Steps of the resistive helical field: per step Delta H and -2 eta dt (J . B) at the
    midpoint field (B^n + B^{n+1}) / 2, from the grid field of the particles."""
    sim = simulation.Simulation(_helix_scene(tmp_path, overrides=[
        f"solver.field_transfer={transfer}"]))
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
        rows.append((H1 - H0, -2.0 * eta * dt * hel.j_dot_b(0.5 * (B0 + B1))))
        B0, H0 = B1, H1
    t = sim.t
    exact = 1e-4 * hel.total_volume / (2.0 * np.pi)
    hel.destroy()
    sim.destroy()
    return np.array(rows), h_start / exact - 1.0, np.log(H0 / h_start) / t


@pytest.mark.mpi
def test_helicity_budget_closes(tmp_path):
    """B = B0 (sin kz, cos kz, 0) at rest, eta = 1e-2, 2 x 2 x 32 cells, dt = 0.05, 5 steps:
    Delta H against -2 eta dt int J . B at the midpoint field (theta = 1/2). With the
    mass-matrix field transfer the particles' re-deposited field is the resistive step's
    B^{n+1}, and the budget is the discrete identity of flipfem/helicity.py: measured 1e-13
    per step (serial and 2 ranks). With the default interpolated transfer, which smooths the
    field change, Delta H falls short by 0.97 % (3.8 / 0.97 / 0.24 % at 16 / 32 / 64 cells,
    order 2): within the issue's 2 %. H decays at 2 eta k^2 (measured -0.32 %), and starts
    1.3 % below B0^2 V / k (the particles' deposit). ~3 s."""
    rows, h0, rate = _budget(tmp_path, "mass_matrix")
    closure = rows[:, 0] / rows[:, 1] - 1.0
    assert np.all(rows[:, 1] < 0.0)
    assert np.abs(closure).max() < 1e-8, closure
    assert abs(h0) < 0.02, h0
    assert rate == pytest.approx(-2.0 * 1e-2 * (2 * np.pi) ** 2, rel=0.01)
    rows, _, _ = _budget(tmp_path, "interpolate")
    closure = rows[:, 0].sum() / rows[:, 1].sum() - 1.0
    assert 1e-3 < abs(closure) < 0.02, closure    # the transfer's share, measured -0.97 %


@pytest.mark.mpi
def test_run_writes_the_helicity_column(tmp_path, shared_tmp):
    """A run of the helical field (2 x 2 x 8 cells, 2 steps) writes the helicity of the
    particles' grid field to diagnostics.csv (at 8 cells per wavelength 18.8 % below
    B0^2 V / k: the quadratic B-spline deposit), decreasing under resistivity; walls and 2D
    have no helicity column. ~2 s."""
    s = _helix_scene(tmp_path, n=8, end=0.1)  # per rank: ranks writing one file race
    out = shared_tmp / "run"
    simulation.run(s, str(out), quiet=True)
    MPI.COMM_WORLD.Barrier()
    d = io.read_diagnostics(out / "diagnostics.csv")
    h = d["helicity"]
    assert h.size == 3 and h[0] > 0.0 and np.all(np.diff(h) < 0.0)
    sim = simulation.Simulation(s)
    hel = Helicity(sim.lm)
    assert h[0] == pytest.approx(hel.helicity(sim.transfer.magnetic_field(sim.store)[0]),
                                 rel=1e-9)
    hel.destroy()
    sim.destroy()
    walled = _box((2, 2, 4), (1.0, 1.0, 1.0), (True, True, False))
    assert "helicity" not in diagnostics.field_columns(walled)
    assert "j_dot_b" in diagnostics.field_columns(walled)
    with pytest.raises(ValueError, match="periodic boxes only"):
        Helicity(walled)
    flat = mesh.build(mesh.box_vertices((4, 4), (1.0, 1.0)), (True, True), MPI.COMM_WORLD)
    assert "helicity" not in diagnostics.field_columns(flat)
    with pytest.raises(ValueError, match="3D"):
        Helicity(flat)
