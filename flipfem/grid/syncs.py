"""Counting the synchronisations flipfem asks for (opt-in, for benchmarks and tests).

A synchronisation is a call, made from Python, that makes ranks wait for each other:

* ``halo``: a DOLFINx halo exchange (``scatter_forward`` / ``scatter_reverse`` of a
  ``la.Vector``, ghost values between neighbouring ranks);
* ``reduction``: a global collective of mpi4py (``allreduce``, ``Allreduce``, ``allgather``,
  ``bcast``, ``Barrier``, ...) or a petsc4py vector reduction called from flipfem
  (``Vec.norm``, ``Vec.dot``, ...);
* ``alltoall``: an all-to-all exchange (``alltoall``, ``Alltoallv``: particle migration);
* ``petsc_mult``: a PETSc matrix product called from flipfem (``Mat.mult``: PETSc's own halo
  exchange of the operand, e.g. the mass matrix in the residual).

What PETSc does inside SNES / KSP / MatMFFD (the Krylov method's dot products and norms, the
finite-difference step's norms) is not a Python call and is not counted: these counts are the
synchronisations beyond PETSc's own. ``residuals`` counts the evaluations of
:meth:`flipfem.grid.solver.LagrangianStep.residual` so that figures per residual can be formed.

The counter is a profile hook (:func:`sys.setprofile`) on the calling thread, active only
inside :func:`count`; it slows Python calls down while it runs, so time nothing inside it.
Collectives are counted on any communicator, serial runs included (where DOLFINx's scatters
of an empty halo are skipped by flipfem).

Example::

    with syncs.count() as c:
        sim.advance()
    c.per("residuals")   # {"halo": ..., "reduction": ..., ...} per residual evaluation
"""

from __future__ import annotations

import sys
from collections import Counter
from contextlib import contextmanager

#: callable name -> category
CATEGORIES = {
    **{f"Intracomm.{n}": "reduction" for n in (
        "allreduce", "Allreduce", "reduce", "Reduce", "allgather", "Allgather", "Allgatherv",
        "gather", "Gather", "Gatherv", "bcast", "Bcast", "scatter", "Scatter", "Barrier",
        "barrier", "Iallreduce", "Scan", "Exscan", "scan", "exscan")},
    **{f"Intracomm.{n}": "alltoall" for n in ("alltoall", "Alltoall", "Alltoallv",
                                               "Alltoallw")},
    **{f"Vec.{n}": "reduction" for n in ("norm", "dot", "tDot", "mDot", "sum", "max", "min",
                                          "normBegin", "dotBegin")},
    "Mat.mult": "petsc_mult",
    "Mat.multTranspose": "petsc_mult",
}


CATEGORY_NAMES = ("halo", "reduction", "alltoall", "petsc_mult")


class Counts(Counter):
    """Counts by category (``halo``, ``reduction``, ``alltoall``, ``petsc_mult``; the same
    prefixed ``residual_`` for the calls made inside residual evaluations) and the number of
    ``residuals``; in :attr:`calls`, by callable name (``"residual: "`` prefixed inside)."""

    def __init__(self):
        super().__init__()
        self.calls = Counter()

    def per(self, what: str = "residuals", inside: bool = True) -> dict[str, float]:
        """Every category divided by the count ``what``: with ``inside`` only the calls made
        inside residual evaluations (e.g. per residual), else all calls of the block."""
        n = self[what]
        pre = "residual_" if inside else ""
        return {k: (self[pre + k] / n if n else float("nan")) for k in CATEGORY_NAMES}


def _category(fn) -> str | None:
    name = getattr(fn, "__qualname__", "")
    cat = CATEGORIES.get(name)
    if cat is not None:
        return cat
    base = getattr(fn, "__name__", "")
    if base in ("scatter_forward", "scatter_reverse"):
        return "halo"
    return None


@contextmanager
def count():
    """Count the synchronisations called from Python on this thread inside the block (see
    the module docstring); yields a :class:`Counts` filled as the block runs."""
    from flipfem.grid.solver import LagrangianStep

    counts = Counts()
    residual_code = LagrangianStep.residual.__code__
    previous = sys.getprofile()

    depth = [0]  # > 0 inside a residual evaluation

    def hook(frame, event, arg):
        if event == "c_call":
            cat = _category(arg)
            if cat is not None:
                counts[cat] += 1
                name = getattr(arg, "__qualname__", "?")
                counts.calls[name] += 1
                if depth[0]:
                    counts["residual_" + cat] += 1
                    counts.calls["residual: " + name] += 1
        elif frame.f_code is residual_code:
            if event == "call":
                counts["residuals"] += 1
                depth[0] += 1
            elif event == "return":
                depth[0] -= 1

    sys.setprofile(hook)
    try:
        yield counts
    finally:
        sys.setprofile(previous)
