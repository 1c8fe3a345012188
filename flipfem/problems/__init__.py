"""The problem layer, above :mod:`flipfem.field`: what a scene sets up. The initial
conditions, one module per family (:mod:`flipfem.problems.conditions`, a registry the scene's
``initial.kind`` names), the prescribed flows of the kinematic mode
(:mod:`~flipfem.problems.kinematic`) and the built-in scene files (``problems/scenes/``).

The scene-specific analysis of the magnetopause run (the latitude bands) lives in
:mod:`flipfem.run` instead: it records during the run through the diagnostics and plots.
"""

#: the registry of initial conditions, an extension point (its own __all__)
__all__ = ["conditions"]
