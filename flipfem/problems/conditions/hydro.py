"""Hydrodynamic conditions: uniform gas, the uniform flow of the ringing test, the confined
eddy, the contact of the particle-number control test, the shock tube of the strong-shock
test (with its exact solution, :func:`riemann_exact`), Noh's implosion and Sedov's point blast
(with theirs, :func:`noh_exact` and :func:`sedov_solution`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import (
    Context,
    InitialCondition,
    State,
    _density,
    _pressure,
    _velocity,
    position_noise,
    register,
)


# -- uniform ---------------------------------------------------------------------------------
def _uniform_state(p: Mapping, x: np.ndarray, ctx: Context) -> State:
    n, d = x.shape
    u = np.zeros((n, d)) if p["velocity"] is None else np.tile(np.asarray(p["velocity"]), (n, 1))
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": u}


register(InitialCondition(
    name="uniform",
    help="uniform gas at rest or in uniform motion",
    params=(_density(), _pressure(), _velocity()),
    state=_uniform_state,
))


# -- uniform_flow (the ringing-instability test) ------------------------------------------------
def _uniform_flow_state(p, x, ctx):
    n, d = x.shape
    cs = np.sqrt(ctx.physics.gamma * p["pressure"] / p["density"])
    a, b = np.radians(p["angle"]), np.radians(p["elevation"])
    direction = np.array([np.cos(a) * np.cos(b), np.sin(a) * np.cos(b), np.sin(b)])[:d]
    u = np.tile(p["mach"] * cs * direction, (n, 1))
    if p["noise"] > 0.0:
        u = u + p["noise"] * cs * position_noise(x, d)
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": u}


register(InitialCondition(
    name="uniform_flow",
    help="uniform flow at a Mach number and an oblique angle (the ringing-instability test)",
    params=(_density(), _pressure(),
            Option("mach", "float", 0.01, "flow speed / sound speed", lo=0.0),
            Option("angle", "float", 30.0, "angle of the flow to the x axis", unit="degree"),
            Option("elevation", "float", 0.0, "3D: angle of the flow out of the x-y plane",
                   unit="degree"),
            Option("noise", "float", 0.0, "rms velocity noise per particle and component, "
                   "relative to the sound speed (seeds the ringing instability)", lo=0.0)),
    state=_uniform_flow_state,
))


# -- confined_eddy -----------------------------------------------------------------------------
def _eddy_state(p, x, ctx):
    s = (x - ctx.lo) / ctx.size
    U, rho0 = p["speed"], p["density"]
    px, py = np.pi * s[:, 0], np.pi * s[:, 1]
    u = np.column_stack([U * np.sin(px) * np.cos(py), -U * np.cos(px) * np.sin(py)])
    pres = p["pressure"] + 0.25 * rho0 * U**2 * (np.cos(2 * px) + np.cos(2 * py))
    return {"density": np.full(len(x), rho0), "pressure": pres, "velocity": u}


register(InitialCondition(
    name="confined_eddy",
    help="steady Euler vortex in a closed square box with free-slip walls, "
         "psi = (U/pi) sin(pi x) sin(pi y) (validation.md)",
    params=(_density(), _pressure(100.0, help="mean pressure p0 (sets the Mach number)"),
            Option("speed", "float", 1.0, "peak speed U", unit="length/time", lo=0.0)),
    state=_eddy_state,
    dims=(2,),
))


# -- contact (particle-number control test) ----------------------------------------------------
def _contact_state(p, x, ctx):
    n, d = x.shape
    s = (x[:, 0] - ctx.lo[0]) / ctx.size[0]
    inside = (s >= 0.25) & (s < 0.75)
    rho = np.where(inside, p["density_inside"], p["density"])
    u = np.tile(np.asarray(p["velocity"] or (0.0,) * d, dtype=float), (n, 1))
    return {"density": rho, "pressure": np.full(n, p["pressure"]), "velocity": u}


register(InitialCondition(
    name="contact",
    help="contact discontinuity in pressure balance: a dense slab (the middle half of the box "
         "along x) in uniform motion",
    params=(_density(1.0, help="density outside the slab"),
            _density(10.0, "density_inside", "density of the slab"), _pressure(),
            Option("velocity", "float_list", None, "uniform velocity (default at rest)",
                   unit="length/time", length="dim")),
    state=_contact_state,
))


# -- shock_tube (the strong-shock test) ----------------------------------------------------------
def _shock_tube_state(p, x, ctx):
    n, d = x.shape
    s = (x[:, 0] - ctx.lo[0]) / ctx.size[0]
    left = s < p["position"]
    u = np.zeros((n, d))
    u[:, 0] = np.where(left, p["velocity_left"], p["velocity_right"])
    for i, ax in enumerate("yz"[: d - 1], start=1):
        u[:, i] = np.where(left, p[f"velocity_{ax}_left"], p[f"velocity_{ax}_right"])
    out = {"density": np.where(left, p["density_left"], p["density_right"]),
           "pressure": np.where(left, p["pressure_left"], p["pressure_right"]), "velocity": u}
    if _shock_tube_magnetic(p):
        B = np.zeros((n, d))
        B[:, 0] = p["field_x"]
        for i, ax in enumerate("yz"[: d - 1], start=1):
            B[:, i] = np.where(left, p[f"field_{ax}_left"], p[f"field_{ax}_right"])
        out["magnetic_field"] = B
    return out


_TUBE_FIELDS = ("field_x", "field_y_left", "field_y_right", "field_z_left", "field_z_right")


def _shock_tube_magnetic(p) -> bool:
    return any(p[k] != 0.0 for k in _TUBE_FIELDS)


def _shock_tube_check(p, mesh) -> list[tuple[str, str]]:
    """z components need a 3D mesh. (A field normal to the walls at the tube's ends, or a
    velocity into them, is refused by the scene's check of every condition against its walls:
    :func:`flipfem.scene.boundary_problem`.)"""
    out = []
    if mesh["dim"] == 2:
        out += [(k, "only for 3D meshes (a 2D field has no z component)")
                for k in ("field_z_left", "field_z_right", "velocity_z_left", "velocity_z_right")
                if p[k] != 0.0]
    return out


register(InitialCondition(
    name="shock_tube",
    help="Riemann problem along x: two uniform states meeting at a plane (a shock tube; a "
         "strong driver makes a strong shock; exact solution of the gas dynamics: "
         "flipfem.problems.conditions.hydro.riemann_exact), with transverse velocities and "
         "an MHD field (Brio-Wu, Ryu-Jones) optional",
    params=(_density(1.0, "density_left", "density left of the plane"),
            _pressure(1.0, "pressure_left", "pressure left of the plane"),
            Option("velocity_left", "float", 0.0, "velocity along x left of the plane",
                   unit="length/time"),
            _density(0.125, "density_right", "density right of the plane"),
            _pressure(0.1, "pressure_right", "pressure right of the plane"),
            Option("velocity_right", "float", 0.0, "velocity along x right of the plane",
                   unit="length/time"),
            Option("position", "float", 0.5, "the plane, as a fraction of the box along x",
                   lo=0.0, hi=1.0, lo_open=True, hi_open=True),
            *(Option(f"velocity_{ax}_{side}", "float", 0.0,
                     f"transverse velocity along {ax} {side} of the plane", unit="length/time")
              for ax in "yz" for side in ("left", "right")),
            Option("field_x", "float", 0.0, "the field normal to the plane, the same on both "
                   "sides (div B = 0; needs x periodic)", unit="sqrt(mu0 energy/length^d)"),
            *(Option(f"field_{ax}_{side}", "float", 0.0,
                     f"transverse field along {ax} {side} of the plane",
                     unit="sqrt(mu0 energy/length^d)")
              for ax in "yz" for side in ("left", "right"))),
    state=_shock_tube_state,
    requires=lambda p: {"magnetic"} if _shock_tube_magnetic(p) else set(),
    check=_shock_tube_check,
))


# -- noh (the implosion test of Lagrangian codes) -------------------------------------------------
def _noh_state(p, x, ctx):
    """u = -U (x - c) / |x - c| toward the centre c (the box's lower corner: the quadrant of
    the cylindrical or spherical problem between symmetry walls), uniform rho and a cold p;
    the speed falls linearly to 0 over [R - w, R + w] (R = rest_radius times the box's
    smallest side, w = rest_width times it, a twentieth by default), so that no void opens
    at the outer walls, which the inflow would leave (there is no inflow boundary). Gas that
    is shocked by time t started within r_s + U t of the centre: R - w above it leaves the
    exact solution there intact.

    ``geometry = "planar"``: u = -U e_x toward the wall x = x_min (the same taper in x, R and
    w fractions of the box's x size; the piston problem in the piston's frame), and u = 0 on
    that wall itself, the gas the shock stops at t = 0+ (every particle starts off it). The
    planar scenes taper over the last hundredth of x only and let a void open at x = x_max (a
    taper to rest stretches its gas to a particle column per cell, which the grid step's
    solver did not survive)."""
    n = len(x)
    if p["geometry"] == "planar":
        dist = x[:, 0] - ctx.lo[0]
        side = float(ctx.size[0])
        R, w = p["rest_radius"] * side, p["rest_width"] * side
        u = np.zeros((n, x.shape[1]))
        with np.errstate(over="ignore"):       # a taper of width ~1e-308: a step
            taper = np.clip((R + w - dist) / (2.0 * w), 0.0, 1.0)
        u[:, 0] = np.where(dist > 0.0, -p["speed"] * taper, 0.0)
        return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
                "velocity": u}
    r = x - ctx.lo
    dist = np.linalg.norm(r, axis=1, keepdims=True)
    side = float(np.min(ctx.size))
    R, w = p["rest_radius"] * side, p["rest_width"] * side
    with np.errstate(over="ignore"):
        taper = np.clip((R + w - dist) / (2.0 * w), 0.0, 1.0)
    u = -p["speed"] * taper * r / np.where(dist > 0, dist, 1.0)
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": u}


register(InitialCondition(
    name="noh",
    help="Noh's implosion: cold gas streaming toward the box's lower corner at a uniform "
         "speed (the quadrant (2D) or octant (3D) between the symmetry walls at the corner); "
         "a shock stands up from the centre, with the exact post-shock density "
         "rho ((gamma + 1) / (gamma - 1))^d and speed U (gamma - 1) / 2 (Noh 1987); "
         "planar: toward the wall x = x_min, d = 1 in both",
    params=(_density(1.0), _pressure(1e-6, help="uniform gas pressure (cold: small)"),
            Option("speed", "float", 1.0, "U: the inflow speed toward the centre",
                   unit="length/time", lo=0.0, lo_open=True),
            Option("rest_radius", "float", 0.9, "the gas beyond this radius (a fraction of "
                   "the box's smallest side, planar: of its x size; tapered over "
                   "initial.rest_width) starts at rest", lo=0.1, hi=2.0),
            Option("rest_width", "float", 0.05, "the taper's half width, a fraction of the "
                   "same side (the speed falls linearly to 0 between rest_radius -/+ this)",
                   lo=0.0, lo_open=True, hi=1.0),
            Option("geometry", "str", "radial", "'radial': toward the box's lower corner "
                   "(cylindrical in 2D, spherical in 3D); 'planar': u = -U e_x toward the "
                   "wall x = x_min (Saltzman's piston in the piston's frame)",
                   choices=("radial", "planar"))),
    state=_noh_state,
))


def noh_exact(gamma: float, d: int, t: float, r, density: float = 1.0, speed: float = 1.0):
    """Noh's exact density at radius r and time t (Noh 1987): inside the shock radius
    r_s = U (gamma - 1) t / 2 the shocked gas at rest, rho_0 ((gamma + 1) / (gamma - 1))^d;
    outside it the converging stream, rho_0 (1 + U t / r)^(d - 1). ``d`` = 1 is the planar
    problem (r the distance from the wall: 4 rho_0 behind the shock, rho_0 ahead, gamma 5/3)."""
    r = np.asarray(r, dtype=float)
    rs = speed * (gamma - 1.0) * t / 2.0
    inside = density * ((gamma + 1.0) / (gamma - 1.0)) ** d
    return np.where(r < rs, inside, density * (1.0 + speed * t / np.maximum(r, 1e-300))
                    ** (d - 1))


# -- sedov (the point blast) -----------------------------------------------------------------
def _sedov_volume(r0: float, d: int) -> float:
    """The volume of the ball of radius r0 in the corner's 2^-d share (the quadrant, octant,
    or in 1D the half line)."""
    return {1: r0, 2: np.pi * r0 ** 2 / 4.0, 3: np.pi * r0 ** 3 / 6.0}[d]


def _sedov_state(p, x, ctx):
    """Uniform gas at rest; inside the deposit radius r0 of the box's lower corner (the
    centre of the blast, between symmetry walls) the pressure (gamma - 1) (E / 2^d) / V_0 that
    holds the corner's share of the blast energy E in the share's volume V_0 of the ball."""
    n, d = x.shape
    r0 = p["deposit_radius"] * float(np.min(ctx.size))
    dist = np.linalg.norm(x - ctx.lo, axis=1)
    hot = (ctx.physics.gamma - 1.0) * p["energy"] / 2.0 ** d / _sedov_volume(r0, d)
    return {"density": np.full(n, p["density"]),
            "pressure": np.where(dist < r0, hot, p["pressure"]), "velocity": np.zeros((n, d))}


register(InitialCondition(
    name="sedov",
    help="Sedov's point blast: the energy E in a small ball at the box's lower corner (the "
         "quadrant (2D) or octant (3D) between the symmetry walls there), cold uniform gas "
         "around it; the shock runs out at R = xi_0 (E t^2 / rho)^(1 / (d + 2)) (Sedov 1959; "
         "flipfem.problems.conditions.hydro.sedov_solution)",
    params=(_density(1.0), _pressure(1e-5, help="the ambient gas pressure (cold: small)"),
            Option("energy", "float", 1.0, "E: the blast's energy, of the whole (unmirrored) "
                   "problem; the box's corner holds E / 2^d", unit="energy", lo=0.0,
                   lo_open=True),
            Option("deposit_radius", "float", 0.03, "the ball that holds the energy at t = 0, "
                   "a fraction of the box's smallest side", lo=0.0, hi=0.5, lo_open=True)),
    state=_sedov_state,
))


@dataclass(frozen=True)
class SedovSolution:
    """The self-similar blast of an ideal gas into cold gas at rest (Sedov 1959, Taylor 1950):
    R(t) = xi_0 (E t^2 / rho_0)^(1 / (d + 2)), and behind the shock, at lambda = r / R,
    u = R' f(lambda), rho = rho_0 g(lambda), p = rho_0 R'^2 h(lambda)."""

    gamma: float
    d: int
    xi0: float
    lam: np.ndarray          # decreasing from 1 (the shock) towards 0
    f: np.ndarray
    g: np.ndarray
    h: np.ndarray

    def radius(self, t: float, energy: float = 1.0, density: float = 1.0) -> float:
        return self.xi0 * (energy * t ** 2 / density) ** (1.0 / (self.d + 2))

    def density(self, r, t: float, energy: float = 1.0, density: float = 1.0):
        """rho_0 g(r / R) inside the shock, rho_0 outside it."""
        lam = np.asarray(r, dtype=float) / self.radius(t, energy, density)
        inside = np.interp(lam, self.lam[::-1], self.g[::-1])
        return density * np.where(lam < 1.0, inside, 1.0)


def sedov_solution(gamma: float, d: int) -> SedovSolution:
    """Sedov's solution by integrating its similarity equations (with delta = 2 / (d + 2),
    R R'' / R'^2 = -d / 2 and a = f - lambda)

        a g' + g f'                 = -(d - 1) f g / lambda      (mass)
        a f' + h' / g               = (d / 2) f                  (momentum)
        a (h' / h - gamma g' / g)   = d                          (entropy along paths)

    from the strong-shock values f = h = 2 / (gamma + 1), g = (gamma + 1) / (gamma - 1) at
    lambda = 1 inward to 1e-4; xi_0 from the energy integral
    E = rho_0 R'^2 R^d S_d int_0^1 (g f^2 / 2 + h / (gamma - 1)) lambda^(d-1) d lambda
    (S_d = 2, 2 pi, 4 pi). It gives xi_0 = 1.0328 (gamma 1.4, spherical), 1.1517 (5/3,
    spherical) and 1.0040 (1.4, cylindrical), Sedov's and Kamm & Timmes' (2007) values."""
    from scipy.integrate import solve_ivp

    gm = gamma

    def rhs(lam, y):
        f, g, h = y
        a = f - lam
        A = np.array([[g, a, 0.0], [a, 0.0, 1.0 / g], [0.0, -a * gm / g, a / h]])
        return np.linalg.solve(A, [-(d - 1) * f * g / lam, 0.5 * d * f, d])

    lam = np.linspace(1.0, 1e-4, 4000)
    sol = solve_ivp(rhs, (1.0, 1e-4), [2 / (gm + 1), (gm + 1) / (gm - 1), 2 / (gm + 1)],
                    t_eval=lam, rtol=1e-10, atol=1e-13, method="LSODA")
    f, g, h = sol.y
    integral = -np.trapz((0.5 * g * f ** 2 + h / (gm - 1)) * lam ** (d - 1), lam)
    share = {1: 2.0, 2: 2.0 * np.pi, 3: 4.0 * np.pi}[d]
    xi0 = ((2.0 / (d + 2)) ** 2 * share * integral) ** (-1.0 / (d + 2))
    return SedovSolution(gamma=gamma, d=d, xi0=float(xi0), lam=lam, f=f, g=g, h=h)


def riemann_exact(left, right, gamma: float) -> dict:
    """The exact solution of a 1D Riemann problem of an ideal gas (Toro, ch. 4): Newton on
    f_L(p*) + f_R(p*) + u_R - u_L = 0, with f_K the shock (p* > p_K) or rarefaction branch.

    Args:
        left, right: (density, velocity, pressure) of each state.

    Returns:
        p_star, u_star, and per side the density next to the contact (rho_star_left/right),
        whether the wave is a shock (shock_left/right), and its speed (the shock speed, or for
        a rarefaction its head's): speed_left/right.
    """
    g = gamma

    def f(p, rho, pk):
        c = np.sqrt(g * pk / rho)
        if p > pk:
            a, b = 2.0 / ((g + 1.0) * rho), (g - 1.0) / (g + 1.0) * pk
            q = np.sqrt(a / (p + b))
            return (p - pk) * q, q * (1.0 - 0.5 * (p - pk) / (p + b))
        r = (p / pk) ** ((g - 1.0) / (2.0 * g))
        return (2.0 * c / (g - 1.0) * (r - 1.0),
                (p / pk) ** (-(g + 1.0) / (2.0 * g)) / (rho * c))

    (rl, ul, pl), (rr, ur, pr) = left, right
    p = 0.5 * (pl + pr)
    for _ in range(100):
        fl, dl = f(p, rl, pl)
        fr, dr = f(p, rr, pr)
        step = (fl + fr + ur - ul) / (dl + dr)
        p = max(p - step, 1e-6 * p)
        if abs(step) < 1e-14 * p:
            break
    fl, _ = f(p, rl, pl)
    fr, _ = f(p, rr, pr)
    u = 0.5 * (ul + ur) + 0.5 * (fr - fl)
    out = {"p_star": p, "u_star": u}
    for side, (rho, uk, pk), sign in (("left", left, -1.0), ("right", right, 1.0)):
        c = np.sqrt(g * pk / rho)
        shock = p > pk
        if shock:
            ratio = (p / pk + (g - 1.0) / (g + 1.0)) / ((g - 1.0) / (g + 1.0) * p / pk + 1.0)
            speed = uk + sign * c * np.sqrt((g + 1.0) / (2.0 * g) * p / pk
                                            + (g - 1.0) / (2.0 * g))
        else:
            ratio = (p / pk) ** (1.0 / g)
            speed = uk + sign * c
        out[f"rho_star_{side}"] = rho * ratio
        out[f"shock_{side}"] = bool(shock)
        out[f"speed_{side}"] = float(speed)
    return out


def riemann_sample(left, right, gamma: float, xi) -> dict[str, np.ndarray]:
    """The exact solution of a 1D Riemann problem at the similarity coordinates
    xi = (x - x_0) / t (Toro, ch. 4.5): density, velocity and pressure, each shape of ``xi``.

    Left and right of the contact (u*) the state is the star state of that side, then the
    wave: a shock at its speed, or a rarefaction fan between its head u_K -+ c_K and tail
    u* -+ c*_K, inside which u = 2 / (gamma + 1) (+-c_K + (gamma - 1) / 2 u_K + xi) and
    c = +-(u - xi)."""
    g = gamma
    ex = riemann_exact(left, right, g)
    ps, us = ex["p_star"], ex["u_star"]
    xi = np.asarray(xi, dtype=float)
    rho, u, p = np.empty_like(xi), np.empty_like(xi), np.empty_like(xi)
    for side, (rk, uk, pk), sign in (("left", left, -1.0), ("right", right, 1.0)):
        here = xi < us if sign < 0 else xi >= us
        ck = np.sqrt(g * pk / rk)
        rs = ex[f"rho_star_{side}"]
        x = xi[here]
        if ex[f"shock_{side}"]:
            outside = sign * (x - ex[f"speed_{side}"]) > 0
            r_, u_, p_ = (np.where(outside, rk, rs), np.where(outside, uk, us),
                          np.where(outside, pk, ps))
        else:
            cs = ck * (ps / pk) ** ((g - 1.0) / (2.0 * g))
            head, tail = uk + sign * ck, us + sign * cs
            outside = sign * (x - head) > 0
            inside = ~outside & (sign * (x - tail) > 0)
            uf = 2.0 / (g + 1.0) * (-sign * ck + 0.5 * (g - 1.0) * uk + x)
            cf = np.abs(uf - x)
            rf = rk * (cf / ck) ** (2.0 / (g - 1.0))
            pf = pk * (cf / ck) ** (2.0 * g / (g - 1.0))
            r_ = np.where(outside, rk, np.where(inside, rf, rs))
            u_ = np.where(outside, uk, np.where(inside, uf, us))
            p_ = np.where(outside, pk, np.where(inside, pf, ps))
        rho[here], u[here], p[here] = r_, u_, p_
    return {"density": rho, "velocity": u, "pressure": p}
