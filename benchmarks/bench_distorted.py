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
amplitude loss per period and the orders of the loss and of the mode error
|a(t)/a(0) - exp(-i omega t)|.

``--case mhd``: the distorted-mesh twins of the MHD (and remaining) validation tests, each
with the box test's own run function where it has one (tests/test_distorted.py,
test_waves.py, test_field_loop_3d.py; tests/ is put on the path) on the box, the sine map
(mesh.distortion = 0.45, or the same map 0.45 n / n0 under refinement where said) and the
jittered mesh (mesh.jitter = 0.1): MHD KH growth (B along the flow, Alfven Mach 10; the
seed's response, boosted by 5 V0), 2D fast / slow waves, resistive decay of a sine field,
the 3D field loop (8 x 8 x 16 at three speeds, 12 x 12 x 24 and 16 x 16 x 32 moving), the
2.5D Alfven wave over 10 periods, energy at theta = 1/2 over 200 steps, the Joule heat
balance, the helicity of a helical field and its budget, the whole-cycle energy of the
default MHD KH scene over 200 steps, Brio-Wu's normal field and Rayleigh-Taylor at Atwood
0.98 with particle control; ``--twins`` picks some (a subset writes its own section).

``--case shocks``: Sod (shocks.run_tube_cells) on n x 4 cells on the box, the sine map 0.45 and
the jittered mesh, one setting of the ``sod`` scene changed at a time (the artificial
viscosity, the particle shifting, the hourglass viscosity, the mass matrix, the shocked
volumes, the time step, the particles per cell): which piece makes the transverse velocity
and the plateau's bias of a planar shock on skewed cells.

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
    .venv/bin/python benchmarks/bench_distorted.py --case mhd [--twins kh,loop3d]
    .venv/bin/python benchmarks/bench_distorted.py --case shocks [--cells 100,200,400]
        [--shock-variants "defaults,viscosity_linear 0.25"]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from _report import header, load_average, table, write_section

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
               "", "", "", f"{wall:.0f} s", f"{cpu:.0f} s"]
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
               orders([m.loss_per_period for m in ms]),
               orders([m.mode_error for m in ms]), f"{wall:.0f} s", f"{cpu:.0f} s"]
        print(" | ".join(row), flush=True)
        rows.append(row)
    lines += table(["wave", "mesh", "phase-speed error", "order", "loss per period",
                    "order (loss)", "order (mode error)", "wall", "CPU"], rows)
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


# -- --case mhd: the MHD validation twins --------------------------------------------------------
def _tests():
    """The test modules whose run functions the twins reuse (tests/ on the path)."""
    import sys
    from pathlib import Path

    here = str(Path(__file__).resolve().parents[1] / "tests")
    if here not in sys.path:
        sys.path.insert(0, here)
    import test_distorted

    return test_distorted


SINE, JITTER = "mesh.distortion=0.45", "mesh.jitter=0.1"
TWIN_MESHES = {"box": [], "sine": [SINE], "jitter": [JITTER]}


def _pct(x):
    return f"{100 * x:+.2f} %"


def twin_kh():
    """MHD KH, B = 0.1 along the flow: the growth fit of |a| and of the seed's response
    against the eigenvalue, and the response's rate change when boosted by 5 V0."""
    td = _tests()
    ref = td.mhd_kh_eigenvalue()
    rows = []
    for name, over in TWIN_MESHES.items():
        seeded, resp = td.mhd_kh_fits(over)
        seeded5, resp5 = td.mhd_kh_fits(over, boost=5.0)
        r, r5 = (seeded, seeded5) if name == "box" else (resp, resp5)
        rows.append((name, f"seeded {_pct(seeded.rate / ref - 1)} (residual "
                     f"{seeded.residual:.2g}); response {_pct(resp.rate / ref - 1)} (residual "
                     f"{resp.residual:.2g}); boosted by 5 V0: rate change "
                     f"{r5.rate / r.rate - 1:+.1e}"))
    return ("MHD KH 16 x 32, B = 0.1 along the flow (Alfven Mach 10): growth rate from the "
            f"eigenvalue {ref:.5f}, fit over t in [0.25, 2.5]", rows)


def twin_waves2d():
    """test_waves' 2D fast and slow waves, 72 x 36 cells, half a period."""
    import test_waves

    _tests()
    rows = []
    for name, over in TWIN_MESHES.items():
        out = []
        for kind, steps in (("fast", 32), ("slow", 64)):
            m = test_waves.run(kind, 36, "2d", steps, extra=tuple(over))
            out.append(f"{kind} {_pct(m.speed_error)}, loss {_pct(m.loss_per_period)} per "
                       "period")
        rows.append((name, "; ".join(out)))
    return "fast / slow waves (2D), 32.2 cells per wavelength, half a period", rows


