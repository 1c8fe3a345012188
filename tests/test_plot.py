"""``flipfem plot`` and the pictures a run writes: non-trivial content, nothing cut off at the
edges, titles of the effective scene, plain colour-bar ticks, the movie's colour bars, the
default field, growth.png redrawn.

A small run of the default scene (8 x 16 cells, 2 x 2 particles per cell, to t = 0.4 with a
large seed so that the layer visibly moves) writes growth.png, snapshots.png and energy.png;
``flipfem plot`` redraws them from the run folder, also from fields.h5/particles.h5 alone (a
run without snapshots), and a 3D run's slice. Runtime about 15 s.
"""

import shutil
import tomllib

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import cli
from flipfem.run import io, plot

SMALL = ["--set", "mesh.cells=[8, 16]", "--set", "particles.per_cell=[2, 2]",
         "--set", "time.end=0.4", "--set", "initial.amplitude=0.05",
         "--set", "output.snapshot_times=[0.0, 0.2]", "--set", "output.fields_every=10"]


def _image(path):
    """The PNG as an (h, w, 4) float array."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.imread(path)


def _nontrivial(img):
    """Many distinct colours, not one flat colour."""
    rgb = (img[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    return len(np.unique(rgb, axis=0)) > 50 and rgb.std() > 10


def _uncut(img, border=3):
    """Nothing drawn at the picture's edges: a title or label cut off by the figure's frame
    reaches them."""
    rgb = img[..., :3]
    edges = np.concatenate([rgb[:border].reshape(-1, 3), rgb[-border:].reshape(-1, 3),
                            rgb[:, :border].reshape(-1, 3), rgb[:, -border:].reshape(-1, 3)])
    return bool(np.all(edges > 0.99))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    comm = MPI.COMM_WORLD
    path = tmp_path_factory.mktemp("plot") if comm.rank == 0 else None
    out = comm.bcast(path, root=0) / "run"
    assert cli.main(["run", "default", "--quiet", "--out", str(out), *SMALL]) == 0
    comm.Barrier()
    return out


@pytest.mark.mpi
def test_run_writes_the_three_pictures(small_run):
    if MPI.COMM_WORLD.rank:
        return
    sizes = {}
    for name in ("growth.png", "snapshots.png", "energy.png"):
        img = _image(small_run / name)
        sizes[name] = img.shape[:2]
        assert _nontrivial(img), name
        assert _uncut(img), name
    # growth 6 x 4 in at 120 dpi, energy 6.4 x 5.6 in at 110 dpi, cropped to what they draw;
    # snapshots: 3 frames (0, 0.2 and the end) side by side in 2 rows, each panel of the box's
    # aspect 1 / 0.7066
    assert 400 < sizes["growth.png"][0] < 500 and 650 < sizes["growth.png"][1] < 740
    assert 550 < sizes["energy.png"][0] < 640 and 650 < sizes["energy.png"][1] < 720
    h, w = sizes["snapshots.png"]
    assert 700 < w < 1000 and 1.0 < h / w < 1.3
    z = np.load(small_run / "snapshots.npz")
    assert np.allclose(z["time"], [0.0, 0.2, 0.4])
    # the passive colour starts as the two sides of the layer and the particle sample holds
    # every particle (8 x 16 x 4)
    side = z["r0_particle_tracer"] / z["r0_particle_mass"]
    assert set(np.unique(side)) == {0.0, 1.0} and side.size == 8 * 16 * 4
    assert z["r0_cell_tracer"].min() == 0.0 and z["r0_cell_tracer"].max() == 1.0


def test_plot_redraws_from_snapshots_and_from_fields(small_run, tmp_path, capsys):
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("plots on one process")
    out = tmp_path / "pics"
    assert cli.main(["plot", str(small_run), "--out", str(out), "--field",
                     "magnetic_field.y", "--colour", "velocity.y", "--times", "0,0.4"]) == 0
    assert _nontrivial(_image(out / "snapshots.png"))
    assert _nontrivial(_image(out / "energy.png"))
    # without snapshots.npz: the XDMF fields (frames every 10 steps) and no particles
    fr = io._load_fields(small_run)
    assert np.allclose(fr.times, [0.0, 0.2, 0.4])
    snap = io.load(small_run)
    # the same density in logical order from both sources (the h5 holds the DG0 deposit)
    assert np.allclose(fr.cells[0]["density"], snap.cells[0]["density"], rtol=1e-12)
    # (XDMF pads 2D vectors with a zero third component)
    assert np.allclose(fr.cells[-1]["magnetic_field"][:, :2],
                       snap.cells[-1]["magnetic_field"], rtol=1e-10, atol=1e-14)
    plot.plot_snapshots(fr, out / "from_fields.png", "density")
    assert _nontrivial(_image(out / "from_fields.png"))
    assert cli.main(["plot", str(small_run), "--out", str(out / "movie"), "--movie",
                     "--source", "fields"]) == 0
    from PIL import Image

    with Image.open(out / "movie" / "movie.gif") as gif:
        assert gif.n_frames == 3
    capsys.readouterr()
    assert cli.main(["plot", str(small_run), "--field", "no_such_field",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'no_such_field'" in err
    assert "recorded: density, magnetic_field, tracer" in err and '"' not in err


def test_plot_redraws_growth_png(small_run, tmp_path):
    """``flipfem plot`` draws growth.png from diagnostics.csv: into --out too, and for a run
    that wrote no growth.json (one that failed or was stopped), which it does not write."""
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("plots on one process")
    out = tmp_path / "pics"
    assert cli.main(["plot", str(small_run), "--out", str(out)]) == 0
    assert _nontrivial(_image(out / "growth.png"))
    assert not (out / "growth.json").exists()
    copy = tmp_path / "copy"
    shutil.copytree(small_run, copy)
    for name in ("growth.png", "growth.json"):
        (copy / name).unlink()
    assert cli.main(["plot", str(copy)]) == 0
    img = _image(copy / "growth.png")
    assert _nontrivial(img) and _uncut(img)
    assert not (copy / "growth.json").exists()


def test_titles_name_the_effective_mesh():
    """A title keeps the description but not its resolution, which --set may have changed:
    the mesh and particles per cell are the effective scene's."""
    from flipfem import scene as scn

    sc = {"scene": {"name": "field_loop", "description": "field-loop advection, 128x64, "
                                                         "v = (2, 1), t = 2 (Gardiner & Stone)"},
          "mesh": {"cells": [16, 8]}, "particles": {"per_cell": [2, 2]}}
    assert plot.title(sc) == ("field_loop: field-loop advection, v = (2, 1), t = 2 (Gardiner & "
                              "Stone) (16x8 cells, 2x2 particles per cell)")
    assert plot.title({}, "folder") == "folder"
    for name, path in scn.builtin_scenes().items():
        raw = tomllib.loads(path.read_text())
        given = raw.get("mesh", {}).get("cells")
        raw.setdefault("mesh", {})["cells"] = [3] * len(given or [0, 0])
        raw.setdefault("particles", {})["per_cell"] = [1] * len(given or [0, 0])
        raw.setdefault("scene", {})["name"] = name
        text = plot.title(raw)
        assert text.startswith(name + ": ") and "x".join(["3"] * len(given or [0, 0])) in text
        if given:
            for form in ("x".join(map(str, given)), " x ".join(map(str, given)),
                         f"{given[0]}^{len(given)}"):
                assert form not in text, (name, text)
        assert "per cell" not in text.replace("particles per cell", ""), (name, text)


