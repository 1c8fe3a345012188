"""A run folder is written by one run at a time: its lock (``RUN_DIR/.lock``) refuses a second
run or a restart while a run goes on (exit 2, one line, nothing written), is released at every
end of a run, and a stale one (its process gone) is taken over and logged; a folder that
exists without a run in it is taken over and logged, one with a run's scene.toml refused."""

import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flipfem import cli
from flipfem.run import io

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["--set", "mesh.cells=[4, 4]", "--set", "particles.per_cell=[2, 2]"]


@pytest.fixture
def serial(comm):
    if comm.size > 1:
        pytest.skip("serial")


def _run(*args):
    return cli.main(["run", *args, "--quiet"])


def _one_line(capsys, comm, *words):
    err = capsys.readouterr().err.strip()
    if comm.rank == 0:
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        for w in words:
            assert w in err, (w, err)
    return err


def _files(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _dead_pid():
    """The pid of a process that has ended (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _lock(folder, **holder):
    record = {"pid": os.getpid(), "host": platform.node(), "since": "2026-01-01T00:00:00",
              **holder}
    (folder / io.LOCK).write_text(json.dumps(record) + "\n")


def _wait_rows(path, rows, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.is_file() and len(path.read_text().splitlines()) > rows:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def test_a_folder_in_use_is_refused(tmp_path, capsys, comm, serial):
    """A restart of a folder whose run still goes on wrote into it at the same time (run.log
    interleaved, an HDF5 traceback, NUL bytes in diagnostics.csv): refused now, as is a new
    run into it and a check of it; the run itself goes on, and its SIGTERM releases the lock,
    after which the restart runs."""
    out = tmp_path / "busy"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "flipfem", "run", "kelvin_helmholtz", "--quiet",
                          "--out", str(out), *SMALL, "--set", "time.end=100",
                          "--set", "output.checkpoint_every=1"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(out / "diagnostics.csv", 3, p)
        holder = json.loads((out / io.LOCK).read_text())
        assert holder["pid"] == p.pid and holder["host"] == platform.node()
        log = (out / "run.log").read_text()
        for argv in (["--restart", str(out)], ["kelvin_helmholtz", "--out", str(out), *SMALL]):
            assert _run(*argv) == 2
            _one_line(capsys, comm, str(out), "in use", f"pid {p.pid}", f"kill -TERM {p.pid}")
        assert cli.main(["check", "kelvin_helmholtz", "--out", str(out)]) == 2
        _one_line(capsys, comm, "in use")
        assert (out / "run.log").read_text().startswith(log)
        assert "restarted" not in (out / "run.log").read_text()
        assert p.poll() is None
    finally:
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=120)
    assert p.returncode == 4
    assert not (out / io.LOCK).exists()
    n = json.loads((out / "summary.json").read_text())["steps"]
    assert _run("--restart", str(out), "--set", f"time.max_steps={n + 1}") == 0
    assert not (out / io.LOCK).exists()
    assert json.loads((out / "summary.json").read_text())["steps"] == n + 1


def _checkpointed_run(folder, comm):
    assert _run("kelvin_helmholtz", "--out", str(folder), *SMALL, "--set", "time.max_steps=1",
                "--set", "output.checkpoint_every=1") == 0
    assert not (folder / io.LOCK).exists()
    comm.Barrier()            # every rank has looked before rank 0 writes a lock there


@pytest.mark.mpi
@pytest.mark.parametrize("owner", ["dead", "reused"])
def test_a_stale_lock_is_taken_over_and_logged(owner, shared_tmp, comm):
    """A lock left by a process that runs no more on this host (killed: its pid gone, or the
    pid now another process's, told by its start time) is taken over, and run.log says whose
    it was."""
    out = shared_tmp / "stale"
    _checkpointed_run(out, comm)
    pid = None
    if comm.rank == 0:        # rank 0 holds a run's lock: its pid is the one in the file
        pid = _dead_pid() if owner == "dead" else os.getpid()
        _lock(out, pid=pid, started="1")
    pid = comm.bcast(pid, root=0)
    assert _run("--restart", str(out), "--set", "time.max_steps=2") == 0
    comm.Barrier()
    log = (out / "run.log").read_text()
    assert f"took over the stale lock {out / io.LOCK} of pid {pid}" in log
    assert not (out / io.LOCK).exists()
    comm.Barrier()


@pytest.mark.mpi
def test_a_lock_of_another_host_is_refused(shared_tmp, comm, capsys):
    """Whether a run on another host still writes the folder cannot be told from here: its
    lock is refused, naming the host and pid and how to remove it by hand, and left alone."""
    out = shared_tmp / "foreign"
    _checkpointed_run(out, comm)
    if comm.rank == 0:
        _lock(out, pid=4242, host="elsewhere.example")
    comm.Barrier()
    before = _files(out)
    capsys.readouterr()
    assert _run("--restart", str(out), "--set", "time.max_steps=2") == 2
    _one_line(capsys, comm, "host elsewhere.example", "pid 4242",
              f"remove {out / io.LOCK} by hand")
    assert _files(out) == before
    comm.Barrier()


def test_a_folder_without_a_run_is_taken_over_and_logged(tmp_path, comm, serial):
    """An empty folder (made by hand), or one with only the stale lock of a run killed as it
    started, is taken over and run.log says so; before, it was reused without a word."""
    empty, killed = tmp_path / "empty", tmp_path / "killed"
    empty.mkdir()
    killed.mkdir()
    _lock(killed, pid=_dead_pid())
    for folder in (empty, killed):
        assert _run("kelvin_helmholtz", "--out", str(folder), *SMALL,
                    "--set", "time.max_steps=1") == 0
        log = (folder / "run.log").read_text()
        assert f"the folder {folder} existed without a run in it" in log, log
        assert not (folder / io.LOCK).exists()
    assert "took over the stale lock" in (killed / "run.log").read_text()


def test_a_folder_with_a_scene_but_no_run_is_refused(tmp_path, capsys, comm, serial):
    """A run killed after it wrote scene.toml but before diagnostics.csv left a folder that a
    new run silently overwrote: refused now, like a folder with a run, nothing written."""
    out = tmp_path / "half"
    out.mkdir()
    (out / "scene.toml").write_text("[scene]\n")
    before = _files(out)
    assert _run("kelvin_helmholtz", "--out", str(out), *SMALL) == 2
    _one_line(capsys, comm, str(out), "scene.toml")
    assert _files(out) == before


def test_the_lock_is_released_on_an_error(tmp_path, monkeypatch, comm, serial):
    """An unexpected error (a bug) ends the run with its traceback, summary.json says so, and
    the folder is free again."""
    from flipfem.run import simulation

    def broken(self, dt_max=None):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(simulation.Simulation, "advance", broken)
    out = tmp_path / "bug"
    with pytest.raises(ZeroDivisionError):
        _run("kelvin_helmholtz", "--out", str(out), *SMALL)
    assert json.loads((out / "summary.json").read_text())["status"] == "error"
    assert not (out / io.LOCK).exists()
