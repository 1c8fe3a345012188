"""Particle ids: a global int64 per particle, given at seeding (logical cell g, lattice index k:
g * N + k), kept through the migration between ranks, particle-number control (new particles
take the next free ids, numbered in logical cell order) and restarts, and the same on any
number of ranks; particles.h5 holds them with the logical cells and the columns' units.
Rank-agnostic; the comparisons with a one-rank run need a session of 2 or more ranks."""

import tomllib

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.particles import control
from flipfem.particles import store as particles
from flipfem.run import checkpoint, simulation

pytestmark = pytest.mark.mpi

#: the solves converged to round-off, so that runs on different numbers of ranks compute the
#: same step to round-off (at the defaults they differ at the solver tolerances)
TIGHT = ["solver.snes_rtol=1e-13", "solver.snes_atol=1e-15", "solver.ksp_rtol=1e-10",
         "solver.projection_rtol=1e-14", "solver.field_transfer_rtol=1e-14"]
#: a vortex in a box with large steps: particles cross between ranks at every step and cells
#: empty and fill, so that particle control splits and merges (9 particles a cell, at least
#: 9 and at most 24 kept, 16 made)
EDDY = ["mesh.cells=[8, 8]", "particles.per_cell=[3, 3]", "time.dt=0.1",
        "control.enabled=true", "control.interval=2", "control.min_per_cell=9",
        "control.target_per_cell=16", "control.max_per_cell=24", "output.particles=false"]


def _gathered(store, comm):
    """Every rank's particles, sorted by id: ids, positions, masses."""
    ids = np.concatenate(comm.allgather(store.id))
    x = np.concatenate(comm.allgather(store.x))
    m = np.concatenate(comm.allgather(store.mass))
    o = np.argsort(ids, kind="stable")
    return ids[o], x[o], m[o]


def _eddy(comm, steps, sets=()):
    """The eddy run on ``comm`` for ``steps`` steps: (gathered particles, summed step
    figures, next free id)."""
    sim = simulation.Simulation(scn.load("confined_eddy", [*EDDY, *TIGHT, *sets]), comm)
    tot = {"migrated": 0, "control_created": 0, "control_removed": 0}
    try:
        for _ in range(steps):
            r = sim.advance()
            for k in tot:
                tot[k] += r.get(k, 0)
        return _gathered(sim.store, comm), tot, sim.store.next_id
    finally:
        sim.destroy()


def _on_first_rank(comm, fn):
    """``fn(sub)`` on a one-rank communicator of rank 0 (the other ranks wait); its result on
    every rank."""
    sub = comm.Split(0 if comm.rank == 0 else MPI.UNDEFINED, comm.rank)
    out, error = None, None
    if sub != MPI.COMM_NULL:
        try:
            out = fn(sub)
        except Exception as e:  # reported on every rank, not left to hang the others
            error = f"{type(e).__name__}: {e}"
        finally:
            sub.Free()
    error = comm.bcast(error, root=0)
    assert error is None, error
    return comm.bcast(out, root=0)


