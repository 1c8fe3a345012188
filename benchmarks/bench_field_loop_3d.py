"""3D field loop (Gardiner & Stone 2008): retained magnetic energy, div B
and the axial field B . a vs resolution, moving / 5x faster / static.

The ``field_loop_3d`` scene: triply periodic 1 x 1 x 2 box, loop axis a = (1, 0, 2)/sqrt 5,
A0 = 1e-3, R = 0.3, rho = p = 1, v = (1, 1, 2) (and 5 v, and 0) to t = 1, on n x n x 2n
hexahedra (0.6 n cells across the loop diameter), 2^3 particles per cell, dt = 0.4 / n
(|v_z| dt / h = 0.8 for v). For each run: the grid magnetic energy at t = 0 relative to the
exact loop's W = A0^2 pi R^2 sqrt 5 / 2 (what the deposit and projection keep of the
discontinuous loop), the energy kept from t = 0 to t = 1, the largest relative div B of any
step, max_c |B_c . a| / A0 of the projected grid field at t = 0 and over the run (the exact
solution has none; the deposit has exactly none), and the wall time.

Usage::

    .venv/bin/python benchmarks/bench_field_loop_3d.py [--n 8,12,16] [--moments auto|field]
        [--start-n 8,12,16,24] [--response-n 8,12,16,24] [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
# The projection's hypre BoomerAMG with HMIS coarsening and ext+i interpolation (unless
# --amg default): with flipfem's defaults (Falgout, classical) one projection of the
# 12 x 12 x 24 periodic box took 5-9 s (53 GMRES iterations) against 0.2 s at 8 x 8 x 16;
# HMIS / ext+i takes 1.2 s and 0.05 s (div B at round-off either way).
os.environ["PETSC_OPTIONS"] = (os.environ.get("PETSC_OPTIONS", "") + (
    "" if "default" in sys.argv else " -flipfem_projection_pc_hypre_boomeramg_coarsen_type HMIS"
    " -flipfem_projection_pc_hypre_boomeramg_interp_type ext+i")).strip()

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.problems import conditions
from flipfem.run import simulation

VELOCITIES = {"moving": "[1.0, 1.0, 2.0]", "5x faster": "[5.0, 5.0, 10.0]",
              "static": "[0.0, 0.0, 0.0]"}
A0, R = 1e-3, 0.3


def run(n, velocity, extra=()):
    t0 = time.perf_counter()
    sim = simulation.Simulation(scn.load("field_loop_3d", [
        f"mesh.cells=[{n}, {n}, {2 * n}]", f"time.dt={0.4 / n!r}",
        f"initial.velocity={velocity}", *extra]))
    p = sim.scene.initial.params
    a = conditions.loop_axis(p["axis"] or conditions.LOOP_AXIS, sim.scene.mesh.size, R)[0]
    tr = sim.transfer
    ax = []
    project = tr.magnetic_field

    def magnetic_field(store):     # every projection of the run records max |B_c . a|
        B, gphi = project(store)
        ax.append(float(np.abs(B @ a).max()) / A0)
        return B, gphi

    tr.magnetic_field = magnetic_field
    tr.magnetic_field(sim.store)
    w0 = tr.magnetic_energy
    divb, steps = [], 0
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance(dt_max=sim.scene.time.end - sim.t)
        divb.append(tr.divb)
        steps += 1
    tr.magnetic_field(sim.store)
    kept = tr.magnetic_energy / w0
    sim.destroy()
    exact = 0.5 * A0**2 * np.pi * R**2 * np.sqrt(5.0)
    return {"w0": w0 / exact, "kept": kept, "divb": max(divb), "ax0": ax[0], "axmax": max(ax),
            "steps": steps, "wall": time.perf_counter() - t0}


def start_study(ns) -> list[str]:
    """max and rms over cells of |B_c . a| / A0 of the first projected field, both profiles
    and both starts of the moments, and the order between successive resolutions."""
    rows = []
    for profile in ("cone", "smooth"):
        for moments in ("field", "auto"):
            prev = None
            for n in ns:
                sim = simulation.Simulation(scn.load("field_loop_3d", [
                    f"mesh.cells=[{n}, {n}, {2 * n}]", f"initial.profile='{profile}'",
                    f"particles.moments='{moments}'"]))
                p = sim.scene.initial.params
                a = conditions.loop_axis(p["axis"], sim.scene.mesh.size, R)[0]
                B, _ = sim.transfer.magnetic_field(sim.store)
                V = sim.transfer.volume0
                ba = B @ a
                mx = float(np.abs(ba).max()) / A0
                rms = float(np.sqrt((V * ba**2).sum() / V.sum())) / A0
                sim.destroy()
                order = ("" if prev is None or moments == "auto" else
                         f"{np.log(prev[1] / mx) / np.log(n / prev[0]):.2f} / "
                         f"{np.log(prev[2] / rms) / np.log(n / prev[0]):.2f}")
                prev = (n, mx, rms)
                rows.append([profile, moments, str(n), f"{mx:.2e}", f"{rms:.2e}", order])
                print(" | ".join(rows[-1]), flush=True)
    return ["", "B . a of the first projected field (t = 0), serial, not timed: profile 'cone' "
            "(Gardiner & Stone: |B| = A0, a jump at R) and 'smooth' (B twice differentiable), "
            "moments from B(x_p) V_p ('field') or the vector potential ('auto'); order: max / "
            "rms between successive n.", "",
            *table(["profile", "moments", "n", "max B.a", "rms B.a", "order"], rows)]


def response_study(ns) -> list[str]:
    """The static loop's own dynamics (potential start, t = 1): the largest change of the
    field across the axis, max_c |dB_perp|, and the axial field B . a it comes with."""
    rows = []
    for profile in ("smooth", "cone"):
        for n in ns:
            sim = simulation.Simulation(scn.load("field_loop_3d", [
                f"mesh.cells=[{n}, {n}, {2 * n}]", f"initial.profile='{profile}'",
                f"time.dt={0.4 / n!r}", "initial.velocity=[0.0, 0.0, 0.0]"]))
            p = sim.scene.initial.params
            a = conditions.loop_axis(p["axis"], sim.scene.mesh.size, R)[0]
            B0, _ = sim.transfer.magnetic_field(sim.store)
            while sim.t < sim.scene.time.end * (1 - 1e-12):
                sim.advance(dt_max=sim.scene.time.end - sim.t)
            B1, _ = sim.transfer.magnetic_field(sim.store)
            umax = float(np.abs(sim.store.velocity).max())
            sim.destroy()
            dB = B1 - B0
            perp = dB - np.outer(dB @ a, a)
            ratio = np.sqrt(np.mean((dB @ a) ** 2) / np.mean(np.sum(perp**2, axis=1)))
            rows.append([profile, str(n), f"{np.linalg.norm(perp, axis=1).max() / A0:.2e}",
                         f"{np.abs(B1 @ a).max() / A0:.2e}", f"{ratio:.3f}", f"{umax:.2e}"])
            print(" | ".join(rows[-1]), flush=True)
    return ["", "The static loop's own dynamics (A0 = 1e-3, beta = 2e6; potential start, t = 1, "
            "serial, not timed): max_c |dB_perp| / A0 the change of the field across the axis, "
            "max B . a / A0, rms(dB . a) / rms(|dB_perp|), and max |u| of the particles (the "
            "exact response keeps B . a = 0: every field is independent of the position along "
            "a).", "",
            *table(["profile", "n", "max dB_perp", "max B.a", "rms ratio", "max u"], rows)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", default="8,12,16", help="cells across the box width (x, y)")
    ap.add_argument("--quick", action="store_true", help="n = 4, print only")
    ap.add_argument("--amg", choices=("hmis", "default"), default="hmis",
                    help="projection AMG (set before PETSc loads; see the comment above)")
    ap.add_argument("--moments", choices=("auto", "field"), default="auto",
                    help="particles.moments: from the loop's vector potential (auto) or "
                         "B(x_p) V_p")
    ap.add_argument("--start-n", default="8,12,16,24",
                    help="resolutions of the t = 0 B . a study ('' to skip)")
    ap.add_argument("--response-n", default="8,12,16,24",
                    help="resolutions of the static loop's dynamics study ('' to skip)")
    a = ap.parse_args()
    extra = [f"particles.moments='{a.moments}'"]
    ns = [4] if a.quick else [int(x) for x in a.n.split(",")]
    rows, res = [], {}
    for n in ns:
        for name, v in VELOCITIES.items():
            r = run(n, v, extra)
            res[n, name] = r
            rows.append([str(n), f"{0.6 * n:.1f}", name, str(r["steps"]), f"{r['w0']:.4f}",
                         f"{r['kept']:.7f}", f"{r['divb']:.1e}", f"{r['ax0']:.2e}",
                         f"{r['axmax']:.2e}", f"{r['wall']:.0f}"])
            print(" | ".join(rows[-1]), flush=True)
    gal = []
    for n in ns:
        ref = res[n, "moving"]["kept"]
        gal.append([str(n), *(f"{res[n, k]['kept'] / ref - 1:+.1e}"
                              for k in ("5x faster", "static"))])
    if a.quick:
        return
    lines = [*header(f"Field loop 3D (bench_field_loop_3d.py, moments {a.moments})"), "",
             "Scene `field_loop_3d` (axis (1, 0, 2)/sqrt 5, triply periodic 1 x 1 x 2, A0 = 1e-3, "
             "R = 0.3), n x n x 2n hexahedra, 2^3 particles per cell, dt = 0.4/n, t = 1. "
             "W(0)/exact: grid energy at t = 0 over A0^2 pi R^2 sqrt5 / 2; kept: W(1)/W(0); "
             "B.a: max_c |B_c . a| / A0 of the projected grid field (t = 0, and the largest "
             "over all steps). Wall time with PETSC_OPTIONS="
             f"`{os.environ.get('PETSC_OPTIONS', '')}` (the projection's AMG; see the script).",
             "",
             *table(["n", "cells across 2R", "loop", "steps", "W(0)/exact", "kept",
                     "max div B", "B.a t=0", "B.a max", "wall s"], rows), "",
             "Galilean invariance: kept relative to the moving loop's.", "",
             *table(["n", "5x faster", "static"], gal)]
    if a.start_n:
        lines += start_study([int(x) for x in a.start_n.split(",")])
    if a.response_n:
        lines += response_study([int(x) for x in a.response_n.split(",")])
    write_section("field-loop-3d" if a.moments == "auto" else f"field-loop-3d-{a.moments}",
                  lines)


if __name__ == "__main__":
    main()
