"""Logically rectangular meshes: counts, volumes, logical indices, neighbours, halo, periodic
fold. Rank-agnostic: the same assertions hold serially and under mpirun -n 2 / -n 3."""

import numpy as np
import pytest
import ufl
from dolfinx import fem, la
from dolfinx import mesh as dmesh
from mpi4py import MPI

from flipfem.geometry import mesh

pytestmark = pytest.mark.mpi


def total_volume(lm):
    """Domain volume by DOLFINx's own quadrature (independent of flipfem's cell volumes)."""
    one = fem.form(fem.Constant(lm.msh, 1.0) * ufl.dx(domain=lm.msh))
    return lm.comm.allreduce(fem.assemble_scalar(one), op=MPI.SUM)


CASES = {
    "uniform-2d": dict(cells=(6, 5), size=(2.0, 1.0)),
    "graded-2d": dict(cells=(7, 9), size=(2.0, 1.0), grading=("geometric", "cluster"),
                      ratio=(3.0, 2.5), centre=(1.0, 0.4)),
    "graded-3d": dict(cells=(5, 4, 3), size=(1.0, 2.0, 0.5),
                      grading=("cluster", "uniform", "geometric"), ratio=(2.0, 1.0, 0.5)),
}


@pytest.fixture(params=list(CASES), scope="module")
def graded(request):
    c = CASES[request.param]
    X = mesh.box_vertices(c["cells"], c["size"], grading=c.get("grading"),
                          ratio=c.get("ratio"), centre=c.get("centre"))
    d = len(c["cells"])
    periodic = (True,) + (False,) * (d - 2) + (True,) if d == 3 else (True, False)
    return mesh.build(X, periodic), c


def test_cell_count_and_volume(graded):
    lm, c = graded
    assert lm.comm.allreduce(lm.num_owned, op=MPI.SUM) == np.prod(c["cells"])
    exact = np.prod(c["size"])
    assert total_volume(lm) == pytest.approx(exact, rel=1e-12)
    own = lm.comm.allreduce(lm.cell_volumes[: lm.num_owned].sum(), op=MPI.SUM)
    assert own == pytest.approx(exact, rel=1e-12)


def test_logical_index_matches_geometry(graded):
    lm, _ = graded
    tdim = lm.dim
    mid = dmesh.compute_midpoints(lm.msh, tdim, np.arange(lm.num_owned, dtype=np.int32))
    offs = np.indices((2,) * lm.dim).reshape(lm.dim, -1).T
    corners = lm.X[tuple((lm.cell_ijk[:, None, :] + offs[None]).transpose(2, 0, 1))]
    assert np.allclose(mid[:, : lm.dim], corners.mean(axis=1), atol=1e-14)


