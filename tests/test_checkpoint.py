"""Checkpoints and restart: a run stopped at step N and continued gives, at step 2N, the same
particle arrays (bit for bit) and the same diagnostics rows as the run that was not stopped."""

import json

import numpy as np
import pytest

from flipfem import cli
from flipfem.run import checkpoint, io

#: columns that measure the wall clock, not the state
CLOCK_COLUMNS = ("wall_seconds", "control_seconds")

SCENES = {
    "hydro": ("kelvin_helmholtz", ["mesh.cells=[8, 8]", "particles.per_cell=[2, 2]"], 4),
    # magnetic, resistive with the sustained current J0, particle control every 2 steps,
    # the mass-matrix field transfer, snapshots (their records and sampling generator)
    "magnetic": ("tearing", ["mesh.cells=[6, 10]", "particles.per_cell=[3, 3]",
                             "control.enabled=true", "control.interval=2",
                             "output.particles=true", "output.snapshots=3",
                             "output.fields_every=2"], 3),
    # 3D resistive: the running helicity change helicity_resistive
    "magnetic_3d": ("field_helix", ["mesh.cells=[3, 3, 3]", "particles.per_cell=[2, 2, 2]"], 2),
}


def _run(args):
    return cli.main(["run", *args, "--quiet"])


def _rows(folder):
    d = io.read_diagnostics(folder / "diagnostics.csv")
    return {k: v for k, v in d.items() if k not in CLOCK_COLUMNS}


def _final_particles(folder, step, comm):
    ck = checkpoint.read(checkpoint.path_for(folder, step), comm)
    assert ck["attrs"]["step"] == step
    return ck


def _same_state(a, b):
    assert set(a["particles"]) == set(b["particles"])
    for k in a["particles"]:
        assert np.array_equal(a["particles"][k], b["particles"][k]), k
    assert set(a["arrays"]) == set(b["arrays"])
    for k in a["arrays"]:
        assert np.array_equal(a["arrays"][k], b["arrays"][k]), k
    assert a["attrs"]["time"] == b["attrs"]["time"]
    assert a["attrs"]["state"]["sim"] == b["attrs"]["state"]["sim"]


@pytest.mark.mpi
@pytest.mark.parametrize("case", sorted(SCENES))
def test_restart_is_bit_identical(case, shared_tmp, comm):
    name, sets, n = SCENES[case]
    over = [a for s in sets for a in ("--set", s)]
    whole, cut, moved = shared_tmp / "whole", shared_tmp / "cut", shared_tmp / "moved"
    assert _run([name, "--out", str(whole), *over, "--set", f"time.max_steps={2 * n}",
                 "--set", f"output.checkpoint_every={n}"]) == 0
    assert _run([name, "--out", str(cut), *over, "--set", f"time.max_steps={n}",
                 "--set", f"output.checkpoint_every={n}"]) == 0
    comm.Barrier()
    first = checkpoint.path_for(cut, n)
    # into a new folder from the step-n checkpoint file, then in the same folder
    assert _run(["--restart", str(first), "--out", str(moved),
                 "--set", f"time.max_steps={2 * n}"]) == 0
    assert _run(["--restart", str(cut), "--set", f"time.max_steps={2 * n}"]) == 0
    comm.Barrier()
    ref = _final_particles(whole, 2 * n, comm)
    ref_rows = _rows(whole)
    assert len(ref_rows["step"]) == 2 * n + 1
    for folder in (cut, moved):
        _same_state(ref, _final_particles(folder, 2 * n, comm))
        rows = _rows(folder)
        assert set(rows) == set(ref_rows)
        for k in ref_rows:
            assert np.array_equal(rows[k], ref_rows[k]), (folder.name, k)
    if comm.rank == 0:
        s = json.loads((cut / "summary.json").read_text())
        assert s["status"] == "finished" and s["steps"] == 2 * n
        assert "restarted from" in (cut / "run.log").read_text()
    if case == "magnetic":
        assert ref["attrs"]["state"]["sim"]["J0"]          # the sustained current is carried
        if comm.rank == 0:
            a, b = np.load(whole / "snapshots.npz"), np.load(cut / "snapshots.npz")
            assert sorted(a.files) == sorted(b.files)
            for k in a.files:
                assert np.array_equal(a[k], b[k]), k
    if case == "magnetic_3d":
        assert ref["attrs"]["state"]["sim"]["helicity_resistive"] != 0.0
    comm.Barrier()


