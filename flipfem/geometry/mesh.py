"""Logically rectangular quadrilateral (2D) and hexahedral (3D) meshes.

Every flipfem mesh is a structured array of vertex positions ``X[i, j(, k)]`` of shape
``(nx+1, ny+1[, nz+1], d)``: a uniform box, a graded box (per-direction stretching) or a
curvilinear gmsh mesh whose logical structure :mod:`flipfem.geometry.gmshmesh` recovered (or
:mod:`flipfem.geometry.meshiomesh`, from a file of any format meshio reads). From ``X`` this
module builds

* the DOLFINx mesh (distributed by DOLFINx; ``GhostMode.none``: the cells of a rank are the
  cells it owns), on which Q1 (vertex) and DG0 (cell) function spaces hold the grid fields;
* the logical (i, j[, k]) index of every cell, its 3^d logical neighbours (periodic wrap, -1
  behind a wall), and a *stencil halo*: an index map whose ghosts are the cells of other ranks
  that the 3^d stencil of an owned cell reaches (DOLFINx 0.5 has no vertex ghost mode);
* the periodic vertex map (slave -> master) and :class:`PeriodicFold`, which adds slave sums
  onto masters across ranks and copies masters back.

The structured metadata of the whole mesh (vertex positions, cell -> vertex and cell -> neighbour
tables, owner rank of every cell) is replicated on every rank, so that particle location can
walk across the global logical grid in one kernel. That costs ~150 bytes per cell per rank:
fine up to some 10^7 cells, which is the scale of this code's machines.

Numbering: logical vertex id ``((i*(ny+1) + j)*(nz+1) + k)``, logical cell id
``((i*ny + j)*nz + k)`` (C order); cell vertices in DOLFINx tensor-product order,
vertex ``a + 2b + 4c`` at logical offset ``(a, b, c)``; neighbour offset ``(o0, o1, o2)`` in
``{-1, 0, 1}^d`` at index ``(o0+1) + 3(o1+1) + 9(o2+1)``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from flipfem import compat

# -- 1D spacings and structured vertex arrays --------------------------------------------------


def spacing(n: int, x0: float, length: float, grading: str = "uniform", ratio: float = 1.0,
            centre: float | None = None) -> np.ndarray:
    """Vertex coordinates of one direction, shape (n+1,).

    Args:
        n: cells.
        x0, length: the interval [x0, x0 + length].
        grading: ``"uniform"``; ``"geometric"``: widths w_i = w_0 q^i with q^(n-1) = ratio
            (last/first width); ``"cluster"``: x(s) = x0 + L (t(s) - t(0)) / (t(1) - t(0)),
            t(s) = sinh(beta (s - s0)), beta = ratio, s0 such that the smallest cells sit at
            ``centre`` (e.g. a tanh shear layer); widths grow by about cosh(beta max(s0, 1-s0)).
    """
    s = np.linspace(0.0, 1.0, n + 1)
    if grading == "uniform" or n == 1:
        x = s
    elif grading == "geometric":
        if ratio == 1.0:
            x = s
        else:
            q = ratio ** (1.0 / (n - 1))
            w = q ** np.arange(n)
            x = np.concatenate([[0.0], np.cumsum(w)]) / w.sum()
    elif grading == "cluster":
        beta = ratio
        c = 0.5 if centre is None else (centre - x0) / length

        def frac(s0):  # where the smallest cell sits, as a fraction of the interval
            t0, t1 = np.sinh(-beta * s0), np.sinh(beta * (1.0 - s0))
            return -t0 / (t1 - t0)

        lo, hi = 0.0, 1.0  # frac increases with s0: bisect
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if frac(mid) < c else (lo, mid)
        s0 = 0.5 * (lo + hi)
        t = np.sinh(beta * (s - s0))
        x = (t - t[0]) / (t[-1] - t[0])
    else:
        raise ValueError(f"unknown grading {grading!r}")
    x = x0 + length * x
    x[0], x[-1] = x0, x0 + length  # exact end points
    return x


def box_vertices(cells, size, origin=None, grading=None, ratio=None, centre=None) -> np.ndarray:
    """Structured vertex array of a (graded) box, shape (nx+1, ny+1[, nz+1], d)."""
    d = len(cells)
    origin = origin or (0.0,) * d
    grading = grading or ("uniform",) * d
    axes = [spacing(cells[a], origin[a], size[a], grading[a],
                    1.0 if ratio is None else ratio[a], None if centre is None else centre[a])
            for a in range(d)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def distort(X: np.ndarray, amplitude: float, size, cells, origin=None,
            periodic=None) -> np.ndarray:
    """A box's vertices moved by a smooth sine, zero on every face (walls and periodic faces,
    so the periodic translation still matches):

        x_a += amplitude (L_a / n_a) prod_b sin(m_b pi (x_b - o_b) / L_b),   a = 1..d,

    the displacement in units of the mean cell width of each direction, m_b = 1 across walls
    (the largest skew in the middle of the box) and 2 along periodic directions (one period,
    smooth across the periodic faces). A direction one cell thick (a 2.5D box) is left out of
    the product and not displaced (its two vertex layers move alike in the other
    directions). A test of cells that are not parallelograms (parallelepipeds) on an
    otherwise regular mesh.

    Args:
        X: box vertices (nx+1, ny+1[, nz+1], d) (not modified).
        amplitude: displacement over mean cell width; 0 returns ``X``.
        size, cells, origin: the box (origin default 0).
        periodic: per direction (default none).

    Returns:
        the moved vertex array, same shape.
    """
    if amplitude == 0.0:
        return X
    d = X.shape[-1]
    L = np.asarray(size, dtype=np.float64)
    o = np.zeros(d) if origin is None else np.asarray(origin, dtype=np.float64)
    m = np.where(np.asarray(periodic or (False,) * d), 2.0, 1.0)
    thick = np.asarray(cells) > 1
    s = np.prod(np.where(thick, np.sin(m * np.pi * (X - o) / L), 1.0), axis=-1)
    s *= _interior(X.shape[:-1], thick)   # exact zeros on the faces (sin(2 pi) is 2.4e-16)
    return X + amplitude * (np.where(thick, L / np.asarray(cells), 0.0))[None] * s[..., None]


def skew(X: np.ndarray, amount: float, size, origin=None) -> np.ndarray:
    """A box's vertices sheared in x by Saltzman's pattern (the piston test of Lagrangian
    codes, Dukowicz and Meltz 1992):

        x += amount (y_max - y) sin(pi (x - x_min) / L_x),

    x only, from the unskewed positions: the x faces stay where they are, the y faces stay
    flat (their vertices slide along them), the cells are non-affine everywhere but at
    y = y_max. ``amount`` = 1 on [0, 1] x [0, 0.1] with 100 x 10 cells is Saltzman's mesh
    x_ij = i dx + (10 - j) dy sin(pi i dx). The map's Jacobian is
    1 + amount (y_max - y) (pi / L_x) cos(...), so cells tangle near |amount| = L_x / (pi L_y)
    (the scene refuses a value that tangles its cells). 3D: z is not touched.

    Args:
        X: box vertices (nx+1, ny+1[, nz+1], d) (not modified).
        amount: the shear; 0 returns ``X``.
        size, origin: the box (origin default 0).

    Returns:
        the moved vertex array, same shape.
    """
    if amount == 0.0:
        return X
    d = X.shape[-1]
    o = np.zeros(d) if origin is None else np.asarray(origin, dtype=np.float64)
    Lx, Ly = float(size[0]), float(size[1])
    Y = X.copy()
    s = np.sin(np.pi * (X[..., 0] - o[0]) / Lx)
    s[0], s[-1] = 0.0, 0.0                    # exact zeros on the x faces
    Y[..., 0] += amount * (o[1] + Ly - X[..., 1]) * s
    return Y


def jitter(X: np.ndarray, amplitude: float, seed: int = 0) -> np.ndarray:
    """A box's interior vertices moved at random, independently per vertex and coordinate:

        x_a += amplitude h_a U(-1, 1),   h_a = the shorter of the vertex's two edges along a,

    zero on every face (walls stay flat, periodic faces match) and along a direction one cell
    thick (2.5D: both vertex layers move alike). Non-smooth cells: the mesh converges to no
    smooth map, so a scheme's order is not expected to survive it, its free-stream and
    equilibrium properties are. Deterministic for a given ``seed`` (every MPI rank builds the
    same mesh). ``amplitude`` < 1/4 cannot tangle a box.

    Args:
        X: box vertices (nx+1, ny+1[, nz+1], d) (not modified).
        amplitude: displacement over the local cell width; 0 returns ``X``.
        seed: of numpy's default generator.

    Returns:
        the moved vertex array, same shape.
    """
    if amplitude == 0.0:
        return X
    d = X.shape[-1]
    shape = X.shape[:-1]
    thick = np.asarray(shape) > 2
    rng = np.random.default_rng(seed)
    flat = tuple(n if t else 1 for n, t in zip(shape, thick, strict=True))
    r = rng.uniform(-1.0, 1.0, (*flat, d))
    Y = X.copy()
    inner = _interior(shape, thick)
    for a in range(d):
        if not thick[a]:
            continue
        e = np.diff(X[..., a], axis=a)
        sl = [slice(None)] * d
        pad = np.concatenate([np.take(e, [0], axis=a), e, np.take(e, [-1], axis=a)], axis=a)
        sl[a] = slice(0, -1)
        lo = pad[tuple(sl)]
        sl[a] = slice(1, None)
        hi = pad[tuple(sl)]
        h = np.minimum(np.abs(lo), np.abs(hi))
        Y[..., a] += amplitude * h * np.broadcast_to(r[..., a], shape) * inner
    return Y


def _interior(shape, thick) -> np.ndarray:
    """1 at vertices off every face of the directions more than one cell thick, else 0."""
    w = np.ones(shape)
    for a, t in enumerate(thick):
        if t:
            idx = [slice(None)] * len(shape)
            for end in (0, -1):
                idx[a] = end
                w[tuple(idx)] = 0.0
    return w


def perturbed(X: np.ndarray, m) -> np.ndarray:
    """A box's vertices with the scene's ``mesh.skew``, ``mesh.distortion`` and
    ``mesh.jitter`` applied, in that order (``m``: the ``[mesh]`` table, as attributes or a
    dict)."""
    get = m.get if isinstance(m, dict) else lambda k: getattr(m, k)
    X = skew(X, get("skew") or 0.0, get("size"), get("origin"))
    X = distort(X, get("distortion") or 0.0, get("size"), get("cells"), get("origin"),
                get("periodic"))
    return jitter(X, get("jitter") or 0.0)


def corner_jacobians(X: np.ndarray) -> np.ndarray:
    """Determinants of the edge vectors at every cell corner, shape (n_cells, 2^d): all
    positive for an untangled mesh."""
    d = X.shape[-1]
    cells = tuple(int(n) - 1 for n in X.shape[:-1])
    xc = X.reshape(-1, d)[_cell_vertex_ids(cells)]           # (n, 2^d, d)
    offs = _offsets(d)
    dets = []
    for v, o in enumerate(offs):
        edges = []
        for a in range(d):  # the edge from v along direction a, oriented to +a
            w = v ^ (1 << a)
            sign = 1.0 if o[a] == 0 else -1.0
            edges.append(sign * (xc[:, w] - xc[:, v]))
        dets.append(np.linalg.det(np.stack(edges, axis=-1)))
    return np.stack(dets, axis=1)


def max_skew_degrees(X: np.ndarray) -> float:
    """Largest deviation from 90 degrees of the angle between two edges at a cell corner."""
    d = X.shape[-1]
    cells = tuple(int(n) - 1 for n in X.shape[:-1])
    xc = X.reshape(-1, d)[_cell_vertex_ids(cells)]
    worst = 0.0
    for v in range(2**d):
        edges = [xc[:, v ^ (1 << a)] - xc[:, v] for a in range(d)]
        for a in range(d):
            for b in range(a + 1, d):
                c = np.sum(edges[a] * edges[b], axis=1) / (
                    np.linalg.norm(edges[a], axis=1) * np.linalg.norm(edges[b], axis=1))
                worst = max(worst, float(np.degrees(np.abs(np.arcsin(np.clip(c, -1, 1)))).max()))
    return worst


def _cell_vertex_ids(cells) -> np.ndarray:
    """Logical vertex ids of every cell in tensor order, (N, 2^d)."""
    d = len(cells)
    ijk = np.indices(cells).reshape(d, -1).T
    return _linear(ijk[:, None, :] + _offsets(d)[None], tuple(n + 1 for n in cells))


def vertices_from_scene(scene) -> np.ndarray:
    """The structured vertex array that a scene's ``[mesh]`` describes (rank-local, no MPI)."""
    m = scene.mesh
    if m.kind == "box":
        X = box_vertices(m.cells, m.size, m.origin, m.grading, m.grading_ratio,
                         m.grading_centre)
        return perturbed(X, m)
    from flipfem.geometry import gmshmesh, meshiomesh

    reader = meshiomesh if m.kind == "meshio" else gmshmesh
    return periodic_snapped(reader.read_structured(m.file, m.dim), m.periodic)


