"""Telling the user when numba compiles: the first run on a machine compiles the kernels
(about a minute on one idle core, much longer on a loaded one) and caches them next to the
sources (``flipfem/__pycache__``); later runs load them in a fraction of a second.

:class:`CompileWatch` listens to numba's ``numba:compile`` events, which numba broadcasts only
when it really compiles (a kernel loaded from the cache broadcasts none), so a warm run prints
nothing.
"""

from __future__ import annotations

import sys
import time

from numba.core import event


class CompileWatch(event.Listener):
    """Announce the first compilation and add up the time spent compiling.

    Args:
        say: prints one line (called on every rank; pass a rank-0 printer), or None for silence.
        stream: where the announcement goes (default stderr, so that stdout stays parseable).

    Attributes:
        seconds: wall time spent in outermost compilations so far.
        kernels: number of outermost compilations.
    """

    def __init__(self, say=None):
        self.say = say
        self.seconds = 0.0
        self.kernels = 0
        self._depth = 0
        self._start = 0.0
        self._announced = False
        self._reported = False

    def on_start(self, ev) -> None:
        if self._depth == 0:
            self._start = time.perf_counter()
            if not self._announced and self.say is not None:
                self.say("flipfem: compiling the numba kernels (first run only: they are cached "
                         "for later runs; `make setup` does it once) ...", end="")
            self._announced = True
        self._depth += 1

    def on_end(self, ev) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._start
            self.kernels += 1

    def report(self) -> None:
        """Finish the announcement line with the time compiling took (once; only if there was
        an announcement)."""
        if self._announced and not self._reported and self.say is not None:
            self.say(f" done: {self.kernels} kernels in {self.seconds:.0f} s")
            self._reported = True

    def __enter__(self):
        event.register("numba:compile", self)
        return self

    def __exit__(self, *exc):
        event.unregister("numba:compile", self)
        self.report()


def rank0_printer(comm=None, stream=None):
    """A ``say(text, end="\\n")`` that prints on rank 0 only, flushed."""
    from mpi4py import MPI

    rank = (comm or MPI.COMM_WORLD).rank

    def say(text: str, end: str = "\n") -> None:
        if rank == 0:
            print(text, end=end, file=stream or sys.stderr, flush=True)

    return say
