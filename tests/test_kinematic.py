"""Kinematic mode (flipfem/problems/kinematic.py): the differential rotation of an axial field
against its exact solution B_phi = r B0 t d_z Omega (Moffatt 1978), and its helicity identities.

The built-in scene ``differential_rotation`` on n^3 cells (n = 8, 12, 16), dt = 0.05 to
t = 0.2. Measured (benchmarks/bench_kinematic.py, benchmarks/RESULTS.md "Kinematic
differential rotation"): field_error 0.144 / 0.0678 / 0.0384 (orders 1.86, 1.98; 0.0173 at
24^3, order 1.96), rms(J . B) error -54 / -30 / -19 % (orders 1.43, 1.68; -8.9 % at 24^3,
1.82); int J . B, H and int B . omega zero to round-off (relative 1e-13 or less).

Runtime: 5.9 s for the file (2-vCPU VM, after the numba cache exists; the three runs
are a module fixture).
"""

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.options import SceneError
from flipfem.problems import kinematic
from flipfem.run import simulation

CELLS = (8, 12, 16)


def _scene(n, end=0.2, extra=()):
    return scn.load("differential_rotation", [f"mesh.cells=[{n}, {n}, {n}]",
                                              f"time.end={end!r}", *extra])


def _run(n):
    """Run to t = 0.2; the diagnostics row at t = 0.1 and at the end, the end field, A . B."""
    sim = simulation.Simulation(_scene(n))
    infos, rows = [], {}
    while sim.t < 0.2 * (1 - 1e-12):
        infos.append(sim.advance(dt_max=0.2 - sim.t))
        if abs(sim.t - 0.1) < 1e-9:
            rows[0.1] = sim.totals()
    rows[0.2] = sim.totals()
    B, _ = sim.transfer.magnetic_field(sim.store)
    A = sim._fields.helicity.vector_potential(B)
    ab = np.sum(B * A[sim.lm.cell_dofs].mean(axis=1), axis=1)
    V = sim.transfer.volume0
    flow = sim.kinematic.velocity(sim.store.x, sim.t)
    out = {"rows": rows, "infos": infos, "B": B, "V": V, "ab_rms": np.sqrt(np.sum(V * ab**2)
                                                                         / V.sum()),
           "flow_error": float(np.abs(sim.store.velocity - flow).max())}
    sim.destroy()
    return out


@pytest.fixture(scope="module")
def runs():
    return {n: _run(n) for n in CELLS}


def test_rotation_converges_at_second_order(runs):
    """The cell L2 error of B against the exact cell averages, relative to the field made so
    far, falls at order >= 1.8 (least-squares over 8^3, 12^3, 16^3; measured 1.91) and is
    below 0.042 at 16^3 (measured 0.0384). The momentum equation is not solved (no SNES
    iteration), the particles carry the prescribed velocity, B stays solenoidal."""
    err = np.array([runs[n]["rows"][0.2]["field_error"] for n in CELLS])
    h = 1.0 / np.array(CELLS, dtype=float)
    order = np.polyfit(np.log(h), np.log(err), 1)[0]
    assert order >= 1.8, (err, order)
    assert err[-1] < 0.042
    for n in CELLS:
        r = runs[n]
        assert all(i["snes_iterations"] == 0 for i in r["infos"])
        assert r["flow_error"] < 1e-12
        assert r["rows"][0.2]["divb"] < 1e-12


def test_rotation_field_grows_linearly_and_keeps_bz(runs):
    """B - B0 e_z is linear in t: the winding at t = 0.2 is twice that at t = 0.1 (the rms
    parallel current, which is linear in it, to 0.1 %); B_z stays B0: its rms error, relative
    to the rms of the wound-up B_perp, falls at order >= 1.5 (measured 4.3 / 2.1 / 1.1 %,
    order 1.93)."""
    bz = []
    for n in CELLS:
        rows = runs[n]["rows"]
        ratio = rows[0.2]["parallel_current_rms"] / rows[0.1]["parallel_current_rms"]
        assert ratio == pytest.approx(2.0, rel=1e-3)
        r = runs[n]
        bz.append(np.sqrt(np.sum(r["V"] * (r["B"][:, 2] - 1.0) ** 2)
                          / np.sum(r["V"][:, None] * r["B"][:, :2] ** 2)))
    h = 1.0 / np.array(CELLS, dtype=float)
    order = np.polyfit(np.log(h), np.log(bz), 1)[0]
    assert order >= 1.5, bz


