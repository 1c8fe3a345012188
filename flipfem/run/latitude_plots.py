"""Pictures of a magnetopause run (rank 0, matplotlib): latitude.png (growth against latitude
beside local linear theory), magnetopause.png (normal flux, parallel current and vorticity,
helicity per hemisphere over time), helicity_budget.png and slices.png (equatorial and
meridional planes: density, J . B, the normal field B_y, and lines of the in-plane B)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flipfem.run.plot import colorbar

AXES = "xyz"


def _hemispheres(a, t, d, key: str, label: str, box: str | None = None) -> None:
    """int ``label`` over the northern and southern hemispheres (and the box) against t."""
    a.plot(*_finite(t, d[f"{key}_north"]), label=f"int {label}, north")
    a.plot(*_finite(t, d[f"{key}_south"]), label=f"int {label}, south")
    if box is not None:
        a.plot(*_finite(t, d[box]), "k:", label=f"int {label}, box")
    a.set_ylabel(f"int {label.replace('.', ' . ')}")
    a.legend(fontsize=8)


def _finite(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows where ``y`` is finite (the helicity columns are NaN off the rows of
    ``output.helicity_every``: a line through them would not be drawn)."""
    ok = np.isfinite(y)
    return t[ok], y[ok]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_all(folder: Path, rec, res: dict) -> list[Path]:
    """Every picture of the run that its records allow; returns the files written."""
    from flipfem.run import io

    folder = Path(folder)
    written = [latitude_png(folder / "latitude.png", rec, res)]
    diag = io.read_diagnostics(folder / "diagnostics.csv") \
        if (folder / "diagnostics.csv").is_file() else None
    if diag is not None and "normal_flux" in diag:
        written.append(time_series_png(folder / "magnetopause.png", diag))
        if "helicity" in diag:
            written.append(helicity_budget_png(folder / "helicity_budget.png", diag))
    if any("cells" in s for s in rec.slices):
        written.append(slices_png(folder / "slices.png", rec))
    return written


def latitude_png(path: Path, rec, res: dict) -> Path:
    """|a_j|(t) per band, and the fitted rate per band against the local theory."""
    from flipfem.problems.conditions import magnetopause as mp

    plt = _plt()
    t = np.array(rec.times)
    a = np.abs(np.array([b["a"] for b in rec.bands]))
    zeta = np.asarray(res["zeta"])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    cmap = plt.get_cmap("viridis")
    zmax = max(np.abs(zeta).max(), 1e-300)
    for j in range(len(zeta)):
        if zeta[j] >= -1e-12:      # one hemisphere (the other is its mirror)
            ax0.semilogy(t, np.maximum(a[:, j], 1e-300), color=cmap(abs(zeta[j]) / zmax),
                         label=f"zeta = {zeta[j]:.2f}")
    if "t0" in res:
        ax0.axvspan(res["t0"], res["t1"], color="0.92", zorder=0)
    ax0.set_xlabel("t")
    ax0.set_ylabel("|a_j| of v_y at k e_x (latitude band j)")
    ax0.legend(fontsize=7, ncol=2)
    Lz = rec.ctx.size[mp.ALONG]
    fine = np.linspace(-0.5 * Lz, 0.5 * Lz, 17)    # 9 eigenvalue problems (symmetric)
    ax1.plot(fine, mp.local_rate(rec.params, rec.ctx, fine), "k-",
             label="local linear theory sigma(V0 f(zeta))")
    if "fitted" in res:
        ax1.plot(zeta, res["fitted"], "o", mfc="none",
                 label=f"flipfem, fit over [{res['t0']:.2g}, {res['t1']:.2g}]")
        eq = res["equatorial_error"]
        ax1.set_title(f"equator: {res['equatorial_fitted']:.4f} vs {res['equatorial_theory']:.4f}"
                      f" ({eq:+.2%})", fontsize=9)
    ax1.set_xlabel("latitude zeta = z - z_eq")
    ax1.set_ylabel("growth rate")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path


