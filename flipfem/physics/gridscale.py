"""The grid-scale (2h) high-pass filter of cell fields used by the dissipative terms.

    (L1 f)_c = (f_c - mean of f over the face neighbours of c) / 2,     L = L1^p

(p = :attr:`GridScaleFilter.passes`, 2 by default). A field that varies smoothly from cell to
cell passes at O(((k h)^2 / 8)^p) (a Fourier mode: ((1 - cos k h) / 4)^p per direction); a
field that alternates in sign from cell to cell (the checkerboard) passes unchanged, the
hourglass modes (pi, k h) at ((3 - cos k h) / 4)^p >= 2^-p. Two passes because one lets
through too much of a resolved flow's own hourglass content (its second derivatives along the
cell edges): on a skewed mesh that content includes the steep across-layer derivatives of a
shear layer's perturbation, which one pass filters at only (k h)^2 / 8 for a layer 2-4 cells
wide (Kelvin-Helmholtz 16 x 32 on a sine-distorted mesh, 8.5 degrees of skew: growth rate
-2.37 % with one pass, -0.36 % with two, -0.02 % without any hourglass viscosity; on the box
-0.76 % and -0.01 %; benchmarks/bench_distorted.py). Walls: the mean is over the neighbours
that exist; periodic directions wrap. Neighbours on other ranks come through the cell halo of
the logical mesh (:attr:`flipfem.mesh.LogicalMesh.halo_map`), so :meth:`apply` and
:meth:`adjoint` are collective. A dissipation D = sum_c w_c |(L f)_c|^2 has the gradient
L^T (w L f) with respect to f: :meth:`adjoint` applies L^T = (L1^T)^p.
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


#: passes of a filter built without ``passes`` (the hourglass viscosity's; benchmarks/
#: bench_distorted.py sets 1 to measure the one-pass filter)
DEFAULT_PASSES = 2


class GridScaleFilter:
    """The filter L = L1^p and its adjoint on the owned cells of a logical mesh (numba kernels
    over the face neighbours; one halo scatter per pass).

    Attributes:
        passes: p, 1 or 2.
        faces: halo-space indices of the 2d face neighbours, (n_owned, 2d), -1 at walls.
        count: number of existing face neighbours per owned cell, (n_owned,).
        diagonal: a rough diagonal of L^T L, for diagonal preconditioners: 1/4 for one pass,
            1/6 for two (the spectral mean of L1's eigenvalue^4 on a uniform periodic 2D
            mesh is 0.165).
    """

    def __init__(self, lm, passes: int | None = None):
        passes = DEFAULT_PASSES if passes is None else passes
        if passes not in (1, 2):
            raise ValueError(f"passes must be 1 or 2, got {passes}")
        self.lm = lm
        self.passes = passes
        d = lm.dim
        centre = (3**d - 1) // 2
        faces = [centre + s * 3**a for a in range(d) for s in (-1, 1)]
        self.faces = np.ascontiguousarray(lm.neighbours[:, faces])   # (n, 2d), -1 at walls
        self.valid = self.faces >= 0
        self.count = np.maximum(self.valid.sum(axis=1), 1).astype(np.float64)
        self.diagonal = 0.25 if passes == 1 else 1.0 / 6.0

    def _vector(self, f: np.ndarray):
        m = int(np.prod(f.shape[1:])) if f.ndim > 1 else 1
        vec = self.lm.halo_vector(m)
        return vec, vec.array.reshape(-1, m)

    def apply_halo(self, f_halo: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One pass L1 f from halo-space values ``f_halo`` (n_halo_space, m), already
        scattered forward: shape (n_owned, m) (local)."""
        if out is None:
            out = np.empty((self.faces.shape[0], f_halo.shape[1]))
        _apply(f_halo, self.faces, self.count, out)
        return out

    def adjoint_halo(self, r: np.ndarray, out_halo: np.ndarray) -> None:
        """One pass L1^T r for owned-cell values ``r`` (n_owned, m) into the halo-space array
        ``out_halo`` (overwritten), to be finished by a reverse (add) scatter (local)."""
        _adjoint(np.ascontiguousarray(r, dtype=np.float64), self.faces, self.count, out_halo)

    def apply(self, f: np.ndarray) -> np.ndarray:
        """L f for owned-cell values ``f`` of shape (n, ...) (collective)."""
        n = f.shape[0]
        vec, arr = self._vector(f)
        out = f.reshape(n, -1)
        for _ in range(self.passes):
            arr[:n] = out
            vec.scatter_forward()
            out = self.apply_halo(arr)
        return out.reshape(f.shape)

    def adjoint(self, r: np.ndarray) -> np.ndarray:
        """L^T r for owned-cell values ``r`` of shape (n, ...) (collective)."""
        n = r.shape[0]
        vec, arr = self._vector(r)
        out = r.reshape(n, -1)
        for _ in range(self.passes):
            self.adjoint_halo(out, arr)
            vec.scatter_reverse(compat.ADD)
            out = arr[:n].copy()
        return out.reshape(r.shape)
