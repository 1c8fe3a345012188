"""Shocks: the exact Riemann sampler, the compression sensor, Sod's tube against its exact
solution, and particle energies that stay positive at a strong contact (the Mach 10 tube is in
tests/test_extremes.py). The longer versions (400 cells, both tubes, the sensor off) are in
benchmarks/bench_shocks.py, figures in benchmarks/RESULTS.md "Shock tubes"."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.grid import operators
from flipfem.grid.shocks import dilate, shocked_cells
from flipfem.options import SceneError
from flipfem.problems.conditions.hydro import riemann_sample
from flipfem.run import shocks, simulation


def test_riemann_sample_against_toro_test_1():
    """Sod at t = 0.25 (Toro, fig. 4.7 / section 4.3.3): the left state, the fan (u, c linear
    in xi: at xi = -0.8, u = 2/(gamma+1) (c_L + xi) = 0.31935), rho*_L, rho*_R, the right
    state, and the fan's ends meeting the constant states continuously."""
    left, right, g = (1.0, 0.0, 1.0), (0.125, 0.0, 0.1), 1.4
    xi = np.array([-2.0, -0.8, 0.4, 1.2, 2.0])
    s = riemann_sample(left, right, g, xi)
    assert s["density"][0] == 1.0 and s["velocity"][0] == 0.0
    assert s["velocity"][1] == pytest.approx(2.0 / 2.4 * (np.sqrt(1.4) - 0.8), rel=1e-12)
    assert s["density"][2] == pytest.approx(0.42632, abs=1e-5)
    assert s["density"][3] == pytest.approx(0.26557, abs=1e-5)
    assert s["pressure"][3] == pytest.approx(0.30313, abs=1e-5)
    assert s["density"][4] == 0.125
    head, tail = -np.sqrt(1.4), 0.92745 - np.sqrt(1.4 * 0.30313 / 0.42632)
    eps = 1e-9
    for x in (head, tail):
        a = riemann_sample(left, right, g, np.array([x - eps, x + eps]))
        assert np.allclose(a["density"][0], a["density"][1], rtol=1e-6)


def test_the_sensor_flags_a_compression_and_not_shear_or_expansion():
    """On a 16 x 4 box: u = -U x (compression, -div u h / c = U h / c) is flagged above the
    threshold and not below it; the same as an expansion, a shear u = (U y, 0) and a rigid
    rotation are never flagged; dilation widens a flagged cell by one ring per hop."""
    cells = (16, 4)
    X = mesh.box_vertices(cells, (1.0, 0.25))
    lm = mesh.build(X, comm=MPI.COMM_SELF)
    xc = lm.vertex_coords[lm.cell_vertices]
    V, A = operators.volume_gradients(xc)
    xv = lm.vertex_coords[lm.dof_logical]
    h = 1.0 / 16
    c = np.ones(lm.num_owned)
    U = 0.8
    for u, flagged in ((-U * xv * [1, 0], True), (U * xv * [1, 0], False),
                       (U * xv[:, ::-1] * [1, 0], False),
                       (U * np.stack([-xv[:, 1], xv[:, 0]], axis=1), False)):
        f = shocked_cells(A, V, u, lm.cell_dofs, c, 0.5 * U * h)
        assert f.all() if flagged else not f.any()
        assert not shocked_cells(A, V, u, lm.cell_dofs, c, 2.0 * U * h).any()
        assert not shocked_cells(A, V, u, lm.cell_dofs, c, 0.0).any()   # 0: off
    one = np.zeros(lm.num_owned, bool)
    one[np.flatnonzero((lm.cell_ijk[:, 0] == 8) & (lm.cell_ijk[:, 1] == 1))] = True
    assert dilate(lm, one, 1).sum() == 9 and dilate(lm, one, 2).sum() == 5 * 4


