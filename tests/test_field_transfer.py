"""G2P of the magnetization change (``solver.field_transfer``): interpolation against the
particle-weighted cell mass matrix (flipfem.run.flip.Transfer.field_increments)."""

import pathlib
import tempfile

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.run import simulation

SCENE = """
[mesh]
kind = "box"
size = [{w}, 1.0]
cells = [{nx}, {nz}]
periodic = [true, {pz}]
[physics]
terms = ["hydro", "magnetic", "resistive"]
eta = 1e-2
[initial]
kind = "field_sine"
field = 1e-2
pressure = 1.0
[particles]
per_cell = [2, 2]
"""


def _box(cells, periodic_z, overrides=()):
    """The resistive decay scene of benchmarks/field_sine_decay.toml on nx x nz cells of
    1 / nz (periodic along x; along z as given)."""
    nx, nz = cells
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / "field_sine.toml"
        path.write_text(SCENE.format(w=nx / nz, nx=nx, nz=nz, pz=str(periodic_z).lower()))
        return scn.load(str(path), list(overrides))


def _redeposit_error(lm, store, shape, dmu, dM, V):
    """||V (sum_p dmu_p W_c / V_c - dM)|| / ||V dM|| over all ranks (the solve's residual)."""
    re = transfer.p2g_cell(lm, store, dmu, shape)
    num = lm.comm.allreduce(float(np.sum((re - V[:, None] * dM) ** 2)), op=MPI.SUM)
    den = lm.comm.allreduce(float(np.sum((V[:, None] * dM) ** 2)), op=MPI.SUM)
    return np.sqrt(num / den)


@pytest.mark.mpi
@pytest.mark.parametrize("periodic_z", [True, False])
def test_mass_matrix_redeposit_reproduces_dM(periodic_z):
    """Re-depositing the mass-matrix increments gives back dM to the CG tolerance
    (solver.field_transfer_rtol, 1e-10 by default; 2x for the gap between CG's recursive and
    the true residual, measured below 1x),
    for jittered particles, a smooth and a random dM, with walls (the folded weights) and with
    a hole of 3 x 3 empty cells (its centre cell is reached by no particle: its dM is dropped,
    the identity holds everywhere else). Interpolation smooths dM: measured 7 % error for the
    smooth (16 cells per wavelength), 80 % for the random one. ~3 s."""
    sim = simulation.Simulation(_box((8, 16), periodic_z, ["solver.field_transfer=mass_matrix"]))
    lm, st, tr = sim.lm, sim.store, sim.transfer
    rng = np.random.default_rng(7 + lm.comm.rank)
    st.xi[:] = np.clip(st.xi + rng.uniform(-0.2, 0.2, st.xi.shape), 0.01, 0.99)
    V = tr.volume0
    ijk = lm.cell_ijk
    z = (ijk[:, 1] + 0.5) / 16
    smooth = np.column_stack([np.sin(2 * np.pi * z), 0.5 * np.cos(2 * np.pi * z)])
    random = rng.standard_normal((lm.num_owned, 2))
    vp = st.mass / 1.0
    tol = 2.0 * sim.scene.solver.field_transfer_rtol
    for dM, interp_min in ((smooth, 0.05), (random, 0.5)):
        dmu = tr.field_increments(st, vp, dM)
        assert tr.field_reason > 0
        assert _redeposit_error(lm, st, tr.shape, dmu, dM, V) <= tol
        dmu_i = vp[:, None] * transfer.g2p_cell(lm, st, dM, tr.shape)
        assert _redeposit_error(lm, st, tr.shape, dmu_i, dM, V) > interp_min
    # a hole: no particles in the cells i in 3..5, j in 6..8
    hole = (ijk[:, 0] >= 3) & (ijk[:, 0] <= 5) & (ijk[:, 1] >= 6) & (ijk[:, 1] <= 8)
    st.keep(~hole[st.cell])
    unreached = (ijk[:, 0] == 4) & (ijk[:, 1] == 7)
    dmu = tr.field_increments(st, st.mass / 1.0, smooth)
    assert tr.field_reason > 0 and np.all(np.isfinite(dmu))
    assert np.array_equal(tr._field_operator.empty, unreached)
    kept = np.where(unreached[:, None], 0.0, smooth)
    assert _redeposit_error(lm, st, tr.shape, dmu, kept, V) <= tol
    sim.destroy()


def _decay(transfer_kind, n=16, steps=10, dt=0.02):
    """Field energies and totals of the resistive decay of B_x = B0 sin(2 pi z), 4 x n cells,
    the transfer's own: without the field heating (solver.field_heating), which returns the
    cycle's field energy error to the gas and would hide the energy figures measured here."""
    sim = simulation.Simulation(_box((4, n), True,
                                     [f"solver.field_transfer={transfer_kind}", f"time.dt={dt}",
                                      "solver.field_heating=never"]))
    r = sim.totals()
    e0, ts, ws = r["total"], [0.0], [r["magnetic"]]
    for _ in range(steps):
        sim.advance()
        r = sim.totals()
        ts.append(sim.t)
        ws.append(r["magnetic"])
    sim.destroy()
    eta = -np.polyfit(ts, np.log(ws), 1)[0] / (2 * (2 * np.pi) ** 2)
    return eta / 1e-2 - 1.0, (r["total"] - e0) / ws[0]


@pytest.mark.mpi
def test_mass_matrix_transfer_decays_at_the_grid_rate_and_conserves_energy():
    """Resistive decay of B_x = B0 sin(k z), 4 x 16 cells (kh = pi / 8), dt = 0.02, 10 steps.
    The grid step conserves energy (Joule heat = field energy lost) and decays the mode at the
    discrete rate eta k^2 sinc^2(kh/2) (-1.279 % from eta k^2); what the particles keep depends
    on the G2P. Interpolation hands them a smoothed dM: the field decays too slowly (measured
    eta error -5.03 %, i.e. -3.8 % from the grid's rate) and the whole-cycle total energy
    rises by 5.5e-3 W0. The mass-matrix transfer: measured -1.280 % (5e-6 from the grid's
    rate) and a drift of 1.8e-6 W0 (the CG and SNES tolerances).
    (At t = 1 and 16 / 32 / 64 cells per wavelength, see benchmarks/RESULTS.md.) ~4 s."""
    kh = 2 * np.pi / 16
    grid_rate = np.sinc(kh / 2 / np.pi) ** 2 - 1.0      # np.sinc(x) = sin(pi x) / (pi x)
    err_i, drift_i = _decay("interpolate", steps=10, dt=0.02)
    err_m, drift_m = _decay("mass_matrix", steps=10, dt=0.02)
    assert abs(err_m - grid_rate) < 1e-3, (err_m, grid_rate)
    assert abs(drift_m) < 1e-4, drift_m
    assert err_i - grid_rate < -0.01, (err_i, grid_rate)
    assert drift_i > 1e-3, drift_i
