"""Checkpoints and restart: a run stopped at step N and continued on as many MPI ranks gives, at
step 2N, the same particle arrays (bit for bit) and the same diagnostics rows as the run that
was not stopped; continued on another number of ranks, the same rows to round-off (not bit
for bit: the particles' order and the order of the sums differ)."""

import json

import numpy as np
import pytest

from flipfem import cli
from flipfem.run import checkpoint, io

#: columns that measure the wall clock, not the state
CLOCK_COLUMNS = ("wall_seconds", "control_seconds")

SCENES = {
    # the scene's solver.well_balanced: F^eq, dV^eq and the shifting's target coverage are
    # measured again from the scene by the continued run
    "hydro": ("kelvin_helmholtz", ["mesh.cells=[8, 8]", "particles.per_cell=[2, 2]",
                                   "mesh.jitter=0.1"], 4),
    # magnetic, resistive with the sustained current J0, particle control every 2 steps,
    # the mass-matrix field transfer, snapshots (their records and sampling generator)
    "magnetic": ("tearing", ["mesh.cells=[6, 10]", "particles.per_cell=[3, 3]",
                             "control.enabled=true", "control.interval=2",
                             "output.particles=true", "output.snapshots=3",
                             "output.fields_every=2"], 3),
    # 3D resistive: the running helicity change helicity_resistive; the helicity every 2
    # steps (NaN rows between; the checkpoint carries its solve's warm start)
    "magnetic_3d": ("field_helix", ["mesh.cells=[3, 3, 3]", "particles.per_cell=[2, 2, 2]",
                                    "output.helicity_every=2"], 2),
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
            assert np.array_equal(rows[k], ref_rows[k], equal_nan=True), (folder.name, k)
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
    assert set(last) == set(ck["particles"]) | {"rank"}
    logical = ck["arrays"]["cell_logical"]
    for k, v in ck["particles"].items():     # particles.h5: global logical cells
        assert np.array_equal(last[k], logical[v] if k == "cell" else v), k
    fr = r.fields()
    assert np.allclose(fr.times, d["time"][[0, 2, 4]])
    rho = fr.cells[-1]["density"]
    assert rho.shape == (36,) and np.all(rho > 0)
    assert r.summary["status"] == "finished"


@pytest.mark.mpi
def test_a_checkpoint_is_read_on_any_number_of_ranks(shared_tmp, comm):
    """A checkpoint of one rank group read on any number of ranks: rank 0 reads the group
    (group g goes to rank g % size), the other ranks none; each knows the particle arrays'
    names, dtypes and shapes (for an empty store), and on as many ranks as wrote it the
    rank's own group is also ``particles`` and ``arrays``."""
    from mpi4py import MPI

    if comm.rank == 0:
        checkpoint.write(shared_tmp, 7, {"time": 1.0, "state": {}},
                         {"particles": {"mass": np.ones(3), "cell": np.arange(3),
                                        "x": np.zeros((3, 2))},
                          "arrays": {"cell_logical": np.arange(4)}}, comm=MPI.COMM_SELF)
    comm.Barrier()
    ck = checkpoint.read(checkpoint.path_for(shared_tmp, 7), comm)
    assert ck["attrs"]["step"] == 7 and ck["attrs"]["ranks"] == 1
    assert [(k, np.dtype(d), tuple(s)) for k, d, s in ck["fields"]] == [
        ("mass", np.float64, ()), ("cell", np.int64, ()), ("x", np.float64, (2,))]
    assert [p["group"] for p in ck["parts"]] == ([0] if comm.rank == 0 else [])
    if comm.rank == 0:
        part = ck["parts"][0]
        assert list(part["particles"]) == ["mass", "cell", "x"]          # the store's order
        assert part["particles"]["mass"].tolist() == [1, 1, 1]
        assert part["arrays"]["cell_logical"].tolist() == [0, 1, 2, 3]
    assert ck["particles"] == (ck["parts"][0]["particles"] if comm.size == 1 else {})
    assert checkpoint.groups_of(5, 1, 2) == [1, 3] and checkpoint.groups_of(2, 2, 3) == []
    comm.Barrier()


def test_an_old_checkpoint_on_another_rank_count_is_refused(comm):
    """A checkpoint that does not record its cells by logical id (written before they were
    recorded) cannot be fitted to another number of ranks: refused, naming the rank count
    it was written on."""
    from flipfem import scene as scn
    from flipfem.run import simulation

    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        "mesh.cells=[4, 4]", "particles.per_cell=[2, 2]", "output.particles=false"]), comm)
    written = comm.size + 1
    arrays = sim.store.arrays()
    ck = {"attrs": {"ranks": written},
          "fields": [(k, v.dtype.str, v.shape[1:]) for k, v in arrays.items()],
          "parts": [{"group": comm.rank, "particles": arrays, "arrays": {}}]}
    with pytest.raises(checkpoint.CheckpointError, match=f"restart it on {written} "):
        checkpoint.fit(sim.lm, ck)
    sim.destroy()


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


