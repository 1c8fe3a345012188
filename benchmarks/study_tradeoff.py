"""Speed against accuracy: every knob's error and CPU cost on three problems with a reference.

Problems (each at two base resolutions, A and B = 2A):

- ``kh``: MHD Kelvin-Helmholtz (the ``kelvin_helmholtz`` scene with ``magnetic``, B_x = 0.1,
  Alfven Mach 10), the growth rate of |a_k| (v_z, the seeded mode) fitted over
  t in [0.25, 2.5] against the eigenvalue of the initialised profile (flipfem.theory.eigenmode):
  error = rate / sigma - 1 (signed).
- ``loop``: the advected field loop (``field_loop``, v = (2, 1)) to t = ``LOOP_END``, a time at
  which the uniformly translated particles are not back on their starting lattice
  (at t = 2 every particle is back at its start and W_B = W_B(0) by construction).
  Error: 1 - min_t W_B(t) / W_B(0) over the run (the magnetic energy lost; 0 is exact) and,
  second, the L1 error of |B| (grid cells) against the exact translated loop's cell averages,
  relative to the exact L1 norm (sum_c V_c ||B_c| - <|B_exact|>_c| / sum_c V_c <|B_exact|>_c).
- ``eddy``: the confined eddy (a steady Euler solution, ``confined_eddy``), E_k(t) / E_k(0)
  after 10 turnovers (t = 20, the centre's period 2 / U): error = E_k / E_k(0) - 1 (signed;
  FLIP's dissipation makes it negative).

Knobs, one at a time from each problem's defaults, at both resolutions: particles per cell,
dt (or CFL) x 1/2 ... x 16, theta, the cell shape, consistent or lumped mass, the field transfer
(MHD), the hourglass strength, particle shifting, the FLIP/PIC blend, particle control, and
the SNES/KSP tolerances; cells x 1/2, x 2, x 4 of A. Particle control: "control on" is the
scene's control with its default limits (a cell is split below half and merged above twice
the seeded number), "control tight" acts on every cell that lost 2 particles or gained 2 n
(n x n seeded). Then, per problem, the pairs of the (up to) three single changes that lowered
the error at both A and B, most per CPU second, at A and B.

Cost: process CPU seconds of the whole run (Simulation construction to the end, measured
diagnostics included) and the process's peak resident memory during the case (VmHWM, reset
before each case through /proc/self/clear_refs where the kernel allows it) above its resident
memory at the start of the case (the cases run one after another in one process).

Each case runs once; its result is a JSON file under ``benchmarks/tradeoff_cache/`` (the key
is the problem and its override list), so a stopped run continues where it was, and
``--report`` rebuilds docs/tradeoff.md and its figures from the cache without running.

Usage::

    .venv/bin/python benchmarks/study_tradeoff.py [--problems kh,loop,eddy] [--list]
        [--report] [--max-cases N]
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import os
import re
import sys
import time
from pathlib import Path

if __name__ == "__main__":
    # the script's own runs only: a test that imports this module must not change the thread
    # count numba may already have started with
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from _report import table, write_section

HERE = Path(__file__).resolve().parent
CACHE = HERE / "tradeoff_cache"
DOCS = HERE.parent / "docs"

#: field loop end time: the translation (2 t, t) = (1.04, 0.52) is off the particles' start
#: lattice at every resolution and particle number of the study (:func:`lattice_offset`, recorded
#: per case: >= 0.08 of a particle spacing)
LOOP_END = 0.52

#: Athena++ on the 2D field loop to t = 2 (docs/validation.md): retained magnetic energy at
#: 64x32, 128x64, 256x128, 512x256, cost at 1.5e6 zone-cycles per CPU second on this machine
#: (359 CPU-s at 512x256, i.e. ~4100 cycles there; cycles ~ resolution)
ATHENA_LOOP = {"cells": [(64, 32), (128, 64), (256, 128), (512, 256)],
               "kept": [0.497, 0.791, 0.890, 0.938]}


def athena_cost(nx: int, ny: int) -> float:
    """CPU seconds of Athena++ on the loop at nx x ny to t = 2 (cycles ~ nx, 359 s at 512)."""
    cycles = 359.0 * 1.5e6 / (512 * 256) * nx / 512
    return nx * ny * cycles / 1.5e6


# -- problems -------------------------------------------------------------------------------

PROBLEMS = {
    "kh": {"scene": "kelvin_helmholtz",
           "base": ['physics.terms=["hydro", "magnetic"]', "initial.field=0.1"],
           "cells": {"A": (16, 32), "B": (32, 64)}, "ppc": 4, "dt": ("time.dt", 0.02),
           "magnetic": True, "title": "MHD Kelvin-Helmholtz growth rate",
           "error": "rate / eigenvalue - 1"},
    "loop": {"scene": "field_loop", "base": [f"time.end={LOOP_END}"],
             "cells": {"A": (64, 32), "B": (128, 64)}, "ppc": 2, "dt": ("time.cfl", 1.0),
             "magnetic": True, "title": "field-loop advection",
             "error": "1 - min W_B / W_B(0)"},
    "eddy": {"scene": "confined_eddy", "base": ["time.end=20.0", "time.dt=0.04"],
             "cells": {"A": (16, 16), "B": (32, 32)}, "ppc": 4, "dt": ("time.dt", 0.04),
             "magnetic": False, "title": "confined eddy, 10 turnovers",
             "ladder": (0.5,),  # 64^2 would pass the per-run CPU cap
             "error": "E_k(t = 20) / E_k(0) - 1"},
}


def cells_override(c) -> str:
    return f"mesh.cells=[{c[0]}, {c[1]}]"


def ppc_override(n: int) -> str:
    return f"particles.per_cell=[{n}, {n}]"


def knobs(problem: str) -> list[tuple[str, list[str]]]:
    """(knob label, overrides) of the one-at-a-time changes from the problem's defaults."""
    P = PROBLEMS[problem]
    out = [(f"ppc {n}x{n}", [ppc_override(n)]) for n in (1, 2, 3, 4, 6) if n != P["ppc"]]
    key, v = P["dt"]
    name = "dt" if key == "time.dt" else "cfl"
    out += [(f"{name} x{f:g}", [f"{key}={v * f:g}"]) for f in (0.5, 2, 4, 8, 16)]
    out += [(f"theta {th:g}", [f"solver.theta={th}"]) for th in (0.6, 1.0)]
    out += [("cell shape ngp", ['particles.cell_shape="ngp"']),
            ("lumped mass", ['solver.mass_matrix="lumped"'])]
    if P["magnetic"]:
        out += [("field transfer mass_matrix", ['solver.field_transfer="mass_matrix"'])]
    out += [(f"hourglass {k:g}", [f"solver.hourglass={k}"]) for k in (0.0, 1.0, 10.0)]
    out += [(f"shift {s:g}", [f"particles.shift={s}"]) for s in (0.0, 1.0)]
    out += [(f"flip {a:g}", [f"solver.flip={a}"]) for a in (0.99, 0.9)]
    # control needs >= 9 particles per cell (the b-spline's moments): 3 x 3 where fewer
    n = max(P["ppc"], 3)
    more = [] if n == P["ppc"] else [ppc_override(n)]
    tag = "" if n == P["ppc"] else f" ({n}x{n})"
    out += [(f"control on{tag}", ["control.enabled=true", *more]),
            (f"control tight{tag}", ["control.enabled=true", f"control.min_per_cell={n * n - 2}",
                                     f"control.max_per_cell={n * n + 2 * n}", *more]),
            ("tolerances loose", ["solver.snes_rtol=1e-4", "solver.ksp_rtol=1e-3"]),
            ("tolerances tight", ["solver.snes_rtol=1e-11", "solver.ksp_rtol=1e-9"])]
    return out