def twin_resistive():
    """test_resistive's sine-field decay at 16 / 32 / 64 cells per wavelength."""
    import tempfile
    from pathlib import Path

    td = _tests()
    exact = 1e-2 * (2 * np.pi) ** 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, over in TWIN_MESHES.items():
            err, drift, divb = [], [], 0.0
            for n in (16, 32, 64):
                rate, d, db = td.resistive_decay(Path(tmp), n, over)
                err.append(rate / exact - 1.0)
                drift.append(d)
                divb = max(divb, db)
            order = -np.polyfit(np.log([16, 32, 64]), np.log(np.abs(err)), 1)[0]
            rows.append((name, " / ".join(_pct(e) for e in err) + f" (order {order:.2f}); "
                         f"energy change at 64 cells {drift[-1]:+.1e} W0; max div B "
                         f"{divb:.1e}"))
    return ("resistive decay of B_x = B0 sin(2 pi z), 4 x n cells (sine 0.45 at every n: "
            "a map of the cell scale), rate error", rows)


def twin_loop3d():
    """test_field_loop_3d's tilted loop: energy kept (moving, 5x, at rest), max |B . a| at
    t = 0 and over the run; the moving loop at 12 x 12 x 24 and 16 x 16 x 32 too (sine:
    the same map, mesh.distortion = 0.45 n / 8)."""
    _tests()
    import test_field_loop_3d as fl

    rows = []
    for name, over in TWIN_MESHES.items():
        r = {v: fl.loop_run(v, *over) for v in ("[1.0, 1.0, 2.0]", "[5.0, 5.0, 10.0]",
                                                 "[0.0, 0.0, 0.0]")}
        m = r["[1.0, 1.0, 2.0]"]
        text = (f"8x8x16: kept {m['kept']:.7f} (5x {r['[5.0, 5.0, 10.0]']['kept']:.7f}, at "
                f"rest {r['[0.0, 0.0, 0.0]']['kept']:.7f}), max |B . a| {m['axial'][0]:.1e} "
                f"A0 at t = 0, {m['axial'].max():.1e} over the run, div B "
                f"{max(x['divb'] for x in r.values()):.1e}")
        for n in (12, 16):
            mo = [f"mesh.distortion={0.45 * n / 8}"] if name == "sine" else list(over)
            q = fl.loop_run("[1.0, 1.0, 2.0]", f"mesh.cells=[{n}, {n}, {2 * n}]", *mo)
            text += (f"; {n}x{n}x{2 * n}: kept {q['kept']:.7f}, |B . a| {q['axial'][0]:.1e} / "
                     f"{q['axial'].max():.1e}")
        rows.append((name, text))
    return ("3D field loop, axis (1, 0, 2)/sqrt 5, v = (1, 1, 2), dt = 0.05, t = 1", rows)


def alfven_periods(n, periods, over):
    """The 2.5D Alfven wave (bench_alfven_transfer.py's run, interpolated field transfer)
    over ``periods`` periods: cells per wavelength, fitted loss per period, |a| after the
    last period, phase-speed error."""
    from flipfem.run import waves

    o = waves.box("alfven", n, "2.5d", 2 * n)
    period = float(next(x for x in o if x.startswith("time.end=")).split("=")[1])
    sim = simulation.Simulation(scn.load("alfven_wave", [*o, *over]))
    try:
        m = waves.measure(sim, "alfven", t_end=periods * period)
    finally:
        sim.destroy()
    return m.cells_per_wavelength, m.loss_per_period, m.amplitude_at(
        [periods * period])[0], m.speed_error


def twin_alfven10(periods=10):
    """The 2.5D Alfven wave over 10 periods at 7.2 / 16.1 / 32.2 cells per wavelength."""
    rows = []
    for name in TWIN_MESHES:
        out = []
        for n in (8, 18, 36):
            over = {"box": [], "sine": [f"mesh.distortion={0.45 * n / 16}"],
                    "jitter": [JITTER]}[name]
            cpw, loss, amp, speed = alfven_periods(n, periods, over)
            out.append((cpw, loss, amp, speed))
        rows.append((name, " / ".join(f"{c:.1f}" for c, *_ in out) + " cells: loss per period "
                     + " / ".join(_pct(x[1]) for x in out) + f"; |a| after {periods} periods "
                     + " / ".join(f"{x[2]:.4f}" for x in out) + "; speed "
                     + " / ".join(_pct(x[3]) for x in out)))
    return (f"Alfven wave (2.5D), 2n x n x 1 cells (n = 8 / 18 / 36), 2n steps per period, "
            f"{periods} periods, interpolated field transfer; sine: mesh.distortion = "
            "0.45 n / 16 (the same map)", rows)