def periodic_snapped(X: np.ndarray, periodic) -> np.ndarray:
    """X with the max face of each periodic direction moved onto the min face plus the period
    (the faces' mean difference), direction by direction.

    A file mesh's faces match by a translation only to the accuracy of its writer (the
    scene accepts 1e-10 of the domain): curved_channel_16x8.msh's top wall lay up to 1.5e-11
    off its bottom wall + (0, H), and the discrete divergence of a uniform field, sum_c A_cv
    . B0, was then 1.0e-11 of its scale at the seam instead of round-off, which the projection
    turned into a 2e-11 non-uniform B at t = 0. Snapped, the cells on both sides of the seam
    are exact translates and D B0 is round-off."""
    X = np.array(X, dtype=np.float64)
    period = _period_vectors(X, periodic)
    for a in range(X.shape[-1]):
        if periodic[a]:
            hi = [slice(None)] * (X.ndim - 1)
            lo = list(hi)
            hi[a], lo[a] = X.shape[a] - 1, 0
            X[tuple(hi)] = X[tuple(lo)] + period[a]
    return X


# -- logical numbering helpers -----------------------------------------------------------------
def _offsets(d: int, values=(0, 1)) -> np.ndarray:
    """All offsets in ``values^d``, first direction fastest, shape (len(values)^d, d)."""
    return np.array([o[::-1] for o in itertools.product(values, repeat=d)], dtype=np.int64)


