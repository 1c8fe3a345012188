"""Physics-based preconditioning of the implicit grid step: the lumped-mass wave operator,
inverted through its cell-centred Schur complement with one algebraic-multigrid V-cycle.

The Jacobian of the step residual R(u) = M (u - u^n) - dt F(u^theta) (:mod:`flipfem.grid.solver`)
is, to leading order in the displacement of one step,

    J ~ P = D + C^T W C,

D the lumped mass (plus the hourglass viscosity's diagonal) and C^T W C the stiffness of the
step's stored energies, one term per cell c:

- gas pressure: the row (A_cv)_v (the cell's volume gradient), weight
  w_p = theta^2 dt^2 (p_c / V_c) (1 + (gamma - 1) / r_c)  (= theta^2 dt^2 gamma p / V at r = 1):
  dp*/dV^{n+1} = -theta gamma p / V and dV^{n+1}/du = theta dt A;
- magnetic field (ideal MHD, :mod:`flipfem.grid.physics.magnetic`): the d rows of the flux change
  delta(V B)_i = sum_w [(A_cw . B) dx_wi - B_i (A_cw . dx_w)], weight w_m = theta dt^2 / (2 V_c):
  the second variation of W_c = |F Phi|^2 / (2 V) is exactly |delta(V B)|^2 / (2 V^2) V, and the
  step's force is the discrete (midpoint) gradient of W. The rows hold the fast (compressive)
  and the Alfven (tension, field-aligned) parts alike.

Walls and periodic faces enter as in the residual: the columns of C are projected on the wall
tangents, Pi_v = I - Q_v, and a periodic slave's column is its master's. With D diagonal the
Woodbury identity gives P^-1 exactly from a cell-centred SPD problem:

    P^-1 r = D^-1 r - D^-1 C^T S^-1 C D^-1 r,     S = W^-1 + C D^-1 C^T,

(Chacon, Knoll & Finn 2002: eliminate the velocity, solve the pressure-like problem by
multigrid, recover the velocity). S is a cell Laplacian scaled by theta^2 dt^2 c^2 plus the
cell "mass" W^-1 ~ V / (theta^2 dt^2 gamma p): at small steps it is diagonal, at large steps
the Laplacian dominates and an AMG V-cycle (hypre BoomerAMG, or PETSc GAMG) keeps the work per
application independent of the mesh. The Jacobian-free Krylov iteration on the true J then
only has to correct what P leaves out (consistent against lumped mass, the hourglass
viscosity's off-diagonal coupling, the geometric stiffness p dA/dx). The rows are taken at the
moved mesh of the Newton iterate: a step that shears a cell by a fraction of its width
rotates its volume gradients (with the rows of x^n the Krylov count at CFL 32 is 20x larger).

Measured (benchmarks/RESULTS.md, bench_step "preconditioners"): with an exact solve of the
assembled P (:class:`VertexAMG` with ``-flipfem_step_vamg_pc_type lu``, which adds the
hourglass rows with their filter L) the Krylov iterations per Newton step stay at 1-6 from
CFL 0.5 to 32; the scalable inverse here reaches that at small steps and is limited at large
ones by the hourglass viscosity, which D holds only by its diagonal.

:class:`VertexAMG` is the alternative measured against it: P assembled on the vertices
(d unknowns each) and given to GAMG (or hypre) directly: the grad-div operator of large steps
defeats plain AMG there (KH 32^2, CFL 32: 110-220 Krylov iterations per step).
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from numba import njit
from petsc4py import PETSc

from flipfem import compat


class StepOperators:
    """The cell-row matrix C, the weights W and the diagonal D of one step (collective).

    Built from the step-start state of a :class:`flipfem.grid.solver.LagrangianStep` (its terms have
    had ``begin``), for the step ``dt``.
    """

    def __init__(self, step):
        self.step = step
        self.comm = step.comm
        d = self.d = step.d
        imap = step.V.dofmap.index_map
        self.n_owned = step.n_owned
        n_local = step.n_local
        # global velocity-block index of every local dof, periodic slaves -> their masters
        gv = compat.vector(imap, 1)
        ga = gv.array
        ga[: self.n_owned] = imap.local_range[0] + np.arange(self.n_owned)
        pf = step._pf
        if pf.active:
            ga[pf.slaves] = pf.masters_global
        gv.scatter_forward()
        self.gdof = np.rint(ga[:n_local]).astype(np.int64)
        # wall tangent projectors Pi_v = I - Q_v of every local dof (ghosts included); without
        # walls on any rank, the identity once (1, d, d), not per dof (84 B per 3D vertex)
        self.n_local = n_local
        walls = self.comm.allreduce(step.wall_dofs.size, op=MPI.SUM) > 0
        self.Pi = np.eye(d)[None] - self.Q_local if walls else np.eye(d)[None]
        self.slave_mask = np.zeros(self.n_owned, bool)
        if pf.active:
            self.slave_mask[pf.slaves] = True
        self.nglob = self.comm.allreduce(self.n_owned, op=MPI.SUM) * d
        self.tension = True     # the field's own rows (SchurAMG.setup decides)

    def pi(self, n: int) -> np.ndarray:
        """Pi_v of the first ``n`` local dofs, (n, d, d), a new array."""
        if self.Pi.shape[0] == 1:
            return np.repeat(self.Pi, n, axis=0)
        return self.Pi[:n].copy()

    @property
    def Q_local(self) -> np.ndarray:
        """The wall normal projectors Q_v of every local dof (ghosts included; zero off the
        walls), (n_local, d, d); made when asked (collective: a forward scatter), not held:
        only the assembled vertex matrix P uses them (84 B per vertex in 3D)."""
        st, d = self.step, self.d
        qv = compat.vector(st.V.dofmap.index_map, d * d)
        qa = qv.array.reshape(-1, d, d)
        qa[:] = 0.0
        w, Q = st.wall_dofs, st.wall_q
        if w.size:
            qa[w] = Q
        qv.scatter_forward()
        return qa[: st.n_local].copy()

    # -- rows of the stored energies --------------------------------------------------------
    def rows(self, dt: float, geo, want=("hydro", "magnetic", "hourglass")):
        """Per-cell rows of C (n_cells, nr, 2^d, d) and their weights (n_cells, nr), at the
        moved mesh ``geo`` of the Newton iterate (:class:`flipfem.grid.state.Geometry`): a step
        that shears a cell by a fraction of its width rotates its volume gradients, and the
        Jacobian with them. Only the parts named in ``want`` are formed (the hourglass rows,
        (n_cells, (2^d - d - 1) d, 2^d, d), are 2.3 KB per cell in 3D)."""
        st, d, th = self.step, self.d, self.step.theta
        a0, abar = st.grid.a0, geo.abar
        names = {t.name for t in st.terms}
        # the field's own rows, unless they are folded into the pressure row below (then
        # they are not formed: (n_cells, d, 2^d, d) with its temporaries, 1.7 KB per cell in
        # 3D)
        field_rows = self.tension or "hydro" not in names
        out = {}
        for term in st.terms:
            if term.name not in want:
                continue
            if term.name == "hydro":
                r = term.r if np.ndim(term.r) else np.full(len(term.v0), float(term.r))
                wp = th * th * dt * dt * (term.p0 / geo.v1) * (1.0 + (term.gamma - 1.0) / r)
                if term.qa is not None:
                    # the artificial viscosity: -dt dF/du = theta dt (qb + 2 qa x) A A^T
                    x = np.maximum(term.v0 - geo.v1, 0.0) / dt
                    wp = wp + th * dt * (term.qb + 2.0 * term.qa * x)
                if term.tv is not None and term.tensor_pc:
                    # the tensor viscosity: theta dt d(tv x)/dx A A^T, tv = ta min(1, ts x)
                    # + tb x, x = max(0, -div u^theta) (exact for a planar compression,
                    # pressure.py; ts = 0: lagged, tv = ta)
                    ta, tb, ts = term.tv.T
                    x = np.maximum((term.v0 - geo.v1) / (dt * term.v0), 0.0)
                    lin = np.where(ts > 0.0, ta * np.where(ts * x < 1.0, 2.0 * ts * x, 1.0), ta)
                    wp = wp + th * dt * (lin + 2.0 * tb * x)
                out["hydro"] = (abar[:, None], wp[:, None])
            elif term.name == "magnetic" and field_rows:
                a1 = 2.0 * abar - a0        # A(x^{n+1}): exact in 2D (A is linear in x there)
                b0 = np.einsum("cvi,ci->cv", a0, term.B0)               # A^n_cw . B^n
                B1 = term.B1
                rows = (b0[:, None, :, None] * np.eye(d)[None, :, None, :]
                        - B1[:, :, None, None] * a1[:, None, :, :])      # (c, i, w, j)
                del a1
                out["magnetic"] = (rows, np.repeat((0.5 * th * dt * dt / geo.v1)[:, None], d,
                                                   axis=1))
            elif term.name == "hourglass":
                g = term.g                                              # (c, k, v)
                nk = g.shape[1]
                rows = (g[:, :, None, :, None] * np.eye(d)[None, None, :, None, :]
                        ).reshape(len(g), nk * d, g.shape[2], d)        # (c, k i, v, j)
                out["hourglass"] = (rows, np.repeat((th * dt * term.C)[:, None], nk * d, axis=1))
        if "magnetic" in names and "magnetic" in want and "hydro" in out and not self.tension:
            # the field's d rows folded into the pressure row: its compressive (magnetic
            # pressure) stiffness |B|^2 (A . dx)^2 / V joins gamma p; the tension it leaves
            # out is the Krylov iteration's to correct (below the mass at Alfven CFL < 1)
            rows_h, wp = out["hydro"]
            wb = 0.5 * th * dt * dt * np.sum(term_b1(st) ** 2, axis=1) / geo.v1
            out["hydro"] = (rows_h, wp + wb[:, None])
        return out

    @staticmethod
    def stack(parts: dict, names) -> tuple:
        """The rows and weights of the named parts, stacked per cell (None when none)."""
        sel = [parts[k] for k in names if k in parts]
        if not sel:
            return None, None
        return (np.concatenate([r for r, _ in sel], axis=1),
                np.concatenate([w for _, w in sel], axis=1))

    def diagonal(self, dt: float, with_hourglass: bool = False) -> np.ndarray:
        """D of the owned dofs (n_owned,): the lumped mass plus the hourglass viscosity's
        diagonal theta dt C sum_k gamma_kv^2 / 4 (a viscous term: first order in dt)."""
        st = self.step
        D = st.grid.lumped_mass[: self.n_owned].copy()
        hg = [t for t in st.terms if t.name == "hourglass" and with_hourglass]
        if hg:
            vec = compat.vector(st.V.dofmap.index_map, self.d * self.d)
            b = vec.array.reshape(-1, self.d, self.d)
            b[:] = 0.0
            for t in hg:
                t.pc_blocks(st.grid.a0, dt, st.theta, b)
            vec.scatter_reverse(compat.ADD)
            st._pf.fold(vec.array, self.d * self.d)
            D += b[: self.n_owned, 0, 0]
        return D

    def matrix_C(self, rows: np.ndarray) -> PETSc.Mat:
        """C as an MPI AIJ matrix: (cells x nr) rows, velocity columns (owned dofs x d)."""
        st = self.step
        n, nr = rows.shape[:2]
        nnz = n * nr * rows.shape[2] * rows.shape[3]
        indptr = np.empty(n * nr + 1, PETSc.IntType)
        indices = np.empty(nnz, PETSc.IntType)
        data = np.empty(nnz)
        pos = _rows_csr(np.ascontiguousarray(rows, dtype=np.float64), self.Pi,
                        st.lm.cell_dofs, self.gdof, indptr, indices, data)
        indices, data = indices[:pos], data[:pos]
        C = PETSc.Mat().createAIJ(((n * nr, None), (self.n_owned * self.d, None)),
                                  csr=(indptr, indices, data), comm=self.comm)
        C.assemble()
        return C


def destroy_all(*objects) -> None:
    """Destroy the PETSc objects given (None skipped). A petsc4py 3.18 object that Python
    drops without ``destroy()`` is only queued for PETSc's collective garbage clean-up, which
    nothing calls: its memory stays. The vectors made at every Newton iterate leaked so, 45 B
    per cell and iterate in 3D MHD (a 1,000-step run: 45 KB per cell)."""
    for obj in objects:
        if obj is not None:
            obj.destroy()


@njit(cache=True)
def _rows_csr(rows, Pi, cell_dofs, gdof, indptr, indices, data):
    """The CSR arrays of C from the per-cell rows (n, nr, nv, d): row c nr + k holds
    rows[c, k, v] Pi_v (each column block projected on its vertex's wall tangents) at the
    columns gdof_v d + j, sorted, duplicates summed (two vertices of a cell can share a
    periodic master), in one pass: no (n, nr, nv, d) gathers, projections or sort keys.
    Writes indptr (n nr + 1) and the first entries of indices and data; returns their
    count."""
    n, nr, nv, d = rows.shape
    m = nv * d
    cols = np.empty(m, np.int64)
    vals = np.empty(m)
    pos = 0
    indptr[0] = 0
    for c in range(n):
        for k in range(nr):
            for v in range(nv):
                dof = cell_dofs[c, v]
                pv = dof if Pi.shape[0] > 1 else 0     # (1, d, d): the same Pi for all
                for j in range(d):
                    t = 0.0
                    for i in range(d):
                        t += rows[c, k, v, i] * Pi[pv, i, j]
                    e = v * d + j
                    cols[e] = gdof[dof] * d + j
                    vals[e] = t
            # stable insertion sort of the row's m entries by column
            for a in range(1, m):
                cc, vv = cols[a], vals[a]
                b = a - 1
                while b >= 0 and cols[b] > cc:
                    cols[b + 1] = cols[b]
                    vals[b + 1] = vals[b]
                    b -= 1
                cols[b + 1] = cc
                vals[b + 1] = vv
            for a in range(m):
                if a > 0 and cols[a] == cols[a - 1]:
                    data[pos - 1] += vals[a]
                else:
                    indices[pos] = cols[a]
                    data[pos] = vals[a]
                    pos += 1
            indptr[c * nr + k + 1] = pos
    return pos


def filter_matrix(lm, flt, m: int) -> PETSc.Mat:
    """The grid-scale filter L of :mod:`flipfem.grid.physics.gridscale` (a polynomial of L1) on m
    values per cell, as an MPI AIJ matrix (L (x) I_m): rows and columns cell-major, c m + j
    (collective)."""
    n = flt.faces.shape[0]
    comm = lm.comm
    start = comm.scan(n) - n
    vec = lm.halo_vector(1)
    arr = vec.array
    arr[:n] = start + np.arange(n)
    vec.scatter_forward()
    gcell = np.rint(arr).astype(np.int64)
    valid = flt.faces >= 0
    nbr = np.where(valid, gcell[np.maximum(flt.faces, 0)], -1)          # (n, 2d)
    cells = np.concatenate([(start + np.arange(n))[:, None], nbr], axis=1)
    vals = np.concatenate([np.full((n, 1), 0.5),
                           np.where(valid, -0.5 / flt.count[:, None], 0.0)], axis=1)
    order = np.argsort(np.where(cells >= 0, cells, np.iinfo(np.int64).max), axis=1)
    cells = np.take_along_axis(cells, order, axis=1)
    vals = np.take_along_axis(vals, order, axis=1)
    keep = cells >= 0
    counts = keep.sum(axis=1)
    # m values per cell: row c m + j holds the columns nb m + j
    cols = cells[:, None, :] * m + np.arange(m)[None, :, None]            # (n, m, 2d + 1)
    kk = np.broadcast_to(keep[:, None, :], cols.shape)
    indices = cols[kk].astype(PETSc.IntType)
    data = np.broadcast_to(vals[:, None, :], cols.shape)[kk]
    indptr = np.concatenate([[0], np.cumsum(np.repeat(counts, m))]).astype(PETSc.IntType)
    L = PETSc.Mat().createAIJ(((n * m, None), (n * m, None)), csr=(indptr, indices, data),
                              comm=comm)
    L.assemble()
    if getattr(flt, "order", 1) == 2:  # the hourglass viscosity's 3 L1^2 - 2 L1^3
        L2 = L.matMult(L)
        L3 = L2.matMult(L)
        L3.scale(-2.0)
        L3.axpy(3.0, L2, structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        for obj in (L, L2):
            obj.destroy()
        return L3
    return L


class _Reduced:
    """The parts every assembled preconditioner shares: the wall and periodic rows.

    The step's rows are R_v <- (I - Q_v) R_v + Q_v u_v at walls and u_s - u_master at slaves,
    so their Jacobian rows give du = Q r (normal part) and du_s = du_master + r_s exactly; the
    tangential system on the masters is P du = Pi r."""

    def __init__(self, step):
        self.step = step
        self.ops = StepOperators(step)
        self.d = step.d

    def reduce(self, r: np.ndarray) -> np.ndarray:
        st = self.step
        rr = r.copy()
        w, Q = st.wall_dofs, st.wall_q
        if w.size:
            rr[w] -= np.einsum("nij,nj->ni", Q, r[w])
        rr[self.ops.slave_mask] = 0.0
        return rr

    def expand(self, du: np.ndarray, r: np.ndarray) -> np.ndarray:
        st = self.step
        w, Q = st.wall_dofs, st.wall_q
        if w.size:
            du[w] += np.einsum("nij,nj->ni", Q, r[w])
        pf = st._pf
        if pf.active:
            du[pf.slaves] = pf.master_values(np.ascontiguousarray(du).ravel(), self.d) \
                + r[pf.slaves]
        return du


def term_b1(step) -> np.ndarray:
    """B^{n+1} of the magnetic term at the last evaluated iterate."""
    return next(t for t in step.terms if t.name == "magnetic").B1


def _block_diagonal(comm, blocks: np.ndarray) -> PETSc.Mat:
    """An MPI AIJ matrix with the d x d ``blocks`` (n_owned, d, d) on its diagonal."""
    n, d, _ = blocks.shape
    start = comm.scan(n) - n
    cols = ((start + np.arange(n))[:, None, None] * d + np.arange(d)[None, None, :])
    cols = np.broadcast_to(cols, (n, d, d)).reshape(n * d, d)
    indptr = (np.arange(n * d + 1) * d).astype(PETSc.IntType)
    M = PETSc.Mat().createAIJ(((n * d, None), (n * d, None)),
                              csr=(indptr, cols.ravel().astype(PETSc.IntType),
                                   blocks.reshape(n * d, d).ravel()), comm=comm)
    M.assemble()
    return M


class SchurAMG(_Reduced):
    """P^-1 through the Woodbury identity and one AMG V-cycle on S = W^-1 + C D^-1 C^T,
    optionally between two smoothing sweeps on the assembled vertex matrix.

    The Woodbury part holds the wave terms (pressure, field) exactly; D is the lumped mass plus
    the diagonal of the hourglass viscosity. Two parts of the Jacobian are then approximate:
    the consistent mass matrix (D is its lumped diagonal: exact for smooth fields, off by up to
    9x for the grid-scale checkerboard) and the hourglass viscosity G^T L^T C L G, which acts on
    grid-scale patterns only and whose cell-row Schur complement is a fourth-order operator
    (d_x^2 d_y^2 on the mode's sign pattern) with a large null space, out of reach of AMG. Both
    are what the Krylov iteration on the true Jacobian corrects; their share grows with the
    step (the viscosity's stiffness against the mass is ~ theta kappa CFL on the hourglass
    mode). ``-flipfem_step_smooth_ksp_max_it N`` (N > 0) adds N Chebyshev sweeps on the
    assembled P before and after the V-cycle (symmetric multiplicative): it halves the Krylov
    count at CFL 8, but with the compiled residual each sweep costs more than the iterations it
    saves (benchmarks/RESULTS.md).

    ``solver.mass_sweeps`` = k (or ``-flipfem_step_mass_sweeps k``; k > 0; with the
    consistent mass matrix, the smoother above off) holds the consistent mass without
    assembling P: k damped Jacobi sweeps each
    side of the Woodbury inverse B = (D + C^T W C)^-1 on P = Pi M Pi + H + C^T W C (H the
    hourglass diagonal), applied as products with M (assembled once a step) and the held C,

        t <- t + omega J^-1 (r - P t),   J = diag(Pi M Pi) + H + |C|^T W |C| 1,

    t_0 = 0, then t <- t + B (r - P t), then the k sweeps again (omega =
    ``-flipfem_step_mass_omega``, 0.7; the l1 rows of C^T W C keep the sweep convergent on the
    wave part at any CFL). Measured (benchmarks/RESULTS.md, "mass smoothing"): Orszag-Tang
    128^2 46.9 -> 28.0 Krylov iterations a step, 7.6-8.4 % less CPU; KH 64^2 (hydro, walls)
    4.4 -> 2.4 at CFL 0.5 but no fewer from CFL 2 on, and the sweeps' products cost more than
    the iterations saved (the solve 50-57 % dearer); 3D field loop 16^3 6.7 -> 4.3 at CFL 1 at
    the same cost. Off by default for that reason; the Orszag-Tang scene sets 1.

    ``amg`` is "hypre" (BoomerAMG) or "gamg". Options prefixes: ``flipfem_step_schur_`` (the
    AMG KSP on S), ``flipfem_step_smooth_`` (the smoother).
    """

    assembled = True

    def __init__(self, step, amg: str = "hypre", smooth: bool = True):
        super().__init__(step)
        self.amg = amg
        # -flipfem_step_smooth_ksp_max_it N > 0 turns the smoother on (N sweeps each side)
        opts = PETSc.Options()
        self.smooth = smooth and opts.getInt("flipfem_step_smooth_ksp_max_it", 0) > 0
        self.presmooth = opts.getBool("flipfem_step_smooth_pre", True)
        self.ksp = self.ksp_smooth = self._P = self._mpi = self._L = self._Khg = None
        self._x = self._y = self._z = self._v = self._w = self._e = None
        self.exact_hourglass = False
        self._own_mpi = False
        self.C = self.S = self.P = None
        # the consistent mass by damped Jacobi sweeps around the Woodbury inverse, P applied
        # without assembly (off by default: it pays only where the mass error dominates)
        self.mass_sweeps = opts.getInt("flipfem_step_mass_sweeps",
                                       int(step.scene.solver.mass_sweeps))
        self.mass_omega = opts.getReal("flipfem_step_mass_omega", 0.7)
        self._mw = self._wj = self._mt = self._my = self._mdiag = None

    def _new_step(self) -> None:
        if self._own_mpi:
            self._mpi.destroy()
        self._mpi, self._own_mpi = None, False

    def setup(self, dt: float) -> None:
        """Step start: D, the lumped mass (and the hourglass diagonal); whether the field
        has rows of its own."""
        self._new_step()
        self.dt = dt
        # the field's rows only without a pressure term to fold them into: with them S has
        # 1 + d unknowns per cell and AMG does worse on it (MHD KH 48 x 96, CFL 32: 99.5
        # against 65 Krylov iterations per step, 3x the cost); -flipfem_step_schur_tension 1
        # forces them
        hydro = any(t.name == "hydro" for t in self.step.terms)
        self.ops.tension = PETSc.Options().getBool("flipfem_step_schur_tension", not hydro)
        D = self.ops.diagonal(dt, with_hourglass=True)
        D[self.ops.slave_mask] = 1.0
        self.D = D
        # (n, 1): the same for the d components (broadcast), not held d times
        self.dinv = (1.0 / D)[:, None]
        self.dsqrt = np.sqrt(self.dinv)
        self._mdiag = None
        if self.mass_sweeps > 0 and self.step.grid.mass_matrix is not None and not self.smooth:
            M = self._mass()
            if self._mt is None:
                self._mt, self._my = M.createVecs()
            M.getDiagonal(self._my)
            no = self.step.n_owned
            hg = (D - self.step.grid.lumped_mass[:no])[:, None]
            hg[self.ops.slave_mask] = 0.0
            self._mdiag = self._my.getArray(readonly=True).reshape(-1, self.d) + hg
            self._hgdiag = hg
            self._droot = np.sqrt(D)[:, None]

    def update(self, geo) -> None:
        """Each Newton iterate: C, W, S (and P) at its moved mesh ``geo``; the AMG set-up."""
        ops = self.ops
        want = ("hydro", "magnetic") + (("hourglass",) if self.smooth else ())
        parts = ops.rows(self.dt, geo, want)
        self._destroy_mats()
        if self.ksp is not None:    # the last iterate's hierarchy and hypre's copy of S go
            self.ksp.reset()        # before the new C, C^T and S are made, not after
        rows, weights = ops.stack(parts, ("hydro", "magnetic"))
        if rows is not None:
            # only the scaled C D^-1/2 is held (C itself is not kept: :meth:`coarse`)
            Cs = self.C = ops.matrix_C(rows)
            del rows
            x, y = Cs.createVecs()              # x: velocity layout, y: cell rows
            x.getArray()[:] = np.repeat(self.dsqrt.ravel(), self.d)
            Cs.diagonalScale(R=x)
            CsT = Cs.transpose(PETSc.Mat())     # a new matrix (MAT_INITIAL_MATRIX)
            self.S = Cs.matMult(CsT)
            # W^-1; a row of zero weight (an empty cell: no pressure) gets a W^-1 that leaves
            # its unknown decoupled
            w = weights.ravel()
            wmax = self.comm.allreduce(float(w.max()) if w.size else 0.0, op=MPI.MAX)
            y.getArray()[:] = 1.0 / np.maximum(w, 1e-12 * wmax + 1e-300)
            self.S.setDiagonal(y, addv=PETSc.InsertMode.ADD_VALUES)
            # the product S keeps C^T referenced (for a numeric re-multiplication we never
            # do), so C^T would live as long as S: S is replaced by a copy that holds no
            # product, for BoomerAMG a hypre matrix (the operator PCHYPRE would otherwise
            # copy an AIJ S into and hold beside it). 3D MHD: C^T 0.39, S 0.35 KB per cell
            S = self.S
            self.S = (S.convert("hypre", PETSc.Mat()) if self.amg == "hypre"
                      else S.duplicate(copy=True))
            destroy_all(S, CsT)
            destroy_all(self._x, self._y, self._z)
            self._x, self._y, self._z = x, y, y.duplicate()
            if self.ksp is None:
                self.ksp = self._amg_ksp()
            self.ksp.setOperators(self.S)
            self.ksp.setUp()
            if self._mdiag is not None:
                self._mw = w.copy()
                self._wj = self.mass_omega / (self._mdiag + self._k_l1(w))
        elif self._mdiag is not None:
            self._mw = None
            self._wj = self.mass_omega / self._mdiag
        if self.smooth:
            self.P = self.assemble_P(parts)
            if self.ksp_smooth is None:
                self.ksp_smooth = self._smoother_ksp()
            self.ksp_smooth.setOperators(self.P)
            self.ksp_smooth.setUp()
            destroy_all(self._v, self._w, self._e)
            self._v, self._w = self.P.createVecs()
            self._e = self._v.duplicate()

    def assemble_P(self, parts: dict) -> PETSc.Mat:
        """P = Pi M Pi + sum_c C_c^T W_c C_c (pressure, field and hourglass rows) + Q on the
        wall rows, slave rows from M (the reduced system that :meth:`reduce` and
        :meth:`expand` bracket), assembled cell by cell into one matrix whose sparsity (full
        d x d vertex blocks) is made once. The hourglass rows are G without the filter L: exact
        on the grid-scale patterns the viscosity acts on, too stiff on smooth hourglass
        content."""
        st, ops, d = self.step, self.ops, self.d
        local = ("hydro", "magnetic") + (() if self.exact_hourglass else ("hourglass",))
        rows, weights = ops.stack(parts, local)
        cd = st.lm.cell_dofs
        n, nv = cd.shape
        no = st.n_owned
        gcols = (ops.gdof[cd][:, :, None] * d + np.arange(d)).reshape(n, nv * d)
        gcols = gcols.astype(PETSc.IntType)
        P = self._pattern()
        P.zeroEntries()
        if rows is not None:
            nr = rows.shape[1]
            proj = np.einsum("ckvj,cvjl->ckvl", rows, ops.pi(ops.n_local)[cd])
            proj = proj.reshape(n, nr, nv * d)
            Ke = np.einsum("crk,cr,crl->ckl", proj, weights, proj)
            P.setValuesRCV(gcols, gcols, Ke.reshape(n, -1), addv=PETSc.InsertMode.ADD_VALUES)
        blocks = ops.Q_local[:no].copy()
        if st.grid.mass_matrix is None:
            Pi = ops.pi(no)
            Pi[ops.slave_mask] = np.eye(d)
            blocks += self.D[:, None, None] * Pi
        P.setValuesRCV(self._brows, self._brows, blocks.reshape(no, d * d),
                       addv=PETSc.InsertMode.ADD_VALUES)
        P.assemble()
        if st.grid.mass_matrix is not None:
            P.axpy(1.0, self._mass(), structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        if self.exact_hourglass and "hourglass" in parts:
            P.axpy(1.0, self._hourglass(*parts["hourglass"]),
                   structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        return P

    def _hourglass(self, g_rows: np.ndarray, g_w: np.ndarray) -> PETSc.Mat:
        """(L G)^T W (L G): the hourglass viscosity with its grid-scale filter L, exactly
        (wider than a cell's stencil: L couples face neighbours)."""
        st = self.step
        if self._L is None:
            hg = next(t for t in st.terms if t.name == "hourglass")
            self._L = filter_matrix(st.lm, hg.filter, g_rows.shape[1])
        G = self.ops.matrix_C(g_rows)
        LG = self._L.matMult(G)
        wr, wv = LG.createVecs()
        wv.getArray()[:] = g_w.ravel()
        WLG = LG.copy()
        WLG.diagonalScale(L=wv)
        K = LG.transposeMatMult(WLG)
        for obj in (G, LG, WLG, wr, wv):
            obj.destroy()
        if self._Khg is not None:
            self._Khg.destroy()
        self._Khg = K
        return K

    def _pattern(self) -> PETSc.Mat:
        """The vertex matrix with full d x d blocks between the vertices of each cell."""
        if self._P is None:
            st, d = self.step, self.d
            no = st.n_owned
            P = PETSc.Mat().createAIJ(((no * d, None), (no * d, None)),
                                      nnz=(3**d * d, 3**d * d), comm=self.comm)
            P.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
            start = self.comm.scan(no) - no
            self._brows = ((start + np.arange(no))[:, None] * d
                           + np.arange(d)).astype(PETSc.IntType)
            self._P = P
        return self._P

    def _mass(self) -> PETSc.Mat:
        """Pi M Pi (M itself without walls), made once per step."""
        if self._mpi is None:
            st, ops, d = self.step, self.ops, self.d
            M = st.grid.mass_matrix
            full = M.getType() not in ("seqsbaij", "mpisbaij")
            if not full:        # the symmetric storage: P's AIJ needs both triangles
                M = M.convert("aij", PETSc.Mat())
            if self.comm.allreduce(st.wall_dofs.size, op=MPI.SUM) == 0:
                self._mpi, self._own_mpi = M, not full
            else:
                Pi = ops.pi(st.n_owned)
                Pi[ops.slave_mask] = np.eye(d)
                Pm = _block_diagonal(self.comm, Pi)
                self._mpi = M.PtAP(Pm)
                Pm.destroy()
                if not full:
                    M.destroy()
                self._own_mpi = True
        return self._mpi

    @property
    def comm(self):
        return self.step.comm

    def _amg_ksp(self) -> PETSc.KSP:
        """One AMG V-cycle on S (``-flipfem_step_schur_ksp_type cg`` with a tolerance solves S
        more accurately: 10-25 % fewer outer iterations at CFL 32, but dearer per step)."""
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix("flipfem_step_schur_")
        ksp.setType("preonly")
        ksp.setTolerances(rtol=1e-3, max_it=50)
        pc = ksp.getPC()
        if self.amg == "hypre":
            pc.setType("hypre")
            pc.setHYPREType("boomeramg")
            # HMIS coarsening with extended+i interpolation, at most 4 entries per row of P:
            # the same outer iterations as PETSc's defaults for hypre (Falgout, classical),
            # V-cycles 1.8-2.3x cheaper (KH 64^2; the MHD S of 3 rows per cell)
            opts = PETSc.Options()
            for key, val in (("coarsen_type", "HMIS"), ("interp_type", "ext+i"), ("P_max", "4")):
                name = "flipfem_step_schur_pc_hypre_boomeramg_" + key
                if not opts.hasName(name):
                    opts.setValue(name, val)
        else:
            pc.setType("gamg")
        ksp.setFromOptions()
        return ksp

    def _smoother_ksp(self) -> PETSc.KSP:
        opts = PETSc.Options()
        prefix = "flipfem_step_smooth_"
        if not opts.hasName(prefix + "ksp_chebyshev_esteig"):
            opts.setValue(prefix + "ksp_chebyshev_esteig", "0,0.1,0,1.1")
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix(prefix)
        ksp.setType("chebyshev")
        ksp.getPC().setType("jacobi")
        ksp.setNormType(PETSc.KSP.NormType.NONE)
        ksp.setFromOptions()
        return ksp

    def coarse(self, e: np.ndarray) -> np.ndarray:
        """The Woodbury inverse of D + C^T W C on a reduced vector e (n_owned, d), with the
        held Cs = C D^-1/2: D^-1 e - D^-1/2 Cs^T S^-1 Cs D^-1/2 e."""
        d = self.d
        t = self.dinv * e
        if self.C is not None:
            self._x.getArray()[:] = (self.dsqrt * e).ravel()
            self.C.mult(self._x, self._y)
            self.ksp.solve(self._y, self._z)
            self.C.multTranspose(self._z, self._x)
            t = t - self.dsqrt * self._x.getArray(readonly=True).reshape(-1, d)
        return t

    def _k_l1(self, weights) -> np.ndarray:
        """The l1 row sums of C^T W C bounded from above, |C|^T W |C| 1 (n_owned, d), from the
        held Cs = C D^-1/2 (|C| = |Cs| D^1/2)."""
        indptr, indices, vals = self.C.getValuesCSR()
        A = PETSc.Mat().createAIJ((self.C.getSizes()), csr=(indptr, indices, np.abs(vals)),
                                  comm=self.comm)
        A.assemble()
        xv, yv = A.createVecs()
        xv.getArray().reshape(-1, self.d)[:] = self._droot
        A.mult(xv, yv)
        yv.getArray()[:] *= weights
        A.multTranspose(yv, xv)
        out = xv.getArray(readonly=True).reshape(-1, self.d) * self._droot
        destroy_all(A, xv, yv)
        return out

    def _apply_P(self, t: np.ndarray) -> np.ndarray:
        """P t = (Pi M Pi + the hourglass diagonal + C^T W C) t without assembling P (reduced
        space: t is zero on the slaves), with the held Cs = C D^-1/2: C^T W C t =
        D^1/2 Cs^T W Cs D^1/2 t."""
        d = self.d
        self._mt.getArray().reshape(-1, d)[:] = t
        self._mpi.mult(self._mt, self._my)
        out = self._my.getArray(readonly=True).reshape(-1, d) + self._hgdiag * t
        if self.C is not None:
            np.multiply(t, self._droot, out=self._x.getArray().reshape(-1, d))
            self.C.mult(self._x, self._y)
            y = self._y.getArray()
            y *= self._mw
            self.C.multTranspose(self._y, self._x)
            out += self._x.getArray(readonly=True).reshape(-1, d) * self._droot
        return out

    def _mass_smoothed(self, rr: np.ndarray) -> np.ndarray:
        """Symmetric multiplicative: k damped Jacobi sweeps on P (with the consistent mass)
        from t = 0, t += B (r - P t) with B the Woodbury inverse of D + C^T W C, the k sweeps
        again (``_wj`` = omega J^-1, the class docstring)."""
        wj = self._wj
        t = wj * rr
        for _ in range(self.mass_sweeps - 1):
            t += wj * (rr - self._apply_P(t))
        t += self.coarse(rr - self._apply_P(t))
        for _ in range(self.mass_sweeps):
            t += wj * (rr - self._apply_P(t))
        return t

    def _smooth(self, e: np.ndarray) -> np.ndarray:
        self._e.getArray()[:] = e.ravel()
        self.ksp_smooth.solve(self._e, self._v)
        return self._v.getArray(readonly=True).reshape(-1, self.d).copy()

    def _residual(self, rr: np.ndarray, y: np.ndarray) -> np.ndarray:
        self._v.getArray()[:] = y.ravel()
        self.P.mult(self._v, self._w)
        return rr - self._w.getArray(readonly=True).reshape(-1, self.d)

    def apply(self, pc, x, y) -> None:
        r = x.getArray(readonly=True).reshape(-1, self.d)
        rr = self.reduce(r)
        if self.smooth:
            if self.presmooth:
                t = self._smooth(rr)
                t = t + self.coarse(self._residual(rr, t))
            else:
                t = self.coarse(rr)
            t = t + self._smooth(self._residual(rr, t))
        elif self._mdiag is not None:
            t = self._mass_smoothed(rr)
        else:
            t = self.coarse(rr)
        y.getArray()[:] = self.expand(t, r).ravel()

    def release(self) -> None:
        """After a step's solve: destroy C, S and the AMG KSP with its hierarchy (collective).
        Every Newton iterate's :meth:`update` makes them anew (the next step's first one
        too), so they need not be held while the particles are updated (3D MHD: about
        1 KB per cell with BoomerAMG's levels)."""
        self._destroy_mats()
        destroy_all(self.ksp, self._x, self._y, self._z)
        self.ksp = self._x = self._y = self._z = None

    def _destroy_mats(self) -> None:
        for name in ("C", "S"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
            setattr(self, name, None)

    def free(self) -> None:
        """Destroy the PETSc objects (not ``destroy``: PETSc calls that of a PC context)."""
        self._destroy_mats()
        self._new_step()
        for name in ("ksp", "ksp_smooth", "_P", "_L", "_Khg", "_x", "_y", "_z", "_v", "_w",
                     "_e", "_mt", "_my"):
            obj = getattr(self, name)
            if obj is not None:
                obj.destroy()
            setattr(self, name, None)


class VertexAMG(SchurAMG):
    """One AMG V-cycle (GAMG or hypre BoomerAMG) on the assembled vertex matrix P itself (the
    alternative the Schur route is measured against). Options prefix ``flipfem_step_vamg_``."""

    def __init__(self, step, amg: str = "gamg"):
        super().__init__(step, amg=amg, smooth=False)
        self.exact_hourglass = True

    def setup(self, dt: float) -> None:
        self._new_step()
        self.dt = dt
        D = self.ops.diagonal(dt)
        D[self.ops.slave_mask] = 1.0
        self.D = D

    def update(self, geo) -> None:
        self._destroy_mats()
        self.P = self.assemble_P(self.ops.rows(self.dt, geo))
        if self.ksp is None:
            ksp = PETSc.KSP().create(self.comm)
            ksp.setOptionsPrefix("flipfem_step_vamg_")
            ksp.setType("preonly")
            pc = ksp.getPC()
            if self.amg == "hypre":
                pc.setType("hypre")
                pc.setHYPREType("boomeramg")
            else:
                pc.setType("gamg")
            ksp.setFromOptions()
            self.ksp = ksp
        self.ksp.setOperators(self.P)
        self.ksp.setUp()
        destroy_all(self._v, self._w)
        self._v, self._w = self.P.createVecs()

    def apply(self, pc, x, y) -> None:
        r = x.getArray(readonly=True).reshape(-1, self.d)
        self._w.getArray()[:] = self.reduce(r).ravel()
        self.ksp.solve(self._w, self._v)
        t = self._v.getArray(readonly=True).reshape(-1, self.d).copy()
        y.getArray()[:] = self.expand(t, r).ravel()

