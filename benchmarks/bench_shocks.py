"""Shock tubes against their exact solutions: Sod (Toro's test 1) and the Mach 10 tube; Noh's
cylindrical implosion; Sedov's cylindrical blast; Noh's planar problem and Saltzman's piston.

Each case runs :func:`flipfem.run.shocks.run_tube` at several resolutions (n x 2 cells between
walls, 4 x 4 particles per cell, CFL 0.5) with the defaults (the ``sod`` scene's: the sensor
and the artificial viscosity c2 = 0.5), again without the viscosity, with the shock sensor
off (``solver.shock_compression = 0``, the particles' volumes everywhere, as before the
sensor), and writes the figures to RESULTS.md, "Shock tubes": L1 density error and its order
between resolutions, the post-shock plateau (mean and worst cell), the shock position, the
smallest particle energy, the energy drift, steps and CPU seconds; beside them a second-order
Godunov reference (benchmarks/godunov_reference.py, MUSCL-Hancock with HLLC; its L1 row gives
flipfem's defaults as a multiple of it). ``--plot`` also writes
``benchmarks/shock_tubes.png`` (the density profiles beside the exact ones).

Usage::

    .venv/bin/python benchmarks/bench_shocks.py [--cells 100,200,400] [--noh 50,100]
        [--sedov 50,100] [--plot]
    .venv/bin/python benchmarks/bench_shocks.py --mhd 200,400

``--planar`` and ``--saltzman`` run only Noh's planar problem (the ``noh_planar`` scene, n x 2
cells) and Saltzman's piston (the ``saltzman`` scene, n x n/10 cells, skewed and not), at those
cells along x, with the defaults, without the viscosity and with the sensor off
(:func:`flipfem.run.shocks.run_noh_planar`), and write RESULTS.md "Shock tubes: planar Noh and
Saltzman" (``--plot``: ``benchmarks/noh_planar_saltzman.png``)::

    .venv/bin/python benchmarks/bench_shocks.py --planar 100,200,400 --saltzman 100,200 --plot

``--mhd`` runs only the MHD tubes, Brio-Wu and Ryu-Jones 2a (their scenes, x periodic with the
tube's mirror image), at those cells along the measured window, against the Athena++
references of benchmarks/data/ (:func:`flipfem.run.shocks.run_mhd_tube`), and writes RESULTS.md
"Shock tubes, MHD": the plateaus, the wave positions, the L1 errors of rho and B_y and their
order, the mean B_x over the run.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import godunov_reference
import numpy as np
from _report import header, table, write_section

from flipfem.problems.conditions.hydro import riemann_exact
from flipfem.run import shocks

MACH10 = {"left": (5.18, 0.0, 518.0), "right": (1.0, 0.0, 1.0), "gamma": 5.0 / 3.0,
          "position": 0.3}
MACH10["time"] = 0.5 / riemann_exact(MACH10["left"], MACH10["right"],
                                     MACH10["gamma"])["speed_right"]
CASES = {"Sod": shocks.SOD, "Mach 10": MACH10}
VARIANTS = {"defaults": (), "no viscosity": ("solver.viscosity_quadratic=0",),
            "sensor off": ("solver.shock_compression=0",),
            "volumes scaled": ("solver.shock_volumes=scaled",),
            "cell density": ("solver.density=cell",)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="100,200,400")
    ap.add_argument("--noh", default="50,100", help="Noh's cells per side")
    ap.add_argument("--sedov", default="50,100", help="Sedov's cells per side")
    ap.add_argument("--plot", action="store_true")
    ap.add_argument("--mhd", default="", help="only the MHD tubes, at these cells along the "
                    "window (e.g. 200,400)")
    ap.add_argument("--planar", default="", help="only planar Noh and Saltzman: Noh's planar "
                    "cells (e.g. 100,200,400)")
    ap.add_argument("--saltzman", default="", help="only planar Noh and Saltzman: Saltzman's "
                    "cells along x (e.g. 100,200)")
    a = ap.parse_args(argv)
    if a.planar or a.saltzman:
        return planar([int(c) for c in a.planar.split(",") if c],
                      [int(c) for c in a.saltzman.split(",") if c], a.plot)
    if a.mhd:
        return mhd([int(c) for c in a.mhd.split(",")], a.plot)
    cells = [int(c) for c in a.cells.split(",")]
    lines = header("Shock tubes")
    lines += ["", "n x 2 cells between walls, 4 x 4 particles per cell, CFL 0.5 "
              "(flipfem/run/shocks.py). L1: (1/N) sum |rho_i - rho_exact,i| of the column "
              "densities against the exact cell averages; order: log2 of the L1 ratio to the "
              "previous resolution; plateau: mean post-shock density over the middle half of "
              "contact..shock / exact rho*_R - 1, and its worst cell; shock: measured - exact "
              "position in cells; dE: the particles' total energy drift. Where the left "
              "rarefaction has reflected from the wall at x = 0 (Mach 10), L1 counts only the "
              "cells right of the fan's tail, which the unbounded exact solution still "
              "describes.", ""]
    runs = {}
    for case, problem in CASES.items():
        rows = []
        for variant, extra in VARIANTS.items():
            prev = None
            for n in cells:
                t0 = time.perf_counter()
                try:
                    m = shocks.run_tube(problem, n, extra=extra)
                except Exception as e:     # a failed run is a result too
                    rows.append([variant, str(n), f"failed: {' '.join(str(e).split())[:80]}",
                                 *[""] * 8])
                    prev = None
                    continue
                wall = time.perf_counter() - t0
                runs[(case, variant, n)] = m
                order = f"{np.log2(prev / m.l1_density):.2f}" if prev else ""
                prev = m.l1_density
                rows.append([variant, str(n), f"{m.l1_density:.3e}", order,
                             f"{m.plateau_error:+.4f}", f"{m.plateau_worst:.4f}",
                             f"{m.shock_error_cells:+.2f}", f"{m.min_energy:.4g}",
                             f"{m.energy_drift:+.1e}", str(m.steps),
                             f"{m.cpu_seconds:.1f} / {wall:.1f}"])
                print(case, rows[-1], flush=True)
        for limiter in ("mc", "minmod"):
            prev = None
            for n in cells:
                c0 = time.process_time()
                rho = godunov_reference.solve(problem["left"], problem["right"],
                                              problem["gamma"], problem["position"],
                                              problem["time"], n, limiter=limiter)
                m = shocks.measure_profile(problem, rho, problem["time"])
                order = f"{np.log2(prev / m.l1_density):.2f}" if prev else ""
                prev = m.l1_density
                ours = runs.get((case, "defaults", n))
                ratio = f" ({ours.l1_density / m.l1_density:.2f}x)" if ours else ""
                rows.append([f"MUSCL-Hancock HLLC, {limiter}", str(n),
                             f"{m.l1_density:.3e}{ratio}", order, f"{m.plateau_error:+.4f}",
                             f"{m.plateau_worst:.4f}", f"{m.shock_error_cells:+.2f}", "", "", "",
                             f"{time.process_time() - c0:.1f}"])
        lines += [f"### {case}", ""]
        lines += table(["variant", "cells", "L1 density", "order", "plateau", "worst",
                        "shock (cells)", "min e_p", "dE / E", "steps", "CPU / wall s"], rows)
        lines += [""]
    lines += ["### Noh (cylindrical, gamma 5/3, t = 0.6)", "",
              "The `noh` scene: n x n cells on the unit quadrant, symmetry walls at x = 0, "
              "y = 0 (flipfem/run/shocks.py, run_noh). Plateau: the radial bins' mean density "
              "over 0.25 r_s < r < 0.75 r_s against the exact 16, and its worst bin; axis: the "
              "innermost bin / 16 (wall heating shows as a dip below 1); shock: the measured "
              "radius / the exact 0.2.", ""]
    rows = []
    for n in a.noh.split(","):
        t0 = time.perf_counter()
        try:
            m = shocks.run_noh(int(n))
        except Exception as e:
            rows.append([n, f"failed: {' '.join(str(e).split())[:120]}", "", "", "", "", "",
                         ""])
            continue
        rows.append([n, f"{m.plateau:+.3f}", f"{m.plateau_worst:.3f}",
                     f"{m.axis_density:.3f}", f"{m.shock_radius:.3f}", f"{m.min_energy:.3g}",
                     f"{m.energy_drift:+.1e}", f"{m.cpu_seconds:.1f} / "
                     f"{time.perf_counter() - t0:.1f}"])
        print("Noh", rows[-1], flush=True)
    lines += table(["cells", "plateau", "worst", "axis", "shock radius", "min e_p", "dE / E",
                    "CPU / wall s"], rows)
    lines += [""]
    lines += ["### Sedov (cylindrical, gamma 1.4, t = 0.5)", "",
              "The `sedov` scene: n x n cells on the unit quadrant, symmetry walls at x = 0, "
              "y = 0, E = 1 in a disc of radius 0.03 (flipfem/run/shocks.py, run_sedov). "
              "Shock radius: where the radial bins' density, coming in from outside, reaches "
              "half way to its peak, / the self-similar R(t) = 1.0040 (E t^2 / rho)^(1/4) of the "
              "energy deposited (0.9903: the particles sample the disc); axis, diagonal: the "
              "same of the cells within 22.5 degrees of the walls and of the diagonal; peak: "
              "the bins' largest density / the exact 6; L1: mean |rho - rho_exact| over "
              "r < 1.2 R; ahead: the smallest bin density between the front and 1.25 R (the "
              "undisturbed gas: 1). The scene has no particle shifting (its own comment says "
              "why); the second variant turns on the default 0.3.", ""]
    rows = []
    for n in a.sedov.split(","):
        for variant, extra in (("defaults", ()),
                               ("particle shifting 0.3", ("particles.shift=0.3",))):
            t0 = time.perf_counter()
            try:
                m = shocks.run_sedov(int(n), extra=extra)
            except Exception as e:
                rows.append([variant, n, f"failed: {' '.join(str(e).split())[:120]}", "", "",
                             "", "", "", "", "", ""])
                continue
            rows.append([variant, n, f"{m.shock_radius:.4f}", f"{m.axis_radius:.4f}",
                         f"{m.diagonal_radius:.4f}", f"{m.ahead_density:.4f}",
                         f"{m.peak_density:.3f}",
                         f"{m.l1_density:.3f}", f"{m.min_energy:.3g}",
                         f"{m.energy_drift:+.1e}", f"{m.steps}",
                         f"{m.cpu_seconds:.1f} / {time.perf_counter() - t0:.1f}"])
            print("Sedov", rows[-1], flush=True)
    lines += table(["variant", "cells", "shock radius", "axis", "diagonal", "ahead", "peak", "L1",
                    "min e_p", "dE / E", "steps", "CPU / wall s"], rows)
    lines += [""]
    write_section("Shock tubes", lines)
    if a.plot:
        _plot(runs, cells)
    return 0


PLANAR_VARIANTS = {"defaults": (), "no viscosity": ("solver.viscosity_quadratic=0",),
                   "sensor off": ("solver.shock_compression=0",)}


def planar(cells, saltzman_cells, plot=False) -> int:
    """Noh's planar problem and Saltzman's piston (``--planar``, ``--saltzman``): RESULTS.md
    "Shock tubes: planar Noh and Saltzman"."""
    lines = header("Shock tubes: planar Noh and Saltzman")
    lines += ["", "Cold gas (rho 1, p 1e-6, gamma 5/3) at u = -1 into the wall x = 0, to t = 0.6 "
              "(flipfem/run/shocks.py, run_noh_planar): exact, a shock at x_s = t / 3 = 0.2 "
              "with the gas at rest at density 4 behind it, density 1 ahead. 4 x 4 particles "
              "per cell, CFL 0.5, the scenes' sensor 0.05 and viscosity c2 = 0.5; variants "
              "without the viscosity and with the sensor off. Plateau: the mean density of the "
              "cells with 0.25 x_s < x < 0.75 x_s / 4 - 1, and its worst cell; wall: the "
              "column next to x = 0 / 4 (wall heating: below 1); ahead: the stream's mean "
              "density from x_s + 3 dx to 3 dx short of its end (0.39) / 1; shock: each row's "
              "position (where its density coming from the wall last exceeds 2.5) - x_s, the "
              "rows' mean in cells dx = 1/n, and spread: their largest - smallest; |v|: the "
              "largest y velocity of a cell short of 0.39; |u| plateau: the largest speed of a "
              "plateau cell (exact: 0); dE: the particles' total energy drift.", ""]
    heads = ["variant", "cells", "plateau", "worst", "wall", "ahead", "shock (cells)",
             "spread", "max abs v", "max abs u plateau", "min e_p", "dE / E", "steps",
             "CPU / wall s"]
    runs = {}

    def row(key, variant, label, fn):
        t0 = time.perf_counter()
        try:
            m = fn()
        except Exception as e:     # a failed run is a result too
            return [variant, label, f"failed: {' '.join(str(e).split())[:100]}",
                    *[""] * (len(heads) - 3)]
        runs[key] = m
        r = [variant, label, f"{m.plateau:+.4f}", f"{m.plateau_worst:.4f}",
             f"{m.wall_density:.3f}", f"{m.ahead_density:.4f}", f"{m.shock_error_cells:+.2f}",
             f"{m.shock_spread_cells:.2f}", f"{m.velocity_y:.1e}", f"{m.plateau_velocity:.1e}",
             f"{m.min_energy:.3g}", f"{m.energy_drift:+.1e}", str(m.steps),
             f"{m.cpu_seconds:.1f} / {time.perf_counter() - t0:.1f}"]
        print(key, r, flush=True)
        return r

    if cells:
        rows = [row(("planar", v, n), v, f"{n} x 2",
                    lambda n=n, e=e: shocks.run_noh_planar(n, extra=e))
                for v, e in PLANAR_VARIANTS.items() for n in cells]
        lines += ["### Noh, planar", "",
                  "The `noh_planar` scene: n x 2 cells on [0, 1] x [0, 2/n], y periodic.", ""]
        lines += [*table(heads, rows), ""]
    if saltzman_cells:
        rows = [row(("saltzman", v, skew, n), f"{v}, skew {skew:g}", f"{n} x {n // 10}",
                    lambda n=n, e=e, skew=skew: shocks.run_saltzman(n, skew, extra=e))
                for v, e in PLANAR_VARIANTS.items() for skew in (1.0, 0.0)
                for n in saltzman_cells]
        lines += ["### Saltzman's piston, in the piston's frame", "",
                  "The `saltzman` scene: n x n/10 cells on [0, 1] x [0, 0.1] between walls, "
                  "mesh.skew = 1 (x += (0.1 - y) sin(pi x): at 100 x 10 Saltzman's mesh "
                  "x_ij = i dx + (10 - j) dy sin(pi i dx), the cells sheared by up to 45 "
                  "degrees, 30 at the shock's x = 0.2) against the same box unskewed "
                  "(skew 0). The piston frame keeps the walls fixed; t = 0.6 keeps the shocked "
                  "gas (it started within 4 t / 3 = 0.8 of the wall) inside the uniform stream "
                  "(x < 0.99 at t = 0). Spread: the planarity of the shock across the rows, in "
                  "cells.", ""]
        lines += [*table(heads, rows), ""]
    write_section("Shock tubes: planar Noh and Saltzman", lines)
    if plot:
        _plot_planar(runs, cells, saltzman_cells)
    return 0


def _plot_planar(runs, cells, saltzman_cells) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    x = np.linspace(0.0, 0.45, 901)
    exact = np.where(x < 0.2, 4.0, 1.0)
    ax = axes[0]
    for n in cells:
        m = runs.get(("planar", "defaults", n))
        if m is not None:
            ax.plot(m.x, m.profile, ".-", ms=3, lw=0.5, label=f"{n} x 2")
    m = runs.get(("planar", "sensor off", cells[-1])) if cells else None
    if m is not None:
        ax.plot(m.x, m.profile, "b.", ms=2, label=f"{cells[-1]} x 2, sensor off")
    ax.plot(x, exact, "k-", lw=1, label="exact")
    ax.set_title("Noh planar, t = 0.6, column densities")
    for ax, skew in zip(axes[1:], (1.0, 0.0), strict=True):
        for n, style in zip(saltzman_cells, ("r.", "b."), strict=False):
            m = runs.get(("saltzman", "defaults", skew, n))
            if m is not None:
                ax.plot(m.cell_x.ravel(), m.cell_density.ravel(), style, ms=2,
                        label=f"{n} x {n // 10}, every cell")
        ax.plot(x, exact, "k-", lw=1, label="exact")
        ax.set_title(f"Saltzman, skew {skew:g}, t = 0.6, cell densities vs x")
    for ax in axes:
        ax.set_xlim(0.0, 0.45)
        ax.set_xlabel("x")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(__file__).resolve().parent / "noh_planar_saltzman.png", dpi=110)


DATA = Path(__file__).resolve().parent / "data"
MHD_CASES = {"Brio-Wu": shocks.BRIO_WU, "Ryu-Jones 2a": shocks.RYU_JONES_2A}
MHD_VARIANTS = {"defaults": (),
                "sensor 0.05, no viscosity (before)": (
                    "solver.shock_compression=0.05", "solver.viscosity_linear=0",
                    "solver.viscosity_quadratic=0"),
                "no viscosity": ("solver.viscosity_linear=0", "solver.viscosity_quadratic=0"),
                "sensor off": ("solver.shock_compression=0",),
                "field interpolated": ("solver.field_transfer=interpolate",)}


def mhd(cells, plot=False) -> int:
    """The MHD tubes (``--mhd``): RESULTS.md "Shock tubes, MHD"."""
    lines = header("Shock tubes, MHD")
    lines += ["", "The `brio_wu` and `ryu_jones_2a` scenes (x periodic, the tube meeting its "
              "mirror image at the seam; n columns along the measured window of length 1, two "
              "cells across, one more in z for RJ2a's 2.5D, 4 x 4 (x 1) particles per cell, "
              "CFL 0.5, the shock sensor 0.02 with the viscosity c1 = 0.25, c2 = 0.5; variants: "
              "the scenes before (sensor 0.05, no viscosity), no viscosity, the sensor off, "
              "the field transfer `interpolate`, the default before `flux`) against the "
              "Athena++ "
              "references of "
              "benchmarks/data/ (12800 cells, PLM + HLLD, averaged onto the same columns; "
              "benchmarks/data/README.md). flipfem/run/shocks.py, run_mhd_tube. L1: (1/n) "
              "sum |f_i - f_ref,i| over the window; order: log2 of the L1 ratio to the "
              "previous resolution; plateau worst: the largest relative error of the plateau "
              "means of rho, p, B_y (and B_z) over the named plateaus; <B_x> drift: the largest "
              "|box mean of B_x - B_x(0)| over the steps; spread: the largest |B_x - B_x(0)| of "
              "a cell at the end.", ""]
    runs = {}
    for case, problem in MHD_CASES.items():
        ref = shocks.load_reference(DATA / problem["reference"])
        rows = []
        for variant, extra in MHD_VARIANTS.items():
            prev = None
            for n in cells:
                t0 = time.perf_counter()
                try:
                    m = shocks.run_mhd_tube(problem, n, ref, extra=extra)
                except Exception as e:     # a failed run is a result too
                    rows.append([variant, str(n), f"failed: {' '.join(str(e).split())[:80]}",
                                 *[""] * 8])
                    prev = None
                    continue
                wall = time.perf_counter() - t0
                runs[(case, variant, n)] = m
                order = (f"{np.log2(prev[0] / m.l1_density):.2f} / "
                         f"{np.log2(prev[1] / m.l1_field_y):.2f}") if prev else ""
                prev = (m.l1_density, m.l1_field_y)
                rows.append([variant, str(n), f"{m.l1_density:.3e}", f"{m.l1_field_y:.3e}",
                             order, f"{m.plateau_worst * 100:.2f} %", f"{m.field_x_drift:.1e}",
                             f"{m.field_x_spread:.1e}", f"{m.min_energy:.4g}", str(m.steps),
                             f"{m.cpu_seconds:.1f} / {wall:.1f}"])
                print(case, rows[-1], flush=True)
        lines += [f"### {case}", ""]
        lines += table(["variant", "cells", "L1 rho", "L1 B_y", "order rho / B_y",
                        "plateau worst", "<B_x> drift", "B_x spread", "min e_p", "steps",
                        "CPU / wall s"], rows)
        lines += [""]
        done = [(v, m) for (c, v, _), m in runs.items() if c == case]
        if not done:
            continue
        heads = [f"{v}, n = {m.cells}" for v, m in done]
        first = done[0][1]
        prow = []
        for pl in problem["plateaus"]:
            lo, hi = problem["plateaus"][pl]
            for k in first.profile:
                r = first.plateaus[pl][k][1]
                prow.append([f"{_cell(pl)} ({lo:g}..{hi:g})", k, f"{r:.4f}",
                             *[f"{m.plateaus[pl][k][0]:.4f} ({m.plateaus[pl][k][0] - r:+.4f})"
                               for _, m in done]])
        lines += ["Plateaus: the mean over the interval of the reference's x, the reference "
                  "(on the columns of the first resolution) and flipfem's (its difference).", ""]
        lines += table(["plateau", "variable", "reference", *heads], prow)
        wrow = []
        for w, (k, left, right) in problem["waves"].items():
            r = first.waves[w][1]
            wrow.append([w, _cell(f"{k}, {left} | {right}"), f"{r:.4f}",
                         *[f"{m.waves[w][0]:.4f} ({(m.waves[w][0] - m.waves[w][1]) * m.cells:+.2f}"
                           " cells)" for _, m in done]])
        lines += ["", "Waves: where the variable crosses half way between the plateaus either "
                  "side (x of the reference on the first resolution's columns; flipfem's, and "
                  "in brackets its difference from the reference's on the same columns, in "
                  "flipfem's cells).", ""]
        lines += table(["wave", "variable, between", "reference", *heads], wrow)
        lines += [""]
    write_section("Shock tubes, MHD", lines)
    if plot:
        _plot_mhd(runs, cells)
    return 0


def _cell(text: str) -> str:
    """``text`` for a markdown table's cell (its | escaped)."""
    return text.replace("|", "\\|")