def _linear(ijk: np.ndarray, dims) -> np.ndarray:
    """C-order linear index of logical indices ``ijk`` (..., d) in a grid of shape ``dims``."""
    return np.ravel_multi_index(tuple(np.moveaxis(ijk, -1, 0)), dims)


@dataclass
class LogicalMesh:
    """A distributed logically rectangular mesh. Collective construction: see :func:`build`.

    Attributes:
        comm: the communicator.
        msh: the DOLFINx mesh (quadrilateral or hexahedral, ``GhostMode.none``).
        dim: d, 2 or 3.
        ncells: logical cell counts (nx, ny[, nz]).
        periodic: per direction.
        period: translation vectors, shape (d, d); row a is zero unless direction a is periodic.
        X: structured vertex array of the whole mesh, shape (nx+1, ny+1[, nz+1], d).
        num_owned: cells owned by this rank (local DOLFINx cells 0..num_owned-1).
        cell_logical: logical id of each owned cell, shape (num_owned,), int64.
        cell_ijk: logical index of each owned cell, shape (num_owned, d), int32.
        owner: rank owning each logical cell, shape (N,), int32 (replicated).
        halo_map: index map of the cell stencil halo: owned cells, then the ghost cells that the
            3^d stencils of owned cells reach on other ranks.
        halo_logical: logical id of every halo-space cell, shape (num_owned + num_halo,).
        local_of_logical: halo-space index of each logical cell, or -1, shape (N,), int32.
        neighbours: halo-space indices of the 3^d logical neighbours of each owned cell (-1
            behind a wall), shape (num_owned, 3^d), int32.
    """

    comm: MPI.Comm
    msh: dmesh.Mesh
    dim: int
    ncells: tuple[int, ...]
    periodic: tuple[bool, ...]
    period: np.ndarray
    X: np.ndarray
    num_owned: int
    cell_logical: np.ndarray
    cell_ijk: np.ndarray
    owner: np.ndarray
    halo_map: object  # a DOLFINx IndexMap (compat.index_map)
    halo_logical: np.ndarray
    local_of_logical: np.ndarray
    neighbours: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    # -- global structured tables (replicated; for the locate walk) ---------------------------
    @property
    def num_cells_global(self) -> int:
        return int(np.prod(self.ncells))

    @cached_property
    def vertex_coords(self) -> np.ndarray:
        """All logical vertices, shape (prod(n+1), d), C order."""
        return np.ascontiguousarray(self.X.reshape(-1, self.dim))

    @cached_property
    def global_cell_ijk(self) -> np.ndarray:
        """Logical index of every cell, shape (N, d), int32."""
        ijk = np.indices(self.ncells).reshape(self.dim, -1).T
        return np.ascontiguousarray(ijk, dtype=np.int32)

    @cached_property
    def global_cell_vertices(self) -> np.ndarray:
        """Logical vertex ids of every cell in tensor order, shape (N, 2^d), int32."""
        ijk = self.global_cell_ijk.astype(np.int64)
        vdims = tuple(n + 1 for n in self.ncells)
        ids = _linear(ijk[:, None, :] + _offsets(self.dim)[None], vdims)
        return ids.astype(np.int32)

    @cached_property
    def global_neighbours(self) -> np.ndarray:
        """Logical ids of the 3^d neighbours of every cell (-1 behind walls), (N, 3^d), int32."""
        return _neighbour_ids(self.global_cell_ijk, self.ncells, self.periodic).astype(np.int32)

    @cached_property
    def box_axes(self) -> tuple[np.ndarray, ...] | None:
        """The 1D coordinate maps of a box mesh, or None.

        A box mesh (``mesh.kind = "box"``, uniform or separably graded, or any mesh whose
        vertices happen to form such a lattice) has ``X[i, j(, k)] = (X^0_i, X^1_j(, X^2_k))``
        exactly, with increasing ``X^a`` and axis-aligned periods; then its cell maps separate
        per direction (see :func:`flipfem.geometry.locate.box_locate`). Detected from the vertex
        array.

        Returns:
            per direction a, float64 (n_a + 1,) vertex coordinates X^a; None if the mesh is
            not such a lattice.
        """
        d = self.dim
        axes = []
        for a in range(d):
            ax = self.X[(0,) * a + (slice(None),) + (0,) * (d - a - 1) + (a,)]
            shape = [1] * d
            shape[a] = -1
            if not (np.all(np.diff(ax) > 0)
                    and np.array_equal(self.X[..., a], np.broadcast_to(ax.reshape(shape),
                                                                      self.X.shape[:-1]))):
                return None
            axes.append(np.ascontiguousarray(ax))
        if np.any(self.period != np.diag(np.diag(self.period))):
            return None
        return tuple(axes)

    @cached_property
    def map_coefficients(self) -> np.ndarray:
        """Polynomial coefficients of the cell maps of every logical cell, (N, d 2^d) (see
        :func:`flipfem.geometry.locate.map_coefficients`; 64 B per cell in 2D, 192 B in 3D)."""
        from flipfem.geometry.locate import map_coefficients

        return map_coefficients(self.vertex_coords, self.global_cell_vertices)

    # -- local (owned) cell tables --------------------------------------------------------------
    @cached_property
    def wall_lo(self) -> np.ndarray:
        """Owned cells touching a wall on the low side of each direction, (num_owned, d)."""
        return (self.cell_ijk == 0) & ~np.asarray(self.periodic)[None]

    @cached_property
    def wall_hi(self) -> np.ndarray:
        """Owned cells touching a wall on the high side of each direction, (num_owned, d)."""
        n = np.asarray(self.ncells)[None]
        return (self.cell_ijk == n - 1) & ~np.asarray(self.periodic)[None]

    @cached_property
    def cell_vertices(self) -> np.ndarray:
        """Logical vertex ids of the owned cells, tensor order, shape (num_owned, 2^d), int32."""
        return self.global_cell_vertices[self.cell_logical]

    @cached_property
    def cell_volumes(self) -> np.ndarray:
        """Exact volumes of the halo-space cells (owned, then halo), shape (num_local,)."""
        from flipfem.geometry.natural import cell_volumes

        cv = self.global_cell_vertices[self.halo_logical]
        return cell_volumes(self.vertex_coords, cv)

    # -- function spaces and dofs ---------------------------------------------------------------
    @cached_property
    def Q1(self) -> fem.FunctionSpace:
        """Scalar vertex space (phi, and the scalar mass-matrix pattern)."""
        return compat.function_space(self.msh, "Lagrange", 1)

    @cached_property
    def DG0(self) -> fem.FunctionSpace:
        """Scalar cell space (density, pressure, internal energy)."""
        return compat.function_space(self.msh, "DG", 0)

    def halo_vector(self, m: int = 1):
        """A reusable DOLFINx vector on :attr:`halo_map` with ``m`` values per cell (one per
        ``m``, created on first use: creating a vector costs about as much as scattering it).
        Its contents are whatever the last user left: callers set what they read."""
        key = ("halo_vector", m)
        if key not in self._cache:
            self._cache[key] = compat.vector(self.halo_map, m)
        return self._cache[key]

    def vector_space(self, kind: str = "Q1", components: int | None = None):
        """Vector Q1 or DG0 space with ``components`` (default d) components."""
        family = {"Q1": ("Lagrange", 1), "DG0": ("DG", 0)}[kind]
        key = ("vec", kind, components)
        if key not in self._cache:
            self._cache[key] = compat.vector_function_space(self.msh, *family, dim=components)
        return self._cache[key]

    @cached_property
    def cell_dofs(self) -> np.ndarray:
        """Q1 dofs (local, owned+ghost) of every owned cell in tensor order, (num_owned, 2^d)."""
        nv = 2**self.dim
        return np.ascontiguousarray(compat.cell_dofs(self.Q1.dofmap, nv)[: self.num_owned])

    @cached_property
    def dof_logical(self) -> np.ndarray:
        """Logical vertex id of every local Q1 dof (owned + ghost), int64."""
        imap = self.Q1.dofmap.index_map
        out = np.full(imap.size_local + imap.num_ghosts, -1, dtype=np.int64)
        out[self.cell_dofs.ravel()] = self.cell_vertices.ravel()
        return out

    def complete_vertex_sums(self, f: fem.Function, bs: int = 1) -> np.ndarray:
        """Complete per-cell contributions accumulated in the local array of ``f`` (block size
        ``bs``): ghost sums to their owners, periodic slaves onto masters (and back), owners to
        ghosts. Returns ``f.x.array`` (collective)."""
        f.x.scatter_reverse(compat.ADD)
        self.periodic_fold.fold(f.x.array, bs)
        f.x.scatter_forward()
        return f.x.array

    @cached_property
    def periodic_fold(self) -> PeriodicFold:
        return PeriodicFold(self)

    @cached_property
    def wall_constraints(self) -> tuple[np.ndarray, np.ndarray]:
        """Owned Q1 dofs on walls and the projectors Q = sum_k n_k n_k^T onto their normals.

        A wall vertex may carry one normal (a face), two (an edge) or three (a corner),
        orthonormalised; zero normal velocity is the constraint Q u = 0. Normals come from the
        structured vertex array: on face a, n is orthogonal to the tangents dX/di_b, b != a.

        Returns:
            dofs (nw,) int32 and Q (nw, d, d).
        """
        n_owned = self.Q1.dofmap.index_map.size_local
        vdims = tuple(k + 1 for k in self.ncells)
        vijk = np.stack(np.unravel_index(self.dof_logical[:n_owned], vdims), axis=-1)
        Q = _normal_projectors(_wall_normals(self.X, vijk, self.ncells, self.periodic))
        dofs = np.flatnonzero(np.abs(Q).sum(axis=(1, 2)) > 0).astype(np.int32)
        return dofs, Q[dofs]


