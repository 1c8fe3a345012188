"""flipfem: FLIP MHD particle-in-cell magnetohydrodynamics on DOLFINx hexahedral meshes."""

__version__ = "0.1.0"


def read(folder):
    """A run folder read back: diagnostics (structured array), field frames, particle dumps
    (:class:`flipfem.io.RunData`)."""
    from flipfem.io import read_run

    return read_run(folder)
