"""Running a scene: mesh, particles, the FLIP cycle step after step, diagnostics and output.

One step (docs/method.md, "The FLIP cycle"): P2G (:class:`flipfem.run.flip.Transfer`), the
implicit Lagrangian grid solve (:class:`flipfem.grid.solver.LagrangianStep`), G2P of the changes,
move and relocate. A step that fails after P2G (the nonlinear solve does not converge, the mesh
would tangle, the resistive or field-transfer solve fails, a particle is lost) is undone and
retried with dt/2 (``solver.retries`` times); a failure of P2G itself (the mass-matrix solve
with a vertex without particles, the projection) cannot be helped by a smaller step. Either
way a checkpoint and the particles are written to the run folder and :class:`SolverFailure` is
raised (the CLI exits with status 3). SIGTERM and SIGINT end the run after the current step
with a checkpoint (:class:`RunInterrupted`, exit status 4); :mod:`flipfem.run.checkpoint` holds
everything a continued run needs (``run(..., restart=...)``).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np
from mpi4py import MPI
from numba import njit

from flipfem.geometry import mesh
from flipfem.options import SceneError
from flipfem.particles import store as particles
from flipfem.problems import conditions
from flipfem.run import diagnostics, io
from flipfem.run.health import RunHealth


class SolverFailure(RuntimeError):
    """A step failed even after its retries; the state was written before this is raised."""


class RunDegraded(RuntimeError):
    """``--strict``: the run finished, but with the warnings of :mod:`flipfem.run.health`
    (its outputs are complete; exit status 3)."""


class RunInterrupted(RuntimeError):
    """SIGTERM or SIGINT stopped the run after a step; a checkpoint was written."""


#: failures inside a step that end the step (retried, then a clean exit), not bugs
STEP_ERRORS = (RuntimeError, FloatingPointError, np.linalg.LinAlgError)


def totals(store: particles.ParticleStore, comm: MPI.Comm = MPI.COMM_WORLD) -> dict:
    """Global conserved totals of the particles (collective): mass, momentum, energies."""
    m = store.mass
    u = store.velocity
    d = u.shape[1]
    local = np.zeros(8)
    local[0] = m.sum()
    local[1:1 + d] = (m[:, None] * u).sum(axis=0)
    local[4:4 + d] = 0.5 * (m[:, None] * u**2).sum(axis=0)
    local[7] = (m * store.energy).sum()
    g = np.empty_like(local)
    comm.Allreduce(local, g, op=MPI.SUM)
    kin = g[4:7]
    return {"mass": g[0], "momentum_x": g[1], "momentum_y": g[2], "momentum_z": g[3],
            "kinetic_x": kin[0], "kinetic_y": kin[1], "kinetic_z": kin[2],
            "kinetic": kin.sum(), "internal": g[7], "magnetic": 0.0,
            "total": kin.sum() + g[7]}


class Simulation:
    """A scene's mesh, particles and FLIP cycle (collective construction)."""

    def __init__(self, scene, comm: MPI.Comm = MPI.COMM_WORLD, lm=None, store=None):
        from flipfem.grid import solver
        from flipfem.run import flip

        _check_terms(scene)
        self.scene, self.comm = scene, comm
        self.lm = lm or mesh.from_scene(scene, comm)
        self.store = store if store is not None else conditions.seed(self.lm, scene)
        if store is None:
            self._check_seeded()
        self.transfer = flip.Transfer(self.lm, scene)
        if self.transfer.magnetic:
            # each projection starts from the last one's phi (a restart from the checkpoint's
            # projection_guess, so that it repeats the run bit for bit)
            self.transfer.projection.warm_start = True
        #: the prescribed flow of a kinematic scene (:mod:`flipfem.problems.kinematic`), else None
        self.kinematic = self._start_kinematic(fresh=store is None)
        #: figures of the moments' start from the vector potential (empty if not used)
        self.moments_start = {}
        if store is None and self.transfer.magnetic:
            self._start_moments()
        self.step_solver = solver.LagrangianStep(self.lm, scene)
        self.t = 0.0
        self.step = 0
        #: solver.well_balanced: the initial equilibrium's force (and volume change), measured
        #: from the scene, for a new run and for a continued one alike
        self._balance = next((t for t in self.step_solver.terms if t.name == "balance"), None)
        #: the equilibrium's grid state, kept where it flows (its F^eq depends on dt)
        self._eq_grid = None
        if self._balance is not None:
            self._measure_equilibrium()
        self._resistive = next((t for t in self.step_solver.terms if t.name == "resistive"),
                               None)
        #: 3D resistive scenes: sum over the steps of -2 dt int E . B, the resistive change of
        #: the magnetic helicity since t = 0 (diagnostics column helicity_resistive)
        self.helicity_resistive = 0.0
        self.h = _cell_widths(self.lm)
        self._fields = None
        self.last_dt = 0.0
        #: the projected cell field of the last totals() row (magnetic scenes), or None
        self.last_field = None

    def _start_kinematic(self, fresh: bool):
        """The prescribed flow of a kinematic scene, which also sets the velocity of
        ``fresh`` (seeded) particles; None for other scenes."""
        if not self.scene.kinematic.enabled:
            return None
        from flipfem.problems.kinematic import Kinematic

        kinematic = Kinematic(self.scene, self.lm)
        if fresh:
            kinematic.set_particles(self.store, 0.0)
        return kinematic

    def _check_seeded(self) -> None:
        """Refuse an initial state whose density, pressure or energy is not positive at a
        particle: m_p = rho V_p > 0 and e_p = p / ((gamma - 1) rho) > 0 (collective)."""
        st = self.store
        problem = None
        for what, v in (("density (particle mass)", st.mass),
                        ("pressure (specific internal energy)", st.energy)):
            bad = ~(np.isfinite(v) & (v > 0))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                x = ", ".join(f"{c:.4g}" for c in st.x[i])
                problem = (f"the {what} is not positive at {int(bad.sum())} particles, e.g. "
                           f"{v[i]:.4g} at x = ({x})")
                break
        problem = next((p for p in self.comm.allgather(problem) if p), None)
        if problem:
            raise SceneError(self.scene.source, f"initial ({self.scene.initial.kind})",
                             problem)

    def _measure_equilibrium(self) -> None:
        """F^eq of ``solver.well_balanced`` (collective): the force at rest of the initial
        condition's equilibrium, the condition with ``initial.amplitude = 0`` where it has a
        seed amplitude (its seed, which may perturb density and pressure too, must not be
        balanced away: the Rayleigh-Taylor mode's own eigenfunction then grew 12 % slowly),
        seeded as the run's particles are (:mod:`flipfem.grid.physics.balance`); its
        particles' volume coverage is the particle shifting's target. At rest F^eq is
        measured here; an equilibrium that flows (a shear layer) is measured at each step
        whose dt differs from the last measured one (:meth:`advance`). A continued run measures
        the same from the scene: nothing of it is in the checkpoint."""
        scene = self.scene
        params = dict(scene.initial.params)
        if "amplitude" in params:
            params["amplitude"] = 0.0
        eq = dataclasses.replace(scene, initial=dataclasses.replace(scene.initial,
                                                                    params=params))
        store = conditions.seed(self.lm, eq)
        if self.transfer.magnetic:
            run, figures = self.store, self.moments_start
            self.store, self.scene = store, eq
            try:
                self._start_moments()
            finally:
                self.store, self.scene, self.moments_start = run, scene, figures
        if "volume" in store.extra:
            from flipfem.particles import transfer

            self.transfer.coverage0 = transfer.p2g_cell(self.lm, store, store.extra["volume"],
                                                        self.transfer.shape)[:, 0]
        grid = self.transfer.to_grid(store)
        moving = self.comm.allreduce(float(np.abs(grid.u0).max(initial=0.0)), op=MPI.MAX) > 0
        if moving:
            self._eq_grid = grid
        else:
            self._balance.measure(self.step_solver, grid)

    # -- checkpoint state ---------------------------------------------------------------------
    def state(self) -> tuple[dict, dict]:
        """What a continued run needs besides the scene: (scalars, this rank's arrays).

        Scalars: t, step, the last dt, the running resistive helicity change, the next free
        particle id (``next_particle_id``, the same on every rank); arrays: the
        resistive term's sustained current J0 (set at the first step) where it exists, the
        3D helicity diagnostic's vector potential (the initial guess of its next CG solve),
        the phi the last projection started from (``projection_guess`` per owned vertex: the
        restart's first projection starts from it too), and the step predictor's history
        (``predictor_du`` per owned vertex, its dt the scalar ``predictor_dt``, 0 without
        one: :meth:`LagrangianStep.predict`)."""
        scalars = {"t": self.t, "step": self.step, "dt": self.last_dt,
                   "helicity_resistive": self.helicity_resistive,
                   "next_particle_id": particles.first_free_id(self.comm, self.store)}
        arrays = {}
        res = self._resistive
        if res is not None and res.J0 is not None:
            arrays["J0"] = res.J0
        scalars["J0"] = "J0" in arrays
        hel = self._fields.helicity if self._fields is not None else None
        if hel is not None:
            arrays["helicity_potential"] = hel._x.getArray(readonly=True).copy()
        guess = self.transfer.projection.last_guess if self.transfer.magnetic else None
        if guess is not None:           # the owned phi the last projection started from
            arrays["projection_guess"] = guess.copy()
        # solver.predictor = "extrapolate": the last step's change, per owned vertex
        history = self.step_solver.history
        scalars["predictor_dt"] = 0.0 if history is None else float(history[1])
        if history is not None:
            arrays["predictor_du"] = history[0].ravel().copy()
        # this rank's part of the mesh by logical id: a restart on another partition is
        # fitted to it (checkpoint.repartition)
        lm = self.lm
        arrays["cell_logical"] = np.asarray(lm.cell_logical, dtype=np.int64)
        arrays["dof_logical"] = np.asarray(lm.dof_logical[: lm.Q1.dofmap.index_map.size_local],
                                           dtype=np.int64)
        return scalars, arrays

    def restore(self, scalars: dict, arrays: dict) -> None:
        """Set the state written by :meth:`state` (the store is given to the constructor)."""
        self.t, self.step = float(scalars["t"]), int(scalars["step"])
        self.last_dt = float(scalars["dt"])
        self.helicity_resistive = float(scalars["helicity_resistive"])
        if "next_particle_id" in scalars:   # else the checkpoint's largest id + 1 (fit)
            self.store.next_id = int(scalars["next_particle_id"])
        if scalars.get("J0"):
            self._resistive.J0 = np.array(arrays["J0"])
        if "helicity_potential" in arrays:
            if self._fields is None:
                self._fields = diagnostics.FieldDiagnostics(self.lm)
            self._fields.helicity._x.getArray()[:] = arrays["helicity_potential"]
        guess = arrays.get("projection_guess")
        if (guess is not None and self.transfer.magnetic
                and len(guess) == self.lm.Q1.dofmap.index_map.size_local):
            # the next projection, of the checkpoint's particles, is the last one before it
            # (Transfer.end_step) again: from the same phi (not fitted to another partition,
            # checkpoint.repartition: that restart starts from zero)
            self.transfer.projection.start_from(np.asarray(guess, dtype=float))
        if scalars.get("predictor_dt") and "predictor_du" in arrays:
            self.step_solver.history = (
                np.array(arrays["predictor_du"], dtype=float).reshape(-1, self.lm.dim),
                float(scalars["predictor_dt"]))

    def _start_moments(self) -> None:
        """``particles.moments``: replace the seeded B(x_p) V_p by moments whose deposit is
        the discrete curl of the condition's vector potential ("potential", and "auto" when
        the condition gives one) or the condition's field at the cell centres
        ("cell_centres")."""
        scene, lm = self.scene, self.lm
        ic = conditions.get(scene.initial.kind)
        choice = scene.particles.moments
        ctx = conditions.context(scene, lm)
        if choice == "cell_centres":
            centres = self.transfer.x0.mean(axis=1)
            state = ic.state(scene.initial.params, centres, ctx)
            B = state.get("magnetic_field", np.zeros_like(centres))
            self.moments_start = self.transfer.moments_from_cell_field(self.store, B)
        elif choice != "field" and ic.potential is not None:
            A = ic.potential(scene.initial.params, lm.vertex_coords[lm.dof_logical], ctx)
            self.moments_start = self.transfer.moments_from_potential(self.store, A)

    def cfl_dt(self, grid) -> float:
        """dt = cfl min_c h_c / (c_c + |u|_c), |u| the largest vertex speed of the cell and c
        the fastest signal: the sound speed, in magnetic scenes the fast magnetosonic speed
        along the worst direction, c_f^2 = c_s^2 + |B_c|^2 / rho_c (across the field); the
        solve is implicit, so cfl > 1 is allowed."""
        gamma = self.scene.physics.gamma
        B = grid.magnetic_field
        local = _cfl_min(self.h, grid.cell_energy, grid.cell_mass, grid.volume0,
                         np.zeros((0, 1)) if B is None else B, grid.u0, self.lm.cell_dofs,
                         gamma * (gamma - 1.0))
        return self.scene.time.cfl * self.comm.allreduce(local, op=MPI.MIN)

    def advance(self, dt_max: float | None = None) -> dict:
        """One FLIP step, with retries at dt/2; returns the step's figures.

        Raises:
            SolverFailure: P2G failed, or every try of the step failed (the store is left as
                it was before the step).
        """
        where = f"step {self.step + 1} at t = {self.t:.6g}"
        grid = self._to_grid(where)
        dt = self._time_step(grid, dt_max, where)
        if self._eq_grid is not None and self._balance.dt != dt:
            self._balance.measure(self.step_solver, self._eq_grid, dt)
        self.step_solver.begin(grid)
        return self._try_step(grid, dt, where)

    def _to_grid(self, where: str):
        """P2G of the step; a kinematic scene's grid starts with the prescribed flow.

        Raises:
            SolverFailure: P2G failed (the particle state itself, not the step).
        """
        try:
            grid = self.transfer.to_grid(self.store)
        except STEP_ERRORS as e:
            raise SolverFailure(f"{where}: {_one_line(e)} (the particle state itself fails, "
                                "so a smaller step cannot help)") from e
        kin = self.kinematic
        if kin is not None:          # the grid starts with the flow, not the deposit
            grid.u0[:] = kin.vertex_velocity(self.t)
        return grid

    def _time_step(self, grid, dt_max: float | None, where: str) -> float:
        """The step's dt: ``time.dt``, else the CFL step of ``grid``; at most ``dt_max``.

        Raises:
            SolverFailure: the time step is not finite and positive.
        """
        dt = self.scene.time.dt if self.scene.time.dt is not None else self.cfl_dt(grid)
        if dt_max is not None:
            dt = min(dt, dt_max)
        if not (np.isfinite(dt) and dt > 0.0):
            raise SolverFailure(f"{where}: the CFL time step is {dt:.3g} (a sound or flow speed "
                                "that is not finite: check physics.gamma and the initial state)")
        return dt

    def _try_step(self, grid, dt: float, where: str) -> dict:
        """The grid solve and the rest of the step from ``grid`` (begun), a failed try undone
        and tried again at dt/2 (``solver.retries`` times); returns the step's figures.

        Raises:
            SolverFailure: every try failed (the store is left as it was before the step).
        """
        s, kin, res = self.step_solver, self.kinematic, self._resistive
        J0 = res.J0 if res is not None else None
        tries, hint = [], ""
        for _ in range(self.scene.solver.retries + 1):
            # the grid solve does not touch the particles: their copy (to undo a step that
            # fails in G2P, the field transfer or the relocate) is taken after it, so that it
            # and the solve's preconditioner, Krylov vectors and temporaries are not held at
            # the same time (3D, 2^3 per cell: 1 KB per cell)
            saved = None
            try:
                result = (s.solve(dt) if kin is None
                          else s.prescribe(dt, kin.vertex_midpoint(self.t, dt)))
                if result.converged:
                    saved = self._undo_state()
                    out = self._finish_step(grid, result, dt)
                    break
                why, hint = s.failure(result)
            except STEP_ERRORS as e:
                why, hint = _one_line(e), ""
            tries.append((dt, why))
            if saved is not None:
                _restore_into(self.store, saved)
            if res is not None:
                res.J0 = J0
            dt *= 0.5
        else:
            raise SolverFailure(f"{where}: the step failed for dt = "
                                + ", ".join(f"{d:.3g} ({r})" for d, r in tries)
                                + (f"; to help: {hint}" if hint else ""))
        out["retries"] = len(tries)
        return out

    def _undo_state(self) -> dict:
        """The particle arrays that undo the rest of a step (:func:`_restore_into`)."""
        # serially the masses are not changed in place after the solve (G2P, the moves and
        # the particle control make new arrays where they change them): the array itself is
        # the undo state (3D, 2^3 per cell: 64 B per cell); in parallel the migration
        # exchanges particles in place, masses included
        share = ("mass",) if self.comm.size == 1 else ()
        return {k: v if k in share else v.copy() for k, v in self.store.arrays().items()}

    def _finish_step(self, grid, result, dt) -> dict:
        """G2P, move, even out, time and step counters, particle control (after a converged
        solve)."""
        res = self._resistive
        self.transfer.to_particles(self.store, grid, result)
        moved = self.transfer.move(self.store, result, dt)
        if self.scene.particles.shift > 0.0 and "volume" in self.store.extra:
            self.transfer.even_out(self.store, self.scene.particles.shift)
        step = self.step + 1
        ctl = self.scene.control
        controlled = {}
        if ctl.enabled and step % ctl.interval == 0:
            from flipfem.particles.control import control

            c = control(self.lm, self.store, ctl.min_per_cell, ctl.target_per_cell,
                        ctl.max_per_cell, self.scene.particles.cell_shape,
                        heat=ctl.heat and self.scene.has("hydro"))
            controlled = {"control_created": c["created"], "control_removed": c["removed"],
                          "control_skipped": c["skipped"], "control_seconds": c["seconds"]}
            if self.transfer.budgeting:
                self.transfer.budget_mark(self.store)
        if res is not None and self.lm.dim == 3:
            self.helicity_resistive += res.helicity_source
        if self.kinematic is not None:
            self.kinematic.set_particles(self.store, self.t + dt)
        # the next step's field, now: the cycle's field energy loss returns as heat in this
        # step, and int B dV is restored (flipfem.run.flip.Transfer.end_step)
        self.transfer.end_step(self.store)
        self.t += dt
        self.step = step
        self.last_dt = dt
        field = {}
        if self.transfer.magnetic and self.scene.has("hydro"):
            field["field_heat"] = self.transfer.field_heat
        if self.transfer.magnetic and self.transfer.field_transfer == "mass_matrix":
            field |= {"field_iterations": self.transfer.field_iterations,
                     "field_residual": self.transfer.field_residual}
        if self.scene.has("hydro"):
            field |= {"shocked_cells": self.transfer.shocked_count,
                      "relative_energy_cells": self.transfer.relative_energy_cells,
                      "nonpositive_energies": self.transfer.nonpositive_energies}
        if self.transfer.budgeting:     # the step's energy budget (Transfer.budget_row)
            field |= self.transfer.budget_row()
            if self.transfer.heats_transfer:
                field["transfer_heat"] = self.transfer.transfer_heat
        return {"dt": dt, "snes_iterations": result.snes_iterations,
                "krylov_iterations": result.krylov_iterations, **moved, **controlled, **field}

    def totals(self, helicity: bool = True) -> dict:
        """Particle totals, and for magnetic scenes the grid field's energy sum V |B|^2 / 2,
        relative div B, current density, vorticity (and in 3D int J . B and, unless
        ``helicity`` is False, the magnetic helicity: NaN then) at the current particle state
        (:class:`flipfem.run.diagnostics.FieldDiagnostics`; collective). The field is the
        one the last step projected for the next (``Transfer.end_step``) where the particles
        have not changed since, else projected here."""
        row = totals(self.store, self.comm)
        if self.transfer.magnetic:
            B = self.field()        # divb and magnetic_energy are its projection's
            self.last_field = B
            row["magnetic"] = self.transfer.magnetic_energy
            row["divb"] = self.transfer.divb
            row["total"] += row["magnetic"]
            if self._fields is None:
                self._fields = diagnostics.FieldDiagnostics(self.lm)
            row.update(self._fields.row(self.store, B, helicity=helicity))
            if self.kinematic is not None and self.kinematic.has_exact:
                row.update(self.kinematic.exact_row(B, self.t))
            if self._resistive is not None and "helicity" in row:
                row["helicity_resistive"] = self.helicity_resistive
        return row

    def field(self) -> np.ndarray:
        """The projected cell field B of the particles (magnetic scenes; collective): the one
        the last step projected for the next (``Transfer.end_step``) where the particles have
        not changed since, else projected now. The outputs take it from here, so that the
        projections, warm-started one from the other, are the steps' only."""
        cached = self.transfer._field_cache
        if cached is not None and cached[0] is self.store:
            return cached[1]
        return self.transfer.magnetic_field(self.store)[0]

    def destroy(self) -> None:
        self.step_solver.destroy()
        self.transfer.destroy()
        if self._fields is not None:
            self._fields.destroy()


