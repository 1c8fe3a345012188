# # Kelvin-Helmholtz instability, and the Galilean invariance of FLIP
#
# A tanh shear layer U(z) = (V0/2) tanh(z/a), V0 = 1, a = 0.05, of uniform density in a
# box periodic along the flow (one wavelength of the fastest mode, k a = 0.4446) with walls
# at |z| = 10 a, sonic Mach number V0/c_s = 0.5. Linear theory for this profile in this box
# (`flipfem.theory.linmhd`) gives the growth rate sigma = 1.767 V0/a-units; the eigenmode is seeded.
#
# A Lagrangian particle method is Galilean invariant: the same layer moving with a uniform
# boost of 5 V0 (the fluid crosses the periodic box 18 times during the run) must grow at
# the same rate. An Eulerian code advects the layer through the mesh and loses accuracy
# with the boost; here the particles carry the flow and the grid is rebuilt every step.
#
# Run: `python demos/demo_kelvin_helmholtz.py` (or under `mpirun -n 2 python -m mpi4py`).
# With `CI` set, the boosted run is shortened.

import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.run import diagnostics, simulation
from flipfem.theory import eigenmode

# ## Parameters
CI = bool(os.environ.get("CI"))
boosts = (0.0, 5.0)
t_end = 2.0 if CI else 2.5
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_kelvin_helmholtz")

# ## Linear theory for the initialised profile
base = scn.load("kelvin_helmholtz")
p = base.initial.params
L = base.mesh.size[0]
k = 2 * np.pi / L
mode = eigenmode.fastest(k, 0.5, lambda z: np.full_like(z, p["density"]),
                         lambda z: 0.5 * p["shear_speed"] * np.tanh(z / p["width"]),
                         np.zeros_like, gamma=base.physics.gamma, p_top=p["pressure"], N=96,
                         map_c=3.0)
sigma = mode.sigma.real

# ## Main loop: one run per frame velocity
histories, rates = {}, {}
for boost in boosts:
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [f"initial.boost={boost}",
                                                              f"time.end={t_end}"]))
    t, amp = diagnostics.mode_history(sim, np.array([k, 0.0]), 1, t_end)
    histories[boost] = (t, amp)
    rates[boost] = diagnostics.fit_growth(t, amp, 0.25, t_end).rate
    sim.destroy()

# ## Verification and plot
if MPI.COMM_WORLD.rank == 0:
    for boost, rate in rates.items():
        print(f"Kelvin-Helmholtz boost {boost:g} V0: growth rate {rate:.5f}, linear theory "
              f"{sigma:.5f}, error {rate / sigma - 1:+.3%}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (boost, (t, amp)), marker in zip(histories.items(), "os", strict=False):
        ax.semilogy(t, amp, marker, ms=3, mfc="none", label=f"boost {boost:g} V0: "
                    f"{rates[boost]:.4f}")
    t, amp = histories[boosts[0]]
    ax.semilogy(t, amp[0] * np.exp(sigma * t), "k--", label=f"linear theory {sigma:.4f}")
    ax.set_xlabel("t")
    ax.set_ylabel("|a_k| of v_z")
    ax.set_title("Kelvin-Helmholtz: growth in a boosted frame")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{rates[0.0]:.10f}\n")
assert abs(rates[0.0] / sigma - 1) < 0.05
assert abs(rates[5.0] / rates[0.0] - 1) < 0.02
