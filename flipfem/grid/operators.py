"""The conjugate staggered operators of the Lagrangian grid (Pracht & Brackbill; Sulsky).

Vertex fields (velocity, force) are Q1, cell fields (density, pressure, energy) DG0. All
operators come from one geometric quantity of each cell c and vertex v,

    A_cv = dV_c / dx_v = integral over c of grad S_v dx,

computed exactly for bilinear/trilinear cells with the 2^d-point Gauss rule in natural
coordinates (A_cv = sum_q w_q cof(J_q) grad_xi N_v(xi_q), cof(J) = det(J) J^-T; the integrand
has degree <= 3 per direction, so 2 points per direction are exact). Then

    divergence (vertex -> cell):   (div u)_c = (1 / V_c) sum_v A_cv . u_v
    gradient   (cell -> vertex):   (G p)_v   = -sum_c p_c A_cv

are adjoint, sum_c V_c p_c (div u)_c = -sum_v u_v . (G p)_v, exactly, so pressure forces
conserve momentum (sum_v A_cv = 0: a rigid translation leaves V_c unchanged) and their work
is the p dV of the cells.

Over a step the mesh moves from x^n to x^{n+1} = x^n + dt u^theta; the *step-averaged*
operator  Abar = (A(x^n) + 4 A(x^{n+1/2}) + A(x^{n+1})) / 6  (Simpson) satisfies
sum_v Abar_cv . (x_v^{n+1} - x_v^n) = V_c^{n+1} - V_c^n exactly, since V_c is a polynomial of
degree d in the vertex positions. Forces built with Abar therefore do exactly the work that
the cells' p dV takes from the internal energy: total energy is conserved to solver tolerance.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _volume_gradients2(xc, vol, grad):
    g0, g1 = 0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)
    n = xc.shape[0]
    for c in range(n):
        vol[c] = 0.0
        for v in range(4):
            grad[c, v, 0] = 0.0
            grad[c, v, 1] = 0.0
        for q in range(4):
            s = g0 if (q & 1) == 0 else g1
            t = g0 if (q & 2) == 0 else g1
            # dN_v/ds, dN_v/dt for v = a + 2b
            ds0, ds1, ds2, ds3 = -(1 - t), (1 - t), -t, t
            dt0, dt1, dt2, dt3 = -(1 - s), -s, (1 - s), s
            j00 = ds0 * xc[c, 0, 0] + ds1 * xc[c, 1, 0] + ds2 * xc[c, 2, 0] + ds3 * xc[c, 3, 0]
            j10 = ds0 * xc[c, 0, 1] + ds1 * xc[c, 1, 1] + ds2 * xc[c, 2, 1] + ds3 * xc[c, 3, 1]
            j01 = dt0 * xc[c, 0, 0] + dt1 * xc[c, 1, 0] + dt2 * xc[c, 2, 0] + dt3 * xc[c, 3, 0]
            j11 = dt0 * xc[c, 0, 1] + dt1 * xc[c, 1, 1] + dt2 * xc[c, 2, 1] + dt3 * xc[c, 3, 1]
            vol[c] += 0.25 * (j00 * j11 - j01 * j10)
            # cof(J) = [[j11, -j10], [-j01, j00]]; dV/dx_v = cof(J) grad_xi N_v
            for v in range(4):
                ds = ds0 if v == 0 else ds1 if v == 1 else ds2 if v == 2 else ds3
                dtv = dt0 if v == 0 else dt1 if v == 1 else dt2 if v == 2 else dt3
                grad[c, v, 0] += 0.25 * (j11 * ds - j10 * dtv)
                grad[c, v, 1] += 0.25 * (-j01 * ds + j00 * dtv)


@njit(cache=True)
def _volume_gradients3(xc, vol, grad):
    g0, g1 = 0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)
    n = xc.shape[0]
    dn = np.empty((8, 3))
    j = np.empty((3, 3))
    for c in range(n):
        vol[c] = 0.0
        for v in range(8):
            for i in range(3):
                grad[c, v, i] = 0.0
        for q in range(8):
            s = g0 if (q & 1) == 0 else g1
            t = g0 if (q & 2) == 0 else g1
            r = g0 if (q & 4) == 0 else g1
            for v in range(8):
                a, b, e = v & 1, (v >> 1) & 1, (v >> 2) & 1
                fs = s if a else 1 - s
                ft = t if b else 1 - t
                fr = r if e else 1 - r
                dn[v, 0] = (1.0 if a else -1.0) * ft * fr
                dn[v, 1] = fs * (1.0 if b else -1.0) * fr
                dn[v, 2] = fs * ft * (1.0 if e else -1.0)
            j[:, :] = 0.0
            for v in range(8):
                for i in range(3):
                    for k in range(3):
                        j[i, k] += xc[c, v, i] * dn[v, k]
            c00 = j[1, 1] * j[2, 2] - j[1, 2] * j[2, 1]
            c01 = j[1, 2] * j[2, 0] - j[1, 0] * j[2, 2]
            c02 = j[1, 0] * j[2, 1] - j[1, 1] * j[2, 0]
            c10 = j[0, 2] * j[2, 1] - j[0, 1] * j[2, 2]
            c11 = j[0, 0] * j[2, 2] - j[0, 2] * j[2, 0]
            c12 = j[0, 1] * j[2, 0] - j[0, 0] * j[2, 1]
            c20 = j[0, 1] * j[1, 2] - j[0, 2] * j[1, 1]
            c21 = j[0, 2] * j[1, 0] - j[0, 0] * j[1, 2]
            c22 = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
            vol[c] += 0.125 * (j[0, 0] * c00 + j[0, 1] * c01 + j[0, 2] * c02)
            for v in range(8):
                grad[c, v, 0] += 0.125 * (c00 * dn[v, 0] + c01 * dn[v, 1] + c02 * dn[v, 2])
                grad[c, v, 1] += 0.125 * (c10 * dn[v, 0] + c11 * dn[v, 1] + c12 * dn[v, 2])
                grad[c, v, 2] += 0.125 * (c20 * dn[v, 0] + c21 * dn[v, 1] + c22 * dn[v, 2])


def volume_gradients(xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell volumes and A_cv = dV_c/dx_v of cells with vertex positions ``xc``.

    Args:
        xc: shape (n_cells, 2^d, d), vertices in tensor-product order.

    Returns:
        V (n_cells,) and A (n_cells, 2^d, d).
    """
    xc = np.ascontiguousarray(xc, dtype=np.float64)
    n, nv, d = xc.shape
    vol = np.empty(n)
    grad = np.empty((n, nv, d))
    (_volume_gradients2 if d == 2 else _volume_gradients3)(xc, vol, grad)
    # V from the step's closed form (the Gauss rule's V differs by round-off): a step that
    # does not move the mesh then has V^{n+1} = V^n bit for bit. With the Gauss rule's V,
    # V^n / V^{n+1} was 1 - 2e-15 at rest, the same every step, and a uniform field at rest
    # grew off uniform by that every step (1.3e-12 of B0 after 1000 steps on a 16 x 8 box)
    _closed_volumes(xc, vol)
    return vol, grad


