"""Mutated scenes run, not only parse: exit 0, 2 or 3, never a traceback, no half-written folder.

Each case takes a small built-in scene, changes one key of the option table to a value drawn
from that key's kind (valid, at a bound, beyond a bound, of the wrong type), and runs one step
in-process through the CLI (``flipfem run ... --set time.max_steps=1``). What `flipfem check`
accepts must start, and what it refuses must leave nothing behind.
"""

import json
import random

import pytest
from mpi4py import MPI

from flipfem import cli
from flipfem import scene as scn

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


@pytest.mark.parametrize("base, mutation", cases())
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
