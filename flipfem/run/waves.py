"""Linear MHD waves: the standard boxes and the phase-speed / damping measurement.

The ``alfven_wave``, ``fast_wave`` and ``slow_wave`` initial conditions
(:func:`flipfem.problems.conditions.linear_wave`) seed one exact eigenmode of ideal MHD,
u = A r_u cos(k.x - omega t). The measured quantity is the projected Fourier coefficient of the
velocity along the eigenvector (:func:`flipfem.run.diagnostics.wave_coefficient`),

    a(t) = sum_p m_p (u_p . r_u) exp(-i k . x_p) / sum_p m_p  ~  (A/2) exp((rate - i omega) t),

whose unwrapped phase and log-modulus are fitted by least squares over the whole run
(:func:`flipfem.run.diagnostics.fit_phase`): the phase speed omega/|k| and the damping per period
1 - exp(rate T), T = 2 pi / |omega|; never a maximum of a field.

Boxes (:func:`box`), each holding one wavelength along k, triply/doubly periodic:

* ``"2d"``: 2 x 1, 2n x n cells, k = 2 pi (1/2, 1) (63.43 degrees to x), wavelength
  2/sqrt 5: 0.894 n cells per wavelength (fast and slow waves; B in the plane);
* ``"2.5d"``: the same in x-y, one cell (thickness 1/n) in z, k = 2 pi (1/2, 1, 0): the Alfven
  wave with its out-of-plane u and B;
* ``"3d"``: 3 x 1.5 x 1.5 (Athena++'s box), 2n x n x n cells, k = 2 pi (1/3, 2/3, 2/3),
  truly oblique, wavelength 1: n/1.5 cells per wavelength.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from flipfem.problems import conditions
from flipfem.run import diagnostics

GEOMETRIES = ("2d", "2.5d", "3d")


def box(kind: str, n: int, geometry: str, steps_per_period: int) -> list[str]:
    """Scene overrides (``--set`` strings) of the ``<kind>_wave`` scene for a box of
    resolution ``n`` and a time step of T / ``steps_per_period``, one period."""
    if geometry == "2d":
        cells, size, modes, perp2 = [2 * n, n], [2.0, 1.0], [1, 1], 0.0
    elif geometry == "2.5d":
        cells, size, modes, perp2 = [2 * n, n, 1], [2.0, 1.0, 1.0 / n], [1, 1, 0], 0.5
    elif geometry == "3d":
        cells, size, modes, perp2 = [2 * n, n, n], [3.0, 1.5, 1.5], [1, 1, 1], 0.5
    else:
        raise ValueError(f"geometry {geometry!r} not one of {GEOMETRIES}")
    d = len(cells)
    lam = 1.0 / np.linalg.norm(np.asarray(modes) / np.asarray(size))
    B = np.array([1.0, np.sqrt(2.0), perp2])[:3 if d == 3 else 2]
    c = conditions.wave_speeds(1.0, 0.6, B, 5.0 / 3.0)[kind]
    T = lam / c
    per = [2, 2, 1] if geometry == "2.5d" else [2] * d   # 2.5D: nothing varies along z
    return [f"mesh.cells={cells}", f"mesh.size={size}",
            f"mesh.periodic={[True] * d}".lower(), f"initial.modes={modes}",
            f"initial.field_perp2={perp2}", f"particles.per_cell={per}",
            f"time.dt={T / steps_per_period!r}", f"time.end={T!r}"]


@dataclass(frozen=True)
class WaveMeasurement:
    """What one wave run measured (see the module docstring)."""

    kind: str
    speed_exact: float          # signed phase speed of the eigenmode
    speed: float                # measured: omega_fit / |k| (signed like speed_exact)
    loss_per_period: float      # 1 - exp(rate T): relative amplitude lost per period
    mode_error: float           # |a(t_end)/a(0) - exp(-i omega t_end)|: phase and amplitude
    phase_residual: float       # rms deviation of arg a from the fitted line (radians)
    cells_per_wavelength: float
    steps: int
    seconds: float
    times: np.ndarray
    coefficients: np.ndarray

    @property
    def speed_error(self) -> float:
        """Relative phase-speed error omega_fit / omega - 1."""
        return self.speed / self.speed_exact - 1.0

    def amplitude_at(self, times) -> np.ndarray:
        """|a(t)| / |a(0)| at the recorded steps nearest to ``times`` (e.g. whole periods:
        sampled there, a counter-propagating part of the wave shows as a slow beat)."""
        a = np.abs(self.coefficients)
        idx = [int(np.argmin(np.abs(self.times - t))) for t in np.atleast_1d(times)]
        return a[idx] / a[0]


def measure(sim, kind: str, t_end: float | None = None) -> WaveMeasurement:
    """Advance ``sim`` (a :class:`flipfem.run.simulation.Simulation` of a ``*_wave`` scene) to
    ``t_end`` (default the scene's end time), recording a(t) every step (collective)."""
    sc = sim.scene
    w = conditions.linear_wave(kind, sc.initial.params, conditions.context(sc, sim.lm))
    t_end = sc.time.end if t_end is None else t_end
    times = [sim.t]
    coef = [diagnostics.wave_coefficient(sim.store, w.k, w.du, sim.comm)]
    t0 = time.perf_counter()
    while sim.t < t_end * (1 - 1e-12):
        sim.advance(dt_max=t_end - sim.t)
        times.append(sim.t)
        coef.append(diagnostics.wave_coefficient(sim.store, w.k, w.du, sim.comm))
    seconds = time.perf_counter() - t0
    t, a = np.array(times), np.array(coef)
    fit = diagnostics.fit_phase(t, a)
    knorm = float(np.linalg.norm(w.k))
    h = sim.comm.allreduce(float(sim.h.min()) if sim.h.size else np.inf, op=MPI.MIN)
    return WaveMeasurement(
        kind=kind, speed_exact=w.speed, speed=fit.omega / knorm,
        loss_per_period=float(1.0 - np.exp(fit.rate * w.period)),
        mode_error=float(abs(a[-1] / a[0] - np.exp(-1j * w.omega * (t[-1] - t[0])))),
        phase_residual=fit.phase_residual, cells_per_wavelength=2 * np.pi / knorm / h,
        steps=len(t) - 1, seconds=seconds, times=t, coefficients=a)
