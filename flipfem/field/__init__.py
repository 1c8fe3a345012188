"""The field layer, above :mod:`flipfem.particles`: the solenoidal magnetic field from the
particles' moments, B = M - grad phi (:mod:`~flipfem.field.projection`), and the vector
potential of the helicity diagnostics (:mod:`~flipfem.field.helicity`).
"""

#: no public names: the modules of this layer are flipfem's own (the API: docs/api.md)
__all__ = []
