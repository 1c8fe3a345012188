"""Element matrices into a distributed PETSc matrix, summed in the same order on every run.

PETSc's own route for entries of rows another rank owns (``MatSetValues`` into the stash,
sent at ``MatAssemblyEnd``) adds them in the order the messages arrive. Where a row gets
entries from two or more other ranks (first on 3 ranks), that order changes from run to run
and with it the last bits of the matrix: two runs of KH 8 x 8 on 3 ranks gave mass-matrix
products 9e-19 apart and particle velocities 4e-13 apart after two steps (restarts could not
be bit for bit). :func:`add_elements` sends those rows itself, one all-to-all in rank order,
and inserts only owned rows: the stash stays empty. Serially (and for elements whose rows
are all owned) it is the plain ``setValuesRCV`` of the element blocks.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc


def add_elements(mat: PETSc.Mat, idx: np.ndarray, vals: np.ndarray, bs: int = 1) -> None:
    """mat[idx[e, i] bs + a, idx[e, j] bs + a] += vals[e, i, j] for every element e and
    component a < bs (collective; bs > 1: the same element matrix for each component, M I).

    Args:
        mat: a matrix being filled (``ADD_VALUES``; assemble afterwards), scalar indices.
        idx: global (vertex) index of each element's entries, shape (n, k).
        vals: shape (n, k, k) or (n, k * k).
    """
    idx = np.asarray(idx, dtype=np.int64)
    n, k = idx.shape
    vals = np.asarray(vals, dtype=np.float64).reshape(n, k * k)
    add = PETSc.InsertMode.ADD_VALUES
    comm = mat.getComm().tompi4py()
    r0, r1 = mat.getOwnershipRange()
    own = (idx * bs >= r0) & (idx * bs < r1)       # a vertex's components share a rank
    whole = own.all(axis=1)
    w_idx, w_vals = (idx, vals) if whole.all() else (idx[whole], vals[whole])
    for a in range(bs if w_idx.shape[0] else 0):  # (petsc4py divides by the block count)
        r = (w_idx * bs + a).astype(PETSc.IntType)
        mat.setValuesRCV(r, r, w_vals, addv=add)
    if comm.size == 1:
        return
    part = ~whole
    rows = np.repeat(idx[part].reshape(-1, 1), bs, axis=1) * bs + np.arange(bs)  # (m k, bs)
    cols = np.repeat(idx[part], k, axis=0)                                       # (m k, k)
    rvals = vals[part].reshape(-1, k)
    mine = own[part].reshape(-1)
    for a in range(bs):  # the owned rows of the elements that reach other ranks
        if mine.any():
            mat.setValuesRCV(rows[mine][:, a:a + 1].astype(PETSc.IntType),
                             (cols[mine] * bs + a).astype(PETSc.IntType), rvals[mine],
                             addv=add)
    out = ~mine
    ranges = np.asarray(mat.getOwnershipRanges())
    dest = np.searchsorted(ranges, rows[out][:, 0], side="right") - 1
    order = np.argsort(dest, kind="stable")
    width = 1 + 2 * k
    send = np.empty((order.size, width))
    send[:, 0] = idx[part].reshape(-1)[out][order]  # vertex indices: exact in a float64
    send[:, 1:1 + k] = cols[out][order]
    send[:, 1 + k:] = rvals[out][order]
    counts = np.bincount(dest, minlength=comm.size).astype(np.int64)
    recv_counts = np.asarray(comm.alltoall(counts.tolist()), dtype=np.int64)
    recv = np.empty((int(recv_counts.sum()), width))
    comm.Alltoallv([send, counts * width], [recv, recv_counts * width])
    if recv.shape[0]:
        rv = recv[:, :1].astype(np.int64)
        rc = recv[:, 1:1 + k].astype(np.int64)
        for a in range(bs):
            mat.setValuesRCV((rv * bs + a).astype(PETSc.IntType),
                             (rc * bs + a).astype(PETSc.IntType), recv[:, 1 + k:], addv=add)
