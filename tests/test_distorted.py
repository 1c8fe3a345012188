"""Hexahedra "of arbitrary size and shape": the scene's sine distortion (mesh.distortion),
free-stream preservation, the hourglass viscosity's null space and the Kelvin-Helmholtz growth
on distorted cells."""

from types import SimpleNamespace

import numpy as np
import pytest
from dolfinx import fem, la
from mpi4py import MPI

from flipfem import diagnostics, mesh, operators, simulation
from flipfem import scene as scn
from flipfem.options import SceneError
from flipfem.physics.hourglass import Hourglass

KH_DISTORTION = "mesh.distortion=0.45"   # KH 16 x 32: 8.5 degrees of maximum skew


@pytest.mark.parametrize("name, over", [
    ("kelvin_helmholtz", []),
    ("ringing", ["mesh.cells=[6, 5, 4]", "mesh.periodic=[true, false, true]",
                 "particles.per_cell=[2, 2, 2]"])])
def test_distortion_moves_interior_vertices_only(name, over):
    """Faces stay where the box put them (so walls stay flat and periodic faces match), the
    interior moves, no cell tangles, and a tangling amplitude is a scene error."""
    box = mesh.vertices_from_scene(scn.load(name, over))
    X = mesh.vertices_from_scene(scn.load(name, [*over, "mesh.distortion=0.4"]))
    d = X.shape[-1]
    inner = tuple(slice(1, -1) for _ in range(d))
    moved = np.linalg.norm(X - box, axis=-1)
    assert moved[inner].max() > 0.1 * np.abs(np.diff(box[..., 0], axis=0)).min()
    face = np.ones(moved.shape, bool)
    face[inner] = False
    assert moved[face].max() == 0.0
    assert np.all(mesh.corner_jacobians(X) > 0.0)
    assert 3.0 < mesh.max_skew_degrees(X) < 45.0   # measured 7.4 (KH), 32.6 (3D)
    assert mesh.max_skew_degrees(box) < 1e-12
    with pytest.raises(SceneError, match="tangles"):
        scn.load(name, [*over, "mesh.distortion=5"])


@pytest.mark.parametrize("d", [2, 3])
def test_hourglass_force_vanishes_for_linear_motion_of_a_distorted_mesh(d):
    """At rest, in uniform motion and in any linear flow a + B x (rotation, strain) a distorted
    mesh feels no hourglass force (|F| <= 1e-13 of the force of an hourglass pattern of the same
    amplitude, which is the contrast)."""
    cells = (8, 6, 4)[:d]
    X = mesh.distort(mesh.box_vertices(cells, (1.0,) * d), 0.4, (1.0,) * d, cells,
                     periodic=(True,) + (False,) * (d - 1))
    lm = mesh.build(X, periodic=(True,) + (False,) * (d - 1), comm=MPI.COMM_SELF)
    x0 = lm.vertex_coords[lm.cell_vertices]
    V0, A0 = operators.volume_gradients(x0)
    n = lm.num_owned
    grid = SimpleNamespace(x0=x0, volume0=V0, a0=A0, cell_mass=V0,
                           cell_energy=np.ones(n), magnetic_field=None)
    hg = Hourglass(SimpleNamespace(physics=SimpleNamespace(gamma=5.0 / 3.0)), lm, 3.0)
    hg.begin(grid)
    xv = lm.vertex_coords[lm.dof_logical]
    rng = np.random.default_rng(4)

    def force(u):
        f = fem.Function(lm.vector_space("Q1"))
        fa = f.x.array.reshape(-1, d)
        fa[:] = 0.0
        hg.cell_force(SimpleNamespace(utheta=u, dt=0.01), 0.5, fa)
        f.x.scatter_reverse(la.ScatterMode.add)
        return fa.copy()

    ijk = np.stack(np.unravel_index(lm.dof_logical, tuple(c + 1 for c in cells)), axis=-1)
    pattern = np.where(ijk.sum(axis=1) % 2 == 0, 1.0, -1.0)[:, None] * np.ones(d)
    scale = np.abs(force(pattern)).max()
    assert scale > 1e-3
    a = rng.standard_normal(d)
    B = rng.standard_normal((d, d))
    for u in (np.zeros_like(xv), np.broadcast_to(a, xv.shape).copy(), a + xv @ B.T):
        if u is not xv and np.abs(u).max() > 0:
            u = u / np.abs(u).max()
        assert np.abs(force(u)).max() <= 1e-13 * scale


@pytest.mark.parametrize("over", [
    [],
    ["mesh.cells=[6, 6, 6]", "mesh.periodic=[true, true, true]", "particles.per_cell=[2, 2, 2]",
     "initial.elevation=20.0"]])
