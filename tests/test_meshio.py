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
