"""Natural-coordinate geometry of quadrilateral (2D) and hexahedral (3D) cells.

Vertex ``v`` of a cell sits at natural coordinates ``xi = (a, b[, c])`` with bits
``a, b, c in {0, 1}`` and ``v = a + 2 b (+ 4 c)`` (DOLFINx tensor-product order). The cell map is
the bilinear / trilinear interpolation of the vertex positions ``X_v``::

    x(xi) = sum_v N_v(xi) X_v,     N_v(xi) = prod_a (xi_a if bit_a(v) else 1 - xi_a),

with ``xi`` in ``[0, 1]^d``. All kernels are scalar numba code; the public functions dispatch on
``d = xi.shape[1]`` (or ``vertex_coords.shape[1]``). Array conventions:

- ``vertex_coords`` float64 ``(n_vertices, d)``, ``cell_vertices`` int32 ``(n_cells, 2**d)``;
- per point: ``cells`` int32 ``(n,)``, ``xi`` float64 ``(n, d)``, ``x`` float64 ``(n, d)``;
- ``neighbours`` int32 ``(n_cells, 3**d)``: column ``(o0+1) + 3 (o1+1) (+ 9 (o2+1))`` holds the
  local cell at logical offset ``o`` in ``{-1, 0, 1}^d``, or -1 (wall, or not on this rank);
- ``cell_ijk`` int32 ``(n_cells, d)``, ``ncells`` int64 ``(d,)``, ``period`` float64 ``(d, d)``
  (row ``a`` = translation of periodic direction ``a``, zeros if not periodic).
"""

import numpy as np
from numba import njit, prange

FOUND, LEFT_CELLS, FAILED = 0, 1, 2
"""walk_locate status codes: found; wanted neighbour is -1 (wall / other rank); failure."""

_CONVERGED, _OUTSIDE = 1, 2  # Newton states (0: failed)
_FAR = 1.0  # walk: Newton's xi gives the direction only within this distance of the cell
_HISTORY = 8  # walk: a return to one of the last _HISTORY cells visited is a cycle
_RELAX = 10.0  # eps growth factor on a cycle (round-off ping-pong across a face)
_MAX_RELAX = 4  # at most _MAX_RELAX relaxations


# --------------------------------------------------------------------------------------------
# scalar cell maps: x(xi) - o and J(xi) of one cell, o a reference point (for round-off)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _map2(vc, cv, c, a, b, o0, o1):
    """Bilinear map of quad ``c`` at ``(a, b)``: ``x - o`` and ``J_ij = dx_i/dxi_j``."""
    x0 = x1 = j00 = j01 = j10 = j11 = 0.0
    for v in range(4):
        n = cv[c, v]
        X = vc[n, 0] - o0
        Y = vc[n, 1] - o1
        fa, da = (a, 1.0) if v & 1 else (1.0 - a, -1.0)
        fb, db = (b, 1.0) if v & 2 else (1.0 - b, -1.0)
        w, wa, wb = fa * fb, da * fb, fa * db
        x0 += w * X
        x1 += w * Y
        j00 += wa * X
        j01 += wb * X
        j10 += wa * Y
        j11 += wb * Y
    return x0, x1, j00, j01, j10, j11


@njit(cache=True)
def _map3(vc, cv, c, a, b, g, o0, o1, o2):
    """Trilinear map of hex ``c`` at ``(a, b, g)``: ``x - o`` (3) and ``J`` row-major (9)."""
    x0 = x1 = x2 = 0.0
    j00 = j01 = j02 = j10 = j11 = j12 = j20 = j21 = j22 = 0.0
    for v in range(8):
        n = cv[c, v]
        X = vc[n, 0] - o0
        Y = vc[n, 1] - o1
        Z = vc[n, 2] - o2
        fa, da = (a, 1.0) if v & 1 else (1.0 - a, -1.0)
        fb, db = (b, 1.0) if v & 2 else (1.0 - b, -1.0)
        fg, dg = (g, 1.0) if v & 4 else (1.0 - g, -1.0)
        w, wa, wb, wg = fa * fb * fg, da * fb * fg, fa * db * fg, fa * fb * dg
        x0 += w * X
        x1 += w * Y
        x2 += w * Z
        j00 += wa * X
        j01 += wb * X
        j02 += wg * X
        j10 += wa * Y
        j11 += wb * Y
        j12 += wg * Y
        j20 += wa * Z
        j21 += wb * Z
        j22 += wg * Z
    return x0, x1, x2, j00, j01, j02, j10, j11, j12, j20, j21, j22


# --------------------------------------------------------------------------------------------
# Newton inversion of one point in one cell
# --------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _newton2(vc, cv, c, y0, y1, tol, max_iter, far):
    """Solve ``x(xi) = y`` in quad ``c`` by Newton from ``xi = 1/2``: returns ``(a, b, state)``.

    ``state`` is CONVERGED (``|dxi|_inf < tol``) or 0 (failed). With a finite ``far`` (walk
    mode) Newton also stops, with state 0, when an iterate is more than ``far`` outside
    [0, 1]^d (far from the cell the extrapolated map may fold: spurious roots, or none), and
    with state OUTSIDE when the iterate is outside [0, 1]^d by more than twice its last step:
    the remaining correction cannot bring it back inside.
    """
    n0 = cv[c, 0]
    o0, o1 = vc[n0, 0], vc[n0, 1]  # residual relative to vertex 0: round-off ~ cell size
    t0, t1 = y0 - o0, y1 - o1
    a = b = 0.5
    for _ in range(max_iter):
        x0, x1, j00, j01, j10, j11 = _map2(vc, cv, c, a, b, o0, o1)
        det = j00 * j11 - j01 * j10
        r0, r1 = t0 - x0, t1 - x1
        da = (j11 * r0 - j01 * r1) / det
        db = (j00 * r1 - j10 * r0) / det
        a += da
        b += db
        if not (np.isfinite(a) and np.isfinite(b)):
            return a, b, 0
        err = max(abs(da), abs(db))
        if err < tol:
            return a, b, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0)
        if out > far:
            return a, b, 0
        if out > 2.0 * err and far < np.inf:
            return a, b, _OUTSIDE
    return a, b, 0


