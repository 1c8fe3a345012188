"""Cost of one implicit FLIP step against the CFL number, split into its parts.

A 2D hydro scene (default: the built-in kelvin_helmholtz scene's initial condition, tanh shear
layer, periodic in x with walls in z, on 64 x 64 cells with 16 particles per cell) is stepped
at several fast-wave CFL numbers (``time.cfl``; the implicit step allows CFL > 1). For each
CFL (and preconditioner) a fresh Simulation starts from the same seeded particles, takes one
warm-up step, and then ``--steps`` timed steps. Each step's wall time is split into

- transfer: ``Transfer.to_grid`` (P2G, mass matrix, its CG solve) + ``Transfer.to_particles``
  (G2P),
- solve: ``LagrangianStep.begin`` + ``LagrangianStep.solve`` (SNES, every retry),
- relocate: ``Transfer.move`` (G2P of u^theta, then ``particles.relocate``) and the particle
  shifting ``Transfer.even_out`` (``particles.shift``: a volume deposit, G2P, a relocation),
- other: the rest of ``Simulation.advance`` (the CFL time step, bookkeeping),

with the SNES (Newton) and Krylov iterations per step from the dict that ``advance`` returns.
Ratios are against the first variant: cost per step, and cost per unit of simulated time (the
figure a user pays: larger steps need fewer of them).

Usage::

    .venv/bin/python benchmarks/bench_step.py            # writes its section of RESULTS.md
    .venv/bin/python benchmarks/bench_step.py --quick    # 16 x 16 cells, prints only
    # the consistent-mass smoothing of the Schur preconditioner: off (default), 1, 2 sweeps
    .venv/bin/python benchmarks/bench_step.py --cfl 0.5,2,8,32 \
        --preconditioners schur_hypre,schur_hypre_mass,schur_hypre_mass2 \
        --tag "mass smoothing, KH 64^2"
    # the Newton iteration's initial guess: u^n against the extrapolated last change
    .venv/bin/python benchmarks/bench_step.py --cfl 0.5,8,32 --steps 10 \
        --preconditioners schur_hypre_u0,schur_hypre_extrapolate --tag "predictor, KH 64^2"

``--preconditioners`` takes solver.preconditioner values or the names of :data:`VARIANTS`
(a preconditioner with PETSc options and scene overrides). The column ``final abs.
residual`` (|R(u^{n+1})| of the timed solves) shows that a variant's answers meet the same
absolute tolerance.
"""

from __future__ import annotations

import argparse
import os
import time
import tomllib

import _report

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from flipfem import scene as scn  # noqa: E402
from flipfem.geometry import mesh  # noqa: E402
from flipfem.particles import store as particles  # noqa: E402
from flipfem.problems import conditions  # noqa: E402
from flipfem.run import simulation  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="kelvin_helmholtz",
                   help="built-in scene or TOML file (default kelvin_helmholtz); its time.dt "
                        "is dropped so that time.cfl sets the step")
    p.add_argument("--cells", default="64,64", help="mesh.cells (default 64,64)")
    p.add_argument("--per-cell", default="4,4", help="particles.per_cell (default 4,4)")
    p.add_argument("--cfl", default="0.5,2,8,32", help="CFL numbers (default 0.5,2,8,32)")
    p.add_argument("--preconditioners", default="block_jacobi,none",
                   help="solver.preconditioner values to compare (default block_jacobi,none; "
                        "also jacobi)")
    p.add_argument("--steps", type=int, default=5, help="timed steps per variant (default 5)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="further scene overrides")
    p.add_argument("--quick", action="store_true",
                   help="16 x 16 cells, CFL 0.5 and 8, 2 steps; prints only")
    p.add_argument("--results", default=None,
                   help=f"markdown file for the section (default {_report.RESULTS}; not "
                        "written with --quick)")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--tag", default="",
                   help="name of this run's RESULTS.md section (default: the main one); "
                        "e.g. for a run with other --set overrides")
    a = p.parse_args(argv)
    if a.quick:
        a.cells, a.cfl, a.steps = "16,16", "0.5,8", 2
    a.cfl = [float(x) for x in a.cfl.split(",")]
    a.preconditioners = a.preconditioners.split(",")
    return a


def load_scene(args, cfl, preconditioner, sets=()):
    """The scene with the overrides (``sets`` after ``--set``'s); its ``time.dt`` removed,
    ``time.cfl`` set."""
    path = scn.resolve(args.scene)
    raw = tomllib.loads(path.read_text())
    raw.setdefault("time", {}).pop("dt", None)
    overrides = [f"mesh.cells=[{args.cells}]", f"particles.per_cell=[{args.per_cell}]",
                 f"time.cfl={cfl}", f"solver.preconditioner={preconditioner!r}",
                 "output.particles=false", *args.set, *sets]
    origins = scn.apply_overrides(raw, overrides)
    return scn.validate(raw, str(path), base_dir=path.parent, origins=origins,
                        default_name=path.stem)