# -- another number of ranks -------------------------------------------------------------------
#: (ranks that write the checkpoint, ranks that continue it); a pair runs in the session of
#: as many ranks as its larger count (the Makefile's 2- and 3-rank sessions), on the first ranks
RANK_PAIRS = [(2, 1), (1, 2), (2, 3), (3, 2)]
#: the diagnostics totals compared
TOTALS = ("mass", "momentum_x", "momentum_y", "momentum_z", "kinetic", "internal", "magnetic",
          "total")
#: the totals that are zero but for round-off (by symmetry; the helix is a static
#: equilibrium): compared relative to their natural scale instead of their value
NOISE = {"magnetic": ("momentum_x", "momentum_y", "momentum_z"),
         "magnetic_3d": ("momentum_x", "momentum_y", "momentum_z", "kinetic")}
#: the solves converged to round-off: their preconditioners (BoomerAMG, GAMG) coarsen each
#: rank's part of the mesh, so on another number of ranks the iterates differ at the solver
#: tolerances (at the defaults the tearing run's kinetic energy, continued 2 -> 1, came out
#: 3.5e-9 off, as the uninterrupted 1-rank run against the 2-rank one: 5.0e-9)
TIGHT = ["solver.snes_rtol=1e-13", "solver.snes_atol=1e-15", "solver.ksp_rtol=1e-10",
         "solver.projection_rtol=1e-14", "solver.field_transfer_rtol=1e-14"]


def _on_ranks(comm, n, out, sets, scene=None, restart=None):
    """``flipfem run SCENE`` or ``flipfem run --restart CHECKPOINT`` into ``out`` with the
    ``--set`` overrides ``sets``, on the first ``n`` ranks of ``comm`` (collective over
    ``comm``; the other ranks wait). On all of ``comm`` through the command line; on fewer
    through what the command line calls (:func:`flipfem.run.simulation.run` on a
    sub-communicator, the checkpoint read, verified and checked against its run as
    :func:`flipfem.cli.main` does). Returns the exit status on every rank (0: finished)."""
    import tomllib

    from mpi4py import MPI

    from flipfem import scene as scn
    from flipfem.run import simulation

    if n == comm.size:
        first = [scene] if restart is None else ["--restart", str(restart)]
        return _run([*first, "--out", str(out), *[a for s in sets for a in ("--set", s)]])
    sub = comm.Split(0 if comm.rank < n else MPI.UNDEFINED, comm.rank)
    error = None
    if sub != MPI.COMM_NULL:
        try:
            if restart is None:
                simulation.run(scn.load(scene, sets), str(out), quiet=True, comm=sub)
            else:
                data = checkpoint.read(restart, sub)
                text = data["attrs"]["scene"]
                base = scn.validate(tomllib.loads(text), str(restart), check_files=False)
                raw = tomllib.loads(text)
                origins = scn.apply_overrides(raw, sets)
                assert set(origins) <= cli.RESTART_SAFE
                checkpoint.check_fits(restart, data["attrs"], base, cli.RESTART_SAFE, sub)
                data["from"] = str(checkpoint.folder_of(restart))
                data["path"] = str(restart)
                simulation.run(scn.validate(raw, str(restart), origins=origins,
                                            default_name=base.name),
                               str(out), quiet=True, comm=sub, restart=data)
        except Exception as e:  # reported on every rank, not left to hang the others
            error = f"{type(e).__name__}: {e}"
        finally:
            sub.Free()
    errors = [e for e in comm.allgather(error) if e]
    assert not errors, errors
    return 0