@njit(cache=True, error_model="numpy")
def _newton3(vc, cv, c, y0, y1, y2, tol, max_iter, far):
    """Solve ``x(xi) = y`` in hex ``c`` by Newton: returns ``(a, b, g, state)`` (see _newton2)."""
    n0 = cv[c, 0]
    o0, o1, o2 = vc[n0, 0], vc[n0, 1], vc[n0, 2]
    t0, t1, t2 = y0 - o0, y1 - o1, y2 - o2
    a = b = g = 0.5
    for _ in range(max_iter):
        x0, x1, x2, j00, j01, j02, j10, j11, j12, j20, j21, j22 = _map3(
            vc, cv, c, a, b, g, o0, o1, o2
        )
        r0, r1, r2 = t0 - x0, t1 - x1, t2 - x2
        # dxi = J^-1 r by cofactors (Cramer)
        c00 = j11 * j22 - j12 * j21
        c01 = j12 * j20 - j10 * j22
        c02 = j10 * j21 - j11 * j20
        det = j00 * c00 + j01 * c01 + j02 * c02
        da = (c00 * r0 + (j02 * j21 - j01 * j22) * r1 + (j01 * j12 - j02 * j11) * r2) / det
        db = (c01 * r0 + (j00 * j22 - j02 * j20) * r1 + (j02 * j10 - j00 * j12) * r2) / det
        dg = (c02 * r0 + (j01 * j20 - j00 * j21) * r1 + (j00 * j11 - j01 * j10) * r2) / det
        a += da
        b += db
        g += dg
        if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(g)):
            return a, b, g, 0
        err = max(abs(da), abs(db), abs(dg))
        if err < tol:
            return a, b, g, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0, -g, g - 1.0)
        if out > far:
            return a, b, g, 0
        if out > 2.0 * err and far < np.inf:
            return a, b, g, _OUTSIDE
    return a, b, g, 0


@njit(cache=True, parallel=True)
def _centre_maps(vc, cv):
    """Per cell, what the first Newton iteration of _newton2/_newton3 evaluates (it starts at
    ``xi = 1/2``): vertex 0 ``o`` (d), ``x(1/2) - o`` (d) and ``J(1/2)`` row-major (d^2)."""
    n = cv.shape[0]
    d = vc.shape[1]
    tab = np.empty((n, 2 * d + d * d))
    for c in prange(n):
        n0 = cv[c, 0]
        if d == 2:
            o0, o1 = vc[n0, 0], vc[n0, 1]
            r = _map2(vc, cv, c, 0.5, 0.5, o0, o1)
            tab[c, 0], tab[c, 1] = o0, o1
            for i in range(6):
                tab[c, 2 + i] = r[i]
        else:
            o0, o1, o2 = vc[n0, 0], vc[n0, 1], vc[n0, 2]
            r = _map3(vc, cv, c, 0.5, 0.5, 0.5, o0, o1, o2)
            tab[c, 0], tab[c, 1], tab[c, 2] = o0, o1, o2
            for i in range(12):
                tab[c, 3 + i] = r[i]
    return tab


@njit(cache=True, error_model="numpy")
def _newton2c(vc, cv, tab, c, y0, y1, tol, max_iter, far):
    """_newton2 with its first iteration's map from ``tab`` (_centre_maps): same results."""
    o0, o1 = tab[c, 0], tab[c, 1]
    t0, t1 = y0 - o0, y1 - o1
    a = b = 0.5
    for it in range(max_iter):
        if it == 0:
            x0, x1 = tab[c, 2], tab[c, 3]
            j00, j01, j10, j11 = tab[c, 4], tab[c, 5], tab[c, 6], tab[c, 7]
        else:
            x0, x1, j00, j01, j10, j11 = _map2(vc, cv, c, a, b, o0, o1)
        det = j00 * j11 - j01 * j10
        r0, r1 = t0 - x0, t1 - x1
        da = (j11 * r0 - j01 * r1) / det
        db = (j00 * r1 - j10 * r0) / det
        a += da
        b += db
        if not (np.isfinite(a) and np.isfinite(b)):
            return a, b, 0
        err = max(abs(da), abs(db))
        if err < tol:
            return a, b, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0)
        if out > far:
            return a, b, 0
        if out > 2.0 * err and far < np.inf:
            return a, b, _OUTSIDE
    return a, b, 0


