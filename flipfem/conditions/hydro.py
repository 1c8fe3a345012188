"""Hydrodynamic conditions: uniform gas, the uniform flow of the ringing test, the confined
eddy, and the contact of the particle-number control test."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from flipfem.conditions.base import (
    Context,
    InitialCondition,
    State,
    _density,
    _pressure,
    _velocity,
    position_noise,
    register,
)
from flipfem.options import Option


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
