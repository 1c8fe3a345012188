"""Prescribed (kinematic) flows: the particles and the Lagrangian grid move with a given
velocity u(x, t); the momentum equation is not solved.

A scene selects a flow with ``[kinematic] flow = "<name>"`` and gives its parameters in the
same table (:data:`FLOWS`, each with :class:`~flipfem.options.Option` rows, validated and
documented like every other key). The rest of the step is unchanged: P2G, the projection
B = M - G phi, the scene's terms evaluated once along the prescribed motion of the mesh
(frozen-in flux, p dV work, resistivity), G2P of the changes, move and relocate
(:meth:`flipfem.grid.solver.LagrangianStep.prescribe`). What is skipped: the implicit solve and
the hourglass viscosity (a force, and the heat of its work, on a flow that nothing
accelerates).

Time centring (second order): over a step from t^n the vertices move on straight lines,
x_v^{n+1} = x_v + dt u^theta_v, with the midpoint (RK2) velocity

    u^theta_v = u(x_v + dt/2 u(x_v, t^n), t^n + dt/2),

which is the velocity at the vertex's time-centred position: the straight step then follows
the trajectory to O(dt^3) per step (u(x_v, t^n) alone is first order: a rotation by
Omega dt moves the vertex off its circle by Omega^2 dt^2 r / 2 per step). The particles move
with the interpolated u^theta (x_p += dt sum_v S_v u^theta_v, as in every step), and after the
step their velocity is the flow's, u_p = u(x_p, t^{n+1}), so the kinetic-energy and vorticity
columns describe the prescribed flow.

Flows:

``differential_rotation`` (Moffatt 1978, *Magnetic field generation in electrically
conducting fluids*, pp. 65-70): a rotation about the box's vertical centre line whose rate
varies along z,

    u = Omega(r, z) e_z x (x - x_c),   Omega = Omega0 f(z) g(r),
    f = sin(k (z - z0)) ("sine") or cos(k (z - z0)) ("cosine"),  k = 2 pi / L_z,
    g = (1 - r^2 / R^2)^3 for r < R, 0 for r >= R,

x_c the centre of the box's cross-section, r the distance from the centre line, z0 the box's
lower z. The solid-body rotation of the text, u = Omega(z) e_z x r, cannot meet the box's
walls (u . n != 0 on x = const); it is confined to the inscribed cylinder r < R <= min(L_x,
L_y) / 2 by the taper g (twice continuously differentiable at r = R; at r << R it is the solid
rotation at rate Omega0 f(z)), so u = 0 on and near the side walls, which may be walls or
periodic. z must be periodic: the initial field B0 e_z crosses every z = const plane and a
wall there would need B . n = 0.

Exact solution of ideal MHD for B(0) = B0 e_z (initial condition ``axial_field``): with
u_phi = r Omega toroidal and axisymmetric, curl(u x B) = B0 d_z u + t B0 curl(u x d_z u) and
u x d_z u = 0 (both along e_phi), so

    B(x, t) = B0 e_z + B0 t d_z u = B0 e_z + B_phi e_phi,   B_phi = r B0 t d_z Omega
            = r B0 Omega0 t f'(z) g(r),

linear in t for all t; B_z and B_r are unchanged and div B = 0. With omega = curl u = -r
d_z Omega e_r + (2 Omega + r d_r Omega) e_z (poloidal) and J = curl B = B0 t d_z omega:

    J . B = B0^2 t d_z omega_z = B0^2 Omega0 t f'(z) (2 g + r g'(r))
          (d_z u . d_z omega = 0: toroidal . poloidal),
    B . omega = B0 omega_z = B0 Omega0 f(z) (2 g + r g'(r))    (constant in time),
    A = A_0 + B0 t Omega(r, z) (x - x_c)_perp   (d_z u = curl(r Omega e_r)),

A_0 a potential of B0 e_z (e.g. B0 e_z x (x - x_c) / 2, perpendicular to e_z); the
correction is radial, vanishes for r >= R (n x A = 0 on the walls) and is periodic in z.

Integrals: int J . B = 0 (int f' dz = 0 over the period, and int (2 g + r g') r dr =
[r^2 g]_0^R = 0), int B . omega = 0 (Stokes: the circulation at r = R is zero), and the
helicity H = int A . B = B0 t int A_0 . d_z u + B0^2 t^2 int r Omega e_r . d_z u = 0 (the first
is (B0^2 t / 2) int r d_z u_phi dV = 0 over the z period, the second radial . azimuthal): the
local A . B is non-zero (B0^2 t r^2 d_z Omega / 2 in the gauge above) while the helicity stays
zero, as ideal MHD requires (dH/dt = -2 int E . B = 0, E = -u x B). The parallel current is
measured by its rms, which is gauge-invariant and grows linearly:

    rms(J . B) = B0^2 Omega0 |t| k sqrt(6 pi R^2 / (35 L_x L_y))

(<f'^2> = k^2 / 2 over z and int_0^R (2 g + r g')^2 2 pi r dr = 12 pi R^2 / 35).
Gauge: int J . B, rms(J . B), B . omega and B are gauge-free; H changes under A -> A + grad chi
by the boundary term int chi B . n dS, zero for every single-valued chi (B . n = 0 on the
walls, periodic faces cancel); only the non-periodic A_z + c (chi = c z) changes H, by c B0 V:
it is excluded by n x A = 0 on the side walls (and by mean A = 0 in a periodic box), and
H(t) - H(0) does not depend on it at all (int B_z dV is constant).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from flipfem.options import Option


@dataclass(frozen=True)
class Flow:
    """A registered prescribed flow.

    Attributes:
        name: the ``kinematic.flow`` value that selects it.
        help: one line for the docs.
        params: its parameters (keys of ``[kinematic]`` besides ``flow``).
        velocity: ``velocity(params, x, t, ctx)`` -> u, shape (n, d), at points x (n, d); ctx
            is :class:`flipfem.problems.conditions.Context` (the mesh's bounding box).
        dims: mesh dimensions it supports.
        check: optional ``check(params, mesh) -> [(key, problem), ...]`` against the
            ``[mesh]`` section (a dict: dim, kind, size, origin, periodic).
        exact: optional ``exact(params, initial, x, t, ctx)`` -> {"magnetic_field": (n, 3),
            "j_dot_b": (n,), "b_dot_omega": (n,)} for the initial condition ``initial`` (an
            :class:`flipfem.scene.InitialSection`), or None when there is no exact solution
            for that initial state.
    """

    name: str
    help: str
    params: tuple[Option, ...]
    velocity: Callable
    dims: tuple[int, ...] = (3,)
    check: Callable | None = None
    exact: Callable | None = None


FLOWS: dict[str, Flow] = {}


def register(flow: Flow) -> Flow:
    if flow.name in FLOWS:
        raise ValueError(f"flow {flow.name!r} registered twice")
    FLOWS[flow.name] = flow
    return flow


def get(name: str) -> Flow:
    return FLOWS[name]


def midpoint_velocity(flow: Flow, params: Mapping, x: np.ndarray, t: float, dt: float,
                      ctx) -> np.ndarray:
    """u(x + dt/2 u(x, t), t + dt/2): the velocity at the time-centred position, shape (n, d)."""
    u0 = flow.velocity(params, x, t, ctx)
    return flow.velocity(params, x + 0.5 * dt * u0, t + 0.5 * dt, ctx)


# -- differential_rotation --------------------------------------------------------------------
def _rotation_parts(p, x, ctx):
    """(rel, s, f, f', g, r g') of the differential rotation at x (n, 3): rel = x - x_c
    in the x-y plane (z component 0), s = r / R."""
    lo, hi = np.asarray(ctx.lo, float), np.asarray(ctx.hi, float)
    centre = 0.5 * (lo + hi)
    rel = np.array(x, dtype=float, copy=True)
    rel[:, :2] -= centre[:2]
    rel[:, 2] = 0.0
    R = p["radius"]
    s2 = np.minimum(np.sum(rel**2, axis=1) / (R * R), 1.0)
    k = 2.0 * np.pi / (hi[2] - lo[2])
    phase = k * (x[:, 2] - lo[2])
    if p["profile"] == "sine":
        f, fp = np.sin(phase), k * np.cos(phase)
    else:
        f, fp = np.cos(phase), -k * np.sin(phase)
    g = (1.0 - s2) ** 3
    rg = -6.0 * s2 * (1.0 - s2) ** 2          # r g'(r)
    return rel, f, fp, g, rg


def _rotation_velocity(p, x, t, ctx):
    rel, f, _, g, _ = _rotation_parts(p, x, ctx)
    omega = p["omega"] * f * g
    u = np.zeros_like(rel)
    u[:, 0] = -omega * rel[:, 1]
    u[:, 1] = omega * rel[:, 0]
    return u


def _rotation_check(p, mesh):
    out = []
    if mesh.get("dim") != 3:
        out.append(("flow", "differential_rotation needs a 3D mesh"))
        return out
    if mesh.get("kind") != "box":
        out.append(("flow", "differential_rotation needs mesh.kind = 'box' (its axis is the "
                    "box's vertical centre line)"))
        return out
    if not mesh["periodic"][2]:
        out.append(("flow", "differential_rotation needs mesh.periodic along z (the field "
                    "B0 e_z crosses every z plane; a wall there needs B . n = 0)"))
    half = 0.5 * min(mesh["size"][0], mesh["size"][1])
    if p["radius"] > half * (1.0 + 1e-12):
        out.append(("radius", f"{p['radius']:g} exceeds half the box's narrower side "
                    f"({half:g}): the rotation must stay inside the inscribed cylinder"))
    return out


def _rotation_exact(p, initial, x, t, ctx):
    if initial.kind != "axial_field":
        return None
    B0 = initial.params["field"]
    rel, f, fp, g, rg = _rotation_parts(p, x, ctx)
    w0 = p["omega"]
    B = np.zeros_like(rel)
    B[:, 2] = B0
    dz_omega = w0 * fp * g
    B[:, 0] = -B0 * t * dz_omega * rel[:, 1]
    B[:, 1] = B0 * t * dz_omega * rel[:, 0]
    return {"magnetic_field": B,
            "j_dot_b": B0 * B0 * w0 * t * fp * (2.0 * g + rg),
            "b_dot_omega": B0 * w0 * f * (2.0 * g + rg)}


def rotation_jb_rms(p, B0: float, t: float, size) -> float:
    """rms over the box of the exact J . B of ``differential_rotation``:
    B0^2 Omega0 |t| k sqrt(6 pi R^2 / (35 L_x L_y)), k = 2 pi / L_z."""
    k = 2.0 * np.pi / size[2]
    R = p["radius"]
    return B0 * B0 * abs(p["omega"] * t) * k * np.sqrt(6.0 * np.pi * R * R
                                                       / (35.0 * size[0] * size[1]))


register(Flow(
    name="differential_rotation",
    help="rotation about the box's vertical centre line at the rate Omega0 f(z) (1 - r^2/R^2)^3 "
         "(r < R), f = sin or cos of 2 pi z / L_z: with the initial field B0 e_z (initial "
         "axial_field) the exact B_phi = r B0 t d_z Omega (Moffatt 1978); z periodic",
    params=(
        Option("omega", "float", 1.0, "rotation rate Omega0 on the centre line",
               unit="1/time"),
        Option("profile", "str", "sine", "the rate's variation along z: sin or cos of "
               "2 pi (z - z0) / L_z", choices=("sine", "cosine")),
        Option("radius", "float", 0.45, "radius R of the rotating cylinder (u = 0 for r >= "
               "R; at most half the box's narrower side)", unit="length", lo=0.0,
               lo_open=True),
    ),
    velocity=_rotation_velocity,
    dims=(3,),
    check=_rotation_check,
    exact=_rotation_exact,
))


# -- running: what a Simulation holds ----------------------------------------------------------
class Kinematic:
    """A scene's prescribed flow on its mesh: vertex and particle velocities at a time.

    Args:
        scene: the scene (``scene.kinematic.flow`` set).
        lm: its LogicalMesh.
    """

    def __init__(self, scene, lm):
        from flipfem.problems import conditions

        self.scene, self.lm = scene, lm
        self.flow = get(scene.kinematic.flow)
        self.params = scene.kinematic.params
        self.ctx = conditions.context(scene, lm)
        #: coordinates of the local Q1 dofs (owned + ghost), (n_dofs, d)
        self.x_dofs = lm.vertex_coords[lm.dof_logical]
        #: "midpoint" (u^theta at the time-centred position, second order) or "start"
        #: (u(x_v, t^n), first order: kept for benchmarks/bench_kinematic.py's comparison)
        self.centring = "midpoint"

    def velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        return self.flow.velocity(self.params, x, t, self.ctx)

    def vertex_velocity(self, t: float) -> np.ndarray:
        """u(x_v, t) at the local dofs, (n_dofs, d)."""
        return self.velocity(self.x_dofs, t)

    def vertex_midpoint(self, t: float, dt: float) -> np.ndarray:
        """u^theta_v = u(x_v + dt/2 u(x_v, t), t + dt/2) at the local dofs, (n_dofs, d)."""
        if self.centring == "start":
            return self.vertex_velocity(t)
        return midpoint_velocity(self.flow, self.params, self.x_dofs, t, dt, self.ctx)

    def set_particles(self, store, t: float) -> None:
        """u_p = u(x_p, t)."""
        store.velocity = np.ascontiguousarray(self.velocity(store.x, t))

    def exact(self, x: np.ndarray, t: float) -> dict | None:
        """The flow's exact solution at points x for the scene's initial condition, or None."""
        if self.flow.exact is None:
            return None
        return self.flow.exact(self.params, self.scene.initial, x, t, self.ctx)

    @property
    def has_exact(self) -> bool:
        return self.exact(self.x_dofs[:1], 0.0) is not None

    def exact_row(self, B: np.ndarray, t: float) -> dict:
        """The diagnostics columns of a flow with an exact solution (collective):

            field_error = ||B - <B_ex>|| / ||<B_ex> - <B_ex(0)>||   (cell L2 norms),

        <.> the cell average (3^3-point Gauss rule on the trilinear cell), i.e. the error
        relative to the field the flow has made so far; and parallel_current_exact, the rms
        of the exact J . B over the domain (the same rule), beside the measured
        parallel_current_rms of :class:`flipfem.run.diagnostics.FieldDiagnostics`.

        Args:
            B: the grid field of the owned cells, (num_owned, 3).
        """
        from mpi4py import MPI

        xq, wq = cell_quadrature(self.lm.vertex_coords[self.lm.cell_vertices])
        n, q = wq.shape
        pts = xq.reshape(-1, xq.shape[-1])
        now = self.exact(pts, t)
        start = self.exact(pts, 0.0)["magnetic_field"]
        V = wq.sum(axis=1)

        def average(f):
            return np.einsum("cq,cq...->c...", wq, f.reshape(n, q, *f.shape[1:])) \
                / V.reshape(-1, *([1] * (f.ndim - 1)))

        Bex = average(now["magnetic_field"])
        dB = Bex - average(start)
        local = np.array([np.sum(V[:, None] * (B - Bex) ** 2), np.sum(V[:, None] * dB**2),
                          np.sum(wq * now["j_dot_b"].reshape(n, q) ** 2), np.sum(V)])
        g = self.lm.comm.allreduce(local, op=MPI.SUM)
        return {"field_error": float(np.sqrt(g[0] / g[1])) if g[1] > 0 else 0.0,
                "parallel_current_exact": float(np.sqrt(g[2] / g[3]))}


#: the columns of :meth:`Kinematic.exact_row`
EXACT_COLUMNS = ("field_error", "parallel_current_exact")


def cell_quadrature(xc: np.ndarray, order: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre points and weights (``order`` per direction) of multilinear cells
    (quadrilaterals in 2D, trilinear hexahedra in 3D).

    Args:
        xc: the cells' vertices in tensor order (vertex v has logical offset bit a along
            direction a), (n, 2^d, d).

    Returns:
        points (n, order^d, d) and weights (n, order^d): w = prod_a w_a det(dx/dxi), whose
        sum is the cell's volume (exactly, for multilinear cells).
    """
    d = xc.shape[2]
    g, w = np.polynomial.legendre.leggauss(order)
    g, w = 0.5 * (g + 1.0), 0.5 * w
    xi = np.stack(np.meshgrid(*[g] * d, indexing="ij"), axis=-1).reshape(-1, d)
    wxi = np.prod(np.stack(np.meshgrid(*[w] * d, indexing="ij"), axis=-1).reshape(-1, d),
                  axis=1)
    bits = np.array([[(v >> a) & 1 for a in range(d)] for v in range(2**d)], dtype=float)
    # S_v(xi) = prod_a (bit ? xi_a : 1 - xi_a) and its derivatives, (q, 2^d) and (q, 2^d, d)
    f = np.where(bits[None], xi[:, None, :], 1.0 - xi[:, None, :])
    S = np.prod(f, axis=2)
    dS = np.empty(f.shape)
    for a in range(d):
        others = np.prod(np.delete(f, a, axis=2), axis=2)
        dS[:, :, a] = np.where(bits[None, :, a] > 0, 1.0, -1.0) * others
    pts = np.einsum("qv,cvi->cqi", S, xc)
    jac = np.einsum("qva,cvi->cqia", dS, xc)
    return pts, wxi[None] * np.linalg.det(jac)


def cell_average(xc: np.ndarray, f, order: int = 3) -> np.ndarray:
    """The average of f over each multilinear cell by :func:`cell_quadrature`:
    sum_q w_q f(x_q) / sum_q w_q.

    Args:
        xc: the cells' vertices in tensor order, (n, 2^d, d).
        f: values at the points (n, order^d, d) -> (n, order^d).
    """
    pts, w = cell_quadrature(xc, order)
    return np.sum(w * f(pts), axis=1) / np.sum(w, axis=1)
