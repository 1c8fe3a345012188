"""Projection of the magnetization onto a solenoidal field: B = M - grad phi, lap phi = div M.

With the conjugate operators of :mod:`flipfem.grid.operators` (D: cell vectors -> vertices,
(D b)_v = sum_c A_cv . b_c; G: vertices -> cell vectors, (G phi)_c = (1/V_c) sum_v A_cv phi_v;
D and G adjoint), the discrete problem is

    L phi = D M,   L = D G,   L_vw = sum_c A_cv . A_cw / V_c,      B = M - G phi,

so that D B = 0 to the Krylov tolerance: B is divergence-free in the conjugate sense, at
every vertex including walls (D at a wall vertex includes the wall face: B . n = 0 there, a
perfectly conducting wall) and across periodic faces (slave rows folded onto masters).
L is symmetric positive semi-definite; its null space holds the constants and the
checkerboards of phi that G does not see (in 2D on every quadrilateral mesh, see
:meth:`Projection._null_vectors`); D M is orthogonal to it, and B does not depend on which
solution phi is found. L depends only on the fixed mesh: it is assembled once. Solved by
GMRES (the paper's choice), options prefix ``flipfem_projection_``, with modified Gram-Schmidt
orthogonalisation (with PETSc's default classical Gram-Schmidt the solve broke down, KSP
reason -5 at div B 6.8e-9, in the 2D field loop 64 x 32 on a sine-distorted mesh,
mesh.distortion = 0.45; modified: 5 iterations). Two configurations (``solver``):

- "amg", the 2D default: GMRES left-preconditioned by hypre BoomerAMG (in 3D by PETSc's
  smoothed-aggregation GAMG with Chebyshev/Jacobi smoothing: the 3D configuration before
  "planes"; ``-flipfem_projection_pc_type hypre`` gets BoomerAMG with HMIS, ext+i and
  P_max 4 unless the options database sets them). The tolerance is on the preconditioned
  residual.
- "planes", the 3D default: GMRES right-preconditioned by the plane families and GAMG with
  Gauss-Seidel smoothing (below). The tolerance is on the true residual D M - L phi = D B.

Why L is hard in 3D. L is the Q1 stiffness matrix with one gradient per cell, the cell's mean
gradient (the one-point rule of under-integrated hexahedra). On a cube of side h it couples a
vertex to its 26 neighbours: +h/4 along the edges, -h/8 across the face diagonals, -3h/16
across the body diagonal (3h/2 on the diagonal; not an M-matrix). On a box (more generally:
cells that are parallelepipeds) the mean gradient does not see T_v = (-1)^(i+j+k) on a whole
logical plane of vertices, so L's null space is not only the 2^d - d - 1 global checkerboards
but T times any sum f(i) + g(j) + h(k) of functions of one logical index each; and T on a
plane times an in-plane envelope e is near-null, its energy ~ |grad e|^2 (a 2D Laplacian of
the envelope) where a smooth field's is ~ |grad phi|^2 / h^2 per unit amplitude. GAMG's
coarse spaces (aggregates of the constant) do not hold these modes and its Jacobi smoothing
does not damp them: on the field loop after a few steps (the particle noise of M excites
them; M from the vector potential is solenoidal at t = 0) GMRES took 48 / 118 / 195
iterations at 16 / 32 / 48 cells across (n x n x 2n, the count growing with n and over the
first 10 steps), and on non-affine cells the planes are only near-null and the solve stalled:
3000 to 3500 iterations a step on the jittered box (mesh.jitter = 0.1), a failed run on the
sine-distorted one (mesh.distortion = 0.3: div B 6.8e-9 after 4000; Fourier analysis of the
error on the uniform box: 89 % of its energy near T times the smoothest envelopes).

The plane families. For each logical direction a the columns

    (Z_a)_v,(p, J) = T_v [v on the logical plane p of a] h_J(v),

h_J bilinear hat functions in the plane's two logical directions, PLANE_SPACING = 8 cells
apart (periodic where the direction is periodic with an even number of cells), span T on each
plane times envelopes resolved on the hats' scale; 3 N / 64 columns in all. The
preconditioner (:class:`_TwoLevel`) corrects in these spaces one direction after the other,

    y <- y + Z_a (Z_a^T L Z_a + s_a)^-1 Z_a^T (r - L y),   a = 0, 1, 2,

(s_a = PLANE_SHIFT diag(Z_a^T diag(L) Z_a): on parallelepipeds a whole plane of T, the
constant envelope, is in the null space and Z_a^T L Z_a is singular; the shifted matrices are
factored once by LU) and then applies one GAMG V-cycle, smoothed by Gauss-Seidel (PCSOR; with
Jacobi smoothing and the families 19 iterations against 7 at 16 x 16 x 32), to the residual
left: y <- y + B (r - L y). GMRES is right-preconditioned, so that it minimises the true
residual and its tolerance, rtol max|M| max_v sum_c |A_cv| in the 2-norm, bounds max |D B| in
the units of D B (with left preconditioning that norm is in the units of phi: it stopped at
div B 1e-15 where 1e-12 is the aim, and gave no bound on D B itself). Measured on field_loop_3d
after 8 to 10 steps (benchmarks/RESULTS.md, "Projection solve in 3D against the mesh size"):
7 / 8 / 8 GMRES iterations at 16 / 32 / 48 cells across against 48 / 118 / 195 before, 25 to
30 iterations on the jittered and sine-distorted boxes at 16 x 16 x 32 and 32 x 32 x 64 (a
flat count there too), 39 to 46 on the magnetopause's graded box (aspect ratio ~30; 500, the
cap, before); the B of a white-noise M agrees with a solve to rtol 1e-15 to 5e-12 |M|
(tests/test_projection_scaling.py). Right preconditioning and Gauss-Seidel without the
families: 10 / 12 / 14 iterations on the uniform box, but 1000 and more on the distorted ones.

Tried and not kept. (a) GAMG's near-null space: the constants and the four checkerboards
(Mat.setNearNullSpace) took 56 / 59 iterations at 16 x 16 x 32 against 47 (the exact null
patterns make the coarse problems singular), T times {1, x, y, z} 14 at 16 x 16 x 32 without
graph squaring but 60 and a GMRES breakdown at 32 x 32 x 64. (b) (now used in runs) A warm start
from the last projection's phi (``warm_start``, null-space components removed) saves at
most one iteration on the field loop (the part of M that L phi removes is particle noise, new every
step): 6-10 iterations a step cold, 0 or 1 fewer warm, the same CPU to 4 % at 16^3 / 32^3.
It pays where the field has structure: on the magnetopause box (16 x 32 x 16) the count
grows from 23 to 78 over the first 12 steps cold, to 54 warm, 21 % less CPU
(benchmarks/bench_diagnostics_cost.py, RESULTS.md "Diagnostics cost in 3D"; B agrees with
the cold start's to 1e-11 of max |B|). Off by default here; a run
(:class:`flipfem.run.simulation.Simulation`) turns it on and keeps ``last_guess``, the phi
its last solve started from, in the checkpoint: a restart starts that solve again from it
(:meth:`Projection.start_from`) and repeats the run bit for bit.
(c) GAMG's threshold (0.01 to 0.1), no graph squaring, more smoothing steps, CG:
no fewer iterations or more time. In the preconditioner: the three families corrected
together (additively) took 74 iterations against 25 on the sine-distorted box (they share
the envelopes smooth in all three directions); the families applied again after GAMG
(symmetric) as many iterations or one fewer at 15 to 35 % more time; hats 4 cells apart 6
iterations against 8 but a 13 s LU set-up at 48 x 48 x 96 (0.3 s at 8).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from flipfem import compat
from flipfem.grid import operators
from flipfem.grid.assembly import add_elements
from flipfem.particles import transfer

#: a projected field is accepted when max |D B| / (|B|_max max_v sum_c |A_cv|) is below this
#: (the round-off target), even if the Krylov solve stopped at MAX_IT iterations
DIVB_TOL = 1e-10
MAX_IT = 500
#: a solve whose B misses DIVB_TOL (out of iterations, or, solver "amg", converged in GMRES's
#: preconditioned residual while the true D B is larger) goes on from its phi, up to this
#: many rounds in all. Why: on cells of aspect ratio ~30 (the magnetopause scene's 16 x 32 x
#: 16 box, dz = 0.5 against dy ~ 0.015) the wide-stencil Laplacian's near-checkerboard modes
#: made AMG converge slowly (GAMG or BoomerAMG, with or without the exact checkerboard null
#: vectors, left or right preconditioned): 500 GAMG iterations reached div B 8.9e-11 at t = 3
#: and 1.05e-10 at t = 3.1 (the run stopped there), 3000 reach 6e-13 (2.3 CPU-s); the
#: "planes" solver takes 28 to 46 there
MAX_ROUNDS = 8
#: logical cells between the nodes of the plane families' in-plane hat functions (3D)
PLANE_SPACING = 8
#: the plane families' coarse operators Z^T L Z are shifted by this times the diagonal of
#: Z^T diag(L) Z: they are singular (exactly on meshes of parallelepipeds, where T on a whole
#: plane is in L's null space), the shift lets their LU factorisation exist and damps only
#: directions L does not see (1e-10 and 1e-8 gave the same iterations, 1e-6 four more on the
#: sine-distorted box)
PLANE_SHIFT = 1e-8
#: the configurations of :class:`Projection` (``solver``)
SOLVERS = ("planes", "amg")


@dataclass
class ProjectionResult:
    B: np.ndarray           # solenoidal field of the owned cells, (num_owned, d)
    grad_phi: np.ndarray    # G phi of the owned cells, (num_owned, d)
    divb: float             # max_v |(D B)_v| / max_v sum_c |A_cv| |B|_max (relative)
    iterations: int


class Projection:
    """B = M - G phi on a fixed mesh (collective construction)."""

    def __init__(self, lm, rtol: float = 1e-12, geometry=None, solver: str | None = None,
                 warm_start: bool = False):
        """``geometry``: (V_c, A_cv) of the mesh's owned cells when the caller holds them
        already (:class:`flipfem.run.flip.Transfer` does: shared, not computed and held twice);
        computed from the mesh otherwise. ``solver``: "planes" (the 3D default: GMRES right
        preconditioned by the plane families and GAMG, module docstring) or "amg" (the 2D
        default and the 3D configuration before it: left-preconditioned GMRES with GAMG, in
        2D BoomerAMG). ``warm_start``: start each solve from the last projection's phi."""
        self.lm = lm
        self.comm = lm.comm
        solver = solver or ("planes" if lm.dim == 3 else "amg")
        if solver not in SOLVERS or (solver == "planes" and lm.dim != 3):
            raise ValueError(f"projection solver {solver!r}: one of {SOLVERS} ('planes' in 3D)")
        self.solver = solver
        self.warm_start = warm_start
        if geometry is None:
            geometry = operators.volume_gradients(lm.vertex_coords[lm.cell_vertices])
        self.V, self.A = geometry
        self.phi = fem.Function(lm.Q1)
        self.rhs = fem.Function(lm.Q1)
        self._warm = False                  # self.phi holds a projection's phi
        #: ``warm_start``: the owned phi the last solve started from (None: from zero), what a
        #: checkpoint keeps so that a restart repeats that solve (:meth:`start_from`)
        self.last_guess = None
        self.L = self._assemble()
        null = self._null_vectors()
        ns = PETSc.NullSpace().create(vectors=null, comm=self.comm)
        self._null = null
        self.L.setNullSpace(ns)
        self.nullspace = ns
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix("flipfem_projection_")
        ksp.setOperators(self.L)
        ksp.setType("gmres")
        self._amg = self._families = None
        if solver == "planes":
            # right preconditioning: GMRES minimises the true residual D M - L phi = D B
            ksp.setPCSide(PETSc.PC.Side.RIGHT)
            self._families = _PlaneFamilies(self, PLANE_SPACING)
            self._amg = PETSc.PC().create(self.comm)
            self._amg.setOptionsPrefix("flipfem_projection_amg_")
            self._amg.setOperators(self.L)
            self._amg.setType("gamg")
            ksp.getPC().setType(PETSc.PC.Type.PYTHON)
            ksp.getPC().setPythonContext(_TwoLevel(self.L, self._families, self._amg))
        else:
            ksp.getPC().setType("hypre" if lm.dim == 2 else "gamg")
        self.rtol = rtol
        ksp.setTolerances(rtol=rtol, atol=1e-50, max_it=MAX_IT)
        self.ksp = ksp
        self._set_from_options(setup=True)
        # a Python-context PC left to interpreter teardown crashes PETSc's finalisation (as
        # flipfem.field.helicity's Mat): its objects are destroyed at exit unless destroy() did
        self._finalizer = weakref.finalize(self, _destroy_all, ksp, self._amg, self._families,
                                           self.L)
        # scale for the relative div B: sum_c |A_cv| per vertex
        self._norm = np.zeros(self.phi.x.array.size)
        np.add.at(self._norm, lm.cell_dofs.ravel(), np.linalg.norm(self.A, axis=2).ravel())

    def _null_vectors(self) -> list[PETSc.Vec]:
        """An orthonormal basis of L's null space on the non-slave dofs (slave rows are
        identity rows): the constants, and each vertex pattern c_v = (-1)^(m . ijk) with at
        least two of the d entries of m equal to 1 that L maps to round-off. The Q1 gradient
        of such a pattern integrates to zero over any cell whose faces are flat (it is the
        hourglass mode xi eta or its 3D kin, linear along each edge with zero mean), so in
        2D the checkerboard is null on every quadrilateral mesh, not only on boxes. Left out
        of the null space, a Krylov solve filled phi with it (the 2D field loop on
        mesh.distortion = 0.45: phi was the checkerboard to 1e-7 of its norm) and div B
        stopped at 7.4e-10 on one CPU and 5.6e-13 on another. A pattern is left out where an
        odd number of cells along a periodic axis makes it not periodic, or where L does not
        map it to round-off (warped 3D faces)."""
        lm, pf = self.lm, self.lm.periodic_fold
        d = lm.dim
        x = self.L.createVecLeft()
        n = x.getLocalSize()
        ijk = np.stack(np.unravel_index(lm.dof_logical[:n], tuple(c + 1 for c in lm.ncells)),
                       axis=-1)
        patterns = [np.ones(n)]
        for m in np.ndindex(*(2,) * d):
            m = np.array(m)
            if m.sum() >= 2 and not any(m[i] and lm.periodic[i] and lm.ncells[i] % 2
                                        for i in range(d)):
                patterns.append(np.where((ijk @ m) % 2 == 0, 1.0, -1.0))
        diag = self.L.getDiagonal()
        lmax = diag.norm(PETSc.NormType.INFINITY)
        diag.destroy()
        y = x.duplicate()
        basis = []
        for j, c in enumerate(patterns):
            if pf.active:
                c[pf.slaves] = 0.0
            x.getArray()[:] = c
            if j > 0:
                self.L.mult(x, y)
                if y.norm() > 1e-12 * lmax * x.norm():
                    continue
            for b in basis:                     # Gram-Schmidt against the kept ones
                x.axpy(-x.dot(b), b)
            x.normalize()
            basis.append(x.copy())
        x.destroy()
        y.destroy()
        return basis

    def _set_from_options(self, setup: bool = False) -> None:
        """The options database, with this KSP's defaults where it sets none. ``setup``: also
        build the plane solver's GAMG hierarchy now, while the defaults are in the database
        (GAMG reads its levels' smoother options when it builds them)."""
        opts, added = PETSc.Options(), []
        defaults = [("ksp_gmres_modifiedgramschmidt", None)]
        if self.lm.dim == 3:     # hypre's 3D advice, for a user who selects -pc_type hypre
            defaults += [(f"pc_hypre_boomeramg_{key}", value)
                         for key, value in (("coarsen_type", "HMIS"), ("interp_type", "ext+i"),
                                            ("P_max", "4"))]
        if self.solver == "planes":
            # Gauss-Seidel smoothing; Chebyshev's eigenvalue estimate from a random vector, not
            # from the first right-hand side (the same smoother whatever was projected first)
            defaults += [("amg_mg_levels_pc_type", "sor"),
                         ("amg_mg_levels_ksp_chebyshev_esteig_noise", "true")]
        for key, value in defaults:
            name = f"flipfem_projection_{key}"
            if not opts.hasName(name):
                opts[name] = value
                added.append(name)
        self.ksp.setFromOptions()
        if setup and self._amg is not None:
            self._amg.setFromOptions()
            self._amg.setUp()
            self._families.setup()
        for name in added:      # a default for this KSP only, not for later (2D) ones
            del opts[name]

    def _drop_krylov_basis(self) -> None:
        """Free the Krylov basis (GMRES: up to restart + 3 vectors) but keep the AMG
        hierarchy, whose set-up costs 3x the solve: the Krylov type is made anew (KSPSetType
        destroys the old one's vectors; the PC is untouched and its operator unchanged, so
        it is not set up again) with this KSP's options. The next solve starts from zero (or
        from the last phi, ``warm_start``) and allocates the same vectors: the same
        arithmetic. Held between the once-per-step
        projections it was 0.32 KB per cell (3D MHD, 33 iterations)."""
        ksp = self.ksp
        kind = ksp.getType()
        ksp.setType("preonly" if kind != "preonly" else "richardson")
        ksp.setType(kind)
        self._set_from_options()

    def _assemble(self) -> PETSc.Mat:
        lm = self.lm
        ae = np.einsum("cvi,cwi->cvw", self.A, self.A) / self.V[:, None, None]
        mat = transfer._create_matrix(lm, 1)
        g = transfer._folded_global_dofs(lm).astype(PETSc.IntType)
        add_elements(mat, g, ae)       # in a fixed order on 3 or more ranks too
        slaves = transfer._slave_global(lm)
        if slaves.size:
            r = slaves.astype(PETSc.IntType)[:, None]
            mat.setValuesRCV(r, r, np.ones((r.shape[0], 1)), addv=PETSc.InsertMode.ADD_VALUES)
        # PETSc 3.18's SOR on identical-row ("inode") blocks returned NaN for this L on the
        # 2 x 2 x 32 box of tests/test_helicity.py (the folded pattern repeats along the
        # thin periodic directions); row by row it is Gauss-Seidel
        if self.solver == "planes":
            mat.setOption(PETSc.Mat.Option.USE_INODES, False)
        mat.assemble()
        return mat

    def divergence(self, b: np.ndarray) -> np.ndarray:
        """(D b)_v on the owned vertices, periodic slaves folded (collective)."""
        f = self.rhs
        f.x.array[:] = 0.0
        operators.vertex_divergence(self.A, b, self.lm.cell_dofs, f.x.array)
        f.x.scatter_reverse(compat.ADD)
        self.lm.periodic_fold.fold(f.x.array)
        return f.x.array[: self.lm.periodic_fold.n_owned].copy()

    def project(self, M: np.ndarray) -> ProjectionResult:
        """Solenoidal B from the magnetization M of the owned cells (collective).

        L phi = D M by GMRES. While the true relative div B of B = M - G phi is above
        DIVB_TOL, the solve is refined: L dphi = D B (the residual D M - L phi, L = D G),
        phi += dphi, up to MAX_ROUNDS solves."""
        lm = self.lm
        pf = lm.periodic_fold
        # absolute floor: rtol times the divergence scale |M| sum_c |A_cv| (a nearly
        # solenoidal M, e.g. a uniform field, has a nearly zero right-hand side)
        mmax = self.comm.allreduce(float(np.abs(M).max()) if M.size else 0.0, op=MPI.MAX)
        scale = self.comm.allreduce(float(self._norm.max()) if self._norm.size else 0.0,
                                    op=MPI.MAX)
        self.ksp.setTolerances(rtol=self.rtol, atol=self.rtol * max(mmax * scale, 1e-300))
        phi = np.zeros_like(self.phi.x.array)
        B, iterations = M, 0
        vec = compat.petsc_vec(self.phi)
        self.last_guess = (self.phi.x.array[: vec.getLocalSize()].copy()
                           if self.warm_start and self._warm else None)
        for round_ in range(MAX_ROUNDS):
            self.divergence(B)                      # D M, then the residual D B
            if pf.active:
                self.rhs.x.array[pf.slaves] = 0.0   # slave rows: phi_s = 0 (then overwritten)
            self.nullspace.remove(compat.petsc_vec(self.rhs))
            warm = self.warm_start and self._warm and round_ == 0
            if warm:
                # the last phi, without what L does not see (its slaves as the rhs's rows)
                if pf.active:
                    self.phi.x.array[pf.slaves] = 0.0
                self.nullspace.remove(vec)
            else:
                self.phi.x.array[:] = 0.0
            self.ksp.setInitialGuessNonzero(warm)
            self.ksp.solve(compat.petsc_vec(self.rhs), vec)
            reason = self.ksp.getConvergedReason()
            iterations += self.ksp.getIterationNumber()
            if pf.active:
                self.phi.x.array[pf.slaves] = pf.master_values(self.phi.x.array)[:, 0]
            self.phi.x.scatter_forward()
            phi += self.phi.x.array
            gphi = operators.cell_gradient(self.A, self.V, phi, lm.cell_dofs)
            B = M - gphi
            divb = self.relative_divergence(B)
            if divb < DIVB_TOL or (reason < 0 and reason != PETSc.KSP.ConvergedReason
                                   .DIVERGED_MAX_IT):
                break
            if round_ == 0:
                # the residual D B is below the first solve's absolute floor (that solve
                # stopped there, in the "amg" solver in GMRES's preconditioned norm): reduce it
                # by rtol
                self.ksp.setTolerances(rtol=self.rtol, atol=1e-300)
        self.phi.x.array[:] = phi
        self._warm = True
        self._drop_krylov_basis()
        # strongly stretched cells put the Krylov round-off floor near the requested
        # tolerance: a solve that stalls there (out of iterations, or a CG breakdown at
        # round-off: seen once in the Alfven-wave demo on 2 ranks, div B 2.9e-12) is accepted
        # if B is solenoidal to DIVB_TOL
        stalled = (PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT,
                   PETSc.KSP.ConvergedReason.DIVERGED_BREAKDOWN)
        if reason <= 0 and not (reason in stalled and divb < DIVB_TOL):
            raise RuntimeError(f"projection solve failed: KSP reason {reason}, relative "
                               f"div B {divb:.2e}")
        return ProjectionResult(B=B, grad_phi=gphi, divb=divb, iterations=iterations)

    def start_from(self, guess: np.ndarray) -> None:
        """Start the next solve (``warm_start``) from the owned phi ``guess``, a
        :attr:`last_guess`: given the same M, it repeats that solve bit for bit."""
        n = compat.petsc_vec(self.phi).getLocalSize()
        self.phi.x.array[:n] = guess
        self._warm = True

    def relative_divergence(self, B: np.ndarray) -> float:
        """max_v |(D B)_v| / (max |B| max_v sum_c |A_cv|): round-off for a projected field."""
        div = self.divergence(B)
        bmax = self.comm.allreduce(float(np.abs(B).max()) if B.size else 0.0, op=MPI.MAX)
        scale = self.comm.allreduce(float(self._norm[: div.size].max()), op=MPI.MAX)
        dmax = self.comm.allreduce(float(np.abs(div).max()) if div.size else 0.0, op=MPI.MAX)
        return dmax / max(bmax * scale, 1e-300)

    def destroy(self) -> None:
        self._finalizer()