def _wall_normals(X: np.ndarray, vijk: np.ndarray, ncells, periodic) -> list[np.ndarray]:
    """Per direction a, the unit normals (n, d) of the a-walls at the vertices of logical index
    ``vijk`` (n, d), zero off those walls: orthogonal to the tangents dX/di_b, b != a."""
    d = X.shape[-1]
    normals = []
    for a in range(d):
        nrm = np.zeros((len(vijk), d))
        if not periodic[a]:
            on = (vijk[:, a] == 0) | (vijk[:, a] == ncells[a])
            tangents = [np.gradient(X, axis=b)[tuple(vijk[on].T)] for b in range(d) if b != a]
            if d == 2:
                t = tangents[0]
                nv = np.stack([-t[:, 1], t[:, 0]], axis=-1)
            else:
                nv = np.cross(tangents[0], tangents[1])
            nrm[on] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
        normals.append(nrm)
    return normals


def _normal_projectors(normals: list[np.ndarray]) -> np.ndarray:
    """Q = sum_k n_k n_k^T (n, d, d) of the normals orthonormalised in turn (Gram-Schmidt
    against those already taken; a normal parallel to them adds nothing)."""
    n, d = normals[0].shape
    Q = np.zeros((n, d, d))
    basis = []
    for nrm in normals:
        v = nrm.copy()
        for b in basis:
            v -= np.sum(v * b, axis=1, keepdims=True) * b
        length = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where(length > 1e-8, v / np.maximum(length, 1e-300), 0.0)
        basis.append(v)
        Q += v[:, :, None] * v[:, None, :]
    return Q


