"""gmsh quad/hex meshes -> structured vertex arrays (flipfem.geometry.gmshmesh) and meshes/*.py.

Serial (gmsh runs on one rank). Areas and volumes are computed here from X, independently
of flipfem: the shoelace formula in 2D, 2x2x2 Gauss quadrature of det J of the trilinear
map in 3D.
"""

import importlib.util
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from flipfem.geometry.gmshmesh import (
    MeshError,
    periodic_translation,
    read_structured,
    structured_from_cells,
)

MESHES = Path(__file__).resolve().parents[1] / "meshes"


# -- independent geometry ---------------------------------------------------------------------
def quad_areas(X):
    """Shoelace area of every cell of a 2D structured array (nx, ny)."""
    P = [X[:-1, :-1], X[1:, :-1], X[1:, 1:], X[:-1, 1:]]  # counter-clockwise corners
    s = 0.0
    for p, q in zip(P, P[1:] + P[:1], strict=True):
        s = s + p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    return 0.5 * s


def hex_volumes(X):
    """Volume of every trilinear cell: 2x2x2 Gauss quadrature of det J (exact for it)."""
    V = {(a, b, c): X[a:X.shape[0] - 1 + a, b:X.shape[1] - 1 + b, c:X.shape[2] - 1 + c]
         for a, b, c in itertools.product((0, 1), repeat=3)}
    g = (0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0))
    vol = 0.0
    for xi in itertools.product(g, repeat=3):
        J = np.zeros((*V[0, 0, 0].shape[:-1], 3, 3))
        for (a, b, c), v in V.items():
            w = [(xi[0] if a else 1 - xi[0]), (xi[1] if b else 1 - xi[1]),
                 (xi[2] if c else 1 - xi[2])]
            dw = [(1 if a else -1) * w[1] * w[2], (1 if b else -1) * w[0] * w[2],
                  (1 if c else -1) * w[0] * w[1]]
            for m in range(3):
                J[..., :, m] += dw[m] * v
        vol = vol + np.linalg.det(J) / 8.0
    return vol


def load_script(name):
    spec = importlib.util.spec_from_file_location(f"meshes_{name}", MESHES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    dont = sys.dont_write_bytecode
    sys.dont_write_bytecode = True  # keep meshes/ free of __pycache__
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.dont_write_bytecode = dont
    return mod


# -- synthetic structured meshes (no gmsh) ------------------------------------------------------
# local corner (a, b(, c)) in {0,1}^d of gmsh's quadrangle / hexahedron nodes
CORNERS = {
    2: np.array([[0, 0], [1, 0], [1, 1], [0, 1]]),
    3: np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                 [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]),
}


def cube_symmetries(d, proper):
    """Local node permutations of a gmsh quad/hex induced by the symmetries of the square /
    cube (axis permutation + flips); ``proper``: rotations only (keeps gmsh's orientation)."""
    C = CORNERS[d]
    code = {tuple(c): m for m, c in enumerate(C)}
    perms = []
    for axes in itertools.permutations(range(d)):
        for flips in itertools.product((0, 1), repeat=d):
            sign = np.linalg.det(np.eye(d)[list(axes)]) * (-1) ** sum(flips)
            if proper and sign < 0:
                continue
            img = np.abs(C[:, axes] - np.array(flips))
            perms.append([code[tuple(r)] for r in img])
    return np.array(perms)


