"""Particle-grid transfer: P2G deposits, G2P gathers and the particle-weighted mass matrix.

Vertex (Q1) quantities use the trilinear weights S_v(xi_p) of the particle's cell; cell (DG0)
quantities use a cell-centred shape W_c(xi_p) over the 3^d logical neighbours (the quadratic
b-spline by default), see :mod:`flipfem.particles.shapes`:

    P2G vertex:   Q_v = sum_p q_p S_v(xi_p)
    P2G cell:     Q_c = sum_p q_p W_c(xi_p)
    mass matrix:  M_vw = sum_p m_p S_v(xi_p) S_w(xi_p)         (lumped: m_v = sum_w M_vw)
    G2P:          q_p = sum_v S_v(xi_p) Q_v,   q_p = sum_c W_c(xi_p) Q_c

In parallel a particle lives on the rank owning its cell; deposits land in owned and ghost
entries and are finished by a reverse scatter (add) — the Q1 dof index map for vertex sums, the
cell stencil halo of :class:`~flipfem.geometry.mesh.LogicalMesh` for cell sums — and periodic slave
vertices are folded onto their masters (never counted twice). Gathers read after a forward
scatter. The kernels are scalar numba loops over particles, the weights computed inline.
"""

from __future__ import annotations

import numpy as np
from dolfinx import fem
from numba import njit
from petsc4py import PETSc

from flipfem import compat
from flipfem.particles.shapes import _factor, get_shape

# -- kernels ---------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _lin(s, bit):
    return s if bit else 1.0 - s


# Each kernel is a body with the mesh dimension d and the number of value components m as
# arguments, inlined by the dispatcher below with literal d and m: the loops over vertices,
# directions and components then have constant trip counts, which LLVM unrolls (3-5x faster
# than the same loops with run-time bounds). The arithmetic, and its order, is the same for
# every (d, m), so the specialised and generic paths give bit-identical results.


@njit(cache=True, inline="always")
def _p2g_vertex_dm(cells, xi, q, cell_dofs, out, d, m):
    nv = 2**d
    for p in range(cells.shape[0]):
        c = cells[p]
        for v in range(nv):
            w = 1.0
            for a in range(d):
                w *= _lin(xi[p, a], (v >> a) & 1)
            dof = cell_dofs[c, v]
            for k in range(m):
                out[dof, k] += w * q[p, k]


@njit(cache=True)
def _p2g_vertex(cells, xi, q, cell_dofs, out):
    """out[dof, :] += q_p S_v(xi_p) over the 2^d vertex dofs of the particle's cell."""
    d, m = xi.shape[1], q.shape[1]
    if d == 2 and m == 1:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 2, 1)
    elif d == 2 and m == 2:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 2, 2)
    elif d == 2 and m == 3:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 2, 3)
    elif d == 3 and m == 1:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 3, 1)
    elif d == 3 and m == 2:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 3, 2)
    elif d == 3 and m == 3:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, 3, 3)
    else:
        _p2g_vertex_dm(cells, xi, q, cell_dofs, out, d, m)


@njit(cache=True, inline="always")
def _g2p_vertex_dm(cells, xi, f, cell_dofs, out, d, m):
    nv = 2**d
    for p in range(cells.shape[0]):
        c = cells[p]
        for k in range(m):
            out[p, k] = 0.0
        for v in range(nv):
            w = 1.0
            for a in range(d):
                w *= _lin(xi[p, a], (v >> a) & 1)
            dof = cell_dofs[c, v]
            for k in range(m):
                out[p, k] += w * f[dof, k]


@njit(cache=True, inline="always")
def _g2p_vertex_add_dm(cells, xi, f, cell_dofs, out, d, m):
    """out[p, :] += (sum_v S_v(xi_p) f[dof_v, :]), the sum formed as in _g2p_vertex_dm."""
    nv = 2**d
    row = np.empty(m)
    for p in range(cells.shape[0]):
        c = cells[p]
        for k in range(m):
            row[k] = 0.0
        for v in range(nv):
            w = 1.0
            for a in range(d):
                w *= _lin(xi[p, a], (v >> a) & 1)
            dof = cell_dofs[c, v]
            for k in range(m):
                row[k] += w * f[dof, k]
        for k in range(m):
            out[p, k] += row[k]


