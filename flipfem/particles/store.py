"""The particle store: struct of numpy arrays, seeding in natural coordinates.

Each particle p carries its position x_p, the local index c_p of the owned cell that holds it,
its natural coordinates xi_p in [0, 1]^d in that cell, mass m_p, velocity u_p, specific internal
energy e_p, (magnetic scenes) magnetic moment mu_p = B V_p, and its id: a global int64 that
stays with it from its creation to its removal, whatever the number of MPI ranks. Seeding
gives the particles of logical cell g the ids g * N + k, k = 0..N-1 the index in the cell's
lattice (:func:`seeded_ids`); particles made later (particle-number control) take the next
free ids, numbered in logical cell order (:func:`number_new`). Removing particles is
compaction (:meth:`ParticleStore.keep`), never a NaN marker.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from numba import njit

#: Per-particle arrays every store has, with their trailing shape ("d": mesh dimension).
CORE_FIELDS = {"x": "d", "cell": None, "xi": "d", "mass": None, "velocity": "d",
               "energy": None, "id": None}
#: the id of a particle that has none (a store built without ids)
NO_ID = -1


@dataclass
class ParticleStore:
    """Particles of this rank (struct of arrays; axis 0 is the particle).

    Attributes:
        x: positions, shape (n, d).
        cell: local index of the owned cell holding each particle, shape (n,), int32.
        xi: natural coordinates in that cell, shape (n, d).
        mass: shape (n,).
        velocity: shape (n, d).
        energy: specific internal energy, shape (n,).
        id: global particle ids, shape (n,), int64 (:data:`NO_ID` for each particle when the
            store is built without them).
        extra: further named per-particle arrays (e.g. ``"moment"`` (n, 3)).
        next_id: the first id not given yet, the same on every rank (-1: unknown, then
            taken as the largest id held plus one when ids are next given).
    """

    x: np.ndarray
    cell: np.ndarray
    xi: np.ndarray
    mass: np.ndarray
    velocity: np.ndarray
    energy: np.ndarray
    id: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    next_id: int = -1

    def __post_init__(self) -> None:
        if self.id is None:
            self.id = np.full(self.mass.shape[0], NO_ID, dtype=np.int64)
        elif self.id.dtype != np.int64:
            self.id = np.asarray(self.id, dtype=np.int64)

    def __len__(self) -> int:
        return self.mass.shape[0]

    def arrays(self) -> dict[str, np.ndarray]:
        """All per-particle arrays by name."""
        return {k: getattr(self, k) for k in CORE_FIELDS} | self.extra

    def keep(self, mask: np.ndarray) -> None:
        """Compact the store to the particles where ``mask`` (bool (n,) or indices) holds."""
        for k in CORE_FIELDS:
            setattr(self, k, np.ascontiguousarray(getattr(self, k)[mask]))
        self.extra = {k: np.ascontiguousarray(v[mask]) for k, v in self.extra.items()}

    def append(self, arrays: dict[str, np.ndarray]) -> None:
        """Add particles given as name -> array (the same names as :meth:`arrays`)."""
        if set(arrays) != set(self.arrays()):
            raise KeyError(f"particle fields differ: {sorted(arrays)} vs {sorted(self.arrays())}")
        for k in CORE_FIELDS:
            setattr(self, k, np.concatenate([getattr(self, k), arrays[k]]))
        self.extra = {k: np.concatenate([v, arrays[k]]) for k, v in self.extra.items()}

    def exchange(self, holes: np.ndarray, arrays: dict[str, np.ndarray]) -> None:
        """Remove the particles at ``holes`` (ascending indices) and add ``arrays``, in place.

        The incoming particles fill the holes first; holes left over are filled with the last
        particles (the order of a few particles changes), incoming ones left over go to the
        end. The work is proportional to the particles exchanged, not to the store: the
        migration of a parallel step moves ~1 % of the particles, while :meth:`keep` +
        :meth:`append` copy every field twice (6-7 ms per relocation at 262,144 2D particles,
        measured; two relocations a step). A store array that must grow is reallocated with
        10 % headroom that later exchanges reuse (the arrays are then prefix views of it).
        The store's arrays are written in place: an array shared with another store changes
        with it.
        """
        if set(arrays) != set(self.arrays()):
            raise KeyError(f"particle fields differ: {sorted(arrays)} vs {sorted(self.arrays())}")
        holes = np.asarray(holes, dtype=np.intp)
        n, h = len(self), holes.size
        k = next(iter(arrays.values())).shape[0] if arrays else 0
        m = n - h + k
        fill = min(h, k)
        if h > k:  # the leftover holes below the new end take the last particles
            rest = holes[k:]
            dst = rest[rest < m]
            src = np.setdiff1d(np.arange(m, n), rest[rest >= m], assume_unique=True)
        for name, a in self.arrays().items():
            new = arrays[name]
            if not (a.flags.writeable and a.flags.c_contiguous):
                a = np.ascontiguousarray(a).copy()
            a[holes[:fill]] = new[:fill]
            if h > k:
                a[dst] = a[src]
                a = a[:m]
            elif k > h:
                a = self._grown(name, a, m)
                a[n:] = new[fill:]
            self._set(name, a)

    def _grown(self, name: str, a: np.ndarray, m: int) -> np.ndarray:
        """``a`` (n rows) extended to m rows: a prefix view of this store's own spare buffer
        when it has room, else a fresh buffer with 10 % headroom (the first n rows copied)."""
        spare = self.__dict__.setdefault("_spare", {})
        b = spare.get(name)
        if (b is not None and a.base is b and a.ctypes.data == b.ctypes.data
                and b.shape[0] >= m):
            return b[:m]
        b = np.empty((m + m // 10 + 16, *a.shape[1:]), a.dtype)
        b[: a.shape[0]] = a
        spare[name] = b
        return b[:m]

    def _set(self, name: str, a: np.ndarray) -> None:
        if name in CORE_FIELDS:
            setattr(self, name, a)
        else:
            self.extra[name] = a


def lattice(per_cell, seeding: str = "regular", seed: int = 0) -> np.ndarray:
    """Natural coordinates of the particles of one cell, shape (prod(per_cell), d).

    ``"regular"``: the cell-centred lattice xi = (idx + 1/2) / n per direction (quiet start).
    ``"quasi_random"``: a Halton sequence (bases 2, 3, 5) started at index ``seed``.
    """
    d = len(per_cell)
    if seeding == "regular":
        axes = [(np.arange(n) + 0.5) / n for n in per_cell]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    if seeding == "quasi_random":
        n = int(np.prod(per_cell))
        idx = np.arange(seed + 1, seed + n + 1)
        return np.stack([_radical_inverse(idx, b) for b in (2, 3, 5)[:d]], axis=-1)
    raise ValueError(f"unknown seeding {seeding!r}")


def _radical_inverse(i: np.ndarray, base: int) -> np.ndarray:
    out = np.zeros(i.shape)
    f = 1.0 / base
    i = i.copy()
    while np.any(i > 0):
        out += f * (i % base)
        i //= base
        f /= base
    return out


def place(lm, per_cell, seeding: str = "regular", start: int = 0):
    """Positions of a fresh seeding of every owned cell.

    Returns:
        cells (n,) int32, xi (n, d), x (n, d), and the particle volumes |J(xi_p)| / N_c
        (n,): the natural-coordinate midpoint rule of the cell volume.
    """
    from flipfem.geometry import natural

    xi_cell = lattice(per_cell, seeding, start)
    nper = xi_cell.shape[0]
    cells = np.repeat(np.arange(lm.num_owned, dtype=np.int32), nper)
    xi = np.tile(xi_cell, (lm.num_owned, 1))
    cv = lm.cell_vertices
    x = natural.push_forward(lm.vertex_coords, cv, cells, xi)
    detj = np.abs(np.linalg.det(natural.jacobian(lm.vertex_coords, cv, cells, xi)))
    return cells, xi, x, detj / nper


# -- particle ids ----------------------------------------------------------------------------
def seeded_ids(lm, nper: int) -> np.ndarray:
    """The ids of a fresh seeding in :func:`place`'s order (``nper`` particles in every owned
    cell): id = g * nper + k, g the cell's logical id and k the particle's index in the cell's
    lattice; the ids of the whole mesh are 0 .. num_cells_global * nper - 1, on any number of
    ranks."""
    first = np.asarray(lm.cell_logical, dtype=np.int64) * nper
    return (np.repeat(first, nper) + np.tile(np.arange(nper, dtype=np.int64), lm.num_owned))


def first_free_id(comm, store: ParticleStore) -> int:
    """``store.next_id``, or where it is unknown (-1) the largest id on any rank plus one
    (collective)."""
    if store.next_id >= 0:
        return int(store.next_id)
    local = int(store.id.max()) if len(store) else NO_ID
    return int(comm.allreduce(local, op=MPI.MAX)) + 1


def number_new(comm, logical: np.ndarray, start: int) -> tuple[np.ndarray, int]:
    """New ids for particles given by their logical cells (collective; every cell owned by one
    rank): the cells' particles are numbered from ``start`` in the order of the logical cell
    ids and, within a cell, in their order in ``logical``. The ids do not depend on the number
    of ranks or on the order of the cells on a rank. One collective: an all-gather of the
    (cell, count) pairs of the cells that get particles.

    Returns:
        the ids (int64, the order of ``logical``) and the next free id (``start`` plus the
        number of particles numbered on all ranks).
    """
    logical = np.asarray(logical, dtype=np.int64)
    cells, counts = np.unique(logical, return_counts=True)
    pairs = comm.allgather(np.stack([cells, counts]))
    allc = np.concatenate([p[0] for p in pairs])
    alln = np.concatenate([p[1] for p in pairs])
    order = np.argsort(allc, kind="stable")
    offset = np.empty_like(alln)
    offset[order] = np.cumsum(alln[order]) - alln[order]    # exclusive sum in cell order
    mine = np.concatenate([np.full(len(p[0]), r, np.int64) for r, p in enumerate(pairs)])
    local_offset = offset[mine == comm.rank]                # this rank's cells, sorted
    by_cell = np.argsort(logical, kind="stable")            # stable: order within a cell kept
    rank_in_cell = np.arange(logical.size) - np.repeat(np.cumsum(counts) - counts, counts)
    ids = np.empty(logical.size, dtype=np.int64)
    ids[by_cell] = start + np.repeat(local_offset, counts) + rank_in_cell
    return ids, int(start + alln.sum())


# -- relocation ------------------------------------------------------------------------------
FOUND, LEFT_CELLS, FAILED = 0, 1, 2
METHODS = ("auto", "box", "track", "walk")


def _locator(lm, method: str):
    """The locate kernel of ``method``, ``fn(cells, xi, x, out=None, local=False)`` ->
    ``(cells, xi, x, status)`` with logical cell ids out (see walk_locate); the first-guess
    ``cells`` are logical ids, or owned local ids with ``local``; ``xi`` their natural
    coordinates (Newton's start for "track"), ``out`` arrays to write (may alias the inputs).

    ``"box"``: :func:`flipfem.geometry.locate.box_locate` (box meshes only); ``"track"``:
    :func:`flipfem.geometry.locate.track_locate`; ``"walk"``: the reference walk
    :func:`flipfem.geometry.natural.walk_locate` (Newton from the cell centre, ``xi`` unused);
    ``"auto"``: box where the mesh is a box lattice (:attr:`LogicalMesh.box_axes`), else track.
    """
    from flipfem.geometry import locate, natural

    if method not in METHODS:
        raise ValueError(f"unknown locate method {method!r}; allowed: {', '.join(METHODS)}")
    if method == "auto":
        method = "box" if lm.box_axes is not None else "track"
    if method == "box" and lm.box_axes is None:
        raise ValueError("locate method 'box' needs a box mesh (lm.box_axes is None)")
    key = "cell_logical_int32"
    if key not in lm._cache:
        lm._cache[key] = np.ascontiguousarray(lm.cell_logical, dtype=np.int32)
    logical = lm._cache[key]

    def find(cells, xi, x, out=None, local=False):
        if method == "box":
            return locate.box_locate(lm.box_axes, lm.periodic, lm.period, cells, x,
                                     cell_ijk=lm.cell_ijk if local else None, out=out)
        args = (lm.vertex_coords, lm.global_cell_vertices, lm.global_neighbours,
                lm.global_cell_ijk, np.asarray(lm.ncells, dtype=np.int64), lm.period)
        if method == "track":
            return locate.track_locate(*args, cells, xi, x, coefficients=lm.map_coefficients,
                                       logical=logical if local else None, out=out)
        res = natural.walk_locate(*args, np.take(logical, cells) if local else cells, x)
        if out is None:
            return res
        for o, r in zip(out, res, strict=True):
            o[...] = r
        return out

    return find


def _writable(arr, shape, dtype):
    """``arr`` if it can take a result of ``shape`` and ``dtype`` in place, else a new array."""
    ok = (arr.shape == shape and arr.dtype == dtype and arr.flags.c_contiguous
          and arr.flags.writeable)
    return arr if ok else np.empty(shape, dtype)


def relocate(lm, store: ParticleStore, x_new: np.ndarray, open_dirs=None,
             max_reflections: int = 4, method: str = "auto") -> dict[str, int]:
    """Move particles to ``x_new`` and find their cells again (collective).

    Each particle is located on the global logical grid starting from its old cell (the whole
    mesh's structured tables are replicated, so the search may cross rank boundaries): on a box
    mesh per direction from the 1D coordinate maps, else by a walk across logical neighbours
    with Newton started from the old natural coordinates (``method``: see :func:`_locator`; all
    give the same cells and natural coordinates to round-off). A particle that crosses a
    periodic face is wrapped; one that leaves through a wall is reflected (mirror image in the
    natural coordinates of the wall cell, velocity reflected about the face's tangent plane);
    one that leaves through an open face (``open_dirs[a]`` True) is removed and counted. The
    rare points the walk cannot place (a very long jump) are searched from the nearest cell
    centre. Particles whose new cell another rank owns are sent there with all their fields.
    The new cells, natural coordinates and positions are written into the store's arrays in
    place (``x_new`` may be ``store.x``; an array that held the old positions now holds the
    new ones), and so is the migration (:meth:`ParticleStore.exchange`): copy an array
    before relocating if its old values are needed.

    Returns:
        Global counts: ``left`` (through open faces), ``reflected``, ``migrated``, ``searched``.
    """
    from flipfem.geometry import natural

    d = lm.dim
    n = len(store)
    find = _locator(lm, method)
    # results in place of the old cells, xi, x (no fresh pages: ~1/3 of the time on a box)
    out = (_writable(store.cell, (n,), np.int32), _writable(store.xi, (n, d), np.float64),
           _writable(store.x, (n, d), np.float64), np.empty(n, np.int8))
    cells, xi, x, status = find(store.cell, store.xi, x_new, out=out, local=True)
    reflected = searched = 0
    open_dirs = np.zeros(d, bool) if open_dirs is None else np.asarray(open_dirs, bool)
    gone = np.zeros(len(x), bool)
    all_found = not status.any()  # FOUND == 0: the common case skips the checks below
    for _ in range(0 if all_found else max_reflections):
        todo = np.flatnonzero(status == LEFT_CELLS)
        if todo.size == 0:
            break
        c = cells[todo]
        xe, _ = natural.pull_back(lm.vertex_coords, lm.global_cell_vertices, c, x[todo])
        ijk = lm.global_cell_ijk[c]
        n = np.asarray(lm.ncells)
        lo = (ijk == 0) & (xe < 0.0)
        hi = (ijk == n - 1) & (xe > 1.0)
        out_open = np.any((lo | hi) & open_dirs, axis=1)
        gone[todo[out_open]] = True
        status[todo[out_open]] = FOUND
        keep = ~out_open
        todo, c, xe, lo, hi = todo[keep], c[keep], xe[keep], lo[keep], hi[keep]
        # reflect about the wall face: xi -> -xi (low) or 2 - xi (high)
        xr = np.where(lo, -xe, np.where(hi, 2.0 - xe, xe))
        face = np.clip(xe, 0.0, 1.0)
        J = natural.jacobian(lm.vertex_coords, lm.global_cell_vertices, c, face)
        Jinv_t = np.linalg.inv(J).transpose(0, 2, 1)          # columns: grad xi_a
        v = store.velocity[todo]
        for a in range(d):
            hit = lo[:, a] | hi[:, a]
            nrm = Jinv_t[hit, :, a]
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            v[hit] -= 2.0 * np.sum(v[hit] * nrm, axis=1, keepdims=True) * nrm
        store.velocity[todo] = v
        xw = natural.push_forward(lm.vertex_coords, lm.global_cell_vertices, c, xr)
        reflected += todo.size
        cells[todo], xi[todo], x[todo], status[todo] = find(c, np.clip(xr, 0.0, 1.0), xw)
    failed = np.empty(0, np.intp) if all_found else np.flatnonzero(status != FOUND)
    if failed.size:
        cells[failed], xi[failed], x[failed], status[failed] = _search(lm, x[failed])
        searched = failed.size
        if np.any(status[failed] != FOUND):
            bad = x[failed][status[failed] != FOUND][0]
            raise RuntimeError(f"particle at {bad} could not be located in the mesh")
    store.x, store.xi = x, xi
    store.cell = cells  # logical ids until the migration below
    if gone.any():
        store.keep(~gone)
    # the global counts travel with the migration's own count exchange (no extra reduction)
    local = np.array([gone.sum(), reflected, 0, searched], dtype=np.int64)
    counts = _migrate(lm, store, local)
    return dict(zip(("left", "reflected", "migrated", "searched"), map(int, counts),
                    strict=True))


def _search(lm, x):
    """Locate points from the nearest cell centre (fallback for long jumps)."""
    from scipy.spatial import cKDTree

    from flipfem.geometry import natural

    args = (lm.vertex_coords, lm.global_cell_vertices, lm.global_neighbours,
            lm.global_cell_ijk, np.asarray(lm.ncells, dtype=np.int64), lm.period)
    key = "centroid_tree"
    if key not in lm._cache:
        centres = lm.vertex_coords[lm.global_cell_vertices].mean(axis=1)
        lm._cache[key] = cKDTree(centres)
    _, start = lm._cache[key].query(x)
    return natural.walk_locate(*args, start.astype(np.int32), x)


def _migrate(lm, store: ParticleStore, tally: np.ndarray) -> np.ndarray:
    """Send the particles that leave this rank (``store.cell`` holding logical ids) to the
    ranks owning their cells; afterwards ``store.cell`` holds local owned indices.

    Two collectives whatever the number of fields: an all-to-all of the particle counts (which
    also carries ``tally``, this rank's int64 counters, to every rank) and one Alltoallv of the
    leaving particles, all their fields packed into one float64 record per particle (int32,
    int64 and float64 fields; a cell id and a particle id below 2^53 are exact in a float64).

    Args:
        tally: this rank's counters, shape (k,); entry 2 is overwritten by the number of
            particles that left this rank.

    Returns:
        ``tally`` summed over the ranks, shape (k,).
    """
    comm = lm.comm
    tally = np.array(tally, dtype=np.int64)
    if comm.size == 1:  # serial: this rank owns every cell
        tally[2] = 0
    else:
        counts = np.zeros(comm.size, dtype=np.int64)
        order = _leaving_by_rank(lm.owner, store.cell, comm.rank, counts)
        tally[2] = order.size
        msgs = comm.alltoall([[int(c), *tally.tolist()] for c in counts])
        recv_counts = np.array([m[0] for m in msgs], dtype=np.int64)
        total = np.sum([m[1:] for m in msgs], axis=0, dtype=np.int64)
        arrays = store.arrays()
        widths = {k: int(np.prod(a.shape[1:])) for k, a in arrays.items()}
        width = sum(widths.values())
        send = np.empty((order.size, width))
        col = 0
        for k, a in arrays.items():   # one record per leaving particle
            send[:, col:col + widths[k]] = a[order].reshape(order.size, widths[k])
            col += widths[k]
        recv = np.empty((int(recv_counts.sum()), width))
        comm.Alltoallv([send, counts * width], [recv, recv_counts * width])
        incoming, col = {}, 0
        for k, a in arrays.items():
            incoming[k] = np.ascontiguousarray(recv[:, col:col + widths[k]].reshape(
                -1, *a.shape[1:]), dtype=a.dtype)
            col += widths[k]
        store.exchange(np.sort(order), incoming)
        tally = total
    cells = _writable(store.cell, store.cell.shape, np.int32)
    if _to_local(lm.local_of_logical, store.cell, cells, lm.num_owned):
        raise RuntimeError("migration delivered a particle to a rank that does not own its cell")
    store.cell = cells
    return tally


@njit(cache=True)
def _leaving_by_rank(owner, logical, rank, counts):
    """Indices of the particles whose cell (``logical`` ids) another rank owns, grouped by
    that rank (ascending within a rank); ``counts[r]`` += how many go to rank r."""
    for p in range(logical.shape[0]):
        r = owner[logical[p]]
        if r != rank:
            counts[r] += 1
    start = np.zeros(counts.shape[0] + 1, np.int64)
    for r in range(counts.shape[0]):
        start[r + 1] = start[r] + counts[r]
    out = np.empty(start[-1], np.int64)
    for p in range(logical.shape[0]):
        r = owner[logical[p]]
        if r != rank:
            out[start[r]] = p
            start[r] += 1
    return out


@njit(cache=True)
def _to_local(local_of_logical, logical, out, num_owned):
    """out[p] = local_of_logical[logical[p]] (``out`` may be ``logical``); True if one is not
    an owned cell."""
    bad = False
    for p in range(logical.shape[0]):
        c = local_of_logical[logical[p]]
        bad |= c < 0 or c >= num_owned
        out[p] = c
    return bad
