"""The discrete equilibrium of the initial state (``solver.well_balanced``): the step's force
and volume change less those of the initial condition's equilibrium,

    F_v(u) -> F_v(u) - F_v^eq,    V_c^{n+1} -> V_c^{n+1} - dV_c^eq,

so that R(u) = M (u - u^n) - dt (F(u^theta) - F^eq), and the pressure, the internal energy,
the frozen-in field and the particles' volumes see the cells' volume change less the
equilibrium's own. F^eq and dV^eq are those of the equilibrium's grid state moving with its
own velocity u^eq for a step of dt: at rest (dV^eq = 0) F^eq = F(0), the net vertex force
sum_c p_c A_cv + m_v g + the magnetic stress, independent of dt; for a steady flow (a shear
layer) F^eq = -R^eq(u^eq) / dt and dV^eq = V(x^n + dt u^eq) - V^n, measured again whenever dt
changes.

Why. An equilibrium of the continuous equations is an exact discrete one only where the
discretization holds it exactly, on parallelogram cells nearly:
- the hydrostatic layer of Rayleigh-Taylor, unseeded, reached max |u| = 4.5e-5 by t = 0.5 on
  a 16 x 48 box, 3.2e-4 on the sine map (distortion 0.45), 2.3e-3 on the jittered mesh
  (0.1), against a seed of 1e-3 (the cells' pressure sums against the vertex masses); with
  F^eq, round-off on all three;
- the tanh shear layer of Kelvin-Helmholtz (16 x 32, sine map 0.45): the Q1 velocity of
  U(y) e_x changes the volumes of non-affine cells, and the unseeded run grew the seeded
  k-mode to |a| = 7.9e-5 by t = 0.5; with F^eq alone the first step is exact but the
  volume changes accumulate in the particles' volumes and energies (back to 8.4e-4 in
  v_y by step 5); with dV^eq too, |a| = 8.2e-7. The seeded fit, +40 % off the eigenvalue
  without, comes out +5.1 %.
This is the reference-state subtraction of atmospheric models (-grad (p - p_ref) - (rho -
rho_ref) g), with the discrete reference the initial equilibrium itself.

The equilibrium is the initial condition without its seed (``initial.amplitude = 0`` where
the condition has one), seeded on the run's particles' positions
(:meth:`flipfem.run.simulation.Simulation._measure_equilibrium`): the seed is not balanced
away (the Rayleigh-Taylor eigenfunction perturbs density and pressure too; balancing the
seeded state's F(0) slowed its growth by 12 %). With it the particle shifting
(``particles.shift``) aims at the equilibrium's seeded coverage instead of a uniform one
(:meth:`flipfem.run.flip.Transfer.even_out`): on non-affine cells the seeded coverage is not
uniform, and shifting it towards uniform resampled the layer (jittered mesh, balanced:
|u| = 2.6e-3 by t = 0.5; with the target, round-off). A continued run measures all of it from
its scene again.

The cost of it. F^eq does work F^eq . u dt and dV^eq takes p dV^eq from no cell's energy: the
total energy is kept to those (the size of the discretization error), not to the solver
tolerance: the seeded KH run on the sine map drifts +6.1e-7 of E0 by t = 2.5 (3.1e-13 without
the balance; the box 1.7e-16). Both stay fixed on the mesh as the flow departs from the
equilibrium: an error of the order the discretization made anyway, but not zero. A step retried
at dt/2 uses the figures of the dt they were measured for. dV^eq enters the compiled residual
(:mod:`flipfem.grid.physics.fused`) only, not the terms' own methods.
"""

from __future__ import annotations

import dataclasses

import numpy as np


class Balance:
    """The ``well_balanced`` correction: a nodal force -F^eq and a volume change -dV^eq
    (module docstring)."""

    name = "balance"

    def __init__(self, scene, lm):
        self.d = lm.dim
        self.cell_dofs = lm.cell_dofs
        #: F^eq on the owned vertex dofs, (n_owned, d), or None before it is measured
        self.f = None
        #: dV^eq per owned cell for a steady equilibrium flow, else None
        self.dveq = None
        #: the dt F^eq and dV^eq were measured for (None: at rest, any dt)
        self.dt = None

    def begin(self, grid) -> None:
        """Nothing per step: F^eq is fixed."""

    def nodal_force(self, out: np.ndarray) -> None:
        """Subtract F^eq from the assembled owned vertex forces ``out``."""
        if self.f is not None:
            out -= self.f

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """F^eq does not depend on u: no preconditioner block."""

    def measure(self, step, grid, dt: float | None = None) -> None:
        """Set F^eq from the equilibrium's grid state ``grid`` (collective); given ``dt``
        (an equilibrium that flows: the caller tells), also dV^eq at ``dt``. The residual at
        u = u^n = u^eq is R = -dt F^eq, its wall rows (I - Q) F^eq and its periodic slave rows
        0, what the constrained rows then need; at rest it is taken with dt = 1. The caller
        begins the step with its own grid afterwards."""
        from flipfem.grid import operators

        moving = dt is not None     # the caller passes dt for an equilibrium that flows
        eq = dataclasses.replace(grid, u0=grid.u0.copy() if moving else np.zeros_like(grid.u0),
                                 u0_particles=None)
        self.f = self.dveq = None
        saved_dt = getattr(step, "dt", None)
        step.begin(eq)        # the wall conditions on u^eq, as a run's u^n gets them
        step.dt = dt if moving else 1.0
        if moving:
            _, v1, _ = operators.step_geometry(eq.x0, eq.a0, eq.u0, self.cell_dofs, dt)
            self.dveq = v1 - eq.volume0
        R = step.residual(eq.u0[: step.n_owned].copy())
        self.f = -np.asarray(R, dtype=np.float64).reshape(step.n_owned, self.d) / step.dt
        self.dt = dt if moving else None
        step.dt = saved_dt