@njit(cache=True)
def _g2p_vertex_add(cells, xi, f, cell_dofs, out):
    """out[p, :] += sum_v S_v(xi_p) f[dof_v, :] (bit for bit out + the gather)."""
    d, m = xi.shape[1], f.shape[1]
    if d == 2 and m == 2:
        _g2p_vertex_add_dm(cells, xi, f, cell_dofs, out, 2, 2)
    elif d == 3 and m == 3:
        _g2p_vertex_add_dm(cells, xi, f, cell_dofs, out, 3, 3)
    else:
        _g2p_vertex_add_dm(cells, xi, f, cell_dofs, out, d, m)


@njit(cache=True)
def _g2p_vertex(cells, xi, f, cell_dofs, out):
    """out[p, :] = sum_v S_v(xi_p) f[dof_v, :]."""
    d, m = xi.shape[1], f.shape[1]
    if d == 2 and m == 1:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 2, 1)
    elif d == 2 and m == 2:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 2, 2)
    elif d == 2 and m == 3:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 2, 3)
    elif d == 3 and m == 1:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 3, 1)
    elif d == 3 and m == 2:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 3, 2)
    elif d == 3 and m == 3:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, 3, 3)
    else:
        _g2p_vertex_dm(cells, xi, f, cell_dofs, out, d, m)


@njit(cache=True, inline="always")
def _cell_factors(kind, s, lo, hi):
    """The three 1D cell-shape factors at s, folded onto the middle one at a wall."""
    f0 = _factor(kind, s, 0)
    f1 = _factor(kind, s, 1)
    f2 = _factor(kind, s, 2)
    if lo:
        f1 += f0
        f0 = 0.0
    if hi:
        f1 += f2
        f2 = 0.0
    return f0, f1, f2


# the 1D factors are tuples (registers), not a scratch array that the deposits might alias
@njit(cache=True, inline="always")
def _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, d, m, square=False):
    """out[nb, :] += q_p W_nb(xi_p) (``square``: q_p W_nb(xi_p)^2)."""
    n2 = 3 if d == 3 else 1
    for p in range(cells.shape[0]):
        c = cells[p]
        fx = _cell_factors(kind, xi[p, 0], wall_lo[c, 0], wall_hi[c, 0])
        fy = _cell_factors(kind, xi[p, 1], wall_lo[c, 1], wall_hi[c, 1])
        fz = _cell_factors(kind, xi[p, 2], wall_lo[c, 2], wall_hi[c, 2]) if d == 3 \
            else (1.0, 1.0, 1.0)
        for i2 in range(n2):
            for i1 in range(3):
                for i0 in range(3):
                    w = fx[i0] * fy[i1]
                    if d == 3:
                        w *= fz[i2]
                    if w != 0.0:
                        if square:
                            w *= w
                        nb = neighbours[c, i0 + 3 * i1 + 9 * i2]
                        for j in range(m):
                            out[nb, j] += w * q[p, j]


@njit(cache=True)
def _p2g_cell(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out):
    """out[nb, :] += q_p W_nb(xi_p) over the 3^d neighbours of the particle's cell."""
    d, m = xi.shape[1], q.shape[1]
    if d == 2 and m == 1:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 2, 1)
    elif d == 2 and m == 2:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 2, 2)
    elif d == 2 and m == 3:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 2, 3)
    elif d == 3 and m == 1:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 3, 1)
    elif d == 3 and m == 2:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 3, 2)
    elif d == 3 and m == 3:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, 3, 3)
    else:
        _p2g_cell_dm(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out, d, m)


@njit(cache=True)
def _p2g_cell_squared(kind, cells, xi, q, neighbours, wall_lo, wall_hi, out):
    """out[nb] += q_p W_nb(xi_p)^2 over the 3^d neighbours of the particle's cell."""
    q2, out2 = q.reshape((q.shape[0], 1)), out.reshape((out.shape[0], 1))
    if xi.shape[1] == 2:
        _p2g_cell_dm(kind, cells, xi, q2, neighbours, wall_lo, wall_hi, out2, 2, 1, True)
    else:
        _p2g_cell_dm(kind, cells, xi, q2, neighbours, wall_lo, wall_hi, out2, 3, 1, True)


@njit(cache=True, inline="always")
def _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, d, m):
    n2 = 3 if d == 3 else 1
    for p in range(cells.shape[0]):
        c = cells[p]
        fx = _cell_factors(kind, xi[p, 0], wall_lo[c, 0], wall_hi[c, 0])
        fy = _cell_factors(kind, xi[p, 1], wall_lo[c, 1], wall_hi[c, 1])
        fz = _cell_factors(kind, xi[p, 2], wall_lo[c, 2], wall_hi[c, 2]) if d == 3 \
            else (1.0, 1.0, 1.0)
        for j in range(m):
            out[p, j] = 0.0
        for i2 in range(n2):
            for i1 in range(3):
                for i0 in range(3):
                    w = fx[i0] * fy[i1]
                    if d == 3:
                        w *= fz[i2]
                    if w != 0.0:
                        nb = neighbours[c, i0 + 3 * i1 + 9 * i2]
                        for j in range(m):
                            out[p, j] += w * g[nb, j]


