"""The grid-scale (2h) high-pass filter of cell fields used by the dissipative terms.

    (L f)_c = (f_c - mean of f over the face neighbours of c) / 2

A field that varies smoothly from cell to cell passes at O((k h)^2 / 8) (a Fourier mode:
(1 - cos k h) / 4 per direction); a field that alternates in sign from cell to cell (the
checkerboard) passes unchanged. Walls: the mean is over the neighbours that exist; periodic
directions wrap. Neighbours on other ranks come through the cell halo of the logical mesh
(:attr:`flipfem.mesh.LogicalMesh.halo_map`), so :meth:`apply` and :meth:`adjoint` are
collective. A dissipation D = sum_c w_c |(L f)_c|^2 has the gradient L^T (w L f) with respect to
f: :meth:`adjoint` applies L^T.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from dolfinx import la


class GridScaleFilter:
    """The filter L and its adjoint on the owned cells of a logical mesh.

    L is held as a sparse matrix from the halo-space cells (owned, then halo) to the owned
    cells, :attr:`matrix` (n_owned x n_halo_space; 1/2 on the diagonal, -1 / (2 n_c) at the
    n_c face neighbours), and its transpose :attr:`matrix_t`: :meth:`apply` is a forward halo
    scatter and one sparse product, :meth:`adjoint` one sparse product and a reverse (add)
    scatter.
    """

    def __init__(self, lm):
        self.lm = lm
        d = lm.dim
        centre = (3**d - 1) // 2
        faces = [centre + s * 3**a for a in range(d) for s in (-1, 1)]
        self.faces = lm.neighbours[:, faces]                       # (n, 2d), -1 at walls
        self.valid = self.faces >= 0
        self.count = np.maximum(self.valid.sum(axis=1), 1).astype(np.float64)
        n = lm.num_owned
        n_halo = lm.halo_map.size_local + lm.halo_map.num_ghosts
        src, slot = np.nonzero(self.valid)
        rows = np.concatenate([np.arange(n), src])
        cols = np.concatenate([np.arange(n), self.faces[src, slot]])
        vals = np.concatenate([np.full(n, 0.5), -0.5 / self.count[src]])
        # duplicate entries (a neighbour met twice, e.g. 2 cells across a period) add up
        self.matrix = sp.csr_matrix((vals, (rows, cols)), shape=(n, n_halo))
        self.matrix_t = self.matrix.T.tocsr()

    def _vector(self, f: np.ndarray):
        m = int(np.prod(f.shape[1:])) if f.ndim > 1 else 1
        vec = self.lm.halo_vector(m)
        return vec, vec.array.reshape(-1, m)

    def apply_halo(self, f_halo: np.ndarray) -> np.ndarray:
        """L f from halo-space values ``f_halo`` (n_halo_space, m), already scattered forward:
        shape (n_owned, m) (local)."""
        return self.matrix @ f_halo

    def apply(self, f: np.ndarray) -> np.ndarray:
        """L f for owned-cell values ``f`` of shape (n, ...) (collective)."""
        vec, arr = self._vector(f)
        n = f.shape[0]
        arr[:n] = f.reshape(n, -1)
        vec.scatter_forward()
        return self.apply_halo(arr).reshape(f.shape)

    def adjoint(self, r: np.ndarray) -> np.ndarray:
        """L^T r for owned-cell values ``r`` of shape (n, ...) (collective)."""
        vec, arr = self._vector(r)
        n = r.shape[0]
        arr[:] = self.matrix_t @ r.reshape(n, -1)
        vec.scatter_reverse(la.ScatterMode.add)
        return arr[:n].reshape(r.shape).copy()