@njit(cache=True)
def _closed_volumes(xc, vol):
    """vol[c] = V(x_c) as :func:`step_geometry` and the compiled residual compute V^{n+1}."""
    if xc.shape[1] == 4:
        for c in range(xc.shape[0]):
            x = xc[c]
            vol[c] = 0.5 * ((x[3, 0] - x[0, 0]) * (x[2, 1] - x[1, 1])
                            - (x[3, 1] - x[0, 1]) * (x[2, 0] - x[1, 0]))
    else:
        m = np.empty((6, 3))
        for c in range(xc.shape[0]):
            _hex_moments(xc[c], m)
            vol[c] = _hex_volume(m)


def edge_vectors(xc: np.ndarray) -> np.ndarray:
    """Mean edge vector t_a of each cell along each logical direction a (the columns of the
    Jacobian of the trilinear map at the cell centre), shape (n_cells, d, d) as [c, a, i]."""
    d = xc.shape[2]
    out = np.empty((xc.shape[0], d, d))
    for a in range(d):
        lo = [v for v in range(2**d) if not (v >> a) & 1]
        out[:, a] = np.mean([xc[:, v | (1 << a)] - xc[:, v] for v in lo], axis=0)
    return out


@njit(cache=True)
def _step_geometry2(x0, ut, cell_dofs, dt, dx, v1, abar):
    # bilinear quadrilateral, vertices v = a + 2 b: V = (d1 x d2) / 2 with the diagonals
    # d1 = x3 - x0, d2 = x2 - x1, so A_3 = -A_0 = (d2_y, -d2_x) / 2, A_2 = -A_1 = (-d1_y, d1_x) / 2:
    # linear in x, hence Abar (Simpson) = A at the midpoint x0 + dx / 2
    # dx, v1 of shape (0, ...) / (0,): not stored (only Abar wanted)
    n = x0.shape[0]
    keep_dx, keep_v1 = dx.shape[0] > 0, v1.shape[0] > 0
    xh = np.empty((4, 2))
    x1 = np.empty((4, 2))
    for c in range(n):
        for v in range(4):
            dof = cell_dofs[c, v]
            for i in range(2):
                dxi = dt * ut[dof, i]
                if keep_dx:
                    dx[c, v, i] = dxi
                xh[v, i] = x0[c, v, i] + 0.5 * dxi
                x1[v, i] = x0[c, v, i] + dxi
        if keep_v1:
            v1[c] = 0.5 * ((x1[3, 0] - x1[0, 0]) * (x1[2, 1] - x1[1, 1])
                           - (x1[3, 1] - x1[0, 1]) * (x1[2, 0] - x1[1, 0]))
        d1x, d1y = xh[3, 0] - xh[0, 0], xh[3, 1] - xh[0, 1]
        d2x, d2y = xh[2, 0] - xh[1, 0], xh[2, 1] - xh[1, 1]
        abar[c, 3, 0] = 0.5 * d2y
        abar[c, 3, 1] = -0.5 * d2x
        abar[c, 0, 0] = -0.5 * d2y
        abar[c, 0, 1] = 0.5 * d2x
        abar[c, 2, 0] = -0.5 * d1y
        abar[c, 2, 1] = 0.5 * d1x
        abar[c, 1, 0] = 0.5 * d1y
        abar[c, 1, 1] = -0.5 * d1x