def _by_logical_vertex(ck, name):
    """A checkpoint's vertex array ``name`` (J0) over all the rank groups ``ck`` holds, in
    logical vertex order (each group's owned rows, keyed by its ``dof_logical``)."""
    ids = np.concatenate([p["arrays"]["dof_logical"] for p in ck["parts"]])
    rows = np.concatenate([np.asarray(p["arrays"][name])[: len(p["arrays"]["dof_logical"])]
                           for p in ck["parts"]])
    assert np.array_equal(np.sort(ids), np.arange(len(ids)))      # every vertex, once
    out = np.empty_like(rows)
    out[ids] = rows
    return out


def _same_snapshots(a, b):
    """Two snapshots.npz files hold the same records: the same names and shapes, the cell
    arrays to round-off (1e-12 of each array's largest value), the particle samples (every
    particle, float32, in the ranks' order) the same values once sorted, to float32 precision.
    """
    a, b = np.load(a), np.load(b)
    assert sorted(a.files) == sorted(b.files) and any("particle_" in k for k in a.files)
    for k in a.files:
        x, y = a[k], b[k]
        assert x.shape == y.shape, k
        if "particle_" in k:
            x, y = np.sort(x, axis=0), np.sort(y, axis=0)
        tol = (1e-6 if x.dtype == np.float32 else 1e-12) * np.abs(x).max(initial=0.0)
        assert np.allclose(x, y, rtol=0.0, atol=tol), k