def _check_terms(scene) -> None:
    """Refuse ``physics.terms`` that are not implemented.

    Raises:
        SceneError: naming the missing terms and the implemented ones.
    """
    from flipfem.grid import physics

    missing = [t for t in scene.physics.terms if t not in physics.TERMS]
    if missing:
        raise SceneError(scene.source, "physics.terms",
                         f"{', '.join(missing)} not implemented; implemented: "
                         + ", ".join(physics.TERMS))


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) < 300 else text[:297] + "..."


def _restore_into(store, saved: dict) -> None:
    """Put the arrays ``saved`` (name -> array, as ``store.arrays()`` gave them) back into
    ``store`` (the same object: references to it stay valid)."""
    for k in particles.CORE_FIELDS:
        setattr(store, k, saved[k])
    store.extra = {k: v for k, v in saved.items() if k not in particles.CORE_FIELDS}


def _cell_widths(lm) -> np.ndarray:
    """Smallest logical extent of each owned cell (mean edge length per direction)."""
    xc = lm.vertex_coords[lm.cell_vertices]
    d = lm.dim
    widths = []
    for a in range(d):
        lo = [v for v in range(2**d) if not (v >> a) & 1]
        edges = np.stack([xc[:, v | (1 << a)] - xc[:, v] for v in lo], axis=1)
        widths.append(np.linalg.norm(edges, axis=2).mean(axis=1))
    return np.min(widths, axis=0)


