"""gmsh quadrilateral / hexahedral meshes -> flipfem's structured vertex array.

Every flipfem mesh is logically rectangular: a vertex array ``X`` of shape
``(nx + 1, ny + 1, 2)`` in 2D or ``(nx + 1, ny + 1, nz + 1, 3)`` in 3D, where
``X[i, j(, k)]`` is the logical vertex (i, j(, k)). This module recovers that array from
an (unstructured-looking) gmsh mesh whose logical faces are tagged by physical groups
named ``xmin, xmax, ymin, ymax[, zmin, zmax]`` of dimension ``dim - 1``:

* :func:`read_structured` reads a ``.msh`` (or meshes a ``.geo``) file with the gmsh API;
* :func:`structured_from_cells` is the gmsh-free numpy/scipy core;
* :func:`periodic_translation` checks that two opposite faces match by a translation.

Errors in the mesh raise :class:`MeshError` with a one-line, user-facing message.
Serial only (called on one rank).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

__all__ = ["MeshError", "periodic_translation", "read_structured", "structured_from_cells"]

AXES = "xyz"

# Local edges of gmsh's first-order cells (gmsh reference node ordering).
# Quadrangle 4: 0-1-2-3 counter-clockwise.
# Hexahedron 8: bottom face 0-1-2-3, top face 4-5-6-7, vertical edges 0-4, 1-5, 2-6, 3-7.
_EDGES = {
    2: np.array([[0, 1], [1, 2], [2, 3], [3, 0]]),
    3: np.array(
        [[0, 1], [1, 2], [2, 3], [3, 0],
         [4, 5], [5, 6], [6, 7], [7, 4],
         [0, 4], [1, 5], [2, 6], [3, 7]]
    ),
}

# gmsh element type -> name used in messages (the types flipfem is likely to meet)
_GMSH_TYPE_NAMES = {
    1: "line",
    2: "triangle",
    3: "quadrilateral",
    4: "tetrahedron",
    5: "hexahedron",
    6: "prism",
    7: "pyramid",
    8: "second-order line",
    9: "second-order (6-node) triangle",
    10: "second-order (9-node) quadrilateral",
    11: "second-order (10-node) tetrahedron",
    12: "second-order (27-node) hexahedron",
    13: "second-order (18-node) prism",
    14: "second-order (14-node) pyramid",
    15: "point",
    16: "second-order (8-node) quadrilateral",
    17: "second-order (20-node) hexahedron",
    18: "second-order (15-node) prism",
    19: "second-order (13-node) pyramid",
}
_CELL_TYPE = {2: 3, 3: 5}  # dim -> the only accepted gmsh cell type


class MeshError(ValueError):
    """A mesh file or mesh that flipfem cannot use (one-line, user-facing message)."""


def _face_names(dim):
    return [f"{a}{s}" for a in AXES[:dim] for s in ("min", "max")]


def _face_hint(dim):
    return "tag the boundary faces " + ", ".join(_face_names(dim))


# ---------------------------------------------------------------------------------------
# core: cells -> structured array
# ---------------------------------------------------------------------------------------


def _graph_distance(graph, sources):
    """Unweighted graph distance of every node to the nearest node of ``sources``."""
    return csgraph.dijkstra(graph, directed=False, indices=sources, unweighted=True,
                            min_only=True)


def structured_from_cells(points, cells, faces, dim):
    """Structured vertex array ``X`` from a quad (2D) / hex (3D) mesh.

    Parameters
    ----------
    points : (n_nodes, >= dim) array of node coordinates (columns beyond ``dim`` must be
        constant: a 2D mesh must lie in a plane z = const).
    cells : (n_cells, 4) or (n_cells, 8) array of node indices (rows of ``points``), each
        cell in gmsh's local node order for a 4-node quadrilateral / 8-node hexahedron, in
        any of its rotations or reflections (the edge structure is what matters). Nodes
        referenced by no cell are ignored.
    faces : dict name -> array of node indices lying on that logical face, for the names
        ``xmin, xmax, ymin, ymax`` (and ``zmin, zmax`` in 3D). Other keys are ignored.
    dim : 2 or 3.

    Returns
    -------
    X : float64 array of shape ``(n_x + 1, ..., dim)`` with ``X[i, j(, k)]`` the position
        of the logical vertex (i, j(, k)), where the logical index along axis ``a`` of a
        node is its graph distance (along mesh edges) from the face ``<a>min``.

    Raises
    ------
    MeshError if the mesh is not logically rectangular with these faces, if the faces give
    a left-handed frame, or if a cell is inverted or degenerate.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    cellname = "quadrilateral" if dim == 2 else "hexahedral"
    points, cells = _checked_arrays(points, cells, dim, cellname)
    c, lookup, xyz = _compact_nodes(points, cells, dim)
    # mesh-edge graph (duplicate entries are harmless: distances are unweighted)
    edges = c[:, _EDGES[dim]].reshape(-1, 2)
    nn = len(xyz)
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                          shape=(nn, nn)).tocsr()
    idx, n = _logical_indices(graph, faces, lookup, xyz, dim, len(points), cellname)
    _check_lattice(idx, n, c, edges, dim, cellname)
    X = np.empty((*(m + 1 for m in n), dim), dtype=np.float64)
    X[tuple(idx.T)] = xyz[:, :dim]
    _check_orientation(X, dim)
    return X