@njit(cache=True, inline="always")
def cell_velocity_gradient(u, a, dofs, g):
    """g = sum_v u_{dofs[v]} (x) a_v (d x d): V_c times the cell's velocity gradient, for the
    gradients ``a`` (2^d, d) of the cell volume (A_cv, or Abar_cv at a step's geometry)."""
    d = g.shape[0]
    for i in range(d):
        for j in range(d):
            g[i, j] = 0.0
    for v in range(a.shape[0]):
        dof = dofs[v]
        for i in range(d):
            for j in range(d):
                g[i, j] += u[dof, i] * a[v, j]


@njit(cache=True, inline="always")
def _cross_add(a, b, w, out):
    """out += w (a x b) for 3-vectors."""
    out[0] += w * (a[1] * b[2] - a[2] * b[1])
    out[1] += w * (a[2] * b[0] - a[0] * b[2])
    out[2] += w * (a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _hex_moments(x, m):
    """The coefficients of the trilinear map x(s, t, r) = a + B s + C t + D r + E s t + F t r
    + G r s + H s t r on [-1, 1]^3 that the volume depends on: m[k] = (1/8) sum_v P_kv x_v,
    P = (s_v, t_v, r_v, s_v t_v, t_v r_v, r_v s_v) the vertices' sign patterns, (6, 3)."""
    for k in range(6):
        for i in range(3):
            m[k, i] = 0.0
    for v in range(8):
        s = 1.0 if v & 1 else -1.0
        t = 1.0 if v & 2 else -1.0
        r = 1.0 if v & 4 else -1.0
        for i in range(3):
            xi = 0.125 * x[v, i]
            m[0, i] += s * xi
            m[1, i] += t * xi
            m[2, i] += r * xi
            m[3, i] += s * t * xi
            m[4, i] += t * r * xi
            m[5, i] += r * s * xi


@njit(cache=True, inline="always")
def _triple(a, b, c):
    """a . (b x c) for 3-vectors."""
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


@njit(cache=True, inline="always")
def _hex_volume(m):
    """V = 8 B.(C x D) + (8/3) [B.(E x G) + C.(F x E) + D.(G x F)] of moments ``m``."""
    B, C, D, E, F, G = m[0], m[1], m[2], m[3], m[4], m[5]
    return 8.0 * _triple(B, C, D) + (8.0 / 3.0) * (_triple(B, E, G) + _triple(C, F, E)
                                                   + _triple(D, G, F))


@njit(cache=True, inline="always")
def _hex_gradient_terms(m, w, q):
    """q += w dV/dm / 8 (the quadratic part of A_cv per moment), q (6, 3):
    dV/dB / 8 = C x D + E x G / 3, dV/dC / 8 = D x B + F x E / 3, dV/dD / 8 = B x C + G x F / 3,
    dV/dE / 8 = (G x B + C x F) / 3, dV/dF / 8 = (E x C + D x G) / 3,
    dV/dG / 8 = (B x E + F x D) / 3."""
    B, C, D, E, F, G = m[0], m[1], m[2], m[3], m[4], m[5]
    w3 = w / 3.0
    _cross_add(C, D, w, q[0])
    _cross_add(E, G, w3, q[0])
    _cross_add(D, B, w, q[1])
    _cross_add(F, E, w3, q[1])
    _cross_add(B, C, w, q[2])
    _cross_add(G, F, w3, q[2])
    _cross_add(G, B, w3, q[3])
    _cross_add(C, F, w3, q[3])
    _cross_add(E, C, w3, q[4])
    _cross_add(D, G, w3, q[4])
    _cross_add(B, E, w3, q[5])
    _cross_add(F, D, w3, q[5])


@njit(cache=True, inline="always")
def _hex_assemble(q, A):
    """A_v = sum_k P_kv q_k (8, 3) from the per-moment terms ``q`` (6, 3)."""
    for v in range(8):
        s = 1.0 if v & 1 else -1.0
        t = 1.0 if v & 2 else -1.0
        r = 1.0 if v & 4 else -1.0
        for i in range(3):
            A[v, i] = (s * q[0, i] + t * q[1, i] + r * q[2, i] + s * t * q[3, i]
                       + t * r * q[4, i] + r * s * q[5, i])


@njit(cache=True, inline="always")
def hex_step(x0c, dxc, mh, dm, q, abar):
    """V(x0 + dx) and the step-averaged Abar of one hexahedron, closed form; returns V1.

    V is cubic and A = dV/dx quadratic in the moments m (linear in x), so along
    m(s) = m0 + s dm the exact average int_0^1 A ds (= Simpson's rule) is
    A(m_h) + A_2(dm) / 12, m_h = m0 + dm / 2, A_2 the quadratic form alone. Scratch arrays:
    mh, dm, q (6, 3); abar (8, 3) is written.
    """
    _hex_moments(dxc, dm)
    _hex_moments(x0c, mh)
    for k in range(6):
        for i in range(3):
            mh[k, i] += 0.5 * dm[k, i]
            q[k, i] = 0.0
    _hex_gradient_terms(mh, 1.0, q)
    _hex_gradient_terms(dm, 1.0 / 12.0, q)
    _hex_assemble(q, abar)
    for k in range(6):  # m1 = m_h + dm / 2
        for i in range(3):
            mh[k, i] += 0.5 * dm[k, i]
    return _hex_volume(mh)


@njit(cache=True, inline="always")
def hex_step_moments(m0c, dxc, mh, dm, q, abar):
    """:func:`hex_step` from the moments m0c (6, 3) of x0 (:func:`hex_moments`)."""
    _hex_moments(dxc, dm)
    for k in range(6):
        for i in range(3):
            mh[k, i] = m0c[k, i] + 0.5 * dm[k, i]
            q[k, i] = 0.0
    _hex_gradient_terms(mh, 1.0, q)
    _hex_gradient_terms(dm, 1.0 / 12.0, q)
    _hex_assemble(q, abar)
    for k in range(6):
        for i in range(3):
            mh[k, i] += 0.5 * dm[k, i]
    return _hex_volume(mh)


@njit(cache=True)
def _hex_moments_all(xc, m):
    for c in range(xc.shape[0]):
        _hex_moments(xc[c], m[c])


def hex_moments(xc: np.ndarray) -> np.ndarray:
    """The moments B, C, D, E, F, G of hexahedra ``xc`` (n, 8, 3) that their volume depends
    on (:func:`hex_step`), shape (n, 6, 3)."""
    xc = np.ascontiguousarray(xc, dtype=np.float64)
    m = np.empty((xc.shape[0], 6, 3))
    _hex_moments_all(xc, m)
    return m


@njit(cache=True)
def _step_geometry3(x0, ut, cell_dofs, dt, dx, v1, abar):
    # dx, v1 of shape (0, ...) / (0,): not stored (only Abar wanted)
    n = x0.shape[0]
    keep_dx, keep_v1 = dx.shape[0] > 0, v1.shape[0] > 0
    mh = np.empty((6, 3))
    dm = np.empty((6, 3))
    q = np.empty((6, 3))
    dxc = np.empty((8, 3))
    for c in range(n):
        for v in range(8):
            dof = cell_dofs[c, v]
            for i in range(3):
                dxc[v, i] = dt * ut[dof, i]
                if keep_dx:
                    dx[c, v, i] = dxc[v, i]
        vol = hex_step(x0[c], dxc, mh, dm, q, abar[c])
        if keep_v1:
            v1[c] = vol


@njit(cache=True)
def _step_geometry3_quadrature(x0, a0, ut, cell_dofs, dt, dx, v1, abar):
    n, nv, d = x0.shape
    xh = np.empty_like(x0)
    x1 = np.empty_like(x0)
    for c in range(n):
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                dxi = dt * ut[dof, i]
                dx[c, v, i] = dxi
                xh[c, v, i] = x0[c, v, i] + 0.5 * dxi
                x1[c, v, i] = x0[c, v, i] + dxi
    vh = np.empty(n)
    ah = np.empty_like(x0)
    a1 = np.empty_like(x0)
    _volume_gradients3(xh, vh, ah)
    _volume_gradients3(x1, v1, a1)
    for c in range(n):
        for v in range(nv):
            for i in range(d):
                abar[c, v, i] = (a0[c, v, i] + 4.0 * ah[c, v, i] + a1[c, v, i]) / 6.0


def step_abar(x0: np.ndarray, ut: np.ndarray, cell_dofs: np.ndarray, dt: float,
              out: np.ndarray) -> np.ndarray:
    """The Abar of :func:`step_geometry` alone, written into ``out`` (n_cells, 2^d, d) (the
    same arithmetic: bit-identical), without forming dx or V^{n+1}."""
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    ut = np.ascontiguousarray(ut, dtype=np.float64)
    none = np.empty((0, *x0.shape[1:]))
    kernel = _step_geometry2 if x0.shape[2] == 2 else _step_geometry3
    kernel(x0, ut, cell_dofs, float(dt), none, np.empty(0), out)
    return out


def step_geometry(x0: np.ndarray, a0: np.ndarray, ut: np.ndarray, cell_dofs: np.ndarray,
                  dt: float):
    """The moved mesh of a step with vertex velocity ``ut`` (local array (n_dofs, d)):
    dx_cv = dt u_v over the vertices v of each cell, V_c^{n+1} = V_c(x0 + dx) and the
    Simpson-averaged Abar = (A(x0) + 4 A(x0 + dx / 2) + A(x0 + dx)) / 6 (``a0`` = A(x0)),
    in one pass: the same quantities as :func:`step_averaged`, equal to round-off.

    In 2D V_c is quadratic in the vertex positions, V = (d1 x d2) / 2 with the cell's
    diagonals d1 = x_3 - x_0, d2 = x_2 - x_1 (vertex order a + 2 b), so A_cv is linear in
    them and Abar = A(x0 + dx / 2) exactly: both come in closed form. In 3D too
    (:func:`hex_step`): with the moments B, C, D (linear), E, F, G (bilinear) of the trilinear
    map on [-1, 1]^3, V = 8 B.(C x D) + (8/3) [B.(E x G) + C.(F x E) + D.(G x F)] (the
    s t r moment does not enter), A_cv its gradient, about a fifth of the work of the
    Gauss rule (:func:`step_geometry_quadrature`, which ``a0`` is not needed for here).

    Returns:
        dx (n_cells, 2^d, d), V1 (n_cells,), Abar (n_cells, 2^d, d).
    """
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    ut = np.ascontiguousarray(ut, dtype=np.float64)
    dx = np.empty_like(x0)
    v1 = np.empty(x0.shape[0])
    abar = np.empty_like(x0)
    if x0.shape[2] == 2:
        _step_geometry2(x0, ut, cell_dofs, float(dt), dx, v1, abar)
    else:
        _step_geometry3(x0, ut, cell_dofs, float(dt), dx, v1, abar)
    return dx, v1, abar


def step_geometry_quadrature(x0: np.ndarray, a0: np.ndarray, ut: np.ndarray,
                             cell_dofs: np.ndarray, dt: float):
    """:func:`step_geometry` with the 3D Abar from the Gauss-rule kernels of
    :func:`volume_gradients` at x0 + dx / 2 and x0 + dx and ``a0`` (Simpson): the previous
    implementation, kept as the reference of the closed form (2D: the same closed form)."""
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    ut = np.ascontiguousarray(ut, dtype=np.float64)
    if x0.shape[2] == 2:
        return step_geometry(x0, a0, ut, cell_dofs, dt)
    dx = np.empty_like(x0)
    v1 = np.empty(x0.shape[0])
    abar = np.empty_like(x0)
    _step_geometry3_quadrature(x0, np.ascontiguousarray(a0, dtype=np.float64), ut, cell_dofs,
                               float(dt), dx, v1, abar)
    return dx, v1, abar


def step_averaged(x0: np.ndarray, dx: np.ndarray):
    """Volumes at both ends of a move x0 -> x0 + dx and the Simpson-averaged A over it.

    Returns:
        V0, V1 (n_cells,), Abar (n_cells, 2^d, d) with sum_v Abar_cv . dx_cv = V1 - V0.
    """
    v0, a0 = volume_gradients(x0)
    _, ah = volume_gradients(x0 + 0.5 * dx)
    v1, a1 = volume_gradients(x0 + dx)
    return v0, v1, (a0 + 4.0 * ah + a1) / 6.0


def divergence(A: np.ndarray, V: np.ndarray, u_cells: np.ndarray) -> np.ndarray:
    """(div u)_c = (1/V_c) sum_v A_cv . u_v, with u_cells (n_cells, 2^d, d) the cell's vertex
    values."""
    return np.einsum("cvi,cvi->c", A, u_cells) / V


def cell_to_vertex(A: np.ndarray, p: np.ndarray, cell_dofs: np.ndarray, out: np.ndarray) -> None:
    """Accumulate sum_c p_c A_cv into the local vertex array ``out`` (n_dofs, d): the force of
    cell pressures p (minus the discrete pressure gradient). Ghost entries then need a reverse
    scatter."""
    _cell_to_vertex(np.ascontiguousarray(A, dtype=np.float64),
                    np.ascontiguousarray(p, dtype=np.float64), cell_dofs, out)


@njit(cache=True)
def _cell_to_vertex(A, p, cell_dofs, out):
    # the sums of np.bincount per component (from zero, in cell-vertex order), then added
    n, nv, d = A.shape
    acc = np.zeros((out.shape[0], d))
    for c in range(n):
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                acc[dof, i] += A[c, v, i] * p[c]
    for k in range(out.shape[0]):
        for i in range(d):
            out[k, i] += acc[k, i]


def metric_to_vertex(H: np.ndarray, A: np.ndarray, p: np.ndarray, cell_dofs: np.ndarray,
                     out: np.ndarray) -> None:
    """Accumulate sum_c p_c H_c A_cv into ``out`` (n_dofs, d), H (n_cells, d, d) a per-cell
    matrix: :func:`cell_to_vertex` of the vectors H_c A_cv without holding them (an
    (n_cells, 2^d, d) array). Ghost entries then need a reverse scatter."""
    _metric_to_vertex(np.ascontiguousarray(H, dtype=np.float64),
                      np.ascontiguousarray(A, dtype=np.float64),
                      np.ascontiguousarray(p, dtype=np.float64), cell_dofs, out)


@njit(cache=True)
def _metric_to_vertex(H, A, p, cell_dofs, out):
    n, nv, d = A.shape
    acc = np.zeros((out.shape[0], d))
    for c in range(n):
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                t = 0.0
                for j in range(d):
                    t += H[c, i, j] * A[c, v, j]
                acc[dof, i] += t * p[c]
    for k in range(out.shape[0]):
        for i in range(d):
            out[k, i] += acc[k, i]


def vertex_divergence(A: np.ndarray, b: np.ndarray, cell_dofs: np.ndarray,
                      out: np.ndarray) -> None:
    """Accumulate the conjugate divergence of a cell vector field, (D b)_v = sum_c A_cv . b_c,
    into the local vertex array ``out`` (n_dofs,). It is the adjoint of :func:`cell_gradient`:
    sum_v phi_v (D b)_v = sum_c V_c b_c . (G phi)_c. Ghost entries need a reverse scatter."""
    out += np.bincount(cell_dofs.ravel(), weights=np.einsum("cvi,ci->cv", A, b).ravel(),
                       minlength=out.shape[0])


def cell_gradient(A: np.ndarray, V: np.ndarray, phi: np.ndarray,
                  cell_dofs: np.ndarray) -> np.ndarray:
    """Cell-average gradient of a vertex field, (G phi)_c = (1/V_c) sum_v phi_v A_cv,
    shape (n_cells, d); exact for linear phi."""
    return np.einsum("cvi,cv->ci", A, phi[cell_dofs]) / V[:, None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; in 2D the z component a_x b_y - a_y b_x, shape (..., 1)."""
    if a.shape[-1] == 2:
        return (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])[..., None]
    return np.cross(a, b)


def curl_components(d: int) -> int:
    """Components of a vertex curl: J = curl B is J_z (1) in 2D, a vector (3) in 3D."""
    return 1 if d == 2 else 3


def vertex_curl(A: np.ndarray, b: np.ndarray, cell_dofs: np.ndarray, out: np.ndarray) -> None:
    """Accumulate the conjugate curl of a cell vector field,

        (C b)_v = -sum_c A_cv x b_c     (= integral of S_v curl b for piecewise-constant b),

    into the local vertex array ``out`` (n_dofs, 1 in 2D / 3 in 3D): the vertex current
    J_v = (C B)_v / V_v. It is the adjoint of :func:`cell_curl`:
    sum_v E_v . (C b)_v = sum_c V_c b_c . (curl E)_c. Ghost entries need a reverse scatter."""
    contrib = -_cross(A, b[:, None, :])                       # (n, 2^d, nc)
    for i in range(contrib.shape[2]):
        out[:, i] += np.bincount(cell_dofs.ravel(), weights=contrib[:, :, i].ravel(),
                                 minlength=out.shape[0])


def cell_vertex_dot(V: np.ndarray, B: np.ndarray, f: np.ndarray, cell_dofs: np.ndarray) -> float:
    """sum_c V_c B_c . (Pi f)_c over the local cells, Pi f the mean of the vertex field f over
    the cell's 2^d vertices (the exact cell average of a trilinear field on a parallelepiped):
    the pairing of a cell field with a vertex field used by int J . B, the helicity
    int A . B and the resistive int E . B. Local: the caller sums over ranks."""
    return float(np.sum(V * np.sum(B * f[cell_dofs].mean(axis=1), axis=1)))


def cell_curl(A: np.ndarray, V: np.ndarray, E: np.ndarray, cell_dofs: np.ndarray) -> np.ndarray:
    """Cell average of the curl of a vertex field, (curl E)_c = (1/V_c) sum_v A_cv x E_v,
    shape (n_cells, d); E has 1 component (E_z) in 2D, 3 in 3D. Exact for linear E."""
    Ec = E[cell_dofs]                                         # (n, 2^d, nc)
    if A.shape[2] == 2:
        c = np.stack([np.einsum("cv,cv->c", A[:, :, 1], Ec[:, :, 0]),
                      -np.einsum("cv,cv->c", A[:, :, 0], Ec[:, :, 0])], axis=1)
    else:
        c = np.cross(A, Ec).sum(axis=1)
    return c / V[:, None]
