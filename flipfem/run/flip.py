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

import weakref

import numpy as np
from dolfinx import fem
from mpi4py import MPI
from numba import njit
from petsc4py import PETSc

from flipfem import compat
from flipfem.grid import operators
from flipfem.grid.shocks import dilate, shocked_cells
from flipfem.grid.state import GridState, StepResult
from flipfem.particles import store as particles
from flipfem.particles import transfer

#: the shock sensor's cells widened by this many layers of neighbours: the particles' volumes
#: are reset (:meth:`Transfer._shocked_volumes`) before the shock reaches them and after it
#: has passed (measured with the volumes from the cell density alone, before they were also
#: scaled: Sod's plateau at 100 / 200 / 400 cells +1.2 / +1.4 / +1.5 % with 0 layers,
#: +0.45 / +0.69 / +0.75 % with 1, +0.06 / -0.07 / -0.11 % with 2)
SHOCK_HOPS = 2
#: a cell whose energy loss is at least this fraction of the smallest particle energy near it
#: gives its particles relative increments (:meth:`Transfer._relative_energy_cells`)
ENERGY_SHARE = 0.5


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
        self._m = fem.Function(lm.Q1)
        self._work = fem.Function(self.V)
        # P2G's u^n (copied into the GridState) and G2P's work vector are never in use at
        # the same time: one vector Q1 function
        self._u0 = self._work
        self._scalar = fem.Function(lm.Q1)
        self._vertex_volume = None
        #: the particle shifting's target coverage V*^0 with solver.well_balanced (set by
        #: Simulation._measure_equilibrium), else None
        self.coverage0 = None
        self.shocked_count = 0
        #: this rank's shocked cells, pro-rata cells, non-positive energies (_reduce_counts)
        self._local_counts = np.zeros(3, dtype=np.int64)
        self._free = None
        #: the magnetic energy of the last grid step's end per owned cell (field heating)
        self._field_energy_end = None
        self._field_cache = None
        self._flux_start = None
        self.shock_volumes = scene.solver.shock_volumes
        fv = scene.particles.field_volume
        self._by_particle_volume = fv == "particle" or (fv == "auto" and lm.box_axes is None)
        if scene.has("magnetic"):
            self._free_field_directions()   # collective: here, not inside a step
        self._heats = (scene.has("magnetic") and scene.has("hydro")
                       and scene.solver.field_heating != "never")
        self.field_heat = 0.0
        #: the per-phase energy budget of the step (:meth:`budget_row`; hydro scenes that
        #: solve the momentum equation): this rank's sums, set phase by phase
        self.budgeting = scene.has("hydro") and not scene.kinematic.enabled
        self._budget = {}
        self._budget_vecs = None
        self._du2 = None
        #: ``solver.transfer_heating``: the kinetic energy G2P loses (lumped mass, PIC blend)
        #: returns as heat (:meth:`_heat_transfer`); :attr:`transfer_heat` is the step's
        self.heats_transfer = (self.budgeting and scene.solver.transfer_heating
                               and (not self.consistent or self.alpha < 1.0))
        self.transfer_heat = 0.0
        self.relative_energy_cells = 0
        self.nonpositive_energies = 0
        self._mat = None
        self._ksp = None
        #: ``solver.vacuum_mass`` (0 = off) and the step's count of vertices it lifted
        self.vacuum_mass = scene.solver.vacuum_mass
        self._expected = fem.Function(lm.Q1) if self.vacuum_mass > 0.0 else None
        self.light_vertices = 0
        self.x0 = lm.vertex_coords[lm.cell_vertices]
        self.volume0, self.a0 = operators.volume_gradients(self.x0)
        self._total_volume = lm.comm.allreduce(float(self.volume0.sum()), op=MPI.SUM)
        self.magnetic = scene.has("magnetic")
        self.divb = 0.0
        self.magnetic_energy = 0.0
        self.field_transfer = scene.solver.field_transfer
        self._field_operator = self._field_mat = self._field_ksp = None
        self.field_iterations, self.field_reason, self.field_residual = 0, 0, 0.0
        if self.magnetic:
            from flipfem.field.projection import Projection

            self.projection = Projection(lm, scene.solver.projection_rtol,
                                         geometry=(self.volume0, self.a0))

    def to_grid(self, store: particles.ParticleStore) -> GridState:
        """P2G: the grid state at the start of a step (collective)."""
        lm, d = self.lm, self.d
        if self.budgeting:
            self._budget = {"p0": _particle_energies(store)}
        transfer.lumped_mass(lm, store, self._m)
        transfer.p2g_vertex(lm, store, store.mass[:, None] * store.velocity, self._mom)
        # one deposit for m_p, m_p e_p (and V_p): the kernel sums each column on its own
        cols = [store.mass, store.mass * store.energy]
        if "volume" in store.extra:
            cols.append(store.extra["volume"])
        q = transfer.p2g_cell(lm, store, np.column_stack(cols), self.shape)
        m_c = q[:, 0]
        lift = self._vacuum_lift(store, q) if self._expected is not None else None
        mv = self._m.x.array
        if self.consistent:
            self._mat = transfer.mass_matrix(lm, store, bs=d, mat=self._mat, symmetric=True,
                                             diagonal=None if lift is None
                                             else lift[: lm.Q1.dofmap.index_map.size_local])
        u = self._u0.x.array.reshape(-1, d)
        u[:] = self._mom.x.array.reshape(-1, d) / np.where(mv > 0, mv, 1.0)[:, None]
        if self.consistent:    # from the lumped velocity (field loop: 16 CG iterations, not 18)
            self._solve_mass(self._mom, self._u0, guess=True)
        e_c = np.where(m_c > 0, q[:, 1] / np.where(m_c > 0, m_c, 1.0), 0.0)
        vstar = q[:, 2].copy() if "volume" in store.extra else None
        B = gphi = None
        if self.magnetic:
            cached, self._field_cache = self._field_cache, None
            if cached is not None and cached[0] is store:    # from end_step: the same state
                B, gphi, self.divb, self.magnetic_energy = cached[1:]
            else:
                B, gphi = self.magnetic_field(store)
                if self._heat_field(store, B, m_c):
                    e_c = transfer.p2g_cell(lm, store, store.mass * store.energy,
                                            self.shape)[:, 0]
                    e_c = np.where(m_c > 0, e_c / np.where(m_c > 0, m_c, 1.0), 0.0)
            self._flux_start = self.volume0 @ B     # this rank's part (end_step reduces it)
        u0 = self._u0.x.array.reshape(-1, d).copy()
        if self.budgeting:
            self._budget["w0"] = self.magnetic_energy if self.magnetic else 0.0
        shocked = speed = None
        if vstar is not None and self.scene.has("hydro"):
            shocked, speed = self._shock_sensor(u0, m_c, e_c, B)
        return GridState(mass_matrix=self._mat if self.consistent else None,
                         lumped_mass=mv.copy(), u0=u0,
                         cell_mass=m_c, cell_energy=e_c, x0=self.x0, volume0=self.volume0,
                         a0=self.a0, particle_volume=vstar, magnetic_field=B, grad_phi=gphi,
                         shocked=shocked, signal_speed=speed)

    def _vacuum_lift(self, store: particles.ParticleStore, q: np.ndarray) -> np.ndarray | None:
        """``solver.vacuum_mass`` = f: the mass each vertex lacks of f max(m*_v, <m*>),
        m_v -> max(m_v, f max(m*_v, <m*>)), m*_v = sum_{c of v} m_c / 2^d (the lumped mass of a
        uniform gas of the cells' masses) and <m*> its mean over the vertices where it is
        positive; None when no vertex lacks any (collective). The mean sets the floor where
        the cells themselves hold little (at a gas's edge m*_v is as small as m_v). Where a
        gas meets vacuum its last vertices carry a small share of one or two particles, and the
        pressure of the cell behind them accelerates them without bound within a step (Sod's
        gas expanding into vacuum stopped at step 16 with dt 1.3e-5, a vertex without any
        particle failed the mass-matrix solve). The lifted mass moves with the particles'
        lumped velocity at the vertex (momentum lift m_v^-1 p_v added; a vertex of no mass
        gets it at rest): held at rest it took a share of the momentum every step and slowed
        the front. The cells without particles next to
        a lifted vertex are given no mass (``q`` rows zeroed in place): the cell shape gives
        them the mass and pressure of the particles beside them, and the gas could not expand
        into them. In place: the lumped mass; returns the lift, local array."""
        lm = self.lm
        n = lm.num_owned
        nv = lm.cell_dofs.shape[1]
        e = self._expected.x.array
        e[:] = np.bincount(lm.cell_dofs[:n].ravel(), weights=np.repeat(q[:, 0] / nv, nv),
                           minlength=e.size)
        lm.complete_vertex_sums(self._expected)
        comm = lm.comm
        pos = e > 0.0
        tot = comm.allreduce(np.array([float(e[: lm.Q1.dofmap.index_map.size_local].sum()),
                                       float(np.count_nonzero(pos[: lm.Q1.dofmap.index_map
                                                                  .size_local]))]), op=MPI.SUM)
        mean = tot[0] / max(tot[1], 1.0)
        mv = self._m.x.array
        lift = np.maximum(self.vacuum_mass * np.maximum(e, mean) - mv, 0.0)
        self.light_vertices = comm.allreduce(
            int(np.count_nonzero(lift[: lm.Q1.dofmap.index_map.size_local])), op=MPI.SUM)
        if self.light_vertices == 0:
            return None
        count = np.bincount(store.cell, minlength=n)[:n]
        edge = (count == 0) & (lift[lm.cell_dofs[:n]] > 0.0).any(axis=1)
        q[edge] = 0.0
        # the lifted mass moves with the particles' own (lumped) velocity there: held at
        # rest, it took a share of the vertex's momentum every step, and Sod's gas expanded
        # into vacuum at a third of the exact front speed
        mom = self._mom.x.array.reshape(-1, self.d)
        mom += (lift / np.where(mv > 0.0, mv, np.inf) * (mv > 0.0))[:, None] * mom
        mv += lift
        return lift

    def end_step(self, store: particles.ParticleStore) -> None:
        """The end of a FLIP cycle, after every change to the particles (collective): in
        magnetic scenes the next step's field B' (deposit and projection) is made now, the
        field energy the cycle lost is returned as heat in this step (:meth:`_heat_field`),
        and the next :meth:`to_grid` takes B' as it is (the particles are unchanged in
        between: the same arithmetic, no second projection). Without it (a script that drives
        the cycle itself) :meth:`to_grid` returns the loss one step late."""
        if not self.magnetic or self._flux_start is None:
            return
        lm = self.lm
        m_c = transfer.p2g_cell(lm, store, store.mass, self.shape)[:, 0]
        B, gphi = self.magnetic_field(store)
        if self.budgeting:      # the deposit's energy, before the projection: M = B + G phi
            self._budget["wm"] = 0.5 * float(self.volume0 @ np.einsum("ci,ci->c", B + gphi,
                                                                     B + gphi))
        if self._by_particle_volume and "volume" in store.extra:
            B = self._keep_mean_field(store, B)
        if self._heat_field(store, B, m_c) and self.budgeting:
            self._budget["ie_end"] = _particle_energies(store)[1]
        self._field_cache = (store, B, gphi, self.divb, self.magnetic_energy)
        self._flux_start = None

    def _keep_mean_field(self, store, B: np.ndarray) -> np.ndarray:
        """int B dV along the free directions back to its value at the step's start
        (collective): the volume-weighted deposit of :meth:`magnetization` does not keep
        sum_p mu_p = int M dV as the geometric one does (:meth:`_keep_flux`), but a uniform
        magnetization mu_p += V_p delta shifts every M_c = sum_p mu_p W_c / sum_p V_p W_c by
        delta exactly, and its projection by delta too (D of a field uniform along the free
        directions is zero at every vertex, walls included): B' = B + delta with
        delta = (Phi - sum_c V_c B_c) / V, Phi the step start's sum_c V_c B_c. Returns B'."""
        free = self._free_field_directions()
        if not free.any():
            return B
        d = self.d
        both = self.lm.comm.allreduce(np.concatenate([self._flux_start, self.volume0 @ B]),
                                      op=MPI.SUM)
        start, flux = both[:d], both[d:]
        delta = np.where(free, (start - flux) / self._total_volume, 0.0)
        store.extra["moment"] += store.extra["volume"][:, None] * delta[None, :]
        # W of B + delta from W of B: sum_c V_c |B_c + delta|^2 / 2 = W + delta . flux +
        # |delta|^2 V / 2 (no second reduction)
        self.magnetic_energy += float(delta @ flux + 0.5 * (delta @ delta) * self._total_volume)
        return B + delta[None, :]

    def _heat_field(self, store, B: np.ndarray, m_c: np.ndarray) -> bool:
        """Return the magnetic energy the particle-grid cycle lost since the last grid step
        to the internal energy of the cells that lost it (``solver.field_heating``: in every
        step, "always", or in the steps with shocked cells, "shocks", the default; collective).
        Returns whether any rank's particles were heated.

        The grid step ended with B^{n+1}_c on the moved cells (W_c = V_c^{n+1} |B^{n+1}_c|^2 / 2);
        G2P of the field change, the move, the particle shifting and this P2G's deposit and
        projection give the field B'_c of the next step, with less energy: the interpolation
        and re-deposit smooth the field on the grid scale, and the projection removes the
        deposit's divergent part. The loss dW_c = W_c - V_c^n |B'_c|^2 / 2 sums to L > 0 (it
        is negative in some cells: the smoothing also moves field energy between cells). L
        goes to the cells that lost energy, h_c = L max(dW_c, 0) / sum_c max(dW_c, 0), and
        from each cell to its particles by the cell shape, e_p += sum_c W_c(x_p) h_c / m_c:
        sum_p m_p e_p grows by exactly L (a step whose L < 0 takes it from the cells that
        gained, pro rata, at most half of a cell's internal energy), so kinetic + internal +
        magnetic energy is kept by the cycle (the grid step keeps it to the solver tolerance
        at theta = 1/2). Orszag-Tang
        64^2 lost 1.17 % of its energy by t = 0.5, all of it here (benchmarks/
        bench_orszag_energy.py). :attr:`field_heat` is the step's L (diagnostics column).

        Why "shocks" by default: in a shock the lost field energy is the dissipation that must
        become heat. In a smooth flow the loss is a numerical error, and the heat makes the
        flow depend more on the frame: the nonlinear MHD KH peak (tests/test_mhd.py, 16 x 32,
        boosted by 5 V0) moved by -1.01e-3 with it in every step, -7.0e-4 without: the loss
        itself depends on the frame there (1.415e-3 of E at rest, 3.30e-4 boosted;
        benchmarks/RESULTS.md, "Energy budget of the particle-grid cycle")."""
        self.field_heat = 0.0
        w_end, self._field_energy_end = self._field_energy_end, None
        if w_end is None or not self._heats:
            return False
        if self.scene.solver.field_heating == "shocks" and not self.shocked_count:
            return False
        dw = w_end - 0.5 * self.volume0 * np.sum(B * B, axis=1)
        loss, gain_share, loss_share = self.lm.comm.allreduce(
            np.array([dw.sum(), np.maximum(dw, 0.0).sum(), np.maximum(-dw, 0.0).sum()]),
            op=MPI.SUM)
        share = np.maximum(dw if loss > 0.0 else -dw, 0.0)
        spread = gain_share if loss > 0.0 else loss_share
        if not (loss != 0.0 and spread > 0.0):
            return False
        h = (loss / spread) * share
        if loss > 0.0:
            safe_m = np.where(m_c > 0, m_c, np.inf)
            store.energy += transfer.g2p_cell(self.lm, store, h / safe_m, self.shape)[:, 0]
        else:
            # a gain (some steps: the re-deposit can sharpen) is taken from the cells that
            # gained, in proportion to their particles' energies (sum_p m_p e_p W_c = m_c e_c),
            # at most half a cell's internal energy: in a cold, low-beta gas the gain can
            # exceed it (the beta 1e-4 field loop with the heating on: negative particle
            # energies without the bound, 1.5 % of their start with it; the shock sensor and
            # so the default heating are off there); what cannot be taken stays as field energy
            e_c = transfer.p2g_cell(self.lm, store, store.mass * store.energy, self.shape)[:, 0]
            rel = np.maximum(h / np.where(e_c > 0, e_c, np.inf), -0.5)
            store.energy *= 1.0 + transfer.g2p_cell(self.lm, store, rel, self.shape)[:, 0]
            loss = self.lm.comm.allreduce(float(rel @ e_c), op=MPI.SUM)
        self.field_heat = loss
        return True

    def _shock_sensor(self, u0, m_c, e_c, B) -> tuple:
        """The shocked cells (:mod:`flipfem.grid.shocks`) and the cells' signal speeds, or
        None twice with the sensor off (collective: the dilation's exchanges)."""
        s0 = self.scene.solver.shock_compression
        if s0 <= 0.0:
            return None, None
        g = self.scene.physics.gamma
        c2 = g * (g - 1.0) * np.maximum(e_c, 0.0)
        if B is not None:
            c2 = c2 + np.sum(B * B, axis=1) * self.volume0 / np.where(m_c > 0, m_c, np.inf)
        c = np.sqrt(c2)
        flags = shocked_cells(self.a0, self.volume0, u0, self.lm.cell_dofs, c, s0)
        flags = dilate(self.lm, flags, SHOCK_HOPS)
        self._local_counts[0] = int(flags.sum())   # reduced with G2P's (to_particles)
        return flags, c

    def magnetic_field(self, store: particles.ParticleStore):
        """Magnetization M_c = sum_p mu_p W_c / V_c and its projection B = M - G phi;
        records div B and the magnetic energy (collective)."""
        from flipfem.grid.physics.magnetic import magnetic_energy

        M, _ = self.magnetization(store)
        r = self.projection.project(M)
        self.divb = r.divb
        self.magnetic_energy = self.lm.comm.allreduce(magnetic_energy(r.B, self.volume0))
        return r.B, r.grad_phi

    def magnetization(self, store: particles.ParticleStore) -> tuple[np.ndarray, np.ndarray]:
        """The deposit M_c = sum_p mu_p W_c / V*_c of the owned cells and its volumes V*_c
        (collective).

        ``particles.field_volume``: with "particle" ("auto" on a mesh whose cells are not
        all rectangles: distorted boxes, gmsh meshes) and particles that carry their own
        volumes (``solver.density = "particle_volume"``), V*_c = sum_p V_p W_c, the deposit
        of those volumes, as the pressure's equation-of-state volume uses it; else (and in a
        cell no particle reaches) V*_c = V_c. On rectangles both deposit a uniform field
        exactly, and the geometric V_c keeps the particles' volume noise out of the field:
        with V*_c the nonlinear MHD KH peak moved by 1.5e-3 when boosted by 5 V0 (V_c:
        8.5e-5, tests/test_mhd.py), hence "auto". On other cells a uniform field,
        mu_p = B0 V_p, then deposits M_c = B0 exactly on every cell, however shaped: with
        the geometric V_c its deposit was B0 V*_c / V_c, which on non-affine cells is not
        uniform (4.1e-2 B0 off on mesh.distortion = 0.45, 9.9e-2 on jitter 0.1), and neither
        did a uniform field in a uniform flow stay uniform (3.4e-2 B0 after 40 steps; now
        1.2e-14, tests/test_distorted.py)."""
        mu = store.extra["moment"]
        d = mu.shape[1]
        if not self._by_particle_volume or "volume" not in store.extra:
            M = transfer.p2g_cell(self.lm, store, mu, self.shape)
            M /= self.volume0[:, None]
            return M, self.volume0
        q = transfer.p2g_cell(self.lm, store, np.column_stack([mu, store.extra["volume"]]),
                              self.shape)
        vstar = q[:, d].copy()
        vstar[~(vstar > 0.0)] = self.volume0[~(vstar > 0.0)]
        return np.ascontiguousarray(q[:, :d] / vstar[:, None]), vstar

    def _solve_mass(self, rhs: fem.Function, out: fem.Function, guess: bool = False) -> None:
        """M u = rhs by CG (M is symmetric positive definite), to 1e-14 relative (to |rhs|,
        PETSc's default test, also from a nonzero initial guess); ``guess``: from ``out``."""
        if self._ksp is None:
            ksp = PETSc.KSP().create(self.lm.comm)
            ksp.setOptionsPrefix("flipfem_mass_")
            ksp.setType("cg")
            ksp.getPC().setType("jacobi")
            ksp.setTolerances(rtol=1e-14, atol=1e-300, max_it=1000)
            ksp.setFromOptions()
            self._ksp = ksp
        self._ksp.setOperators(self._mat)
        self._ksp.setInitialGuessNonzero(guess)
        self._ksp.solve(compat.petsc_vec(rhs), compat.petsc_vec(out))
        reason = self._ksp.getConvergedReason()
        self._ksp.reset()   # its CG vectors are not held through the step (0.1 KB per cell)
        if reason <= 0:
            raise RuntimeError(f"mass-matrix solve failed (KSP reason "
                               f"{reason}): a vertex without particles? Particle control "
                               f"(control.enabled = true, at least 3^d particles per cell) "
                               f"refills the cells that empty")
        pf = self.lm.periodic_fold
        arr = out.x.array.reshape(-1, self.d)
        if pf.active:
            arr[pf.slaves] = pf.master_values(out.x.array, self.d)
        out.x.scatter_forward()

    def to_particles(self, store: particles.ParticleStore, grid: GridState,
                     result: StepResult) -> None:
        """G2P (FLIP/PIC blend) of velocity and internal energy (collective)."""
        lm, a = self.lm, self.alpha
        if self.budgeting:
            self._budget = {k: self._budget[k] for k in ("p0", "w0")}  # a retry's: anew
            self._budget["grid"] = self._grid_energies(grid, result)
        w = self._work.x.array.reshape(-1, self.d)
        w[:] = result.u1 - (grid.u0 if grid.u0_particles is None else grid.u0_particles)
        loss = self._lumped_loss(store) if self.heats_transfer else None
        if a < 1.0:
            du = transfer.g2p_vertex(lm, store, self._work)
            w[:] = result.u1
            unew = transfer.g2p_vertex(lm, store, self._work)
            if loss is not None:
                # the blend damps the particle's deviation from the grid velocity,
                # u_p + du_p - unew_p, to a times it: (1 - a^2) of its energy
                dev = store.velocity + du - unew
                loss += 0.5 * (1.0 - a * a) * store.mass * np.einsum("pi,pi->p", dev, dev)
                del dev
            # a (u_p + du) + (1 - a) unew, into the store's own array (the migration keeps
            # spare rows behind it: ParticleStore.exchange)
            np.add(store.velocity, du, out=du)
            du *= a
            unew *= 1.0 - a
            np.add(du, unew, out=store.velocity)
            del du, unew   # (n, d) temporaries not held through the cell fields, moments
        else:   # u_p += the gathered change, particle by particle: no (n, d) gather
            vel = store.velocity
            if not (vel.flags.c_contiguous and vel.flags.writeable and vel.dtype == np.float64):
                vel = store.velocity = np.array(vel, dtype=np.float64)
            transfer.g2p_vertex_add(lm, store, self._work, vel)
        # one gather for all the cell fields (each column is interpolated on its own)
        cols = {}
        self._local_counts[1:] = 0
        if result.cell_energy is not None:
            de = result.cell_energy - grid.cell_energy
            relative = self._relative_energy_cells(store, de)
            # those cells' changes go to their particles pro rata; elsewhere the column is 0
            # and the update the additive one bit for bit (x + e_p 0 = x)
            cols["rel"] = np.divide(de, grid.cell_energy, out=np.zeros_like(de),
                                    where=relative)
            cols["de"] = np.where(relative, 0.0, de)
            if a < 1.0:
                cols["enew"] = result.cell_energy
        if "volume" in store.extra:
            # V_p follows its cells' compression: V_p *= sum_c W_c V_c^{n+1} / V_c^n
            cols["ratio"] = result.volume1 / grid.volume0 - 1.0
        if cols:
            g = transfer.g2p_cell(lm, store, np.column_stack(list(cols.values())), self.shape)
            at = {k: g[:, j] for j, k in enumerate(cols)}
        if result.cell_energy is not None:
            flip_de = at["de"] + store.energy * at["rel"]
            if a < 1.0:
                store.energy[:] = a * (store.energy + flip_de) + (1.0 - a) * at["enew"]
            else:
                store.energy += flip_de
            if loss is not None:
                self._heat_transfer(store, grid, loss)
            self._count_nonpositive(store)
        if self.budgeting:
            self._budget["g2p"] = _particle_energies(store)
        if "volume" in store.extra:
            vp = store.extra["volume"]
            vp *= 1.0 + at["ratio"]
        if cols:     # the (n, columns) gather is not held through the moments' update
            del g, at
        if "volume" in store.extra and grid.shocked is not None:
            self._shocked_volumes(store, grid.cell_mass, result.volume1, grid.shocked)
        flux_change = None
        if result.magnetic_field is not None:
            flux_change = self._moments_to_particles(store, grid, result)
            if self._heats:
                self._field_energy_end = 0.5 * result.volume1 * np.sum(
                    result.magnetic_field**2, axis=1)
        self._reduce_counts(store, flux_change)

    def _shocked_volumes(self, store, m_c: np.ndarray, v1: np.ndarray,
                         shocked: np.ndarray) -> None:
        """The particles' volumes in the shocked cells, by ``solver.shock_volumes``
        (collective). Both ways end with the cell's volume as their deposit:

            scaled:        V_p *= sum_c W_c(x_p) f_c,   f_c = V_c^{n+1} / sum_p V_p W_c;
            cell_density:  V_p = m_p / rho_p (rho_p = sum_c W_c m_c / V_c^{n+1}, blended
                           by the interpolated flag), then scaled the same way

        (f_c = 1 in the cells not shocked). Through a shock the volumes carried by the
        interpolated compression do not keep the Rankine-Hugoniot jump, so behind it, where
        the equation of state takes r_c = V*_c / V_c again, the pressure was off (Sod's
        plateau -2.3 % at 400 cells with the sensor off). The scaling leaves each shocked
        cell with r_c = 1 at the step's end, the value its pressure had, so a cell that
        leaves the sensor's set keeps its pressure. Without it (V_p = m_p / rho_p alone,
        as before) the deposit of the interpolated density is not V_c, and r jumped each
        time a cell left the set.

        "scaled" keeps the particles' volumes relative to one another; "cell_density" (the
        default) replaces the arrangement they record with the cell density's. Measured
        (benchmarks/RESULTS.md "Shock tubes", "Shock tubes, MHD", "Orszag-Tang against
        Athena++"; with the old reset, scaled, cell_density): L1 rho at 400 cells, Sod
        1.69e-3, 1.55e-3, 1.53e-3 (the plateau's worst cell at 100: 0.66 %, 1.04 %, 0.49 %),
        Mach 10 1.78e-2, 1.59e-2, 1.47e-2; Ryu-Jones 2a at 400 columns 7.45e-3 (old reset and
        "interpolate"), 6.72e-3, 5.36e-3; Orszag-Tang 128^2 3.47 % (the same), 3.27 %, 3.04 %;
        Brio-Wu at 400 columns 1.06e-2 (the same), 5.17e-3, 5.63e-3: there the sensor's set
        flickers over the compound wave, the contact and the slow shock, and with the old
        reset the jumps of r grew into grid-scale noise (u from 0.07 to 1.01 between
        neighbouring columns)."""
        vp = store.extra["volume"]
        if self.shock_volumes == "cell_density":
            cols = np.column_stack([shocked.astype(float), m_c / v1])
            g = transfer.g2p_cell(self.lm, store, cols, self.shape)
            vp *= 1.0 - g[:, 0]
            vp += g[:, 0] * store.mass / g[:, 1]
            del g
        deposit = transfer.p2g_cell(self.lm, store, vp, self.shape)[:, 0]
        f = np.where(shocked & (deposit > 0.0),
                     v1 / np.where(deposit > 0.0, deposit, 1.0), 1.0)
        vp *= transfer.g2p_cell(self.lm, store, f, self.shape)[:, 0]

    def _grid_energies(self, grid: GridState, result: StepResult) -> np.ndarray:
        """This rank's grid kinetic and internal energy at the step's start and end and its
        field energy at the end, (5,): 1/2 u.M u over the owned, non-slave vertex rows (M the
        step's consistent or lumped mass), sum m_c e_c, sum V_c^{n+1} |B_c^{n+1}|^2 / 2."""
        lm, d = self.lm, self.d
        n = lm.Q1.dofmap.index_map.size_local
        slaves = lm.periodic_fold.slaves

        def kinetic(u):
            u = u[:n]
            if self.consistent:
                if self._budget_vecs is None:
                    self._budget_vecs = grid.mass_matrix.createVecs()
                x, y = self._budget_vecs
                x.getArray()[:] = u.ravel()
                grid.mass_matrix.mult(x, y)
                prod = np.einsum("vi,vi->v", u, y.getArray(readonly=True).reshape(-1, d))
            else:
                prod = grid.lumped_mass[:n] * np.einsum("vi,vi->v", u, u)
            prod[slaves] = 0.0
            return 0.5 * float(prod.sum())

        w1 = 0.0
        if result.magnetic_field is not None:
            B = result.magnetic_field
            w1 = 0.5 * float(result.volume1 @ np.einsum("ci,ci->c", B, B))
        return np.array([kinetic(grid.u0), float(grid.cell_mass @ grid.cell_energy),
                         kinetic(result.u1), float(grid.cell_mass @ result.cell_energy), w1])

    def _lumped_loss(self, store) -> np.ndarray:
        """Each particle's share of the kinetic energy G2P of the change du (in the work
        function) loses with the lumped mass: 1/2 m_p (sum_v S_v |du_v|^2 - |sum_v S_v du_v|^2)
        >= 0 (the lumped grid's 1/2 du.M_L du minus the particles' 1/2 sum_p m_p |du_p|^2, the
        spread of du over the particle's vertices); zeros with the consistent mass."""
        n = len(store)
        if self.consistent:
            return np.zeros(n)
        if self._du2 is None:
            self._du2 = fem.Function(self.lm.Q1)
        w = self._work.x.array.reshape(-1, self.d)
        self._du2.x.array[:] = np.einsum("vi,vi->v", w, w)
        du = transfer.g2p_vertex(self.lm, store, self._work)
        spread = transfer.g2p_vertex(self.lm, store, self._du2)[:, 0]
        spread -= np.einsum("pi,pi->p", du, du)
        return 0.5 * store.mass * np.maximum(spread, 0.0)

    def _heat_transfer(self, store, grid: GridState, loss: np.ndarray) -> None:
        """Return the kinetic energy G2P lost (``solver.transfer_heating``) to the internal
        energy of the cells where it was lost (collective).

        The loss L is measured: the grid's kinetic energy change in the step minus the
        particles' in G2P (exactly zero with the consistent mass and pure FLIP, which is why
        those skip this). The particles' shares ``loss`` (the lumped mass's spread of du,
        :meth:`_lumped_loss`, and the PIC blend's damping of each particle's deviation from
        the grid velocity, 1/2 (1 - a^2) m_p |u_p - u_p^grid|^2) are deposited to the cells,
        l_c = sum_p W_c l_p, and L is spread over them pro rata, h_c = L l_c / sum_c l_c, and
        from each cell to its particles by the cell shape, e_p += sum_c W_c(x_p) h_c / m_c,
        as the field heating does (:meth:`_heat_field`): sum_p m_p e_p grows by exactly L. A
        step with L <= 0 (round-off) returns nothing. :attr:`transfer_heat` is the step's L."""
        g = self._budget["grid"]
        k_after = 0.5 * float(np.einsum("p,pi,pi->", store.mass, store.velocity,
                                        store.velocity))
        l_c = transfer.p2g_cell(self.lm, store, loss, self.shape)[:, 0]
        lost, spread = self.lm.comm.allreduce(
            np.array([(g[2] - g[0]) - (k_after - self._budget["p0"][0]), l_c.sum()]),
            op=MPI.SUM)
        self.transfer_heat = 0.0
        if not (lost > 0.0 and spread > 0.0):
            return
        m_c = grid.cell_mass
        h = (lost / spread) * l_c / np.where(m_c > 0, m_c, np.inf)
        store.energy += transfer.g2p_cell(self.lm, store, h, self.shape)[:, 0]
        self.transfer_heat = lost

    def budget_mark(self, store) -> None:
        """Record the particles' kinetic and internal energy after the particle control (the
        control phase of :meth:`budget_row`)."""
        self._budget["ctl"] = _particle_energies(store)

    def budget_row(self) -> dict:
        """The step's energy budget (after :meth:`end_step`; collective: one reduction):
        each phase's change of E = kinetic + internal + magnetic, summed over ranks, the
        columns summing to the step's change of the particles' E (the diagnostics' total) to
        round-off:

        - ``dE_p2g``: the grid's E at the step start minus the particles' (the deposit does
          not see the particles' velocity spread about the grid's, and the walls remove
          u^n's normal component, ``solver.wall_projection``; zero for the internal and the
          magnetic energy by construction);
        - ``dE_solve``: the grid step (zero to the solver tolerance at theta = 1/2);
        - ``dE_g2p``: the particles' kinetic and internal energy after G2P (and its heat,
          ``solver.transfer_heating``) minus the grid's at the step end (with the consistent
          mass and pure FLIP, minus ``dE_p2g`` but for the walls' part);
        - ``dE_control``: the particle control's (zero to round-off with ``control.heat``);
        - magnetic scenes, ``dE_field``: the energy of the next step's deposited magnetization
          M' minus the grid's field energy at the step end (G2P of the field, the move, the
          particle shifting, the control and the deposit), plus the field heat returned for
          it and the projection (``field_heat``); ``dE_projection``: the projection
          B' = M' - G phi's (it removes M''s divergent part; never positive).

        The particle shifting carries masses, velocities and energies unchanged: its only
        change is that of the deposit, in ``dE_field``."""
        b = self._budget
        p0, g, g2p = b["p0"], b["grid"], b["g2p"]
        ctl = b.get("ctl", g2p)
        local = np.concatenate([p0, g, g2p, ctl, [b.get("ie_end", ctl[1]), b.get("wm", 0.0)]])
        t = self.lm.comm.allreduce(local, op=MPI.SUM)
        p0, g, g2p, ctl, (ie_end, wm) = t[0:2], t[2:7], t[7:9], t[9:11], t[11:13]
        w0 = b["w0"]
        row = {"dE_p2g": (g[0] + g[1]) - (p0[0] + p0[1]),
               "dE_solve": (g[2] + g[3] + g[4]) - (g[0] + g[1] + w0),
               "dE_g2p": (g2p[0] + g2p[1]) - (g[2] + g[3]),
               "dE_control": (ctl[0] + ctl[1]) - (g2p[0] + g2p[1])}
        if self.magnetic:
            row["dE_field"] = (wm - g[4]) + (ie_end - ctl[1])
            row["dE_projection"] = self.magnetic_energy - wm
        return row

    def _reduce_counts(self, store, flux_change) -> None:
        """One reduction for the step's counts (shocked cells, cells with pro-rata energy
        changes, non-positive particle energies) and, with the cell-volume magnetization, the
        change of sum_p mu_p in G2P, which :meth:`_keep_flux` then puts back (collective)."""
        local = [self._local_counts.astype(float)]
        if flux_change is not None:
            w = store.extra["volume"] if "volume" in store.extra else store.mass
            local += [flux_change, [float(w.sum())]]
        total = self.lm.comm.allreduce(np.concatenate(local), op=MPI.SUM)
        self.shocked_count, self.relative_energy_cells, self.nonpositive_energies = (
            int(v) for v in total[:3])     # sums of counts: exact in float64
        if flux_change is not None:
            self._keep_flux(store, total[3: 3 + self.d], total[-1])

    def _relative_energy_cells(self, store, de: np.ndarray) -> np.ndarray:
        """The cells whose energy change the particles take in proportion to their own
        energies (collective: a halo exchange): where the cell loses at least ENERGY_SHARE of
        the smallest particle energy near it, -de_c >= ENERGY_SHARE min_{p near c} e_p (near:
        in c or a neighbour, the cell shape's support).

        The FLIP increment of a particle is de_p = sum_c W_c de_c. A cold particle next to hot
        gas (a contact, the diaphragm of a shock tube) shares the hot cells' large losses
        and went negative: e_p = -14 in the Mach 10 tube. In the chosen cells the increment is
        e_p de_c / e_c^n instead: it conserves the cell's energy exactly as the additive one does
        (sum_p m_p W_c e_p = m_c e_c^n), and no particle loses its whole energy. Its loss
        from the additive cells is below ENERGY_SHARE e_p, and from the relative cells below
        e_p sum_c W_c |de_c / e_c^n| < e_p, since e_c^{n+1} > 0. In smooth flows no cell
        qualifies, and the update is the additive one bit for bit."""
        lm = self.lm
        n = lm.num_owned
        emin = np.full(n, np.inf)
        _cell_min(store.cell, store.energy, emin)
        halo = lm.halo_vector(1)
        arr = halo.array
        arr[:n] = emin
        halo.scatter_forward()
        nb = lm.neighbours
        near = np.where(nb >= 0, arr[np.maximum(nb, 0)], np.inf).min(axis=1)
        chosen = -de >= ENERGY_SHARE * near
        self._local_counts[1] = int(chosen.sum())
        return chosen

    def _count_nonpositive(self, store) -> None:
        """The particles whose internal energy is not positive after G2P (this rank's; the
        step's :attr:`nonpositive_energies` after :meth:`_reduce_counts`): none unless a
        cell's own energy went non-positive."""
        self._local_counts[2] = int(np.sum(store.energy <= 0.0))

    def _moments_to_particles(self, store, grid, result) -> None:
        """The particle's magnetization M_p = mu_p / V_p changes by the grid change,
        mu_p^{n+1} = V_p^{n+1} (mu_p^n / V_p^n + dM_p), with dM = dB - (I - F^{-T}) G phi (the
        paper's dM/dt = dB/dt - (grad u) . grad phi: grad phi is carried as a gradient field)
        and the particle volumes V_p = m_p / rho_p, rho_p interpolated from rho_c = m_c / V_c^n
        and m_c / V_c^{n+1}.

        The factor V_p^{n+1} / V_p^n on the old moment matters: dB of a compression contains
        -B div u dt, which the crowding of the particles on the fixed grid already supplies;
        adding V_p dB alone to mu_p counted the compression twice (a perpendicular
        magnetosonic wave then ran at sqrt(a^2 + 2 b^2) instead of sqrt(a^2 + b^2)). With it,
        d mu_p = V_p (dB + B div u dt) = V_p (B . grad) u dt: the frozen-in flux of a particle.

        ``solver.field_transfer = "flux"`` (the default) shares the cells' flux changes
        among their particles instead (:meth:`_flux_to_particles`). Otherwise the increment
        V_p^{n+1} dM_p, by ``solver.field_transfer``: ``"interpolate"``,
        V_p sum_c W_c dM_c. Re-depositing these increments gives
        sum_p dmu_p W_c / V_c = (A dM)_c / V_c, A the particle-weighted cell mass matrix of
        :meth:`field_increments`: a smoothing of dM (its row sums are ~ V_c), the numerical
        diffusion the paper mentions. ``"mass_matrix"``: increments whose re-deposit is dM
        exactly (:meth:`field_increments`).
        """
        lm = self.lm
        carried = np.einsum("cij,cj->ci", result.gradient_map, grid.grad_phi)
        dM = result.magnetic_field - grid.magnetic_field + carried - grid.grad_phi
        by_vp = self._by_particle_volume and "volume" in store.extra
        if self.field_transfer == "flux":
            return self._flux_to_particles(store, grid, result, dM, by_vp)
        rho0 = grid.cell_mass / grid.volume0
        rho1 = grid.cell_mass / result.volume1
        cols = np.column_stack([dM, rho0, rho1])
        del carried, rho0, rho1
        interpolate = self.field_transfer == "interpolate"
        # mu_p *= rho1_p / rho0_p, then (interpolate) mu_p += V_p dM_p, V_p = m_p / rho1_p,
        # gathered and applied particle by particle: no (n, d + 2) gather (3D: 0.3 KB per
        # cell at 2^3 per cell) and no (n, d) products
        vp = np.empty(len(store)) if not interpolate else np.empty(0)
        halo = transfer.halo_cell_values(lm, cols)
        del cols
        before = None if by_vp else self._local_moment(store)
        _gather_update_moments(transfer._kind(self.shape), store.cell, store.xi, halo,
                               lm.neighbours, lm.wall_lo, lm.wall_hi, store.extra["moment"],
                               store.mass, interpolate, vp)
        if not interpolate:
            vnorm = None
            if by_vp:
                vnorm = transfer.p2g_cell(lm, store, store.extra["volume"], self.shape)[:, 0]
                vnorm[~(vnorm > 0.0)] = self.volume0[~(vnorm > 0.0)]
            store.extra["moment"] += self.field_increments(store, vp, dM, vnorm)
        return None if before is None else before - self._local_moment(store)

    def _flux_to_particles(self, store, grid, result, dM: np.ndarray, by_vp: bool):
        """``solver.field_transfer = "flux"``: the cells' flux changes shared among their
        particles by volume (collective),

            mu_p += V_p sum_c W_c(x_p) dPhi_c / V*_c,   V*_c = sum_p V_p W_c,
            dPhi_c = (V*^n_c / V_c^n) (V_c^{n+1} (M_c + dM_c) - V_c^n M_c),

        V_p the particles' volumes after the step's update (by mass, m_p and m_c, in a scene
        whose particles carry no volumes), M_c the step start's magnetization (B + G phi),
        M_c + dM_c the moved cell's, and V*^n_c the volume the step start's deposit divided
        by (V_c^n, or the deposit of the particles' volumes): V*^n_c M_c = sum_p mu_p W_c is
        the particles' flux in c, and dPhi_c the grid step's change of it. sum_p mu_p then
        changes by sum_c dPhi_c exactly, cell by cell (sum_p V_p W_c = V*_c), and a pure
        compression (V^{n+1} (M + dM) = V^n M) changes no moment. The "interpolate" update,
        mu_p (rho1_p / rho0_p) + V_p dM_p with rho_p and dM_p interpolated, keeps neither:
        across a shock the two interpolants do not cancel, and the flux it lost came back as
        a uniform field (:meth:`_keep_flux`): Brio-Wu's undisturbed B_y took an offset of
        -1.2 % at 400 columns. Shared by mass instead of volume, the particles of the dense
        side of a contact took more than their share of a mixed cell's flux change (Brio-Wu
        at 400 columns: L1 rho 7.67e-3 by mass, 5.63e-3 by volume, 6.33e-3 "interpolate").
        Returns the change of sum_p mu_p (this rank's), or None with ``by_vp`` (the
        deposit's mean is then restored by :meth:`_keep_mean_field`)."""
        v0, v1 = grid.volume0, result.volume1
        vs = grid.particle_volume if by_vp and grid.particle_volume is not None else v0
        vs = np.where(vs > 0.0, vs, v0)
        M0 = grid.magnetic_field + grid.grad_phi
        dphi = (vs / v0)[:, None] * (v1[:, None] * dM + (v1 - v0)[:, None] * M0)
        if "volume" in store.extra:
            w = store.extra["volume"]
            m = transfer.p2g_cell(self.lm, store, w, self.shape)[:, 0]
        else:
            w, m = store.mass, grid.cell_mass
        db = np.where(m[:, None] > 0.0, dphi / np.where(m > 0.0, m, 1.0)[:, None], 0.0)
        before = None if by_vp else self._local_moment(store)
        store.extra["moment"] += w[:, None] * transfer.g2p_cell(self.lm, store, db,
                                                                self.shape)
        return None if before is None else before - self._local_moment(store)

    def _local_moment(self, store) -> np.ndarray:
        """sum_p mu_p of this rank's particles, (d,)."""
        mu = store.extra["moment"]
        return mu.sum(axis=0) if len(mu) else np.zeros(mu.shape[1])

    def _keep_flux(self, store, change: np.ndarray, weight: float) -> None:
        """Restore sum_p mu_p along the free directions after the moments' update: ``change``
        is the update's change of it and ``weight`` sum_p V_p, both over all ranks.

        int B dV is an invariant of ideal and resistive MHD between periodic faces and
        perfectly conducting walls (its change is a surface integral of E). Discretely
        int M dV = sum_c V_c M_c = sum_p mu_p (the deposit's partition of unity), and the
        projection keeps it: sum_c V_c (G phi)_c = sum_v phi_v sum_c A_cv vanishes along every
        direction that no wall's normal has a component in (the free directions). The FLIP
        update of the moments does not keep sum_p mu_p: Brio-Wu's uniform normal field B_x
        drifted from 0.75 to 0.744 by t = 0.1 (0.727 with the shock sensor's volumes), where in
        1D it must stay constant. The change along the free directions is put back as a
        uniform magnetization, mu_p += V_p delta / sum_p V_p; since D B = 0 makes B_x uniform
        in 1D, B_x then stays 0.75 to round-off."""
        free = self._free_field_directions()
        if not free.any():
            return
        delta = np.where(free, change, 0.0)
        w = store.extra["volume"] if "volume" in store.extra else store.mass
        store.extra["moment"] += (w / weight)[:, None] * delta[None, :]

    def _free_field_directions(self) -> np.ndarray:
        """The directions no wall normal has a component in (bool (d,), the same on every
        rank; collective on first use)."""
        if self._free is None:
            _, Q = self.lm.wall_constraints
            local = (np.abs(Q).sum(axis=(0, 1)) if len(Q) else np.zeros(self.d))
            walls = self.lm.comm.allreduce(np.ascontiguousarray(local, dtype=float),
                                           op=MPI.SUM)
            self._free = walls == 0.0
        return self._free

    def moments_from_potential(self, store: particles.ParticleStore,
                               potential: np.ndarray) -> dict:
        """Set the particles' moments from a vertex vector potential (collective): the
        moments of :meth:`moments_from_cell_field` for

            B_c = (K A)_c = (1/V_c) sum_v A_cv x A_v     (operators.cell_curl),

        so that the deposit M_c = sum_p mu_p W_c / V_c is K A itself: discretely solenoidal
        (D K = 0), so the first projection leaves it as it is, and any component that K A
        lacks (a loop's axial field) is absent to the mass-matrix solve's tolerance. From
        B(x_p) V_p instead, the deposit is a smoothing of B that is not solenoidal and the
        projection's G phi adds such components (the tilted 3D loop: 3e-3 A0).

        On a uniform periodic grid with a regular particle lattice, a uniform translation of
        the particles maps the deposit through a translation-invariant operator, which
        commutes with D: the moving deposit stays solenoidal too.

        Args:
            potential: A at the local Q1 dofs (owned and ghost), (n_dofs,) A_z in 2D,
                (n_dofs, 3) in 3D.
        """
        E = np.asarray(potential, dtype=float).reshape(-1, operators.curl_components(self.d))
        return self.moments_from_cell_field(
            store, operators.cell_curl(self.a0, self.volume0, E, self.lm.cell_dofs))

    def moments_from_cell_field(self, store: particles.ParticleStore, B: np.ndarray) -> dict:
        """Set the particles' moments so that their deposit is the cell field B (collective):

            mu_p = V_p sum_c W_c(x_p) y_c,   A_m y = V_c B_c   (:meth:`field_increments`),

        M_c = sum_p mu_p W_c / V*_c = B_c to the CG tolerance (:meth:`magnetization`): the
        grid starts with B, not with
        the deposit's smoothing of it (B(x_p) V_p deposits B times the shape's smoothing
        factor, 0.91 for a wave of 7.2 cells per wavelength; with the non-dissipative
        mass-matrix field transfer that mismatch between the particles' velocity and the
        grid's field launches a counter-propagating wave, seen as a beat of the mode).

        Args:
            B: the field on the owned cells, (num_owned, d).

        Returns:
            ``{"field_iterations", "field_residual", "deposit_error"}``: the CG solve's
            figures and max_c |M_c - B_c| / max |B| of the new deposit.
        """
        lm = self.lm
        rho_c = transfer.p2g_cell(lm, store, store.mass, self.shape)[:, 0] / self.volume0
        vp = store.mass / transfer.g2p_cell(lm, store, rho_c, self.shape)[:, 0]
        store.extra["moment"] = np.zeros((len(store), self.d))
        _, vstar = self.magnetization(store)
        store.extra["moment"] = np.ascontiguousarray(self.field_increments(store, vp, B,
                                                                           vstar, lattice=True))
        M, _ = self.magnetization(store)
        comm = lm.comm
        scale = comm.allreduce(float(np.abs(B).max(initial=0.0)), op=MPI.MAX)
        err = comm.allreduce(float(np.abs(M - B).max(initial=0.0)), op=MPI.MAX)
        return {"field_iterations": self.field_iterations,
                "field_residual": self.field_residual,
                "deposit_error": err / scale if scale > 0 else 0.0}

    def field_increments(self, store, vp: np.ndarray, dM: np.ndarray,
                         vnorm: np.ndarray | None = None, lattice: bool = False) -> np.ndarray:
        """The mass-matrix field transfer (Burgess, Sulsky & Brackbill 1992, applied to the
        magnetization): moment increments whose re-deposit reproduces dM exactly (collective).

            dmu_p = V_p sum_c' W_c'(x_p) y_c',    A y = V*_c dM,
            A_cc' = sum_p V_p W_c(x_p) W_c'(x_p)   (the particle-weighted cell mass matrix),

        so that sum_p dmu_p W_c(x_p) / V*_c = (A y)_c / V*_c = dM_c (V*_c the deposit's
        volume, ``vnorm``, :meth:`magnetization`; V_c when not given): re-deposited (before the
        particles move) the increments give dM itself, not a smoothed dM. Among all
        increments with that deposit this is the one of least
        sum_p |dmu_p|^2 / V_p = sum_p V_p |dB_p|^2 (dB_p = dmu_p / V_p): the particles' field
        change of least energy. For a field that varies
        slowly on the scale of the shape, A ~ V_c and y ~ dM: with E = I - V^{-1} A,
        y = (I - E)^{-1} dM = dM + E dM + ..., the interpolation being its first term.

        A is symmetric positive semidefinite and applied matrix-free, A y = P2G(V_p G2P(y)),
        each of its d components alike; it is solved by CG (PETSc KSP, options prefix
        ``flipfem_field_``, Jacobi preconditioner from diag A = sum_p V_p W_c^2), from the
        interpolation's y = dM, to ||V dM - A y|| <= rtol ||V dM|| (rtol =
        ``solver.field_transfer_rtol``, default 1e-10; the unpreconditioned residual, i.e. the
        re-deposit error). Cells that no particle reaches (diag A = 0) have zero rows and
        columns; there y = 0 (the identity is put on their diagonal and their right-hand side
        is zeroed): their dM is not carried, as with interpolation, which has
        no particle to sample it there either. If A is singular elsewhere (few particles
        around many cells), W y only depends on y's component in the range of A, so CG's
        iterate is kept after ``max_it`` (500) and the re-deposit error is recorded in
        ``field_residual`` (with ``field_iterations`` and ``field_reason``).

        V_p is the interpolation's m_p / rho_p (rho_p from m_c / V_c^{n+1}), not the shifting
        volume store.extra["volume"]: the two transfers then differ only by the solve (the
        identity above holds for any V_p > 0; V_p only decides how a cell's dM is shared
        among its particles), "interpolate" is unchanged, and both work with either
        ``solver.density``.

        With ``lattice`` (the initial moments, :meth:`moments_from_cell_field`) CG is
        preconditioned by :class:`_LatticePreconditioner` instead of Jacobi (unless the
        options set ``flipfem_field_pc_type`` or a marginal of A is singular, where A is:
        Jacobi then): on the seeded lattice of a box mesh it is A
        itself up to a factor, and the solve takes max_a k_a + a few products with A (k_a = 5-8,
        the field loop 3D 32^3: 152 -> 11), to the same tolerance.

        Args:
            vp: the particle volumes V_p, shape (n,).
            dM: the magnetization change of the owned cells, shape (num_owned, d).
            vnorm: the deposit's volumes V*_c (num_owned,), default V_c.
            lattice: precondition with :class:`_LatticePreconditioner` (a one-off KSP).

        Returns:
            dmu_p, shape (n, d).
        """
        lm, d, n = self.lm, self.d, self.lm.num_owned
        op = self._field_operator
        if op is None:
            op = self._field_operator = _CellMassOperator(lm, self.shape, d)
            A = PETSc.Mat().createPython(((n * d, None), (n * d, None)), op, comm=lm.comm)
            A.setUp()
            ksp = PETSc.KSP().create(lm.comm)
            ksp.setOptionsPrefix("flipfem_field_")
            ksp.setType("cg")
            ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            ksp.getPC().setType("jacobi")
            ksp.setTolerances(rtol=self.scene.solver.field_transfer_rtol, atol=1e-300,
                             max_it=500)
            ksp.setInitialGuessNonzero(True)
            ksp.setFromOptions()
            self._field_mat, self._field_ksp = A, ksp
            self._field_y, self._field_b = A.createVecs()
            # a Python-context Mat left to interpreter teardown crashes PETSc's finalisation:
            # destroy these at exit (atexit runs before it) if destroy() was not called
            self._field_finalizer = weakref.finalize(self, _destroy_all, ksp, A,
                                                     self._field_y, self._field_b)
        op.update(store, vp)
        self._field_mat.assemble()      # a new state: the Jacobi preconditioner is rebuilt
        b, y = self._field_b, self._field_y
        rhs = (self.volume0 if vnorm is None else vnorm)[:, None] * dM
        rhs[op.empty] = 0.0
        guess = np.array(dM, dtype=float)
        guess[op.empty] = 0.0
        b.array[:] = rhs.ravel()
        y.array[:] = guess.ravel()
        ksp = self._field_ksp
        pc_context = None
        if lattice and not PETSc.Options().hasName("flipfem_field_pc_type"):
            try:    # the same on every rank (replicated marginals): Jacobi where one is singular
                pc_context = _LatticePreconditioner(lm, self._field_mat, d)
            except np.linalg.LinAlgError:
                pc_context = None
        if pc_context is not None:
            ksp = PETSc.KSP().create(lm.comm)
            ksp.setOptionsPrefix("flipfem_field_")
            ksp.setType("cg")
            ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            ksp.setTolerances(rtol=self.scene.solver.field_transfer_rtol, atol=1e-300,
                              max_it=500)
            ksp.setInitialGuessNonzero(True)
            ksp.setFromOptions()
            pc = ksp.getPC()
            pc.setType(PETSc.PC.Type.PYTHON)
            pc.setPythonContext(pc_context)
        ksp.setOperators(self._field_mat)
        ksp.solve(b, y)
        self.field_iterations = ksp.getIterationNumber()
        self.field_reason = ksp.getConvergedReason()
        bnorm = b.norm()
        self.field_residual = ksp.getResidualNorm() / bnorm if bnorm > 0 else 0.0
        if ksp is not self._field_ksp:
            ksp.destroy()
        else:
            ksp.reset()   # its CG vectors are not held through the step (0.14 KB per cell)
        if self.field_reason < 0 and self.field_reason != PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT:
            raise RuntimeError(f"field transfer solve failed (KSP reason {self.field_reason})")
        yc = y.array.reshape(n, d)
        return vp[:, None] * transfer.g2p_cell(lm, store, yc, self.shape)

    def move(self, store: particles.ParticleStore, result: StepResult, dt: float) -> dict:
        """x_p += dt sum_v S_v u^theta_v, then relocate (collective)."""
        w = self._work.x.array.reshape(-1, self.d)
        w[:] = result.utheta
        x_new = transfer.g2p_vertex(self.lm, store, self._work)
        x_new *= dt          # x + dt g, in place: one (n, d) array, not three
        x_new += store.x
        return particles.relocate(self.lm, store, x_new)

    def even_out(self, store: particles.ParticleStore, beta: float) -> dict:
        """Particle shifting by the volume coverage (``particles.shift`` = beta, needs
        ``solver.density = "particle_volume"``; collective).

        r_c = V*_c / V_c - 1, V*_c = sum_p V_p W_c, measures how far the particles' arrangement
        leaves cell c over- (r > 0) or under-covered (r < 0), whatever the density; with
        ``solver.well_balanced``, r_c = (V*_c - V*_c^0) / V_c, V*^0 the seeded coverage of
        the initial equilibrium (``coverage0``, set by the simulation). Particles
        are displaced down its gradient, dx_v = beta sum_c r_c H_c A_cv / V_v (= -beta H grad r;
        no normal component at walls), interpolated with S_v, then relocated. H_c = sum_a
        t_a t_a^T, t_a the cell's mean edge vector along logical direction a, is the cell's
        metric (h^2 I on a square cell): a stretched cell's particles move by about beta r times
        the cell's width in each direction, not by its mean size. Masses,
        velocities, energies and moments travel unchanged: mass, momentum and energy are
        conserved exactly; a smooth field carried by the particles is resampled at O(dx).
        """
        lm, d = self.lm, self.d
        vstar = transfer.p2g_cell(lm, store, store.extra["volume"], self.shape)[:, 0]
        if self.coverage0 is not None:
            # r_c = (V*_c - V*_c^0) / V_c: the seeded coverage is the target, so that an
            # initial equilibrium is not resampled (on non-affine cells the seeded coverage
            # is not 1: the unseeded Rayleigh-Taylor layer, balanced, still reached
            # |u| = 2.6e-3 on the jittered mesh by t = 0.5, shifted towards V* = V)
            coverage = (vstar - self.coverage0) / self.volume0
        else:
            coverage = vstar / self.volume0 - 1.0
        if self._vertex_volume is None:    # V_v = sum_c V_c / 2^d
            self._scalar.x.array[:] = np.bincount(
                lm.cell_dofs.ravel(), weights=np.repeat(self.volume0 / 2**d, 2**d),
                minlength=self._scalar.x.array.size)
            self._vertex_volume = lm.complete_vertex_sums(self._scalar, 1).copy()
        # H_c (d x d per cell) formed per call, not held through the step (72 B per cell in 3D)
        t = operators.edge_vectors(self.x0)
        metric = np.einsum("cai,caj->cij", t, t)
        del t
        w = self._work.x.array.reshape(-1, d)
        w[:] = 0.0
        operators.metric_to_vertex(metric, self.a0, coverage, lm.cell_dofs, w)
        del metric
        lm.complete_vertex_sums(self._work, d)
        w *= (beta / self._vertex_volume)[:, None]
        wd, Q = lm.wall_constraints
        if wd.size:
            w[wd] -= np.einsum("nij,nj->ni", Q, w[wd])
        self._work.x.scatter_forward()
        x_new = transfer.g2p_vertex(lm, store, self._work)
        x_new += store.x     # x + dx in place: one (n, d) array, not two
        return particles.relocate(lm, store, x_new)

    def destroy(self) -> None:
        """Free the PETSc objects now, on every rank (collective). Why: left to the garbage
        collector, the projection's GAMG hierarchy was destroyed at a different moment on
        each rank (its cycles are collected when a rank's allocations say so), inside
        another collective call of the next run in the same process: two ranks hung in the
        step preconditioner's set-up."""
        if self._ksp is not None:
            self._ksp.destroy()
        if self._field_ksp is not None:
            self._field_finalizer()
        if self._mat is not None:
            self._mat.destroy()
        for v in self._budget_vecs or ():
            v.destroy()
        self._budget_vecs = None
        if self.magnetic:
            self.projection.destroy()


