# # Field-loop advection: Galilean invariance of FLIP MHD
#
# The test of Gardiner & Stone (2005): a weak magnetic loop, A_z = A0 (R - r) for r < R
# (A0 = 1e-3, R = 0.3), so B = A0 (-y/r, x/r) inside and 0 outside, in a uniform flow
# v = (2, 1) on the doubly periodic box [-1, 1] x [-0.5, 0.5], rho = p = 1 (plasma beta
# 2e6: the field is passive). At t = 2 the loop is back where it started, and the exact
# magnetic energy is unchanged. Eulerian schemes advect B through the mesh and diffuse the
# loop: Athena++ keeps 0.79 of the energy on a 128 x 64 grid (0.898 with its fourth-order
# scheme), and 0.998 when the loop sits still — the difference is the price of the motion.
#
# In FLIP MHD the field is a particle variable: each particle carries a magnetic moment
# mu_p (B times its volume); the grid sees the magnetization M = sum mu_p W / V and the
# solenoidal field B = M - grad phi (lap phi = div M). The scene gives the loop's A_z, so
# the moments start as those whose deposit is the discrete curl of A_z at the vertices
# (`particles.moments = "auto"`): solenoidal before any projection. A uniform flow moves the
# particles without deforming the Lagrangian grid, so the moments do not change: the loop is
# carried, not re-computed.
# We run the loop at rest, at v = (2, 1) and at 5 v, with the same time step.
#
# Run: `python demos/demo_field_loop.py` (or under `mpirun -n 2 python -m mpi4py`).
# With `CI` set the grid is 64 x 32 and dt is doubled.

import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.run import simulation

# ## Parameters
CI = bool(os.environ.get("CI"))
cells, dt = ("[64, 32]", 0.04) if CI else ("[128, 64]", 0.02)
velocities = {"at rest": "[0.0, 0.0]", "v = (2, 1)": "[2.0, 1.0]", "v = (10, 5)": "[10.0, 5.0]"}
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_field_loop")

# ## Main loop: the grid magnetic energy sum V |B|^2 / 2 over time, for each frame
energy = {}
for name, v in velocities.items():
    sim = simulation.Simulation(scn.load("field_loop", [f"mesh.cells={cells}", f"time.dt={dt}",
                                                        f"initial.velocity={v}"]))
    t, w, divb = [0.0], [sim.totals()["magnetic"]], [sim.transfer.divb]
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance()
        row = sim.totals()
        t.append(sim.t)
        w.append(row["magnetic"])
        divb.append(row["divb"])
    energy[name] = (np.array(t), np.array(w) / w[0], max(divb))
    sim.destroy()

# ## Verification and plot
kept = {name: e[1][-1] for name, e in energy.items()}
if MPI.COMM_WORLD.rank == 0:
    for name, (_, w, divb) in energy.items():
        print(f"field loop {name}: magnetic energy kept at t = 2: {w[-1]:.5f} "
              f"(min over the run {w.min():.5f}); max relative div B {divb:.1e}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, (t, w, _) in energy.items():
        ax.plot(t, w, label=f"flipfem {name}: {w[-1]:.4f}")
    ax.axhline(0.79, color="grey", ls=":", label="Athena++ at t = 2 (128x64): 0.79")
    ax.set_ylim(0.75, 1.02)
    ax.set_xlabel("t")
    ax.set_ylabel("magnetic energy / initial")
    ax.set_title(f"Field-loop advection, {cells} cells")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{kept['v = (2, 1)']:.10f}\n")
assert kept["v = (2, 1)"] >= 0.95
assert abs(kept["v = (10, 5)"] / kept["v = (2, 1)"] - 1) < 0.01
assert abs(kept["at rest"] / kept["v = (2, 1)"] - 1) < 0.01
