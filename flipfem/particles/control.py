"""Particle-number control (Lapenta & Brackbill 1995): cell-by-cell replacement of particles.

Every owned cell ``c`` holding ``n_c < min_per_cell`` (split) or ``n_c > max_per_cell`` (merge)
particles gets ``K = target`` new particles k = 1..K, with positions xi_k in the cell, masses
w_k > 0, velocities u_k, specific energies e_k > 0 and extensive extras (the magnetic moment
mu_k), such that the cell's contributions to the grid are unchanged to round-off:

    vertex (trilinear S_v, the cell's 2^d vertices):
        sum_k w_k S_v(xi_k)     = sum_p m_p S_v(xi_p)
        sum_k w_k u_k S_v(xi_k) = sum_p m_p u_p S_v(xi_p)
    cell (the solver's cell shape W_j over the 3^d neighbours, folded at walls):
        sum_k w_k W_j(xi_k)     = sum_p m_p W_j(xi_p)
        sum_k w_k e_k W_j(xi_k) = sum_p m_p e_p W_j(xi_p)
        sum_k mu_k W_j(xi_k)    = sum_p mu_p W_j(xi_p)

Inside one cell all these weights are polynomials of xi: S_v spans Q1 = {xi^a : a_i <= 1} and the
quadratic b-spline weights, folded at a wall or not, span Q2 = {xi^a : a_i <= 2} (3^d functions;
NGP: the constants). So it suffices, whatever the neighbours, walls or periodic wraps, to match
the per-cell polynomial moments

    b_m = sum_p m_p phi(xi_p),  b_e = sum_p m_p e_p phi(xi_p),  b_mu = sum_p mu_p phi(xi_p)
    B_u = sum_p m_p u_p psi(xi_p)
    (phi a basis of Q2, of Q1 when the cell shape is NGP; psi a basis of Q1)

The bases are tensor Bernstein polynomials of s = (xi - lo) / (hi - lo), [lo, hi] the bounding
box of the cell's old particles (Q_k is invariant under that per-axis affine map, and the
Bernstein basis on the box keeps the small systems well conditioned for concentrated clusters).

Method, per controlled cell (all cells at once: stacked numpy arrays; the only Python loops run
over candidate kinds, Newton iterations and elimination steps, never over cells or particles):

1. Candidate positions xi_k and a prior (w0_k, e0_k, u0_k, g0_k = (mu/m)_0) for every new
   particle, tried in turn until one gives an accepted solution:
   - split (``spreads``): child j of parent p = j mod n_c sits at xi_p + delta h o_j (h the
     mean particle spacing of the cell per direction, o_j Halton offsets centred per parent,
     clipped to the cell) and inherits its parent's data: w0 = m_p / J_p, e0 = e_p, u0 = u_p,
     g0 = mu_p / m_p. Spreads delta = 0.5, 0.3, ... 0.01 are tried, largest first.
   - merge (``merges``): ``"mean"``/``"uniform"``: a tensor lattice of K points spanning
     [lo, hi] (end points included; ``"mean"`` moves the middle line of each direction to the
     old particles' mass-weighted mean), prior w0 = M_c / K and e0, u0, g0 the cloud-in-cell
     averages of the old particles; needs K to factor into d sizes >= 3. ``"subset"``,
     ``"subset_stacked"``: a re-weighted subset of the old particles, from Caratheodory
     elimination (repeatedly move the weights along a null vector of R + 1 columns of the
     moment matrix until one weight is zero, and drop it): on the R = 2 * 3^d stacked mass and
     energy moments (each kept particle keeps its e_p) it reaches max(K, 2 * 3^d) particles
     with w >= 0 whatever the old distribution (Caratheodory's theorem); ``"subset"``
     continues on the mass moments alone down to K and takes the energies from step 2.
2. Masses by maximum entropy relative to the prior (the I-projection onto the moment
   constraints): w_k = w0_k exp(phi(xi_k) . lam), lam from Newton's method on the convex dual
   F(lam) = sum_k w0_k exp(phi_k . lam) - b_m . lam (gradient sum_k w_k phi_k - b_m, Hessian
   sum_k w_k phi_k phi_k^T, backtracking line search). Positive by construction; Newton
   converges when b_m lies strictly inside the cone of the candidates' phi_k, i.e. when a
   positive solution on those points exists, and then w matches b_m to round-off (this
   replaces the minimum-norm deviation from uniform masses, which turns negative in most
   concentrated or bimodal cells). Specific energies likewise, w_k e_k = w_k e0_k
   exp(phi_k . lam_e), so e_k > 0.
3. Velocities with the least mass-weighted change from the prior,
   min sum_k w_k |u_k - u0_k|^2 subject to the Q1 momentum moments:
   u_k = u0_k + psi(xi_k) . Lam, (sum_k w_k psi_k psi_k^T) Lam = B_u - sum_k w_k u0_k psi_k
   (with a uniform prior this is the minimum kinetic energy solution). Extensive extras the
   same way with weights 1/w: mu_k = w_k (g0_k + phi(xi_k) . Lam).
4. A cell's candidate is rejected if Newton does not converge, a mass is below ``floor`` times
   the mean new mass, an energy below ``floor`` times the cell's smallest old energy, or a
   moment residual above ``tol``; the next candidate is then tried. A cell for which all fail
   keeps its old particles and is counted in ``skipped``. Zero or negative masses and
   energies are never created.

Limits. Exact Q2 moments need K >= 3^d points (2^d with NGP). Merges of cells with more than
2 * 3^d particles always succeed (the stacked subset), with K particles when K >= 2 * 3^d (18 in
2D, 54 in 3D), else K where a lattice or the K-subset works and 2 * 3^d otherwise; smaller
cells may be skipped. Splits are harder: Q2 contains the products S_v S_w, so the new
particles must reproduce the cell's consistent mass matrix sum_p m_p S_v S_w; a cell of about
2^d particles sits near the boundary of the moment cone, and its children must stay close to
their parents and come out with uneven masses. Cells of 1 particle are never split (their
moments are a point's); 2D cells of 4 particles split; in 3D, cells of 8 particles split with
small spreads and 12-25 % of them fail (K = 64..32; 57 % for K = 27), cells of 12 or more
split reliably to K >= 32..36 (to K = 27, 10-30 % fail). Matching only moments changes the
velocity distribution inside the cell (prior plus a Q1 correction) and so the particles'
kinetic energy: merges lose the sub-cell velocity fluctuations the K new particles cannot
carry, splits add a little;
``control`` reports the relative change of the total kinetic energy. With ``heat`` that
change goes into the new particles' internal energy, cell by cell, so the total energy is
kept (the energy moments then change by the heat; the scenes' default,
``control.heat = true``).

Ids. The old particles of a cell are taken in the order of their ids, so that a cell's new
particles do not depend on the order the store holds them in (which differs with the number of
ranks: the migration fills holes); the survivors keep their ids, the removed ones' ids are not
used again, and the new particles get the next free ids in the order of the logical cell ids
and, within a cell, of their index k (:func:`flipfem.particles.store.number_new`): the same ids
for the same particles on any number of ranks.

Under MPI each rank controls its owned cells; the returned counts are reduced and the new
particles' counts per cell gathered (their ids).
"""