def _neighbour_ids(ijk: np.ndarray, ncells, periodic) -> np.ndarray:
    """Logical ids of the 3^d neighbours of cells ``ijk`` (n, d); -1 behind a wall."""
    d = len(ncells)
    n = np.asarray(ncells)
    nb = ijk[:, None, :].astype(np.int64) + _offsets(d, (-1, 0, 1))[None]
    per = np.asarray(periodic)
    nb = np.where(per, nb % n, nb)
    outside = np.any((nb < 0) | (nb >= n), axis=-1)
    ids = _linear(np.clip(nb, 0, n - 1), tuple(ncells))
    return np.where(outside, -1, ids)


def _period_vectors(X: np.ndarray, periodic) -> np.ndarray:
    d = X.shape[-1]
    period = np.zeros((d, d))
    for a in range(d):
        if periodic[a]:
            lo = np.take(X, 0, axis=a)
            hi = np.take(X, X.shape[a] - 1, axis=a)
            period[a] = (hi - lo).reshape(-1, d).mean(axis=0)
    return period


def build(X: np.ndarray, periodic=None, comm: MPI.Comm = MPI.COMM_WORLD) -> LogicalMesh:
    """Build the distributed mesh from a structured vertex array (collective).

    Args:
        X: vertex positions, shape (nx+1, ny+1[, nz+1], d); the same on every rank (only rank
            0's copy is used for the DOLFINx mesh; all ranks keep their own for the tables).
        periodic: per direction (default none). The two faces of a periodic direction must
            match by a translation (checked by the scene for gmsh meshes).
    """
    X = np.asarray(X, dtype=np.float64)
    d = X.shape[-1]
    if X.ndim != d + 1 or d not in (2, 3):
        raise ValueError(f"vertex array must have shape (nx+1, ny+1[, nz+1], d), got {X.shape}")
    ncells = tuple(int(s) - 1 for s in X.shape[:-1])
    periodic = tuple(bool(p) for p in (periodic or (False,) * d))
    msh, n_owned, cell_logical, cell_ijk = _dolfinx_mesh(X, ncells, comm)
    owner, dolfinx_index = _cell_owners(cell_logical, n_owned, ncells, comm)
    halo_map, halo_logical, local_of_logical, neighbours = _stencil_halo(
        cell_ijk, cell_logical, owner, dolfinx_index, ncells, periodic, n_owned, comm)
    return LogicalMesh(comm=comm, msh=msh, dim=d, ncells=ncells, periodic=periodic,
                       period=_period_vectors(X, periodic), X=X, num_owned=n_owned,
                       cell_logical=cell_logical, cell_ijk=cell_ijk, owner=owner,
                       halo_map=halo_map, halo_logical=halo_logical,
                       local_of_logical=local_of_logical,
                       neighbours=np.ascontiguousarray(neighbours, dtype=np.int32))


