"""Seeding the fastest linear eigenmode of a layered profile (validation protocol).

A scene that studies an instability of a profile rho(z), U(z), B_x(z) (z the last direction)
seeds the fastest-growing eigenmode of that very profile, computed by :mod:`flipfem.theory.linmhd`
(Chebyshev collocation, walls at the ends of the box): the perturbation

    q'(x, z) = Re[ q_hat(z) exp(i k x) ] / max|v_z hat| * amplitude,   q = rho, v_x, v_z, p, psi

so the run starts on the growing mode (no decaying partner, no transient) and the measured
growth rate is compared with the eigenvalue of exactly what was initialised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev as C

from flipfem.theory import linmhd


@dataclass(frozen=True)
class Eigenmode:
    """The fastest mode: eigenvalue sigma and its fields as functions of z."""

    sigma: complex
    k: float
    coefficients: dict      # name -> Chebyshev coefficients (complex) in the collocation variable
    L: float                # half-height of the symmetric box (profile centred at z = 0)
    map_c: float | None
    scale: complex

    def _s(self, z):
        if self.map_c is None:
            return z / self.L
        c = self.map_c
        return np.arcsinh(z * np.sinh(c) / self.L) / c

    def field(self, name: str, z: np.ndarray) -> np.ndarray:
        """Complex amplitude q_hat(z) of ``name``: rho, vx, vz, p, psi, or the field
        perturbation bx = dpsi/dz, bz = -i k psi."""
        s = self._s(np.asarray(z))
        if name == "bz":
            return -1j * self.k * C.chebval(s, self.coefficients["psi"]) * self.scale
        if name == "bx":
            dc = C.chebder(self.coefficients["psi"])
            dzds = (self.L if self.map_c is None else
                    self.L * self.map_c * np.cosh(self.map_c * s) / np.sinh(self.map_c))
            return C.chebval(s, dc) / dzds * self.scale
        return C.chebval(s, self.coefficients[name]) * self.scale

    def perturbation(self, name: str, x: np.ndarray, z: np.ndarray, amplitude: float):
        """Re[q_hat(z) e^{i k x}] * amplitude (normalised to max |v_z| = 1)."""
        return amplitude * np.real(self.field(name, z) * np.exp(1j * self.k * x))


def fastest(k, half_height, rho, U, Bx, g=0.0, gamma=5 / 3, p_top=1.0, eta=0.0, N=96,
            map_c=None) -> Eigenmode:
    """Fastest eigenmode of the profile on z in [-half_height, half_height] (walls)."""
    L = half_height
    sigma, _, vec = linmhd.solve(N, -L, L, k, rho, U, Bx, g=g, gam=gamma, p_at_top=p_top,
                                 eta=eta, map_c=map_c, vectors=True)
    xi = np.cos(np.pi * np.arange(N + 1) / N)  # collocation points of linmhd.cheb
    coeffs = {name: C.chebfit(xi, v, N) for name, v in vec.items()}
    vz = C.chebval(np.linspace(-1, 1, 4001), coeffs["vz"])
    # the last peak (highest z) within 1e-8 of the largest: a symmetric profile has two equal
    # ones, of different phase (the two choices seed mirror images, z -> -z, x -> -x), which
    # rounding would otherwise choose between (the last one is what the default scene, the
    # tearing and the magnetopause scenes were seeded with)
    mag = np.abs(vz)
    peak = vz[np.flatnonzero(mag >= (1.0 - 1e-8) * mag.max())[-1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = 1.0 / peak if peak != 0 else np.inf
    return Eigenmode(sigma=complex(sigma), k=float(k), coefficients=coeffs, L=float(L),
                     map_c=map_c, scale=scale)
