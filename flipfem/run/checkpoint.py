"""Checkpoints: the whole state of a run in one HDF5 file, to continue it bit for bit.

A checkpoint ``RUN_DIR/checkpoints/ckpt_<step>.h5`` (``step`` zero-padded to 9 digits) holds

* attributes of the root: ``format`` (:data:`FORMAT`), ``version``, ``step``, ``time``,
  ``dt`` (the last step's), ``ranks`` (the MPI size that wrote it), ``scene`` (the effective
  scene as TOML), ``flipfem`` (the version), ``reason`` (why it was written) and ``state``
  (JSON: the run's scalars carried across steps, e.g. the running resistive helicity);
* ``rank_<r>/particles/<name>``: every per-particle array of rank r's store (core arrays and
  extras: moments, volumes, tracer), in the rank's order (the attribute ``order`` of each
  group lists the names in the store's order);
* ``rank_<r>/arrays/<name>``: other per-rank state (the resistive term's sustained current J0);
* ``run/...``: what the run loop carries (rank 0): the growth-fit history, the snapshot
  records so far, the steps already written to fields/particles.

The particle order and every carried array are restored exactly, so a continued run computes
the same floating-point numbers as an uninterrupted one on the same number of ranks (a
checkpoint refuses another rank count) when DOLFINx partitions the mesh as before. Its graph
partitioner need not (KH 32 x 32 on 2 ranks: three restarts out of three were cut otherwise):
each rank's cells and vertices are recorded by logical id, and :func:`repartition` then moves
the particles and vertex arrays to the ranks that own them now (the run continues to
round-off; the run log says so). Writing gathers everything to rank 0
(a collective call), which writes ``ckpt_<step>.h5.tmp`` and renames it: a checkpoint file is
either complete or absent. The newest ``keep`` checkpoints are kept.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

FORMAT = "flipfem-checkpoint"
VERSION = 1
FOLDER = "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint cannot be read or does not fit this run (one line for the user)."""


def path_for(folder: Path, step: int) -> Path:
    return Path(folder) / FOLDER / f"ckpt_{step:09d}.h5"


def list_checkpoints(folder: Path) -> list[Path]:
    """The complete checkpoints of a run folder, oldest first."""
    d = Path(folder) / FOLDER
    return sorted(d.glob("ckpt_*.h5")) if d.is_dir() else []


