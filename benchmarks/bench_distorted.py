"""Kelvin-Helmholtz growth on sine-distorted meshes against the box, under refinement.

The ``kelvin_helmholtz`` scene (tanh layer, sonic Mach 0.5, cells clustered at the layer,
4 x 4 particles per cell, dt = 0.02 at every resolution) at n x 2n cells, on the box and with
``mesh.distortion`` = 0.45 n / 16 (the same smooth map at every resolution: the maximum skew
angle stays ~8.5 degrees; half a sine wave across the walls, one period along x, so the skew
is largest at the layer), for the hourglass viscosity with the order-2 grid-scale filter
3 L1^2 - 2 L1^3 (the default), the one-pass filter L1, and off. For each run: the growth
rate of |a_k| (v_y, k = the seeded mode) fitted over t in [0.25, 2.5] against the
eigenvalue (flipfem.theory.eigenmode); on the distorted mesh also the rate of
|a_seeded - a_unseeded| (the response to the seed: an unseeded run grows a k-mode of its
own, the shear flow not being a discrete equilibrium on non-affine cells),
kinetic_y / |a_k|^2 at t = 0.5 and the unseeded run's |a_k| at t = 0.5, and the orders over
the three meshes (log2 of the ratio of successive errors; for the distorted mesh also of the
unseeded |a_k|, the size of the shear layer's equilibrium error).

``--case waves``: the sound wave (the ``sound_wave`` scene, n x n/2 cells of size 1 x 0.5,
dt = h / 4, one period: tests/test_hydro.py's run) at n = 16, 32, 64 and the 2.5D Alfven
wave (2n x n x 1, 4 n steps per period, one period: tests/test_waves.py's run) at n = 8, 16,
32, each on the box, sine-distorted by the same map at every resolution (mesh.distortion =
0.45 n / 16, in x and y) and randomly perturbed (mesh.jitter = 0.1: a different, non-smooth
mesh at every resolution): phase-speed errors and their orders; for the Alfven wave also the
amplitude loss per period and the order of the mode error |a(t)/a(0) - exp(-i omega t)|.

``--case equilibrium``: which piece breaks the shear's equilibrium on the distorted KH mesh
(16 x 32, mesh.distortion = 0.45, initial.amplitude = 0): max |v_y| of the particles after the
first step and at t = 0.5 and the unseeded |a_k| at t = 0.5, for the tanh layer and for a
linear shear u_x = y set on the particles, with the defaults and with the hourglass viscosity,
the particle shifting, the consistent mass matrix or the particle-volume density switched off
one at a time.

Usage::

    .venv/bin/python benchmarks/bench_distorted.py [--cells 16,32,64] [--variants "order 2"]
    .venv/bin/python benchmarks/bench_distorted.py --case waves
    .venv/bin/python benchmarks/bench_distorted.py --case equilibrium
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.grid.physics import gridscale
from flipfem.run import diagnostics, simulation
from flipfem.theory import eigenmode

VARIANTS = {"order 2": (2, 3.0), "order 1": (1, 3.0), "off": (2, 0.0)}


def eigenvalue():
    a = 0.05
    k = 2 * np.pi / 0.706611033196
    m = eigenmode.fastest(k, 0.5, lambda z: 1 + 0 * z, lambda z: 0.5 * np.tanh(z / a),
                          np.zeros_like, gamma=5 / 3, p_top=2.4, N=96, map_c=3.0)
    return m.sigma.real


def history(over):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", over))
    k = np.array([2 * np.pi / sim.scene.mesh.size[0], 0.0])
    t, a, ky = [sim.t], [diagnostics.mode_coefficient(sim.store, k, 1)], None
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance()
        t.append(sim.t)
        a.append(diagnostics.mode_coefficient(sim.store, k, 1))
        if ky is None and sim.t >= 0.5 - 1e-9:
            ky = sim.totals()["kinetic_y"] / abs(a[-1]) ** 2
    sim.destroy()
    return np.array(t), np.array(a), ky


def orders(errors):
    """log2 of successive error ratios, as text."""
    e = np.abs(np.asarray(errors, dtype=float))
    return " / ".join(f"{x:.2f}" for x in np.log2(e[:-1] / e[1:]))


def sound_error(n, mesh_over):
    gamma = 1.4
    sim = simulation.Simulation(scn.load("sound_wave", [
        f"mesh.cells=[{n}, {n // 2}]", "mesh.size=[1.0, 0.5]", f"time.dt={0.25 / n}",
        *mesh_over]))
    k = np.array([2 * np.pi, 0.0])
    period = 1.0 / np.sqrt(gamma)
    t, a = [0.0], [diagnostics.mode_coefficient(sim.store, k, 0)]
    while sim.t < period * (1 - 1e-12):
        sim.advance(dt_max=period - sim.t)
        t.append(sim.t)
        a.append(diagnostics.mode_coefficient(sim.store, k, 0))
    sim.destroy()
    omega = -np.polyfit(t, np.unwrap(np.angle(a)), 1)[0]
    return omega / (2 * np.pi) / np.sqrt(gamma) - 1.0


def alfven(n, mesh_over):
    from flipfem.problems import conditions
    from flipfem.run import waves

    sc = scn.load("alfven_wave", [*waves.box("alfven", n, "2.5d", 4 * n), *mesh_over])
    sim = simulation.Simulation(sc)
    try:
        w = conditions.linear_wave("alfven", sc.initial.params, conditions.context(sc, sim.lm))
        return waves.measure(sim, "alfven", t_end=w.period)
    finally:
        sim.destroy()


def waves_case():
    meshes = {"box": lambda n: [], "sine": lambda n: [f"mesh.distortion={0.45 * n / 16}"],
              "jitter 0.1": lambda n: ["mesh.jitter=0.1"]}
    lines = [*header("Waves on distorted meshes (bench_distorted.py --case waves)"), "",
             "Sound wave: n x n/2 cells (1 x 0.5), dt = h/4, one period; Alfven wave (2.5D): "
             "2n x n x 1 cells, 4n steps per period, one period. sine: mesh.distortion = "
             "0.45 n / 16 (the same map at every resolution); jitter: mesh.jitter = 0.1. "
             "Order: log2 of successive error ratios.", ""]
    rows = []
    for name, make in meshes.items():
        errs, cpu, wall = [], 0.0, 0.0
        for n in (16, 32, 64):
            c0, w0 = time.process_time(), time.perf_counter()
            errs.append(sound_error(n, make(n)))
            cpu += time.process_time() - c0
            wall += time.perf_counter() - w0
        row = ["sound", name, " / ".join(f"{100 * e:+.3f} %" for e in errs), orders(errs),
               "", "", f"{wall:.0f} s", f"{cpu:.0f} s"]
        print(" | ".join(row), flush=True)
        rows.append(row)
    for name, make in meshes.items():
        ms, cpu, wall = [], 0.0, 0.0
        for n in (8, 16, 32):
            c0, w0 = time.process_time(), time.perf_counter()
            ms.append(alfven(n, make(n)))
            cpu += time.process_time() - c0
            wall += time.perf_counter() - w0
        cpw = " / ".join(f"{m.cells_per_wavelength:.1f}" for m in ms)
        row = [f"Alfven ({cpw} cells/wavelength)", name,
               " / ".join(f"{100 * m.speed_error:+.3f} %" for m in ms),
               orders([m.speed_error for m in ms]),
               " / ".join(f"{100 * m.loss_per_period:.3f} %" for m in ms),
               orders([m.mode_error for m in ms]), f"{wall:.0f} s", f"{cpu:.0f} s"]
        print(" | ".join(row), flush=True)
        rows.append(row)
    lines += table(["wave", "mesh", "phase-speed error", "order", "loss per period",
                    "order (mode error)", "wall", "CPU"], rows)
    write_section("waves-distorted", lines)


def shear_response(over, linear, steps=25):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", ["initial.amplitude=0", *over]))
    if linear:
        sim.store.velocity[:, 0] = sim.store.x[:, 1]
        sim.store.velocity[:, 1] = 0.0
    k = np.array([2 * np.pi / sim.scene.mesh.size[0], 0.0])
    first = None
    for _ in range(steps):
        sim.advance()
        if first is None:
            first = float(np.abs(sim.store.velocity[:, 1]).max())
    last = float(np.abs(sim.store.velocity[:, 1]).max())
    a = abs(diagnostics.mode_coefficient(sim.store, k, 1))
    sim.destroy()
    return first, last, a


def equilibrium_case():
    d = "mesh.distortion=0.45"
    variants = [("defaults", []), ("no hourglass viscosity", ["solver.hourglass=0"]),
                ("no particle shifting", ["particles.shift=0"]),
                ("lumped mass matrix", ["solver.mass_matrix=lumped"]),
                ("cell density", ["solver.density=cell"])]
    lines = [*header("Shear equilibrium on a distorted mesh (bench_distorted.py --case "
                     "equilibrium)"), "",
             "KH 16 x 32, unseeded, 25 steps to t = 0.5; mesh.distortion = 0.45 (box: the "
             "defaults on the undistorted mesh); linear: u_x = y set on the particles.", ""]
    rows = []
    cases = [("tanh", "box", [], False)]
    cases += [("tanh", name, [d, *o], False) for name, o in variants]
    cases += [("linear", name, [d, *o], True) for name, o in variants]
    cases += [("linear", "jitter 0.1, defaults", ["mesh.jitter=0.1"], True)]
    for profile, name, over, linear in cases:
        c0, w0 = time.process_time(), time.perf_counter()
        first, last, a = shear_response(over, linear)
        row = [profile, name, f"{first:.2e}", f"{last:.2e}", f"{a:.2e}",
               f"{time.perf_counter() - w0:.1f} s", f"{time.process_time() - c0:.1f} s"]
        print(" | ".join(row), flush=True)
        rows.append(row)
    lines += table(["shear", "variant", "max v_y, step 1", "max v_y, t = 0.5",
                    "a_k (t = 0.5)", "wall", "CPU"], rows)
    write_section("shear-equilibrium-distorted", lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="16,32,64")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--case", default="kh", choices=("kh", "waves", "equilibrium"))
    a = p.parse_args(argv)
    if a.case == "waves":
        waves_case()
        return
    if a.case == "equilibrium":
        equilibrium_case()
        return
    ref = eigenvalue()
    lines = [*header("Kelvin-Helmholtz on distorted meshes (bench_distorted.py)"), "",
             "KH n x 2n, dt = 0.02, 4 x 4 per cell; mesh.distortion = 0.45 n / 16. Rate errors "
             f"against the eigenvalue {ref:.5f}: of abs(a_k) (seeded) and of abs(a_seeded - "
             "a_unseeded) (response); unseeded abs(a_k) at t = 0.5 (seed: abs(a_k(0)) = "
             "1.5e-5).", ""]
    rows = []
    figures = {}
    for n in (int(c) for c in a.cells.split(",")):
        amp = 0.45 * n / 16
        base = [f"mesh.cells=[{n}, {2 * n}]"]
        dist = [*base, f"mesh.distortion={amp}"]
        skew = mesh.max_skew_degrees(mesh.vertices_from_scene(scn.load("kelvin_helmholtz",
                                                                       dist)))
        for name in a.variants.split(","):
            order, kappa = VARIANTS[name]
            gridscale.DEFAULT_ORDER = order
            hg = [f"solver.hourglass={kappa}"]
            for label, over in (("box", base), (f"distorted {skew:.1f} deg", dist)):
                c0, w0 = time.process_time(), time.perf_counter()
                t, s, ky = history([*over, *hg])
                seeded = diagnostics.fit_growth(t, np.abs(s), 0.25, 2.5).rate / ref - 1
                if label == "box":
                    resp, un = seeded, 0.0
                else:
                    _, u, _ = history([*over, *hg, "initial.amplitude=0"])
                    resp = diagnostics.fit_growth(t, np.abs(s - u), 0.25, 2.5).rate / ref - 1
                    un = abs(u[np.searchsorted(t, 0.5 - 1e-9)])
                cpu, wall = time.process_time() - c0, time.perf_counter() - w0
                figures.setdefault((label.split()[0], name), []).append((seeded, resp, un))
                row = [f"{n}x{2 * n}", label, name, f"{100 * seeded:+.2f} %",
                       f"{100 * resp:+.2f} %", f"{ky:.3g}", f"{un:.2g}", f"{wall:.0f} s",
                       f"{cpu:.0f} s"]
                print(" | ".join(row), flush=True)
                rows.append(row)
    gridscale.DEFAULT_ORDER = 2
    lines += table(["cells", "mesh", "hourglass", "rate err (seeded)", "rate err (response)",
                    "kinetic_y / a_k^2 (t=0.5)", "unseeded a_k (t=0.5)", "wall", "CPU"],
                   rows)
    ords = []
    for (label, name), f in figures.items():
        if len(f) > 1:
            s, r, u = np.array(f).T
            ords.append([label, name, orders(s), orders(r),
                         orders(u) if label != "box" else ""])
    lines += ["", "Orders over the meshes (log2 of successive error ratios):", "",
              *table(["mesh", "hourglass", "seeded rate error", "response rate error",
                      "unseeded a_k (t=0.5)"], ords)]
    write_section("kh-distorted", lines)


if __name__ == "__main__":
    main()
