# # Linear Alfven wave oblique to the mesh (the Athena++ linear-wave test)
#
# Ideal MHD linearised about a uniform state at rest, rho = 1, p = 1/gamma (gamma = 5/3,
# sound speed 1), B0 = (1, sqrt 2, 0.5) along (k, e_perp1, e_perp2), has for a wave along k
# the transverse, incompressible Alfven mode
#
#     du = A n cos(k.x - omega t),   dB = -(B_par / c_A) du,   drho = dp = 0,
#     n = e_par x B0_perp / |B0_perp| = (0, -0.5, sqrt 2) / 1.5,   omega = c_A |k|,
#     c_A = B_par / sqrt(rho) = 1,
#
# a shear of the field lines restored by their tension alone. Its velocity and field are
# mostly out of the plane of k and B0_perp1, so the wave needs three components: we run it on
# a 3D box that is one cell thick and periodic in z (2.5D), with k = 2 pi (1/2, 1, 0) at
# 63.4 degrees to x in a 2 x 1 box (wavelength 2/sqrt 5). The exact solution is a rigid
# translation along k at speed 1, in both directions, with no damping.
#
# The measured quantity is the projected Fourier coefficient of the particles' velocity,
#
#     a(t) = sum_p m_p (u_p . n) exp(-i k . x_p) / sum_p m_p = (A / 2) exp(-i omega t),
#
# whose unwrapped phase, fitted by least squares against t, gives omega and so the phase
# speed; ln|a| gives the damping. FLIP carries the field on the particles (moments
# mu_p = B V_p); the implicit grid step with theta = 1/2 conserves energy, so the only losses
# are the transfers' smoothing and the hourglass viscosity.
#
# Run: `python demos/demo_alfven_wave.py` (or under `mpirun -n 2 python -m mpi4py`).
# With `CI` set the grid is 24 x 12 x 1 (10.7 cells per wavelength) for one period; otherwise
# 48 x 24 x 1 (21.5 cells per wavelength) for two periods.

import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.problems import conditions
from flipfem.run import simulation, waves

# ## Parameters
CI = bool(os.environ.get("CI"))
n, periods = (12, 1.0) if CI else (24, 2.0)
steps_per_period = 2 * n     # fast-wave Courant number 2 dt / h = 0.89
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_alfven_wave")

# ## Main loop: the right- and the left-going wave
runs = {}
for direction in ("right", "left"):
    sc = scn.load("alfven_wave", [*waves.box("alfven", n, "2.5d", steps_per_period),
                                  f"initial.direction={direction}"])
    sim = simulation.Simulation(sc)
    wave = conditions.linear_wave("alfven", sc.initial.params, conditions.context(sc, sim.lm))
    runs[direction] = (wave, waves.measure(sim, "alfven", t_end=periods * wave.period))
    sim.destroy()

# ## Verification and plot
wave, m = runs["right"]
left = runs["left"][1]
if MPI.COMM_WORLD.rank == 0:
    for direction, (_, r) in runs.items():
        print(f"Alfven wave, {direction}-going, {r.cells_per_wavelength:.1f} cells per "
              f"wavelength, {r.steps} steps: phase speed {r.speed:+.5f} (exact "
              f"{r.speed_exact:+.0f}, error {r.speed_error:+.3%}), amplitude loss per period "
              f"{r.loss_per_period:.3%}")
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6, 6), sharex=True)
    tt = np.linspace(0.0, m.times[-1], 400)
    for direction, (w, r) in runs.items():
        z = r.coefficients / r.coefficients[0]
        style = {"marker": "o", "ms": 6, "mfc": "none"} if direction == "right" else \
            {"marker": "x", "ms": 4}
        ax.plot(r.times / w.period, z.real, ls="none", **style,
                label=f"{direction}-going: c = {r.speed:+.4f}")
        bx.plot(r.times / w.period, np.abs(z), label=f"{direction}-going: loss "
                f"{r.loss_per_period:.2%} per period")
    ax.plot(tt / wave.period, np.cos(wave.omega * tt), "k-", lw=0.8,
            label="exact cos(omega t), c = 1")
    ax.set_ylabel("Re a(t) / a(0)")
    ax.set_ylim(-1.55, 1.1)
    ax.legend(loc="lower center", ncol=3, fontsize=7)
    ax.set_title(f"Alfven wave at 63.4 deg, 2.5D, {m.cells_per_wavelength:.1f} cells/wavelength")
    bx.axhline(1.0, color="k", lw=0.8)
    bx.set_xlabel("t / period")
    bx.set_ylabel("|a(t)| / |a(0)|")
    bx.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "growth.png", dpi=120)
    (out / "result.txt").write_text(f"{m.speed:.10f}\n")
# measured -2.93 % at 10.7 cells per wavelength (CI) and -0.75 % at 21.5 (loss 3.2 % and 0.43 %
# per period); bench_waves.py: second order
assert abs(m.speed_error) < (0.05 if CI else 0.02)
assert abs(left.speed_error - m.speed_error) < 1e-6
