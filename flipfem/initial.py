"""Registry of initial conditions (one "problem generator" per scene, as in Athena++).

A scene's ``[initial]`` table names one registered condition with ``kind`` and gives its
parameters; each condition declares its parameters as :class:`~flipfem.options.Option` rows, so
they are validated, documented and overridable like every other scene key.

A condition maps points to the fluid state there:

    state(params, x, ctx) -> {"density": (n,), "pressure": (n,), "velocity": (n, d), ...}

``ctx`` (:class:`Context`) gives the scene's physics section (gamma, gravity) and the mesh's
bounding box, so that mode numbers and profile centres can be stated relative to the domain.

Magnetic conditions return ``"magnetic_field"`` (n, d); those that can also give a vector
potential (``potential``) let the moments start exactly solenoidal
(:meth:`flipfem.flip.Transfer.moments_from_potential`). Particle seeding turns densities into
particle masses and fields into moments.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from flipfem.options import Option

State = dict[str, np.ndarray]


def context(scene, lm) -> Context:
    """The context of a scene on its mesh (the bounding box of all vertices)."""
    X = lm.vertex_coords
    return Context(physics=scene.physics, lo=X.min(axis=0), hi=X.max(axis=0))


@dataclass(frozen=True)
class Context:
    """What a condition may know besides its parameters.

    Attributes:
        physics: the scene's ``[physics]`` section (gamma, gravity, ...).
        lo, hi: corners of the mesh's bounding box, shape (d,).
    """

    physics: object
    lo: np.ndarray
    hi: np.ndarray

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo


@dataclass(frozen=True)
class InitialCondition:
    """A registered initial condition.

    Attributes:
        name: the ``initial.kind`` value that selects it.
        help: one line for ``flipfem scenes`` and the docs.
        params: its parameters (keys of ``[initial]`` besides ``kind``).
        state: ``state(params, x, ctx)`` with ``x`` of shape (n, d) returning the fields.
        dims: mesh dimensions it supports.
        needs: physics terms the condition requires (e.g. ``{"magnetic"}``).
        requires: optional ``requires(params) -> set of terms`` for needs that depend on the
            parameters (a field strength > 0 needs ``magnetic``).
        growth: optional ``growth(params, ctx) -> {"k": (d,), "component": int, "rate": float,
            "quantity": "velocity" | "field"}`` (quantity optional, default velocity):
            the seeded mode's wavevector, the velocity component to project and the linear
            growth rate of the initialised profile (runs record and plot the mode).
        check: optional ``check(params, mesh) -> [(key, problem), ...]``: scene-level checks
            of the parameters against the ``[mesh]`` section (a dict with ``dim``, ``kind``,
            ``size``, ``periodic``); :func:`flipfem.scene.load` reports the first problem.
        potential: optional ``potential(params, x, ctx)``: a vector potential of the
            condition's field, B = curl A, at points x: A_z (n,) in 2D, A (n, 3) in 3D. It
            must be single-valued on the mesh (periodic along periodic directions). With it
            the particles' moments can be set so that their deposit is the discrete curl of
            the vertex A (``particles.moments``), exactly solenoidal.
    """

    name: str
    help: str
    params: tuple[Option, ...]
    state: Callable[[Mapping, np.ndarray], State]
    dims: tuple[int, ...] = (2, 3)
    needs: frozenset[str] = field(default_factory=frozenset)
    requires: Callable[[Mapping], set] | None = None
    growth: Callable[[Mapping, Context], dict] | None = None
    check: Callable[[Mapping, Mapping], list] | None = None
    potential: Callable[[Mapping, np.ndarray, Context], np.ndarray] | None = None

    def terms_needed(self, params: Mapping) -> set:
        return set(self.needs) | (self.requires(params) if self.requires else set())


INITIAL_CONDITIONS: dict[str, InitialCondition] = {}


def register(ic: InitialCondition) -> InitialCondition:
    """Add ``ic`` to the registry (names are unique)."""
    if ic.name in INITIAL_CONDITIONS:
        raise ValueError(f"initial condition {ic.name!r} registered twice")
    INITIAL_CONDITIONS[ic.name] = ic
    return ic


def inadmissible(state: Mapping, x: np.ndarray, gamma: float) -> str | None:
    """Why a condition's state at points x cannot start a run, or None: the density rho and
    the pressure p (so the specific internal energy e = p / ((gamma - 1) rho)) must be finite
    and positive everywhere.

    Args:
        state: ``state(params, x, ctx)`` of the condition at x (n, d).
    """
    rho = np.asarray(state["density"], dtype=float) * np.ones(len(x))
    p = np.asarray(state["pressure"], dtype=float) * np.ones(len(x))
    e = p / ((gamma - 1.0) * np.where(rho != 0, rho, 1.0))
    for name, v in (("density", rho), ("pressure", p), ("internal energy", e)):
        bad = ~(np.isfinite(v) & (v > 0))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            where = "(" + ", ".join(f"{c:.4g}" for c in x[i]) + ")"
            return (f"the {name} is not positive at {bad.sum()} of {len(x)} points checked, "
                    f"e.g. {v[i]:.4g} at x = {where}")
    return None


def check_box_state(scene, max_points: int = 64) -> str | None:
    """:func:`inadmissible` on a cell-centred lattice of up to ``max_points`` points per
    direction of a box scene (before any mesh exists: ``flipfem check`` and the run's
    preflight); None for gmsh meshes (checked on the seeded particles instead)."""
    m = scene.mesh
    if m.kind != "box":
        return None
    lo = np.asarray(m.origin, float)
    hi = lo + np.asarray(m.size, float)
    n = [min(c * p, max_points) for c, p in zip(m.cells, scene.particles.per_cell, strict=True)]
    axes = [lo[a] + (np.arange(k) + 0.5) / k * (hi[a] - lo[a]) for a, k in enumerate(n)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(n))
    ctx = Context(physics=scene.physics, lo=lo, hi=hi)
    state = get(scene.initial.kind).state(scene.initial.params, x, ctx)
    return inadmissible(state, x, scene.physics.gamma)


def get(name: str) -> InitialCondition:
    try:
        return INITIAL_CONDITIONS[name]
    except KeyError:
        raise ValueError(f"unknown initial condition {name!r}; registered: "
                         + ", ".join(sorted(INITIAL_CONDITIONS))) from None


# -- shared parameter rows ------------------------------------------------------------------
def _density(default=1.0, key="density", help="uniform mass density"):
    return Option(key, "float", default, help, unit="mass/length^d", lo=0.0, lo_open=True)


def _pressure(default=1.0, key="pressure", help="uniform gas pressure"):
    return Option(key, "float", default, help, unit="energy/length^d", lo=0.0, lo_open=True)


def _velocity():
    return Option("velocity", "float_list", None,
                  "uniform velocity (default: at rest)", unit="length/time", length="dim")


def _amplitude(default, help):
    return Option("amplitude", "float", default, help, lo=0.0)


def _mode(help="number of wavelengths along x in the box"):
    return Option("mode", "int", 1, help, lo=1)


def _seeding():
    return Option("seed", "str", "eigenmode", "perturbation: the fastest linear eigenmode of the "
                  "initialised profile (flipfem.linmhd; walls at the box ends; the simple mode "
                  "if the profile is stable), or a simple divergence-free velocity mode",
                  choices=("eigenmode", "simple"))


def _field(key="field", help="uniform magnetic field B_x along the layer (needs 'magnetic')"):
    return Option(key, "float", 0.0, help, unit="sqrt(mu0 energy/length^d)")


def _needs_field(*keys):
    def requires(p):
        return {"magnetic"} if any(p[k] != 0.0 for k in keys) else set()
    return requires


def _energy(p, rho, gamma):
    return p / ((gamma - 1.0) * rho)


def _layer(p, x, ctx):
    """Height above the layer (at the middle of the box's last direction), the x mode's k and
    the box half-height."""
    z0 = 0.5 * (ctx.lo[-1] + ctx.hi[-1])
    k = 2.0 * np.pi * p["mode"] / ctx.size[0]
    return x[:, -1] - z0, k, 0.5 * ctx.size[-1]


def _simple_mode(amplitude, k, x, z):
    """A divergence-free mode localised at the layer (the potential-flow shape of a sharp
    interface): v_z = A cos(k x) e^{-k|z|}, v_x = A sign(z) sin(k x) e^{-k|z|}."""
    decay = amplitude * np.exp(-k * np.abs(z))
    kx = k * x[:, 0]
    return np.sign(z) * np.sin(kx) * decay, np.cos(kx) * decay


def _add_mode(p, x, z, k, half, state, profile, ctx):
    """Add the seeded perturbation to ``state`` (density, pressure, velocity) in place."""
    u = state["velocity"]
    if p["seed"] == "simple":
        vx, vz = _simple_mode(p["amplitude"], k, x, z)
        u[:, 0] += vx
        u[:, -1] += vz
        return
    mode = _fastest_mode(k, half, profile, ctx, _mode_key(p, ctx))
    if not (np.isfinite(mode.scale) and mode.sigma.real > 0):
        # a stable profile has no growing mode to seed: perturb with the simple shape
        vx, vz = _simple_mode(p["amplitude"], k, x, z)
        u[:, 0] += vx
        u[:, -1] += vz
        return
    xs = x[:, 0]
    A = p["amplitude"]
    u[:, 0] += mode.perturbation("vx", xs, z, A)
    u[:, -1] += mode.perturbation("vz", xs, z, A)
    state["density"] = state["density"] + mode.perturbation("rho", xs, z, A)
    state["pressure"] = state["pressure"] + mode.perturbation("p", xs, z, A)
    if "magnetic_field" in state:
        b = state["magnetic_field"]
        b[:, 0] += mode.perturbation("bx", xs, z, A)
        b[:, -1] += mode.perturbation("bz", xs, z, A)


_MODES: dict = {}


def _fastest_mode(k, half, profile, ctx, key=None):
    """The fastest eigenmode of a profile (cached per ``key``: a run seeds and plots it)."""
    from flipfem import eigenmode

    if key is not None and key in _MODES:
        return _MODES[key]
    rho, U, Bx, g, p_top, width = profile
    eta = _eta(ctx)
    if eta > 0.0:   # the resistive layer, ~ a S^(-1/3) thin, needs a finer collocation:
        # N = 120 (map 4) gives the tearing rate to 6 digits up to S = a / eta = 1e3 (and
        # 1e4 with walls at 7.5 a, but -2.8 % with walls at 15 a); N = 200 (map 5) to 1e4
        N, map_c = (120, 4.0) if width / eta <= 3000.0 else (200, 5.0)
    else:
        N, map_c = 96, (3.0 if width < 0.1 * half else None)
    mode = eigenmode.fastest(k, half, rho, U, Bx, g=g, gamma=ctx.physics.gamma, p_top=p_top,
                             eta=eta, N=N, map_c=map_c)
    if key is not None:
        _MODES[key] = mode
    return mode


def _eta(ctx) -> float:
    """The magnetic diffusivity the linear theory includes (0 unless 'resistive')."""
    return ctx.physics.eta if "resistive" in ctx.physics.terms else 0.0


def _mode_key(p, ctx):
    return (tuple(sorted(p.items())), tuple(ctx.lo), tuple(ctx.hi), ctx.physics.gamma,
            ctx.physics.gravity, _eta(ctx))


def _layer_growth(profile_of, quantity="velocity"):
    """growth() of a layer condition: k along x, the component projected (v_z, or for a
    tearing mode, whose v_z is odd across the sheet, the field across it, B_z) and the
    eigenvalue of its profile."""
    def growth(p, ctx):
        d = len(ctx.lo)
        k = 2.0 * np.pi * p["mode"] / ctx.size[0]
        profile = profile_of(p, ctx)
        mode = _fastest_mode(k, 0.5 * ctx.size[-1], profile, ctx, _mode_key(p, ctx))
        kv = np.zeros(d)
        kv[0] = k
        return {"k": kv, "component": d - 1, "quantity": quantity,
                "rate": max(mode.sigma.real, 0.0)}
    return growth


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


def position_noise(x: np.ndarray, m: int) -> np.ndarray:
    """m pseudo-random numbers per point, uniform in [-sqrt 3, sqrt 3) (unit variance), from a
    hash of the position: the same particles get the same numbers on any number of ranks."""
    phase = x @ np.array([12.9898, 78.233, 37.719])[:x.shape[1]]
    out = [np.sin(phase * (1.0 + 0.61803 * j) + 4.1 * j) * 43758.5453 for j in range(m)]
    return np.sqrt(3.0) * (2.0 * (np.column_stack(out) % 1.0) - 1.0)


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


# -- sound_wave --------------------------------------------------------------------------------
def _sound_wave_state(p, x, ctx):
    d = x.shape[1]
    modes = np.zeros(d) if p["modes"] is None else np.asarray(p["modes"], float)
    if p["modes"] is None:
        modes[0] = 1.0
    k = 2.0 * np.pi * modes / ctx.size
    phase = np.cos((x - ctx.lo) @ k)
    gamma = ctx.physics.gamma
    rho0, p0, A = p["density"], p["pressure"], p["amplitude"]
    cs = np.sqrt(gamma * p0 / rho0)
    rho = rho0 * (1.0 + A * phase)
    pres = p0 * (1.0 + gamma * A * phase)
    u = (A * cs * phase)[:, None] * (k / np.linalg.norm(k))[None, :]
    return {"density": rho, "pressure": pres, "velocity": u}


register(InitialCondition(
    name="sound_wave",
    help="linear sound wave travelling along k (rho' / rho = A cos(k.x), u = A c_s k/|k| cos)",
    params=(_density(), _pressure(),
            _amplitude(1e-4, "relative density amplitude A"),
            Option("modes", "int_list", None, "wavelengths per box edge along each direction "
                   "(default [1, 0(, 0)]); negative: travelling the other way", length="dim")),
    state=_sound_wave_state,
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
        raise ValueError("rayleigh_taylor needs gravity along -z (the last direction)")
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
        raise ValueError("kelvin_helmholtz: the eigenmode seed needs field_normal = 0")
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


# -- field_loop (Gardiner & Stone 2005, 2008) -------------------------------------------------
#: the default 3D loop axis (normalised on use): Gardiner & Stone's tilt, periodic in 1 x 1 x 2
LOOP_AXIS = (1.0, 0.0, 2.0)
#: largest |m_i| of an axis parallel to (m_1 L_x, m_2 L_y, m_3 L_z) (a periodic loop axis)
LOOP_MAX_WINDING = 8


def loop_axis(axis, size, radius) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unit loop axis a of a 3D field loop in a periodic box of edges ``size`` = L, its
    winding numbers m and the images of the axis line that can come within R of the box.

    The loop's pattern is periodic in the box only if the axis line closes on itself in the
    torus: a parallel to (m_1 L_1, m_2 L_2, m_3 L_3) with integers m (Gardiner & Stone 2008:
    a = (-1, 0, 2)/sqrt 5 in a 1 x 1 x 2 box, m = (-1, 0, 1)). The images of the line
    (translations n . L) then form a 2D lattice across a; loops of radius R of neighbouring
    images must not overlap: 2 R <= the shortest perpendicular lattice distance.

    Returns (a, m, shifts): shifts (k, 3) are translations n L, one per distinct image line
    that can come within R of the central box, for the minimum-image distance r_perp.
    Raises ValueError with the reason when the axis does not fit.
    """
    a = np.asarray(axis, dtype=float)
    L = np.asarray(size, dtype=float)
    norm = float(np.linalg.norm(a))
    if a.shape != (3,) or not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"initial.axis {tuple(axis)} is not a nonzero 3-vector")
    a = a / norm
    b = a / L                   # per box edge: integers m up to a common factor
    ref = np.abs(b[np.abs(b) > 1e-12 * np.abs(b).max()]).min()
    m = None
    for q in range(1, LOOP_MAX_WINDING + 1):
        t = q * b / ref
        if np.all(np.abs(t) <= LOOP_MAX_WINDING + 0.5) and np.allclose(t, np.round(t),
                                                                         rtol=0, atol=1e-9):
            m = np.round(t).astype(int)
            break
    if m is None:
        raise ValueError(f"initial.axis {tuple(axis)} is not periodic in the {tuple(L)} box: "
                         "it must be parallel to (m1 Lx, m2 Ly, m3 Lz) with integers "
                         f"|m_i| <= {LOOP_MAX_WINDING} (e.g. [1, 0, 2] in a 1 x 1 x 2 box)")
    m = m // np.gcd.reduce(np.abs(m))
    # translations n L: a line image repeats every m L along a, so one within distance
    # R + (half diagonal) of the box centre has a representative with |n L| <= that + |m L|/2
    reach = radius + 0.5 * float(np.linalg.norm(L))
    K = np.ceil((reach + 0.5 * float(np.linalg.norm(m * L))) / L).astype(int) + 1
    n = np.array(np.meshgrid(*[np.arange(-k, k + 1) for k in K], indexing="ij"))
    shifts = n.reshape(3, -1).T * L
    perp = shifts - np.outer(shifts @ a, a)
    dist = np.linalg.norm(perp, axis=1)
    tiny = 1e-9 * float(L.max())
    spacing = dist[dist > tiny].min()
    if 2.0 * radius > spacing * (1.0 + 1e-12):
        raise ValueError(f"initial.radius {radius:g}: loops of neighbouring periodic images of "
                         f"the axis {tuple(np.round(a, 6))} overlap (their distance is "
                         f"{spacing:.6g}; need 2 R <= that)")
    # one translation per distinct image line that can come within R of the central box
    near = dist <= reach + tiny
    _, first = np.unique(np.round(perp[near] / tiny), axis=0, return_index=True)
    return a, m, shifts[near][np.sort(first)]


