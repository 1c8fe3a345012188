"""Magnetic field configurations: the advected field loop (2D and 3D), the Orszag-Tang vortex,
the resistively decaying sine field and the helical force-free field."""

from __future__ import annotations

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import (
    InitialCondition,
    _density,
    _pressure,
    register,
)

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
    if 2.0 * radius > float(L.max()) * (1.0 + 1e-12):   # beyond every image's distance
        raise ValueError(f"initial.radius {radius:g}: loops of neighbouring periodic images of "
                         f"the axis {tuple(np.round(a, 6))} overlap (2 R exceeds the longest "
                         f"box edge {float(L.max()):.6g}, which no image is farther than)")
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
