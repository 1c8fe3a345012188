"""flipfem: FLIP MHD particle-in-cell magnetohydrodynamics on DOLFINx hexahedral meshes.

Layers, lowest first, each importing only from those below it (``tests/test_layers.py``;
``docs/architecture.md`` maps them): :mod:`flipfem.compat`, :mod:`flipfem.options` and
:mod:`flipfem.jit` (the base), :mod:`flipfem.geometry` (the mesh), :mod:`flipfem.theory`
(linear theory), :mod:`flipfem.grid` (the implicit Lagrangian step), :mod:`flipfem.particles`,
:mod:`flipfem.field` (the projection), :mod:`flipfem.problems` (initial conditions, scenes),
:mod:`flipfem.scene` (the option table, the one place input is parsed), :mod:`flipfem.run`
(the FLIP cycle, the driver, output), :mod:`flipfem.cli` (the command line).

The public Python API (``docs/api.md``, generated from the docstrings by
:mod:`flipfem.apidoc`): a scene from :func:`flipfem.scene.load`, stepped with
:class:`flipfem.run.simulation.Simulation` (``advance()``) or run into a run folder with
:func:`flipfem.run.simulation.run`, read back with :func:`read`. The names each package
makes public are its ``__all__``.
"""

__version__ = "0.1.0"

__all__ = ["__version__", "main", "read"]

#: the modules flipfem needs that pip cannot install without replacing Debian's builds of the
#: DOLFINx stack (so pyproject.toml does not declare them), and the Debian packages that have
#: them (the Makefile's APT_PKGS). Only numba is declared (from PyPI).
_SYSTEM_MODULES = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "matplotlib": "python3-matplotlib",
    "mpi4py": "python3-mpi4py",
    "petsc4py": "python3-petsc4py-real",
    "dolfinx": "python3-dolfinx python3-dolfinx-real",
    "gmsh": "python3-gmsh",
    "h5py": "python3-h5py python3-h5py-mpi",
}

#: the exit status of a start-up that lacks a module of :data:`_SYSTEM_MODULES` (the CLI's
#: status for bad input)
_EXIT_MISSING = 2


def read(folder):
    """A run folder read back: diagnostics (structured array), field frames, particle dumps
    with each particle's global id, to follow particles through them
    (:class:`flipfem.run.io.RunData`)."""
    from flipfem.run.io import read_run

    return read_run(folder)


def main(argv: list[str] | None = None) -> int:
    """The ``flipfem`` command (the console script of pyproject.toml): checks that numpy,
    scipy, matplotlib, mpi4py, petsc4py, dolfinx, gmsh and h5py are there, then runs
    :func:`flipfem.cli.main`.

    A ``pip install`` into a Python without Debian's DOLFINx stack succeeds (pip cannot
    install that stack, so it is not declared), and the first command would die deep inside
    with a ``ModuleNotFoundError``. This check turns that into one line naming the Debian
    packages to install, exit status 2, before anything of the stack is imported.

    Why here, in the package root: the check must run before :mod:`flipfem.cli` imports
    anything (its output goes through mpi4py), and the console script is the one start every
    installed command goes through. The root is loaded by every import of flipfem, so it
    imports nothing at module level (``tests/test_layers.py``): this function imports only
    when it is called, so ``import flipfem`` and the library's own imports never run the check
    nor exit. A module of its own would be one more entry in the layers' table for three
    functions of the top layer. The modules are looked up (:func:`importlib.util.find_spec`),
    not imported, so a command that needs no DOLFINx (``flipfem scenes``) pays nothing for
    it. ``python -m flipfem`` runs :mod:`flipfem.__main__`, which calls
    :func:`flipfem.cli.main` without the check.

    Returns:
        The exit status: 2 when a module is missing, else that of :func:`flipfem.cli.main`.
    """
    missing = _missing_modules()
    if missing:
        import sys

        print(_missing_message(missing), file=sys.stderr, flush=True)
        return _EXIT_MISSING
    from flipfem.cli import main as cli_main

    return cli_main(argv)


def _missing_modules() -> dict[str, str]:
    """The modules of :data:`_SYSTEM_MODULES` that this Python cannot find, with their Debian
    packages. A module an import hook refuses (its finder raises ImportError) counts as
    missing, as the import would fail."""
    from importlib.util import find_spec

    missing = {}
    for module, packages in _SYSTEM_MODULES.items():
        try:
            found = find_spec(module) is not None
        except (ImportError, ValueError):   # refused by a finder; a module without a spec
            found = False
        if not found:
            missing[module] = packages
    return missing


def _missing_message(missing: dict[str, str]) -> str:
    """The one line :func:`main` prints for the modules ``missing`` (module -> packages)."""
    packages = " ".join(dict.fromkeys(" ".join(missing.values()).split()))
    return (f"flipfem: missing Python module(s) {', '.join(missing)}, which pip does not "
            f"install (DOLFINx's stack comes from Debian 12): install the Debian packages "
            f"with `apt-get install --no-install-recommends {packages}` and use a Python "
            f"that sees them (/usr/bin/python3, or a venv made with --system-site-packages); "
            f"see docs/install.md")
