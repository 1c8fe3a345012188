"""Halo exchanges of the residual evaluation, fused: one forward and one reverse exchange for
the vertex fields (ghost vertices and periodic masters together), two forward exchanges for the
grid-scale filter of the hourglass viscosity (a cell halo as deep as the filter's stencil).

Every Krylov iteration of the implicit step evaluates the residual once, and each exchange in
it is a point where the ranks wait for each other. Built from DOLFINx's own objects (their
ghost layouts are index maps, the exchanges ``scatter_forward`` / ``scatter_reverse`` of a
``la.Vector``), in place of

- the velocity: the periodic masters' forward exchange, then the Q1 ghosts' (2 exchanges);
  :class:`VertexHalo`: 1;
- the force: the Q1 ghosts' reverse exchange, the periodic fold's reverse and forward
  exchanges (3); :class:`VertexHalo`: 1 (a slave's own force is never used: its residual row
  is the constraint u_s - u_master);
- the hourglass filter L = 3 L1^2 - 2 L1^3 and its adjoint: one exchange per pass of L1 over
  the one-cell halo (6); :class:`DeepCellHalo`: the content q on a halo three face-hops deep,
  the passes of L1 on the cells 2, 1 and 0 hops from the owned ones computed redundantly, and
  the same for C L q and L^T (2). The repeated passes cost more than the exchanges saved when
  the ghost cells are many per owned cell (3D MHD 32^3 on 2 ranks: 0.38 per owned cell, the
  residual 20 % slower; KH 128^2: 0.09, 2-6 % faster): the residual uses it below
  :attr:`flipfem.grid.physics.fused.FusedResidual.deep_halo_max_redundant`.

The sums come in another order than through the separate exchanges: parallel residuals agree
with the serial ones to round-off, not bit for bit (serial runs do not use this module).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flipfem import compat
from flipfem.geometry.numbering import vertex_numbering


class VertexHalo:
    """Q1 ghosts and the masters of every local periodic slave on one index map (collective).

    Layout of :attr:`array` (rows of ``bs`` values): the owned dofs, the Q1 ghosts in the
    function space's order (so that the first ``n_local`` rows are a Q1 array's), then the
    masters no other layout holds here. Slaves are the local dofs (owned or ghost) on a
    periodic max face; ``master`` is the row of each one's master (never itself a slave).
    """

    def __init__(self, lm, bs: int):
        imap = lm.Q1.dofmap.index_map
        n_owned, g1 = imap.size_local, np.asarray(imap.ghosts, dtype=np.int64)
        self.n_owned, self.n_local = n_owned, n_owned + g1.size
        vdims = tuple(n + 1 for n in lm.ncells)
        lv = lm.dof_logical[: self.n_local]
        vijk = np.stack(np.unravel_index(lv, vdims), axis=-1)
        per, top = np.asarray(lm.periodic), np.asarray(lm.ncells)
        on_max = per & (vijk == top)
        is_slave = np.any(on_max, axis=-1)
        master_lv = np.ravel_multi_index(tuple(np.where(on_max, 0, vijk)[is_slave].T), vdims)
        gdof, downer = vertex_numbering(lm)
        mg = gdof[master_lv]
        start = imap.local_range[0]
        owned = (mg >= start) & (mg < start + n_owned)
        order = np.argsort(g1)
        pos = np.minimum(np.searchsorted(g1[order], mg), max(g1.size - 1, 0))
        in_g1 = (~owned & (g1[order][pos] == mg) if g1.size else np.zeros(mg.size, bool))
        extra = np.unique(mg[~owned & ~in_g1])
        master = np.where(owned, mg - start, 0)
        if g1.size:
            master = np.where(in_g1, n_owned + order[pos], master)
        rest = ~owned & ~in_g1
        master[rest] = self.n_local + np.searchsorted(extra, mg[rest])
        ghosts = np.concatenate([g1, extra])
        owners = np.concatenate([np.asarray(imap.owners, dtype=np.int32),
                                 _owner_of(gdof, downer, extra)])
        self.map = compat.index_map(lm.comm, n_owned, ghosts, owners)
        self.vec = compat.vector(self.map, bs)
        self.array = self.vec.array.reshape(-1, bs)
        self.slaves = np.flatnonzero(is_slave).astype(np.int32)
        self.master = master.astype(np.int32)

    def forward(self, ua: np.ndarray) -> None:
        """The owned rows of ``ua`` (n_local, bs) to its ghost rows, every slave (owned or
        ghost) set to its master: one forward exchange (collective)."""
        m = self.array
        _copy_rows(ua, m, 0, self.n_owned)
        self.vec.scatter_forward()
        _forward_rows(m, ua, self.n_owned, self.n_local, self.slaves, self.master)

    def reverse(self, fa: np.ndarray) -> None:
        """Complete per-rank partial sums ``fa`` (n_local, bs) on the owned rows: every slave's
        partial added to its master, the ghosts' to their owners; one reverse exchange
        (collective). Owned slave rows end at 0, ghost rows are left as they were."""
        m = self.array
        _fold_rows(fa, m, self.n_local, self.slaves, self.master)
        self.vec.scatter_reverse(compat.ADD)
        _copy_rows(m, fa, 0, self.n_owned)


def _owner_of(gdof: np.ndarray, downer: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Owning rank of the global dofs ``g`` (gdof: global index of each logical vertex)."""
    of_global = np.empty(gdof.size, dtype=np.int32)
    ok = gdof >= 0
    of_global[gdof[ok]] = downer[ok]
    return of_global[g]


