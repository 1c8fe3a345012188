"""Shock tubes measured against their exact solution: the run of a Riemann problem along x
(the ``shock_tube`` condition between walls, two cells across) and its errors.

The density profile is the particles' cell deposit m_c / V_c averaged over each column of
cells; the exact one (:func:`flipfem.problems.conditions.hydro.riemann_sample`) is averaged
over each cell (16 points). Figures: the L1 error (1/N) sum_i |rho_i - rho_exact,i| over the
box, the plateau between the contact and the right-moving shock (mean over the middle half of
contact..shock, relative to the exact rho*_R, and its largest deviation), the shock position
(the last cell from the right above the mid density between rho_R and rho*_R) in cells, and the
smallest particle internal energy. Where a wall has reflected a wave into the region of
interest before the end, the L1 error counts only the cells the exact unbounded solution
still describes (:func:`_unbounded_region`).

The MHD tubes (Brio-Wu, Ryu-Jones 2a: :data:`BRIO_WU`, :data:`RYU_JONES_2A`, their scenes x
periodic with the tube's mirror image at the seam) have no exact solver here: they are measured
against converged Athena++ solutions (benchmarks/data/README.md) by :func:`run_mhd_tube`, the
column means of rho, p, u and B along the measured window: plateau means, wave positions, L1
errors of rho and B_y, and the box mean of B_x after every step.

Noh's planar problem and Saltzman's piston (:func:`run_noh_planar`, :func:`run_saltzman`:
cold gas at u = -1 into the wall x = 0, the piston's frame, on a strip or on Saltzman's skewed
mesh, ``mesh.skew``) are measured cell by cell: the plateau against 4, each row of cells' shock
position (its spread across y is the shock's planarity), the y velocity.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.particles import transfer
from flipfem.problems.conditions.hydro import (
    noh_exact,
    riemann_exact,
    riemann_sample,
    sedov_solution,
)
from flipfem.run import simulation

#: Toro's test 1 (Sod 1978): left, right (density, velocity, pressure), gamma, diaphragm, time
SOD = {"left": (1.0, 0.0, 1.0), "right": (0.125, 0.0, 0.1), "gamma": 1.4, "position": 0.5,
       "time": 0.2}


@dataclass(frozen=True)
class TubeMeasurement:
    cells: int
    t: float
    steps: int
    l1_density: float
    l1_from: float               # the L1 error's region starts here (0 unless a wall reflected)
    plateau_error: float         # mean post-shock density / exact rho*_R - 1
    plateau_worst: float         # largest |rho / rho*_R - 1| over the plateau's cells
    shock_error_cells: float     # measured - exact shock position, in cells
    min_energy: float            # smallest particle specific internal energy
    negative_energies: int       # particles with e_p <= 0
    energy_drift: float          # (E(t) - E(0)) / E(0), kinetic + internal of the particles
    cpu_seconds: float
    profile: np.ndarray          # the measured column densities
    exact: np.ndarray            # the exact cell averages


def scene_overrides(problem: dict, cells: int, per_cell: int = 4, cfl: float = 0.5) -> list:
    """``--set`` strings of the ``shock_tube`` run of ``problem`` (as :data:`SOD`) on
    ``cells`` x 2 cells between walls at x = 0, 1."""
    (rl, ul, pl), (rr, ur, pr) = problem["left"], problem["right"]
    return ["initial.kind=shock_tube", "mesh.kind=box", f"mesh.cells=[{cells}, 2]",
            f"mesh.size=[1.0, {2.0 / cells!r}]", "mesh.periodic=[false, true]",
            f"physics.gamma={problem['gamma']!r}", "physics.terms=[\"hydro\"]",
            f"initial.density_left={rl!r}", f"initial.velocity_left={ul!r}",
            f"initial.pressure_left={pl!r}", f"initial.density_right={rr!r}",
            f"initial.velocity_right={ur!r}", f"initial.pressure_right={pr!r}",
            f"initial.position={problem['position']!r}",
            f"particles.per_cell=[{per_cell}, {per_cell}]", f"time.cfl={cfl!r}",
            f"time.end={problem['time']!r}", "output.particles=false"]


def run_tube(problem: dict, cells: int, per_cell: int = 4, cfl: float = 0.5,
             extra=(), scene: str = "sod") -> TubeMeasurement:
    """Run the tube to ``problem["time"]`` and measure it (collective).

    ``scene`` only supplies the sections the overrides leave at their defaults."""
    c0 = time.process_time()
    over = scene_overrides(problem, cells, per_cell, cfl)
    sim = simulation.Simulation(scn.load(scene, [*over, *extra]))
    comm = sim.comm
    end = problem["time"]
    e0 = _energy(sim)
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
    st = sim.store
    lm = sim.lm
    min_e = comm.allreduce(float(st.energy.min()) if len(st) else np.inf, op=MPI.MIN)
    negative = comm.allreduce(int(np.sum(st.energy <= 0.0)), op=MPI.SUM)
    drift = _energy(sim) / e0 - 1.0
    rho = transfer.p2g_cell(lm, st, st.mass)[:, 0] / lm.cell_volumes[: lm.num_owned]
    i = lm.cell_ijk[:, 0]
    prof = comm.allreduce(np.bincount(i, weights=rho, minlength=cells), op=MPI.SUM)
    prof /= comm.allreduce(np.bincount(i, minlength=cells), op=MPI.SUM)
    t, steps = sim.t, sim.step
    sim.destroy()
    return measure_profile(problem, prof, t, steps, min_e, negative, drift,
                           comm.allreduce(time.process_time() - c0, op=MPI.MAX))


@dataclass(frozen=True)
class CellTubeMeasurement:
    cells: int
    rows: int
    t: float
    steps: int
    l1_density: float        # sum_c V_c |rho_c - rho_exact,c| / sum_c V_c, every cell
    plateau_error: float     # mean rho_c / rho*_R - 1 of the cells whose centre lies in the
                             # middle half between the contact and the shock
    plateau_worst: float     # the largest |rho_c / rho*_R - 1| of those cells
    transverse_velocity: float   # the largest particle |v_y| / u* (exact: 0)
    min_energy: float
    negative_energies: int
    energy_drift: float
    cpu_seconds: float


def run_tube_cells(problem: dict, cells: int, rows: int = 4, per_cell: int = 4,
                   cfl: float = 0.5, extra=(), scene: str = "sod") -> CellTubeMeasurement:
    """The tube of :func:`run_tube` on ``cells`` x ``rows`` cells of [0, 1] x [0, rows /
    cells] (y periodic), measured cell by cell, not by logical column, so that it holds on a
    distorted mesh (``extra``: e.g. ``mesh.distortion``, ``mesh.jitter``; the box's n x 2
    has no interior vertex row to move): each cell's density m_c / V_c against the exact
    solution's average over that cell (:func:`flipfem.problems.kinematic.cell_quadrature`,
    8^2 points), the plateau by the cells' centres, and the transverse velocity a planar
    flow must not have (collective)."""
    from flipfem.problems.kinematic import cell_average

    c0 = time.process_time()
    over = [*scene_overrides(problem, cells, per_cell, cfl), f"mesh.cells=[{cells}, {rows}]",
            f"mesh.size=[1.0, {rows / cells!r}]"]
    sim = simulation.Simulation(scn.load(scene, [*over, *extra]))
    comm = sim.comm
    min_e, drift, rho, xm = _run_to(sim, problem["time"], _energy(sim))
    xm = xm[: sim.lm.num_owned, 0]
    st, lm = sim.store, sim.lm
    g, x0, t = problem["gamma"], problem["position"], sim.t
    ex = riemann_exact(problem["left"], problem["right"], g)
    V = lm.cell_volumes[: lm.num_owned]
    exact = cell_average(lm.vertex_coords[lm.cell_vertices][: lm.num_owned], lambda x:
                         riemann_sample(problem["left"], problem["right"], g,
                                        (x[..., 0] - x0) / t)["density"], 8)
    xs, xk = x0 + ex["speed_right"] * sim.t, x0 + ex["u_star"] * sim.t
    band = (xm > xk + 0.25 * (xs - xk)) & (xm < xk + 0.75 * (xs - xk))
    pl = rho[band] / ex["rho_star_right"] - 1.0

    def total(x, op=MPI.SUM):
        return comm.allreduce(x, op=op)

    n_band = total(int(band.sum()))
    out = CellTubeMeasurement(
        cells=cells, rows=rows, t=sim.t, steps=sim.step,
        l1_density=total(float(np.sum(V * np.abs(rho - exact)))) / total(float(V.sum())),
        plateau_error=total(float(pl.sum())) / max(n_band, 1),
        plateau_worst=total(float(np.abs(pl).max()) if pl.size else 0.0, MPI.MAX),
        transverse_velocity=total(float(np.abs(st.velocity[:, 1]).max()) if len(st) else 0.0,
                                  MPI.MAX) / ex["u_star"],
        min_energy=min_e, negative_energies=total(int(np.sum(st.energy <= 0.0))),
        energy_drift=drift, cpu_seconds=total(time.process_time() - c0, MPI.MAX))
    sim.destroy()
    return out


def _energy(sim) -> float:
    st = sim.store
    e = float(np.sum(st.mass * (0.5 * np.sum(st.velocity**2, axis=1) + st.energy)))
    return sim.comm.allreduce(e, op=MPI.SUM)


def measure_profile(problem, prof, t, steps=0, min_energy=np.nan, negative=0, drift=np.nan,
                    cpu=np.nan) -> TubeMeasurement:
    """The figures of a measured column-density profile ``prof`` (N,) at time ``t``."""
    cells = prof.size
    g, x0 = problem["gamma"], problem["position"]
    sub = (np.arange(cells)[:, None] + (np.arange(16) + 0.5)[None] / 16) / cells
    exact = riemann_sample(problem["left"], problem["right"], g,
                           (sub - x0) / t)["density"].mean(axis=1)
    ex = riemann_exact(problem["left"], problem["right"], g)
    xc = (np.arange(cells) + 0.5) / cells
    xs_exact, xc_exact = x0 + ex["speed_right"] * t, x0 + ex["u_star"] * t
    valid = _unbounded_region(problem, ex, t, xc)
    rr, rs = problem["right"][0], ex["rho_star_right"]
    above = np.flatnonzero(prof > 0.5 * (rr + rs))
    xs = xc[above[-1]] if above.size else np.nan
    plateau = (xc > xc_exact + 0.25 * (xs_exact - xc_exact)) & \
              (xc < xc_exact + 0.75 * (xs_exact - xc_exact))
    pl = prof[plateau] / rs - 1.0 if plateau.any() else np.array([np.nan])
    return TubeMeasurement(cells=cells, t=t, steps=steps,
                           l1_density=float(np.mean(np.abs(prof - exact)[valid])),
                           l1_from=float(xc[valid][0] - 0.5 / cells),
                           plateau_error=float(np.mean(pl)),
                           plateau_worst=float(np.max(np.abs(pl))),
                           shock_error_cells=float((xs - xs_exact) * cells),
                           min_energy=min_energy, negative_energies=negative,
                           energy_drift=drift, cpu_seconds=cpu, profile=prof, exact=exact)


def _unbounded_region(problem, ex, t, xc) -> np.ndarray:
    """The cells where the exact solution of the unbounded tube holds at ``t``: all of them,
    unless the left rarefaction's head has reached the wall at x = 0 by then (the Mach 10
    tube: the wave reflected there runs back into the fan), when only the cells right of the
    fan's tail count. (The right-moving shock of the tubes here does not reach x = 1.)"""
    g, x0 = problem["gamma"], problem["position"]
    rl, ul, pl = problem["left"]
    cl = np.sqrt(g * pl / rl)
    if ex["shock_left"] or x0 + (ul - cl) * t > 0.0:
        return np.ones(xc.size, dtype=bool)
    cs = cl * (ex["p_star"] / pl) ** ((g - 1.0) / (2.0 * g))
    return xc > x0 + (ex["u_star"] - cs) * t