def test_seeded_ids_are_the_logical_cell_and_lattice_index(comm):
    """At seeding, the particles of logical cell g are g * N + k, k = 0..N-1 in the cell's
    lattice order; all ranks' ids together are 0 .. cells * N - 1, each once; the next free
    id is cells * N."""
    from flipfem.problems import conditions

    s = scn.load("kelvin_helmholtz", ["mesh.cells=[6, 4]", "particles.per_cell=[2, 3]"])
    lm = mesh.from_scene(s, comm)
    st = conditions.seed(lm, s)
    assert st.id.dtype == np.int64
    g = lm.cell_logical[st.cell]
    assert np.array_equal(st.id // 6, g)
    k = st.id % 6
    lattice = particles.lattice((2, 3), "regular")
    assert np.allclose(st.xi, lattice[k], rtol=0, atol=1e-15)
    ids, _, _ = _gathered(st, comm)
    assert np.array_equal(ids, np.arange(24 * 6))
    assert st.next_id == 24 * 6


def test_ids_stay_with_their_particles_through_steps_with_migration(comm):
    """Through 6 steps of the eddy (migration between ranks at each step under MPI) without
    particle control: the same ids, each once, and each id's particle keeps its mass (the
    masses differ from particle to particle: the cells' volumes of a graded mesh) and moved
    no farther than its speed allows."""
    sets = ["control.enabled=false", "mesh.grading=[\"geometric\", \"uniform\"]",
            "mesh.grading_ratio=[1.4, 1.0]"]
    sim = simulation.Simulation(scn.load("confined_eddy", [*EDDY, *sets]), comm)
    ids0, x0, m0 = _gathered(sim.store, comm)
    assert np.unique(m0).size > 8                      # masses tell the particles apart
    migrated, travel = 0, 0.0
    for _ in range(6):
        vmax = comm.allreduce(float(np.abs(sim.store.velocity).max()), op=MPI.MAX)
        r = sim.advance()
        migrated += r["migrated"]
        travel += 2.0 * r["dt"] * vmax      # the grid speed may exceed the particles' own
    ids, x, m = _gathered(sim.store, comm)
    sim.destroy()
    assert np.array_equal(ids, ids0)
    assert np.array_equal(m, m0)
    assert 0 < np.abs(x - x0).max() <= travel
    assert (migrated > 0) == (comm.size > 1)


def test_one_rank_and_all_ranks_give_the_same_ids_the_same_positions(comm):
    """6 eddy steps with particle control (about 500 particles made and 250 removed, several
    hundred migrations) on one rank and on all the session's ranks: the same ids (each
    once), their positions within 1e-12 (measured on 3 ranks: 4.0e-14), the masses within
    1e-9 relative (measured 2.4e-11: the new particles' masses are maximum-entropy solves
    stopped at a moment residual of 1e-13, from inputs that differ at round-off), the same
    counts made and removed and the same next free id. Control takes a cell's particles in
    id order, so its new particles do not depend on the order migration left in the store
    (taken in the store's order, as before, 2 ranks against 1 gave a kinetic energy 1.4e-7
    off after 10 steps at the default tolerances; in id order 2.5e-13)."""
    if comm.size == 1:
        pytest.skip("compares a one-rank run with a run on 2 or more ranks")
    ref = _on_first_rank(comm, lambda sub: _eddy(sub, 6))
    got = _eddy(comm, 6)
    (ids_a, x_a, m_a), tot_a, next_a = ref
    (ids_b, x_b, m_b), tot_b, next_b = got
    assert tot_b["migrated"] > 0 and tot_a["control_created"] > 100
    assert tot_a["control_created"] == tot_b["control_created"]
    assert tot_a["control_removed"] == tot_b["control_removed"]
    assert next_a == next_b == 64 * 9 + tot_a["control_created"]
    assert np.array_equal(ids_a, ids_b) and np.unique(ids_a).size == ids_a.size
    assert np.abs(x_a - x_b).max() <= 1e-12
    assert np.allclose(m_a, m_b, rtol=1e-9, atol=0)


def _store(lm, per, keep_left, keep_right, seed=3):
    """Quasi-random particles with ids, their random numbers by logical cell (the same on any
    number of ranks); the cells of the left half keep the first ``keep_left`` of their
    lattice's particles, the others ``keep_right``; the store shuffled on each rank (control
    must not depend on the order). Returns the store and the left half's mask of cells."""
    from flipfem.geometry import natural

    cells, xi, _, vol = particles.place(lm, per, "quasi_random", start=7)
    n = int(np.prod(per))
    ids = particles.seeded_ids(lm, n)
    rng = np.random.default_rng(seed)
    N = lm.num_cells_global
    shift, mass, vel = (rng.random((N, lm.dim)), rng.random((N, n)),
                        rng.standard_normal((N, n, lm.dim)))
    g, k = ids // n, ids % n
    xi = (xi + shift[g]) % 1.0
    x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, cells, xi)
    st = particles.ParticleStore(x=x, cell=cells, xi=xi, mass=vol * (0.5 + mass[g, k]),
                                 velocity=vel[g, k], energy=0.5 + mass[g, k], id=ids,
                                 next_id=N * n)
    left = lm.global_cell_ijk[lm.cell_logical][:, 0] < lm.ncells[0] // 2
    st.keep(np.flatnonzero(k < np.where(left[cells], keep_left, keep_right)))
    st.keep(np.random.default_rng(lm.comm.rank).permutation(len(st)))
    return st, left