def conservation_drift(over, density="particle_volume", shift=0.3):
    """test_hydro's periodic-box conservation run (16 x 8, theta = 1/2, 200 steps) with
    ``over``: |dE| / E_kin, mass and momentum changes."""
    sim = simulation.Simulation(scn.load("sound_wave", [
        f'solver.density="{density}"', f"particles.shift={shift}", "initial.amplitude=0.05",
        "initial.modes=[1, 1]", "mesh.cells=[16, 8]", "mesh.size=[1.0, 0.5]",
        "particles.per_cell=[2, 2]", "solver.snes_rtol=1e-10", "time.cfl=1.0", *over]))
    u = sim.store.velocity
    u += np.array([0.3, -0.2])
    e0 = simulation.totals(sim.store)
    scale = float(np.sum(sim.store.mass * np.linalg.norm(u, axis=1)))
    for _ in range(200):
        sim.advance()
    e1 = simulation.totals(sim.store)
    sim.destroy()
    dm = abs(e1["mass"] / e0["mass"] - 1)
    dp = max(abs(e1[c] - e0[c]) for c in ("momentum_x", "momentum_y")) / scale
    return abs(e1["total"] - e0["total"]) / e0["kinetic"], dm, dp


def twin_energy():
    rows = []
    for name, over in TWIN_MESHES.items():
        out = []
        for density, shift in (("particle_volume", 0.3), ("cell", 0.0)):
            de, dm, dp = conservation_drift(over, density, shift)
            out.append(f"{density}: dE {de:.1e} E_kin, mass {dm:.0e}, momentum {dp:.0e}")
        rows.append((name, "; ".join(out)))
    return ("energy, theta = 1/2, 200 steps (test_hydro's periodic box 16 x 8, CFL 1, "
            "snes_rtol 1e-10; bound 1e-9 E_kin)", rows)


def twin_joule():
    """test_resistive's Joule balance: KH layer B = 0.3, eta = 1e-2, 3 grid steps."""
    from flipfem.grid.solver import grid_energies

    rows = []
    for name, over in TWIN_MESHES.items():
        sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
            'physics.terms=["hydro", "magnetic", "resistive"]', "physics.eta=1e-2",
            "initial.field=0.3", "initial.amplitude=0.05", "initial.seed=simple",
            "solver.snes_rtol=1e-12", "solver.snes_atol=1e-16", *over]))
        step, worst_e, worst_j = sim.step_solver, 0.0, 0.0
        for _ in range(3):
            grid = sim.transfer.to_grid(sim.store)
            step.begin(grid)
            res = step.solve(0.02)
            e = grid_energies(step, grid, res)
            worst_e = max(worst_e, abs(e[1].sum() - e[0].sum()) / e[1, 0])
            term = next(t for t in step.terms if t.name == "resistive")
            worst_j = max(worst_j, abs(term.joule / term.magnetic_loss - 1.0))
            sim.transfer.to_particles(sim.store, grid, res)
            sim.transfer.move(sim.store, res, 0.02)
        sim.destroy()
        rows.append((name, f"Joule heat / field energy lost - 1: {worst_j:.1e}; grid-step "
                     f"energy change {worst_e:.1e} of the kinetic energy"))
    return ("Joule heat against the field energy lost in the grid step (KH layer, B = 0.3, "
            "eta = 1e-2, 3 steps; required 1 %)", rows)


def _helix_average(lm, k, phase=0.0):
    """Cell averages of B = (sin(kz + phase), cos(kz + phase), 0) over the trilinear cells
    (4^3 Gauss)."""
    return np.column_stack([_cell_average(lm, lambda x: np.sin(k * x[:, 2] + phase), 4),
                            _cell_average(lm, lambda x: np.cos(k * x[:, 2] + phase), 4),
                            np.zeros(lm.num_owned)])


def _helix_mesh(n, name, periodic=(True, True, True)):
    """The unit cube of n^3 cells (periodic, or with walls where ``periodic`` says): box, sine
    map (mesh.distortion = 0.45 n / 8: the same map at every n) or jittered (0.1)."""
    from mpi4py import MPI

    cells, size = (n, n, n), (1.0, 1.0, 1.0)
    X = mesh.box_vertices(cells, size)
    if name == "sine":
        X = mesh.distort(X, 0.45 * n / 8, size, cells, periodic=periodic)
    elif name == "jitter":
        X = mesh.jitter(X, 0.1)
    return mesh.build(X, periodic, MPI.COMM_WORLD)


