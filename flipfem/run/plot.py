"""Pictures of a run folder: ``growth.png``, ``snapshots.png``, ``energy.png`` (and a gif).

The pictures are drawn from what a run records (rank 0 only, no MPI, no DOLFINx):

* ``snapshots.npz`` (:class:`flipfem.run.io.Snapshots`, written when ``output.snapshots > 0``):
  the cell density and B in logical cell order and a particle sample at a few times;
* otherwise ``fields.h5`` (the XDMF fields; cells are put in logical order by matching their
  centroids to the scene's vertex array) and ``particles.h5`` (the particle dump nearest in
  time to each field frame);
* ``diagnostics.csv`` for the energies and the mode amplitude, ``growth.json`` for the growth
  fit (the theory rate and the fit window), ``scene.toml`` (the effective scene) for the titles
  and the default picture.

The titles name the run's effective mesh and particles per cell (a scene description's own
resolution, which ``--set`` may have changed, is left out of them). Colour bars have plain tick
labels (no offset) and, in a movie, one range over all its frames. The upper row shows the
passive colour, except where it shows nothing of what happens (:func:`default_field`: scenes
that capture shocks, an initial density that varies but not along the last axis, a passive
colour not recorded or uniform from the start, no motion along the last axis, a fluid at rest
or in uniform translation), which show the density, |B| or a component of B.

Field lines of a 2D field are contours of the flux function A (B = curl(A e_3), so
B_1 = dA/dx_2, B_2 = -dA/dx_1), integrated along the logical lines of cell centres:
A_{i+1,j} - A_{i,j} = B_1 dx_2 - B_2 dx_1 with B the mean of the two cells and dx the step
between their centres (first along j = 0, then up every column). Evenly spaced contour levels
make the line density proportional to |B|.
"""

from __future__ import annotations

import json
import re
import textwrap
import warnings
from pathlib import Path

import numpy as np

from flipfem.run.io import Frames, _cell_centres, load

AXES = "xyz"


def linear_window(t: np.ndarray, amplitude: np.ndarray) -> tuple[float, float]:
    """The window over which a seeded mode's growth is fitted: from 10 % of the window past
    the first time (the eigenmode settles in) until the amplitude first reaches a fifth of its
    peak if the mode saturates within the run (the peak is not the last point), else the end.

    Returns:
        (t0, t1).
    """
    t, a = np.asarray(t, float), np.abs(np.asarray(amplitude, float))
    i_peak = int(np.argmax(a))
    t1 = t[-1]
    if i_peak < len(a) - 1:
        t1 = t[int(np.argmax(a >= 0.2 * a[i_peak]))]
    return float(t[0] + 0.1 * (t1 - t[0])), float(t1)


def write_growth(folder: Path, t, amplitude, theory: float | None, fit, title: str = "",
                 draw: bool = True) -> None:
    """``growth.png`` and ``growth.json`` (the theory rate and the fit) of a run folder;
    growth.json only unless ``draw`` (a run whose :func:`run_pictures` redraws growth.png)."""
    folder = Path(folder)
    info = {"theory_rate": theory, "fitted_rate": fit.rate, "t0": fit.t0, "t1": fit.t1,
            "points": fit.points, "residual": fit.residual, "title": title}
    if theory:
        info["relative_error"] = fit.rate / theory - 1.0
    (folder / "growth.json").write_text(json.dumps(info, indent=2) + "\n")
    if draw:
        plot_growth(folder / "growth.png", t, amplitude, theory, fit.rate, title,
                    window=(fit.t0, fit.t1))


