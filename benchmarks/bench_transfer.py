"""Throughput of particle location and of the particle-grid transfers, on one core.

For a uniform, fully periodic box, 2D 128^2 cells x 16 particles per cell and 3D 32^3 x 8
(262,144 particles each), this measures particles per second of

- locate: ``particles.relocate`` after a small random displacement (the whole call: its
  default locate, here the box kernel ``locate.box_locate``, the Python around it, the serial
  "migration"); the reference ``natural.walk_locate`` kernel alone with 1 and 2 numba threads
  (a ``prange`` loop); bench_locate.py compares the locate paths on other meshes;
- P2G vertex (trilinear) of a scalar (the lumped mass) and a d-vector (the momentum);
- P2G cell (quadratic b-spline) of 2 components (mass, mass * energy, as Transfer.to_grid);
- the mass matrix: ``transfer.mass_matrix`` (element kernel, PETSc insertion, assembly; block
  size d as in the FLIP cycle, and 1), and the element kernel ``element_mass_matrices`` alone;
- G2P vertex of a d-vector, G2P cell of a scalar;
- sorting the store by cell (stable argsort + permuting every particle array),

each through the public function (with its scatters and periodic folds) and, for P2G/G2P, the
numba kernel alone. Every operation is warmed up (numba compile) and timed ``--repeats`` times;
the tables give the best and the median. Particles come in two orders: ``sorted`` (by cell, as
seeded) and ``shuffled`` (a random permutation: the order a long run drifts towards).

A memory-bandwidth bound: numpy copy bandwidth (bytes read + written per second, one large
array) against the bytes each kernel must stream per particle (its per-particle input and
output arrays; grid arrays and mesh tables are a few hundred KB and stay in cache).

Usage::

    .venv/bin/python benchmarks/bench_transfer.py           # full sizes; writes RESULTS.md
    .venv/bin/python benchmarks/bench_transfer.py --quick   # smoke sizes, prints only
"""

from __future__ import annotations

import argparse
import os
import sys

import _report

TARGETS = {2: 10e6, 3: 4e6}  # particles/s of locate + P2G + G2P together, one core


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes (2D 16^2 x 16, 3D 8^3 x 8), 2 repeats, no RESULTS.md")
    p.add_argument("--dims", default="2,3", help="dimensions to run (default 2,3)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 7)")
    p.add_argument("--threads", default="1,2",
                   help="numba threads for the walk_locate rows (default 1,2; all other rows "
                        "run on one thread)")
    p.add_argument("--displacement", type=float, default=0.25,
                   help="locate: random displacement per component, uniform in +-D cell "
                        "widths (default 0.25)")
    p.add_argument("--orders", default="sorted,shuffled",
                   help="particle orders (default sorted,shuffled)")
    p.add_argument("--copy-mb", type=float, default=256.0,
                   help="size of the array of the copy-bandwidth test, MB (default 256)")
    p.add_argument("--results", default=None,
                   help=f"markdown file to write the section into (default {_report.RESULTS}, "
                        "not written with --quick)")
    p.add_argument("--no-write", action="store_true", help="print only")
    a = p.parse_args(argv)
    a.dims = [int(x) for x in a.dims.split(",")]
    a.threads = [int(x) for x in a.threads.split(",")]
    a.orders = a.orders.split(",")
    if a.repeats is None:
        a.repeats = 2 if a.quick else 7
    if a.quick:
        a.copy_mb = min(a.copy_mb, 32.0)
    return a


ARGS = parse_args()
# numba reads NUMBA_NUM_THREADS once, at import: allow the largest count asked for (one-core
# rows then run with numba.set_num_threads(1)); numpy's BLAS stays on one thread.
os.environ["NUMBA_NUM_THREADS"] = str(max(min(max(ARGS.threads), os.cpu_count() or 1),
                                          int(os.environ.get("NUMBA_NUM_THREADS", "1"))))
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from dolfinx import fem  # noqa: E402
from mpi4py import MPI  # noqa: E402

