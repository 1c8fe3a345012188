"""The implicit Lagrangian grid step, solved Jacobian-free with PETSc SNES.

Unknown: the vertex velocities u^{n+1} (owned Q1 dofs, d components). The mesh moves with the
fluid over the step, x^{n+1} = x^n + dt u^theta, u^theta = theta u^{n+1} + (1 - theta) u^n, cell
masses fixed; the residual is

    R(u^{n+1}) = M (u^{n+1} - u^n) - dt F(u^theta),

M the particle-weighted consistent mass matrix (or its lumped diagonal), F the vertex forces of
the scene's physics terms (:mod:`flipfem.grid.physics`). Boundary conditions enter as rows of R:
zero normal velocity at walls (R_v <- (I - Q_v) R_v + Q_v u_v, Q_v the projector onto the
wall normals) and u_s = u_master at periodic slave vertices.

Newton-Krylov: the Jacobian is never formed. J v = (R(u + h v) - R(u)) / h (the paper's
"numerical differentiation, matrix-free"; PETSc's MatMFFD, ``-snes_mf_operator``), GMRES or CR,
preconditioned by ``solver.preconditioner``: the inverse of d x d vertex blocks (the mass
matrix diagonal plus the acoustic stiffness of the pressure term: block Jacobi), or an
assembled approximation of the Jacobian inverted by algebraic multigrid
(:mod:`flipfem.grid.preconditioner`).

Hourglass viscosity (``solver.hourglass``, :mod:`flipfem.grid.physics.hourglass`): a force on the
grid-scale hourglass patterns of the vertex velocity, whose work goes into the cells' internal
energy, so total energy stays conserved at theta = 1/2. It suppresses the finite-grid (ringing)
instability, which grows in exactly these patterns and which theta does not damp.

Every step's SNES uses the options prefix ``flipfem_step_`` (so
``-flipfem_step_snes_monitor`` etc. work from the command line); the converged reason is
checked by the caller.
"""

from __future__ import annotations

import numpy as np
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from flipfem import compat
from flipfem.grid import operators
from flipfem.grid.physics import TERMS
from flipfem.grid.physics.hourglass import Hourglass
from flipfem.grid.preconditioner import SchurAMG, VertexAMG
from flipfem.grid.state import Geometry, GridState, StepResult

OPTIONS_PREFIX = "flipfem_step_"
#: solver.preconditioner -> AMG of the Schur complement (:mod:`flipfem.grid.preconditioner`)
SCHUR_AMG = {"schur_hypre": "hypre", "schur_gamg": "gamg"}
VERTEX_AMG = {"vertex_hypre": "hypre", "vertex_gamg": "gamg"}


