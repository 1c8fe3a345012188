"""Physics terms of the implicit Lagrangian grid step, one module per term.

A term contributes vertex forces to the residual R(u) = M (u - u^n) - dt F(u^theta) — from
cells (``cell_force``, assembled over the owned cells, then reverse-scattered and periodically
folded) or directly at vertices (``nodal_force``, added to the assembled owned forces) — and
(optionally) a diagonal block to the preconditioner; it may also update cell quantities over
the step (the pressure term updates the internal energy). The solver is generic: it builds the
terms that the scene lists (``physics.terms``) from :data:`TERMS`, and runs only those.
"""

from flipfem.physics.gravity import Gravity
from flipfem.physics.magnetic import Magnetic
from flipfem.physics.pressure import Pressure
from flipfem.physics.resistive import Resistive

#: scene term name -> class
TERMS = {"hydro": Pressure, "gravity": Gravity, "magnetic": Magnetic, "resistive": Resistive}

__all__ = ["TERMS", "Gravity", "Magnetic", "Pressure", "Resistive"]