def plot_growth(path: Path, t: np.ndarray, amplitude: np.ndarray, theory: float | None,
                fitted: float | None = None, title: str = "", window=None) -> None:
    """PNG of a mode amplitude against time (log scale) with the linear-theory slope, the fit
    window shaded and the fit's relative error against theory in the legend (call on one rank).

    Args:
        window: (t0, t1) of the fit, or None.
    """
    plt = _plt()
    name, _, rest = title.partition(": ")
    if rest == name:                    # "tearing: tearing" (scene and condition alike)
        title = name
    fig, ax = plt.subplots(figsize=(6, 4))
    label = "flipfem"
    if fitted is not None:
        label += f": fitted rate {fitted:.4g}"
        if theory:
            label += f" ({fitted / theory - 1:+.2%} from theory)"
    ax.semilogy(t, amplitude, "o", ms=3, mfc="none", label=label)
    if window is not None:
        ax.axvspan(window[0], window[1], color="0.9", zorder=0,
                   label=f"fit window [{window[0]:.3g}, {window[1]:.3g}]")
    if theory is not None:
        # the theory line through the fit window's start, where the eigenmode has settled
        i = int(np.argmin(np.abs(t - window[0]))) if window is not None else 0
        line = amplitude[i] * np.exp(theory * (t - t[i]))
        keep = line <= 3.0 * np.max(amplitude)
        ax.semilogy(t[keep], line[keep], "k--", label=f"linear theory {theory:.4g}")
    ax.set_xlabel("t")
    ax.set_ylabel("mode amplitude |a_k|")
    ax.set_title(_wrap(title, 6.0, 10), fontsize=10)
    ax.legend()
    fig.tight_layout()
    _save(fig, path, 120)


# -- quantities --------------------------------------------------------------------------------
def cell_quantity(cells: dict, name: str) -> np.ndarray:
    """A cell field by name: a scalar field, a vector's magnitude (``magnetic_field``) or one
    of its components (``magnetic_field.x``)."""
    base, _, comp = name.partition(".")
    if base not in cells:
        raise KeyError(f"no cell field {base!r} recorded (recorded: "
                       f"{', '.join(sorted(cells))}; the scene's output.fields chooses those "
                       "of fields.h5)")
    v = np.asarray(cells[base], float)
    if v.ndim == 1:
        return v
    if comp:
        return v[:, AXES.index(comp) if comp in AXES else int(comp)]
    return np.linalg.norm(v, axis=1)


def particle_quantity(parts: dict, name: str) -> np.ndarray:
    """A carried quantity by name: ``tracer`` (tracer / mass: 1 for the fluid that started in
    the upper half of the box, 0 below), ``speed`` (|u_p|), ``field`` (|mu_p| / V_p), any
    carried array (a vector's magnitude) or a component (``velocity.x``)."""
    if name == "tracer" and "tracer" in parts:
        return parts["tracer"] / np.where(parts["mass"] > 0, parts["mass"], 1.0)
    if name == "speed":
        return np.linalg.norm(parts["velocity"], axis=1)
    if name == "field" and "moment" in parts:
        return np.linalg.norm(parts["moment"], axis=1) / parts["volume"]
    base, _, comp = name.partition(".")
    if base not in parts:
        raise KeyError(f"no particle quantity {base!r} recorded (have: "
                       f"{', '.join(sorted(parts))}, speed, field)")
    v = np.asarray(parts[base], float)
    if v.ndim == 1:
        return v
    if comp:
        return v[:, AXES.index(comp) if comp in AXES else int(comp)]
    return np.linalg.norm(v, axis=1)


