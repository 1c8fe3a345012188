"""Registry of particle shape functions in natural coordinates.

Every shape is a tensor product of 1D factors of ``s = xi_a`` (the particle's natural coordinate
in its cell, in [0, 1]):

- ``"trilinear"`` (vertex-centred, bilinear in 2D): factors ``(1 - s, s)`` on the cell's 2^d
  vertices; weight ``k`` of a particle is the one of vertex ``k = a + 2 b (+ 4 c)``.
- ``"quadratic_bspline"`` (cell-centred): weights of the cells at logical offsets -1, 0, +1 are the
  uniform quadratic b-spline of the distance to their centres in cell units,
  ``((1 - s)^2 / 2, 3/4 - (s - 1/2)^2, s^2 / 2)``.
- ``"ngp"`` (nearest grid point, cell-centred): ``(0, 1, 0)``; weight 1 on the particle's own cell,
  laid out on the same 3^d stencil as the b-spline so that callers are generic.

Cell-centred weights ``k = (o0+1) + 3 (o1+1) (+ 9 (o2+1))`` are ordered like the columns of the
logical neighbour table. At a wall, the weight of the missing outside cell is folded onto the
particle's own cell in that direction (mirror image of the ghost cell about the wall), which keeps
the partition of unity, so deposits conserve totals. Periodic wraps need nothing here (the
neighbour table wraps).
"""

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

_LINEAR, _BSPLINE2, _NGP = 0, 1, 2


@njit(cache=True)
def _factor(kind, s, k):
    """Weight ``k`` of the 1D factor of ``kind`` at ``s``."""
    if kind == _LINEAR:
        return s if k == 1 else 1.0 - s
    if kind == _BSPLINE2:
        if k == 0:
            return 0.5 * (1.0 - s) * (1.0 - s)
        if k == 1:
            return 0.75 - (s - 0.5) * (s - 0.5)
        return 0.5 * s * s
    return 1.0 if k == 1 else 0.0  # _NGP


@njit(cache=True, parallel=True)
def _tensor_weights(kind, m, fold, xi, wall_lo, wall_hi):
    """``w[p, k] = prod_a f_a(k_a)``, ``k = sum_a k_a m^a``, 1D factors f_a with m weights."""
    n, d = xi.shape
    f = np.empty((n, d, m))  # per-particle 1D factors, allocated once
    w = np.empty((n, m**d))
    for p in prange(n):
        for a in range(d):
            for k in range(m):
                f[p, a, k] = _factor(kind, xi[p, a], k)
            if fold and wall_lo[p, a]:
                f[p, a, 1] += f[p, a, 0]
                f[p, a, 0] = 0.0
            if fold and wall_hi[p, a]:
                f[p, a, 1] += f[p, a, m - 1]
                f[p, a, m - 1] = 0.0
        for k in range(m**d):
            q = k
            prod = 1.0
            for a in range(d):
                prod *= f[p, a, q % m]
                q //= m
            w[p, k] = prod
    return w


@njit(cache=True, parallel=True)
def _trilinear_grad(xi):
    """``g[p, v, j] = dN_v/dxi_j = prod_{a != j} (xi_a or 1 - xi_a) * (+1 or -1)``."""
    n, d = xi.shape
    g = np.empty((n, 2**d, d))
    for p in prange(n):
        for v in range(2**d):
            for j in range(d):
                prod = 1.0
                for a in range(d):
                    bit = (v >> a) & 1
                    if a == j:
                        prod *= 1.0 if bit else -1.0
                    else:
                        prod *= xi[p, a] if bit else 1.0 - xi[p, a]
                g[p, v, j] = prod
    return g


def _as_xi(xi):
    xi = np.ascontiguousarray(xi, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] not in (2, 3):
        raise ValueError(f"xi must be (n, 2) or (n, 3), got {xi.shape}")
    return xi


def _as_wall(wall, shape, name):
    if wall is None:
        return np.zeros(shape, dtype=np.bool_)
    wall = np.ascontiguousarray(wall, dtype=np.bool_)
    if wall.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {wall.shape}")
    return wall


@dataclass(frozen=True)
class Shape:
    """A tensor-product shape function in natural coordinates.

    Attributes:
        name: registry key.
        centring: ``"vertex"`` (weights on the cell's 2^d vertices) or ``"cell"`` (weights on the
            3^d logical neighbour cells, neighbour-table order).
        kind: 1D factor code of the numba kernel.
    """

    name: str
    centring: str
    kind: int

    @property
    def width(self):
        """Number of 1D weights per direction (2 vertex-centred, 3 cell-centred)."""
        return 2 if self.centring == "vertex" else 3

    def support(self, d):
        """Number of weights per particle in dimension d: ``width**d``."""
        return self.width**d

    def weights(self, xi, wall_lo=None, wall_hi=None):
        """Weights ``W_k(xi_p) = prod_a f(xi_{p,a})_{k_a}`` of every particle.

        Args:
            xi: float64 (n, d) natural coordinates of the particles in their cells.
            wall_lo: optional bool (n, d), True where the particle's cell touches a wall on the
                low side of direction a. Cell-centred shapes then fold the weight of offset -1
                onto offset 0 in that direction; ignored by vertex-centred shapes.
            wall_hi: optional bool (n, d), same for the high side (offset +1 onto 0).

        Returns:
            float64 (n, support(d)) weights, summing to 1 over each row.
        """
        xi = _as_xi(xi)
        lo = _as_wall(wall_lo, xi.shape, "wall_lo")
        hi = _as_wall(wall_hi, xi.shape, "wall_hi")
        return _tensor_weights(self.kind, self.width, self.centring == "cell", xi, lo, hi)


SHAPES = {
    s.name: s
    for s in (
        Shape("trilinear", "vertex", _LINEAR),
        Shape("quadratic_bspline", "cell", _BSPLINE2),
        Shape("ngp", "cell", _NGP),
    )
}
"""Registered shapes by name."""


def get_shape(name):
    """The registered shape called ``name``; ValueError listing the registered names otherwise."""
    try:
        return SHAPES[name]
    except KeyError:
        raise ValueError(f"unknown shape {name!r}; registered: {', '.join(SHAPES)}") from None


def trilinear_grad_natural(xi):
    """Natural-coordinate gradient of the trilinear (bilinear in 2D) vertex shape functions.

    ``G[p, v, j] = dN_v / dxi_j (xi_p)``, ``N_v = prod_a (xi_a if bit_a(v) else 1 - xi_a)``,
    vertices in tensor-product order ``v = a + 2 b (+ 4 c)``.

    Args:
        xi: float64 (n, d) natural coordinates.

    Returns:
        float64 (n, 2**d, d) gradients.
    """
    return _trilinear_grad(_as_xi(xi))
