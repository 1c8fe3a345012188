"""The grid-scale (2h) high-pass filter of cell fields used by the dissipative terms.

    (L1 f)_c = (f_c - mean of f over the face neighbours of c) / 2,
    L = L1 (order 1)   or   L = 3 L1^2 - 2 L1^3 (order 2, the default).

L1 passes a Fourier mode at lambda = (1 - cos k h) / 4 per direction (a smooth field at
O((k h)^2 / 8), the checkerboard unchanged, the hourglass modes (pi, k h) at (3 - cos k h) / 4
>= 1/2). Order 2 is the polynomial p(lambda) = 3 lambda^2 - 2 lambda^3: p(1) = 1 (the
checkerboard still passes unchanged), p >= lambda on [1/2, 1] (no hourglass mode is damped
less than by one pass), and p = O(lambda^2) for smooth fields, O((k h)^4). One pass lets
through too much of a resolved flow's own hourglass content (its second derivatives along the
cell edges): on a skewed mesh that content includes the steep across-layer derivatives of a
shear layer's perturbation (Kelvin-Helmholtz 16 x 32 on a sine-distorted mesh, 8.5 degrees of
skew: growth rate -2.37 % with one pass, -1.37 % with order 2, -0.02 % without any hourglass
viscosity; on the box -0.76 % and -0.33 %; benchmarks/bench_distorted.py). The plain square
L1^2 does better there (-0.36 %, box -0.01 %) but damps the hourglass band less than one pass
(lambda^2 < lambda): the nonlinear MHD Kelvin-Helmholtz run's boosted and rest histories then
differ by 1.06 % of the rise (one pass 0.22 %, order 2 0.25 %; tests/test_mhd.py bounds 1 %).
Walls: the mean is over the neighbours that exist; periodic directions wrap. Neighbours on
other ranks come through the cell halo of the logical mesh
(:attr:`flipfem.geometry.mesh.LogicalMesh.halo_map`), so :meth:`apply` and :meth:`adjoint` are
collective. A dissipation D = sum_c w_c |(L f)_c|^2 has the gradient L^T (w L f) with respect to
f: :meth:`adjoint` applies L^T = p(L1^T).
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


#: order of a filter built without ``order`` (the hourglass viscosity's; benchmarks/
#: bench_distorted.py sets 1 to measure the one-pass filter)
DEFAULT_ORDER = 2


class GridScaleFilter:
    """The filter L (order 1: L1; order 2: 3 L1^2 - 2 L1^3) and its adjoint on the owned cells
    of a logical mesh (numba kernels over the face neighbours; one halo scatter per pass of
    L1).

    Attributes:
        order: 1 or 2.
        faces: halo-space indices of the 2d face neighbours, (n_owned, 2d), -1 at walls.
        count: number of existing face neighbours per owned cell, (n_owned,).
        half_inv: 1 / (2 count), what the compiled residual's passes take.
        diagonal: a rough diagonal of L^T L, for diagonal preconditioners: 1/4 for order 1
            (the value used so far; the spectral mean on a uniform periodic 2D mesh is 5/16),
            1/3 for order 2 (spectral mean 0.34 in 2D, 0.32 in 3D).
    """

    def __init__(self, lm, order: int | None = None):
        order = DEFAULT_ORDER if order is None else order
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order}")
        self.lm = lm
        self.order = order
        d = lm.dim
        centre = (3**d - 1) // 2
        faces = [centre + s * 3**a for a in range(d) for s in (-1, 1)]
        self.faces = np.ascontiguousarray(lm.neighbours[:, faces])   # (n, 2d), -1 at walls
        self.valid = self.faces >= 0
        self.count = np.maximum(self.valid.sum(axis=1), 1).astype(np.float64)
        self.half_inv = 0.5 / self.count
        self.diagonal = 0.25 if order == 1 else 1.0 / 3.0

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

    def _pass(self, f: np.ndarray, adjoint: bool) -> np.ndarray:
        """L1 f or L1^T f for owned values f (n, m) (collective)."""
        n = f.shape[0]
        vec, arr = self._vector(f)
        if adjoint:
            self.adjoint_halo(f, arr)
            vec.scatter_reverse(compat.ADD)
            return arr[:n].copy()
        arr[:n] = f
        vec.scatter_forward()
        return self.apply_halo(arr)

    def _poly(self, f: np.ndarray, adjoint: bool) -> np.ndarray:
        n = f.shape[0]
        a1 = self._pass(np.ascontiguousarray(f.reshape(n, -1), dtype=np.float64), adjoint)
        if self.order == 1:
            return a1.reshape(f.shape)
        a2 = self._pass(a1, adjoint)
        a3 = self._pass(a2, adjoint)
        return (3.0 * a2 - 2.0 * a3).reshape(f.shape)

    def apply(self, f: np.ndarray) -> np.ndarray:
        """L f for owned-cell values ``f`` of shape (n, ...) (collective)."""
        return self._poly(f, False)

    def adjoint(self, r: np.ndarray) -> np.ndarray:
        """L^T r for owned-cell values ``r`` of shape (n, ...) (collective)."""
        return self._poly(r, True)