@njit(cache=True)
def _g2p_cell(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out):
    """out[p, :] = sum_nb W_nb(xi_p) g[nb, :]."""
    d, m = xi.shape[1], g.shape[1]
    if d == 2 and m == 1:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 2, 1)
    elif d == 2 and m == 2:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 2, 2)
    elif d == 2 and m == 3:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 2, 3)
    elif d == 3 and m == 1:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 3, 1)
    elif d == 3 and m == 2:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 3, 2)
    elif d == 3 and m == 3:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, 3, 3)
    else:
        _g2p_cell_dm(kind, cells, xi, g, neighbours, wall_lo, wall_hi, out, d, m)


@njit(cache=True, inline="always")
def _mass_elements_d(cells, xi, mass, ae, d):
    nv = 2**d
    s = np.empty(nv)
    for p in range(cells.shape[0]):
        c = cells[p]
        for v in range(nv):
            w = 1.0
            for a in range(d):
                w *= _lin(xi[p, a], (v >> a) & 1)
            s[v] = w
        mp = mass[p]
        for v in range(nv):
            mv = mp * s[v]
            for w2 in range(nv):
                ae[c, v, w2] += mv * s[w2]


@njit(cache=True)
def _mass_elements(cells, xi, mass, ae):
    """ae[c, v, w] += m_p S_v(xi_p) S_w(xi_p): the element matrices of the mass matrix."""
    d = xi.shape[1]
    if d == 2:
        _mass_elements_d(cells, xi, mass, ae, 2)
    elif d == 3:
        _mass_elements_d(cells, xi, mass, ae, 3)
    else:
        _mass_elements_d(cells, xi, mass, ae, d)


# -- helpers -------------------------------------------------------------------------------------
def _as2d(values: np.ndarray) -> np.ndarray:
    v = np.ascontiguousarray(values, dtype=np.float64)
    return v[:, None] if v.ndim == 1 else v


def _kind(shape: str) -> int:
    s = get_shape(shape)
    if s.centring != "cell":
        raise ValueError(f"shape {shape!r} is not cell-centred")
    return s.kind


# -- P2G -----------------------------------------------------------------------------------------
def p2g_vertex(lm, store, values: np.ndarray, out: fem.Function) -> fem.Function:
    """Deposit ``values`` (n,) or (n, m) onto the vertices: out_v = sum_p q_p S_v (collective).

    ``out`` is a Q1 function with block size m; on return its owned and ghost entries hold the
    complete sums, periodic slaves equal to their masters.
    """
    q = _as2d(values)
    bs = out.function_space.dofmap.index_map_bs
    if q.shape[1] != bs:
        raise ValueError(f"{q.shape[1]} components deposited into a space of block size {bs}")
    arr = out.x.array.reshape(-1, bs)
    arr[:] = 0.0
    _p2g_vertex(store.cell, store.xi, q, lm.cell_dofs, arr)
    lm.complete_vertex_sums(out, bs)
    return out


def p2g_cell(lm, store, values: np.ndarray, shape: str = "quadratic_bspline") -> np.ndarray:
    """Deposit ``values`` onto cells: Q_c = sum_p q_p W_c(xi_p) (collective).

    Returns:
        The sums on the owned cells, shape (num_owned, m) (m = 1 for scalar ``values``).
    """
    q = _as2d(values)
    m = q.shape[1]
    halo = lm.halo_vector(m)
    acc = halo.array.reshape(-1, m)
    acc[:] = 0.0
    _p2g_cell(_kind(shape), store.cell, store.xi, q, lm.neighbours, lm.wall_lo, lm.wall_hi, acc)
    halo.scatter_reverse(compat.ADD)
    return acc[: lm.num_owned].copy()