@pytest.mark.mpi
def test_sod_plateau_and_convergence(comm):
    """Sod (gamma 1.4, t = 0.2) on 100 and 200 cells against the exact solution: the
    post-shock plateau within 0.3 % (measured +0.02 / -0.05 %; with the particles' volumes
    everywhere, as before the shock sensor, -1.96 / -2.28 %), every cell of it within 1 %
    (0.49 / 0.32 %; before 7.9 / 4.3 %), the shock within one cell (-0.54 / -0.59), total
    energy to 1e-8 (6.2e-10 / 2.9e-9), and the L1 density error converging at order > 0.7
    (0.88: 5.40e-3 / 2.94e-3, the scene's artificial viscosity c2 = 0.5; before the shocked
    cells' volumes were scaled to their deposit 0.85, 5.85e-3 / 3.25e-3; before the sensor
    0.56)."""
    ms = [shocks.run_tube(shocks.SOD, n) for n in (100, 200)]
    for m in ms:
        print(f"Sod {m.cells}: L1 {m.l1_density:.3e}, plateau {m.plateau_error:+.4f} "
              f"(worst {m.plateau_worst:.4f}), shock {m.shock_error_cells:+.2f} cells, "
              f"dE {m.energy_drift:+.1e}")
        assert abs(m.plateau_error) < 0.003
        assert m.plateau_worst < 0.01
        assert abs(m.shock_error_cells) <= 1.0
        assert abs(m.energy_drift) < 1e-8
        assert m.negative_energies == 0
    assert np.log2(ms[0].l1_density / ms[1].l1_density) > 0.7


def test_the_artificial_viscosity_heats_and_keeps_the_energy():
    """Sod on 50 cells with the artificial viscosity q (c1 = 0.5, c2 = 1) in the shocked
    cells: its work goes into the internal energy, so the total energy is kept to the
    solver's tolerance as without it (drift < 1e-8; measured 1.0e-10), q does act (the
    profile moves: L1 density 1.12e-2 against 9.96e-3 without it, the shock more smeared),
    the shock stays within a cell of the exact one and no energy goes negative."""
    off = shocks.run_tube(shocks.SOD, 50, extra=("solver.viscosity_quadratic=0",))
    on = shocks.run_tube(shocks.SOD, 50, extra=("solver.viscosity_linear=0.5",
                                                "solver.viscosity_quadratic=1.0"))
    print(f"L1 {off.l1_density:.3e} -> {on.l1_density:.3e}, dE {on.energy_drift:+.1e}")
    assert abs(on.energy_drift) < 1e-8
    assert abs(on.l1_density / off.l1_density - 1.0) > 0.02
    assert np.abs(on.profile - off.profile).max() > 1e-3
    assert abs(on.shock_error_cells) <= 1.0 and on.negative_energies == 0


def test_the_sensor_stays_off_in_a_smooth_flow():
    """The default scene (MHD Kelvin-Helmholtz, Mach 0.5) for 20 steps with the shock sensor
    on (off by default): no cell is flagged and no cell shares its energy change pro rata,
    so the smooth flow runs as without the sensor (the reference run of the default scene is
    bit-identical)."""
    sim = simulation.Simulation(scn.load("default", ["mesh.cells=[12, 24]",
                                                     "solver.shock_compression=0.05"]))
    flagged = relative = 0
    for _ in range(20):
        out = sim.advance()
        flagged += out["shocked_cells"]
        relative += out["relative_energy_cells"]
    sim.destroy()
    assert flagged == 0 and relative == 0