def test_neighbours_are_logical_neighbours(graded):
    lm, _ = graded
    d = lm.dim
    offs = np.array([o[::-1] for o in np.ndindex((3,) * d)]) - 1
    n = np.asarray(lm.ncells)
    want = lm.cell_ijk[:, None, :] + offs[None]
    per = np.asarray(lm.periodic)
    outside = np.any(~per & ((want < 0) | (want >= n)), axis=-1)
    assert np.array_equal(lm.neighbours < 0, outside)
    got = np.stack(np.unravel_index(lm.halo_logical[lm.neighbours[~outside]], lm.ncells), -1)
    assert np.array_equal(got, np.where(per, want % n, want)[~outside])
    assert np.array_equal(lm.neighbours[:, (3**d) // 2], np.arange(lm.num_owned))


def test_halo_scatter_delivers_neighbour_cells(graded):
    lm, _ = graded
    v = la.vector(lm.halo_map, 1)
    v.array[: lm.num_owned] = lm.cell_logical
    v.array[lm.num_owned:] = -1
    v.scatter_forward()
    assert np.array_equal(v.array, lm.halo_logical)
    # every cell a stencil reaches is in the halo space
    assert lm.neighbours.max() < lm.halo_map.size_local + lm.halo_map.num_ghosts


def test_periodic_fold_counts_cells_per_vertex(graded):
    """Deposit 1 from every cell onto its 2^d vertices: after the reverse scatter and the
    periodic fold a vertex holds the number of cells that touch it in the periodic mesh."""
    lm, _ = graded
    f = fem.Function(lm.Q1)
    np.add.at(f.x.array, lm.cell_dofs.ravel(), 1.0)
    f.x.scatter_reverse(la.ScatterMode.add)
    lm.periodic_fold.fold(f.x.array)
    f.x.scatter_forward()
    vdims = tuple(k + 1 for k in lm.ncells)
    vijk = np.stack(np.unravel_index(lm.dof_logical, vdims), axis=-1)
    expect = np.ones(len(vijk))
    for a in range(lm.dim):
        on_face = (vijk[:, a] == 0) | (vijk[:, a] == lm.ncells[a])
        expect *= np.where(on_face & (not lm.periodic[a]), 1, 2)
    assert np.array_equal(f.x.array, expect)
    # nothing is counted twice: the owned, non-slave sum is 2^d per cell
    owned = f.x.array[: lm.periodic_fold.n_owned].copy()
    owned[lm.periodic_fold.slaves] = 0
    assert lm.comm.allreduce(owned.sum(), op=MPI.SUM) == 2**lm.dim * np.prod(lm.ncells)


def test_period_vectors(graded):
    lm, c = graded
    for a in range(lm.dim):
        expect = np.zeros(lm.dim)
        if lm.periodic[a]:
            expect[a] = c["size"][a]
        assert np.allclose(lm.period[a], expect, atol=1e-14)


def test_spacing_gradings():
    x = mesh.spacing(10, 0.0, 2.0, "geometric", ratio=4.0)
    w = np.diff(x)
    assert w[-1] / w[0] == pytest.approx(4.0, rel=1e-12)
    assert np.allclose(w[1:] / w[:-1], 4.0 ** (1 / 9), rtol=1e-12)
    assert x[0] == 0.0 and x[-1] == 2.0
    y = mesh.spacing(40, -1.0, 2.0, "cluster", ratio=4.0, centre=0.25)
    wy = np.diff(y)
    assert np.all(wy > 0)
    smallest = 0.5 * (y[np.argmin(wy)] + y[np.argmin(wy) + 1])
    assert abs(smallest - 0.25) < 2 * wy.min()       # clustered at the centre given
    assert wy.max() / wy.min() > 4.0  # really clustered: cosh(4 * 0.625) = 6.1 at the far edge


def test_more_ranks_than_cells_along_a_direction():
    """A 1-cell-thick direction: each rank may own a sliver; totals must not change."""
    lm = mesh.build(mesh.box_vertices((9, 1), (3.0, 0.5)), (True, False))
    assert lm.comm.allreduce(lm.num_owned, op=MPI.SUM) == 9
    assert total_volume(lm) == pytest.approx(1.5, rel=1e-12)
    assert np.all(lm.neighbours[:, [0, 1, 2]] == -1) and np.all(lm.neighbours[:, [6, 7, 8]] == -1)


@pytest.mark.parametrize(("name", "dim", "periodic"), [
    ("graded_box_8x4x4.msh", 3, (False, True, False)),
    ("graded_rectangle_16x8.msh", 2, (False, False)),
    ("curved_channel_16x8.msh", 2, (True, False)),
])
def test_gmsh_mesh_distributed_volume(name, dim, periodic):
    """A gmsh mesh, distributed: the DOLFINx volume equals the serial sum over the structured
    array's cells to 1e-12, whatever the number of ranks."""
    from pathlib import Path

    from flipfem.geometry import gmshmesh, natural

    path = Path(__file__).resolve().parent.parent / "meshes" / name
    X = gmshmesh.read_structured(str(path), dim)
    lm = mesh.build(X, periodic)
    serial = natural.cell_volumes(lm.vertex_coords, lm.global_cell_vertices).sum()
    assert total_volume(lm) == pytest.approx(serial, rel=1e-12)
    assert lm.comm.allreduce(lm.num_owned, op=MPI.SUM) == np.prod(lm.ncells)
    test_neighbours_are_logical_neighbours((lm, None))
    test_periodic_fold_counts_cells_per_vertex((lm, None))