def p2g_cell_squared(lm, store, values: np.ndarray,
                     shape: str = "quadratic_bspline") -> np.ndarray:
    """Deposit with squared weights: Q_c = sum_p q_p W_c(xi_p)^2 (collective), the diagonal of
    the particle-weighted cell mass matrix for q_p = V_p. No (n, 3^d) temporaries (the
    weights, neighbour ids and masks of a vectorised version took ~800 B per particle in 3D).

    Args:
        values: (n,) one scalar per particle.

    Returns:
        The sums on the owned cells, shape (num_owned,).
    """
    halo = lm.halo_vector(1)
    acc = halo.array
    acc[:] = 0.0
    q = np.ascontiguousarray(values, dtype=np.float64)
    _p2g_cell_squared(_kind(shape), store.cell, store.xi, q, lm.neighbours, lm.wall_lo,
                      lm.wall_hi, acc)
    halo.scatter_reverse(compat.ADD)
    return acc[: lm.num_owned].copy()


# -- G2P -----------------------------------------------------------------------------------------
def g2p_vertex(lm, store, f: fem.Function) -> np.ndarray:
    """Gather a Q1 function at the particles: q_p = sum_v S_v(xi_p) f_v, shape (n, bs).

    The ghost entries of ``f`` must be current (forward-scattered).
    """
    bs = f.function_space.dofmap.index_map_bs
    out = np.empty((len(store), bs))
    _g2p_vertex(store.cell, store.xi, f.x.array.reshape(-1, bs), lm.cell_dofs, out)
    return out


def g2p_vertex_add(lm, store, f: fem.Function, out: np.ndarray) -> None:
    """out += :func:`g2p_vertex` (store, f), in place, bit for bit, without the (n, bs)
    gather (``out``: (n, bs) float64, C-contiguous, e.g. the particles' velocities)."""
    bs = f.function_space.dofmap.index_map_bs
    _g2p_vertex_add(store.cell, store.xi, f.x.array.reshape(-1, bs), lm.cell_dofs, out)


def g2p_cell(lm, store, cell_values: np.ndarray, shape: str = "quadratic_bspline") -> np.ndarray:
    """Gather owned-cell values at the particles: q_p = sum_c W_c(xi_p) Q_c (collective).

    Args:
        cell_values: (num_owned,) or (num_owned, m); the halo values come by a forward scatter.

    Returns:
        (n, m) values at the particles.
    """
    g = _as2d(cell_values)
    m = g.shape[1]
    halo = lm.halo_vector(m)
    arr = halo.array.reshape(-1, m)
    arr[: lm.num_owned] = g
    halo.scatter_forward()
    out = np.empty((len(store), m))
    _g2p_cell(_kind(shape), store.cell, store.xi, arr, lm.neighbours, lm.wall_lo, lm.wall_hi, out)
    return out


def halo_cell_values(lm, cell_values: np.ndarray) -> np.ndarray:
    """Owned-cell values with their halo, (num_local, m): what the cell-shape gathers read
    (collective: a forward scatter). The array is the mesh's reusable halo vector's."""
    g = _as2d(cell_values)
    m = g.shape[1]
    halo = lm.halo_vector(m)
    arr = halo.array.reshape(-1, m)
    arr[: lm.num_owned] = g
    halo.scatter_forward()
    return arr


@njit(cache=True, inline="always")
def gather_cell_row(kind, cells, xi, g, neighbours, wall_lo, wall_hi, p, row):
    """row = sum_nb W_nb(xi_p) g[nb, :] for particle p (the loop of :func:`_g2p_cell_dm`,
    the same arithmetic): for kernels that use a particle's gathered values at once instead
    of an (n, m) gather."""
    d, m = xi.shape[1], g.shape[1]
    n2 = 3 if d == 3 else 1
    c = cells[p]
    fx = _cell_factors(kind, xi[p, 0], wall_lo[c, 0], wall_hi[c, 0])
    fy = _cell_factors(kind, xi[p, 1], wall_lo[c, 1], wall_hi[c, 1])
    fz = _cell_factors(kind, xi[p, 2], wall_lo[c, 2], wall_hi[c, 2]) if d == 3 \
        else (1.0, 1.0, 1.0)
    for j in range(m):
        row[j] = 0.0
    for i2 in range(n2):
        for i1 in range(3):
            for i0 in range(3):
                w = fx[i0] * fy[i1]
                if d == 3:
                    w *= fz[i2]
                if w != 0.0:
                    nb = neighbours[c, i0 + 3 * i1 + 9 * i2]
                    for j in range(m):
                        row[j] += w * g[nb, j]


