"""What a run of the magnetopause scene writes besides the standard diagnostics: the growth of
the Kelvin-Helmholtz mode against latitude beside local linear theory, the parallel current
and vorticity, the magnetic helicity per hemisphere, the normal flux through the layer's
mid-plane, and slices of the field (:mod:`flipfem.problems.conditions.magnetopause`).

Per latitude band j (equal bands zeta in [zeta_j, zeta_j+1) along z, an odd number so one is
centred on the equator) and diagnostics row:

    a_j = sum_{p in j} m_p u_{y,p} exp(-i k x_p) / sum_{p in j} m_p      (the mode coefficient)
    (J . B)_j = sum_{c in j} V_c B_c . (Pi J)_c,  (B . omega)_j = sum_{c in j} V_c B_c . omega_c,
    (A . B)_j = sum_{c in j} V_c B_c . (Pi A)_c

(cells by their centre's z; Pi the mean over the cell's vertices; J_v = (C B)_v / V_v and A
the Coulomb potential with n x A = 0 on the walls, as in
:class:`flipfem.run.diagnostics.FieldDiagnostics` and :class:`flipfem.field.helicity.Helicity`;
omega_c = (1/V_c) sum_v A_cv x u_v from the lumped vertex velocity u_v = (sum_p m_p u_p S_v) /
(sum_p m_p S_v)). The growth rate of band j is the least-squares slope of ln|a_j| over the
window the equatorial band's history gives (:func:`flipfem.run.plot.linear_window`), beside the
local theory rate (:func:`flipfem.problems.conditions.magnetopause.local_rate`) at the band's
centre.

The normal flux through the mid-plane y = y_mid, half the unsigned flux,

    Phi_n = (1/2) int |B_y| dx dz = (1/2) sum_c w_c |B_{y,c}| V_c / h_{y,c},

(w_c = 1 for a cell that straddles the plane, 1/2 for each of the two layers that meet at it)
measures how far the field lines have been carried across the layer; it is zero initially
(B = B0 e_z) and in ideal MHD it is field-line bending, not reconnection (the flux tubes keep
their connectivity); a change of connectivity needs the resistive term.

Helicity budget: dH/dt = -2 int eta J . B - surface terms; here the surface terms vanish
identically: x and z are periodic, and on the walls y = +-L_y/2 B . n = 0 (the projection) and
n x A = 0 (the gauge), so (phi B + E x A) . n = phi B_y + E . (A x n) = 0. The run draws H(t) -
H(0) against the resistive change (diagnostics column helicity_resistive, the sum of -2 dt int
E . B) and their difference, what the ideal step and the transfers change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mpi4py import MPI

#: diagnostics.csv columns of the scene's row (:meth:`Recorder.row`)
COLUMNS = ("normal_flux", "normal_field_max", "jpar_rms", "jdotb_north", "jdotb_south",
           "bomega_north", "bomega_south", "omegapar_rms", "helicity_north", "helicity_south",
           "mode_equator")

#: the number of slice records (t = 0, ..., the end)
SLICE_RECORDS = 3


def recorder(sim):
    """The scene-specific recorder of ``sim``, or None (collective)."""
    if sim.scene.initial.kind == "magnetopause" and sim.lm.dim == 3:
        return Recorder(sim)
    return None


def band_count(nz: int) -> int:
    """Odd number of latitude bands: at most min(nz, 16) (one centred on the equator)."""
    n = min(int(nz), 16)
    return n if n % 2 else n - 1


class Recorder:
    """Latitude-resolved mode coefficients, parallel current and vorticity, hemisphere
    helicity, mid-plane normal flux (collective ``row``; rank 0 writes)."""

    def __init__(self, sim):
        from dolfinx import fem

        from flipfem.grid import operators
        from flipfem.problems import conditions
        from flipfem.problems.conditions import magnetopause as mp

        self.sim = sim
        lm = sim.lm
        self.comm = lm.comm
        sc = sim.scene
        self.params = sc.initial.params
        self.ctx = conditions.context(sc, lm)
        self.k = 2.0 * np.pi * self.params["mode"] / self.ctx.size[mp.FLOW]
        lo, hi = self.ctx.lo, self.ctx.hi
        self.z_mid = 0.5 * (lo[mp.ALONG] + hi[mp.ALONG])
        self.y_mid = 0.5 * (lo[mp.ACROSS] + hi[mp.ACROSS])
        nb = band_count(lm.ncells[mp.ALONG])
        self.edges = np.linspace(lo[mp.ALONG], hi[mp.ALONG], nb + 1)
        self.centres = 0.5 * (self.edges[1:] + self.edges[:-1]) - self.z_mid
        xc = lm.vertex_coords[lm.cell_vertices]
        self.V, self.A = operators.volume_gradients(xc)
        centre = xc.mean(axis=1)
        self.cell_band = np.clip(np.searchsorted(self.edges, centre[:, mp.ALONG], "right") - 1,
                                 0, nb - 1)
        ylo, yhi = xc[:, :, mp.ACROSS].min(axis=1), xc[:, :, mp.ACROSS].max(axis=1)
        tol = 1e-9 * (hi[mp.ACROSS] - lo[mp.ACROSS])
        inside = (ylo < self.y_mid - tol) & (yhi > self.y_mid + tol)
        touch = (np.abs(ylo - self.y_mid) <= tol) | (np.abs(yhi - self.y_mid) <= tol)
        self.mid_weight = np.where(inside, 1.0, np.where(touch, 0.5, 0.0)) * self.V / (yhi - ylo)
        self.north = centre[:, mp.ALONG] > self.z_mid
        self._m = fem.Function(lm.Q1)
        self._mom = fem.Function(lm.vector_space("Q1"))
        self.times: list[float] = []
        self.bands: list[dict] = []
        self.slices: list[dict] = []
        self.slice_times = np.linspace(0.0, sc.time.end, SLICE_RECORDS)

    # -- one row ---------------------------------------------------------------------------
    def _vorticity(self) -> np.ndarray:
        """omega_c = (1/V_c) sum_v A_cv x u_v, u_v the lumped vertex velocity, (n_cells, 3)."""
        from flipfem.particles import transfer

        lm, st = self.sim.lm, self.sim.store
        transfer.lumped_mass(lm, st, self._m)
        transfer.p2g_vertex(lm, st, st.mass[:, None] * st.velocity, self._mom)
        mv = self._m.x.array
        u = self._mom.x.array.reshape(-1, 3) / np.where(mv > 0, mv, 1.0)[:, None]
        return np.cross(self.A, u[lm.cell_dofs]).sum(axis=1) / self.V[:, None]

    def _mode_bands(self) -> np.ndarray:
        """a_j of v_y at k e_x per band (complex, (nb,)) (collective)."""
        from flipfem.problems.conditions.magnetopause import ACROSS, ALONG, FLOW

        st = self.sim.store
        nb = len(self.centres)
        band = np.clip(np.searchsorted(self.edges, st.x[:, ALONG], "right") - 1, 0, nb - 1)
        w = st.mass * st.velocity[:, ACROSS] * np.exp(-1j * self.k * st.x[:, FLOW])
        local = np.concatenate([np.bincount(band, w.real, nb), np.bincount(band, w.imag, nb),
                                np.bincount(band, st.mass, nb)])
        g = np.empty_like(local)
        self.comm.Allreduce(local, g, op=MPI.SUM)
        return (g[:nb] + 1j * g[nb:2 * nb]) / np.where(g[2 * nb:] > 0, g[2 * nb:], 1.0)

    def row(self) -> dict:
        """The scene's diagnostics columns at the current state; records the band profiles
        (and a slice record when one is due) (collective; after ``sim.totals()``)."""
        from flipfem.problems.conditions.magnetopause import ACROSS

        sim = self.sim
        B = sim.last_field
        if B is None:
            B, _ = sim.transfer.magnetic_field(sim.store)
        fd = sim._fields
        lm = sim.lm
        J = fd.current(B)
        Jc = J[lm.cell_dofs].mean(axis=1)
        w = self._vorticity()
        hel = fd.helicity
        apot = fd.potential_dot(B, "potential") if hel is not None else None
        Ac = apot[lm.cell_dofs].mean(axis=1) if apot is not None else None
        jb = np.sum(B * Jc, axis=1) * self.V
        bw = np.sum(B * w, axis=1) * self.V
        ab = (np.sum(B * Ac, axis=1) * self.V if Ac is not None
              else np.full_like(jb, np.nan if hel is not None else 0.0))  # NaN: A failed
        b2 = np.maximum(np.sum(B * B, axis=1), 1e-300)
        nb = len(self.centres)
        per_band = np.concatenate([np.bincount(self.cell_band, q, nb) for q in (jb, bw, ab)])
        sums = np.array([np.sum(self.mid_weight * np.abs(B[:, ACROSS])) * 0.5,
                         np.sum(jb[self.north]), np.sum(jb[~self.north]),
                         np.sum(bw[self.north]), np.sum(bw[~self.north]),
                         np.sum(ab[self.north]), np.sum(ab[~self.north]),
                         np.sum(self.V * np.sum(B * Jc, axis=1) ** 2 / b2),
                         np.sum(self.V * np.sum(B * w, axis=1) ** 2 / b2), np.sum(self.V)])
        local = np.concatenate([sums, per_band])
        g = np.empty_like(local)
        self.comm.Allreduce(local, g, op=MPI.SUM)
        on_mid = self.mid_weight > 0
        bymax = self.comm.allreduce(float(np.abs(B[on_mid, ACROSS]).max()) if on_mid.any()
                                    else 0.0, op=MPI.MAX)
        a = self._mode_bands()
        s = g[10:]
        self.times.append(sim.t)
        self.bands.append({"a": a, "jdotb": s[:nb], "bomega": s[nb:2 * nb],
                           "helicity": s[2 * nb:]})
        if self._slice_due():
            self._record_slice(B, Jc)
        return {"normal_flux": g[0], "normal_field_max": bymax, "jpar_rms": np.sqrt(g[7] / g[9]),
                "jdotb_north": g[1], "jdotb_south": g[2], "bomega_north": g[3],
                "bomega_south": g[4], "omegapar_rms": np.sqrt(g[8] / g[9]),
                "helicity_north": g[5], "helicity_south": g[6],
                "mode_equator": abs(a[nb // 2])}

    # -- slices ----------------------------------------------------------------------------
    def _slice_due(self) -> bool:
        i = len(self.slices)
        t, end = self.sim.t, self.sim.scene.time.end
        return i < len(self.slice_times) and t >= self.slice_times[i] - 1e-9 * max(end, 1.0)

    def _record_slice(self, B, Jc) -> None:
        """Gather the cell density, B and J . B in logical order to rank 0 (collective)."""
        from flipfem.particles import transfer

        sim, lm = self.sim, self.sim.lm
        n = lm.num_owned
        q = transfer.p2g_cell(lm, sim.store, sim.store.mass[:, None],
                              sim.scene.particles.cell_shape)
        cells = np.column_stack([q[:, 0] / lm.cell_volumes[:n], B, np.sum(B * Jc, axis=1)])
        ids = self.comm.gather(lm.cell_logical, root=0)
        vals = self.comm.gather(cells, root=0)
        if self.comm.rank == 0:
            order = np.concatenate(ids)
            full = np.empty((len(order), cells.shape[1]))
            full[order] = np.concatenate(vals)
            self.slices.append({"time": sim.t, "cells": full.reshape(*lm.ncells, -1)})
        else:
            self.slices.append({"time": sim.t})

    # -- the files -------------------------------------------------------------------------
    def results(self) -> dict:
        """Fitted growth rate per band beside local theory (collective: rank 0 solves the
        eigenvalue problems)."""
        from flipfem.problems.conditions import magnetopause as mp
        from flipfem.run import diagnostics, plot

        t = np.array(self.times)
        a = np.abs(np.array([b["a"] for b in self.bands]))
        nb = len(self.centres)
        theory = mp.local_rate(self.params, self.ctx, self.centres) \
            if self.comm.rank == 0 else None
        theory = self.comm.bcast(theory, root=0)
        out = {"zeta": self.centres.tolist(), "theory": theory.tolist(),
               "drive": mp.drive(self.params, self.centres, self.ctx.size[mp.ALONG]).tolist(),
               "equatorial_theory": float(theory[nb // 2])}
        if len(t) < 4:
            return out
        t0, t1 = plot.linear_window(t, a[:, nb // 2])
        rates, resid = [], []
        for j in range(nb):
            try:
                f = diagnostics.fit_growth(t, a[:, j], t0, t1)
                rates.append(f.rate)
                resid.append(f.residual)
            except ValueError:
                rates.append(np.nan)
                resid.append(np.nan)
        i1 = int(np.argmin(np.abs(t - t1)))
        out.update({"t0": t0, "t1": t1, "fitted": rates, "residual": resid,
                    "amplitude_at_t1": a[i1].tolist(),
                    "equatorial_fitted": rates[nb // 2],
                    "equatorial_error": rates[nb // 2] / theory[nb // 2] - 1.0
                    if theory[nb // 2] > 0 else np.nan})
        return out

    def write(self, folder: Path) -> dict:
        """latitude.csv, latitude_growth.csv, latitude.json and the pictures latitude.png,
        magnetopause.png, helicity_budget.png, slices.png (rank 0 writes; returns the
        results on every rank)."""
        res = self.results()
        if self.comm.rank != 0:
            return res
        folder = Path(folder)
        nb = len(self.centres)
        rows = ["time,band,zeta,mode_re,mode_im,mode_abs,jdotb,bomega,helicity"]
        for t, b in zip(self.times, self.bands, strict=True):
            for j in range(nb):
                rows.append(f"{t:.10e},{j},{self.centres[j]:.10e},{b['a'][j].real:.10e},"
                            f"{b['a'][j].imag:.10e},{abs(b['a'][j]):.10e},{b['jdotb'][j]:.10e},"
                            f"{b['bomega'][j]:.10e},{b['helicity'][j]:.10e}")
        (folder / "latitude.csv").write_text("\n".join(rows) + "\n")
        if "fitted" in res:
            lines = ["band,zeta,drive,theory_rate,fitted_rate,residual,amplitude_at_t1"]
            for j in range(nb):
                lines.append(f"{j},{self.centres[j]:.8g},{res['drive'][j]:.8g},"
                             f"{res['theory'][j]:.8g},{res['fitted'][j]:.8g},"
                             f"{res['residual'][j]:.4g},{res['amplitude_at_t1'][j]:.6g}")
            (folder / "latitude_growth.csv").write_text("\n".join(lines) + "\n")
        (folder / "latitude.json").write_text(json.dumps(res, indent=2) + "\n")
        from flipfem.run import latitude_plots

        latitude_plots.write_all(folder, self, res)
        return res
