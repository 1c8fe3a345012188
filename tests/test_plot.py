"""``flipfem plot`` and the pictures a run writes: sizes and non-trivial content.

A small run of the default scene (8 x 16 cells, 2 x 2 particles per cell, to t = 0.4 with a
large seed so that the layer visibly moves) writes growth.png, snapshots.png and energy.png;
``flipfem plot`` redraws them from the run folder, also from fields.h5/particles.h5 alone (a
run without snapshots), and a 3D run's slice. Runtime about 10 s.
"""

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
    # growth 6 x 4 in at 120 dpi; energy 6.4 x 5.6 in at 110 dpi; snapshots: 3 frames
    # (0, 0.2 and the end) in 2 rows of panels 2.3 in wide, of the box's aspect 1 / 0.7066
    assert sizes["growth.png"] == (480, 720)
    assert sizes["energy.png"] == (616, 704)
    assert sizes["snapshots.png"] == (round(110 * (2 * (2.3 / 0.706611033196 + 0.7) + 0.5)),
                                      round(110 * (3 * 2.3 + 1.2)))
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
    assert cli.main(["plot", str(small_run), "--field", "no_such_field",
                     "--out", str(out)]) == 2
    assert "no_such_field" in capsys.readouterr().err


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