def _helicity_ladder(name, periodic=(True, True, True), phase=0.0, cells=(8, 16, 32)):
    """H of the projected exact cell averages of the helical field against B0^2 V / k on the
    unit cube at each n of ``cells`` (mesh ``name``): the errors, the CG iterations of the
    vector potential (or its failure) and the fitted order."""
    from flipfem.field.helicity import Helicity
    from flipfem.field.projection import Projection

    k = 2 * np.pi
    err, its = [], []
    for n in cells:
        lm = _helix_mesh(n, name, periodic)
        hel = Helicity(lm)
        pr = Projection(lm)
        B = pr.project(_helix_average(lm, k, phase)).B     # the grid's field is projected
        pr.destroy()
        try:
            err.append(hel.helicity(B) / (hel.total_volume / k) - 1.0)
            its.append(str(hel.iterations))
        except RuntimeError as e:                           # the vector potential's CG
            err.append(np.nan)
            its.append(f"failed ({e}) after {hel.ksp.getIterationNumber()}")
        hel.destroy()
    ok = np.isfinite(err)
    order = (-np.polyfit(np.log(np.array(cells)[ok]), np.log(np.abs(np.array(err)[ok])), 1)[0]
             if ok.sum() > 1 else np.nan)
    return (" / ".join("-" if np.isnan(e) else _pct(e) for e in err)
            + f" (order {order:.2f}; CG iterations of A: {' / '.join(its)})")


def _helix_budget(name, transfer, steps=5):
    """test_helicity's budget run on 16^3 cells of the unit cube (mesh ``name``; sine
    0.9, the map of :func:`_helix_mesh`): the worst per
    step (mass matrix) or summed (interpolation) closure of Delta H against
    -2 eta dt int J . B at the midpoint field, and H(0) / (B0^2 V / k) - 1."""
    from flipfem.field.helicity import Helicity

    over = {"box": [], "sine": ["mesh.distortion=0.9"], "jitter": [JITTER]}[name]
    sim = simulation.Simulation(scn.load("field_helix", [
        "mesh.cells=[16, 16, 16]", "mesh.size=[1.0, 1.0, 1.0]",
        f"solver.field_transfer={transfer}", *over]))
    hel = Helicity(sim.lm)
    eta, dt = sim.scene.physics.eta, sim.scene.time.dt
    B0, _ = sim.transfer.magnetic_field(sim.store)
    H0 = h_start = hel.helicity(B0)
    rows = []
    for _ in range(steps):
        sim.advance()
        B1, _ = sim.transfer.magnetic_field(sim.store)
        H1 = hel.helicity(B1)
        rows.append((H1 - H0, -2.0 * eta * dt * hel.conducting_j_dot_b(0.5 * (B0 + B1))))
        B0, H0 = B1, H1
    exact = 1e-4 * hel.total_volume / (2.0 * np.pi)
    hel.destroy()
    sim.destroy()
    rows = np.array(rows)
    closure = (np.abs(rows[:, 0] / rows[:, 1] - 1).max() if transfer == "mass_matrix"
               else rows[:, 0].sum() / rows[:, 1].sum() - 1)
    return closure, h_start / exact - 1.0


def twin_helicity():
    rows = []
    for name in TWIN_MESHES:
        ladder = _helicity_ladder(name)
        try:
            mm, h0 = _helix_budget(name, "mass_matrix")
            ip, _ = _helix_budget(name, "interpolate")
            budget = (f"mass matrix {mm:.1e} per step, interpolation {_pct(ip)}; the "
                      f"particles' H(0) {_pct(h0)}")
        except RuntimeError as e:
            budget = f"failed: {e}"
        rows.append((name, f"{ladder}; budget (16^3 cells, 5 steps): {budget}"))
    return ("magnetic helicity of B0 (sin kz, cos kz, 0), the periodic unit cube of n^3 "
            "cells, n = 8 / 16 / 32 per wavelength (sine 0.45 n / 8: the same map): H of the "
            "projected exact cell averages against B0^2 V / k (on thin 4 x 4 x n boxes, the "
            "test's shape, the vector potential's CG fails on every distorted mesh from "
            "n = 32)", rows)


def twin_cycle():
    rows = []
    for name, over in TWIN_MESHES.items():
        out = []
        for ft in ("interpolate", "mass_matrix"):
            sim = simulation.Simulation(scn.load("default", [
                f"solver.field_transfer={ft}", *over]))
            e0 = sim.totals()
            for _ in range(200):
                sim.advance()
            e1 = sim.totals()
            sim.destroy()
            out.append(f"{ft} {(e1['total'] - e0['total']) / e0['total']:+.2e} E0 "
                       f"({(e1['total'] - e0['total']) / e0['magnetic']:+.2e} W0)")
        rows.append((name, "; ".join(out)))
    return "whole-cycle energy drift, MHD KH (default scene, 24 x 48), 200 steps", rows