class LagrangianStep:
    """The implicit grid step of a scene on a mesh (collective construction)."""

    def __init__(self, lm, scene):
        self.lm, self.scene = lm, scene
        self.comm = lm.comm
        self._epoch = 0           # begin / solve / prescribe: what a residual's state rests on
        self.d = lm.dim
        s = scene.solver
        self.theta = s.theta
        self.terms = [TERMS[t](scene, lm) for t in scene.physics.terms if t in TERMS]
        #: kinematic mode (a prescribed flow, :mod:`flipfem.problems.kinematic`): :meth:`prescribe`
        #: replaces :meth:`solve`, and no hourglass force acts on a flow nothing accelerates
        self.kinematic = scene.kinematic.enabled
        if s.hourglass > 0.0 and not self.kinematic:
            self.terms.append(Hourglass(scene, lm, s.hourglass))
        if s.well_balanced:
            from flipfem.grid.physics.balance import Balance

            self.terms.append(Balance(scene, lm))
        self.V = lm.vector_space("Q1")
        imap = self.V.dofmap.index_map
        self.n_owned = imap.size_local
        self.n_local = imap.size_local + imap.num_ghosts
        self._u = fem.Function(self.V)
        self._f = fem.Function(self.V)
        self._pf = lm.periodic_fold
        self.wall_projection = s.wall_projection
        self._wall_ksp = self._wall_op = None
        self._walls()
        self._blocks_imap = imap
        #: solver.predictor: the Newton iteration's initial guess (:meth:`predict`)
        self.predictor = s.predictor
        #: the last converged solve's (u^{n+1} - u^n over the owned dofs, dt), the
        #: extrapolating predictor's history (a checkpoint holds it); None before one
        self.history = None
        self._step_history = None
        self._build_snes(s)

    def _walls(self) -> None:
        """The wall vertices and their normal projectors, whether any rank has walls (a
        collective is then taken by all), and the directions no wall constrains (momentum is
        restored exactly along them)."""
        self.wall_dofs, self.wall_q = self.lm.wall_constraints
        self._walls_anywhere = self.comm.allreduce(self.wall_dofs.size, op=MPI.SUM) > 0
        free = np.abs(self.wall_q).sum(axis=(0, 2)) if self.wall_q.size else np.zeros(self.d)
        free = self.comm.allreduce(free, op=MPI.SUM)
        self.free_directions = np.flatnonzero(free == 0)

    # -- PETSc objects ----------------------------------------------------------------------------
    def _build_snes(self, s) -> None:
        n = self.n_owned * self.d
        self.x = PETSc.Vec().createMPI((n, None), bsize=self.d, comm=self.comm)
        self.r = self.x.duplicate()
        snes = PETSc.SNES().create(self.comm)
        snes.setOptionsPrefix(OPTIONS_PREFIX)
        snes.setFunction(self._snes_residual, self.r)
        # J v by PETSc's MatMFFD (-snes_mf_operator: the preconditioner keeps its own matrix);
        # -flipfem_step_jacobian_mffd 0 selects the hand-written _FDJacobian, kept for
        # comparison: the same Krylov counts (KH 32^2, CFL 0.5 / 8 / 32: 16 / 114.5 / 800
        # against 15.5 / 112.5 / 800 with block Jacobi) and cost (benchmarks/RESULTS.md)
        self._mffd = PETSc.Options().getBool(OPTIONS_PREFIX + "jacobian_mffd", True)
        self.J = PETSc.Mat().createPython(((n, None), (n, None)), _FDJacobian(self),
                                          comm=self.comm)
        self.J.setUp()
        snes.setJacobian(self._snes_jacobian, self.J, self.J)
        snes.setTolerances(rtol=s.snes_rtol, atol=s.snes_atol, max_it=s.snes_max_it)
        ksp = snes.getKSP()
        ksp.setType(s.ksp_type)
        # the finite-difference products carry round-off ~ sqrt(eps) |R|: an absolute floor
        # below the nonlinear one, and tolerance of a Krylov breakdown at that floor (the
        # Newton iteration then judges the step by the residual itself)
        ksp.setTolerances(rtol=s.ksp_rtol, atol=0.1 * s.snes_atol, max_it=s.ksp_max_it)
        snes.setMaxLinearSolveFailures(s.snes_max_it)
        self._set_preconditioner(ksp.getPC(), s.preconditioner)
        opts, mf_key = PETSc.Options(), OPTIONS_PREFIX + "snes_mf_operator"
        own_mf = self._mffd and not opts.hasName(mf_key)
        if own_mf:       # SNES replaces the operator by MatMFFD, keeps self.J as the Pmat
            opts.setValue(mf_key, True)
        snes.setFromOptions()
        if own_mf:
            opts.delValue(mf_key)
        self.snes = snes
        # newtonls evaluates F(x) (the line search's accepted point) just before J(x)
        self._f_before_j = snes.getType() == "newtonls"
        # (rtol, atol, stol, max_it) as the scene and the command line set them
        self._tolerances = snes.getTolerances()
        # -flipfem_step_pc_lag: build an assembled preconditioner once per step (at u^n), not
        # at every Newton iterate
        self._pc_lag = PETSc.Options().getBool(OPTIONS_PREFIX + "pc_lag", False)

    def _set_preconditioner(self, pc, name: str) -> None:
        """The Krylov solve's preconditioner ``solver.preconditioner``: the assembled Jacobian
        approximation inverted by AMG (:mod:`flipfem.grid.preconditioner`), block Jacobi, or
        none."""
        if name in SCHUR_AMG:
            self._pc = SchurAMG(self, SCHUR_AMG[name])
        elif name in VERTEX_AMG:
            self._pc = VertexAMG(self, VERTEX_AMG[name])
        else:
            self._pc = _BlockJacobi(self)
        if name == "none":
            pc.setType("none")
        else:
            pc.setType(PETSc.PC.Type.PYTHON)
            pc.setPythonContext(self._pc)

    def destroy(self) -> None:
        for obj in (self.snes, self.J, self.x, self.r):
            obj.destroy()
        if self._wall_ksp is not None:
            self._wall_ksp.destroy()
            self._wall_op.destroy()
        if hasattr(self._pc, "free"):
            self._pc.free()
        for term in self.terms:
            if hasattr(term, "destroy"):
                term.destroy()

    # -- residual -------------------------------------------------------------------------------
    def _wall_projection(self, M: PETSc.Mat, u_owned: np.ndarray) -> np.ndarray:
        """u^n with the wall conditions by the mass matrix (``solver.wall_projection =
        "mass_matrix"``; collective): the M-orthogonal projection of the deposited u onto
        the velocities with Q u = 0 at the wall vertices, i.e. the particle-weighted least
        squares fit min sum_p m_p |u(x_p) - u_p|^2 among those, solved as

            (P M P + Q) u = P M u_dep,      P = I - Q at the wall vertices (I elsewhere)

        by CG with M's diagonal as the preconditioner (Q u = 0 follows: Q P = 0). Then
        u_dep M u_dep = u M u + (u_dep - u) M (u_dep - u): the kinetic energy the walls take
        out of the particles (G2P interpolates u^{n+1} - u_dep) is a loss. The pointwise
        removal of the normal components (the default) is not M-orthogonal and can gain
        energy: a Sedov blast between symmetry walls gained 8.3e-4 of E in its first 6
        steps (benchmarks/bench_orszag_energy.py --scene sedov)."""
        d, w, Q = self.d, self.wall_dofs, self.wall_q
        x, b = M.createVecs()
        x.array[:] = u_owned.ravel()
        M.mult(x, b)
        bb = b.array.reshape(-1, d)
        bb[w] -= np.einsum("nij,nj->ni", Q, bb[w])
        xx = x.array.reshape(-1, d)
        xx[w] -= np.einsum("nij,nj->ni", Q, xx[w])
        if self._wall_ksp is None:
            A = PETSc.Mat().createPython((M.getSizes()[0], M.getSizes()[1]),
                                         _WallProjected(self), comm=self.comm)
            A.setUp()
            ksp = PETSc.KSP().create(self.comm)
            ksp.setOptionsPrefix(OPTIONS_PREFIX + "walls_")
            ksp.setType("cg")
            ksp.getPC().setType("jacobi")
            ksp.setTolerances(rtol=1e-14, atol=1e-300, max_it=1000)
            ksp.setInitialGuessNonzero(True)
            ksp.setFromOptions()
            self._wall_ksp, self._wall_op = ksp, A
        self._wall_op.getPythonContext().M = M
        self._wall_ksp.setOperators(self._wall_op, M)
        self._wall_ksp.solve(b, x)
        reason = self._wall_ksp.getConvergedReason()
        self._wall_ksp.reset()
        if reason <= 0:
            raise RuntimeError(f"the wall projection of u^n failed (KSP reason {reason})")
        out = x.array.reshape(-1, d).copy()
        x.destroy()
        b.destroy()
        return out

    def _local_velocity(self, u_owned: np.ndarray) -> np.ndarray:
        """Owned values -> local (owned + ghost) array, slaves set to their masters."""
        d = self.d
        ua = self._u.x.array.reshape(-1, d)
        ua[: self.n_owned] = u_owned
        if self._pf.active:
            ua[self._pf.slaves] = self._pf.master_values(self._u.x.array, d)
        self._u.x.scatter_forward()
        return ua

    def geometry(self, utheta_local: np.ndarray, dt: float) -> Geometry:
        """x^{n+1} = x^n + dt u^theta: dx, V^{n+1} and the step-averaged A (Simpson)."""
        dx, v1, abar = operators.step_geometry(self.grid.x0, self.grid.a0, utheta_local,
                                               self.lm.cell_dofs, dt)
        return Geometry(dx=dx, v1=v1, abar=abar, dt=dt, utheta=utheta_local)

    def residual(self, u_owned: np.ndarray) -> np.ndarray:
        """R(u) on the owned dofs, shape (n_owned, d); NaN where the mesh would tangle.

        The compiled residual (:mod:`flipfem.grid.physics.fused`) when every term is one it fuses
        (created at the first evaluation: collective), else the terms' own methods
        (:func:`flipfem.grid.physics.reference.residual`)."""
        fused = getattr(self, "_fused", None)
        if fused is None:
            from flipfem.grid.physics import fused as fz

            fused = self._fused = fz.FusedResidual(self) if fz.supported(self.terms) else False
        if fused is False:
            from flipfem.grid.physics import reference

            R = reference.residual(self, u_owned)
        else:
            R, self.geo = fused.residual(u_owned)
        # R itself, not its sums: they cost 0.45 ms an evaluation (Orszag-Tang 128^2), and
        # are wanted once a step; the callers do not write into R
        self._last_evaluation = (self._epoch, np.array(u_owned, dtype=np.float64, copy=True), R)
        return R

    def _evaluated_at(self, u_owned: np.ndarray) -> np.ndarray | None:
        """R of the last residual evaluation if it was at ``u_owned`` in this try of this
        step (the terms' state is then that of u_owned), else None. The SNES's last
        evaluation before the Jacobian (newtonls), and before it returns a converged
        solve, is at the iterate it hands on: evaluating there again (the preconditioner's
        update; the momentum restoration, or the final state where there is none) was 2 of
        the 12 evaluations of a 1-Newton step (2D field loop).

        Local, no reduction: the callers ask only where PETSc's Newton iteration makes that
        last evaluation at the same global vector, so that every rank answers alike (an
        evaluation has halo exchanges: every rank evaluates or none). After a failed solve
        the last evaluation may be a Jacobian product's, x + h v, which can equal x on one
        rank's part (v = 0 there) and not on another's: the step's final state is then
        evaluated anew; so is the state at a u1 the momentum restoration shifted (a shift
        below the rounding of one rank's velocities leaves its part unchanged)."""
        last = getattr(self, "_last_evaluation", None)
        if (last is None or last[0] != self._epoch or last[1].shape != u_owned.shape
                or not np.array_equal(last[1], u_owned)):
            return None
        return last[2]

    def _mass_times(self, du: np.ndarray) -> np.ndarray:
        M = self.grid.mass_matrix
        if M is None:
            return self.grid.lumped_mass[: self.n_owned, None] * du
        self._mx.array[:] = du.ravel()
        M.mult(self._mx, self._my)
        return self._my.array.reshape(-1, self.d).copy()

    def _constrain(self, R: np.ndarray, u: np.ndarray) -> np.ndarray:
        w, Q = self.wall_dofs, self.wall_q
        if w.size:
            Rw = R[w]
            R[w] = Rw - np.einsum("nij,nj->ni", Q, Rw) + np.einsum("nij,nj->ni", Q, u[w])
        if self._pf.active:
            s = self._pf.slaves
            R[s] = u[s] - self._pf.master_values(np.ascontiguousarray(u).ravel(), self.d)
        return R

    # -- SNES callbacks -------------------------------------------------------------------------
    def _snes_residual(self, snes, x, f) -> None:
        R = self.residual(x.getArray(readonly=True).reshape(-1, self.d))
        if self.tangled_here:  # an inverted cell here: NaN rows, which PETSc's norms spread
            f.getArray()[:] = np.nan   # to every rank (SNES stops with DIVERGED_FNORM_NAN)
        else:
            f.getArray()[:] = R.ravel()

    def _snes_jacobian(self, snes, x, J, P) -> None:
        rebuild = getattr(self._pc, "assembled", False) and (self._pc_fresh or not self._pc_lag)
        if self._mffd:                    # MatMFFD takes its base (x, F(x)) from the SNES
            J.assemble()
            if rebuild:                   # the terms' state at x, for the preconditioner
                xa = x.getArray(readonly=True).reshape(-1, self.d)
                if not self._f_before_j or self._evaluated_at(xa) is None:
                    self.residual(xa)
        else:
            J.getPythonContext().set_base(x)
        if rebuild:
            self._pc.update(self.geo)     # an assembled preconditioner, at this iterate
            self._pc_fresh = False

    # -- the step ---------------------------------------------------------------------------------
    def begin(self, grid: GridState) -> None:
        """Set the step-start state (terms, preconditioner blocks need dt: see solve).

        The boundary conditions hold for u^n too: its normal component at wall vertices is
        removed (in place), so that the mesh never moves through a wall and the particles
        near it feel the wall through Delta u.
        """
        self.grid = grid
        self._epoch += 1
        self._step_history = self.history   # the tries of this step extrapolate the last one
        grid.u0_particles = grid.u0.copy()
        w, Q = self.wall_dofs, self.wall_q
        if self._walls_anywhere:  # collective: a rank without wall vertices takes part too
            u0 = grid.u0[: self.n_owned]
            if self.wall_projection == "mass_matrix" and grid.mass_matrix is not None:
                u0 = self._wall_projection(grid.mass_matrix, u0)
            else:
                u0[w] -= np.einsum("nij,nj->ni", Q, u0[w])
            grid.u0[:] = self._local_velocity(u0)
        for term in self.terms:
            term.begin(grid)
        if grid.mass_matrix is not None and not hasattr(self, "_mx"):
            self._mx, self._my = grid.mass_matrix.createVecs()

    def solve(self, dt: float) -> StepResult:
        """Solve R(u^{n+1}) = 0 from the initial guess of :meth:`predict` (collective); a
        solve from a predicted guess that fails is done again from u^n."""
        self.dt = dt
        self._epoch += 1
        self._pc.setup(dt)
        self._krylov_type()
        u0 = self.grid.u0[: self.n_owned]
        guess = self.predict(dt)
        self.x.getArray()[:] = (u0 if guess is None else guess).ravel()
        self._pc_fresh = True
        self.snes.solve(None, self.x)
        spent = (0, 0)        # the iterations of a failed solve from the prediction
        if guess is not None and self.snes.getConvergedReason() <= 0:
            spent = (self.snes.getIterationNumber(), self.snes.getLinearSolveIterations())
            self.snes.setTolerances(rtol=self._tolerances[0], atol=self._tolerances[1])
            self.x.getArray()[:] = u0.ravel()
            self._pc_fresh = True
            self.snes.solve(None, self.x)
        if hasattr(self._pc, "release"):  # rebuilt at the next step's first Newton iterate
            self._pc.release()
        reason = self.snes.getConvergedReason()
        ksp = self.snes.getKSP()     # the last linear solve, for :meth:`failure`
        self.ksp_reason, self.ksp_iterations = ksp.getConvergedReason(), ksp.getIterationNumber()
        # the Krylov basis (flexible GMRES: two vectors per iteration) is not held through
        # G2P and the next P2G: KSPSetUp makes it anew at the next Newton iterate (the SNES
        # sets the operators at each one). 3D MHD, 2^3 particles per cell: 1.0 KB per cell
        self.snes.getKSP().reset()
        u1 = self.x.getArray(readonly=True).reshape(-1, self.d).copy()
        ok = reason > 0
        if ok:
            u1 = self._restore_momentum(u1)
            if self.predictor != "none":
                self.history = (u1 - u0, dt)
        # the final state reuses the SNES's last evaluation only where u1 is the SNES's own
        # solution: a restored u1 is evaluated anew on every rank (the uniform shift can vanish
        # in the rounding on one rank's part and not on another's: their answers differed)
        reuse = ok and self.free_directions.size == 0
        return self._finish(u1, ok, reason, spent[0] + self.snes.getIterationNumber(),
                            spent[1] + self.snes.getLinearSolveIterations(), reuse=reuse)

    def predict(self, dt: float) -> np.ndarray | None:
        """The Newton iteration's initial guess over the owned dofs (collective), by
        ``solver.predictor``: None for u^n (none, and before the first converged step), or u^n +
        (dt / dt_{n-1}) (u^{n} - u^{n-1}), the last converged step's change (extrapolate:
        the grid acceleration of the last step; u^n is this step's deposit, the change the
        last step's solution minus its own start).

        SNES's rtol is relative to the residual of its initial guess: a guess better than u^n
        would tighten it, a worse one loosen it. With a predicted guess the SNES stops
        instead at max(atol, rtol |R(u^n)|) (one more residual evaluation), the threshold of
        the solve from u^n, so the answer meets the same absolute residual."""
        u0 = self.grid.u0[: self.n_owned]
        rtol, atol = self._tolerances[:2]
        h = self._step_history
        if self.predictor == "none" or h is None:
            self.snes.setTolerances(rtol=rtol, atol=atol)
            return None
        du, dt_prev = h
        R = self.residual(u0)
        local = np.nan if self.tangled_here else float(np.sum(R * R))
        r0 = float(np.sqrt(self.comm.allreduce(local, op=MPI.SUM)))
        if not np.isfinite(r0):
            self.snes.setTolerances(rtol=rtol, atol=atol)
            return None
        self.snes.setTolerances(rtol=0.0, atol=max(atol, rtol * r0))
        return u0 + (dt / dt_prev) * du

    def prescribe(self, dt: float, utheta: np.ndarray) -> StepResult:
        """Kinematic mode: the mesh moves with a given u^theta, x^{n+1} = x^n + dt u^theta;
        no momentum equation is solved (collective).

        u^{n+1} = (u^theta - (1 - theta) u^n) / theta (u^n = grid.u0, the flow at the step's
        start, set by the caller), so that the terms evaluated at it (one residual
        evaluation: frozen-in flux B^{n+1}, e^{n+1} from the p dV work, resistivity) see
        exactly this motion; their forces are not used.

        Args:
            utheta: the vertex velocity of the step at the local dofs, (n_local_dofs, d).
        """
        self.dt = dt
        self._epoch += 1
        n, th = self.n_owned, self.theta
        u1 = (utheta[:n] - (1.0 - th) * self.grid.u0[:n]) / th
        return self._finish(u1, True, 0, 0, 0)

    def _finish(self, u1, ok, reason, iterations, krylov, reuse=False) -> StepResult:
        """The terms' state at u^{n+1} and the step's result (collective); ``reuse``: u1 is
        the converged SNES's solution, whose evaluation may be reused."""
        # the final state of the terms (p*, e^{n+1}) at the solution
        R = self._evaluated_at(u1) if reuse else None
        norm2 = float(np.sum(R * R)) if R is not None else float(np.sum(self.residual(u1)**2))
        # the held u and R are not needed after this (3D MHD: 48 B a vertex through G2P/P2G)
        self._last_evaluation = None
        for term in self.terms:  # updates made once per step, at the solution (resistivity)
            if hasattr(term, "finish"):
                term.finish(self.geo, self.terms)
        # the one reduction of the step's verdict: |R|^2 and whether any rank's mesh tangles
        glob = self.comm.allreduce(np.array([norm2, float(self.tangled_here)]),
                                   op=MPI.SUM)
        rnorm, self.tangled = float(np.sqrt(glob[0])), bool(glob[1] > 0)
        ua = self._local_velocity(u1).copy()
        ut = self.theta * ua + (1.0 - self.theta) * self.grid.u0
        energy = next((t.e1 for t in self.terms if hasattr(t, "e1")), None)
        if energy is not None:  # dissipative terms (hourglass control) heat the cells
            for t in self.terms:
                if hasattr(t, "heat"):
                    energy = energy + t.heat
        mag = next((t for t in self.terms if hasattr(t, "B1")), None)
        return StepResult(converged=ok and not self.tangled, reason=reason,
                          snes_iterations=iterations, krylov_iterations=krylov,
                          u1=ua, utheta=ut, cell_energy=energy, residual_norm=rnorm,
                          volume1=self.geo.v1,
                          magnetic_field=None if mag is None else mag.B1,
                          gradient_map=None if mag is None else mag.gradient_map())

    def failure(self, result: StepResult) -> tuple[str, str]:
        """Why the solve of a step that did not converge failed, for the user: (the reason,
        with PETSc's numeric code and enum name, and for a failed linear solve the last KSP's
        reason and iterations; what to change: the scene keys that would help, with their
        values)."""
        s, t = self.scene.solver, self.scene.time
        step = f"time.dt (now {t.dt:g})" if t.dt is not None else f"time.cfl (now {t.cfl:g})"
        smaller = f"lower {step} or raise solver.retries (now {s.retries})"
        code = int(result.reason)
        why = f"SNES reason {code} {reason_name(PETSc.SNES.ConvergedReason, code)}"
        if code > 0 or self.kinematic:
            if self.tangled:
                return why + ", but a cell would invert", smaller
            return why, smaller
        R = PETSc.SNES.ConvergedReason
        if code == R.DIVERGED_LINEAR_SOLVE:
            k = int(getattr(self, "ksp_reason", 0))
            why += (f": KSP reason {k} {reason_name(PETSc.KSP.ConvergedReason, k)} after "
                    f"{getattr(self, 'ksp_iterations', 0)} iterations")
            if k == PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT:
                return why, (f"raise solver.ksp_max_it (now {s.ksp_max_it}) or "
                             f"solver.ksp_rtol (now {s.ksp_rtol:g}), try another "
                             f"solver.preconditioner (now {s.preconditioner!r}), or {smaller}")
            return why, (f"try another solver.preconditioner (now {s.preconditioner!r}) or "
                         f"solver.ksp_type (now {s.ksp_type!r}), or {smaller}")
        if code == R.DIVERGED_MAX_IT:
            return why, (f"raise solver.snes_max_it (now {s.snes_max_it}) or solver.snes_rtol "
                         f"(now {s.snes_rtol:g}) / solver.snes_atol (now {s.snes_atol:g}), "
                         f"or {smaller}")
        if code == R.DIVERGED_FNORM_NAN:
            return why + ": a cell would invert, or a state is not finite", smaller
        if code == R.DIVERGED_FUNCTION_COUNT:
            return why, f"raise -{OPTIONS_PREFIX}snes_max_funcs, or {smaller}"
        if code == R.DIVERGED_LINE_SEARCH:
            return why, f"try -{OPTIONS_PREFIX}snes_linesearch_type basic, or {smaller}"
        return why, smaller

    def _krylov_type(self) -> None:
        """GMRES becomes flexible GMRES under an assembled preconditioner: right
        preconditioning stops on the true residual (KH 64^2 at CFL 8 / 32: 10 / 73 Krylov
        iterations per step against 19 / 85.5 left-preconditioned), and the preconditioner
        may vary between applications (-flipfem_step_schur_ksp_type cg). A Krylov type given
        on the command line is kept."""
        s = self.scene.solver
        if PETSc.Options().hasName(OPTIONS_PREFIX + "ksp_type") or s.ksp_type != "gmres":
            return
        want = "fgmres" if getattr(self._pc, "assembled", False) else "gmres"
        ksp = self.snes.getKSP()
        if ksp.getType() != want:
            ksp.setType(want)

    def _restore_momentum(self, u1: np.ndarray) -> np.ndarray:
        """Shift u^{n+1} uniformly along wall-free directions so that the grid momentum change
        is exactly dt sum_v F_v = 0 (sum_v A_cv = 0). The residual of a converged solve has a
        nonzero sum of the order of the tolerance; a uniform shift leaves every force unchanged
        (a rigid translation of the mesh) and removes it."""
        if self.free_directions.size == 0:
            return u1
        R = self._evaluated_at(u1)
        if R is None:
            R = self.residual(u1)
        owned = np.ones(self.n_owned, bool)
        if self._pf.active:
            owned[self._pf.slaves] = False
        m = self.grid.lumped_mass[: self.n_owned]
        sums = self.comm.allreduce(np.append(R[owned].sum(axis=0), m[owned].sum()),
                                   op=MPI.SUM)
        rsum, mtot = sums[: self.d], float(sums[self.d])
        shift = np.zeros(self.d)
        a = self.free_directions
        shift[a] = -rsum[a] / mtot
        return u1 + shift[None, :]


