"""Scene files: the one place where user input is parsed and validated.

A scene is a TOML file with the sections of :data:`OPTIONS` (plus the parameters of the chosen
initial condition in ``[initial]``). :func:`load` reads it, applies ``--set section.key=value``
overrides, checks every key against its :class:`~flipfem.options.Option` row and the cross-key
rules below, and returns a frozen, typed :class:`Scene`. Any problem raises
:class:`~flipfem.options.SceneError`, whose text is the single line the CLI prints (exit 2).

Example::

    [mesh]
    kind = "box"
    size = [2.0, 1.0]
    cells = [64, 32]
    periodic = [true, false]

    [initial]
    kind = "uniform"
    density = 1.0
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from flipfem.options import Option, SceneError, toml_value
from flipfem.problems import conditions, kinematic
from flipfem.problems.conditions import user

#: the largest PETSc integer (32-bit indices): a bound of iteration counts and of the numbers of
#: cells and of particles per cell
PETSC_INT_MAX = 2**31 - 1
#: Physics terms a scene can switch on; only the listed ones are built and run.
TERMS = ("hydro", "magnetic", "resistive", "gravity")
#: mesh.kind: a box, or a mesh file read by gmsh or by meshio (:data:`MESH_FILE_KINDS`).
MESH_KINDS = ("box", "gmsh", "meshio")
#: the mesh kinds of a file (``mesh.file``, ``mesh.dim`` required; the file fixes the cells)
MESH_FILE_KINDS = ("gmsh", "meshio")
#: Fields the output can write (cell or vertex functions, as XDMF).
FIELDS = ("density", "velocity", "pressure", "internal_energy", "magnetic_field",
          "magnetization", "phi", "particles_per_cell")

OPTIONS: dict[str, tuple[Option, ...]] = {
    "scene": (
        Option("name", "str", "", "short name of the scene (default: the file name)"),
        Option("description", "str", "", "one line saying what the scene models"),
    ),
    "mesh": (
        Option("kind", "str", "box", "how the mesh is made: a (graded) box; a gmsh file (.msh, "
               ".geo: faces are its physical groups xmin..zmax); or a file of any format "
               "meshio reads (meshio: .vtu, .vtk, .inp, .xdmf, .med, ...; faces are its cell "
               "or point sets xmin..zmax, or, where it names none, from the node order: x "
               "along the first cell's edge 0 -> 1, y along 0 -> 3, z along 0 -> 4, xmin on "
               "node 0's side; flipfem.geometry.meshiomesh)",
               choices=MESH_KINDS),
        Option("dim", "int", None, "mesh dimension (box: taken from cells; gmsh, meshio: "
               "required)", choices=(2, 3)),
        Option("cells", "int_list", None, "number of cells per direction (box; sets the dimension)",
               lo=1, length=(2, 3)),
        Option("size", "float_list", None, "domain edge lengths (box; default 1 per direction)",
               unit="length", lo=0.0, lo_open=True, length="dim"),
        Option("origin", "float_list", None, "lower corner of the box (default 0)", unit="length",
               length="dim"),
        Option("grading", "str_list", None, "per-direction cell spacing (default uniform)",
               choices=("uniform", "geometric", "cluster"), length="dim"),
        Option("grading_ratio", "float_list", None,
               "geometric: last/first cell width; cluster: strength beta of the sinh map "
               "(edge/centre width ratio about cosh(beta/2) for a centred cluster)", lo=0.0,
               lo_open=True, length="dim"),
        Option("grading_centre", "float_list", None,
               "cluster: coordinate where the smallest cells sit (default: the middle)",
               unit="length",
               length="dim"),
        Option("distortion", "float", 0.0,
               "box: interior vertices moved by distortion x (size/cells) x prod_a sin(m pi "
               "(x_a - origin_a)/size_a) in every direction, m = 1 across walls, 2 along "
               "periodic directions (smooth non-affine cells, zero on every face; a test of "
               "the discretisation on distorted meshes)", lo=0.0),
        Option("jitter", "float", 0.0,
               "box: interior vertices moved at random by up to jitter x the shorter adjacent "
               "edge, per coordinate (fixed seed; zero on every face; below 1/4 no cell "
               "tangles; combines with distortion)", lo=0.0),
        Option("skew", "float", 0.0,
               "box: Saltzman's skew, x += skew (y_max - y) sin(pi (x - x_min) / size_x) (x "
               "only: zero on the x faces, the y faces slide along themselves; skew = 1 on "
               "[0, 1] x [0, 0.1], 100 x 10 cells, is Saltzman's piston mesh; y not periodic; "
               "a value that tangles cells is refused; combines with distortion and jitter)"),
        Option("periodic", "bool_list", None, "periodic directions (default none); a mesh "
               "file's faces <a>min and <a>max of a periodic direction must match by a "
               "translation; the faces of the other directions are walls (free-slip, "
               "perfectly conducting: on a box mesh an initial velocity or magnetic field "
               "normal to a wall is refused)", length="dim"),
        Option("file", "str", None, "mesh file of kind gmsh or meshio (first-order "
               "quadrilateral/hexahedral cells of a logically rectangular mesh); relative to "
               "the scene file"),
    ),
    "physics": (
        Option("terms", "str_list", ("hydro",), "physics terms to build and run",
               choices=TERMS),
        Option("gamma", "float", 5.0 / 3.0, "ratio of specific heats (1 + 2/f for an ideal gas "
               "of f degrees of freedom: at most 3; bounded at 10, as the sound speed and the "
               "step's pressure stiffness grow with it: at 1e300 no step converges)", lo=1.0,
               lo_open=True, hi=10.0),
        Option("eta", "float", 0.0, "magnetic diffusivity (resistivity / mu0); needs 'resistive'",
               unit="length^2/time", lo=0.0),
        Option("sustain_current", "bool", False, "resistive: E = eta (J - J0), J0 the first "
               "step's current averaged over each layer of the last direction (an applied field "
               "holding a sheet's equilibrium against its diffusion, as in tearing studies)"),
        Option("gravity", "float_list", None, "gravitational acceleration vector; needs 'gravity'",
               unit="length/time^2", length="dim"),
    ),
    "initial": (
        Option("kind", "str", "uniform", "registered initial condition (its parameters "
               "follow), or \"FILE.py:NAME\" / \"MODULE:NAME\": the InitialCondition NAME of a "
               "Python file (relative to the scene file's folder) or module "
               "(docs/extending.md)", choices=None),
    ),
    "kinematic": (
        Option("flow", "str", "", "a prescribed flow (kinematic mode: the particles and the "
               "grid move with it, the momentum equation is not solved; its parameters "
               "follow; empty: off)", choices=None),
    ),
    "particles": (
        Option("per_cell", "int_list", None, "particles per cell per direction (default 4 each)",
               lo=1, length="dim"),
        Option("seeding", "str", "regular", "regular lattice (quiet start) or quasi-random "
               "(Halton) positions in natural coordinates", choices=("regular", "quasi_random")),
        Option("seed", "int", 0, "seed of the quasi-random sequence offset", lo=0),
        Option("shift", "float", 0.3, "particle shifting down the gradient of the particles' "
               "volume coverage, dx = -shift h^2 grad(V*/V) per step (with solver.density = "
               "particle_volume; 0 = off)", lo=0.0, hi=1.0),
        Option("field_volume", "str", "auto",
               "the volume that divides the moments' deposit into the magnetization: "
               "particle (the particles' own deposited volumes: a uniform field is uniform on "
               "any cell), cell (the cell's volume), auto (particle on meshes whose cells are "
               "not all rectangles, else cell; flipfem/run/flip.py, Transfer.magnetization)",
               choices=("auto", "particle", "cell")),
        Option("cell_shape", "str", "quadratic_bspline",
               "shape function of cell quantities (density, energy, magnetization)",
               choices=("quadratic_bspline", "ngp")),
        Option("moments", "str", "auto", "initial magnetic moments: 'field' mu_p = B(x_p) V_p "
               "(their deposit is B smoothed by the cell shape); 'potential' moments whose "
               "deposit is the discrete curl of the condition's vector potential at the "
               "vertices (exactly solenoidal, so the first projection changes nothing); "
               "'cell_centres' moments whose deposit is B at the cell centres (no smoothing; "
               "for waves); 'auto' the potential where the condition gives one, else 'field'",
               choices=("auto", "field", "potential", "cell_centres")),
    ),
    "solver": (
        Option("theta", "float", 0.5, "time centring: u_theta = theta u^{n+1} + (1-theta) u^n",
               lo=0.5, hi=1.0),
        Option("snes_rtol", "float", 1e-8, "nonlinear relative tolerance", lo=0.0, lo_open=True,
               hi=1.0, hi_open=True),
        Option("snes_atol", "float", 1e-12, "nonlinear absolute tolerance", lo=0.0, lo_open=True),
        Option("snes_max_it", "int", 30, "nonlinear iterations per step (a PETSc integer: at "
               "most 2^31 - 1)", lo=1, hi=PETSC_INT_MAX),
        Option("ksp_type", "str", "gmres", "Krylov method of the Jacobian-free Newton steps",
               choices=("gmres", "fgmres", "cr", "bcgs")),
        Option("ksp_rtol", "float", 1e-6, "Krylov relative tolerance", lo=0.0, lo_open=True,
               hi=1.0, hi_open=True),
        Option("ksp_max_it", "int", 200, "Krylov iterations per Newton step (a PETSc integer: "
               "at most 2^31 - 1)", lo=1, hi=PETSC_INT_MAX),
        Option("preconditioner", "str", "schur_hypre",
               "schur_hypre / schur_gamg: the Jacobian's wave operator (pressure, Maxwell "
               "stress, lumped mass and hourglass viscosity diagonal) inverted through its "
               "cell Schur complement by one AMG V-cycle (Krylov iterations grow ~ CFL^0.5 "
               "instead of CFL^0.8); vertex_hypre / vertex_gamg: AMG on the assembled vertex "
               "matrix; block_jacobi (d x d per vertex), jacobi, or none",
               choices=("schur_hypre", "schur_gamg", "vertex_hypre", "vertex_gamg",
                        "block_jacobi", "jacobi", "none")),
        Option("mass_sweeps", "int", 0,
               "damped Jacobi sweeps with the consistent mass matrix each side of the "
               "preconditioner's Woodbury inverse (schur_hypre / schur_gamg): they pay where "
               "the mass matrix makes the Krylov count (shocks and small steps: Orszag-Tang "
               "128^2 46.9 -> 28.0 iterations a step), not at large steps, where the hourglass "
               "viscosity does (KH 64^2 from CFL 2: the solve 1.5x dearer); "
               "-flipfem_step_mass_sweeps overrides it (flipfem.grid.preconditioner.SchurAMG)",
               lo=0, hi=8),
        Option("predictor", "str", "extrapolate",
               "initial guess of each step's Newton iteration: none (u^n) or extrapolate "
               "(u^n plus the last step's change u^{n} - u^{n-1}, scaled by dt_n / dt_{n-1}); "
               "the step converges at the same absolute residual either way "
               "(flipfem.grid.solver.LagrangianStep.predict)",
               choices=("none", "extrapolate")),
        Option("mass_matrix", "str", "consistent",
               "particle-weighted consistent mass matrix, or its lumped diagonal",
               choices=("consistent", "lumped")),
        Option("wall_projection", "str", "pointwise",
               "how u^n meets the walls (u.n = 0): pointwise (remove the normal component at "
               "the wall vertices) or mass_matrix (the particle-weighted least-squares fit "
               "among the velocities that meet them: the kinetic energy the walls take is "
               "then a loss, never a gain; one more mass-matrix solve a step; with the "
               "consistent mass matrix; flipfem.grid.solver.LagrangianStep._wall_projection)",
               choices=("pointwise", "mass_matrix")),
        Option("well_balanced", "bool", False,
               "subtract the force and the cells' volume change of the initial condition's "
               "equilibrium (the condition with initial.amplitude = 0, at rest or in steady "
               "flow) from every step's: a hydrostatic or magnetostatic equilibrium then stays "
               "one to round-off on any mesh, a shear layer nearly; the particle shifting aims "
               "at the equilibrium's coverage (flipfem.grid.physics.balance)"),
        Option("hourglass", "float", 3.0,
               "grid-scale hourglass viscosity kappa, against the ringing instability "
               "(0 = off; its work heats the cells; 1e300 overflowed the force)", lo=0.0,
               hi=1e6),
        Option("vacuum_mass", "float", 0.0,
               "gas next to vacuum (vertices without particles): a vertex whose particles "
               "give it less than this fraction of the mean vertex mass (or of the mass its "
               "cells would give it, if more) gets the rest as mass moving with them, and "
               "the empty cells beside it no mass (0 = off; the noh scene sets 0.25; "
               "flipfem/run/flip.py, Transfer._vacuum_lift)", lo=0.0, hi=1.0),
        Option("density", "str", "particle_volume",
               "cell density m_c / V_c, or particle_volume: m_c over the deposit of the "
               "particles' own volumes (arrangement noise cancels)",
               choices=("cell", "particle_volume")),
        Option("shock_compression", "float", 0.0,
               "shock sensor (with solver.density = particle_volume): a cell whose step-start "
               "compression -div(u) h / c exceeds this (and dominates its velocity gradient) "
               "takes its pressure from the cell volume, and its particles' volumes are "
               "scaled to deposit the cell volume (0 = never, the default; the shock scenes "
               "set 0.05; flipfem/grid/shocks.py)", lo=0.0),
        Option("shock_volumes", "str", "cell_density",
               "the particles' volumes in the shocked cells (solver.shock_compression > 0), "
               "scaled so that their deposit is the cell volume: keeping their ratios "
               "(scaled) or first from the interpolated cell density (cell_density; "
               "flipfem/run/flip.py, "
               "Transfer._shocked_volumes)", choices=("cell_density", "scaled")),
        Option("viscosity_linear", "float", 0.0,
               "artificial viscosity in the shocked cells (solver.shock_compression > 0): "
               "q = rho (c1 c Du + c2 Du^2), Du = -div(u) h the velocity jump across the "
               "cell; this is c1 (flipfem/grid/physics/pressure.py)", lo=0.0),
        Option("viscosity_quadratic", "float", 0.0,
               "the artificial viscosity's c2 (solver.viscosity_linear)", lo=0.0),
        Option("viscosity_form", "str", "tensor",
               "the artificial viscosity's form: the tensor one, the stress mu sym(grad u) "
               "with mu = rho h (c1 c - c2 h div(u)) in the compressed shocked cells (no "
               "stress tangential to a planar shock; the same as the scalar q in 1D), or a "
               "scalar q added to the pressure (flipfem/grid/physics/pressure.py)",
               choices=("tensor", "scalar")),
        Option("field_heating", "str", "shocks",
               "magnetic scenes: the field energy the particle-grid cycle loses (the field "
               "transfer's smoothing, the projection) goes to the internal energy of the cells "
               "that lost it: always, in the steps with shocked cells (shocks), or never "
               "(flipfem/run/flip.py, Transfer._heat_field)",
               choices=("shocks", "always", "never")),
        Option("transfer_heating", "bool", True,
               "scenes with hydro: the kinetic energy G2P loses with the lumped mass matrix or "
               "a FLIP/PIC blend (solver.flip < 1) goes to the internal energy of the cells "
               "where it was lost, so that the total energy is kept (diagnostics column "
               "transfer_heat; the consistent mass with pure FLIP loses none; "
               "flipfem/run/flip.py, Transfer._heat_transfer)"),
        Option("flip", "float", 1.0, "FLIP/PIC blend: 1 = pure FLIP, 0 = pure PIC", lo=0.0,
               hi=1.0),
        Option("field_transfer", "str", "flux",
               "G2P of the field change: flux (mu_p += V_p sum_c W_c dPhi_c / V*_c, the cells' "
               "flux changes dPhi_c shared by the particles' volumes: sum_p mu_p kept cell by "
               "cell, a compression changes no moment; flipfem/run/flip.py, "
               "Transfer._flux_to_particles); interpolate (the magnetization change, "
               "mu_p += V_p sum_c W_c dM_c after mu_p *= rho1_p / rho0_p; the flux it does not "
               "keep is put back as a uniform field); both smooth dM when re-deposited: a mode "
               "loses ~ (kh)^2/4 of its dM, a numerical diffusion; or mass_matrix (CG on the "
               "particle-weighted cell mass matrix, so that re-depositing gives dM to "
               "solver.field_transfer_rtol; CG iterations per step: ~5 on a particle lattice, "
               "~40-70 in the MHD Kelvin-Helmholtz scene, each a cell G2P + P2G)",
               choices=("flux", "interpolate", "mass_matrix")),
        Option("field_transfer_rtol", "float", 1e-10,
               "mass_matrix: CG tolerance on the re-deposit error ||V dM - A y|| / ||V dM||",
               lo=0.0, lo_open=True, hi=1.0, hi_open=True),
        Option("projection_rtol", "float", 1e-12, "tolerance of the div-cleaning projection",
               lo=0.0, lo_open=True, hi=1.0, hi_open=True),
        Option("retries", "int", 3, "times a failed step is retried with dt/2", lo=0, hi=20),
    ),
    "control": (
        Option("enabled", "bool", False, "particle-number control (Lapenta & Brackbill 1995)"),
        Option("interval", "int", 10, "steps between control passes", lo=1),
        Option("heat", "bool", True, "keep the total energy: the kinetic energy a controlled "
               "cell's new particles do not carry (merges lose the sub-cell velocity "
               "fluctuations) goes into their internal energy (scenes with hydro; "
               "flipfem.particles.control)"),
        Option("min_per_cell", "int", None, "fewest particles a cell may hold (default target/2)",
               lo=1),
        Option("target_per_cell", "int", None,
               "particles a controlled cell gets (default: the seeded number)", lo=1),
        Option("max_per_cell", "int", None, "most particles a cell may hold (default 2 target)",
               lo=1),
    ),
    "time": (
        Option("dt", "float", None, "fixed time step (give dt or cfl, not both)", unit="time",
               lo=0.0, lo_open=True),
        Option("cfl", "float", 0.5, "time step dt = cfl min_c h_c / (c + u_max): the Courant "
               "number of the fastest signal plus the flow speed, c the sound speed, in "
               "magnetic scenes the fast magnetosonic speed sqrt(c_s^2 + |B|^2 / rho) "
               "(> 1 allowed: the step is implicit)", lo=0.0, lo_open=True),
        Option("end", "float", 1.0, "end time", unit="time", lo=0.0, lo_open=True),
        Option("max_steps", "int", 100000, "stop after this many steps", lo=0),
    ),
    "output": (
        Option("folder", "str", "", "output folder (default runs/<name>-<date>-<time>)"),
        Option("diagnostics_every", "int", 1, "steps between rows of diagnostics.csv", lo=1),
        Option("helicity_every", "int", 20, "steps between the diagnostics rows that have the "
               "magnetic helicity: the first row of every helicity_every steps (3D: its vector "
               "potential is a global CG solve, costing about a step; the other rows write "
               "nan there)", lo=1),
        Option("fields_every", "int", 0, "steps between XDMF field frames (0: first and last)",
               lo=0),
        Option("particles_every", "int", 0, "steps between HDF5 particle dumps (0: first and "
               "last)", lo=0),
        Option("fields", "str_list", ("density", "velocity", "pressure"),
               "grid fields written to fields.xdmf", choices=FIELDS),
        Option("particles", "bool", True, "write particles.h5"),
        Option("snapshots", "int", 0, "record the density, B and a particle sample at this "
               "many evenly spaced times (snapshots.npz) and draw snapshots.png and "
               "energy.png (0: none; the times are held in memory: at most 10000)", lo=0,
               hi=10000),
        Option("snapshot_times", "float_list", (), "the snapshots' times instead of evenly "
               "spaced ones (the end is always recorded)", unit="time", lo=0.0),
        Option("checkpoint_every", "int", 0, "steps between checkpoints (checkpoints/ckpt_<step>"
               ".h5, the whole state: flipfem run --restart RUN_DIR continues; 0: none; a "
               "checkpoint is also written at the end, on SIGTERM/SIGINT and on a failed step)",
               lo=0),
        Option("checkpoint_seconds", "float", 0.0, "wall-clock seconds between checkpoints "
               "(0: none; with checkpoint_every, whichever comes first)", unit="s", lo=0.0),
        Option("checkpoint_keep", "int", 2, "checkpoints kept (the oldest are deleted)", lo=1),
    ),
}

#: Built-in scenes: ``flipfem/problems/scenes/<name>.toml``.
SCENES_DIR = Path(__file__).parent / "problems" / "scenes"
#: Project folder: gmsh files named in scenes are also searched in its ``meshes/``.
PROJECT_DIR = Path(__file__).resolve().parent.parent


# -- the typed, frozen result ----------------------------------------------------------------
def _section_class(section: str, options: Iterable[Option]):
    fields = [(o.key, Any, dataclasses.field(default=None)) for o in options]
    name = section.capitalize() + "Section"
    return dataclasses.make_dataclass(name, fields, frozen=True)


_SECTION_CLASSES = {s: _section_class(s, opts) for s, opts in OPTIONS.items()
                    if s not in ("initial", "kinematic")}


@dataclasses.dataclass(frozen=True)
class InitialSection:
    """``[initial]``: the registered condition and its validated parameters.

    ``kind`` is the condition's key in the registry: a name, or for a condition of a user's
    file its absolute path and name (``"/home/you/blast.py:blast"``, loaded by
    :func:`flipfem.problems.conditions.user.load_reference`; a module's: its reference).
    """

    kind: str
    params: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class KinematicSection:
    """``[kinematic]``: the prescribed flow (``flow`` empty: off) and its parameters."""

    flow: str
    params: Mapping[str, Any]

    @property
    def enabled(self) -> bool:
        return bool(self.flow)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene. Every attribute is immutable.

    Attributes:
        source: the file it came from ("<builtin:NAME>" paths are real files too).
        dim: mesh dimension, 2 or 3.
        scene, mesh, physics, initial, particles, solver, control, time, output: the sections,
            with every key of :data:`OPTIONS` present (defaults filled in).
        kinematic: the prescribed flow (:mod:`flipfem.problems.kinematic`), off unless given.
    """

    source: str
    dim: int
    scene: Any
    mesh: Any
    physics: Any
    initial: InitialSection
    particles: Any
    solver: Any
    control: Any
    time: Any
    output: Any
    kinematic: KinematicSection = KinematicSection("", MappingProxyType({}))

    @property
    def name(self) -> str:
        return self.scene.name

    def has(self, term: str) -> bool:
        """Whether the physics term ``term`` is switched on."""
        return term in self.physics.terms

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out = {}
        for section in OPTIONS:
            if section == "initial":
                out[section] = {"kind": user.written_kind(self.initial.kind),
                                **self.initial.params}
            elif section == "kinematic":
                if self.kinematic.enabled:
                    out[section] = {"flow": self.kinematic.flow, **self.kinematic.params}
            else:
                out[section] = dataclasses.asdict(getattr(self, section))
        if self.mesh.kind != "box":   # the file fixes these: loading refuses them for gmsh
            for key in BOX_ONLY:
                out["mesh"].pop(key, None)
        return out

    def to_toml(self) -> str:
        """The effective scene (after overrides and defaults) as a TOML document. It is
        the scene of a run folder: a condition of a user's file is written as the folder's
        copy of that file, ``kind = "conditions/<file name>:NAME"``
        (:func:`flipfem.run.io.write_provenance` makes the copy)."""
        lines = [f"# effective scene, from {self.source}"]
        for section, values in self.to_dict().items():
            lines.append(f"\n[{section}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in values.items() if v is not None]
        return "\n".join(lines) + "\n"


#: mesh keys of a box only (a gmsh file fixes the cells; mesh.cells of a gmsh scene is read
#: from its file): refused in a gmsh scene and left out of its effective scene.toml
BOX_ONLY = ("cells", "size", "origin", "grading", "grading_ratio", "grading_centre",
            "distortion", "jitter", "skew")


# -- loading ---------------------------------------------------------------------------------
def builtin_scenes() -> dict[str, Path]:
    """Name -> path of every built-in scene."""
    return {p.stem: p for p in sorted(SCENES_DIR.glob("*.toml"))}


def resolve(name_or_path: str) -> Path:
    """A scene argument is a file path or the name of a built-in scene."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError(str(p), "file", "no such scene file")
        return p
    scenes = builtin_scenes()
    if name_or_path in scenes:
        return scenes[name_or_path]
    raise SceneError(name_or_path, "scene", "neither a file nor a built-in scene; built-in: "
                     + ", ".join(scenes))


def load(name_or_path: str | Path, overrides: Iterable[str] = (), check_files: bool = True,
         ) -> Scene:
    """Read, override and validate a scene.

    Args:
        name_or_path: a TOML file or the name of a built-in scene.
        overrides: ``"section.key=value"`` strings, ``value`` in TOML syntax (bare words are
            taken as strings).
        check_files: also open the mesh file (gmsh) and check it (cells, faces, periodicity),
            and evaluate the initial condition on the mesh's box as a run will
            (:func:`flipfem.problems.conditions.trial`; its eigenmode seeds take seconds).

    Raises:
        SceneError: with the one-line message for the user.
    """
    path = resolve(str(name_or_path))
    where = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneError(where, "syntax", str(e)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(where, "file", f"cannot read: {e}") from None
    origins = apply_overrides(raw, overrides)
    return validate(raw, where, base_dir=path.parent, origins=origins,
                    check_files=check_files, default_name=path.stem)


def apply_overrides(raw: dict, overrides: Iterable[str]) -> dict[str, str]:
    """Apply ``--set`` strings to the raw table in place; returns key -> origin text."""
    origins = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise SceneError(f"--set {item}", "--set", "expected section.key=value")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        sec = raw.setdefault(section, {})
        if not isinstance(sec, dict):
            raise SceneError(f"--set {item}", section, "is not a section")
        sec[name] = value
        origins[f"{section}.{name}"] = f"--set {item}"
        other = _EXCLUSIVE.get((section, name))
        if other and other[1] in raw.get(other[0], {}) and f"{other[0]}.{other[1]}" not in origins:
            del raw[other[0]][other[1]]  # an override of one replaces the file's other
    return origins


#: a scene name: one path component (it names the folder runs/<name>-<time>)
_SAFE_NAME = re.compile(r"[^/\\\x00-\x1f:]{1,100}")
#: cell widths a box may have (the cell volumes h^d stay normal floating-point numbers)
CELL_WIDTH_RANGE = (1e-60, 1e60)


class SceneWarning(UserWarning):
    """A valid scene key that has no effect (:func:`warn`)."""


#: the warnings shown so far (each is shown once per process; :mod:`warnings` filters apply)
_WARNED: dict = {}


def warn(where: str, key: str, problem: str) -> None:
    """Warn of a key that has no effect: one line on stderr, ``WHERE:0: SceneWarning: KEY:
    PROBLEM`` (a Python warning of category :class:`SceneWarning`, shown once)."""
    import warnings

    warnings.warn_explicit(f"{key}: {problem}", SceneWarning, where, 0, module="flipfem.scene",
                           registry=_WARNED)


#: pairs of keys of which a scene gives at most one
_EXCLUSIVE = {("time", "dt"): ("time", "cfl"), ("time", "cfl"): ("time", "dt")}


def validate(raw: Mapping, where: str, base_dir: Path = Path("."),
             origins: Mapping[str, str] | None = None, check_files: bool = True,
             default_name: str = "scene") -> Scene:
    """Check a raw TOML table and build the :class:`Scene` (see :func:`load`)."""
    origins = origins or {}

    def at(section, key):
        return origins.get(f"{section}.{key}", where)

    for section, table in raw.items():
        if section not in OPTIONS:
            raise SceneError(at(section, ""), section, "unknown section; allowed: "
                             + ", ".join(OPTIONS))
        if not isinstance(table, dict):
            raise SceneError(where, section, "must be a [section] table")

    def section_values(section, options, dim):
        table = dict(raw.get(section, {}))
        known = {o.key: o for o in options}
        for key in table:
            if key not in known:
                raise SceneError(at(section, key), f"{section}.{key}",
                                 "unknown key; allowed: " + ", ".join(known))
        values = {}
        for o in options:
            name = f"{section}.{o.key}"
            values[o.key] = (o.check(table[o.key], at(section, o.key), name, dim)
                             if o.key in table else o.default)
        return values, table

    # mesh first: it fixes the dimension that list lengths are checked against
    mesh_opts = OPTIONS["mesh"]
    mtab = raw.get("mesh", {})
    pre = {o.key: o for o in mesh_opts}
    kind = pre["kind"].check(mtab["kind"], at("mesh", "kind"), "mesh.kind") \
        if "kind" in mtab else "box"
    if kind == "box":
        cells = pre["cells"].check(mtab["cells"], at("mesh", "cells"), "mesh.cells") \
            if "cells" in mtab else (32, 32)
        dim = len(cells)
        if "dim" in mtab and pre["dim"].check(mtab["dim"], at("mesh", "dim"), "mesh.dim") != dim:
            raise SceneError(at("mesh", "dim"), "mesh.dim",
                             f"is {mtab['dim']} but mesh.cells has {dim} entries")
    else:
        if "dim" not in mtab:
            raise SceneError(where, "mesh.dim", f"required for kind = '{kind}'; allowed: 2 or 3")
        dim = pre["dim"].check(mtab["dim"], at("mesh", "dim"), "mesh.dim")
    mesh, _ = section_values("mesh", mesh_opts, dim)
    mesh["dim"] = dim
    if kind == "box":
        mesh["cells"] = cells
        for key in ("file",):
            if mesh[key] is not None:
                raise SceneError(at("mesh", key), f"mesh.{key}",
                                 "only for kind = " + " or ".join(map(repr, MESH_FILE_KINDS)))
        mesh["size"] = mesh["size"] or (1.0,) * dim
        mesh["origin"] = mesh["origin"] or (0.0,) * dim
        mesh["grading"] = mesh["grading"] or ("uniform",) * dim
        _check_grading(mesh, dim, at)
    else:
        for key in ("distortion", "jitter", "skew"):
            if mesh[key]:
                raise SceneError(at("mesh", key), f"mesh.{key}", "only for kind = 'box'")
        for key in BOX_ONLY[:6]:   # (distortion, jitter, skew default to 0, not None)
            if mesh[key] is not None:
                raise SceneError(at("mesh", key), f"mesh.{key}",
                                 f"only for kind = 'box' (a {kind} file fixes the cells)")
        if mesh["file"] is None:
            raise SceneError(where, "mesh.file", f"required for kind = '{kind}'")
        mesh["file"] = str(_find_mesh_file(mesh["file"], base_dir, at("mesh", "file")))
    mesh["periodic"] = mesh["periodic"] or (False,) * dim
    if kind == "box":
        _check_distortion(mesh, at)
    box = None      # the mesh's bounding box (lo, hi), where it is known before a mesh exists
    if kind == "box":
        box = (mesh["origin"], tuple(o + L for o, L in zip(mesh["origin"], mesh["size"],
                                                             strict=True)))
    vertices = None   # a mesh file's vertex array, for the walls' check below
    if kind in MESH_FILE_KINDS and check_files:
        mesh["cells"], box, vertices = _check_mesh_file(kind, mesh, dim, at("mesh", "file"))

    physics, _ = section_values("physics", OPTIONS["physics"], dim)
    _check_physics(physics, at)

    # initial: the kind selects the parameter table
    itab = dict(raw.get("initial", {}))
    ic_name = itab.pop("kind", "uniform")
    if isinstance(ic_name, str) and user.is_reference(ic_name):
        try:
            ic_name = user.load_reference(ic_name, condition_folders(where, base_dir))
        except user.ConditionLoadError as e:
            raise SceneError(at("initial", "kind"), "initial.kind", str(e)) from None
    elif not isinstance(ic_name, str) or ic_name not in conditions.INITIAL_CONDITIONS:
        raise SceneError(at("initial", "kind"), "initial.kind",
                         f"got {ic_name!r}; allowed: " + ", ".join(user.registered_names())
                         + ", or \"FILE.py:NAME\" (a condition of a Python file, "
                         "docs/extending.md)")
    ic = conditions.get(ic_name)
    params, _ = section_values_initial(itab, ic, dim, at)
    if dim not in ic.dims:
        raise SceneError(at("initial", "kind"), "initial.kind",
                         f"{ic_name!r} supports {ic.dims}D meshes, not {dim}D")
    for key, problem in (ic.check(params, mesh) if ic.check else []):
        raise SceneError(at("initial", key), f"initial.{key}", problem)
    missing = ic.terms_needed(params) - set(physics["terms"])
    if missing:
        raise SceneError(at("physics", "terms"), "physics.terms",
                         f"initial condition {ic_name!r} needs " + ", ".join(sorted(missing)))
    if box is not None and check_files:   # the condition evaluated as the run will
        failed = conditions.trial(ic, params, _SECTION_CLASSES["physics"](**physics), *box,
                                  cells=mesh["cells"])
        if failed:
            raise SceneError(at("initial", failed[0]), f"initial.{failed[0]}", failed[1])

    kin = _kinematic_section(raw, mesh, physics, at)
    if check_files:     # the initial state against the walls
        problem = boundary_problem(ic, params, _SECTION_CLASSES["physics"](**physics), mesh,
                                   velocity=not kin.enabled, vertices=vertices)
        if problem:
            raise SceneError(at("initial", "kind"), f"initial ({ic_name})", problem)

    particles, ptab = section_values("particles", OPTIONS["particles"], dim)
    particles["per_cell"] = particles["per_cell"] or (4,) * dim
    _check_counts(mesh, particles, at)
    if particles["moments"] == "potential" and ic.potential is None:
        raise SceneError(at("particles", "moments"), "particles.moments",
                         f"initial condition {ic_name!r} gives no vector potential; "
                         "use 'field' or 'auto'")
    solver, _ = section_values("solver", OPTIONS["solver"], dim)
    control, _ = section_values("control", OPTIONS["control"], dim)
    _check_control(control, particles, at)
    if solver["density"] != "particle_volume":
        if "shift" in ptab and particles["shift"] > 0.0:
            raise SceneError(at("particles", "shift"), "particles.shift",
                             "needs solver.density = \"particle_volume\" (it shifts particles "
                             "by their volume coverage)")
        particles["shift"] = 0.0
    time, ttab = section_values("time", OPTIONS["time"], dim)
    if "dt" in ttab and "cfl" in ttab:
        raise SceneError(at("time", "dt"), "time.dt", "give time.dt or time.cfl, not both")
    if "dt" in ttab:
        time["cfl"] = None
    output, _ = section_values("output", OPTIONS["output"], dim)
    if output["particles_every"] > 0 and not output["particles"]:
        warn(at("output", "particles_every"), "output.particles_every",
             f"is {output['particles_every']} but output.particles is false: no particle "
             "dumps are written")
    dup = sorted({f for f in output["fields"] if list(output["fields"]).count(f) > 1})
    if dup:
        raise SceneError(at("output", "fields"), "output.fields",
                         f"{', '.join(dup)} listed twice (each field is written once)")
    scene, _ = section_values("scene", OPTIONS["scene"], dim)
    scene["name"] = scene["name"] or default_name
    if not _SAFE_NAME.fullmatch(scene["name"]) or set(scene["name"]) == {"."}:
        raise SceneError(at("scene", "name"), "scene.name",
                         f"{scene['name']!r} names the run folder runs/<name>-<time>: one "
                         "folder name of at most 100 characters (no path separators)")

    C = _SECTION_CLASSES
    return Scene(
        source=where, dim=dim, scene=C["scene"](**scene), mesh=C["mesh"](**mesh),
        physics=C["physics"](**physics),
        initial=InitialSection(ic_name, MappingProxyType(params)),
        particles=C["particles"](**particles), solver=C["solver"](**solver),
        control=C["control"](**control), time=C["time"](**time), output=C["output"](**output),
        kinematic=kin)


def _kinematic_section(raw, mesh, physics, at) -> KinematicSection:
    """``[kinematic]``: the flow (registered in :data:`flipfem.problems.kinematic.FLOWS`) and its
    parameters, checked against the mesh; empty flow: off (no other key allowed)."""
    ktab = dict(raw.get("kinematic", {}))
    name = ktab.pop("flow", "")
    if name == "":
        if ktab:
            raise SceneError(at("kinematic", next(iter(ktab))), "kinematic.flow",
                             "required with the flow's parameters; allowed: "
                             + ", ".join(sorted(kinematic.FLOWS)))
        return KinematicSection("", MappingProxyType({}))
    if not isinstance(name, str) or name not in kinematic.FLOWS:
        raise SceneError(at("kinematic", "flow"), "kinematic.flow",
                         f"got {name!r}; allowed: " + ", ".join(sorted(kinematic.FLOWS))
                         + " (or empty: off)")
    flow = kinematic.get(name)
    dim = mesh["dim"]
    known = {o.key: o for o in flow.params}
    for key in ktab:
        if key not in known:
            raise SceneError(at("kinematic", key), f"kinematic.{key}",
                             f"unknown parameter of {name!r}; allowed: "
                             + ", ".join(["flow", *known]))
    params = {o.key: (o.check(ktab[o.key], at("kinematic", o.key), f"kinematic.{o.key}", dim)
                      if o.key in ktab else o.default) for o in flow.params}
    if dim not in flow.dims:
        raise SceneError(at("kinematic", "flow"), "kinematic.flow",
                         f"{name!r} supports {', '.join(map(str, flow.dims))}D meshes, "
                         f"not {dim}D")
    for key, problem in (flow.check(params, mesh) if flow.check else []):
        raise SceneError(at("kinematic", key), f"kinematic.{key}", problem)
    return KinematicSection(name, MappingProxyType(params))


def section_values_initial(table, ic, dim, at):
    known = {o.key: o for o in ic.params}
    for key in table:
        if key not in known:
            allowed = ", ".join(["kind", *known])
            raise SceneError(at("initial", key), f"initial.{key}",
                             f"unknown parameter of {ic.name!r}; allowed: {allowed}")
    values = {o.key: (o.check(table[o.key], at("initial", o.key), f"initial.{o.key}", dim)
                      if o.key in table else o.default) for o in ic.params}
    return values, table


def _check_grading(mesh, dim, at):
    lo_h, hi_h = CELL_WIDTH_RANGE
    for a in range(dim):
        size, n, o = mesh["size"][a], mesh["cells"][a], mesh["origin"][a]
        h = size / n
        if not lo_h <= h <= hi_h:
            raise SceneError(at("mesh", "size"), "mesh.size",
                             f"cell width {h:.3g} in direction {a} (size {size:g} / {n} cells) "
                             f"is outside [{lo_h:g}, {hi_h:g}]: rescale the problem's units")
        if h < 1e-9 * max(abs(o), abs(o + size)):
            raise SceneError(at("mesh", "origin"), "mesh.origin",
                             f"cell width {h:.3g} in direction {a} is below the rounding of "
                             f"coordinates near {o:g}: move the origin or rescale")
    ratio, centre = mesh["grading_ratio"], mesh["grading_centre"]
    for a, g in enumerate(mesh["grading"]):
        if g != "uniform" and ratio is None:
            raise SceneError(at("mesh", "grading"), "mesh.grading_ratio",
                             f"required for grading {g!r} (direction {a})")
    if centre is not None:
        for a in range(dim):
            lo, hi = mesh["origin"][a], mesh["origin"][a] + mesh["size"][a]
            if not lo < centre[a] < hi:
                raise SceneError(at("mesh", "grading_centre"), "mesh.grading_centre",
                                 f"entry {a} = {centre[a]:g} is outside the box ({lo:g}, {hi:g})")
    from flipfem.geometry import mesh as fmesh

    for a, g in enumerate(mesh["grading"]):
        if g == "uniform":
            continue
        with np.errstate(all="ignore"):     # an absurd ratio: no finite vertices
            x = fmesh.spacing(mesh["cells"][a], mesh["origin"][a], mesh["size"][a], g,
                              ratio[a], None if centre is None else centre[a])
        if not (np.all(np.isfinite(x)) and np.all(np.diff(x) > 0.0)):
            raise SceneError(at("mesh", "grading_ratio"), "mesh.grading_ratio",
                             f"entry {a} = {ratio[a]:g} gives no {g} spacing of "
                             f"{mesh['cells'][a]} cells (a cell of zero width, or vertices "
                             "that are not finite); use a value nearer 1")


def _check_distortion(mesh, at):
    if not (mesh["distortion"] or mesh["jitter"] or mesh["skew"]):
        return
    if mesh["skew"] and mesh["periodic"][1]:
        raise SceneError(at("mesh", "skew"), "mesh.skew",
                         "needs y not periodic (the faces y_min and y_max move apart in x)")
    from flipfem.geometry import mesh as fmesh

    X = fmesh.box_vertices(mesh["cells"], mesh["size"], mesh["origin"], mesh["grading"],
                           mesh["grading_ratio"], mesh["grading_centre"])
    with np.errstate(over="ignore", invalid="ignore"):   # an absurd value: no finite mesh
        X = fmesh.perturbed(X, mesh)
        jac = fmesh.corner_jacobians(X) if np.all(np.isfinite(X)) else np.zeros(1)
    if not np.all(np.isfinite(jac)) or np.any(jac <= 0.0):
        key = next(k for k in ("skew", "distortion", "jitter") if mesh[k])
        raise SceneError(at("mesh", key), f"mesh.{key}",
                         f"{mesh[key]:g} tangles cells of this mesh (a corner angle "
                         "reaches 180 degrees); use a smaller value")


def _check_physics(physics, at):
    terms = physics["terms"]
    if len(set(terms)) != len(terms):
        raise SceneError(at("physics", "terms"), "physics.terms", "lists a term twice")
    if not terms:
        raise SceneError(at("physics", "terms"), "physics.terms", "is empty; allowed: "
                         + ", ".join(TERMS))
    rules = [("magnetic", "hydro"), ("resistive", "magnetic"), ("gravity", "hydro")]
    for term, needs in rules:
        if term in terms and needs not in terms:
            raise SceneError(at("physics", "terms"), "physics.terms",
                             f"{term!r} needs {needs!r}")
    if "resistive" in terms and physics["eta"] <= 0.0:
        raise SceneError(at("physics", "eta"), "physics.eta",
                         "must be > 0 when 'resistive' is among physics.terms")
    if physics["eta"] > 0.0 and "resistive" not in terms:
        raise SceneError(at("physics", "eta"), "physics.eta",
                         "is set but 'resistive' is not among physics.terms")
    if physics["sustain_current"] and "resistive" not in terms:
        raise SceneError(at("physics", "sustain_current"), "physics.sustain_current",
                         "is set but 'resistive' is not among physics.terms")
    if "gravity" in terms and physics["gravity"] is None:
        raise SceneError(at("physics", "gravity"), "physics.gravity",
                         "required when 'gravity' is among physics.terms")
    if physics["gravity"] is not None and "gravity" not in terms:
        raise SceneError(at("physics", "gravity"), "physics.gravity",
                         "is set but 'gravity' is not among physics.terms")


def _check_counts(mesh, particles, at):
    """The numbers of cells and of particles per cell each fit a PETSc integer (the memory a
    run needs is estimated from them, before it starts: flipfem.run.simulation.preflight)."""
    for section, key, counts in (("mesh", "cells", mesh["cells"]),
                                 ("particles", "per_cell", particles["per_cell"])):
        total = 1
        for n in counts or ():
            total *= int(n)
        if total > PETSC_INT_MAX:
            raise SceneError(at(section, key), f"{section}.{key}",
                             f"{' x '.join(map(str, counts))} = {total:.3g} in all, more than "
                             f"a PETSc integer holds (2^31 - 1)")


def _check_control(control, particles, at):
    ppc = 1
    for n in particles["per_cell"]:
        ppc *= n
    target = control["target_per_cell"] or ppc
    lo = control["min_per_cell"] or max(1, target // 2)
    hi = control["max_per_cell"] or 2 * target
    if not lo <= target <= hi:
        raise SceneError(at("control", "target_per_cell"), "control.target_per_cell",
                         f"needs min_per_cell <= target_per_cell <= max_per_cell, got "
                         f"{lo} <= {target} <= {hi}")
    control.update(target_per_cell=target, min_per_cell=lo, max_per_cell=hi)
    d = len(particles["per_cell"])
    need = (2 if particles["cell_shape"] == "ngp" else 3) ** d
    if control["enabled"] and target < need:
        raise SceneError(at("control", "target_per_cell"), "control.target_per_cell",
                         f"is {target}; control needs at least {need} particles per cell "
                         f"(the moments of the {particles['cell_shape']} shape in {d}D)")


def condition_folders(where: str, base_dir: Path) -> list[Path]:
    """Where a relative ``initial.kind = "FILE.py:NAME"`` is looked for: the folder of the
    file the scene came from (``where``), and where that file lies in a run folder (a folder
    above it, at most four levels up, holds ``versions.json``: the scene.toml or a checkpoint
    of a run, or of a superseded timeline in ``superseded/``) the folders up to the run
    folder, whose ``conditions/`` holds the run's copy; then ``base_dir``."""
    here = Path(where).absolute().parent
    up = [here, *list(here.parents)[:4]]
    run = next((i for i, f in enumerate(up) if (f / "versions.json").is_file()), 0)
    return list(dict.fromkeys([*up[:run + 1], Path(base_dir)]))


def _find_mesh_file(name: str, base_dir: Path, where: str) -> Path:
    """The gmsh file ``mesh.file`` names: an absolute path, or a relative one found from the
    scene's folder, the working folder, the project folder or its ``meshes/``, and last in the
    package's own ``meshes`` folder, where an installed flipfem (a wheel, without the project
    folder) has the project's ``meshes/`` (pyproject.toml ships it as ``flipfem.meshes``)."""
    p = Path(name)
    package = Path(__file__).resolve().parent
    candidates = [p] if p.is_absolute() else [base_dir / p, Path.cwd() / p, PROJECT_DIR / p,
                                               PROJECT_DIR / "meshes" / p, package / p,
                                               package / "meshes" / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    looked = dict.fromkeys(str(c.parent) for c in candidates)
    raise SceneError(where, "mesh.file", f"file not found: {name} (looked in "
                     + ", ".join(looked) + ")")


def _check_mesh_file(kind, mesh, dim, where) -> tuple[tuple[int, ...], tuple, np.ndarray]:
    """Open the mesh file (``kind`` gmsh or meshio), check cells/faces/periodicity; returns
    the logical cell counts, the bounding box (lo, hi) of its vertices and the structured
    vertex array."""
    from flipfem.geometry import gmshmesh, meshiomesh

    reader = meshiomesh if kind == "meshio" else gmshmesh
    try:
        X = reader.read_structured(mesh["file"], dim)
        for a, periodic in enumerate(mesh["periodic"]):
            if periodic:
                gmshmesh.periodic_translation(X, a)
    except gmshmesh.MeshError as e:
        raise SceneError(where, "mesh.file", str(e)) from None
    pts = X.reshape(-1, X.shape[-1])
    box = (tuple(pts.min(axis=0).tolist()), tuple(pts.max(axis=0).tolist()))
    return tuple(int(n) - 1 for n in X.shape[:-1]), box, X


#: what a wall requires of the initial state: (state key, name, symbol, the wall's rule);
#: every non-periodic face of the box is a free-slip, perfectly conducting wall
WALL_RULES = (
    ("magnetic_field", "magnetic field", "B",
     "a perfectly conducting wall holds B.n = 0 (the projection removes the rest unseen)"),
    ("velocity", "velocity", "u", "a free-slip wall holds u.n = 0 (the step's wall rows "
     "remove the rest)"),
)
#: the largest normal component a wall allows, relative to the quantity's largest magnitude
WALL_TOLERANCE = 1e-10


def _wall_faces(mesh: Mapping, vertices, max_cells: int) -> list:
    """(axis, side, points (n, d), unit normals (n, d)) of every wall face: a box's faces
    as planes sampled on a lattice of up to ``max_cells`` cells per direction, or a mesh
    file's faces at its own vertices, the normal orthogonal to the face's tangents (the
    logical directions along it)."""
    dim = int(mesh["dim"])
    faces = []
    for a in (a for a in range(dim) if not mesh["periodic"][a]):
        for side, k in (("min", 0), ("max", -1)):
            if vertices is None:
                lo = np.asarray(mesh["origin"], float)
                hi = lo + np.asarray(mesh["size"], float)
                axes = [np.linspace(lo[b], hi[b], min(int(c), max_cells) + 1)
                        for b, c in enumerate(mesh["cells"])]
                axes[a] = np.array([lo[a] if k == 0 else hi[a]])
                pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
                nrm = np.zeros_like(pts)
                nrm[:, a] = 1.0
            else:
                F = np.take(np.asarray(vertices, float), k, axis=a)     # (..., d) face
                tangents = [np.gradient(F, axis=b) for b in range(dim - 1)]
                if dim == 2:
                    t = tangents[0]
                    nrm = np.stack([-t[..., 1], t[..., 0]], axis=-1)
                else:
                    nrm = np.cross(tangents[0], tangents[1])
                pts = F.reshape(-1, dim)
                nrm = nrm.reshape(-1, dim)
                nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
            faces.append((a, side, pts, nrm))
    return faces


def boundary_problem(ic, params: Mapping, physics, mesh: Mapping, velocity: bool = True,
                     max_cells: int = 16, vertices=None) -> str | None:
    """Why the initial state of ``ic`` contradicts the mesh's walls, or None: on every face of
    a non-periodic direction (a free-slip, perfectly conducting wall) the normal component of
    the magnetic field (scenes with the ``magnetic`` term) and of the velocity (``velocity``;
    off for kinematic scenes, whose flow is prescribed) must vanish, to
    :data:`WALL_TOLERANCE` of the quantity's largest magnitude on the walls and inside.
    A box's faces are its planes (a distorted or graded box keeps them), sampled on a lattice
    of up to ``max_cells`` cells per direction; a mesh file's (``vertices``, the structured
    vertex array) are checked at its vertices against their own normals, curved or not."""
    dim = int(mesh["dim"])
    rules = [r for r in WALL_RULES if (r[0] != "magnetic_field" or "magnetic" in physics.terms)
             and (r[0] != "velocity" or velocity)]
    faces = _wall_faces(mesh, vertices, max_cells)
    if not faces or not rules:
        return None
    if vertices is None:
        lo = np.asarray(mesh["origin"], float)
        hi = lo + np.asarray(mesh["size"], float)
        axes = [np.linspace(lo[a], hi[a], min(int(c), max_cells) + 1)
                for a, c in enumerate(mesh["cells"])]
        inside = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    else:
        allv = np.asarray(vertices, float).reshape(-1, dim)
        lo, hi = allv.min(axis=0), allv.max(axis=0)
        inside = allv[:: max(1, len(allv) // 4096)]
    x = np.concatenate([inside] + [f[2] for f in faces])
    try:        # a state that cannot be made is reported by conditions.trial and the seeding
        with np.errstate(all="ignore"):
            state = ic.state(params, x, conditions.Context(physics=physics, lo=lo, hi=hi))
    except ValueError:
        return None
    names = "xyz"
    for key, what, sym, rule in rules:
        v = state.get(key)
        if v is None or np.ndim(v) != 2 or len(v) != len(x):
            continue
        v = np.asarray(v, float)
        scale = np.nanmax(np.linalg.norm(v, axis=1)) if len(v) else 0.0
        if not (np.isfinite(scale) and scale > 0.0):
            continue
        start = len(inside)
        for a, side, pts, nrm in faces:
            vf = v[start : start + len(pts)]
            start += len(pts)
            normal = np.abs(np.sum(vf[:, : nrm.shape[1]] * nrm, axis=1))
            worst = float(np.nanmax(normal)) if normal.size else 0.0
            if worst > WALL_TOLERANCE * scale:
                ax = names[a]
                where = pts[int(np.nanargmax(normal))]
                place = (f"{ax} = {where[a]:.6g}" if vertices is None else
                         "at (" + ", ".join(f"{c:.4g}" for c in where) + ")")
                return (f"the initial {what} crosses the wall {ax} = {side} ({place}): "
                        f"{sym}.n reaches {worst:.4g} there ({worst / scale:.3g} of the "
                        f"largest |{sym}|, {scale:.4g}); {rule}; allowed: {ax} periodic "
                        f"(mesh.periodic), or {sym}.n = 0 on the {ax} walls")
    return None


# -- documentation ---------------------------------------------------------------------------
def options_markdown() -> str:
    """docs/scenes.md: every key of every section, generated from the option tables."""
    out = ["# Scene file reference", "",
           "Generated by `flipfem docs` from the option tables in `flipfem/scene.py` and",
           "`flipfem/problems/conditions/`; `tests/test_scene.py` checks that this file is",
           "current.", "",
           "A scene is a TOML file; every key is optional and has the default below. Unknown",
           "keys are errors. Any key can be overridden with `--set section.key=value`.", ""]

    def table(options):
        rows = ["| key | type | default | unit | allowed | description |",
                "|---|---|---|---|---|---|"]
        for o in options:
            default = "(unset)" if o.default is None else toml_value(o.default)
            rows.append(f"| `{o.key}` | {o.kind} | `{default}` | {o.unit or '-'} | "
                        f"{o.allowed()} | {o.help} |")
        return rows

    for section, options in OPTIONS.items():
        out += [f"## [{section}]", ""]
        if section == "initial":
            opts = (dataclasses.replace(options[0], choices=tuple(user.registered_names())),)
            out += [*table(opts), ""]
            for name in user.registered_names():
                ic = conditions.INITIAL_CONDITIONS[name]
                needs = f" Needs: {', '.join(sorted(ic.needs))}." if ic.needs else ""
                out += [f"### initial.kind = \"{name}\"", "",
                        f"{ic.help}. Dimensions: {', '.join(map(str, ic.dims))}.{needs}", ""]
                out += (table(ic.params) if ic.params else ["(no parameters)"]) + [""]
        elif section == "kinematic":
            opts = (dataclasses.replace(options[0], choices=("", *sorted(kinematic.FLOWS))),)
            out += [*table(opts), ""]
            for name in sorted(kinematic.FLOWS):
                flow = kinematic.FLOWS[name]
                out += [f"### kinematic.flow = \"{name}\"", "",
                        f"{flow.help}. Dimensions: {', '.join(map(str, flow.dims))}.", ""]
                out += (table(flow.params) if flow.params else ["(no parameters)"]) + [""]
        else:
            out += [*table(options), ""]
    return "\n".join(out)