def _particle_energies(store) -> np.ndarray:
    """This rank's particle kinetic and internal energy, (2,)."""
    m = store.mass
    return np.array([0.5 * float(np.einsum("p,pi,pi->", m, store.velocity, store.velocity)),
                     float(m @ store.energy)])


@njit(cache=True)
def _cell_min(cells, values, out):
    """out[c] = min(out[c], values[p]) over the particles p of cell c."""
    for p in range(cells.shape[0]):
        c = cells[p]
        if values[p] < out[c]:
            out[c] = values[p]


@njit(cache=True)
def _gather_update_moments(kind, cells, xi, g, neighbours, wall_lo, wall_hi, moment, mass,
                           interpolate, vp):
    """moment_p *= rho1_p / rho0_p; with ``interpolate`` then moment_p += (m_p / rho1_p) dM_p
    (else ``vp`` gets m_p / rho1_p), each particle's row (dM, rho0, rho1) of the cell gather
    made where it is used (``g``: those columns with their halo): the arithmetic of the
    array form, particle by particle, no (n, d + 2) gather."""
    m = g.shape[1]
    row = np.empty(m)
    for p in range(cells.shape[0]):
        transfer.gather_cell_row(kind, cells, xi, g, neighbours, wall_lo, wall_hi, p, row)
        r1 = row[m - 1]
        fac = row[m - 2] / r1
        v = mass[p] / r1
        for k in range(moment.shape[1]):
            moment[p, k] *= fac
            if interpolate:
                moment[p, k] += v * row[k]
        if not interpolate:
            vp[p] = v