@pytest.mark.mpi
def test_brio_wu_keeps_its_normal_field(comm):
    """The Brio-Wu tube (the built-in scene on 400 x 2 cells of [0, 2], t = 0.1): the normal
    field B_x = 0.75 stays uniform and constant to the projection's tolerance (measured
    spread 5e-11 at 800 cells; before the flux was kept, 0.744 by t = 0.1, 0.727 with the
    shock sensor), the run conserves mass exactly, and the field normal to a conducting wall is
    refused at load time (the projection cannot keep it)."""
    sim = simulation.Simulation(scn.load("brio_wu", ["mesh.cells=[400, 2]",
                                                     "mesh.size=[2.0, 0.01]"]))
    m0 = comm.allreduce(float(sim.store.mass.sum()), op=MPI.SUM)
    while sim.t < 0.1 * (1 - 1e-12):
        sim.advance(dt_max=0.1 - sim.t)
    B, _ = sim.transfer.magnetic_field(sim.store)
    lo = comm.allreduce(float(B[:, 0].min()), op=MPI.MIN)
    hi = comm.allreduce(float(B[:, 0].max()), op=MPI.MAX)
    by = comm.allreduce(float(np.abs(B[:, 1]).max()), op=MPI.MAX)
    m1 = comm.allreduce(float(sim.store.mass.sum()), op=MPI.SUM)
    sim.destroy()
    print(f"Brio-Wu B_x in [{lo:.12f}, {hi:.12f}], max |B_y| {by:.4f}")
    assert abs(lo - 0.75) < 1e-9 and abs(hi - 0.75) < 1e-9
    assert 0.9 < by < 1.1       # the transverse field is there and of the right size
    assert m1 == pytest.approx(m0, rel=1e-14)
    with pytest.raises(scn.SceneError, match="magnetic field crosses the wall x = min"):
        scn.load("brio_wu", ["mesh.periodic=[false, true]"])


@pytest.mark.parametrize("gamma, d, xi0", [(1.4, 3, 1.0328), (5.0 / 3.0, 3, 1.1517),
                                            (1.4, 2, 1.0040)])
def test_sedov_solution_against_the_published_constants(gamma, d, xi0):
    """xi_0 of Sedov's blast, R = xi_0 (E t^2 / rho)^(1/(d+2)), from the similarity equations'
    energy integral against the published values (Sedov 1959; Kamm & Timmes 2007: 1.0328 and
    1.1517 spherical, 1.0040 cylindrical); the profile starts from the strong-shock jump and
    the density falls towards the centre."""
    s = shocks.sedov_solution(gamma, d)
    assert s.xi0 == pytest.approx(xi0, abs=1e-4)
    assert s.g[0] == pytest.approx((gamma + 1) / (gamma - 1), rel=1e-12)
    assert np.all(np.diff(s.g) < 1e-12) and s.g[-1] < 1e-3
    assert s.radius(0.5) == pytest.approx(xi0 * 0.25 ** (1 / (d + 2)), rel=1e-4)


def test_sedov_blast_radius_symmetry_and_undisturbed_gas(comm):
    """Sedov's cylindrical blast (the ``sedov`` scene, gamma 1.4, E = 1) at 50^2 to
    t = 0.15 (R = 0.39, 20 cells): the shock's radius within 5 % of the self-similar R(t) of
    the energy deposited (measured +0.01 %, +3.0 % with the scalar q; to t = 0.5 at 50^2
    +0.23 %: benchmarks/RESULTS.md "Shock tubes"), the same along the walls and along the
    diagonal within 1 % of R (a box mesh keeps the blast round; measured 0.16 %), the gas
    ahead of the front undisturbed to 1 % (measured 1.0000; with the default particle
    shifting, 0.901: it read the shocked cells' coverage as under-covered and drew the cold
    gas into the shock),
    the total energy within 2e-3 (+6.0e-4: the wall condition on u^n, which is not
    M-orthogonal, gains it where the blast meets the symmetry walls; the control passes keep
    it to 5e-14) and every particle energy positive."""
    m = shocks.run_sedov(50, t_end=0.15)
    print(f"Sedov 50, t = 0.15: R {m.shock_radius:.4f} (axis {m.axis_radius:.4f}, diagonal "
          f"{m.diagonal_radius:.4f}), ahead {m.ahead_density:.4f}, peak {m.peak_density:.3f}, "
          f"dE {m.energy_drift:+.1e}")
    assert abs(m.shock_radius - 1.0) < 0.05
    assert abs(m.axis_radius - m.diagonal_radius) < 0.01
    assert abs(m.ahead_density - 1.0) < 0.01
    assert abs(m.energy_drift) < 2e-3
    assert m.min_energy > 0.0


