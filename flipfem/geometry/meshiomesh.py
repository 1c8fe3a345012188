"""Quadrilateral / hexahedral meshes of any format meshio reads -> flipfem's structured vertex
array (``mesh.kind = "meshio"``).

:func:`read_structured` reads the file with ``meshio.read`` (VTU, legacy VTK, Abaqus .inp,
XDMF, MED, gmsh .msh, ...: the suffix picks the format) and recovers the logical structure
with :func:`flipfem.geometry.gmshmesh.structured_from_cells`, which needs the node sets of the
logical faces ``xmin, xmax, ymin, ymax[, zmin, zmax]``. They come from the file where it names
them, else from the cells' node order:

* **named**: a cell set (Abaqus ``*ELSET``, gmsh physical groups, ...) or a point set (Abaqus
  ``*NSET``, Exodus node sets, ...) called ``xmin`` etc.: the nodes of its cells, or its nodes,
  as the gmsh kind takes its physical groups. Either all the faces are named or none;
* **from the node order** (VTU and VTK have no named sets): the cells are first-order, in
  meshio's (VTK's) local node order (quadrilateral 0-1-2-3 round the cell, hexahedron bottom
  0-1-2-3, top 4-5-6-7); the logical x direction is that of the *first* cell's edge 0 -> 1,
  y that of 0 -> 3, z that of 0 -> 4, and ``xmin`` the face on node 0's side. (Where the
  first cell is left-handed, the last direction is reversed, so the frame is right-handed.)
  The other cells may be numbered and rotated in any way: the directions are carried from cell
  to cell through the shared edges (parallel edges of a cell form sheets of one direction; the
  layers of nodes along a direction are the pieces that the other directions' edges join).

Periodicity (``mesh.periodic``) pairs the faces ``<a>min``/``<a>max`` by a translation
(:func:`~flipfem.geometry.gmshmesh.periodic_translation`), and the faces of the directions
that are not periodic are the walls, as for a box or a gmsh file. A mesh that is not
logically rectangular (tangled, unstructured, closed on itself) or has other cells raises
:class:`~flipfem.geometry.gmshmesh.MeshError` with one line. Serial only (called on one rank).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from flipfem.geometry.gmshmesh import AXES, MeshError, structured_from_cells

__all__ = ["read_structured", "structured_faces"]

#: meshio's name of the one cell type a mesh of each dimension may have
CELL_TYPE = {2: "quad", 3: "hexahedron"}
#: the local edges of meshio's (VTK's) cells, node pairs, grouped by local direction:
#: 0 -> 1, 0 -> 3, 0 -> 4 (the same node order as gmsh's)
_EDGE_GROUPS = {
    2: [[(0, 1), (3, 2)], [(0, 3), (1, 2)]],
    3: [[(0, 1), (3, 2), (4, 5), (7, 6)], [(0, 3), (1, 2), (4, 7), (5, 6)],
        [(0, 4), (1, 5), (2, 6), (3, 7)]],
}
#: the first cell's node one step along each local direction from node 0
_STEP = (1, 3, 4)
_DIMS = {"vertex": 0, "line": 1, "line3": 1, "triangle": 2, "triangle6": 2, "quad": 2,
         "quad8": 2, "quad9": 2, "polygon": 2, "tetra": 3, "tetra10": 3, "hexahedron": 3,
         "hexahedron20": 3, "hexahedron27": 3, "wedge": 3, "wedge15": 3, "pyramid": 3,
         "pyramid13": 3, "polyhedron": 3}


def _face_names(dim):
    return [f"{a}{s}" for a in AXES[:dim] for s in ("min", "max")]


def read_structured(path, dim):
    """Read a quadrilateral (``dim`` 2) / hexahedral (3) mesh file with meshio and return its
    structured vertex array ``X``, shape (nx+1, ny+1, 2) or (nx+1, ny+1, nz+1, 3) (see
    :func:`~flipfem.geometry.gmshmesh.structured_from_cells`); the faces are named as the
    module docstring says. Lower-dimensional cells (boundary lines, faces, points) are
    ignored but for named faces. Raises MeshError for any unusable file or mesh."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"file not found: {path}")
    try:
        import meshio
    except ImportError as e:  # pragma: no cover - meshio comes from Debian
        raise MeshError(f"cannot read {path.name}: the meshio python module is not "
                        f"available ({e})") from e
    try:
        m = meshio.read(str(path))
    except Exception as e:  # meshio raises ReadError, KeyError, ValueError, ...
        msg = " ".join(str(e).split()) or type(e).__name__
        raise MeshError(f"meshio cannot read {path.name}: {msg}") from None
    want = CELL_TYPE[dim]
    top = max((_DIMS.get(b.type, -1) for b in m.cells), default=-1)
    if top > dim:
        kinds = sorted({b.type for b in m.cells if _DIMS.get(b.type, -1) == top})
        raise MeshError(f"mesh is {top}D (contains {', '.join(kinds)} cells) but the scene "
                        f"is {dim}D")
    other = sorted({b.type for b in m.cells if _DIMS.get(b.type, dim) == dim
                    and b.type != want})
    if other:
        raise MeshError(f"contains {', '.join(other)} cells; flipfem needs first-order "
                        f"quadrilateral (2D) or hexahedral (3D) cells only")
    blocks = [np.asarray(b.data) for b in m.cells if b.type == want]
    if not blocks:
        raise MeshError(f"no {want} cells in {path.name} (a {dim}D scene needs "
                        f"{'quadrilateral' if dim == 2 else 'hexahedral'} cells)")
    cells = np.concatenate(blocks).astype(np.int64)
    if cells.size and (cells.min() < 0 or cells.max() >= len(m.points)):
        raise MeshError("a cell references an undefined node")
    faces = _named_faces(m, dim, path.name)
    if faces is None:
        faces = structured_faces(cells, dim, np.asarray(m.points, dtype=np.float64))
    return structured_from_cells(m.points, cells, faces, dim)