def time_series_png(path: Path, d: dict) -> Path:
    """The scene's diagnostics columns over time."""
    plt = _plt()
    t = d["time"]
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    a = ax[0, 0]
    a.plot(t, d["normal_flux"], label="Phi_n = (1/2) int |B_y| dx dz at y = 0")
    a.set_ylabel("normal flux")
    a2 = a.twinx()
    a2.plot(t, d["normal_field_max"], "C1--", label="max |B_y| at y = 0")
    a2.set_ylabel("max |B_y|", color="C1")
    a.legend(fontsize=8, loc="upper left")
    _hemispheres(ax[0, 1], t, d, "jdotb", "J.B", "j_dot_b")
    a = ax[1, 0]
    _hemispheres(a, t, d, "bomega", "B.omega")
    a.legend(fontsize=8, loc="upper left")
    a2 = a.twinx()
    a2.plot(t, d["jpar_rms"], "C2--", label="rms J_par")
    a2.plot(t, d["omegapar_rms"], "C3--", label="rms omega_par")
    a2.set_ylabel("rms J_par, omega_par")
    a2.legend(fontsize=8, loc="lower right")
    _hemispheres(ax[1, 1], t, d, "helicity", "A.B", "helicity")
    for x in ax.ravel():
        x.set_xlabel("t")
    fig.suptitle("differential rotation of the flux tubes: normal flux, parallel current and "
                 "vorticity, helicity per hemisphere", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path


def helicity_budget_png(path: Path, d: dict) -> Path:
    """H(t) - H(0) against the resistive change sum -2 dt int E . B (zero without the
    resistive term) and the rest (ideal step, transfers; the surface terms vanish: see
    :mod:`flipfem.run.latitude`)."""
    plt = _plt()
    ok = np.isfinite(d["helicity"])         # the rows of output.helicity_every
    t = d["time"][ok]
    dH = d["helicity"][ok] - d["helicity"][ok][0]
    res = d["helicity_resistive"][ok] if "helicity_resistive" in d else np.zeros_like(t)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(t, dH, label="H(t) - H(0)")
    ax.plot(t, res, "--", label="resistive: sum of -2 dt int E . B")
    ax.plot(t, dH - res, ":", label="rest (ideal step, transfers)")
    ax.set_xlabel("t")
    ax.set_ylabel("change of int A . B")
    ax.set_title("helicity budget (surface terms: 0, n x A = 0 and B . n = 0 on the walls)",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path


def _centres(X: np.ndarray) -> list[np.ndarray]:
    """1D cell-centre coordinates of a rectilinear box's vertex array (nx+1, ny+1, nz+1, 3)."""
    lines = [X[:, 0, 0, 0], X[0, :, 0, 1], X[0, 0, :, 2]]
    return [0.5 * (v[1:] + v[:-1]) for v in lines]


def _panel(ax, c, normal: int, index: int, colour: np.ndarray, vec: np.ndarray, label: str,
           cmap="viridis", symmetric=False):
    """One plane: a colour field and lines of the in-plane part of a vector field."""
    from scipy.interpolate import RegularGridInterpolator

    keep = [a for a in range(3) if a != normal]
    u, v = c[keep[0]], c[keep[1]]
    col = np.take(colour, index, axis=normal)
    lim = np.abs(col).max() if symmetric else None
    im = ax.pcolormesh(u, v, col.T, shading="auto", cmap=cmap,
                       vmin=-lim if symmetric and lim else None,
                       vmax=lim if symmetric and lim else None)
    vu, vv = (np.take(vec[..., a], index, axis=normal) for a in keep)
    if np.any(np.hypot(vu, vv) > 0):
        gu = np.linspace(u[0], u[-1], 60)
        gv = np.linspace(v[0], v[-1], 60)
        G = np.stack(np.meshgrid(gu, gv, indexing="ij"), axis=-1)
        iu = RegularGridInterpolator((u, v), vu)(G)
        iv = RegularGridInterpolator((u, v), vv)(G)
        ax.streamplot(gu, gv, iu.T, iv.T, color="white", linewidth=0.5, density=0.8,
                      arrowsize=0.5)
    ax.set_xlabel(AXES[keep[0]])
    ax.set_ylabel(AXES[keep[1]])
    ax.set_title(label, fontsize=8)
    return im


def slices_png(path: Path, rec) -> Path:
    """Rows: equatorial plane z = z_eq (density, lines of B_x, B_y), meridional plane
    x = L_x/2 (J . B, lines of B_y, B_z), the layer's mid-plane y = 0 (the normal field B_y,
    lines of B_x, B_z); one column per slice record."""
    plt = _plt()
    recs = [s for s in rec.slices if "cells" in s]
    X = rec.sim.lm.X
    c = _centres(X)
    n = [len(a) for a in c]
    planes = [(2, n[2] // 2, 0, "density", "viridis", False),
              (0, n[0] // 2, 4, "J . B", "coolwarm", True),
              (1, int(np.argmin(np.abs(c[1] - rec.y_mid))), 2, "B_y", "coolwarm", True)]
    fig, ax = plt.subplots(3, len(recs), figsize=(3.6 * len(recs) + 1, 10), squeeze=False)
    for col, s in enumerate(recs):
        cells = s["cells"]
        B = cells[..., 1:4]
        for row, (normal, idx, q, name, cmap, sym) in enumerate(planes):
            im = _panel(ax[row, col], c, normal, idx, cells[..., q], B,
                        f"{name}, {AXES[normal]} = {c[normal][idx]:.3g}, t = {s['time']:.3g}",
                        cmap, sym)
            colorbar(fig, im, ax=ax[row, col], shrink=0.8)
    fig.suptitle("equatorial plane (density, B lines), meridional plane (J . B), mid-plane of "
                 "the layer (normal field B_y)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path