def test_colour_bar_ticks_have_no_offset():
    """A nearly uniform field (1 + 1e-7 noise) gets plain tick labels, not an offset."""
    plt = plot._plt()
    fig, ax = plt.subplots()
    v = 1.0 + 1e-7 * np.random.default_rng(0).random((4, 4))
    cb = plot.colorbar(fig, ax.pcolormesh(v))
    fig.canvas.draw()
    assert cb.ax.yaxis.get_offset_text().get_text() == ""
    labels = [t.get_text().replace("\u2212", "-") for t in cb.ax.get_yticklabels()]
    values = [float(x) for x in labels if x]
    assert values and all(abs(x - 1.0) < 1e-6 for x in values)
    plt.close(fig)


def test_movie_has_colour_bars_over_all_its_frames(small_run):
    if MPI.COMM_WORLD.size > 1:
        pytest.skip("plots on one process")
    fr = io.load(small_run)
    fig, axes, bars, frange, prange = plot.movie_figure(fr, "density", "speed")
    assert len(bars) == 2 and axes.shape == (1, 2)
    rho = np.concatenate([c["density"] for c in fr.cells])
    speed = np.concatenate([plot.particle_quantity(p, "speed") for p in fr.particles])
    assert (bars[0].norm.vmin, bars[0].norm.vmax) == frange == (rho.min(), rho.max())
    assert (bars[1].norm.vmin, bars[1].norm.vmax) == prange == (speed.min(), speed.max())
    plot._plt().close(fig)


