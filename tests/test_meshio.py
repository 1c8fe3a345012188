"""meshio and flipfem: the run folder's fields read by meshio, and meshes meshio writes read by
flipfem (``mesh.kind = "meshio"``, :mod:`flipfem.geometry.meshiomesh`).

DOLFINx's ``fields.xdmf`` holds one temporal collection per function, and
``meshio.xdmf.TimeSeriesReader`` reads only one of them (one field of six per step);
``fields_all.xdmf`` (:func:`flipfem.run.io.write_xdmf_all`) holds them all in one collection."""

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

import flipfem
from flipfem import cli
from flipfem.run import io

meshio = pytest.importorskip("meshio")

SIX = ["density", "velocity", "pressure", "internal_energy", "magnetic_field",
       "particles_per_cell"]


def _meshio_frames(path, X):
    """Every step of an XDMF time series read with meshio: (times, [{name: cell values in the
    logical C order of the vertex array X}]), vertex values averaged to the cells."""
    d = X.shape[-1]
    centres = sum(X[tuple(slice(c, n - 1 + c) for c, n in zip(corner, X.shape[:-1],
                                                                strict=True))]
                  for corner in np.ndindex(*(2,) * d)).reshape(-1, d) / 2**d
    times, frames = [], []
    with meshio.xdmf.TimeSeriesReader(path) as r:
        points, cells = r.read_points_cells()
        top = cells[0].data
        _, order = cKDTree(points[top][:, :, :d].mean(axis=1)).query(centres)
        for k in range(r.num_steps):
            t, point_data, cell_data = r.read_data(k)
            frame = {n: v[0] for n, v in cell_data.items()}
            frame.update({n: v[top].mean(axis=1) for n, v in point_data.items()})
            frames.append({n: (v[order][:, 0] if v.shape[1] == 1 else v[order])
                           for n, v in frame.items()})
            times.append(t)
    return np.array(times), frames


def test_meshio_reads_every_field_at_every_time_as_flipfem_read_does(shared_tmp, comm):
    """A three-step run writing six fields every step: meshio's TimeSeriesReader on
    fields_all.xdmf gives all six at each of the four times, with the values of
    flipfem.read(folder).fields(); on fields.xdmf (DOLFINx's) it gives one. Every data item of
    fields_all.xdmf names a dataset of fields.h5 (h5py). No fields.xdmf.bak is left. After a
    rewind's cut (cut_fields) fields_all.xdmf lists the frames kept."""
    out = shared_tmp / "run"
    sets = ["mesh.cells=[4, 6]", "time.max_steps=3", "output.fields_every=1",
            f"output.fields={SIX}", "output.particles=false"]
    assert cli.main(["run", "tearing", "--quiet", "--out", str(out),
                     *[a for s in sets for a in ("--set", s)]]) == 0
    comm.Barrier()
    assert not (out / "fields.xdmf.bak").exists()
    assert (out / "fields_all.xdmf").is_file()
    if comm.rank == 0:
        ref = flipfem.read(out).fields()
        assert len(ref.times) == 4
        times, frames = _meshio_frames(out / "fields_all.xdmf", ref.X)
        assert np.array_equal(times, ref.times)
        for got, want in zip(frames, ref.cells, strict=True):
            assert sorted(got) == sorted(SIX) == sorted(want)
            for name in SIX:
                assert np.array_equal(got[name], want[name]), name
        _, one = _meshio_frames(out / "fields.xdmf", ref.X)
        assert all(len(f) == 1 for f in one)       # why fields_all.xdmf exists
        text = (out / "fields_all.xdmf").read_text()
        import re

        items = re.findall(r">\s*fields\.h5:(/[^<\s]+)\s*<", text)
        assert len(items) == 2 + 4 * len(SIX)
        with h5py.File(out / "fields.h5", "r") as f:
            assert all(item in f for item in items)
        assert io.cut_fields(out / "fields.xdmf", ref.times[1]) == 2
        times, frames = _meshio_frames(out / "fields_all.xdmf", ref.X)
        assert np.array_equal(times, ref.times[:2]) and sorted(frames[1]) == sorted(SIX)
        assert np.array_equal(frames[1]["pressure"], ref.cells[1]["pressure"])


