"""The registry of initial conditions and what the condition families share.

A condition maps points to the fluid state there:

    state(params, x, ctx) -> {"density": (n,), "pressure": (n,), "velocity": (n, d), ...}

``ctx`` (:class:`Context`) gives the scene's physics section (gamma, gravity) and the mesh's
bounding box, so that mode numbers and profile centres can be stated relative to the domain.
Magnetic conditions return ``"magnetic_field"`` (n, d); those that can also give a vector
potential (``potential``) let the moments start exactly solenoidal
(:meth:`flipfem.run.flip.Transfer.moments_from_potential`).

Besides the registry this module holds the parameter rows several families use and the
layer machinery of the instabilities (the seeded fastest eigenmode of a profile).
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
        state: ``state(params, x, ctx)`` with ``x`` of shape (n, d) returning the fields. A
            :class:`ValueError` it raises (a :class:`ConditionError` names the key at fault)
            is the scene's refusal of the parameters: validation evaluates the condition on
            the box before a run (:func:`trial`).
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


class ConditionError(ValueError):
    """Parameters of a condition that give no state; ``key`` names the ``[initial]`` key at
    fault (the scene reports the problem as ``initial.KEY``)."""

    def __init__(self, key: str, problem: str):
        self.key = key
        super().__init__(problem)


def trial(ic: InitialCondition, params: Mapping, physics, lo, hi,
          cells=None, max_points: int = 8) -> tuple[str, str] | None:
    """Evaluate a condition as a run will (its ``state``, ``growth`` and ``potential``) on a
    cell-centred lattice of the box [lo, hi] (up to ``max_points`` points per direction, at
    most ``cells``); returns ``(key, problem)`` of the first :class:`ValueError` raised (a
    :class:`ConditionError`'s key, else ``"kind"``), or None.

    The scene's validation calls it, so that parameters no state can be made of are refused
    before a run starts (the eigenmode seeds it computes are cached for the run).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = [max_points if cells is None else max(1, min(int(c), max_points)) for c in
         (cells if cells is not None else lo)]
    axes = [lo[a] + (np.arange(k) + 0.5) / k * (hi[a] - lo[a]) for a, k in enumerate(n)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(n))
    ctx = Context(physics=physics, lo=lo, hi=hi)
    try:
        with np.errstate(all="ignore"):
            ic.state(params, x, ctx)
            if ic.growth is not None:
                ic.growth(params, ctx)
            if ic.potential is not None:
                ic.potential(params, x, ctx)
    except ValueError as e:
        return getattr(e, "key", "kind"), str(e)
    return None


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
                  "initialised profile (flipfem.theory.linmhd; walls at the box ends; the simple "
                  "mode if the profile is stable), or a simple divergence-free velocity mode",
                  choices=("eigenmode", "simple"))


def _field(key="field", help="uniform magnetic field B_x along the layer (needs 'magnetic')"):
    return Option(key, "float", 0.0, help, unit="sqrt(mu0 energy/length^d)")


def _needs_field(*keys):
    def requires(p):
        return {"magnetic"} if any(p[k] != 0.0 for k in keys) else set()
    return requires


def _layer(p, x, ctx):
    """Height above the layer (at the middle of the box's last direction), the x mode's k and
    the box half-height."""
    z0 = 0.5 * (ctx.lo[-1] + ctx.hi[-1])
    k = 2.0 * np.pi * p["mode"] / ctx.size[0]
    return x[:, -1] - z0, k, 0.5 * ctx.size[-1]


def _simple_mode(amplitude, k, x, z, half=None):
    """A divergence-free mode localised at the layer (the potential-flow shape of a sharp
    interface): v_z = A cos(k x) e^{-k|z|}, v_x = A sign(z) sin(k x) e^{-k|z|}; between walls
    at |z| = ``half`` the same flow with v_z = 0 on them, e^{-k|z|} replaced by
    sinh(k (half - |z|)) / sinh(k half) in v_z and cosh(k (half - |z|)) / sinh(k half) in v_x
    (they differ by O(e^{-2 k half}) in the interior)."""
    kx = k * x[:, 0]
    if half is None:
        decay = amplitude * np.exp(-k * np.abs(z))
        return np.sign(z) * np.sin(kx) * decay, np.cos(kx) * decay
    d = half - np.abs(z)           # e^{-k|z|} (1 -+ e^{-2 k d}) / (1 - e^{-2 k half}): no overflow
    base = amplitude * np.exp(-k * np.abs(z)) / (1.0 - np.exp(-2.0 * k * half))
    return (np.sign(z) * np.sin(kx) * base * (1.0 + np.exp(-2.0 * k * d)),
            np.cos(kx) * base * (1.0 - np.exp(-2.0 * k * d)))


def _add_mode(p, x, z, k, half, state, profile, ctx):
    """Add the seeded perturbation to ``state`` (density, pressure, velocity) in place."""
    if p["amplitude"] == 0.0:      # nothing to add: no eigenmode solve (0.7 s at N = 96-120)
        return
    u = state["velocity"]
    if p["seed"] == "simple":
        vx, vz = _simple_mode(p["amplitude"], k, x, z, half)
        u[:, 0] += vx
        u[:, -1] += vz
        return
    mode = _fastest_mode(k, half, profile, ctx, _mode_key(p, ctx))
    if not growing(mode):
        # a stable profile has no growing mode to seed: perturb with the simple shape
        vx, vz = _simple_mode(p["amplitude"], k, x, z, half)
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
    from flipfem.theory import eigenmode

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
        rate = mode.sigma.real if growing(mode) else 0.0
        return {"k": kv, "component": d - 1, "quantity": quantity, "rate": rate}
    return growth


#: a layer mode whose growth rate is below this fraction of |sigma| is stable (rate 0)
STABLE_TOLERANCE = 1e-8


def growing(mode) -> bool:
    """Whether an eigenmode grows: a stable layer's eigenvalues are imaginary to the
    eigenvalue solve's rounding (+8e-13 for a magnetic RT layer at 1.2 B_c, whose fastest mode
    has |sigma| 399; +2.7e-12 for the MHD KH layer at B = 0.6, |sigma| 1083), and which sign
    that rounding takes depends on the machine: no growth below a relative
    :data:`STABLE_TOLERANCE` of |sigma|. A stable profile is seeded with the simple shape, not
    with such a mode."""
    return bool(np.isfinite(mode.scale) and mode.sigma.real > STABLE_TOLERANCE * abs(mode.sigma))


def position_noise(x: np.ndarray, m: int) -> np.ndarray:
    """m pseudo-random numbers per point, uniform in [-sqrt 3, sqrt 3) (unit variance), from a
    hash of the position: the same particles get the same numbers on any number of ranks."""
    phase = x @ np.array([12.9898, 78.233, 37.719])[:x.shape[1]]
    out = [np.sin(phase * (1.0 + 0.61803 * j) + 4.1 * j) * 43758.5453 for j in range(m)]
    return np.sqrt(3.0) * (2.0 * (np.column_stack(out) % 1.0) - 1.0)