#: (particles kept in a left and a right cell, (min, target, max)): the left cells are split
#: (5 -> 16) or merged (20 -> 9; more than 2 * 3^2 particles: a merge always succeeds), the
#: right ones are within the bounds
CONTROL = {"split": (5, 8, (6, 16, 40)), "merge": (20, 10, (4, 9, 12))}


@pytest.mark.parametrize("kind", sorted(CONTROL))
def test_control_keeps_survivors_ids_and_gives_new_unique_ids(kind, comm):
    """A control pass on a 6 x 4 mesh (20 particles a cell, thinned): the right half's
    particles keep their ids and values; the left half's are replaced, their ids gone for
    good; the new particles have the next free ids (the consecutive ids from the first free
    one, 6 * 4 * 20) and store.next_id is past them. On one rank and on all ranks the same
    new ids carry the same particles (positions within 1e-12)."""
    keep_left, keep_right, args = CONTROL[kind]
    first = 6 * 4 * 20

    def run(c):
        lm = mesh.build(mesh.box_vertices((6, 4), (2.0, 1.0)), (False, True), comm=c)
        st, left = _store(lm, (5, 4), keep_left, keep_right)
        before = _gathered(st, c)
        right_ids = np.concatenate(c.allgather(st.id[~left[st.cell]]))
        stats = control.control(lm, st, *args)
        return before, right_ids, stats, _gathered(st, c), st.next_id

    def check(res):
        (ids0, x0, m0), right, stats, (ids, x, m), next_id = res
        assert stats["created"] > 0 and stats["skipped"] == 0
        assert stats["removed"] == 12 * keep_left
        assert np.unique(ids).size == ids.size
        old = np.isin(ids, ids0)                      # the survivors: the right half's
        assert np.array_equal(ids[old], np.sort(right))
        kept = np.isin(ids0, right)
        assert np.array_equal(x[old], x0[kept]) and np.array_equal(m[old], m0[kept])
        assert np.array_equal(ids[~old], np.arange(first, first + stats["created"]))
        assert next_id == first + stats["created"]
        return ids, x

    got = check(run(comm))
    if comm.size > 1:
        ref = check(_on_first_rank(comm, run))
        assert np.array_equal(ref[0], got[0])
        assert np.abs(ref[1] - got[1]).max() <= 1e-12