def synthetic(n, rng):
    """A smooth curvilinear structured grid X and its cells in gmsh order (lattice numbering)."""
    d = len(n)
    axes = [np.linspace(0.0, 1.0, m + 1) ** 1.3 * (1.0 + a) for a, m in enumerate(n)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    X = X + 0.05 * np.sin(2.0 * X[..., ::-1])  # curvilinear, still positive Jacobians
    shape = tuple(m + 1 for m in n)
    base = np.stack(np.meshgrid(*[np.arange(m) for m in n], indexing="ij"), -1).reshape(-1, d)
    corner = base[:, None, :] + CORNERS[d][None, :, :]
    cells = np.ravel_multi_index(tuple(np.moveaxis(corner, -1, 0)), shape)
    lin = np.arange(int(np.prod(shape))).reshape(shape)
    faces = {}
    for a, ax in enumerate("xyz"[:d]):
        faces[f"{ax}min"] = np.take(lin, 0, axis=a).ravel()
        faces[f"{ax}max"] = np.take(lin, -1, axis=a).ravel()
    return X, X.reshape(-1, d), cells, faces


def scramble(points, cells, faces, rng, proper=True, extra_points=3):
    """Random node numbering (plus unused points), cell order and cell-local rotations."""
    d = points.shape[1]
    nn = len(points)
    pts3 = np.zeros((nn + extra_points, 3))
    new_of_old = rng.permutation(nn + extra_points)[:nn]  # unused rows left over
    pts3[new_of_old, :d] = points
    pts3[np.setdiff1d(np.arange(nn + extra_points), new_of_old), :d] = 99.0
    syms = cube_symmetries(d, proper)
    pick = syms[rng.integers(len(syms), size=len(cells))]
    c = np.take_along_axis(new_of_old[cells], pick, axis=1)[rng.permutation(len(cells))]
    f = {k: rng.permutation(new_of_old[v]) for k, v in faces.items()}
    return pts3, c, f


@pytest.mark.parametrize("proper", [True, False], ids=["rotated", "mirrored"])
@pytest.mark.parametrize("n", [(5, 3), (4, 3, 2)], ids=["2d", "3d"])
def test_structured_from_cells_recovers_scrambled_grid(n, proper):
    rng = np.random.default_rng(7)
    X, points, cells, faces = synthetic(n, rng)
    pts, c, f = scramble(points, cells, faces, rng, proper)
    assert len(cube_symmetries(len(n), proper)) == (4 if proper else 8) * (6 if len(n) == 3
                                                                           else 1)
    Y = structured_from_cells(pts, c, f, len(n))
    assert Y.shape == X.shape
    np.testing.assert_array_equal(Y, X)


def synthetic_2d():
    rng = np.random.default_rng(3)
    X, points, cells, faces = synthetic((4, 3), rng)
    return X, points, cells, faces


@pytest.mark.parametrize(
    "case, words",
    [
        ("left-handed", "left-handed"),
        ("missing", "missing physical group 'ymax' (dim 1)"),
        ("partial-face", "not logically rectangular"),
        ("l-shape", "not logically rectangular"),
        ("bad-node-order", "not logically rectangular"),
        ("inverted-cell", "inverted or degenerate cell"),
        ("wrong-arity", "expected quadrilateral cells with 4 nodes"),
    ],
)
def test_structured_from_cells_errors(case, words):
    _X, points, cells, faces = synthetic_2d()
    if case == "left-handed":
        faces["ymin"], faces["ymax"] = faces["ymax"], faces["ymin"]
    elif case == "missing":
        del faces["ymax"]
    elif case == "partial-face":
        faces["xmin"] = faces["xmin"][:2]
    elif case == "l-shape":  # drop the corner cell at (nx-1, ny-1) and its far vertex
        far = cells[-1, 2]
        cells = cells[:-1]
        faces = {k: v[v != far] for k, v in faces.items()}
    elif case == "bad-node-order":  # bow-tie: swap two consecutive nodes of one cell
        cells = cells.copy()
        cells[5, [1, 2]] = cells[5, [2, 1]]
    elif case == "inverted-cell":  # move an interior vertex far outside its cells
        points = points.copy()
        points[np.ravel_multi_index((2, 1), (5, 4))] += [5.0, 0.0]
    elif case == "wrong-arity":
        cells = cells[:, :3]
    with pytest.raises(MeshError, match=words.replace("(", r"\(").replace(")", r"\)")):
        structured_from_cells(points, cells, faces, 2)


def test_structured_from_cells_rejects_non_planar_2d():
    _X, points, cells, faces = synthetic_2d()
    pts = np.column_stack([points, np.linspace(0.0, 1.0, len(points))])
    with pytest.raises(MeshError, match="does not lie in the plane"):
        structured_from_cells(pts, cells, faces, 2)


# -- the ready meshes ---------------------------------------------------------------------------
def test_graded_rectangle_msh():
    X = read_structured(MESHES / "graded_rectangle_16x8.msh", 2)
    assert X.shape == (17, 9, 2)
    A = quad_areas(X)
    assert A.min() > 0
    assert A.sum() == pytest.approx(2.0 * 2.0, rel=1e-12)  # [0, 2] x [-1, 1]
    np.testing.assert_allclose(X[0, :, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(X[-1, :, 1], X[0, :, 1], atol=1e-12)  # straight lines x = c
    dy = np.diff(X[0, :, 1])
    np.testing.assert_allclose(dy, dy[::-1], rtol=1e-9)  # symmetric Bump (gmsh: ~1e-10)
    assert dy[0] / dy[3] > 2.5  # clustered at the centre (shear layer): bump 4
    dx = np.diff(X[:, 0, 0])
    # gmsh 4.8 integrates the transfinite density numerically: ratios exact only to ~1e-8
    np.testing.assert_allclose(dx[1:] / dx[:-1], 1.1, rtol=1e-7)


def test_graded_box_msh():
    X = read_structured(MESHES / "graded_box_8x4x4.msh", 3)
    assert X.shape == (9, 5, 5, 3)
    V = hex_volumes(X)
    assert V.min() > 0
    assert V.sum() == pytest.approx(2.0 * 1.0 * 1.0, rel=1e-12)
    dx = np.diff(X[:, :, :, 0], axis=0)
    np.testing.assert_allclose(dx[1:] / dx[:-1], 1.2, rtol=1e-10)
    np.testing.assert_allclose(np.diff(X[..., 1], axis=1), 0.25, rtol=1e-12)
    np.testing.assert_allclose(np.diff(X[..., 2], axis=2), 0.25, rtol=1e-12)


def test_curved_channel_msh():
    Lx, H, A = 2.0 * math.pi, 1.0, 0.2  # the defaults the file was written with
    X = read_structured(MESHES / "curved_channel_16x8.msh", 2)
    assert X.shape == (17, 9, 2)
    a = quad_areas(X)
    assert a.min() > 0
    # top wall = bottom wall + (0, H): columns of parallelograms, polygon area Lx * H exactly
    assert a.sum() == pytest.approx(Lx * H, rel=1e-12)
    t = periodic_translation(X, 0)
    np.testing.assert_allclose(t, [Lx, 0.0], rtol=0, atol=1e-12 * Lx)
    np.testing.assert_array_equal(X[-1] - X[0] - [Lx, 0.0] == 0, True)
    # walls on the sine (the splines interpolate it: 1e-6 at 65 points per period)
    np.testing.assert_allclose(X[:, 0, 1], A * np.sin(X[:, 0, 0]), atol=1e-5)
    # top wall = bottom wall + (0, H): also a translation in y
    np.testing.assert_allclose(periodic_translation(X, 1), [0.0, H], rtol=0, atol=1e-10)


def test_annulus_sector_msh():
    r0, r1, th1 = 1.0, 2.0, 0.5 * math.pi  # the defaults the file was written with
    X = read_structured(MESHES / "annulus_sector_8x8.msh", 2)
    assert X.shape == (9, 9, 2)
    a = quad_areas(X)
    assert a.min() > 0
    inner, outer = X[0], X[-1]
    np.testing.assert_allclose(np.hypot(*inner.T), r0, rtol=1e-14)
    np.testing.assert_allclose(np.hypot(*outer.T), r1, rtol=1e-14)
    # expected: the polygon area of the boundary, from the nodes' angles on the two arcs
    # (radial sides are straight through the centre and add no area): sum of triangles
    # centre-node-node, outer minus inner
    dth_in = np.diff(np.arctan2(inner[:, 1], inner[:, 0]))
    dth_out = np.diff(np.arctan2(outer[:, 1], outer[:, 0]))
    expected = 0.5 * (r1**2 * np.sin(dth_out).sum() - r0**2 * np.sin(dth_in).sum())
    assert a.sum() == pytest.approx(expected, rel=1e-12)
    # and the exact sector area within the chord error: each of the 8 arc segments of angle
    # h = pi/16 cuts off a circular segment of area r^2/2 (h - sin h) < r^2 h^3 / 12, lost on
    # the outer arc and gained on the inner one. Node angles are uniform to ~1e-9 (gmsh
    # places transfinite nodes numerically), hence rel=1e-6 on the segment sum.
    exact = 0.5 * th1 * (r1**2 - r0**2)
    h = th1 / 8
    deficit = exact - a.sum()
    assert deficit == pytest.approx(8 * 0.5 * (r1**2 - r0**2) * (h - math.sin(h)), rel=1e-6)
    assert 0 < deficit < (r1**2 - r0**2) * th1 * h**2 / 12
    with pytest.raises(MeshError, match="direction x is periodic but faces xmin and xmax do "
                                        "not match by a translation"):
        periodic_translation(X, 0)
    with pytest.raises(MeshError, match="direction y is periodic but faces ymin and ymax"):
        periodic_translation(X, "y")


@pytest.mark.parametrize(
    "script, kw, ready, dim",
    [
        ("graded_rectangle", dict(n=(16, 8), bump=4.0, rx=1.1), "graded_rectangle_16x8", 2),
        ("graded_box", dict(n=(8, 4, 4), r=1.2), "graded_box_8x4x4", 3),
        ("curved_channel", dict(n=(16, 8)), "curved_channel_16x8", 2),
        ("annulus_sector", dict(n=(8, 8)), "annulus_sector_8x8", 2),
        ("curved_duct", dict(n=(8, 4, 4)), "curved_duct_8x4x4", 3),
    ],
)
def test_scripts_reproduce_ready_meshes(tmp_path, script, kw, ready, dim):
    out = tmp_path / f"{script}.msh"
    load_script(script).build(out, **kw)
    assert out.read_text().startswith("$MeshFormat\n4.1 0 8\n")  # version 4 ASCII
    np.testing.assert_allclose(read_structured(out, dim),
                               read_structured(MESHES / f"{ready}.msh", dim),
                               rtol=0, atol=1e-13)
    assert (MESHES / f"{ready}.msh").stat().st_size < 200_000


def test_scripts_other_parameters(tmp_path):
    X = read_structured(load_script("graded_box").build(tmp_path / "b.msh", n=(3, 2, 5), r=0.7,
                                                        origin=(1, -1, 0), size=(1, 2, 3)), 3)
    assert X.shape == (4, 3, 6, 3)
    dx = np.diff(X[:, 0, 0, 0])
    np.testing.assert_allclose(dx[1:] / dx[:-1], 0.7, rtol=1e-10)
    assert hex_volumes(X).sum() == pytest.approx(6.0, rel=1e-12)
    X = read_structured(load_script("annulus_sector").build(
        tmp_path / "s.msh", n=(3, 5), r0=0.5, r1=3.0, theta0=0.3, theta1=2.0, rr=1.3), 2)
    dr = np.diff(np.hypot(*X[:, 0].T))
    np.testing.assert_allclose(dr[1:] / dr[:-1], 1.3, rtol=1e-7)
    ch = load_script("curved_channel").build(tmp_path / "c.msh", n=(6, 4), Lx=3.0, H=0.5,
                                            A=0.1, phase=1.0, bump=0.5)
    X = read_structured(ch, 2)
    np.testing.assert_allclose(periodic_translation(X, 0), [3.0, 0.0], atol=1e-14)
    assert quad_areas(X).sum() == pytest.approx(1.5, rel=1e-12)


def test_script_command_line(tmp_path):
    out = tmp_path / "r.msh"
    load_script("graded_rectangle").main(["--out", str(out), "--n", "3", "2", "--x", "1", "4"])
    X = read_structured(out, 2)
    assert X.shape == (4, 3, 2)
    assert quad_areas(X).sum() == pytest.approx(6.0, rel=1e-12)


# -- reader errors and behaviour ----------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="file not found: .*nothere.msh"):
        read_structured(tmp_path / "nothere.msh", 2)


def test_unsupported_and_unreadable(tmp_path):
    (tmp_path / "m.vtk").write_text("x")
    with pytest.raises(MeshError, match="unsupported mesh file type '.vtk'"):
        read_structured(tmp_path / "m.vtk", 2)
    (tmp_path / "junk.msh").write_text("this is\nnot a mesh\n")
    with pytest.raises(MeshError, match="not a gmsh mesh file"):
        read_structured(tmp_path / "junk.msh", 2)
    text = (MESHES / "graded_rectangle_16x8.msh").read_text()
    (tmp_path / "cut.msh").write_text(text[: len(text) // 2])
    with pytest.raises(MeshError, match="gmsh cannot read cut.msh: "):
        read_structured(tmp_path / "cut.msh", 2)
    (tmp_path / "junk.geo").write_text("this is\nnot a geo script\n")
    with pytest.raises(MeshError, match="gmsh cannot read junk.geo: .*syntax error"):
        read_structured(tmp_path / "junk.geo", 2)


def test_triangle_mesh():
    with pytest.raises(MeshError, match="contains triangle elements; flipfem needs "
                                        "quadrilateral"):
        read_structured(MESHES / "bad_triangles.msh", 2)


def test_missing_face_group(tmp_path):
    text = (MESHES / "graded_rectangle_16x8.msh").read_text()
    assert text.count('"xmax"') == 1
    (tmp_path / "m.msh").write_text(text.replace('"xmax"', '"right"'))
    with pytest.raises(MeshError, match=r"missing physical group 'xmax' \(dim 1\): tag the "
                                        r"boundary faces xmin, xmax, ymin, ymax$"):
        read_structured(tmp_path / "m.msh", 2)


def test_wrong_dimension():
    with pytest.raises(MeshError, match="mesh is 3D .*hexahedron.* but the scene is 2D"):
        read_structured(MESHES / "graded_box_8x4x4.msh", 2)
    with pytest.raises(MeshError, match="mesh is 2D but the scene is 3D"):
        read_structured(MESHES / "graded_rectangle_16x8.msh", 3)


def test_geo_script(tmp_path):
    geo = tmp_path / "r.geo"
    geo.write_text("""
Point(1) = {0, 0, 0}; Point(2) = {3, 0, 0}; Point(3) = {3, 1, 0}; Point(4) = {0, 1, 0};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};
Transfinite Curve{1, 3} = 7; Transfinite Curve{2, 4} = 4;
Transfinite Surface{1}; Recombine Surface{1};
Physical Curve("xmin") = {4}; Physical Curve("xmax") = {2};
Physical Curve("ymin") = {1}; Physical Curve("ymax") = {3};
Physical Surface("domain") = {1};
""")
    # a .geo syntax error first: gmsh 4.8's parser is left stale if the error throws
    (tmp_path / "junk.geo").write_text("this is\nnot a geo script\n")
    with pytest.raises(MeshError, match="syntax error"):
        read_structured(tmp_path / "junk.geo", 2)
    X = read_structured(geo, 2)
    assert X.shape == (7, 4, 2)
    assert quad_areas(X).sum() == pytest.approx(3.0, rel=1e-12)
    with pytest.raises(MeshError, match="mesh is 2D but the scene is 3D"):
        read_structured(geo, 3)


def test_silent_and_keeps_caller_gmsh_session(capfd):
    import gmsh

    X0 = read_structured(MESHES / "graded_rectangle_16x8.msh", 2)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("mine")
        gmsh.model.geo.addPoint(1.0, 2.0, 3.0)
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("General.Terminal", 1)
        X = read_structured(MESHES / "graded_rectangle_16x8.msh", 2)
        np.testing.assert_array_equal(X, X0)
        # still initialised, same current model with its entity, option restored
        assert gmsh.model.getCurrent() == "mine"
        assert gmsh.model.getEntities() == [(0, 1)]
        assert gmsh.option.getNumber("General.Terminal") == 1
        gmsh.option.setNumber("General.Terminal", 0)
    finally:
        gmsh.finalize()
    capfd.readouterr()