from __future__ import annotations

import time

import numpy as np
from mpi4py import MPI

from flipfem.geometry import natural
from flipfem.particles import store as particles

#: polynomial degree per direction of the cell-centred shapes inside one cell
CELL_DEGREE = {"quadratic_bspline": 2, "ngp": 0}

#: merge candidates, tried in order: lattices (see _lattice_prior), then subsets of the old
#: particles (see _subset)
MERGES = ("mean", "uniform", "subset", "subset_stacked")

#: relative spreads of the split children, tried in order (fractions of the particle spacing)
SPREADS = (0.5, 0.3, 0.15, 0.08, 0.04, 0.02, 0.01)

_EXP_MAX = 700.0
_DIVERGED = 40.0


# -- polynomial bases -----------------------------------------------------------------------------
def _bernstein(s: np.ndarray, deg: int) -> np.ndarray:
    """Tensor Bernstein basis of degree ``deg`` per direction at s (..., d): (..., (deg+1)^d)."""
    lead, d = s.shape[:-1], s.shape[-1]
    if deg == 0:
        return np.ones((*lead, 1))
    t = 1.0 - s
    f = np.stack([t, s] if deg == 1 else [t * t, 2.0 * s * t, s * s], axis=-1)
    out = f[..., 0, :]
    for a in range(1, d):
        out = (out[..., :, None] * f[..., a, None, :]).reshape(*lead, -1)
    return out


