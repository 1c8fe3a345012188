"""The grid layer: the implicit Lagrangian step on the mesh's vertices, above
:mod:`flipfem.geometry`.

The conjugate operators D and G of the cells (:mod:`~flipfem.grid.operators`), the physics
terms as vertex forces (:mod:`flipfem.grid.physics`: pressure, gravity, magnetic, resistive,
hourglass, and their compiled fusion), the step's state (:mod:`~flipfem.grid.state`), the
Jacobian-free Newton-Krylov solve (:mod:`~flipfem.grid.solver`) and its assembled
preconditioner (:mod:`~flipfem.grid.preconditioner`), the deterministic parallel assembly of
element matrices (:mod:`~flipfem.grid.assembly`), the residual's fused halo exchanges
(:mod:`~flipfem.grid.halo`) and the count of its synchronisations
(:mod:`~flipfem.grid.syncs`). Knows nothing of particles: the particle layer above builds
the grid state the step starts from.
"""

#: no public names: the modules of this layer are flipfem's own (the API: docs/api.md)
__all__ = []
