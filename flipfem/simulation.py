"""Running a scene: mesh, particles, the FLIP cycle step after step, diagnostics and output.

One step (docs/method.md, "The FLIP cycle"): P2G (:class:`flipfem.flip.Transfer`), the
implicit Lagrangian grid solve (:class:`flipfem.solver.LagrangianStep`), G2P of the changes,
move and relocate. A step whose nonlinear solve fails is retried with dt/2 (``solver.retries``
times); if it still fails, the particles are written to the run folder and
:class:`SolverFailure` is raised (the CLI exits with status 3).
"""

from __future__ import annotations

import time

import numpy as np
from mpi4py import MPI

from flipfem import diagnostics, initial, io, mesh, particles
from flipfem.options import SceneError


class SolverFailure(RuntimeError):
    """A step failed even after its retries; the state was written before this is raised."""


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
        from flipfem import flip, physics, solver

        missing = [t for t in scene.physics.terms if t not in physics.TERMS]
        if missing:
            raise SceneError(scene.source, "physics.terms",
                             f"{', '.join(missing)} not implemented; implemented: "
                             + ", ".join(physics.TERMS))
        self.scene, self.comm = scene, comm
        self.lm = lm or mesh.from_scene(scene, comm)
        self.store = store if store is not None else particles.seed(self.lm, scene)
        self.transfer = flip.Transfer(self.lm, scene)
        #: figures of the moments' start from the vector potential (empty if not used)
        self.moments_start = {}
        if store is None and self.transfer.magnetic:
            self._start_moments()
        self.step_solver = solver.LagrangianStep(self.lm, scene)
        self.t = 0.0
        self.step = 0
        self._resistive = next((t for t in self.step_solver.terms if t.name == "resistive"),
                               None)
        #: 3D resistive scenes: sum over the steps of -2 dt int E . B, the resistive change of
        #: the magnetic helicity since t = 0 (diagnostics column helicity_resistive)
        self.helicity_resistive = 0.0
        self.h = _cell_widths(self.lm)
        self._fields = None

    def _start_moments(self) -> None:
        """``particles.moments``: replace the seeded B(x_p) V_p by moments whose deposit is
        the discrete curl of the condition's vector potential ("potential", and "auto" when
        the condition gives one) or the condition's field at the cell centres
        ("cell_centres")."""
        from flipfem import initial

        scene, lm = self.scene, self.lm
        ic = initial.get(scene.initial.kind)
        choice = scene.particles.moments
        ctx = initial.context(scene, lm)
        if choice == "cell_centres":
            centres = self.transfer.x0.mean(axis=1)
            state = ic.state(scene.initial.params, centres, ctx)
            B = state.get("magnetic_field", np.zeros_like(centres))
            self.moments_start = self.transfer.moments_from_cell_field(self.store, B)
        elif choice != "field" and ic.potential is not None:
            A = ic.potential(scene.initial.params, lm.vertex_coords[lm.dof_logical], ctx)
            self.moments_start = self.transfer.moments_from_potential(self.store, A)

    def cfl_dt(self, grid) -> float:
        """dt = cfl min_c h_c / (c_c + |u|_c) (c the sound speed, |u| the largest vertex speed
        of the cell); the solve is implicit, so cfl > 1 is allowed."""
        gamma = self.scene.physics.gamma
        c = np.sqrt(gamma * (gamma - 1.0) * np.maximum(grid.cell_energy, 0.0))
        speed = np.linalg.norm(grid.u0[self.lm.cell_dofs], axis=2).max(axis=1)
        local = np.min(self.h / np.maximum(c + speed, 1e-300)) if self.h.size else np.inf
        return self.scene.time.cfl * self.comm.allreduce(local, op=MPI.MIN)

    def advance(self, dt_max: float | None = None) -> dict:
        """One FLIP step, with retries at dt/2; returns the step's figures."""
        grid = self.transfer.to_grid(self.store)
        dt = self.scene.time.dt if self.scene.time.dt is not None else self.cfl_dt(grid)
        if dt_max is not None:
            dt = min(dt, dt_max)
        s = self.step_solver
        s.begin(grid)
        tries = []
        for _ in range(self.scene.solver.retries + 1):
            result = s.solve(dt)
            tries.append((dt, result.reason))
            if result.converged:
                break
            dt *= 0.5
        else:
            raise SolverFailure(f"step {self.step + 1} at t = {self.t:.6g}: the nonlinear solve "
                                f"failed for dt = " + ", ".join(f"{d:.3g} (SNES reason {r})"
                                                                for d, r in tries))
        res = self._resistive
        if res is not None and self.lm.dim == 3:
            self.helicity_resistive += res.helicity_source
        self.transfer.to_particles(self.store, grid, result)
        moved = self.transfer.move(self.store, result, dt)
        if self.scene.particles.shift > 0.0 and "volume" in self.store.extra:
            self.transfer.even_out(self.store, self.scene.particles.shift)
        self.t += dt
        self.step += 1
        ctl = self.scene.control
        controlled = {}
        if ctl.enabled and self.step % ctl.interval == 0:
            from flipfem.control import control

            c = control(self.lm, self.store, ctl.min_per_cell, ctl.target_per_cell,
                        ctl.max_per_cell, self.scene.particles.cell_shape)
            controlled = {"control_created": c["created"], "control_removed": c["removed"],
                          "control_skipped": c["skipped"], "control_seconds": c["seconds"]}
        field = {}
        if self.transfer.magnetic and self.transfer.field_transfer == "mass_matrix":
            field = {"field_iterations": self.transfer.field_iterations,
                     "field_residual": self.transfer.field_residual}
        return {"dt": dt, "snes_iterations": result.snes_iterations,
                "krylov_iterations": result.krylov_iterations, "retries": len(tries) - 1,
                **moved, **controlled, **field}

    def totals(self) -> dict:
        """Particle totals, and for magnetic scenes the grid field's energy sum V |B|^2 / 2,
        relative div B, current density, vorticity (and in 3D int J . B and the magnetic
        helicity) at the current particle state
        (:class:`flipfem.diagnostics.FieldDiagnostics`; collective)."""
        row = totals(self.store, self.comm)
        if self.transfer.magnetic:
            B, _ = self.transfer.magnetic_field(self.store)
            row["magnetic"] = self.transfer.magnetic_energy
            row["divb"] = self.transfer.divb
            row["total"] += row["magnetic"]
            if self._fields is None:
                self._fields = diagnostics.FieldDiagnostics(self.lm)
            row.update(self._fields.row(self.store, B))
            if self._resistive is not None and "helicity" in row:
                row["helicity_resistive"] = self.helicity_resistive
        return row

    def destroy(self) -> None:
        self.step_solver.destroy()
        self.transfer.destroy()
        if self._fields is not None:
            self._fields.destroy()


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

    from flipfem import transfer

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
            M = transfer.p2g_cell(lm, st, st.extra["moment"], shape) / V[:, None]
            r = sim.transfer.projection.project(M)
            if name == "magnetic_field":
                cell(name, r.B, vector=True)
            elif name == "magnetization":
                cell(name, M, vector=True)
            else:
                phi = fem.Function(lm.Q1, name="phi")
                phi.x.array[:] = sim.transfer.projection.phi.x.array
                out.append(phi)
    return out