def _destroy_all(*objects) -> None:
    for obj in objects:
        obj.destroy()


class _CellMassOperator:
    """The particle-weighted cell mass matrix as a PETSc Python (shell) matrix, acting on the
    owned cells' d-vectors y (interleaved, cell-major):

        (A y)_c = sum_p V_p W_c(x_p) sum_c' W_c'(x_p) y_c'  (+ y_c where no particle reaches c),

    i.e. P2G(V_p G2P(y)) (collective); diag A_c = sum_p V_p W_c(x_p)^2 for Jacobi (summed
    per stencil entry: on a periodic direction of fewer than 3 cells, where two entries are
    the same cell, it is only approximate, which affects the preconditioner, not A).
    """

    def __init__(self, lm, shape: str, d: int):
        self.lm, self.shape, self.d = lm, shape, d
        self.store = self.vp = None

    def update(self, store, vp: np.ndarray) -> None:
        """Take the particles' current positions and volumes; recompute the diagonal."""
        self.store, self.vp = store, np.ascontiguousarray(vp, dtype=float)
        self.diag = transfer.p2g_cell_squared(self.lm, store, self.vp, self.shape)
        self.empty = self.diag == 0.0

    def mult(self, mat, x, y) -> None:
        yc = x.array_r.reshape(-1, self.d)
        g = transfer.g2p_cell(self.lm, self.store, yc, self.shape)
        out = transfer.p2g_cell(self.lm, self.store, self.vp[:, None] * g, self.shape)
        out[self.empty] = yc[self.empty]
        y.array[:] = out.ravel()

    def getDiagonal(self, mat, diag) -> None:
        diag.array[:] = np.repeat(np.where(self.empty, 1.0, self.diag), self.d)