def _run_to(sim, t_end: float, e0: float) -> tuple:
    """Advance ``sim`` to ``t_end`` (collective); the smallest particle energy, the energy
    drift from ``e0``, the owned cells' densities m_c / V_c and their centres."""
    while sim.t < t_end * (1 - 1e-12):
        sim.advance(dt_max=t_end - sim.t)
    st, lm = sim.store, sim.lm
    min_e = sim.comm.allreduce(float(st.energy.min()) if len(st) else np.inf, op=MPI.MIN)
    rho = transfer.p2g_cell(lm, st, st.mass)[:, 0] / lm.cell_volumes[: lm.num_owned]
    xc = lm.vertex_coords[lm.cell_vertices].mean(axis=1)
    return min_e, _energy(sim) / e0 - 1.0, rho, xc


@dataclass(frozen=True)
class NohMeasurement:
    cells: int
    t: float
    steps: int
    plateau: float           # mean density over 0.25 r_s < r < 0.75 r_s / the exact
    plateau_worst: float     # largest |rho / exact - 1| of the radial bins there
    axis_density: float      # the density of the cells nearest the centre / the exact (wall
                             # heating: below 1)
    shock_radius: float      # measured / exact
    min_energy: float
    energy_drift: float
    cpu_seconds: float
    radius: np.ndarray       # the radial bins' centres and their mean densities
    profile: np.ndarray


