"""Gas pressure: the p dV force and the adiabatic update of the internal energy.

Cell c has a fixed mass m_c over the step and volume V_c(x); its specific internal energy
follows de = -p dV / m. With the step-centred pressure

    p*_c = (1 - theta) p_c^n + theta p_c^{n+1},   p^{n+1} = (gamma - 1) m_c e_c^{n+1} / V_c^{n+1},
    e_c^{n+1} = e_c^n - p*_c (V_c^{n+1} - V_c^n) / m_c,

p* is linear in itself and has the closed form

    p* = [(1 - theta) p^n + theta (gamma - 1) m e^n / V^{n+1}]
         / [1 + theta (gamma - 1) (V^{n+1} - V^n) / V^{n+1}].

The vertex force is F_v = sum_c p*_c Abar_cv (see :mod:`flipfem.grid.operators`): its work over the
step, sum_v F_v . dt u^theta = sum_c p*_c (V^{n+1} - V^n), is exactly the internal energy the
cells lose, so kinetic + internal energy is conserved to the solver's tolerance at theta = 1/2.

Equation-of-state volume (``solver.density``): with "cell", p = (gamma - 1) m e / V_c. With
"particle_volume" (the default) every particle carries its own volume V_p (seeded m_p / rho_p, then
V_p *= sum_c W_c V_c^{n+1} / V_c^n after each step) and the pressure uses r_c V_c(x),
r_c = V*_c / V_c^n, V*_c = sum_p V_p W_c deposited like the mass: a cell that the particles'
arrangement leaves with less mass also gets less particle volume, so the ratio, and the
pressure, do not see the arrangement noise. The force and the energy update keep the geometric
dV (work = sum_c p*_c (V^{n+1} - V^n) still), so energy conservation is unchanged:

    p* = [(1 - theta) p^n + theta (gamma - 1) m e^n / (r V^{n+1})]
         / [1 + theta (gamma - 1) (V^{n+1} - V^n) / (r V^{n+1})].

Alone, it leaves the particles' arrangement free to degrade (nothing pushes them apart any
more): use it with the particle shifting of :meth:`flipfem.run.flip.Transfer.even_out`
(``particles.shift``, default 0.3). Confined eddy (32^2 x 16, Mach 0.077,
benchmarks/bench_eddy.py): E_k 0.99924 after 10 turnovers L/U, 0.99872 after 10 rotation
periods (without shifting 0.959 at t = 6; with the cell density 1.12 at t = 6); KH -0.58 %,
RT -1.55 % from the eigenvalues (cell: -1.18 %, -1.50 %).

Shocks: in the cells the compression sensor flags (:mod:`flipfem.grid.shocks`) r = 1, the
cell's own volume: the particles' volumes do not keep the Rankine-Hugoniot jump. There, too,
an artificial viscosity (von Neumann-Richtmyer with Landshoff's linear term) joins p*:

    q_c = rho_c (c1 c_c Du_c + c2 Du_c^2),   Du_c = max(0, V^n - V^{n+1}) h_c / (dt V^n),

rho_c = m_c / V^n, h_c = (V^n)^(1/d), c_c the sensor's signal speed (the fast speed's upper
bound in MHD), c1 = ``solver.viscosity_linear``, c2 = ``solver.viscosity_quadratic``. Du is
the velocity jump across the cell over the step (-div u h), so q acts in compression only and,
with the sensor's |div u| / |grad u| switch, not in shear or rotation. Its force is that of a
pressure, F_v = sum_c q_c Abar_cv, and its work goes into the cell:
e^{n+1} = e^n - (p* + q) (V^{n+1} - V^n) / m, so kinetic + internal energy stays conserved to
the solver's tolerance (q (V^n - V^{n+1}) >= 0 is heat). The sensor keeps q to the cells of a
shock, where the compression is mostly along the shock normal; the pressure q adds tangential
to the front there is what the tensor form below avoids.

Tensor form (``solver.viscosity_form = "tensor"``, the default; same c1, c2): in the shocked cells a
viscous stress instead of q. With H_c = sum_v u^theta_v (x) Abar_cv (H_c / V_c the cell's
velocity gradient at the step's geometry),

    eps_c = sym(H_c) / V_c^n,   sigma_c = mu_c eps_c,
    mu_c = rho_c h_c (c1 c_c min(1, Du_c / (s_r c_c)) + c2 Du_c),
    Du_c = max(0, -div_c u^theta h_c),

div_c u^theta = tr H_c / V^n = (V^{n+1} - V^n) / (dt V^n): Du_c is the scalar q's Du, and mu is
0 where the cell expands, as q is. The linear term ramps in over Du from 0 to s_r c_c
(s_r = :data:`LINEAR_RAMP`, 0.02, the MHD tubes' sensor threshold, so a cell the sensor flags
for a steady compression has all of it): switched on at once, its stress jumped from 0 to
rho h c1 c eps where div u^theta crosses 0, and Newton stalled in the cells that a shear
keeps near it (Brio-Wu on the jittered mesh, Orszag-Tang 128^2: DIVERGED_LOCAL_MIN at
t = 0.08 and 0.21); the quadratic term vanishes there by itself. The force is
that of the Cauchy stress -p I + sigma: F_v = -sum_c sigma_c Abar_cv (the pressure's
sum_c p Abar_cv is the case sigma = -p I), and its work heats the cell,

    e_c^{n+1} += dt sigma_c : H_c / m_c = dt mu_c |sym H_c|^2 / (V_c^n m_c) >= 0,

the same sum as the work -sum_v F_v . dt u^theta_v (whatever mu is), so kinetic + internal
energy stays conserved to the solver's tolerance at theta = 1/2 (tests/test_viscosity.py). In
1D sigma_xx = mu div u = -rho (c1 c Du + c2 Du^2) = -q: the scalar q (a Sod tube with either
form gives the same profile to 1e-10). In a planar compression along x eps has only its xx
entry on any mesh (Abar sums a linear field's vertex values to its exact gradient), so no stress
acts tangential to the shock (Caramana, Shashkov & Whalen 1998), where the scalar q adds q to
sigma_yy too and, varying from cell to cell with h_c, pushes distorted cells' vertices along y;
rigid rotation and translation have eps = 0.

Lagged at u^n instead (mu_c = rho h (c1 c + c2 h |div_c u^n|) where div_c u^n < 0, the
sensor's divergence, else 0; :attr:`Pressure.tensor_lag`, for measuring) the stress is linear in
u^theta: Newton takes 2.0 iterations per step against 2.5-2.95, 10-25 % less CPU, but the
plateaus are worse where the shock enters a cell within the step (its u^n compression is still
small): planar Noh 100 +2.33 % against +1.56 %, Sod 400 L1 1.573e-3 against 1.528e-3
(benchmarks/bench_viscosity.py). The preconditioner's pressure row gets theta dt d(tv x)/dx A A^T
(tv = mu / V^n = ta min(1, ts x) + tb x, x = -div u^theta, ts = h / (s_r c); exact for a
planar compression, where |sym H|^2 = (tr H)^2), as q's linear and quadratic parts do.
"""

