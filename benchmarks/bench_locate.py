"""Particle location at the speed of the mesh's structure: flipfem against a plain kernel.

One process, one core. For 2D 128^2 cells x 16 particles per cell and 3D 32^3 x 8 (262,144
particles), fully periodic unit boxes, this times

- the *plain kernel*: a numba uniform-grid code written for this benchmark only, with no mesh
  tables: locate ``i_a = floor(x_a / h)`` (periodic wrap, natural coordinates ``x_a / h -
  i_a``, positions wrapped, written into preallocated arrays), the P2G of a d-vector (the
  momentum) onto the 2^d vertices with the trilinear weights and the G2P of a d-vector field,
  vertex ids computed arithmetically;
- flipfem: ``particles.relocate`` (the whole call, results into the store in place) with its
  default locate (``auto``: the box kernel on box meshes, the tracking walk elsewhere) and the
  reference Newton walk (``method="walk"``, the locate before this work), then
  ``transfer.p2g_vertex`` and ``transfer.g2p_vertex`` of a d-vector (public functions, with
  their scatters and periodic folds),

on four meshes of the same cell count: ``uniform`` (box), ``graded`` (box: geometric ratio 4
in x, cluster (sinh, beta 3) in y, geometric 2 in z), ``sine`` (a smoothly curved mesh: every
vertex moved by 0.2 h prod_b sin(2 pi x_b + phi_ab), the kind gmsh's curvilinear meshes give)
and ``jitter`` (every vertex moved randomly by up to 0.2 h per coordinate: the most distorted
cells). Particles are the quasi-random seeding displaced by up to ``--displacement`` in each
natural coordinate (``x_new = x(xi + U(-D, D))``, on the uniform box +-D h), sorted by cell (as
seeded) or shuffled. The plain kernel always runs on the uniform box (it can do nothing else):
the ratios plain / flipfem tell what the generality of flipfem's mesh costs. Every operation is
timed once per round, ``--repeats`` rounds after a warm-up; best and median wall time, process
CPU time of the best.

Usage::

    .venv/bin/python benchmarks/bench_locate.py           # full sizes; writes RESULTS.md
    .venv/bin/python benchmarks/bench_locate.py --quick   # smoke sizes, prints only
"""

from __future__ import annotations

import argparse
import os
import sys

import _report

os.environ["NUMBA_NUM_THREADS"] = "1"  # one core; before numba is imported
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from dolfinx import fem  # noqa: E402
from mpi4py import MPI  # noqa: E402
from numba import njit  # noqa: E402

from flipfem.geometry import mesh, natural  # noqa: E402
from flipfem.particles import store as particles  # noqa: E402
from flipfem.particles import transfer  # noqa: E402

SIZES = {False: {2: (128, 4), 3: (32, 2)}, True: {2: (16, 4), 3: (8, 2)}}  # cells, per dir
MESHES = ("uniform", "graded", "sine", "jitter")
TARGETS = {"uniform": 0.5, "graded": 0.5, "sine": 0.3, "jitter": 0.3}  # plain / flipfem


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes (2D 16^2 x 16, 3D 8^3 x 8), 2 repeats, no RESULTS.md")
    p.add_argument("--dims", default="2,3", help="dimensions to run (default 2,3)")
    p.add_argument("--meshes", default=",".join(MESHES), help=f"default {','.join(MESHES)}")
    p.add_argument("--orders", default="sorted,shuffled", help="default sorted,shuffled")
    p.add_argument("--repeats", type=int, default=None, help="timed rounds (default 7)")
    p.add_argument("--displacement", type=float, default=0.25,
                   help="displacement per natural coordinate, uniform in +-D (default 0.25)")
    p.add_argument("--results", default=None,
                   help=f"markdown file to write into (default {_report.RESULTS}; not with "
                        "--quick)")
    p.add_argument("--no-write", action="store_true", help="print only")
    a = p.parse_args(argv)
    a.dims = [int(x) for x in a.dims.split(",")]
    a.meshes = a.meshes.split(",")
    a.orders = a.orders.split(",")
    if a.repeats is None:
        a.repeats = 2 if a.quick else 7
    return a


# -- the plain kernel ----------------------------------------------------------------------------
@njit(cache=True)
def plain_locate(x_new, n, cells, xi, x):
    """Periodic unit box of n^d cells: i_a = floor(x_a n), xi_a = x_a n - i_a, wrapped x."""
    npt, d = x_new.shape
    for p in range(npt):
        c = 0
        for a in range(d):
            y = x_new[p, a]
            s = y * n
            f = np.floor(s)
            i = int(f)
            if i < 0:
                i += n
                y += 1.0
            elif i >= n:
                i -= n
                y -= 1.0
            xi[p, a] = s - f
            x[p, a] = y
            c = c * n + i
        cells[p] = c