class _LatticePreconditioner:
    """A PCG preconditioner of the particle-weighted cell mass matrix A
    (:class:`_CellMassOperator`) for the seeded particle lattice (PETSc Python PC,
    collective): y = K^{-1} x with

        K = K_0 (x) ... (x) K_{d-1},   (K_a)_{ii'} = sum_{c in plane i, c' in plane i'} A_cc'

    the Kronecker product of A's marginals along the logical axes (plane i of axis a: the
    cells of logical index i along a), on each of the d components alike. A regular lattice
    of particles of equal volume in the cells of a box mesh (uniform or separably graded)
    has A = V M_0 (x) M_1 (x) ... (1D shape products along each axis), whose marginals are
    the M_a up to factors: K is A up to a factor (which PCG does not see) and CG converges in
    a few iterations; for other particle sets K is an SPD approximation, and CG converges to
    the same tolerance either way. A couples planes at most 2 apart, so the columns of K_a
    of the planes i' = r mod k_a (k_a >= 5) come from one product A X, and since A acts on
    each component alike, component a carries axis a: max_a k_a products in all. Applying
    K^{-1} takes the whole field on every rank (an allreduce of N d values) and the
    Cholesky factors of the K_a (n_a x n_a).
    """

    def __init__(self, lm, mat, d: int):
        import scipy.linalg as sla

        self.lm, self.d, self.dims = lm, d, tuple(int(n) for n in lm.ncells)
        self.gid = np.ravel_multi_index(tuple(np.asarray(lm.cell_ijk, dtype=np.int64).T),
                                        self.dims)
        ijk = np.asarray(lm.cell_ijk, dtype=np.int64)
        ks = [self._spacing(n, per) for n, per in zip(self.dims, lm.periodic, strict=True)]
        marg = [np.zeros((n, n)) for n in self.dims]
        x, y = mat.createVecs()
        try:
            for r in range(max(ks)):
                X = np.zeros((len(ijk), d))
                for a in range(d):
                    if r < ks[a]:
                        X[:, a] = (ijk[:, a] % ks[a] == r)
                x.array[:] = X.ravel()
                mat.mult(x, y)
                Y = y.array_r.reshape(-1, d)
                for a in range(d):
                    if r >= ks[a]:
                        continue
                    plane = np.bincount(ijk[:, a], weights=Y[:, a], minlength=self.dims[a])
                    plane = lm.comm.allreduce(plane, op=MPI.SUM)
                    self._columns(marg[a], plane, r, ks[a], lm.periodic[a])
        finally:
            x.destroy()
            y.destroy()
        self.factors = [sla.cho_factor(0.5 * (m + m.T), check_finite=False) for m in marg]

    @staticmethod
    def _spacing(n: int, periodic: bool) -> int:
        """k: planes i' = r mod k are >= 5 apart (also across a periodic seam), or k = n."""
        if not periodic:
            return min(5, n)
        return next((k for k in range(5, n + 1) if n % k == 0), n)

    @staticmethod
    def _columns(m, plane, r, k, periodic) -> None:
        """Columns i' = r mod k of the marginal m from the plane sums of A X (rows within 2
        of i'; every row when k = n)."""
        n = m.shape[0]
        for col in range(r, n, k):
            if k == n:
                m[:, col] = plane
                continue
            for off in range(-2, 3):
                row = col + off
                if periodic:
                    row %= n
                elif not 0 <= row < n:
                    continue
                m[row, col] = plane[row]

    def apply(self, pc, x, y) -> None:
        import scipy.linalg as sla

        d, dims = self.d, self.dims
        full = np.zeros((int(np.prod(dims)), d))
        full[self.gid] = x.array_r.reshape(-1, d)
        full = self.lm.comm.allreduce(full, op=MPI.SUM) if self.lm.comm.size > 1 else full
        g = full.reshape(*dims, d)
        for a, fac in enumerate(self.factors):
            g = np.moveaxis(g, a, 0)
            shape = g.shape
            g = sla.cho_solve(fac, g.reshape(shape[0], -1), check_finite=False).reshape(shape)
            g = np.moveaxis(g, 0, a)
        y.array[:] = g.reshape(-1, d)[self.gid].ravel()
