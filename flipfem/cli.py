"""Command line: ``flipfem run | check | plot | warmup | scenes | docs``.

Exit status: 0 success, 2 bad input (one line naming the file and the key; nothing is written),
3 a step failed after its retries (a checkpoint of the state before it is written first),
4 stopped by SIGTERM or SIGINT (after the current step, with a checkpoint), 5 the disk (or the
quota) is full (one line; the last complete checkpoint is kept, no temporary file is left, and
a run that could not start removes its folder again).

``flipfem run --restart RUN_DIR`` continues a run from its newest checkpoint (or from a given
checkpoint file), in the same folder or into ``--out``; only :data:`RESTART_SAFE` keys may be
changed with ``--set`` on a restart. A run holds its folder's lock (``RUN_DIR/.lock``,
:class:`flipfem.run.io.FolderLock`): a second run or restart of a folder in use is refused
(exit 2), as is a checkpoint that fails its checksums or is not of the folder's run.

PETSc options reach PETSc's options database before any solver is built: the arguments after
``--`` (``flipfem run default -- -flipfem_step_snes_monitor``), single-dash arguments the CLI
does not know (``-flipfem_step_ksp_type cg``) and, as always with PETSc, the environment
variable ``PETSC_OPTIONS``. The prefixes: ``flipfem_step_`` (the implicit step's SNES and its
KSP; ``flipfem_step_schur_``, ``flipfem_step_vamg_`` its preconditioner's inner solves),
``flipfem_projection_`` (the projection's KSP; in 3D ``flipfem_projection_amg_`` and
``flipfem_projection_planes_``), ``flipfem_mass_`` (the consistent mass matrix),
``flipfem_field_`` (the mass-matrix field transfer), ``flipfem_resistive_`` (the resistive
diffusion), ``flipfem_helicity_`` (the 3D vector potential).
"""

from __future__ import annotations

import argparse
import logging
import re
import sys

from flipfem import __version__

EXIT_BAD_INPUT = 2
EXIT_SOLVER_FAILED = 3
EXIT_INTERRUPTED = 4
EXIT_DISK_FULL = 5

EXIT_CODES = """exit status:
  0  success
  1  an unexpected error (a bug: a traceback; summary.json says so)
  2  bad input: a scene key, a file, an option, an output folder that cannot be made or is
     in use by another run, a damaged checkpoint or one of another run, too much memory, a
     non-positive initial density or pressure (one line; nothing written)
  3  a step failed after its retries (a checkpoint and the particles are in the run folder),
     or with --strict a run finished with warnings (summary.json "warnings")
  4  stopped by SIGTERM/SIGINT after a step, with a checkpoint (the state is in the run folder)
  5  the disk (or the quota) is full: the run stopped at the write that failed, its last
     complete checkpoint kept (summary.json "disk_full"; free space, then --restart); a run
     that could not start removed its folder again (one line; no temporary file left)"""

#: scene keys a restart may change (--set); anything else would not continue the same run
RESTART_SAFE = frozenset({
    "time.end", "time.max_steps",
    "output.diagnostics_every", "output.helicity_every", "output.fields_every",
    "output.particles_every",
    "output.checkpoint_every", "output.checkpoint_seconds", "output.checkpoint_keep",
    "solver.snes_rtol", "solver.snes_atol", "solver.snes_max_it", "solver.ksp_rtol",
    "solver.ksp_max_it", "solver.field_transfer_rtol", "solver.projection_rtol",
    "solver.retries", "solver.predictor",
})