def run(scene, folder: str | None = None, quiet: bool = False,
        comm: MPI.Comm = MPI.COMM_WORLD) -> str:
    """Run ``scene`` into a new run folder; returns a summary of what ran.

    Unless ``quiet``, a run that has to compile numba kernels says so on stderr, with the time
    it took (:class:`flipfem.jit.CompileWatch`)."""
    from flipfem import jit

    with jit.CompileWatch(None if quiet else jit.rank0_printer(comm)) as watch:
        return _run(scene, folder, quiet, comm, watch)


def _run(scene, folder, quiet, comm, watch) -> str:
    t0 = time.perf_counter()
    sim = Simulation(scene, comm)
    out = io.make_run_folder(scene, folder, comm)
    io.write_provenance(out, scene, comm)
    lm, o, T = sim.lm, scene.output, scene.time
    n_global = comm.allreduce(len(sim.store), op=MPI.SUM)
    extra = ("particles", "retries", "reflected", "migrated")
    control_columns = ("control_created", "control_removed", "control_skipped",
                       "control_seconds")
    if scene.control.enabled:
        extra += control_columns
    if sim.transfer.magnetic:
        extra += diagnostics.field_columns(lm, resistive=sim._resistive is not None)
    ic = initial.get(scene.initial.kind)
    growth = ic.growth(scene.initial.params, initial.context(scene, lm)) if ic.growth else None
    history = []
    if growth is not None:
        extra += ("mode_amplitude",)

    def mode_row():
        if growth is None:
            return {}
        a = diagnostics.mode_amplitude(sim.store, growth, comm)
        history.append((sim.t, a))
        return {"mode_amplitude": a}
    progress = io.Progress(T.end, quiet=quiet, comm=comm)
    fields = io.FieldWriter(out / "fields.xdmf", lm.msh, comm)

    dumped = {"fields": [], "particles": []}
    snaps = None
    if o.snapshots or o.snapshot_times:
        # a passive colour: mass x 1 for the particles that start in the upper half of the box
        # (the last coordinate), so tracer / mass shows where each side's fluid went
        z = lm.X[..., -1]
        sim.store.extra["tracer"] = sim.store.mass * (sim.store.x[:, -1] > 0.5 * (z.min()
                                                                                 + z.max()))
        snaps = io.Snapshots(out / "snapshots.npz", sim, o.snapshots, T.end,
                             times=o.snapshot_times)
        snaps.maybe_record()

    def dump(what=("fields", "particles")):
        """Write the fields and/or particles of this step, once per step."""
        if "fields" in what and sim.step not in dumped["fields"]:
            dumped["fields"].append(sim.step)
            fields.write(grid_fields(sim, o.fields), sim.t)
        if o.particles and "particles" in what and sim.step not in dumped["particles"]:
            dumped["particles"].append(sim.step)
            io.write_particles(out / "particles.h5", sim.step, sim.t, sim.store.arrays(), comm)

    failure = None
    with io.DiagnosticsWriter(out / "diagnostics.csv", extra=extra, comm=comm) as diag:
        diag.write({"step": 0, "time": 0.0, **sim.totals(), **mode_row(), "particles": n_global,
                    "wall_seconds": time.perf_counter() - t0})
        dump()
        while sim.t < T.end * (1 - 1e-12) and sim.step < T.max_steps:
            try:
                info = sim.advance(dt_max=T.end - sim.t)
            except SolverFailure as e:
                failure = e
                break
            if sim.step % o.diagnostics_every == 0:
                diag.write({"step": sim.step, "time": sim.t, **sim.totals(), **mode_row(),
                            "particles": comm.allreduce(len(sim.store), op=MPI.SUM),
                            "wall_seconds": time.perf_counter() - t0,
                            **{k: info[k] for k in ("dt", "snes_iterations",
                                                    "krylov_iterations", "retries",
                                                    "reflected", "migrated", *control_columns)
                               if k in info}})
            if o.fields_every and sim.step % o.fields_every == 0:
                dump(("fields",))
            if o.particles_every and sim.step % o.particles_every == 0:
                dump(("particles",))
            if snaps is not None:
                snaps.maybe_record()
            if sim.step == 1:
                watch.report()
            progress.update(sim.step, sim.t)
    progress.close()
    dump()
    if snaps is not None:
        snaps.maybe_record(final=True)
        snaps.write()
    fields.close()
    sim.destroy()
    if failure is not None:
        raise SolverFailure(f"{failure}; the state at t = {sim.t:.6g} is in {out}/")
    fit_text = ""
    if growth is not None and len(history) > 3:
        from flipfem import plot

        t, a = np.array(history).T
        fit = diagnostics.fit_growth(t, a, *plot.linear_window(t, a))
        fit_text = (f" Mode growth rate {fit.rate:.4g} (fit over [{fit.t0:.3g}, {fit.t1:.3g}]),"
                    f" linear theory {growth['rate']:.4g}; plot in growth.png.")
        if comm.rank == 0:
            plot.write_growth(out, t, a, growth["rate"], fit, f"{scene.name}: "
                              f"{scene.initial.kind}")
    if snaps is not None and comm.rank == 0:
        from flipfem import plot

        plot.run_pictures(out)
        fit_text += " Pictures: snapshots.png, energy.png."
    cells = "x".join(map(str, lm.ncells))
    return (f"flipfem: ran scene {scene.name!r} ({scene.dim}D {scene.mesh.kind} mesh {cells}, "
            f"{n_global} particles, {comm.size} rank(s), terms {', '.join(scene.physics.terms)}):"
            f" {sim.step} steps to t = {sim.t:.6g} in {time.perf_counter() - t0:.1f} s; "
            f"output in {out}/.{fit_text}")