def _plot_mhd(runs, cells) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for row, case in zip(axes, MHD_CASES, strict=True):
        m = runs.get((case, "defaults", cells[-1]))
        off = runs.get((case, "sensor off", cells[-1]))
        if m is None:
            continue
        for ax, k in zip(row, ("rho", "by"), strict=True):
            if off is not None:
                ax.plot(off.x, off.profile[k], "b.", ms=2.5,
                        label=f"flipfem, sensor off, {off.cells}")
            ax.plot(m.x, m.profile[k], "r.", ms=2.5, label=f"flipfem, {m.cells}")
            ax.plot(m.x, m.reference[k], "k-", lw=1, label="Athena++ 12800")
            ax.set_title(f"{case}, t = {m.t:.3g}")
            ax.set_xlabel("x")
            ax.set_ylabel(k)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(__file__).resolve().parent / "shock_tubes_mhd.png", dpi=110)


def _plot(runs, cells) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    n = cells[-1]
    for ax, case in zip(axes, CASES, strict=True):
        x = (np.arange(n) + 0.5) / n
        for variant, style in (("sensor off", "b."), ("defaults", "r.")):
            m = runs.get((case, variant, n))
            if m is not None:
                ax.plot(x, m.profile, style, ms=2.5, label=f"flipfem, {variant}")
                exact = m.exact
        ax.plot(x, exact, "k-", lw=1, label="exact")
        ax.set_title(f"{case}, {n} cells, t = {CASES[case]['time']:.4g}")
        ax.set_xlabel("x")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(__file__).resolve().parent / "shock_tubes.png", dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