def flux_function(X: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flux function of a 2D cell field on the logical grid of cell centres.

    Args:
        X: vertices, shape (nx+1, ny+1, 2).
        B: cell field, logical C order, shape (nx*ny, >= 2).

    Returns:
        centres (nx, ny, 2) and A (nx, ny).
    """
    nx, ny = X.shape[0] - 1, X.shape[1] - 1
    C = _cell_centres(X).reshape(nx, ny, 2)
    b = np.asarray(B)[:, :2].reshape(nx, ny, 2)

    def step(c0, c1, b0, b1):
        bm, dx = 0.5 * (b0 + b1), c1 - c0
        return bm[..., 0] * dx[..., 1] - bm[..., 1] * dx[..., 0]

    A = np.zeros((nx, ny))
    A[1:, 0] = np.cumsum(step(C[:-1, 0], C[1:, 0], b[:-1, 0], b[1:, 0]))
    A[:, 1:] = A[:, :1] + np.cumsum(step(C[:, :-1], C[:, 1:], b[:, :-1], b[:, 1:]), axis=1)
    return C, A


# -- slices ------------------------------------------------------------------------------------
def parse_slice(text: str | None, X: np.ndarray) -> tuple[int, float]:
    """``"y=0.5"`` -> (normal axis, coordinate); None: the middle of the second axis, or of
    an axis one cell thick (a 2.5D mesh is drawn in its plane)."""
    if not text:
        thin = [a for a in range(X.shape[-1]) if X.shape[a] - 1 == 1]
        a = thin[0] if thin else 1
        return a, float(0.5 * (X[..., a].min() + X[..., a].max()))
    name, _, at = text.partition("=")
    if name not in AXES[:3] or not at:
        raise ValueError(f"slice {text!r}: expected AXIS=VALUE with AXIS one of x, y, z")
    return AXES.index(name), float(at)


def _plane(fr: Frames, normal: int, at: float):
    """The logical cell layer of a 3D mesh nearest to x_normal = at: (vertex array of the
    layer's lower face without the normal component (n1+1, n2+1, 2), cell selector, kept axes,
    half thickness)."""
    C = _cell_centres(fr.X).reshape(*fr.ncells, 3)
    means = np.moveaxis(C[..., normal], normal, 0).reshape(fr.ncells[normal], -1).mean(axis=1)
    k = int(np.argmin(np.abs(means - at)))
    keep = [a for a in range(3) if a != normal]
    Xl = np.take(fr.X, [k, k + 1], axis=normal).mean(axis=normal)[..., keep]
    ids = np.arange(int(np.prod(fr.ncells))).reshape(fr.ncells)
    sel = np.take(ids, k, axis=normal).ravel()
    lo = np.take(fr.X[..., normal], k, axis=normal).mean()
    hi = np.take(fr.X[..., normal], k + 1, axis=normal).mean()
    return Xl, sel, keep, (lo, hi)


def _panel_geometry(fr: Frames, plane):
    """(vertex array (n1+1, n2+1, 2), cell selector, kept axes, particle slab or None)."""
    if fr.dim == 2:
        return fr.X, slice(None), [0, 1], None
    return _plane(fr, *plane)


# -- drawing -----------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int) -> None:
    """Write and close ``fig``, cropped to what it draws (nothing clipped at its edges)."""
    fig.savefig(path, dpi=dpi, bbox_inches="tight", pad_inches=0.1)
    _plt().close(fig)


def _wrap(text: str, width_in: float, fontsize: float) -> str:
    """``text`` broken into lines that fit ``width_in`` inches at ``fontsize`` points (each
    of its own lines wrapped on its own)."""
    chars = max(20, int(width_in * 72.0 / (0.55 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) for line in text.split("\n"))


def colorbar(fig, mappable, **kw):
    """``fig.colorbar`` with plain tick labels: no offset (a nearly uniform field's ticks
    read 0.9999999, 1, 1.0000001, not 1e-7 + 9.99999e-1)."""
    from matplotlib.ticker import ScalarFormatter

    cb = fig.colorbar(mappable, **kw)
    cb.formatter = ScalarFormatter(useOffset=False)
    cb.update_ticks()
    return cb


def _spread(vmin: float, vmax: float) -> tuple[float, float]:
    """A colour range around a single value (a uniform field), else (vmin, vmax)."""
    if vmax > vmin:
        return vmin, vmax
    half = 1e-3 * abs(vmin) if vmin else 1e-3
    return vmin - half, vmax + half


def _draw_field(ax, fr: Frames, i: int, name: str, plane, vmin=None, vmax=None,
                lines: bool = True):
    Xl, sel, keep, _ = _panel_geometry(fr, plane)
    n1, n2 = Xl.shape[0] - 1, Xl.shape[1] - 1
    v = cell_quantity(fr.cells[i], name)[sel].reshape(n1, n2)
    im = ax.pcolormesh(Xl[..., 0], Xl[..., 1], v, shading="flat",
                       cmap="coolwarm" if name == "tracer" else "viridis", vmin=vmin, vmax=vmax)
    if lines and _field_lines(fr, fr.cells[i]):
        C, A = flux_function(fr.X, fr.cells[i]["magnetic_field"])
        if np.ptp(A) > 0:
            Cx, Cy, Aw = C[..., 0], C[..., 1], A
            if fr.periodic[0]:  # one wrapped column each side closes the gaps at the seam
                Lx = fr.X[-1, 0, 0] - fr.X[0, 0, 0]
                Cx = np.concatenate([Cx[-1:] - Lx, Cx, Cx[:1] + Lx])
                Cy = np.concatenate([Cy[-1:], Cy, Cy[:1]])
                jump = A[-1] - A[0] + _seam_step(C, fr.cells[i]["magnetic_field"], Lx)
                Aw = np.concatenate([A[-1:] - jump, A, A[:1] + jump])
            levels = np.linspace(A.min(), A.max(), 22)[1:-1]
            ax.contour(Cx, Cy, Aw, levels=levels, colors="white", linewidths=0.6, alpha=0.9)
    _frame_axes(ax, Xl, keep)
    return im


#: field lines are drawn where the mesh has at least this many cells along each axis (a shock
#: tube 2 cells across has no lines to draw)
MIN_LINE_CELLS = 4


def _field_lines(fr: Frames, cells: dict) -> bool:
    """Whether a frame's panel gets the field lines of B: 2D, B recorded, and enough cells
    along both axes (:data:`MIN_LINE_CELLS`)."""
    return fr.dim == 2 and "magnetic_field" in cells and min(fr.ncells) >= MIN_LINE_CELLS


def _seam_step(C, B, Lx):
    """A(first column) - A(last column) across the periodic seam, as one more integration
    step (so that the wrapped columns continue the contours)."""
    nx, ny = C.shape[:2]
    b = np.asarray(B)[:, :2].reshape(nx, ny, 2)
    bm = 0.5 * (b[-1] + b[0])
    dx = C[0] + np.array([Lx, 0.0]) - C[-1]
    return bm[:, 0] * dx[:, 1] - bm[:, 1] * dx[:, 0]


#: the panels' height over width: the box's, within these bounds (a shock tube 100 x 2 cells,
#: 1 x 0.02, is drawn stretched across, not as a strip)
ASPECT_RANGE = (0.5, 3.0)


def panel_aspect(Xl: np.ndarray) -> float:
    """The height over width of a panel of the vertex array ``Xl`` (n1+1, n2+1, 2): the
    box's where it lies within :data:`ASPECT_RANGE` (drawn to scale), else the bound."""
    true = np.ptp(Xl[..., 1]) / max(np.ptp(Xl[..., 0]), 1e-300)
    return float(np.clip(true, *ASPECT_RANGE))


def _frame_axes(ax, Xl, keep):
    ax.set_xlim(Xl[..., 0].min(), Xl[..., 0].max())
    ax.set_ylim(Xl[..., 1].min(), Xl[..., 1].max())
    true = np.ptp(Xl[..., 1]) / max(np.ptp(Xl[..., 0]), 1e-300)
    ax.set_aspect("equal" if panel_aspect(Xl) == true else "auto")
    ax.set_xlabel(AXES[keep[0]])
    ax.set_ylabel(AXES[keep[1]])
    # few round ticks along x: the end labels of panels side by side do not run together
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=3, steps=[1, 2, 2.5, 5, 10]))