def test_the_mass_matrix_wall_projection_turns_the_walls_gain_into_a_loss():
    """u^n meets the walls (u.n = 0 at the wall vertices) before the step. Removing the
    normal components pointwise is not M-orthogonal, so the cycle can gain kinetic energy
    there: a Sedov blast between symmetry walls gains 8.3e-4 of E in its first 6 steps.
    solver.wall_projection = "mass_matrix" (the least-squares fit among the velocities that
    meet the walls) makes it a loss, -3.6e-5, and the step's u^n meets the walls exactly."""
    drift = {}
    for kind in ("pointwise", "mass_matrix"):
        sim = simulation.Simulation(scn.load("sedov", ["time.end=0.003",
                                                       f"solver.wall_projection={kind}"]))
        e0 = sim.totals()["total"]
        while sim.t < 0.003 * (1 - 1e-12):
            sim.advance(dt_max=0.003 - sim.t)
        drift[kind] = sim.totals()["total"] / e0 - 1.0
        step = sim.step_solver
        u0 = step.grid.u0[: step.n_owned]
        normal = np.einsum("nij,nj->ni", step.wall_q, u0[step.wall_dofs])
        assert np.abs(normal).max() <= 1e-12 * np.abs(u0).max()
        sim.destroy()
    print(drift)
    assert drift["pointwise"] > 1e-4
    assert -1e-4 < drift["mass_matrix"] < 0.0


def test_mesh_skew_is_saltzmans_mesh_and_a_tangling_skew_is_refused():
    """mesh.skew = 1 on the ``saltzman`` scene's [0, 1] x [0, 0.1], 100 x 10 cells, is
    Saltzman's mesh x_ij = i dx + (10 - j) dy sin(pi i dx), y_ij = j dy (the x faces and the
    top row unmoved, the bottom wall's vertices sliding along it, every cell untangled and
    skewed by up to 45 degrees); a skew that tangles cells (the map's Jacobian
    1 - s 0.1 pi < 0 beyond s = 3.18) and a skew with y periodic are scene errors naming the
    key."""
    X = mesh.vertices_from_scene(scn.load("saltzman"))
    i, j = np.meshgrid(np.arange(101), np.arange(11), indexing="ij")
    dx = dy = 0.01
    assert np.abs(X[..., 0] - (i * dx + (10 - j) * dy * np.sin(np.pi * i * dx))).max() < 1e-15
    assert np.abs(X[..., 1] - j * dy).max() < 1e-15
    assert np.all(X[0, :, 0] == 0.0) and np.all(X[-1, :, 0] == 1.0)
    assert np.all(mesh.corner_jacobians(X) > 0.0)
    assert 44.0 < mesh.max_skew_degrees(X) < 46.0       # measured 45.0: atan(sin(pi / 2))
    assert np.all(mesh.corner_jacobians(
        mesh.vertices_from_scene(scn.load("saltzman", ["mesh.skew=3.0"]))) > 0.0)
    with pytest.raises(SceneError, match="mesh.skew.*tangles"):
        scn.load("saltzman", ["mesh.skew=3.3"])
    with pytest.raises(SceneError, match="mesh.skew.*y not periodic"):
        scn.load("saltzman", ["mesh.periodic=[false, true]"])


