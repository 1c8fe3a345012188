"""Layer instabilities: Rayleigh-Taylor, Kelvin-Helmholtz (hydro and MHD) and the resistive
tearing of a Harris sheet, each seeded with the fastest linear eigenmode of its profile."""

from __future__ import annotations

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import (
    ConditionError,
    InitialCondition,
    _add_mode,
    _amplitude,
    _density,
    _field,
    _layer,
    _layer_growth,
    _mode,
    _needs_field,
    _pressure,
    _seeding,
    register,
)


# -- rayleigh_taylor ---------------------------------------------------------------------------
def _rt_profile(p, gz):
    rh, rl, delta, p0 = p["density_heavy"], p["density_light"], p["width"], p["pressure"]
    mean, half = 0.5 * (rh + rl), 0.5 * (rh - rl)

    def rho(z):
        return mean + half * np.tanh(z / delta)

    def pressure(z):  # hydrostatic, dp/dz = -rho g, p(0) = p0; ln cosh written stably
        a = np.abs(z / delta)
        lncosh = a + np.log1p(np.exp(-2 * a)) - np.log(2.0)
        return p0 - gz * (mean * z + half * delta * lncosh)

    return rho, pressure


def _rt_layer_profile(p, ctx):
    """(rho, U, B_x, g, p at the top wall, width) of the initialised RT profile."""
    gz = -ctx.physics.gravity[-1]
    rho, pressure = _rt_profile(p, gz)
    half = 0.5 * ctx.size[-1]

    def bx(z):
        return np.full_like(z, p["field"])

    return rho, np.zeros_like, bx, gz, float(pressure(np.array(half))), p["width"]


def _rt_state(p, x, ctx):
    z, k, half = _layer(p, x, ctx)
    g = ctx.physics.gravity
    if g is None or g[-1] >= 0.0 or np.any(np.asarray(g[:-1]) != 0.0):
        raise ConditionError("kind",
                             "rayleigh_taylor needs gravity along -z (the last direction)")
    rho, pressure = _rt_profile(p, -g[-1])
    state = {"density": rho(z), "pressure": pressure(z), "velocity": np.zeros(x.shape)}
    if p["field"] != 0.0:
        state["magnetic_field"] = np.zeros(x.shape)
        state["magnetic_field"][:, 0] = p["field"]
    profile = _rt_layer_profile(p, ctx)
    _add_mode(p, x, z, k, half, state, profile, ctx)
    return state


register(InitialCondition(
    name="rayleigh_taylor",
    help="heavy over light, tanh interface rho = mean + half tanh(z/delta) at the middle of "
         "the box, hydrostatic, one seeded mode along x (validation.md set-up)",
    params=(_density(1.5 + 0.5, "density_heavy", "density far above the interface"),
            _density(1.0, "density_light", "density far below the interface"),
            Option("width", "float", 0.005, "interface half-width delta", unit="length",
                   lo=0.0, lo_open=True),
            _pressure(2.5, help="pressure at the interface"),
            _amplitude(1e-3, "peak v_z of the seeded mode"), _mode(), _seeding(), _field()),
    state=_rt_state,
    needs=frozenset({"gravity"}),
    requires=_needs_field("field"),
    growth=_layer_growth(_rt_layer_profile),
))


# -- kelvin_helmholtz --------------------------------------------------------------------------
def _kh_layer_profile(p, ctx):
    """(rho, U, B_x, g, p at the top wall, width) of the initialised KH profile."""
    V0, a, boost, Bx = p["shear_speed"], p["width"], p["boost"], p["field"]

    def rho(z):
        return np.full_like(z, p["density"])

    def U(z):
        return 0.5 * V0 * np.tanh(z / a) + boost

    def bx(z):
        return np.full_like(z, Bx)

    return rho, U, bx, 0.0, p["pressure"], a


