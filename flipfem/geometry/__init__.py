"""The mesh layer (lowest): the logically rectangular hexahedral (2D: quadrilateral) mesh of
a box or a gmsh file, its cells' natural coordinates, locating points in cells, and the
parallel numbering of its vertices. Imports nothing of flipfem but :mod:`flipfem.compat` and
:mod:`flipfem.options`.

Modules: :mod:`~flipfem.geometry.mesh` (the logical mesh and its DOLFINx spaces, periodic
folding), :mod:`~flipfem.geometry.gmshmesh` (reading gmsh files, recovering the logical
structure), :mod:`~flipfem.geometry.meshiomesh` (the same from any file meshio reads),
:mod:`~flipfem.geometry.natural` (the isoparametric map x(xi) and its inverse),
:mod:`~flipfem.geometry.locate` (which cell holds a point: fast paths on boxes, tracking on
curved meshes), :mod:`~flipfem.geometry.numbering` (global dof and owner of every logical
vertex).
"""

#: no public names: the modules of this layer are flipfem's own (the API: docs/api.md)
__all__ = []
