"""The parallel numbering of the logical vertices: which global Q1 dof and which rank hold
each one, the same table on every rank (the halos and the restart on another partition are
built on it)."""

from __future__ import annotations

import numpy as np


def vertex_numbering(lm) -> tuple[np.ndarray, np.ndarray]:
    """Global Q1 dof index and owning rank of every logical vertex, replicated (collective).

    Returns:
        ``gdof`` (nv,) int64 and ``owner`` (nv,) int32 (owned ranges are contiguous).
    """
    comm = lm.comm
    imap = lm.Q1.dofmap.index_map
    n_owned = imap.size_local
    nv = int(np.prod([n + 1 for n in lm.ncells]))
    lv = np.ascontiguousarray(lm.dof_logical[:n_owned])
    counts = comm.allgather(n_owned)
    all_lv = np.empty(int(np.sum(counts)), dtype=np.int64)
    comm.Allgatherv(lv, [all_lv, counts])
    gdof = np.full(nv, -1, dtype=np.int64)
    gdof[all_lv] = np.arange(all_lv.size, dtype=np.int64)
    owner = np.full(nv, -1, dtype=np.int32)
    owner[all_lv] = np.repeat(np.arange(comm.size, dtype=np.int32), counts)
    return gdof, owner
