"""A new user's whole path, end to end, in a temporary folder: flipfem installed with pip into
a fresh venv (tests/test_packaging.py's wheel and venv: Debian's Python with its system
site-packages, nothing downloaded); an initial condition of the user's own in a Python file
(docs/extending.md's blast wave) named by a scene file, checked and run on 2 ranks with the
installed ``flipfem`` command (first serially: a fresh install compiles its kernels and says
so; then under ``mpirun``, from the cache), field frames and particle dumps at every step;
the 2-rank run folder read back with meshio (``fields_all.xdmf``), h5py (``particles.h5``) and
``flipfem.read``, as README.md's "Reading results back" says."""

import json
import re

import h5py
import numpy as np
import pytest
from conftest import child_env
from mpi4py import MPI
from test_extending import doc_files
from test_meshio import _meshio_frames
from test_packaging import _run, venv, wheel  # noqa: F401 (the module fixtures)

import flipfem

#: the user's scene: 6 x 6 cells, 2 x 2 particles a cell, fields and particles every step
SCENE = """\
[scene]
description = "a blast wave of my own"

[mesh]
cells = [6, 6]
size = [1.0, 1.0]

[initial]
kind = "my_blast.py:blast"
radius = 0.3

[particles]
per_cell = [2, 2]

[solver]
shock_compression = 0.05

[output]
particles = true
particles_every = 1
fields_every = 1
"""
STEPS = 3
#: the end of the line a run that compiles prints
COMPILED = re.compile(r"compiling the numba kernels .*? done: (\d+) kernels in", re.S)
CELLS = 36
PER_CELL = 4


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="launches its own mpirun")
@pytest.mark.slow   # 41-110 s, most of it a fresh install's first compile: run with -m slow
def test_install_write_a_condition_check_run_on_two_ranks_and_read_back(venv, tmp_path):  # noqa: F811
    flipfem_cmd = venv / "bin" / "flipfem"
    work = tmp_path / "blast"
    work.mkdir()
    (work / "my_blast.py").write_text(doc_files()["blast.py"])
    (work / "scene.toml").write_text(SCENE)

    # check: the user's file is loaded and its parameters validated; nothing is written
    r = _run([flipfem_cmd, "check", "scene.toml"], cwd=work)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout.strip() == (f"scene.toml: ok (2D box mesh 6x6, initial "
                                f"'{work}/my_blast.py:blast', terms hydro)"), r.stdout
    bad = _run([flipfem_cmd, "check", "scene.toml", "--set", "initial.radius=-1"], cwd=work)
    assert bad.returncode == 2 and "initial.radius: got -1" in bad.stderr, bad.stderr
    assert sorted(p.name for p in work.iterdir()) == ["my_blast.py", "scene.toml"]

    # a first run, serial: a fresh install compiles its kernels, and says so once
    args = ["run", "scene.toml", "--set", f"time.max_steps={STEPS}", "--out"]
    r = _run([flipfem_cmd, *args, "serial"], cwd=work, env=child_env(), timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert r.stderr.count("flipfem: compiling the numba kernels") == 1, r.stderr[-3000:]
    compiled = int(COMPILED.search(r.stderr).group(1))

    # the run on 2 ranks: the kernels come from the cache (only those of the exchanges between
    # ranks, which a serial run does not call, are compiled now)
    r = _run(["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", "2", flipfem_cmd,
              *args, "R"], cwd=work, env=child_env(), timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert (f"ran scene 'scene' (2D box mesh 6x6, {CELLS * PER_CELL} particles, 2 rank(s), "
            f"terms hydro): {STEPS} steps") in r.stdout, r.stdout
    now = COMPILED.search(r.stderr)
    assert now is None or int(now.group(1)) < compiled / 2, (compiled, r.stderr[-3000:])
    run = work / "R"
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["status"], summary["steps"], summary["ranks"]) == ("finished", STEPS, 2)
    versions = json.loads((run / "versions.json").read_text())
    assert versions["initial_condition"] == "conditions/my_blast.py:blast"
    assert (run / "conditions" / "my_blast.py").read_text() == doc_files()["blast.py"]
    assert str(venv) in flipfem_cmd.read_text().splitlines()[0]   # the venv's Python ran it

    # fields: meshio on fields_all.xdmf gives every field of every frame, as flipfem.read
    result = flipfem.read(run)
    ref = result.fields()
    assert len(ref.times) == STEPS + 1
    times, frames = _meshio_frames(run / "fields_all.xdmf", ref.X)
    assert np.array_equal(times, ref.times)
    for got, want in zip(frames, ref.cells, strict=True):
        assert sorted(got) == sorted(want) == ["density", "pressure", "velocity"]
        assert np.array_equal(got["density"], want["density"])
    assert np.ptp(frames[-1]["pressure"]) > 1.0     # the hot disk is in the picture

    # particles: one file for both ranks, a dump per step, the same ids at each
    with h5py.File(run / "particles.h5", "r") as f:
        assert f.attrs["format"] == "flipfem-particles"
        assert sorted(f) == [f"step_{s}" for s in range(STEPS + 1)]
        dumps = {}
        for s in range(STEPS + 1):
            g = f[f"step_{s}"]
            assert (g.attrs["step"], g.attrs["ranks"]) == (s, 2)
            assert g.attrs["particles"] == CELLS * PER_CELL
            assert {"id", "cell", "rank", "x", "xi", "mass", "velocity", "energy"} <= set(g)
            for name in g:
                assert g[name].attrs["quantity"] and g[name].attrs["meaning"], name
            dumps[s] = {k: g[k][()] for k in ("id", "cell", "rank", "x")}
            dumps[s]["time"] = float(g.attrs["time"])
    for s, d in dumps.items():
        assert np.array_equal(np.sort(d["id"]), np.arange(CELLS * PER_CELL)), s  # no control
        assert set(d["rank"]) == {0, 1}
        ij = np.minimum((d["x"] * 6).astype(int), 5)
        assert np.array_equal(d["cell"], ij[:, 0] * 6 + ij[:, 1]), s    # global logical cell

    # track: the particle that moved most, through every dump, as the file holds it
    last, first = dumps[STEPS], dumps[0]
    moved = np.linalg.norm(last["x"][np.argsort(last["id"])]
                           - first["x"][np.argsort(first["id"])], axis=1)
    pid = int(np.argmax(moved))
    assert moved[pid] > 1e-3
    steps, t, x = result.track([pid], "x")
    assert np.array_equal(steps, np.arange(STEPS + 1))
    assert np.array_equal(t, [dumps[s]["time"] for s in range(STEPS + 1)])
    for s in range(STEPS + 1):
        assert np.array_equal(x[s, 0], dumps[s]["x"][dumps[s]["id"] == pid][0]), s
    assert np.isnan(result.track([CELLS * PER_CELL], "x")[2]).all()   # no such particle
    # the installed package reads the same (the user's Python: the venv's)
    code = f"import flipfem; print(flipfem.read('R').track([{pid}], 'x')[2].tolist())"
    r = _run([venv / "bin" / "python", "-c", code], cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    assert np.array_equal(np.array(json.loads(r.stdout)), x), r.stdout
    # the same id is the same particle on 1 rank (to the solver tolerances)
    _, _, x1 = flipfem.read(work / "serial").track([pid], "x")
    assert np.abs(x1 - x).max() < 1e-6