@pytest.mark.mpi
@pytest.mark.parametrize("pair", RANK_PAIRS, ids=lambda p: f"{p[0]}to{p[1]}")
@pytest.mark.parametrize("case", ["magnetic", "magnetic_3d"])
def test_restart_on_another_number_of_ranks(case, pair, shared_tmp, comm):
    """A run written on N ranks at step n and continued on M != N ranks to step 2n gives the
    uninterrupted N-rank run's diagnostics rows to round-off: every total (mass, momentum,
    kinetic, internal, magnetic, total energy) and the time within 1e-12 of the reference,
    relative to the value (a total that is zero but for round-off, :data:`NOISE`: to its
    natural scale, the total energy E or the momentum sqrt(2 M E)); the step and the
    particle count exactly; the sustained current J0 (tearing) the same by logical vertex bit
    for bit, and the snapshot records (the ones before the checkpoint carried, the later ones
    to round-off); the running resistive helicity change (field_helix, 3D) within 1e-12.

    Not bit for bit: the particles arrive on other ranks in another order, and the sums over
    particles and ranks (P2G, the reductions, the Krylov inner products) are taken in another
    order. Nor to round-off at the default solver tolerances: the AMG preconditioners coarsen
    each rank's part of the mesh, so the iterates differ at the tolerances (:data:`TIGHT`,
    which the runs here use). The same holds between uninterrupted runs on N and on M ranks;
    the continuation is compared with the run that wrote its checkpoint."""
    from mpi4py import MPI

    written, continued = pair
    if max(pair) != comm.size:
        pytest.skip(f"runs in a session of {max(pair)} MPI ranks")
    name, sets, n = SCENES[case]
    sets = [*sets, *TIGHT]
    whole, cut, moved = shared_tmp / "whole", shared_tmp / "cut", shared_tmp / "moved"
    every = f"output.checkpoint_every={n}"
    assert _on_ranks(comm, written, whole, [*sets, f"time.max_steps={2 * n}", every],
                     scene=name) == 0
    assert _on_ranks(comm, written, cut, [*sets, f"time.max_steps={n}", every],
                     scene=name) == 0
    comm.Barrier()
    assert _on_ranks(comm, continued, moved, [f"time.max_steps={2 * n}"],
                     restart=checkpoint.path_for(cut, n)) == 0
    comm.Barrier()
    ref, got = _rows(whole), _rows(moved)
    assert np.array_equal(got["step"], np.arange(2 * n + 1))
    assert np.array_equal(got["particles"], ref["particles"])
    energy = np.abs(ref["total"])
    scale = {k: np.abs(ref[k]) for k in (*TOTALS, "time")}
    for k in NOISE[case]:
        scale[k] = np.sqrt(2 * ref["mass"] * energy) if k.startswith("momentum") else energy
    for k, s in scale.items():
        assert np.all(np.abs(got[k] - ref[k]) <= 1e-12 * s), (k, got[k] - ref[k])
    if comm.rank == 0:
        log = (moved / "run.log").read_text()
        assert f"the checkpoint was written on {written} rank(s)" in log
        assert f"{continued} rank(s)" in log
        ck_a, ck_b = (checkpoint.read(checkpoint.path_for(f, 2 * n), MPI.COMM_SELF)
                      for f in (whole, moved))
        assert [p["group"] for p in ck_a["parts"]] == list(range(written))
        assert [p["group"] for p in ck_b["parts"]] == list(range(continued))
        sa, sb = ck_a["attrs"]["state"]["sim"], ck_b["attrs"]["state"]["sim"]
        assert sa["step"] == sb["step"] == 2 * n and sa["J0"] == sb["J0"]
        assert abs(sa["helicity_resistive"] - sb["helicity_resistive"]) <= 1e-12 * abs(
            sa["helicity_resistive"])
        if case == "magnetic":
            assert sa["J0"]
            ja, jb = _by_logical_vertex(ck_a, "J0"), _by_logical_vertex(ck_b, "J0")
            assert np.array_equal(ja, jb) and np.abs(ja).max() > 0
            _same_snapshots(whole / "snapshots.npz", moved / "snapshots.npz")
        else:
            assert sa["helicity_resistive"] != 0.0
    comm.Barrier()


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


def test_the_reader_joins_a_new_fields_file_begun_by_a_restart(tmp_path, comm):
    """A restart in place whose fields.xdmf cannot be cut back (here: overwritten with junk,
    its backup gone)
    writes its frames to fields_from<step>.xdmf; flipfem.read(folder).fields() gives the
    continued timeline: fields.h5's frames up to the step, then the new file's, one frame per
    diagnostics row (the old file's frames after the step are not in it)."""
    import flipfem

    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "r"
    every = ["--set", "output.fields_every=1", "--set", "output.checkpoint_every=2"]
    assert _run([*KH, "--out", str(out), "--set", "time.max_steps=4", *every]) == 0
    (out / "fields.xdmf").write_text("not xml")
    (out / "fields.xdmf.bak").unlink(missing_ok=True)
    assert _run(["--restart", str(out), "--set", "time.max_steps=5"]) == 0
    assert (out / "fields_from4.h5").is_file(), sorted(p.name for p in out.iterdir())
    d = io.read_diagnostics(out / "diagnostics.csv")
    fr = flipfem.read(out).fields()
    assert np.allclose(fr.times, d["time"], rtol=1e-14)
    assert len(fr.cells) == len(d["time"]) and "density" in fr.cells[-1]