def test_restart_refuses_unsafe_keys(tmp_path, capsys, comm):
    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "r"
    assert _run(["kelvin_helmholtz", "--out", str(out), "--set", "mesh.cells=[4, 4]",
                 "--set", "particles.per_cell=[2, 2]", "--set", "time.max_steps=1",
                 "--set", "output.checkpoint_every=1"]) == 0
    capsys.readouterr()
    assert _run(["--restart", str(out), "--set", "mesh.cells=[8, 8]"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "mesh.cells" in err and "cannot change" in err
    assert _run(["--restart", str(tmp_path / "none")]) == 2
    assert "no such run folder" in capsys.readouterr().err


@pytest.mark.parametrize("cadence", ["output.checkpoint_every=1",
                                     "output.checkpoint_seconds=1e-9"])
def test_checkpoints_kept_and_complete(cadence, tmp_path, comm):
    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "k"
    assert _run(["kelvin_helmholtz", "--out", str(out), "--set", "mesh.cells=[4, 4]",
                 "--set", "particles.per_cell=[2, 2]", "--set", "time.max_steps=5",
                 "--set", cadence, "--set", "output.checkpoint_keep=2"]) == 0
    names = [p.name for p in (out / "checkpoints").iterdir()]
    assert sorted(names) == ["ckpt_000000004.h5", "ckpt_000000005.h5"]   # no .tmp left
    ck = checkpoint.read(out / "checkpoints" / "ckpt_000000005.h5")
    assert set(ck["particles"]) >= {"x", "cell", "xi", "mass", "velocity", "energy"}
    assert ck["particles"]["x"].shape == (4 * 4 * 4, 2)


def test_read_round_trip(tmp_path, comm):
    """flipfem.read gives back what the run wrote: the diagnostics rows, a field frame per
    fields_every steps, and particle dumps equal to the end checkpoint's arrays."""
    import flipfem

    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "rt"
    assert _run(["field_loop", "--out", str(out), "--set", "mesh.cells=[6, 6]",
                 "--set", "particles.per_cell=[2, 2]", "--set", "time.max_steps=4",
                 "--set", "output.fields_every=2", "--set", "output.particles_every=2",
                 "--set", "output.particles=true",
                 "--set", "output.checkpoint_every=4"]) == 0
    r = flipfem.read(out)
    d = r.diagnostics
    assert d.dtype.names[:2] == ("step", "time") and d["step"].dtype == np.int64
    assert np.array_equal(d["step"], np.arange(5))
    assert np.array_equal(d["kinetic"], io.read_diagnostics(out / "diagnostics.csv")["kinetic"])
    assert [s for s, _ in r.particle_dumps()] == [0, 2, 4]
    last = r.particles()
    ck = checkpoint.read(checkpoint.path_for(out, 4))
    assert set(last) == set(ck["particles"])
    for k, v in ck["particles"].items():
        assert np.array_equal(last[k], v), k
    fr = r.fields()
    assert np.allclose(fr.times, d["time"][[0, 2, 4]])
    rho = fr.cells[-1]["density"]
    assert rho.shape == (36,) and np.all(rho > 0)
    assert r.summary["status"] == "finished"


@pytest.mark.mpi
def test_checkpoint_refuses_another_rank_count(shared_tmp, comm):
    from mpi4py import MPI

    if comm.rank == 0:
        checkpoint.write(shared_tmp, 7, {"time": 1.0, "state": {}},
                         {"particles": {"mass": np.ones(3), "cell": np.arange(3)}},
                         comm=MPI.COMM_SELF)
    comm.Barrier()
    path = checkpoint.path_for(shared_tmp, 7)
    if comm.size == 1:
        ck = checkpoint.read(path, comm)
        assert list(ck["particles"]) == ["mass", "cell"]          # the store's order
        assert ck["attrs"]["step"] == 7 and ck["particles"]["mass"].tolist() == [1, 1, 1]
    else:
        with pytest.raises(checkpoint.CheckpointError, match="same number"):
            checkpoint.read(path, comm)
    comm.Barrier()


def _gathered(store, comm):
    """All ranks' particles, sorted by (mass, x): the same set in any partition and order."""
    a = {k: np.concatenate(comm.allgather(np.asarray(v).reshape(len(v), -1)))
         for k, v in store.arrays().items() if k != "cell"}
    key = np.lexsort((*a["x"].T[::-1], a["mass"][:, 0]))
    return {k: v[key] for k, v in a.items()}


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["magnetic", "magnetic_3d"])
def test_restart_on_another_partition_redistributes_the_state(case, comm):
    """A checkpoint written on another mesh partition (here: each rank's state handed to the
    mirror rank, size - 1 - r) is fitted to this one: the same particles, each in its
    logical cell with the same natural coordinates, on the rank owning it, and the vertex
    arrays (J0, the helicity potential) the same by logical vertex."""
    from mpi4py import MPI

    from flipfem import scene as scn
    from flipfem.particles import store as particles
    from flipfem.run import simulation

    name, sets, _ = SCENES[case]
    sim = simulation.Simulation(scn.load(name, [*sets, "output.particles=false"]), comm)
    sim.advance()
    if sim._fields is None and sim.lm.dim == 3:
        from flipfem.run import diagnostics
        sim._fields = diagnostics.FieldDiagnostics(sim.lm)
    _, arrays = sim.state()
    ref = _gathered(sim.store, comm)
    lm = sim.lm
    mirror = comm.size - 1 - comm.rank
    theirs = comm.sendrecv({"store": {k: v.copy() for k, v in sim.store.arrays().items()},
                            "arrays": arrays}, dest=mirror, source=mirror)
    st = theirs["store"]
    store = particles.ParticleStore(**{k: st[k] for k in particles.CORE_FIELDS},
                                    extra={k: v for k, v in st.items()
                                           if k not in particles.CORE_FIELDS})
    moved, fitted = checkpoint.repartition(lm, store, theirs["arrays"])
    assert moved == (comm.size > 1 and comm.allreduce(
        not np.array_equal(theirs["arrays"]["cell_logical"], lm.cell_logical), op=MPI.LOR))
    got = _gathered(store, comm)
    for k in ref:
        assert np.array_equal(got[k], ref[k]), k
    assert np.all(store.cell < lm.num_owned)
    x = natural_x(lm, store)
    np.testing.assert_allclose(x, store.x, rtol=0, atol=1e-12)
    for k in ("J0", "helicity_potential"):
        if k in arrays:
            assert np.array_equal(np.asarray(fitted[k]), np.asarray(arrays[k])), k
    assert ("J0" in arrays) == (case == "magnetic")
    sim.destroy()


def natural_x(lm, store):
    from flipfem.geometry import natural
    return natural.push_forward(lm.vertex_coords, lm.cell_vertices, store.cell, store.xi)


def test_an_old_checkpoint_on_another_partition_is_refused(comm):
    """Without the logical ids, a partition change shows as particles whose cell and natural
    coordinates do not give back their position: refused, not continued on wrong cells."""
    from flipfem import scene as scn
    from flipfem.run import simulation

    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[8, 8]", "particles.per_cell=[2, 2]", "output.particles=false"]), comm)
    _, arrays = sim.state()
    old = {k: v for k, v in arrays.items() if k not in ("cell_logical", "dof_logical")}
    assert checkpoint.repartition(sim.lm, sim.store, old)[0] is False   # the same cells
    sim.store.cell = (sim.store.cell + 1) % sim.lm.num_owned            # other cells
    with pytest.raises(checkpoint.CheckpointError, match="another mesh partition"):
        checkpoint.repartition(sim.lm, sim.store, old)
    sim.destroy()


# -- verified checkpoints ----------------------------------------------------------------------
KH = ["kelvin_helmholtz", "--set", "mesh.cells=[4, 4]", "--set", "particles.per_cell=[2, 2]"]


def _flip(path, name, byte, row=5):
    """Flip one bit of byte ``byte`` of element ``row`` of the dataset ``name`` in the file
    (as a disk or a copy would: under HDF5, whatever its layout)."""
    import h5py

    with h5py.File(path, "r") as f:
        ds = f[name]
        offset = ds.id.get_offset()
        if offset is None:                       # chunked: the first chunk's bytes
            offset = ds.id.get_chunk_info(0).byte_offset
        at = offset + row * ds.dtype.itemsize + byte
    with open(path, "r+b") as fh:
        fh.seek(at)
        b = fh.read(1)[0]
        fh.seek(at)
        fh.write(bytes([b ^ 0x10]))


def _refused(capsys, comm, *words):
    """The one line of a refused restart (rank 0 prints it)."""
    err = capsys.readouterr().err.strip()
    if comm.rank == 0:
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        for w in words:
            assert w in err, (w, err)
    return err


@pytest.mark.mpi
@pytest.mark.parametrize("damage", ["mantissa", "exponent", "attribute"])
def test_a_damaged_checkpoint_is_refused(damage, shared_tmp, comm, capsys):
    """One flipped mantissa bit restarted silently with other numbers, an exponent bit made
    the continued run fail (here its next step: exit 3): now both, and a changed attribute,
    are refused (exit 2, one line naming the file and the array) before anything is built or
    written."""
    import h5py

    out = shared_tmp / "d"
    assert _run([*KH, "--out", str(out), "--set", "time.max_steps=2",
                 "--set", "output.checkpoint_every=2"]) == 0
    comm.Barrier()
    path = checkpoint.path_for(out, 2)
    if comm.rank == 0:
        if damage == "attribute":
            with h5py.File(path, "a") as f:
                f.attrs["time"] = f.attrs["time"] * (1 + 1e-15)
        else:
            _flip(path, "rank_0/particles/energy", 0 if damage == "mantissa" else 7)
    comm.Barrier()
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    capsys.readouterr()
    assert _run(["--restart", str(out), "--set", "time.max_steps=3"]) == 2
    _refused(capsys, comm, str(path), "checksum",
             "attributes" if damage == "attribute" else "rank_0/particles/energy")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    comm.Barrier()


def test_a_checkpoint_of_another_run_or_step_is_refused(tmp_path, capsys, comm):
    """A checkpoint of another scene dropped into a run folder was continued there, one
    renamed to another step was continued from its own: both refused, naming what differs;
    the keys a restart may change (time.max_steps here) may differ."""
    import shutil

    if comm.size > 1:
        pytest.skip("serial")
    a, b = tmp_path / "a", tmp_path / "b"
    assert _run([*KH, "--out", str(a), "--set", "time.max_steps=2",
                 "--set", "output.checkpoint_every=2"]) == 0
    assert _run([*KH, "--out", str(b), "--set", "time.max_steps=4", "--set", "solver.theta=0.6",
                 "--set", "output.checkpoint_every=4"]) == 0
    stranger = checkpoint.path_for(a, 4)
    shutil.copyfile(checkpoint.path_for(b, 4), stranger)
    capsys.readouterr()
    assert _run(["--restart", str(a), "--set", "time.max_steps=5"]) == 2
    _refused(capsys, comm, str(stranger), "not a checkpoint of the run", "solver.theta",
             "0.6")
    stranger.unlink()
    renamed = checkpoint.path_for(a, 3)
    shutil.copyfile(checkpoint.path_for(a, 2), renamed)
    assert _run(["--restart", str(a), "--set", "time.max_steps=5"]) == 2
    _refused(capsys, comm, str(renamed), "holds step 2, not step 3")
    renamed.unlink()
    assert _run(["--restart", str(a), "--set", "time.max_steps=3"]) == 0
    assert "solver.theta = 0.6" not in (a / "scene.toml").read_text()


def test_a_changed_mesh_file_is_refused(tmp_path, capsys, comm):
    """A gmsh run whose mesh file was rewritten since its checkpoint (the same cells, other
    vertices) was continued on the new mesh: its mesh signature no longer fits, refused."""
    import importlib.util
    import sys
    from pathlib import Path

    if comm.size > 1:
        pytest.skip("serial")
    script = Path(__file__).resolve().parent.parent / "meshes" / "curved_channel.py"
    spec = importlib.util.spec_from_file_location("meshes_curved_channel", script)
    channel = importlib.util.module_from_spec(spec)
    dont, sys.dont_write_bytecode = sys.dont_write_bytecode, True
    try:
        spec.loader.exec_module(channel)
    finally:
        sys.dont_write_bytecode = dont
    msh, out = tmp_path / "c.msh", tmp_path / "c"
    channel.build(msh, n=(6, 4), A=0.1)
    assert _run(["curved_channel", "--out", str(out), "--set", f'mesh.file="{msh}"',
                 "--set", "particles.per_cell=[2, 2]", "--set", "time.max_steps=1",
                 "--set", "output.checkpoint_every=1"]) == 0
    channel.build(msh, n=(6, 4), A=0.15)
    capsys.readouterr()
    assert _run(["--restart", str(out), "--set", "time.max_steps=2"]) == 2
    _refused(capsys, comm, str(checkpoint.path_for(out, 1)), "vertices differ", str(msh))
    channel.build(msh, n=(6, 4), A=0.1)
    assert _run(["--restart", str(out), "--set", "time.max_steps=2"]) == 0


# -- a rewind --------------------------------------------------------------------------------
@pytest.mark.mpi
def test_a_rewind_leaves_no_later_timeline(shared_tmp, comm, capsys):
    """A restart in place from an older checkpoint (2 of 2, 4, 6) to step 4 kept the old
    checkpoint 6, and the next restart of the folder went on from it with rows 5-6 of the old
    timeline missing. Now the later checkpoints move to superseded/after_step_2/, the rows,
    field frames and particle dumps after step 2 go, run.log says so, and the folder goes on
    from its own step 4: the same rows, frames and dumps as the run that never rewound."""
    import flipfem

    ref, out = shared_tmp / "ref", shared_tmp / "rw"
    every = ["--set", "output.checkpoint_every=2", "--set", "output.checkpoint_keep=3",
             "--set", "output.fields_every=1", "--set", "output.particles=true",
             "--set", "output.particles_every=1"]
    for folder in (ref, out):
        assert _run([*KH, "--out", str(folder), "--set", "time.max_steps=6", *every]) == 0
    comm.Barrier()
    assert _run(["--restart", str(checkpoint.path_for(out, 2)),
                 "--set", "time.max_steps=4"]) == 0
    comm.Barrier()
    names = [p.name for p in checkpoint.list_checkpoints(out)]
    assert names == ["ckpt_000000002.h5", "ckpt_000000004.h5"]
    old = out / "superseded" / "after_step_2"
    assert [p.name for p in checkpoint.list_checkpoints(old)] == ["ckpt_000000004.h5",
                                                                   "ckpt_000000006.h5"]
    assert np.array_equal(io.read_diagnostics(old / "diagnostics.csv")["step"], np.arange(7))
    run = flipfem.read(out)
    assert np.array_equal(run.diagnostics["step"], np.arange(5))
    assert [s for s, _ in run.particle_dumps()] == [0, 1, 2, 3, 4]
    assert np.allclose(run.fields().times, run.diagnostics["time"])
    if comm.rank == 0:
        log = (out / "run.log").read_text()
        assert "rewound to step 2" in log and "superseded/after_step_2" in log
        assert "4 diagnostics rows, 4 field frames, 4 particle dumps" in log
    # the superseded timeline goes on into a new folder only
    capsys.readouterr()
    assert _run(["--restart", str(old)]) == 2
    _refused(capsys, comm, "superseded", "--out")
    assert _run(["--restart", str(out), "--set", "time.max_steps=6"]) == 0
    comm.Barrier()
    rows, ref_rows = _rows(out), _rows(ref)
    for k in ref_rows:
        assert np.array_equal(rows[k], ref_rows[k]), k
    run, whole = flipfem.read(out), flipfem.read(ref)
    assert [s for s, _ in run.particle_dumps()] == list(range(7))
    assert np.array_equal(run.fields().times, whole.fields().times)
    for k, v in whole.particles(6).items():
        assert np.array_equal(run.particles(6)[k], v), k
    comm.Barrier()