def latest(path: Path) -> Path:
    """The checkpoint to restart from: ``path`` itself if it is a checkpoint file, else the
    newest checkpoint of the run folder ``path``."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such run folder or checkpoint file")
    found = list_checkpoints(path)
    if not found:
        raise CheckpointError(f"{path}: no checkpoint in {path / FOLDER}/ (was the run started "
                              "with output.checkpoint_every or checkpoint_seconds?)")
    return found[-1]


def write(folder: Path, step: int, attrs: dict, per_rank: dict[str, dict[str, np.ndarray]],
          run_arrays: dict[str, np.ndarray] | None = None, keep: int = 2,
          comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[Path, float, int]:
    """Write one checkpoint (collective; rank 0 writes).

    Args:
        attrs: root attributes (scalars and strings; ``state`` a JSON-able dict).
        per_rank: this rank's groups, e.g. ``{"particles": store.arrays(), "arrays": {...}}``.
        run_arrays: rank 0's run-loop arrays (name -> array, names may contain '/').
        keep: checkpoints kept after this one is in place.

    Returns:
        (path, seconds, bytes).
    """
    import h5py

    t0 = time.perf_counter()
    gathered = comm.gather(per_rank, root=0)
    path = path_for(folder, step)
    size = 0
    error = None
    if comm.rank == 0:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            with h5py.File(tmp, "w") as f:
                f.attrs["format"] = FORMAT
                f.attrs["version"] = VERSION
                f.attrs["ranks"] = comm.size
                f.attrs["step"] = step
                for k, v in attrs.items():
                    f.attrs[k] = json.dumps(v) if isinstance(v, dict | list) else v
                for r, groups in enumerate(gathered):
                    for gname, arrays in groups.items():
                        g = f.create_group(f"rank_{r}/{gname}")
                        g.attrs["order"] = json.dumps(list(arrays))  # HDF5 sorts names
                        for name, a in arrays.items():
                            g.create_dataset(name, data=np.asarray(a))
                for name, a in (run_arrays or {}).items():
                    f.create_dataset(f"run/{name}", data=np.asarray(a))
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
            size = path.stat().st_size
            for old in list_checkpoints(folder)[:-keep]:
                old.unlink()
        except OSError as e:
            error = f"cannot write checkpoint {path}: {e}"
    error = comm.bcast(error, root=0)
    if error:
        raise OSError(error)
    return path, time.perf_counter() - t0, comm.bcast(size, root=0)


def read(path: Path, comm: MPI.Comm = MPI.COMM_WORLD) -> dict:
    """Read a checkpoint (collective): ``attrs`` (with ``state`` decoded), this rank's
    ``particles`` and ``arrays``, and (on every rank) ``run`` arrays.

    Raises:
        CheckpointError: not a checkpoint, or written on another number of ranks.
    """
    import h5py

    out = error = None
    parts = None
    if comm.rank == 0:
        try:
            with h5py.File(path, "r") as f:
                if f.attrs.get("format") != FORMAT:
                    raise CheckpointError(f"{path}: not a flipfem checkpoint")
                attrs = {k: (v.item() if isinstance(v, np.generic) else v)
                         for k, v in f.attrs.items()}
                attrs["state"] = json.loads(attrs.get("state", "{}"))
                if attrs["ranks"] != comm.size:
                    raise CheckpointError(
                        f"{path}: written on {attrs['ranks']} MPI rank(s); restart on the same "
                        f"number (mpirun -n {attrs['ranks']}), not {comm.size}")
                parts = []
                for r in range(comm.size):
                    g = f[f"rank_{r}"]
                    parts.append({name: {k: g[name][k][()]
                                          for k in json.loads(g[name].attrs["order"])}
                                   for name in g})
                run = {}
                if "run" in f:
                    f["run"].visititems(lambda k, v: run.__setitem__(k, v[()])
                                        if isinstance(v, h5py.Dataset) else None)
                out = {"attrs": attrs, "run": run}
        except CheckpointError as e:
            error = str(e)
        except (OSError, KeyError) as e:
            error = f"{path}: unreadable checkpoint ({e})"
    error = comm.bcast(error, root=0)
    if error:
        raise CheckpointError(error)
    mine = comm.scatter(parts, root=0)
    out = comm.bcast(out, root=0)
    out["particles"] = mine.get("particles", {})
    out["arrays"] = mine.get("arrays", {})
    return out


def repartition(lm, store, arrays: dict) -> tuple[bool, dict]:
    """Fit a checkpoint's per-rank state to this run's mesh partition (collective).

    DOLFINx's graph partitioner need not cut a mesh the same way in two runs (KH 32 x 32 on 2
    ranks: three restarts out of three got another partition, their particles' cell indices
    then pointed at other cells and the kinetic energy came out 16 % low). A checkpoint holds
    each rank's owned cells and vertices by logical id (``cell_logical``, ``dof_logical``);
    where any rank's differ from this run's, the particles are sent to the ranks owning their
    cells (their cells, natural coordinates and positions are unchanged: the same logical
    cell) and the vertex arrays (J0, the helicity potential) are taken by logical vertex. The
    continued run is then the same computation in another summation order (round-off), not
    bit for bit. A checkpoint without the ids (written before they were recorded) is checked
    instead: each particle's cell and natural coordinates must give back its position.

    Returns:
        whether the partition differed, and the arrays fitted to this partition.

    Raises:
        CheckpointError: an old checkpoint whose partition differs from this run's.
    """
    from flipfem.geometry import natural
    from flipfem.particles import store as particles

    comm = lm.comm
    if "cell_logical" not in arrays:
        x = natural.push_forward(lm.vertex_coords, lm.cell_vertices, store.cell, store.xi) \
            if len(store) and int(store.cell.max()) < lm.num_owned else None
        ok = x is not None and np.allclose(x, store.x, rtol=0.0, atol=1e-9 * lm.X.ptp()) \
            if len(store) else True
        if not comm.allreduce(bool(ok), op=MPI.LAND):
            raise CheckpointError("the checkpoint was written on another mesh partition and "
                                  "does not record its cells by logical id: it cannot be "
                                  "continued on this one")
        return False, arrays
    same = np.array_equal(np.asarray(arrays["cell_logical"]), np.asarray(lm.cell_logical))
    if comm.allreduce(same, op=MPI.LAND):
        return False, arrays
    old_cells = np.asarray(arrays["cell_logical"], dtype=np.int64)
    store.cell = old_cells[store.cell]      # logical ids, as the migration expects them
    particles._migrate(lm, store, np.zeros(4, dtype=np.int64))
    old_dofs = np.asarray(arrays["dof_logical"], dtype=np.int64)
    out = dict(arrays)
    n_owned = lm.Q1.dofmap.index_map.size_local
    if "J0" in arrays:            # local (owned, then ghost) vertex rows
        a = np.asarray(arrays["J0"])
        out["J0"] = _by_logical(comm, old_dofs, a[: old_dofs.size], lm.dof_logical).reshape(
            (len(lm.dof_logical), *a.shape[1:]))
    if "helicity_potential" in arrays:  # a blocked PETSc array: values per owned vertex
        a = np.asarray(arrays["helicity_potential"])
        out["helicity_potential"] = _by_logical(
            comm, old_dofs, a.reshape(old_dofs.size, -1), lm.dof_logical[:n_owned]).ravel()
    out["cell_logical"] = np.asarray(lm.cell_logical)
    out["dof_logical"] = np.asarray(lm.dof_logical[:n_owned])
    return True, out


def _by_logical(comm, old_ids: np.ndarray, values: np.ndarray, new_ids: np.ndarray):
    """values (rows keyed by ``old_ids`` on each rank) at ``new_ids``, through a replicated
    table of all ranks' rows (collective; a restart's one-off cost)."""
    v = np.asarray(values).reshape(len(old_ids), -1)
    ids = np.concatenate(comm.allgather(np.asarray(old_ids, dtype=np.int64)))
    vals = np.concatenate(comm.allgather(v))
    table = np.full((int(ids.max()) + 1 if ids.size else 0, v.shape[1]), np.nan)
    table[ids] = vals
    return table[np.asarray(new_ids, dtype=np.int64)]