@njit(cache=True, error_model="numpy")
def _newton3c(vc, cv, tab, c, y0, y1, y2, tol, max_iter, far):
    """_newton3 with its first iteration's map from ``tab`` (_centre_maps): same results."""
    o0, o1, o2 = tab[c, 0], tab[c, 1], tab[c, 2]
    t0, t1, t2 = y0 - o0, y1 - o1, y2 - o2
    a = b = g = 0.5
    for it in range(max_iter):
        if it == 0:
            x0, x1, x2 = tab[c, 3], tab[c, 4], tab[c, 5]
            j00, j01, j02 = tab[c, 6], tab[c, 7], tab[c, 8]
            j10, j11, j12 = tab[c, 9], tab[c, 10], tab[c, 11]
            j20, j21, j22 = tab[c, 12], tab[c, 13], tab[c, 14]
        else:
            x0, x1, x2, j00, j01, j02, j10, j11, j12, j20, j21, j22 = _map3(
                vc, cv, c, a, b, g, o0, o1, o2
            )
        r0, r1, r2 = t0 - x0, t1 - x1, t2 - x2
        c00 = j11 * j22 - j12 * j21
        c01 = j12 * j20 - j10 * j22
        c02 = j10 * j21 - j11 * j20
        det = j00 * c00 + j01 * c01 + j02 * c02
        da = (c00 * r0 + (j02 * j21 - j01 * j22) * r1 + (j01 * j12 - j02 * j11) * r2) / det
        db = (c01 * r0 + (j00 * j22 - j02 * j20) * r1 + (j02 * j10 - j00 * j12) * r2) / det
        dg = (c02 * r0 + (j01 * j20 - j00 * j21) * r1 + (j00 * j11 - j01 * j10) * r2) / det
        a += da
        b += db
        g += dg
        if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(g)):
            return a, b, g, 0
        err = max(abs(da), abs(db), abs(dg))
        if err < tol:
            return a, b, g, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0, -g, g - 1.0)
        if out > far:
            return a, b, g, 0
        if out > 2.0 * err and far < np.inf:
            return a, b, g, _OUTSIDE
    return a, b, g, 0


# --------------------------------------------------------------------------------------------
# vectorised kernels
# --------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def _push_forward(vc, cv, cells, xi):
    n, d = xi.shape
    x = np.empty((n, d))
    for p in prange(n):
        c = cells[p]
        if d == 2:
            x[p, 0], x[p, 1], _, _, _, _ = _map2(vc, cv, c, xi[p, 0], xi[p, 1], 0.0, 0.0)
        else:
            r = _map3(vc, cv, c, xi[p, 0], xi[p, 1], xi[p, 2], 0.0, 0.0, 0.0)
            x[p, 0], x[p, 1], x[p, 2] = r[0], r[1], r[2]
    return x


@njit(cache=True, parallel=True)
def _jacobian(vc, cv, cells, xi):
    n, d = xi.shape
    J = np.empty((n, d, d))
    for p in prange(n):
        c = cells[p]
        if d == 2:
            _, _, J[p, 0, 0], J[p, 0, 1], J[p, 1, 0], J[p, 1, 1] = _map2(
                vc, cv, c, xi[p, 0], xi[p, 1], 0.0, 0.0
            )
        else:
            r = _map3(vc, cv, c, xi[p, 0], xi[p, 1], xi[p, 2], 0.0, 0.0, 0.0)
            for i in range(3):
                for j in range(3):
                    J[p, i, j] = r[3 + 3 * i + j]
    return J


@njit(cache=True, parallel=True)
def _cell_volumes(vc, cv):
    """``V_c = sum_q det J(xi_q) / 2^d`` over the 2^d Gauss points ``1/2 +- 1/(2 sqrt 3)``."""
    n, nv = cv.shape
    lo = 0.5 - 0.5 / np.sqrt(3.0)
    hi = 0.5 + 0.5 / np.sqrt(3.0)
    vol = np.empty(n)
    for c in prange(n):
        s = 0.0
        for q in range(nv):
            a = hi if q & 1 else lo
            b = hi if q & 2 else lo
            if nv == 4:
                _, _, j00, j01, j10, j11 = _map2(vc, cv, c, a, b, 0.0, 0.0)
                s += j00 * j11 - j01 * j10
            else:
                g = hi if q & 4 else lo
                _, _, _, j00, j01, j02, j10, j11, j12, j20, j21, j22 = _map3(
                    vc, cv, c, a, b, g, 0.0, 0.0, 0.0
                )
                s += (
                    j00 * (j11 * j22 - j12 * j21)
                    + j01 * (j12 * j20 - j10 * j22)
                    + j02 * (j10 * j21 - j11 * j20)
                )
        vol[c] = s / nv
    return vol


@njit(cache=True)
def _solve(vc, cv, c, y, tol, max_iter, far, xi):
    """Newton inversion of point ``y`` (d,) in cell ``c`` into ``xi`` (d,); returns the state."""
    if y.shape[0] == 2:
        xi[0], xi[1], state = _newton2(vc, cv, c, y[0], y[1], tol, max_iter, far)
    else:
        xi[0], xi[1], xi[2], state = _newton3(vc, cv, c, y[0], y[1], y[2], tol, max_iter, far)
    return state


@njit(cache=True, parallel=True)
def _pull_back(vc, cv, cells, x, tol, max_iter):
    n, d = x.shape
    xi = np.empty((n, d))
    ok = np.empty(n, np.bool_)
    for p in prange(n):
        ok[p] = _solve(vc, cv, cells[p], x[p], tol, max_iter, np.inf, xi[p]) == _CONVERGED
    return xi, ok