# -- mass matrix ---------------------------------------------------------------------------------
def element_mass_matrices(lm, store) -> np.ndarray:
    """sum over the particles of each owned cell of m_p S S^T, shape (num_owned, 2^d, 2^d)."""
    nv = 2**lm.dim
    ae = np.zeros((lm.num_owned, nv, nv))
    _mass_elements(store.cell, store.xi, store.mass, ae)
    return ae


def mass_matrix(lm, store, bs: int = 1, mat: PETSc.Mat | None = None,
                symmetric: bool = False, diagonal: np.ndarray | None = None) -> PETSc.Mat:
    """The particle-weighted consistent mass matrix M_vw = sum_p m_p S_v S_w (collective).

    Rows and columns of periodic slave vertices are folded onto their masters; a slave row holds
    1 on the diagonal (so the matrix stays invertible; slaves take their master's value after a
    solve). With ``bs`` > 1 each entry is M_vw times the bs x bs identity (vector Q1 unknowns).

    Args:
        mat: a matrix from a previous call to refill (same sparsity); created when None.
        symmetric: store M as PETSc SBAIJ (block size 1): only the upper triangle, w >= v,
            14 of the 27 entries of a 3D row (M is symmetric): 3D, bs = 3, 0.50 KB per
            vertex instead of 0.97; its product is one halo exchange as AIJ's, summed in
            another order (round-off).
        diagonal: a mass to add on the diagonal of each owned vertex (n_owned,), e.g. the
            lift of ``solver.vacuum_mass`` (flipfem.run.flip.Transfer._vacuum_lift).
    """
    ae = element_mass_matrices(lm, store)
    gdofs = _folded_global_dofs(lm)
    if mat is None:
        mat = _create_matrix(lm, bs, symmetric)
    mat.zeroEntries()
    from flipfem.grid.assembly import add_elements

    # M_vw I: the same element matrix for each component, no zero cross-component entries
    add_elements(mat, gdofs, ae, bs)
    slaves = _slave_global(lm)
    if bs > 1:
        slaves = (slaves[:, None] * bs + np.arange(bs)[None]).ravel()
    if slaves.size:
        r = slaves.astype(PETSc.IntType)[:, None]
        mat.setValuesRCV(r, r, np.ones((r.shape[0], 1)), addv=PETSc.InsertMode.ADD_VALUES)
    if diagonal is not None:
        pf = lm.periodic_fold
        add = diagonal.copy()
        if pf.active:
            add[pf.slaves] = 0.0
        rows = np.flatnonzero(add)
        if rows.size:
            g = (lm.Q1.dofmap.index_map.local_range[0] + rows).astype(np.int64)
            g = (g[:, None] * bs + np.arange(bs)[None]).ravel().astype(PETSc.IntType)[:, None]
            mat.setValuesRCV(g, g, np.repeat(add[rows], bs)[:, None],
                             addv=PETSc.InsertMode.ADD_VALUES)
    mat.assemble()
    return mat


def lumped_mass(lm, store, out: fem.Function) -> fem.Function:
    """Lumped (row-sum) mass m_v = sum_p m_p S_v(xi_p) into a scalar Q1 function."""
    return p2g_vertex(lm, store, store.mass, out)


def _folded_global_dofs(lm) -> np.ndarray:
    """Global Q1 dof of each owned cell's vertices, periodic slaves replaced by masters,
    (num_owned, 2^d) of PETSc's integer type."""
    key = "folded_global_dofs"
    if key not in lm._cache:
        imap = lm.Q1.dofmap.index_map
        l2g = imap.local_to_global(np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32))
        g = np.asarray(l2g, dtype=np.int64)
        pf = lm.periodic_fold
        # slaves are owned; ghost slaves are someone's owned slaves: map through the global list
        all_slaves = np.concatenate(lm.comm.allgather(np.asarray(g[pf.slaves])))
        all_masters = np.concatenate(lm.comm.allgather(pf.masters_global))
        lut = dict(zip(all_slaves.tolist(), all_masters.tolist(), strict=True))
        folded = g.copy()
        if lut:
            keys = np.fromiter(lut.keys(), dtype=np.int64)
            vals = np.fromiter(lut.values(), dtype=np.int64)
            order = np.argsort(keys)
            keys, vals = keys[order], vals[order]
            pos = np.clip(np.searchsorted(keys, g), 0, keys.size - 1)
            hit = keys[pos] == g
            folded[hit] = vals[pos[hit]]
        # PETSc's index type (what the insertions take; int32 here: 32 B per 3D cell)
        lm._cache[key] = folded[lm.cell_dofs].astype(PETSc.IntType)
        lm._cache["slave_global"] = g[pf.slaves]
    return lm._cache[key]