def _checked_arrays(points, cells, dim, cellname):
    """The node coordinates as float64 and the cells as int64, after checking their shapes,
    types and index range."""
    nv = 2**dim
    points = np.asarray(points, dtype=np.float64)
    cells = np.asarray(cells)
    if points.ndim != 2 or points.shape[1] < dim:
        raise MeshError(f"node coordinates must have shape (n, >= {dim}), got {points.shape}")
    if cells.ndim != 2 or cells.shape[1] != nv or cells.shape[0] == 0:
        raise MeshError(f"expected {cellname} cells with {nv} nodes each, got array of "
                        f"shape {cells.shape}")
    if not np.issubdtype(cells.dtype, np.integer):
        raise MeshError("cell node indices must be integers")
    cells = cells.astype(np.int64)
    if cells.min() < 0 or cells.max() >= len(points):
        raise MeshError("cell node index out of range")
    return points, cells


def _compact_nodes(points, cells, dim):
    """The cells renumbered onto the nodes they use: (cells in the compact numbering, the map
    node -> compact index (-1 for unused nodes), the used nodes' coordinates). Refuses
    degenerate cells, non-finite or flat coordinates and a 2D mesh off its plane."""
    used, c = np.unique(cells, return_inverse=True)
    c = c.reshape(cells.shape)
    nn = len(used)
    srt = np.sort(c, axis=1)
    if np.any(srt[:, 1:] == srt[:, :-1]):
        raise MeshError("a cell repeats a node (collapsed/degenerate cell): "
                        "not logically rectangular")
    lookup = np.full(len(points), -1, dtype=np.int64)
    lookup[used] = np.arange(nn)
    xyz = points[used]
    size = float(np.max(np.ptp(xyz[:, :dim], axis=0)))
    if not np.all(np.isfinite(xyz)) or size <= 0:
        raise MeshError("node coordinates are not finite or the mesh has zero extent")
    if points.shape[1] > dim:
        off_plane = float(np.max(np.ptp(xyz[:, dim:], axis=0)))
        if off_plane > 1e-12 * size:
            raise MeshError(f"the {dim}D mesh does not lie in the plane "
                            f"{'z' if dim == 2 else 'w'} = const (spread {off_plane:.3g})")
    return c, lookup, xyz


