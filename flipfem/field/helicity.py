"""Magnetic helicity H = int A . B of the grid field in a 3D box (periodic directions and
perfectly conducting walls), and its budget.

The vector potential lives on the vertices, B on the cells, tied by the conjugate curl pair of
:mod:`flipfem.grid.operators`: K = cell_curl (vertex A -> cell, (K A)_c = (1/V_c) sum_v A_cv x A_v)
and C = vertex_curl (cell B -> vertex, (C B)_v = -sum_c A_cv x B_c) with C = K^T W,
W = diag(V_c). A is the least-squares vector potential of B in the Coulomb gauge,

    min_A  sum_c V_c |(K A)_c - B_c|^2      with  (div A)_c = (1/V_c) sum_v A_cv . A_v = 0,

i.e. the vector Laplacian (curl curl - grad div) on the vertices,

    (K^T W K + D^T W D) A = C B,   A_v . e_i row:  sum_c (1/V_c) [(A_cv . A_cw) delta_ij
                                                        + A_cv,i A_cw,j - A_cv,j A_cw,i],

(D = the cell divergence of a vertex field, D^T W p = sum_c p_c A_cv), solved matrix-free by
PETSc CG (Jacobi, diag = sum_c |A_cv|^2 / V_c; options prefix ``flipfem_helicity_``; the
previous A is the initial guess). In a periodic box its null space is the constants of each
component (and, on grids with even cell counts, the hourglass modes, which neither K nor D
sees; C B is orthogonal to them and so is the solution) and is removed; the gauge is
completed by mean A = 0, sum_v V_v A_v = 0 (V_v = sum_c V_c / 2^d). For a solenoidal B of zero
mean in the periodic box, K A = B exactly (to the solve's tolerance): B lies in the range of K.

Helicity and J . B use the same cell average Pi (the mean over a cell's 2^d vertices, the exact
cell average of a trilinear field on a parallelepiped):

    H = sum_c V_c B_c . (Pi A)_c,       (J . B) = sum_c V_c B_c . (Pi J)_c,  J_v = (C B)_v / V_v

(the second is :class:`flipfem.run.diagnostics.FieldDiagnostics`' j_dot_b).

Budget. The resistive step (flipfem/grid/physics/resistive.py) is B^{n+1} = B^n - dt K E,
E = eta J(B^{n+1/2}) at theta = 1/2. H(B) = B^T S B with S = W Pi L^+ C. On a uniform periodic
grid every operator is a product of commuting one-dimensional difference and average stencils,
so S is symmetric, D J = 0 (D C = 0 in Fourier: sigma . (sigma x .) = 0) and
K^T W Pi = Pi^T W K; then exactly

    H^{n+1} - H^n = 2 (B^{n+1} - B^n)^T S B^{n+1/2} = -2 dt eta (J . B)(B^{n+1/2}),

the discrete form of dH/dt = -2 eta int J . B with the midpoint field B^{n+1/2} = (B^n +
B^{n+1}) / 2. On distorted (non-uniform) meshes the commutations hold only to truncation
error: on a smoothly distorted periodic cube (5 % sinusoidal displacement, ABC field) the
relative error of dH/dt against -2 eta int J . B measured 1.7e-7 / 6.4e-10 at 8^3 / 16^3
cells (then the CG floor), and the gauge dependence below 4.8e-7 / 3.2e-8 / 2.0e-9 at 8^3 /
16^3 / 32^3 (tests/test_helicity.py).

Gauge invariance: A -> A + g with K g = 0 (e.g. a discrete gradient g = -V_v^{-1} sum_c psi_c
A_cv on a uniform grid) changes H by B^T W Pi g = a^T Pi^T W K g = 0 for B = K a (solenoidal,
zero mean), so H does not depend on the gauge. A uniform field B0 is outside the range of K;
it adds B0 . sum_c V_c (Pi A)_c = B0 . sum_v V_v A_v, zero in the mean A = 0 gauge (the
helicity of a periodic box with a mean field is gauge dependent; this is the stated choice).

Walls. Every non-periodic direction of a flipfem mesh is a perfectly conducting wall (there are
no open boundaries). What the rest of the code does there:

- the projection (flipfem/field/projection.py) solves L phi = D M at every vertex, wall vertices
  included, and the conjugate divergence (D B)_v = sum_c A_cv . B_c of a wall vertex includes
  the wall face (sum_c A_cv = the integral of S_v n over the wall): D B = 0 there is the
  discrete B . n = 0;
- the resistive term (flipfem/grid/physics/resistive.py) sets E_v = eta P_v J_v with n x E = 0:
  on a face vertex only the normal part of E is kept. (It kept the span of the normals at edge
  and corner vertices, where n x E = 0 on each face leaves E = 0; that let the increment's
  relative div B reach 5.1e-2 on the walls next to an edge, for the E = eta P J of a random
  field, and is fixed: E = 0 there, 1e-16 after.)

The potential gets the same condition, n x A = 0 on the wall vertices: A_v = P_v A_v with P_v
= n n^T on a face vertex and P_v = 0 at an edge or corner (:meth:`Helicity.wall_mask`). The
least-squares problem is posed on that subspace, P (K^T W K + D^T W D) P A = P C B, and
solved by the same CG with the operator P L P + s (I - P) (s the Jacobi diagonal of the
vertex: the constrained part is an identity block decoupled from the rest, and the diagonal
stays s). The Coulomb condition D A = 0 is imposed in the least-squares sense in every cell
(its natural boundary condition is div A = 0 on the walls). Null space: the constants e_i
that satisfy every wall condition, i.e. all three in a periodic box, only the normal one
(e_z for walls at z = 0, L) between the flat walls of one direction, none with walls along two
or more directions or curved walls (:attr:`Helicity.free_constants`); K and D annihilate
constants, so these are the null space, they are gauge freedoms (A_z = c is grad(c z), with
c z constant on each wall) and only they are removed and fixed by mean A_i = 0. With
tangential A zeroed the constants of the tangential components are no longer a freedom: for
B = B0 (sin(kz + f), cos(kz + f), 0) between walls at z = 0, L = 2 pi m / k the potential is
A = B0 (sin(kz + f) - sin f, cos(kz + f) - cos f, 0) / k (unique up to gradients), not
B / k, and H = B0^2 / k int (1 - cos kz) dV = B0^2 V / k.

Range: B = K a with P a = a has zero mean (sum_c V_c (K a)_c = sum_v (sum_c A_cv) x a_v,
where sum_c A_cv is the wall normal times the vertex's wall area, and n x a = 0), and B . n
= 0 (D K a = 0 at the wall vertices: measured 1e-16 on uniform boxes with walls along one,
two and three directions). For such B the solve reproduces K A = B to its tolerance (tests).
A mean field (between walls only a tangential one, e.g. the uniform B_x of a KH layer) is
outside that range and W-orthogonal to it: the solve returns the potential of B - <B>
(measured K A = B - <B> to 2e-10 for a random field plus 0.7 e_x) and H includes the term
<B> . sum_v V_v A_v. That term does not change under the gauges below, but it is a choice, as
the periodic box's mean-field term is; the physical measure there is a relative helicity
(Berger & Field 1984), which is not implemented.

Gauge invariance and budget between walls: on a uniform box the one-dimensional difference
and average stencils along a wall direction satisfy the summation by parts sum (delta a)(mu b)
+ (mu a)(delta b) = [a b] at the two walls; in K^T W Pi - Pi^T W K the boundary term pairs
the tangential components of both vertex fields at the wall vertices, so it vanishes on the
subspace P: P K^T W Pi P = P Pi^T W K P. Hence H(A + g) = H(A) for every g = P g with K g = 0
(e.g. the discrete gradient g = -V_v^-1 sum_c psi_c A_cv of a cell field psi that is zero in
the cells next to the walls, "chi = 0 on the walls": measured 1e-15 relative, and A_z + c),
H is a symmetric form on such B, and with E = eta P J (the resistive term's E, n x E = 0)

    H^{n+1} - H^n = -2 dt eta sum_c V_c B^{n+1/2}_c . (Pi P J(B^{n+1/2}))_c

(:meth:`Helicity.conducting_j_dot_b`): the discrete dH/dt = -2 int eta J . B with no surface
term (measured below 4e-11 relative, the CG tolerance, with walls along one, two and three
directions). The J of a wall vertex contains the wall's surface current, about n x B / (half
a cell), because the discrete curl sees zero field beyond the wall. The resistive E does not
see it (n x E = 0). :meth:`j_dot_b` (= FieldDiagnostics' j_dot_b) keeps it and differs from
the conducting sum: by -1.6 / 2.0 / 2.8 % for a random field (seed 1) on 6 x 8 x 10 cells
with walls along one / two / three directions, and from 0.04 to 24 % across seeds. It does
not differ at all for a field that depends on z only, whose surface current is perpendicular
to B. For a smooth field an O(h) share is expected, but that is not measured.

In a run, the budget between walls also contains the ideal step's change of H: the resistive
wall condition makes the field near the walls slightly non-force-free and the fluid moves (|u|
~ 5e-7 for the helical field of the tests), and the mass-matrix budget closes to 1e-7 of Delta
H per step (1e-11 with the density raised 1e4 times, tests; benchmarks/RESULTS.md "Helicity
between walls"). On distorted meshes with curved walls (no admissible constant: no null space
is removed) the commutations hold only to truncation error, and so does the curl-freeness of
the gauge correction near the walls: for a smooth potential with n x a = 0 on the 5 %-distorted
cube with walls along z, |K A - B| / |B| = 8.4e-4 / 2.7e-4, the gauge dependence 2.8e-6 /
5.3e-7 and the rate error 2.2e-7 / 3.6e-8 at 8^3 / 16^3 cells (CG 75 / 51 iterations). A random
potential there is not validated: the CG took 1114 iterations at 8^3 and did not converge in
5000 at 16^3 (a near-null discrete harmonic field, the continuum's grad u with u = 0 / 1 on the
two walls, is the presumed cause; not investigated).

Preconditioning (measured; the solve stays Jacobi-CG). The operator is also available
assembled (:meth:`Helicity.assembled_operator`, AIJ with block size 3; its product equals the
shell's to 4e-16). PETSc GAMG on it (CG on the shell, or on the matrix) did not beat Jacobi: on
the magnetopause mesh (16 x 32 x 16, graded in y, walls in y) with the run's field at step 61,
Jacobi-CG took 4466 iterations and 2.2 s CPU, GAMG-CG 2310 iterations and 5.0 to 6.0 s (0.13 s
setup), 9.0 s with the assembled matrix as the operator; pc_gamg_threshold 0.01 ... 0.1,
square_graph and agg_nsmooths 0 changed nothing; BoomerAMG took 810 iterations and 133 s.
For random fields (benchmarks/bench_helicity_solve.py, RESULTS.md "Vector-potential solve")
GAMG takes a third to a half of Jacobi's iterations at 2.3 to 3.3 times its solve CPU, and
its count grows about 3x per halving of h (2489 / 7903 on the magnetopause mesh at 16 x 32 x 16
/ 32 x 64 x 32, where Jacobi took 7340 / more than 20000; 103 / 298 against Jacobi's 228 / 833
on the periodic 16 x 16 x 32 / 32 x 32 x 64 box): it is not mesh independent. The reason is the
spectrum: the cell gradient averages over the cell's faces, so L = sum of products of
one-dimensional second differences and [1/4, 1/2, 1/4] averages, which annihilate
(-1)^i along their direction. Fields (-1)^(i+k) f(j) e_c with any f (and the other sign
patterns (-1)^(i+j), (-1)^(j+k), (-1)^(i+j+k)) are null (126 eigenvalues below 5e-16 of the
Jacobi-scaled matrix on this mesh), and the same patterns times a smooth envelope are
near-null: the smallest non-zero scaled eigenvalues, 2.1e-6 (max 7.4), belong to A_y
(-1)^(i+k) with the lowest envelope in x (Fourier mode 7 of 16 in x, 8 of 16 in z). Such modes
are oscillatory, and aggregation with the constants does not represent them; giving GAMG the 15
sign patterns (5 per component) as the near-null space made it worse (3060 iterations, or no
convergence in 20000 with the shell operator; presumably its graph aggregates are too small to
separate the patterns). A shifted Cholesky factorisation (M + 1e-8 diag M, nested-dissection
ordering) as the PC had not finished its setup after 600 s CPU at 16 x 32 x 16 (the Jacobi
solve: 2.2 s). What might work is a coarse space of the sign patterns times coarse hat
functions on aggregates of the logical grid aligned to 2 x 2 x 2 blocks (a user-given
interpolation for PCMG): not tried.

In a run (benchmarks/bench_helicity_solve.py --run, RESULTS.md "Vector-potential solve in a
run": field_loop_3d, the diagnostics row of each step) Jacobi-CG took 67 / 120 / 185
iterations at 16 x 16 x 32 / 32 x 32 x 64 / 48 x 48 x 96 cells, 15 / 24 / 35 % of a step's
CPU; starting from the previous row's A (the initial guess kept in the KSP) saved nothing
(65-68 / 118-124 / 170-187 from A = 0): the part of C B the solve spends its iterations on is
the particles' grid-scale noise, new every step (measured again: 76-78 / 279-287 warm
against 77-79 / 281-287 cold at 16^3 / 32^3 cells, A the same to 1e-10; RESULTS.md
"Diagnostics cost in 3D"). So a run solves only on the rows of ``output.helicity_every``
(flipfem/run/diagnostics.py), from the A of the last such row (carried by a checkpoint: a
restart repeats the run bit for bit). On a uniform periodic box the operator is
the projection's L (flipfem/field/projection.py) for each component (in Fourier, |g x a|^2
+ |g . a|^2 = |g|^2 |a|^2 for the mean-gradient symbol g), and the projection's "planes"
preconditioner applied to each component, under right-preconditioned GMRES, made the count
flat: 19 / 21 iterations at 16 x 16 x 32 / 32 x 32 x 64 for the run's field, 20 / 22 for a
random one (Jacobi-CG 228 / 833). It is not used: an iteration costs three V-cycles, about
7 Jacobi-CG iterations, so the run's field took 0.9 to 1.0 CPU-s at 32 x 32 x 64 against
Jacobi-CG's 0.42 to 0.46 (the random field 0.93 against 2.7); CG with it made symmetric
stalled (the exactly null planes amplified by the coarse solves' shift), and on the
magnetopause's walls (tangential A zero, where L has no condition) GMRES broke down (reason
-5). Additive or multiplicative two-level variants with trilinear coarse hats (4 cells apart)
took 89 / 37 iterations against 68 at 16 x 16 x 32, at 2 to 6 times Jacobi-CG's time.

In 2D B is in the plane, A = A_z e_z and A . B = 0 identically: nothing is computed,
:class:`Helicity` raises ValueError.
"""