def twin_briowu():
    rows = []
    for name, over in TWIN_MESHES.items():
        sim = simulation.Simulation(scn.load("brio_wu", [
            "mesh.cells=[400, 4]", "mesh.size=[2.0, 0.02]", *over]))
        m0 = float(sim.store.mass.sum())
        while sim.t < 0.1 * (1 - 1e-12):
            sim.advance(dt_max=0.1 - sim.t)
        B, _ = sim.transfer.magnetic_field(sim.store)
        m1 = float(sim.store.mass.sum())
        steps = sim.step
        sim.destroy()
        rows.append((name, f"B_x - 0.75 in [{B[:, 0].min() - 0.75:+.1e}, "
                     f"{B[:, 0].max() - 0.75:+.1e}], max |B_y| {np.abs(B[:, 1]).max():.4f}, "
                     f"mass {m1 / m0 - 1:+.0e}, {steps} steps"))
    return ("Brio-Wu (gamma 2, B_x 0.75, t = 0.1), 400 x 4 cells of 2 x 0.02 (the test's "
            "400 x 2 has no interior vertex row that the sine map moves)", rows)


def twin_rt98():
    from flipfem.particles import transfer
    from flipfem.problems import conditions

    rows = []
    for name, over in TWIN_MESHES.items():
        s = scn.load("rayleigh_taylor", ["initial.density_heavy=100.0",
                                         "initial.density_light=1.0", "initial.pressure=20.0",
                                         "control.enabled=true", "time.end=3.0", *over])
        sim = simulation.Simulation(s)
        t, a = diagnostics.mode_history(sim, np.array([4 * np.pi, 0.0]), 1, s.time.end)
        ref = conditions.get("rayleigh_taylor").growth(s.initial.params,
                                                      conditions.context(s, sim.lm))
        fit = diagnostics.fit_growth(t, a, 0.5, s.time.end)
        counts = np.bincount(sim.store.cell, minlength=sim.lm.num_owned)
        rho = transfer.p2g_cell(sim.lm, sim.store, sim.store.mass)[:, 0]
        ok = bool(np.all(rho > 0) and np.all(sim.store.energy > 0))
        sim.destroy()
        rows.append((name, f"{_pct(fit.rate / ref['rate'] - 1)} (residual "
                     f"{fit.residual:.2g}), fewest particles in a cell {counts.min()} "
                     f"(min_per_cell {s.control.min_per_cell}), densities and energies "
                     f"positive: {ok}"))
    return ("Rayleigh-Taylor, Atwood 0.98 (density ratio 100), particle control, 16 x 48, "
            "t = 3: growth rate against the profile's eigenvalue (test bound 10 %)", rows)


# -- the shock and Orszag-Tang twins (the README rows that had none) -----------------------------
def _cell_average(lm, f, q=8):
    """Cell averages of f(x) ((N, d) -> (N,)) over the owned cells' multilinear maps (q^d
    Gauss points)."""
    from flipfem.problems.kinematic import cell_average

    return cell_average(lm.vertex_coords[lm.cell_vertices][: lm.num_owned],
                        lambda x: f(x.reshape(-1, lm.dim)).reshape(x.shape[:2]), q)


def twin_sod(cells=(100, 200, 400)):
    """Sod's tube on n x 4 cells (shocks.run_tube_cells: y periodic, measured cell by cell),
    the sine map 0.45 and jitter 0.1 (the box being 4 cells high, the cells have the same
    shapes at every n: the map is not refined), to t = 0.2."""
    from flipfem.run import shocks

    rows = []
    for name, over in TWIN_MESHES.items():
        ms = [shocks.run_tube_cells(shocks.SOD, n, extra=over) for n in cells]
        l1 = np.array([m.l1_density for m in ms])
        rows.append((name, "L1 rho " + " / ".join(f"{v:.2e}" for v in l1) + " (orders "
                     + ", ".join(f"{v:.2f}" for v in np.log2(l1[:-1] / l1[1:])) + "); plateau "
                     + " / ".join(f"{100 * m.plateau_error:+.2f}" for m in ms) + " % (worst "
                     "cell " + " / ".join(f"{100 * m.plateau_worst:.2f}" for m in ms)
                     + " %); max |v_y| / u* " + " / ".join(f"{m.transverse_velocity:.1e}"
                                                          for m in ms)
                     + f"; min e_p {min(m.min_energy for m in ms):.3f}; energy "
                     + " / ".join(f"{m.energy_drift:+.0e}" for m in ms)))
    return (f"Sod (gamma 1.4, t = 0.2), {' / '.join(map(str, cells))} x 4 cells (y "
            "periodic; sine 0.45: 39 degrees of largest skew, jitter 19; the cells keep their "
            "shapes under refinement): L1 rho against the exact cell averages, post-shock "
            "plateau, transverse velocity", rows)