def _draw_particles(ax, fr: Frames, i: int, colour: str, plane, vmin=None, vmax=None):
    Xl, _, keep, slab = _panel_geometry(fr, plane)
    p = fr.particles[i]
    if not p:
        ax.text(0.5, 0.5, "no particles\nrecorded", ha="center", va="center",
                transform=ax.transAxes)
        _frame_axes(ax, Xl, keep)
        return None
    x = np.asarray(p["x"], float)
    c = particle_quantity(p, colour)
    if slab is not None:
        normal = ({0, 1, 2} - set(keep)).pop()
        w = (x[:, normal] >= slab[0]) & (x[:, normal] <= slab[1])
        x, c = x[w], c[w]
    cmap = "coolwarm" if colour == "tracer" else "viridis"
    size = max(0.3, min(4.0, 2.0e4 / max(len(x), 1)))
    sc = ax.scatter(x[:, keep[0]], x[:, keep[1]], c=c, s=size, cmap=cmap, vmin=vmin, vmax=vmax,
                    linewidths=0, rasterized=True)
    _frame_axes(ax, Xl, keep)
    return sc


def _field_range(fr, frames, name, plane):
    """The colour range of a cell field over ``frames`` (the passive colour: 0 to 1)."""
    if name == "tracer":
        return 0.0, 1.0
    _, sel, _, _ = _panel_geometry(fr, plane)
    vals = np.concatenate([cell_quantity(fr.cells[i], name)[sel] for i in frames])
    return _spread(float(vals.min()), float(vals.max()))


