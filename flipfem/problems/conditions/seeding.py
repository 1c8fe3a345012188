"""Seeding a condition's state onto particles."""

from __future__ import annotations

import numpy as np

from flipfem.particles.store import ParticleStore, place, seeded_ids
from flipfem.problems.conditions.base import context, get


def seed(lm, scene) -> ParticleStore:
    """Seed particles in every owned cell from the scene's initial condition.

    Masses m_p = rho(x_p) V_p with V_p = |J(xi_p)| / N_c (the natural-coordinate midpoint rule
    of the cell integral of rho), so the particles' total mass in a cell is the cell integral of
    the initial density to the rule's accuracy, exact for uniform density. Velocity and specific
    internal energy e = p / ((gamma - 1) rho) are the initial fields at x_p; magnetic scenes
    give each particle the moment mu_p = B(x_p) V_p. The particles of logical cell g get the
    ids g * N_c + k (:func:`flipfem.particles.store.seeded_ids`), the same on any number of
    ranks.
    """
    pc = scene.particles
    cells, xi, x, volume = place(lm, pc.per_cell, pc.seeding, pc.seed)
    nper = int(np.prod(pc.per_cell))
    state = get(scene.initial.kind).state(scene.initial.params, x, context(scene, lm))
    rho = state["density"]
    energy = state["pressure"] / ((scene.physics.gamma - 1.0) * rho)
    extra = {}
    if scene.solver.density == "particle_volume":
        extra["volume"] = np.ascontiguousarray(volume)
    if scene.has("magnetic"):
        # magnetic moment mu_p = B(x_p) V_p (the projection makes the grid field solenoidal)
        B = state.get("magnetic_field", np.zeros_like(x))
        extra["moment"] = np.ascontiguousarray(B * volume[:, None])
    return ParticleStore(x=x, cell=cells, xi=xi, mass=rho * volume,
                         velocity=np.ascontiguousarray(state["velocity"], dtype=np.float64),
                         energy=energy, id=seeded_ids(lm, nper), extra=extra,
                         next_id=lm.num_cells_global * nper)
