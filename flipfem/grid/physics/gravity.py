"""Uniform gravity: F_v = m_v g, with m_v = sum_p m_p S_v(x_p) the lumped vertex mass
(the row sums of the consistent mass matrix, so M g = m g: the force of a uniform field)."""

from __future__ import annotations

import numpy as np


class Gravity:
    """The ``gravity`` term."""

    name = "gravity"

    def __init__(self, scene, lm):
        self.g = np.asarray(scene.physics.gravity, dtype=np.float64)

    def begin(self, grid) -> None:
        self.f = grid.lumped_mass[:, None] * self.g[None, :]

    def nodal_force(self, out: np.ndarray) -> None:
        """Add m_v g to the assembled (owned) vertex forces ``out`` (n_owned, d)."""
        out += self.f[: out.shape[0]]

    def pc_blocks(self, a0, dt, theta, out) -> None:
        """Gravity does not depend on u: no preconditioner block."""