@njit(cache=True)
def _xi_offsets(xi, lim, o):
    """``o_a = -1`` where ``xi_a < -lim``, ``+1`` where ``xi_a > 1 + lim``, else 0; any set?"""
    moved = False
    for a in range(xi.shape[0]):
        o[a] = -1 if xi[a] < -lim else (1 if xi[a] > 1.0 + lim else 0)
        moved |= o[a] != 0
    return moved


@njit(cache=True)
def _face_vertex(k, a, side):
    """Cell vertex with bit ``a`` equal to ``side`` and the other bits those of ``k``."""
    return (k & ((1 << a) - 1)) | (side << a) | ((k >> a) << (a + 1))


@njit(cache=True, inline="always", error_model="numpy")
def _beyond(vc, cv, c, a, side, y, m):
    """Signed distance of ``y`` outside the plane of face ``(a, side)`` of cell ``c``.

    The plane passes through the face centroid ``f``; its normal is the edge normal (2D) or the
    cross product of the face diagonals (3D), oriented away from the cell centroid ``m``.
    """
    if y.shape[0] == 2:
        p, q = cv[c, _face_vertex(0, a, side)], cv[c, _face_vertex(1, a, side)]
        n0, n1, n2 = vc[q, 1] - vc[p, 1], vc[p, 0] - vc[q, 0], 0.0
        f0, f1, f2 = 0.5 * (vc[p, 0] + vc[q, 0]), 0.5 * (vc[p, 1] + vc[q, 1]), 0.0
        s0, s1, s2 = y[0] - f0, y[1] - f1, 0.0
        t0, t1, t2 = f0 - m[0], f1 - m[1], 0.0
    else:
        v0, v1 = cv[c, _face_vertex(0, a, side)], cv[c, _face_vertex(1, a, side)]
        v2, v3 = cv[c, _face_vertex(2, a, side)], cv[c, _face_vertex(3, a, side)]
        d0, d1, d2 = vc[v3, 0] - vc[v0, 0], vc[v3, 1] - vc[v0, 1], vc[v3, 2] - vc[v0, 2]
        e0, e1, e2 = vc[v2, 0] - vc[v1, 0], vc[v2, 1] - vc[v1, 1], vc[v2, 2] - vc[v1, 2]
        n0, n1, n2 = d1 * e2 - d2 * e1, d2 * e0 - d0 * e2, d0 * e1 - d1 * e0
        f0 = 0.25 * (vc[v0, 0] + vc[v1, 0] + vc[v2, 0] + vc[v3, 0])
        f1 = 0.25 * (vc[v0, 1] + vc[v1, 1] + vc[v2, 1] + vc[v3, 1])
        f2 = 0.25 * (vc[v0, 2] + vc[v1, 2] + vc[v2, 2] + vc[v3, 2])
        s0, s1, s2 = y[0] - f0, y[1] - f1, y[2] - f2
        t0, t1, t2 = f0 - m[0], f1 - m[1], f2 - m[2]
    dist = (n0 * s0 + n1 * s1 + n2 * s2) / np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    return dist if n0 * t0 + n1 * t1 + n2 * t2 > 0.0 else -dist


@njit(cache=True, inline="always", error_model="numpy")
def _face_offsets(vc, cv, c, y, m, o):
    """Walk direction by face planes, into ``o`` (d,); ``m`` (d,) is scratch.

    ``o_a = +1 (-1)`` if ``y`` is outside the plane of the high (low) face of direction a (the
    farther one if both). If ``y`` is inside all planes (possible by a warped face), steps across
    the nearest face only, distances being measured in units of the cell width
    ``|f_hi - f_lo| = |J(1/2) e_a|`` (f the face centroids).
    """
    d = y.shape[0]
    nv = cv.shape[1]
    for i in range(d):
        m[i] = 0.0
        for v in range(nv):
            m[i] += vc[cv[c, v], i] / nv
    moved = False
    nearest, a_near, o_near = -np.inf, 0, 0
    for a in range(d):
        lo = _beyond(vc, cv, c, a, 0, y, m)
        hi = _beyond(vc, cv, c, a, 1, y, m)
        o[a] = 1 if hi > 0.0 and hi >= lo else (-1 if lo > 0.0 else 0)
        moved |= o[a] != 0
        w2 = 0.0
        for i in range(d):
            e = 0.0
            for v in range(nv):
                e += vc[cv[c, v], i] if (v >> a) & 1 else -vc[cv[c, v], i]
            w2 += (2.0 * e / nv) ** 2
        w = np.sqrt(w2)
        if max(lo, hi) / w > nearest:
            nearest, a_near, o_near = max(lo, hi) / w, a, (1 if hi >= lo else -1)
    if not moved:
        o[a_near] = o_near


@njit(cache=True)
def _step(nb, ijk, ncells, period, c, o, y):
    """Choose the logical step from cell ``c`` for wanted offsets ``o`` (int64 (d,), modified).

    Directions whose face neighbour is -1 are dropped when the full (diagonal) neighbour is
    missing. Applies the periodic shift to ``y`` (float (d,), in place). Returns
    ``(next_cell, blocked)``; ``next_cell = -1`` when no step is possible.
    """
    d = o.shape[0]
    col = 0
    stride = 1
    for a in range(d):
        col += (o[a] + 1) * stride
        stride *= 3
    centre = (stride - 1) // 2
    nxt = nb[c, col]
    blocked = False
    if nxt < 0:
        blocked = True
        col = centre
        stride = 1
        for a in range(d):
            if o[a] != 0 and nb[c, centre + o[a] * stride] < 0:
                o[a] = 0
            col += o[a] * stride
            stride *= 3
        nxt = -1 if col == centre else nb[c, col]
    if nxt >= 0:
        _shift(ijk, ncells, period, c, o, y)
    return nxt, blocked