EXAMPLES = {
    None: """examples:
  flipfem run                                   # the default scene: MHD Kelvin-Helmholtz
  flipfem run field_loop --set time.end=0.5     # a built-in scene, one key overridden
  flipfem plot runs/default-20260101-120000     # redraw a run's pictures
  flipfem scenes                                # list the built-in scenes
  mpirun -n 2 python -m mpi4py -m flipfem run default --quiet""",
    "run": """examples:
  flipfem run                                   # the default scene into runs/default-<time>/
  flipfem run my_scene.toml --out runs/try1 --set mesh.cells=[48,96] --set solver.theta=0.6
  flipfem run default -- -flipfem_step_snes_monitor -flipfem_step_ksp_view
  PETSC_OPTIONS="-flipfem_step_ksp_type cg" flipfem run default
  flipfem run default --set output.checkpoint_every=100    # checkpoints/ckpt_<step>.h5
  flipfem run --restart runs/default-20260101-120000 --set time.end=20
PETSc options: after "--", or any single-dash option flipfem does not know; prefixes
flipfem_step_ (implicit step SNES/KSP), flipfem_projection_ (3D: also _amg_, _planes_),
flipfem_mass_, flipfem_field_, flipfem_resistive_, flipfem_helicity_.""",
    "check": """examples:
  flipfem check my_scene.toml
  flipfem check default --set mesh.cells=[16,8]""",
    "plot": """examples:
  flipfem plot runs/default-20260101-120000                 # snapshots.png, energy.png, growth.png
  flipfem plot RUN --field magnetic_field.x --colour speed --times 0,5,8.5
  flipfem plot RUN --slice y=0.5 --out pictures/            # a 3D run through the plane y = 0.5
  flipfem plot RUN --movie --source fields                  # also movie.gif, every field frame
fields: density, tracer (passive colour), magnetic_field (|B|, or .x/.y/.z), and in runs
without snapshots.npz every field of fields.h5; particle colours: tracer, speed, field
(|mu_p|/V_p), energy, mass, velocity(.x/.y/.z), moment, volume.""",
    "warmup": """examples:
  flipfem warmup        # compile and cache the numba kernels and DOLFINx forms (make setup)""",
    "scenes": """examples:
  flipfem scenes""",
    "docs": """examples:
  flipfem docs > docs/scenes.md""",
}