@njit(cache=True, inline="always")
def _corner(c, n, d):
    """Cell c (C order) of the periodic n^d box: vertex ids of its low corner (0) and the
    offsets to the next vertex of each direction (wrapped); vertex ids (i n + j) n + k."""
    k, r = (c % n, c // n) if d == 3 else (0, c)
    i, j = r // n, r % n
    nk = n if d == 3 else 1
    v0 = (i * n + j) * nk + k
    di = (n * nk if i + 1 < n else -(n - 1) * n * nk)
    dj = (nk if j + 1 < n else -(n - 1) * nk)
    dk = (1 if k + 1 < n else -(n - 1)) if d == 3 else 0
    return v0, di, dj, dk


@njit(cache=True)
def plain_p2g(cells, xi, q, n, out):
    """out[v] += S_v(xi_p) q_p over the 2^d periodic vertices of the particle's cell."""
    npt, d = xi.shape
    out[:] = 0.0
    for p in range(npt):
        v0, di, dj, dk = _corner(cells[p], n, d)
        a, b = xi[p, 0], xi[p, 1]
        w00, w10, w01, w11 = (1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b
        if d == 2:
            q0, q1 = q[p, 0], q[p, 1]
            out[v0, 0] += w00 * q0
            out[v0, 1] += w00 * q1
            out[v0 + di, 0] += w10 * q0
            out[v0 + di, 1] += w10 * q1
            out[v0 + dj, 0] += w01 * q0
            out[v0 + dj, 1] += w01 * q1
            out[v0 + di + dj, 0] += w11 * q0
            out[v0 + di + dj, 1] += w11 * q1
        else:
            g = xi[p, 2]
            for kk in range(2):
                wg = g if kk else 1.0 - g
                v = v0 + kk * dk
                for m in range(3):
                    qm = q[p, m] * wg
                    out[v, m] += w00 * qm
                    out[v + di, m] += w10 * qm
                    out[v + dj, m] += w01 * qm
                    out[v + di + dj, m] += w11 * qm


@njit(cache=True)
def plain_g2p(cells, xi, f, n, out):
    """out[p] = sum_v S_v(xi_p) f[v]."""
    npt, d = xi.shape
    for p in range(npt):
        v0, di, dj, dk = _corner(cells[p], n, d)
        a, b = xi[p, 0], xi[p, 1]
        w00, w10, w01, w11 = (1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b
        if d == 2:
            for m in range(2):
                out[p, m] = (w00 * f[v0, m] + w10 * f[v0 + di, m] + w01 * f[v0 + dj, m]
                             + w11 * f[v0 + di + dj, m])
        else:
            g = xi[p, 2]
            v1 = v0 + dk
            for m in range(3):
                s0 = (w00 * f[v0, m] + w10 * f[v0 + di, m] + w01 * f[v0 + dj, m]
                      + w11 * f[v0 + di + dj, m])
                s1 = (w00 * f[v1, m] + w10 * f[v1 + di, m] + w01 * f[v1 + dj, m]
                      + w11 * f[v1 + di + dj, m])
                out[p, m] = (1.0 - g) * s0 + g * s1


# -- meshes and particles ------------------------------------------------------------------------
def vertices(kind: str, d: int, nc: int, seed: int = 0) -> np.ndarray:
    """Structured vertex array of a periodic unit box of nc^d cells (see the module doc)."""
    if kind == "graded":
        return mesh.box_vertices((nc,) * d, (1.0,) * d,
                                 grading=("geometric", "cluster", "geometric")[:d],
                                 ratio=(4.0, 3.0, 2.0)[:d])
    X = mesh.box_vertices((nc,) * d, (1.0,) * d)
    h = 1.0 / nc
    rng = np.random.default_rng(seed)
    if kind == "sine":
        phase = rng.uniform(0, 2 * np.pi, (d, d))
        X0 = X.copy()
        for a in range(d):
            X[..., a] += 0.2 * h * np.prod(np.sin(2 * np.pi * X0 + phase[a]), axis=-1)
    elif kind == "jitter":
        # periodic: one displacement per distinct vertex, copied onto the slave faces
        dx = rng.uniform(-0.2 * h, 0.2 * h, (nc,) * d + (d,))
        X += np.pad(dx, [(0, 1)] * d + [(0, 0)], mode="wrap")
    elif kind != "uniform":
        raise SystemExit(f"unknown mesh {kind!r}; allowed: {', '.join(MESHES)}")
    return X


def make_case(kind, d, quick, displacement, order):
    nc, ppc = SIZES[quick][d]
    lm = mesh.build(vertices(kind, d, nc), (True,) * d, MPI.COMM_SELF)
    cells, xi, x, vol = particles.place(lm, (ppc,) * d, "quasi_random")
    n = len(cells)
    rng = np.random.default_rng(1)
    xi_new = xi + displacement * rng.uniform(-1.0, 1.0, xi.shape)
    x_new = natural.push_forward(lm.vertex_coords, lm.cell_vertices, cells, xi_new)
    perm = np.arange(n) if order == "sorted" else np.random.default_rng(5).permutation(n)
    store = particles.ParticleStore(x=x[perm], cell=cells[perm], xi=xi[perm],
                                    mass=(vol * (1.0 + rng.random(n)))[perm],
                                    velocity=rng.standard_normal((n, d))[perm],
                                    energy=np.ones(n))
    return lm, store, np.ascontiguousarray(x_new[perm]), nc, ppc**d


# -- operations ----------------------------------------------------------------------------------
def flipfem_ops(lm, store, x_new, d):
    """Timed flipfem operations: key -> (fn, setup); and the fraction of particles moved."""
    base = {k: getattr(store, k).copy() for k in ("x", "cell", "xi", "velocity")}

    def restore():  # in place: the store's arrays stay the same (warm) pages, as in a run
        for k, v in base.items():
            getattr(store, k)[...] = v

    fv = fem.Function(lm.vector_space("Q1"))
    fv.x.array[:] = np.random.default_rng(2).standard_normal(fv.x.array.size)
    fout = fem.Function(lm.vector_space("Q1"))
    ops = {"relocate": (lambda: particles.relocate(lm, store, x_new), restore),
           "relocate_walk": (lambda: particles.relocate(lm, store, x_new, method="walk"),
                             restore)}
    if lm.box_axes is not None:
        ops["relocate_track"] = (lambda: particles.relocate(lm, store, x_new, method="track"),
                                 restore)
    restore()
    particles.relocate(lm, store, x_new)
    mom = store.mass[:, None] * store.velocity
    ops["p2g"] = (lambda: transfer.p2g_vertex(lm, store, mom, fout), None)
    ops["g2p"] = (lambda: transfer.g2p_vertex(lm, store, fv), None)
    moved = float(np.mean(store.cell != base["cell"]))
    return ops, moved


def plain_ops(store, x_new, d, nc):
    n = len(store)
    cells, xi, x = np.empty(n, np.int32), np.empty((n, d)), np.empty((n, d))
    plain_locate(x_new, nc, cells, xi, x)
    mom = store.mass[:, None] * store.velocity
    grid = np.empty((nc**d, d))
    f = np.random.default_rng(2).standard_normal((nc**d, d))
    out = np.empty((n, d))
    return {"plain_locate": (lambda: plain_locate(x_new, nc, cells, xi, x), None),
            "plain_p2g": (lambda: plain_p2g(cells, xi, mom, nc, grid), None),
            "plain_g2p": (lambda: plain_g2p(cells, xi, f, nc, out), None)}


def run_rounds(cases, repeats):
    """cases: label -> ops; every op once per round. Returns label -> key -> Timing."""
    res = {}
    for r in range(repeats):
        for label, ops in cases.items():
            for key, (fn, setup) in ops.items():
                t = _report.timeit(fn, 1, setup, warmup=1 if r == 0 else 0)
                cell = res.setdefault(label, {})
                if key in cell:
                    cell[key].wall += t.wall
                    cell[key].cpu += t.cpu
                else:
                    cell[key] = t
    return res


# -- report --------------------------------------------------------------------------------------
def ms(t):
    return f"{1e3 * t:.2f}"


def report(results, args):
    lines = _report.header("Particle location against a plain uniform-grid kernel "
                           "(bench_locate.py)")
    lines += [f"- {args.repeats} rounds after one warm-up call, each timing every operation "
              "of every case once; times in ms, best (median) wall, and the process CPU time "
              "of the best; one numba thread",
              f"- particles displaced by up to +-{args.displacement} per natural coordinate; "
              "`moved` = fraction that changed cell",
              "- `plain`: the plain numba kernel on the uniform box (floor(x/h) locate + P2G "
              "+ G2P of a d-vector); `flipfem`: `particles.relocate` (default locate) + "
              "`transfer.p2g_vertex` + `transfer.g2p_vertex` of a d-vector; `walk`: the same "
              "with `relocate(method=\"walk\")`, the Newton walk that was the only locate "
              "before; ratios = plain time / flipfem time (1 = as fast as the plain kernel); "
              "the total's plain time is the plain locate + the faster of the plain and "
              "flipfem's (uniform box, same order) P2G and G2P (here the plain deposit, "
              "decoding vertex ids from the cell id, is the slower), so the ratio measures "
              "the locate's share",
              ""]
    for d, (nc, ppc, n, by_order) in results.items():
        lines += [f"### {d}D: {nc}^{d} cells x {ppc} particles per cell = {n:,} particles", ""]
        head = ["mesh", "order", "moved", "locate: auto", "locate: walk", "locate: track",
                "P2G", "G2P", "plain locate", "plain P2G", "plain G2P",
                "locate ratio (auto / walk)", "total ratio (auto / walk)", "target",
                "cpu total (auto)"]
        body = []
        for order, (plain, meshes) in by_order.items():
            # the reference: plain locate + the faster of the plain and flipfem (uniform box)
            # P2G and G2P kernels, so that a slow plain deposit cannot flatter flipfem
            u = meshes.get("uniform", (0, {}))[1]
            t_plain = plain["plain_locate"].best + sum(
                min(plain[f"plain_{k}"].best, u[k].best if k in u else np.inf)
                for k in ("p2g", "g2p"))
            for kind, (moved, t) in meshes.items():
                tr = t["p2g"].best + t["g2p"].best
                auto, walk = t["relocate"].best, t["relocate_walk"].best
                track = (f"{ms(t['relocate_track'].best)} ({ms(t['relocate_track'].median)})"
                         if "relocate_track" in t else "-")
                ratio_auto = t_plain / (auto + tr)
                met = "met" if ratio_auto >= TARGETS[kind] else "missed"
                cpu = t["relocate"].best_cpu + t["p2g"].best_cpu + t["g2p"].best_cpu
                body.append([
                    kind, order, f"{moved:.1%}",
                    f"{ms(auto)} ({ms(t['relocate'].median)})",
                    f"{ms(walk)} ({ms(t['relocate_walk'].median)})", track,
                    f"{ms(t['p2g'].best)} ({ms(t['p2g'].median)})",
                    f"{ms(t['g2p'].best)} ({ms(t['g2p'].median)})",
                    f"{ms(plain['plain_locate'].best)} ({ms(plain['plain_locate'].median)})",
                    f"{ms(plain['plain_p2g'].best)} ({ms(plain['plain_p2g'].median)})",
                    f"{ms(plain['plain_g2p'].best)} ({ms(plain['plain_g2p'].median)})",
                    f"{plain['plain_locate'].best / auto:.2f} / "
                    f"{plain['plain_locate'].best / walk:.2f}",
                    f"{ratio_auto:.2f} / {t_plain / (walk + tr):.2f}",
                    f"{TARGETS[kind]} {met}", ms(cpu)])
        lines += [*_report.table(head, body), ""]
    lines += [f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = parse_args()
    if MPI.COMM_WORLD.size > 1:
        sys.exit("bench_locate.py is a one-core benchmark: run it without mpirun")
    results = {}
    for d in args.dims:
        by_order = {}
        for order in args.orders:
            _, store, x_new, nc, ppc = make_case("uniform", d, args.quick, args.displacement,
                                                 order)
            cases, moved = {"plain": plain_ops(store, x_new, d, nc)}, {}
            for kind in args.meshes:
                lm, store, x_new, nc, ppc = make_case(kind, d, args.quick, args.displacement,
                                                      order)
                cases[kind], moved[kind] = flipfem_ops(lm, store, x_new, d)
            res = run_rounds(cases, args.repeats)
            plain = res.pop("plain")
            by_order[order] = (plain, {k: (moved[k], res[k]) for k in args.meshes})
            print(f"{d}D {order}: done", flush=True)
        results[d] = (nc, ppc, len(store), by_order)
    lines = report(results, args)
    print("\n".join(lines))
    if not args.no_write and (args.results is not None or not args.quick):
        path = _report.Path(args.results) if args.results else _report.RESULTS
        _report.write_section("bench_locate", lines, path)
        print(f"written to {path}")


if __name__ == "__main__":
    main()
