"""The particle layer, above :mod:`flipfem.grid`: the particles that carry the fluid and their
transfers to and from the grid.

:mod:`~flipfem.particles.store` (the struct-of-arrays store in natural coordinates, placement,
relocation, MPI migration), :mod:`~flipfem.particles.shapes` (the shape functions W),
:mod:`~flipfem.particles.transfer` (P2G/G2P kernels, the particle-weighted mass matrices) and
:mod:`~flipfem.particles.control` (particle-number control). It uses the grid layer's
assembly for the mass matrices.
"""

#: no public names: the modules of this layer are flipfem's own (the API: docs/api.md)
__all__ = []