def _epilog(name):
    return EXAMPLES[name] + "\n\n" + EXIT_CODES


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(prog="flipfem", description="FLIP MHD particle-in-cell "
                                "magnetohydrodynamics on DOLFINx hexahedral meshes",
                                epilog=_epilog(None), formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"flipfem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def add(name, help_text):
        return sub.add_parser(name, help=help_text, description=help_text,
                              epilog=_epilog(name), formatter_class=fmt)

    def scene_args(sp, optional=False):
        sp.add_argument("scene", nargs="?" if optional else None,
                        default="default" if optional else None,
                        help="scene file (TOML) or built-in scene name"
                        + (" (default: 'default')" if optional else ""))
        sp.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override a scene key (repeatable)")

    run = add("run", "run a scene and write its output folder")
    scene_args(run, optional=True)
    run.add_argument("--out", help="output folder (default: output.folder, or runs/<name>-<time>)")
    run.add_argument("--quiet", action="store_true", help="no progress display or summary")
    run.add_argument("--restart", metavar="RUN_DIR", default=None,
                     help="continue the run in RUN_DIR from its newest checkpoint (or from a "
                     "checkpoint file); in RUN_DIR itself unless --out is given; --set may "
                     "change only " + ", ".join(sorted(RESTART_SAFE)))
    run.add_argument("--force", action="store_true", help="run even if the memory estimate "
                     "exceeds the machine's memory")
    run.add_argument("--strict", action="store_true", help="exit status 3 when the run "
                     "finishes with warnings (many retries, non-positive particle energies, "
                     "drifting totals: flipfem/run/health.py)")
    check = add("check", "parse and validate a scene, then stop")
    scene_args(check)
    check.add_argument("--out", help="also check that this output folder can be made")
    plot = add("plot", "draw the pictures of a run folder")
    plot.add_argument("folder", metavar="RUN_DIR", help="a run folder")
    plot.add_argument("--field", default=None, help="cell field of the upper row (default: "
                      "tracer where recorded, but density, |B| or the component of B that "
                      "varies where the tracer shows nothing: shock capturing, two states "
                      "side by side, no motion along the last axis, a fluid at rest or in "
                      "uniform translation)")
    plot.add_argument("--colour", default=None, help="particle colour (default: tracer, the "
                      "side the fluid started on, where that is the default field, else speed)")
    plot.add_argument("--times", default=None, help="comma-separated times (the nearest "
                      "recorded frames; default: up to --count evenly spread)")
    plot.add_argument("--count", type=int, default=6, help="frames drawn (default 6)")
    plot.add_argument("--slice", default=None, metavar="AXIS=VALUE",
                      help="3D runs: the plane drawn (default: y through the middle, or "
                      "the axis one cell thick)")
    plot.add_argument("--movie", action="store_true", help="also write movie.gif (pillow) of "
                      "every frame of the source")
    plot.add_argument("--source", choices=("auto", "snapshots", "fields"), default="auto",
                      help="snapshots.npz (auto: where it exists) or fields.h5 + particles.h5 "
                      "(every fields_every steps: more frames for a movie)")
    plot.add_argument("--out", default=None, help="folder for the pictures (default: RUN_DIR)")
    add("warmup", "compile the numba kernels and DOLFINx forms once (a tiny run)")
    add("scenes", "list the built-in scenes")
    add("docs", "print the scene-file reference (docs/scenes.md)")
    return p


#: a PETSc option: one dash, then a letter (a negative number is a value, not an option)
_PETSC_OPTION = re.compile(r"^-[A-Za-z_]")


def split_petsc_options(argv: list[str]) -> tuple[list[str], list[str]]:
    """Split a command line into flipfem's arguments and PETSc's: everything after ``--``,
    and every single-dash option flipfem does not know with the value that follows it (a
    token that is not itself an option). Returns (flipfem argv, PETSc argv)."""
    argv = list(argv)
    petsc, tail = [], []
    if "--" in argv:
        i = argv.index("--")
        argv, tail = argv[:i], argv[i + 1:]
    known = {"-h"}
    ours, i = [], 0
    while i < len(argv):
        a = argv[i]
        if _PETSC_OPTION.match(a) and a not in known and not a.startswith("--"):
            petsc.append(a)
            if i + 1 < len(argv) and not argv[i + 1].startswith("-"):
                # a value, unless it is the scene (the first positional of run/check)
                petsc.append(argv[i + 1])
                i += 1
        else:
            ours.append(a)
        i += 1
    return ours, petsc + tail


def insert_petsc_options(petsc_argv: list[str]) -> None:
    """Put ``-name [value]`` arguments into PETSc's global options database (before solvers
    are built: every flipfem solver calls setFromOptions on its prefix)."""
    if not petsc_argv:
        return
    from petsc4py import PETSc

    PETSc.Options().insertString(" ".join(petsc_argv))


def _say(text: str, stream=None) -> None:
    from mpi4py import MPI

    if MPI.COMM_WORLD.rank == 0:
        print(text, file=stream or sys.stdout, flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ours, petsc = split_petsc_options(argv)
    args = _parser().parse_args(ours)
    if petsc and args.command != "run":
        _say(f"flipfem: PETSc options ({' '.join(petsc)}) are only taken by 'run'", sys.stderr)
        return EXIT_BAD_INPUT
    insert_petsc_options(petsc)
    # FFCx's just-in-time builds log every compiler call at INFO level on the root logger
    logging.getLogger().addFilter(lambda r: r.levelno >= logging.WARNING)
    from flipfem import scene as scn
    from flipfem.options import SceneError

    if args.command == "plot":
        return _plot(args)
    if args.command == "warmup":
        return _warmup()

    if args.command == "scenes":
        for name, path in scn.builtin_scenes().items():
            try:
                s = scn.load(path, check_files=False)
                desc = s.scene.description
            except SceneError as e:  # a broken built-in scene is a bug: show it, don't hide it
                desc = f"(invalid: {e})"
            _say(f"{name:24s} {desc}")
        return 0
    if args.command == "docs":
        _say(scn.options_markdown())
        return 0

    from flipfem.run.simulation import RunDegraded, RunInterrupted, SolverFailure, preflight, run

    restart = None
    try:
        if args.command == "run" and args.restart:
            scene, restart = _restart_scene(args)
        else:
            scene = scn.load(args.scene, args.overrides)
        if args.command == "check":
            preflight(scene, args.out)
    except (SceneError, FileExistsError) as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_BAD_INPUT
    if args.command == "check":
        _say(f"{scene.source}: ok ({scene.dim}D {scene.mesh.kind} mesh "
             f"{'x'.join(map(str, scene.mesh.cells))}, initial {scene.initial.kind!r}, "
             f"terms {', '.join(scene.physics.terms)})")
        return 0

    from flipfem.run.io import DiskFull

    try:
        summary = run(scene, folder=args.out, quiet=args.quiet, restart=restart,
                      force=args.force, strict=args.strict)
    except DiskFull as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_DISK_FULL
    except SceneError as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_BAD_INPUT
    except FileExistsError as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_BAD_INPUT
    except (SolverFailure, RunDegraded) as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_SOLVER_FAILED
    except RunInterrupted as e:
        _say(f"flipfem: {e}", sys.stderr)
        return EXIT_INTERRUPTED
    if not args.quiet:
        _say(summary)
    return 0


def _restart_scene(args):
    """The scene of a checkpoint with the --set overrides (only :data:`RESTART_SAFE` keys),
    and the checkpoint's data for :func:`flipfem.run.simulation.run`, verified before anything
    expensive (the mesh, the compile): the run folder not in use by another run (a restart in
    place), the checkpoint's checksums and step (:func:`flipfem.run.checkpoint.read`), its
    scene and mesh those of the folder's run (:func:`flipfem.run.checkpoint.check_fits`).

    Raises:
        SceneError: no checkpoint, a damaged one or one of another run, an old one (without
            logical ids) on another rank count, an unsafe key, a scene argument, a superseded
            checkpoint continued in place.
        FileExistsError: the run folder is in use by another run (a restart in place).
    """
    import tomllib
    from pathlib import Path

    from flipfem import scene as scn
    from flipfem.options import SceneError
    from flipfem.run import checkpoint

    if args.scene not in (None, "default") and args.scene != args.restart:
        raise SceneError("--restart", "scene", f"{args.scene!r} given with --restart: the "
                         "scene comes from the checkpoint (change safe keys with --set)")
    try:
        path = checkpoint.latest(Path(args.restart))
        folder = checkpoint.folder_of(path)
        if args.out is None:
            _check_in_place(path, folder)
        data = checkpoint.read(path)
    except checkpoint.CheckpointError as e:
        raise SceneError("--restart", "checkpoint", str(e)) from None
    text = data["attrs"]["scene"]
    raw = tomllib.loads(text)
    base = scn.validate(tomllib.loads(text), str(path), check_files=False)
    if base.mesh.kind in ("gmsh", "meshio"):   # cells read from the file: not a scene key
        raw["mesh"].pop("cells", None)
    origins = scn.apply_overrides(raw, args.overrides)
    for key in origins:
        if key not in RESTART_SAFE:
            raise SceneError(origins[key], key, "cannot change on a restart (it would not "
                             "continue the same run); allowed: " + ", ".join(sorted(RESTART_SAFE)))
    scene = scn.validate(raw, str(path), origins=origins, default_name=base.name)
    try:
        checkpoint.check_fits(path, data["attrs"], base, RESTART_SAFE)
    except checkpoint.CheckpointError as e:
        raise SceneError("--restart", "checkpoint", str(e)) from None
    data["from"], data["path"] = str(folder), str(path)
    return scene, data


def _check_in_place(path, folder) -> None:
    """Refuse a restart in ``folder`` itself that another run is writing, or from a
    superseded checkpoint (a rewind moved it out of its folder's timeline: it may be continued
    into a new folder only). Collective.

    Raises:
        FileExistsError: the folder is in use (:func:`flipfem.run.io.lock_problem`).
        CheckpointError: a superseded checkpoint.
    """
    from mpi4py import MPI

    from flipfem.run import checkpoint, io

    comm = MPI.COMM_WORLD
    if folder.parent.name == checkpoint.SUPERSEDED:
        raise checkpoint.CheckpointError(
            f"{path} belongs to a timeline a rewinding restart superseded; continue it into a "
            "new folder (--out NEW)")
    busy = comm.bcast(io.lock_problem(folder) if comm.rank == 0 else None, root=0)
    if busy:
        raise io.FolderBusy(busy)


if __name__ == "__main__":
    sys.exit(main())


def _plot(args) -> int:
    from flipfem.run import plot

    try:
        times = [float(t) for t in args.times.split(",")] if args.times else None
        files = plot.run_pictures(args.folder, args.field, args.colour, times, args.count,
                                  args.slice, args.movie, args.out, args.source)
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        # (a KeyError's str() is its message in quotes)
        text = e.args[0] if isinstance(e, KeyError) and e.args else e
        _say(f"flipfem: plot {args.folder}: {text}", sys.stderr)
        return EXIT_BAD_INPUT
    _say("flipfem: wrote " + ", ".join(str(f) for f in files))
    return 0


def _warmup() -> int:
    """A tiny run of the default scene (and of a 3D scene) into a temporary folder: fills
    numba's cache (``flipfem/__pycache__``) and FFCx's (``~/.cache/fenics``)."""
    import tempfile
    import time

    from mpi4py import MPI

    from flipfem import jit
    from flipfem import scene as scn
    from flipfem.run.simulation import run

    t0 = time.perf_counter()
    runs = [("default", ["mesh.cells=[8, 8]", "particles.per_cell=[2, 2]", "time.end=0.04",
                         "output.snapshot_times=[]"]),
            ("field_loop_3d", ["mesh.cells=[4, 4, 4]", "particles.per_cell=[2, 2, 2]",
                               "time.end=0.02", "time.dt=0.01", "output.particles=false"])]
    with jit.CompileWatch(jit.rank0_printer()) as watch:
        for name, over in runs:
            tmp = MPI.COMM_WORLD.bcast(tempfile.mkdtemp(prefix="flipfem-warmup-")
                                       if MPI.COMM_WORLD.rank == 0 else None)
            run(scn.load(name, over), folder=tmp + "/run", quiet=True)
    _say(f"flipfem warmup: {watch.kernels} kernels compiled in {watch.seconds:.0f} s "
         f"({time.perf_counter() - t0:.0f} s in all); later runs start at once")
    return 0
