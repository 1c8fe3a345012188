"""A full disk (ENOSPC, or the quota: EDQUOT) ends a run with one line and exit status 5: a
consistent summary.json ("disk_full", or the previous one whole where even that cannot be
written), no temporary file, the checkpoints written before as they were (the newest continues
the run once there is space, to the numbers of a run that never stopped); a run that cannot
start on a full disk removes what it made. Every rank learns of a write refused on one rank.

The real disk is a small tmpfs (mounting needs root; the tests skip where it is not allowed);
the other tests inject ENOSPC into the lowest writes (os.write, os.fsync)."""

import contextlib
import errno
import json
import os
import subprocess

import numpy as np
import pytest

from flipfem import cli
from flipfem.run import checkpoint, io

SMALL = ["--set", "mesh.cells=[4, 4]", "--set", "particles.per_cell=[2, 2]"]


@pytest.fixture
def serial(comm):
    if comm.size > 1:
        pytest.skip("serial")


def _mount(path, options, comm) -> str | None:
    """Mount (or remount) a tmpfs at ``path`` on rank 0; returns why not, or None
    (collective)."""
    why = None
    if comm.rank == 0:
        if os.geteuid() != 0:
            why = "mounting a tmpfs needs root"
        else:
            try:
                r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                                   capture_output=True, text=True, timeout=30)
                why = f"cannot mount a tmpfs here: {r.stderr.strip()}" if r.returncode else None
            except (OSError, subprocess.SubprocessError) as e:
                why = f"cannot mount a tmpfs here: {e}"
    return comm.bcast(why, root=0)


@contextlib.contextmanager
def _tmpfs(path, size, comm):
    """A tmpfs of ``size`` bytes at ``path`` (the same on every rank), unmounted at the end;
    the test is skipped where it cannot be mounted."""
    if comm.rank == 0:
        path.mkdir(parents=True, exist_ok=True)
    comm.Barrier()
    why = _mount(path, f"size={size}", comm)
    if why:
        pytest.skip(why)
    try:
        yield path
    finally:
        comm.Barrier()
        if comm.rank == 0:
            subprocess.run(["umount", str(path)], capture_output=True, timeout=60)
        comm.Barrier()


def _grow(path, size, comm) -> None:
    """Free space: the tmpfs at ``path`` remounted with ``size`` bytes."""
    assert _mount(path, f"remount,size={size}", comm) is None


def _fill(path, nbytes) -> None:
    with open(path, "wb") as f:
        f.write(b"\0" * nbytes)


def _one_line(capsys, comm, *words) -> None:
    err = capsys.readouterr().err.strip()
    if comm.rank == 0:
        assert len(err.splitlines()) == 1, err
        for w in words:
            assert w in err, (w, err)


@pytest.mark.mpi
def test_a_run_that_fills_the_disk_stops_cleanly_and_restarts(shared_tmp, comm, capsys):
    """KH on 4 x 4 cells with a field frame every step and a checkpoint every 2 steps fills a
    300 kB disk within 40 steps: exit 5, one line, summary.json says so and names the newest
    checkpoint, no .tmp; on a larger disk that checkpoint continues to the numbers of the run
    that was not stopped."""
    over = [*SMALL, "--set", "output.checkpoint_every=2", "--set", "output.fields_every=1",
            "--set", "time.max_steps=40"]
    ref = shared_tmp / "ref"
    assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(ref), *over]) == 0
    capsys.readouterr()
    with _tmpfs(shared_tmp / "disk", 300 * 1024, comm) as disk:
        out = disk / "run"
        assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out), *over]) == 5
        _one_line(capsys, comm, "the disk is full: cannot write", "No space left on device",
                  f"flipfem run --restart {out}")
        s = json.loads((out / "summary.json").read_text())
        assert s["status"] == "disk_full" and s["exit_status"] == 5, s
        assert 2 <= s["steps"] < 40
        assert "the disk is full" in s["exit_reason"]
        assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
        assert not (out / io.LOCK).exists()
        last = checkpoint.latest(out)
        assert s["checkpoint"] == str(last)
        step = checkpoint.read(last, comm)["attrs"]["step"]
        assert 0 < step <= s["steps"]
        rows = (out / "diagnostics.csv").read_text()
        assert rows.endswith("\n")
        assert "disk full: the disk is full" in (out / "run.log").read_text()
        comm.Barrier()
        _grow(disk, 20 * 1024 * 1024, comm)
        assert cli.main(["run", "--restart", str(out), "--quiet"]) == 0
        assert json.loads((out / "summary.json").read_text())["status"] == "finished"
        a = io.read_diagnostics(ref / "diagnostics.csv")
        b = io.read_diagnostics(out / "diagnostics.csv")
        assert np.array_equal(a["step"], np.arange(41)) and np.array_equal(b["step"], a["step"])
        for k in a:
            if k != "wall_seconds":
                assert np.array_equal(a[k], b[k]), k


@pytest.mark.parametrize("free, existing", [(0, False), (24 * 1024, False),
                                            (44 * 1024, True)])