def _particle_range(fr, frames, colour, plane):
    """The colour range of the particles over ``frames`` (the passive colour: 0 to 1)."""
    if colour == "tracer":
        return 0.0, 1.0
    vals = [particle_quantity(fr.particles[i], colour) for i in frames if fr.particles[i]]
    if not vals:
        return 0.0, 1.0
    vals = np.concatenate(vals)
    return _spread(float(vals.min()), float(vals.max()))


def _field_label(name: str) -> str:
    """The colour bar's words for a cell field."""
    if name == "tracer":
        return "passive colour (1: above)"
    base, _, comp = name.partition(".")
    if base == "magnetic_field":
        return f"B_{comp}" if comp else "|B|"
    return name


def plot_snapshots(fr: Frames, path: Path, field_name: str = "density", colour: str = "tracer",
                   times=None, count: int = 6, plane=(1, 0.0), title: str = "") -> list[int]:
    """``snapshots.png``: a row of the cell field ``field_name`` (with field lines of B in 2D)
    and a row of the particles coloured by ``colour`` at up to ``count`` times (or the frames
    nearest ``times``). Returns the frames drawn."""
    plt = _plt()
    frames = fr.pick(times, count)
    # a final frame recorded at the time of the one before it is drawn once
    frames = [i for k, i in enumerate(frames) if k == 0 or fr.times[i] > fr.times[frames[k - 1]]]
    have_particles = any(fr.particles[i] for i in frames)
    rows = 2 if have_particles else 1
    Xl, _, _, _ = _panel_geometry(fr, plane)
    aspect = panel_aspect(Xl)
    w = 2.3
    fig, axes = plt.subplots(rows, len(frames), figsize=(w * len(frames) + 1.2,
                                                         rows * (w * aspect + 0.7) + 0.5),
                             squeeze=False, constrained_layout=True)
    vmin, vmax = _field_range(fr, frames, field_name, plane)
    prange = _particle_range(fr, frames, colour, plane)
    im = sc = None
    for col, i in enumerate(frames):
        im = _draw_field(axes[0, col], fr, i, field_name, plane, vmin, vmax)
        axes[0, col].set_title(f"t = {fr.times[i]:.3g}")
        if rows == 2:
            sc = _draw_particles(axes[1, col], fr, i, colour, plane, *prange) or sc
        for r in range(rows):
            if col:
                axes[r, col].set_ylabel("")
                axes[r, col].set_yticklabels([])
    lab = ("passive colour (1: the fluid that started in the upper half)"
           if field_name == "tracer" else field_name)
    if _field_lines(fr, fr.cells[frames[0]]):
        lab += " and field lines of B"
    colorbar(fig, im, ax=axes[0, :].tolist(), shrink=0.9, label=_field_label(field_name))
    if sc is not None:
        colorbar(fig, sc, ax=axes[1, :].tolist(), shrink=0.9,
                 label="started above (1)" if colour == "tracer" else colour)
    if rows == 2:
        lab += "; bottom: particles coloured by " + (
            "the half they started in" if colour == "tracer" else colour)
    sub = f"top: {lab}"
    if fr.dim == 3:
        sub += f"; slice {AXES[plane[0]]} = {plane[1]:.3g}"
    fig.suptitle(_wrap((title + "\n" if title else "") + sub, fig.get_figwidth(), 9),
                 fontsize=9)
    _save(fig, path, 110)
    return frames


def plot_energy(diag: dict, path: Path, title: str = "") -> None:
    """``energy.png``: kinetic and magnetic energy and the change of the internal energy
    against time, and below the total energy's drift (E(t) - E(0)) / E(0)."""
    plt = _plt()
    t = diag["time"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]}, constrained_layout=True)
    a1.plot(t, diag["kinetic"], label="kinetic")
    if np.any(diag.get("magnetic", np.zeros(1)) != 0):
        a1.plot(t, diag["magnetic"], label="magnetic")
    a1.plot(t, diag["internal"] - diag["internal"][0], label="internal - internal(0)")
    a1.set_ylabel("energy")
    a1.ticklabel_format(axis="y", useOffset=False)
    a1.legend()
    if title:
        fig.suptitle(_wrap(title, fig.get_figwidth(), 9), fontsize=9)
    e0 = diag["total"][0]
    a2.plot(t, (diag["total"] - e0) / (e0 if e0 else 1.0), "k")
    a2.set_ylabel("(E - E(0)) / E(0)")
    a2.set_xlabel("t")
    a2.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    _save(fig, path, 110)


