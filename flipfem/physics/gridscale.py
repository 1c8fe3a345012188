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
from numba import njit

from flipfem import compat


@njit(cache=True)
def _apply(fh, faces, count, out):
    """out_c = (f_c - sum_{valid faces} f_nb / count_c) / 2 for the owned cells, f from the
    halo-space array ``fh`` (n_halo_space, m)."""
    n, nf = faces.shape
    m = fh.shape[1]
    for c in range(n):
        for j in range(m):
            s = 0.0
            for a in range(nf):
                nb = faces[c, a]
                if nb >= 0:
                    s += fh[nb, j]
            out[c, j] = 0.5 * (fh[c, j] - s / count[c])


@njit(cache=True)
def _adjoint(r, faces, count, out):
    """out = L^T r on the halo-space cells (owned entries and the contributions to halo
    cells, before the reverse scatter); ``out`` (n_halo_space, m) is overwritten."""
    n, nf = faces.shape
    m = r.shape[1]
    out[:, :] = 0.0
    for c in range(n):
        for j in range(m):
            w = -0.5 * r[c, j] / count[c]
            for a in range(nf):
                nb = faces[c, a]
                if nb >= 0:
                    out[nb, j] += w
    for c in range(n):
        for j in range(m):
            out[c, j] += 0.5 * r[c, j]


class GridScaleFilter:
    """The filter L and its adjoint on the owned cells of a logical mesh (numba kernels over
    the face neighbours; one halo scatter each)."""

    def __init__(self, lm):
        self.lm = lm
        d = lm.dim
        centre = (3**d - 1) // 2
        faces = [centre + s * 3**a for a in range(d) for s in (-1, 1)]
        self.faces = np.ascontiguousarray(lm.neighbours[:, faces])   # (n, 2d), -1 at walls
        self.valid = self.faces >= 0
        self.count = np.maximum(self.valid.sum(axis=1), 1).astype(np.float64)

    def _vector(self, f: np.ndarray):
        m = int(np.prod(f.shape[1:])) if f.ndim > 1 else 1
        vec = self.lm.halo_vector(m)
        return vec, vec.array.reshape(-1, m)

    def apply_halo(self, f_halo: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """L f from halo-space values ``f_halo`` (n_halo_space, m), already scattered forward:
        shape (n_owned, m) (local)."""
        if out is None:
            out = np.empty((self.faces.shape[0], f_halo.shape[1]))
        _apply(f_halo, self.faces, self.count, out)
        return out

    def adjoint_halo(self, r: np.ndarray, out_halo: np.ndarray) -> None:
        """L^T r for owned-cell values ``r`` (n_owned, m) into the halo-space array
        ``out_halo`` (overwritten), to be finished by a reverse (add) scatter (local)."""
        _adjoint(np.ascontiguousarray(r, dtype=np.float64), self.faces, self.count, out_halo)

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
        self.adjoint_halo(r.reshape(n, -1), arr)
        vec.scatter_reverse(compat.ADD)
        return arr[:n].reshape(r.shape).copy()
