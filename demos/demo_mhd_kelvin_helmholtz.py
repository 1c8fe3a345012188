# # MHD Kelvin-Helmholtz instability with a sub-critical field along the flow
#
# flipfem's default scene (flipfem/problems/scenes/default.toml): the tanh shear layer
# U(z) = (V0/2) tanh(z/a), V0 = 1, a = 0.05, of uniform density rho = 1 and pressure
# p = 2.4 (sonic Mach number 0.5), in a box periodic along the flow (one wavelength of
# k a = 0.4446) with conducting walls at |z| = 10 a, threaded by a uniform field B_x = 0.2
# along the flow: Alfven Mach number V0 / v_A = 5. The field's tension resists the bending
# of the layer: the layer is stable for V0 <= 2 v_A (Chandrasekhar's vortex-sheet limit),
# and below that the growth rate is reduced from the hydrodynamic one.
#
# Linear theory for this profile in this box (the eigenvalue problem of `flipfem.theory.linmhd`,
# returned by the initial condition's growth()) gives the rate sigma; its fastest eigenmode
# is seeded at amplitude 1e-4. We measure the projected Fourier coefficient of the particles'
# vertical velocity,
#
#     a(t) = sum_p m_p u_z,p exp(-i k x_p) / sum_p m_p,
#
# and fit ln|a| against t over [0.25, t_end] (the protocol of docs/validation.md). The field
# is a particle variable (moments mu_p = B V_p), projected to a solenoidal B every step.
#
# Run: `python demos/demo_mhd_kelvin_helmholtz.py` (or under `mpirun -n 2 python -m mpi4py`).
# With `CI` set the run stops at t = 1.0 instead of 2.5.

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
fit_start = 0.25
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_mhd_kelvin_helmholtz")

# ## Linear theory for the initialised profile, with the field and without it
# (the linear phase only: the scene itself runs on to t = 8.5, through the roll-up)
sim = simulation.Simulation(scn.load("default", ["time.end=2.5"]))
t_end = 1.0 if CI else sim.scene.time.end
params = sim.scene.initial.params
ic = conditions.get(sim.scene.initial.kind)
ctx = conditions.context(sim.scene, sim.lm)
mode = ic.growth(params, ctx)
sigma = mode["rate"]
sigma_hydro = ic.growth({**params, "field": 0.0}, ctx)["rate"]

# ## Main loop: the mode's amplitude after every step
t, amp = diagnostics.mode_history(sim, mode["k"], mode["component"], t_end,
                                  quantity=mode.get("quantity", "velocity"))
fit = diagnostics.fit_growth(t, amp, fit_start, t_end)
sim.destroy()

# ## Verification and plot
if MPI.COMM_WORLD.rank == 0:
    print(f"MHD Kelvin-Helmholtz (B_x = {params['field']:g}, Alfven Mach "
          f"{params['shear_speed'] * np.sqrt(params['density']) / params['field']:g}):"
          f" growth rate {fit.rate:.5f} over [{fit.t0:.3g}, {fit.t1:.3g}] ({fit.points} points,"
          f" rms residual of ln|a| {fit.residual:.1e}), linear theory {sigma:.5f}, error "
          f"{fit.rate / sigma - 1:+.3%}; without the field linear theory gives "
          f"{sigma_hydro:.5f}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(t, amp, "o", ms=3, mfc="none", label=f"flipfem: fitted {fit.rate:.4f}")
    ax.semilogy(t, amp[0] * np.exp(sigma * t), "k--", label=f"linear theory {sigma:.4f}")
    ax.semilogy(t, amp[0] * np.exp(sigma_hydro * t), "k:",
                label=f"linear theory, B = 0: {sigma_hydro:.4f}")
    ax.axvline(fit_start, color="grey", lw=0.5)
    ax.set_xlabel("t")
    ax.set_ylabel("|a_k| of v_z")
    ax.set_title(f"MHD Kelvin-Helmholtz, B_x = {params['field']:g} along the flow")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{fit.rate:.10f}\n")
assert sigma < sigma_hydro
assert abs(fit.rate / sigma - 1) < 0.05