def _frames(density, tracer=True):
    """Frames of one state on an 8 x 4 box (logical C order)."""
    X = np.stack(np.meshgrid(np.linspace(0, 2, 9), np.linspace(0, 1, 5), indexing="ij"), -1)
    cells = {"density": np.asarray(density, float).ravel()}
    if tracer:
        cells["tracer"] = np.tile([0.0, 0.0, 1.0, 1.0], 8)
    return io.Frames(X=X, periodic=(False, False), times=np.zeros(1), cells=[cells],
                     particles=[{}])


def test_default_field_is_the_density_where_the_passive_colour_shows_nothing():
    x = np.repeat(np.arange(8), 4).reshape(8, 4)
    y = np.tile(np.arange(4), 8).reshape(8, 4)
    tube = np.where(x < 4, 1.0, 0.125)               # two states along x: a shock tube
    layer = np.where(y < 2, 1.0, 2.0)                 # heavy over light across y
    uniform = np.ones((8, 4))
    assert plot.default_field(_frames(tube), {}) == "density"
    assert plot.default_field(_frames(layer), {}) == "tracer"
    assert plot.default_field(_frames(uniform), {}) == "tracer"
    # a scene that captures shocks, from a uniform start (Noh)
    assert plot.default_field(_frames(uniform), {"solver": {"shock_compression": 0.05}}) \
        == "density"
    assert plot.default_field(_frames(uniform, tracer=False), {}) == "density"
    # a passive colour uniform from the start (one cell layer along the last axis)
    fr = _frames(layer)
    fr.cells[0]["tracer"] = np.full(32, 0.25)
    assert plot.default_field(fr, {}) == "density"


def test_default_field_where_nothing_moves_along_the_last_axis():
    """A flow along x only cannot move the passive colour: |B| where it varies more than the
    density (a field wound up), else the density; a flow across y keeps the passive colour."""
    y = np.tile(np.arange(4), 8).reshape(8, 4)
    fr = _frames(np.where(y < 2, 1.0, 1.001))
    later = {k: v.copy() for k, v in fr.cells[0].items()}
    fr.cells[0]["magnetic_field"] = np.tile([1.0, 0.0], (32, 1))
    later["magnetic_field"] = np.column_stack([np.ones(32), np.linspace(0, 0.5, 32)])
    fr.cells.append(later)
    fr.times = np.array([0.0, 1.0])
    u = np.zeros((10, 2))
    u[:, 0] = 0.3
    fr.particles = [{"velocity": u}, {"velocity": u}]
    assert plot.default_field(fr, {}) == "magnetic_field"
    for c in fr.cells:
        del c["magnetic_field"]
    assert plot.default_field(fr, {}) == "density"
    u[3, 1] = 1e-3
    assert plot.default_field(fr, {}) == "tracer"


def test_default_field_of_a_translation_a_fluid_at_rest_a_turning_field():
    """A uniform translation (a field loop carried along) and a fluid at rest up to round-off
    cannot move the passive colour: |B|, or where B turns and |B| stays (a helix, an Alfven
    wave) the component of B that varies; without B recorded, the density; a flow that shears
    keeps the passive colour."""
    fr = _frames(np.ones((8, 4)))
    x = np.repeat(np.arange(8), 4)
    loop = np.zeros((32, 2))
    loop[(x > 2) & (x < 5), 0] = 1e-3
    later = {k: v.copy() for k, v in fr.cells[0].items()}
    fr.cells[0]["magnetic_field"] = loop
    later["magnetic_field"] = np.roll(loop, 4, axis=0)
    fr.cells.append(later)
    fr.times = np.array([0.0, 1.0])
    u = np.tile([2.0, 1.0], (10, 1))
    u[2] += 1e-7
    fr.particles = [{"velocity": u}, {"velocity": u}]
    assert plot.default_field(fr, {}) == "magnetic_field"
    turn = 2 * np.pi * np.tile(np.arange(4), 8) / 4
    for c in fr.cells:
        c["magnetic_field"] = 1e-2 * np.column_stack([np.sin(turn), np.cos(turn)])
    assert plot.default_field(fr, {}) == "magnetic_field.x"
    u[:] = 1e-17 * np.random.default_rng(1).standard_normal(u.shape)   # at rest
    assert plot.default_field(fr, {}) == "magnetic_field.x"
    for c in fr.cells:
        del c["magnetic_field"]
    assert plot.default_field(fr, {}) == "density"
    u[:, 0] = np.linspace(-1, 1, 10)                   # a shear
    u[:, 1] = 0.5
    assert plot.default_field(fr, {}) == "tracer"