@njit(cache=True)
def _copy_rows(src, dst, lo, hi):
    for k in range(lo, hi):
        for i in range(src.shape[1]):
            dst[k, i] = src[k, i]


@njit(cache=True)
def _forward_rows(m, ua, n_owned, n_local, slaves, master):
    """ua's ghost rows from m, then ua[s] = m[master[s]] for every slave s."""
    for k in range(n_owned, n_local):
        for i in range(m.shape[1]):
            ua[k, i] = m[k, i]
    for a in range(slaves.size):
        s, g = slaves[a], master[a]
        for i in range(m.shape[1]):
            ua[s, i] = m[g, i]


@njit(cache=True)
def _fold_rows(fa, m, n_local, slaves, master):
    """m[:n_local] = fa, the extra master rows 0, then every slave's row added to its master's
    and zeroed (in slave order)."""
    bs = m.shape[1]
    for k in range(n_local):
        for i in range(bs):
            m[k, i] = fa[k, i]
    for k in range(n_local, m.shape[0]):
        for i in range(bs):
            m[k, i] = 0.0
    for a in range(slaves.size):
        s, g = slaves[a], master[a]
        for i in range(bs):
            m[g, i] += m[s, i]
            m[s, i] = 0.0


class DeepCellHalo:
    """The cells within ``depth`` face hops of the owned ones, on one index map (collective).

    Layout of a cell array on it: the owned cells (local order), then the ghost cells one hop
    away, two hops, ... (each ring sorted by global index), so that the cells within k hops
    are the first :attr:`rows` [k] rows. :attr:`faces` holds the face neighbours (rows of this
    layout, -1 behind walls) of the cells within ``depth - 1`` hops, :attr:`count` the number
    of existing face neighbours of every cell of the layout (:attr:`half_inv`: 1 / (2 count)):
    what the filter's passes in gather form need (:func:`flipfem.grid.physics.fused._pass_L`,
    ``_pass_LT``).
    """

    def __init__(self, lm, depth: int, m: int):
        comm = lm.comm
        d = lm.dim
        centre = (3**d - 1) // 2
        cols = [centre + s * 3**a for a in range(d) for s in (-1, 1)]
        nb_all = lm.global_neighbours[:, cols]                        # (N, 2d) logical ids
        N = nb_all.shape[0]
        n = lm.num_owned
        seen = np.zeros(N, bool)
        ring = np.asarray(lm.cell_logical, dtype=np.int64)
        seen[ring] = True
        rings = []
        for _ in range(depth):
            nb = nb_all[ring].ravel()
            nb = np.unique(nb[nb >= 0])
            ring = nb[~seen[nb]]
            seen[ring] = True
            rings.append(ring)
        # the DOLFINx global index of every logical cell (owned ranges are contiguous)
        counts = comm.allgather(n)
        all_logical = np.empty(N, dtype=np.int64)
        comm.Allgatherv(np.asarray(lm.cell_logical, dtype=np.int64), [all_logical, counts])
        gidx = np.empty(N, dtype=np.int64)
        gidx[all_logical] = np.arange(N, dtype=np.int64)
        rings = [r[np.argsort(gidx[r])] for r in rings]
        ghosts = np.concatenate([np.empty(0, np.int64), *rings])
        self.map = compat.index_map(comm, n, gidx[ghosts], lm.owner[ghosts].astype(np.int32))
        layout = np.concatenate([np.asarray(lm.cell_logical, dtype=np.int64), ghosts])
        row_of = np.full(N, -1, dtype=np.int64)
        row_of[layout] = np.arange(layout.size)
        self.rows = np.cumsum([n] + [r.size for r in rings])           # cells within k hops
        inner = layout[: self.rows[depth - 1]]
        nbr = nb_all[inner]
        self.faces = np.ascontiguousarray(
            np.where(nbr >= 0, row_of[np.maximum(nbr, 0)], -1), dtype=np.int32)
        self.count = np.maximum((nb_all[layout] >= 0).sum(axis=1), 1).astype(np.float64)
        self.half_inv = 0.5 / self.count
        self.vec = compat.vector(self.map, m)
        self.array = self.vec.array.reshape(-1, m)
        self.depth = depth

    def forward(self) -> None:
        """The owned rows of :attr:`array` to the ghost rows (collective)."""
        self.vec.scatter_forward()