def grid_fields(sim, names) -> list:
    """The output fields ``names`` (scene ``output.fields``) deposited from the particles, as
    DOLFINx functions: cell (DG0) density m_c/V_c, internal energy E_c/m_c, pressure
    (gamma - 1) rho e, particles per cell, magnetic field B and magnetization M; vertex (Q1)
    velocity (lumped momentum / lumped mass) and phi of the projection (collective)."""
    from dolfinx import fem

    from flipfem.particles import transfer

    lm, st, n = sim.lm, sim.store, sim.lm.num_owned
    out = []

    def cell(name, values, vector=False):
        space = lm.vector_space("DG0") if vector else lm.DG0
        f = fem.Function(space, name=name)
        bs = space.dofmap.index_map_bs
        f.x.array[: n * bs] = np.asarray(values).ravel()
        out.append(f)

    shape = sim.scene.particles.cell_shape
    q = transfer.p2g_cell(lm, st, np.column_stack([st.mass, st.mass * st.energy]), shape)
    V = lm.cell_volumes[:n]
    rho = q[:, 0] / V
    e = np.where(q[:, 0] > 0, q[:, 1] / np.where(q[:, 0] > 0, q[:, 0], 1.0), 0.0)
    for name in names:
        if name == "density":
            cell(name, rho)
        elif name == "internal_energy":
            cell(name, e)
        elif name == "pressure":
            cell(name, (sim.scene.physics.gamma - 1.0) * rho * e)
        elif name == "particles_per_cell":
            cell(name, np.bincount(st.cell, minlength=n).astype(float))
        elif name == "velocity":
            m, mom = fem.Function(lm.Q1), fem.Function(lm.vector_space("Q1"), name=name)
            transfer.lumped_mass(lm, st, m)
            transfer.p2g_vertex(lm, st, st.mass[:, None] * st.velocity, mom)
            mv = m.x.array
            mom.x.array.reshape(-1, lm.dim)[:] /= np.where(mv > 0, mv, 1.0)[:, None]
            out.append(mom)
        elif name in ("magnetic_field", "magnetization", "phi") and sim.transfer.magnetic:
            B = sim.field()         # the step's projection (phi: its phi), or one now
            if name == "magnetic_field":
                cell(name, B, vector=True)
            elif name == "magnetization":
                cell(name, sim.transfer.magnetization(st)[0], vector=True)
            else:
                phi = fem.Function(lm.Q1, name="phi")
                phi.x.array[:] = sim.transfer.projection.phi.x.array
                out.append(phi)
    return out


#: exit statuses of a run (the CLI's): finished, failed step, stopped by a signal, the disk
#: (or the quota) full
EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_DISK_FULL = 0, 3, 4, 5