#: peak of 8 s (1 - s^2)^3 on [0, 1] (at s = 1/sqrt 7): the smooth profile's |B| is A0 there
_SMOOTH_PEAK = 8.0 / np.sqrt(7.0) * (6.0 / 7.0) ** 3


def loop_field_magnitude(p, r) -> np.ndarray:
    """|B| = -dA/dr of the loop's potential A(r) at distances r from its axis.

    profile "cone" (Gardiner & Stone): A = A0 (R - r) for r < R, |B| = A0 inside, a jump at
    r = R. profile "smooth": A = A0 R (1 - s^2)^4 / c, s = r / R, |B| = A0 8 s (1 - s^2)^3 / c
    with c = max of 8 s (1 - s^2)^3, so that the peak is A0 as well; B is twice continuously
    differentiable (a convergence test of the projection's truncation error).
    """
    A0, R = p["strength"], p["radius"]
    inside = r < R
    if p["profile"] == "cone":
        return np.where(inside, A0, 0.0)
    s = np.where(inside, r / R, 1.0)
    return A0 * 8.0 * s * (1.0 - s * s) ** 3 / _SMOOTH_PEAK


def loop_potential_magnitude(p, r) -> np.ndarray:
    """A(r) of the loop (:func:`loop_field_magnitude` is -dA/dr), 0 for r >= R."""
    A0, R = p["strength"], p["radius"]
    if p["profile"] == "cone":
        return A0 * (R - np.minimum(r, R))
    s = np.minimum(r / R, 1.0)
    return A0 * R * (1.0 - s * s) ** 4 / _SMOOTH_PEAK


