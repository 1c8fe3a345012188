"""Fast particle location: closed form on box meshes, tracking from the old cell elsewhere.

Both kernels return what :func:`flipfem.geometry.natural.walk_locate` (the reference, kept as the
fallback) returns for the same points and first-guess cells: the same cell, natural
coordinates to round-off, the point shifted by the periodic translations crossed, and the same
status codes (FOUND, LEFT_CELLS beyond a wall, FAILED). Array conventions are those of
:mod:`flipfem.geometry.natural` (cells are logical ids of the whole mesh).

Box meshes (:func:`box_locate`). On an axis-aligned tensor-product mesh, vertex ``(i, j, k)``
at ``(X^0_i, X^1_j, X^2_k)`` (uniform or separably graded spacing), the cell map separates::

    x_a(xi) = X^a_{i_a} + xi_a (X^a_{i_a + 1} - X^a_{i_a}),
    xi_a = (x_a - X^a_{i_a}) / (X^a_{i_a + 1} - X^a_{i_a}),

so each direction is located on its own 1D vertex coordinates, without Newton. Per direction,
as the walk: the point stays in its cell when ``xi_a`` is in ``[-eps, 1 + eps]`` (one inside
test); else it steps cell by cell towards the point (up to :data:`_AXIS_STEPS` steps, the cells
a walk visits, so a point on a face lands in the cell the walk finds) and, for longer jumps,
takes the cell by a binary search of the coordinates. Crossing a periodic face shifts ``x_a``
by the period; a wall stops the direction at the wall cell (status LEFT_CELLS).

General meshes (:func:`track_locate`). The walk of :func:`flipfem.geometry.natural.walk_locate`,
with Newton started from the particle's old natural coordinates (its first step is the natural-
coordinate displacement ``J(xi_old)^-1 (x_new - x(xi_old))``), in a neighbour cell from the natural
coordinates carried across the face (``xi - o``), and the cell maps evaluated from a per-cell
coefficient table (:func:`map_coefficients`) instead of the vertices::

    x(xi) = A + B a + C b + D a b                                             (2D)
    x(xi) = A + B a + C b + E g + D a b + F a g + G b g + H a b g             (3D)

A particle that stayed in its cell costs one Newton solve (2 iterations on parallelograms) and
the inside test. The walks that are not plain steps (face-plane steps far from the cell, walls,
cycles, max_steps) are redone from the start by the reference walk.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from flipfem.geometry.natural import (
    _CONVERGED,
    _FAR,
    _HISTORY,
    FAILED,
    FOUND,
    LEFT_CELLS,
    _carry2,
    _carry3,
    _geom,
    _next_cell,
    _offset,
    _points,
    _walk_one,
)

_AXIS_STEPS = 8  # box: cells stepped per direction before a binary search
_CHUNK = 1024  # points per prange chunk (one set of scratch arrays per chunk)


# --------------------------------------------------------------------------------------------
# box meshes
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _axis(ax, n, i, y, periodic, L, eps):
    """Locate one coordinate ``y`` on the 1D vertex coordinates ``ax[0..n]`` from cell ``i``.

    Returns ``(j, t, y, state)``: cell, natural coordinate ``t = (y - ax[j]) / (ax[j+1] -
    ax[j])`` (not clipped), ``y`` shifted by the periods crossed, state 0 (found), 1 (beyond a
    wall: ``j`` is the wall cell) or 2 (not finite).
    """
    t = (y - ax[i]) / (ax[i + 1] - ax[i])
    if t >= -eps and t <= 1.0 + eps:
        return i, t, y, 0
    if not np.isfinite(t):
        return i, t, y, 2
    up = t > 1.0
    for _ in range(_AXIS_STEPS):  # the cells a walk visits, in its order
        if up:
            if i == n - 1:
                if not periodic:
                    return i, t, y, 1
                i = 0
                y -= L
            else:
                i += 1
        else:
            if i == 0:
                if not periodic:
                    return i, t, y, 1
                i = n - 1
                y += L
            else:
                i -= 1
        t = (y - ax[i]) / (ax[i + 1] - ax[i])
        if (t <= 1.0 + eps) if up else (t >= -eps):
            return i, t, y, 0
    # a long jump: wrap into the period, then a binary search for ax[j] <= y < ax[j+1]
    if periodic:
        y -= np.floor((y - ax[0]) / L) * L
    elif y > ax[n] or y < ax[0]:
        i = n - 1 if y > ax[n] else 0
        return i, (y - ax[i]) / (ax[i + 1] - ax[i]), y, 1
    lo, hi = 0, n - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if ax[mid] <= y:
            lo = mid
        else:
            hi = mid - 1
    # on a face the cell on the side the walk comes from (as the steps above)
    if up and lo > 0 and (y - ax[lo - 1]) / (ax[lo] - ax[lo - 1]) <= 1.0 + eps:
        lo -= 1
    elif not up and lo < n - 1 and (y - ax[lo + 1]) / (ax[lo + 2] - ax[lo + 1]) >= -eps:
        lo += 1
    return lo, (y - ax[lo]) / (ax[lo + 1] - ax[lo]), y, 0


@njit(cache=True, parallel=True, error_model="numpy")
def _box(axes, ncells, periodic, lengths, start_ijk, cells, x, cells_out, xi, x_out, status,
         eps):
    """box_locate on point p: start cell ``start_ijk[cells[p]]`` (or, with an empty table, the
    logical index of id ``cells[p]``); writes ``cells_out[p]`` (logical id), ``xi[p]``,
    ``x_out[p]``, ``status[p]``. Each p reads its inputs before writing, so outputs may alias
    the inputs."""
    n, d = x.shape
    n0 = ncells[0]
    n1 = ncells[1]
    n2 = ncells[2] if d == 3 else 1
    table = start_ijk.shape[0] > 0
    for p in prange(n):
        c = cells[p]
        if table:
            i0 = start_ijk[c, 0]
            i1 = start_ijk[c, 1]
            i2 = start_ijk[c, 2] if d == 3 else 0
        else:  # logical id ((i n1 + j) n2 + k) -> (i, j, k)
            i2 = c % n2
            r = c // n2
            i1 = r % n1
            i0 = r // n1
        j0, t0, y0, s0 = _axis(axes[0], n0, i0, x[p, 0], periodic[0], lengths[0], eps)
        j1, t1, y1, s1 = _axis(axes[1], n1, i1, x[p, 1], periodic[1], lengths[1], eps)
        s = max(s0, s1)
        j2, t2, y2 = 0, 0.0, 0.0
        if d == 3:
            j2, t2, y2, s2 = _axis(axes[2], n2, i2, x[p, 2], periodic[2], lengths[2], eps)
            s = max(s, s2)
        cells_out[p] = (j0 * n1 + j1) * n2 + j2
        x_out[p, 0] = y0
        x_out[p, 1] = y1
        if d == 3:
            x_out[p, 2] = y2
        if s == 0:
            status[p] = FOUND
            xi[p, 0] = min(max(t0, 0.0), 1.0)
            xi[p, 1] = min(max(t1, 0.0), 1.0)
            if d == 3:
                xi[p, 2] = min(max(t2, 0.0), 1.0)
        else:
            status[p] = LEFT_CELLS if s == 1 else FAILED
            xi[p, 0] = t0
            xi[p, 1] = t1
            if d == 3:
                xi[p, 2] = t2


def _outputs(out, n, d):
    """The output arrays ``(cells, xi, x, status)``: ``out`` if given (checked), else new."""
    if out is None:
        return (np.empty(n, np.int32), np.empty((n, d)), np.empty((n, d)),
                np.empty(n, np.int8))
    shapes = ((n,), (n, d), (n, d), (n,))
    types = (np.int32, np.float64, np.float64, np.int8)
    for arr, shape, dtype in zip(out, shapes, types, strict=True):
        if arr.shape != shape or arr.dtype != dtype or not arr.flags.c_contiguous \
                or not arr.flags.writeable:
            raise ValueError(f"out arrays must be C-contiguous, writeable {shapes} {types}")
    return out


def box_locate(axes, periodic, period, cells, x, cell_ijk=None, eps=1e-13, out=None):
    """Locate points on an axis-aligned tensor-product (box) mesh from first-guess cells.

    Args:
        axes: per direction a, float64 (n_a + 1,) increasing vertex coordinates X^a.
        periodic: bool (d,) per direction.
        period: float64 (d, d) periodic translations (rows), diagonal on a box.
        cells: int32 (n,) first-guess cells: logical ids (C order, ``(i n_1 + j) n_2 + k``),
            or rows of ``cell_ijk``.
        x: float64 (n, d) points.
        cell_ijk: int32 (m, d) logical index of each first-guess id (default: ``cells`` are
            logical ids).
        eps: acceptance margin on xi (as walk_locate).
        out: optional ``(cells_new, xi, x_new, status)`` arrays to write (they may be the
            input arrays ``cells`` and ``x``).

    Returns:
        ``(cells_new, xi, x_new, status)`` as :func:`flipfem.geometry.natural.walk_locate` (logical
        ids); for status LEFT_CELLS the cell next to the wall and the unclipped xi in it.
    """
    d = len(axes)
    cells, x = _points(cells, x, d, "x")
    period = np.asarray(period, dtype=np.float64)
    if np.any(period != np.diag(np.diag(period))):
        raise ValueError("box_locate needs axis-aligned periods (a diagonal period matrix)")
    m = max(len(a) for a in axes)
    tab = np.zeros((d, m))
    for a, ax in enumerate(axes):
        tab[a, : len(ax)] = ax
    ncells = np.array([len(a) - 1 for a in axes], dtype=np.int64)
    ijk = np.empty((0, d), np.int32) if cell_ijk is None else \
        np.ascontiguousarray(cell_ijk, dtype=np.int32)
    res = _outputs(out, len(cells), d)
    _box(tab, ncells, np.asarray(periodic, dtype=np.bool_), np.diag(period).copy(), ijk,
         cells, x, *res, eps)
    return res


# --------------------------------------------------------------------------------------------
# general meshes: per-cell map coefficients, tracking walk
# --------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def _coefficients(vc, cv):
    n = cv.shape[0]
    d = vc.shape[1]
    K = np.empty((n, d * 2**d))
    for c in prange(n):
        for i in range(d):
            x0, x1, x2, x3 = vc[cv[c, 0], i], vc[cv[c, 1], i], vc[cv[c, 2], i], vc[cv[c, 3], i]
            K[c, i] = x0                                    # A
            K[c, d + i] = x1 - x0                           # B  (a)
            K[c, 2 * d + i] = x2 - x0                       # C  (b)
            if d == 2:
                K[c, 3 * d + i] = x3 - x2 - x1 + x0         # D  (ab)
            else:
                x4, x5 = vc[cv[c, 4], i], vc[cv[c, 5], i]
                x6, x7 = vc[cv[c, 6], i], vc[cv[c, 7], i]
                K[c, 3 * d + i] = x4 - x0                   # E  (g)
                K[c, 4 * d + i] = x3 - x2 - x1 + x0         # D  (ab)
                K[c, 5 * d + i] = x5 - x4 - x1 + x0         # F  (ag)
                K[c, 6 * d + i] = x6 - x4 - x2 + x0         # G  (bg)
                K[c, 7 * d + i] = x7 - x6 - x5 + x4 - x3 + x2 + x1 - x0  # H  (abg)
    return K


def map_coefficients(vertex_coords, cell_vertices):
    """Polynomial coefficients of every cell map, float64 (n_cells, d 2^d).

    Row c holds, d components each, ``A, B, C, D`` (2D: ``x = A + B a + C b + D a b``) or
    ``A, B, C, E, D, F, G, H`` (3D: ``x = A + B a + C b + E g + D ab + F ag + G bg + H abg``),
    with ``A`` the position of vertex 0 and the others differences of vertex positions.
    """
    vc, cv, _ = _geom(vertex_coords, cell_vertices)
    return _coefficients(vc, cv)


@njit(cache=True, inline="always")
def _advance(nd, ne, k, tol):
    """Whether the correction ``e`` of the step ``d`` (sup norms ``nd``, ``ne``) is applied,
    and whether Newton stops after it.

    ``e`` is the next Newton step computed with the old J: its error is at most about
    ``|J^-1| |dJ| |e|``, ``|dJ| <= S |d|`` (S bounds the map's second-order coefficients), and
    the step after it ``~ |J^-1| S |e|^2``; with ``k = |J^-1| S`` the error left after
    ``xi + d + e`` is ``~ k (nd + ne) ne``. ``e`` is applied while it converges (``ne < nd /
    2``; the iteration is then third order); Newton stops when 10x that error, or ``nd``
    without a correction, is below ``tol``. Returns ``(apply, stop, err)``, ``err`` the
    expected next change (for the outside test).
    """
    if ne < 0.5 * nd:
        return True, 10.0 * k * (nd + ne) * ne < tol, ne
    return False, nd < tol, nd + ne


@njit(cache=True, inline="always", error_model="numpy")
def _newton2k(K, c, y0, y1, a, b, tol, max_iter, far):
    """Newton for ``x(xi) = y`` in quad ``c`` from ``(a, b)`` on the coefficients ``K``:
    returns ``(a, b, state)`` with the states and stops of natural._newton2.

    After each step ``dxi = J^-1 r`` the next residual is known exactly, ``r' = -D da db``
    (the map is bilinear), and so, to second order, the next Newton step ``e = J^-1 r'``
    (with this step's J, reused): see _advance. On a parallelogram (D = 0) one step is exact
    and is the only one.
    """
    t0, t1 = y0 - K[c, 0], y1 - K[c, 1]
    B0, B1, C0, C1, D0, D1 = K[c, 2], K[c, 3], K[c, 4], K[c, 5], K[c, 6], K[c, 7]
    S = max(abs(D0), abs(D1))  # |dJ| <= S |dxi|
    for _ in range(max_iter):
        j00, j01 = B0 + D0 * b, C0 + D0 * a
        j10, j11 = B1 + D1 * b, C1 + D1 * a
        r0 = t0 - (B0 * a + j01 * b)
        r1 = t1 - (B1 * a + j11 * b)
        w = 1.0 / (j00 * j11 - j01 * j10)
        da = (j11 * r0 - j01 * r1) * w
        db = (j00 * r1 - j10 * r0) * w
        if not (np.isfinite(da) and np.isfinite(db)):
            return a + da, b + db, 0
        q = da * db  # the exact next residual -D da db, its step with this J
        ea = -(j11 * D0 - j01 * D1) * q * w
        eb = -(j00 * D1 - j10 * D0) * q * w
        k = max(abs(j11) + abs(j01), abs(j10) + abs(j00)) * abs(w) * S
        apply, stop, err = _advance(max(abs(da), abs(db)), max(abs(ea), abs(eb)), k, tol)
        a += da + ea if apply else da
        b += db + eb if apply else db
        if stop:
            return a, b, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0)
        if out > far:
            return a, b, 0
        if out > 2.0 * err:
            return a, b, 2  # outside (see _newton2)
    return a, b, 0


@njit(cache=True, inline="always", error_model="numpy")
def _newton3k(K, c, y0, y1, y2, a, b, g, tol, max_iter, far):
    """_newton2k in a hex: ``(a, b, g, state)``; the exact next residual is
    ``r' = -(D da db + F da dg + G db dg + H (da db g + da dg b + db dg a + da db dg))``
    (a, b, g before the step)."""
    t0, t1, t2 = y0 - K[c, 0], y1 - K[c, 1], y2 - K[c, 2]
    B0, B1, B2 = K[c, 3], K[c, 4], K[c, 5]
    C0, C1, C2 = K[c, 6], K[c, 7], K[c, 8]
    E0, E1, E2 = K[c, 9], K[c, 10], K[c, 11]
    D0, D1, D2 = K[c, 12], K[c, 13], K[c, 14]
    F0, F1, F2 = K[c, 15], K[c, 16], K[c, 17]
    G0, G1, G2 = K[c, 18], K[c, 19], K[c, 20]
    H0, H1, H2 = K[c, 21], K[c, 22], K[c, 23]
    # |dJ| <= S |dxi| (for xi within about one cell of [0, 1]^3)
    S = max(abs(D0) + abs(F0) + abs(G0), abs(D1) + abs(F1) + abs(G1),
            abs(D2) + abs(F2) + abs(G2)) + 3.0 * max(abs(H0), abs(H1), abs(H2))
    for _ in range(max_iter):
        bg, ag, ab = b * g, a * g, a * b
        j00 = B0 + D0 * b + F0 * g + H0 * bg
        j10 = B1 + D1 * b + F1 * g + H1 * bg
        j20 = B2 + D2 * b + F2 * g + H2 * bg
        j01 = C0 + D0 * a + G0 * g + H0 * ag
        j11 = C1 + D1 * a + G1 * g + H1 * ag
        j21 = C2 + D2 * a + G2 * g + H2 * ag
        j02 = E0 + F0 * a + G0 * b + H0 * ab
        j12 = E1 + F1 * a + G1 * b + H1 * ab
        j22 = E2 + F2 * a + G2 * b + H2 * ab
        # x - A = a J[:, 0] + b (C + G g) + g E
        r0 = t0 - (a * j00 + b * (C0 + G0 * g) + g * E0)
        r1 = t1 - (a * j10 + b * (C1 + G1 * g) + g * E1)
        r2 = t2 - (a * j20 + b * (C2 + G2 * g) + g * E2)
        # J^-1 = adj(J) / det, rows k: (m_k0, m_k1, m_k2)
        m00, m01, m02 = j11 * j22 - j12 * j21, j02 * j21 - j01 * j22, j01 * j12 - j02 * j11
        m10, m11, m12 = j12 * j20 - j10 * j22, j00 * j22 - j02 * j20, j02 * j10 - j00 * j12
        m20, m21, m22 = j10 * j21 - j11 * j20, j01 * j20 - j00 * j21, j00 * j11 - j01 * j10
        w = 1.0 / (j00 * m00 + j01 * m10 + j02 * m20)
        da = (m00 * r0 + m01 * r1 + m02 * r2) * w
        db = (m10 * r0 + m11 * r1 + m12 * r2) * w
        dg = (m20 * r0 + m21 * r1 + m22 * r2) * w
        if not (np.isfinite(da) and np.isfinite(db) and np.isfinite(dg)):
            return a + da, b + db, g + dg, 0
        pab, pag, pbg = da * db, da * dg, db * dg
        h = pab * g + pag * b + pbg * a + pab * dg
        q0 = D0 * pab + F0 * pag + G0 * pbg + H0 * h
        q1 = D1 * pab + F1 * pag + G1 * pbg + H1 * h
        q2 = D2 * pab + F2 * pag + G2 * pbg + H2 * h
        ea = -(m00 * q0 + m01 * q1 + m02 * q2) * w
        eb = -(m10 * q0 + m11 * q1 + m12 * q2) * w
        eg = -(m20 * q0 + m21 * q1 + m22 * q2) * w
        k = max(abs(m00) + abs(m01) + abs(m02), abs(m10) + abs(m11) + abs(m12),
                abs(m20) + abs(m21) + abs(m22)) * abs(w) * S
        apply, stop, err = _advance(max(abs(da), abs(db), abs(dg)),
                                    max(abs(ea), abs(eb), abs(eg)), k, tol)
        a += da + ea if apply else da
        b += db + eb if apply else db
        g += dg + eg if apply else dg
        if stop:
            return a, b, g, _CONVERGED
        out = max(-a, a - 1.0, -b, b - 1.0, -g, g - 1.0)
        if out > far:
            return a, b, g, 0
        if out > 2.0 * err:
            return a, b, g, 2
    return a, b, g, 0


@njit(cache=True, inline="always")
def _guess(a, o):
    """Start of Newton in the neighbour at offset ``o``: ``xi - o``, kept in [0, 1]."""
    return min(max(a - o, 0.0), 1.0)


@njit(cache=True, inline="always", error_model="numpy")
def _track2(K, nb, ijk, ncells, period, c, y0, y1, a, b, h, max_steps, eps, tol, max_iter):
    """The plain-step walk of _fast2 with _newton2k from ``(a, b)``: ``(ok, c, a, b, y0, y1)``;
    ``ok`` False: redo with the reference walk."""
    for i in range(_HISTORY):
        h[i] = -1
    for k in range(max_steps):
        a, b, state = _newton2k(K, c, y0, y1, a, b, tol, max_iter, _FAR)
        o0 = _offset(a, eps)
        o1 = _offset(b, eps)
        moved = o0 != 0 or o1 != 0
        if state == _CONVERGED and not moved:
            return True, c, a, b, y0, y1
        if not (state > 0 and moved and abs(a - 0.5) <= 0.5 + _FAR
                and abs(b - 0.5) <= 0.5 + _FAR):
            break  # far: the face-plane steps of the reference walk
        nxt = _next_cell(nb, c, (o0 + 1) + 3 * (o1 + 1), h)
        if nxt < 0:
            break
        y0, y1 = _carry2(ijk, ncells, period, c, o0, o1, y0, y1)
        a, b = _guess(a, o0), _guess(b, o1)
        h[k % _HISTORY] = c
        c = nxt
    return False, c, 0.0, 0.0, y0, y1


@njit(cache=True, inline="always", error_model="numpy")
def _track3(K, nb, ijk, ncells, period, c, y0, y1, y2, a, b, g, h, max_steps, eps, tol,
            max_iter):
    """_track2 in 3D: ``(ok, c, a, b, g, y0, y1, y2)``."""
    for i in range(_HISTORY):
        h[i] = -1
    for k in range(max_steps):
        a, b, g, state = _newton3k(K, c, y0, y1, y2, a, b, g, tol, max_iter, _FAR)
        o0 = _offset(a, eps)
        o1 = _offset(b, eps)
        o2 = _offset(g, eps)
        moved = o0 != 0 or o1 != 0 or o2 != 0
        if state == _CONVERGED and not moved:
            return True, c, a, b, g, y0, y1, y2
        if not (state > 0 and moved and abs(a - 0.5) <= 0.5 + _FAR
                and abs(b - 0.5) <= 0.5 + _FAR and abs(g - 0.5) <= 0.5 + _FAR):
            break
        nxt = _next_cell(nb, c, (o0 + 1) + 3 * (o1 + 1) + 9 * (o2 + 1), h)
        if nxt < 0:
            break
        y0, y1, y2 = _carry3(ijk, ncells, period, c, o0, o1, o2, y0, y1, y2)
        a, b, g = _guess(a, o0), _guess(b, o1), _guess(g, o2)
        h[k % _HISTORY] = c
        c = nxt
    return False, c, 0.0, 0.0, 0.0, y0, y1, y2


@njit(cache=True, parallel=True)
def _track(K, vc, cv, nb, ijk, ncells, period, logical, cells, xi_old, x, cells_out, xi,
           x_out, status, max_steps, eps, tol, max_iter):
    """track_locate on point p, from cell ``logical[cells[p]]`` (``cells[p]`` with an empty
    ``logical``); outputs as _box (they may alias the inputs)."""
    n, d = x.shape
    table = logical.shape[0] > 0
    n_chunks = (n + _CHUNK - 1) // _CHUNK
    for k in prange(n_chunks):
        y = np.empty(d)
        xp = np.empty(d)
        o = np.zeros(d, np.int64)
        m = np.zeros(d)
        h = np.empty(_HISTORY, np.int32)
        for p in range(k * _CHUNK, min(n, (k + 1) * _CHUNK)):
            c = logical[cells[p]] if table else cells[p]
            if d == 2:
                ok, cc, a, b, y0, y1 = _track2(
                    K, nb, ijk, ncells, period, c, x[p, 0], x[p, 1], xi_old[p, 0],
                    xi_old[p, 1], h, max_steps, eps, tol, max_iter,
                )
                if ok:
                    cells_out[p] = cc
                    status[p] = FOUND
                    xi[p, 0] = min(max(a, 0.0), 1.0)
                    xi[p, 1] = min(max(b, 0.0), 1.0)
                    x_out[p, 0] = y0
                    x_out[p, 1] = y1
                    continue
            else:
                ok, cc, a, b, g, y0, y1, y2 = _track3(
                    K, nb, ijk, ncells, period, c, x[p, 0], x[p, 1], x[p, 2], xi_old[p, 0],
                    xi_old[p, 1], xi_old[p, 2], h, max_steps, eps, tol, max_iter,
                )
                if ok:
                    cells_out[p] = cc
                    status[p] = FOUND
                    xi[p, 0] = min(max(a, 0.0), 1.0)
                    xi[p, 1] = min(max(b, 0.0), 1.0)
                    xi[p, 2] = min(max(g, 0.0), 1.0)
                    x_out[p, 0] = y0
                    x_out[p, 1] = y1
                    x_out[p, 2] = y2
                    continue
            for i in range(d):
                y[i] = x[p, i]
            cc, st = _walk_one(vc, cv, nb, ijk, ncells, period, c, y, xp, o, m, h, max_steps,
                               eps, tol, max_iter)
            cells_out[p] = cc
            status[p] = st
            for i in range(d):
                x_out[p, i] = y[i]
                xi[p, i] = min(max(xp[i], 0.0), 1.0) if st == FOUND else xp[i]


def track_locate(vertex_coords, cell_vertices, neighbours, cell_ijk, ncells, period, cells,
                 xi_old, x, coefficients=None, logical=None, max_steps=64, eps=1e-13,
                 tol=1e-12, max_iter=30, out=None):
    """:func:`flipfem.geometry.natural.walk_locate` started from the points' old natural
    coordinates.

    Args:
        vertex_coords, cell_vertices, neighbours, cell_ijk, ncells, period: the mesh tables of
            walk_locate.
        cells: int32 (n,) first-guess cell of each point (its old cell): a logical id, or a
            row of ``logical``.
        xi_old: float64 (n, d) the old natural coordinates in those cells (Newton's start;
            any values in [0, 1]^d give the same results to round-off, only the cost differs).
        x: float64 (n, d) points.
        coefficients: :func:`map_coefficients` of the mesh (computed if None).
        logical: int32 (m,) logical id of each first-guess id (default: ``cells`` are logical).
        max_steps, eps, tol, max_iter: as walk_locate.
        out: optional ``(cells_new, xi, x_new, status)`` arrays to write (they may be the
            input arrays ``cells``, ``xi_old`` and ``x``).

    Returns:
        ``(cells_new, xi, x_new, status)`` as walk_locate (logical ids).
    """
    vc, cv, d = _geom(vertex_coords, cell_vertices)
    cells, x = _points(cells, x, d, "x")
    _, xi_old = _points(cells, xi_old, d, "xi_old")
    nb = np.ascontiguousarray(neighbours, dtype=np.int32)
    ijk = np.ascontiguousarray(cell_ijk, dtype=np.int32)
    ncells = np.ascontiguousarray(ncells, dtype=np.int64)
    period = np.ascontiguousarray(period, dtype=np.float64)
    if nb.shape != (cv.shape[0], 3**d) or ijk.shape != (cv.shape[0], d):
        raise ValueError(f"neighbours/cell_ijk shapes {nb.shape}, {ijk.shape} do not match mesh")
    K = _coefficients(vc, cv) if coefficients is None else coefficients
    if K.shape != (cv.shape[0], d * 2**d):
        raise ValueError(f"coefficients must be ({cv.shape[0]}, {d * 2**d}), got {K.shape}")
    logical = np.empty(0, np.int32) if logical is None else \
        np.ascontiguousarray(logical, dtype=np.int32)
    res = _outputs(out, len(cells), d)
    _track(K, vc, cv, nb, ijk, ncells, period, logical, cells, xi_old, x, *res, max_steps, eps,
           tol, max_iter)
    return res