def _square_twin(name, amplitude):
    """The twins' overrides of a square n x n box: the sine map of ``amplitude`` mean cell
    widths, or the jitter."""
    return {"box": [], "sine": [f"mesh.distortion={amplitude!r}"], "jitter": [JITTER]}[name]


def _figures(ms, spec):
    """ "label a / b, ..." of the measurements ``ms`` (one per resolution): ``spec`` is
    (label, function of a measurement -> str) pairs."""
    return ", ".join(f"{label} " + " / ".join(f(m) for m in ms) for label, f in spec)


SEDOV_FIGURES = (
    ("radius", lambda m: _pct(m.shock_radius - 1)),
    ("walls against diagonal", lambda m: f"{100 * abs(m.axis_radius - m.diagonal_radius):.2f} %"),
    ("L1 rho", lambda m: f"{m.l1_density:.3f}"), ("peak", lambda m: f"{m.peak_density:.2f}"),
    ("ahead", lambda m: f"{m.ahead_density:.4f}"), ("energy", lambda m: f"{m.energy_drift:+.1e}"),
    ("min e_p", lambda m: f"{m.min_energy:.2e}"))
NOH_FIGURES = (
    ("plateau", lambda m: _pct(m.plateau)),
    ("worst bin", lambda m: f"{100 * m.plateau_worst:.1f} %"),
    ("radius", lambda m: f"{m.shock_radius:.3f}"), ("axis", lambda m: f"{m.axis_density:.2f}"),
    ("energy", lambda m: f"{m.energy_drift:+.1e}"), ("min e_p", lambda m: f"{m.min_energy:.2e}"))


def _square_shock_twin(run, spec, cells):
    """``run(n, extra=...)`` at each n of ``cells`` on each mesh (sine 0.045 n: the same map
    at every n, 9.4 degrees of largest skew), reported by ``spec`` (:func:`_figures`)."""
    return [(name, _figures([run(n, extra=_square_twin(name, 0.045 * n)) for n in cells], spec))
            for name in TWIN_MESHES]


def twin_sedov(cells=(50, 100)):
    from flipfem.run import shocks

    return (f"Sedov (cylindrical, gamma 1.4, t = 0.5), {' / '.join(f'{n}^2' for n in cells)}"
            " (sine 0.045 n, 9.4 degrees): shock radius against R(t), walls against "
            "diagonal, peak density against the exact",
            _square_shock_twin(shocks.run_sedov, SEDOV_FIGURES, cells))


def twin_noh(cells=(50, 100)):
    from flipfem.run import shocks

    return (f"Noh cylindrical (gamma 5/3, t = 0.6), {' / '.join(f'{n}^2' for n in cells)} "
            "(sine 0.045 n, 9.4 degrees): plateau against 16, shock radius and the axis "
            "density against the exact", _square_shock_twin(shocks.run_noh, NOH_FIGURES, cells))


def twin_mhd_tubes(cells=400):
    """Brio-Wu and Ryu-Jones 2a (shocks.run_mhd_tube_cells: 4 rows across, each window cell
    against Athena++'s 12800-cell reference averaged over it) on the box, the sine map 0.45
    and the jittered mesh."""
    from pathlib import Path

    from flipfem.run import shocks

    data = Path(__file__).resolve().parent / "data"
    rows = []
    for name, over in TWIN_MESHES.items():
        out = []
        for prob in (shocks.BRIO_WU, shocks.RYU_JONES_2A):
            ref = shocks.load_reference(data / prob["reference"])
            m = shocks.run_mhd_tube_cells(prob, cells, ref, extra=over)
            out.append(f"{prob['scene']}: L1 rho {m.l1_density:.2e}, worst plateau "
                       f"{100 * m.plateau_worst:.1f} %, max |B_x - B_x0| "
                       f"{m.field_x_spread:.1e}, min e_p {m.min_energy:.3g}")
        rows.append((name, "; ".join(out)))
    return (f"Brio-Wu and Ryu-Jones 2a MHD tubes, {cells} columns x 4 rows, each cell against "
            "Athena++'s 12800-cell reference averaged over it (sine 0.45: 39 degrees)", rows)


