# # Orszag-Tang vortex: a nonlinear MHD test with shocks
#
# The vortex of Orszag & Tang (1979), in the form most MHD codes run it: the doubly periodic
# box [0, 1]^2, uniform rho = 25/(36 pi) and p = 5/(12 pi) (sound speed 1, gamma = 5/3),
#
#     v = (-sin 2 pi y, sin 2 pi x),   B = B0 (-sin 2 pi y, sin 4 pi x),   B0 = 1/sqrt(4 pi),
#
# a velocity vortex and a field with twice its wavenumber along x. The flow is supersonic
# near its maximum (Mach 1): by t = 0.5 it has steepened into shocks that cross and interact,
# and the density shows the familiar pattern of dense sheets around a central current
# sheet. There is no analytic answer (docs/validation.md, "Nonlinear comparisons"), and
# this is a test where FLIP is not at its best: the implicit Lagrangian grid step has no
# shock capturing; the shocks are held by the grid-scale hourglass viscosity and by the
# smoothing of the particle-grid transfers.
#
# What can be checked is the energy budget. The implicit step with theta = 1/2 conserves
# kinetic + internal + magnetic energy to the solver tolerance on the grid; the total the
# particles carry changes only through the transfers. We record the three energies against
# time and their sum, and plot the final cell density m_c / V_c (a P2G deposit, gathered to
# rank 0). Measured at 64^2 (benchmarks/RESULTS.md, bench_orszag_energy.py): the grid step
# keeps E to 1.7e-14 E_0 over the run; the particles' total falls by 2.53 % of E_0 by t = 0.5
# (4.67 / 3.19 / 2.53 % at 16 / 32 / 64), all of it field energy lost when the moments are
# re-deposited at the moved particles (a numerical resistivity at the current sheets); the
# magnetic energy grows to W/W0 = 1.429.
#
# Run: `python demos/demo_orszag_tang.py` (or under `mpirun -n 2 python -m mpi4py`).
# With `CI` set, 32 x 32 cells to t = 0.25; otherwise the scene's 64 x 64 to t = 0.5.

import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.run import simulation

# ## Parameters
CI = bool(os.environ.get("CI"))
overrides = ["mesh.cells=[32, 32]", "time.end=0.25"] if CI else []
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_orszag_tang")
comm = MPI.COMM_WORLD

# ## Main loop: the particles' energies after every step
sim = simulation.Simulation(scn.load("orszag_tang", overrides))
t_end = sim.scene.time.end
names = ("kinetic", "internal", "magnetic", "total")
t, energy = [0.0], {k: [v] for k, v in sim.totals().items() if k in names}
while sim.t < t_end * (1 - 1e-12):
    sim.advance(dt_max=t_end - sim.t)
    row = sim.totals()
    t.append(sim.t)
    for k in names:
        energy[k].append(row[k])
t = np.array(t)
energy = {k: np.array(v) for k, v in energy.items()}

# ## The final cell density rho_c = sum_p m_p S_c(x_p) / V_c, gathered to rank 0
lm, st = sim.lm, sim.store
n = lm.num_owned
mass = transfer.p2g_cell(lm, st, st.mass[:, None], sim.scene.particles.cell_shape)[:, 0]
rho = mass / lm.cell_volumes[:n]
parts = comm.gather((lm.cell_ijk.copy(), rho), root=0)   # collective: every rank calls it
cells = sim.scene.mesh.cells
steps = sim.step
sim.destroy()

# ## Verification and plot
kept = energy["magnetic"][-1] / energy["magnetic"][0]
drift = energy["total"][-1] / energy["total"][0] - 1
if comm.rank == 0:
    image = np.full(cells, np.nan)
    for ijk, values in parts:
        image[ijk[:, 0], ijk[:, 1]] = values
    print(f"Orszag-Tang {cells[0]} x {cells[1]}, t = {t[-1]:.3g} in {steps} steps: "
          f"kinetic {energy['kinetic'][0]:.5f} -> {energy['kinetic'][-1]:.5f}, magnetic "
          f"{energy['magnetic'][0]:.5f} -> {energy['magnetic'][-1]:.5f} (W/W0 = {kept:.5f}), "
          f"internal {energy['internal'][0]:.5f} -> {energy['internal'][-1]:.5f}; total "
          f"energy change {drift:+.3e}; density {np.nanmin(image):.4f} .. "
          f"{np.nanmax(image):.4f}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.5))
    edges = [np.linspace(0.0, 1.0, c + 1) for c in cells]
    pc = ax.pcolormesh(edges[0], edges[1], image.T, cmap="viridis", shading="flat")
    fig.colorbar(pc, ax=ax, label="density")
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"Orszag-Tang density at t = {t[-1]:.3g}, {cells[0]} x {cells[1]}")
    for k in names:
        bx.plot(t, energy[k], label=k)
    bx.set_xlabel("t")
    bx.set_ylabel("energy")
    bx.set_title(f"energies (total changes by {drift:+.2e})")
    bx.legend()
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{kept:.10f}\n")
assert np.all(np.diff(t) > 0)
assert abs(drift) < 0.05
