"""Mutated scenes run, not only parse: exit 0, 2 or 3, never a traceback, no half-written folder.

Each case takes a small built-in scene, changes one key of the option table to a value drawn
from that key's kind (valid, at a bound, beyond a bound, of the wrong type), and runs one step
in-process through the CLI (``flipfem run ... --set time.max_steps=1``). What `flipfem check`
accepts must start, and what it refuses must leave nothing behind.

The sweep takes every built-in scene (tiny: at most 4 cells and 2 particles per cell per
direction, two steps) and sets each numeric key, of the option table, of the scene's initial
condition and of its kinematic flow, to its bounds and to the extreme values its row allows
(+-1e12, 0, +-5e-324; integers +-10^12, 0, 1; a list: the value in every entry). The verdict:
exit 0, or exit 2 with one line on stderr and no folder, or exit 3 with one line (a step that
failed after its retries). The whole sweep is marked ``slow``; the default suite runs the
inputs that once failed and every 97th case.
"""

import json
import random

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import cli
from flipfem import scene as scn
from flipfem.problems import conditions, kinematic
from flipfem.theory import linmhd

BASES = {
    "kelvin_helmholtz": ["mesh.cells=[4, 8]", "particles.per_cell=[2, 2]"],
    "default": ["mesh.cells=[4, 8]", "particles.per_cell=[2, 2]"],
    "rayleigh_taylor": ["mesh.cells=[4, 8]", "particles.per_cell=[2, 2]"],
    "field_loop": ["mesh.cells=[8, 4]", "particles.per_cell=[2, 2]"],
    "tearing": ["mesh.cells=[4, 8]", "particles.per_cell=[2, 2]"],
    "field_loop_3d": ["mesh.cells=[2, 2, 4]", "particles.per_cell=[2, 2, 2]"],
}
FIXED = {"time.max_steps", "output.checkpoint_seconds", "scene.name"}


def _values(opt, rng: random.Random) -> list[str]:
    """TOML values for one option: valid ones, bounds, out-of-range and wrong-typed ones."""
    k = opt.kind
    if k in ("float", "int"):
        out = ["0", "-1", "1", "3", "1e300", "-1e-300", '"text"', "true"]
        if k == "float":
            out += ["0.5", "1e-12", "nan", "inf"]
        for b in (opt.lo, opt.hi):
            if b is not None:
                out += [repr(float(b) if k == "float" else int(b))]
        if isinstance(opt.default, (int, float)) and not isinstance(opt.default, bool):
            out += [repr(opt.default * 2), repr(-opt.default)]
        return out
    if k == "bool":
        return ["true", "false", "1", '"yes"']
    if k == "str":
        return [f'"{c}"' for c in (opt.choices or ())] + ['""', '"bogus"', "1"]
    # lists
    elem = {"float_list": ["0.5", "-1.0", "0.0", "2.0"], "int_list": ["0", "-1", "1", "3"],
            "bool_list": ["true", "false"], "str_list": [f'"{c}"' for c in (opt.choices or ())]
            + ['"bogus"']}[k]
    out = ["[]", "1", '"x"']
    for n in (1, 2, 3, 4):
        out.append("[" + ", ".join(rng.choice(elem) for _ in range(n)) + "]")
    return out


def cases(n: int = 120, seed: int = 20261216):
    rng = random.Random(seed)
    keys = [(sec, opt) for sec, opts in scn.OPTIONS.items() for opt in opts
            if f"{sec}.{opt.key}" not in FIXED]
    out = []
    for _ in range(n):
        base = rng.choice(sorted(BASES))
        sec, opt = rng.choice(keys)
        value = rng.choice(_values(opt, rng))
        out.append((base, f"{sec}.{opt.key}={value}"))
    return out


#: the default suite's share of the mutations (the first of the seeded list); the rest are
#: marked slow (the whole list took 55 s of the serial suite's 1250, 2026-12-25)
DEFAULT_MUTATIONS = 40


@pytest.mark.filterwarnings("default")   # a SceneWarning is an answer, not a traceback
@pytest.mark.parametrize("base, mutation", [
    c if i < DEFAULT_MUTATIONS else pytest.param(*c, marks=pytest.mark.slow)
    for i, c in enumerate(cases())])
