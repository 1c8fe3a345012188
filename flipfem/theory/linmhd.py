"""Small linear-stability toolkit (derived numbers for the validation catalogue).

It lets tests and demos compute the eigenvalue of the exact profile they initialise
(docs/validation.md lists the reference values).

2D compressible ideal/resistive MHD, background depends on z only, perturbation ~ exp(i k x + sigma t).
Variables: rho1, vx1, vz1, p1, psi1 (flux function, Bx = dpsi/dz, Bz = -dpsi/dx), mu0 = 1.
Gravity acts in -z. Walls at z=z0,z1: vz1 = 0, psi1 = 0.

The spectrum is computed in the frame moving with the mid-range flow speed U_c (the mean of
the largest and smallest U at the collocation points) and shifted back by -i k U_c: a Galilean
boost of any size changes the eigenvalues only by that shift, so the filter of spurious
eigenvalues (|sigma| >= 1e6 in the moving frame) does not remove the physical ones.
"""
import numpy as np
import scipy.linalg as sla

#: eigenvalues of this modulus or more (in the frame moving with U_c) are taken as spurious
SPURIOUS = 1e6


class NoEigenvalue(ValueError):
    """The profile has no eigenvalue below :data:`SPURIOUS` in the moving frame: its
    frequencies (k times the flow's spread, the sound and Alfven speeds over the collocation
    spacing) are too large for the collocation; rescale the problem's units."""


def cheb(N):
    x = np.cos(np.pi*np.arange(N+1)/N)
    c = np.hstack([2, np.ones(N-1), 2])*(-1)**np.arange(N+1)
    X = np.tile(x, (N+1, 1)).T
    dX = X - X.T
    D = np.outer(c, 1/c)/(dX + np.eye(N+1))
    D = D - np.diag(D.sum(axis=1))
    return D, x

def solve(N, z0, z1, k, rho0, U, psi0p, g=0.0, gam=5/3., p_at_top=1.0, eta=0.0, nu=0.0, map_c=None,
          vectors=False):
    D, xi = cheb(N)
    if map_c is None:
        z = z0 + (xi+1)*(z1-z0)/2; dzdxi = (z1-z0)/2*np.ones_like(z)
    else:  # sinh-type clustering around z=0 for symmetric domains [-L, L]
        L = z1; c = map_c
        z = L*np.sinh(c*xi)/np.sinh(c); dzdxi = L*c*np.cosh(c*xi)/np.sinh(c)
    Dz = np.diag(1/dzdxi) @ D
    Dz2 = Dz @ Dz
    r = rho0(z); u = U(z); b = psi0p(z)           # b = Bx0
    u_c = 0.5 * (float(np.max(u)) + float(np.min(u))) if np.all(np.isfinite(u)) else 0.0
    u = u - u_c                                    # the moving frame (see the module text)
    shift = -1j * k * u_c
    rp = Dz @ r; up = Dz @ u; bp = Dz @ b          # J0 = bp
    # hydrostatic pressure: p0' = -rho0 g - b b'
    # integrate from top (z=z1 is index 0) using spectral integration via cumulative trapezoid on fine grid
    zf = np.linspace(z1, z0, 20001)
    fz = -(rho0(zf)*g + psi0p(zf)*np.gradient(psi0p(zf), zf))
    pf = p_at_top + np.concatenate([[0], np.cumsum(0.5*(fz[1:]+fz[:-1])*np.diff(zf))])
    p = np.interp(z, zf[::-1], pf[::-1]); pp = -(r*g + b*bp)
    I = np.eye(N+1); Z = 0*I; ik = 1j*k
    dg = np.diag
    # ordering: rho, vx, vz, p, psi
    A = np.block([
        [-ik*dg(u), -ik*dg(r), -(dg(rp) + dg(r)@Dz), Z, Z],
        [Z, -ik*dg(u) + nu*(Dz2 - k**2*I), -dg(up), -ik/1*dg(1/r), -ik*dg(bp/r)],
        [-g*dg(1/r), Z, -ik*dg(u) + nu*(Dz2 - k**2*I), -dg(1/r)@Dz, -dg(1/r)@(dg(bp)@Dz + dg(b)@(Dz2 - k**2*I))],
        [Z, -ik*gam*dg(p), -(dg(pp) + gam*dg(p)@Dz), -ik*dg(u), Z],
        [Z, Z, -dg(b), Z, -ik*dg(u) + eta*(Dz2 - k**2*I)],
    ])
    # boundary rows: vz=0, psi=0 at both ends (indices 0 and N). With those rows of A the
    # identity and of B zero (the generalized problem A x = sigma B x), every finite eigenvalue
    # has x = 0 there: the finite spectrum is that of A without those rows and columns, a
    # standard problem (B = I), solved for its eigenvalues only (LAPACK's QR, 4-5x cheaper
    # than the generalized QZ with vectors); the chosen eigenvalue's vector by inverse iteration
    n = N+1
    fixed = [blk*n + j for blk in (2, 4) for j in (0, N)]
    keep = np.setdiff1d(np.arange(5*n), fixed)
    Ar = A[np.ix_(keep, keep)]
    w = sla.eigvals(Ar, check_finite=False)
    ok = np.isfinite(w) & (np.abs(w) < SPURIOUS)
    if not ok.any():
        raise _no_eigenvalue(k, u_c)
    i = np.flatnonzero(ok)[np.argmax(w[ok].real)]
    if vectors:  # flipfem addition: the fastest mode's eigenvector, split by variable
        v = np.zeros(5*n, dtype=complex)
        v[keep] = _inverse_iteration(Ar, w[i])
        names = ("rho", "vx", "vz", "p", "psi")
        return w[i] + shift, z, {nm: v[j * n:(j + 1) * n] for j, nm in enumerate(names)}
    return w[i] + shift, z


def _inverse_iteration(A, sigma, iterations=3):
    """The eigenvector of ``A`` for its (simple) eigenvalue ``sigma`` (to rounding): inverse
    iteration with the LU factors of A - sigma I, shifted off sigma by a relative 1e-12 (so
    that the factors are not exactly singular), from a fixed start; unit 2-norm."""
    m = A.shape[0]
    shift = sigma + 1e-12 * max(abs(sigma), 1.0)
    lu = sla.lu_factor(A - shift * np.eye(m), check_finite=False)
    v = np.ones(m, dtype=complex) / np.sqrt(m)
    for _ in range(iterations):
        v = sla.lu_solve(lu, v, check_finite=False)
        v /= np.linalg.norm(v)
    return v


def _no_eigenvalue(k, u_c) -> NoEigenvalue:
    return NoEigenvalue(f"the linear theory of this profile (k = {k:.4g}, flow {u_c:.4g} at "
                        f"the layer) has no finite eigenvalue below {SPURIOUS:g} in the "
                        "layer's frame: its speeds are too large for the collocation (rescale "
                        "the units)")

def growth(N, *a, **kw):
    s, _ = solve(N, *a, **kw)
    return s
