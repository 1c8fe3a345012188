"""The generic (reference) residual of the implicit step: the terms' own ``cell_force`` /
``nodal_force`` methods (numpy), in the form the solver evaluated before the compiled
residual (:mod:`flipfem.grid.physics.fused`).

The solver falls back to it for steps with a term the fused path does not know; the tests and
benchmarks/bench_residual.py use it as the reference of the compiled residual. The same
equations (module docstrings of :mod:`flipfem.grid.solver` and of the terms); its 3D geometry is
the Gauss-rule one (:func:`flipfem.grid.operators.step_geometry_quadrature`).
"""

from __future__ import annotations

import numpy as np

from flipfem import compat
from flipfem.grid import operators


def local_velocity(step, u_owned: np.ndarray) -> np.ndarray:
    """Owned values -> local (owned + ghost) array, slaves set to their masters."""
    d = step.d
    ua = step._u.x.array.reshape(-1, d)
    ua[: step.n_owned] = u_owned
    if step._pf.active:
        ua[step._pf.slaves] = step._pf.master_values(step._u.x.array, d)
    step._u.x.scatter_forward()
    return ua


def mass_times(step, du: np.ndarray) -> np.ndarray:
    """M du on the owned rows (consistent mass matrix, or the lumped diagonal)."""
    M = step.grid.mass_matrix
    if M is None:
        return step.grid.lumped_mass[: step.n_owned, None] * du
    step._mx.array[:] = du.ravel()
    M.mult(step._mx, step._my)
    return step._my.array.reshape(-1, step.d).copy()


def constrain(step, R: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Wall rows (I - Q) R + Q u, periodic slave rows u_s - u_master (R changed in place)."""
    w, Q = step.wall_dofs, step.wall_q
    if w.size:
        Rw = R[w]
        R[w] = Rw - np.einsum("nij,nj->ni", Q, Rw) + np.einsum("nij,nj->ni", Q, u[w])
    if step._pf.active:
        s = step._pf.slaves
        R[s] = u[s] - step._pf.master_values(np.ascontiguousarray(u).ravel(), step.d)
    return R


def residual(step, u_owned: np.ndarray, geometry=operators.step_geometry_quadrature):
    """R(u) on the owned dofs, shape (n_owned, d), through the terms' methods; sets
    ``step.tangled_here`` (this rank's cells) and ``step.geo`` (collective)."""
    from flipfem.grid.state import Geometry

    d, th, dt = step.d, step.theta, step.dt
    ua = local_velocity(step, u_owned)
    ut = th * ua + (1.0 - th) * step.grid.u0
    dx, v1, abar = geometry(step.grid.x0, step.grid.a0, ut, step.lm.cell_dofs, dt)
    geo = Geometry(dx=dx, v1=v1, abar=abar, dt=dt, utheta=ut)
    step.tangled_here = bool(np.any(geo.v1 <= 0.0))  # this rank's (see fused.FusedResidual)
    fa = step._f.x.array.reshape(-1, d)
    fa[:] = 0.0
    for term in step.terms:
        if hasattr(term, "cell_force"):
            term.cell_force(geo, th, fa)
    step._f.x.scatter_reverse(compat.ADD)
    step._pf.fold(step._f.x.array, d)
    force = fa[: step.n_owned].copy()
    for term in step.terms:
        if hasattr(term, "nodal_force"):
            term.nodal_force(force)
    du = u_owned - step.grid.u0[: step.n_owned]
    R = mass_times(step, du) - dt * force
    R = constrain(step, R, u_owned)
    step.geo = geo
    return R