def _loop_centre(p, ctx) -> np.ndarray:
    return 0.5 * (ctx.lo + ctx.hi) if p["centre"] is None else np.asarray(p["centre"])


def _loop_offset_3d(p, x, ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, r_perp, |r_perp|): the unit axis and the offset of each point across a from the
    nearest periodic image of the axis line through the loop centre."""
    if p["radius"] <= 0.0:
        raise ValueError("initial.radius must be > 0")
    a, _, shifts = loop_axis(p["axis"] or LOOP_AXIS, ctx.size, p["radius"])
    L = ctx.size
    r0 = x - _loop_centre(p, ctx)
    r0 = r0 - L * np.round(r0 / L)          # fold into the central box image
    best = np.full(x.shape[0], np.inf)
    rperp = np.zeros((x.shape[0], 3))
    for s in shifts:                       # a few dozen translations, vectorized over points
        rv = r0 - s
        rv = rv - np.outer(rv @ a, a)
        dist = np.linalg.norm(rv, axis=1)
        closer = dist < best
        best = np.where(closer, dist, best)
        rperp[closer] = rv[closer]
    return a, rperp, best


def _field_loop_3d(p, x, ctx):
    """B = curl(A a), A = A(r_perp) (:func:`loop_field_magnitude`), r_perp the distance
    from the nearest periodic image of the axis line through the centre:
    B = |B|(r) a x e_r (e_r the unit vector from the line, across a), so B . a = 0."""
    a, rperp, r = _loop_offset_3d(p, x, ctx)
    rr = np.where(r > 0, r, 1.0)
    return (loop_field_magnitude(p, r) / rr)[:, None] * np.cross(a, rperp)


def _field_loop_potential(p, x, ctx) -> np.ndarray:
    """A = A(r) a (3D); the 2D loop: A_z = A(r), r the distance from the centre."""
    if x.shape[1] == 3:
        a, _, r = _loop_offset_3d(p, x, ctx)
        return loop_potential_magnitude(p, r)[:, None] * a[None, :]
    return loop_potential_magnitude(p, np.linalg.norm(x - _loop_centre(p, ctx), axis=1))


def _field_loop_state(p, x, ctx):
    n, d = x.shape
    if d == 3:
        B = _field_loop_3d(p, x, ctx)
    else:
        if p["axis"] is not None:
            raise ValueError("field_loop: initial.axis is for 3D meshes (the 2D loop's axis "
                             "is z)")
        r_vec = x - _loop_centre(p, ctx)
        r = np.linalg.norm(r_vec[:, :2], axis=1)
        B = np.zeros((n, d))
        g = loop_field_magnitude(p, r) / np.where(r > 0, r, 1.0)
        # B = curl(A_z z) = |B|(r) (-y/r, x/r)
        B[:, 0] = -g * r_vec[:, 1]
        B[:, 1] = g * r_vec[:, 0]
    u = np.tile(np.asarray(p["velocity"] or (0.0,) * d, dtype=float), (n, 1))
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": u, "magnetic_field": B}


def _field_loop_check(p, mesh) -> list[tuple[str, str]]:
    """Scene-level checks of the 3D loop on a box mesh: the axis is 3D only and periodic in
    the box, neighbouring loops do not overlap, and the box is periodic along every
    direction the axis winds through (the cylinder crosses those faces)."""
    if mesh["dim"] == 2:
        return [("axis", "only for 3D meshes (the 2D loop's axis is z)")] \
            if p["axis"] is not None else []
    if mesh["kind"] != "box":
        return []
    try:
        _, m, _ = loop_axis(p["axis"] or LOOP_AXIS, mesh["size"], p["radius"])
    except ValueError as err:
        key = "radius" if str(err).startswith("initial.radius") else "axis"
        return [(key, str(err).removeprefix(f"initial.{key} "))]
    bad = [i for i in range(3) if m[i] != 0 and not mesh["periodic"][i]]
    if bad:
        return [("axis", f"the loop axis crosses the faces of direction(s) {bad}; the mesh "
                 "must be periodic there (mesh.periodic)")]
    return []


register(InitialCondition(
    name="field_loop",
    help="weak magnetic field loop A = A0 (R - r) along an axis (z in 2D; 3D: initial.axis, "
         "periodic in the box) advected by a uniform flow (Gardiner & Stone 2005, 2008): "
         "exact solution is pure translation",
    params=(_density(), _pressure(),
            Option("strength", "float", 1e-3, "A0: the loop's field strength",
                   unit="sqrt(mu0 energy/length^d)", lo=0.0, lo_open=True),
            Option("radius", "float", 0.3, "loop radius R", unit="length", lo=0.0,
                   lo_open=True),
            Option("profile", "str", "cone", "A(r): 'cone' A0 (R - r) (Gardiner & Stone: "
                   "|B| = A0 inside, a jump at R) or 'smooth' (1 - r^2/R^2)^4 (peak |B| A0, "
                   "B twice differentiable: for convergence studies)",
                   choices=("cone", "smooth")),
            Option("velocity", "float_list", None, "uniform flow velocity (default at rest)",
                   unit="length/time", length="dim"),
            Option("centre", "float_list", None, "loop centre (default: the box centre)",
                   unit="length", length="dim"),
            Option("axis", "float_list", None, "3D only: direction of the loop "
                   "axis (normalised), parallel to (m1 Lx, m2 Ly, m3 Lz) with integers m so "
                   "that the loop is periodic in the box (default (1, 0, 2)/sqrt 5: "
                   "Gardiner & Stone's tilt in a 1 x 1 x 2 box)", length=(3,))),
    state=_field_loop_state,
    dims=(2, 3),
    needs=frozenset({"magnetic"}),
    check=_field_loop_check,
    potential=_field_loop_potential,
))


# -- linear MHD waves: alfven_wave, fast_wave, slow_wave (the Athena++ linear-wave test) -------
def wave_frame(k: np.ndarray) -> np.ndarray:
    """Orthonormal frame (e_par, e_perp1[, e_perp2]) of a wavevector, rows, shape (d, d).

    e_par = k/|k|; in 2D e_perp1 = (-k_y, k_x)/|k|; in 3D e_perp1 = z x e_par / |z x e_par|
    (in the x-y plane; x x e_par if k is along z) and e_perp2 = e_par x e_perp1 (= z when k is
    in the x-y plane: the 2.5D set-up).
    """
    k = np.asarray(k, dtype=float)
    e1 = k / np.linalg.norm(k)
    if k.size == 2:
        return np.array([e1, [-e1[1], e1[0]]])
    axis = np.array([0.0, 0.0, 1.0]) if np.hypot(e1[0], e1[1]) > 1e-12 else np.eye(3)[0]
    e2 = np.cross(axis, e1)
    e2 /= np.linalg.norm(e2)
    return np.array([e1, e2, np.cross(e1, e2)])


@dataclass(frozen=True)
class LinearWave:
    """One linear ideal-MHD eigenmode on a uniform background (rho0, p0, B0, u = 0).

    The perturbation is q(x, t) = q0 + A r cos(k.(x - lo) - omega t), omega = speed |k|, with
    r the right eigenvector of ideal MHD for a wave moving along k at the signed ``speed``
    (from -c dq/ds = flux Jacobian dq/ds, s = k.x/|k|):

        Alfven:     c^2 = B_par^2 / rho;  du = A n_A,  dB = -(B_par / c) du,  drho = dp = 0,
                    n_A = e_par x B0_perp / |B0_perp| (in 2D no Alfven mode exists);
        fast/slow:  c^2 = (a^2 + b^2 +- sqrt((a^2 + b^2)^2 - 4 a^2 b_par^2)) / 2
                    (a^2 = gamma p / rho, b^2 = |B0|^2 / rho, b_par^2 = B_par^2 / rho),
                    du_par = 1, drho = rho / c, dp = rho a^2 / c,
                    dB_perp = c B0_perp / (c^2 - b_par^2),
                    du_perp = -B_par B0_perp / (rho (c^2 - b_par^2)),
                    scaled so that |du| = A.

    dB is perpendicular to k, so the field perturbation is divergence-free.

    Attributes:
        kind: ``"alfven"``, ``"fast"`` or ``"slow"``.
        k: wavevector, shape (d,).
        frame: rows e_par, e_perp1(, e_perp2), shape (d, d).
        speed: signed phase speed along e_par (negative: the left-going wave).
        du, dB: velocity and field eigenvector (Cartesian, |du| = 1), shape (d,).
        drho, dp: density and pressure eigenvector entries (per unit |du|).
        B0: background field (Cartesian), shape (d,).
    """

    kind: str
    k: np.ndarray
    frame: np.ndarray
    speed: float
    du: np.ndarray
    dB: np.ndarray
    drho: float
    dp: float
    B0: np.ndarray

    @property
    def omega(self) -> float:
        """Signed angular frequency speed |k|: the phase of the mode falls as -omega t."""
        return self.speed * float(np.linalg.norm(self.k))

    @property
    def period(self) -> float:
        return 2.0 * np.pi / abs(self.omega)


def wave_speeds(rho: float, p: float, B: np.ndarray, gamma: float) -> dict[str, float]:
    """Phase speeds of the ideal-MHD waves along e_par for B = (B_par, B_perp1[, B_perp2]):
    Alfven |B_par|/sqrt(rho), fast and slow magnetosonic (see :class:`LinearWave`)."""
    B = np.asarray(B, dtype=float)
    a2, b2, bx2 = gamma * p / rho, float(B @ B) / rho, B[0] ** 2 / rho
    root = np.sqrt(max((a2 + b2) ** 2 - 4.0 * a2 * bx2, 0.0))
    return {"alfven": float(np.sqrt(bx2)), "fast": float(np.sqrt(0.5 * (a2 + b2 + root))),
            "slow": float(np.sqrt(max(0.5 * (a2 + b2 - root), 0.0)))}


def linear_wave(kind: str, p: Mapping, ctx: Context) -> LinearWave:
    """The eigenmode of a ``*_wave`` condition's parameters on the context's box."""
    d = len(ctx.lo)
    modes = np.zeros(d) if p["modes"] is None else np.asarray(p["modes"], float)
    if p["modes"] is None:
        modes[:2] = 1.0
    if not np.any(modes):
        raise ValueError(f"{kind}_wave: modes must not all be zero")
    k = 2.0 * np.pi * modes / ctx.size
    frame = wave_frame(k)
    gamma = ctx.physics.gamma
    rho = p["density"]
    pres = rho / gamma if p["pressure"] is None else p["pressure"]
    Bf = np.array([p["field_parallel"], p["field_perp1"], p["field_perp2"]])
    if d == 2:
        if Bf[2] != 0.0:
            raise ValueError(f"{kind}_wave: in 2D the field has in-plane components only; set "
                             "initial.field_perp2 = 0 (or run on a thin 3D box)")
        Bf = Bf[:2]
    s = 1.0 if p["direction"] == "right" else -1.0
    c = s * wave_speeds(rho, pres, Bf, gamma)[kind]
    a2, bx2 = gamma * pres / rho, Bf[0] ** 2 / rho
    bperp = Bf.copy()
    bperp[0] = 0.0
    du, dB = np.zeros(d), np.zeros(d)
    drho = dp = 0.0
    if kind == "alfven":
        if d == 2:
            raise ValueError("alfven_wave needs a 3D mesh (a thin periodic box is 2.5D): in 2D "
                             "the Alfven mode's velocity and field are out of the plane")
        if Bf[0] == 0.0:
            raise ValueError("alfven_wave: field_parallel = 0 has no propagating Alfven mode")
        nb = np.linalg.norm(bperp)
        n = np.array([0.0, -bperp[2], bperp[1]]) / nb if nb > 0 else np.array([0.0, 0.0, 1.0])
        du = n
        dB = -(Bf[0] / c) * n
    else:
        if c == 0.0:
            raise ValueError(f"{kind}_wave: zero phase speed (no field along k)")
        du[0] = 1.0
        drho, dp = rho / c, rho * a2 / c
        if not np.any(bperp != 0.0) and abs(c * c - a2) > 1e-12 * a2:
            raise ValueError(f"{kind}_wave: with B along k this mode is the transverse one at "
                             "c = b_par (an Alfven wave); give field_perp1 or field_perp2")
        if np.any(bperp != 0.0):
            gap = c * c - bx2
            if abs(gap) < 1e-12 * max(a2, bx2):
                raise ValueError(f"{kind}_wave: degenerate with the Alfven wave (c = b_par)")
            dB = c * bperp / gap
            du = du - Bf[0] * bperp / (rho * gap)
        norm = np.linalg.norm(du)
        du, dB, drho, dp = du / norm, dB / norm, drho / norm, dp / norm
    return LinearWave(kind=kind, k=k, frame=frame, speed=float(c), du=du @ frame,
                      dB=dB @ frame, drho=float(drho), dp=float(dp), B0=Bf @ frame)


def _wave_state(kind):
    def state(p, x, ctx):
        w = linear_wave(kind, p, ctx)
        n = x.shape[0]
        rho0 = p["density"]
        p0 = rho0 / ctx.physics.gamma if p["pressure"] is None else p["pressure"]
        phase = p["amplitude"] * np.cos((x - ctx.lo) @ w.k)
        return {"density": rho0 + w.drho * phase, "pressure": p0 + w.dp * phase,
                "velocity": phase[:, None] * w.du[None, :],
                "magnetic_field": np.tile(w.B0, (n, 1)) + phase[:, None] * w.dB[None, :]}
    return state


def _wave_growth(kind):
    """growth() of a wave: k, the Cartesian velocity axis the mode moves most, rate 0 (ideal
    MHD does not damp it), and the signed phase speed along k and the eigenvector."""
    def growth(p, ctx):
        w = linear_wave(kind, p, ctx)
        return {"k": w.k, "component": int(np.argmax(np.abs(w.du))), "rate": 0.0,
                "speed": w.speed, "direction": w.du, "omega": w.omega}
    return growth


def _wave_params(amplitude_help):
    s2 = float(np.sqrt(2.0))
    return (_density(), _pressure(None, help="uniform gas pressure (default rho/gamma: sound "
                                  "speed 1)"),
            Option("field_parallel", "float", 1.0, "background B along k",
                   unit="sqrt(mu0 energy/length^d)"),
            Option("field_perp1", "float", s2, "background B along e_perp1 (in the plane of the "
                   "mesh's x-y, perpendicular to k)", unit="sqrt(mu0 energy/length^d)"),
            Option("field_perp2", "float", 0.5, "background B along e_perp2 = e_par x e_perp1 "
                   "(3D only: must be 0 in 2D)", unit="sqrt(mu0 energy/length^d)"),
            Option("modes", "int_list", None, "wavelengths per box edge along each direction "
                   "(default [1, 1(, 0)]: k oblique in the x-y plane)", length="dim"),
            _amplitude(1e-4, amplitude_help),
            Option("direction", "str", "right", "right: the wave moves along +k; left: along -k",
                   choices=("right", "left")))


_WAVE_HELP = {
    "alfven": ("linear Alfven wave along k oblique to the mesh (Athena++ background rho = 1, "
               "p = 1/gamma, B = (1, sqrt 2, 0.5) along (k, e_perp1, e_perp2); speed B_par/"
               "sqrt(rho) = 1); 3D only (a thin periodic box is 2.5D)"),
    "fast": ("linear fast magnetosonic wave along k oblique to the mesh (Athena++ background; "
             "speed 2.0 in 3D, sqrt(2 + sqrt 3) = 1.93185 in 2D with field_perp2 = 0)"),
    "slow": ("linear slow magnetosonic wave along k oblique to the mesh (Athena++ background; "
             "speed 0.5 in 3D, sqrt(2 - sqrt 3) = 0.51764 in 2D with field_perp2 = 0)"),
}

for _kind in ("alfven", "fast", "slow"):
    register(InitialCondition(
        name=f"{_kind}_wave",
        help=_WAVE_HELP[_kind],
        params=_wave_params("velocity amplitude |du| of the eigenmode (relative to the sound "
                            "speed 1 of the default pressure)"),
        state=_wave_state(_kind),
        dims=(3,) if _kind == "alfven" else (2, 3),
        needs=frozenset({"magnetic"}),
        growth=_wave_growth(_kind),
    ))
del _kind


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


# -- orszag_tang (Orszag & Tang 1979; the 2D MHD vortex of Athena++ and most MHD codes) -------
def _orszag_tang_state(p, x, ctx):
    """v = v0 (-sin 2 pi y, sin 2 pi x), B = B0 (-sin 2 pi y, sin 4 pi x), uniform rho and p,
    with (x, y) the position relative to the box's lower corner in units of its size.
    B = curl(A_z z) with A_z = B0 (cos 4 pi x / (4 pi) + cos 2 pi y / (2 pi)): divergence-free.
    """
    n, d = x.shape
    s = (x - ctx.lo) / ctx.size
    two_pi = 2.0 * np.pi
    u = np.empty((n, d))
    u[:, 0] = -p["speed"] * np.sin(two_pi * s[:, 1])
    u[:, 1] = p["speed"] * np.sin(two_pi * s[:, 0])
    B = np.empty((n, d))
    B[:, 0] = -p["field"] * np.sin(two_pi * s[:, 1])
    B[:, 1] = p["field"] * np.sin(2.0 * two_pi * s[:, 0])
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": u, "magnetic_field": B}


register(InitialCondition(
    name="orszag_tang",
    help="Orszag-Tang vortex on the periodic box: v = v0 (-sin 2 pi y, sin 2 pi x), "
         "B = B0 (-sin 2 pi y, sin 4 pi x), uniform rho and p (coordinates in units of the box)",
    params=(_density(25.0 / (36.0 * np.pi), help="uniform mass density (default 25/(36 pi))"),
            _pressure(5.0 / (12.0 * np.pi), help="uniform gas pressure (default 5/(12 pi))"),
            Option("speed", "float", 1.0, "v0: the vortex speed", unit="length/time"),
            Option("field", "float", 1.0 / np.sqrt(4.0 * np.pi),
                   "B0: the field amplitude (default 1/sqrt(4 pi))",
                   unit="sqrt(mu0 energy/length^d)", lo=0.0, lo_open=True)),
    state=_orszag_tang_state,
    dims=(2,),
    needs=frozenset({"magnetic"}),
))


# -- resistive: field_sine and tearing ---------------------------------------------------------
def _field_sine_state(p, x, ctx):
    n, d = x.shape
    z = x[:, -1] - ctx.lo[-1]
    k = 2.0 * np.pi * p["mode"] / ctx.size[-1]
    B = np.zeros((n, d))
    B[:, 0] = p["field"] * np.sin(k * z)
    pressure = p["pressure"] + 0.5 * (p["field"] ** 2 - B[:, 0] ** 2)
    return {"density": np.full(n, p["density"]), "pressure": pressure,
            "velocity": np.zeros((n, d)), "magnetic_field": B}


register(InitialCondition(
    name="field_sine",
    help="B_x = B0 sin(k z) at rest in total-pressure balance, p + B^2/2 = p0 + B0^2/2: "
         "with resistivity the field decays as exp(-eta k^2 t) (periodic along z)",
    params=(_density(), _pressure(help="gas pressure where B_x = B0 (p0)"),
            Option("field", "float", 1e-2, "amplitude B0", unit="sqrt(mu0 energy/length^d)"),
            Option("mode", "int", 1, "number of wavelengths along the last direction", lo=1)),
    state=_field_sine_state,
    needs=frozenset({"magnetic"}),
))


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


# -- helicity: the helical (force-free) field ---------------------------------------------------
def _field_helix_state(p, x, ctx):
    n, d = x.shape
    k = 2.0 * np.pi * p["mode"] / ctx.size[-1]
    kz = k * (x[:, -1] - ctx.lo[-1])
    B = np.zeros((n, d))
    B[:, 0] = p["field"] * np.sin(kz)
    B[:, 1] = p["field"] * np.cos(kz)
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": np.zeros((n, d)), "magnetic_field": B}


register(InitialCondition(
    name="field_helix",
    help="helical force-free field B = B0 (sin k z, cos k z, 0) at rest, uniform rho and p "
         "(|B| = B0, curl B = k B): A = B / k, helicity B0^2 V / k, and with resistivity the "
         "field decays as exp(-eta k^2 t) staying force-free (periodic along z)",
    params=(_density(), _pressure(),
            Option("field", "float", 1e-2, "amplitude B0", unit="sqrt(mu0 energy/length^d)"),
            Option("mode", "int", 1, "number of wavelengths along z", lo=1)),
    state=_field_helix_state,
    dims=(3,),
    needs=frozenset({"magnetic"}),
))
