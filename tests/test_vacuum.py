"""Gas next to vacuum (``solver.vacuum_mass``): vertices without particles, and the light
vertices at the edge of a gas, do not stop the run.

The case: Sod's tube with one state on both sides (rho 1, p 1, gamma 1.4) and the particles
of the right half removed, so the gas expands into vacuum. Exact (a centred rarefaction whose
tail is the vacuum front): for -c0 < x / t < 2 c0 / (gamma - 1),
u = 2 (c0 + x / t) / (gamma + 1), c = c0 - (gamma - 1) u / 2, rho = (c / c0)^(2 / (gamma - 1)).
"""

import numpy as np
import pytest

from flipfem import scene as scn
from flipfem.run import simulation

GAMMA = 1.4
T_END = 0.05


def expansion(n: int, overrides=()):
    """The run at n x 2 cells to T_END; (sim, bin centres, particle velocity binned (100 bins,
    whatever n), exact density, exact velocity, E(0))."""
    sc = scn.load("sod", [f"mesh.cells=[{n}, 2]", "initial.density_right=1.0",
                          "initial.pressure_right=1.0", f"mesh.size=[1.0, {2.0 / n!r}]",
                          f"time.end={T_END!r}", *overrides])
    sim = simulation.Simulation(sc)
    st = sim.store
    st.keep(st.x[:, 0] < 0.5)
    e0 = sim.totals()["total"]
    while sim.t < T_END - 1e-12:
        sim.advance(T_END - sim.t)
    x = st.x[:, 0]
    edges = np.linspace(0.0, 1.0, 101)
    m, _ = np.histogram(x, edges, weights=st.mass)
    mu, _ = np.histogram(x, edges, weights=st.mass * st.velocity[:, 0])
    xc = 0.5 * (edges[1:] + edges[:-1])
    c0 = np.sqrt(GAMMA)
    s = (xc - 0.5) / T_END
    u = np.clip(2.0 / (GAMMA + 1.0) * (c0 + s), 0.0, None)
    c = c0 - 0.5 * (GAMMA - 1.0) * u
    rho = np.where(s < -c0, 1.0, (np.maximum(c, 0.0) / c0) ** (2.0 / (GAMMA - 1.0)))
    return sim, xc, mu / np.where(m > 0, m, np.inf), rho, np.where(s < -c0, 0.0, u), e0


def test_gas_expands_into_vacuum_at_the_exact_speeds():
    """100 x 2 cells, solver.vacuum_mass = 0.25. Measured (2026-12-25), the particles'
    velocity against the exact fan's (max 1.57) in 100 bins where the exact density is above
    0.2, at 100 / 200 / 400 cells: largest error 0.150 / 0.034 / 0.065, mean 0.011 / 0.0044 /
    0.0037; the gas's front 0.586 / 0.587 / 0.596 (the exact density falls below one
    particle's share, 1/16 of a bin, at 0.585; the vacuum front itself, where it reaches 0,
    is at 0.796); energy -0.69 / -0.53 / -0.39 %: the lifted mass takes a share of the work
    at the front. Bounds at 100: error 0.25, mean 0.02, front in [0.56, 0.62], energy within
    1.5 %, no particle ahead of the exact front, every particle's energy positive."""
    sim, _, u, rho, uex, e0 = expansion(100, ["solver.vacuum_mass=0.25"])
    st = sim.store
    fan = rho > 0.2
    err = np.abs(u[fan] - uex[fan])
    front = st.x[:, 0].max()
    drift = sim.totals()["total"] / e0 - 1.0
    print(f"velocity error {err.max():.3f}, mean {err.mean():.4f} (max {uex[fan].max():.2f}), "
          f"front {front:.4f}, energy {drift:+.2e}, min e {st.energy.min():.3g}")
    assert err.max() < 0.25
    assert err.mean() < 0.02
    assert 0.56 < front < 0.62
    assert front < 0.5 + 2.0 * np.sqrt(GAMMA) / (GAMMA - 1.0) * T_END
    assert abs(drift) < 1.5e-2
    assert st.energy.min() > 0.0


@pytest.mark.filterwarnings("ignore::RuntimeWarning")   # the vertex's 1 / mass
def test_without_the_vacuum_mass_the_expansion_fails():
    with pytest.raises(simulation.SolverFailure):
        expansion(100)
