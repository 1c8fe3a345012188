"""A magnetopause-like shear layer in 3D: Kelvin-Helmholtz vortices whose axis is parallel to
the magnetic field, driven most strongly at the equator and not at all at the poles
(differential rotation of magnetic flux tubes).

Geometry (box mesh, x periodic along the flow, y across the layer between perfectly conducting
walls, z along the field, "latitude" zeta = z - z_eq measured from the box's middle):

    u = U(y, zeta) e_x,   U = (V0 / 2) tanh(y' / a) f(zeta) + boost,   y' = y - y_mid,
    B = B0 e_z,           rho, p uniform,
    f(zeta) = cos^2(pi zeta / L_z)   (1 at the equator zeta = 0, 0 at the poles zeta = +-L_z/2)

("latitude_profile = uniform": f = 1, the z-independent layer). The poles are the periodic
seam of z: flipfem's perfectly conducting walls carry no normal field (the projection's
D B = 0 at a wall vertex is B . n = 0), so a field B0 e_z cannot thread walls at the poles, and
z is periodic; the field lines there are held by the plasma at rest (f = 0), not by a
conducting ionosphere.

What is and is not an equilibrium: rho (u . grad) u = 0, grad p = 0 and J x B = 0, so the
momentum is in equilibrium; the induction equation is not, for the latitude profile:
dB/dt = curl(u x B) = B0 dU/dz e_x, the flux tubes are sheared (wound up) by the differential
flow, and the field's tension returns the flow as a torsional Alfven oscillation,
U(y, zeta, t) = (V0 / 2) tanh(y' / a) [1 + cos(2 pi zeta / L_z) cos(omega_A t)] / 2 + boost,
omega_A = 2 pi v_A / L_z, v_A = B0 / sqrt(rho) (ideal linear theory of the background). The
equatorial shear is the 2D layer's only for omega_A t << 1: a box long in z (or a weak field)
keeps it over the growth of the instability. With f = 1 the layer is an exact (ideal)
equilibrium.

Seed: the fastest eigenmode of the equatorial profile (z-independent, k along x, B0
perpendicular to the plane of the motion). For perturbations independent of z the field acts
only through its pressure: the linearised b_z obeys (d/dt + i k U) b_z = -B0 div v and the
total pressure P = p_1 + B0 b_z obeys (d/dt + i k U) P = -(gamma p + B0^2) div v, so the mode
is the hydrodynamic one of a gas with gamma p_eff = gamma p + B0^2 (:mod:`flipfem.theory.linmhd`,
B_x = 0, p_top = p + B0^2 / gamma), with p_1 = gamma p P / (gamma p + B0^2) and
b_z = B0 P / (gamma p + B0^2). By default the seed is the same at every latitude (z
independent, so the seeded b_z is solenoidal): how the amplitude comes to fall toward the
poles is left to the dynamics. ``envelope = "drive"`` multiplies the seeded velocity by
f(zeta) instead.

Local linear theory: the growth rate at latitude zeta is the eigenvalue of the same layer with
V0 f(zeta) (:func:`local_rate`); the run compares the growth of the mode coefficient of each
latitude band with it (:mod:`flipfem.run.latitude`).
"""

from __future__ import annotations

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import (
    InitialCondition,
    _amplitude,
    _density,
    _fastest_mode,
    _mode,
    _pressure,
    _seeding,
    _simple_mode,
    growing,
    register,
)

#: the axes: flow (periodic), across the layer (walls), along the field (periodic)
FLOW, ACROSS, ALONG = 0, 1, 2


def drive(p, zeta, Lz) -> np.ndarray:
    """f(zeta): 1 at the equator, 0 at the poles zeta = +-Lz/2 (cos^2(pi zeta / Lz)), or 1."""
    if p["latitude_profile"] == "uniform":
        return np.ones_like(zeta)
    return np.cos(np.pi * zeta / Lz) ** 2


def _coordinates(p, x, ctx):
    """(y' across the layer, zeta latitude, k of the x mode, half-width of the box in y)."""
    mid = 0.5 * (ctx.lo + ctx.hi)
    k = 2.0 * np.pi * p["mode"] / ctx.size[FLOW]
    return x[:, ACROSS] - mid[ACROSS], x[:, ALONG] - mid[ALONG], k, 0.5 * ctx.size[ACROSS]