def twin_orszag_tang(n=128, n_energy=64):
    """Orszag-Tang to t = 0.5 at n^2, the scene's defaults (2 x 2 particles) and with 3 x 3
    particles and particle control: the relative L1 density error against Athena++'s
    solution (benchmarks/data, its 256^2 cell averages) averaged over each cell (8^2 points,
    nearest reference cell), kinetic and magnetic energies against the reference's, the total
    energy drift, or where the run stops; and at n_energy^2 (defaults) the drift with the field
    heating in every step, in the default (shocked) steps and never."""
    from pathlib import Path

    from flipfem.particles import transfer

    ref = np.load(Path(__file__).resolve().parent / "data" / "orszag_tang_athena_t0.5.npz")
    r256 = ref["rho_256"]

    def rho_ref(x):
        i = np.floor(np.mod(x, 1.0) * 256).astype(int) % 256
        return r256[i[:, 0], i[:, 1]]

    def run(cells, over):
        """(the run's figures, its total energy drift) or (why it stopped, None)."""
        sim = simulation.Simulation(scn.load("orszag_tang", [
            f"mesh.cells=[{cells}, {cells}]", "output.fields_every=0", *over]))
        e0 = sim.totals()
        try:
            while sim.t < 0.5 * (1 - 1e-12):
                sim.advance(dt_max=0.5 - sim.t)
        except simulation.STEP_ERRORS as exc:
            text = f"stops at step {sim.step + 1}, t = {sim.t:.3f} ({type(exc).__name__})"
            sim.destroy()
            return text, None
        e1 = sim.totals()
        lm, st = sim.lm, sim.store
        V = lm.cell_volumes[: lm.num_owned]
        rho = transfer.p2g_cell(lm, st, st.mass)[:, 0] / V
        rr = _cell_average(lm, rho_ref)
        l1 = float(np.sum(V * np.abs(rho - rr)) / np.sum(V * rr))
        drift = (e1["total"] - e0["total"]) / e0["total"]
        text = (f"L1 rho {100 * l1:.2f} %, kinetic "
                f"{_pct(e1['kinetic'] / float(ref['kinetic']) - 1)}, magnetic "
                f"{_pct(e1['magnetic'] / float(ref['magnetic']) - 1)}, dE {drift:+.1e}, "
                f"{sim.step} steps")
        sim.destroy()
        return text, drift

    rows = []
    for name in TWIN_MESHES:
        over = _square_twin(name, 0.45 * n / 16)        # 12.1 degrees
        defaults, _ = run(n, over)
        control, _ = run(n, [*over, "particles.per_cell=[3, 3]", "control.enabled=true"])
        drift = []
        for heating in ("always", "shocks", "never"):
            text, d = run(n_energy, [*_square_twin(name, 0.45 * n_energy / 16),
                                     f"solver.field_heating={heating}"])
            drift.append(f"{heating} {d:+.1e}" if d is not None else f"{heating} {text}")
        rows.append((name, f"{n}^2, defaults: {defaults}; 3 x 3 particles with control: "
                     f"{control}; {n_energy}^2 energy drift, field heating " + ", ".join(drift)))
    return (f"Orszag-Tang (t = 0.5) at {n}^2 (sine 0.45 n / 16, 12.1 degrees; jitter 23.8) "
            "against Athena++ (its 256^2 cell averages averaged over each cell: on the box "
            "this gives the bench_orszag_tang figure to the reference's resolution), and the "
            f"whole-cycle energy at {n_energy}^2", rows)


def twin_helicity_walls(f=0.3):
    """The helical field B0 (sin(kz + f), cos(kz + f), 0) between walls at z = 0, 1 of the
    unit cube (periodic in x and y), n^3 cells (sine 0.45 n / 8, jitter 0.1): H of the
    projected exact cell averages against B0^2 V / k (the wall-gauge potential)."""
    rows = [(name, _helicity_ladder(name, (True, True, False), f)) for name in TWIN_MESHES]
    return ("helicity between conducting walls at z = 0, 1 of B0 (sin(kz + 0.3), cos(kz + "
            "0.3), 0), the unit cube of n^3 cells, n = 8 / 16 / 32 per wavelength (sine "
            "0.45 n / 8: the same map): H of the projected exact cell averages against "
            "B0^2 V / k", rows)


TWINS = {"kh": twin_kh, "waves2d": twin_waves2d, "resistive": twin_resistive,
         "loop3d": twin_loop3d, "energy": twin_energy, "joule": twin_joule,
         "helicity": twin_helicity, "cycle": twin_cycle, "briowu": twin_briowu,
         "rt98": twin_rt98, "alfven10": twin_alfven10, "sod": twin_sod, "sedov": twin_sedov,
         "noh": twin_noh, "orszag_tang": twin_orszag_tang, "mhd_tubes": twin_mhd_tubes,
         "helicity_walls": twin_helicity_walls}


