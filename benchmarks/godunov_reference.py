"""A second-order Godunov reference for the 1D shock tubes of bench_shocks.py: MUSCL-Hancock
(Toro, "Riemann Solvers and Numerical Methods for Fluid Dynamics", section 14.4) on primitive
variables with the minmod or the monotonized-central (MC) slope limiter, the HLLC flux (Toro
10.4, wave speeds of Davis / Einfeldt bounds), CFL 0.5, transmissive ends. Its L1 density
error is what "within 1.5x of a second-order Godunov code" is measured against.

Written here because no packaged Euler solver is available from this machine's registries
(Athena++'s Sod regression bounds the RMS L1 error of all variables at 128 cells, a different
norm). It is about 80 lines of numpy. The same initial data and L1 measure as
flipfem.run.shocks are used.

Usage::

    .venv/bin/python benchmarks/godunov_reference.py [--cells 100,200,400] [--limiter mc]
"""

from __future__ import annotations

import argparse

import numpy as np


def _primitive(U, g):
    rho = U[0]
    u = U[1] / rho
    p = (g - 1.0) * (U[2] - 0.5 * rho * u * u)
    return rho, u, p


def _conserved(rho, u, p, g):
    return np.array([rho, rho * u, p / (g - 1.0) + 0.5 * rho * u * u])


def _flux(rho, u, p, g):
    E = p / (g - 1.0) + 0.5 * rho * u * u
    return np.array([rho * u, rho * u * u + p, u * (E + p)])


def _hllc(WL, WR, g):
    rl, ul, pl = WL
    rr, ur, pr = WR
    cl, cr = np.sqrt(g * pl / rl), np.sqrt(g * pr / rr)
    sl = np.minimum(ul - cl, ur - cr)
    sr = np.maximum(ul + cl, ur + cr)
    ss = (pr - pl + rl * ul * (sl - ul) - rr * ur * (sr - ur)) / (rl * (sl - ul) - rr * (sr - ur))
    UL, UR = _conserved(rl, ul, pl, g), _conserved(rr, ur, pr, g)
    FL, FR = _flux(rl, ul, pl, g), _flux(rr, ur, pr, g)

    def star(r, u, p, s, U):
        f = r * (s - u) / (s - ss)
        E = U[2] / r
        return f * np.array([np.ones_like(r), ss, E + (ss - u) * (ss + p / (r * (s - u)))])

    FsL = FL + sl * (star(rl, ul, pl, sl, UL) - UL)
    FsR = FR + sr * (star(rr, ur, pr, sr, UR) - UR)
    return np.where(sl >= 0, FL, np.where(ss >= 0, FsL, np.where(sr > 0, FsR, FR)))


def _slope(a, b, limiter):
    if limiter == "minmod":
        return np.where(a * b > 0, np.sign(a) * np.minimum(np.abs(a), np.abs(b)), 0.0)
    c = 0.5 * (a + b)   # MC
    return np.where(a * b > 0, np.sign(c) * np.minimum(np.abs(c), 2 * np.minimum(
        np.abs(a), np.abs(b))), 0.0)


def solve(left, right, gamma, position, t_end, cells, cfl=0.5, limiter="mc"):
    """Column densities (cells,) at t_end of the tube on [0, 1]."""
    g = gamma
    x = (np.arange(cells) + 0.5) / cells
    dx = 1.0 / cells
    W = [np.where(x < position, a, b) for a, b in zip(left, right, strict=True)]
    U = _conserved(*W, g)
    t = 0.0
    while t < t_end * (1 - 1e-12):
        rho, u, p = _primitive(U, g)
        dt = min(cfl * dx / np.max(np.abs(u) + np.sqrt(g * p / rho)), t_end - t)
        Wg = [np.concatenate([[q[0], q[0]], q, [q[-1], q[-1]]]) for q in (rho, u, p)]
        dW = [_slope(q[1:-1] - q[:-2], q[2:] - q[1:-1], limiter) for q in Wg]
        Wc = [q[1:-1] for q in Wg]
        # half-step evolution of the boundary-extrapolated values (primitive form)
        r, v, pp = Wc
        dr, dv, dp = dW
        ht = 0.5 * dt / dx
        r_t = -(v * dr + r * dv)
        v_t = -(v * dv + dp / r)
        p_t = -(g * pp * dv + v * dp)
        WLf = [q + 0.5 * dq + ht * qt for q, dq, qt in zip(Wc, dW, (r_t, v_t, p_t), strict=True)]
        WRf = [q - 0.5 * dq + ht * qt for q, dq, qt in zip(Wc, dW, (r_t, v_t, p_t), strict=True)]
        F = _hllc([q[:-1] for q in WLf], [q[1:] for q in WRf], g)   # faces between ghosts
        U = U - dt / dx * (F[:, 1:] - F[:, :-1])
        t += dt
    return _primitive(U, g)[0]


def main(argv=None) -> int:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from flipfem.run import shocks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="100,200,400")
    ap.add_argument("--limiter", default="mc", choices=("mc", "minmod"))
    a = ap.parse_args(argv)
    P = shocks.SOD
    prev = None
    for n in (int(c) for c in a.cells.split(",")):
        rho = solve(P["left"], P["right"], P["gamma"], P["position"], P["time"], n,
                    limiter=a.limiter)
        m = shocks.measure_profile(P, rho, P["time"])
        order = f", order {np.log2(prev / m.l1_density):.2f}" if prev else ""
        prev = m.l1_density
        print(f"Sod {n}: L1 {m.l1_density:.3e}{order}, plateau {m.plateau_error:+.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
