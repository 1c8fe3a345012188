"""Where the flow is shocked: a compression sensor on the cells, from the step-start velocity.

A cell c is *shocked* when its velocity gradient (G u)_c = (1/V_c) sum_v u_v A_cv^T is a
compression that is strong on the cell's own scale and dominates the gradient:

    -div_c u h_c / c_c > s_0,     |div_c u| / |G u|_F > 1/2,     h_c = V_c^(1/d),

with c_c the cell's signal speed, sqrt(gamma (gamma - 1) e_c + |B_c|^2 / rho_c) (the fast
speed's upper bound), and s_0 = ``solver.shock_compression`` (0, the default: never; the
shock scenes sod, noh, orszag_tang and benchmarks/shock_tube.toml set 0.05, the MHD tubes
brio_wu and ryu_jones_2a 0.02, since a slow shock compresses little against the fast
speed). It is
off by default because the switch of the equation-of-state volume in a flagged cell is a
pressure jump of the particles' volume noise (about 1 % of p): in the confined eddy at
acoustic CFL 32 (Mach 0.077) the corners' grid-scale compressions trip the sensor from step
18 on, and the run then took 19-59 retries (none without it; tests/test_extremes.py).

The first condition is the velocity jump across a cell in units of the signal speed:
about 0.3 in Sod's shock at any resolution and near 1 in a Mach 10 one; no cell of the
default KH scene is flagged. The second keeps shear and rotation out
(Laghos' psi = |div u| / |grad u|_F switch). The sensor is computed once per step, from u^n, so
the implicit step's residual stays a smooth function of u^{n+1}.

What a shocked cell changes (:mod:`flipfem.grid.physics.pressure`, :meth:`flipfem.run.flip
._rescale_shocked_volumes`): its pressure uses the cell's own volume m_c / V_c instead of the
particles' deposited volumes, and its particles' volumes are scaled so that their deposit is
the cell's volume again. The particles' volumes V_p, carried through a shock by the
interpolated compression sum_c W_c V_c^{n+1} / V_c^n and moved by the particle shifting, do
not keep the Rankine-Hugoniot jump. Sod's post-shock plateau was 1.9 / 2.3 / 2.3 % low at
100 / 200 / 400 cells, and in the Mach 10 tube the particles at the contact reached e_p = -14.
With the cell volume Sod's plateau is within 0.2 % at every resolution
(benchmarks/RESULTS.md, "Shock tubes").
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flipfem.grid.operators import cell_velocity_gradient


@njit(cache=True)
def _compression(A, V, u, cell_dofs, c, s0, out):
    n, _, d = A.shape
    g = np.empty((d, d))
    for k in range(n):
        cell_velocity_gradient(u, A[k], cell_dofs[k], g)
        div = 0.0
        frob = 0.0
        for i in range(d):
            div += g[i, i]
            for j in range(d):
                frob += g[i, j] * g[i, j]
        div /= V[k]
        frob = np.sqrt(frob) / V[k]
        h = V[k] ** (1.0 / d)
        out[k] = (div < 0.0 and c[k] > 0.0 and -div * h > s0 * c[k]
                  and -div > 0.5 * frob)


def shocked_cells(A: np.ndarray, V: np.ndarray, u: np.ndarray, cell_dofs: np.ndarray,
                  signal_speed: np.ndarray, s0: float) -> np.ndarray:
    """The sensor of the module docstring for the owned cells.

    Args:
        A, V: A_cv (n, 2^d, d) and V_c (n,) of the owned cells.
        u: vertex velocity, local array (n_local_dofs, d).
        cell_dofs: (n, 2^d).
        signal_speed: c_c (n,).
        s0: threshold of -div u h / c (0 or less: no cell).

    Returns:
        bool (n,).
    """
    out = np.zeros(len(V), dtype=np.bool_)
    if s0 > 0.0 and len(V):
        _compression(A, V, np.ascontiguousarray(u, dtype=np.float64), cell_dofs,
                     np.ascontiguousarray(signal_speed, dtype=np.float64), float(s0), out)
    return out


def dilate(lm, flags: np.ndarray, hops: int) -> np.ndarray:
    """``flags`` of the owned cells widened by ``hops`` layers of neighbours (the 3^d
    stencil, across ranks and periodic faces; collective)."""
    out = np.asarray(flags, dtype=bool)
    if hops <= 0:
        return out
    halo = lm.halo_vector(1)
    nb = lm.neighbours
    for _ in range(hops):
        arr = halo.array
        arr[: lm.num_owned] = out
        halo.scatter_forward()
        vals = np.where(nb >= 0, arr[np.maximum(nb, 0)], 0.0)
        out = vals.max(axis=1) > 0.5
    return out
