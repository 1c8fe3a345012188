"""Physics terms of the implicit Lagrangian grid step, one module per term.

A term contributes vertex forces to the residual R(u) = M (u - u^n) - dt F(u^theta) — from
cells (``cell_force``, assembled over the owned cells, then reverse-scattered and periodically
folded) or directly at vertices (``nodal_force``, added to the assembled owned forces) — and
(optionally) a diagonal block to the preconditioner; it may also update cell quantities over
the step (the pressure term updates the internal energy). The solver is generic: it builds the
terms that the scene lists (``physics.terms``) from :data:`TERMS`, and runs only those.

What the solver evaluates in every Krylov iteration is the compiled residual of
:mod:`flipfem.grid.physics.fused`: the cell work of the pressure, magnetic and hourglass terms in
one numba pass over the cells (the same equations as their ``cell_force`` methods, to
round-off). The terms' methods stay the generic path (:mod:`flipfem.grid.physics.reference`), which
a step with a term the fused path does not know runs instead, and the reference the compiled
residual is tested against (tests/test_residual.py).
"""

from flipfem.grid.physics.gravity import Gravity
from flipfem.grid.physics.magnetic import Magnetic
from flipfem.grid.physics.pressure import Pressure
from flipfem.grid.physics.resistive import Resistive

#: scene term name -> class
TERMS = {"hydro": Pressure, "gravity": Gravity, "magnetic": Magnetic, "resistive": Resistive}

__all__ = ["TERMS", "Gravity", "Magnetic", "Pressure", "Resistive"]