def copy_store(store):
    return particles.ParticleStore(**{k: v.copy() if isinstance(v, np.ndarray) else
                                      {n: a.copy() for n, a in v.items()}
                                      if isinstance(v, dict) else v
                                      for k, v in vars(store).items()})


PARTS = ("transfer", "solve", "relocate")

#: named variants: solver.preconditioner plus PETSc options (the inner solves of the
#: assembled preconditioners, :mod:`flipfem.grid.preconditioner`)
VARIANTS = {
    "schur_hypre_vcycle": ("schur_hypre", {"flipfem_step_schur_ksp_type": "preonly"}),
    "schur_hypre_smooth": ("schur_hypre", {"flipfem_step_smooth_ksp_max_it": "2"}),
    "schur_hypre_lu": ("schur_hypre", {"flipfem_step_schur_pc_type": "lu"}),
    "vertex_lu": ("vertex_gamg", {"flipfem_step_vamg_pc_type": "lu"}),
    # Eisenstat-Walker: each Newton step's Krylov tolerance from the last nonlinear
    # reduction (PETSc's SNESKSPSetUseEW; versions 1-3)
    "schur_hypre_ew": ("schur_hypre", {"flipfem_step_snes_ksp_ew": "true"}),
    "schur_hypre_ew3": ("schur_hypre", {"flipfem_step_snes_ksp_ew": "true",
                                        "flipfem_step_snes_ksp_ew_version": "3"}),
    # the assembled preconditioner once per step (at u^n), not at every Newton iterate
    "schur_hypre_lag": ("schur_hypre", {"flipfem_step_pc_lag": "true"}),
    "schur_hypre_ew_lag": ("schur_hypre", {"flipfem_step_snes_ksp_ew": "true",
                                           "flipfem_step_pc_lag": "true"}),
    # the Newton iteration's initial guess (solver.predictor): u^n, or u^n plus the last
    # step's change (a scene override: the third entry)
    "schur_hypre_u0": ("schur_hypre", {}, ["solver.predictor='none'"]),
    "schur_hypre_extrapolate": ("schur_hypre", {}, ["solver.predictor='extrapolate'"]),
    "schur_hypre_extrapolate_lag": ("schur_hypre", {"flipfem_step_pc_lag": "true"},
                                    ["solver.predictor='extrapolate'"]),
    # the consistent-mass smoothing around the V-cycle (default off): 1 or 2 sweeps each side
    "schur_hypre_mass": ("schur_hypre", {"flipfem_step_mass_sweeps": "1"}),
    "schur_hypre_mass2": ("schur_hypre", {"flipfem_step_mass_sweeps": "2"}),
}


def variant(name):
    """solver.preconditioner, the PETSc options and the scene overrides of a variant name."""
    v = VARIANTS.get(name, (name, {}))
    return (*v, []) if len(v) == 2 else v


def instrument(sim, acc):
    """Wrap the step's parts so that their wall time adds up in ``acc``."""
    def wrap(obj, name, key):
        f = getattr(obj, name)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[key] += time.perf_counter() - t0

        setattr(obj, name, timed)

    wrap(sim.transfer, "to_grid", "transfer")
    wrap(sim.transfer, "to_particles", "transfer")
    wrap(sim.step_solver, "begin", "solve")
    wrap(sim.step_solver, "solve", "solve")
    wrap(sim.transfer, "move", "relocate")
    wrap(sim.transfer, "even_out", "relocate")


def run_variant(lm, store0, args, cfl, name):
    pc, petsc_opts, sets = variant(name)
    opts = PETSc.Options()
    for k, v in petsc_opts.items():
        opts.setValue(k, v)
    try:
        return _run(lm, store0, args, cfl, pc, sets)
    finally:
        for k in petsc_opts:
            opts.delValue(k)


def _run(lm, store0, args, cfl, pc, sets=()):
    scene = load_scene(args, cfl, pc, sets)
    sim = simulation.Simulation(scene, lm.comm, lm=lm, store=copy_store(store0))
    acc = dict.fromkeys(PARTS, 0.0)
    residuals = []       # |R(u^{n+1})| of every solve, the answer's absolute accuracy
    solve = sim.step_solver.solve

    def solve_and_record(dt):
        result = solve(dt)
        residuals.append(result.residual_norm)
        return result

    sim.step_solver.solve = solve_and_record
    instrument(sim, acc)
    sim.advance()  # warm-up: numba, PETSc objects, first mass-matrix fill
    for k in acc:
        acc[k] = 0.0
    residuals.clear()
    infos, total, cpu = [], 0.0, 0.0
    for _ in range(args.steps):
        lm.comm.Barrier()
        t0, c0 = time.perf_counter(), time.process_time()
        info = sim.advance()
        total += time.perf_counter() - t0
        cpu += time.process_time() - c0
        # linear solves of the (last) SNES solve that stopped short: ksp_max_it, breakdown
        info["ksp_failures"] = sim.step_solver.snes.getLinearSolveFailures()
        infos.append(info)
    sim.destroy()
    n = args.steps
    out = {k: v / n for k, v in acc.items()}
    out["total"] = total / n
    out["cpu"] = cpu / n
    out["other"] = out["total"] - sum(out[k] for k in PARTS)
    for key in ("dt", "snes_iterations", "krylov_iterations", "retries", "ksp_failures"):
        out[key] = float(np.mean([i[key] for i in infos]))
    out["krylov_per_newton"] = out["krylov_iterations"] / max(out["snes_iterations"], 1e-300)
    out["residual"] = float(np.exp(np.mean(np.log(np.maximum(residuals, 1e-300)))))
    out["steps"] = n
    return out