def test_a_restart_keeps_the_ids_on_any_number_of_ranks(shared_tmp, comm):
    """A run of the eddy with control stopped at step 4 and continued to step 8 gives, in the
    same folder, the uninterrupted run's ids and particles (bit for bit), and the checkpoint
    carries the next free id; its particles read on one rank (fitted to a one-rank mesh)
    keep every id."""
    from flipfem import cli, read

    sets = [a for s in [*EDDY, "output.particles=true", "output.particles_every=4",
                        "output.checkpoint_every=4"] for a in ("--set", s)]
    whole, cut = shared_tmp / "whole", shared_tmp / "cut"
    assert cli.main(["run", "confined_eddy", "--out", str(whole), *sets,
                     "--set", "time.max_steps=8", "--quiet"]) == 0
    assert cli.main(["run", "confined_eddy", "--out", str(cut), *sets,
                     "--set", "time.max_steps=4", "--quiet"]) == 0
    comm.Barrier()
    assert cli.main(["run", "--restart", str(cut), "--set", "time.max_steps=8",
                     "--quiet"]) == 0
    comm.Barrier()
    a, b = read(whole).particles(8), read(cut).particles(8)
    assert read(whole).diagnostics["control_created"].sum() > 0
    for k in ("id", "x", "mass", "velocity"):
        oa, ob = np.argsort(a["id"]), np.argsort(b["id"])
        assert np.array_equal(a[k][oa], b[k][ob]), k
    ck = checkpoint.read(checkpoint.path_for(cut, 4), comm)
    nxt = ck["attrs"]["state"]["sim"]["next_particle_id"]
    four = read(cut).particles(4)
    assert nxt == 64 * 9 + int(read(cut).diagnostics["control_created"][:5].sum())
    assert nxt > four["id"].max()

    def on_one(sub):
        s = scn.validate(tomllib.loads(ck["attrs"]["scene"]), "ck",
                         check_files=False)
        lm = mesh.from_scene(s, sub)
        store, _, _ = checkpoint.fit(lm, checkpoint.read(checkpoint.path_for(cut, 4), sub))
        return np.sort(store.id), store.next_id

    ids, next_id = _on_first_rank(comm, on_one)
    assert np.array_equal(ids, np.sort(four["id"]))
    assert next_id == four["id"].max() + 1


def test_particles_h5_columns_and_attributes(shared_tmp, comm):
    """particles.h5 is one file on any number of ranks; each dump has the scene time and step;
    the columns id (int64, unique), cell (the global logical cell: the cell holding x on the
    box), rank and the carried arrays, each with its quantity and meaning; flipfem.read gives
    them back, and track() follows ids through the dumps. The file rank 0 writes alone
    (h5py without MPI) holds the same as the collective one."""
    import h5py

    from flipfem import cli, read
    from flipfem.run import io

    out = shared_tmp / "run"
    assert cli.main(["run", "kelvin_helmholtz", "--out", str(out), "--set", "mesh.cells=[6, 8]",
                     "--set", "particles.per_cell=[2, 2]", "--set", "time.max_steps=3",
                     "--set", 'mesh.grading=["uniform", "uniform"]',
                     "--set", "output.particles=true", "--set", "output.particles_every=1",
                     "--quiet"]) == 0
    comm.Barrier()
    assert sorted(p.name for p in out.glob("particles*.h5")) == ["particles.h5"]
    r = read(out)
    assert [s for s, _ in r.particle_dumps()] == [0, 1, 2, 3]
    times = dict(zip(r.diagnostics["step"].tolist(), r.diagnostics["time"].tolist(),
                     strict=True))
    with h5py.File(out / "particles.h5", "r") as f:
        assert f.attrs["format"] == "flipfem-particles" and f.attrs["version"] == 2
        assert "code units" in f.attrs["units"]
        for name in f:
            g = f[name]
            assert g.attrs["step"] == int(name[5:]) and g.attrs["ranks"] == comm.size
            assert g.attrs["time"] == times[int(name[5:])]
            assert g.attrs["particles"] == 6 * 8 * 4
            for k in g:
                assert g[k].attrs["quantity"] and g[k].attrs["meaning"], k
    cols = r.particle_columns()
    assert {"id", "cell", "rank", "x", "xi", "mass", "velocity", "energy"} <= set(cols)
    assert cols["x"]["quantity"] == "length" and cols["energy"]["quantity"] == "energy per mass"
    p = r.particles()
    assert p["id"].dtype == np.int64 and np.array_equal(np.sort(p["id"]), np.arange(192))
    assert set(np.unique(p["rank"])) == set(range(comm.size))
    # the uniform box: the logical cell of x, C order
    s = scn.load(out / "scene.toml", check_files=False)
    h = np.array(s.mesh.size) / np.array(s.mesh.cells)
    ij = np.floor((p["x"] - np.array(s.mesh.origin)) / h).astype(int)
    assert np.array_equal(p["cell"], ij[:, 0] * 8 + ij[:, 1])
    steps, t, x = r.track([0, 7, 191, 10**6])
    assert np.array_equal(steps, [0, 1, 2, 3]) and np.allclose(t, list(times.values()))
    assert x.shape == (4, 4, 2) and np.isnan(x[:, 3]).all() and np.isfinite(x[:, :3]).all()
    assert np.array_equal(x[-1, 1], p["x"][p["id"] == 7][0])
    # rank 0 alone against the collective write
    from flipfem.problems import conditions

    lm = mesh.from_scene(s, comm)
    st = conditions.seed(lm, s)
    a, b = shared_tmp / "a.h5", shared_tmp / "b.h5"
    for path, collective in ((a, True), (b, False)):
        io.write_particles(path, 5, 0.25, st.arrays(), comm, cell_logical=lm.cell_logical,
                           collective=collective)
    comm.Barrier()
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert dict(fa.attrs) == dict(fb.attrs)
        ga, gb = fa["step_5"], fb["step_5"]
        assert dict(ga.attrs) == dict(gb.attrs) and list(ga) == list(gb)
        for k in ga:
            assert np.array_equal(ga[k][()], gb[k][()]) and dict(ga[k].attrs) == dict(
                gb[k].attrs), k