def test_free_stream_is_preserved_on_a_distorted_mesh(over):
    """A uniform flow at Mach 0.5, oblique to the mesh, on a sine-distorted periodic mesh stays
    uniform to round-off over 40 steps at CFL 1 (the defaults: particle-volume pressure,
    particle shifting, hourglass viscosity)."""
    sim = simulation.Simulation(scn.load("ringing", [
        *over, "initial.noise=0.0", "initial.mach=0.5", "mesh.distortion=0.4",
        "time.max_steps=40"]))
    u0 = sim.store.velocity.copy()
    speed = np.abs(u0).max()
    for _ in range(40):
        sim.advance()
    err = sim.comm.allreduce(float(np.abs(sim.store.velocity - u0).max()), op=MPI.MAX)
    sim.destroy()
    assert err <= 1e-12 * speed, err / speed


@pytest.mark.xfail(strict=True, reason="the cell density does not preserve a free stream on "
                   "a distorted mesh: measured 9.2e-3 of U at t = 0.5 (not converging)")
def test_free_stream_with_the_cell_density_on_a_distorted_mesh():
    """The same check with solver.density = "cell": a uniform flow along x (U = 1, Mach 0.5)
    on the distorted KH mesh, 25 steps. Fails: max |u - U| = 9.2e-3 U (7.8e-3 and 1.0e-2 at
    32x64 and 64x128 on the same map; 4.1e-3, 1.6e-3, 6.5e-4 on the graded box)."""
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", [
        KH_DISTORTION, "solver.density=cell", "initial.amplitude=0", "initial.shear_speed=0",
        "initial.boost=1"]))
    u0 = sim.store.velocity.copy()
    for _ in range(25):
        sim.advance()
    err = float(np.abs(sim.store.velocity - u0).max())
    sim.destroy()
    assert err <= 1e-12, err


def kh_history(overrides):
    sim = simulation.Simulation(scn.load("kelvin_helmholtz", overrides))
    k = np.array([2 * np.pi / sim.scene.mesh.size[0], 0.0])
    t, a = [sim.t], [diagnostics.mode_coefficient(sim.store, k, 1, sim.comm)]
    while sim.t < sim.scene.time.end * (1 - 1e-12):
        sim.advance()
        t.append(sim.t)
        a.append(diagnostics.mode_coefficient(sim.store, k, 1, sim.comm))
    sim.destroy()
    return np.array(t), np.array(a)


def kh_eigenvalue():
    from flipfem import eigenmode

    a = 0.05
    k = 2 * np.pi / 0.706611033196
    m = eigenmode.fastest(k, 0.5, lambda z: 1 + 0 * z, lambda z: 0.5 * np.tanh(z / a),
                          np.zeros_like, gamma=5 / 3, p_top=2.4, N=96, map_c=3.0)
    return m.sigma.real


def test_kelvin_helmholtz_growth_of_the_seeded_response_on_a_distorted_mesh():
    """KH 16 x 32, sine-distorted (mesh.distortion = 0.45, 8.5 degrees of skew at the layer):
    the shear flow is not a discrete equilibrium on non-affine cells (the Q1 interpolant of
    U(y) changes their volumes), and the sine's period along x is the seeded mode's, so an
    unseeded run grows a k-mode of its own (at t = 0.5 as large as the seeded run's). The
    response to the seed, a_seeded(t) - a_unseeded(t) (complex), grows at the eigenvalue:
    measured -1.37 % (order-2 hourglass filter; -2.37 % with one pass, -0.36 % with the plain
    square L1^2, -0.02 % without any hourglass viscosity; the box -0.33 %). Bound: the box
    test's 5 %."""
    t, a = kh_history([KH_DISTORTION])
    _, a0 = kh_history([KH_DISTORTION, "initial.amplitude=0"])
    fit = diagnostics.fit_growth(t, np.abs(a - a0), 0.25, 2.5)
    assert fit.residual < 0.01
    assert fit.rate == pytest.approx(kh_eigenvalue(), rel=0.05)


@pytest.mark.xfail(strict=True, reason="the shear layer's equilibrium error on non-affine "
                   "cells drives the seeded k-mode itself: measured +40.0 % (seed 1e-4)")
def test_kelvin_helmholtz_seeded_growth_on_a_distorted_mesh():
    """The user's view of the run above: the fit of |a_seeded| itself, with the box test's 5 %.
    Fails: measured +40.0 % (the unseeded run's own k-mode adds to the seed's)."""
    t, a = kh_history([KH_DISTORTION])
    fit = diagnostics.fit_growth(t, np.abs(a), 0.25, 2.5)
    assert fit.rate == pytest.approx(kh_eigenvalue(), rel=0.05)
