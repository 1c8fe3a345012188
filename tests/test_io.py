"""Output helpers: diagnostics columns, progress display, particle dumps."""

import io as pyio

import h5py
import numpy as np
import pytest

from flipfem.run import io


class FakeTTY(pyio.StringIO):
    def isatty(self):
        return True


def test_progress_shows_on_a_terminal_only(monkeypatch, comm):
    monkeypatch.setenv("TERM", "xterm")
    tty = FakeTTY()
    p = io.Progress(2.0, stream=tty)
    p.update(10, 1.0, force=True)
    p.close()
    if comm.rank == 0:
        assert "t=1/2" in tty.getvalue() and "steps/s" in tty.getvalue()
    quiet, pipe = FakeTTY(), pyio.StringIO()
    for stream, q in ((quiet, True), (pipe, False)):
        p = io.Progress(2.0, quiet=q, stream=stream)
        p.update(10, 1.0, force=True)
        p.close()
        assert stream.getvalue() == ""


def test_diagnostics_columns_and_unknown_column(tmp_path, comm):
    path = tmp_path / f"d{comm.rank}.csv"
    with io.DiagnosticsWriter(path, extra=("particles",), comm=comm.Split(comm.rank)) as w:
        w.write({"step": 3, "time": 0.5, "mass": 2.0, "particles": 7})
        with pytest.raises(KeyError):
            w.write({"step": 4, "no_such_column": 1.0})
    d = io.read_diagnostics(path)
    assert list(d)[: len(io.DIAGNOSTIC_COLUMNS)] == list(io.DIAGNOSTIC_COLUMNS)
    assert d["step"][0] == 3 and d["mass"][0] == 2.0 and d["particles"][0] == 7
    assert d["divb"][0] == 0.0


@pytest.mark.mpi
def test_particle_dump_holds_every_particle(shared_tmp, comm):
    n = 5 + comm.rank
    x = np.full((n, 2), float(comm.rank))
    path = io.write_particles(shared_tmp / "p.h5", 0, 0.25, {"x": x, "mass": np.ones(n)}, comm)
    comm.Barrier()
    total = comm.allreduce(n)
    files = sorted(shared_tmp.glob("p*.h5"))
    got = 0
    for f in files:
        with h5py.File(f, "r") as h:
            got += h["step_0/mass"].shape[0]
            assert h["step_0"].attrs["time"] == 0.25
    assert got == total
    assert path.exists()


def test_field_index_cut_short_by_a_kill_falls_back_to_the_previous_one(shared_tmp, comm):
    """DOLFINx rewrites the XDMF index at every frame; a kill in that moment leaves it cut
    short. The index before the frame is kept as fields.xdmf.bak while the frame is written,
    and the readers use it; a frame written to the end removes the backup."""
    from dolfinx import fem, mesh

    from flipfem import compat

    msh = mesh.create_unit_square(comm, 2, 2)
    f = fem.Function(compat.function_space(msh, "DG", 0))
    f.name = "density"
    path = shared_tmp / "fields.xdmf"
    bak = shared_tmp / "fields.xdmf.bak"
    w = io.FieldWriter(path, msh, comm)
    for t in (0.0, 0.5):
        f.x.array[:] = 1.0 + t
        w.write([f], t)
        assert not bak.exists()
    assert io.xdmf_times(path) == [0.0, 0.5]

    class Killed(Exception):
        pass

    class KilledMidRewrite:      # the index cut short as DOLFINx rewrites it, then the kill
        def write_function(self, *args):
            if comm.rank == 0:
                text = path.read_text()
                path.write_text(text[: len(text) // 2])
            comm.Barrier()
            raise Killed

    w._open = lambda mode: KilledMidRewrite()
    with pytest.raises(Killed):
        w.write([f], 1.0)
    assert bak.exists()
    assert io.xdmf_index(path).name == "fields.xdmf.bak"
    assert io.xdmf_times(path) == [0.0, 0.5]