def test_noh_planar_plateau_shock_and_wall_heating():
    """Noh's planar problem (the ``noh_planar`` scene: gas at u = -1 into the wall x = 0,
    gamma 5/3, t = 0.6) on 50 x 2 cells: the plateau within 3 % of the exact 4 (measured
    +1.38 %, at 100 / 200 / 400 cells +1.56 / +1.57 / +1.56 %), its worst cell within 5 %
    (2.0 %), the shock within a cell of x = 1/3 t (-0.11; -0.35 / -0.80 / -1.63 at 100 /
    200 / 400: the same -0.004 in x), the wall-heating dip next to x = 0 between 0.9 and 1
    of 4 (0.967), the energy within 3 % (-1.9e-2: the
    stream's kinetic energy the wall row removes where the shock forms, proportional to the
    cell width, -8.6e-3 / -4.3e-3 / -2.1e-3 at 100 / 200 / 400) and every particle energy
    positive. Without the artificial viscosity the plateau's worst cell is 72 % off and the
    shock 4.0 cells behind; with the shock sensor off 41 % and 3.6 cells, the density next to
    the wall 12.6 (RESULTS.md "Shock tubes: planar Noh and Saltzman"): both fail here. (The
    stream ahead, ``ahead_density``, is not asserted at this size: its 4 cells reach the
    pile-up 4 to 5 cells behind the void's edge at the stream's end: 1.056.)"""
    m = shocks.run_noh_planar(50)
    print(f"Noh planar 50: plateau {m.plateau:+.4f} (worst {m.plateau_worst:.4f}), wall "
          f"{m.wall_density:.3f}, ahead {m.ahead_density:.4f}, shock {m.shock_error_cells:+.2f}"
          f" cells, dE {m.energy_drift:+.1e}")
    assert abs(m.plateau) < 0.03 and m.plateau_worst < 0.05
    assert abs(m.shock_error_cells) < 1.0
    assert 0.9 < m.wall_density < 1.0
    assert abs(m.energy_drift) < 0.03
    assert m.min_energy > 0.0


def test_noh_cylindrical_plateau_radius_and_wall_heating():
    """Noh's cylindrical implosion (the ``noh`` scene, gamma 5/3, t = 0.6) on 50 x 50 cells of
    the quadrant: the plateau 0.25-0.75 of the shock radius within 5 % of the exact 16
    (measured -3.0 %; at 100^2 -0.0 %), its worst radial bin within 9 % (5.9 %), the shock
    radius within 8 % of 0.2 (+5.0 %: half a bin of 1/50), the wall heating at the axis between
    0.6 and 1 of 16 (0.783), the energy within 1e-3 (-2.3e-4) and every particle energy
    positive. Without the artificial viscosity the plateau is +14.3 % (worst bin 31 %), the
    axis 1.34 of 16, the radius -5 % and the energy -3.8e-3; with the scene's c2 = 0.5 before,
    -7.3 %."""
    noh_within_bounds(shocks.run_noh(50))


def noh_within_bounds(m, what="Noh 50^2"):
    """The bounds of the Noh test on a measurement of :func:`shocks.run_noh`."""
    print(f"{what}: plateau {m.plateau:+.4f}, worst {m.plateau_worst:.4f}, axis "
          f"{m.axis_density:.3f}, radius {m.shock_radius:.3f}, dE {m.energy_drift:+.1e}, "
          f"min e {m.min_energy:.3g}")
    assert abs(m.plateau) < 0.05 and m.plateau_worst < 0.09
    assert abs(m.shock_radius - 1.0) < 0.08
    assert 0.6 < m.axis_density < 1.0
    assert abs(m.energy_drift) < 1e-3
    assert m.min_energy > 0.0


