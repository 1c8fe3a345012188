# # Rayleigh-Taylor instability with implicit FLIP
#
# Heavy fluid (rho = 2) rests on light fluid (rho = 1) in a gravity field g = 0.1 pointing
# down; the interface is a tanh profile of half-width delta = 0.02,
#
#     rho(z) = 1.5 + 0.5 tanh(z / delta),   dp/dz = -rho g,   p(0) = 2.5,   gamma = 1.4,
#
# on x in [-0.25, 0.25] (periodic) and z in [-0.75, 0.75] (walls). A perturbation
# ~ exp(i k x + sigma t) with k = 4 pi grows at the rate sigma of the linearised
# compressible Euler equations for *this* profile, which `flipfem.theory.linmhd` computes by
# Chebyshev collocation: sigma = 0.5843 (the sharp-interface value sqrt(A k g) = 0.6472 is
# lowered by the finite width). The scene seeds that eigenmode, so the measured amplitude
# should grow at sigma from the start.
#
# The particles carry mass, velocity and internal energy; each step deposits them on the
# grid (consistent mass matrix, quadratic b-splines for cell quantities), solves the
# implicit Lagrangian step with a Jacobian-free Newton-Krylov method, and interpolates the
# changes back (FLIP). The scene is `flipfem/problems/scenes/rayleigh_taylor.toml`.
#
# Run: `python demos/demo_rayleigh_taylor.py` (or under `mpirun -n 2 python -m mpi4py`).
# With the environment variable `CI` set the run is shortened.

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
cells = "[16, 48]" if CI else "[32, 96]"
t_end = 3.0 if CI else 4.5
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_rayleigh_taylor")

# ## The scene and the simulation
scene = scn.load("rayleigh_taylor", [f"mesh.cells={cells}", f"time.end={t_end}"])
sim = simulation.Simulation(scene)

# ## The reference: the eigenvalue of the initialised profile
delta = scene.initial.params["width"]


def rho(z):
    return 1.5 + 0.5 * np.tanh(z / delta)


zf = np.linspace(0.0, 0.75, 20001)
p_top = 2.5 - 0.1 * np.trapz(rho(zf), zf)
mode = eigenmode.fastest(4 * np.pi, 0.75, rho, np.zeros_like, np.zeros_like, g=0.1,
                         gamma=1.4, p_top=p_top, N=120, map_c=3.0)
sigma = mode.sigma.real

# ## Main loop: the projected amplitude of v_z in the mode k
k = np.array([4 * np.pi, 0.0])
t, amp = diagnostics.mode_history(sim, k, 1, t_end)
fit = diagnostics.fit_growth(t, amp, 1.0, t_end)
error = fit.rate / sigma - 1.0

# ## Verification and plot
if MPI.COMM_WORLD.rank == 0:
    print(f"Rayleigh-Taylor {scene.mesh.cells}: growth rate {fit.rate:.4f} (fit over "
          f"[{fit.t0:.2f}, {fit.t1:.2f}], residual {fit.residual:.1e}), linear theory "
          f"{sigma:.4f}, error {error:+.2%}; {sim.step} steps")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(t, amp, "o", ms=3, label="flipfem, |a_k| of v_z")
    ax.semilogy(t, amp[0] * np.exp(sigma * t), "k--", label=f"linear theory, sigma = {sigma:.4f}")
    ax.set_xlabel("t")
    ax.set_ylabel("mode amplitude")
    ax.set_title(f"Rayleigh-Taylor, {scene.mesh.cells[0]}x{scene.mesh.cells[1]} cells: "
                 f"{error:+.2%}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{fit.rate:.10f}\n")
sim.destroy()
assert abs(error) < 0.05, f"growth rate off by {error:+.2%}"
