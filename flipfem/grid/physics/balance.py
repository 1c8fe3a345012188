"""The discrete equilibrium of the initial state (``solver.well_balanced``): the step's force
less the force that the first step's grid state exerts at rest,

    F_v(u) -> F_v(u) - F_v^eq,    F_v^eq = F_v(0) of the initial equilibrium's grid state,

so that R(u) = M (u - u^n) - dt (F(u^theta) - F^eq). F(0) is the net vertex force with the
mesh at rest, sum_c p_c A_cv + m_v g + the magnetic stress (the hourglass and the artificial
viscosity vanish at rest); it does not depend on dt. An equilibrium that the continuous
equations hold, the hydrostatic layer of Rayleigh-Taylor or a magnetostatic one, is an exact
discrete equilibrium only where the cells' pressure sums and the vertex masses balance
exactly, on parallelogram cells nearly: on a 16 x 48 box the unseeded Rayleigh-Taylor layer
reached max |u| = 4.5e-5 by t = 0.5, on the sine map (distortion 0.45) 3.2e-4, on the jittered
mesh (0.1) 2.3e-3, against a seed of 1e-3. With F^eq subtracted the layer stays at rest to
round-off: the reference-state subtraction of atmospheric models (-grad (p - p_ref) -
(rho - rho_ref) g, the reference hydrostatic), with the discrete reference the initial state
itself.

The equilibrium is the initial condition without its seed (``initial.amplitude = 0`` where
the condition has one), seeded on the run's particles' positions
(:meth:`flipfem.run.simulation.Simulation._measure_equilibrium`): the seed is not balanced
away (the Rayleigh-Taylor eigenfunction perturbs density and pressure too; balancing the
seeded state's F(0) slowed its growth by 12 %). F^eq is a fixed forcing of the size of the
discretization error: it does work F^eq . u dt that the cells' energy does not supply (total
energy is conserved to that, not to the solver tolerance), and it stays where it was while
the flow departs from the equilibrium, an error of the order the discretization made anyway.

F^eq is measured once, when a run starts, and carried by checkpoints (``balance_force``).
With it, the particle shifting (``particles.shift``) takes the first step's coverage as its
target (:meth:`flipfem.run.flip.Transfer.even_out`): on non-affine cells the seeded coverage
is not uniform, and shifting it towards uniform resampled the layer (jittered mesh, balanced:
|u| = 2.6e-3 by t = 0.5; with the target, round-off).
"""

from __future__ import annotations

import dataclasses

import numpy as np


class Balance:
    """The ``well_balanced`` correction: a nodal force -F^eq (module docstring)."""

    name = "balance"

    def __init__(self, scene, lm):
        self.d = lm.dim
        #: F^eq on the owned vertex dofs, (n_owned, d), or None before the first step
        self.f = None

    def begin(self, grid) -> None:
        """Nothing per step: F^eq is fixed."""

    def nodal_force(self, out: np.ndarray) -> None:
        """Subtract F^eq from the assembled owned vertex forces ``out``."""
        if self.f is not None:
            out -= self.f

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """F^eq does not depend on u: no preconditioner block."""

    def measure(self, step, grid) -> None:
        """Set F^eq = F(0) of ``grid`` (collective): the residual at u = u^n = 0 with dt = 1 is
        R(0) = -F(0), its wall rows (I - Q) F(0) and its periodic slave rows 0, which is what
        the constrained rows then need. The step is begun again with ``grid`` afterwards by
        the caller."""
        rest = dataclasses.replace(grid, u0=np.zeros_like(grid.u0), u0_particles=None)
        self.f = None
        saved_dt = getattr(step, "dt", None)
        step.begin(rest)
        step.dt = 1.0
        R = step.residual(np.zeros((step.n_owned, self.d)))
        step.dt = saved_dt
        self.f = -np.asarray(R, dtype=np.float64).reshape(step.n_owned, self.d)
