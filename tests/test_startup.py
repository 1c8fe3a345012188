"""The cheap paths of a run's fixed costs give what the expensive ones gave.

* versions.json's version of a module not loaded yet is read from its source
  (``io._stated_version``: gmsh's import loads libgmsh, 0.3-0.5 s): the same string as the
  module's ``__version__``;
* the layer eigenmode's vector by inverse iteration (``linmhd._inverse_iteration``) solves
  the eigenproblem to rounding, and a symmetric profile (two equal peaks of |v_z|) is
  normalised at the upper one, whatever rounding does;
* the initial moments' CG preconditioned by the Kronecker product of the mass matrix's
  marginals (``flip._LatticePreconditioner``) converges in one iteration on the seeded
  lattice of a box mesh (here graded 2D) to the moments of the Jacobi-preconditioned
  solve (measured: graded 2D 16 x 8, 1 iteration against 64 at 24 x 12, moments agree to
  1.5e-10 of their largest; the 3D field loop 32^3: 1 against 151, 4e-10); where a marginal
  has no Cholesky factor the solve is the Jacobi one.

Runtime: about 1-3 s.
"""

import importlib.util
import re

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.run import io, simulation
from flipfem.theory import eigenmode, linmhd


def test_stated_version_is_the_modules_version(tmp_path, monkeypatch):
    (tmp_path / "fake_direct.py").write_text('__version__ = "1.2.3"\n')
    (tmp_path / "fake_named.py").write_text('API_VERSION = "4.5.6"\n__version__ = API_VERSION\n')
    (tmp_path / "fake_none.py").write_text("from os import sep as __version__\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert io._stated_version("fake_direct") == "1.2.3"
    assert io._stated_version("fake_named") == "4.5.6"
    assert io._stated_version("fake_none") is None
    assert io._stated_version("no_such_module_here") is None
    # a module that does not say it in its source is imported for it
    assert io._version_of("fake_none") == __import__("os").sep
    if importlib.util.find_spec("gmsh") is not None:    # read, not imported (libgmsh)
        assert re.fullmatch(r"\d+(\.\d+)+", io._stated_version("gmsh"))


def test_inverse_iteration_gives_the_eigenvector():
    rng = np.random.default_rng(3)
    n = 60
    A = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    w = np.linalg.eigvals(A)
    sigma = w[np.argmax(w.real)]
    v = linmhd._inverse_iteration(A, sigma)
    assert np.linalg.norm(v) == pytest.approx(1.0)
    assert np.linalg.norm(A @ v - sigma * v) < 1e-10 * np.linalg.norm(A)


def test_symmetric_layer_mode_is_normalised_at_its_lower_peak():
    """The default scene's profile: |v_z| has equal peaks at -z0 and z0 of different phase;
    v_z = 1 (real) at the upper one."""
    k = 2 * np.pi / 0.706611033196
    m = eigenmode.fastest(k, 0.5, np.ones_like, lambda z: 0.5 * np.tanh(z / 0.05),
                          lambda z: np.full_like(z, 0.2), gamma=5 / 3, p_top=2.4, N=64,
                          map_c=3.0)
    assert m.sigma.real == pytest.approx(1.4377, abs=2e-3)
    s = np.linspace(-1, 1, 4001)        # eigenmode.fastest's points, in z
    z = m.L * np.sinh(m.map_c * s) / np.sinh(m.map_c)
    vz = m.field("vz", z)
    mag = np.abs(vz)
    peaks = np.flatnonzero(mag >= (1 - 1e-8) * mag.max())
    lower, upper = z[peaks].min(), z[peaks].max()
    assert lower < 0 < upper
    assert m.field("vz", np.array([upper]))[0] == pytest.approx(1.0, abs=1e-7)
    assert abs(m.field("vz", np.array([lower]))[0] - 1.0) > 1e-3


def test_lattice_preconditioned_moments_are_the_jacobi_moments():
    sets = ["mesh.cells=[16, 8]", 'mesh.grading=["geometric", "cluster"]',
            "mesh.grading_ratio=[2.0, 2.0]", "mesh.periodic=[true, false]",
            "initial.velocity=[2.0, 0.0]"]
    sim = simulation.Simulation(scn.load("field_loop", sets))
    start = dict(sim.moments_start)
    tr, st = sim.transfer, sim.store
    lattice = st.extra["moment"].copy()
    assert start["field_iterations"] <= 2 and start["deposit_error"] < 1e-12
    # the same solve, Jacobi-preconditioned from the same start
    jacobi = _jacobi_moments(sim)
    assert tr.field_iterations > 10

    assert np.abs(lattice - jacobi).max() < 1e-8 * np.abs(jacobi).max()
    sim.destroy()


def _jacobi_moments(sim):
    """The initial moments again, through field_increments without the lattice PC."""
    tr = sim.transfer
    original = type(tr).field_increments

    def jacobi(self, *a, lattice=False, **k):
        return original(self, *a, **k)

    type(tr).field_increments = jacobi
    try:
        sim._start_moments()
    finally:
        type(tr).field_increments = original
    return sim.store.extra["moment"].copy()




def test_a_singular_marginal_falls_back_to_jacobi(monkeypatch):
    """Where a marginal has no Cholesky factor the moments' solve is the Jacobi one."""
    import scipy.linalg

    def singular(*a, **k):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(scipy.linalg, "cho_factor", singular)
    sim = simulation.Simulation(scn.load("field_loop", ["mesh.cells=[16, 8]"]))
    assert sim.moments_start["field_iterations"] > 10
    assert sim.moments_start["deposit_error"] < 1e-9
    sim.destroy()