def _logical_indices(graph, faces, lookup, xyz, dim, npoints, cellname):
    """The logical index of every node along each axis, its graph distance from the face
    ``<a>min``, and the cell counts n (each node must lie on an n_a-edge line from ``<a>min``
    to ``<a>max``): (idx (nn, dim), n)."""
    missing = [name for name in _face_names(dim) if name not in faces]
    if missing:
        raise MeshError(f"missing physical group '{missing[0]}' (dim {dim - 1}): "
                        f"{_face_hint(dim)}")

    def face_nodes(name):
        f = np.asarray(faces[name]).reshape(-1)
        if f.size == 0:
            raise MeshError(f"physical group '{name}' (dim {dim - 1}) has no nodes: "
                            f"{_face_hint(dim)}")
        if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= npoints:
            raise MeshError(f"physical group '{name}': node index out of range")
        f = lookup[f.astype(np.int64)]
        if np.any(f < 0):
            raise MeshError(f"physical group '{name}' has nodes that belong to no "
                            f"{cellname} cell")
        return np.unique(f)

    idx = np.empty((len(xyz), dim), dtype=np.int64)
    n = []
    for a, ax in enumerate(AXES[:dim]):
        lo, hi = face_nodes(f"{ax}min"), face_nodes(f"{ax}max")
        if np.intersect1d(lo, hi).size:
            raise MeshError(f"not logically rectangular: faces {ax}min and {ax}max share nodes")
        dlo = _graph_distance(graph, lo)
        dhi = _graph_distance(graph, hi)
        if not np.all(np.isfinite(dlo)):
            raise MeshError("not logically rectangular: the mesh is not connected")
        na = int(dlo[hi].min())
        bad = dlo + dhi != na
        if np.any(bad):
            p = xyz[np.argmax(bad), :dim]
            raise MeshError(
                f"not logically rectangular: {int(bad.sum())} node(s) are not on a "
                f"{na}-edge {ax}-line from face {ax}min to face {ax}max (first at "
                f"{np.array2string(p, precision=6, separator=', ')}); check the {ax}min/"
                f"{ax}max groups cover whole opposite faces")
        idx[:, a] = dlo.astype(np.int64)
        n.append(na)
    return idx, tuple(n)


def _check_lattice(idx, n, c, edges, dim, cellname):
    """The nodes are a bijection onto the full (n + 1) lattice, every mesh edge joins lattice
    neighbours and every cell is a unit lattice cell, each occupied once."""
    nv = 2**dim
    nn = len(idx)
    shape = tuple(m + 1 for m in n)
    if nn != int(np.prod(shape)):
        raise MeshError(f"not logically rectangular: {nn} nodes for a "
                        f"{' x '.join(map(str, n))} cell lattice ({int(np.prod(shape))} "
                        f"vertices)")
    lin = np.ravel_multi_index(tuple(idx.T), shape)
    if np.unique(lin).size != nn:
        raise MeshError("not logically rectangular: several nodes have the same logical "
                        "index")
    if len(c) != int(np.prod(n)):
        raise MeshError(f"not logically rectangular: {len(c)} cells for a "
                        f"{' x '.join(map(str, n))} cell lattice")
    dl = np.abs(idx[edges[:, 0]] - idx[edges[:, 1]]).sum(axis=1)
    if np.any(dl != 1):
        raise MeshError(f"not logically rectangular: a cell edge joins nodes that are not "
                        f"lattice neighbours (bad {cellname} node order or twisted mesh)")
    ci = idx[c]  # (n_cells, nv, dim)
    base = ci.min(axis=1)
    code = ((ci - base[:, None, :]) << np.arange(dim)).sum(axis=2)
    if np.any(np.sort(code, axis=1) != np.arange(nv)):
        raise MeshError("not logically rectangular: a cell does not occupy a unit "
                        "lattice cell")
    if np.unique(np.ravel_multi_index(tuple(base.T), n)).size != len(c):
        raise MeshError("not logically rectangular: two cells occupy the same lattice cell")


