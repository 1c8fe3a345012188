"""Kelvin-Helmholtz growth on sine-distorted meshes against the box, under refinement.

The ``kelvin_helmholtz`` scene (tanh layer, sonic Mach 0.5, cells clustered at the layer,
4 x 4 particles per cell, dt = 0.02 at every resolution) at n x 2n cells, on the box and with
``mesh.distortion`` = 0.45 n / 16 (the same smooth map at every resolution: the maximum skew
angle stays ~8.5 degrees; half a sine wave across the walls, one period along x, so the skew
is largest at the layer), for the hourglass viscosity with the order-2 grid-scale filter
3 L1^2 - 2 L1^3 (the default), the one-pass filter L1, and off. For each run: the growth
rate of |a_k| (v_y, k = the seeded mode) fitted over t in [0.25, 2.5] against the
eigenvalue (flipfem.eigenmode); on the distorted mesh also the rate of
|a_seeded - a_unseeded| (the response to the seed: an unseeded run grows a k-mode of its
own, the shear flow not being a discrete equilibrium on non-affine cells),
kinetic_y / |a_k|^2 at t = 0.5 and the unseeded run's |a_k| at t = 0.5.

Usage::

    .venv/bin/python benchmarks/bench_distorted.py [--cells 16,32,64]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, table, write_section

from flipfem import diagnostics, eigenmode, mesh, simulation
from flipfem import scene as scn
from flipfem.physics import gridscale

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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="16,32,64")
    p.add_argument("--variants", default=",".join(VARIANTS))
    a = p.parse_args(argv)
    ref = eigenvalue()
    lines = [*header("Kelvin-Helmholtz on distorted meshes (bench_distorted.py)"), "",
             "KH n x 2n, dt = 0.02, 4 x 4 per cell; mesh.distortion = 0.45 n / 16. Rate errors "
             f"against the eigenvalue {ref:.5f}: of abs(a_k) (seeded) and of abs(a_seeded - "
             "a_unseeded) (response); unseeded abs(a_k) at t = 0.5 (seed: abs(a_k(0)) = "
             "1.5e-5).", ""]
    rows = []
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
                row = [f"{n}x{2 * n}", label, name, f"{100 * seeded:+.2f} %",
                       f"{100 * resp:+.2f} %", f"{ky:.3g}", f"{un:.2g}", f"{wall:.0f} s",
                       f"{cpu:.0f} s"]
                print(" | ".join(row), flush=True)
                rows.append(row)
    gridscale.DEFAULT_ORDER = 2
    lines += table(["cells", "mesh", "hourglass", "rate err (seeded)", "rate err (response)",
                    "kinetic_y / a_k^2 (t=0.5)", "unseeded a_k (t=0.5)", "wall", "CPU"],
                   rows)
    write_section("kh-distorted", lines)


if __name__ == "__main__":
    main()