# -- mesh.kind = "meshio" ----------------------------------------------------------------------
def _grid2(n, k, wave=0.0):
    """A 2 x 1 quadrilateral lattice of n x k cells, its y lines bent by wave sin(pi x) (a
    channel with sine walls, periodic in x): (X, points, cells in meshio's node order)."""
    x, y = np.meshgrid(np.linspace(0, 2, n + 1), np.linspace(0, 1, k + 1), indexing="ij")
    y = y + wave * np.sin(np.pi * x) * (1 - y)
    idx = np.arange(x.size).reshape(x.shape)
    cells = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
    return np.stack([x, y], -1), np.c_[x.ravel(), y.ravel(), np.zeros(x.size)], \
        cells.reshape(-1, 4)


def _grid3(n, k, m):
    """A 1 x 2 x 1 hexahedral lattice: (X, points, cells, the node index array)."""
    x, y, z = np.meshgrid(*(np.linspace(0, L, c + 1) for L, c in ((1, n), (2, k), (1, m))),
                          indexing="ij")
    idx = np.arange(x.size).reshape(x.shape)
    q = [idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]]
    cells = np.stack([c[..., :-1] for c in q] + [c[..., 1:] for c in q], -1).reshape(-1, 8)
    return np.stack([x, y, z], -1), np.c_[x.ravel(), y.ravel(), z.ravel()], cells, idx


def _scramble(points, cells, seed=1):
    """The same mesh with its nodes and cells renumbered and every cell but the first turned
    or mirrored in its node order (2D) / turned about its 0-1-2-3 face (3D): (points, cells,
    the new number of every old node)."""
    rng = np.random.default_rng(seed)
    cells = cells[np.r_[0, 1 + rng.permutation(len(cells) - 1)]].copy()
    for r in range(1, len(cells)):
        s = int(rng.integers(4))
        if cells.shape[1] == 4:
            cells[r] = np.roll(cells[r][::-1] if rng.random() < 0.5 else cells[r], s)
        else:
            cells[r] = np.r_[np.roll(cells[r][:4], s), np.roll(cells[r][4:], s)]
    new = rng.permutation(len(points))
    number = np.argsort(new)
    return points[new], number[cells], number


@pytest.mark.parametrize("suffix", [".vtu", ".vtk", ".xdmf"])
def test_a_quad_mesh_meshio_wrote_reads_back_as_its_lattice(suffix, tmp_path):
    """Nodes and cells renumbered, cells turned and mirrored: the lattice comes back exactly,
    x along the first cell's edge 0 -> 1 (no sets: the faces from the node order); with the
    first cell mirrored (left-handed) the frame is still right-handed."""
    from flipfem.geometry import meshiomesh

    X0, points, cells = _grid2(5, 3, wave=0.1)
    points, cells, _ = _scramble(points, cells)
    path = tmp_path / f"m{suffix}"
    meshio.write(path, meshio.Mesh(points, [("quad", cells)]))
    assert np.array_equal(meshiomesh.read_structured(path, 2), X0)
    cells[0] = cells[0][[0, 3, 2, 1]]      # x and y of the first cell swapped: left-handed
    meshio.write(path, meshio.Mesh(points, [("quad", cells)]))
    X = meshiomesh.read_structured(path, 2)
    assert X.shape == (4, 6, 2)
    assert np.array_equal(X, np.swapaxes(X0, 0, 1)[:, ::-1])


def test_a_hex_mesh_with_named_faces_in_an_abaqus_file(tmp_path):
    """Faces named by cell sets of boundary quadrilaterals (Abaqus *ELSET) win over the node
    order; naming some faces but not all is refused."""
    from flipfem.geometry import gmshmesh, meshiomesh

    X0, points, cells, idx = _grid3(3, 4, 2)
    points, cells, at = _scramble(points, cells, seed=2)
    # the first cell turned: its node order alone gives another frame than the names
    cells[0] = np.r_[np.roll(cells[0][:4], 1), np.roll(cells[0][4:], 1)]
    sides = {"xmin": idx[0], "xmax": idx[-1], "ymin": idx[:, 0], "ymax": idx[:, -1],
             "zmin": idx[:, :, 0], "zmax": idx[:, :, -1]}
    blocks = [("hexahedron", cells)] + [
        ("quad", at[np.stack([s[:-1, :-1], s[1:, :-1], s[1:, 1:], s[:-1, 1:]], -1)
                    .reshape(-1, 4)]) for s in sides.values()]
    sets = {name: [np.arange(len(blocks[b][1])) if b == i + 1 else np.zeros(0, np.int64)
                   for b in range(len(blocks))] for i, name in enumerate(sides)}
    path = tmp_path / "box.inp"
    meshio.write(path, meshio.Mesh(points, blocks, cell_sets=sets))
    assert np.array_equal(meshiomesh.read_structured(path, 3), X0)
    meshio.write(path, meshio.Mesh(points, blocks[:2], cell_sets={"xmin": [
        np.zeros(0, np.int64), np.arange(len(blocks[1][1]))]}))
    with pytest.raises(gmshmesh.MeshError, match="names the faces xmin but not xmax"):
        meshiomesh.read_structured(path, 3)