def _check_orientation(X, dim):
    """A right-handed frame at the origin cell, then no inverted cell anywhere."""
    det0 = _corner_jacobians(X, corners=[(0,) * dim])[0].flat[0]
    names = ", ".join(_face_names(dim))
    if det0 < 0:
        raise MeshError(f"faces {names} give a left-handed frame (negative Jacobian at the "
                        f"origin cell): swap one pair, e.g. the names ymin and ymax")
    dets = _corner_jacobians(X)
    bad = np.argwhere(dets <= 0)
    if bad.size:
        cell = tuple(int(v) for v in bad[0, 1:])
        nbad = len(np.unique(bad[:, 1:], axis=0))
        raise MeshError(f"inverted or degenerate cell at logical index {cell}: "
                        f"non-positive Jacobian at a corner ({nbad} bad cell(s))")


def _corner_jacobians(X, corners=None):
    """det of the multilinear map's Jacobian at the cell corners.

    Returns an array (n_corners, n_x, n_y(, n_z)); corner (a, b(, c)) in {0, 1}^dim.
    """
    dim = X.shape[-1]
    if corners is None:
        corners = [tuple((k >> a) & 1 for a in range(dim)) for k in range(2**dim)]
    n = tuple(s - 1 for s in X.shape[:-1])
    out = []
    for cr in corners:
        cols = []
        for a in range(dim):
            # edge along axis a at the corner: vary axis a over the cell, others fixed
            sl0 = tuple(slice(0, n[b]) if b == a else slice(cr[b], cr[b] + n[b])
                        for b in range(dim))
            sl1 = tuple(slice(1, n[b] + 1) if b == a else slice(cr[b], cr[b] + n[b])
                        for b in range(dim))
            cols.append(X[sl1] - X[sl0])
        if dim == 2:
            out.append(cols[0][..., 0] * cols[1][..., 1] - cols[0][..., 1] * cols[1][..., 0])
        else:
            out.append(np.einsum("...i,...i->...", cols[0], np.cross(cols[1], cols[2])))
    return np.array(out)


# ---------------------------------------------------------------------------------------
# periodicity
# ---------------------------------------------------------------------------------------


def periodic_translation(X, axis, rtol=1e-10):
    """Translation ``t`` with ``X[n_axis] == X[0] + t`` (faces ``<axis>min/max``).

    ``X`` is a structured vertex array (shape (nx+1, ny+1(, nz+1), d)), ``axis`` 0, 1, 2
    (or "x", "y", "z"). Returns the mean of ``X[-1] - X[0]`` along ``axis`` as a (d,)
    array if every vertex of the face gives the same vector to within ``rtol`` times the
    domain size (the largest coordinate extent); otherwise raises MeshError.
    """
    X = np.asarray(X, dtype=np.float64)
    d = X.shape[-1]
    if X.ndim != d + 1:
        raise ValueError(f"X must have shape (..., {d}) with {d} logical axes, got {X.shape}")
    if isinstance(axis, str):
        axis = AXES.index(axis)
    if not 0 <= axis < d:
        raise ValueError(f"axis must be in [0, {d}), got {axis}")
    ax = AXES[axis]
    diff = (np.take(X, -1, axis=axis) - np.take(X, 0, axis=axis)).reshape(-1, d)
    t = diff.mean(axis=0)
    size = float(np.max(np.ptp(X.reshape(-1, d), axis=0)))
    mismatch = float(np.max(np.abs(diff - t)))
    if mismatch > rtol * size:
        raise MeshError(f"direction {ax} is periodic but faces {ax}min and {ax}max do not "
                        f"match by a translation (max mismatch {mismatch:.3g}, tolerance "
                        f"{rtol * size:.3g})")
    return t


# ---------------------------------------------------------------------------------------
# gmsh reader
# ---------------------------------------------------------------------------------------


class _Silenced:
    """Redirect the C-level stdout/stderr (file descriptors 1, 2) to /dev/null."""

    def __enter__(self):
        for s in (sys.stdout, sys.stderr):
            try:
                s.flush()
            except Exception:  # pragma: no cover - exotic streams
                pass
        self._saved = [os.dup(1), os.dup(2)]
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)
        os.dup2(self._null, 2)
        return self

    def __exit__(self, *exc):
        os.dup2(self._saved[0], 1)
        os.dup2(self._saved[1], 2)
        for f in [*self._saved, self._null]:
            os.close(f)
        return False


