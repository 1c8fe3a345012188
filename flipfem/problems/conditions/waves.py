"""Linear waves: the sound wave and the ideal-MHD Alfven, fast and slow waves (the Athena++
linear-wave test), each seeded as one exact eigenmode of the linearised equations."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import (
    ConditionError,
    Context,
    InitialCondition,
    _amplitude,
    _density,
    _pressure,
    register,
)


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
        raise ConditionError("modes", f"{kind}_wave: modes must not all be zero")
    k = 2.0 * np.pi * modes / ctx.size
    frame = wave_frame(k)
    gamma = ctx.physics.gamma
    rho = p["density"]
    pres = rho / gamma if p["pressure"] is None else p["pressure"]
    Bf = np.array([p["field_parallel"], p["field_perp1"], p["field_perp2"]])
    if d == 2:
        if Bf[2] != 0.0:
            raise ConditionError("field_perp2", f"{kind}_wave: in 2D the field has in-plane "
                                 "components only; set initial.field_perp2 = 0 (or run on a "
                                 "thin 3D box)")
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
            raise ConditionError("kind", "alfven_wave needs a 3D mesh (a thin periodic box is "
                                 "2.5D): in 2D the Alfven mode's velocity and field are out "
                                 "of the plane")
        if Bf[0] == 0.0 or c == 0.0:
            raise ConditionError("field_parallel", f"alfven_wave: field_parallel = "
                                 f"{Bf[0]:g} has no propagating Alfven mode (zero phase speed)")
        nb = np.linalg.norm(bperp)
        n = np.array([0.0, -bperp[2], bperp[1]]) / nb if nb > 0 else np.array([0.0, 0.0, 1.0])
        du = n
        dB = -(Bf[0] / c) * n
    else:
        if c == 0.0:
            raise ConditionError("field_parallel",
                                 f"{kind}_wave: zero phase speed (no field along k)")
        du[0] = 1.0
        drho, dp = rho / c, rho * a2 / c
        if not np.any(bperp != 0.0) and abs(c * c - a2) > 1e-12 * a2:
            raise ConditionError("field_perp1", f"{kind}_wave: with B along k this mode is the "
                                 "transverse one at c = b_par (an Alfven wave); give "
                                 "field_perp1 or field_perp2")
        if np.any(bperp != 0.0):
            gap = c * c - bx2
            if abs(gap) < 1e-12 * max(a2, bx2):
                raise ConditionError("field_parallel",
                                     f"{kind}_wave: degenerate with the Alfven wave (c = b_par)")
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