def _dolfinx_mesh(X: np.ndarray, ncells, comm: MPI.Comm):
    """The DOLFINx mesh of the vertex array (rank 0's copy, partitioned by DOLFINx), with the
    owned cells' count, logical ids and logical indices (i, j(, k)); checks that DOLFINx kept
    each cell's vertices in tensor order (collective)."""
    d = X.shape[-1]
    vdims = tuple(n + 1 for n in ncells)
    cell_kind = {2: dmesh.CellType.quadrilateral, 3: dmesh.CellType.hexahedron}[d]
    if comm.rank == 0:
        ijk = np.indices(ncells).reshape(d, -1).T
        cells = _linear(ijk[:, None, :] + _offsets(d)[None], vdims)
        pts = X.reshape(-1, d)
    else:
        cells, pts = np.empty((0, 2**d), np.int64), np.empty((0, d))
    msh = compat.create_mesh(comm, cells, pts, cell_kind.name)

    tdim = msh.topology.dim
    cmap = msh.topology.index_map(tdim)
    n_owned = cmap.size_local
    cell_logical = compat.original_cell_index(msh)[:n_owned]
    cell_ijk = np.stack(np.unravel_index(cell_logical, ncells), axis=-1).astype(np.int32)

    # DOLFINx keeps the input vertex order of a cell: check it (tensor order is assumed below)
    inode = np.asarray(msh.geometry.input_global_indices, dtype=np.int64)
    gdm = compat.geometry_dofs(msh, 2**d)[:n_owned]
    expect = _linear(cell_ijk[:, None, :].astype(np.int64) + _offsets(d)[None], vdims)
    if not np.array_equal(inode[gdm], expect):
        raise RuntimeError("DOLFINx reordered the vertices of a cell: tensor order lost")
    return msh, n_owned, cell_logical, cell_ijk