def plot_growth_from_folder(folder: Path, out: Path | None = None) -> bool:
    """Redraw ``growth.png`` into ``out`` (default: the folder) from the mode amplitude of
    diagnostics.csv: with the theory rate and fit window of growth.json where the run wrote
    it, else (a run that failed, was stopped or ended before its fit) fitted over
    :func:`linear_window` where it has the points, without a theory line. growth.json is not
    written. False if the run recorded no mode amplitude."""
    from flipfem.run import diagnostics, io

    folder = Path(folder)
    out = Path(out) if out else folder
    if not (folder / "diagnostics.csv").is_file():
        return False
    d = io.read_diagnostics(folder / "diagnostics.csv")
    if "mode_amplitude" not in d or len(d["time"]) < 2:
        return False
    t, a = d["time"], d["mode_amplitude"]
    info = {}
    if (folder / "growth.json").is_file():
        info = json.loads((folder / "growth.json").read_text())
    window = (info["t0"], info["t1"]) if "t0" in info else linear_window(t, a)
    try:
        fit = diagnostics.fit_growth(t, a, *window)
    except ValueError:      # too few points for a fit: the amplitude alone
        fit = None
    plot_growth(out / "growth.png", t, a, info.get("theory_rate"),
                None if fit is None else fit.rate, _title(folder),
                window=None if fit is None else (fit.t0, fit.t1))
    return True


def movie_figure(fr: Frames, field_name: str = "density", colour: str = "tracer",
                 plane=(1, 0.0)):
    """The figure of :func:`movie`: the field's axes and, where particles were recorded, the
    particles' beside them, each with a colour bar whose range is that of every frame.

    Returns:
        (figure, axes, colour bars, field range, particle range).
    """
    from matplotlib import cm, colors
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    plt = _plt()
    Xl, _, _, _ = _panel_geometry(fr, plane)
    aspect = panel_aspect(Xl)
    frames = range(len(fr.times))
    cols = 2 if any(fr.particles) else 1
    fig, axes = plt.subplots(1, cols, figsize=(4.0 * cols, 3.2 * aspect + 0.8), squeeze=False)
    frange = _field_range(fr, frames, field_name, plane)
    prange = _particle_range(fr, frames, colour, plane)
    specs = [(frange, field_name, _field_label(field_name))]
    if cols == 2:
        specs.append((prange, colour, "started above (1)" if colour == "tracer" else colour))
    bars = []
    for ax, (rng, name, label) in zip(axes[0], specs, strict=True):
        # a colour bar as tall as its panel, beside it (the panel is cleared frame by frame)
        cax = make_axes_locatable(ax).append_axes("right", size="5%", pad=0.08)
        norm = colors.Normalize(*rng)
        bars.append(colorbar(fig, cm.ScalarMappable(norm, "coolwarm" if name == "tracer"
                                                    else "viridis"), cax=cax, label=label))
    return fig, axes, bars, frange, prange


def movie(fr: Frames, path: Path, field_name: str = "density", colour: str = "tracer",
          plane=(1, 0.0), fps: int = 4) -> Path:
    """An animated gif of every frame: the field (with field lines) and the particles side by
    side, with colour bars of one range over the whole movie (matplotlib's pillow writer)."""
    from matplotlib import animation

    plt = _plt()
    if not animation.PillowWriter.isAvailable():
        raise RuntimeError("--movie needs pillow (python3-pil) for matplotlib's gif writer")
    fig, axes, _, frange, prange = movie_figure(fr, field_name, colour, plane)
    cols = axes.shape[1]
    writer = animation.PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=90):
        for i in range(len(fr.times)):
            for ax in axes[0]:
                ax.clear()
            _draw_field(axes[0, 0], fr, i, field_name, plane, *frange)
            axes[0, 0].set_title(f"{field_name}, t = {fr.times[i]:.3g}", fontsize=9)
            if cols == 2:
                _draw_particles(axes[0, 1], fr, i, colour, plane, *prange)
                axes[0, 1].set_title(f"particles: {colour}", fontsize=9)
            if i == 0:          # laid out once, on the first frame's labels: no jitter
                fig.tight_layout()
            writer.grab_frame()
    plt.close(fig)
    return path


