# # Resistive tearing of a Harris current sheet
#
# The field B_x = B0 tanh(z/a) reverses across a sheet of current J_y = B0 / (a cosh^2(z/a));
# the gas pressure balances its magnetic pressure, p + B^2/2 = (1 + beta) B0^2 / 2, beta = 5.
# In ideal MHD the sheet is stable to a mode of k a = 0.5 along it; with a resistivity eta the
# field lines can break and reconnect in a thin layer at z = 0 and the sheet tears into
# magnetic islands at a rate that falls with the Lundquist number S = a v_A / eta
# (Furth, Killeen & Rosenbluth: gamma ~ S^(-3/5) at small k; S^(-1/2)..S^(-3/5) here).
#
# The scene is flipfem/problems/scenes/tearing.toml (a = B0 = rho = 1, so tau_A = 1; walls at
# |z| = 7.5 / k). The resistive step diffuses B with the conjugate curl pair and returns the
# field energy it removes as Joule heat; `physics.sustain_current` holds the equilibrium
# against its own diffusion (as the linear theory assumes). The fastest resistive eigenmode
# of this very profile (`flipfem.theory.linmhd`, compressible, with these walls) is seeded; its
# B_z Fourier coefficient b_k(t) = sum_p mu_z,p exp(-i k x_p) / sum_p V_p is fitted.
# The tearing layer is a few cells thick: the mass-matrix field transfer carries its field
# change to the particles without the smoothing of plain interpolation.
#
# Run: `python demos/demo_tearing.py` (or under `mpirun -n 2 python -m mpi4py`). The full run
# is S = 1e3 on the scene's mesh (about an hour); with `CI` set, S = 100 on a small box.

import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.problems import conditions
from flipfem.run import diagnostics, simulation

# ## Parameters
CI = bool(os.environ.get("CI"))
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_tearing")
if CI:
    overrides = ["physics.eta=1e-2", "mesh.size=[12.566370614359172, 15.0]",
                 "mesh.origin=[0.0, -7.5]", "mesh.cells=[16, 32]",
                 "mesh.grading_ratio=[1.0, 6.0]", "time.dt=2.0", "time.end=60"]
else:
    overrides = []
scene = scn.load("tearing", overrides)

# ## Linear theory for the initialised sheet
sim = simulation.Simulation(scene)
mode = conditions.get("tearing").growth(scene.initial.params, conditions.context(scene, sim.lm))
sigma = mode["rate"]
t_end = scene.time.end
fit_start = 0.5 * t_end     # after the start-up transient (about 1.5 e-folds)

# ## Main loop: the mode's B_z amplitude after every step
t, amp = diagnostics.mode_history(sim, mode["k"], mode["component"], t_end, quantity="field")
fit = diagnostics.fit_growth(t, amp, fit_start, t_end)
joule = sim.totals()
sim.destroy()

# ## Verification and plot
S = 1.0 / scene.physics.eta
if MPI.COMM_WORLD.rank == 0:
    print(f"tearing, S = {S:g}, k a = 0.5: growth rate {fit.rate:.5f} over "
          f"[{fit.t0:.3g}, {fit.t1:.3g}] (rms residual of ln|b| {fit.residual:.1e}), linear "
          f"theory {sigma:.5f}, error {fit.rate / sigma - 1:+.2%}; div B {joule['divb']:.1e}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(t, amp, "o", ms=3, mfc="none", label=f"flipfem: fitted {fit.rate:.4f}")
    ax.semilogy(t, amp[-1] * np.exp(sigma * (t - t[-1])), "k--",
                label=f"linear theory {sigma:.4f}")
    ax.axvline(fit_start, color="grey", lw=0.5)
    ax.set_xlabel("t / tau_A")
    ax.set_ylabel("|b_k| of B_z")
    ax.set_title(f"Tearing of a Harris sheet, S = {S:g}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{fit.rate:.10f}\n")
assert abs(fit.rate / sigma - 1) < (0.15 if CI else 0.10)