def case_key(problem: str, overrides: list[str]) -> str:
    """Cache key: the problem, its base overrides and the case's (order-free)."""
    text = json.dumps([problem, PROBLEMS[problem]["base"], sorted(overrides)])
    return f"{problem}-{hashlib.sha1(text.encode()).hexdigest()[:12]}"


def cases_stage1(problem: str) -> list[dict]:
    """The defaults and the one-at-a-time changes at A and B, and the cell ladder."""
    P = PROBLEMS[problem]
    out = []
    for res in ("A", "B"):
        cells = cells_override(P["cells"][res])
        out.append({"problem": problem, "res": res, "knob": "defaults", "overrides": [cells]})
        for label, over in knobs(problem):
            out.append({"problem": problem, "res": res, "knob": label,
                        "overrides": [cells, *over]})
    a = P["cells"]["A"]
    for f, name in ((0.5, "cells x1/2"), (4, "cells x4")):
        if f not in P.get("ladder", (0.5, 4)):
            continue
        c = (int(a[0] * f), int(a[1] * f))
        out.append({"problem": problem, "res": f"{c[0]}x{c[1]}", "knob": name,
                    "overrides": [cells_override(c)]})
    if problem == "loop":  # the same measures near t = 2 (off the lattice there too)
        for res in ("A", "B"):
            out.append({"problem": problem, "res": res, "knob": "end t = 1.98",
                        "overrides": [cells_override(P["cells"][res]), "time.end=1.98"]})
            out.append({"problem": problem, "res": res, "knob": "end t = 1.98, cfl x16",
                        "overrides": [cells_override(P["cells"][res]), "time.end=1.98",
                                      f"time.cfl={16 * P['dt'][1]:g}"]})
    return out