def reason_name(enum, code: int) -> str:
    """The name of a PETSc converged reason ``code`` in petsc4py's ``enum``
    (``PETSc.SNES.ConvergedReason``, ``PETSc.KSP.ConvergedReason``): ``DIVERGED_LINEAR_SOLVE``;
    "UNKNOWN" for a code it does not name."""
    names = sorted(k for k, v in vars(enum).items() if k.isupper() and v == code)
    # CONVERGED_ITERATING is ITERATING's alias
    return next((n for n in names if n != "CONVERGED_ITERATING"), names[0] if names
                else "UNKNOWN")


def grid_energies(step: LagrangianStep, grid: GridState, res: StepResult) -> np.ndarray:
    """(kinetic, internal, magnetic) energy of the grid at both ends of one Lagrangian step,
    shape (2, 3): 1/2 u.M u over the non-slave rows (consistent mass matrix), sum m_c e_c and
    sum V_c |B_c|^2 / 2 (zero without a field) (collective)."""
    from flipfem.grid.physics.magnetic import magnetic_energy

    M = grid.mass_matrix
    pf = step.lm.periodic_fold
    n = step.n_owned

    def ke(u):
        x, y = M.createVecs()
        x.getArray()[:] = u[:n].ravel()
        M.mult(x, y)
        prod = (u[:n] * y.getArray().reshape(-1, step.d)).sum(axis=1)
        prod[pf.slaves] = 0.0
        x.destroy()       # (see preconditioner.destroy_all)
        y.destroy()
        return 0.5 * prod.sum()

    def w(B, V):
        return 0.0 if B is None else magnetic_energy(B, V)

    local = np.array([
        [ke(grid.u0), np.sum(grid.cell_mass * grid.cell_energy),
         w(grid.magnetic_field, grid.volume0)],
        [ke(res.u1), np.sum(grid.cell_mass * res.cell_energy),
         w(res.magnetic_field, res.volume1)]])
    return step.comm.allreduce(local, op=MPI.SUM)