def run_noh(cells: int, t_end: float = 0.6, per_cell: int = 4, cfl: float = 0.5,
            extra=()) -> NohMeasurement:
    """Noh's cylindrical implosion (``noh``, gamma 5/3) on the unit quadrant, n x n cells,
    symmetry walls at x = 0, y = 0 (and walls at x, y = 1, which the cold inflow leaves; at
    t = 0.6 the gas within r < 0.8 has not felt them), to ``t_end`` (collective). Radial
    bins of width 1/n of the cell densities m_c / V_c, against :func:`noh_exact`."""
    c0 = time.process_time()
    sim = simulation.Simulation(scn.load("noh", [f"mesh.cells=[{cells}, {cells}]",
                                                 f"particles.per_cell=[{per_cell}, {per_cell}]",
                                                 f"time.cfl={cfl!r}", f"time.end={t_end!r}",
                                                 *extra]))
    comm = sim.comm
    min_e, drift, rho, xc = _run_to(sim, t_end, _energy(sim))
    r = np.linalg.norm(xc, axis=1)
    nb = cells
    k = np.minimum((r * nb).astype(int), nb - 1)
    sums = comm.allreduce(np.bincount(k, weights=rho, minlength=nb), op=MPI.SUM)
    counts = comm.allreduce(np.bincount(k, minlength=nb).astype(float), op=MPI.SUM)
    t, steps = sim.t, sim.step
    gamma = sim.scene.physics.gamma
    sim.destroy()
    prof = sums / np.maximum(counts, 1.0)
    rb = (np.arange(nb) + 0.5) / nb
    rs = (gamma - 1.0) * t / 2.0
    inside = ((gamma + 1.0) / (gamma - 1.0)) ** 2
    band = (rb > 0.25 * rs) & (rb < 0.75 * rs)
    rel = prof[band] / inside - 1.0
    pre = noh_exact(gamma, 2, t, rs * (1 + 1e-9))
    half = 0.5 * (inside + float(pre))
    out = np.flatnonzero((prof < half) & (rb > 0.25 * rs))
    r_shock = rb[out[0]] if out.size else np.nan
    return NohMeasurement(cells=cells, t=t, steps=steps, plateau=float(np.mean(rel) + 0.0),
                          plateau_worst=float(np.max(np.abs(rel))),
                          axis_density=float(prof[0] / inside),
                          shock_radius=float(r_shock / rs), min_energy=min_e,
                          energy_drift=drift,
                          cpu_seconds=comm.allreduce(time.process_time() - c0, op=MPI.MAX),
                          radius=rb, profile=prof)