@njit(cache=True)
def _shift(ijk, ncells, period, c, o, y):
    """Periodic shift of ``y`` for the step ``o`` from cell ``c``: ``-period[a]`` when it crosses
    the high face ``i_a = ncells[a] - 1 -> 0``, ``+period[a]`` for the low face."""
    d = o.shape[0]
    for a in range(d):
        if o[a] == 1 and ijk[c, a] == ncells[a] - 1:
            for i in range(d):
                y[i] -= period[a, i]
        elif o[a] == -1 and ijk[c, a] == 0:
            for i in range(d):
                y[i] += period[a, i]


@njit(cache=True)
def _search(vc, cv, nb, ijk, ncells, period, c, y, ys, o, xi, lim, tol, max_iter):
    """Cycle breaker: first cell of the 3^d logical neighbourhood of ``c`` holding ``y``.

    Returns the cell (``y`` shifted if periodic, ``xi`` its natural coordinates) or -1 (``y``
    unchanged). ``ys`` (d,) is scratch.
    """
    d = y.shape[0]
    ys[:] = y
    for col in range(3**d):
        cc = nb[c, col]
        if cc < 0:
            continue
        q = col
        for a in range(d):
            o[a] = q % 3 - 1
            q //= 3
        y[:] = ys
        _shift(ijk, ncells, period, c, o, y)
        state = _solve(vc, cv, cc, y, tol, max_iter, _FAR, xi)
        if state == _CONVERGED and not _xi_offsets(xi, lim, o):
            return cc
    y[:] = ys
    return -1


@njit(cache=True)
def _walk_one(vc, cv, nb, ijk, ncells, period, c, y, xi, o, m, h, max_steps, eps, tol, max_iter):
    """Walk one point ``y`` (d,) from cell ``c``; returns ``(cell, status)``, fills ``xi`` (d,).

    ``y`` is shifted in place at periodic faces; ``o``, ``m`` (d,) and ``h`` (_HISTORY,) are
    scratch.
    """
    h[:] = -1  # the last cells visited, to detect cycles
    lim = eps
    relaxed = 0
    walled = False  # a step was cut short by a missing neighbour
    for k in range(max_steps):
        state = _solve(vc, cv, c, y, tol, max_iter, _FAR, xi)
        moved = _xi_offsets(xi, lim, o)
        if state == _CONVERGED and not moved:
            return c, FOUND
        # walk by xi if Newton converged (or decided) outside, near the cell; farther, the
        # extrapolated map may fold (spurious or no roots): walk across the face planes that y
        # lies beyond
        near = state > 0 and moved
        for a in range(y.shape[0]):
            near &= abs(xi[a] - 0.5) <= 0.5 + _FAR
        if not near:
            _face_offsets(vc, cv, c, y, m, o)
        nxt, blocked = _step(nb, ijk, ncells, period, c, o, y)
        walled |= blocked
        if nxt < 0:
            return c, LEFT_CELLS
        cycle = False
        for i in range(_HISTORY):
            cycle |= h[i] == nxt
        if cycle:  # look around, then give up or relax eps
            hit = _search(vc, cv, nb, ijk, ncells, period, nxt, y, m, o, xi, lim, tol, max_iter)
            if hit >= 0:
                return hit, FOUND
            if walled:  # circling along a wall or rank boundary
                return nxt, LEFT_CELLS
            if relaxed < _MAX_RELAX:  # round-off ping-pong across a face
                lim = max(_RELAX * lim, 1e-15)
                relaxed += 1
        h[k % _HISTORY] = c
        c = nxt
    return c, FAILED


@njit(cache=True, inline="always")
def _inside(a, lim):
    """``xi_a`` in ``[-lim, 1 + lim]`` (NaN counts as inside, as in _xi_offsets)."""
    return not (a < -lim) and not (a > 1.0 + lim)


@njit(cache=True, inline="always")
def _offset(a, lim):
    """Walk offset of one natural coordinate (as in _xi_offsets)."""
    return -1 if a < -lim else (1 if a > 1.0 + lim else 0)


@njit(cache=True, inline="always")
def _shift_scalar(ijk, ncells, period, c, a, oa, y, i):
    """Component ``i`` of the periodic shift of _shift for direction ``a``, offset ``oa``."""
    if oa == 1 and ijk[c, a] == ncells[a] - 1:
        return y - period[a, i]
    if oa == -1 and ijk[c, a] == 0:
        return y + period[a, i]
    return y


@njit(cache=True, inline="always")
def _next_cell(nb, c, key, h):
    """The neighbour of cell ``c`` at walk offset ``key``, or -1: none (a wall), or one of the
    last _HISTORY cells of the walk (a cycle)."""
    nxt = nb[c, key]
    if nxt < 0:
        return -1
    for i in range(_HISTORY):
        if h[i] == nxt:
            return -1
    return nxt