def test_a_checkpoint_without_ids_gets_them(shared_tmp, comm):
    """A checkpoint written before the particles had ids (no ``id`` array, no
    ``next_particle_id``) is continued with ids 0 .. n-1, numbered in logical cell order, each
    once, and the next free id n."""
    s = scn.load("confined_eddy", EDDY)
    sim = simulation.Simulation(s, comm)
    _, arrays = sim.state()
    old = {k: v for k, v in sim.store.arrays().items() if k != "id"}
    path, _, _ = checkpoint.write(shared_tmp, 0, {"time": 0.0, "state": {"sim": {"step": 0}}},
                                  {"particles": old, "arrays": arrays}, comm=comm)
    store, _, _ = checkpoint.fit(sim.lm, checkpoint.read(path, comm))
    logical = sim.lm.cell_logical[store.cell]
    sim.destroy()
    ids = np.concatenate(comm.allgather(store.id))
    cells = np.concatenate(comm.allgather(logical))
    assert np.array_equal(np.sort(ids), np.arange(64 * 9))
    assert np.all(np.diff(cells[np.argsort(ids)]) >= 0)
    assert store.next_id == 64 * 9


def test_the_ids_change_no_number_of_a_run(comm):
    """The ids are carried, not used: the default scene (small) with its particles' ids
    reversed computes the same diagnostics rows, bit for bit, over 3 steps. (Measured against
    the code before the ids: the diagnostics of the default scene, 10 steps on 1 and on 2
    ranks, and of the tearing scene with particle control, 6 steps, are unchanged bit for
    bit.) Serial: two runs of one process on 2 ranks differ in the last digits (the projection
    at step 0 already, with the ids as seeded too)."""
    if comm.size > 1:
        pytest.skip("serial: runs repeated in one process on several ranks differ at round-off")
    s = scn.load("default", ["mesh.cells=[8, 16]", "particles.per_cell=[2, 2]"])
    rows = []
    for flip in (False, True):
        sim = simulation.Simulation(s, comm)
        if flip:
            sim.store.id = sim.store.next_id - 1 - sim.store.id
        rows.append([sim.totals()] + [{**sim.advance(), **sim.totals()} for _ in range(3)])
        sim.destroy()
    for a, b in zip(*rows, strict=True):
        assert set(a) == set(b)
        for k in a:
            if k not in ("seconds", "control_seconds"):
                assert a[k] == b[k], k