def test_mutated_scene_runs_or_is_refused_cleanly(base, mutation, tmp_path, capsys):
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("in-process runs of one rank")
    out = tmp_path / "run"
    argv = ["run", base, "--out", str(out), "--quiet"]
    for o in [*BASES[base], mutation, "time.max_steps=1"]:
        argv += ["--set", o]
    code = cli.main(argv)              # a traceback here fails the test with the mutation
    err = capsys.readouterr().err
    assert code in (0, 2, 3), (code, err)
    if code == 2:
        assert err.startswith("flipfem: ") and err.count("\n") == 1, err
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())
    else:
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] in ("finished", "failed", "completed", "ok"), summary


# -- every built-in scene, every numeric key at its bounds and at extreme allowed values -----
#: the keys the sweep leaves alone: its own step limit, and the wall-clock checkpoint timer
SWEEP_FIXED = {"time.max_steps", "output.checkpoint_seconds"}
#: extreme values tried for every numeric key (those its Option row allows)
EXTREMES = (1e12, -1e12, 0.0, 5e-324, -5e-324)
INT_EXTREMES = (10**12, -10**12, 0, 1)


def _tiny(name: str) -> list[str]:
    """Overrides that make a built-in scene tiny: at most 4 cells per direction (box meshes)
    and 2 particles per cell per direction, two steps."""
    s = scn.load(name, check_files=False)
    out = ["time.max_steps=2", "particles.per_cell=["
           + ", ".join(str(min(n, 2)) for n in s.particles.per_cell) + "]"]
    if s.mesh.kind == "box":
        out.append("mesh.cells=[" + ", ".join(str(min(n, 4)) for n in s.mesh.cells) + "]")
    return out


def _bound_values(opt) -> list:
    """The option's bounds (an open bound: the nearest number inside) and the extremes; only
    the values its row allows."""
    is_int = opt.kind.startswith("int")
    vals = list(INT_EXTREMES if is_int else EXTREMES)
    for b, open_, step in ((opt.lo, opt.lo_open, 1), (opt.hi, opt.hi_open, -1)):
        if b is None:
            continue
        if is_int:
            vals.append(int(b) + (step if open_ else 0))
        else:
            vals.append(float(np.nextafter(b, step * np.inf)) if open_ else float(b))
    out = []
    for v in vals:
        try:
            opt._scalar(v, "", "")
        except scn.SceneError:
            continue
        if v not in out:
            out.append(v)
    return out


def _numeric_keys(name: str):
    """(section.key, Option, list length or None) of every numeric key of a built-in scene:
    the option table's, its initial condition's and its kinematic flow's."""
    s = scn.load(name, check_files=False)
    rows = [(f"{sec}.{o.key}", o) for sec, opts in scn.OPTIONS.items()
            if sec not in ("initial", "kinematic") for o in opts]
    rows += [(f"initial.{o.key}", o) for o in conditions.get(s.initial.kind).params]
    if s.kinematic.enabled:
        rows += [(f"kinematic.{o.key}", o) for o in kinematic.get(s.kinematic.flow).params]
    for key, o in rows:
        if key in SWEEP_FIXED or o.kind not in ("float", "int", "float_list", "int_list"):
            continue
        if o.kind.endswith("_list"):
            n = o.length
            length = s.dim if n == "dim" or n is None else (s.dim if s.dim in n else n[0])
        else:
            length = None
        yield key, o, length


def _toml(v) -> str:
    return repr(v) if isinstance(v, int) else repr(float(v))


def sweep_cases() -> list[tuple[str, str]]:
    """(scene, "section.key=value") for every built-in scene, numeric key and bound or
    extreme value (a list key: the value in every entry)."""
    out = []
    for name in scn.builtin_scenes():
        for key, opt, length in _numeric_keys(name):
            for v in _bound_values(opt):
                text = _toml(v) if length is None else "[" + ", ".join([_toml(v)] * length) + "]"
                out.append((name, f"{key}={text}"))
    return out