@njit(cache=True, inline="always")
def _carry2(ijk, ncells, period, c, o0, o1, y0, y1):
    """The target point carried across the periodic faces that a step by (o0, o1) from ``c``
    crosses (_shift on scalars: direction 0, then 1)."""
    y0 = _shift_scalar(ijk, ncells, period, c, 0, o0, y0, 0)
    y1 = _shift_scalar(ijk, ncells, period, c, 0, o0, y1, 1)
    y0 = _shift_scalar(ijk, ncells, period, c, 1, o1, y0, 0)
    y1 = _shift_scalar(ijk, ncells, period, c, 1, o1, y1, 1)
    return y0, y1


@njit(cache=True, inline="always")
def _carry3(ijk, ncells, period, c, o0, o1, o2, y0, y1, y2):
    """_carry2 in 3D."""
    y0, y1 = _carry2(ijk, ncells, period, c, o0, o1, y0, y1)
    y2 = _shift_scalar(ijk, ncells, period, c, 0, o0, y2, 2)
    y2 = _shift_scalar(ijk, ncells, period, c, 1, o1, y2, 2)
    y0 = _shift_scalar(ijk, ncells, period, c, 2, o2, y0, 0)
    y1 = _shift_scalar(ijk, ncells, period, c, 2, o2, y1, 1)
    y2 = _shift_scalar(ijk, ncells, period, c, 2, o2, y2, 2)
    return y0, y1, y2


@njit(cache=True, inline="always", error_model="numpy")
def _fast2(vc, cv, tab, nb, ijk, ncells, period, c, y0, y1, ys, m, o, h, max_steps, eps, tol,
           max_iter):
    """_walk_one in 2D on scalars, for the walks that take only plain steps: the neighbour
    exists, no cycle. ``ys``, ``m``, ``o`` (d,) and ``h`` (_HISTORY,) are scratch. Returns
    ``(ok, cell, a, b, y0, y1)`` of a point found; ``ok`` False: the walk needs more (a wall,
    a cycle, max_steps), run _walk_one from the start."""
    for i in range(_HISTORY):
        h[i] = -1
    for k in range(max_steps):
        if tab.shape[0]:
            a, b, state = _newton2c(vc, cv, tab, c, y0, y1, tol, max_iter, _FAR)
        else:
            a, b, state = _newton2(vc, cv, c, y0, y1, tol, max_iter, _FAR)
        o0 = _offset(a, eps)
        o1 = _offset(b, eps)
        moved = o0 != 0 or o1 != 0
        if state == _CONVERGED and not moved:
            return True, c, a, b, y0, y1
        near = state > 0 and moved and abs(a - 0.5) <= 0.5 + _FAR and abs(b - 0.5) <= 0.5 + _FAR
        if not near:  # by the face planes (scratch arrays, as _walk_one)
            ys[0], ys[1] = y0, y1
            _face_offsets(vc, cv, c, ys, m, o)
            o0, o1 = o[0], o[1]
        nxt = _next_cell(nb, c, (o0 + 1) + 3 * (o1 + 1), h)
        if nxt < 0:
            break
        y0, y1 = _carry2(ijk, ncells, period, c, o0, o1, y0, y1)
        h[k % _HISTORY] = c
        c = nxt
    return False, c, 0.0, 0.0, y0, y1


@njit(cache=True, inline="always", error_model="numpy")
def _fast3(vc, cv, tab, nb, ijk, ncells, period, c, y0, y1, y2, ys, m, o, h, max_steps, eps,
           tol, max_iter):
    """_fast2 in 3D: returns ``(ok, cell, a, b, g, y0, y1, y2)``."""
    for i in range(_HISTORY):
        h[i] = -1
    for k in range(max_steps):
        if tab.shape[0]:
            a, b, g, state = _newton3c(vc, cv, tab, c, y0, y1, y2, tol, max_iter, _FAR)
        else:
            a, b, g, state = _newton3(vc, cv, c, y0, y1, y2, tol, max_iter, _FAR)
        o0 = _offset(a, eps)
        o1 = _offset(b, eps)
        o2 = _offset(g, eps)
        moved = o0 != 0 or o1 != 0 or o2 != 0
        if state == _CONVERGED and not moved:
            return True, c, a, b, g, y0, y1, y2
        near = (
            state > 0
            and moved
            and abs(a - 0.5) <= 0.5 + _FAR
            and abs(b - 0.5) <= 0.5 + _FAR
            and abs(g - 0.5) <= 0.5 + _FAR
        )
        if not near:
            ys[0], ys[1], ys[2] = y0, y1, y2
            _face_offsets(vc, cv, c, ys, m, o)
            o0, o1, o2 = o[0], o[1], o[2]
        nxt = _next_cell(nb, c, (o0 + 1) + 3 * (o1 + 1) + 9 * (o2 + 1), h)
        if nxt < 0:
            break
        y0, y1, y2 = _carry3(ijk, ncells, period, c, o0, o1, o2, y0, y1, y2)
        h[k % _HISTORY] = c
        c = nxt
    return False, c, 0.0, 0.0, 0.0, y0, y1, y2


_CHUNK = 1024  # walk: points per prange chunk (one set of scratch arrays per chunk)


