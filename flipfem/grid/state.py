"""What the implicit Lagrangian step takes and gives: the grid state at the start of a step
(from the particles), the moved mesh of one residual evaluation, and the step's result. Below
both the solver and the compiled physics kernels, which share them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from flipfem.grid import operators


@dataclass
class GridState:
    """Grid quantities at the start of a step (from the particles, see :mod:`flipfem.run.flip`).

    Attributes:
        mass_matrix: consistent mass matrix (bs = d), or None when lumped.
        lumped_mass: m_v, local Q1 array (owned + ghost), shape (n_local_dofs,).
        u0: vertex velocity u^n, local array, shape (n_local_dofs, d).
        cell_mass: m_c of the owned cells, shape (num_owned,).
        cell_energy: specific internal energy e_c^n of the owned cells.
        x0: vertex positions of the owned cells, shape (num_owned, 2^d, d).
        volume0, a0: V_c and A_cv at x0.
        u0_particles: u^n as deposited, before the wall conditions were applied to it (set
            by :meth:`LagrangianStep.begin`); G2P interpolates u^{n+1} minus this, so that
            the particles' kinetic energy changes by exactly the grid's: the normal velocity
            a wall removes is lost inelastically, as a well-defined amount.
    """

    mass_matrix: PETSc.Mat | None
    lumped_mass: np.ndarray
    u0: np.ndarray
    cell_mass: np.ndarray
    cell_energy: np.ndarray
    x0: np.ndarray
    volume0: np.ndarray
    a0: np.ndarray
    u0_particles: np.ndarray | None = None
    particle_volume: np.ndarray | None = None  # V*_c = sum_p V_p W_c (solver.density)
    shocked: np.ndarray | None = None          # bool per owned cell (flipfem.grid.shocks)
    signal_speed: np.ndarray | None = None     # the sensor's c_c, with ``shocked``
    magnetic_field: np.ndarray | None = None   # B^n of the owned cells (magnetic scenes)
    grad_phi: np.ndarray | None = None         # G phi of the projection B = M - G phi


class Geometry:
    """The moved mesh of one residual evaluation.

    Attributes:
        dx: vertex displacements of the owned cells dt u^theta, (num_owned, 2^d, d).
        v1: cell volumes at x^{n+1}, (num_owned,).
        abar: step-averaged A_cv, (num_owned, 2^d, d).
        dt: the step (u^theta = dx / dt).
        utheta: u^theta, local vertex array (n_local_dofs, d).

    The compiled residual (:mod:`flipfem.grid.physics.fused`) forms neither dx nor Abar: given x0,
    a0, cell_dofs and its :class:`GeometryWork` instead, Abar is computed from utheta into the
    work's buffer on first use and dx = dt u^theta gathered on every use (a new array: the
    step geometry is then held once, not per evaluation). Both are only valid until the next
    evaluation, which reuses utheta's array and the buffer: reading them later raises.
    """

    def __init__(self, dx=None, v1=None, abar=None, dt: float = 0.0, utheta=None, x0=None,
                 a0=None, cell_dofs=None, work=None):
        self._dx, self.v1, self._abar = dx, v1, abar
        self.dt, self.utheta = dt, utheta
        self._x0, self._a0, self._cell_dofs = x0, a0, cell_dofs
        self._work = work
        self._generation = None if work is None else work.generation

    def _current(self) -> None:
        if self._work is not None and self._work.generation != self._generation:
            raise RuntimeError("the geometry of an earlier residual evaluation: its buffers "
                               "hold a later one")

    @property
    def dx(self) -> np.ndarray:
        if self._dx is not None:
            return self._dx
        self._current()
        return self.dt * self.utheta[self._cell_dofs]

    @property
    def abar(self) -> np.ndarray:
        if self._abar is None:
            self._current()
            self._abar = operators.step_abar(self._x0, self.utheta, self._cell_dofs, self.dt,
                                             self._work.abar)
        self._current()
        return self._abar


class GeometryWork:
    """The Abar buffer (n_cells, 2^d, d) that the lazy :class:`Geometry` of each residual
    evaluation fills, and the evaluation count that marks which geometry it holds."""

    def __init__(self, n_cells: int, d: int):
        self.abar = np.empty((n_cells, 2**d, d))
        self.generation = 0


@dataclass
class StepResult:
    converged: bool
    reason: int
    snes_iterations: int
    krylov_iterations: int
    u1: np.ndarray          # u^{n+1}, local array (owned + ghost), (n_local_dofs, d)
    utheta: np.ndarray      # u^theta, local array
    cell_energy: np.ndarray  # e_c^{n+1} of the owned cells (hydro scenes)
    residual_norm: float
    volume1: np.ndarray | None = None          # V_c^{n+1}
    magnetic_field: np.ndarray | None = None   # B^{n+1} of the owned cells (magnetic scenes)
    gradient_map: np.ndarray | None = None     # F^{-T} per cell: how grad phi is carried