SCENE = """[mesh]
kind = "meshio"
dim = 2
file = "{file}"
periodic = {periodic}

[initial]
kind = "uniform"
velocity = [0.0, 0.0]   # at rest: a flow would cross the walls, which a scene may not

[particles]
per_cell = [2, 2]

[output]
fields = ["density"]
"""


@pytest.mark.parametrize("case", ["box.vtu", "channel.vtk"])
def test_a_meshio_scene_checks_and_runs_two_steps(case, shared_tmp, comm):
    """A box-like quadrilateral mesh (VTU, walls all round) and a curvilinear one (legacy
    VTK, a channel with a sine wall, periodic in x), written by meshio: `flipfem check`
    passes, the run makes two steps, its folder reads back on the file's cells, and it
    restarts from its checkpoint (the checkpoint's mesh check reads the file again)."""
    folder = shared_tmp / case.replace(".", "_")
    if comm.rank == 0:
        folder.mkdir()
        _, points, cells = _grid2(6, 4, wave=0.15 if "channel" in case else 0.0)
        points, cells, _ = _scramble(points, cells)
        meshio.write(folder / case, meshio.Mesh(points, [("quad", cells)]))
        periodic = "[true, false]" if "channel" in case else "[false, false]"
        (folder / "s.toml").write_text(SCENE.format(file=case, periodic=periodic))
    comm.Barrier()
    assert cli.main(["check", str(folder / "s.toml")]) == 0
    out = folder / "run"
    assert cli.main(["run", str(folder / "s.toml"), "--quiet", "--out", str(out),
                     "--set", "time.max_steps=2", "--set", "output.checkpoint_every=2"]) == 0
    comm.Barrier()
    run = flipfem.read(out)
    assert list(run.diagnostics["step"]) == [0, 1, 2]
    assert np.all(np.isfinite(run.diagnostics["total"]))
    frames = run.fields()
    assert frames.X.shape == (7, 5, 2) and len(frames.cells[-1]["density"]) == 24
    assert cli.main(["run", "--restart", str(out), "--quiet", "--set", "time.max_steps=3"]) == 0
    comm.Barrier()
    assert list(flipfem.read(out).diagnostics["step"]) == [0, 1, 2, 3]


@pytest.mark.parametrize("mesh, words", [
    ("tangled", "not logically rectangular"),
    ("three_quads", "not logically rectangular"),
    ("triangles", "contains triangle cells"),
])
def test_a_tangled_or_unstructured_mesh_is_refused_with_one_line(mesh, words, tmp_path,
                                                                 capsys, comm):
    """A cell with two nodes swapped (a bow tie), three quadrilaterals meeting at a node of
    a triangle, and a triangle mesh: exit 2, one line naming mesh.file."""
    folder = tmp_path / f"r{comm.rank}"
    folder.mkdir()
    _, points, cells = _grid2(4, 3)
    if mesh == "tangled":
        cells[5] = cells[5][[0, 2, 1, 3]]
        m = meshio.Mesh(points, [("quad", cells)])
    elif mesh == "three_quads":
        m = meshio.Mesh(np.array([[0, 0, 0], [2, 0, 0], [1, 1.7, 0], [1, 0, 0], [1.5, 0.85, 0],
                                  [0.5, 0.85, 0], [1, 0.57, 0]]),
                        [("quad", np.array([[0, 3, 6, 5], [3, 1, 4, 6], [6, 4, 2, 5]]))])
    else:
        m = meshio.Mesh(points, [("triangle", np.r_[cells[:, :3], cells[:, [0, 2, 3]]])])
    meshio.write(folder / "m.vtu", m)
    (folder / "s.toml").write_text(SCENE.format(file="m.vtu", periodic="[false, false]"))
    capsys.readouterr()
    assert cli.main(["check", str(folder / "s.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "mesh.file" in err and words in err, err