def test_saltzman_piston_shock_stays_planar_on_the_skewed_mesh():
    """Saltzman's piston in the piston's frame (the ``saltzman`` scene at 50 x 5 cells,
    mesh.skew = 1: cells sheared by up to 45 degrees, 30 at the shock's x = 0.2 at t = 0.6):
    the shock stays planar, its rows within half a cell of each other (measured 0.23; 0.19 /
    0.16 / 0.17 at 100 x 10 / 200 x 20), their mean within a cell of the exact (-0.08), the
    plateau's mean within 3 % of 4 (+0.8 %), every plateau cell within 15 % (6.4 %: on the
    skewed mesh the rows' plateaus part, the bottom row's high and the top row's low, 5.9 /
    6.2 % at 100 x 10 / 200 x 20 against 1.9 / 1.7 % unskewed; with the scalar q 6.5 / 6.5 %),
    the spurious y velocity below 5 % of U (1.3 %), every particle energy positive (the tensor
    viscosity, the default; benchmarks/RESULTS.md "Artificial viscosity: scalar against
    tensor"). Without the artificial viscosity the plateau is 21 %
    low, a cell 77 % off, and the shock 4.9 cells behind."""
    m = shocks.run_saltzman(50)
    print(f"Saltzman 50 x 5: plateau {m.plateau:+.4f} (worst {m.plateau_worst:.4f}), shock "
          f"{m.shock_error_cells:+.2f} cells, spread {m.shock_spread_cells:.2f}, |v| "
          f"{m.velocity_y:.1e}, dE {m.energy_drift:+.1e}")
    assert m.cells_y == 5 and m.skew == 1.0
    assert m.shock_spread_cells < 0.5
    assert abs(m.shock_error_cells) < 1.0
    assert abs(m.plateau) < 0.03 and m.plateau_worst < 0.15
    assert m.velocity_y < 0.05
    assert m.min_energy > 0.0


def _mhd_reference(problem):
    from pathlib import Path

    return shocks.load_reference(Path(__file__).resolve().parents[1] / "benchmarks" / "data"
                                 / problem["reference"])


def test_brio_wu_against_athena():
    """Brio-Wu (the ``brio_wu`` scene, 200 columns along the window [0.5, 1.5], t = 0.1)
    against the Athena++ reference (12800 cells, benchmarks/data/README.md), measured: the box
    mean of B_x constant to 1.8e-13 over the run (bound 1e-10) and every cell's B_x within
    1.0e-10 of 0.75 (bound 1e-9); the undisturbed states' B_y within 1.0e-5 of +-1 (bound
    1e-4: with the field transfer "interpolate" the flux it lost came back as a uniform field,
    -0.6 % here and -1.2 % at 400 columns); the plateau behind the left fast rarefaction rho
    -0.05 %, p -0.13 % (bounds 1 %, 1.5 %), the one behind the slow shock rho +0.21 %, B_y
    +0.36 % (bounds 1 %, 1.5 %); between the contact and the slow shock rho -2.5 % (bound 4 %;
    -3.7 % with the sensor at 0.05 and no viscosity, -9.9 % before the shocked cells'
    particle volumes were scaled to their deposit and the flux transfer); the left fast
    rarefaction and the contact within 0.07 columns (bound 0.5), the compound wave 0.44 and the
    slow shock 0.21 (bound 1; -6.9 before); L1 rho 7.45e-3, B_y 1.06e-2 (bounds 8.3e-3,
    1.3e-2; with the sensor at 0.05 and no viscosity 8.68e-3, 2.03e-2)."""
    P = shocks.BRIO_WU
    m = shocks.run_mhd_tube(P, 200, _mhd_reference(P))
    pl = {k: {v: a / b - 1.0 for v, (a, b) in row.items() if abs(b) > 1e-3}
          for k, row in m.plateaus.items()}
    print(pl, m.waves, m.l1_density, m.l1_field_y, m.field_x_drift, m.field_x_spread)
    assert m.field_x_drift < 1e-10 and m.field_x_spread < 1e-9
    assert abs(pl["left"]["by"]) < 1e-4 and abs(pl["right"]["by"]) < 1e-4
    assert abs(pl["rarefaction | compound"]["rho"]) < 0.01
    assert abs(pl["rarefaction | compound"]["p"]) < 0.015
    assert abs(pl["slow shock | rarefaction"]["rho"]) < 0.01
    assert abs(pl["slow shock | rarefaction"]["by"]) < 0.015
    assert abs(pl["contact | slow shock"]["rho"]) < 0.04
    for w in ("fast rarefaction (left)", "contact"):
        assert abs(m.waves[w][0] - m.waves[w][1]) * m.cells < 0.5
    for w in ("slow compound", "slow shock"):
        assert abs(m.waves[w][0] - m.waves[w][1]) * m.cells < 1.0
    assert m.l1_density < 8.3e-3 and m.l1_field_y < 1.3e-2


