"""CPU seconds at equal accuracy: a smooth Kelvin-Helmholtz roll-up against a converged run.

The KH layer of the cost comparison with Athena++: the ``kelvin_helmholtz`` scene's
hydro shear layer U = (V0/2) tanh(z/a) (V0 = 1, a = 0.05, sonic Mach 0.5, one wavelength of
k a = 0.4446 along x, periodic), here in the square box L x L with walls at z = +-L/2 and
uniform cells (the set-up Athena++ was measured on), its fastest eigenmode seeded at 0.01,
no explicit viscosity, to t = 4.5 (the kinetic energy across the layer peaks at t = 2.8, then
three e-folds of the linear growth rate 1.77). The figure of merit is the peak over the run
of the particles' kinetic energy across the layer, 1/2 sum_p m_p u_z^2 (``kinetic_y`` of
the diagnostics), against that of the converged run (default 128^2).

Each run is a Simulation in this process, serially, after a warm-up run (numba and FFCx
caches). Reported per resolution: steps, process CPU seconds of the steps, the peak and its
time, the error against the reference; then the CPU seconds at which the ladder reaches 5 %
and 1 % (from the coarsest run on which every finer one stays within the target, with the
log-log interpolation to the coarser run before it; and the cheapest run within it at all,
where the error is not monotone), against Athena++'s figures measured on these machines (cited, not
rebuilt: 0.96 CPU s at 5 %, 2.1 CPU s at 1 %).

Usage::

    .venv/bin/python benchmarks/bench_kh_accuracy.py                  # RESULTS.md section
    .venv/bin/python benchmarks/bench_kh_accuracy.py --quick             # prints only
    .venv/bin/python benchmarks/bench_kh_accuracy.py --cfl 4 --tag "CFL 4"
    .venv/bin/python benchmarks/bench_kh_accuracy.py --ladder 16,32 --reference 48 --no-write
"""

from __future__ import annotations

import argparse
import os
import time
import tomllib

import _report

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from flipfem import scene as scn
from flipfem.run import simulation

L = 0.706611033196          # one wavelength, k a = 0.4446 at a = 0.05
T_END = 4.5
#: Athena++ on these machines (cited): CPU s to reach the error
ATHENA = {0.05: 0.96, 0.01: 2.1}


def scene(n: int, cfl: float, end: float = T_END):
    path = scn.resolve("kelvin_helmholtz")
    raw = tomllib.loads(path.read_text())
    raw["time"].pop("dt", None)
    sets = [f"mesh.size=[{L}, {L}]", f"mesh.origin=[0.0, {-L / 2}]", f"mesh.cells=[{n}, {n}]",
            'mesh.grading=["uniform", "uniform"]', "mesh.grading_ratio=[1.0, 1.0]",
            "initial.amplitude=0.01", f"time.cfl={cfl}", f"time.end={end}",
            "output.particles=false"]
    origins = scn.apply_overrides(raw, sets)
    return scn.validate(raw, str(path), base_dir=path.parent, origins=origins,
                        default_name=path.stem)


def run(n: int, cfl: float, end: float = T_END) -> dict:
    """One run: the peak of kinetic_y over it, its time, steps and the steps' CPU."""
    sim = simulation.Simulation(scene(n, cfl, end))
    c0, w0 = time.process_time(), time.perf_counter()
    ts, ky = [0.0], [simulation.totals(sim.store, sim.comm)["kinetic_y"]]
    while sim.t < end * (1 - 1e-12):
        sim.advance(dt_max=end - sim.t)
        ts.append(sim.t)
        ky.append(simulation.totals(sim.store, sim.comm)["kinetic_y"])
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    steps = sim.step
    sim.destroy()
    i = int(np.argmax(ky))
    return {"n": n, "peak": float(ky[i]), "t_peak": float(ts[i]), "steps": steps, "cpu": cpu,
            "wall": wall}