def _cell_owners(cell_logical: np.ndarray, n_owned: int, ncells, comm: MPI.Comm):
    """The owning rank and the global (DOLFINx) index of every logical cell, replicated
    (collective)."""
    N = int(np.prod(ncells))
    counts = comm.allgather(n_owned)
    all_logical = np.empty(N, dtype=np.int64)
    comm.Allgatherv(cell_logical, [all_logical, counts])
    ranks = np.repeat(np.arange(comm.size, dtype=np.int32), counts)
    global_index = np.arange(N, dtype=np.int64)          # DOLFINx owned ranges are contiguous
    owner = np.empty(N, dtype=np.int32)
    owner[all_logical] = ranks
    dolfinx_index = np.empty(N, dtype=np.int64)
    dolfinx_index[all_logical] = global_index
    return owner, dolfinx_index


def _stencil_halo(cell_ijk, cell_logical, owner, dolfinx_index, ncells, periodic, n_owned,
                  comm: MPI.Comm):
    """The cell halo of the 3^d stencil: the neighbours of owned cells that other ranks own,
    as an index map, the local cells' logical ids (owned, then ghosts), the local index of
    every logical cell (-1 off this rank) and the owned cells' neighbours as local indices
    (-1 behind a wall)."""
    N = int(np.prod(ncells))
    nb_logical = _neighbour_ids(cell_ijk, ncells, periodic)
    reach = np.unique(nb_logical[nb_logical >= 0])
    ghosts = reach[owner[reach] != comm.rank]
    ghost_global = dolfinx_index[ghosts]
    order = np.argsort(ghost_global)
    ghosts, ghost_global = ghosts[order], ghost_global[order]
    halo_map = compat.index_map(comm, n_owned, ghost_global.astype(np.int64),
                                 owner[ghosts].astype(np.int32))
    halo_logical = np.concatenate([cell_logical, ghosts])
    local_of_logical = np.full(N, -1, dtype=np.int32)
    local_of_logical[halo_logical] = np.arange(halo_logical.size, dtype=np.int32)
    neighbours = np.where(nb_logical >= 0, local_of_logical[np.maximum(nb_logical, 0)], -1)
    return halo_map, halo_logical, local_of_logical, neighbours