@dataclass(frozen=True)
class PlanarNohMeasurement:
    cells: int               # along x (the box [0, 1])
    cells_y: int
    skew: float              # mesh.skew (1: Saltzman's mesh)
    t: float
    steps: int
    plateau: float           # mean density of the cells with 0.25 x_s < x < 0.75 x_s / 4 - 1
    plateau_worst: float     # the largest |rho / 4 - 1| of a cell there
    wall_density: float      # the column next to the wall x = 0, mean density / 4 (wall
                             # heating: below 1)
    ahead_density: float     # the mean density of the stream between x_s + 3 dx and 3 dx
                             # before the uniform stream's end / rho_0 (exact: 1)
    shock_error_cells: float     # mean over the rows of the measured - exact x_s, in dx
    shock_spread_cells: float    # the rows' largest - smallest shock position, in dx
    velocity_y: float        # the largest |v| / U of a cell short of the uniform stream's end
    plateau_velocity: float  # the largest |u| / U of a plateau cell (exact: 0)
    min_energy: float
    energy_drift: float
    cpu_seconds: float
    x: np.ndarray            # the column centres (logical columns) and their mean densities
    profile: np.ndarray
    shock_rows: np.ndarray   # each row's shock position
    cell_x: np.ndarray       # (cells_y, cells): every cell's centre x and density, row by row
    cell_density: np.ndarray


def run_noh_planar(cells: int, cells_y: int = 2, skew: float = 0.0, t_end: float = 0.6,
                   per_cell: int = 4, cfl: float = 0.5, extra=(),
                   scene: str = "noh_planar") -> PlanarNohMeasurement:
    """Noh's planar problem (``noh`` with ``geometry = "planar"``, gamma 5/3): gas at u = -1
    into the wall x = 0 on [0, 1] x [0, cells_y / cells] (the ``noh_planar`` scene: y
    periodic) or, ``scene = "saltzman"``, on [0, 1] x [0, 0.1] between walls with
    ``mesh.skew = skew`` (Saltzman's piston in the piston's frame; ``cells_y`` its cells
    across), to ``t_end`` (collective). The gas shocked by t started within 4 t / 3 of the
    wall: at the default 0.6 inside the uniform stream (the scenes' gas starts to slow at
    x = 0.99, initial.rest_radius: the uniform stream ends at 0.99 - U t = 0.39).

    The cell densities m_c / V_c and velocities (mass-weighted deposits) by logical cell: the
    plateau (cells between a quarter and three quarters of the exact x_s = t / 3, clear of the
    wall-heated cells and of the shock) against 4; each row's shock position, where its
    densities coming from the wall last exceed 2.5 (linear between the cell centres),
    against x_s: the rows' mean error and spread, in cells of width dx = 1 / cells."""
    c0 = time.process_time()
    ly = 0.1 if scene == "saltzman" else cells_y / cells
    over = [f"mesh.cells=[{cells}, {cells_y}]", f"mesh.size=[1.0, {ly!r}]",
            f"particles.per_cell=[{per_cell}, {per_cell}]", f"time.cfl={cfl!r}",
            f"time.end={t_end!r}"]
    if scene == "saltzman":
        over.append(f"mesh.skew={skew!r}")
    sim = simulation.Simulation(scn.load(scene, [*over, *extra]))
    comm, lm = sim.comm, sim.lm
    e0 = _energy(sim)
    while sim.t < t_end * (1 - 1e-12):
        sim.advance(dt_max=t_end - sim.t)
    st = sim.store
    min_e = comm.allreduce(float(st.energy.min()) if len(st) else np.inf, op=MPI.MIN)
    drift = _energy(sim) / e0 - 1.0
    q = transfer.p2g_cell(lm, st, np.column_stack([st.mass, st.mass[:, None] * st.velocity]))
    rho = q[:, 0] / lm.cell_volumes[: lm.num_owned]
    u = q[:, 1:] / np.where(q[:, :1] > 0, q[:, :1], 1.0)
    xc = lm.vertex_coords[lm.cell_vertices].mean(axis=1)[:, 0]
    ijk = lm.cell_ijk
    t, steps = sim.t, sim.step
    gamma, U = sim.scene.physics.gamma, sim.scene.initial.params["speed"]
    rest = sim.scene.initial.params["rest_radius"] - sim.scene.initial.params["rest_width"]
    sim.destroy()
    rho, u, xc, ijk = (np.concatenate(comm.allgather(a)) for a in (rho, u, xc, ijk))
    order = np.lexsort((ijk[:, 0], ijk[:, 1]))
    rho, u, xc = (a[order].reshape(cells_y, cells, *a.shape[1:]) for a in (rho, u, xc))
    xs = U * (gamma - 1.0) * t / 2.0
    inside = (gamma + 1.0) / (gamma - 1.0)
    dx = 1.0 / cells
    band = (xc > 0.25 * xs) & (xc < 0.75 * xs)
    rel = rho[band] / inside - 1.0
    rows = np.array([_last_above(xc[j], rho[j], 0.5 * (inside + 1.0)) for j in range(cells_y)])
    stream = rest - U * t
    ahead = (xc > xs + 3 * dx) & (xc < stream - 3 * dx)
    valid = xc < stream
    return PlanarNohMeasurement(
        cells=cells, cells_y=cells_y, skew=skew, t=t, steps=steps,
        plateau=float(rel.mean()), plateau_worst=float(np.abs(rel).max()),
        wall_density=float(rho[:, 0].mean() / inside),
        ahead_density=float(rho[ahead].mean()) if ahead.any() else np.nan,
        shock_error_cells=float((rows.mean() - xs) / dx),
        shock_spread_cells=float((rows.max() - rows.min()) / dx),
        velocity_y=float(np.abs(u[..., 1][valid]).max() / U),
        plateau_velocity=float(np.linalg.norm(u[band], axis=-1).max() / U),
        min_energy=min_e, energy_drift=drift,
        cpu_seconds=comm.allreduce(time.process_time() - c0, op=MPI.MAX),
        x=xc.mean(axis=0), profile=rho.mean(axis=0), shock_rows=rows, cell_x=xc,
        cell_density=rho)


