"""Resistivity: the diffusion of the magnetic field by -curl(eta J), and its Joule heat.

After the ideal Lagrangian step has carried the field to B* on the moved mesh x^{n+1}, the
resistive part of Faraday's law is integrated on that mesh with the curl pair of
:mod:`flipfem.grid.operators` (cell B -> vertex J, vertex E -> cell dB/dt, adjoint):

    J_v = (C B)_v / V_v,     E_v = eta P_v (J_v - J0_v),     B^{n+1} = B* - dt curl_c(E^theta),

with E^theta from B^theta = theta B^{n+1} + (1 - theta) B* (an implicit, theta-centred step:
one symmetric positive definite solve by CG, matrix-free), V_v = sum_c V_c / 2^d the vertex
volume, and P_v the perfectly conducting wall condition n x E = 0 (no tangential E at wall
vertices: in 2D, E = E_z vanishes there; in 3D only its normal part remains on a face, and E = 0
at edge and corner vertices, where every direction is tangential to one of the walls). Then
curl_c(E) . n = 0 on the walls: the conjugate divergence of the increment vanishes at the wall
vertices too (measured 1e-16 relative on a uniform box with walls along y and z,
tests/test_helicity.py), so the increment keeps B . n = 0. The field energy
W = sum_c V_c |B_c|^2 / 2 then changes by exactly

    W^{n+1} - W* = -dt sum_v V_v E_v^theta . J_v^theta      (at theta = 1/2),

and that work is the Joule heat given to the cells (vertex heat shared with weights
V_c / (2^d V_v)): kinetic + internal + magnetic energy stay conserved to the CG tolerance.
J0 = 0 unless ``physics.sustain_current``: then J0 is the current of the first step's field
averaged over each logical layer of the last direction (the sheet's equilibrium current, without
the perturbation seeded along it), so the applied field E0 = eta J0 holds the initial
equilibrium against its own diffusion (the standard tearing set-up; the heat is then E . J,
not eta |J|^2).

The increment curl_c(E) is solenoidal in the conjugate sense on parallelogram cells; the next
step's projection B = M - grad phi removes what a distorted cell leaves.
"""

from __future__ import annotations

import numpy as np
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from flipfem.grid import operators