def test_ryu_jones_2a_against_athena():
    """Ryu-Jones 2a (the ``ryu_jones_2a`` scene, 2.5D, 200 columns along the window
    [0.7, 1.7], t = 0.2) against the Athena++ reference (12800 cells), measured: the box mean of
    B_x constant to 9.2e-14 (bound 1e-10), every cell's within 1.4e-11 (bound 1e-9); the six
    plateaus' rho, p and B_y within 0.25 % of the reference (bound 1 %), B_z within 0.59 %
    (bound 2 %: the narrow plateau between the left slow shock and the contact, 7 columns);
    all seven waves (fast shocks, rotational discontinuities, slow shocks, contact) within 0.86
    columns (bound 1: the rotational discontinuities, which nothing steepens); L1 rho 5.72e-3,
    B_y 6.70e-3 (bounds 6.3e-3, 7.4e-3; with the sensor at 0.05 and no viscosity 7.38e-3,
    8.67e-3). At 100 columns the linear viscosity spreads the right fast shock over the
    2.5-column "right" plateau (p +2.5 % there)."""
    P = shocks.RYU_JONES_2A
    m = shocks.run_mhd_tube(P, 200, _mhd_reference(P))
    print(m.plateaus, m.waves, m.l1_density, m.l1_field_y, m.field_x_drift, m.field_x_spread)
    assert m.field_x_drift < 1e-10 and m.field_x_spread < 1e-9
    for row in m.plateaus.values():
        for v in ("rho", "p", "by"):
            assert abs(row[v][0] / row[v][1] - 1.0) < 0.01, (row, v)
        assert abs(row["bz"][0] / row["bz"][1] - 1.0) < 0.02
    for w, (a, b) in m.waves.items():
        assert abs(a - b) * m.cells < 1.0, w
    assert m.l1_density < 6.3e-3 and m.l1_field_y < 7.4e-3


def test_the_cell_by_cell_measurement_agrees_with_the_columns_on_the_box():
    """shocks.run_tube_cells and run_mhd_tube_cells (the distorted-mesh twins' measurement:
    each cell against the exact or reference average over that cell) on the box the column
    measurement uses (2 rows), the same run: Sod 50, the plateau the same to 1e-12 and L1
    within 3 % (measured 8.72e-3 against 8.87e-3: 8 Gauss points per direction against 16
    sub-cells); Brio-Wu at 100 columns, L1 within 2 % (1.2519e-2 against 1.2588e-2) and
    the worst plateau within 0.005 (0.1282 both)."""
    a = shocks.run_tube(shocks.SOD, 50)
    b = shocks.run_tube_cells(shocks.SOD, 50, rows=2)
    assert b.plateau_error == pytest.approx(a.plateau_error, abs=1e-12)
    assert b.plateau_worst == pytest.approx(a.plateau_worst, abs=1e-12)
    assert b.l1_density == pytest.approx(a.l1_density, rel=0.03)
    assert b.transverse_velocity < 1e-9 and b.negative_energies == 0
    ref = _mhd_reference(shocks.BRIO_WU)
    c = shocks.run_mhd_tube(shocks.BRIO_WU, 100, ref)
    d = shocks.run_mhd_tube_cells(shocks.BRIO_WU, 100, ref, rows=2)
    print(f"Sod 50 L1 {a.l1_density:.4e} / {b.l1_density:.4e}; Brio-Wu 100 L1 "
          f"{c.l1_density:.4e} / {d.l1_density:.4e}, worst {c.plateau_worst:.4f} / "
          f"{d.plateau_worst:.4f}")
    assert d.l1_density == pytest.approx(c.l1_density, rel=0.02)
    assert d.plateau_worst == pytest.approx(c.plateau_worst, abs=0.005)
    assert d.field_x_spread < 1e-9
