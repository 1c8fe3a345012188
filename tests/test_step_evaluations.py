"""What a step evaluates: no residual evaluated twice at one iterate, and the compiled
gradient map F^{-T}.

The SNES's last residual evaluation before it asks for the Jacobian, and before it returns,
is at the iterate it hands on; the preconditioner's update and the step's final state reuse
that evaluation (:meth:`flipfem.grid.solver.LagrangianStep._evaluated_at`) instead of making
it again. These tests check that nothing is evaluated twice in a row at the same velocity and
that the step is the same bit for bit as with every evaluation made."""

import itertools

import numpy as np
import pytest
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.geometry import mesh
from flipfem.grid import solver
from flipfem.grid.physics.magnetic import Magnetic, _inverse_transposed_deformation
from flipfem.run import simulation


@pytest.mark.parametrize("d", [2, 3])
def test_the_gradient_map_is_the_inverse_transposed_deformation(d):
    """The kernel's F^{-T} against numpy's inverse of I + (1 / V) sum_v dx_v (x) A_v, on
    random cells with displacements of 0.1 of the gradients' scale (measured 5e-16 / 1e-14
    relative). Bound: 1e-12."""
    rng = np.random.default_rng(3)
    n, nv = 500, 2**d
    dx = 0.1 * rng.standard_normal((n, nv, d))
    a0 = rng.standard_normal((n, nv, d))
    v0 = 1.0 + rng.random(n)
    F = np.eye(d)[None] + np.einsum("cvi,cvj->cij", dx, a0) / v0[:, None, None]
    ref = np.linalg.inv(F).transpose(0, 2, 1)
    out = np.empty((n, d, d))
    _inverse_transposed_deformation(dx, a0, v0, out)
    assert np.abs(out - ref).max() <= 1e-12 * np.abs(ref).max()
    mag = Magnetic.__new__(Magnetic)
    mag.a0, mag.v0, mag.d = a0, v0, d
    assert np.allclose(np.linalg.inv(mag.deformation(dx)).transpose(0, 2, 1), out,
                       rtol=0, atol=1e-12 * np.abs(ref).max())


def _steps(name, overrides, reuse: bool, monkeypatch, lm, steps=3):
    """The results of ``steps`` steps of the scene on the mesh ``lm`` (one mesh for both
    runs: two meshes of one scene may be partitioned differently, and the sums' order with
    them), and the sequence of evaluated velocities (as hashes of their bytes on all
    ranks)."""
    if not reuse:
        monkeypatch.setattr(solver.LagrangianStep, "_evaluated_at", lambda self, u: None)
    evaluated = []
    residual = solver.LagrangianStep.residual

    def counting(self, u):
        # the global velocity's identity (an evaluation is collective): one rank's part can
        # repeat where the whole does not (a Krylov direction that is zero there)
        local = hash(np.ascontiguousarray(u, dtype=np.float64).tobytes())
        evaluated.append(hash(tuple(self.comm.allgather(local))))
        return residual(self, u)

    monkeypatch.setattr(solver.LagrangianStep, "residual", counting)
    sim = simulation.Simulation(scn.load(name, overrides), lm=lm)
    out = []
    for _ in range(steps):
        info = sim.advance()
        out.append((info["snes_iterations"], sim.store.velocity.copy(),
                    sim.store.energy.copy()))
    sim.destroy()
    monkeypatch.undo()
    return out, evaluated


@pytest.mark.mpi
@pytest.mark.parametrize("name, extra", [
    ("default", ["mesh.periodic=[true, true]"]), ("default", []),
    ("confined_eddy", ["mesh.cells=[16, 16]"])], ids=["periodic", "walls_y", "walls"])
def test_no_residual_is_evaluated_twice_at_one_iterate(name, extra, monkeypatch):
    """The default scene (MHD KH 24 x 48) periodic and with its walls in y, and the
    confined eddy (walls all round), 3 steps. Along a wall-free direction the momentum
    restoration evaluates R at the solution and shifts it (the final state is then
    evaluated at the shifted velocity); with walls all round the final state is the
    solution's. No two successive evaluations at the same velocity; with the reuse one
    evaluation fewer per Newton iteration, and one per step, than without it; the
    particles' velocities and energies the same bit for bit."""
    lm = mesh.from_scene(scn.load(name, extra), MPI.COMM_WORLD)
    kept, ev_kept = _steps(name, extra, True, monkeypatch, lm)
    every, ev_every = _steps(name, extra, False, monkeypatch, lm)
    assert all(a != b for a, b in itertools.pairwise(ev_kept))
    assert any(a == b for a, b in itertools.pairwise(ev_every))     # the test can fail
    newton = sum(k[0] for k in kept)
    saved = newton + len(kept)
    assert len(ev_every) - len(ev_kept) == saved, (len(ev_every), len(ev_kept), newton)
    for (n1, u1, e1), (n2, u2, e2) in zip(kept, every, strict=True):
        assert n1 == n2
        assert np.array_equal(u1, u2) and np.array_equal(e1, e2)
