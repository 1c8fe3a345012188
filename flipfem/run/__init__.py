"""The run layer, above the scene (:mod:`flipfem.scene`): one step of the FLIP cycle and the
runs made of them.

:mod:`~flipfem.run.flip` (the FLIP cycle: P2G, the grid step, G2P of the changes, move and
relocate), :mod:`~flipfem.run.simulation` (the driver: set-up, the step loop with retries,
restart, the end of a run), :mod:`~flipfem.run.diagnostics` (the diagnostics' columns and
growth fits), :mod:`~flipfem.run.io` (the run folder: writing it, and reading it back),
:mod:`~flipfem.run.checkpoint`, :mod:`~flipfem.run.plot` (pictures), and the analyses that
record during a run: :mod:`~flipfem.run.waves` (linear-wave measurements) and
:mod:`~flipfem.run.latitude` with :mod:`~flipfem.run.latitude_plots` (the magnetopause
scene's latitude bands; here rather than in :mod:`flipfem.problems` because they use the
diagnostics and pictures of this layer).
"""

#: the modules of the public API (docs/api.md); the others are the layer's own
__all__ = ["io", "plot", "simulation"]