def _destroy_all(*objects) -> None:
    for obj in objects:
        if obj is not None:
            obj.destroy()



def _hat_weights(index: np.ndarray, cells: int, spacing: int, wrap: bool):
    """Piecewise-linear hats along one logical direction, nodes every ``cells / m`` cells
    (m = ceil(cells / spacing) intervals; m nodes when ``wrap``ped periodically, m + 1
    otherwise). Returns the number of nodes, the two nodes of each vertex index and their
    two weights."""
    m = max(1, -(-cells // spacing))
    t = index * (m / cells)
    lo = np.minimum(np.floor(t).astype(np.int64), m - 1)
    f = t - lo
    hi = (lo + 1) % m if wrap else lo + 1
    return (m if wrap else m + 1), (lo, hi), (1.0 - f, f)


class _PlaneFamilies:
    """The coarse spaces of L's near-null vertex patterns in 3D (module docstring, "The
    plane families"). For each logical direction a, Z_a has the columns

        (Z_a)_v,(p, J) = T_v [v on the logical plane p of a] h_J(v),   T_v = (-1)^(i+j+k),

    h_J the bilinear in-plane hats of :func:`_hat_weights` (PLANE_SPACING apart), periodic
    slave rows zero. Its coarse operator Z_a^T L Z_a + s_a (s_a = PLANE_SHIFT diag(Z_a^T
    diag(L) Z_a)) is factored once by LU (on every rank, redundantly, in parallel: it has
    about N / spacing^2 rows, 3456 at 48 x 48 x 96 cells, LU 0.3 s), and :meth:`correct`
    applies

        y <- y + Z_a (Z_a^T L Z_a + s_a)^-1 Z_a^T (r - L y)

    for the directions in turn, each from the residual the previous ones left (the
    families share the all-smooth envelopes T h(i) h(j) h(k): corrected together, additively,
    they overshot, 74 GMRES iterations against 25 on the sine-distorted 16 x 16 x 32 field
    loop)."""

    def __init__(self, proj: Projection, spacing: int):
        lm, L = proj.lm, proj.L
        self.L, self.comm = L, proj.comm
        n = L.getLocalSize()[0]
        cells = np.asarray(lm.ncells)
        periodic = np.asarray(lm.periodic)
        ijk = np.stack(np.unravel_index(lm.dof_logical[:n], tuple(cells + 1)), axis=-1)
        rows = np.ones(n, bool)
        rows[lm.periodic_fold.slaves] = False      # slave rows of L are identity rows
        idx = np.flatnonzero(rows)
        ijk = ijk[idx]
        sign = np.where(ijk.sum(axis=1) % 2 == 0, 1.0, -1.0)
        diag = L.getDiagonal()
        fine = diag.getArray(readonly=True).copy()
        diag.destroy()
        self.Z, self._weights = [], []
        for a in range(3):
            b, c = (e for e in range(3) if e != a)
            planes = int(cells[a]) if periodic[a] else int(cells[a]) + 1
            # along a periodic direction of odd length the checkerboard breaks at the seam:
            # the hats there do not wrap
            mb, nb, wb = _hat_weights(ijk[:, b], int(cells[b]), spacing,
                                      bool(periodic[b] and cells[b] % 2 == 0))
            mc, nc, wc = _hat_weights(ijk[:, c], int(cells[c]), spacing,
                                      bool(periodic[c] and cells[c] % 2 == 0))
            cols = [(ijk[:, a] * mb + nb[k]) * mc + nc[q] for k in range(2) for q in range(2)]
            vals = [sign * wb[k] * wc[q] for k in range(2) for q in range(2)]
            size = planes * mb * mc
            z = sp.csr_matrix((np.concatenate(vals), (np.tile(idx, 4), np.concatenate(cols))),
                              shape=(n, size))
            z.sum_duplicates()
            z.sort_indices()
            # the shift's scale (Z^T diag(L) Z)_JJ: positive also where a column is in L's
            # null space (a whole plane of T, where the envelope is a single hat)
            weight = np.asarray(z.multiply(z).T @ fine).ravel()
            self._weights.append(self.comm.allreduce(weight, op=MPI.SUM))
            self.Z.append(PETSc.Mat().createAIJ(
                ((n, None), (None, size)),
                csr=(z.indptr.astype(PETSc.IntType), z.indices.astype(PETSc.IntType), z.data),
                comm=self.comm))
        self.ksp, self._coarse = [], []
        self._res, self._t, self._u = L.createVecLeft(), L.createVecLeft(), L.createVecLeft()
        self._c = [(Z.createVecRight(), Z.createVecRight()) for Z in self.Z]

    def setup(self) -> None:
        """The coarse operators and their factorisations (collective)."""
        for Z, weight in zip(self.Z, self._weights, strict=True):
            Lc = self.L.ptap(Z)
            shift = Z.createVecRight()
            lo, hi = shift.getOwnershipRange()
            # a column no vertex reaches (a hat node beyond a one-cell direction's only
            # vertex layer) is an identity row
            shift.getArray()[:] = np.where(weight[lo:hi] > 0.0, PLANE_SHIFT * weight[lo:hi],
                                           1.0)
            Lc.setDiagonal(shift, addv=PETSc.InsertMode.ADD_VALUES)
            shift.destroy()
            ksp = PETSc.KSP().create(self.comm)
            ksp.setOptionsPrefix("flipfem_projection_planes_")
            ksp.setOperators(Lc)
            ksp.setType("preonly")
            ksp.getPC().setType("lu" if self.comm.size == 1 else "redundant")
            ksp.setFromOptions()
            ksp.setUp()
            self.ksp.append(ksp)
            self._coarse.append(Lc)

    def correct(self, res: PETSc.Vec, y: PETSc.Vec, order) -> None:
        """y += the corrections of the directions in ``order``; ``res`` = r - L y on entry,
        updated to the new residual."""
        t, u = self._t, self._u
        for a in order:
            c, e = self._c[a]
            self.Z[a].multTranspose(res, c)
            self.ksp[a].solve(c, e)
            self.Z[a].mult(e, t)
            y.axpy(1.0, t)
            self.L.mult(t, u)
            res.axpy(-1.0, u)

    def destroy(self) -> None:
        for obj in (*self.Z, *self.ksp, *self._coarse, self._res, self._t, self._u,
                    *(v for pair in self._c for v in pair)):
            obj.destroy()


class _TwoLevel:
    """The "planes" preconditioner (a PETSc Python PC): the plane families' corrections,
    then one GAMG cycle on the residual they leave,

        y = Q r,   y += B (r - L y)

    (Q the sequential corrections of :class:`_PlaneFamilies`, B the GAMG V-cycle). Applying
    Q again after B (symmetric) took as many iterations or one fewer and 15 to 35 % more
    time per solve (field_loop_3d at 32 x 32 x 64 and 48 x 48 x 96, distorted 32 x 32 x 64)."""

    def __init__(self, L: PETSc.Mat, families: _PlaneFamilies, amg: PETSc.PC):
        self.L, self.families, self.amg = L, families, amg

    def apply(self, pc, x: PETSc.Vec, y: PETSc.Vec) -> None:
        f = self.families
        y.set(0.0)
        x.copy(f._res)
        f.correct(f._res, y, (0, 1, 2))
        self.amg.apply(f._res, f._t)
        y.axpy(1.0, f._t)
