"""Stability at the extremes: the longer versions of tests/test_extremes.py.

Each case runs one of the test module's measurements at a larger size or for longer, checks
the same pass criterion, and writes one RESULTS.md section ("Extremes: <case>") with what ran,
the figures, the criterion, the verdict, and the cost (steps, process CPU and wall seconds,
load average at the start). A case that fails is reported as failing, with its figures.

Usage::

    .venv/bin/python benchmarks/bench_extremes.py [--cases mach_1e-3,rt_1000,...] [--ci]

``--ci`` runs the CI sizes instead (the figures of tests/test_extremes.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np
import test_extremes as te
from _report import header, load_average, table, write_section

EDDY_ASPECT_CFL = 0.02 * (np.sqrt(5.0 / 3.0 * 100.0) + 1.0) * 200   # dt = 0.02 on 4 x 200


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.7g}"
    return str(v)


# name -> (what ran, CI call, benchmark call, criterion text, verdict(figures) -> bool)
CASES = {
    "mach_1e-3": (
        "uniform flow at Mach 1e-3 (ringing scene), CFL 1, 4 per cell",
        lambda: te.uniform_flow(1e-3, cells=8, steps=2000),
        lambda: te.uniform_flow(1e-3, cells=16, steps=5000),
        "fluctuation energy < 10 x seed; rate over the second half < 0.02 / time",
        lambda f: f["max_over_seed"] < 10 and f["rate"] < 0.02),
    "uniform_1ppc": (
        "uniform flow, Mach 1e-2, 16^2 cells, 1 particle per cell, CFL 1",
        lambda: te.uniform_flow(1e-2, cells=16, steps=2000, per_cell=1),
        lambda: te.uniform_flow(1e-2, cells=16, steps=5000, per_cell=1),
        "runs; fluctuation energy < 10 x seed; rate < 0.02 / time",
        lambda f: f["max_over_seed"] < 10 and f["rate"] < 0.02),
    "uniform_1ppc_lumped": (
        "uniform flow, Mach 1e-2, 16^2 cells, 1 particle per cell, lumped mass matrix, CFL 1",
        lambda: te.uniform_flow(1e-2, cells=16, steps=2000, per_cell=1,
                                extra=['solver.mass_matrix="lumped"']),
        lambda: te.uniform_flow(1e-2, cells=16, steps=5000, per_cell=1,
                                extra=['solver.mass_matrix="lumped"']),
        "runs; fluctuation energy < 10 x seed; rate < 0.02 / time",
        lambda f: f["max_over_seed"] < 10 and f["rate"] < 0.02),
    "kh_1ppc_lumped": (
        "hydro KH scene, 1 particle per cell, lumped mass matrix",
        lambda: te.kh_growth(1, extra=['solver.mass_matrix="lumped"']),
        lambda: te.kh_growth(1, cells=(32, 64), extra=['solver.mass_matrix="lumped"']),
        "runs; fit residual < 0.05; energy drift < 1e-4 (the rate is reported)",
        lambda f: f["residual"] < 0.05 and abs(f["energy_drift"]) < 1e-4),
    "kh_1ppc": (
        "hydro KH scene, 1 particle per cell",
        lambda: te.kh_growth(1),
        lambda: te.kh_growth(1, cells=(32, 64)),
        "runs; rate within 5 % of the eigenvalue; fit residual < 0.05; energy drift < 1e-4",
        lambda f: abs(f["error"]) < 0.05 and f["residual"] < 0.05
        and abs(f["energy_drift"]) < 1e-4),
    "rt_1000": (
        "Rayleigh-Taylor, density ratio 1000 (Atwood 0.998), control on, dt 0.05, t = 3",
        lambda: te.rt_density_ratio(1000.0),
        lambda: te.rt_density_ratio(1000.0, cells=(32, 96)),
        "no negative mass, energy or cell density; no cell below min_per_cell; rate within "
        "10 % of the profile's eigenvalue",
        lambda f: f["lowest"] > 0 and f["fewest_per_cell"] >= f["min_per_cell"]
        and abs(f["error"]) < 0.10),
    "eddy_cfl32": (
        "confined eddy 32^2 x 16, Mach 0.077, acoustic CFL 32",
        lambda: te.eddy_large_cfl(32.0),
        lambda: te.eddy_large_cfl(32.0, end=20.0),
        "every step converges (no retry); kinetic energy kept >= 0.99; velocities within "
        "5 % rms of the exact field (step-by-step monotonicity: see largest_rise)",
        lambda f: f["retries"] == 0 and f["kinetic_end"] >= 0.99
        and f["noise_max"] < 0.05),
    "eddy_cfl128": (
        "confined eddy 32^2 x 16, Mach 0.077, acoustic CFL 128",
        lambda: te.eddy_large_cfl(128.0, extra=["solver.retries=0"]),
        lambda: te.eddy_large_cfl(128.0, end=4.0),
        "as CFL 32 (the benchmark keeps the default retries, to t = 4, to show what they do)",
        lambda f: f["retries"] == 0 and f["kinetic_end"] >= 0.99
        and f["noise_max"] < 0.05),
    "sound_aspect50": (
        "sound wave on n x n cells of 50 : 1 (box 1 x 0.02), k = 2 pi (1, 50) (every cell "
        "crossed by 2 pi / n in both directions), one period, against its twin in index space "
        "(45 degrees on n x n square cells); CI n = 32, benchmark n = 64",
        lambda: te.sound_wave_aspect_twin(32),
        lambda: te.sound_wave_aspect_twin(64),
        "phase-speed error within 1e-3 (relative) of the twin's; amplitude kept within 1 %",
        lambda f: abs(f["relative_difference"]) < 1e-3 and abs(f["amplitude_kept"] - 1) < 0.01),
    "eddy_aspect50": (
        "confined eddy on 4 x 200 cells (h_x = 50 h_y), dt 0.02, one rotation period",
        lambda: te.eddy_large_cfl(EDDY_ASPECT_CFL, cells=(4, 200), per_cell=(2, 2)),
        lambda: te.eddy_large_cfl(EDDY_ASPECT_CFL, cells=(4, 200), per_cell=(4, 4)),
        "as the eddy at CFL 32",
        lambda f: f["retries"] == 0 and f["kinetic_end"] >= 0.99
        and f["noise_max"] < 0.05),
    "alfven_beta1e-4": (
        "oblique Alfven wave (2.5D) at beta 1e-4 (p = 1.6e-4); CI 32 cells per wavelength, half "
        "a period; benchmark 64 cells, one period, 64 steps",
        lambda: te.alfven_low_beta(1e-4, n=32),
        lambda: te.alfven_low_beta(1e-4, n=64, steps_per_period=64, periods=1.0),
        "phase speed within 1 %; loss < 1 % per period; div B < 1e-10; energies > half start",
        lambda f: abs(f["speed_error"]) < 0.01 and 0 <= f["loss_per_period"] < 0.01
        and f["divb_max"] < 1e-10 and f["min_energy_over_start"] > 0.5),
    "loop_beta1e-4": (
        "advected field loop, v = (2, 1), t = 2, beta 1e-4 inside the loop",
        lambda: te.field_loop_low_beta(1e-4),
        lambda: te.field_loop_low_beta(1e-4, cells=(128, 64)),
        "magnetic energy kept >= 0.95 and <= 1.01; div B < 1e-10; energies > half start",
        lambda f: f["kept"] >= 0.95 and f["max"] <= 1.01 and f["divb_max"] < 1e-10
        and f["min_energy_over_start"] > 0.5),
    "tearing_ideal": (
        "Harris sheet (tearing scene), no resistivity, simple seed 1e-7; CI 16 x 48, dt 12, "
        "T = 600; benchmark 32 x 96, dt 3, T = 1033",
        lambda: te.tearing_ideal(cells=(16, 48), dt=6.0, end=600.0),
        lambda: te.tearing_ideal(cells=(32, 96), dt=3.0, end=1033.0),
        "the envelope of the B_z mode (largest over [3T/4, T] / largest over [T/4, T/2]) grows "
        "no more than the S = 1e5 eigenmode would over T/2 (rate 9.68e-4)",
        lambda f: f["envelope_growth"] <= f["envelope_growth_S1e5"]),
    "sine_eta_large": (
        "resistive decay of a sine field at eta = 1 (S = 1e-2)",
        lambda: te.sine_decay_large_eta(),
        lambda: te.sine_decay_large_eta(eta=10.0, n=64, dt=2.5e-4, end=0.005),
        "rate within 1 % of 2 eta k^2; W falls every step; div B < 1e-12",
        lambda f: abs(f["rate_error"]) < 0.01 and f["largest_rise"] < 0
        and f["divb_max"] < 1e-12),
    "shock_mach10": (
        "Mach 10 shock tube (benchmarks/shock_tube.toml), CFL 0.5",
        lambda: te.strong_shock(),
        lambda: te.strong_shock(cells=400),
        "runs; particle energies > 0; shock within 2 cells; plateau within 5 % at every cell",
        lambda f: f["min_energy"] > 0 and abs(f["shock_error_cells"]) <= 2
        and f["plateau_dev"] < 0.05),
}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--ci", action="store_true", help="the CI sizes of tests/test_extremes.py")
    a = p.parse_args(argv)
    for name in a.cases.split(","):
        what, ci, bench, criterion, verdict = CASES[name]
        load = load_average()
        lines = header(f"Extremes: {name}" + (" (CI size)" if a.ci else ""))
        w0 = time.perf_counter()
        r = (ci if a.ci else bench)()
        wall = time.perf_counter() - w0
        ok = not r.failure and verdict(r.figures)
        rows = [[k, _fmt(v)] for k, v in r.figures.items()]
        lines += ["", f"{what}. Criterion: {criterion}.", "",
                  *table(["figure", "value"], rows), "",
                  f"- verdict: **{'pass' if ok else 'FAIL'}**"
                  + (f" (the run stopped: {r.failure})" if r.failure else ""),
                  f"- cost: {r.steps} steps, {r.cpu:.1f} s CPU, {wall:.1f} s wall "
                  f"(load average at start {load})"]
        print("\n".join(lines), flush=True)
        write_section(f"extremes {name}{' ci' if a.ci else ''}", lines)


if __name__ == "__main__":
    main()