def from_scene(scene, comm: MPI.Comm = MPI.COMM_WORLD) -> LogicalMesh:
    """Build the mesh a validated scene describes (collective)."""
    return build(vertices_from_scene(scene), scene.mesh.periodic, comm)


# -- periodic vertex map -------------------------------------------------------------------------
class PeriodicFold:
    """Periodic identification of Q1 vertex dofs: slave (on a max face) -> master (wrapped to 0).

    DOLFINx 0.5 has no periodic spaces, so vertex sums (P2G deposits, residuals) are made on the
    non-periodic Q1 space and folded: :meth:`fold` adds every slave's value to its master (on
    whatever rank owns it) and then copies the master value back to the slaves, so that slave
    and master hold the same, complete sum. Corner slaves map straight to the fully wrapped
    master, never through a chain.

    Attributes:
        slaves: local (owned) Q1 dofs that are slaves, shape (ns,), int32.
        masters_global: global Q1 dof index of each slave's master, shape (ns,), int64.
    """

    def __init__(self, lm: LogicalMesh):
        V = lm.Q1
        imap = V.dofmap.index_map
        n_owned = imap.size_local
        vdims = tuple(n + 1 for n in lm.ncells)
        lv = lm.dof_logical[:n_owned]
        vijk = np.stack(np.unravel_index(lv, vdims), axis=-1)
        per = np.asarray(lm.periodic)
        is_slave = np.any(per & (vijk == np.asarray(lm.ncells)), axis=-1)
        master_ijk = np.where(per & (vijk == np.asarray(lm.ncells)), 0, vijk)
        master_lv = _linear(master_ijk, vdims)

        # global dof index and owner of every logical vertex (replicated lookup)
        from flipfem.geometry.numbering import vertex_numbering

        comm = lm.comm
        gdof, downer = vertex_numbering(lm)

        self.slaves = np.flatnonzero(is_slave).astype(np.int32)
        self.masters_global = gdof[master_lv[is_slave]]
        self.n_owned = n_owned
        start = imap.local_range[0]
        local = (self.masters_global >= start) & (self.masters_global < start + n_owned)
        remote, first = np.unique(self.masters_global[~local], return_index=True)
        remote_owner = downer[master_lv[is_slave][~local][first]]
        self.fold_map = compat.index_map(comm, n_owned, remote, remote_owner)
        self.master_index = np.where(local, self.masters_global - start,
                                     n_owned + np.searchsorted(remote, self.masters_global))
        self.master_index = self.master_index.astype(np.int32)
        self.active = comm.allreduce(self.slaves.size, op=MPI.SUM) > 0
        self._vectors = {}

    def _vector(self, bs: int):
        """The work vector on :attr:`fold_map` of block size ``bs`` (created once: creating
        one costs more than the fold itself)."""
        if bs not in self._vectors:
            self._vectors[bs] = compat.vector(self.fold_map, bs)
        return self._vectors[bs]

    def fold(self, values: np.ndarray, bs: int = 1) -> None:
        """Fold owned slave sums onto masters and copy back, in place (collective).

        Args:
            values: owned entries of a Q1 array with block size ``bs`` (at least
                ``n_owned * bs`` entries; the reverse scatter of ghost contributions must have
                been done before). Ghost entries are not touched: forward-scatter afterwards.
        """
        if not self.active:
            return
        v = values[: self.n_owned * bs].reshape(-1, bs)
        w = self._vector(bs)
        wa = w.array.reshape(-1, bs)
        # wa = 0, then wa[master_index] += v[slaves] in order (= np.add.at, bit for bit)
        vs = v[self.slaves]
        for j in range(bs):
            wa[:, j] = np.bincount(self.master_index, weights=vs[:, j], minlength=wa.shape[0])
        w.scatter_reverse(compat.ADD)
        v[: self.n_owned] += wa[: self.n_owned]
        wa[: self.n_owned] = v[: self.n_owned]
        w.scatter_forward()
        v[self.slaves] = wa[self.master_index]

    def master_values(self, values: np.ndarray, bs: int = 1) -> np.ndarray:
        """Values of the masters of the owned slaves, shape (ns, bs) (collective).

        Args:
            values: owned entries (at least ``n_owned * bs``) of a Q1 array.
        """
        v = values[: self.n_owned * bs].reshape(-1, bs)
        w = self._vector(bs)
        wa = w.array.reshape(-1, bs)
        wa[: self.n_owned] = v[: self.n_owned]
        w.scatter_forward()
        return wa[self.master_index].copy()
