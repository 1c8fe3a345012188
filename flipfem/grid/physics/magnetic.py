"""The magnetic field on the Lagrangian grid: frozen-in update and the Maxwell-stress force.

Each cell carries the flux moment Phi_c = V_c^n B_c^n, which the flow maps with the cell's
mean deformation gradient over the step,

    F_c(x) = I + (1 / V_c^n) sum_v (x_v - x_v^n) (x) A_cv^n,     B_c^{n+1} = F_c Phi_c / V_c^{n+1}

(ideal MHD, frozen-in flux). The magnetic energy W = sum_c |F_c Phi_c|^2 / (2 V_c) is then a
function of the vertex positions; the force is minus its discrete gradient along the step,

    F_v = sum_c (V^n / V^{n+1}) [ |B^n|^2 / 2  Abar_cv  -  (F_c^{n+1/2} B^n) (A_cv^n . B^n) ],

magnetic pressure plus tension (the Maxwell stress through the conjugate operators), chosen
so that sum_v F_v . dt u^theta = -(W^{n+1} - W^n) exactly: |F Phi|^2 is quadratic in x (the
midpoint rule is exact) and V^{n+1} - V^n = Abar . dx (Simpson). So kinetic + internal +
magnetic energy is conserved to the solver tolerance at theta = 1/2, and sum_v F_v = 0
(momentum).

:meth:`Magnetic.cell_force` is the numpy form (the generic path); the solver's compiled
residual (:mod:`flipfem.grid.physics.fused`) evaluates the same force and B^{n+1} per cell without
forming F_c: F_c(s) B^n = B^n + (s / V^n) sum_v dx_v (A_cv^n . B^n).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _inverse_transposed_deformation(dx, a0, v0, out):
    """out_c = F_c^{-T}, F_c = I + (1 / V_c^n) sum_v dx_cv (x) A_cv^n (2D and 3D): by
    cofactors, one pass over the cells (numpy's einsum and batched inv took 4.4 ms of a 60 ms
    step on the 128 x 64 field loop; this takes a tenth of it)."""
    n, nv, d = a0.shape
    F = np.empty((d, d))
    for c in range(n):
        s = 1.0 / v0[c]
        for i in range(d):
            for j in range(d):
                acc = 0.0
                for v in range(nv):
                    acc += dx[c, v, i] * a0[c, v, j]
                F[i, j] = s * acc
            F[i, i] += 1.0
        if d == 2:
            det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
            out[c, 0, 0] = F[1, 1] / det
            out[c, 0, 1] = -F[1, 0] / det
            out[c, 1, 0] = -F[0, 1] / det
            out[c, 1, 1] = F[0, 0] / det
        else:
            # F^{-T} = cof(F) / det F, cof_ij the (i, j) cofactor
            for i in range(3):
                i1, i2 = (i + 1) % 3, (i + 2) % 3
                for j in range(3):
                    j1, j2 = (j + 1) % 3, (j + 2) % 3
                    out[c, i, j] = F[i1, j1] * F[i2, j2] - F[i1, j2] * F[i2, j1]
            det = F[0, 0] * out[c, 0, 0] + F[0, 1] * out[c, 0, 1] + F[0, 2] * out[c, 0, 2]
            for i in range(3):
                for j in range(3):
                    out[c, i, j] /= det


class Magnetic:
    """The ``magnetic`` term (ideal MHD)."""

    name = "magnetic"

    def __init__(self, scene, lm):
        self.cell_dofs = lm.cell_dofs
        self.d = lm.dim

    def begin(self, grid) -> None:
        self.B0 = grid.magnetic_field
        self.x0 = grid.x0
        self.v0 = grid.volume0
        self.a0 = grid.a0
        self.bb = 0.5 * np.sum(self.B0**2, axis=1)

    def deformation(self, dx: np.ndarray, s: float = 1.0) -> np.ndarray:
        """F_c at x^n + s dx: I + (s / V^n) sum_v dx_v (x) A_cv^n, shape (n_cells, d, d)."""
        F = s * np.einsum("cvi,cvj->cij", dx, self.a0) / self.v0[:, None, None]
        F += np.eye(self.d)[None]
        return F

    def cell_force(self, geo, theta: float, out: np.ndarray) -> None:
        ratio = self.v0 / geo.v1
        Fmid_b = np.einsum("cij,cj->ci", self.deformation(geo.dx, 0.5), self.B0)
        ab = np.einsum("cvi,ci->cv", self.a0, self.B0)
        force = ratio[:, None, None] * (self.bb[:, None, None] * geo.abar
                                        - Fmid_b[:, None, :] * ab[:, :, None])
        flat = self.cell_dofs.ravel()
        for i in range(self.d):
            out[:, i] += np.bincount(flat, weights=force[:, :, i].ravel(),
                                     minlength=out.shape[0])
        self.B1 = ratio[:, None] * np.einsum("cij,cj->ci", self.deformation(geo.dx), self.B0)
        self.geo = geo

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """Magnetic pressure stiffness theta dt^2 sum_c (|B|^2 / V_c) A A^T (the fast-wave
        part of -dt dF/du), added to the vertex blocks."""
        k = theta * dt * dt * 2.0 * self.bb / self.v0
        blocks = k[:, None, None, None] * a0[:, :, :, None] * a0[:, :, None, :]
        flat = self.cell_dofs.ravel()
        for i in range(self.d):
            for j in range(self.d):
                out[:, i, j] += np.bincount(flat, weights=blocks[:, :, i, j].ravel(),
                                            minlength=out.shape[0])

    def gradient_map(self) -> np.ndarray:
        """F^{-T} of the last evaluated step: how a gradient field (grad phi) is carried."""
        out = np.empty((self.v0.shape[0], self.d, self.d))
        _inverse_transposed_deformation(np.ascontiguousarray(self.geo.dx), self.a0, self.v0, out)
        return out


def magnetic_energy(B: np.ndarray, V: np.ndarray) -> float:
    """sum_c V_c |B_c|^2 / 2 (local; reduce over ranks)."""
    return float(0.5 * np.sum(V * np.sum(B**2, axis=1)))