def test_thin_boxes_are_drawn_stretched_and_a_one_layer_mesh_in_its_plane():
    X = np.stack(np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 0.02, 3),
                             indexing="ij"), -1)
    assert plot.panel_aspect(X) == plot.ASPECT_RANGE[0]
    assert plot.panel_aspect(X[:, :, ::-1]) == plot.ASPECT_RANGE[1]
    square = np.stack(np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 5), indexing="ij"),
                      -1)
    assert plot.panel_aspect(square) == 1.0
    X3 = np.stack(np.meshgrid(np.linspace(0, 2, 5), np.linspace(0, 1, 4), [0.0, 0.1],
                              indexing="ij"), -1)
    assert plot.parse_slice(None, X3) == (2, pytest.approx(0.05))
    X3 = np.stack(np.meshgrid(np.linspace(0, 2, 5), np.linspace(0, 1, 4), [0.0, 0.1, 0.2],
                              indexing="ij"), -1)
    assert plot.parse_slice(None, X3) == (1, pytest.approx(0.5))


def test_flux_function_of_a_uniform_and_a_sheared_field():
    """Contours of A are field lines: for B = (B0, 0) A = B0 y; for B = curl(A e_z) with
    A = sin(2 pi x) y^2 sampled at cell centres the integral recovers A up to a constant
    (second order in h)."""
    from flipfem.geometry import mesh

    X = mesh.box_vertices([16, 24], [1.0, 1.5], [0.0, -0.5], ["uniform", "cluster"],
                          [1.0, 3.0])
    C = io._cell_centres(X)
    _, A = plot.flux_function(X, np.column_stack([np.full(len(C), 0.3), np.zeros(len(C))]))
    y = C[:, 1].reshape(16, 24)
    assert np.allclose(A, 0.3 * (y - y[0, 0]), atol=1e-14)
    x, yy = C[:, 0], C[:, 1]
    B = np.column_stack([2 * np.sin(2 * np.pi * x) * yy,
                         -2 * np.pi * np.cos(2 * np.pi * x) * yy**2])
    _, A = plot.flux_function(X, B)
    exact = (np.sin(2 * np.pi * x) * yy**2).reshape(16, 24)
    err = A - exact
    assert np.ptp(err) < 0.02 * np.ptp(exact)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="plots on one process")
def test_slice_of_a_3d_run(tmp_path):
    out = tmp_path / "run3d"
    assert cli.main(["run", "field_loop_3d", "--quiet", "--out", str(out),
                     "--set", "mesh.cells=[4, 4, 6]", "--set", "particles.per_cell=[2, 2, 2]",
                     "--set", "time.end=0.02", "--set", "time.dt=0.01",
                     "--set", "output.snapshots=2"]) == 0
    assert cli.main(["plot", str(out), "--slice", "x=0.1", "--field", "magnetic_field",
                     "--colour", "field"]) == 0
    assert _nontrivial(_image(out / "snapshots.png"))
    assert cli.main(["plot", str(out), "--slice", "q=1"]) == 2


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="plots on one process")
def test_3d_field_from_fields_h5_or_one_line_naming_the_recorded_ones(tmp_path, capsys):
    """field_loop_3d records B in fields.h5: without snapshots, ``--field magnetic_field``
    draws it; a run that did not record it is told which fields it has, in one line."""
    small = ["--set", "mesh.cells=[4, 4, 4]", "--set", "particles.per_cell=[1, 1, 1]",
             "--set", "time.max_steps=1", "--set", "time.dt=0.01"]
    out = tmp_path / "run3d"
    assert cli.main(["run", "field_loop_3d", "--quiet", "--out", str(out), *small]) == 0
    assert cli.main(["plot", str(out), "--field", "magnetic_field"]) == 0
    assert _nontrivial(_image(out / "snapshots.png"))
    bare = tmp_path / "bare"
    assert cli.main(["run", "field_loop_3d", "--quiet", "--out", str(bare), *small,
                     "--set", 'output.fields=["density"]']) == 0
    capsys.readouterr()
    assert cli.main(["plot", str(bare), "--field", "magnetic_field"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "no cell field 'magnetic_field' recorded (recorded: density;" in err