def reached(rows: list[dict], target: float) -> dict | None:
    """Where the ladder (ordered by resolution) reaches ``target``: ``kept``, the coarsest run
    from which every finer run stays within it (what a user who refines can rely on), its CPU
    and the log-log interpolation of CPU against error between it and the coarser run
    before it; ``cheapest``, the cheapest run within the target at all (below ``kept`` only
    where the error is not monotone). None where the finest run is not within it."""
    if rows[-1]["err"] > target:
        return None
    k = len(rows) - 1
    while k > 0 and rows[k - 1]["err"] <= target:
        k -= 1
    kept = rows[k]
    interp = kept["cpu"]
    if k > 0 and kept["err"] > 0.0:
        a = rows[k - 1]
        s = (np.log(target) - np.log(a["err"])) / (np.log(kept["err"]) - np.log(a["err"]))
        interp = float(np.exp(np.log(a["cpu"]) + s * (np.log(kept["cpu"]) - np.log(a["cpu"]))))
    cheapest = min((r for r in rows if r["err"] <= target), key=lambda r: r["cpu"])
    return {"kept": kept, "interp": interp, "cheapest": cheapest}


def summary(rows: list[dict]) -> list[str]:
    """A line per target: where the ladder reaches it, against Athena++'s figure."""
    lines = []
    for target, athena in ATHENA.items():
        got = reached(rows, target)
        if got is None:
            lines.append(f"- {100 * target:g} %: not reached by the ladder")
            continue
        kept, cheap = got["kept"], got["cheapest"]
        line = (f"- {100 * target:g} %: every run from {kept['n']}^2 on within it; "
                f"{got['interp']:.1f} CPU s interpolated ({kept['cpu']:.1f} at "
                f"{kept['n']}^2): {got['interp'] / athena:.1f}x Athena++'s {athena} CPU s")
        if cheap is not kept:
            line += (f"; the cheapest run within it, {cheap['n']}^2 ({100 * cheap['err']:.2f} "
                     f"%), {cheap['cpu']:.1f} CPU s ({cheap['cpu'] / athena:.1f}x), but "
                     "coarser than runs outside it")
        lines.append(line)
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ladder", default="16,24,32,48,64", help="cells per side of the ladder")
    p.add_argument("--reference", type=int, default=128, help="cells of the converged run")
    p.add_argument("--cfl", type=float, default=1.0, help="time.cfl of every run (default 1)")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--tag", default="", help="name of this run's RESULTS.md section")
    p.add_argument("--quick", action="store_true",
                   help="ladder 8,12 and reference 16 (a smoke check; prints only)")
    a = p.parse_args(argv)
    if a.quick:
        a.ladder, a.reference, a.no_write = "8,12", 16, True
    title = "KH roll-up at equal accuracy" + (f", {a.tag}" if a.tag else "")
    head = _report.header(title + " (bench_kh_accuracy.py)")
    run(16, a.cfl, end=0.2)                                   # warm-up: compiled caches
    rows = []
    for n in [int(v) for v in a.ladder.split(",")]:
        rows.append(run(n, a.cfl))
        print(rows[-1], flush=True)
    ref = run(a.reference, a.cfl)
    print("reference", ref, flush=True)
    for r in rows:
        r["err"] = abs(r["peak"] / ref["peak"] - 1.0)
    body = [[f"{r['n']}^2", str(r["steps"]), f"{r['cpu']:.1f} ({r['wall']:.1f})",
             f"{r['peak']:.5e}", f"{r['t_peak']:.3f}",
             f"{100 * (r['peak'] / ref['peak'] - 1):+.2f} %"] for r in rows]
    body.append([f"{ref['n']}^2 (reference)", str(ref["steps"]),
                 f"{ref['cpu']:.1f} ({ref['wall']:.1f})", f"{ref['peak']:.5e}",
                 f"{ref['t_peak']:.3f}", ""])
    lines = head
    lines += [f"- load average at end: {_report.load_average()}",
              f"- scene: `kelvin_helmholtz` in the square L x L box (L = {L}), walls at "
              f"+-L/2, uniform cells, 4 x 4 particles per cell, seed 0.01, CFL {a.cfl:g}, to "
              f"t = {T_END}; figure: the peak of the particles' kinetic_y over the run against "
              f"the {ref['n']}^2 run's", ""]
    lines += _report.table(["cells", "steps", "CPU s (wall)", "peak kinetic_y", "at t",
                            "error"], body)
    lines.append("")
    lines += summary(rows)
    print("\n".join(lines))
    if not a.no_write:
        _report.write_section(title, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