def mhd_case(names):
    title = "mhd-distorted" + ("" if names == list(TWINS) else " " + ",".join(names))
    lines = [*header("The validation twins on distorted meshes (bench_distorted.py --case "
                     "mhd" + ("" if names == list(TWINS) else f" --twins {','.join(names)}")
                     + ")"), "",
             "Each twin runs the box test's set-up (its own run function where the test has "
             "one) on the box, the sine map (mesh.distortion = 0.45 unless said) and the "
             "jittered mesh (mesh.jitter = 0.1).", ""]
    rows = []
    for key in names:
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            what, results = TWINS[key]()
        except Exception as e:   # a twin that fails is reported as failing, the rest run
            what, results = key, [("", f"failed: {type(e).__name__}: {e}")]
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        for i, (mesh_name, text) in enumerate(results):
            row = [what if i == 0 else "", mesh_name, text.replace("|", "\\|"),
                   f"{wall:.0f} s" if i == 0 else "", f"{cpu:.0f} s" if i == 0 else "",
                   load_average() if i == 0 else ""]
            print(" | ".join(row), flush=True)
            rows.append(row)
    lines += table(["twin", "mesh", "figures", "wall", "CPU", "load average at end"], rows,
                   align="llllll")
    write_section(title, lines)


# -- --case shocks: Sod on the skewed cells, one setting at a time ------------------------------
SHOCK_VARIANTS = {
    "defaults": [], "viscosity_linear 0.25": ["solver.viscosity_linear=0.25"],
    "viscosity_linear 0.5": ["solver.viscosity_linear=0.5"],
    "viscosity_linear 0.25 + shift 0.6": ["solver.viscosity_linear=0.25", "particles.shift=0.6"],
    "shift 0": ["particles.shift=0"], "shift 0.03": ["particles.shift=0.03"],
    "shift 0.1": ["particles.shift=0.1"], "shift 0.6": ["particles.shift=0.6"],
    "hourglass 0": ["solver.hourglass=0"], "viscosity scalar": ["solver.viscosity_form=scalar"],
    "viscosity_quadratic 0": ["solver.viscosity_quadratic=0"],
    "sensor and viscosity off": ["solver.shock_compression=0", "solver.viscosity_quadratic=0"],
    "mass lumped": ["solver.mass_matrix=lumped"], "shock volumes scaled":
        ["solver.shock_volumes=scaled"],
    "cfl 0.1": ["time.cfl=0.1"], "8 x 8 particles": ["particles.per_cell=[8, 8]"]}


def shocks_case(cells, variants):
    """Sod (shocks.run_tube_cells) at each n of ``cells`` x 4 on the box, the sine map 0.45
    and the jittered mesh, for each variant of :data:`SHOCK_VARIANTS`."""
    from flipfem.run import shocks

    rows = []
    for n in cells:
        for name in variants:
            for mesh_name, over in TWIN_MESHES.items():
                m = shocks.run_tube_cells(shocks.SOD, n, extra=[*over, *SHOCK_VARIANTS[name]])
                row = [str(n), name, mesh_name, f"{m.l1_density:.2e}",
                       f"{100 * m.plateau_error:+.2f} %", f"{100 * m.plateau_worst:.2f} %",
                       f"{m.transverse_velocity:.2e}", f"{m.min_energy:.3f}", str(m.steps),
                       f"{m.cpu_seconds:.1f}"]
                print(" | ".join(row), flush=True)
                rows.append(row)
    lines = [*header("Sod on the skewed cells: what each piece does (bench_distorted.py --case "
                     "shocks" + ("" if list(cells) == [100] else
                                 " --cells " + ",".join(map(str, cells))) + ")"), "",
             "Sod (gamma 1.4, t = 0.2) on n x 4 cells of [0, 1] x [0, 4 / n], y periodic "
             "(shocks.run_tube_cells: each cell against the exact solution's average over it): "
             "the box, the sine map 0.45 (39 degrees of largest skew) and the jittered mesh "
             "(0.1, 19 degrees), one setting changed from the `sod` scene's at a time. Plateau: "
             "the cells whose centre lies in the middle half between contact and shock; v_y: "
             "the largest particle |v_y| / u* (exact 0).", "",
             *table(["cells", "variant", "mesh", "L1 rho", "plateau", "worst cell",
                     "max |v_y| / u*", "min e_p", "steps", "CPU s"], rows)]
    write_section("shocks-distorted" + ("" if list(cells) == [100] else
                                        " " + ",".join(map(str, cells))), lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="16,32,64")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--case", default="kh",
                   choices=("kh", "waves", "equilibrium", "mhd", "shocks"))
    p.add_argument("--shock-variants", default=",".join(SHOCK_VARIANTS),
                   help="with --case shocks: which (default all: " + ", ".join(SHOCK_VARIANTS)
                   + "); --cells gives the resolutions (default there 100)")
    p.add_argument("--twins", default=",".join(TWINS),
                   help="with --case mhd: which twins (default all: " + ", ".join(TWINS) + ")")
    a = p.parse_args(argv)
    if a.case == "shocks":
        cells = [100] if a.cells == p.get_default("cells") else [int(c) for c in
                                                                 a.cells.split(",")]
        shocks_case(cells, a.shock_variants.split(","))
        return
    if a.case == "mhd":
        mhd_case(a.twins.split(","))
        return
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