def test_a_run_started_on_a_full_disk_leaves_no_folder(free, existing, tmp_path, capsys,
                                                       comm, serial):
    """With no room for its lock, its scene, its first outputs or summary: exit 5, one line,
    and the disk holds what it held before (a folder that existed stays, empty)."""
    with _tmpfs(tmp_path / "disk", 64 * 1024, comm) as disk:
        out = disk / "runs" / "a"
        if existing:
            out.mkdir(parents=True)
        _fill(disk / "filler", 64 * 1024 - free)
        assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out), *SMALL,
                         "--set", "time.max_steps=3"]) == 5
        _one_line(capsys, comm, "the disk is full: cannot write", "did not start")
        assert sorted(p.name for p in disk.iterdir()) == ["filler", "runs"][:1 + existing]
        if existing:
            assert list(out.iterdir()) == []


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_checkpoint_or_summary_the_disk_refuses_leaves_the_previous_one(tmp_path, comm,
                                                                         monkeypatch):
    """(ENOSPC injected into the flush of the new file.)"""
    folder = comm.bcast(tmp_path if comm.rank == 0 else None, root=0)
    parts = {"particles": {"x": np.arange(6.0).reshape(3, 2) + comm.rank}}
    first, _, _ = checkpoint.write(folder, 1, {"time": 0.5}, parts, comm=comm)
    io.write_summary(folder, {"status": "running"}, comm)
    with monkeypatch.context() as m:
        m.setattr(os, "fsync", _no_space)
        with pytest.raises(io.DiskFull, match="ckpt_000000002.h5 .No space left on device"):
            checkpoint.write(folder, 2, {"time": 1.0}, parts, comm=comm)
        full = io.write_summary(folder, {"status": "disk_full"}, comm)
    if comm.rank == 0:
        assert isinstance(full, io.DiskFull) and full.errno == errno.ENOSPC
        assert json.loads((folder / "summary.json").read_text()) == {"status": "running"}
        assert checkpoint.list_checkpoints(folder) == [first]
        assert not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]
    assert checkpoint.read(first, comm)["attrs"]["time"] == 0.5


def test_a_line_the_disk_cuts_short_is_cut_back_off(tmp_path, monkeypatch, comm, serial):
    """run.log and diagnostics.csv keep complete lines: a write the disk cuts short (half of
    it written, then ENOSPC) is truncated away; diagnostics.csv writes no row after it."""
    log = io.RunLog(tmp_path)
    diag = io.DiagnosticsWriter(tmp_path / "diagnostics.csv")
    log("first")
    diag.write({"step": 0})
    real = os.write
    state = {"cut": False}

    def cut_short(fd, data):
        if state["cut"]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        state["cut"] = True
        return real(fd, bytes(data)[: len(data) // 2])

    with monkeypatch.context() as m:
        m.setattr(os, "write", cut_short)
        log("second")
        state["cut"] = False
        diag.write({"step": 1})
    log("third")
    diag.write({"step": 2})
    diag.close()
    lines = (tmp_path / "run.log").read_text().splitlines()
    assert [line.split(" ", 1)[1] for line in lines] == ["first", "third"]
    assert isinstance(log.failed, io.DiskFull) and isinstance(diag.failed, io.DiskFull)
    d = io.read_diagnostics(tmp_path / "diagnostics.csv")
    assert np.array_equal(d["step"], [0])
    assert (tmp_path / "diagnostics.csv").read_text().endswith("\n")


def test_disk_full_is_told_from_the_errors_of_every_writer():
    hdf5 = RuntimeError("Can't write data (file write failed: time = Thu Dec 24 2026, filename "
                        "= '/r/fields.h5', file descriptor = 19, errno = 28, error message = "
                        "'No space left on device', buf = 0x1)")
    assert str(io.disk_full(hdf5)) == ("the disk is full: cannot write /r/fields.h5 (No space "
                                       "left on device)")
    try:
        try:
            raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
        except OSError:
            raise RuntimeError("close failed") from None
    except RuntimeError as e:
        chained = e
    assert io.disk_full(chained) is None          # "from None": not its cause
    quota = RuntimeError("close failed")
    quota.__context__ = OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
    assert io.disk_full(quota, fallback="/r/x").errno == errno.EDQUOT
    assert "quota" in str(io.disk_full(quota, fallback="/r/x"))
    assert io.disk_full(OSError(errno.EACCES, "Permission denied")) is None
    assert io.disk_full(RuntimeError("Failed to close HDF5 dataset.")) is None


@pytest.mark.mpi
@pytest.mark.parametrize("where", ["diagnostics on rank 0", "particles on the last rank"])
def test_every_rank_learns_of_a_write_refused_on_one(where, shared_tmp, comm, monkeypatch,
                                                     capsys):
    """The run ends on every rank together (no hang, exit 5) when one rank's write fails:
    rank 0's diagnostics.csv (after 4 rows), or the last rank's room for a particle dump."""
    if where.startswith("diagnostics") and comm.rank == 0:
        real, calls = io.append_whole, []

        def refuse(fd, data, path):
            if path.name == "diagnostics.csv":
                calls.append(path)
                if len(calls) > 4:                   # the header and 3 rows
                    raise io.DiskFull(path)
            return real(fd, data, path)

        monkeypatch.setattr(io, "append_whole", refuse)
    if where.startswith("particles") and comm.rank == comm.size - 1:
        calls = []

        def no_room(folder, nbytes=0):
            calls.append(nbytes)
            return errno.ENOSPC if len(calls) > 3 else None

        monkeypatch.setattr(io, "out_of_space", no_room)
    out = shared_tmp / "one"
    rc = cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out), *SMALL,
                   "--set", "time.max_steps=20", "--set", "output.checkpoint_every=2",
                   "--set", "output.particles=true", "--set", "output.particles_every=1"])
    assert rc == 5
    name = "diagnostics.csv" if where.startswith("diagnostics") else "particles.h5"
    _one_line(capsys, comm, f"cannot write {out / name}", "the last checkpoint is")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "disk_full" and s["steps"] == 3
    assert s["checkpoint"] == str(checkpoint.path_for(out, 2))