def _scene(folder: Path) -> dict:
    """The run's effective scene (its scene.toml) as a dict; empty where it cannot be read."""
    import tomllib

    try:
        return tomllib.loads((Path(folder) / "scene.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return {}


#: the parts of a scene description that name a resolution: 128x64, 2 x 2 x 32 cells, 16^3,
#: 4 per cell, 32 cells per wavelength
_RESOLUTION = re.compile(r"\d+(\^\d+)?(\s*x\s*\d+(\^\d+)?)+|\b\d+\^\d+|\bper cell\b|"
                         r"\b\d+ cells\b")


def title(scene: dict, fallback: str = "") -> str:
    """``name: description (mesh, particles per cell)`` of an effective scene (a scene.toml
    as a dict): the comma-separated parts of the description that name a resolution are left
    out (they are the scene file's, which ``--set`` may have changed), and the mesh and
    particles per cell are the scene's own. ``fallback`` where the scene has no name."""
    sc = scene.get("scene", {})
    name = sc.get("name", "")
    if not name:
        return fallback
    parts = [x for x in sc.get("description", "").split(", ") if not _RESOLUTION.search(x)]
    text = ", ".join(parts)
    size = []
    cells = scene.get("mesh", {}).get("cells")
    if cells:
        size.append("x".join(map(str, cells)) + " cells")
    per_cell = scene.get("particles", {}).get("per_cell")
    if per_cell:
        size.append("x".join(map(str, per_cell)) + " particles per cell")
    if size:
        text += f" ({', '.join(size)})" if text else ", ".join(size)
    return f"{name}: {text}" if text else name


def _title(folder: Path) -> str:
    """:func:`title` of the run's scene.toml, else the folder name."""
    return title(_scene(folder), Path(folder).name)


def default_field(fr: Frames, scene: dict) -> str:
    """The cell field of the upper row when none is asked for: the passive colour where it
    was recorded, but not where it shows nothing of what happens:

    * a scene that captures shocks (``solver.shock_compression`` > 0: shock tubes, Noh,
      Orszag-Tang) shows the density;
    * so does an initial density that varies, but not along the last axis (two states side
      by side: the passive colour marks the halves of the last axis, across which nothing
      moves);
    * where the passive colour was not recorded, starts uniform (one cell layer along the
      last axis: a 2.5D mesh) or cannot move (:func:`_passive_colour_still`: no motion along
      the last axis, a fluid at rest, one uniform translation), it shows nothing of what
      happens: the density or B is shown, whichever varies more in space (relative to its
      largest magnitude) in some frame; of B, |B| (a field wound up by a rotation, a field
      loop), or the component of B that varies more than ten times as much where |B| hardly
      varies (an Alfven wave, a helix: B turns, |B| stays).
    """
    cells0 = fr.cells[0]
    if "density" not in cells0:
        return "tracer"
    if float(scene.get("solver", {}).get("shock_compression", 0.0) or 0.0) > 0.0:
        return "density"
    rho = np.asarray(cells0["density"], float).reshape(fr.ncells)
    spread = float(np.ptp(rho))
    if "tracer" in cells0 and spread > 1e-6 * float(np.abs(rho).max()) and \
            float(np.ptp(rho, axis=-1).max()) < 1e-3 * spread:
        return "density"
    if "tracer" in cells0 and np.ptp(cells0["tracer"]) >= 1e-6 and \
            not _passive_colour_still(fr):
        return "tracer"
    if "magnetic_field" not in cells0:
        return "density"
    scale = max(float(np.abs(cell_quantity(c, "magnetic_field")).max()) for c in fr.cells)
    field = "magnetic_field"
    best = _spatial_spread(fr, field, scale)
    comps = np.asarray(cells0["magnetic_field"]).shape[-1] if \
        np.asarray(cells0["magnetic_field"]).ndim == 2 else 0
    for a in AXES[:comps]:
        s = _spatial_spread(fr, f"magnetic_field.{a}", scale)
        if s > 10.0 * _spatial_spread(fr, "magnetic_field", scale) and s > best:
            field, best = f"magnetic_field.{a}", s
    return field if best > _spatial_spread(fr, "density") else "density"


def _passive_colour_still(fr: Frames) -> bool:
    """Whether the recorded flow cannot move the passive colour's interface: no motion along
    the last axis (:func:`_still_along_last_axis`), a fluid at rest (the largest recorded
    speed times the recorded time span below a millionth of the smallest cell width) or one
    uniform translation (every recorded velocity the same to 1e-3 of the largest: the
    colour's bands only shift)."""
    if _still_along_last_axis(fr):
        return True
    v = _velocities(fr)
    if v is None:
        return False
    vmax = float(np.abs(v).max())
    span = float(np.ptp(fr.times)) if len(fr.times) else 0.0
    h = min(float(np.ptp(fr.X[..., a])) / n for a, n in enumerate(fr.ncells))
    if span > 0.0 and vmax * span < 1e-6 * h:
        return True
    return bool(np.ptp(v, axis=0).max() <= 1e-3 * vmax)


def _velocities(fr: Frames) -> np.ndarray | None:
    """The recorded velocities of every frame, (n, dim): the particles', else the cells';
    None where no velocity was recorded."""
    vals = [np.asarray(p["velocity"], float) for p in fr.particles if p and "velocity" in p]
    if not vals:
        vals = [np.asarray(c["velocity"], float) for c in fr.cells if "velocity" in c]
    vals = [v[:, :fr.dim] for v in vals if v.ndim == 2 and v.shape[1] >= fr.dim]
    return np.concatenate(vals) if vals else None


def _still_along_last_axis(fr: Frames) -> bool:
    """Whether the recorded velocities (the particles', else the cells') have no component
    along the last axis in any frame (False where no velocity was recorded)."""
    v = _velocities(fr)
    if v is None:
        return False
    return bool(np.abs(v[:, -1]).max() <= 1e-8 * max(float(np.abs(v).max()), 1e-300))


def _spatial_spread(fr: Frames, name: str, scale: float | None = None) -> float:
    """The largest (max - min) of a cell quantity within a frame, over the frames, relative
    to ``scale`` (default: its largest magnitude over the frames)."""
    vals = [cell_quantity(c, name) for c in fr.cells]
    if scale is None:
        scale = max(float(np.abs(v).max()) for v in vals)
    return max(float(np.ptp(v)) for v in vals) / max(scale, 1e-300)


def run_pictures(folder: Path, field_name: str | None = None, colour: str | None = None,
                 times=None, count: int = 6, slice_text: str | None = None,
                 with_movie: bool = False, out: Path | None = None,
                 source: str = "auto") -> list[Path]:
    """Draw the pictures of a run folder into ``out`` (default: the folder): snapshots.png,
    energy.png, growth.png (where the run recorded a mode amplitude) and with ``with_movie``
    movie.gif. ``field_name`` None: :func:`default_field`; ``colour`` None: the passive colour
    where that is the default field, else the speed. Returns the files written.

    Raises:
        KeyError: a field or particle quantity the run did not record (naming those it did).
    """
    from flipfem.run import io

    folder = Path(folder)
    out = Path(out) if out else folder
    out.mkdir(parents=True, exist_ok=True)
    written = []
    scene = _scene(folder)
    name = title(scene, folder.name)
    with warnings.catch_warnings():     # the run warned of its scene's keys already
        warnings.filterwarnings("ignore", module="flipfem.scene")
        fr = load(folder, source)
    if colour is None:
        colour = "tracer" if default_field(fr, scene) == "tracer" else "speed"
    if field_name is None:
        field_name = default_field(fr, scene)
    cell_quantity(fr.cells[0], field_name)      # a field the run did not record: say so now
    plane = parse_slice(slice_text, fr.X) if fr.dim == 3 else (1, 0.0)
    if colour == "tracer" and not any("tracer" in p for p in fr.particles):
        colour = "speed"
    plot_snapshots(fr, out / "snapshots.png", field_name, colour, times, count, plane, name)
    written.append(out / "snapshots.png")
    if (folder / "diagnostics.csv").is_file():
        plot_energy(io.read_diagnostics(folder / "diagnostics.csv"), out / "energy.png", name)
        written.append(out / "energy.png")
    if plot_growth_from_folder(folder, out):
        written.append(out / "growth.png")
    if with_movie:
        written.append(movie(fr, out / "movie.gif", field_name, colour, plane))
    return written