def best_singles(problem: str, results: dict, n: int = 3) -> list[tuple[str, list[str]]]:
    """The (up to) ``n`` single changes that lowered |error| below the defaults' at both A
    and B (a gain at one resolution only is often a cancellation of errors of opposite
    sign), ranked by the smaller of their gains per CPU second at A and B,
    gain = log(|e_default| / |e|) / max(cost / cost_default, 0.25); one change per option."""
    P = PROBLEMS[problem]
    cells = {res: cells_override(P["cells"][res]) for res in ("A", "B")}
    base = {res: results.get(case_key(problem, [c])) for res, c in cells.items()}
    if any(b is None or b.get("error") is None for b in base.values()):
        return []
    scored = []
    for label, over in knobs(problem):
        gains = []
        for res, c in cells.items():
            r = results.get(case_key(problem, [c, *over]))
            if r is None or r.get("error") is None or not np.isfinite(r["error"]):
                break
            e, e0 = abs(r["error"]), abs(base[res]["error"])
            if e >= e0:
                break
            gains.append(np.log(e0 / max(e, 1e-300)) / max(r["cpu"] / base[res]["cpu"], 0.25))
        if len(gains) == 2:
            scored.append((min(gains), label, over))
    scored.sort(key=lambda s: -s[0])
    picked, seen = [], set()
    for _, label, over in scored:
        opt = over[0].split("=")[0]
        if opt not in seen:
            picked.append((label, over))
            seen.add(opt)
        if len(picked) == n:
            break
    return picked


#: budget rule: a run is stopped after this many CPU seconds (recorded as failed: over budget)
CASE_CPU_CAP = 180.0

#: budget rule: a knob is not run at B when at A it cost more than this many times the
#: defaults and was less accurate than them (listed as skipped in the report)
SKIP_COST = 4.0


def skip_at_b(case: dict, results: dict) -> bool:
    """True for a one-at-a-time case at B whose run at A was dominated by the defaults at A
    (larger |error|, or failed) and cost more than SKIP_COST times them."""
    if case["res"] != "B" or case["knob"] not in dict(knobs(case["problem"])):
        return False
    P = PROBLEMS[case["problem"]]
    over = case["overrides"][1:]
    a = cells_override(P["cells"]["A"])
    ra = results.get(case_key(case["problem"], [a, *over]))
    d = results.get(case_key(case["problem"], [a]))
    if ra is None or d is None or d.get("error") is None:
        return False
    worse = ra.get("error") is None or abs(ra["error"]) > abs(d["error"])
    return bool(worse and _finite(ra.get("cpu")) and ra["cpu"] > SKIP_COST * d["cpu"])


def cases_pairs(problem: str, results: dict) -> list[dict]:
    P = PROBLEMS[problem]
    best = best_singles(problem, results)
    out = []
    for i in range(len(best)):
        for j in range(i + 1, len(best)):
            (l1, o1), (l2, o2) = best[i], best[j]
            for res in ("A", "B"):
                out.append({"problem": problem, "res": res, "knob": f"{l1} + {l2}",
                            "overrides": [cells_override(P["cells"][res]), *o1, *o2]})
    return out


# -- measurements ---------------------------------------------------------------------------

def lattice_offset(cells, ppc: int, t: float) -> float:
    """Distance (in particle spacings, max over x and y) of the loop's translation (2 t, t)
    from the nearest whole particle spacing: 0 means every particle is on a start site."""
    h = np.array([2.0 / cells[0], 1.0 / cells[1]]) / ppc
    s = np.array([2.0 * t, t]) / h
    return float(np.max(np.abs(s - np.round(s))))


def kh_eigenvalue(field: float = 0.1) -> float:
    from flipfem.theory import eigenmode

    a, L = 0.05, 0.706611033196
    m = eigenmode.fastest(2 * np.pi / L, 0.5, lambda z: 1 + 0 * z,
                          lambda z: 0.5 * np.tanh(z / a), lambda z: field + 0 * z,
                          gamma=5 / 3, p_top=2.4, N=96, map_c=3.0)
    return float(m.sigma.real)


def loop_exact_abs_b(x0: np.ndarray, shift, radius: float, strength: float, size, origin,
                     sub: int = 6) -> np.ndarray:
    """Cell averages of |B| of the exact loop (|B| = A0 for r < R, 0 outside) translated by
    ``shift`` in the periodic box, by ``sub`` x ``sub`` midpoint samples of each cell.

    Args:
        x0: (n, 4, 2) cell vertex coordinates (lm.cell_vertices order of a box: the samples
            use the bilinear map of the cell, vertices ordered 0:(0,0) 1:(1,0) 2:(0,1) 3:(1,1)).
    Returns:
        (n,) cell averages.
    """
    s = (np.arange(sub) + 0.5) / sub
    a, b = np.meshgrid(s, s, indexing="ij")
    a, b = a.ravel(), b.ravel()
    w = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)  # (m, 4)
    pts = np.einsum("mk,nkd->nmd", w, x0)                                       # (n, m, 2)
    size, origin = np.asarray(size), np.asarray(origin)
    centre = origin + 0.5 * size + np.asarray(shift)
    d = pts - centre
    d -= size * np.round(d / size)
    inside = np.linalg.norm(d, axis=2) < radius
    return strength * inside.mean(axis=1)


