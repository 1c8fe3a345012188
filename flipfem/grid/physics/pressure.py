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
the solver's tolerance (q (V^n - V^{n+1}) >= 0 is heat). A scalar q, not a tensor one: the
sensor keeps it to the cells of a shock, where the compression is along the shock normal, so
it adds no pressure tangential to the shock front that a tensor q would avoid elsewhere.

Tensor form (``solver.viscosity_form = "tensor"``, same c1, c2): in the shocked cells a
viscous stress instead of q. With H_c = sum_v u^theta_v (x) Abar_cv (H_c / V_c the cell's
velocity gradient at the step's geometry),

    eps_c = sym(H_c) / V_c^n,   sigma_c = mu_c eps_c,
    mu_c = rho_c h_c (c1 c_c + c2 h_c |div_c u^n|)   where div_c u^n < 0, else 0,

div_c u^n = sum_v u^n_v . A^n_cv / V^n the sensor's step-start divergence: mu (and whether the
cell is compressed) is lagged at u^n like the sensor, so the stress is linear in u^theta and the
residual stays smooth (a switch at u^theta would make it non-differentiable where a cell's
compression changes sign within a Newton solve). The force is that of the Cauchy stress
-p I + sigma: F_v = -sum_c sigma_c Abar_cv (the pressure's sum_c p Abar_cv is the case sigma =
-p I), and its work heats the cell,

    e_c^{n+1} += dt sigma_c : H_c / m_c = dt mu_c |sym H_c|^2 / (V_c^n m_c) >= 0,

the same sum as the work -sum_v F_v . dt u^theta_v, so kinetic + internal energy stays
conserved to the solver's tolerance at theta = 1/2. In 1D sigma_xx = -rho (c1 c Du + c2 Du^2)
with Du = -div u h: the scalar q (its Du^2 lagged to Du^n Du). In a planar compression along x
eps has only its xx entry on any mesh (Abar sums to the exact velocity gradient of a linear
field), so no stress acts tangential to the shock (Caramana, Shashkov & Whalen 1998), where the
scalar q adds q to sigma_yy too; rigid rotation and translation have eps = 0. The
preconditioner's pressure row gets theta dt mu / V^n (exact for a planar compression, where
|sym H|^2 = (tr H)^2).
"""

from __future__ import annotations

import numpy as np

from flipfem.grid.operators import cell_to_vertex


class Pressure:
    """The ``hydro`` term."""

    name = "hydro"
    #: the tensor viscosity's stiffness in the preconditioner (off only to measure it)
    tensor_pc = True

    def __init__(self, scene, lm):
        self.gamma = scene.physics.gamma
        self.cell_dofs = lm.cell_dofs
        self.d = lm.dim
        self.c1 = scene.solver.viscosity_linear
        self.c2 = scene.solver.viscosity_quadratic
        self.tensor = getattr(scene.solver, "viscosity_form", "scalar") == "tensor"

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
                # sigma = tv sym(H), tv = mu / V^n, mu lagged at u^n (module docstring)
                un = grid.u0[self.cell_dofs]                       # (n, 2^d, d)
                div = np.einsum("cvi,cvi->c", un, grid.a0) / self.v0
                rho = self.m / self.v0
                h = self.v0 ** (1.0 / self.d)
                mu = rho * h * (self.c1 * grid.signal_speed + self.c2 * h * np.abs(div))
                self.tv = np.where(grid.shocked & (div < 0.0), mu / self.v0, 0.0)
                self.tvq = np.ascontiguousarray(self.tv[:, None])   # the fused path's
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

    def stress(self, geo) -> tuple[np.ndarray, np.ndarray] | None:
        """The tensor viscosity's sigma_c (n, d, d) and H_c (n, d, d) at the geometry ``geo``
        (None without it)."""
        if self.tv is None:
            return None
        H = np.einsum("cvi,cvj->cij", geo.utheta[self.cell_dofs], geo.abar)
        sigma = self.tv[:, None, None] * 0.5 * (H + H.transpose(0, 2, 1))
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
            k = k + theta * dt * self.tv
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