from __future__ import annotations

import weakref

import numpy as np
from dolfinx import fem
from mpi4py import MPI
from numba import njit
from petsc4py import PETSc

from flipfem.grid import operators
from flipfem.particles import transfer


class Helicity:
    """The vector potential, helicity and J . B of cell fields on a fixed 3D mesh (periodic
    directions and perfectly conducting walls; collective construction and calls).

    Args:
        lm: the LogicalMesh (3D).
        rtol: relative tolerance of the CG solve for A.
    """

    def __init__(self, lm, rtol: float = 1e-10):
        if lm.dim != 3:
            raise ValueError("magnetic helicity needs a 3D mesh: in 2D B is in the plane and "
                             "A . B = 0 identically")
        self.lm, self.comm = lm, lm.comm
        xc = lm.vertex_coords[lm.cell_vertices]
        self.V, self.A = operators.volume_gradients(xc)
        self.dofs = lm.cell_dofs
        space = lm.vector_space("Q1", 3)
        self._a = fem.Function(space)        # the potential (owned + ghost, slaves = masters)
        self._y = fem.Function(space)        # vertex sums
        self._s = fem.Function(lm.Q1)
        pf = lm.periodic_fold
        self.n = lm.Q1.dofmap.index_map.size_local
        once = np.ones(self.n, bool)
        if pf.active:
            once[pf.slaves] = False
        self._once = once                     # owned, non-slave: each vertex once
        diag = self._vertex_tables()
        self._walls(diag)
        self.total_volume = self.comm.allreduce(float(self.V.sum()), op=MPI.SUM)
        self._build_solver(rtol)

    def _vertex_tables(self) -> np.ndarray:
        """The vertex volumes sum_c V_c / 8 and the Jacobi diagonal sum_c |A_cv|^2 / V_c of
        the vector Laplacian (1 at slave rows), kept per component; returns the diagonal."""
        lm = self.lm
        self._s.x.array[:] = np.bincount(self.dofs.ravel(),
                                         weights=np.repeat(self.V / 8.0, 8),
                                         minlength=self._s.x.array.size)
        self.vertex_volume = lm.complete_vertex_sums(self._s, 1).copy()
        self._s.x.array[:] = np.bincount(
            self.dofs.ravel(), weights=(np.sum(self.A**2, axis=2) / self.V[:, None]).ravel(),
            minlength=self._s.x.array.size)
        diag = lm.complete_vertex_sums(self._s, 1)[: self.n].copy()
        diag[~self._once] = 1.0
        self._diag = np.repeat(diag, 3)
        return diag

    def _walls(self, diag: np.ndarray) -> None:
        """The wall condition n x A = 0 and the constant potentials it leaves free."""
        # walls: n x A = 0 at the (non-slave) wall vertices, A_v = Q_v A_v (Q_v the projector
        # onto the normals of mesh.wall_constraints); the complement is an identity block
        # scaled by the vertex's diagonal so that the Jacobi diagonal stays diag
        wd, Q = self.lm.wall_constraints
        keep = self._once[wd]
        Q = Q[keep]
        # an edge or corner vertex (two or three normals) has no direction normal to all its
        # walls: A = 0 there
        Q[np.trace(Q, axis1=1, axis2=2) > 1.5] = 0.0
        self._wall, self._wall_Q = wd[keep], Q
        self._wall_s = diag[self._wall][:, None]
        # the constants e_i that satisfy every wall condition (all three in a periodic box,
        # the normal one between flat walls of a single direction, none otherwise) are the
        # null space (K e_i = D e_i = 0) and a gauge freedom: they are removed, mean A_i = 0
        dev = np.abs(self._wall_Q - np.eye(3)[None]).max(axis=(0, 1)) if self._wall.size \
            else np.zeros(3)
        dev_all = np.empty(3)
        self.comm.Allreduce(np.ascontiguousarray(dev, dtype=float), dev_all, op=MPI.MAX)
        dev = dev_all
        self.free_constants = tuple(i for i in range(3) if dev[i] < 1e-12)

    def _build_solver(self, rtol: float) -> None:
        """The matrix-free operator, its null space (the free constants) and the Jacobi-CG
        solve of prefix ``flipfem_helicity_``."""
        once = self._once
        N = self.n * 3
        self._mat = PETSc.Mat().createPython(((N, None), (N, None)), _Laplacian(self),
                                             comm=self.comm)
        self._mat.setUp()
        self._x, self._b = self._mat.createVecs()
        self._x.set(0.0)
        vecs = []
        for i in self.free_constants:
            v = self._mat.createVecLeft()
            arr = v.getArray().reshape(-1, 3)
            arr[:] = 0.0
            arr[once, i] = 1.0
            v.normalize()
            vecs.append(v)
        self._null_vecs = vecs
        self.nullspace = PETSc.NullSpace().create(vectors=vecs, comm=self.comm)
        if vecs:
            self._mat.setNullSpace(self.nullspace)
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix("flipfem_helicity_")
        ksp.setOperators(self._mat)
        ksp.setType("cg")
        ksp.getPC().setType("jacobi")
        ksp.setInitialGuessNonzero(True)
        # at most as many iterations as unknowns (where CG ends in exact arithmetic; 5000
        # at least): the step-61 field of the magnetopause scene needs 4466 from zero on
        # 16 x 32 x 16 cells (25344 unknowns) and a random field 7340, so a fixed 5000 failed
        # a warm-started solve there; options (-flipfem_helicity_ksp_max_it) override it
        unknowns = 3 * self.comm.allreduce(int(once.sum()), op=MPI.SUM)
        ksp.setTolerances(rtol=rtol, atol=1e-300, max_it=max(5000, unknowns))
        ksp.setFromOptions()
        self.ksp = ksp
        self.iterations = 0
        # a Python-context Mat left to interpreter teardown crashes PETSc's finalisation:
        # destroy the PETSc objects at exit (atexit runs before it) unless destroy() did
        self._finalizer = weakref.finalize(self, _destroy_all, ksp, self._mat, self._x,
                                           self._b, self.nullspace, *vecs)

    # -- the operators ------------------------------------------------------------------------
    def _complete(self, f: fem.Function) -> np.ndarray:
        """Vertex sums over ranks and periodic images; the owned entries, slaves zeroed."""
        arr = self.lm.complete_vertex_sums(f, 3)[: self.n * 3].reshape(-1, 3).copy()
        arr[~self._once] = 0.0
        return arr

    def _set_potential(self, owned: np.ndarray) -> np.ndarray:
        """Put owned vertex values (slave entries ignored) into the local array, slaves taking
        their masters' values, ghosts forward-scattered; returns the local array (n_dofs, 3)."""
        a = self._a.x.array.reshape(-1, 3)
        a[: self.n] = owned
        pf = self.lm.periodic_fold
        if pf.active:
            a[pf.slaves] = pf.master_values(self._a.x.array, 3)
        self._a.x.scatter_forward()
        return a

    def wall_mask(self, owned: np.ndarray) -> np.ndarray:
        """P A: the owned vertex field with its tangential part removed at the wall vertices
        (A_v -> Q_v A_v, n x A = 0; a copy; the identity in a periodic box)."""
        out = np.array(owned, dtype=float, copy=True)
        if self._wall.size:
            out[self._wall] = np.einsum("nij,nj->ni", self._wall_Q, out[self._wall])
        return out

    def _masked(self, owned: np.ndarray, apply) -> np.ndarray:
        """P L P x + s (I - P) x at the wall rows, L x elsewhere (slave rows zero)."""
        x = self.wall_mask(owned)
        y = apply(self._set_potential(x))
        if self._wall.size:
            w = self._wall
            y[w] = (np.einsum("nij,nj->ni", self._wall_Q, y[w])
                    + self._wall_s * (owned[w] - x[w]))
        return y

    def apply(self, owned: np.ndarray) -> np.ndarray:
        """(K^T W K + D^T W D) A on the owned vertices (slave rows zero): per cell
        -sum_c A_cv x (K A)_c + A_cv (D A)_c, in one compiled pass (= operators.vertex_curl
        of operators.cell_curl plus operators.cell_to_vertex of operators.divergence); with
        walls P (K^T W K + D^T W D) P A + s (I - P) A (s = diag, P = :meth:`wall_mask`)."""
        def laplacian(a):
            y = self._y.x.array.reshape(-1, 3)
            y[:] = 0.0
            _vector_laplacian(self.A, self.V, a, self.dofs, y)
            return self._complete(self._y)
        return self._masked(owned, laplacian)

    def apply_reference(self, owned: np.ndarray) -> np.ndarray:
        """:meth:`apply` composed from the operators of :mod:`flipfem.grid.operators` (tests)."""
        def laplacian(a):
            curl = operators.cell_curl(self.A, self.V, a, self.dofs)
            div = operators.divergence(self.A, self.V, a[self.dofs])
            y = self._y.x.array.reshape(-1, 3)
            y[:] = 0.0
            operators.vertex_curl(self.A, curl, self.dofs, y)
            operators.cell_to_vertex(self.A, div, self.dofs, y)
            return self._complete(self._y)
        return self._masked(owned, laplacian)

    def curl_transpose(self, B: np.ndarray) -> np.ndarray:
        """(C B)_v = -sum_c A_cv x B_c on the owned vertices (slave rows zero)."""
        y = self._y.x.array.reshape(-1, 3)
        y[:] = 0.0
        operators.vertex_curl(self.A, B, self.dofs, y)
        return self._complete(self._y)

    def _curl_scale(self, B: np.ndarray) -> float:
        """||sum_c |A_cv| |B_c| ||_2 over the owned vertices: the size of the terms of C B
        (global)."""
        s = self._s.x.array
        s[:] = np.bincount(self.dofs.ravel(), weights=(np.linalg.norm(self.A, axis=2)
                                                       * np.linalg.norm(B, axis=1)[:, None]
                                                       ).ravel(), minlength=s.size)
        v = self.lm.complete_vertex_sums(self._s, 1)[: self.n][self._once]
        return float(np.sqrt(self.comm.allreduce(float(v @ v), op=MPI.SUM)))

    def vector_potential(self, B: np.ndarray) -> np.ndarray:
        """A of the owned cells' field B (num_owned, 3) in the Coulomb gauge with mean A = 0,
        at every local vertex (owned + ghost, periodic slaves = masters), shape (n_dofs, 3).
        With walls n x A = 0 at the wall vertices and mean A_i = 0 only for the components
        in :attr:`free_constants`."""
        self._b.getArray()[:] = self.wall_mask(self.curl_transpose(B)).ravel()
        self.nullspace.remove(self._b)
        # an absolute floor at the round-off of C B: a field whose C B is round-off (a
        # uniform field between walls: only wall-tangential surface currents, masked) has
        # A = 0, not a CG iteration on noise (which ends in KSP_DIVERGED_DTOL)
        self.ksp.setTolerances(atol=1e-14 * self._curl_scale(B))
        self.ksp.solve(self._b, self._x)
        reason = self.ksp.getConvergedReason()
        if reason <= 0:
            raise RuntimeError(f"vector potential solve failed: KSP reason {reason}")
        self.iterations = self.ksp.getIterationNumber()
        a = self._set_potential(self.wall_mask(self._x.getArray(readonly=True).reshape(-1, 3)))
        w = self.vertex_volume[: self.n][self._once]
        local = np.concatenate([w @ a[: self.n][self._once], [w.sum()]])
        g = np.empty_like(local)
        self.comm.Allreduce(local, g, op=MPI.SUM)
        free = list(self.free_constants)
        a[:, free] -= g[free] / g[3]
        return a.copy()

    def current(self, B: np.ndarray) -> np.ndarray:
        """J_v = (C B)_v / V_v at every local vertex, shape (n_dofs, 3)."""
        y = self._y.x.array.reshape(-1, 3)
        y[:] = 0.0
        operators.vertex_curl(self.A, B, self.dofs, y)
        self.lm.complete_vertex_sums(self._y, 3)
        return y / self.vertex_volume[:, None]

    def cell_dot(self, B: np.ndarray, vertex_field: np.ndarray) -> float:
        """sum_c V_c B_c . (Pi f)_c, Pi the mean over the cell's vertices (global)."""
        return self.comm.allreduce(operators.cell_vertex_dot(self.V, B, vertex_field, self.dofs),
                                   op=MPI.SUM)

    def helicity(self, B: np.ndarray, A: np.ndarray | None = None) -> float:
        """H = sum_c V_c B_c . (Pi A)_c, A the Coulomb potential of B unless given (global)."""
        return self.cell_dot(B, self.vector_potential(B) if A is None else A)

    def j_dot_b(self, B: np.ndarray) -> float:
        """int J . B = sum_c V_c B_c . (Pi J)_c (global; = FieldDiagnostics' j_dot_b)."""
        return self.cell_dot(B, self.current(B))

    def conducting_j_dot_b(self, B: np.ndarray) -> float:
        """sum_c V_c B_c . (Pi P J)_c: int J . B without the tangential J of the wall vertices
        (the part of J that the resistive E = eta P J sees; = :meth:`j_dot_b` in a periodic
        box). Global."""
        J = self._set_potential(self.wall_mask(self.current(B)[: self.n])).copy()
        return self.cell_dot(B, J)

    def assembled_operator(self) -> PETSc.Mat:
        """The operator of the solve, P (K^T W K + D^T W D) P + s (I - P), as an assembled AIJ
        matrix of block size 3 (periodic slaves folded onto their masters, a slave row an
        identity block; collective). Element blocks (v, w) of a cell: ((A_v . A_w) I + A_v
        A_w^T - A_w A_v^T) / V_c, with Q_v, Q_w (the wall projectors, a slave taking its
        master's) on either side. Its product equals :meth:`apply` to round-off (4e-16
        relative on the magnetopause mesh); it is not used by the solve (module docstring,
        "Preconditioning"). Serial only: on 2 ranks the assembly of the magnetopause mesh had
        not finished after 10 min (not investigated)."""
        if self.comm.size > 1:
            raise NotImplementedError("assembled_operator is validated on one rank only")
        lm, n = self.lm, self.n
        Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        Q[self._wall] = self._wall_Q
        Qloc = np.empty((self._a.x.array.size // 3, 3, 3))
        for j in range(3):
            Qloc[:, :, j] = self._set_potential(Q[:, :, j])
        start = lm.Q1.dofmap.index_map.local_range[0]
        gd = transfer._folded_global_dofs(lm)
        nv = gd.shape[1]
        pairs = np.unique(np.stack([np.repeat(gd, nv, axis=1).ravel(),
                                    np.tile(gd, (1, nv)).ravel()], axis=1), axis=0)
        mine = (pairs[:, 0] >= start) & (pairs[:, 0] < start + n)
        own_col = (pairs[:, 1] >= start) & (pairs[:, 1] < start + n)
        d_nnz = np.bincount(pairs[mine & own_col, 0] - start, minlength=n)
        o_nnz = np.bincount(pairs[mine & ~own_col, 0] - start, minlength=n)
        if self.comm.size > 1:      # rows reached from other ranks' cells: headroom
            d_nnz, o_nnz = np.minimum(2 * d_nnz + 1, n), 2 * o_nnz + 27
        else:
            d_nnz = d_nnz + 1
        mat = PETSc.Mat().createAIJ(
            ((3 * n, None), (3 * n, None)), bsize=3,
            nnz=(np.repeat(3 * d_nnz, 3).astype(PETSc.IntType),
                 np.repeat(3 * o_nnz, 3).astype(PETSc.IntType)), comm=self.comm)
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        mat.setUp()
        g = gd.astype(PETSc.IntType)
        chunk = 4096
        for c0 in range(0, self.V.size, chunk):
            sl = slice(c0, min(c0 + chunk, self.V.size))
            out = np.empty((self.V[sl].size, 3 * nv, 3 * nv))
            _element_blocks(self.A[sl], self.V[sl], Qloc[self.dofs[sl]], out)
            mat.setValuesBlockedRCV(g[sl], g[sl], out.reshape(out.shape[0], -1),
                                    addv=PETSc.InsertMode.ADD_VALUES)
        slaves = transfer._slave_global(lm).astype(PETSc.IntType)[:, None]
        if slaves.size:
            mat.setValuesBlockedRCV(slaves, slaves, np.tile(np.eye(3).ravel(), (slaves.size, 1)),
                                    addv=PETSc.InsertMode.ADD_VALUES)
        if self._wall.size:
            r = (start + self._wall).astype(PETSc.IntType)[:, None]
            vals = self._wall_s[:, :, None] * (np.eye(3) - self._wall_Q)
            mat.setValuesBlockedRCV(r, r, vals.reshape(-1, 9), addv=PETSc.InsertMode.ADD_VALUES)
        mat.assemble()
        return mat

    def destroy(self) -> None:
        self._finalizer()


def _destroy_all(*objects) -> None:
    for obj in objects:
        obj.destroy()


@njit(cache=True)
def _vector_laplacian(A, V, a, cell_dofs, out):
    # out_v += -A_cv x curl_c + A_cv div_c,  curl_c = sum_w A_cw x a_w / V_c,
    # div_c = sum_w A_cw . a_w / V_c
    n, nv, _ = A.shape
    for c in range(n):
        c0 = c1 = c2 = dv = 0.0
        for v in range(nv):
            dof = cell_dofs[c, v]
            g0, g1, g2 = A[c, v, 0], A[c, v, 1], A[c, v, 2]
            a0, a1, a2 = a[dof, 0], a[dof, 1], a[dof, 2]
            c0 += g1 * a2 - g2 * a1
            c1 += g2 * a0 - g0 * a2
            c2 += g0 * a1 - g1 * a0
            dv += g0 * a0 + g1 * a1 + g2 * a2
        c0 /= V[c]
        c1 /= V[c]
        c2 /= V[c]
        dv /= V[c]
        for v in range(nv):
            dof = cell_dofs[c, v]
            g0, g1, g2 = A[c, v, 0], A[c, v, 1], A[c, v, 2]
            out[dof, 0] += -(g1 * c2 - g2 * c1) + g0 * dv
            out[dof, 1] += -(g2 * c0 - g0 * c2) + g1 * dv
            out[dof, 2] += -(g0 * c1 - g1 * c0) + g2 * dv


@njit(cache=True)
def _element_blocks(A, V, Qc, out):
    # out[c, 3 v + i, 3 w + j] = (Q_v E_vw Q_w)_ij,
    # E_vw = ((A_v . A_w) I + A_v A_w^T - A_w A_v^T) / V_c
    n, nv, _ = A.shape
    e = np.empty((3, 3))
    for c in range(n):
        for v in range(nv):
            for w in range(nv):
                d = A[c, v, 0] * A[c, w, 0] + A[c, v, 1] * A[c, w, 1] + A[c, v, 2] * A[c, w, 2]
                for i in range(3):
                    for j in range(3):
                        e[i, j] = (A[c, v, i] * A[c, w, j] - A[c, v, j] * A[c, w, i]) / V[c]
                    e[i, i] += d / V[c]
                for i in range(3):
                    for j in range(3):
                        s = 0.0
                        for k in range(3):
                            for m in range(3):
                                s += Qc[c, v, i, k] * e[k, m] * Qc[c, w, m, j]
                        out[c, v * 3 + i, w * 3 + j] = s


class _Laplacian:
    """The vector Laplacian K^T W K + D^T W D of :class:`Helicity` as a PETSc Python matrix on
    the owned vertices' 3-vectors (interleaved; periodic slave rows and columns are zero)."""

    def __init__(self, h: Helicity):
        self.h = h

    def mult(self, mat, x, y) -> None:
        y.getArray()[:] = self.h.apply(x.getArray(readonly=True).reshape(-1, 3)).ravel()

    def getDiagonal(self, mat, d) -> None:
        d.getArray()[:] = self.h._diag