@njit(cache=True, parallel=True)
def _walk(vc, cv, tab, nb, ijk, ncells, period, cells, x, max_steps, eps, tol, max_iter):
    """Walk every point across logical neighbours until its cell contains it (see walk_locate).

    Fast path on scalars (_fast2/_fast3): the walks made of plain steps only, which are
    exactly the steps _walk_one takes. The other points (face-plane steps, walls, cycles, eps
    relaxed, max_steps reached) are walked again from the start by _walk_one, so the results
    do not depend on which path ran.
    """
    n, d = x.shape
    cells_new = np.empty_like(cells)
    xi = np.empty((n, d))
    x_new = np.empty((n, d))
    status = np.empty(n, np.int8)
    n_chunks = (n + _CHUNK - 1) // _CHUNK
    for k in prange(n_chunks):
        # scratch of _walk_one, allocated once per chunk
        y = np.empty(d)
        xp = np.empty(d)
        o = np.zeros(d, np.int64)
        m = np.zeros(d)
        h = np.empty(_HISTORY, np.int32)
        for p in range(k * _CHUNK, min(n, (k + 1) * _CHUNK)):
            c = cells[p]
            if d == 2:
                ok, cc, a, b, y0, y1 = _fast2(
                    vc, cv, tab, nb, ijk, ncells, period, c, x[p, 0], x[p, 1], y, m, o, h,
                    max_steps, eps, tol, max_iter,
                )
                if ok:
                    cells_new[p] = cc
                    status[p] = FOUND
                    xi[p, 0] = min(max(a, 0.0), 1.0)
                    xi[p, 1] = min(max(b, 0.0), 1.0)
                    x_new[p, 0] = y0
                    x_new[p, 1] = y1
                    continue
            else:
                ok, cc, a, b, g, y0, y1, y2 = _fast3(
                    vc, cv, tab, nb, ijk, ncells, period, c, x[p, 0], x[p, 1], x[p, 2], y, m, o, h,
                    max_steps, eps, tol, max_iter,
                )
                if ok:
                    cells_new[p] = cc
                    status[p] = FOUND
                    xi[p, 0] = min(max(a, 0.0), 1.0)
                    xi[p, 1] = min(max(b, 0.0), 1.0)
                    xi[p, 2] = min(max(g, 0.0), 1.0)
                    x_new[p, 0] = y0
                    x_new[p, 1] = y1
                    x_new[p, 2] = y2
                    continue
            for i in range(d):
                y[i] = x[p, i]
            cc, st = _walk_one(
                vc, cv, nb, ijk, ncells, period, c, y, xp, o, m, h, max_steps, eps, tol,
                max_iter,
            )
            cells_new[p] = cc
            status[p] = st
            for i in range(d):
                x_new[p, i] = y[i]
                xi[p, i] = min(max(xp[i], 0.0), 1.0) if st == FOUND else xp[i]
    return cells_new, xi, x_new, status


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
def _geom(vertex_coords, cell_vertices):
    vc = np.ascontiguousarray(vertex_coords, dtype=np.float64)
    cv = np.ascontiguousarray(cell_vertices, dtype=np.int32)
    d = vc.shape[1]
    if d not in (2, 3) or cv.shape[1] != 2**d:
        raise ValueError(f"need gdim 2 or 3 and 2**gdim vertices per cell: {vc.shape}, {cv.shape}")
    return vc, cv, d


def _points(cells, pts, d, name):
    cells = np.ascontiguousarray(cells, dtype=np.int32)
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != d or cells.shape != (pts.shape[0],):
        raise ValueError(f"{name} must be (n, {d}) and cells (n,), got {pts.shape}, {cells.shape}")
    return cells, pts


def push_forward(vertex_coords, cell_vertices, cells, xi):
    """Physical positions of natural coordinates: ``x_p = sum_v N_v(xi_p) X_{v(c_p)}``.

    ``X_{v(c)}`` is vertex ``v`` of cell c, ``vertex_coords[cell_vertices[c, v]]``.

    Args:
        vertex_coords: float64 (n_vertices, d) vertex positions X.
        cell_vertices: int32 (n_cells, 2**d) vertices of each cell, tensor-product order.
        cells: int32 (n,) cell c_p of each point.
        xi: float64 (n, d) natural coordinates (any values; outside [0,1]^d extrapolates).

    Returns:
        float64 (n, d) positions x.
    """
    vc, cv, d = _geom(vertex_coords, cell_vertices)
    cells, xi = _points(cells, xi, d, "xi")
    return _push_forward(vc, cv, cells, xi)


def jacobian(vertex_coords, cell_vertices, cells, xi):
    """Jacobian of the cell map: ``J[p, i, j] = d x_i / d xi_j = sum_v X_{v,i} dN_v/dxi_j(xi_p)``.

    Args:
        vertex_coords: float64 (n_vertices, d).
        cell_vertices: int32 (n_cells, 2**d).
        cells: int32 (n,).
        xi: float64 (n, d).

    Returns:
        float64 (n, d, d) Jacobians J.
    """
    vc, cv, d = _geom(vertex_coords, cell_vertices)
    cells, xi = _points(cells, xi, d, "xi")
    return _jacobian(vc, cv, cells, xi)


def cell_volumes(vertex_coords, cell_vertices):
    """Cell areas (2D) / volumes (3D): ``V_c = integral over [0,1]^d of det J dxi``.

    Evaluated with the 2^d-point Gauss rule, exact for bilinear and trilinear maps (det J has
    degree <= 2 in each xi_a).

    Args:
        vertex_coords: float64 (n_vertices, d).
        cell_vertices: int32 (n_cells, 2**d).

    Returns:
        float64 (n_cells,) volumes (negative for inverted cells).
    """
    vc, cv, _ = _geom(vertex_coords, cell_vertices)
    return _cell_volumes(vc, cv)