def _vertex_order_ok(x0) -> bool:
    """lm.cell_vertices follows the tensor order 0:(0,0) 1:(1,0) 2:(0,1) 3:(1,1)."""
    e1 = x0[:, 1] - x0[:, 0]
    e2 = x0[:, 2] - x0[:, 0]
    return bool(np.all(np.abs(e1[:, 1]) < 1e-12 * np.abs(e1[:, 0]).max())
                and np.all(np.abs(e2[:, 0]) < 1e-12 * np.abs(e2[:, 1]).max()))


def _reset_peak_memory() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _memory_mb(what: str = "VmHWM") -> float:
    """The process's peak (VmHWM) or current (VmRSS) resident memory in MB."""
    try:
        m = re.search(what + r":\s+(\d+) kB", Path("/proc/self/status").read_text())
        return int(m.group(1)) / 1024.0
    except (OSError, AttributeError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class OverBudget(RuntimeError):
    """A run passed CASE_CPU_CAP."""


def _advance(sim, end: float, c0: float) -> int:
    """One step (dt capped at the end time); returns the step's retries; raises OverBudget."""
    if time.process_time() - c0 > CASE_CPU_CAP:
        raise OverBudget(f"stopped at t = {sim.t:.4g}: over the {CASE_CPU_CAP:g} CPU-s cap")
    return sim.advance(dt_max=end - sim.t)["retries"]


def measure(problem: str, overrides: list[str]) -> dict:
    """Run one case; returns its error(s), cost and run figures."""
    from flipfem import scene as scn
    from flipfem.run import diagnostics, simulation

    P = PROBLEMS[problem]
    gc.collect()
    rss0 = _memory_mb("VmRSS")
    reset = _reset_peak_memory()
    c0, w0 = time.process_time(), time.perf_counter()
    out: dict = {"failed": None}
    scene = scn.load(P["scene"], [*P["base"], *overrides])
    sim = simulation.Simulation(scene)
    out["particles"] = int(sim.store.x.shape[0])
    out["cells"] = list(scene.mesh.cells)
    end = scene.time.end
    steps = retries = 0
    try:
        if problem == "kh":
            # diagnostics.mode_history's loop, keeping each step's retries
            mode = {"k": np.array([2 * np.pi / scene.mesh.size[0], 0.0]), "component": 1,
                    "quantity": "velocity"}
            t, a = [sim.t], [diagnostics.mode_amplitude(sim.store, mode, sim.comm)]
            while sim.t < end * (1 - 1e-12):
                retries += _advance(sim, end, c0)
                t.append(sim.t)
                a.append(diagnostics.mode_amplitude(sim.store, mode, sim.comm))
            steps = sim.step
            out["rate"] = diagnostics.fit_growth(np.array(t), np.array(a), 0.25, 2.5).rate
        elif problem == "loop":
            tr = sim.transfer
            tr.to_grid(sim.store)
            w = [tr.magnetic_energy]
            while sim.t < end * (1 - 1e-12):
                retries += _advance(sim, end, c0)
                tr.magnetic_field(sim.store)
                w.append(tr.magnetic_energy)
            steps = sim.step
            B, _ = tr.magnetic_field(sim.store)
            p = scene.initial.params
            v = np.asarray(p["velocity"])
            exact = loop_exact_abs_b(tr.x0, v * sim.t, p["radius"], p["strength"],
                                     scene.mesh.size, scene.mesh.origin)
            V = tr.volume0
            out["l1"] = float(np.sum(V * np.abs(np.linalg.norm(B, axis=1) - exact))
                              / np.sum(V * exact))
            w = np.array(w) / w[0]
            out["kept_min"], out["kept_end"] = float(w.min()), float(w[-1])
            out["lattice_offset"] = lattice_offset(scene.mesh.cells,
                                                   scene.particles.per_cell[0], sim.t)
        else:
            k0 = sim.totals()["kinetic"]
            while sim.t < end * (1 - 1e-12):
                retries += _advance(sim, end, c0)
            steps = sim.step
            out["kinetic"] = sim.totals()["kinetic"] / k0
    except OverBudget as e:
        out["failed"] = str(e)
    except simulation.SolverFailure as e:
        out["failed"] = f"t = {sim.t:.4g}: {str(e)[:200]}"
        steps = sim.step
    sim.destroy()
    out["cpu"] = time.process_time() - c0
    out["wall"] = time.perf_counter() - w0
    out["peak_mb"] = _memory_mb() if reset else None
    out["rss_start_mb"] = rss0
    out["steps"] = steps
    out["retries"] = retries
    out["t_end"] = float(sim.t)
    return out


def error_of(problem: str, r: dict, ref: float | None) -> float | None:
    if r.get("failed"):
        return None
    if problem == "kh":
        return r["rate"] / ref - 1.0
    if problem == "loop":
        return 1.0 - r["kept_min"]
    return r["kinetic"] - 1.0


# -- cache ----------------------------------------------------------------------------------

def load_cache() -> dict:
    out = {}
    for f in sorted(CACHE.glob("*-*.json")):
        r = json.loads(f.read_text())
        out[f.stem] = r
    return out


def run_case(case: dict, refs: dict) -> dict:
    key = case_key(case["problem"], case["overrides"])
    path = CACHE / f"{key}.json"
    if path.exists():
        return json.loads(path.read_text())
    try:
        r = measure(case["problem"], case["overrides"])
    except Exception as e:  # a scene or setup error: record it, go on with the next case
        r = {"failed": f"{type(e).__name__}: {str(e)[:200]}", "cpu": float("nan"),
             "wall": float("nan"), "peak_mb": None, "steps": 0}
    r.update(case)
    r["key"] = key
    r["error"] = error_of(case["problem"], r, refs.get(case["problem"]))
    r["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    r["load"] = list(os.getloadavg())
    CACHE.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(r, indent=1, sort_keys=True))
    tmp.replace(path)
    return r


def log_session(cases: int, cpu: float, wall_start: float) -> None:
    """Record this process's figures (cases run, its whole CPU time so far) in the cache's log
    (one entry per process, rewritten after each case)."""
    path = CACHE / "sessions.json"
    log = json.loads(path.read_text()) if path.exists() else []
    log = [s for s in log if s.get("pid") != os.getpid() or s.get("start_ts") != wall_start]
    log.append({"pid": os.getpid(), "start_ts": wall_start, "cases": cases, "cpu": cpu,
                "wall": time.time() - wall_start,
                "start": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(wall_start)),
                "end": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "load_end": list(os.getloadavg())})
    path.write_text(json.dumps(log, indent=1))