#: the default suite's share of the sweep: inputs at the edges of the checks (a boost is a
#: Galilean change of frame, which the linear theory of the seed follows; a degenerate wave
#: field, a normal field with the eigenmode seed, an absurd gamma, counts beyond a PETSc
#: integer, a grading without finite vertices, overlapping 3D loops, a magnetopause box without
#: its slices are refused up front), with their exit status, and every 193rd case of the sweep
SWEEP_SAMPLE = {
    ("kelvin_helmholtz", "initial.boost=-1000000.0"): 0,
    ("default", "initial.boost=-1000000.0"): 0,
    ("magnetopause", "initial.boost=1000000000000.0"): 0,
    ("default", "initial.field_normal=1000000000000.0"): 2,
    ("fast_wave", "initial.field_parallel=1000000000000.0"): 2,
    ("slow_wave", "initial.field_perp2=1000000000000.0"): 2,
    ("slow_wave", "initial.field_parallel=0.0"): 2,
    ("alfven_wave", "initial.field_parallel=0.0"): 2,
    ("default", "physics.gamma=1e300"): 2,
    ("alfven_wave", "initial.field_parallel=5e-324"): 2,
    ("brio_wu", "solver.snes_max_it=1000000000000"): 2,
    ("sod", "solver.ksp_max_it=1000000000000"): 2,
    ("noh", "output.snapshots=1000000000000"): 2,
    ("field_helix", "particles.per_cell=[1000000000000, 1000000000000, 1000000000000]"): 2,
    ("kelvin_helmholtz", "mesh.grading_ratio=[1000000000000.0, 1000000000000.0]"): 2,
    ("field_loop_3d", "initial.radius=1000000000000.0"): 2,
    ("magnetopause", "mesh.cells=[1, 1, 1]"): 2,
}


#: sweep cases that still fail, with the reason; run last, as an error of hypre stays set in
#: the process (every later hypre call fails with it)


def _verdict(name, mutation, tmp_path, capsys):
    """Run the tiny scene with the mutation in-process; the verdict: exit 0 (a summary was
    written), 2 (one line on stderr, no folder) or 3 (one line, a failed run's summary)."""
    out = tmp_path / "run"
    argv = ["run", name, "--out", str(out), "--quiet"]
    for o in [*_tiny(name), mutation]:
        argv += ["--set", o]
    code = cli.main(argv)              # a traceback here fails the test with the mutation
    err = capsys.readouterr().err
    assert code in (0, 2, 3), (code, err)
    if code == 0:
        assert json.loads((out / "summary.json").read_text())["status"] != "failed"
    else:
        assert err.startswith("flipfem: ") and err.count("\n") == 1, (code, err)
    if code == 2:
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())
    return code, err


@pytest.mark.filterwarnings("default")
@pytest.mark.parametrize("name, mutation",
                         [*SWEEP_SAMPLE, *sweep_cases()[::193]])
def test_scene_at_bounds_and_extremes_sample(name, mutation, tmp_path, capsys):
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("in-process runs of one rank")
    code, err = _verdict(name, mutation, tmp_path, capsys)
    if (name, mutation) in SWEEP_SAMPLE:
        assert code == SWEEP_SAMPLE[name, mutation], (code, err)
        if code == 2:                                   # the message names the key
            assert mutation.partition("=")[0] in err, err


def test_a_boost_moves_the_layer_eigenvalue_by_minus_i_k_boost():
    """The linear theory of a shear layer under a Galilean boost U0 of 1e6: the same growth
    rate, the frequency shifted by -k U0 (the spectrum is solved in the layer's frame, so its
    filter of spurious eigenvalues, |sigma| >= 1e6, keeps the physical ones)."""
    k = 2.0 * np.pi

    def sigma(boost):
        return linmhd.solve(48, -1.0, 1.0, k, np.ones_like, lambda z: 0.5 * np.tanh(z / 0.1)
                            + boost, np.zeros_like, p_at_top=1.0)[0]

    s0, s1 = sigma(0.0), sigma(-1e6)
    assert s0.real > 0.5
    assert abs(s1.real - s0.real) < 1e-8 * s0.real
    assert abs(s1.imag - (s0.imag + k * 1e6)) < 1e-6 * k * 1e6




@pytest.mark.slow
@pytest.mark.filterwarnings("default")
@pytest.mark.parametrize("name, mutation", sweep_cases())
def test_scene_at_bounds_and_extremes(name, mutation, tmp_path, capsys, record_property):
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("in-process runs of one rank")
    code, err = _verdict(name, mutation, tmp_path, capsys)
    record_property("exit", code)       # the verdicts, in a --junitxml report
    record_property("stderr", err.strip())