from __future__ import annotations

import numpy as np

from flipfem.grid.operators import cell_to_vertex

#: s_r: the compression Du / c over which the tensor viscosity's linear term ramps in (module
#: docstring)
LINEAR_RAMP = 0.02


class Pressure:
    """The ``hydro`` term."""

    name = "hydro"
    #: the tensor viscosity's stiffness in the preconditioner (off only to measure it)
    tensor_pc = True
    #: the tensor viscosity's mu and switch lagged at u^n (True only to measure it)
    tensor_lag = False

    def __init__(self, scene, lm):
        self.gamma = scene.physics.gamma
        self.cell_dofs = lm.cell_dofs
        self.d = lm.dim
        self.c1 = scene.solver.viscosity_linear
        self.c2 = scene.solver.viscosity_quadratic
        self.tensor = scene.solver.viscosity_form == "tensor"

    def begin(self, grid) -> None:
        """Step start: cell masses, energies and volumes (owned cells)."""
        self.m = grid.cell_mass
        self.e0 = grid.cell_energy
        self.v0 = grid.volume0
        # equation-of-state volume r V_c(x), r = V*_c / V_c^n (V*_c: the particles' own volumes
        # deposited like their masses, solver.density = "particle_volume"; else r = 1)
        self.r = (1.0 if grid.particle_volume is None else
                  np.where(grid.particle_volume > 0.0, grid.particle_volume / grid.volume0, 1.0))
        self.qa = self.qb = self.tv = None
        if grid.shocked is not None and grid.shocked.any():   # the cell's own volume there
            self.r = np.where(grid.shocked, 1.0, self.r)
            if (self.c1 > 0.0 or self.c2 > 0.0) and self.tensor:
                # sigma = tv sym(H), tv = mu / V^n = ta min(1, ts x) + tb x, x = max(0,
                # -div u^theta), ts = h / (s_r c); or lagged at u^n (ts = 0, tb = 0: tv = ta;
                # module docstring)
                rho = self.m / self.v0
                h = self.v0 ** (1.0 / self.d)
                flag = grid.shocked.astype(float)
                c = grid.signal_speed
                lin = flag * rho * h * self.c1 * c / self.v0
                quad = flag * rho * h * h * self.c2 / self.v0
                if self.tensor_lag:
                    un = grid.u0[self.cell_dofs]                       # (n, 2^d, d)
                    div = np.einsum("cvi,cvi->c", un, grid.a0) / self.v0
                    self.tv = np.stack([np.where(div < 0.0, lin + quad * np.abs(div), 0.0),
                                        np.zeros_like(lin), np.zeros_like(lin)], axis=1)
                else:
                    ramp = flag * h / (LINEAR_RAMP * np.where(c > 0.0, c, np.inf))
                    self.tv = np.stack([lin, quad, np.where(flag > 0.0, ramp + 1e-300, 0.0)],
                                       axis=1)
                self.tv = np.ascontiguousarray(self.tv)
            elif self.c1 > 0.0 or self.c2 > 0.0:
                # q = qa (x / dt)^2 + qb x / dt, x = max(0, V^n - V^{n+1})
                rho = self.m / self.v0
                jump = self.v0 ** (1.0 / self.d - 1.0)          # h / V^n
                flag = grid.shocked.astype(float)
                self.qa = flag * self.c2 * rho * jump * jump
                self.qb = flag * self.c1 * rho * grid.signal_speed * jump
                self.qab = np.ascontiguousarray(np.stack([self.qa, self.qb], axis=1))
        self.p0 = (self.gamma - 1.0) * self.m * self.e0 / (self.r * self.v0)

    def viscosity(self, v1: np.ndarray, dt: float) -> np.ndarray | float:
        """q_c of the module docstring at V^{n+1} = ``v1`` (0 without shocked cells)."""
        if self.qa is None:
            return 0.0
        x = np.maximum(self.v0 - v1, 0.0) / dt
        return (self.qa * x + self.qb) * x

    def stress_coefficient(self, div: np.ndarray) -> np.ndarray:
        """mu_c / V_c^n at the divergences div_c u^theta = (V^{n+1} - V^n) / (dt V^n)."""
        ta, tb, ts = self.tv.T
        x = np.maximum(-div, 0.0)
        return np.where(ts > 0.0, ta * np.minimum(1.0, ts * x), ta) + tb * x

    def stress(self, geo) -> tuple[np.ndarray, np.ndarray] | None:
        """The tensor viscosity's sigma_c (n, d, d) and H_c (n, d, d) at the geometry ``geo``
        (None without it)."""
        if self.tv is None:
            return None
        H = np.einsum("cvi,cvj->cij", geo.utheta[self.cell_dofs], geo.abar)
        tv = self.stress_coefficient(np.trace(H, axis1=1, axis2=2) / self.v0)
        sigma = tv[:, None, None] * 0.5 * (H + H.transpose(0, 2, 1))
        return sigma, H

    def pressure_star(self, v1: np.ndarray, theta: float) -> np.ndarray:
        g1 = self.gamma - 1.0
        rv1 = self.r * v1
        num = (1.0 - theta) * self.p0 + theta * g1 * self.m * self.e0 / rv1
        return num / (1.0 + theta * g1 * (v1 - self.v0) / rv1)

    def cell_force(self, geo, theta: float, out: np.ndarray) -> None:
        """Add F_v = sum_c (p*_c + q_c) Abar_cv to the local vertex force array ``out``
        (ndofs, d)."""
        self.p_star = self.pressure_star(geo.v1, theta)
        total = self.p_star + self.viscosity(geo.v1, geo.dt)
        minv = 1.0 / np.where(self.m > 0.0, self.m, np.inf)
        self.e1 = self.e0 - total * (geo.v1 - self.v0) * minv
        cell_to_vertex(geo.abar, total, self.cell_dofs, out)
        st = self.stress(geo)
        if st is not None:      # F_v -= sigma_c Abar_cv; its work heats the cell
            sigma, H = st
            self.e1 = self.e1 + geo.dt * np.einsum("cij,cij->c", sigma, H) * minv
            fc = np.einsum("cij,cvj->cvi", sigma, geo.abar)
            d = out.shape[1]
            flat = self.cell_dofs.ravel()
            for i in range(d):
                out[:, i] -= np.bincount(flat, weights=fc[:, :, i].ravel(),
                                         minlength=out.shape[0])

    def pc_blocks(self, a0: np.ndarray, dt: float, theta: float, out: np.ndarray) -> None:
        """Add the acoustic stiffness theta dt^2 sum_c (gamma p_c / V_c) A_cv A_cv^T to the
        d x d vertex blocks ``out`` (ndofs, d, d): the dominant part of -dt dF/du."""
        k = theta * dt * dt * self.gamma * self.p0 / (self.r * self.v0)
        if self.qb is not None:     # the viscosity's linear part: theta dt qb A A^T
            k = k + theta * dt * self.qb
        if self.tv is not None and self.tensor_pc:   # the tensor's: theta dt (mu / V) A A^T
            k = k + theta * dt * self.tv[:, 0]
        blocks = k[:, None, None, None] * a0[:, :, :, None] * a0[:, :, None, :]
        d = a0.shape[2]
        flat = self.cell_dofs.ravel()
        for i in range(d):
            for j in range(d):
                out[:, i, j] += np.bincount(flat, weights=blocks[:, :, i, j].ravel(),
                                            minlength=out.shape[0])

    def sound_speed(self) -> np.ndarray:
        """c_s of the owned cells at the step start."""
        return np.sqrt(self.gamma * self.p0 * self.r * self.v0
                       / np.where(self.m > 0.0, self.m, np.inf))