def warm_up():
    """Compile/load the numba kernels outside the timed cases (a tiny MHD and hydro run)."""
    from flipfem import scene as scn
    from flipfem.run import simulation

    for name, over in (("kelvin_helmholtz", ['physics.terms=["hydro", "magnetic"]',
                                             "initial.field=0.1", "mesh.cells=[4, 8]",
                                             "time.end=0.06"]),
                       ("field_loop", ["mesh.cells=[8, 4]", "time.end=0.05"]),
                       ("confined_eddy", ["mesh.cells=[4, 4]", "time.end=0.02",
                                          "control.enabled=true", "control.interval=1"]),
                       ("field_loop", ["mesh.cells=[8, 4]", "time.end=0.05",
                                       'solver.field_transfer="mass_matrix"',
                                       'particles.cell_shape="ngp"',
                                       'solver.mass_matrix="lumped"'])):
        sim = simulation.Simulation(scn.load(name, over))
        while sim.t < sim.scene.time.end * (1 - 1e-12):
            sim.advance(dt_max=sim.scene.time.end - sim.t)
        sim.destroy()




# -- report ---------------------------------------------------------------------------------

#: the error levels the summary asks the cheapest run for, per problem
LEVELS = {"kh": (0.01, 0.005, 0.002), "loop": (0.002, 0.001), "eddy": (0.01, 0.003)}
RES_COLOUR = {"A": "C0", "B": "C1"}


def _finite(x) -> bool:
    return x is not None and np.isfinite(x)


def problem_rows(problem: str, results: dict) -> list[dict]:
    """The problem's cached runs, cheapest first (failed runs last)."""
    rows = [r for r in results.values() if r.get("problem") == problem]
    return sorted(rows, key=lambda r: (r.get("error") is None,
                                       r["cpu"] if _finite(r.get("cpu")) else np.inf))


def pareto_front(cost, error) -> list[int]:
    """Indices of the runs no cheaper run beats: |error| below that of every cheaper run
    (ties in cost: the smaller error first), in order of cost."""
    cost, err = np.asarray(cost, float), np.abs(np.asarray(error, float))
    order = np.lexsort((err, cost))
    front, best = [], np.inf
    for i in order:
        if np.isfinite(err[i]) and np.isfinite(cost[i]) and err[i] < best:
            front.append(int(i))
            best = err[i]
    return front


def _pct(e, digits=3) -> str:
    return "failed" if e is None else f"{100 * e:+.{digits}g} %"


def _label(r) -> str:
    return f"{r['res']} {r['knob']}" if r["res"] in ("A", "B") else r["knob"]