def _named_faces(m, dim, name) -> dict | None:
    """The node sets of the faces the file names (cell sets, else point sets), or None where
    it names none of them."""
    found = {}
    for face in _face_names(dim):
        if face in m.cell_sets:
            nodes = [np.asarray(b.data)[np.asarray(ids, dtype=np.int64)].reshape(-1)
                     for b, ids in zip(m.cells, m.cell_sets[face], strict=True)
                     if len(ids)]
            found[face] = np.concatenate(nodes) if nodes else np.zeros(0, np.int64)
        elif face in m.point_sets:
            found[face] = np.asarray(m.point_sets[face]).reshape(-1)
    if not found:
        return None
    missing = [f for f in _face_names(dim) if f not in found]
    if missing:
        raise MeshError(f"{name} names the faces {', '.join(found)} but not {missing[0]}: "
                        f"name all of {', '.join(_face_names(dim))} (cell or point sets), "
                        "or none (the cells' node order then gives them)")
    return found


def _not_rectangular(why: str) -> MeshError:
    return MeshError(f"not logically rectangular: {why}")


def structured_faces(cells, dim, points=None) -> dict[str, np.ndarray]:
    """The logical faces of a quadrilateral / hexahedral mesh from its cells' node order
    (the module docstring): name -> node indices, for
    :func:`~flipfem.geometry.gmshmesh.structured_from_cells`. ``points`` (the node
    coordinates) orient the frame: the last direction is reversed where the first cell is
    left-handed. Raises MeshError where the cells do not make a logical rectangle."""
    cells = np.asarray(cells, dtype=np.int64)
    nv = 2**dim
    if cells.ndim != 2 or cells.shape[1] != nv or len(cells) == 0:
        raise MeshError(f"expected cells with {nv} nodes each, got shape {cells.shape}")
    used, c = np.unique(cells, return_inverse=True)
    c = c.reshape(cells.shape)
    nn, nc = len(used), len(c)
    if np.any(np.diff(np.sort(c, axis=1), axis=1) == 0):
        raise _not_rectangular("a cell repeats a node (collapsed/degenerate cell)")
    groups = _EDGE_GROUPS[dim]
    # every local edge of every cell -> a global edge id
    pairs = np.array([p for g in groups for p in g])             # (ne, 2), grouped
    ends = np.sort(c[:, pairs], axis=2).reshape(-1, 2)            # (nc * ne, 2)
    _, eid = np.unique(ends, axis=0, return_inverse=True)
    eid = eid.reshape(nc, len(pairs))
    ne = int(eid.max()) + 1
    # sheets: the parallel edges of every cell joined, across the cells through shared edges
    per = len(groups[0])
    a = np.repeat(eid[:, ::per], per - 1, axis=1).reshape(-1)
    b = np.delete(eid, np.s_[::per], axis=1).reshape(-1)
    join = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(ne, ne))
    _, sheet_of_edge = csgraph.connected_components(join, directed=False)
    sheet = sheet_of_edge[eid[:, ::per]]                          # (nc, dim) per local dir
    if np.any(np.diff(np.sort(sheet, axis=1), axis=1) == 0):
        raise _not_rectangular("the edge directions of a cell meet again in another cell "
                               "(a tangled or unstructured mesh)")
    # the sheets of the directions: sheets of one direction never meet in a cell
    ns = int(sheet_of_edge.max()) + 1
    i, j = np.triu_indices(dim, 1)
    rows = np.concatenate([sheet[:, i].ravel(), sheet[:, j].ravel()])
    cols = np.concatenate([sheet[:, j].ravel(), sheet[:, i].ravel()])
    meet = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(ns, ns))
    meet.data[:] = 1.0
    first = sheet[0]
    apart = np.asarray(meet[:, first].todense()) == 0             # (ns, dim)
    if np.any(apart.sum(axis=1) != 1):
        raise _not_rectangular("the cells' edges do not fall into one family per direction "
                               "(a tangled or unstructured mesh)")
    family = np.argmax(apart, axis=1)                             # sheet -> direction
    fam = family[sheet]                                           # (nc, dim)
    if np.any(np.sort(fam, axis=1) != np.arange(dim)):
        raise _not_rectangular("a cell has two edge directions of one family (a tangled or "
                               "unstructured mesh)")
    edge_fam = np.empty(ne, dtype=np.int64)
    edge_fam[eid] = np.repeat(fam, per, axis=1)
    u, v = np.unique(ends, axis=0).T
    orient = _first_cell_orientation(c[0], used, points, dim)
    faces = {}
    for d in range(dim):
        # layers: the pieces of nodes the other directions' edges join
        other = edge_fam != d
        g = sp.coo_matrix((np.ones(int(other.sum())), (u[other], v[other])), shape=(nn, nn))
        nl, layer = csgraph.connected_components(g, directed=False)
        lu, lv = layer[u[~other]], layer[v[~other]]
        if np.any(lu == lv):
            raise _not_rectangular(f"the {AXES[d]} edges of a cell join nodes of one layer "
                                   "(a tangled or unstructured mesh)")
        link = np.unique(np.sort(np.column_stack([lu, lv]), axis=1), axis=0)
        degree = np.bincount(link.ravel(), minlength=nl)
        tips = np.flatnonzero(degree == 1)
        if len(tips) != 2 or np.any(degree > 2) or len(link) != nl - 1:
            raise _not_rectangular(
                f"along {AXES[d]} the layers of nodes close on themselves (a full ring?): cut "
                "the mesh open with two faces, and make it periodic with mesh.periodic"
                if len(tips) == 0 else
                f"along {AXES[d]} the layers of nodes are not a row with two ends")
        lg = sp.coo_matrix((np.ones(len(link)), (link[:, 0], link[:, 1])), shape=(nl, nl))
        dist = csgraph.dijkstra(lg, directed=False, indices=tips[0], unweighted=True)
        lo, hi = tips if dist[layer[c[0, 0]]] < dist[layer[c[0, _STEP[d]]]] else tips[::-1]
        if d == dim - 1 and orient < 0:
            lo, hi = hi, lo
        faces[f"{AXES[d]}min"] = used[layer == lo]
        faces[f"{AXES[d]}max"] = used[layer == hi]
    return faces


def _first_cell_orientation(cell, used, points, dim) -> float:
    """The sign of the first cell's frame at node 0 (edges 0 -> 1, 0 -> 3[, 0 -> 4]); +1
    without ``points``."""
    if points is None:
        return 1.0
    p = np.asarray(points, dtype=np.float64)[used[cell]][:, :dim]
    frame = np.stack([p[_STEP[d]] - p[0] for d in range(dim)])
    return float(np.sign(np.linalg.det(frame)) or 1.0)
