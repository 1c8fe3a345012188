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
solution phi is found. L depends only on the fixed mesh: it is assembled
once. Solved by GMRES (the paper's choice), options prefix ``flipfem_projection_``,
preconditioned in 2D by hypre BoomerAMG and in 3D by PETSc's smoothed-aggregation GAMG, with
modified Gram-Schmidt orthogonalisation (with PETSc's default classical Gram-Schmidt the solve
broke down, KSP reason -5 at div B 6.8e-9, in the 2D field loop 64 x 32 on a sine-distorted
mesh, mesh.distortion = 0.45; modified: 5 iterations). In 3D
L is not an M-matrix (on a cube, edge neighbours couple with weight +h/4, face diagonals -h/4,
body diagonals -3h/4), which classical coarsening handles badly: on the periodic field-loop box
(24 x 24 x 48, one projection after a step) BoomerAMG with HMIS / ext+i took 63 iterations and
2.4 s, with its interpolation truncated (P_max 4) 50 and 0.44 s, GAMG 34 and 0.15 s
(benchmarks/RESULTS.md "Projection solve in 3D"). ``-flipfem_projection_pc_type hypre`` gets
BoomerAMG with HMIS, ext+i and P_max 4 unless the options database sets them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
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
#: a solve whose B misses DIVB_TOL (out of iterations, or converged in GMRES's preconditioned
#: residual while the true D B is larger) goes on from its phi, up to this many rounds in all.
#: Why: on cells of aspect ratio ~30 (the magnetopause scene's 16 x 32 x 16 box, dz
#: = 0.5 against dy ~ 0.015) the wide-stencil Laplacian's near-checkerboard modes make AMG
#: converge slowly (GAMG or BoomerAMG, with or without the exact checkerboard null vectors,
#: left or right preconditioned): 500 GAMG iterations reached div B 8.9e-11 at t = 3 and
#: 1.05e-10 at t = 3.1 (the run stopped there), 3000 reach 6e-13 (2.3 CPU-s)
MAX_ROUNDS = 8


@dataclass
class ProjectionResult:
    B: np.ndarray           # solenoidal field of the owned cells, (num_owned, d)
    grad_phi: np.ndarray    # G phi of the owned cells, (num_owned, d)
    divb: float             # max_v |(D B)_v| / max_v sum_c |A_cv| |B|_max (relative)
    iterations: int


class Projection:
    """B = M - G phi on a fixed mesh (collective construction)."""

    def __init__(self, lm, rtol: float = 1e-12, geometry=None):
        """``geometry``: (V_c, A_cv) of the mesh's owned cells when the caller holds them
        already (:class:`flipfem.run.flip.Transfer` does: shared, not computed and held twice);
        computed from the mesh otherwise."""
        self.lm = lm
        self.comm = lm.comm
        if geometry is None:
            geometry = operators.volume_gradients(lm.vertex_coords[lm.cell_vertices])
        self.V, self.A = geometry
        self.phi = fem.Function(lm.Q1)
        self.rhs = fem.Function(lm.Q1)
        self.L = self._assemble()
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix("flipfem_projection_")
        ksp.setOperators(self.L)
        ksp.setType("gmres")
        ksp.getPC().setType("hypre" if lm.dim == 2 else "gamg")
        self.rtol = rtol
        ksp.setTolerances(rtol=rtol, atol=1e-50, max_it=MAX_IT)
        self.ksp = ksp
        self._set_from_options()
        null = self._null_vectors()
        ns = PETSc.NullSpace().create(vectors=null, comm=self.comm)
        self._null = null
        self.L.setNullSpace(ns)
        self.nullspace = ns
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

    def _set_from_options(self) -> None:
        """The options database, with this KSP's defaults where it sets none."""
        opts, added = PETSc.Options(), []
        defaults = [("ksp_gmres_modifiedgramschmidt", None)]
        if self.lm.dim == 3:     # hypre's 3D advice, for a user who selects -pc_type hypre
            defaults += [(f"pc_hypre_boomeramg_{key}", value)
                         for key, value in (("coarsen_type", "HMIS"), ("interp_type", "ext+i"),
                                            ("P_max", "4"))]
        for key, value in defaults:
            name = f"flipfem_projection_{key}"
            if not opts.hasName(name):
                opts[name] = value
                added.append(name)
        self.ksp.setFromOptions()
        for name in added:      # a default for this KSP only, not for later (2D) ones
            del opts[name]

    def _drop_krylov_basis(self) -> None:
        """Free the Krylov basis (GMRES: up to restart + 3 vectors) but keep the AMG
        hierarchy, whose set-up costs 3x the solve: the Krylov type is made anew (KSPSetType
        destroys the old one's vectors; the PC is untouched and its operator unchanged, so
        it is not set up again) with this KSP's options. The next solve starts from zero and
        allocates the same vectors: the same arithmetic. Held between the once-per-step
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
        for round_ in range(MAX_ROUNDS):
            self.divergence(B)                      # D M, then the residual D B
            if pf.active:
                self.rhs.x.array[pf.slaves] = 0.0   # slave rows: phi_s = 0 (then overwritten)
            self.nullspace.remove(compat.petsc_vec(self.rhs))
            self.phi.x.array[:] = 0.0
            self.ksp.solve(compat.petsc_vec(self.rhs), compat.petsc_vec(self.phi))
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
                # stopped there in GMRES's preconditioned norm): reduce it by rtol
                self.ksp.setTolerances(rtol=self.rtol, atol=1e-300)
        self.phi.x.array[:] = phi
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

    def relative_divergence(self, B: np.ndarray) -> float:
        """max_v |(D B)_v| / (max |B| max_v sum_c |A_cv|): round-off for a projected field."""
        div = self.divergence(B)
        bmax = self.comm.allreduce(float(np.abs(B).max()) if B.size else 0.0, op=MPI.MAX)
        scale = self.comm.allreduce(float(self._norm[: div.size].max()), op=MPI.MAX)
        dmax = self.comm.allreduce(float(np.abs(div).max()) if div.size else 0.0, op=MPI.MAX)
        return dmax / max(bmax * scale, 1e-300)

    def destroy(self) -> None:
        self.ksp.destroy()
        self.L.destroy()
