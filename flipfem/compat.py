"""The DOLFINx calls whose names or signatures changed between 0.5 and 0.10, in one place.

flipfem is written and tested against DOLFINx 0.5.2 (Debian 12). Every DOLFINx name that
later releases renamed or re-shaped is reached through this module, so that a port is this
file; ``tests/test_compat.py`` checks that no other module uses those names directly.

What differs (0.5 -> 0.7-0.10):

* scalar space: ``fem.FunctionSpace(msh, (family, k))`` -> ``fem.functionspace(msh, (family, k))``;
* vector space: ``fem.VectorFunctionSpace(msh, (family, k), dim=m)`` ->
  ``fem.functionspace(msh, (family, k, (m,)))``;
* mesh from arrays: ``mesh.create_mesh(comm, cells, x, ufl.Mesh(ufl.VectorElement(...)),
  ghost_mode=)`` -> ``mesh.create_mesh(comm, cells, x, ufl.Mesh(basix.ufl.element(...,
  shape=(d,))), partitioner=)``;
* cell dofs: ``dofmap.list.array`` (a flat adjacency list) -> ``dofmap.list`` (a 2D array);
  geometry dofs: ``geometry.dofmap.array`` -> ``geometry.dofmap``;
* input cell index: ``topology.original_cell_index`` (an array) -> the same, or a list with
  one array per cell type;
* index map: ``cpp.common.IndexMap(comm, n, ghosts, owners)`` ->
  ``common.IndexMap(comm, n, ghosts, owners)``;
* scatter mode: ``la.ScatterMode.add`` -> ``la.InsertMode.add``;
* unchanged but kept here so that one file holds the DOLFINx surface: ``la.vector(imap, bs)``,
  ``io.XDMFFile``.

The 0.7-0.10 column is written from those releases' documentation and has not been run:
only DOLFINx 0.5 is tested. Any other version stops at import with one line naming the
versions this module knows.
"""

from __future__ import annotations

import re

import dolfinx
import numpy as np
from dolfinx import fem, la
from dolfinx import io as _io
from dolfinx import mesh as _mesh

#: what this module knows, for the error message
SUPPORTED = "DOLFINx 0.5.x (tested) or 0.7-0.10 (compatibility layer, untested)"


def parse_version(text: str) -> tuple[int, int]:
    """(major, minor) of a version string such as ``"0.5.2"`` or ``"0.10.0.post5"``."""
    m = re.match(r"(\d+)\.(\d+)", text)
    if m is None:
        raise ImportError(f"flipfem needs {SUPPORTED}; cannot read the DOLFINx version {text!r}")
    return int(m.group(1)), int(m.group(2))


def check_version(text: str) -> tuple[int, int]:
    """The (major, minor) of ``text`` if this module supports it, else ImportError."""
    v = parse_version(text)
    if v != (0, 5) and not (0, 7) <= v <= (0, 10):
        raise ImportError(f"flipfem needs {SUPPORTED}; found DOLFINx {text}")
    return v


VERSION = check_version(dolfinx.__version__)
#: the 0.7+ API
NEW = VERSION >= (0, 7)

#: the additive scatter mode of ``scatter_reverse``
ADD = la.InsertMode.add if NEW else la.ScatterMode.add

#: XDMF files (the same class in every supported version)
XDMFFile = _io.XDMFFile


def function_space(msh, family: str, degree: int):
    """A scalar space, e.g. ``("Lagrange", 1)`` or ``("DG", 0)``."""
    if NEW:
        return fem.functionspace(msh, (family, degree))
    return fem.FunctionSpace(msh, (family, degree))


def vector_function_space(msh, family: str, degree: int, dim: int | None = None):
    """A vector space with ``dim`` components (default: the geometric dimension)."""
    if NEW:
        m = dim if dim is not None else msh.geometry.dim
        return fem.functionspace(msh, (family, degree, (m,)))
    return fem.VectorFunctionSpace(msh, (family, degree), dim=dim)


def create_mesh(comm, cells: np.ndarray, x: np.ndarray, cell_name: str):
    """A mesh of degree-1 ``cell_name`` cells ("quadrilateral", "hexahedron") from the
    vertex ids of the cells, shape (n, 2^d), and the points, shape (m, d), without ghost
    cells (collective; the cells may all be on rank 0)."""
    d = x.shape[1]
    if NEW:
        import basix.ufl
        import ufl

        domain = ufl.Mesh(basix.ufl.element("Lagrange", cell_name, 1, shape=(d,)))
        part = _mesh.create_cell_partitioner(_mesh.GhostMode.none)
        return _mesh.create_mesh(comm, cells, x, domain, partitioner=part)
    import ufl

    domain = ufl.Mesh(ufl.VectorElement("Lagrange", cell_name, 1))
    return _mesh.create_mesh(comm, cells, x, domain, ghost_mode=_mesh.GhostMode.none)


def cell_dofs(dofmap, per_cell: int) -> np.ndarray:
    """The dofs of every local cell, shape (num_cells, per_cell)."""
    lst = dofmap.list
    return np.asarray(lst if NEW else lst.array).reshape(-1, per_cell)


def geometry_dofs(msh, per_cell: int) -> np.ndarray:
    """The geometry nodes of every local cell, shape (num_cells, per_cell)."""
    g = msh.geometry.dofmap
    return np.asarray(g if NEW else g.array).reshape(-1, per_cell)


def original_cell_index(msh) -> np.ndarray:
    """The input index of every local cell."""
    idx = msh.topology.original_cell_index
    if isinstance(idx, list | tuple):
        idx = idx[0]
    return np.asarray(idx, dtype=np.int64)


def index_map(comm, n_owned: int, ghosts: np.ndarray, owners: np.ndarray):
    """An index map with ``n_owned`` owned entries and the given ghosts (global indices,
    int64) and their owning ranks (int32)."""
    ghosts = np.asarray(ghosts, dtype=np.int64)
    owners = np.asarray(owners, dtype=np.int32)
    if NEW:
        from dolfinx import common

        return common.IndexMap(comm, n_owned, ghosts, owners)
    from dolfinx import cpp

    return cpp.common.IndexMap(comm, n_owned, ghosts, owners)


def vector(imap, bs: int = 1):
    """A DOLFINx vector on ``imap`` with block size ``bs``."""
    return la.vector(imap, bs)


def petsc_vec(f):
    """The PETSc vector of a Function's values (``f.vector`` in 0.5, ``f.x.petsc_vec`` since
    0.9; 0.7-0.8 have both)."""
    vec = getattr(f, "vector", None)
    return vec if vec is not None else f.x.petsc_vec
