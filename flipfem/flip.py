"""The FLIP cycle around the grid step: particles -> grid, grid -> particles, move.

P2G (Brackbill & Ruppel 1986; Burgess, Sulsky & Brackbill 1992):

    M_vw = sum_p m_p S_v S_w,   M u^n = sum_p m_p u_p S_v      (or lumped: m_v u_v^n = ...)
    m_c = sum_p m_p W_c,        e_c^n = sum_p m_p e_p W_c / m_c

G2P interpolates the *changes* of the step (FLIP), blended with the new grid values (PIC) by
alpha = ``solver.flip``:

    u_p <- alpha (u_p + sum_v S_v (u_v^{n+1} - u_v^n)) + (1 - alpha) sum_v S_v u_v^{n+1}
    e_p <- alpha (e_p + sum_c W_c (e_c^{n+1} - e_c^n)) + (1 - alpha) sum_c W_c e_c^{n+1}

With the consistent mass matrix and alpha = 1 the particles' kinetic energy changes by exactly
the grid's, Delta(1/2 u^T M u): FLIP transfers lose no energy. Particles then move with the
grid, x_p <- x_p + dt sum_v S_v u_v^theta (the trilinear map is linear in the vertex positions,
so this is the particle's natural-coordinate position in the moved mesh), and are located again
in the fixed mesh.
"""

from __future__ import annotations

import numpy as np
from dolfinx import fem, la
from petsc4py import PETSc

from flipfem import operators, particles, transfer
from flipfem.solver import GridState, StepResult