def test_rotation_helicity_identities(runs):
    """int J . B = 0 and H = int A . B = 0 (exact) while J . B and A . B are not zero
    locally; int B . omega = 0; the rms of J . B converges to the exact
    B0^2 Omega0 t k sqrt(6 pi R^2 / (35 Lx Ly)) (order >= 1.5 from 12^3 to 16^3, measured
    1.68; error below 20 % at 16^3, measured 18.6 %)."""
    jb_err = []
    for n in CELLS:
        r = runs[n]
        row = r["rows"][0.2]
        vol = r["V"].sum()
        assert row["parallel_current_rms"] > 0.4 * row["parallel_current_exact"]
        assert abs(row["j_dot_b"]) < 1e-10 * row["parallel_current_rms"] * vol
        assert r["ab_rms"] > 1e-3
        assert abs(row["helicity"]) < 1e-10 * r["ab_rms"] * vol
        assert abs(row["b_dot_omega"]) < 1e-10 * row["vorticity_rms"] * vol
        jb_err.append(abs(row["parallel_current_rms"] / row["parallel_current_exact"] - 1.0))
    p = {"omega": 1.0, "radius": 0.45}
    assert runs[8]["rows"][0.2]["parallel_current_exact"] == pytest.approx(
        kinematic.rotation_jb_rms(p, 1.0, 0.2, (1.0, 1.0, 1.0)), rel=1e-3)
    order = np.log(jb_err[2] / jb_err[1]) / np.log(12.0 / 16.0)
    assert order >= 1.5, jb_err
    assert jb_err[2] < 0.2


def test_midpoint_velocity_is_second_order_along_a_rotation():
    """The straight step with the time-centred velocity follows a solid rotation to O(dt^3)
    per step (u(x, t^n) alone: O(dt^2))."""
    flow = kinematic.Flow("rigid", "", (), lambda p, x, t, ctx: np.column_stack(
        [-x[:, 1], x[:, 0], 0 * x[:, 0]]))
    x = np.array([[1.0, 0.0, 0.0]])
    drift = {}
    for dt in (0.1, 0.05):
        mid = x + dt * kinematic.midpoint_velocity(flow, {}, x, 0.0, dt, None)
        start = x + dt * flow.velocity({}, x, 0.0, None)
        exact = np.array([[np.cos(dt), np.sin(dt), 0.0]])
        drift[dt] = (np.linalg.norm(mid - exact), np.linalg.norm(start - exact))
    assert drift[0.1][0] / drift[0.05][0] == pytest.approx(8.0, rel=0.05)
    assert drift[0.1][1] / drift[0.05][1] == pytest.approx(4.0, rel=0.05)


@pytest.mark.parametrize("override, key", [
    ("mesh.periodic=[false, false, false]", "kinematic.flow"),
    ("kinematic.radius=0.6", "kinematic.radius"),
    ("kinematic.speed=1.0", "kinematic.speed"),
    ("kinematic.flow=\"shear\"", "kinematic.flow"),
    ("kinematic.profile=\"gaussian\"", "kinematic.profile"),
])
def test_scene_rejects_bad_kinematic_keys(override, key):
    with pytest.raises(SceneError) as e:
        scn.load("differential_rotation", [override])
    assert e.value.key == key


def test_flow_parameters_need_a_flow(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[mesh]\ncells = [4, 4, 4]\nperiodic = [false, false, true]\n'
                 '[kinematic]\nomega = 2.0\n')
    with pytest.raises(SceneError) as e:
        scn.load(p)
    assert e.value.key == "kinematic.flow"
    p.write_text('[mesh]\ncells = [4, 4]\n[kinematic]\nflow = "differential_rotation"\n')
    with pytest.raises(SceneError) as e:
        scn.load(p)
    assert e.value.key == "kinematic.flow" and "3D" in e.value.problem


def test_effective_scene_keeps_the_flow(tmp_path):
    s = scn.load("differential_rotation", ["kinematic.omega=2.0"])
    p = tmp_path / "eff.toml"
    p.write_text(s.to_toml())
    again = scn.load(p)
    assert again.kinematic.flow == "differential_rotation"
    assert again.kinematic.params["omega"] == 2.0
    assert not scn.load("default").kinematic.enabled