def plot_problem(problem: str, rows: list[dict], path: Path, second: str | None = None):
    """Log-log |error| against CPU seconds, every run a point (triangle up: error > 0, down:
    < 0), the Pareto front drawn; the loop's Athena++ anchors where they exist."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("error", PROBLEMS[problem]["error"])]
    if second:
        panels.append(second)
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.8), squeeze=False)
    for ax, (field, ylabel) in zip(axes[0], panels, strict=True):
        ok = [r for r in rows if _finite(r.get(field)) and r[field] != 0]
        cost = [r["cpu"] for r in ok]
        err = [r[field] for r in ok]
        for r in ok:
            col = RES_COLOUR.get(r["res"], "C2")
            ax.plot(r["cpu"], abs(r[field]), "^" if r[field] > 0 else "v", color=col,
                    ms=5, alpha=0.8)
        for r in ok:
            if r["knob"] == "defaults":
                ax.plot(r["cpu"], abs(r[field]), "o", mfc="none", mec="k", ms=11)
        ax.plot([], [], "o", mfc="none", mec="k", label="defaults")
        front = pareto_front(cost, err)
        fc = [cost[i] for i in front]
        fe = [abs(err[i]) for i in front]
        ax.plot(fc, fe, "-", drawstyle="steps-post", color="k", lw=1, label="Pareto front")
        for i in front:
            ax.annotate(_label(ok[i]), (cost[i], abs(err[i])), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        if problem == "loop" and field == "error":
            ac = [athena_cost(*c) for c in ATHENA_LOOP["cells"]]
            ae = [1 - k for k in ATHENA_LOOP["kept"]]
            ax.plot(ac, ae, "k*", ms=9, label="Athena++ (t = 2)")
            for c, x, y in zip(ATHENA_LOOP["cells"], ac, ae, strict=True):
                ax.annotate(f"{c[0]}x{c[1]}", (x, y), fontsize=7, xytext=(4, -8),
                            textcoords="offset points")
        for res, col in (*RES_COLOUR.items(), ("cells ladder", "C2")):
            ax.plot([], [], "o", color=col, label=res if len(res) > 1 else
                    f"{res}: {'x'.join(map(str, PROBLEMS[problem]['cells'][res]))}")
        ax.plot([], [], "^", color="grey", label="error > 0")
        ax.plot([], [], "v", color="grey", label="error < 0")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("CPU seconds of the run")
        ax.set_ylabel(f"|{ylabel}|")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(PROBLEMS[problem]["title"])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cheapest_within(rows: list[dict], level: float, field: str = "error"):
    ok = [r for r in rows if _finite(r.get(field)) and abs(r[field]) <= level
          and _finite(r.get("cpu"))]
    return min(ok, key=lambda r: r["cpu"]) if ok else None


def knob_pairs(problem: str, results: dict) -> list[tuple[str, dict | None, dict | None]]:
    """(knob, run at A, run at B) for the defaults and every one-at-a-time knob."""
    P = PROBLEMS[problem]
    out = []
    for label, over in [("defaults", []), *knobs(problem)]:
        ra, rb = (results.get(case_key(problem, [cells_override(P["cells"][r]), *over]))
                  for r in ("A", "B"))
        out.append((label, ra, rb))
    return out


def summary_lines(problem: str, results: dict) -> list[str]:
    """Per problem: the defaults at A and B, the cheapest runs within the error levels,
    the knobs that cost more and are no more accurate than the defaults at both resolutions,
    and the knobs whose error changes sign between A and B or against the defaults."""
    rows = problem_rows(problem, results)
    pairs = knob_pairs(problem, results)
    d = {res: results.get(case_key(problem, [cells_override(PROBLEMS[problem]["cells"][res])]))
         for res in ("A", "B")}
    out = []
    for res in ("A", "B"):
        if d[res] is not None:
            c = PROBLEMS[problem]["cells"][res]
            out.append(f"- defaults at {c[0]}x{c[1]}: {_pct(d[res]['error'])}, "
                       f"{d[res]['cpu']:.1f} CPU-s")
    for level in LEVELS[problem]:
        r = cheapest_within(rows, level)
        out.append(f"- cheapest run within {100 * level:g} %: " + (
            "none" if r is None else
            f"{_label(r)} ({r['cells'][0]}x{r['cells'][1]}): {_pct(r['error'])}, "
            f"{r['cpu']:.1f} CPU-s"))
    worse = []
    for label, ra, rb in pairs[1:]:
        ok = True
        for r, res in ((ra, "A"), (rb, "B")):
            if r is None or d[res] is None:
                ok = False
                break
            if r.get("error") is not None and (abs(r["error"]) < abs(d[res]["error"])
                                               or r["cpu"] < 0.95 * d[res]["cpu"]):
                ok = False
        if ok:
            worse.append(label)
    out.append("- costs as much (within 5 %) or more and is no more accurate than the defaults "
               "at both resolutions (or fails): " + (", ".join(worse) or "none"))
    flips = []
    for label, ra, rb in pairs:
        if ra and rb and ra.get("error") is not None and rb.get("error") is not None:
            if np.sign(ra["error"]) != np.sign(rb["error"]):
                flips.append(f"{label} ({_pct(ra['error'])} at A, {_pct(rb['error'])} at B)")
    out.append("- error changes sign between A and B: " + ("; ".join(flips) or "none"))
    return out


def _steps(problem: str, r: dict) -> str:
    """Steps taken, and how many were retried at dt/2 (solver not converged at dt)."""
    n = r.get("steps", 0)
    if r.get("retries"):
        return f"{n} ({r['retries']} retried)"
    if "retries" not in r and PROBLEMS[problem]["dt"][0] == "time.dt" and r.get("t_end"):
        dt = next((float(o.split("=")[1]) for o in r["overrides"] if o.startswith("time.dt=")),
                  PROBLEMS[problem]["dt"][1])
        nominal = int(np.ceil(r["t_end"] / dt - 1e-6))
        if n > nominal + 1:
            return f"{n} (> {nominal}: retried)"
    return str(n)


def case_table(problem: str, rows: list[dict]) -> list[str]:
    front = {id(rows[i]) for i in pareto_front([r["cpu"] if r.get("error") is not None
                                                else np.nan for r in rows],
                                               [r["error"] if r.get("error") is not None
                                                else np.nan for r in rows])}
    head = ["run", "cells", "particles", "steps", "error"]
    if problem == "loop":
        head += ["L1 of abs(B)", "W_B(end)/W_B(0)"]
    head += ["CPU s", "wall s", "memory MB", "front"]
    out = []
    for r in rows:
        row = [_label(r), f"{r['cells'][0]}x{r['cells'][1]}" if "cells" in r else "?",
               str(r.get("particles", "")), _steps(problem, r),
               _pct(r.get("error")) if not r.get("failed") else f"failed at {r['failed'][:12]}"]
        if problem == "loop":
            row += [f"{100 * r['l1']:.3g} %" if "l1" in r else "",
                    f"{r['kept_end']:.5f}" if "kept_end" in r else ""]
        row += [f"{r['cpu']:.2f}", f"{r['wall']:.2f}",
                f"{r['peak_mb'] - r['rss_start_mb']:.0f}" if r.get("peak_mb")
                and r.get("rss_start_mb") else "?",
                "*" if id(r) in front else ""]
        out.append(row)
    return table(head, out)


def knob_table(problem: str, results: dict) -> list[str]:
    rows = []
    for label, ra, rb in knob_pairs(problem, results):
        cells = []
        P = PROBLEMS[problem]
        over = dict([("defaults", []), *knobs(problem)])[label]
        skipped = skip_at_b({"problem": problem, "res": "B", "knob": label,
                             "overrides": [cells_override(P["cells"]["B"]), *over]}, results)
        for r in (ra, rb):
            if r is None:
                cells += ["skipped (budget)" if skipped and r is rb else "not run", ""]
            else:
                cells += [_pct(r.get("error")), f"{r['cpu']:.1f}"]
        extra = []
        if problem == "loop":
            extra = [f"{100 * r['l1']:.3g} %" if r and "l1" in r else "" for r in (ra, rb)]
        rows.append([label, *cells, *extra])
    head = ["knob", "error A", "CPU s A", "error B", "CPU s B"]
    if problem == "loop":
        head += ["L1 A", "L1 B"]
    return table(head, rows)


def study_totals(results: dict) -> dict:
    cpu = [r["cpu"] for r in results.values() if _finite(r.get("cpu"))]
    loads = [r["load"][0] for r in results.values() if r.get("load")]
    dates = sorted(r["date"] for r in results.values() if r.get("date"))
    path = CACHE / "sessions.json"
    sessions = json.loads(path.read_text()) if path.exists() else []
    return {"cases": len(results), "case_cpu": float(np.sum(cpu)),
            "process_cpu": float(sum(s["cpu"] for s in sessions)),
            "process_wall": float(sum(s["wall"] or 0.0 for s in sessions)),
            "sessions": len(sessions), "load": (min(loads), max(loads)) if loads else None,
            "first": dates[0] if dates else "?", "last": dates[-1] if dates else "?"}


def report(results: dict, refs: dict) -> None:
    """docs/tradeoff.md's generated sections, its figures and the README summary."""
    from _report import machine, versions

    tot = study_totals(results)
    m, v = machine(), versions()
    lines = ["## How the study ran", "",
             f"- cases: {tot['cases']}, run {tot['first']} to {tot['last']} in "
             f"{tot['sessions']} process(es)",
             f"- CPU time: {tot['case_cpu']:.0f} s summed over the cases "
             f"({tot['case_cpu'] / 60:.1f} min); the study processes' whole CPU time "
             f"{tot['process_cpu']:.0f} s (warm-up and the eigenvalue included), wall "
             f"{tot['process_wall']:.0f} s",
             f"- machine: {m['cpu']}, {m['cores']}, memory {m['memory']}; one case at a time, "
             "NUMBA_NUM_THREADS=1, shared with other jobs: the 1-minute load average at the "
             "end of the cases ranged over "
             + (f"{tot['load'][0]:.2f} to {tot['load'][1]:.2f}" if tot["load"] else "?"),
             "- versions: " + ", ".join(f"{k} {x}" for k, x in v.items()),
             f"- KH reference: the eigenvalue {refs['kh']:.6f} of the initialised profile "
             "(flipfem.theory.eigenmode, 96 Chebyshev points)", ""]
    write_section("tradeoff-run", lines, DOCS / "tradeoff.md")
    readme = []
    seconds = {"loop": ("l1", "L1 error of abs(B) against the exact translated loop")}
    for prob in PROBLEMS:
        rows = problem_rows(prob, results)
        if not rows:
            continue
        png = DOCS / f"tradeoff_{prob}.png"
        plot_problem(prob, rows, png, seconds.get(prob))
        P = PROBLEMS[prob]
        a, b = P["cells"]["A"], P["cells"]["B"]
        sec = [f"## {P['title']}", "",
               f"Error: {P['error']} (signed: > 0 above the reference). A = {a[0]}x{a[1]}, "
               f"B = {b[0]}x{b[1]} cells; the defaults: {P['ppc']}x{P['ppc']} particles per "
               f"cell, {P['dt'][0]} = {P['dt'][1]:g}, the scene's other settings "
               f"(`flipfem/problems/scenes/{P['scene']}.toml`, overridden by "
               f"{', '.join(f'`{o}`' for o in P['base'])}).", "",
               f"![{P['title']}: error against CPU seconds](tradeoff_{prob}.png)", "",
               "Summary (generated from the cache):", "", *summary_lines(prob, results), "",
               "Each knob at both resolutions:", "", *knob_table(prob, results), "",
               "Every run, cheapest first (front: on the Pareto front):", "",
               *case_table(prob, rows), ""]
        write_section(f"tradeoff-{prob}", sec, DOCS / "tradeoff.md")
        d = [results.get(case_key(prob, [cells_override(P["cells"][r])])) for r in "AB"]
        best = cheapest_within(rows, LEVELS[prob][-1])
        readme.append(
            f"| {P['title']} ({P['error']}) | "
            + " / ".join(_pct(r["error"]) if r else "?" for r in d) + " | "
            + " / ".join(f"{r['cpu']:.1f}" if r else "?" for r in d) + " | "
            + ("none" if best is None else
               f"{100 * LEVELS[prob][-1]:g} %: {_label(best)}, {best['cpu']:.1f} CPU-s") + " |")
    print(f"study: {tot['cases']} cases, {tot['case_cpu']:.0f} CPU-s in the cases")
    return readme


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--problems", default="kh,loop,eddy")
    p.add_argument("--list", action="store_true", help="list the cases and which are cached")
    p.add_argument("--report", action="store_true", help="only rebuild docs from the cache")
    p.add_argument("--max-cases", type=int, default=None, help="stop after running N cases")
    p.add_argument("--run-only", action="store_true", help="run the cases, write no report")
    a = p.parse_args(argv)
    problems = a.problems.split(",")
    refs = {"kh": kh_eigenvalue()} if "kh" in problems else {}
    if not a.report:
        ran = 0
        cached = load_cache()
        warmed = False
        c_start, w_start = time.process_time(), time.time()
        rank = {"A": 0, "B": 1}
        for stage in (1, 2):
            if stage == 1:
                cases = sorted((c for prob in problems for c in cases_stage1(prob)),
                               key=lambda c: rank.get(c["res"], 2))
            else:
                now = load_cache()
                cases = [c for prob in problems for c in cases_pairs(prob, now)]
            for case in cases:
                prob = case["problem"]
                key = case_key(prob, case["overrides"])
                if a.list:
                    print(f"{key} {'cached' if key in cached else 'todo  '} "
                          f"{case['res']:>7} {case['knob']}")
                    continue
                if key in cached:
                    continue
                if skip_at_b(case, cached):
                    print(f"{prob:5} {case['res']:>7} {case['knob']:32} skipped (budget: "
                          "dominated and costly at A)", flush=True)
                    continue
                if a.max_cases is not None and ran >= a.max_cases:
                    break
                if not warmed:
                    warm_up()
                    warmed = True
                r = run_case(case, refs)
                cached[key] = r
                ran += 1
                err = r["error"]
                print(f"{prob:5} {case['res']:>7} {case['knob']:32} "
                      f"err {'failed' if err is None else f'{err:+.4e}'} "
                      f"cpu {r['cpu']:7.1f} s  peak {r['peak_mb'] or 0:6.0f} MB", flush=True)
                log_session(ran, time.process_time() - c_start, w_start)
        if a.list or a.run_only:
            return
    rows = report(load_cache(), refs or {"kh": kh_eigenvalue()})
    write_section("tradeoff-readme", [
        "| problem (error) | defaults at A / B | CPU-s A / B | cheapest run within |",
        "|---|---:|---:|---|", *rows], HERE.parent / "README.md")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
