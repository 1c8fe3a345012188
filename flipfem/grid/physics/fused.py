"""The compiled residual of the implicit Lagrangian step: the physics terms fused into a few
numba passes.

One evaluation of R(u) = M (u - u^n) - dt F(u^theta) (:mod:`flipfem.grid.solver`) is

1. a vertex pass, u^theta = theta u + (1 - theta) u^n over the local dofs;
2. one pass over the owned cells: x^{n+1} = x^n + dt u^theta, V^{n+1} and the step-averaged
   Abar in closed form (:func:`flipfem.grid.operators.step_geometry`), then per cell

       p*_c   (:mod:`flipfem.grid.physics.pressure`),   F_v += p*_c Abar_cv,
       e_c^{n+1} = e_c^n - p*_c (V_c^{n+1} - V_c^n) / m_c,
       (tensor viscosity) H_c = sum_v u^theta_v (x) Abar_cv, sigma_c = (mu_c / V^n) sym(H_c),
       F_v -= sigma_c Abar_cv, e_c^{n+1} += dt sigma_c : H_c / m_c,
       F_v += (V^n / V^{n+1}) [ |B^n|^2 / 2 Abar_cv - (F_c^{n+1/2} B^n) (A_cv^n . B^n) ],
       B_c^{n+1} = (V^n / V^{n+1}) F_c B^n     (:mod:`flipfem.grid.physics.magnetic`),
       q_c = G_c u^theta                        (the hourglass content),

   with F_c(s) B^n = B^n + (s / V^n) sum_v dx_v (A_cv^n . B^n): no d x d matrices formed;
3. the hourglass viscosity F_v -= sum_c gamma_cv (L^T C L q)_c
(:mod:`flipfem.grid.physics.hourglass`):
   L q and L^T (polynomials of the face filter L1) in gather passes over the cell faces; in
   parallel over a cell halo as deep as the polynomial (:class:`flipfem.grid.halo.DeepCellHalo`:
   two exchanges, of q and of C L q) where the passes it repeats on ghost cells are few
   (:attr:`FusedResidual.deep_halo_max_redundant`), else the filter's own collective passes
   (one exchange each, 6 for order 2), then G^T;
4. the vertex forces completed over ranks and periodic images (in parallel one reverse
   exchange, :class:`flipfem.grid.halo.VertexHalo`, as the velocity of pass 1 takes one forward
   exchange), the nodal terms (gravity), and the rows of R: mass times Delta u (PETSc, or the
   lumped diagonal) minus dt F, the wall rows (I - Q) R + Q u and the periodic slave rows
   u_s - u_master.

The arithmetic is that of the terms' own ``cell_force`` methods (the generic path, kept as the
reference: :func:`flipfem.grid.physics.reference.residual`), in another order: the two agree to
round-off (tests/test_residual.py). The terms' step state is set as their ``cell_force`` sets
it (Pressure ``p_star``, ``e1``; Magnetic ``B1``, ``geo``; Hourglass ``heat``), in arrays
allocated once per step; scratch arrays live as long as the step object.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from numba import njit

from flipfem.grid.operators import cell_velocity_gradient, hex_moments, hex_step_moments
from flipfem.grid.physics.hourglass import _force as _hourglass_G_T

#: the terms this module knows how to fuse (by ``name``); others leave the generic path on
FUSED_TERMS = ("hydro", "magnetic", "hourglass", "gravity", "resistive", "balance")


@njit(cache=True, inline="always")
def _quad_step(x0c, dxc, abar):
    """V(x0 + dx) and Abar = A(x0 + dx / 2) of one bilinear quadrilateral (closed form, see
    :func:`flipfem.grid.operators.step_geometry`); abar (4, 2) is written, V1 returned."""
    h3x = x0c[3, 0] + 0.5 * dxc[3, 0]
    h3y = x0c[3, 1] + 0.5 * dxc[3, 1]
    h0x = x0c[0, 0] + 0.5 * dxc[0, 0]
    h0y = x0c[0, 1] + 0.5 * dxc[0, 1]
    h2x = x0c[2, 0] + 0.5 * dxc[2, 0]
    h2y = x0c[2, 1] + 0.5 * dxc[2, 1]
    h1x = x0c[1, 0] + 0.5 * dxc[1, 0]
    h1y = x0c[1, 1] + 0.5 * dxc[1, 1]
    d1x, d1y = h3x - h0x, h3y - h0y
    d2x, d2y = h2x - h1x, h2y - h1y
    abar[3, 0] = 0.5 * d2y
    abar[3, 1] = -0.5 * d2x
    abar[0, 0] = -0.5 * d2y
    abar[0, 1] = 0.5 * d2x
    abar[2, 0] = -0.5 * d1y
    abar[2, 1] = 0.5 * d1x
    abar[1, 0] = 0.5 * d1y
    abar[1, 1] = -0.5 * d1x
    e1x = (x0c[3, 0] + dxc[3, 0]) - (x0c[0, 0] + dxc[0, 0])
    e1y = (x0c[3, 1] + dxc[3, 1]) - (x0c[0, 1] + dxc[0, 1])
    e2x = (x0c[2, 0] + dxc[2, 0]) - (x0c[1, 0] + dxc[1, 0])
    e2y = (x0c[2, 1] + dxc[2, 1]) - (x0c[1, 1] + dxc[1, 1])
    return 0.5 * (e1x * e2y - e1y * e2x)


@njit(cache=True, error_model="numpy", inline="always")
def _cells_body(d, nv, u, u0, th, dt, cell_dofs, x0, m0, a0, v0,
                pres, m, e0, p0, r, g1, qv,
                mag, B0, bb,
                hg, gam, q,
                ut, force, v1, e1, pstar, B1):
    """Passes 1 and 2 (module docstring). Writes ut (n_local, d) = u^theta, force (n_local, d)
    (zeroed first, then the cell forces of the owned cells on the local dofs), v1, e1, pstar
    (n_cells,), B1 (n_cells, d), and the hourglass content q[c, k d + i] (owned rows of the
    halo array). Arrays of absent terms may be empty. Returns min_c V_c^{n+1}."""
    nl = u.shape[0]
    for k in range(nl):
        for i in range(d):
            ut[k, i] = th * u[k, i] + (1.0 - th) * u0[k, i]
            force[k, i] = 0.0
    n = cell_dofs.shape[0]
    dxc = np.empty((nv, d))
    ab = np.empty((nv, d))
    fc = np.empty((nv, d))
    ab0 = np.empty(nv)
    s = np.empty(d)
    mh = np.empty((6, 3))
    dm = np.empty((6, 3))
    qq = np.empty((6, 3))
    nk = gam.shape[1] if hg else 0
    # qv (n, 2): the scalar q's coefficients; (n, 3): the tensor one's mu / V^n = qv[c, 0]
    # min(1, qv[c, 2] x) + qv[c, 1] x, x = max(0, -div u^theta) (qv[c, 2] = 0: qv[c, 0] + qv[c, 1]
    # x, lagged); (0, 0): none
    tens = qv.shape[0] > 0 and qv.shape[1] == 3
    visc = qv.shape[0] > 0 and not tens
    hm = np.empty((d, d))
    vmin = np.inf
    for c in range(n):
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                dxc[v, i] = dt * ut[dof, i]
                fc[v, i] = 0.0
        if nv == 4:
            vol = _quad_step(x0[c], dxc, ab)
        else:
            vol = hex_step_moments(m0[c], dxc, mh, dm, qq, ab)
        vmin = min(vmin, vol)
        vol -= v1[c]     # v1 holds dV^eq on entry (solver.well_balanced, a steady flow) or 0
        v1[c] = vol
        dv = vol - v0[c]
        if pres:
            rv1 = r[c] * vol
            num = (1.0 - th) * p0[c] + th * g1 * m[c] * e0[c] / rv1
            ps = num / (1.0 + th * g1 * dv / rv1)
            pstar[c] = ps
            if visc and dv < 0.0:      # the artificial viscosity q joins p* (pressure.py)
                x = -dv / dt
                ps += (qv[c, 0] * x + qv[c, 1]) * x
            e1[c] = e0[c] - ps * dv / m[c] if m[c] > 0.0 else e0[c]   # a cell without mass
            for v in range(nv):
                for i in range(d):
                    fc[v, i] += ps * ab[v, i]
            if tens and (qv[c, 0] > 0.0 or qv[c, 1] > 0.0):   # sigma = tv sym(H) (pressure.py)
                cell_velocity_gradient(ut, ab, cell_dofs[c], hm)
                div = 0.0
                for i in range(d):
                    div += hm[i, i]
                div /= v0[c]
                x = max(-div, 0.0)
                if qv[c, 2] > 0.0:      # the linear term ramps in over x (pressure.py)
                    tvc = qv[c, 0] * min(1.0, qv[c, 2] * x) + qv[c, 1] * x
                else:                   # lagged at u^n
                    tvc = qv[c, 0] + qv[c, 1] * x
                work = 0.0
                for i in range(d):
                    for j in range(d):
                        sij = 0.5 * tvc * (hm[i, j] + hm[j, i])
                        work += sij * hm[i, j]
                        for v in range(nv):
                            fc[v, i] -= sij * ab[v, j]
                if m[c] > 0.0:
                    e1[c] += dt * work / m[c]
        if mag:
            ratio = v0[c] / vol
            for i in range(d):
                s[i] = 0.0
            for v in range(nv):
                t = 0.0
                for i in range(d):
                    t += a0[c, v, i] * B0[c, i]
                ab0[v] = t
                for i in range(d):
                    s[i] += dxc[v, i] * t
            for i in range(d):
                B1[c, i] = ratio * (B0[c, i] + s[i] / v0[c])
            for v in range(nv):
                for i in range(d):
                    fc[v, i] += ratio * (bb[c] * ab[v, i]
                                         - (B0[c, i] + 0.5 * s[i] / v0[c]) * ab0[v])
        for v in range(nv):
            dof = cell_dofs[c, v]
            for i in range(d):
                force[dof, i] += fc[v, i]
        for k in range(nk):
            for i in range(d):
                t = 0.0
                for v in range(nv):
                    t += gam[c, k, v] * ut[cell_dofs[c, v], i]
                q[c, k * d + i] = t
    return vmin

@njit(cache=True, error_model="numpy")
def _cells2(u, u0, th, dt, cell_dofs, x0, m0, a0, v0, pres, m, e0, p0, r, g1, qv, mag,
            B0, bb, hg, gam, q, ut, force, v1, e1, pstar, B1):
    """:func:`_cells_body` for quadrilaterals (d = 2 a compile-time constant)."""
    return _cells_body(2, 4, u, u0, th, dt, cell_dofs, x0, m0, a0, v0, pres, m, e0, p0, r, g1,
                       qv, mag, B0, bb, hg, gam, q, ut, force, v1, e1, pstar, B1)


@njit(cache=True, error_model="numpy")
def _cells3(u, u0, th, dt, cell_dofs, x0, m0, a0, v0, pres, m, e0, p0, r, g1, qv, mag,
            B0, bb, hg, gam, q, ut, force, v1, e1, pstar, B1):
    """:func:`_cells_body` for hexahedra (d = 3 a compile-time constant)."""
    return _cells_body(3, 8, u, u0, th, dt, cell_dofs, x0, m0, a0, v0, pres, m, e0, p0, r, g1,
                       qv, mag, B0, bb, hg, gam, q, ut, force, v1, e1, pstar, B1)


@njit(cache=True, error_model="numpy", inline="always")
def _pass_L(src, faces, half_inv, dst):
    """dst_c = src_c / 2 - (1 / (2 count_c)) sum_{faces nb of c} src_nb (one filter pass,
    owned cells; no rank has halo cells). ``half_inv`` = 1 / (2 count). Accumulated in dst
    (no per-cell scratch, no division: 2.5x faster than a sum per value in 3D, 12 values per
    cell; the two values of 2D unrolled, 1.9x)."""
    n, nf = faces.shape
    mm = src.shape[1]
    if mm == 2:
        for c in range(n):
            t0 = 0.0
            t1 = 0.0
            for a in range(nf):
                nb = faces[c, a]
                if nb >= 0:
                    t0 += src[nb, 0]
                    t1 += src[nb, 1]
            h = half_inv[c]
            dst[c, 0] = 0.5 * src[c, 0] - h * t0
            dst[c, 1] = 0.5 * src[c, 1] - h * t1
        return
    for c in range(n):
        h = half_inv[c]
        for j in range(mm):
            dst[c, j] = 0.5 * src[c, j]
        for a in range(nf):
            nb = faces[c, a]
            if nb >= 0:
                for j in range(mm):
                    dst[c, j] -= h * src[nb, j]


@njit(cache=True, error_model="numpy", inline="always")
def _pass_LT(src, faces, half_inv, dst):
    """dst = L1^T src in gather form: dst_c = src_c / 2 - sum_{faces nb of c} src_nb /
    (2 count_nb) (the face relation is symmetric: walls on both sides, periodic wrap both
    ways)."""
    n, nf = faces.shape
    mm = src.shape[1]
    if mm == 2:
        for c in range(n):
            t0 = 0.0
            t1 = 0.0
            for a in range(nf):
                nb = faces[c, a]
                if nb >= 0:
                    h = half_inv[nb]
                    t0 += h * src[nb, 0]
                    t1 += h * src[nb, 1]
            dst[c, 0] = 0.5 * src[c, 0] - t0
            dst[c, 1] = 0.5 * src[c, 1] - t1
        return
    for c in range(n):
        for j in range(mm):
            dst[c, j] = 0.5 * src[c, j]
        for a in range(nf):
            nb = faces[c, a]
            if nb >= 0:
                h = half_inv[nb]
                for j in range(mm):
                    dst[c, j] -= h * src[nb, j]


@njit(cache=True, error_model="numpy", inline="always")
def _hourglass_G_T2(gam, cell_dofs, cl, force):
    """:func:`flipfem.grid.physics.hourglass._force` for quadrilaterals (one mode, two
    components) unrolled: 2.7x faster."""
    n = gam.shape[0]
    for c in range(n):
        r0 = cl[c, 0]
        r1 = cl[c, 1]
        for v in range(4):
            dof = cell_dofs[c, v]
            g = gam[c, 0, v]
            force[dof, 0] -= g * r0
            force[dof, 1] -= g * r1


@njit(cache=True, error_model="numpy", inline="always")
def _hourglass_local_body(d, nk, nv, order, qh, faces, half_inv, C, gam, cell_dofs, lq, cl,
                          force):
    """Pass 3 when no rank has halo cells, in gather form: lq = L q (order 1: L1 q; order 2:
    3 L1^2 q - 2 L1^3 q), cl = L^T (C lq) (the same polynomial of L1^T), then
    force[dof(c, v), i] -= sum_k gamma[c, k, v] cl[c, k d + i], without the halo array's
    scatters. cl (n, nk d) scratch."""
    n = faces.shape[0]
    mm = nk * d
    w = np.empty((n, mm))
    if order == 1:
        _pass_L(qh, faces, half_inv, lq)
    else:
        a2 = np.empty((n, mm))
        _pass_L(qh, faces, half_inv, cl)
        _pass_L(cl, faces, half_inv, a2)
        _pass_L(a2, faces, half_inv, cl)
        for c in range(n):
            for j in range(mm):
                lq[c, j] = 3.0 * a2[c, j] - 2.0 * cl[c, j]
    for c in range(n):
        for j in range(mm):
            w[c, j] = C[c] * lq[c, j]
    if order == 1:
        _pass_LT(w, faces, half_inv, cl)
    else:
        _pass_LT(w, faces, half_inv, cl)
        _pass_LT(cl, faces, half_inv, a2)
        _pass_LT(a2, faces, half_inv, cl)
        for c in range(n):
            for j in range(mm):
                cl[c, j] = 3.0 * a2[c, j] - 2.0 * cl[c, j]
    if d == 2:
        _hourglass_G_T2(gam, cell_dofs, cl, force)
    else:
        _hourglass_G_T(gam, cell_dofs, cl, force)


@njit(cache=True, error_model="numpy")
def _hourglass_local2(order, qh, faces, half_inv, C, gam, cell_dofs, lq, cl, force):
    """:func:`_hourglass_local_body` for quadrilaterals (one hourglass mode)."""
    _hourglass_local_body(2, 1, 4, order, qh, faces, half_inv, C, gam, cell_dofs, lq, cl, force)


@njit(cache=True, error_model="numpy")
def _hourglass_local3(order, qh, faces, half_inv, C, gam, cell_dofs, lq, cl, force):
    """:func:`_hourglass_local_body` for hexahedra (four hourglass modes)."""
    _hourglass_local_body(3, 4, 8, order, qh, faces, half_inv, C, gam, cell_dofs, lq, cl, force)


@njit(cache=True, error_model="numpy", inline="always")
def _deep_pass(adjoint, src, faces, half_inv, dst):
    if adjoint:
        _pass_LT(src, faces, half_inv, dst)
    else:
        _pass_L(src, faces, half_inv, dst)


@njit(cache=True, error_model="numpy")
def _deep_poly(adjoint, order, src, faces, half_inv, rows, a, b, out):
    """Pass 3 in parallel: out = L src (``adjoint``: L^T src, in gather form) on the owned
    cells from src on the deep cell halo: order 1 one pass; order 2 a = L1 src on the cells
    within 2 hops, b = L1 a within 1, a = L1 b on the owned ones, out = 3 b - 2 a."""
    n, mm = out.shape
    if order == 1:
        _deep_pass(adjoint, src, faces[:n], half_inv, out)
    else:
        _deep_pass(adjoint, src, faces[: rows[2]], half_inv, a)
        _deep_pass(adjoint, a, faces[: rows[1]], half_inv, b)
        _deep_pass(adjoint, b, faces[:n], half_inv, a)
        for c in range(n):
            for j in range(mm):
                out[c, j] = 3.0 * b[c, j] - 2.0 * a[c, j]


@njit(cache=True, error_model="numpy")
def _fold_local(f, slaves, master_index):
    """The periodic fold when every master is owned by the slave's rank: masters += the sums
    of their slaves (in slave order), then slaves = masters."""
    d = f.shape[1]
    acc = np.zeros((slaves.size, d))
    for k in range(slaves.size):
        for i in range(d):
            acc[k, i] = f[slaves[k], i]
    for k in range(slaves.size):
        mk = master_index[k]
        for i in range(d):
            f[mk, i] += acc[k, i]
    for k in range(slaves.size):
        for i in range(d):
            f[slaves[k], i] = f[master_index[k], i]


@njit(cache=True, error_model="numpy")
def _rows(mdu, lumped, u, u0, force, dt, wall, Q, slaves, ua, R):
    """R = M du - dt F on the owned rows (mdu = M du, or lumped m_v du when ``lumped`` is
    non-empty), then the wall rows (I - Q) R + Q u and the slave rows u_s - ua_s (ua_s: the
    master values set by the velocity pass)."""
    n, d = R.shape
    if lumped.size:
        for k in range(n):
            for i in range(d):
                R[k, i] = lumped[k] * (u[k, i] - u0[k, i]) - dt * force[k, i]
    else:
        for k in range(n):
            for i in range(d):
                R[k, i] = mdu[k, i] - dt * force[k, i]
    rw = np.empty(d)
    for w in range(wall.size):
        k = wall[w]
        for i in range(d):
            rw[i] = R[k, i]
        for i in range(d):
            t = rw[i]
            for j in range(d):
                t += Q[w, i, j] * (u[k, j] - rw[j])
            R[k, i] = t
    for a in range(slaves.size):
        k = slaves[a]
        for i in range(d):
            R[k, i] = u[k, i] - ua[k, i]


@njit(cache=True, error_model="numpy")
def _slaves_local(ua, slaves, master_index):
    """ua[slaves] = ua[masters] when every master is owned locally."""
    d = ua.shape[1]
    for k in range(slaves.size):
        for i in range(d):
            ua[slaves[k], i] = ua[master_index[k], i]


_E1, _E2, _E3 = np.empty(0), np.empty((0, 0)), np.empty((0, 0, 0))
_I1, _I3 = np.empty(0, np.int32), np.empty((0, 0, 0))


def supported(terms) -> bool:
    """Whether every term of a step is one this module fuses."""
    return all(t.name in FUSED_TERMS for t in terms)


class FusedResidual:
    """The compiled residual of one :class:`~flipfem.grid.solver.LagrangianStep` (collective
    construction: it checks which halo exchanges any rank needs)."""

    #: the order-2 filter runs over the 3-hop cell halo (2 exchanges instead of 6) when the
    #: passes it repeats on ghost cells are at most this many per owned cell on every rank.
    #: Measured on 2 ranks (benchmarks/bench_mpi.py, SNESFunctionEval): KH 128^2 (0.09
    #: redundant) residual 2-6 % faster than with 6 exchanges; 3D MHD 32^3 (0.38, 12 values
    #: per cell) 20 % slower.
    deep_halo_max_redundant = 0.15

    def __init__(self, step):
        self.step = step
        lm, comm = step.lm, step.comm
        self.lm = lm
        self.cell_dofs = lm.cell_dofs
        by = {t.name: t for t in step.terms}
        self.pressure = by.get("hydro")
        self.magnetic = by.get("magnetic")
        self.hourglass = by.get("hourglass")
        self.balance = by.get("balance")
        self.nodal = [t for t in step.terms if hasattr(t, "nodal_force")]
        imap = step.V.dofmap.index_map
        pf = step._pf
        self.pf = pf
        # which exchanges some rank needs (the others are skipped on every rank)
        self.q1_ghosts = comm.allreduce(imap.num_ghosts, op=MPI.SUM) > 0
        self.fold_remote = pf.active and comm.allreduce(pf.fold_map.num_ghosts,
                                                        op=MPI.SUM) > 0
        self.halo_ghosts = comm.allreduce(lm.halo_map.num_ghosts, op=MPI.SUM) > 0
        self.slaves = pf.slaves if pf.active else _I1
        self.master_index = pf.master_index if pf.active else _I1
        n, d = lm.num_owned, step.d
        self.ut = np.empty((step.n_local, d))
        self._grid = None
        self._x0 = None
        self._r = _E1
        # in parallel the fused exchanges (flipfem.grid.halo): one forward and one reverse for the
        # vertex fields, two forward for the hourglass filter
        self.vhalo = None
        if self.q1_ghosts or self.fold_remote:
            from flipfem.grid.halo import VertexHalo

            self.vhalo = VertexHalo(lm, d)
        self.deep = None
        if self.hourglass is not None:
            nk = self.hourglass.g.shape[1] if hasattr(self.hourglass, "g") else 2**d - d - 1
            if self.halo_ghosts:
                from flipfem.grid.halo import DeepCellHalo

                order = self.hourglass.filter.order
                deep = DeepCellHalo(lm, 1 if order == 1 else 3, nk * d)
                rows = deep.rows
                # the filter rows computed redundantly on ghost cells, per owned cell
                extra = (rows[2] + rows[1] - 2 * n) / max(n, 1) if order == 2 else 0.0
                if comm.allreduce(extra, op=MPI.MAX) <= self.deep_halo_max_redundant:
                    self.deep = deep
                    self._da = np.empty((rows[-2] if order == 2 else n, nk * d))
                    self._db = np.empty((rows[1] if order == 2 else 0, nk * d))
            if self.deep is None:
                self.hvec = lm.halo_vector(nk * d)
        self._n = n
        self._geo_work = None

    def _dveq(self, dt: float) -> np.ndarray:
        """The well-balanced step's dV^eq (0 without a steady equilibrium flow)."""
        b = self.balance
        return 0.0 if b is None or b.dveq is None else b.dveq

    def _new_step(self, grid) -> None:
        """Per-step outputs (fresh arrays, so that a step's results are not overwritten by the
        next step's evaluations)."""
        n, d = self._n, self.step.d
        self.v1 = np.empty(n)
        self.e1 = np.empty(n)
        self.pstar = np.empty(n)
        self.B1 = np.empty((n, d)) if self.magnetic is not None else _E2
        if self.hourglass is not None:
            nk = self.hourglass.g.shape[1]
            self.lq = np.empty((n, nk * d))
            self.cl = np.empty((n, nk * d))
        self._grid = grid

    def local_velocity(self, u_owned: np.ndarray) -> np.ndarray:
        """Owned values -> the local array of the step's velocity function, slaves set to
        their masters, ghosts forward-scattered (only the exchanges some rank needs)."""
        st = self.step
        ua = st._u.x.array.reshape(-1, st.d)
        ua[: st.n_owned] = u_owned
        if self.vhalo is not None:
            self.vhalo.forward(ua)
        elif self.pf.active:
            _slaves_local(ua, self.slaves, self.master_index)
        return ua

    def residual(self, u_owned: np.ndarray):
        """R(u) on the owned dofs (n_owned, d), and the Geometry of the evaluation."""
        from flipfem.grid.state import Geometry, GeometryWork

        st = self.step
        grid = st.grid
        if grid is not self._grid:
            self._new_step(grid)
        if self._geo_work is None:
            self._geo_work = GeometryWork(self._n, st.d)
        d, th, dt = st.d, float(st.theta), float(st.dt)
        u = np.ascontiguousarray(u_owned, dtype=np.float64)
        ua = self.local_velocity(u)
        fa = st._f.x.array.reshape(-1, d)
        P, B, H = self.pressure, self.magnetic, self.hourglass
        if P is not None:
            r = P.r
            if not isinstance(r, np.ndarray):  # solver.density = "cell": r = 1
                if self._r.size != self._n or self._r[0] != r:
                    self._r = np.full(self._n, float(r))
                r = self._r
            visc = (P.qab if P.qa is not None else
                    P.tv if P.tv is not None else _E2)
            pargs = (True, P.m, P.e0, P.p0, r, P.gamma - 1.0, visc)
        else:
            pargs = (False, _E1, _E1, _E1, _E1, 0.0, _E2)
        bargs = (True, B.B0, B.bb) if B is not None else (False, _E2, _E1)
        if H is not None:
            harr = (self.deep.array if self.deep is not None
                    else self.hvec.array.reshape(-1, H.g.shape[1] * d))
            hargs = (True, H.g, harr)
        else:
            hargs = (False, _I3, _E2)
        cells = _cells2 if d == 2 else _cells3
        if grid.x0 is not self._x0:  # the moments of the step-start mesh (3D)
            self.m0 = hex_moments(grid.x0) if d == 3 else _E3
            self._x0 = grid.x0
        self.v1[:] = self._dveq(dt)
        vmin = cells(ua, grid.u0, th, dt, self.cell_dofs, grid.x0, self.m0, grid.a0,
                     grid.volume0, *pargs, *bargs, *hargs, self.ut, fa, self.v1, self.e1,
                     self.pstar, self.B1)
        if H is not None:
            flt = H.filter
            if self.deep is not None:  # q, then C L q, over the deep cell halo
                dh = self.deep
                dh.forward()
                _deep_poly(False, flt.order, harr, dh.faces, dh.half_inv, dh.rows, self._da,
                           self._db, self.lq)
                np.multiply(H.C[:, None], self.lq, out=harr[: self._n])
                dh.forward()
                _deep_poly(True, flt.order, harr, dh.faces, dh.half_inv, dh.rows, self._da,
                           self._db, self.cl)
                _hourglass_G_T(H.g, self.cell_dofs, self.cl, fa)
            elif self.halo_ghosts:  # the filter's collective passes: one exchange each
                self.lq = flt.apply(harr[: self._n])
                rh = flt.adjoint(H.C[:, None] * self.lq)
                _hourglass_G_T(H.g, self.cell_dofs, rh, fa)
            else:
                local = _hourglass_local2 if d == 2 else _hourglass_local3
                local(flt.order, harr, flt.faces, flt.half_inv, H.C, H.g, self.cell_dofs,
                      self.lq, self.cl, fa)
            H._lq, H._dt = self.lq, dt
        # this rank's cells only: no reduction per residual (the SNES callback turns a local
        # tangle into NaN rows, which PETSc's own norms spread to every rank; the step's
        # verdict is reduced once, in LagrangianStep.solve)
        st.tangled_here = bool(vmin <= 0.0)
        if self.vhalo is not None:  # owned slave rows end at 0: _rows sets the constraint
            self.vhalo.reverse(fa)
        elif self.pf.active:
            _fold_local(fa, self.slaves, self.master_index)
        n = st.n_owned
        force = fa[:n]
        for t in self.nodal:
            t.nodal_force(force)
        work = self._geo_work
        work.generation += 1
        geo = Geometry(v1=self.v1, dt=dt, utheta=self.ut, x0=grid.x0, a0=grid.a0,
                       cell_dofs=self.cell_dofs, work=work)
        if P is not None:
            P.p_star, P.e1 = self.pstar, self.e1
        if B is not None:
            B.B1, B.geo = self.B1, geo
        M = grid.mass_matrix
        R = np.empty((n, d))
        u0 = grid.u0
        if M is None:
            _rows(_E2, grid.lumped_mass, u, u0, force, dt, st.wall_dofs, st.wall_q,
                  self.slaves, ua, R)
        else:
            mx = st._mx.array.reshape(-1, d)
            np.subtract(u, u0[:n], out=mx)
            M.mult(st._mx, st._my)
            _rows(st._my.array.reshape(-1, d), _E1, u, u0, force, dt, st.wall_dofs,
                  st.wall_q, self.slaves, ua, R)
        return R, geo
