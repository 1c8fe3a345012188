"""Every way a run can fail ends cleanly: input that cannot run is refused before anything is
written (exit 2, one line), a failed step leaves a checkpoint (exit 3, one line), SIGTERM
leaves a checkpoint and complete output (exit 4), and kill -9 leaves readable output (and a
stale lock, which the restart takes over). Every end but kill -9 releases the folder's lock."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from flipfem import cli
from flipfem.run import checkpoint, io

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["--set", "mesh.cells=[4, 4]", "--set", "particles.per_cell=[2, 2]"]


@pytest.fixture
def serial(comm):
    if comm.size > 1:
        pytest.skip("serial")


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.mark.parametrize("over, words", [
    (["--set", "mesh.cells=[20000, 20000]"], ["GB", "--force", "mesh.cells"]),
    (["--set", "particles.per_cell=[1000, 1000]"], ["GB", "particles"]),
    (["--set", "mesh.size=[1e-300, 1e-300]"], ["mesh.size", "cell width"]),
    (["--set", 'scene.name="../../x"'], ["scene.name", "path separators"]),
])
def test_input_that_cannot_run_is_refused(over, words, tmp_path, monkeypatch, capsys, serial):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["check", "default", *over]) == 2
    _one_line_error(capsys, *words)
    assert cli.main(["run", "default", "--quiet", *over]) == 2
    _one_line_error(capsys, *words)
    assert list(tmp_path.iterdir()) == []           # nothing written, not even runs/


def test_negative_initial_pressure_is_refused(tmp_path, monkeypatch, capsys, serial):
    monkeypatch.chdir(tmp_path)
    over = ["--set", "initial.density_heavy=1000"]
    assert cli.main(["check", "rayleigh_taylor", *over]) == 2
    _one_line_error(capsys, "pressure is not positive", "rayleigh_taylor")
    assert cli.main(["run", "rayleigh_taylor", "--quiet", *over]) == 2
    _one_line_error(capsys, "pressure is not positive")
    assert list(tmp_path.iterdir()) == []
    assert cli.main(["check", "rayleigh_taylor"]) == 0   # the default pressure is fine


def test_seeded_state_is_checked_too(comm):
    """The particles are checked where the preflight lattice is not used (gmsh meshes, or a
    direct Simulation): a negative pressure stops the construction with the one line."""
    from flipfem import scene
    from flipfem.options import SceneError
    from flipfem.run import simulation

    s = scene.load("rayleigh_taylor", ["initial.density_heavy=1000", "mesh.cells=[4, 8]",
                                       "particles.per_cell=[2, 2]"])
    with pytest.raises(SceneError, match="pressure .specific internal energy. is not positive"):
        simulation.Simulation(s, comm)


def test_output_path_that_cannot_be_made_is_refused(tmp_path, capsys, serial):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile / "run", afile, Path("/proc/flipfem-run")):
        assert cli.main(["run", "default", "--quiet", "--out", str(out), *SMALL]) == 2
        _one_line_error(capsys, "--out")
        assert cli.main(["check", "default", "--out", str(out)]) == 2
        _one_line_error(capsys, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_memory_estimate_can_be_forced(serial):
    from flipfem import scene
    from flipfem.run import simulation

    s = scene.load("default", ["mesh.cells=[20000, 20000]"])
    need = simulation.memory_estimate(s)
    assert need > simulation.machine_memory()
    simulation.preflight(s, "unused", force=True, state=False, check_folder=False)


def test_empty_vertex_is_a_clean_exit_3(tmp_path, capsys, serial):
    """One particle per cell: a vertex loses its particles in the Kelvin-Helmholtz roll-up
    (step 54) and the consistent mass matrix is singular: checkpoint, exit 3, one line."""
    out = tmp_path / "kh1"
    assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out),
                     "--set", "particles.per_cell=[1, 1]"]) == 3
    _one_line_error(capsys, "mass-matrix solve failed", "checkpoints")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["exit_status"] == 3 and s["steps"] > 0
    ck = checkpoint.read(Path(s["checkpoint"]))
    assert ck["attrs"]["step"] == s["steps"] and ck["attrs"]["reason"] == "failure"
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert d["step"][-1] == s["steps"]


def test_failed_solve_is_retried_then_exit_3(tmp_path, capsys, serial):
    """A Newton solve held to one iteration cannot converge: retried at dt/2, dt/4, then a
    checkpoint of the state before the step and exit 3."""
    out = tmp_path / "snes"
    assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out), *SMALL,
                     "--set", "solver.snes_max_it=1", "--set", "solver.retries=2",
                     "--set", "solver.snes_rtol=1e-15", "--set", "solver.snes_atol=1e-300"]) == 3
    err = _one_line_error(capsys, "step 1 at t = 0", "SNES reason -5 DIVERGED_MAX_IT",
                          "solver.snes_max_it (now 1)")
    assert err.count("SNES reason") == 3              # dt, dt/2, dt/4
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["steps"] == 0
    ck = checkpoint.read(Path(s["checkpoint"]))
    assert ck["attrs"]["step"] == 0
    assert not (out / io.LOCK).exists()               # released on exit 3


def _start(out, *over):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "flipfem", "run", "kelvin_helmholtz",
                             "--quiet", "--out", str(out), *over], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_rows(path, rows, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.is_file() and len(path.read_text().splitlines()) > rows:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def _complete_rows(path):
    lines = path.read_text().splitlines(keepends=True)
    width = len(lines[0].split(","))
    assert all(line.endswith("\n") and len(line.split(",")) == width for line in lines)
    return len(lines) - 1


def test_sigterm_checkpoints_and_restarts(tmp_path, serial):
    """(With a misspelt PETSc option, which the interrupted run names before its end.)"""
    out = tmp_path / "term"
    p = _start(out, "--set", "time.end=100", "--set", "output.fields_every=3",
               "-flipfem_step_snes_monitr")
    _wait_rows(out / "diagnostics.csv", 5, p)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 4, err
    warning, end = err.strip().splitlines()
    assert "never used" in warning and warning.endswith(" -flipfem_step_snes_monitr")
    assert "SIGTERM" in end and "--restart" in end
    assert not (out / io.LOCK).exists()               # released on exit 4
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["exit_status"] == 4
    n = s["steps"]
    assert _complete_rows(out / "diagnostics.csv") == n + 1
    assert checkpoint.read(checkpoint.latest(out))["attrs"]["step"] == n
    rc = cli.main(["run", "--restart", str(out), "--quiet", "--set", f"time.max_steps={n + 3}"])
    assert rc == 0
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert np.array_equal(d["step"], np.arange(n + 4))
    assert json.loads((out / "summary.json").read_text())["status"] == "finished"


def test_kill_9_leaves_readable_output(tmp_path, serial):
    out = tmp_path / "kill"
    p = _start(out, "--set", "time.end=100", "--set", "output.fields_every=2",
               "--set", "output.checkpoint_every=4")
    _wait_rows(out / "diagnostics.csv", 9, p)
    p.kill()
    p.communicate(timeout=60)
    rows = _complete_rows(out / "diagnostics.csv")
    assert rows >= 9
    times = io.xdmf_times(out / "fields.xdmf")
    assert len(times) >= 4
    with h5py.File(out / "fields.h5", "r") as f:
        frames = list(f["Function/density"])
        assert len(frames) >= len(times) - 1
        for k in frames:
            assert np.all(f["Function/density"][k][()] > 0)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "running"            # what a killed run leaves: its lock too
    assert json.loads((out / io.LOCK).read_text())["pid"] == p.pid
    # the restart takes over the stale lock, drops the rows, frames and particle dumps after
    # the newest checkpoint and goes on in the same fields file
    n = checkpoint.read(checkpoint.latest(out))["attrs"]["step"]
    assert n >= 4 and n % 4 == 0
    assert cli.main(["run", "--restart", str(out), "--quiet",
                     "--set", f"time.max_steps={n + 2}"]) == 0
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert np.array_equal(d["step"], np.arange(n + 3))
    assert np.allclose(io.xdmf_times(out / "fields.xdmf"), d["time"][::2], rtol=1e-14)
    with h5py.File(out / "fields.h5", "r") as f:
        assert len(f["Function/density"]) == len(d["time"][::2])
    assert not list(out.glob("fields_from*"))
    log = (out / "run.log").read_text()
    assert f"took over the stale lock {out / io.LOCK} of pid {p.pid}" in log
    assert not (out / io.LOCK).exists()


@pytest.mark.mpi
def test_a_failed_try_is_undone(comm):
    """A failure after the solve (here: the particle move, after G2P changed the store) undoes
    the try: the retry at dt/2 gives bit for bit the step of a run with dt/2 from the start,
    the resistive term's sustained current J0 (set by the failed try) included."""
    from flipfem import scene
    from flipfem.run import simulation

    over = ["mesh.cells=[6, 10]", "particles.per_cell=[3, 3]"]
    sims = [simulation.Simulation(scene.load("tearing", [*over, f"time.dt={dt}"]), comm)
            for dt in (1.5, 0.75)]
    failing, reference = sims
    move = failing.transfer.move
    calls = []

    def broken_move(store, result, dt):
        calls.append(dt)
        if len(calls) == 1:
            raise RuntimeError("particle lost (injected)")
        return move(store, result, dt)

    failing.transfer.move = broken_move
    info = failing.advance()
    assert calls == [1.5, 0.75] and info["retries"] == 1 and info["dt"] == 0.75
    reference.advance()
    a, b = failing.store.arrays(), reference.store.arrays()
    assert list(a) == list(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert np.array_equal(failing._resistive.J0, reference._resistive.J0)
    for s in sims:
        s.destroy()


def test_a_failed_helicity_solve_is_a_nan_not_the_end_of_the_run(tmp_path, serial):
    """The helicity is a diagnostic: when its CG solve for A fails (held here to one
    iteration through its PETSc prefix), the run goes on, the column is NaN, and the run log
    says why once per row."""
    from petsc4py import PETSc

    opts = PETSc.Options()
    opts.setValue("flipfem_helicity_ksp_max_it", 1)
    try:
        out = tmp_path / "hel"
        code = cli.main(["run", "field_loop_3d", "--quiet", "--out", str(out), "--set",
                         "mesh.cells=[4, 4, 4]", "--set", "particles.per_cell=[1, 1, 1]",
                         "--set", "time.max_steps=2", "--set", "output.particles=false",
                         "--set", "output.helicity_every=1"])
    finally:
        opts.delValue("flipfem_helicity_ksp_max_it")
    assert code == 0
    d = io.read_diagnostics(out / "diagnostics.csv")
    assert len(d["step"]) == 3 and np.all(np.isnan(d["helicity"][1:]))
    assert np.all(np.isfinite(d["magnetic"]))
    log = (out / "run.log").read_text()
    assert log.count("helicity diagnostic skipped") == 2, log
    assert "finished" in log
