"""Particle-number control in running scenes: a moving 10:1 contact and Rayleigh-Taylor at
Atwood number 0.98 (density ratio 100)."""

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.problems import conditions
from flipfem.run import diagnostics, simulation

CONTACT = """
[mesh]
cells = [64, 4]
size = [1.0, 0.0625]
periodic = [true, true]
[initial]
kind = "contact"
density = 1.0
density_inside = 10.0
pressure = 1.0
velocity = [1.0, 0.3]
[particles]
per_cell = [4, 4]
[control]
enabled = true
interval = 10
[time]
cfl = 2.0
end = 100.0
max_steps = 1000
"""


def density_profile(sim):
    lm = sim.lm
    rho = transfer.p2g_cell(lm, sim.store, sim.store.mass)[:, 0]
    rho /= lm.cell_volumes[: lm.num_owned]
    i = lm.cell_ijk[:, 0]
    n = lm.ncells[0]
    s = lm.comm.allreduce(np.bincount(i, weights=rho, minlength=n), op=MPI.SUM)
    c = lm.comm.allreduce(np.bincount(i, minlength=n), op=MPI.SUM)
    return s / c


def transition_cells(profile):
    """Cells whose density is between 10 % and 90 % of the jump, per edge of the slab."""
    f = (profile - profile.min()) / (profile.max() - profile.min())
    return ((f > 0.1) & (f < 0.9)).sum() / 2


def test_contact_moves_1000_steps_sharp_and_mass_exact(tmp_path):
    """Uniform flow at 1.04 c_s-units across the periodic box (1000 steps, the slab crosses
    it ~13 times), control every 10 steps: the 10-90 % width stays within 2 cells (measured
    1-2 cells: the b-spline deposit's own width), total mass exact."""
    p = tmp_path / "contact.toml"
    p.write_text(CONTACT)
    sim = simulation.Simulation(scn.load(str(p)))
    m0 = sim.comm.allreduce(sim.store.mass.sum())
    widths = []
    for i in range(1000):
        sim.advance()
        if i % 100 == 99:
            widths.append(transition_cells(density_profile(sim)))
    assert max(widths) <= 2.0, widths
    assert sim.comm.allreduce(sim.store.mass.sum()) == pytest.approx(m0, rel=1e-13)
    sim.destroy()


def test_rayleigh_taylor_density_ratio_100_with_control():
    """Atwood 0.98 (rho 100 over 1), control on: linear growth within 10 % of the profile's
    eigenvalue (measured -0.06 %), no cell below min_per_cell, no negative density or
    energy."""
    s = scn.load("rayleigh_taylor", ["initial.density_heavy=100.0", "initial.density_light=1.0",
                                     "initial.pressure=20.0", "control.enabled=true",
                                     "time.end=3.0"])
    sim = simulation.Simulation(s)
    t, a = diagnostics.mode_history(sim, np.array([4 * np.pi, 0.0]), 1, s.time.end)
    ref = conditions.get("rayleigh_taylor").growth(s.initial.params, conditions.context(s, sim.lm))
    fit = diagnostics.fit_growth(t, a, 0.5, s.time.end)
    assert fit.rate == pytest.approx(ref["rate"], rel=0.10)
    counts = np.bincount(sim.store.cell, minlength=sim.lm.num_owned)
    assert sim.comm.allreduce(int(counts.min()), op=MPI.MIN) >= s.control.min_per_cell
    rho = transfer.p2g_cell(sim.lm, sim.store, sim.store.mass)[:, 0]
    assert np.all(rho > 0) and np.all(sim.store.energy > 0) and np.all(sim.store.mass > 0)
    sim.destroy()
