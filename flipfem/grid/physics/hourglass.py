"""Hourglass viscosity: the remedy for the finite-grid (ringing) instability.

With Q1 velocities and one pressure per cell, the bilinear (trilinear) "hourglass" patterns of
the vertex velocities of a cell change no cell volume, so the pressure exerts no force on them
(in 2D a cell's area is exactly independent of an hourglass displacement), and near them the
modes (pi, k), (k, pi) have almost no divergence. Implicit differencing damps oscillations, not
these zero-frequency modes: in a uniform flow at Mach 0.01 seeded with particle velocity noise,
the grid velocity's perturbation grows as a pure hourglass pattern (its hourglass content equals
its rms), at 1.7 / time at theta = 1/2 and 1.6 / time at theta = 1, CFL 1, consistent or lumped
mass matrix (benchmarks/bench_ringing.py).

The force is the viscous form of Flanagan & Belytschko (1981), restricted to the grid scale.
For each hourglass base vector Gamma_k (the sign patterns of the non-linear monomials of Q1:
s t in 2D; s t, t r, r s, s t r in 3D) the cell's orthogonalised vector

    gamma_kv = Gamma_kv - (1 / V_c) sum_i (sum_w Gamma_kw x_wi) A_cvi

annihilates every linear velocity field (translation, rotation, uniform strain), so only the
hourglass content q_ck = sum_v gamma_kv u^theta_v is resisted, through the dissipation

    Phi = sum_c C_c |(L q)_c|^2,   C_c = kappa m_c c_c / (4^d h_c),   h_c = V_c^(1/d),

c_c the cell's sound speed (fast magnetosonic in magnetic scenes) and L the grid-scale filter of
:mod:`flipfem.grid.physics.gridscale` (order 2: L = 3 L1^2 - 2 L1^3 of the face-neighbour 2h filter
L1): a smooth flow's hourglass content (its second derivatives along the cell edges,
h^2 d^2u/dxdy on a box) varies smoothly from cell to cell and is filtered out at O((k h)^4),
the spurious modes (q alternating in sign from cell to cell) pass, none damped less than by
L1. The force is F_v = -dPhi/du_v = -sum_c gamma_kv (L^T C L q)_ck; on a uniform mesh a
checkerboard decays at the rate kappa c / h. The work of the force goes into the cells'
internal energy, e_c^{n+1} += dt C_c |(L q)_c|^2 / m_c, so kinetic + internal (+ magnetic)
energy stays conserved to the solver tolerance at theta = 1/2. Geometry of the step start
(x^n): the force is dissipative, so it needs no step averaging.

Distorted cells. In 2D the functional gamma is the only one (up to scale) that annihilates the
linear fields a + B x of a cell's four vertex values, so no other per-cell definition exists:
measured with the unorthogonalised Gamma (zero on fields linear in the natural coordinates
instead), the Kelvin-Helmholtz rate on a sine-distorted mesh moved by 0.01 %. A distorted
mesh at rest, in uniform motion or in any linear flow feels no force (tests/test_distorted.py).
What a skewed mesh changes is the content of a smooth flow: along skewed edges it includes a
shear layer's steep across-layer second derivatives, which one pass of the filter lets through
at (k h)^2 / 8 for a layer a few cells wide: Kelvin-Helmholtz 16 x 32 (sine distortion 0.45,
8.5 degrees of skew) -2.37 % from the eigenvalue with one pass, -1.37 % at order 2, -0.02 %
without hourglass viscosity (benchmarks/bench_distorted.py; the response to the seed, see
there); at 32 x 64 and 64 x 128 all three agree to 0.1 %.

Measured with the one-pass filter and the cell density (solver.density = "cell"; the
particle-volume pressure, the default, removes most of the drive by itself: 0.88 x the seed at
kappa = 0, CFL 1) (benchmarks/bench_ringing.py, 16^2 x 4 per cell, 2000 steps, seed 1e-6 c_s):
with kappa = 3 (the default) the ringing run stays within 6 x its seed at theta = 1/2, CFL 1 and
4 and at theta = 1, CFL 4; kappa = 1 holds at CFL 1 only (at CFL 4 the run grows to 3e9 x its
seed at theta = 1/2, 9e8 x at theta = 1); kappa = 0 grows at every theta. At order 2 (theta =
1/2, CFL 4, cell density) the run ends at 0.87 x its seed, with the defaults at 0.73 x (CFL 1)
and 0.67 x (CFL 4), on the 0.4-distorted mesh at 0.67 x (CFL 4), in 3D (8^3, CFL 4, 400
steps) at 0.87 x (cell density) and 0.84 x (defaults, 0.3-distorted). The cost at kappa = 3,
order 2, at the 16-cell resolutions of the tests: Kelvin-Helmholtz -0.33 % from the eigenvalue
(one pass -0.76 %, none +0.16 %), Rayleigh-Taylor -1.19 % (one pass -1.55 %, none -0.67 %).
Without the filter the force also damps the resolved shear: Kelvin-Helmholtz -9.1 % at
kappa = 1.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flipfem.grid.physics.gridscale import GridScaleFilter


def hourglass_bases(d: int) -> np.ndarray:
    """The hourglass base vectors Gamma_k in tensor vertex order (v = a + 2 b (+ 4 c)),
    shape (2^d - d - 1, 2^d): the products of two or more of the +-1 vertex coordinates."""
    v = np.arange(2**d)
    sgn = np.stack([2 * ((v >> a) & 1) - 1 for a in range(d)])  # (d, 2^d) of +-1
    if d == 2:
        return (sgn[0] * sgn[1])[None].astype(np.float64)
    return np.stack([sgn[0] * sgn[1], sgn[1] * sgn[2], sgn[0] * sgn[2],
                     sgn[0] * sgn[1] * sgn[2]]).astype(np.float64)


def orthogonal_bases(x0: np.ndarray, volume: np.ndarray, a0: np.ndarray) -> np.ndarray:
    """Flanagan-Belytschko gamma_ckv of cells with vertices x0 (n, 2^d, d): zero on every
    field linear in x. Shape (n, 2^d - d - 1, 2^d)."""
    G = hourglass_bases(x0.shape[2])
    gx = np.einsum("kv,cvi->cki", G, x0)                      # sum_w Gamma_kw x_wi
    return G[None] - np.einsum("cki,cvi->ckv", gx, a0) / volume[:, None, None]


@njit(cache=True)
def _content(g, cell_dofs, u, q):
    """q[c, k d + i] = sum_v g[c, k, v] u[dof(c, v), i] for the owned cells."""
    n, nk, nv = g.shape
    d = u.shape[1]
    for c in range(n):
        for k in range(nk):
            for i in range(d):
                s = 0.0
                for v in range(nv):
                    s += g[c, k, v] * u[cell_dofs[c, v], i]
                q[c, k * d + i] = s


@njit(cache=True)
def _force(g, cell_dofs, r, out):
    """out[dof(c, v), i] -= sum_k g[c, k, v] r[c, k d + i]: F = -G^T r on the local dofs."""
    n, nk, nv = g.shape
    d = out.shape[1]
    for c in range(n):
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                s = 0.0
                for k in range(nk):
                    s += g[c, k, v] * r[c, k * d + i]
                out[dof, i] -= s


class Hourglass:
    """Grid-scale hourglass viscosity (``solver.hourglass`` = kappa > 0 turns it on).

    The force is linear in u^theta, F = -G^T L^T C L G u^theta, and evaluated in every
    residual (every Krylov iteration): numba kernels apply G (the gamma_ckv of the owned cells,
    computed once per mesh geometry x^n, which is fixed), the filter L and L^T
    (:class:`~flipfem.grid.physics.gridscale.GridScaleFilter`, a polynomial of the face-neighbour
    filter: a forward halo scatter per pass of L1, a reverse one per pass of L1^T) and G^T. The
    solver's compiled residual (:mod:`flipfem.grid.physics.fused`) does the same with q formed in
    its cell pass, and without the scatters when no rank has halo cells.
    """

    name = "hourglass"

    def __init__(self, scene, lm, kappa: float):
        self.kappa = float(kappa)
        self.gamma_gas = scene.physics.gamma
        self.lm = lm
        self.cell_dofs = lm.cell_dofs
        self.d = lm.dim
        self.filter = GridScaleFilter(lm)
        self._x0 = None
        self._lq = None

    def begin(self, grid) -> None:
        d = self.d
        if grid.x0 is not self._x0:  # gamma_ckv at x^n (the fixed mesh: computed once)
            self.g = np.ascontiguousarray(orthogonal_bases(grid.x0, grid.volume0, grid.a0))
            self._x0 = grid.x0
        m = grid.cell_mass
        c2 = self.gamma_gas * (self.gamma_gas - 1.0) * np.maximum(grid.cell_energy, 0.0)
        if grid.magnetic_field is not None:
            rho = np.maximum(m, 1e-300) / grid.volume0
            c2 = c2 + np.sum(grid.magnetic_field**2, axis=1) / rho
        h = grid.volume0 ** (1.0 / d)
        self.C = self.kappa * m * np.sqrt(c2) / (4.0**d * h)
        self.m = m
        self._m_safe = np.where(m > 0, m, 1.0)
        self._lq = None

    def cell_force(self, geo, theta: float, out: np.ndarray) -> None:
        """Add F_v = -sum_c gamma_kv (L^T C L q)_ck (q = G u^theta) to ``out`` (collective);
        the work of the step goes to :attr:`heat`."""
        nk, d = self.g.shape[1], self.d
        q = np.empty((self.g.shape[0], nk * d))
        _content(self.g, self.cell_dofs, geo.utheta, q)       # q_(c k) i, owned cells
        lq = self.filter.apply(q)                             # (L q)_c, (n, nk d)
        r = self.filter.adjoint(self.C[:, None] * lq)         # L^T C L q, owned cells
        _force(self.g, self.cell_dofs, r, out)
        self._lq, self._dt = lq, geo.dt

    @property
    def heat(self) -> np.ndarray:
        """dt C_c |(L q)_c|^2 / m_c of the last :meth:`cell_force` (0 where m_c = 0)."""
        if self._lq is None:
            return np.zeros_like(self.m)
        lq = self._lq
        return np.where(self.m > 0, self._dt * self.C * np.sum(lq * lq, axis=1) / self._m_safe,
                        0.0)

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """theta dt C_c sum_k gamma_kv^2 l (l = the filter's rough diagonal of L^T L,
        :attr:`~flipfem.grid.physics.gridscale.GridScaleFilter.diagonal`) on the diagonal of the
        vertex blocks."""
        w = (self.filter.diagonal * theta * dt) * self.C[:, None] * np.sum(self.g**2, axis=1)
        diag = np.bincount(self.cell_dofs.ravel(), weights=w.ravel(), minlength=out.shape[0])
        for i in range(self.d):
            out[:, i, i] += diag