def _gmsh_is_initialized(gmsh):
    """gmsh 4.8 has no isInitialized(): probe silently (the probe prints an error if not)."""
    try:
        with _Silenced():
            try:
                return len(gmsh.model.list()) > 0
            except Exception:
                return False
    except OSError:  # pragma: no cover - no usable file descriptors: assume not
        return False


def _type_name(gmsh, etype):
    if etype in _GMSH_TYPE_NAMES:
        return _GMSH_TYPE_NAMES[etype]
    try:
        name, _, order, nnodes, _, _ = gmsh.model.mesh.getElementProperties(etype)
        return f"{name.lower()} (order {order}, {nnodes} nodes)"
    except Exception:  # pragma: no cover
        return f"gmsh type {etype}"


def _extract(gmsh, dim):
    """Read points, cells and face node sets from the current gmsh model."""
    etypes, _, enodes = gmsh.model.mesh.getElements()
    by_dim = {}
    for et, nodes in zip(etypes, enodes, strict=True):
        _, edim, _, nn, _, _ = gmsh.model.mesh.getElementProperties(et)
        by_dim.setdefault(edim, []).append((int(et), np.asarray(nodes), nn))
    top = max(by_dim, default=-1)
    if top > dim:
        names = " and ".join(_type_name(gmsh, et) for et, _, _ in by_dim[top])
        raise MeshError(f"mesh is {top}D (contains {names} cells) but the scene is {dim}D")
    want = _CELL_TYPE[dim]
    for et, _, _ in by_dim.get(dim, []):
        if et != want:
            raise MeshError(f"contains {_type_name(gmsh, et)} elements; flipfem needs "
                            f"quadrilateral (2D) or hexahedral (3D) cells: use a "
                            f"transfinite, recombined mesh of first order")
    cells = [nodes.reshape(-1, nn) for et, nodes, nn in by_dim.get(dim, []) if et == want]
    if not cells:
        if top >= 0 and top < dim:
            raise MeshError(f"mesh is {top}D but the scene is {dim}D")
        raise MeshError(f"no {dim}D cells in the mesh (gmsh saves only elements in physical "
                        f"groups unless Mesh.SaveAll = 1: add a physical group 'domain')")
    cells = np.concatenate(cells).astype(np.int64)

    tags, coords, _ = gmsh.model.mesh.getNodes()
    tags = np.asarray(tags, dtype=np.int64)
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    lookup = np.full(int(tags.max()) + 1 if tags.size else 1, -1, dtype=np.int64)
    lookup[tags] = np.arange(len(tags))

    def to_index(node_tags, what):
        node_tags = np.asarray(node_tags, dtype=np.int64)
        if node_tags.size and (node_tags.max() >= len(lookup) or node_tags.min() < 0):
            raise MeshError(f"{what} references an undefined node")
        out = lookup[node_tags]
        if np.any(out < 0):
            raise MeshError(f"{what} references an undefined node")
        return out

    cells = to_index(cells, "a cell")
    faces = {}
    wanted = set(_face_names(dim))
    for gdim, gtag in gmsh.model.getPhysicalGroups(dim - 1):
        name = gmsh.model.getPhysicalName(gdim, gtag).strip()
        if name in wanted:
            ntags, _ = gmsh.model.mesh.getNodesForPhysicalGroup(gdim, gtag)
            f = to_index(ntags, f"physical group '{name}'")
            faces[name] = np.concatenate([faces[name], f]) if name in faces else f
    for gdim, gtag in gmsh.model.getPhysicalGroups():
        name = gmsh.model.getPhysicalName(gdim, gtag).strip()
        if name in wanted and name not in faces:
            raise MeshError(f"physical group '{name}' has dimension {gdim}, expected "
                            f"{dim - 1} for a {dim}D mesh: {_face_hint(dim)}")
    return coords, cells, faces