class _Signals:
    """SIGTERM / SIGINT set a flag (the run stops after the current step, all ranks together,
    with a checkpoint); a second signal stops at once (KeyboardInterrupt, no checkpoint). The
    previous handlers are restored on exit."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.received = 0
        self._old = {}

    def __enter__(self):
        for s in self.SIGNALS:
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: no handlers, the run is not stoppable
                pass
        return self

    def _handle(self, signum, frame):
        if self.received:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}")
        self.received = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def run(scene, folder: str | None = None, quiet: bool = False,
        comm: MPI.Comm = MPI.COMM_WORLD, restart: dict | None = None,
        force: bool = False, strict: bool = False) -> str:
    """Run ``scene`` into a run folder; returns a summary of what ran.

    Unless ``quiet``, a run that has to compile numba kernels says so on stderr, with the time
    it took (:class:`flipfem.jit.CompileWatch`).

    Args:
        restart: continue from a checkpoint: :func:`flipfem.run.checkpoint.read`'s dict plus
            ``"from"`` (the run folder it belongs to); ``folder`` None continues in that
            folder, else the continued run goes to the new ``folder``.
        force: run even where :func:`preflight` estimates more memory than the machine has.
        strict: a run that finishes with warnings (:mod:`flipfem.run.health`: retries,
            non-positive energies, drifts of the totals) raises :class:`RunDegraded`
            after its outputs are complete.

    The run holds its folder's lock (:class:`flipfem.run.io.FolderLock`) from before it writes
    anything there to its end, whichever end that is; a restart in place takes it before it
    builds the mesh.

    Raises:
        SceneError: input that cannot run (:func:`preflight`), before anything is written.
        FileExistsError: the folder holds a run already, or another run holds its lock
            (:class:`flipfem.run.io.FolderBusy`).
        SolverFailure: a step failed (checkpoint written; exit status 3).
        RunDegraded: ``strict`` and the run finished with warnings (exit status 3).
        RunInterrupted: SIGTERM/SIGINT (checkpoint written; exit status 4).
        flipfem.run.io.DiskFull: a write met a full disk or quota, on any rank (ENOSPC,
            EDQUOT; exit status 5): the run stopped on every rank, summary.json says
            ``disk_full`` (or is left whole as it was), no temporary file is left and the
            checkpoints written before are as they were; a run that could not start removed
            what it made of its folder.
    """
    from flipfem import jit

    preflight(scene, folder, comm, force=force, state=restart is None,
              check_folder=restart is None or folder is not None)
    lock = io.FolderLock(comm)
    try:
        if restart is not None and folder is None:
            lock.acquire(Path(restart["from"]))
        with jit.CompileWatch(None if quiet else jit.rank0_printer(comm)) as watch:
            return _run(scene, folder, quiet, comm, watch, restart, lock, strict)
    finally:
        lock.release()


def memory_estimate(scene, ranks: int = 1) -> float:
    """Estimated peak resident memory of a run in bytes (all ranks together): a fixed
    300 MB per rank (Python, DOLFINx, PETSc, numba) plus per particle and per cell costs of
    about 2.5 times the measured peaks of two steps (serial, 2D default scene 128x128 with
    4x4 and 64x64 with 12x12 per cell: ~240 B per particle, ~2.5 kB per cell; 3D field loop
    8^3 and 16^3 with 2^3 and 5^3 per cell: ~300 B per particle, ~7 kB per cell); a guard
    against runs that cannot fit, not a prediction."""
    cells = float(np.prod(scene.mesh.cells or (1,)))
    n = cells * float(np.prod(scene.particles.per_cell))
    per_particle, per_cell = MEMORY_PER_PARTICLE[scene.dim], MEMORY_PER_CELL[scene.dim]
    return 300e6 * ranks + per_particle * n + per_cell * cells


#: bytes per particle and per cell of :func:`memory_estimate` (2D, 3D)
MEMORY_PER_PARTICLE = {2: 600.0, 3: 800.0}
MEMORY_PER_CELL = {2: 6e3, 3: 18e3}


def machine_memory() -> float:
    """Physical memory of this machine in bytes (MemTotal; inf where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float("inf")


def preflight(scene, folder=None, comm: MPI.Comm = MPI.COMM_WORLD, force: bool = False,
              state: bool = True, check_folder: bool = True) -> None:
    """Refuse input that cannot run, before anything is written (``flipfem check`` and
    ``flipfem run``): an output folder that cannot be made (a file in its path, not writable,
    already a run), an estimated memory beyond the machine's (unless ``force``), an initial
    state whose density, pressure or energy is not positive (``state``; box meshes, on a
    lattice; every mesh is checked again on the seeded particles).

    Raises:
        SceneError: the one line for the user (exit status 2).
    """
    problem = None
    node = comm.Split_type(MPI.COMM_TYPE_SHARED)      # the ranks of this machine
    nodes = comm.allreduce(int(node.rank == 0), op=MPI.SUM)
    node.Free()
    if comm.rank == 0:
        if check_folder:
            target = folder or scene.output.folder or "runs"
            why = io.check_output_path(target)
            if why:
                problem = ("--out" if folder else "output.folder", why)
        need, have = memory_estimate(scene, comm.size), machine_memory() * nodes
        if problem is None and need > have and not force and scene.mesh.cells:
            n = float(np.prod(scene.mesh.cells)) * float(np.prod(scene.particles.per_cell))
            problem = ("mesh.cells/particles.per_cell",
                       f"{float(np.prod(scene.mesh.cells)):.3g} cells and {n:.3g} particles "
                       f"need about {need / 1e9:.3g} GB, more than the "
                       f"{have / 1e9:.3g} GB of {nodes} machine(s) (--force runs anyway)")
        if problem is None and state:
            why = conditions.check_box_state(scene)
            if why:
                problem = (f"initial ({scene.initial.kind})", why)
    problem = comm.bcast(problem, root=0)
    if problem:
        raise SceneError(scene.source, *problem)


def _run(scene, folder, quiet, comm, watch, restart, lock: io.FolderLock,
         strict: bool = False) -> str:
    """A run after its :func:`preflight` (collective): the simulation, new or restored, its
    run folder (new ones: made and ``lock`` taken) and outputs, the step loop and the end of
    the run; returns :func:`run`'s summary."""
    from flipfem.run import checkpoint

    t_start = time.perf_counter()
    given = petsc_options_given()       # before the solvers add their defaults
    if restart is None:     # made before the folder: a bad seeded state writes nothing
        sim, wall_before, repartitioned = Simulation(scene, comm), 0.0, False
    else:
        sim, wall_before, repartitioned = _restored_simulation(scene, comm, restart)
    io.quiet_hdf5()        # a failed fields write: DOLFINx's one line, not HDF5's 40
    out = _run_folder(scene, folder, comm, restart, lock, sim)
    run = _prepare_run(sim, out, time.perf_counter() - wall_before, restart)
    run.petsc_given = given
    run.strict = strict
    progress = None
    try:
        for note in lock.notes:
            run.log(note)
        append = False
        if restart is None:
            run.log(f"started scene {scene.name!r} ({scene.source}) on {comm.size} rank(s)")
        else:
            append = _continue_outputs(run, folder, restart, repartitioned)
        progress, diag_append = _open_outputs(run, restart, append, quiet)
        o = scene.output
        checkpointing = o.checkpoint_every > 0 or o.checkpoint_seconds > 0 or restart is not None
        run.summary("running", None, "")
        with _Signals() as signals, io.DiagnosticsWriter(out / "diagnostics.csv",
                                                         extra=run.columns, comm=comm,
                                                         append=diag_append) as diag:
            run.diag = diag
            if restart is None:
                start = sim.totals()
                run.health.start(start)
                diag.write({"step": 0, "time": 0.0, **start, **run.mode_row(),
                            **run.scene_row(), "particles": run.n_global,
                            "wall_seconds": time.perf_counter() - run.t0})
                run.output()
            run.check_disk()
            failure, stopped = _step_loop(run, diag, signals, progress, watch)
        progress.close()
        if stopped is not None:
            _interrupted(run, stopped)
        if failure is not None:
            _failed(run, failure)
        run.output()
        run.check_disk()
        if checkpointing and run.last_checkpoint != str(checkpoint.path_for(out, sim.step)):
            run.save("end")
        return _finish(run, t_start, lock)
    except (SolverFailure, RunInterrupted, RunDegraded):
        raise
    except io.DiskFull as e:     # decided on every rank (collective checks and writes)
        if progress is not None:
            progress.close()     # the one line below the progress line, not on it
        _disk_full(run, e, restart, lock)
    except BaseException as e:  # a bug or an I/O error: still say how the run ended
        full = _disk_full_of(e, out)
        if full is not None:    # a writer's error on this rank alone: no collective call
            _disk_full(run, full, restart, lock, collective=False)
        run.summary("error", 1, f"{type(e).__name__}: {_one_line(e)}")
        run.log(f"error: {type(e).__name__}: {_one_line(e)}")
        raise


#: the diagnostics columns of the particle control (``control.enabled``)
_CONTROL_COLUMNS = ("control_created", "control_removed", "control_skipped", "control_seconds")
#: per step: the shock sensor's cells (flipfem.grid.shocks), the cells whose energy change went
#: to their particles pro rata (flipfem.run.flip.Transfer._relative_energy_cells), and the
#: particles left with a non-positive internal energy
_HYDRO_COLUMNS = ("shocked_cells", "relative_energy_cells", "nonpositive_energies")
#: the step's energy budget (flipfem.run.flip.Transfer.budget_row): hydro scenes that solve
#: the momentum equation; the field's two, magnetic scenes
_BUDGET_COLUMNS = ("dE_p2g", "dE_solve", "dE_g2p", "dE_control")
_BUDGET_FIELD_COLUMNS = ("dE_field", "dE_projection")


@dataclass
class _Run:
    """What the phases of a run (:func:`_run`) share: the simulation, its run folder, log and
    output files, the run state a checkpoint keeps, the last checkpoint."""

    sim: Simulation
    out: Path
    log: io.RunLog
    #: perf_counter() at the start of the run, less the wall seconds before a restart
    t0: float
    n_global: int
    #: the extra diagnostics.csv columns
    columns: tuple[str, ...]
    #: the mode and reference rate of a scene with a growth rate, else None
    growth: dict | None
    #: the scene-specific results (magnetopause: :func:`flipfem.run.latitude.recorder`)
    #: or None
    scene_rec: object
    #: (t, mode amplitude) of the diagnostics rows, for the growth-rate fit
    history: list
    #: what a checkpoint keeps of the run: the steps dumped, the fields file's name, ...
    run_state: dict
    fields: io.FieldWriter | None = None
    snaps: io.Snapshots | None = None
    last_checkpoint: str | None = None
    #: perf_counter() at the start and the last checkpoint (written or not): for
    #: ``output.checkpoint_seconds``
    last_wall: float = 0.0
    #: the PETSc options given to the run (:func:`petsc_options_given`)
    petsc_given: frozenset = frozenset()
    #: how the run degraded (:mod:`flipfem.run.health`; a checkpoint keeps it)
    health: RunHealth = dataclasses.field(default_factory=RunHealth)
    #: ``flipfem run --strict``: the end's warnings make the run fail (exit status 3)
    strict: bool = False
    #: the diagnostics.csv writer while the steps run
    diag: io.DiagnosticsWriter | None = None
    #: the first write of this rank's outputs or summary the full disk refused, else None
    full: io.DiskFull | None = None
    #: whether the simulation's solvers were destroyed (the run's end)
    destroyed: bool = False

    @property
    def scene(self):
        """The simulation's scene."""
        return self.sim.scene

    @property
    def comm(self) -> MPI.Comm:
        """The simulation's communicator."""
        return self.sim.comm

    def mode_row(self) -> dict:
        """The mode amplitude column of a scene with a growth rate, kept in the history
        (collective)."""
        if self.growth is None:
            return {}
        a = diagnostics.mode_amplitude(self.sim.store, self.growth, self.comm)
        self.history.append((self.sim.t, a))
        return {"mode_amplitude": a}

    def scene_row(self) -> dict:
        """The scene-specific columns (collective; none for most scenes)."""
        return self.scene_rec.row() if self.scene_rec is not None else {}

    def dump(self, what=("fields", "particles")) -> None:
        """Write the fields and/or particles of this step, once per step."""
        sim, o, dumped = self.sim, self.scene.output, self.run_state["dumped"]
        if "fields" in what and sim.step not in dumped["fields"]:
            dumped["fields"].append(sim.step)
            self.fields.write(grid_fields(sim, o.fields), sim.t)
        if o.particles and "particles" in what and sim.step not in dumped["particles"]:
            dumped["particles"].append(sim.step)
            io.write_particles(self.out / "particles.h5", sim.step, sim.t, sim.store.arrays(),
                               self.comm, cell_logical=sim.lm.cell_logical)

    def output(self, what=("fields", "particles")) -> None:
        """:meth:`dump`, which the ranks begin only together (collective): where a write met a
        full disk on any rank before (:attr:`full`), or the disk has no room for the particles'
        bytes (and 64 KiB; probed on every rank), no rank begins it, and :attr:`full` says so. A
        write that fails on the full disk is noted in :attr:`full` (this rank; the run's next
        :meth:`check_disk` ends the run on every rank). The probe keeps h5py from the full
        disk but for a race: an HDF5 file whose close failed cannot be closed again, and
        crashes the interpreter as it exits."""
        sim, dumped = self.sim, self.run_state["dumped"]
        for part in what:
            if sim.step in dumped[part] or (part == "particles"
                                            and not self.scene.output.particles):
                continue
            path = self.out / (self.run_state["fields_file"] if part == "fields"
                               else "particles.h5")
            local = self.full
            if part == "particles":      # the file holds every rank's particles
                need = self.comm.allreduce(sum(np.asarray(a).nbytes
                                               for a in sim.store.arrays().values()))
                code = io.out_of_space(self.out, need + (1 << 16)) if local is None else None
                local = local or (io.DiskFull(path, code) if code else None)
            full = next((f for f in self.comm.allgather(local) if f), None)
            if full is not None:
                self.full = self.full or full
                continue
            try:
                self.dump((part,))
            except (OSError, RuntimeError) as e:
                self.full = _disk_full_of(e, self.out, path)
                if self.full is None:
                    raise

    def disk_problem(self) -> io.DiskFull | None:
        """The first write on this rank that the full disk refused (the outputs, run.log,
        diagnostics.csv, snapshots.npz, summary.json), else None."""
        return (self.full or self.log.failed
                or (self.diag.failed if self.diag is not None else None)
                or (self.snaps.failed if self.snaps is not None else None))

    def check_disk(self) -> None:
        """Raise :class:`flipfem.run.io.DiskFull` on every rank where a write on any rank met a
        full disk (collective).

        Raises:
            flipfem.run.io.DiskFull: the first rank's.
        """
        full = next((f for f in self.comm.allgather(self.disk_problem()) if f), None)
        if full is not None:
            raise full

    def destroy(self) -> None:
        """Destroy the simulation's solvers, once (collective)."""
        if not self.destroyed:
            self.destroyed = True
            self.sim.destroy()

    def save(self, reason: str) -> Path | None:
        """A checkpoint of the current state (collective); None where a scheduled one could
        not be written for another reason than a full disk (the run goes on).

        Raises:
            flipfem.run.io.DiskFull: the disk is full (on every rank; the checkpoints written
                before are as they were).
        """
        from flipfem.run import checkpoint

        sim, snaps, comm = self.sim, self.snaps, self.comm
        scalars, arrays = sim.state()
        self.run_state["health"] = self.health.state()
        state = {"sim": scalars, "run": self.run_state,
                 "wall_seconds": time.perf_counter() - self.t0}
        per_rank = {"particles": sim.store.arrays(), "arrays": arrays}
        run_arrays = {"history": np.array(self.history, dtype=float).reshape(-1, 2)}
        if snaps is not None:
            state["run"]["snapshots_next"] = snaps._next
            per_rank["arrays"] = {**arrays, "snapshot_rng": np.frombuffer(
                json.dumps(snaps._rng.bit_generator.state).encode(), dtype=np.uint8)}
            for i, r in enumerate(snaps.records):
                for k, v in r.items():
                    run_arrays[f"snapshots/r{i}/{k}"] = np.asarray(v)
        from flipfem import __version__

        try:
            path, seconds, size = checkpoint.write(
                self.out, sim.step, {"time": sim.t, "dt": sim.last_dt,
                                     "scene": self.scene.to_toml(), "reason": reason,
                                     "flipfem": __version__, "state": state,
                                     **checkpoint.mesh_signature(sim.lm.X)},
                per_rank, run_arrays, keep=self.scene.output.checkpoint_keep, comm=comm)
        except io.DiskFull:
            raise
        except OSError as e:
            if reason != "scheduled":
                raise
            self.log(f"warning: {e}; the run goes on")
            if comm.rank == 0:
                import sys

                print(f"flipfem: warning: {e}; the run goes on", file=sys.stderr, flush=True)
            self.last_wall = time.perf_counter()
            return None
        self.last_checkpoint, self.last_wall = str(path), time.perf_counter()
        self.log(f"checkpoint {path.name} ({reason}): step {sim.step}, t = {sim.t:.6g}, "
                 f"{size / 1e6:.3g} MB in {seconds:.2f} s")
        return path

    def summary(self, status: str, code: int | None, reason: str,
                warnings: list[str] | None = None) -> None:
        """Write summary.json: how the run stands (``running``) or how it ended, with the
        end's warnings (:mod:`flipfem.run.health`)."""
        sim = self.sim
        full = io.write_summary(self.out, {
            "status": status, "exit_status": code, "steps": sim.step, "time": sim.t,
            "end_time": self.scene.time.end, "wall_seconds": time.perf_counter() - self.t0,
            "exit_reason": reason, "checkpoint": self.last_checkpoint, "ranks": self.comm.size,
            "warnings": warnings or []}, self.comm)
        if full is not None and status == "running":     # at an end: the previous one stays
            self.full = self.full or full


def _restored_simulation(scene, comm: MPI.Comm, restart: dict
                         ) -> tuple[Simulation, float, str | None]:
    """The simulation of a checkpoint, its particles and arrays fitted to this run's mesh
    partition and number of ranks (collective, :func:`flipfem.run.checkpoint.fit`); returns
    it, the wall seconds of the run before the checkpoint and what moved the state between
    ranks (None: nothing, the run continues bit for bit). The fitted arrays replace
    ``restart["arrays"]`` (the snapshots' sampling generator is read from there)."""
    from flipfem.run import checkpoint

    lm = mesh.from_scene(scene, comm)
    store, arrays, moved = checkpoint.fit(lm, restart)
    restart["arrays"] = arrays
    sim = Simulation(scene, comm, lm=lm, store=store)
    st = restart["attrs"]["state"]
    sim.restore(st["sim"], arrays)
    return sim, float(st["wall_seconds"]), moved


def _run_folder(scene, folder, comm: MPI.Comm, restart: dict | None,
                lock: io.FolderLock, sim: Simulation) -> Path:
    """The run folder (collective): a new one, its ``lock`` taken, with its provenance, or on
    a restart without ``folder`` the checkpoint's own (locked by :func:`run`), its scene.toml
    replaced (whole, or left as it was) by the continued run's.

    Raises:
        flipfem.run.io.DiskFull: the disk is full: a new folder is removed again (what the
            run made of it), a restarted one is left as it was.
    """
    try:
        if restart is not None and folder is None:
            out = Path(restart["from"])
            full = None
            if comm.rank == 0:    # the continued run's effective scene (time.end, ...)
                try:
                    io.write_text_whole(out / "scene.toml", scene.to_toml())
                except io.DiskFull as e:
                    full = e
            full = comm.bcast(full, root=0)
            if full is not None:
                raise io.DiskFull(full.filename, full.errno,
                                  f"; the restart did not start ({out} is as it was)")
            return out
        out = io.make_run_folder(scene, folder, comm, lock=lock)
        try:
            io.write_provenance(out, scene, comm)
        except io.DiskFull as e:
            if comm.rank == 0:
                io.remove_run_folder(out, lock)
            raise io.DiskFull(e.filename, e.errno, f"; the run did not start ({out} was "
                              "removed again)") from None
        return out
    except io.DiskFull:
        sim.destroy()
        raise


def _prepare_run(sim: Simulation, out: Path, t0: float, restart: dict | None) -> _Run:
    """The run's log, diagnostics columns, growth-rate mode and scene-specific recorder, and
    its run state (on a restart the checkpoint's; collective)."""
    from flipfem.run import latitude

    scene, comm = sim.scene, sim.comm
    log = io.RunLog(out, comm)
    n_global = comm.allreduce(len(sim.store), op=MPI.SUM)
    ic = conditions.get(scene.initial.kind)
    growth = (ic.growth(scene.initial.params, conditions.context(scene, sim.lm)) if ic.growth
              else None)
    scene_rec = latitude.recorder(sim)
    run_state = {"dumped": {"fields": [], "particles": []}, "fields_file": "fields.xdmf"}
    history = []
    if restart is not None:
        run_state.update(restart["attrs"]["state"]["run"])
        history = [tuple(r) for r in restart["run"].get("history", np.zeros((0, 2)))]
    return _Run(sim=sim, out=out, log=log, t0=t0, n_global=n_global,
                columns=_diagnostics_columns(sim, growth, scene_rec), growth=growth,
                scene_rec=scene_rec, history=history, run_state=run_state,
                health=RunHealth.from_state(run_state.get("health")))


def _diagnostics_columns(sim: Simulation, growth, scene_rec) -> tuple[str, ...]:
    """The run's diagnostics.csv columns after :data:`flipfem.run.io.DIAGNOSTIC_COLUMNS`."""
    columns = ("particles", "retries", "reflected", "migrated")
    if sim.scene.has("hydro"):
        columns += _HYDRO_COLUMNS
        if sim.transfer.magnetic:
            columns += ("field_heat",)
    if sim.transfer.budgeting:
        columns += _BUDGET_COLUMNS + (_BUDGET_FIELD_COLUMNS if sim.transfer.magnetic else ())
        if sim.transfer.heats_transfer:     # the lumped mass or a PIC blend
            columns += ("transfer_heat",)
    if sim.scene.control.enabled:
        columns += _CONTROL_COLUMNS
    if sim.transfer.magnetic:
        columns += diagnostics.field_columns(sim.lm, resistive=sim._resistive is not None)
    if sim.kinematic is not None and sim.kinematic.has_exact:
        from flipfem.problems.kinematic import EXACT_COLUMNS

        columns += EXACT_COLUMNS
    if growth is not None:
        columns += ("mode_amplitude",)
    if scene_rec is not None:
        from flipfem.run import latitude

        columns += latitude.COLUMNS
    return columns


def _continue_outputs(run: _Run, folder, restart: dict, repartitioned: str | None) -> bool:
    """A restart's output files up to its checkpoint (collective), and the log lines.

    In the checkpoint's folder what lies after the checkpoint's step is of a timeline the
    restart replaces (the rest of a killed run, or all that followed an older checkpoint than
    the newest: a rewind), and goes (:func:`_cut_back`): left there, a later checkpoint would
    be the folder's next restart point, with the rows in between missing. The fields go on in
    their file, cut back to the checkpoint, or in a new one where it cannot be read. A new
    folder gets the diagnostics rows up to the checkpoint. Returns whether the fields file is
    appended to."""
    sim, comm, out, run_state = run.sim, run.comm, run.out, run.run_state
    dumped = run_state["dumped"]
    append = False
    step0, t_ck = sim.step, sim.t
    gone = None
    if folder is None:       # continue in the same folder: drop what came after the step
        if comm.rank == 0:
            try:
                gone = _cut_back(out, step0, t_ck, run_state["fields_file"])
            except OSError as e:
                gone = _disk_full_of(e, out)
                if gone is None:
                    raise
        gone = comm.bcast(gone, root=0)
        if isinstance(gone, io.DiskFull):
            raise gone
        append = gone["frames"] is not None
        if not append:       # an unreadable fields file: a new one
            run_state["fields_file"] = f"fields_from{step0}.xdmf"
    else:                    # a new folder: the rows up to the checkpoint come along
        src = Path(restart["from"]) / "diagnostics.csv"
        full = None
        if comm.rank == 0 and src.is_file():
            try:
                io.write_text_whole(out / "diagnostics.csv", src.read_text())
                io.truncate_diagnostics(out / "diagnostics.csv", step0)
            except io.DiskFull as e:
                full = e
        full = comm.bcast(full, root=0)
        if full is not None:
            raise full
        dumped["fields"], dumped["particles"] = [], []
        run_state["fields_file"] = "fields.xdmf"
    comm.Barrier()
    run.log(f"restarted from {restart['path']} at step {step0}, t = {t_ck:.6g}, "
            f"{comm.size} rank(s)" + (f"; {repartitioned}: particles and vertex arrays "
                                      "redistributed, the run continues to round-off, not bit "
                                      "for bit" if repartitioned else ""))
    if gone is not None:
        what = [f"{n} {noun}{'s' if n != 1 else ''}" for n, noun in (
            (gone["rows"], "diagnostics row"),
            ((gone["frames"] or 0) + gone["other_frames"], "field frame"),
            (gone["dumps"], "particle dump")) if n]
        if gone["moved"]:
            run.log(f"rewound to step {step0}: the later checkpoints "
                    f"{', '.join(gone['moved'])} moved to {gone['to']}/ (with the "
                    "diagnostics.csv they continue: flipfem run --restart "
                    f"{out / gone['to']} --out NEW continues that timeline)")
        if what:
            run.log(f"deleted what followed step {step0} before this restart: "
                    + ", ".join(what))
    return append


def _cut_back(out: Path, step: int, t: float, fields_file: str) -> dict:
    """Remove from the run folder ``out`` what lies after the checkpoint at ``step``, time
    ``t`` (rank 0): the later checkpoints move into ``superseded/``
    (:func:`flipfem.run.checkpoint.supersede`), the diagnostics rows, particle dumps and field
    frames after it are deleted (fields files begun after the step, too). Returns what went:
    ``moved`` (checkpoint names), ``to`` (their folder), ``rows``, ``dumps``, ``frames`` (of
    ``fields_file``; None: it is unreadable) and ``other_frames`` (of the later files)."""
    from flipfem.run import checkpoint

    diag = out / "diagnostics.csv"
    dest = checkpoint.supersede(out, step, diag)
    moved = [p.name for p in checkpoint.list_checkpoints(dest)] if dest else []
    rows = io.truncate_diagnostics(diag, step) if diag.is_file() else 0
    dumps = io.trim_particles(out, step)
    frames = io.cut_fields(out / fields_file, t)
    others = 0
    for later in out.glob("fields_from*.xdmf"):   # begun after the step: all of it later
        begun = later.stem[len("fields_from"):]
        if later.name != fields_file and begun.isdigit() and int(begun) > step:
            others += len(io.xdmf_times(later))
            for f in (later, later.with_suffix(".h5"), later.with_name(later.name + ".bak"),
                      io.xdmf_all_path(later)):
                f.unlink(missing_ok=True)
    return {"moved": moved, "to": str(dest.relative_to(out)) if dest else None, "rows": rows,
            "dumps": dumps, "frames": frames, "other_frames": others}


def _open_outputs(run: _Run, restart: dict | None, append: bool,
                  quiet: bool) -> tuple[io.Progress, bool]:
    """Open the progress line, the fields file (``append``: go on in it) and the snapshots
    (collective); returns the progress line and whether diagnostics.csv is continued."""
    comm, out, scene = run.comm, run.out, run.scene
    diag_append = restart is not None and (out / "diagnostics.csv").exists() \
        if comm.rank == 0 else False
    diag_append = comm.bcast(diag_append, root=0)
    progress = io.Progress(scene.time.end, quiet=quiet, comm=comm)
    run.fields = io.FieldWriter(out / run.run_state["fields_file"], run.sim.lm.msh, comm,
                                append=append)
    run.snaps = _snapshots(run, restart)
    run.last_wall = time.perf_counter()
    return progress, diag_append


def _snapshots(run: _Run, restart: dict | None) -> io.Snapshots | None:
    """The run's snapshots (``output.snapshots`` or ``snapshot_times``; else None): the first
    record, or on a restart the checkpoint's records and schedule (collective)."""
    sim, o = run.sim, run.scene.output
    if not (o.snapshots or o.snapshot_times):
        return None
    if "tracer" not in sim.store.extra:
        # a passive colour: mass x 1 for the particles that start in the upper half of
        # the box (the last coordinate), so tracer / mass shows where each side's fluid went
        z = sim.lm.X[..., -1]
        sim.store.extra["tracer"] = sim.store.mass * (sim.store.x[:, -1]
                                                      > 0.5 * (z.min() + z.max()))
    snaps = io.Snapshots(run.out / "snapshots.npz", sim, o.snapshots, run.scene.time.end,
                         times=o.snapshot_times)
    if restart is None:
        snaps.maybe_record()
    else:
        _restore_snapshots(snaps, restart, run.run_state)
    return snaps


def _step_loop(run: _Run, diag, signals: _Signals, progress: io.Progress,
               watch) -> tuple[SolverFailure | None, str | None]:
    """Step until ``time.end`` or ``time.max_steps``, with the outputs and checkpoints at
    their cadences (collective); returns the failure of a step that stopped the run and the
    name of the signal that stopped it (None where none did)."""
    sim, comm, o, T = run.sim, run.comm, run.scene.output, run.scene.time
    while sim.t < T.end * (1 - 1e-12) and sim.step < T.max_steps:
        try:
            info = sim.advance(dt_max=T.end - sim.t)
        except SolverFailure as e:
            return e, None
        _step_outputs(run, diag, info)
        if sim.step == 1:
            watch.report()
        progress.update(sim.step, sim.t)
        # one small collective per step: a signal on any rank, a wall-clock checkpoint, a
        # write the full disk refused on any rank
        flags = np.array([signals.received, int(
            o.checkpoint_seconds > 0
            and time.perf_counter() - run.last_wall >= o.checkpoint_seconds),
            int(run.disk_problem() is not None)])
        comm.Allreduce(MPI.IN_PLACE, flags, op=MPI.MAX)
        if flags[2]:
            run.check_disk()
        if flags[0]:
            return None, signal.Signals(int(flags[0])).name
        if flags[1] or (o.checkpoint_every and sim.step % o.checkpoint_every == 0):
            run.save("scheduled")
    return None, None


def _step_outputs(run: _Run, diag, info: dict) -> None:
    """A step's diagnostics row (and the field diagnostics' notes, into the log), fields,
    particles and snapshot, each at its cadence (collective)."""
    sim, o = run.sim, run.scene.output
    run.health.record(sim.step, info,
                      divb=sim.transfer.divb if sim.transfer.magnetic else None)
    if sim.step % o.diagnostics_every == 0:
        diag.write({"step": sim.step, "time": sim.t,
                    **sim.totals(helicity=diagnostics.helicity_due(
                        sim.step, o.helicity_every, o.diagnostics_every)), **run.mode_row(),
                    **run.scene_row(),
                    "particles": run.comm.allreduce(len(sim.store), op=MPI.SUM),
                    "wall_seconds": time.perf_counter() - run.t0,
                    **{k: info[k] for k in ("dt", "snes_iterations", "krylov_iterations",
                                            "retries", "reflected", "migrated",
                                            *_HYDRO_COLUMNS, "field_heat",
                                            *_BUDGET_COLUMNS, *_BUDGET_FIELD_COLUMNS,
                                            "transfer_heat", *_CONTROL_COLUMNS)
                       if k in info}})
    if info.get("nonpositive_energies"):
        run.log(f"warning: step {sim.step}: {info['nonpositive_energies']} particles with a "
                "non-positive internal energy (a cell's own energy went non-positive)")
    if sim._fields is not None and sim._fields.notes:
        for note in dict.fromkeys(sim._fields.notes):
            run.log(note)
        sim._fields.notes.clear()
    if o.fields_every and sim.step % o.fields_every == 0:
        run.output(("fields",))
    if o.particles_every and sim.step % o.particles_every == 0:
        run.output(("particles",))
    if run.snaps is not None:
        run.snaps.maybe_record()


def _interrupted(run: _Run, stopped: str) -> NoReturn:
    """End a run stopped by the signal ``stopped``: checkpoint, snapshots, log, summary.

    Raises:
        RunInterrupted: always (exit status 4).
    """
    sim = run.sim
    run.save(stopped)
    if run.snaps is not None:
        run.snaps.write()
    run.check_disk()
    _warn_unused_options(run)
    run.log(f"stopped by {stopped} at step {sim.step}, t = {sim.t:.6g}")
    run.summary("interrupted", EXIT_INTERRUPTED, f"{stopped} at step {sim.step}")
    run.destroy()
    raise RunInterrupted(f"{stopped}: stopped at step {sim.step}, t = {sim.t:.6g}; "
                         f"continue with: flipfem run --restart {run.out}")


def _failed(run: _Run, failure: SolverFailure) -> NoReturn:
    """End a run whose step failed: checkpoint, particles, snapshots, log, summary.

    Raises:
        SolverFailure: always, naming the checkpoint (exit status 3).
    """
    sim = run.sim
    path = run.save("failure")
    run.output(("particles",))
    if run.snaps is not None:
        run.snaps.write()
    run.check_disk()
    _warn_unused_options(run)
    run.log(f"failed: {failure}")
    run.summary("failed", EXIT_FAILED, str(failure))
    run.destroy()
    raise SolverFailure(f"{failure}; the state at t = {sim.t:.6g} is in {path} "
                        f"(flipfem run --restart {run.out} --set ...)")


def _disk_full_of(e: BaseException, folder: Path, path: Path | None = None
                  ) -> io.DiskFull | None:
    """The :class:`flipfem.run.io.DiskFull` behind the error ``e`` of a writer of ``path``
    (in the run folder ``folder``): one that says so (:func:`flipfem.run.io.disk_full`), or
    an OSError or RuntimeError naming no errno (DOLFINx's HDF5 writes) while ``folder``'s
    disk has no megabyte left (:func:`flipfem.run.io.out_of_space`); else None."""
    full = io.disk_full(e, fallback=path or folder)
    if full is None and isinstance(e, OSError | RuntimeError):
        code = io.out_of_space(folder)
        if code is not None:
            full = io.DiskFull(path or folder, code)
    return full


def _disk_full(run: _Run, full: io.DiskFull, restart: dict | None, lock: io.FolderLock,
               collective: bool = True) -> NoReturn:
    """End a run whose write met a full disk (``collective``: decided on every rank; else on
    this rank alone, and no collective call is made): the failed writes' temporary files
    removed (their space returned), the log line and summary.json (``disk_full``, naming the
    newest complete checkpoint) where they still fit, the previous summary.json left whole
    where not. A new run that had not made its first step yet removes what it made of its
    folder (:func:`flipfem.run.io.remove_run_folder`).

    Raises:
        flipfem.run.io.DiskFull: always, saying how the run stands (exit status 5).
    """
    from flipfem.run import checkpoint

    sim, out, comm = run.sim, run.out, run.comm
    newest = None
    if comm.rank == 0:
        io.remove_temporaries(out)
        found = checkpoint.list_checkpoints(out)
        newest = str(found[-1]) if found else None
    if collective:
        newest = comm.bcast(newest, root=0)
    if restart is None and sim.step == 0 and newest is None:   # nothing of it to keep
        if comm.rank == 0:
            io.remove_run_folder(out, lock)
        if collective:
            run.destroy()
            comm.Barrier()
        raise io.DiskFull(full.filename, full.errno, f"; the run did not start ({out} was "
                          "removed again)") from None
    then = (f"; the last checkpoint is {newest}: free space, then flipfem run --restart "
            f"{out}" if newest else "; no checkpoint was written (output.checkpoint_every)")
    detail = f" at step {sim.step}, t = {sim.t:.6g}{then}"
    run.last_checkpoint = newest
    run.log(f"disk full: {full}{detail}")
    run.summary("disk_full", EXIT_DISK_FULL, f"{full}{detail}")
    if collective:
        run.destroy()
        comm.Barrier()    # rank 0 writes the run's files: every rank ends once they exist
    raise io.DiskFull(full.filename, full.errno, detail) from None


#: options PETSc reads only as it finalizes: at the end of a run they are not used yet
_FINALIZE_OPTIONS = frozenset({
    "log_view", "log_summary", "log_all", "log_trace", "log_view_memory", "memory_view",
    "malloc_dump", "malloc_debug", "malloc_view", "options_left", "options_view",
    "objects_dump"})


def petsc_options_given() -> frozenset:
    """The names (without the dash) in PETSc's options database now: taken as a run starts,
    they are the user's (the command line, ``PETSC_OPTIONS``), not the defaults flipfem's
    solvers put there as they are built."""
    from petsc4py import PETSc

    return frozenset(PETSc.Options().getAll())


def unused_petsc_options(given, comm: MPI.Comm = MPI.COMM_WORLD) -> list[str]:
    """The options of ``given`` still in PETSc's options database that nothing read on any
    rank (PETSc's ``PetscOptionsUsed``, through ctypes: petsc4py 3.18 does not offer it),
    sorted; options PETSc reads only as it finalizes are left out. Empty where the PETSc
    library cannot be reached (collective)."""
    import ctypes

    from petsc4py import PETSc

    try:       # the extension module's symbols resolve through the PETSc library it links
        used = ctypes.CDLL(PETSc.__file__).PetscOptionsUsed
    except (OSError, AttributeError):
        local = None
    else:
        now, local = PETSc.Options().getAll(), []
        for name in sorted(given):
            if name in now and name not in _FINALIZE_OPTIONS:
                flag = ctypes.c_int(0)          # PetscBool
                if used(None, name.encode(), ctypes.byref(flag)) == 0 and not flag.value:
                    local.append(name)
    every = comm.allgather(local)
    if any(names is None for names in every):
        return []
    return sorted(set.intersection(*(set(names) for names in every)))


def _warn_unused_options(run: _Run) -> None:
    """One warning line (stderr on rank 0, and run.log) naming the PETSc options given to
    the run that nothing used: misspelt, or for a solver the run does not build
    (collective)."""
    left = unused_petsc_options(run.petsc_given, run.comm)
    if not left:
        return
    text = ("warning: PETSc options never used (misspelt, or for a solver this run does "
            "not build): " + " ".join(f"-{name}" for name in left))
    run.log(text)
    if run.comm.rank == 0:
        import sys

        print(f"flipfem: {text}", file=sys.stderr, flush=True)


def _warn_health(run: _Run) -> list[str]:
    """The warnings of :class:`flipfem.run.health.RunHealth` at the run's end: one line each
    on stderr (rank 0) and in run.log; returns them (collective: the totals)."""
    lines = run.health.warnings(run.scene, run.sim.totals())
    for line in lines:
        run.log(f"warning: {line}")
        if run.comm.rank == 0:
            import sys

            print(f"flipfem: warning: {line}", file=sys.stderr, flush=True)
    return lines


def _finish(run: _Run, t_start: float, lock: io.FolderLock) -> str:
    """The end of a run that reached ``time.end`` or ``time.max_steps`` (collective): the
    last snapshot, summary.json, the log line, the results, the folder's lock released;
    returns :func:`run`'s summary."""
    sim, scene, comm, T = run.sim, run.scene, run.comm, run.scene.time
    if run.snaps is not None:
        run.snaps.maybe_record(final=True)
        run.snaps.write()
    run.check_disk()
    run.fields.close()
    _warn_unused_options(run)
    warnings = _warn_health(run)
    run.destroy()
    reason = "end time reached" if sim.t >= T.end * (1 - 1e-12) else "time.max_steps reached"
    failing = run.strict and bool(warnings)
    run.summary("finished", EXIT_FAILED if failing else EXIT_OK,
                reason + (" with warnings (--strict)" if failing else ""), warnings=warnings)
    run.log(f"finished: {reason}, step {sim.step}, t = {sim.t:.6g}")
    try:
        fit_text = _results(run)
    except (OSError, RuntimeError) as e:   # the pictures on a full disk
        run.full = _disk_full_of(e, run.out)
        if run.full is None:
            raise
    run.check_disk()
    lock.release()
    comm.barrier()   # rank 0 writes the run's files: every rank returns once they exist
    if failing:
        raise RunDegraded(f"--strict: the run finished with {len(warnings)} warning(s) "
                          f"(summary.json, run.log): {warnings[0]}")
    cells = "x".join(map(str, sim.lm.ncells))
    return (f"flipfem: ran scene {scene.name!r} ({scene.dim}D {scene.mesh.kind} mesh {cells}, "
            f"{run.n_global} particles, {comm.size} rank(s), terms "
            f"{', '.join(scene.physics.terms)}): {sim.step} steps to t = {sim.t:.6g} in "
            f"{time.perf_counter() - t_start:.1f} s; output in {run.out}/.{fit_text}")


def _results(run: _Run) -> str:
    """The results of a finished run: the growth-rate fit, the scene-specific results and
    the pictures of the snapshots (rank 0 draws); returns their words for the summary."""
    text = _growth_fit(run)
    if run.scene_rec is not None:
        res = run.scene_rec.write(run.out)
        if "equatorial_fitted" in res:
            text += (f" Equatorial growth rate {res['equatorial_fitted']:.4g}, local theory "
                     f"{res['equatorial_theory']:.4g}; latitude.png, slices.png.")
    if run.snaps is not None and run.comm.rank == 0:
        from flipfem.run import plot

        plot.run_pictures(run.out)
        text += " Pictures: snapshots.png, energy.png."
    return text


def _growth_fit(run: _Run) -> str:
    """The mode's growth rate fitted over its linear window against the reference rate, and
    growth.png (rank 0); returns the words for the summary ("" without a growth rate)."""
    growth, history, scene = run.growth, run.history, run.scene
    fit_text = ""
    if growth is None or len(history) <= 3:
        return fit_text
    from flipfem.run import plot

    t, a = np.array(history).T
    try:
        fit = diagnostics.fit_growth(t, a, *plot.linear_window(t, a))
    except ValueError as e:   # too short a run for a fit window: say so, no traceback
        fit = None
        fit_text = f" No growth-rate fit: {e}."
    if fit is not None:
        fit_text = (f" Mode growth rate {fit.rate:.4g} (fit over [{fit.t0:.3g}, "
                    f"{fit.t1:.3g}]), {growth.get('reference', 'linear theory')} "
                    f"{growth['rate']:.4g}; plot in "
                    "growth.png.")
        if run.comm.rank == 0:
            plot.write_growth(run.out, t, a, growth["rate"], fit, f"{scene.name}: "
                              f"{scene.initial.kind}", draw=run.snaps is None)
    return fit_text


def _restore_snapshots(snaps, restart: dict, run_state: dict) -> None:
    """The snapshot records, schedule and sampling generator of a checkpoint."""
    snaps._next = int(run_state.get("snapshots_next", 0))
    rng = restart["arrays"].get("snapshot_rng")
    if rng is not None:
        snaps._rng.bit_generator.state = json.loads(bytes(np.asarray(rng)).decode())
    records = {}
    for key, v in restart["run"].items():
        if key.startswith("snapshots/"):
            _, r, name = key.split("/", 2)
            records.setdefault(int(r[1:]), {})[name] = v
    snaps.records = []
    for i in sorted(records):
        rec = records[i]
        rec["time"], rec["step"] = float(rec["time"]), int(rec["step"])
        snaps.records.append(rec)
    if snaps.sim.comm.rank != 0:    # only rank 0 keeps records (io.Snapshots._record)
        snaps.records = [{} for _ in snaps.records]


@njit(cache=True, error_model="numpy")
def _cfl_min(h, e, m, v0, B, u0, cell_dofs, g1):
    """min_c h_c / (c_c + max_v |u_v|) over the owned cells (inf for none; NaN if any is),
    c_c^2 = g1 max(e_c, 0) + |B_c|^2 V_c / m_c (no field term where m_c = 0 or B is empty):
    the numpy form took 1.5 ms of a 55 ms step on the 128 x 64 field loop."""
    n, nv = cell_dofs.shape
    d = u0.shape[1]
    out = np.inf
    for c in range(n):
        c2 = g1 * max(e[c], 0.0)
        if B.shape[0] > 0 and m[c] > 0:
            b2 = 0.0
            for i in range(B.shape[1]):
                b2 += B[c, i] * B[c, i]
            c2 += b2 * v0[c] / m[c]
        speed = 0.0
        for v in range(nv):
            s2 = 0.0
            for i in range(d):
                s2 += u0[cell_dofs[c, v], i] * u0[cell_dofs[c, v], i]
            speed = max(speed, np.sqrt(s2))
        r = h[c] / max(np.sqrt(c2) + speed, 1e-300)
        if np.isnan(r):         # as numpy's min: a NaN state gives a NaN step
            return np.nan
        out = min(out, r)
    return out