def lattice_shape(target, d: int, nmin: int = 3) -> tuple[int, ...]:
    """The merge lattice for ``target``: an explicit shape, or the most cubic factorisation of an
    integer into d factors >= nmin. ValueError when there is none."""
    if not np.isscalar(target):
        shape = tuple(int(n) for n in target)
        if len(shape) != d or min(shape) < nmin:
            raise ValueError(f"lattice {shape} needs {d} sizes >= {nmin}")
        return shape
    K = int(target)

    def factorisations(n, k, lo):
        if k == 1:
            if n >= lo:
                yield (n,)
            return
        for f in range(lo, round(n ** (1.0 / k)) + 1):
            if n % f == 0:
                for rest in factorisations(n // f, k - 1, f):
                    yield (f, *rest)

    best = min(factorisations(K, d, nmin), key=lambda s: s[-1] - s[0], default=None)
    if best is None:
        near = [n for n in range(max(nmin**d, K - 12), K + 13)
                if next(factorisations(n, d, nmin), None) is not None]
        raise ValueError(f"target {K} is not a product of {d} factors >= {nmin} "
                         f"(exact Q{nmin - 1} moments need that many points per direction); "
                         f"nearby feasible targets: {near}")
    return best


def _halton_offsets(K: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets in [-1, 1]^d of up to K children of one parent (Halton points) and, per count J,
    the mean of the first J (to centre them): (K, d), (K+1, d)."""
    idx = np.arange(1, K + 1)
    o = 2.0 * np.stack([particles._radical_inverse(idx, b) for b in (2, 3, 5)[:d]], -1) - 1.0
    mean = np.zeros((K + 1, d))
    mean[1:] = np.cumsum(o, axis=0) / np.arange(1, K + 1)[:, None]
    return o, mean


# -- small batched linear algebra -----------------------------------------------------------------
def _psolve(H: np.ndarray, r: np.ndarray, rcond: float = 1e-14) -> np.ndarray:
    """Solve symmetric positive semi-definite systems H (n, m, m) x = r (n, m, k): LU, and a
    pseudo-inverse (eigen-decomposition) for the systems that LU cannot solve accurately."""
    x = None
    try:
        x = np.linalg.solve(H, r)
        bad = ~(np.abs(H @ x - r).max(axis=(1, 2))
                <= 1e-10 * np.abs(r).max(axis=(1, 2)) + 1e-300)
    except np.linalg.LinAlgError:
        bad = np.ones(H.shape[0], bool)
    if bad.any():
        lam, V = np.linalg.eigh(H[bad])
        keep = lam > rcond * lam[:, -1:]
        inv = np.divide(1.0, lam, out=np.zeros_like(lam), where=keep)
        xb = V @ (inv[..., None] * (np.swapaxes(V, 1, 2) @ r[bad]))
        if x is None:
            x = np.empty_like(r)
        x[bad] = xb
    return x


def _maxent(A, b, q0, scale, tol, maxit):
    """Maximum-entropy positive solution of A q = b: q = q0 exp(A^T lam) (batched Newton).

    A (n, m, K), b (n, m), q0 (n, K) > 0, scale (n,) > 0. Returns q (n, K) and converged (n,)
    (max |A q - b| <= tol * scale).
    """
    n, m, _K = A.shape
    At = np.swapaxes(A, 1, 2)
    lam = np.zeros((n, m))
    q = q0.copy()
    F = q.sum(axis=1)
    done = np.zeros(n, bool)
    best = np.full(n, np.inf)
    idle = np.zeros(n, int)
    for _ in range(maxit):
        r = (A @ q[..., None])[..., 0] - b
        res = np.abs(r).max(axis=1)
        done |= res <= tol * scale
        # stagnation (no halving of the residual in 4 iterations): no positive solution here
        better = res < 0.5 * best
        best = np.where(better, res, best)
        idle = np.where(better, 0, idle + 1)
        done |= idle > 4
        act = np.flatnonzero(~done)
        if act.size == 0:
            break
        Aa, Ata, qa = A[act], At[act], q[act]
        H = (Aa * qa[:, None, :]) @ Ata
        dl = -_psolve(H, r[act, :, None])[..., 0]
        slope = np.sum(r[act] * dl, axis=1)
        t = np.ones(act.size)
        pending = np.ones(act.size, bool)
        for _ in range(30):
            i = np.flatnonzero(pending)
            if i.size == 0:
                break
            lt = lam[act[i]] + t[i, None] * dl[i]
            z = np.clip((Ata[i] @ lt[..., None])[..., 0], -_EXP_MAX, _EXP_MAX)
            qt = q0[act[i]] * np.exp(z)
            Ft = qt.sum(axis=1) - np.sum(b[act[i]] * lt, axis=1)
            F0 = F[act[i]]
            ok = Ft <= F0 + 1e-4 * t[i] * slope[i] + 1e-13 * np.abs(F0)
            j = act[i[ok]]
            lam[j], q[j], F[j] = lt[ok], qt[ok], Ft[ok]
            far = np.where(q0[j] > 0, np.abs(z[ok]), 0.0).max(axis=1) > _DIVERGED
            done[j[far]] = True         # weights ratios beyond e^40: no positive solution
            pending[i[ok]] = False
            t[i[~ok]] *= 0.5
        stuck = act[pending]        # no descent possible: give up on these cells
        done[stuck] = True
    r = (A @ q[..., None])[..., 0] - b
    conv = np.abs(r).max(axis=1) <= tol * scale
    return q, conv


def _weighted_fit(A, w, rhs):
    """The x minimising sum_k |x_k|^2 / w_k subject to sum_k x_k A_k = rhs: x_k = w_k A_k . Lam.

    A (n, m, K), w (n, K) >= 0, rhs (n, m, c) -> x (n, K, c).
    """
    At = np.swapaxes(A, 1, 2)
    H = (A * w[:, None, :]) @ At
    x = np.zeros((*w.shape, rhs.shape[2]))
    for _ in range(3):                      # iterative refinement against ill-conditioning
        x += w[..., None] * (At @ _psolve(H, rhs - A @ x))
    return x


def _null_vector(As):
    """A null vector of each R x (R+1) block As (n, R, R+1), max-norm 1: (n, R+1)."""
    n, R = As.shape[:2]
    z = -np.ones((n, R + 1))
    try:
        z[:, :R] = np.linalg.solve(As[:, :, :R], As[:, :, R:])[..., 0]
        bad = ~(np.abs(As @ z[..., None])[..., 0].max(axis=1)
                <= 1e-12 * np.abs(As).max(axis=(1, 2)) * np.abs(z).max(axis=1))
    except np.linalg.LinAlgError:
        bad = np.ones(n, bool)
    if bad.any():
        z[bad] = np.linalg.svd(As[bad])[2][:, -1, :]
    return z / np.abs(z).max(axis=1, keepdims=True)


def _eliminate(A, w, active, T):
    """Caratheodory reduction: drop particles while keeping A w and w >= 0 (batched).

    A (n, R, P), w (n, P) >= 0, active (n, P) bool, T (n,) >= R target counts. Each step takes
    R + 1 active columns of a cell, a null vector z of that R x (R+1) block, and moves
    w -> w - t z with the smallest |t| that zeroes one weight, which is then dropped.
    """
    w, active = w.copy(), active.copy()
    R = A.shape[1]
    rows = np.arange(R)
    while True:
        cnt = active.sum(axis=1)
        I = np.flatnonzero(cnt > T)
        if I.size == 0:
            return w, active
        cols = np.argsort(~active[I], axis=1, kind="stable")[:, : R + 1]
        As = A[I[:, None, None], rows[None, :, None], cols[:, None, :]]
        z = _null_vector(As)
        ws = np.take_along_axis(w[I], cols, axis=1)
        big = np.inf * np.ones_like(ws)
        rp = np.divide(ws, z, out=big.copy(), where=z > 1e-12)
        rn = np.divide(ws, -z, out=big.copy(), where=z < -1e-12)
        kp, kn = rp.argmin(axis=1), rn.argmin(axis=1)
        r = np.arange(I.size)
        tp, tn = rp[r, kp], rn[r, kn]
        plus = tp <= tn
        t = np.where(plus, tp, -tn)
        k = np.where(plus, kp, kn)
        ws = np.maximum(ws - t[:, None] * z, 0.0)
        ws[r, k] = 0.0
        wi, ai = w[I], active[I]
        np.put_along_axis(wi, cols, ws, axis=1)
        ai[r, cols[r, k]] = False
        w[I], active[I] = wi, ai


# -- the control pass ----------------------------------------------------------------------------
def control(lm, store, min_per_cell: int, target: int, max_per_cell: int,
            cell_shape: str = "quadratic_bspline", *, floor: float = 1e-3,
            spreads=SPREADS, merges=MERGES, tol: float = 1e-13, maxit: int = 40,
            chunk: int | None = None, heat: bool = False) -> dict:
    """Replace the particles of cells with too few or too many of them (collective).

    Args:
        lm: the :class:`~flipfem.geometry.mesh.LogicalMesh`.
        store: the :class:`~flipfem.particles.store.ParticleStore`, modified in place: particles of
            untouched cells keep their order, values and ids; new particles are appended, with
            new ids from ``store.next_id`` (advanced past them). Every ``extra`` array (e.g.
            ``"moment"``) is treated as an extensive quantity deposited with the cell shape.
        min_per_cell, max_per_cell: cells with 0 < n_c < min are split, n_c > max merged.
        target: new particles per controlled cell K, min <= K <= max and K >= 3^d (2^d with
            NGP): the number of moments each quantity has to match.
        cell_shape: the solver's cell shape (``"quadratic_bspline"`` or ``"ngp"``).
        floor: smallest accepted new mass, relative to the cell's mean new mass, and new
            specific energy, relative to the cell's smallest old one.
        spreads: split spreads delta to try, largest first.
        merges: merge candidates to try, in order (a subset of :data:`MERGES`).
        tol: accepted moment residual, relative to the cell's sum of |q_p|.
        maxit: Newton iterations of the maximum-entropy solves.
        chunk: cells solved together (memory bound); default from the system sizes.
        heat: keep each controlled cell's total energy: the kinetic energy its new particles'
            velocities do not carry, sum_p m_p |u_p|^2 / 2 - sum_k w_k |u_k|^2 / 2, goes into
            their specific energies, e_k += that / M_c (M_c the cell's mass), so the cell's
            internal energy deposit changes by exactly that heat (a candidate whose energies
            would not stay positive is rejected). Off: the energy moments are kept instead,
            and merges lose the sub-cell velocity fluctuations' energy.

    Returns:
        Global counts: ``cells_split``, ``cells_merged``, ``created``, ``removed``,
        ``skipped`` (cells that kept their particles: no positive solution found), ``empty``
        (cells without particles, which nothing can refill), ``particles`` (total after),
        ``seconds`` (slowest rank), and ``kinetic_energy_change`` (global relative change of
        sum m |u|^2 / 2 over the pass).
    """
    t0 = time.perf_counter()
    comm = lm.comm
    d = lm.dim
    if cell_shape not in CELL_DEGREE:
        raise ValueError(f"no polynomial degree known for cell shape {cell_shape!r}")
    degc = CELL_DEGREE[cell_shape]
    degm = max(1, degc)
    K = int(target)
    if K < (degm + 1) ** d:
        raise ValueError(f"target {K} < {(degm + 1) ** d}: fewer new particles than moments to "
                         f"match (Q{degm} in {d}D); use target >= {(degm + 1) ** d}")
    if not (0 < min_per_cell <= K <= max_per_cell):
        raise ValueError(f"need 0 < min_per_cell <= target <= max_per_cell, got "
                         f"{min_per_cell}, {K}, {max_per_cell}")
    try:
        shape = lattice_shape(K, d, degm + 1)
    except ValueError:
        shape = None                              # no merge lattice: subsets only
    opts = dict(K=K, shape=shape, degc=degc, degm=degm, floor=floor, tol=tol, maxit=maxit,
                heat=bool(heat))

    counts = np.bincount(store.cell, minlength=lm.num_owned)[: lm.num_owned]
    split = (counts > 1) & (counts < min_per_cell)   # one particle: its moments are a point's
    merge = counts > max_per_cell
    ke_before = 0.5 * float(np.sum(store.mass * np.sum(store.velocity**2, axis=1)))

    order = np.lexsort((store.id, store.cell))        # by cell, within a cell by id
    start = np.concatenate([[0], np.cumsum(counts)])
    nb = (degm + 1) ** d
    if chunk is None:
        chunk = max(64, int(2e7 // (8 * 2 * nb * max(K, int(counts.max(initial=1))))))

    remove, new = [], []
    done = {"split": 0, "merge": 0}
    for kind, cells, cands in (("split", np.flatnonzero(split), spreads),
                               ("merge", np.flatnonzero(merge), merges)):
        for c0 in range(0, cells.size, chunk):
            cc = cells[c0 : c0 + chunk]
            ok, out = _control_cells(store, _ranges(order, start, cc), counts[cc], cc, kind,
                                     cands, opts)
            if ok.any():
                remove.append(_ranges(order, start, cc[ok]))
                new.append(out)
                done[kind] += int(ok.sum())

    n_removed = int(sum(r.size for r in remove))
    n_created = int(sum(len(o["mass"]) for o in new))
    merged = {k: np.concatenate([o[k] for o in new]) for k in new[0]} if new else {}
    ids, store.next_id = particles.number_new(
        comm, lm.cell_logical[merged["cell"]] if merged else np.empty(0, np.int64),
        particles.first_free_id(comm, store))
    if remove:
        mask = np.ones(len(store), bool)
        mask[np.concatenate(remove)] = False
        store.keep(mask)
        merged["x"] = natural.push_forward(lm.vertex_coords, lm.cell_vertices, merged["cell"],
                                           merged["xi"])
        merged["id"] = ids
        store.append(merged)
    ke_after = 0.5 * float(np.sum(store.mass * np.sum(store.velocity**2, axis=1)))

    wanted = (counts > 0) & ((counts < min_per_cell) | merge)
    skipped = int(np.count_nonzero(wanted)) - done["split"] - done["merge"]
    loc = np.array([done["split"], done["merge"], n_created, n_removed, skipped,
                    int(np.count_nonzero(counts == 0)), len(store)], dtype=np.int64)
    glob = comm.allreduce(loc, op=MPI.SUM)
    ke = comm.allreduce(np.array([ke_before, ke_after]), op=MPI.SUM)
    stats = dict(zip(("cells_split", "cells_merged", "created", "removed", "skipped", "empty",
                      "particles"), map(int, glob), strict=True))
    stats["kinetic_energy_change"] = float((ke[1] - ke[0]) / ke[0]) if ke[0] > 0 else 0.0
    stats["seconds"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return stats


def _ranges(order, start, cells):
    """Indices (into the store) of the particles of ``cells``, cell by cell."""
    n = start[cells + 1] - start[cells]
    first = np.repeat(start[cells] - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
    return order[first + np.arange(n.sum())]


class _Cells:
    """The old particles of a chunk of controlled cells and their moments."""

    def __init__(self, store, pidx, n, degc, degm):
        self.n = n
        self.nc = n.size
        self.seg = np.concatenate([[0], np.cumsum(n)[:-1]])
        self.rep = np.repeat(np.arange(self.nc), n)
        self.slot = np.arange(pidx.size) - self.seg[self.rep]    # rank inside the cell
        self.xi = store.xi[pidx]
        self.m = store.mass[pidx]
        self.e = store.energy[pidx]
        self.u = store.velocity[pidx]
        self.extras = {k: v[pidx].reshape(pidx.size, -1) for k, v in store.extra.items()}
        self.extras_shape = {k: v.shape[1:] for k, v in store.extra.items()}
        self.degc, self.degm = degc, degm
        seg = self.seg
        self.lo = np.minimum.reduceat(self.xi, seg, axis=0)
        hi = np.maximum.reduceat(self.xi, seg, axis=0)
        self.width = np.maximum(hi - self.lo, 1e-12)
        self.s = (self.xi - self.lo[self.rep]) / self.width[self.rep]
        self.phim = _bernstein(self.s, degm)
        self.phic = self.phim if degc == degm else _bernstein(self.s, degc)
        psi = _bernstein(self.s, 1)

        def seg_sum(v):
            return np.add.reduceat(v, seg, axis=0)

        m, e, u = self.m, self.e, self.u
        self.b_m = seg_sum(self.phim * m[:, None])
        self.b_e = seg_sum(self.phic * (m * e)[:, None])
        self.B_u = seg_sum(psi[:, :, None] * (m[:, None] * u)[:, None, :])
        self.B_x = {k: seg_sum(self.phic[:, :, None] * v[:, None, :])
                    for k, v in self.extras.items()}
        self.M = seg_sum(m)
        self.K = seg_sum(0.5 * m * np.sum(u * u, axis=1))
        self.E = np.maximum(seg_sum(np.abs(m * e)), 1e-300)
        self.P = np.maximum(seg_sum(m * np.linalg.norm(u, axis=1)), 1e-300)
        self.X = {k: np.maximum(seg_sum(np.abs(v).sum(axis=1)), 1e-300)
                  for k, v in self.extras.items()}
        self.emin = np.minimum.reduceat(e, seg)

    def bases(self, todo, xin):
        """Bases at candidate positions xin (nt, K, d) of cells ``todo``: (nt, nb, K) each."""
        sn = (xin - self.lo[todo, None]) / self.width[todo, None]
        Am = np.swapaxes(_bernstein(sn, self.degm), 1, 2)
        Ac = Am if self.degc == self.degm else np.swapaxes(_bernstein(sn, self.degc), 1, 2)
        return Am, Ac, np.swapaxes(_bernstein(sn, 1), 1, 2)

    def padded(self, todo, values, fill=0.0):
        """Per-particle values of cells ``todo`` as (nt, max n, ...) arrays."""
        local = np.full(self.nc, -1)
        local[todo] = np.arange(todo.size)
        sel = local[self.rep] >= 0
        out = np.full((todo.size, int(self.n[todo].max()), *values.shape[1:]), fill,
                      dtype=values.dtype)
        out[local[self.rep[sel]], self.slot[sel]] = values[sel]
        return out


def _control_cells(store, pidx, n, cells, kind, candidates, o):
    """Replace the particles of ``cells`` (all split, or all merge), trying ``candidates`` in
    turn. Returns ok (ncells,) and the new particles' arrays (without ``x``)."""
    C = _Cells(store, pidx, n, o["degc"], o["degm"])
    ok = np.zeros(C.nc, bool)
    parts = []
    for cand in candidates:
        todo = np.flatnonzero(~ok)
        if todo.size == 0:
            break
        if kind == "split":
            xin, w0, e0, u0, g0 = _children(C, todo, o["K"], float(cand))
            valid = np.ones(w0.shape, bool)
        elif cand in ("mean", "uniform"):
            if o["shape"] is None:
                continue
            xin, w0, e0, u0, g0 = _lattice_prior(C, todo, o["shape"], cand)
            valid = np.ones(w0.shape, bool)
        else:
            xin, w0, e0, u0, g0, valid = _subset(C, todo, o, stacked=cand == "subset_stacked")
            red = valid.sum(axis=1) < C.n[todo]           # a merge must remove particles
            todo, xin, w0, e0, u0, valid = todo[red], xin[red], w0[red], e0[red], u0[red], \
                valid[red]
            g0 = {k: v[red] for k, v in g0.items()}
            if todo.size == 0:
                continue
        res = _solve(C, todo, xin, w0, e0, u0, g0, valid, o)
        if res is not None:
            ok[res.pop("_cells")] = True
            parts.append(res)
    names = ["cell", "xi", "mass", "energy", "velocity", *store.extra]
    out = {k: np.concatenate([r[k] for r in parts]) for k in names} if parts else {}
    if out:
        out["cell"] = cells[out["cell"]].astype(np.int32)
    return ok, out


def _solve(C, todo, xin, w0, e0, u0, g0, valid, o):
    """Masses, energies (maximum entropy), velocities and extras (weighted least change) of the
    candidates; the accepted cells' new particles, or None."""
    tol, floor = o["tol"], o["floor"]
    xin = np.clip(xin, 0.0, 1.0)
    Am, Ac, A1 = C.bases(todo, xin)
    w, conv = _maxent(Am, C.b_m[todo], w0, C.M[todo], tol, o["maxit"])
    cnt = valid.sum(axis=1)
    wmin = np.where(valid, w, np.inf).min(axis=1)
    g = np.flatnonzero(conv & (wmin > floor * C.M[todo] / cnt))
    todo, xin, w, e0, u0, valid = todo[g], xin[g], w[g], e0[g], u0[g], valid[g]
    g0 = {k: v[g] for k, v in g0.items()}
    Am, Ac, A1 = Am[g], Ac[g], A1[g]
    q, good = _maxent(Ac, C.b_e[todo], w * e0, C.E[todo], tol, o["maxit"])
    en = np.divide(q, w, out=np.zeros_like(q), where=valid)
    low = C.emin[todo, None]
    good &= np.all(~valid | ((en >= floor * low) & ((en > 0) | (low <= 0))), axis=1)
    mom = u0 * w[..., None]
    mom += _weighted_fit(A1, w, C.B_u[todo] - A1 @ mom)
    good &= np.abs(A1 @ mom - C.B_u[todo]).max(axis=(1, 2)) <= tol * C.P[todo]
    ext = {}
    for k in g0:
        ext[k] = g0[k] * w[..., None]
        ext[k] += _weighted_fit(Ac, w, C.B_x[k][todo] - Ac @ ext[k])
        good &= np.abs(Ac @ ext[k] - C.B_x[k][todo]).max(axis=(1, 2)) <= tol * C.X[k][todo]
    vel = np.divide(mom, w[..., None], out=np.zeros_like(mom), where=valid[..., None])
    if o["heat"]:
        # the kinetic energy the new velocities do not carry, as heat spread over the mass
        lost = C.K[todo] - 0.5 * np.sum(np.where(valid, w * np.sum(vel * vel, axis=2), 0.0),
                                        axis=1)
        en = np.where(valid, en + (lost / C.M[todo])[:, None], en)
        good &= np.all(~valid | (en > 0.0), axis=1)
    good &= np.all(np.isfinite(vel), axis=(1, 2)) & np.all(np.isfinite(en), axis=1)
    if not good.any():
        return None
    keep = valid & good[:, None]
    cell = np.broadcast_to(todo[:, None], keep.shape)
    return dict(cell=cell[keep], xi=xin[keep], mass=w[keep], energy=en[keep],
                velocity=vel[keep], _cells=todo[good],
                **{k: v[keep].reshape(int(keep.sum()), *C.extras_shape[k])
                   for k, v in ext.items()})


def _children(C, todo, K, delta):
    """Split prior for cells ``todo``: K children around the old particles (see module doc)."""
    d = C.xi.shape[1]
    j = np.arange(K)[None, :]
    nn = C.n[todo, None]
    par = C.seg[todo, None] + j % nn                    # (nt, K) rows of the parents
    rank = j // nn
    J = K // nn + ((j % nn) < (K % nn))                 # children of that parent
    o, omean = _halton_offsets(K, d)
    off = o[rank] - omean[J]                            # (nt, K, d), centred per parent
    h = C.width[todo] / C.n[todo, None] ** (1.0 / d)
    xin = C.xi[par] + delta * h[:, None, :] * off
    g0 = {k: v[par] / C.m[par][..., None] for k, v in C.extras.items()}
    return xin, C.m[par] / J, C.e[par], C.u[par], g0


def _lattice_prior(C, todo, shape, kind):
    """Merge prior for cells ``todo``: a tensor lattice spanning the old particles' bounding box
    (``"uniform"``: evenly spaced; ``"mean"``: mapped piecewise linearly so that the middle of
    the box goes to the mass-weighted mean of the old particles, per direction), uniform masses,
    cloud-in-cell averages of e, u and extras/m of the old particles."""
    s, m = C.s, C.m
    d = s.shape[1]
    K = int(np.prod(shape))
    nt = todo.size
    local = np.full(C.nc, -1)
    local[todo] = np.arange(nt)
    pm = local[C.rep] >= 0
    sp, cp = s[pm], local[C.rep[pm]]
    axes = [np.linspace(0.0, 1.0, k) for k in shape]
    eta = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    eta = np.broadcast_to(eta, (nt, K, d))
    if kind == "mean":
        mt = np.bincount(cp, m[pm], minlength=nt)
        mu = np.stack([np.bincount(cp, m[pm] * sp[:, a], minlength=nt) for a in range(d)], -1)
        mu = np.clip(mu / mt[:, None], 0.05, 0.95)[:, None, :]
        eta = np.where(eta <= 0.5, 2.0 * eta * mu, mu + (2.0 * eta - 1.0) * (1.0 - mu))
    xin = C.lo[todo, None] + C.width[todo, None] * eta
    # cloud-in-cell of the old particles onto the lattice lines of their cell
    nsh = np.asarray(shape)
    strides = np.array([int(np.prod(nsh[a + 1 :])) for a in range(d)])
    node = cp * K
    f = np.empty(sp.shape)
    for a in range(d):
        lines = eta[:, :: strides[a], a][:, : nsh[a]]        # (nt, n_a)
        i = np.clip(np.sum(sp[:, a, None] >= lines[cp], axis=1) - 1, 0, nsh[a] - 2)
        left, right = lines[cp, i], lines[cp, i + 1]
        f[:, a] = np.clip((sp[:, a] - left) / np.maximum(right - left, 1e-300), 0.0, 1.0)
        node = node + i * strides[a]
    q = np.column_stack([m[pm], (m * C.e)[pm], m[pm, None] * C.u[pm],
                         *[v[pm] for v in C.extras.values()]])
    acc = np.zeros((nt * K, q.shape[1]))
    for corner in range(2**d):
        bits = (corner >> np.arange(d)) & 1
        wgt = np.prod(np.where(bits, f, 1.0 - f), axis=1)
        at = node + (bits * strides).sum()
        for c in range(q.shape[1]):
            acc[:, c] += np.bincount(at, wgt * q[:, c], minlength=nt * K)
    acc = acc.reshape(nt, K, -1)
    mass = acc[..., 0]
    M = mass.sum(axis=1)
    has = mass > 1e-14 * M[:, None]
    mean = acc.sum(axis=1) / M[:, None]                      # cell averages per unit mass
    spec = np.where(has[..., None], acc / np.where(has, mass, 1.0)[..., None],
                    mean[:, None, :])
    nu = C.u.shape[1]
    g0, col = {}, 2 + nu
    for k, v in C.extras.items():
        g0[k] = spec[..., col : col + v.shape[1]]
        col += v.shape[1]
    w0 = np.repeat((M / K)[:, None], K, axis=1)
    return xin, w0, spec[..., 1], spec[..., 2 : 2 + nu], g0


def _subset(C, todo, o, stacked):
    """Merge prior for cells ``todo``: a re-weighted subset of the old particles.

    Caratheodory reduction of the old masses on the stacked mass and energy moments (each kept
    particle keeping its e_p) leaves max(K, 2 nb) particles with w >= 0 that match both exactly;
    unless ``stacked``, the mass moments alone then take it down to K (the energies come from
    the maximum-entropy solve).
    """
    K, nb = o["K"], C.phim.shape[1]
    rows = np.concatenate([C.phim, C.phic * C.e[:, None]], axis=1)
    A = np.swapaxes(C.padded(todo, rows), 1, 2)
    w = C.padded(todo, C.m)
    active = C.padded(todo, np.ones(C.m.size, bool), False)
    R = rows.shape[1]
    w, active = _eliminate(A, w, active, np.full(todo.size, max(K, R)))
    if not stacked and K < R:
        w, active = _eliminate(A[:, :nb], w, active, np.full(todo.size, K))
    w = np.where(active, w, 0.0)
    g0 = {k: C.padded(todo, v / C.m[:, None]) for k, v in C.extras.items()}
    return (C.padded(todo, C.xi), w, C.padded(todo, C.e), C.padded(todo, C.u), g0,
            active & (w > 0))