class Transfer:
    """Reusable P2G/G2P objects of a mesh and scene (matrices, functions, the mass solver)."""

    def __init__(self, lm, scene):
        self.lm, self.scene = lm, scene
        self.d = lm.dim
        self.V = lm.vector_space("Q1")
        self.consistent = scene.solver.mass_matrix == "consistent"
        self.shape = scene.particles.cell_shape
        self.alpha = scene.solver.flip
        self._mom = fem.Function(self.V)
        self._u0 = fem.Function(self.V)
        self._m = fem.Function(lm.Q1)
        self._work = fem.Function(self.V)
        self._scalar = fem.Function(lm.Q1)
        self._vertex_volume = None
        self._mat = None
        self._ksp = None
        self.x0 = lm.vertex_coords[lm.cell_vertices]
        self.volume0, self.a0 = operators.volume_gradients(self.x0)
        self.magnetic = scene.has("magnetic")
        self.divb = 0.0
        self.magnetic_energy = 0.0
        if self.magnetic:
            from flipfem.projection import Projection

            self.projection = Projection(lm, scene.solver.projection_rtol)

    def to_grid(self, store: particles.ParticleStore) -> GridState:
        """P2G: the grid state at the start of a step (collective)."""
        lm, d = self.lm, self.d
        transfer.lumped_mass(lm, store, self._m)
        transfer.p2g_vertex(lm, store, store.mass[:, None] * store.velocity, self._mom)
        mv = self._m.x.array
        if self.consistent:
            self._mat = transfer.mass_matrix(lm, store, bs=d, mat=self._mat)
            self._solve_mass(self._mom, self._u0)
        else:
            u = self._u0.x.array.reshape(-1, d)
            u[:] = self._mom.x.array.reshape(-1, d) / np.where(mv > 0, mv, 1.0)[:, None]
        # one deposit for m_p, m_p e_p (and V_p): the kernel sums each column on its own
        cols = [store.mass, store.mass * store.energy]
        if "volume" in store.extra:
            cols.append(store.extra["volume"])
        q = transfer.p2g_cell(lm, store, np.column_stack(cols), self.shape)
        m_c = q[:, 0]
        e_c = np.where(m_c > 0, q[:, 1] / np.where(m_c > 0, m_c, 1.0), 0.0)
        vstar = q[:, 2].copy() if "volume" in store.extra else None
        B = gphi = None
        if self.magnetic:
            B, gphi = self.magnetic_field(store)
        return GridState(mass_matrix=self._mat if self.consistent else None,
                         lumped_mass=mv.copy(), u0=self._u0.x.array.reshape(-1, d).copy(),
                         cell_mass=m_c, cell_energy=e_c, x0=self.x0, volume0=self.volume0,
                         a0=self.a0, particle_volume=vstar, magnetic_field=B, grad_phi=gphi)

    def magnetic_field(self, store: particles.ParticleStore):
        """Magnetization M_c = sum_p mu_p W_c / V_c and its projection B = M - G phi;
        records div B and the magnetic energy (collective)."""
        from flipfem.physics.magnetic import magnetic_energy

        M = transfer.p2g_cell(self.lm, store, store.extra["moment"], self.shape)
        M /= self.volume0[:, None]
        r = self.projection.project(M)
        self.divb = r.divb
        self.magnetic_energy = self.lm.comm.allreduce(magnetic_energy(r.B, self.volume0))
        return r.B, r.grad_phi

    def _solve_mass(self, rhs: fem.Function, out: fem.Function) -> None:
        """M u = rhs by CG (M is symmetric positive definite), to 1e-14 relative."""
        if self._ksp is None:
            ksp = PETSc.KSP().create(self.lm.comm)
            ksp.setOptionsPrefix("flipfem_mass_")
            ksp.setType("cg")
            ksp.getPC().setType("jacobi")
            ksp.setTolerances(rtol=1e-14, atol=1e-300, max_it=1000)
            ksp.setFromOptions()
            self._ksp = ksp
        self._ksp.setOperators(self._mat)
        self._ksp.solve(rhs.vector, out.vector)
        if self._ksp.getConvergedReason() <= 0:
            raise RuntimeError(f"mass-matrix solve failed (KSP reason "
                               f"{self._ksp.getConvergedReason()}): a vertex without particles?")
        pf = self.lm.periodic_fold
        arr = out.x.array.reshape(-1, self.d)
        if pf.active:
            arr[pf.slaves] = pf.master_values(out.x.array, self.d)
        out.x.scatter_forward()

    def to_particles(self, store: particles.ParticleStore, grid: GridState,
                     result: StepResult) -> None:
        """G2P (FLIP/PIC blend) of velocity and internal energy (collective)."""
        lm, a = self.lm, self.alpha
        w = self._work.x.array.reshape(-1, self.d)
        w[:] = result.u1 - (grid.u0 if grid.u0_particles is None else grid.u0_particles)
        du = transfer.g2p_vertex(lm, store, self._work)
        if a < 1.0:
            w[:] = result.u1
            unew = transfer.g2p_vertex(lm, store, self._work)
            store.velocity = a * (store.velocity + du) + (1.0 - a) * unew
        else:
            store.velocity += du
        # one gather for all the cell fields (each column is interpolated on its own)
        cols = {}
        if result.cell_energy is not None:
            cols["de"] = result.cell_energy - grid.cell_energy
            if a < 1.0:
                cols["enew"] = result.cell_energy
        if "volume" in store.extra:
            # V_p follows its cells' compression: V_p *= sum_c W_c V_c^{n+1} / V_c^n
            cols["ratio"] = result.volume1 / grid.volume0 - 1.0
        if cols:
            g = transfer.g2p_cell(lm, store, np.column_stack(list(cols.values())), self.shape)
            at = {k: g[:, j] for j, k in enumerate(cols)}
        if result.cell_energy is not None:
            if a < 1.0:
                store.energy = a * (store.energy + at["de"]) + (1.0 - a) * at["enew"]
            else:
                store.energy += at["de"]
        if "volume" in store.extra:
            store.extra["volume"] *= 1.0 + at["ratio"]
        if result.magnetic_field is not None:
            self._moments_to_particles(store, grid, result)

    def _moments_to_particles(self, store, grid, result) -> None:
        """mu_p += V_p sum_c W_c dM_c, dM = dB - (I - F^{-T}) G phi (the paper's
        dM/dt = dB/dt - (grad u) . grad phi: grad phi is carried as a gradient field), with the
        particle volume V_p = m_p / rho_p, rho_p interpolated from rho_c = m_c / V_c^{n+1}."""
        lm = self.lm
        carried = np.einsum("cij,cj->ci", result.gradient_map, grid.grad_phi)
        dM = result.magnetic_field - grid.magnetic_field + carried - grid.grad_phi
        rho1 = grid.cell_mass / result.volume1
        g = transfer.g2p_cell(lm, store, np.column_stack([dM, rho1]), self.shape)
        store.extra["moment"] += (store.mass / g[:, -1])[:, None] * g[:, :-1]
    def move(self, store: particles.ParticleStore, result: StepResult, dt: float) -> dict:
        """x_p += dt sum_v S_v u^theta_v, then relocate (collective)."""
        w = self._work.x.array.reshape(-1, self.d)
        w[:] = result.utheta
        x_new = store.x + dt * transfer.g2p_vertex(self.lm, store, self._work)
        return particles.relocate(self.lm, store, x_new)

    def even_out(self, store: particles.ParticleStore, beta: float) -> dict:
        """Particle shifting by the volume coverage (``particles.shift`` = beta, needs
        ``solver.density = "particle_volume"``; collective).

        r_c = V*_c / V_c - 1, V*_c = sum_p V_p W_c, measures how far the particles' arrangement
        leaves cell c over- (r > 0) or under-covered (r < 0), whatever the density. Particles
        are displaced down its gradient, dx_v = beta h_v^2 sum_c r_c A_cv / V_v (= -beta h^2
        grad r; no normal component at walls), interpolated with S_v, then relocated. Masses,
        velocities, energies and moments travel unchanged: mass, momentum and energy are
        conserved exactly; a smooth field carried by the particles is resampled at O(dx).
        """
        lm, d = self.lm, self.d
        vstar = transfer.p2g_cell(lm, store, store.extra["volume"], self.shape)[:, 0]
        if self._vertex_volume is None:    # V_v = sum_c V_c / 2^d
            self._scalar.x.array[:] = np.bincount(
                lm.cell_dofs.ravel(), weights=np.repeat(self.volume0 / 2**d, 2**d),
                minlength=self._scalar.x.array.size)
            self._vertex_volume = self._sum_vertex_contributions(self._scalar, 1).copy()
        w = self._work.x.array.reshape(-1, d)
        w[:] = 0.0
        operators.cell_to_vertex(self.a0, vstar / self.volume0 - 1.0, lm.cell_dofs, w)
        self._sum_vertex_contributions(self._work, d)
        vv = self._vertex_volume
        w *= (beta * vv ** (2.0 / d - 1.0))[:, None]
        wd, Q = lm.wall_constraints
        if wd.size:
            w[wd] -= np.einsum("nij,nj->ni", Q, w[wd])
        self._work.x.scatter_forward()
        dx = transfer.g2p_vertex(lm, store, self._work)
        return particles.relocate(lm, store, store.x + dx)

    def _sum_vertex_contributions(self, f: fem.Function, bs: int) -> np.ndarray:
        """Complete the local per-cell contributions in ``f``: ghost sums to their owners,
        periodic slaves onto masters (and back), owners to ghosts (collective)."""
        f.x.scatter_reverse(la.ScatterMode.add)
        self.lm.periodic_fold.fold(f.x.array, bs)
        f.x.scatter_forward()
        return f.x.array

    def destroy(self) -> None:
        if self._ksp is not None:
            self._ksp.destroy()
        if self._mat is not None:
            self._mat.destroy()