def run_saltzman(cells: int = 100, skew: float = 1.0, t_end: float = 0.6, per_cell: int = 4,
                 cfl: float = 0.5, extra=()) -> PlanarNohMeasurement:
    """Saltzman's piston (the ``saltzman`` scene) with ``cells`` x ``cells / 10`` cells on
    [0, 1] x [0, 0.1] and ``mesh.skew = skew`` (1: Saltzman's mesh; 0: the same box
    unskewed): :func:`run_noh_planar` (collective)."""
    return run_noh_planar(cells, max(cells // 10, 1), skew, t_end, per_cell, cfl, extra,
                          scene="saltzman")


def _last_above(x: np.ndarray, f: np.ndarray, level: float) -> float:
    """Where f, through the points (x, f) in increasing x, last falls below ``level`` (linear
    between the points; nan if it never reaches it)."""
    above = np.flatnonzero(f >= level)
    if not above.size:
        return np.nan
    i = above[-1]
    if i + 1 >= len(f):
        return float(x[i])
    return float(x[i] + (f[i] - level) / (f[i] - f[i + 1]) * (x[i + 1] - x[i]))


@dataclass(frozen=True)
class SedovMeasurement:
    cells: int
    t: float
    steps: int
    energy: float            # the blast's energy E as deposited (2^d x the corner's share)
    shock_radius: float      # measured / exact R(t) (all angles)
    axis_radius: float       # measured / exact, the cells within 22.5 degrees of the walls
    diagonal_radius: float   # measured / exact, the cells between 22.5 and 67.5 degrees
    peak_density: float      # the radial bins' largest density / the exact (gamma+1)/(gamma-1)
    l1_density: float        # mean |rho - rho_exact| / rho_0 over the cells within 1.2 R
    ahead_density: float     # the smallest bin density between the front and 1.25 R / rho_0
                             # (the gas the shock has not reached: exactly 1)
    min_energy: float
    energy_drift: float
    cpu_seconds: float
    radius: np.ndarray       # the radial bins' centres and their mean densities
    profile: np.ndarray


def _front(rb: np.ndarray, prof: np.ndarray, ambient: float) -> float:
    """The radius at which the binned density, coming in from outside, first reaches half
    way between the ambient density and its peak (linear between the bins)."""
    return _last_above(rb, prof, 0.5 * (ambient + float(prof.max())))


def run_sedov(cells: int, per_cell: int = 4, cfl: float = 0.5, t_end: float | None = None,
              extra=()) -> SedovMeasurement:
    """Sedov's cylindrical blast (``sedov``, gamma 1.4) on the unit quadrant, n x n cells,
    symmetry walls at x = 0, y = 0, to ``t_end`` (the scene's 0.5 by default; collective).
    The cell densities m_c / V_c in radial bins of width 1/n: the front (:func:`_front`) of
    all cells, of those near the walls and of those near the diagonal, against
    :meth:`SedovSolution.radius` of the energy actually deposited (the particles' internal
    energy at t = 0 above the ambient gas's, times 2^d: the particles sample the deposit's
    disc)."""
    c0 = time.process_time()
    sim = simulation.Simulation(scn.load("sedov", [f"mesh.cells=[{cells}, {cells}]",
                                                   f"particles.per_cell=[{per_cell}, {per_cell}]",
                                                   f"time.cfl={cfl!r}", *extra]))
    comm, sc = sim.comm, sim.scene
    t_end = sc.time.end if t_end is None else t_end
    gamma, d = sc.physics.gamma, sim.lm.dim
    ini = sc.initial.params
    e0 = _energy(sim)
    box = float(np.prod(sc.mesh.size))
    blast = 2.0 ** d * (e0 - ini["pressure"] * box / (gamma - 1.0))
    min_e, drift, rho, xc = _run_to(sim, t_end, e0)
    r = np.linalg.norm(xc, axis=1)
    angle = np.degrees(np.arctan2(xc[:, 1], xc[:, 0]))
    t, steps = sim.t, sim.step
    sim.destroy()
    exact = sedov_solution(gamma, d)
    R = exact.radius(t, blast, ini["density"])
    nb = cells
    k = np.minimum((r * nb).astype(int), nb - 1)
    rb = (np.arange(nb) + 0.5) / nb

    def binned(mask):
        sums = comm.allreduce(np.bincount(k[mask], weights=rho[mask], minlength=nb), op=MPI.SUM)
        n = comm.allreduce(np.bincount(k[mask], minlength=nb).astype(float), op=MPI.SUM)
        return sums / np.maximum(n, 1.0)

    prof = binned(np.ones(len(r), bool))
    axis = binned((angle < 22.5) | (angle > 67.5))
    diagonal = binned((angle >= 22.5) & (angle <= 67.5))
    near = r < 1.2 * R
    err = comm.allreduce(float(np.abs(rho - exact.density(r, t, blast, ini["density"]))[near]
                               .sum()), op=MPI.SUM)
    count = comm.allreduce(int(near.sum()), op=MPI.SUM)
    rho0 = ini["density"]
    front = _front(rb, prof, rho0)
    ahead = (rb > front + 1.0 / nb) & (rb < 1.25 * R)
    return SedovMeasurement(
        cells=cells, t=t, steps=steps, energy=blast, shock_radius=front / R,
        ahead_density=float(prof[ahead].min()) / rho0 if ahead.any() else np.nan,
        axis_radius=_front(rb, axis, rho0) / R, diagonal_radius=_front(rb, diagonal, rho0) / R,
        peak_density=float(prof.max()) / (rho0 * (gamma + 1.0) / (gamma - 1.0)),
        l1_density=err / max(count, 1) / rho0, min_energy=min_e, energy_drift=drift,
        cpu_seconds=comm.allreduce(time.process_time() - c0, op=MPI.MAX), radius=rb,
        profile=prof)


# -- MHD shock tubes against a converged reference -----------------------------------------------
#: The MHD tubes. ``window``: the left end of the measured window in the scene's box (its length
#: is 1, the reference's [0, 1] with the plane at 0.5); ``plateaus``: named intervals of the
#: reference's x between the waves (their mean states are compared); ``waves``: name ->
#: (variable, plateau left of it, plateau right of it): the wave's position is where the
#: variable crosses half way between the two plateaus' reference values (first crossing from
#: the left, searched between the plateaus, linear between the columns). The intervals were
#: read off the references (benchmarks/data/README.md).
BRIO_WU = {"scene": "brio_wu", "reference": "brio_wu_athena.npz", "window": 0.5, "length": 2.0,
           "time": 0.1, "field_x": 0.75, "dim": 2,
           "plateaus": {"left": (0.05, 0.28), "rarefaction | compound": (0.43, 0.46),
                        "compound | contact": (0.495, 0.535),
                        "contact | slow shock": (0.575, 0.625),
                        "slow shock | rarefaction": (0.67, 0.80), "right": (0.9, 0.98)},
           "waves": {"fast rarefaction (left)": ("rho", "left", "rarefaction | compound"),
                     "slow compound": ("by", "rarefaction | compound", "compound | contact"),
                     "contact": ("rho", "compound | contact", "contact | slow shock"),
                     "slow shock": ("rho", "contact | slow shock", "slow shock | rarefaction"),
                     "fast rarefaction (right)": ("by", "slow shock | rarefaction", "right")}}
RYU_JONES_2A = {"scene": "ryu_jones_2a", "reference": "ryu_jones_2a_athena.npz", "window": 0.7,
                "length": 2.4, "time": 0.2, "field_x": 2.0 / np.sqrt(4.0 * np.pi), "dim": 3,
                "plateaus": {"left": (0.05, 0.28), "fast | rotational": (0.33, 0.51),
                             "slow shock | contact": (0.565, 0.60),
                             "contact | slow shock": (0.63, 0.665),
                             "rotational | fast": (0.73, 0.93), "right": (0.97, 0.995)},
                "waves": {"fast shock (left)": ("rho", "left", "fast | rotational"),
                          "rotational (left)": ("w", "fast | rotational",
                                                "slow shock | contact"),
                          "slow shock (left)": ("rho", "fast | rotational",
                                                "slow shock | contact"),
                          "contact": ("rho", "slow shock | contact", "contact | slow shock"),
                          "slow shock (right)": ("rho", "contact | slow shock",
                                                 "rotational | fast"),
                          "rotational (right)": ("w", "contact | slow shock",
                                                 "rotational | fast"),
                          "fast shock (right)": ("rho", "rotational | fast", "right")}}
#: the profiles compared: name -> (flipfem's cell quantity, its index)
MHD_VARIABLES = ("rho", "p", "u", "v", "w", "by", "bz")


@dataclass(frozen=True)
class MHDTubeMeasurement:
    cells: int                   # columns along the window (the reference's [0, 1])
    t: float
    steps: int
    x: np.ndarray                # the window's column centres in the reference's x
    profile: dict                # variable -> the window's column means
    reference: dict              # variable -> the reference averaged onto the same columns
    plateaus: dict               # plateau -> variable -> (measured, reference)
    plateau_worst: float         # largest plateau error of rho, p, B_y (B_z) (see _plateau_error)
    waves: dict                  # wave -> (measured x, reference x)
    l1_density: float            # (1/N) sum |rho - rho_ref| over the window
    l1_field_y: float            # the same of B_y
    field_x_drift: float         # largest |<B_x>(t) - B_x(0)| over the steps, <.> the box mean
    field_x_spread: float        # largest |B_x - B_x(0)| of a cell at the end
    min_energy: float
    cpu_seconds: float


def load_reference(path) -> dict:
    """A stored reference (benchmarks/data/*_athena.npz): the cell averages ``rho``, ``p``,
    ``u``, ``v``, ``w``, ``by``, ``bz`` on equal cells of [0, 1], and ``time``, ``gamma``,
    ``field_x``."""
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def block_average(values: np.ndarray, cells: int) -> np.ndarray:
    """The cell averages of the piecewise constant ``values`` (equal cells of [0, 1]) on
    ``cells`` equal cells (exact: the integral's linear interpolation between the edges)."""
    n = values.size
    F = np.concatenate([[0.0], np.cumsum(values)]) / n
    return np.diff(np.interp(np.linspace(0.0, 1.0, cells + 1), np.linspace(0.0, 1.0, n + 1), F)
                   ) * cells


def mhd_overrides(problem: dict, cells: int, per_cell: int = 4) -> list:
    """``--set`` strings of ``problem``'s scene with ``cells`` columns along the window (the
    box, ``problem["length"]`` long, has that many per unit length), two across in y (one in z
    of a 3D scene), square cells."""
    n = round(cells * problem["length"])
    h = 1.0 / cells
    if problem["dim"] == 2:
        mesh = [f"mesh.cells=[{n}, 2]", f"mesh.size=[{problem['length']!r}, {2 * h!r}]",
                f"particles.per_cell=[{per_cell}, {per_cell}]"]
    else:
        mesh = [f"mesh.cells=[{n}, 2, 1]",
                f"mesh.size=[{problem['length']!r}, {2 * h!r}, {h!r}]",
                f"particles.per_cell=[{per_cell}, {per_cell}, 1]"]
    return [*mesh, f"time.end={problem['time']!r}"]


def run_mhd_tube(problem: dict, cells: int, reference: dict, per_cell: int = 4,
                 extra=()) -> MHDTubeMeasurement:
    """Run ``problem`` (:data:`BRIO_WU`, :data:`RYU_JONES_2A`) with ``cells`` columns along
    the measured window to its time, recording the box mean of B_x after every step, and
    measure the window against ``reference`` (:func:`load_reference`; collective)."""
    c0 = time.process_time()
    sim = simulation.Simulation(scn.load(problem["scene"],
                                         [*mhd_overrides(problem, cells, per_cell), *extra]))
    comm, lm = sim.comm, sim.lm
    end, bx0 = problem["time"], problem["field_x"]
    V = lm.cell_volumes[: lm.num_owned]
    box = comm.allreduce(float(V.sum()), op=MPI.SUM)
    drift = 0.0
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
        bx = comm.allreduce(float(V @ sim.field()[:, 0]), op=MPI.SUM) / box
        drift = max(drift, abs(bx - bx0))
    st = sim.store
    B = sim.field()
    spread = comm.allreduce(float(np.abs(B[:, 0] - bx0).max()), op=MPI.MAX)
    min_e = comm.allreduce(float(st.energy.min()) if len(st) else np.inf, op=MPI.MIN)
    d = lm.dim
    q = transfer.p2g_cell(lm, st, np.column_stack([st.mass, st.mass * st.energy,
                                                   st.mass[:, None] * st.velocity]),
                          sim.scene.particles.cell_shape)
    m = np.where(q[:, 0] > 0, q[:, 0], 1.0)
    gamma = sim.scene.physics.gamma
    cols = {"rho": q[:, 0] / V, "p": (gamma - 1.0) * q[:, 1] / V,
            **{k: q[:, 2 + a] / m for a, k in enumerate("uvw"[:d])},
            **{k: B[:, 1 + a] for a, k in enumerate(("by", "bz")[: d - 1])}}
    nbox = round(cells * problem["length"])
    i = lm.cell_ijk[:, 0]
    count = comm.allreduce(np.bincount(i, minlength=nbox).astype(float), op=MPI.SUM)
    prof = {k: comm.allreduce(np.bincount(i, weights=v, minlength=nbox), op=MPI.SUM) / count
            for k, v in cols.items()}
    t, steps = sim.t, sim.step
    sim.destroy()
    i0 = round(problem["window"] * cells)
    prof = {k: v[i0: i0 + cells] for k, v in prof.items()}
    return measure_mhd_profile(problem, prof, reference, t, steps, drift, spread, min_e,
                               comm.allreduce(time.process_time() - c0, op=MPI.MAX))


@dataclass(frozen=True)
class CellMHDTubeMeasurement:
    cells: int               # columns per unit length (the window's)
    rows: int
    t: float
    steps: int
    l1_density: float        # sum_c V_c |rho_c - rho_ref,c| / sum_c V_c over the window's cells
    plateau_worst: float     # the largest plateau error of rho, p, B_y, B_z (_plateau_error)
    plateaus: dict           # name -> variable -> (measured, reference) means over the cells
    field_x_spread: float    # max_c |B_x - B_x0| (exact: 0)
    min_energy: float
    cpu_seconds: float


def run_mhd_tube_cells(problem: dict, cells: int, reference: dict, rows: int = 4,
                       per_cell: int = 4, extra=()) -> CellMHDTubeMeasurement:
    """The MHD tube of :func:`run_mhd_tube` on ``rows`` cells across (the box's two rows have
    no interior vertex row for ``mesh.distortion`` or ``mesh.jitter`` to move), measured cell
    by cell so that it holds on a distorted mesh: each window cell's values against the
    reference's average over that cell (8^d points of
    :func:`flipfem.problems.kinematic.cell_quadrature` in the piecewise-constant reference),
    the plateaus over the cells whose centre lies in them (collective)."""
    from flipfem.problems.kinematic import cell_quadrature

    c0 = time.process_time()
    h, d = 1.0 / cells, problem["dim"]
    over = mhd_overrides(problem, cells, per_cell)
    n = round(cells * problem["length"])
    if d == 2:
        over += [f"mesh.cells=[{n}, {rows}]", f"mesh.size=[{problem['length']!r}, {rows * h!r}]"]
    else:
        over += [f"mesh.cells=[{n}, {rows}, 1]",
                 f"mesh.size=[{problem['length']!r}, {rows * h!r}, {h!r}]"]
    sim = simulation.Simulation(scn.load(problem["scene"], [*over, *extra]))
    comm, lm, end = sim.comm, sim.lm, problem["time"]
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
    st, B = sim.store, sim.field()
    V = lm.cell_volumes[: lm.num_owned]
    q = transfer.p2g_cell(lm, st, np.column_stack([st.mass, st.mass * st.energy]),
                          sim.scene.particles.cell_shape)
    gamma = sim.scene.physics.gamma
    cols = {"rho": q[:, 0] / V, "p": (gamma - 1.0) * q[:, 1] / V,
            **{k: B[:, 1 + a] for a, k in enumerate(("by", "bz")[: d - 1])}}
    xc = lm.vertex_coords[lm.cell_vertices][: lm.num_owned]
    xq, wq = cell_quadrature(xc, 8 if d == 2 else 4)
    xr = xq[..., 0] - problem["window"]           # the reference's coordinate, [0, 1]
    inside = (xr.min(axis=1) >= 0.0) & (xr.max(axis=1) <= 1.0)
    ref = {}
    for k in cols:
        r = reference[k]
        vals = r[np.clip((xr * r.size).astype(int), 0, r.size - 1)]
        ref[k] = np.sum(wq * vals, axis=1) / np.sum(wq, axis=1)

    def total(x, op=MPI.SUM):
        return comm.allreduce(x, op=op)

    Vin = V * inside
    l1 = total(float(Vin @ np.abs(cols["rho"] - ref["rho"]))) / total(float(Vin.sum()))
    xm = xc.mean(axis=1)[:, 0] - problem["window"]
    plateaus, worst = {}, 0.0
    for name, (a, b) in problem["plateaus"].items():
        w = V * ((xm > a) & (xm < b))
        vol = total(float(w.sum()))
        row = {}
        for k in cols:
            mv, rv = total(float(w @ cols[k])) / vol, total(float(w @ ref[k])) / vol
            row[k] = (mv, rv)
            scale = float(np.abs(reference[k]).max())
            if abs(rv) > 0.1 * scale:
                worst = max(worst, abs(_plateau_error(k, mv, rv, scale)))
        plateaus[name] = row
    out = CellMHDTubeMeasurement(
        cells=cells, rows=rows, t=sim.t, steps=sim.step, l1_density=l1, plateau_worst=worst,
        plateaus=plateaus,
        field_x_spread=total(float(np.abs(B[:, 0] - problem["field_x"]).max()), MPI.MAX),
        min_energy=total(float(st.energy.min()) if len(st) else np.inf, MPI.MIN),
        cpu_seconds=total(time.process_time() - c0, MPI.MAX))
    sim.destroy()
    return out


def _plateau_error(var: str, measured: float, ref: float, scale: float) -> float:
    """(measured - reference) / max(|reference|, scale / 10), ``scale`` the variable's largest
    |value| in the reference window: relative, except for a component that is near zero
    there (v, w, B_z of Brio-Wu), whose error is relative to a tenth of its scale."""
    return (measured - ref) / max(abs(ref), 0.1 * scale, 1e-300)


def _crossing(x: np.ndarray, f: np.ndarray, level: float, lo: float, hi: float) -> float:
    """The first x in [lo, hi] where the piecewise-linear f through (x, f) crosses ``level``."""
    k = np.flatnonzero((x >= lo) & (x <= hi))
    if k.size < 2:
        return np.nan
    g = f[k] - level
    s = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
    if not s.size:
        return np.nan
    j = s[0]
    return float(x[k[j]] + g[j] / (g[j] - g[j + 1]) * (x[k[j + 1]] - x[k[j]]))


def measure_mhd_profile(problem: dict, prof: dict, reference: dict, t: float, steps: int = 0,
                        drift: float = np.nan, spread: float = np.nan,
                        min_energy: float = np.nan, cpu: float = np.nan
                        ) -> MHDTubeMeasurement:
    """The figures of the window's column means ``prof`` (variable -> (N,)) against the
    reference averaged onto the same N columns (:func:`block_average`)."""
    cells = prof["rho"].size
    x = (np.arange(cells) + 0.5) / cells
    ref = {k: block_average(reference[k], cells) for k in prof}
    plateaus, worst = {}, 0.0
    for name, (a, b) in problem["plateaus"].items():
        inside = (x > a) & (x < b)
        row = {}
        for k in prof:
            mv, rv = float(prof[k][inside].mean()), float(ref[k][inside].mean())
            row[k] = (mv, rv)
            if k in ("rho", "p", "by", "bz"):
                err = _plateau_error(k, mv, rv, float(np.abs(ref[k]).max()))
                if abs(rv) > 0.1 * float(np.abs(ref[k]).max()):
                    worst = max(worst, abs(err))
        plateaus[name] = row
    waves = {}
    for name, (k, left, right) in problem["waves"].items():
        (la, lb), (ra, rb) = problem["plateaus"][left], problem["plateaus"][right]
        level = 0.5 * (plateaus[left][k][1] + plateaus[right][k][1])
        waves[name] = (_crossing(x, prof[k], level, 0.5 * (la + lb), 0.5 * (ra + rb)),
                       _crossing(x, ref[k], level, 0.5 * (la + lb), 0.5 * (ra + rb)))
    return MHDTubeMeasurement(
        cells=cells, t=t, steps=steps, x=x, profile=prof, reference=ref, plateaus=plateaus,
        plateau_worst=worst, waves=waves,
        l1_density=float(np.mean(np.abs(prof["rho"] - ref["rho"]))),
        l1_field_y=float(np.mean(np.abs(prof["by"] - ref["by"]))),
        field_x_drift=drift, field_x_spread=spread, min_energy=min_energy, cpu_seconds=cpu)