def _gmsh_errors(gmsh, action):
    """Run ``action`` (gmsh logger running); the error messages it logged or raised."""
    n0 = len(gmsh.logger.get())
    try:
        action()
    except Exception as e:  # pragma: no cover - with AbortOnError 0 gmsh should not throw
        return [str(e) or type(e).__name__]
    return [m for m in gmsh.logger.get()[n0:] if m.startswith("Error")]


def read_structured(path, dim):
    """Read a gmsh mesh file and return its structured vertex array ``X``.

    ``path``: a ``.msh`` file (any version gmsh reads), or a ``.geo`` script, which is
    merged and meshed with ``gmsh.model.mesh.generate`` of the geometry's dimension (the
    script must set up the transfinite, recombined meshing and the physical groups).
    ``dim``: 2 or 3, the scene dimension.

    The cells must be first-order quadrilaterals (gmsh type 3) in 2D or hexahedra (type 5)
    in 3D; lower-dimensional elements (points, lines, boundary quads) are ignored. The
    logical faces are the physical groups of dimension ``dim - 1`` named xmin, xmax, ymin,
    ymax (zmin, zmax). Returns ``X`` of shape (nx+1, ny+1, 2) or (nx+1, ny+1, nz+1, 3);
    see :func:`structured_from_cells`. Raises MeshError for any unusable file or mesh.

    gmsh is initialised and finalised here unless it already is initialised (then the
    file is read into a temporary model, which is removed afterwards, and the caller's
    current model and the options General.Terminal and General.AbortOnError are restored;
    gmsh's message logger is left stopped). Prints nothing.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in (".msh", ".geo"):
        raise MeshError(f"unsupported mesh file type '{path.suffix}' ({path.name}): "
                        f"expected a gmsh .msh file (or a .geo script)")
    try:
        import gmsh
    except ImportError as e:  # pragma: no cover - gmsh comes from Debian
        raise MeshError(f"cannot read {path.name}: the gmsh python module is not "
                        f"available ({e})") from e

    if suffix == ".msh":
        with open(path, "rb") as fh:
            head = fh.read(256).lstrip()
        if not head.startswith((b"$MeshFormat", b"$NOD")):
            raise MeshError(f"not a gmsh mesh file (no $MeshFormat header): {path}")

    was_init = _gmsh_is_initialized(gmsh)
    if not was_init:
        gmsh.initialize(readConfigFiles=False)
    else:
        prev_model = gmsh.model.getCurrent()
    saved = {k: gmsh.option.getNumber(k) for k in ("General.Terminal", "General.AbortOnError")}
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        # Errors must not throw: an exception thrown from inside gmsh 4.8's .geo parser
        # leaves the parser's static state stale, and every later .geo parse in the process
        # fails. Collect the errors from the logger instead.
        gmsh.option.setNumber("General.AbortOnError", 0)
        gmsh.model.add("flipfem-read-structured")
        gmsh.logger.start()
        try:
            errors, action = _gmsh_errors(gmsh, lambda: gmsh.merge(str(path))), "read"
            if suffix == ".geo" and not errors:
                # mesh the geometry's own dimension, so that a 3D geometry given for a 2D
                # scene (or vice versa) gets the same message as a .msh file
                def mesh_it():
                    gmsh.model.geo.synchronize()
                    gmsh.model.mesh.generate(max(gmsh.model.getDimension(), 0))

                errors, action = _gmsh_errors(gmsh, mesh_it), "mesh"
        finally:
            gmsh.logger.stop()
        try:
            if errors:
                msg = errors[0].removeprefix("Error").lstrip(" :").splitlines()[0]
                raise MeshError(f"gmsh cannot {action} {path.name}: {msg}")
            points, cells, faces = _extract(gmsh, dim)
        finally:
            gmsh.model.remove()
    finally:
        if was_init:
            for k, v in saved.items():
                gmsh.option.setNumber(k, v)
            if prev_model in gmsh.model.list():
                gmsh.model.setCurrent(prev_model)
        else:
            gmsh.finalize()
    return structured_from_cells(points, cells, faces, dim)