from flipfem.geometry import mesh, natural  # noqa: E402
from flipfem.particles import store as particles  # noqa: E402
from flipfem.particles import transfer  # noqa: E402

SIZES = {False: {2: (128, 4), 3: (32, 2)}, True: {2: (16, 4), 3: (8, 2)}}  # cells, per dir


# -- bandwidth ---------------------------------------------------------------------------------
def copy_bandwidth(mb: float, repeats: int) -> float:
    """Bytes read + written per second by np.copyto of one large float64 array."""
    n = int(mb * 2**20 / 8)
    a = np.random.default_rng(0).random(n)
    b = np.empty_like(a)
    t = _report.timeit(lambda: np.copyto(b, a), max(repeats, 3))
    return 2 * a.nbytes / t.best


# -- setup -------------------------------------------------------------------------------------
def make_case(d: int, quick: bool, seed: int = 0):
    nc, ppc = SIZES[quick][d]
    X = mesh.box_vertices((nc,) * d, (1.0,) * d)
    lm = mesh.build(X, (True,) * d, MPI.COMM_SELF)
    cells, xi, x, vol = particles.place(lm, (ppc,) * d, "quasi_random")
    rng = np.random.default_rng(seed)
    n = len(cells)
    store = particles.ParticleStore(x=x, cell=cells, xi=xi, mass=vol * (1.0 + rng.random(n)),
                                    velocity=rng.standard_normal((n, d)), energy=rng.random(n))
    return lm, store, nc, ppc**d


def reorder(store, perm):
    st = particles.ParticleStore(**{k: v for k, v in store.arrays().items()})
    st.keep(perm)
    return st


# -- bytes per particle (streamed per-particle arrays) --------------------------------------
def bytes_per_particle(d: int, ppc: int) -> dict[str, float]:
    nv = 2**d
    cell, vec = 4, 8 * d
    return {
        "locate": cell + vec + cell + 2 * vec,          # in: cell, x_new; out: cell, xi, x
        "p2g_vertex_1": cell + vec + 8,                 # cell, xi, q
        "p2g_vertex_d": cell + vec + 8 * d,
        "p2g_cell_2": cell + vec + 16,
        "g2p_vertex_d": cell + vec + 8 * d,             # cell, xi in; values out
        "g2p_cell_1": cell + vec + 8,
        "mass_elements": cell + vec + 8,                # cell, xi, mass
        # + per cell: ae (nv^2) and the (nv bs)^2 values PETSc reads, shared by ppc particles
        "mass_matrix_d": cell + vec + 8 + (8 * nv**2 + 16 * (nv * d) ** 2) / ppc,
        "mass_matrix_1": cell + vec + 8 + (8 * nv**2 + 16 * nv**2) / ppc,
        # argsort (read cell, write index) + gather and write every field (x, xi, u: d each)
        "sort": cell + 8 + 2 * (3 * vec + cell + 16),
    }


