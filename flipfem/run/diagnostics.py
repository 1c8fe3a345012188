"""Diagnostics: projected mode amplitudes and growth-rate fits.

The growth-rate protocol of docs/validation.md: a projected amplitude (the k-th Fourier
coefficient of a velocity component along x, mass-weighted over the whole domain), not a
maximum; ln(amplitude) fitted by least squares over a stated window; the fit's residual
reported with the rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from numba import njit


def mode_coefficient(store, k: np.ndarray, component: int,
                     comm: MPI.Comm = MPI.COMM_WORLD) -> complex:
    """a_k = sum_p m_p u_{p,component} exp(-i k . x_p) / sum_p m_p (collective).

    Args:
        k: wavevector, shape (d,).
        component: velocity component projected.
    """
    phase = np.exp(-1j * (store.x @ np.asarray(k, dtype=float)))
    local = np.array([np.sum(store.mass * store.velocity[:, component] * phase),
                      store.mass.sum()], dtype=complex)
    g = np.empty_like(local)
    comm.Allreduce(local, g, op=MPI.SUM)
    return complex(g[0] / g[1].real)


def field_mode_coefficient(store, k: np.ndarray, component: int,
                           comm: MPI.Comm = MPI.COMM_WORLD) -> complex:
    """b_k = sum_p mu_{p,component} exp(-i k . x_p) / sum_p V_p: the k-th Fourier coefficient
    of a magnetic field component (mu_p the particles' moments, V_p their volumes; the masses
    stand in for the volumes when the particles carry none) (collective)."""
    phase = np.exp(-1j * (store.x @ np.asarray(k, dtype=float)))
    vol = store.extra["volume"] if "volume" in store.extra else store.mass
    local = np.array([np.sum(store.extra["moment"][:, component] * phase), vol.sum()],
                     dtype=complex)
    g = np.empty_like(local)
    comm.Allreduce(local, g, op=MPI.SUM)
    return complex(g[0] / g[1].real)


def mode_amplitude(store, growth: dict, comm: MPI.Comm = MPI.COMM_WORLD) -> float:
    """|coefficient| of the mode an initial condition's ``growth()`` names: a velocity
    component (default) or, with ``growth["quantity"] == "field"``, a field component."""
    f = field_mode_coefficient if growth.get("quantity") == "field" else mode_coefficient
    return abs(f(store, growth["k"], growth["component"], comm))


@dataclass(frozen=True)
class GrowthFit:
    """Least-squares fit ln a(t) = ln a0 + rate t over a window."""

    rate: float
    residual: float     # rms deviation of ln a from the line
    t0: float
    t1: float
    points: int


def fit_growth(t: np.ndarray, amplitude: np.ndarray, t0: float, t1: float) -> GrowthFit:
    """Fit the exponential growth rate of ``amplitude`` over t0 <= t <= t1."""
    t = np.asarray(t)
    a = np.abs(np.asarray(amplitude))
    w = (t >= t0) & (t <= t1) & (a > 0)
    if w.sum() < 3:
        raise ValueError(f"fewer than 3 points in the fit window [{t0}, {t1}]")
    A = np.column_stack([np.ones(w.sum()), t[w]])
    coef, *_ = np.linalg.lstsq(A, np.log(a[w]), rcond=None)
    res = np.log(a[w]) - A @ coef
    return GrowthFit(rate=float(coef[1]), residual=float(np.sqrt(np.mean(res**2))),
                     t0=float(t[w][0]), t1=float(t[w][-1]), points=int(w.sum()))


def mode_history(sim, k, component: int, t_end: float, every: int = 1,
                 quantity: str = "velocity"):
    """Advance ``sim`` to ``t_end``, recording |a_k| of a velocity component (or, with
    ``quantity="field"``, |b_k| of a field component) (collective).

    Returns:
        times (m,) and amplitudes (m,) as arrays, the first entry at the current time.
    """
    mode = {"k": k, "component": component, "quantity": quantity}
    times = [sim.t]
    amps = [mode_amplitude(sim.store, mode, sim.comm)]
    while sim.t < t_end * (1 - 1e-12):
        sim.advance(dt_max=t_end - sim.t)
        if sim.step % every == 0:
            times.append(sim.t)
            amps.append(mode_amplitude(sim.store, mode, sim.comm))
    return np.array(times), np.array(amps)


def fluctuation_energy(store, comm: MPI.Comm = MPI.COMM_WORLD) -> float:
    """The kinetic energy of the deviation from the mean flow, 1/2 sum_p m_p |u_p - U|^2 with
    U = sum m_p u_p / sum m_p: the grid-scale energy of the ringing test (collective)."""
    m, u = store.mass, store.velocity
    local = np.concatenate([[m.sum()], m @ u])
    tot = np.empty_like(local)
    comm.Allreduce(local, tot, op=MPI.SUM)
    du = u - tot[1:] / tot[0]
    return comm.allreduce(0.5 * float(np.sum(m[:, None] * du * du)), op=MPI.SUM)


def wave_coefficient(store, k: np.ndarray, direction: np.ndarray,
                     comm: MPI.Comm = MPI.COMM_WORLD) -> complex:
    """a_k = sum_p m_p (u_p . e) exp(-i k . x_p) / sum_p m_p: the k-th Fourier coefficient of
    the velocity along a direction e (collective). A wave u = A e cos(k.x - omega t) has
    a_k = (A/2) |e|^2 exp(-i omega t) (up to a constant phase from the origin).

    Args:
        k: wavevector, shape (d,).
        direction: the velocity direction projected (e.g. the eigenvector), shape (d,).
    """
    phase = np.exp(-1j * (store.x @ np.asarray(k, dtype=float)))
    ue = store.velocity @ np.asarray(direction, dtype=float)
    local = np.array([np.sum(store.mass * ue * phase), store.mass.sum()], dtype=complex)
    g = np.empty_like(local)
    comm.Allreduce(local, g, op=MPI.SUM)
    return complex(g[0] / g[1].real)


@dataclass(frozen=True)
class PhaseFit:
    """Least-squares fits of a complex mode a(t) = a0 exp((rate - i omega) t) over a window:
    arg a (unwrapped) = arg a0 - omega t and ln|a| = ln|a0| + rate t."""

    omega: float        # angular frequency (signed: > 0 when the phase falls)
    rate: float         # growth rate of |a| (< 0: damping)
    phase_residual: float   # rms deviation of arg a from its line (radians)
    t0: float
    t1: float
    points: int


def fit_phase(t: np.ndarray, a: np.ndarray, t0: float | None = None,
              t1: float | None = None) -> PhaseFit:
    """Fit the frequency and the growth rate of a complex mode history over t0 <= t <= t1
    (default: all of it). The phase is unwrapped, so samples must be closer than half a period.
    """
    t = np.asarray(t, dtype=float)
    a = np.asarray(a, dtype=complex)
    t0 = t[0] if t0 is None else t0
    t1 = t[-1] if t1 is None else t1
    w = (t >= t0) & (t <= t1) & (np.abs(a) > 0)
    if w.sum() < 3:
        raise ValueError(f"fewer than 3 points in the fit window [{t0}, {t1}]")
    A = np.column_stack([np.ones(w.sum()), t[w]])
    arg = np.unwrap(np.angle(a[w]))
    cp, *_ = np.linalg.lstsq(A, arg, rcond=None)
    ca, *_ = np.linalg.lstsq(A, np.log(np.abs(a[w])), rcond=None)
    res = arg - A @ cp
    return PhaseFit(omega=float(-cp[1]), rate=float(ca[1]),
                    phase_residual=float(np.sqrt(np.mean(res**2))), t0=float(t[w][0]),
                    t1=float(t[w][-1]), points=int(w.sum()))


class FieldDiagnostics:
    """Current density, vorticity and (3D) the integral of J . B on the fixed mesh, with the
    conjugate curl of :mod:`flipfem.grid.operators` (collective calls).

    J_v = (C B)_v / V_v at the vertices (C B = -sum_c A_cv x B_c, V_v = sum_c V_c / 2^d);
    vorticity omega_c = (1 / V_c) sum_v A_cv x u_v per cell from the lumped grid velocity;
    int J . B = sum_c V_c B_c . (mean of J over the cell's vertices). In 2D J and omega are
    the z components and J . B = 0 identically (B in the plane), so j_dot_b is 3D only; the
    magnetic helicity int A . B is likewise zero in 2D and is not computed. On a 3D mesh (any
    mix of periodic directions and perfectly conducting walls: flipfem has no open boundaries)
    the row also has the helicity H = sum_c V_c B_c . (mean of A over the cell's vertices), A
    the Coulomb-gauge vector potential of :class:`flipfem.field.helicity.Helicity` with n x A = 0 on
    the walls (one CG solve, warm-started from the last one's A). That solve costs nearly a
    step (field_loop_3d at 32^3: 285 iterations, 0.76 CPU-s against 0.93 s a step), the rest
    of the row 3.7 % of one, so a run computes it only on the rows of
    ``output.helicity_every`` (``helicity=False`` in :meth:`row`: NaN on the others). j_dot_b
    keeps the wall vertices' tangential J (the wall's surface current, which the resistive
    E = eta P J does not see; see :meth:`flipfem.field.helicity.Helicity.conducting_j_dot_b`).

    Also in 3D: the rms of the parallel current, parallel_current_rms = sqrt(sum_c V_c
    (B_c . (Pi J)_c)^2 / sum_c V_c) (gauge-free, and non-zero where int J . B vanishes by
    symmetry: the differential rotation of :mod:`flipfem.problems.kinematic`), and the parallel
    vorticity b_dot_omega = int B . omega = sum_c V_c B_c . omega_c.
    """

    def __init__(self, lm):
        from dolfinx import fem

        from flipfem.grid import operators

        self.lm, self.d = lm, lm.dim
        self.nc = operators.curl_components(lm.dim)
        #: messages for the run log (a helicity solve that failed); the run takes them
        self.notes: list[str] = []
        xc = lm.vertex_coords[lm.cell_vertices]
        self.V, self.A = operators.volume_gradients(xc)
        self._j = fem.Function(lm.Q1 if self.nc == 1 else lm.vector_space("Q1", self.nc))
        vv = fem.Function(lm.Q1)
        vv.x.array[:] = np.bincount(lm.cell_dofs.ravel(), weights=np.repeat(self.V / 2**self.d,
                                                                             2**self.d),
                                    minlength=vv.x.array.size)
        self.vertex_volume = lm.complete_vertex_sums(vv, 1).copy()
        n = lm.Q1.dofmap.index_map.size_local
        once = np.zeros(vv.x.array.size, bool)
        once[:n] = True
        if lm.periodic_fold.active:
            once[lm.periodic_fold.slaves] = False
        self._once = once
        self._m = fem.Function(lm.Q1)
        self._mom = fem.Function(lm.vector_space("Q1"))
        self.helicity = None
        # (B, A) of the last row: its vector potential (None: not computed, or the solve
        # failed), which potential_dot gives again for the same B instead of a second solve
        self._last = None
        if has_helicity(lm):
            from flipfem.field.helicity import Helicity

            self.helicity = Helicity(lm)

    def current(self, B: np.ndarray) -> np.ndarray:
        """J at every local vertex (owned + ghost), shape (n_dofs, 1 in 2D / 3 in 3D)."""
        from flipfem.grid import operators

        j = self._j.x.array.reshape(-1, self.nc)
        j[:] = 0.0
        operators.vertex_curl(self.A, B, self.lm.cell_dofs, j)
        self.lm.complete_vertex_sums(self._j, self.nc)
        return j / self.vertex_volume[:, None]

    def row(self, store, B: np.ndarray, helicity: bool = True) -> dict:
        """current_max, current_rms, vorticity_rms (and in 3D j_dot_b, parallel_current_rms,
        b_dot_omega, helicity) for the diagnostics; ``helicity=False``: the helicity (the
        row's one global solve) is NaN, not computed."""
        from flipfem.grid import operators
        from flipfem.particles import transfer

        comm = self.lm.comm
        J = self.current(B)
        j2 = np.sum(J**2, axis=1)
        jmax = comm.allreduce(float(j2[self._once].max()) if self._once.any() else 0.0,
                              op=MPI.MAX)
        sums = np.array([np.sum((self.vertex_volume * j2)[self._once]),
                         np.sum(self.vertex_volume[self._once])])
        transfer.lumped_mass(self.lm, store, self._m)
        transfer.p2g_vertex(self.lm, store, store.mass[:, None] * store.velocity, self._mom)
        mv = self._m.x.array
        u = self._mom.x.array.reshape(-1, self.d) / np.where(mv > 0, mv, 1.0)[:, None]
        if self.d == 2:
            uc = u[self.lm.cell_dofs]
            w = np.einsum("cv,cv->c", self.A[:, :, 0], uc[:, :, 1]) - np.einsum(
                "cv,cv->c", self.A[:, :, 1], uc[:, :, 0])
            w2 = w**2 / self.V**2
        else:
            # |omega_c|^2, B_c . (Pi J)_c, B_c . omega_c in one compiled pass
            cell = np.empty((self.V.size, 3))
            _cell_terms3(self.A, self.V, B, J, u, self.lm.cell_dofs, cell)
            w2 = cell[:, 0]
        local = np.concatenate([sums, [np.sum(self.V * w2), np.sum(self.V)]])
        if self.d == 3:
            jb = operators.cell_vertex_dot(self.V, B, J, self.lm.cell_dofs)
            local = np.concatenate([local, [jb, np.sum(self.V * cell[:, 1]**2),
                                            np.sum(self.V * cell[:, 2])]])
        g = np.empty_like(local)
        comm.Allreduce(local, g, op=MPI.SUM)
        out = {"current_max": np.sqrt(jmax), "current_rms": np.sqrt(g[0] / g[1]),
               "vorticity_rms": np.sqrt(g[2] / g[3])}
        if self.d == 3:
            out["j_dot_b"] = g[4]
            out["parallel_current_rms"] = np.sqrt(g[5] / g[3])
            out["b_dot_omega"] = g[6]
        if self.helicity is not None:
            self._last = None
            a = self.potential_dot(B, "potential") if helicity else None
            self._last = (B, a)
            out["helicity"] = (self.helicity.cell_dot(B, a) if a is not None
                               else float("nan"))
        return out

    def potential_dot(self, B: np.ndarray, weights) -> float:
        """int A . B (``weights`` None) or the vector potential A itself (``weights`` =
        "potential"); NaN (or None) with a note for the run log when the CG solve for A fails:
        the helicity is a diagnostic and does not stop the run (collective: the KSP's verdict
        is global). For the B of the last :meth:`row` the row's A is given again (None where
        that row did not compute it: ``helicity=False``, or a failed solve), not solved for."""
        last = self._last
        if last is not None and last[0] is B:
            a = last[1]
            if weights == "potential":
                return a
            return self.helicity.cell_dot(B, a) if a is not None else float("nan")
        try:
            if weights == "potential":
                return self.helicity.vector_potential(B)
            return self.helicity.helicity(B)
        except RuntimeError as e:
            self.notes.append(f"warning: helicity diagnostic skipped ({e}); the run goes on")
            return None if weights == "potential" else float("nan")

    def destroy(self) -> None:
        if self.helicity is not None:
            self.helicity.destroy()


@njit(cache=True)
def _cell_terms3(A, V, B, J, u, cell_dofs, out):
    # out[c] = |omega_c|^2, B_c . (Pi J)_c, B_c . omega_c with omega_c = sum_v A_cv x u_v / V_c
    # and Pi J the mean of J over the cell's vertices
    n, nv, _ = A.shape
    for c in range(n):
        w0 = w1 = w2 = j0 = j1 = j2 = 0.0
        for v in range(nv):
            dof = cell_dofs[c, v]
            g0, g1, g2 = A[c, v, 0], A[c, v, 1], A[c, v, 2]
            w0 += g1 * u[dof, 2] - g2 * u[dof, 1]
            w1 += g2 * u[dof, 0] - g0 * u[dof, 2]
            w2 += g0 * u[dof, 1] - g1 * u[dof, 0]
            j0 += J[dof, 0]
            j1 += J[dof, 1]
            j2 += J[dof, 2]
        w0 /= V[c]
        w1 /= V[c]
        w2 /= V[c]
        out[c, 0] = w0 * w0 + w1 * w1 + w2 * w2
        out[c, 1] = (B[c, 0] * j0 + B[c, 1] * j1 + B[c, 2] * j2) / nv
        out[c, 2] = B[c, 0] * w0 + B[c, 1] * w1 + B[c, 2] * w2


FIELD_COLUMNS = ("current_max", "current_rms", "vorticity_rms", "j_dot_b",
                 "parallel_current_rms", "b_dot_omega")


def helicity_due(step: int, every: int, rows_every: int = 1) -> bool:
    """Whether the diagnostics row of ``step`` has the helicity (``output.helicity_every`` =
    ``every``, rows every ``rows_every`` steps): the first row of every ``every`` steps, so
    one row in each window [k every, (k + 1) every) where rows are denser, every row where
    they are sparser (a function of the step: a restart continues the cadence)."""
    return step % every < rows_every


def has_helicity(lm) -> bool:
    """Whether the field diagnostics of ``lm`` include the helicity: 3D (periodic directions
    and perfectly conducting walls, where n x A = 0; :mod:`flipfem.field.helicity`)."""
    return lm.dim == 3


def field_columns(lm, resistive: bool = False) -> tuple[str, ...]:
    """The diagnostics.csv columns of :meth:`FieldDiagnostics.row` on ``lm``: j_dot_b in 3D,
    helicity on 3D meshes, and with resistivity helicity_resistive: the resistive change of
    the helicity since t = 0, sum over the steps of -2 dt int E . B
    (:class:`flipfem.grid.physics.resistive.Resistive`), so that helicity(t) - helicity(0) -
    helicity_resistive(t) is the change from everything else (the ideal step, the transfers);
    and parallel_current_rms, b_dot_omega in 3D."""
    cols = FIELD_COLUMNS[: 3 if lm.dim == 2 else 6]
    if not has_helicity(lm):
        return cols
    return cols + (("helicity", "helicity_resistive") if resistive else ("helicity",))