def _kh_state(p, x, ctx):
    z, k, half = _layer(p, x, ctx)
    n, d = x.shape
    V0, a, boost = p["shear_speed"], p["width"], p["boost"]

    def U(z):
        return 0.5 * V0 * np.tanh(z / a) + boost

    u = np.zeros((n, d))
    u[:, 0] = U(z)
    state = {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
             "velocity": u}
    Bx, Bz = p["field"], p["field_normal"]
    if Bx != 0.0 or Bz != 0.0:
        state["magnetic_field"] = np.zeros((n, d))
        state["magnetic_field"][:, 0] = Bx
        state["magnetic_field"][:, -1] = Bz

    if Bz != 0.0 and p["seed"] == "eigenmode":
        raise ConditionError("field_normal",
                             "kelvin_helmholtz: the eigenmode seed needs field_normal = 0")
    profile = _kh_layer_profile(p, ctx)
    _add_mode(p, x, z, k, half, state, profile, ctx)
    return state


register(InitialCondition(
    name="kelvin_helmholtz",
    help="tanh shear layer U = (V0/2) tanh(z/a) + boost along x at the middle of the box, "
         "periodic along the flow, one seeded mode",
    params=(_density(), _pressure(),
            Option("shear_speed", "float", 1.0, "velocity jump V0 across the layer",
                   unit="length/time"),
            Option("width", "float", 0.1, "layer half-width a", unit="length", lo=0.0,
                   lo_open=True),
            Option("boost", "float", 0.0, "uniform velocity added along x (Galilean boost)",
                   unit="length/time"),
            _amplitude(1e-3, "peak v_z of the seeded mode"), _mode(), _seeding(),
            _field(help="uniform field B_x along the flow (needs 'magnetic')"),
            _field("field_normal", "uniform field B_z across the layer (needs 'magnetic'; "
                   "simple seed only)")),
    state=_kh_state,
    requires=_needs_field("field", "field_normal"),
    growth=_layer_growth(_kh_layer_profile),
))


# -- tearing (resistive) ---------------------------------------------------------------------
def _tearing_profile(p, ctx):
    """(rho, U, B_x, g, p at the top wall, width) of the Harris sheet."""
    B0, a = p["field"], p["width"]
    half = 0.5 * ctx.size[-1]

    def rho(z):
        return np.full_like(z, p["density"])

    def U(z):
        return np.zeros_like(z)

    def bx(z):
        return B0 * np.tanh(z / a)

    p_top = 0.5 * B0**2 * (1.0 + p["beta"]) - 0.5 * bx(np.array(half)) ** 2
    return rho, U, bx, 0.0, float(p_top), a


def _tearing_state(p, x, ctx):
    z, k, half = _layer(p, x, ctx)
    n, d = x.shape
    B0, a = p["field"], p["width"]
    B = np.zeros((n, d))
    B[:, 0] = B0 * np.tanh(z / a)
    pressure = 0.5 * B0**2 * (1.0 + p["beta"]) - 0.5 * B[:, 0] ** 2
    state = {"density": np.full(n, p["density"]), "pressure": pressure,
             "velocity": np.zeros((n, d)), "magnetic_field": B}
    _add_mode(p, x, z, k, half, state, _tearing_profile(p, ctx), ctx)
    return state


register(InitialCondition(
    name="tearing",
    help="Harris current sheet B_x = B0 tanh(z/a) at the middle of the box, uniform density, "
         "total-pressure balance p + B^2/2 = (1 + beta) B0^2/2, periodic along x, one seeded "
         "resistive (tearing) eigenmode; S = a B0 / (sqrt(rho) eta)",
    params=(_density(),
            Option("field", "float", 1.0, "asymptotic field B0", unit="sqrt(mu0 energy/length^d)",
                   lo=0.0, lo_open=True),
            Option("width", "float", 1.0, "sheet half-width a", unit="length", lo=0.0,
                   lo_open=True),
            Option("beta", "float", 5.0, "plasma beta 2 p / B0^2 far from the sheet", lo=0.0,
                   lo_open=True),
            _amplitude(1e-4, "peak v_z of the seeded mode"), _mode(), _seeding()),
    state=_tearing_state,
    dims=(2,),
    needs=frozenset({"magnetic"}),
    growth=_layer_growth(_tearing_profile, quantity="field"),
))