# -- the operations of one dimension and particle order -------------------------------------
def operations(lm, store, d, args):
    """The timed operations on ``store``: a list of (key, description, fn, setup, threads),
    the fraction of particles the locate displacement moves to another cell, and the PETSc
    matrices to destroy at the end."""
    n = len(store)
    ops = []

    def op(key, what, fn, setup=None, threads=1):
        ops.append((key, what, fn, setup, threads))

    # locate --------------------------------------------------------------------------------
    h = 1.0 / np.asarray(lm.ncells, float)
    rng = np.random.default_rng(1)
    x_new = store.x + args.displacement * h * rng.uniform(-1.0, 1.0, store.x.shape)
    base = {k: v.copy() for k, v in store.arrays().items()}

    def restore():
        store.x, store.cell, store.xi = base["x"].copy(), base["cell"].copy(), base["xi"].copy()
        store.velocity = base["velocity"].copy()

    for th in args.threads:
        op(f"relocate_{th}", f"locate: `particles.relocate` ({th} thread{'s' * (th > 1)})",
           lambda: particles.relocate(lm, store, x_new), restore, th)
    start = lm.cell_logical[store.cell].astype(np.int32)
    wargs = (lm.vertex_coords, lm.global_cell_vertices, lm.global_neighbours,
             lm.global_cell_ijk, np.asarray(lm.ncells, dtype=np.int64), lm.period)
    new_cells, _, _, status = natural.walk_locate(*wargs, start, x_new)
    moved = float(np.mean(new_cells != start))
    if np.any(status != natural.FOUND):
        raise RuntimeError("walk_locate did not find every displaced particle")
    for th in args.threads:  # (its restore also undoes the last relocate for the ops below)
        op(f"walk_{th}", f"locate: `natural.walk_locate` kernel ({th} thread{'s' * (th > 1)})",
           lambda: natural.walk_locate(*wargs, start, x_new), restore, th)

    # P2G vertex ----------------------------------------------------------------------------
    fs = fem.Function(lm.Q1)
    fv = fem.Function(lm.vector_space("Q1"))
    mom = store.mass[:, None] * store.velocity
    op("p2g_vertex_1", "P2G vertex, scalar (lumped mass)",
       lambda: transfer.p2g_vertex(lm, store, store.mass, fs))
    op("p2g_vertex_d", "P2G vertex, d-vector (momentum)",
       lambda: transfer.p2g_vertex(lm, store, mom, fv))
    acc_s = np.zeros((fs.x.array.size, 1))
    acc_v = np.zeros((fv.x.array.size // d, d))
    m1 = np.ascontiguousarray(store.mass[:, None])
    op("k_p2g_vertex_1", "  kernel `_p2g_vertex`, scalar",
       lambda: transfer._p2g_vertex(store.cell, store.xi, m1, lm.cell_dofs, acc_s))
    op("k_p2g_vertex_d", "  kernel `_p2g_vertex`, d-vector",
       lambda: transfer._p2g_vertex(store.cell, store.xi, mom, lm.cell_dofs, acc_v))

    # P2G cell ------------------------------------------------------------------------------
    shape = "quadratic_bspline"
    kind = transfer._kind(shape)
    q2 = np.column_stack([store.mass, store.mass * store.energy])
    op("p2g_cell_2", "P2G cell, quadratic b-spline, 2 components",
       lambda: transfer.p2g_cell(lm, store, q2, shape))
    nh = lm.halo_map.size_local + lm.halo_map.num_ghosts
    acc_c = np.zeros((nh, 2))
    op("k_p2g_cell_2", "  kernel `_p2g_cell`",
       lambda: transfer._p2g_cell(kind, store.cell, store.xi, q2, lm.neighbours, lm.wall_lo,
                                  lm.wall_hi, acc_c))

    # mass matrix ---------------------------------------------------------------------------
    mats = {bs: transfer.mass_matrix(lm, store, bs=bs) for bs in (d, 1)}  # create, first fill
    for bs in (d, 1):
        op(f"mass_matrix_{1 if bs == 1 else 'd'}",
           f"mass matrix `transfer.mass_matrix`, bs = {'d' if bs > 1 else 1} (refill)",
           lambda bs=bs: transfer.mass_matrix(lm, store, bs=bs, mat=mats[bs]))
    op("mass_elements", "  element matrices `transfer.element_mass_matrices`",
       lambda: transfer.element_mass_matrices(lm, store))

    # G2P -----------------------------------------------------------------------------------
    fv.x.array[:] = np.random.default_rng(2).standard_normal(fv.x.array.size)
    fva = fv.x.array.reshape(-1, d)
    out_v = np.empty((n, d))
    g = np.random.default_rng(3).random(lm.num_owned)
    gh = np.random.default_rng(4).random((nh, 1))
    out_c = np.empty((n, 1))
    op("g2p_vertex_d", "G2P vertex, d-vector", lambda: transfer.g2p_vertex(lm, store, fv))
    op("k_g2p_vertex_d", "  kernel `_g2p_vertex`",
       lambda: transfer._g2p_vertex(store.cell, store.xi, fva, lm.cell_dofs, out_v))
    op("g2p_cell_1", "G2P cell, quadratic b-spline, scalar",
       lambda: transfer.g2p_cell(lm, store, g, shape))
    op("k_g2p_cell_1", "  kernel `_g2p_cell`",
       lambda: transfer._g2p_cell(kind, store.cell, store.xi, gh, lm.neighbours, lm.wall_lo,
                                  lm.wall_hi, out_c))

    # sort ----------------------------------------------------------------------------------
    op("sort", "sort the store by cell (argsort + permute all arrays)",
       lambda: reorder(store, np.argsort(store.cell, kind="stable")))
    return ops, moved, list(mats.values())


def run_rounds(cases, args):
    """Time every operation of every case (particle order) once per round, ``args.repeats``
    rounds (a warm-up call before the first), so that a noisy stretch of the machine's time
    is shared by all of them. Returns rows[key] = [description, {order: Timing}]."""
    rows = {}
    for r in range(args.repeats):
        for label, ops in cases.items():
            for key, what, fn, setup, threads in ops:
                numba.set_num_threads(threads)
                t = _report.timeit(fn, 1, setup, warmup=1 if r == 0 else 0)
                numba.set_num_threads(1)
                cell = rows.setdefault(key, [what, {}])[1]
                if label in cell:
                    cell[label].wall += t.wall
                    cell[label].cpu += t.cpu
                else:
                    cell[label] = t
    return rows


# -- combined figures ---------------------------------------------------------------------------
COMBOS = {
    "target": ("locate + P2G vertex (d-vector) + G2P vertex (d-vector)",
               {"relocate_1": 1, "p2g_vertex_d": 1, "g2p_vertex_d": 1}),
    "target_cell": ("locate + P2G vertex + P2G cell + G2P vertex + G2P cell",
                    {"relocate_1": 1, "p2g_vertex_d": 1, "p2g_cell_2": 1, "g2p_vertex_d": 1,
                     "g2p_cell_1": 1}),
    "step_lumped": ("one FLIP step's transfers, lumped mass (to_grid + to_particles + move)",
                    {"relocate_1": 1, "p2g_vertex_1": 1, "p2g_vertex_d": 1, "p2g_cell_2": 1,
                     "g2p_vertex_d": 2, "g2p_cell_1": 1}),
    "step_consistent": ("the same with the consistent mass matrix (bs = d; without its CG solve)",
                        {"relocate_1": 1, "p2g_vertex_1": 1, "p2g_vertex_d": 1,
                         "p2g_cell_2": 1, "mass_matrix_d": 1, "g2p_vertex_d": 2,
                         "g2p_cell_1": 1}),
}


def combined(rows, label, n, parts, stat="best"):
    """Particles per second of doing each of ``parts`` (key -> count) once per particle."""
    t = sum(c * getattr(rows[k][1][label], stat) for k, c in parts.items())
    return n / t


def fmt(rate):
    return f"{rate / 1e6:.2f}" if rate < 1e7 else f"{rate / 1e6:.1f}"


def report(results, bw, args):
    lines = _report.header("Particle location and transfer kernels (bench_transfer.py)")
    lines += [f"- numpy copy bandwidth (read + write): {bw / 1e9:.1f} GB/s "
              f"({args.copy_mb:.0f} MB array, best of {max(args.repeats, 3)})",
              f"- {args.repeats} rounds after one warm-up call, each timing every operation "
              "of both particle orders once (machine noise spreads over all rows); rates in "
              "million particles per second (Mp/s) from the best and the median wall time; "
              "`cpu` from the best process CPU time (2-thread rows: both threads added)",
              f"- locate: displacement uniform in +-{args.displacement} cell widths per "
              "component; `moved` = fraction of particles that changed cell", ""]
    for d, (_lm, n, nc, ppc, moved, rows) in results.items():
        bpp = bytes_per_particle(d, ppc)
        lines += [f"### {d}D: {nc}^{d} cells, {ppc} particles per cell, {n:,} particles "
                  f"(periodic unit box; moved = " + ", ".join(f"{o} {m:.1%}"
                                                              for o, m in moved.items()) + ")",
                  ""]
        head = ["operation"]
        for o in args.orders:
            head += [f"{o} best", f"{o} median", f"{o} cpu"]
        head += ["B/particle", f"% of copy BW ({args.orders[0]} best)"]
        body = []
        for key, (what, t) in rows.items():
            r = [what]
            for o in args.orders:
                r += [fmt(n / t[o].best), fmt(n / t[o].median), fmt(n / t[o].best_cpu)]
            base = key.removeprefix("k_")
            b = bpp.get("locate" if base.startswith(("relocate", "walk")) else base)
            if b is None:
                r += ["", ""]
            else:
                rate = n / t[args.orders[0]].best
                r += [f"{b:.0f}", f"{100 * rate * b / bw:.1f}"]
            body.append(r)
        lines += [*_report.table(head, body), ""]
        lines += ["Combined (time per particle added up; target "
                  f"{TARGETS[d] / 1e6:.0f} Mp/s for the first row):", ""]
        head = ["combination", *(f"{o} best" for o in args.orders),
                *(f"{o} median" for o in args.orders), *(f"{o} cpu" for o in args.orders),
                "best / target (per order)"]
        body = []
        for name, (what, parts) in COMBOS.items():
            best = [combined(rows, o, n, parts) for o in args.orders]
            vs = ""
            if name == "target":
                r = [b / TARGETS[d] for b in best]
                vs = " / ".join(f"{x:.2f}" for x in r) + (" met" if min(r) >= 1 else " missed")
            body.append([what, *(fmt(b) for b in best),
                         *(fmt(combined(rows, o, n, parts, "median")) for o in args.orders),
                         *(fmt(combined(rows, o, n, parts, "best_cpu")) for o in args.orders),
                         vs])
        lines += [*_report.table(head, body), ""]
    lines += [f"- load average at end: {_report.load_average()}", ""]
    return lines


def main():
    args = ARGS
    if MPI.COMM_WORLD.size > 1:
        sys.exit("bench_transfer.py is a one-core benchmark: run it without mpirun")
    bw = copy_bandwidth(args.copy_mb, args.repeats)
    print(f"copy bandwidth {bw / 1e9:.1f} GB/s", flush=True)
    results = {}
    for d in args.dims:
        lm, store0, nc, ppc = make_case(d, args.quick)
        n = len(store0)
        cases, moved, mats = {}, {}, []
        for order in args.orders:
            if order == "sorted":
                store = reorder(store0, np.arange(n))
            elif order == "shuffled":
                store = reorder(store0, np.random.default_rng(5).permutation(n))
            else:
                raise SystemExit(f"unknown order {order!r} (sorted, shuffled)")
            cases[order], moved[order], m = operations(lm, store, d, args)
            mats += m
        rows = run_rounds(cases, args)
        for mat in mats:
            mat.destroy()
        print(f"{d}D: done", flush=True)
        results[d] = (lm, n, nc, ppc, moved, rows)
    lines = report(results, bw, args)
    print("\n".join(lines))
    write = not args.no_write and (args.results is not None or not args.quick)
    if write:
        path = _report.Path(args.results) if args.results else _report.RESULTS
        _report.write_section("bench_transfer", lines, path)
        print(f"written to {path}")


if __name__ == "__main__":
    main()