def report(args, results, n_particles, ncells):
    title = "Implicit FLIP step against CFL (bench_step.py)"
    lines = _report.header(title + (f", {args.tag}" if args.tag else ""))
    lines += [f"- scene: `{args.scene}` initial condition, mesh {ncells} cells, "
              f"{n_particles:,} particles ({args.per_cell.replace(',', ' x ')} per cell); "
              f"`time.dt` dropped, `time.cfl` varied; further overrides: "
              f"{', '.join(args.set) or 'none'}",
              f"- per variant: 1 warm-up step, then the mean of {args.steps} timed steps "
              "(wall time, ms per step); `KSP stops` = linear solves per step that ended "
              "unconverged (at solver.ksp_max_it; SNES goes on with them); `final abs. "
              "residual` = geometric mean of |R(u^{n+1})| over the timed solves", ""]
    head = ["preconditioner", "CFL", "dt", "transfer", "solve", "relocate", "other",
            "total ms/step", "CPU ms/step", "SNES its/step", "Krylov its/step", "Krylov/Newton",
            "KSP stops/step", "retries", "final abs. residual", "CPU/step ratio",
            "CPU/sim. time ratio"]
    body = []
    ref = results[0][2]
    for pc, cfl, r in results:
        body.append([pc, f"{cfl:g}", f"{r['dt']:.3g}",
                     *(f"{1e3 * r[k]:.0f}" for k in (*PARTS, "other", "total", "cpu")),
                     f"{r['snes_iterations']:.1f}", f"{r['krylov_iterations']:.1f}",
                     f"{r['krylov_per_newton']:.1f}", f"{r['ksp_failures']:.1f}",
                     f"{r['retries']:.1f}", f"{r['residual']:.2e}",
                     f"{r['cpu'] / ref['cpu']:.2f}",
                     f"{(r['cpu'] / r['dt']) / (ref['cpu'] / ref['dt']):.3f}"])
    lines += [*_report.table(head, body), ""]
    for pc in args.preconditioners:
        rs = [(cfl, r) for p, cfl, r in results if p == pc]
        if len(rs) >= 2:
            c = np.log([cfl for cfl, _ in rs])
            k = np.log([max(r["krylov_per_newton"], 1e-300) for _, r in rs])
            slope = np.polyfit(c, k, 1)[0]
            lines.append(f"- {pc}: Krylov iterations per Newton step grow from "
                         f"{rs[0][1]['krylov_per_newton']:.1f} (CFL {rs[0][0]:g}) to "
                         f"{rs[-1][1]['krylov_per_newton']:.1f} (CFL {rs[-1][0]:g}), "
                         f"a least-squares power law ~ CFL^{slope:.2f}")
    lines += [f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = parse_args()
    comm = MPI.COMM_WORLD
    scene0 = load_scene(args, args.cfl[0], variant(args.preconditioners[0])[0])
    lm = mesh.from_scene(scene0, comm)
    store0 = conditions.seed(lm, scene0)
    n_particles = comm.allreduce(len(store0), op=MPI.SUM)
    ncells = "x".join(map(str, lm.ncells))
    results = []
    for pc in args.preconditioners:
        for cfl in args.cfl:
            r = run_variant(lm, store0, args, cfl, pc)
            results.append((pc, cfl, r))
            if comm.rank == 0:
                print(f"{pc} CFL {cfl:g}: {1e3 * r['total']:.0f} ms/step, "
                      f"{r['snes_iterations']:.1f} SNES, {r['krylov_iterations']:.1f} Krylov",
                      flush=True)
    if comm.rank == 0:
        lines = report(args, results, n_particles, ncells)
        print("\n".join(lines))
        if not args.no_write and (args.results is not None or not args.quick):
            path = _report.Path(args.results) if args.results else _report.RESULTS
            _report.write_section("bench_step" + (f" {args.tag}" if args.tag else ""),
                                  lines, path)
            print(f"written to {path}")


if __name__ == "__main__":
    main()