def effective_pressure(p, gamma) -> float:
    """p_eff with gamma p_eff = gamma p + B0^2: the z-independent layer's fast-mode stiffness."""
    return p["pressure"] + p["field"] ** 2 / gamma


def layer_profile(p, ctx, scale: float = 1.0):
    """(rho, U, B_x, g, p_top, width) of the equatorial layer with the shear scaled by
    ``scale`` (= f(zeta) for the local theory at latitude zeta), for
    :func:`flipfem.problems.conditions.base._fastest_mode`."""
    V0, a, boost = scale * p["shear_speed"], p["width"], p["boost"]

    def rho(y):
        return np.full_like(y, p["density"])

    def U(y):
        return 0.5 * V0 * np.tanh(y / a) + boost

    return rho, U, np.zeros_like, 0.0, effective_pressure(p, ctx.physics.gamma), a


def _key(p, ctx, scale):
    return ("magnetopause", tuple(sorted(p.items())), tuple(ctx.lo), tuple(ctx.hi),
            ctx.physics.gamma, float(scale))


def equatorial_mode(p, ctx, scale: float = 1.0):
    """The fastest eigenmode (:class:`flipfem.theory.eigenmode.Eigenmode`) of the layer with V0
    scale (walls at the box's y ends), cached."""
    k = 2.0 * np.pi * p["mode"] / ctx.size[FLOW]
    return _fastest_mode(k, 0.5 * ctx.size[ACROSS], layer_profile(p, ctx, scale), ctx,
                         _key(p, ctx, scale))


def local_rate(p, ctx, zeta) -> np.ndarray:
    """Local linear theory: max(Re sigma, 0) of the layer with shear V0 f(zeta), per latitude
    zeta (m,) (one eigenvalue problem per distinct f)."""
    f = drive(p, np.asarray(zeta, float), ctx.size[ALONG])
    out = np.zeros_like(f)
    for i, s in enumerate(f):
        if s > 1e-3:
            out[i] = max(equatorial_mode(p, ctx, round(float(s), 12)).sigma.real, 0.0)
    return out


def _state(p, x, ctx):
    y, zeta, k, half = _coordinates(p, x, ctx)
    n = len(x)
    gamma, B0, rho0, p0 = ctx.physics.gamma, p["field"], p["density"], p["pressure"]
    f = drive(p, zeta, ctx.size[ALONG])
    u = np.zeros((n, 3))
    u[:, FLOW] = 0.5 * p["shear_speed"] * np.tanh(y / p["width"]) * f + p["boost"]
    B = np.zeros((n, 3))
    B[:, ALONG] = B0
    state = {"density": np.full(n, rho0), "pressure": np.full(n, p0), "velocity": u,
             "magnetic_field": B}
    env = f if p["envelope"] == "drive" else 1.0
    A, xs = p["amplitude"], x[:, FLOW]
    mode = equatorial_mode(p, ctx) if p["seed"] == "eigenmode" else None
    if mode is None or not growing(mode):
        vx, vy = _simple_mode(A, k, x, y, half)      # v_y = 0 on the walls at y ends
        u[:, FLOW] += env * vx
        u[:, ACROSS] += env * vy
        return state
    u[:, FLOW] += env * mode.perturbation("vx", xs, y, A)
    u[:, ACROSS] += env * mode.perturbation("vz", xs, y, A)
    P = mode.perturbation("p", xs, y, A)          # the total pressure p_1 + B0 b_z
    stiff = gamma * p0 + B0**2
    state["density"] = state["density"] + mode.perturbation("rho", xs, y, A)
    state["pressure"] = state["pressure"] + gamma * p0 / stiff * P
    B[:, ALONG] += B0 / stiff * P
    return state