def pull_back(vertex_coords, cell_vertices, cells, x, tol=1e-12, max_iter=30):
    """Natural coordinates of points in given cells: solve ``x(xi_p) = x_p`` by Newton.

    Iterates ``xi <- xi + J(xi)^-1 (x_p - x(xi))`` from ``xi = (1/2, ...)`` until
    ``|dxi|_inf < tol``. The residual is formed relative to the cell's vertex 0, so round-off
    scales with the cell size, not with |x|. ``xi`` is not clamped: a point outside the cell gets
    ``xi`` outside [0,1]^d (the extrapolated map), which tells the direction to walk.

    Args:
        vertex_coords: float64 (n_vertices, d).
        cell_vertices: int32 (n_cells, 2**d).
        cells: int32 (n,) cell of each point.
        x: float64 (n, d) physical points.
        tol: convergence tolerance on the Newton step, in natural units.
        max_iter: maximum number of Newton iterations.

    Returns:
        ``(xi, converged)``: float64 (n, d) natural coordinates and bool (n,) convergence flags
        (False also when J became singular or the iterate non-finite).
    """
    vc, cv, d = _geom(vertex_coords, cell_vertices)
    cells, x = _points(cells, x, d, "x")
    return _pull_back(vc, cv, cells, x, tol, max_iter)


def walk_locate(
    vertex_coords,
    cell_vertices,
    neighbours,
    cell_ijk,
    ncells,
    period,
    cells,
    x,
    max_steps=64,
    eps=1e-13,
    tol=1e-12,
    max_iter=30,
):
    """Locate points by walking across logical neighbours from a first-guess cell.

    In the current cell, ``xi`` is found by Newton (as in pull_back). The point is found when
    Newton converged with every ``xi_a`` in ``[-eps, 1 + eps]``; xi is then clipped into [0, 1].
    Otherwise the walk steps to the neighbour at offset o (diagonal steps allowed):

    - if Newton converged, or stopped outside [0, 1]^d by more than twice its last step, with
      xi within one cell of [0, 1]^d: ``o_a = -1`` where ``xi_a < -eps``, ``+1`` where
      ``xi_a > 1 + eps``, else 0;
    - else (farther, the extrapolated map may fold and have spurious roots or none):
      ``o_a = +1 (-1)`` if the point lies outside the plane of the high (low) face of direction
      a; if it is inside all face planes (a warped face), one step across the nearest face.

    If the neighbour at o is -1, the directions whose face neighbour is -1 are dropped and the
    walk steps along the others, if any. Crossing a periodic face (``+1`` from
    ``i_a = ncells[a] - 1``, or ``-1`` from ``i_a = 0``) shifts the point by ``-period[a]``
    (resp. ``+period[a]``). A return to one of the last 8 cells visited is a cycle: the 3^d
    neighbourhood is then searched; if that fails, a walk that was stopped by a wall ends with
    status 1, else ``eps`` is multiplied by 10 (to at least 1e-15; at most 4 times: round-off
    ping-pong across a face) and the walk goes on.

    Args:
        vertex_coords: float64 (n_vertices, d).
        cell_vertices: int32 (n_cells, 2**d).
        neighbours: int32 (n_cells, 3**d) local cell at logical offset o, column
            ``(o0+1) + 3 (o1+1) (+ 9 (o2+1))``, -1 if none.
        cell_ijk: int32 (n_cells, d) global logical index of each cell.
        ncells: int64 (d,) global cell counts per direction.
        period: float64 (d, d) periodic translation vectors (rows; zero if not periodic).
        cells: int32 (n,) first-guess cell of each point.
        x: float64 (n, d) points.
        max_steps: maximum number of cells visited per point.
        eps: acceptance margin on xi.
        tol, max_iter: Newton parameters (see pull_back).

    Returns:
        ``(cells_new, xi, x_new, status)``: int32 (n,) cell, float64 (n, d) natural coordinates
        (for status 0; else the last Newton iterate), float64 (n, d) point shifted by the
        periodic translations crossed, int8 (n,) status: 0 (FOUND) found; 1 (LEFT_CELLS) the
        walk needs a neighbour that is -1 (beyond a wall, or off this rank): cells_new is the
        last cell visited, next to the wall or rank boundary; 2 (FAILED) max_steps exceeded.
    """
    vc, cv, d = _geom(vertex_coords, cell_vertices)
    cells, x = _points(cells, x, d, "x")
    nb = np.ascontiguousarray(neighbours, dtype=np.int32)
    ijk = np.ascontiguousarray(cell_ijk, dtype=np.int32)
    ncells = np.ascontiguousarray(ncells, dtype=np.int64)
    period = np.ascontiguousarray(period, dtype=np.float64)
    if nb.shape != (cv.shape[0], 3**d) or ijk.shape != (cv.shape[0], d):
        raise ValueError(f"neighbours/cell_ijk shapes {nb.shape}, {ijk.shape} do not match mesh")
    if ncells.shape != (d,) or period.shape != (d, d):
        raise ValueError(f"ncells must be ({d},) and period ({d}, {d})")
    # the first Newton iteration in each cell (at xi = 1/2), when there are more points than
    # cells; else (empty table) the walk evaluates it per point
    if len(cells) >= cv.shape[0]:
        tab = _centre_maps(vc, cv)
    else:
        tab = np.empty((0, 2 * d + d * d))
    return _walk(vc, cv, tab, nb, ijk, ncells, period, cells, x, max_steps, eps, tol, max_iter)