class _WallProjected:
    """The operator P M P + Q of :meth:`LagrangianStep._wall_projection` (a PETSc Python
    matrix over the owned velocity dofs)."""

    def __init__(self, step: LagrangianStep):
        self.step = step
        self.M = None
        self._t = None

    def mult(self, mat, X, Y) -> None:
        st = self.step
        w, Q = st.wall_dofs, st.wall_q
        if self._t is None:
            self._t = X.duplicate()
        t = self._t.array.reshape(-1, st.d)
        t[:] = X.array.reshape(-1, st.d)
        qx = np.einsum("nij,nj->ni", Q, t[w])
        t[w] -= qx
        self.M.mult(self._t, Y)
        y = Y.array.reshape(-1, st.d)
        y[w] -= np.einsum("nij,nj->ni", Q, y[w])
        y[w] += qx


class _FDJacobian:
    """J v = (R(u + h v) - R(u)) / h, h = sqrt(eps) (1 + |u|) / |v| (global norms)."""

    def __init__(self, step: LagrangianStep):
        self.step = step

    def set_base(self, x) -> None:
        self.u = x.getArray(readonly=True).reshape(-1, self.step.d).copy()
        self.r = self.step.residual(self.u)
        self.unorm = x.norm()

    def mult(self, mat, x, y) -> None:
        v = x.getArray(readonly=True).reshape(-1, self.step.d)
        vnorm = x.norm()
        if vnorm == 0.0:
            y.set(0.0)
            return
        h = np.sqrt(np.finfo(float).eps) * (1.0 + self.unorm) / vnorm
        rh = self.step.residual(self.u + h * v)
        y.getArray()[:] = ((rh - self.r) / h).ravel()