def _slave_global(lm) -> np.ndarray:
    _folded_global_dofs(lm)
    return lm._cache["slave_global"]


@njit(cache=True)
def _pattern_counts(gd, start, d_nnz, o_nnz, upper=False):
    """The distinct columns of each owned row of the element pattern of ``gd`` (the global
    dofs of each cell's vertices): d_nnz[r] those in the owned range [start, start + nloc),
    o_nnz[r] the others (with ``upper``, only the columns >= the row's own: the upper
    triangle that SBAIJ stores). Row by row over a vertex -> cells table (no (cells, 2^d,
    2^d) pairs: their np.unique took 3.5 KB per cell in 3D)."""
    n, nv = gd.shape
    nloc = d_nnz.size
    count = np.zeros(nloc + 1, np.int64)
    for c in range(n):
        for v in range(nv):
            r = gd[c, v] - start
            if 0 <= r < nloc:
                count[r + 1] += 1
    for r in range(nloc):
        count[r + 1] += count[r]
    cells = np.empty(count[nloc], np.int64)
    fill = count[:nloc].copy()
    for c in range(n):
        for v in range(nv):
            r = gd[c, v] - start
            if 0 <= r < nloc:
                cells[fill[r]] = c
                fill[r] += 1
    cols = np.empty(64 * nv, np.int64)
    for r in range(nloc):
        k = 0
        for e in range(count[r], count[r + 1]):
            c = cells[e]
            for w in range(nv):
                if k == cols.size:
                    bigger = np.empty(2 * cols.size, np.int64)
                    bigger[:k] = cols[:k]
                    cols = bigger
                cols[k] = gd[c, w]
                k += 1
        row = np.sort(cols[:k])
        for a in range(k):
            if upper and row[a] < start + r:
                continue
            if a == 0 or row[a] != row[a - 1]:
                if start <= row[a] < start + nloc:
                    d_nnz[r] += 1
                else:
                    o_nnz[r] += 1


def _create_matrix(lm, bs: int, symmetric: bool = False) -> PETSc.Mat:
    """An empty AIJ matrix preallocated for the (periodically folded) Q1 element pattern
    (``symmetric``: SBAIJ of block size 1, its upper triangle; the lower-triangle values
    that :func:`mass_matrix` inserts are ignored).

    The count covers the entries made from this rank's cells (+1: a slave row's diagonal); in
    parallel, rows also reached from other ranks' cells get headroom, and PETSc may allocate
    more on the first fill (a refilled matrix keeps its pattern, so that happens once). With
    ``bs`` > 1 a scalar row holds the same count: :func:`mass_matrix` inserts M_vw I, no
    cross-component entries (preallocating bs times as many held 84 % unused entries, 5 KB
    per cell in 3D).
    """
    imap = lm.Q1.dofmap.index_map
    gd = _folded_global_dofs(lm)
    nloc, start = imap.size_local, imap.local_range[0]
    d_nnz = np.zeros(nloc, np.int64)
    o_nnz = np.zeros(nloc, np.int64)
    _pattern_counts(np.ascontiguousarray(gd, dtype=np.int64), start, d_nnz, o_nnz, symmetric)
    if lm.comm.size > 1:
        d_nnz = np.minimum(2 * d_nnz + 1, nloc)
        o_nnz = 2 * o_nnz + 3**lm.dim
    else:  # every cell is local: the count is exact (+1: a periodic slave's diagonal; the
        d_nnz[lm.periodic_fold.slaves] += 1   # folded pattern leaves slave rows empty)
    d_rows = np.repeat(d_nnz, bs).astype(PETSc.IntType)
    o_rows = np.repeat(o_nnz, bs).astype(PETSc.IntType)
    sizes = ((nloc * bs, None), (nloc * bs, None))
    nnz = (np.minimum(d_rows, nloc * bs), o_rows)
    if symmetric:   # an upper-triangle row of the diagonal block ends at the block's end
        nnz = (np.minimum(nnz[0], nloc * bs - np.arange(nloc * bs)).astype(PETSc.IntType),
               o_rows)
        mat = PETSc.Mat().createSBAIJ(sizes, 1, nnz=nnz, comm=lm.comm)
        mat.setOption(PETSc.Mat.Option.IGNORE_LOWER_TRIANGULAR, True)
    else:
        mat = PETSc.Mat().createAIJ(sizes, bsize=bs, nnz=nnz, comm=lm.comm)
    mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
    mat.setUp()
    return mat
