"""benchmarks/study_tradeoff.py: its Pareto front, cache, pair choice, the exact translated
field loop, and one tiny case end to end (runtime ~3 s)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import study_tradeoff as st


def test_importing_the_study_leaves_the_thread_environment_alone():
    """A test imports this script at collection, after numba has read NUMBA_NUM_THREADS: if the
    import set it, numba's next compile in the same process (any later test) raised "Cannot set
    NUMBA_NUM_THREADS to a different value once the threads have been launched" whenever the
    suite ran without the Makefile's environment."""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_NUM_THREADS",
                                                             "OMP_NUM_THREADS")}
    code = ("import os, sys; sys.path.insert(0, sys.argv[1]); import study_tradeoff; "
            "print(sorted(k for k in ('NUMBA_NUM_THREADS', 'OMP_NUM_THREADS') if k in os.environ))")
    out = subprocess.run([sys.executable, "-c", code, str(Path(st.__file__).parent)], env=env,
                         capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_pareto_front_keeps_only_runs_no_cheaper_run_beats():
    cost = [1.0, 2.0, 3.0, 4.0, 5.0, 2.0, np.nan]
    err = [0.5, -0.1, 0.3, 0.05, -0.05, 0.2, 1e-9]
    # 0 (cheapest), 1 (|-0.1| < 0.5; beats the equally cheap 0.2), 3; 2, 5 are beaten by 1;
    # 4 ties 3's |error| at a higher cost; the nan-cost run is never on the front
    assert st.pareto_front(cost, err) == [0, 1, 3]
    assert st.pareto_front([], []) == []


def test_cache_runs_a_case_once_and_keys_ignore_override_order(tmp_path, monkeypatch):
    calls = []

    def fake(problem, overrides):
        calls.append(overrides)
        return {"failed": None, "kinetic": 0.99, "cpu": 1.5, "wall": 2.0, "peak_mb": 1.0,
                "steps": 3, "cells": [4, 4], "particles": 64}

    monkeypatch.setattr(st, "CACHE", tmp_path)
    monkeypatch.setattr(st, "measure", fake)
    case = {"problem": "eddy", "res": "A", "knob": "x", "overrides": ["a=1", "b=2"]}
    r1 = st.run_case(case, {})
    assert r1["error"] == pytest.approx(-0.01)
    r2 = st.run_case({**case, "overrides": ["b=2", "a=1"]}, {})
    assert len(calls) == 1 and r2 == r1
    assert list(tmp_path.glob("*.json")) == [tmp_path / f"{r1['key']}.json"]
    assert json.loads((tmp_path / f"{r1['key']}.json").read_text())["knob"] == "x"
    assert st.load_cache(  # load_cache reads the module's CACHE
    ) == {r1["key"]: r1}
    # a different base (e.g. another end time) is another case
    assert st.case_key("eddy", ["a=1"]) != st.case_key("kh", ["a=1"])


def test_best_singles_needs_a_gain_at_both_resolutions_ranked_per_cpu():
    P = st.PROBLEMS["eddy"]
    cells = {r: st.cells_override(P["cells"][r]) for r in ("A", "B")}
    res = {st.case_key("eddy", [cells["A"]]): {"error": -0.01, "cpu": 10.0},
           st.case_key("eddy", [cells["B"]]): {"error": -0.004, "cpu": 40.0}}
    knobs = dict(st.knobs("eddy"))
    # (error, cpu) at A and at B
    fake = {"ppc 6x6": ((-0.001, 40.0), (-0.001, 160.0)),
            "ppc 3x3": ((-0.002, 10.0), (-0.002, 40.0)),
            "dt x0.5": ((-0.005, 20.0), (-0.002, 80.0)),
            "shift 0": ((-0.02, 5.0), (-0.003, 20.0)),       # worse at A
            "hourglass 0": ((0.001, 9.0), (0.006, 36.0)),    # better at A only: cancellation
            "hourglass 1": ((-0.0099, 9.0), (-0.0039, 36.0))}
    for label, runs in fake.items():
        for (e, c), r in zip(runs, ("A", "B"), strict=True):
            res[st.case_key("eddy", [cells[r], *knobs[label]])] = {"error": e, "cpu": c}
    best = st.best_singles("eddy", res)
    # gains min over A, B: ppc 3x3 min(log 5, log 2) = 0.69 beats ppc 6x6's
    # min(log 10, log 4) / 4 (one ppc only); dt x0.5 min(log 2 / 2, log 2 / 2) = 0.35;
    # hourglass 1 min(log(1/0.99), log(4/3.9)) / 0.9 > 0; hourglass 0 and shift 0 are out
    assert [b[0] for b in best] == ["ppc 3x3", "dt x0.5", "hourglass 1"]
    pairs = st.cases_pairs("eddy", res)
    assert len(pairs) == 6 and {p["res"] for p in pairs} == {"A", "B"}
    assert pairs[0]["overrides"] == [cells["A"], *knobs["ppc 3x3"], *knobs["dt x0.5"]]


def test_exact_loop_average_and_lattice_offset():
    n = 64
    x = np.linspace(-1, 1, 2 * n + 1)
    y = np.linspace(-0.5, 0.5, n + 1)
    X, Y = np.meshgrid(x[:-1], y[:-1], indexing="ij")
    h = x[1] - x[0]
    x0 = np.stack([np.stack([X.ravel() + a * h, Y.ravel() + b * h], axis=1)
                   for b in (0, 1) for a in (0, 1)], axis=1)
    mean = lambda s: st.loop_exact_abs_b(x0, s, 0.3, 1e-3, (2.0, 1.0), (-1.0, -0.5))  # noqa
    a0 = mean((0.0, 0.0))
    # disk area pi R^2 to the sampling (6 x 6 midpoints per cell)
    assert a0.sum() * h * h / 1e-3 == pytest.approx(np.pi * 0.09, rel=2e-3)
    assert np.array_equal(mean((2.0, 1.0)), a0)          # one box along both: periodic
    assert mean((0.9, 0.0)).sum() == pytest.approx(a0.sum(), rel=2e-3)  # wraps the edge
    assert st.lattice_offset((64, 32), 2, 2.0) == pytest.approx(0.0, abs=1e-9)
    assert st.lattice_offset((64, 32), 2, st.LOOP_END) > 0.25


def test_one_tiny_loop_case_end_to_end():
    r = st.measure("loop", ["mesh.cells=[16, 8]", "time.end=0.1"])
    assert r["failed"] is None and r["cells"] == [16, 8] and r["steps"] > 1
    assert 0.9 < r["kept_min"] <= r["kept_end"] + 1e-12 <= 1.0 + 1e-9
    # at 16 x 8 the b-spline deposit smears the loop's edge over ~2 cells of 0.125 (R = 0.3):
    # a large but bounded L1 error of |B|
    assert 0.05 < r["l1"] < 0.6
    assert r["cpu"] > 0 and st.error_of("loop", r, None) == pytest.approx(1 - r["kept_min"])