class Resistive:
    """The ``resistive`` term (needs ``magnetic``): applied once per step, after the solve."""

    name = "resistive"

    def __init__(self, scene, lm):
        self.lm = lm
        self.comm = lm.comm
        self.d = lm.dim
        self.eta = scene.physics.eta
        self.theta = scene.solver.theta
        self.sustain = scene.physics.sustain_current
        self.rtol = 1e-12
        self.nc = operators.curl_components(self.d)
        space = lm.Q1 if self.nc == 1 else lm.vector_space("Q1", self.nc)
        self._j = fem.Function(space)
        self._vv = fem.Function(lm.Q1)
        self.n_owned_dofs = lm.Q1.dofmap.index_map.size_local
        # owned, non-slave vertices: each vertex counted once in global sums
        once = np.ones(self.n_owned_dofs, bool)
        if lm.periodic_fold.active:
            once[lm.periodic_fold.slaves] = False
        self._once = once
        wd, Q = lm.wall_constraints
        self._wall = wd
        if self.d == 2:
            self._wall_keep = np.zeros((wd.size, 1, 1))       # E_z is tangential to any wall
        else:
            # keep the normal part of E on a face; an edge or corner vertex (two or three
            # normals) has no direction normal to all its walls, and E = 0 there (keeping the
            # span of its normals left n x E != 0 on each face and curl E . n != 0 on the
            # walls next to the edge: relative div B 4e-2 from one random E)
            keep = Q.copy()
            keep[np.trace(Q, axis1=1, axis2=2) > 1.5] = 0.0
            self._wall_keep = keep
        self.J0 = None
        self.heat = None
        self.joule = 0.0          # global Joule heat of the last step
        self.helicity_source = 0.0  # 3D: the last step's -2 dt int E . B (see finish)
        self.iterations = 0
        n = lm.num_owned * self.d
        self._x = PETSc.Vec().createMPI((n, None), comm=self.comm)
        self._b = self._x.duplicate()
        self._mat = PETSc.Mat().createPython(((n, None), (n, None)), _Operator(self),
                                             comm=self.comm)
        self._mat.setUp()
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix("flipfem_resistive_")
        ksp.setOperators(self._mat)
        ksp.setType("cg")
        ksp.getPC().setType("none")
        ksp.setTolerances(rtol=self.rtol, atol=1e-300, max_it=2000)
        ksp.setFromOptions()
        self.ksp = ksp

    def begin(self, grid) -> None:
        self.m = grid.cell_mass

    # -- the curl pair on the moved mesh ----------------------------------------------------
    def _set_mesh(self, x1: np.ndarray) -> None:
        lm = self.lm
        self.V1, self.A1 = operators.volume_gradients(x1)
        vv = self._vv.x.array
        vv[:] = np.bincount(lm.cell_dofs.ravel(), weights=np.repeat(self.V1 / 2**self.d, 2**self.d),
                            minlength=vv.size)
        self.vertex_volume = lm.complete_vertex_sums(self._vv, 1).copy()

    def current(self, B: np.ndarray) -> np.ndarray:
        """J_v = (C B)_v / V_v at every local vertex (owned + ghost), shape (n_dofs, nc)."""
        j = self._j.x.array.reshape(-1, self.nc)
        j[:] = 0.0
        operators.vertex_curl(self.A1, B, self.lm.cell_dofs, j)
        self.lm.complete_vertex_sums(self._j, self.nc)
        j /= self.vertex_volume[:, None]
        return j.copy()

    def electric_field(self, J: np.ndarray) -> np.ndarray:
        """E_v = eta P_v J_v on the local vertices (walls conducting), forward-scattered."""
        E = self._j.x.array.reshape(-1, self.nc)
        E[:] = self.eta * J
        if self._wall.size:
            E[self._wall] = np.einsum("nij,nj->ni", self._wall_keep, E[self._wall])
        self._j.x.scatter_forward()
        return E.copy()

    def apply_k(self, B: np.ndarray) -> np.ndarray:
        """K B = curl_c(eta P J(B)): the (linear) resistive operator."""
        return operators.cell_curl(self.A1, self.V1, self.electric_field(self.current(B)),
                                   self.lm.cell_dofs)

    def layer_average(self, J: np.ndarray) -> np.ndarray:
        """J averaged over the vertices of each logical layer of the last direction (the
        layer of a sheet): the equilibrium's current without a perturbation seeded along
        the sheet (collective)."""
        lm = self.lm
        nz = lm.ncells[-1] + 1
        vdims = tuple(n + 1 for n in lm.ncells)
        layer = np.unravel_index(lm.dof_logical, vdims)[-1]
        own = np.zeros(J.shape[0], bool)
        own[: self.n_owned_dofs] = self._once
        sums = np.zeros((nz, self.nc + 1))
        np.add.at(sums, layer[own], np.column_stack([J[own], np.ones(own.sum())]))
        tot = np.empty_like(sums)
        self.comm.Allreduce(sums, tot, op=MPI.SUM)
        mean = tot[:, :-1] / np.maximum(tot[:, -1:], 1.0)
        return mean[layer]

    # -- the step ---------------------------------------------------------------------------
    def finish(self, geo, terms) -> None:
        """Diffuse the magnetic term's B^{n+1} over the step and record the Joule heat."""
        mag = next(t for t in terms if t.name == "magnetic")
        x1 = mag.x0 + geo.dx
        self._set_mesh(x1)
        dt, th = geo.dt, self.theta
        Bs = mag.B1
        if self.sustain and self.J0 is None:
            self.J0 = self.layer_average(self.current(Bs))
        # (V + th dt V K) B1 = V (B* - (1 - th) dt K B*) + dt V curl_c(eta J0)
        rhs = Bs - (1.0 - th) * dt * self.apply_k(Bs)
        if self.J0 is not None:
            rhs = rhs + dt * operators.cell_curl(self.A1, self.V1, self.electric_field(self.J0),
                                                 self.lm.cell_dofs)
        self._dt = dt
        self._b.getArray()[:] = (self.V1[:, None] * rhs).ravel()
        self._x.getArray()[:] = Bs.ravel()
        self.ksp.solve(self._b, self._x)
        if self.ksp.getConvergedReason() <= 0:
            raise RuntimeError(f"resistive solve failed: KSP reason "
                               f"{self.ksp.getConvergedReason()}")
        self.iterations = self.ksp.getIterationNumber()
        B1 = self._x.getArray(readonly=True).reshape(-1, self.d).copy()
        # Joule heat: dt E^theta . J^theta per vertex volume, shared among the vertex's cells
        Jt = self.current(th * B1 + (1.0 - th) * Bs)
        Et = self.electric_field(Jt if self.J0 is None else Jt - self.J0)
        q = dt * np.sum(Et * Jt, axis=1)                  # per unit volume, at vertices
        self.joule = self.comm.allreduce(
            float(np.sum((q * self.vertex_volume)[: self.n_owned_dofs][self._once])), op=MPI.SUM)
        cell_heat = self.V1 / 2**self.d * q[self.lm.cell_dofs].sum(axis=1)
        self.heat = np.where(self.m > 0, cell_heat / np.where(self.m > 0, self.m, 1.0), 0.0)
        if self.d == 3:
            # the resistive change of the magnetic helicity, -2 dt int E . B at theta:
            # -2 dt sum_c V_c B^theta_c . (Pi E^theta)_c (the pairing of flipfem.field.helicity,
            # where it is the exact discrete change on uniform grids)
            Bt = th * B1 + (1.0 - th) * Bs
            self.helicity_source = -2.0 * dt * self.comm.allreduce(
                operators.cell_vertex_dot(self.V1, Bt, Et, self.lm.cell_dofs), op=MPI.SUM)
        self.magnetic_loss = self.comm.allreduce(
            0.5 * float(np.sum(self.V1 * (np.sum(Bs**2, axis=1) - np.sum(B1**2, axis=1)))),
            op=MPI.SUM)
        mag.B1 = B1

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """No contribution: the term does not enter the velocity solve."""

    def destroy(self) -> None:
        for obj in (self.ksp, self._mat, self._x, self._b):
            obj.destroy()


class _Operator:
    """y = V (I + theta dt K) x on the owned cells' field (symmetric positive definite)."""

    def __init__(self, term: Resistive):
        self.term = term

    def mult(self, mat, x, y) -> None:
        t = self.term
        b = x.getArray(readonly=True).reshape(-1, t.d)
        kb = t.apply_k(b)
        y.getArray()[:] = (t.V1[:, None] * (b + t.theta * t._dt * kb)).ravel()