def _potential(p, x, ctx):
    """A = (-B0 y', Re[b_z hat(y') e^{ikx} / (i k)], 0), curl A = (0, 0, B0 + b_z): single
    valued (periodic in x; y has walls). Only for the z-independent eigenmode seed."""
    y, _, k, _ = _coordinates(p, x, ctx)
    A = np.zeros((len(x), 3))
    A[:, FLOW] = -p["field"] * y
    if p["seed"] == "eigenmode":
        mode = equatorial_mode(p, ctx)
        if growing(mode):
            gamma, p0, B0 = ctx.physics.gamma, p["pressure"], p["field"]
            bz = B0 / (gamma * p0 + B0**2) * mode.field("p", y) * p["amplitude"]
            A[:, ACROSS] = np.real(bz / (1j * k) * np.exp(1j * k * x[:, FLOW]))
    return A


def _growth(p, ctx):
    """The whole box's v_y coefficient at k e_x against the equatorial eigenvalue (the
    latitude-resolved comparison is :mod:`flipfem.run.latitude`'s)."""
    k = np.zeros(3)
    k[FLOW] = 2.0 * np.pi * p["mode"] / ctx.size[FLOW]
    rate = equatorial_mode(p, ctx).sigma.real if p["seed"] == "eigenmode" else \
        local_rate(p, ctx, np.zeros(1))[0]
    return {"k": k, "component": ACROSS, "quantity": "velocity", "rate": max(rate, 0.0),
            "reference": "the equatorial layer's eigenvalue (the box's mode averages every "
                         "latitude)"}


def _check(p, mesh) -> list[tuple[str, str]]:
    """x periodic (along the flow), y walls (across the layer), z periodic (along B; the
    poles are its seam: a wall would carry no normal field); at least 2 cells per direction."""
    want = (True, False, True)
    if mesh["dim"] != 3:
        return [("kind", "is a 3D scene")]
    if tuple(mesh["periodic"]) != want:
        return [("kind", "needs mesh.periodic = [true, false, true]: periodic along the flow "
                 "(x) and along the field (z, the poles are the seam; a conducting wall carries "
                 "no normal field), conducting walls across the layer (y)")]
    if mesh.get("cells") is not None and min(mesh["cells"]) < 2:
        return [("kind", "needs mesh.cells of at least 2 in every direction (the run draws "
                 "the latitude analysis's slices across each pair of directions)")]
    if p["envelope"] == "drive" and p["latitude_profile"] == "uniform":
        return [("envelope", "'drive' with latitude_profile = 'uniform' is the same as "
                 "'uniform'; say envelope = 'uniform'")]
    return []


register(InitialCondition(
    name="magnetopause",
    help="3D shear layer U = (V0/2) tanh(y/a) f(z) e_x + boost across a uniform field B0 e_z "
         "(vortex axis along B), drive f = cos^2(pi zeta/L_z) largest at the equator, zero at "
         "the poles (the periodic z seam); x periodic, walls across the layer; seeded with the "
         "fastest eigenmode of the equatorial layer; momentum in equilibrium, induction not "
         "(dB_x/dt = B0 dU/dz: the flux tubes are wound up, a torsional Alfven oscillation of "
         "frequency 2 pi v_A/L_z; exact equilibrium for latitude_profile = uniform)",
    params=(_density(), _pressure(2.4),
            Option("shear_speed", "float", 1.0, "velocity jump V0 across the layer at the "
                   "equator", unit="length/time"),
            Option("width", "float", 0.1, "layer half-width a", unit="length", lo=0.0,
                   lo_open=True),
            Option("boost", "float", 0.0, "uniform velocity added along x (Galilean boost)",
                   unit="length/time"),
            Option("field", "float", 0.2, "uniform field B0 along z (the vortex axis)",
                   unit="sqrt(mu0 energy/length^d)", lo=0.0, lo_open=True),
            Option("latitude_profile", "str", "cos2", "drive f(zeta): cos^2(pi zeta / L_z) "
                   "(1 at the equator, 0 at the poles) or uniform (f = 1, the 2D layer in 3D)",
                   choices=("cos2", "uniform")),
            Option("envelope", "str", "uniform", "latitude shape of the seeded perturbation: "
                   "the same at every latitude, or times the drive f(zeta)",
                   choices=("uniform", "drive")),
            _amplitude(1e-3, "peak v_y of the seeded mode"), _mode(), _seeding()),
    state=_state,
    dims=(3,),
    needs=frozenset({"magnetic"}),
    growth=_growth,
    check=_check,
    potential=_potential,
))