class _BlockJacobi:
    """Inverse of d x d vertex blocks: mass diagonal + the terms' blocks (walls, slaves)."""

    def __init__(self, step: LagrangianStep):
        self.step = step

    def setup(self, dt: float) -> None:
        st = self.step
        d = st.d
        vec = compat.vector(st._blocks_imap, d * d)
        b = vec.array.reshape(-1, d, d)
        b[:] = 0.0
        for term in st.terms:
            term.pc_blocks(st.grid.a0, dt, st.theta, b)
        vec.scatter_reverse(compat.ADD)
        st._pf.fold(vec.array, d * d)
        blocks = b[: st.n_owned].copy()
        M = st.grid.mass_matrix
        if M is None:
            mdiag = st.grid.lumped_mass[: st.n_owned]
        else:
            diag = M.getDiagonal()
            mdiag = diag.getArray(readonly=True).reshape(-1, d)[:, 0].copy()
            diag.destroy()      # (see preconditioner.destroy_all)
        blocks += mdiag[:, None, None] * np.eye(d)[None]
        if st.scene.solver.preconditioner == "jacobi":
            blocks = blocks * np.eye(d)[None]
        w, Q = st.wall_dofs, st.wall_q
        if w.size:
            P = np.eye(d)[None] - Q
            blocks[w] = P @ blocks[w] @ P + Q
        if st._pf.active:
            blocks[st._pf.slaves] = np.eye(d)
        self.inv = np.linalg.inv(blocks)

    def apply(self, pc, x, y) -> None:
        v = x.getArray(readonly=True).reshape(-1, self.step.d)
        y.getArray()[:] = np.einsum("nij,nj->ni", self.inv, v).ravel()
