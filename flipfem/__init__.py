"""flipfem: FLIP MHD particle-in-cell magnetohydrodynamics on DOLFINx hexahedral meshes.

Layers, lowest first, each importing only from those below it (``tests/test_layers.py``;
``docs/architecture.md`` maps them): :mod:`flipfem.compat`, :mod:`flipfem.options` and
:mod:`flipfem.jit` (the base), :mod:`flipfem.geometry` (the mesh), :mod:`flipfem.theory`
(linear theory), :mod:`flipfem.grid` (the implicit Lagrangian step), :mod:`flipfem.particles`,
:mod:`flipfem.field` (the projection), :mod:`flipfem.problems` (initial conditions, scenes),
:mod:`flipfem.scene` (the option table, the one place input is parsed), :mod:`flipfem.run`
(the FLIP cycle, the driver, output), :mod:`flipfem.cli` (the command line).
"""

__version__ = "0.1.0"


def read(folder):
    """A run folder read back: diagnostics (structured array), field frames, particle dumps
    (:class:`flipfem.run.io.RunData`)."""
    from flipfem.run.io import read_run

    return read_run(folder)
