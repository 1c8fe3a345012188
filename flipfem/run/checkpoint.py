"""Checkpoints: the whole state of a run in one HDF5 file, to continue it bit for bit.

A checkpoint ``RUN_DIR/checkpoints/ckpt_<step>.h5`` (``step`` zero-padded to 9 digits) holds

* attributes of the root: ``format`` (:data:`FORMAT`), ``version``, ``step``, ``time``,
  ``dt`` (the last step's), ``ranks`` (the MPI size that wrote it), ``scene`` (the effective
  scene as TOML) and ``scene_sha256`` (its hash), ``mesh_cells`` and ``mesh_sha256`` (the
  mesh signature: :func:`mesh_signature`), ``flipfem`` (the version), ``reason`` (why it was
  written), ``state`` (JSON: the run's scalars carried across steps, e.g. the running
  resistive helicity) and ``attrs_sha256`` (a SHA-256 of all the others);
* ``rank_<r>/particles/<name>``: every per-particle array of rank r's store (core arrays,
  the particle ids among them, and extras: moments, volumes, tracer), in the rank's order
  (the attribute ``order`` of each group lists the names in the store's order); the next
  free particle id is in ``state`` (``next_particle_id``), so that a restart, on any number
  of ranks, gives the new particles the ids the uninterrupted run would;
* ``rank_<r>/arrays/<name>``: other per-rank state (the resistive term's sustained current J0,
  the 3D helicity diagnostic's vector potential, the step predictor's last change
  ``predictor_du``, the phi the last projection started from ``projection_guess``, the
  snapshots' sampling generator) and the
  rank's owned cells and vertices by logical id (``cell_logical``, ``dof_logical``);
* ``run/...``: what the run loop carries (rank 0): the growth-fit history, the snapshot
  records so far, the steps already written to fields/particles.

The particle order and every carried array are restored exactly, so a continued run computes
the same floating-point numbers as an uninterrupted one on the same number of ranks when
DOLFINx partitions the mesh as before. Its graph partitioner need not (KH 32 x 32 on 2 ranks:
three restarts out of three were cut otherwise): each rank's cells and vertices are recorded
by logical id, and :func:`repartition` then moves the particles and vertex arrays to the ranks
that own them now (the run continues to round-off; the run log says so). The same ids let a
checkpoint written on N ranks continue on any other number M (:func:`fit`): each rank reads
the groups :func:`groups_of` gives it (rank r: groups r, r + M, ...), the particles go to the
owners of their logical cells and the vertex arrays are taken by logical vertex; what is not
per rank (time, step, dt, the resistive helicity change, the growth history, the snapshot
records and schedule, the steps dumped) is in the root attributes and ``run/``. Such a run
continues to round-off where its solves converge to round-off; at looser tolerances it differs
from the uninterrupted one at the solver tolerances, as runs on N and on M ranks do (the AMG
preconditioners coarsen each rank's part of the mesh). Writing
gathers everything to rank 0 (a collective call), which builds the HDF5 file in memory and
writes its image to ``ckpt_<step>.h5.tmp``, flushed and renamed: a checkpoint file is either
complete or absent. A write the full disk refuses (ENOSPC, EDQUOT) removes the ``.tmp`` and
leaves the previous checkpoints as they were (:class:`flipfem.run.io.DiskFull` on every
rank); HDF5 itself never meets the full disk (an HDF5 file whose close failed cannot be
closed, and crashes the interpreter as it exits). The image costs rank 0 the checkpoint's size
in memory while it is written and about 0.5 ms of CPU per MB (38 MB of particle arrays: 2.2
ms/MB against 1.65 for HDF5 writing to the file itself). The newest ``keep`` checkpoints are
kept.

A checkpoint is verified before a restart does any expensive work (:func:`read`,
:func:`check_fits`): every array against its checksum, the attributes against theirs, the step
against the file name, the scene against the run folder's ``scene.toml`` (but for the keys a
restart may change) and the mesh signature against the mesh the scene describes now (a gmsh
file changed since). A flipped mantissa byte otherwise restarts silently with other numbers,
an exponent flip fails later (a failed step, or a traceback after the compile), and another
scene's checkpoint dropped into a folder continues that scene there. Version 1 checkpoints
(without checksums and signature) are still read; only their scene and step are checked.

The arrays' checksums are HDF5's Fletcher-32 filter on equal row chunks of at most 1 MB,
checked by HDF5 itself as it reads (a SHA-256 attribute for the arrays HDF5 cannot chunk:
scalars, empty arrays). Fletcher-32 is the cheaper of the two. Measured CPU time per MB of
particle arrays (120 MB, 1e6 particles; best of 7, h5py 3.7, HDF5 1.10, on 2 shared cores):
unchecked 0.33 ms to write and 0.29 ms to read; Fletcher-32 adds 0.3 ms to each, a SHA-256 per
array (hashlib, with the CPU's SHA instructions) 0.65 ms to each. h5py's own chunk guess for
an (n, 3) array is one column wide and adds 1.0 ms (write) and 0.8 ms (read): hence the row
chunks. Through :func:`write` and :func:`read` (the gather and scatter included, 136 MB): write
no slower than unchecked (1.9 against 2.4-2.7 ms/MB, measured when HDF5 wrote the file itself:
the in-memory image described above adds about 0.5), read 2.05 against 1.8 ms/MB. Fletcher-32
catches every changed byte of an array; it is a checksum against damage, not a signature
against a deliberate change.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from io import BytesIO
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem.run import io

FORMAT = "flipfem-checkpoint"
VERSION = 2
FOLDER = "checkpoints"
#: the folder of a run folder that holds the later checkpoints a rewinding restart replaced
SUPERSEDED = "superseded"
#: rows of one chunk of a checksummed array: about this many bytes
CHUNK_BYTES = 1 << 20


class CheckpointError(ValueError):
    """A checkpoint cannot be read or does not fit this run (one line for the user)."""


def path_for(folder: Path, step: int) -> Path:
    return Path(folder) / FOLDER / f"ckpt_{step:09d}.h5"


def step_of(path: Path) -> int | None:
    """The step a checkpoint's file name gives (``ckpt_<step>.h5``), or None."""
    m = re.fullmatch(r"ckpt_(\d+)\.h5", Path(path).name)
    return int(m[1]) if m else None


def list_checkpoints(folder: Path) -> list[Path]:
    """The complete checkpoints of a run folder, oldest first."""
    d = Path(folder) / FOLDER
    return sorted(d.glob("ckpt_*.h5")) if d.is_dir() else []


def folder_of(path: Path) -> Path:
    """The run folder a checkpoint file belongs to: the folder of its ``checkpoints/``, else
    the folder it lies in."""
    path = Path(path)
    return path.parent.parent if path.parent.name == FOLDER else path.parent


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


def mesh_signature(X: np.ndarray) -> dict:
    """The root attributes ``mesh_cells`` (the logical cell counts) and ``mesh_sha256`` (of
    the structured vertex array X, shape (nx+1, ny+1[, nz+1], d), as float64)."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    return {"mesh_cells": np.array(X.shape[:-1], dtype=np.int64) - 1,
            "mesh_sha256": _sha256(X)}


def write(folder: Path, step: int, attrs: dict, per_rank: dict[str, dict[str, np.ndarray]],
          run_arrays: dict[str, np.ndarray] | None = None, keep: int = 2,
          comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[Path, float, int]:
    """Write one checkpoint (collective; rank 0 writes).

    Args:
        attrs: root attributes (scalars, strings and arrays; ``state`` a JSON-able dict);
            ``scene_sha256`` is added from ``scene``; a run adds its :func:`mesh_signature`.
        per_rank: this rank's groups, e.g. ``{"particles": store.arrays(), "arrays": {...}}``.
        run_arrays: rank 0's run-loop arrays (name -> array, names may contain '/').
        keep: checkpoints kept after this one is in place.

    Returns:
        (path, seconds, bytes).

    Raises:
        flipfem.run.io.DiskFull: the disk or the quota is full (on every rank; the temporary
            file is removed and the previous checkpoints are as they were).
        OSError: another failure of the write (on every rank).
    """
    import h5py

    t0 = time.perf_counter()
    gathered = comm.gather(per_rank, root=0)
    path = path_for(folder, step)
    size = 0
    error = None
    if comm.rank == 0:
        try:
            # built in memory, then written as one file image: HDF5 never meets a full disk
            # (an HDF5 file whose close failed cannot be closed again, and crashes the
            # interpreter's exit)
            image = BytesIO()
            with h5py.File(image, "w") as f:
                f.attrs["format"] = FORMAT
                f.attrs["version"] = VERSION
                f.attrs["ranks"] = comm.size
                f.attrs["step"] = step
                for k, v in attrs.items():
                    f.attrs[k] = json.dumps(v) if isinstance(v, dict | list) else v
                if "scene" in attrs:
                    f.attrs["scene_sha256"] = _sha256(str(attrs["scene"]).encode())
                for r, groups in enumerate(gathered):
                    for gname, arrays in groups.items():
                        g = f.create_group(f"rank_{r}/{gname}")
                        g.attrs["order"] = json.dumps(list(arrays))  # HDF5 sorts names
                        for name, a in arrays.items():
                            _put(g, name, a)
                for name, a in (run_arrays or {}).items():
                    _put(f, f"run/{name}", a)
                f.attrs["attrs_sha256"] = _attrs_sha256(f.attrs)   # as they read back
            del gathered
            path.parent.mkdir(parents=True, exist_ok=True)
            # ckpt_<step>.h5.tmp, flushed to the disk, renamed: complete or absent; a failed
            # write removes the .tmp and leaves the previous checkpoints as they were
            io.write_whole(path, lambda fh: fh.write(image.getbuffer()))
            size = path.stat().st_size
            for old in list_checkpoints(folder)[:-keep]:
                old.unlink()
        except io.DiskFull as e:
            error = e
        except (OSError, RuntimeError) as e:   # h5py: a failed close is a RuntimeError
            error = "cannot write checkpoint {}: {}".format(path, " ".join(str(e).split())[:300])
    error = comm.bcast(error, root=0)
    if isinstance(error, io.DiskFull):
        raise error
    if error:
        raise OSError(error)
    return path, time.perf_counter() - t0, comm.bcast(size, root=0)


def _put(group, name: str, a) -> None:
    """An array as a dataset with its checksum: Fletcher-32 over row chunks of about
    :data:`CHUNK_BYTES`, or a SHA-256 attribute where HDF5 cannot chunk (scalar, empty)."""
    a = np.asarray(a)
    if a.ndim and a.size:
        chunks = -(-a.nbytes // CHUNK_BYTES)          # equal chunks: the last one is not
        rows = -(-len(a) // chunks)                   # mostly empty space in the file
        group.create_dataset(name, data=a, chunks=(rows, *a.shape[1:]), fletcher32=True)
    else:
        group.create_dataset(name, data=a).attrs["sha256"] = _sha256(a)


def _get(ds, path: Path):
    """A dataset's array, its checksum verified.

    Raises:
        CheckpointError: the checksum fails (naming the array).
    """
    damaged = CheckpointError(f"{path}: the array {ds.name} fails its checksum (the file is "
                              "damaged: restart from another checkpoint)")
    try:
        a = ds[()]
    except OSError as e:
        if ds.fletcher32:
            raise damaged from None
        raise CheckpointError(f"{path}: unreadable checkpoint ({ds.name}: {e})") from None
    want = ds.attrs.get("sha256")
    if want is not None and _sha256(np.asarray(a)) != want:
        raise damaged
    return a


def _sha256(data) -> str:
    """SHA-256 of bytes, or of an array's dtype, shape and bytes."""
    if isinstance(data, np.ndarray):
        h = hashlib.sha256(f"{data.dtype.str}{data.shape}".encode())
        h.update(np.ascontiguousarray(data).data)
        return h.hexdigest()
    return hashlib.sha256(data).hexdigest()


def _plain(v):
    """An attribute value as h5py gives it back, as a JSON-able value."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v.decode() if isinstance(v, bytes) else v


def _attrs_sha256(attrs) -> str:
    """SHA-256 of the root attributes (but ``attrs_sha256``), names sorted."""
    items = {k: _plain(v) for k, v in attrs.items() if k != "attrs_sha256"}
    return _sha256(json.dumps(items, sort_keys=True).encode())


def groups_of(written: int, rank: int, size: int) -> list[int]:
    """The rank groups of a checkpoint written on ``written`` ranks that rank ``rank`` of
    ``size`` reads: group g goes to rank g % size (on as many ranks as wrote it: its own)."""
    return list(range(rank, written, size))


def read(path: Path, comm: MPI.Comm = MPI.COMM_WORLD) -> dict:
    """Read a checkpoint, verified (collective), on any number of ranks.

    Rank 0 checks the root attributes and reads the ``run`` arrays (given to every rank);
    then each rank opens the file and reads, verified, only the rank groups
    :func:`groups_of` gives it: a checkpoint written on N ranks and read on M, rank r holds
    groups r, r + M, ... (at most ceil(N / M) of them, none where r >= N). Measured
    (tracemalloc, 3 ranks, 200,000 particles a rank, 23 MB of particle arrays a group): a
    peak of 25 MB on every rank; rank 0 reading all groups and scattering them, as before,
    peaked at 225 MB on rank 0 (51 MB on the others).

    Returns:
        ``attrs`` (with ``state`` decoded), ``run``, ``parts`` (the groups read: a list of
        ``{"group": g, "particles": {...}, "arrays": {...}}``, the particle arrays in the
        store's order), ``fields`` (the particle arrays' names in that order, with dtype and
        trailing shape: what an empty store holds), and ``particles`` and ``arrays``: this
        rank's own group where N = M, else empty (:func:`fit` builds this rank's store from
        ``parts`` and fits the arrays).

    Raises:
        CheckpointError: not a checkpoint, damaged (an array or the attributes fail their
            checksum, unreadable), a step other than its file name's.
    """
    import h5py

    path = Path(path)
    out = error = None
    if comm.rank == 0:
        try:
            with h5py.File(path, "r") as f:
                if f.attrs.get("format") != FORMAT:
                    raise CheckpointError(f"{path}: not a flipfem checkpoint")
                attrs = {k: _plain(v) for k, v in f.attrs.items()}
                _check_attrs(path, attrs)
                written = int(attrs["ranks"])
                missing = [r for r in range(written) if f"rank_{r}" not in f]
                if missing:
                    raise CheckpointError(f"{path}: written on {written} rank(s) but holds no "
                                          f"group rank_{missing[0]} (the file is damaged)")
                fields = []
                if "particles" in f["rank_0"]:
                    g = f["rank_0/particles"]
                    fields = [(k, g[k].dtype.str, g[k].shape[1:])
                              for k in json.loads(g.attrs["order"])]
                run = {}
                if "run" in f:
                    f["run"].visititems(lambda k, v: run.__setitem__(k, _get(v, path))
                                        if isinstance(v, h5py.Dataset) else None)
                out = {"attrs": attrs, "run": run, "fields": fields}
        except CheckpointError as e:
            error = str(e)
        except (OSError, KeyError, ValueError) as e:
            error = f"{path}: unreadable checkpoint ({e})"
    error = comm.bcast(error, root=0)
    if error:
        raise CheckpointError(error)
    out = comm.bcast(out, root=0)
    written = int(out["attrs"]["ranks"])
    parts = []
    try:
        with h5py.File(path, "r") as f:
            for r in groups_of(written, comm.rank, comm.size):
                g = f[f"rank_{r}"]
                part = {name: {k: _get(g[name][k], path)
                               for k in json.loads(g[name].attrs["order"])} for name in g}
                parts.append({"group": r, "particles": part.get("particles", {}),
                              "arrays": part.get("arrays", {})})
    except CheckpointError as e:
        error = str(e)
    except (OSError, KeyError, ValueError) as e:
        error = f"{path}: unreadable checkpoint ({e})"
    error = next((e for e in comm.allgather(error) if e), None)
    if error:
        raise CheckpointError(error)
    out["parts"] = parts
    own = parts[0] if written == comm.size else {}
    out["particles"] = own.get("particles", {})
    out["arrays"] = own.get("arrays", {})
    return out


def _check_attrs(path: Path, attrs: dict) -> None:
    """The root attributes' checksum (version 2), ``state`` decoded in place, the step
    against the file name's and the state's.

    Raises:
        CheckpointError: naming what failed.
    """
    version = attrs.get("version", 1)
    if version > VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version}, newer than this "
                              f"flipfem's ({VERSION})")
    if version >= 2 and attrs.get("attrs_sha256") != _attrs_sha256(attrs):
        raise CheckpointError(f"{path}: the attributes (step, time, scene, state) fail their "
                              "checksum (the file is damaged: restart from another checkpoint)")
    if version >= 2 and "scene" in attrs and attrs.get("scene_sha256") != _sha256(
            str(attrs["scene"]).encode()):
        raise CheckpointError(f"{path}: the scene fails its hash (the file is damaged)")
    attrs["state"] = json.loads(attrs.get("state", "{}"))
    named = step_of(path)
    if named is not None and named != attrs["step"]:
        raise CheckpointError(f"{path}: holds step {attrs['step']}, not step {named} as its "
                              "name says (renamed, or copied from another run?)")
    sim_step = attrs["state"].get("sim", {}).get("step", attrs["step"])
    if sim_step != attrs["step"]:
        raise CheckpointError(f"{path}: its state is of step {sim_step}, its attributes of "
                              f"step {attrs['step']}")


def check_fits(path: Path, attrs: dict, scene, safe, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Refuse (collective) a checkpoint that is not of the run it is to continue: its scene
    differs from its run folder's ``scene.toml`` (:func:`folder_of`, where there is one) in a
    key outside ``safe`` (the keys a restart may change), or its mesh signature from the mesh
    ``scene`` (the checkpoint's scene) describes now (a gmsh file changed since).

    Raises:
        CheckpointError: one line, naming the file and what differs.
    """
    problem = None
    if comm.rank == 0:
        try:
            _check_scene(Path(path), attrs, safe)
            _check_mesh(Path(path), attrs, scene)
        except CheckpointError as e:
            problem = str(e)
    problem = comm.bcast(problem, root=0)
    if problem:
        raise CheckpointError(problem)


def _check_scene(path: Path, attrs: dict, safe) -> None:
    """The checkpoint's scene against its run folder's scene.toml, both validated (defaults
    filled in, so that a key left out of one is not a difference), but for the keys ``safe``.
    """
    import tomllib

    from flipfem import scene as scn
    from flipfem.options import SceneError

    toml = folder_of(path) / "scene.toml"
    if not toml.is_file():
        return
    try:
        theirs = scn.validate(tomllib.loads(toml.read_text()), str(toml), check_files=False)
        ours = scn.validate(tomllib.loads(attrs["scene"]), str(path), check_files=False)
    except (SceneError, tomllib.TOMLDecodeError, OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{toml} cannot be read to check {path} against it: "
                              f"{' '.join(str(e).split())}") from None
    a, b = _flat(ours.to_dict()), _flat(theirs.to_dict())
    differ = sorted(k for k in a.keys() | b.keys() if k not in safe and a.get(k) != b.get(k))
    if differ:
        k = differ[0]
        raise CheckpointError(
            f"{path}: not a checkpoint of the run in {toml.parent} (another scene): {k} is "
            f"{a.get(k)!r} in it, {b.get(k)!r} in {toml.name}"
            + (f" (and {len(differ) - 1} more key(s) differ)" if len(differ) > 1 else ""))


def _flat(d: dict) -> dict:
    """``{section: {key: value}}`` as ``{"section.key": value}``."""
    return {f"{section}.{key}": v for section, table in d.items() for key, v in table.items()}


def _check_mesh(path: Path, attrs: dict, scene) -> None:
    """The checkpoint's mesh signature against that of the vertices ``scene`` gives now (a box:
    computed; gmsh: read from its file, which may have been rewritten since)."""
    if "mesh_sha256" not in attrs:      # version 1
        return
    from flipfem.geometry import mesh

    try:
        X = mesh.vertices_from_scene(scene)
    except Exception as e:  # gmsh raises plain Exception; any failure is the one line
        raise CheckpointError(f"{path}: cannot build its scene's mesh to check it "
                              f"({' '.join(str(e).split())})") from None
    now = mesh_signature(X)
    cells = [int(n) for n in np.atleast_1d(attrs["mesh_cells"])]
    if cells != now["mesh_cells"].tolist():
        raise CheckpointError(f"{path}: written on a mesh of {'x'.join(map(str, cells))} cells; "
                              f"its scene gives {'x'.join(map(str, now['mesh_cells']))} now")
    if attrs["mesh_sha256"] != now["mesh_sha256"]:
        raise CheckpointError(f"{path}: its mesh's vertices differ from those its scene gives "
                              f"now (mesh.file {scene.mesh.file} changed since?)"
                              if scene.mesh.kind in ("gmsh", "meshio") else
                              f"{path}: its mesh's vertices differ from those its scene gives")


def supersede(folder: Path, step: int, diagnostics: Path | None = None) -> Path | None:
    """Move the checkpoints after ``step`` out of a run folder that a restart rewinds to
    ``step`` (rank 0): into ``RUN_DIR/superseded/after_step_<step>/checkpoints/``, with a copy
    of the ``diagnostics`` file they belong to and the scene of the newest as ``scene.toml``,
    so that the later timeline can still be continued into a new folder
    (``flipfem run --restart RUN_DIR/superseded/after_step_<step> --out NEW``). Left behind,
    the newest of them would be the folder's next restart point, and the diagnostics rows
    between would be missing. Returns that folder, or None where no checkpoint lies after
    ``step``."""
    import shutil

    import h5py

    later = [p for p in list_checkpoints(folder)
             if step_of(p) is not None and step_of(p) > step]
    if not later:
        return None
    base = Path(folder) / SUPERSEDED / f"after_step_{step}"
    dest, i = base, 1
    while dest.exists():
        i += 1
        dest = base.with_name(f"{base.name}-{i}")
    (dest / FOLDER).mkdir(parents=True)
    try:
        with h5py.File(later[-1], "r") as f:
            (dest / "scene.toml").write_text(str(_plain(f.attrs["scene"])))
    except (OSError, KeyError):
        pass
    if diagnostics is not None and Path(diagnostics).is_file():
        shutil.copyfile(diagnostics, dest / "diagnostics.csv")
    for p in later:
        os.replace(p, dest / FOLDER / p.name)
    return dest


def repartition(lm, store, arrays: dict) -> tuple[bool, dict]:
    """Fit a checkpoint's per-rank state to this run's mesh partition (collective).

    DOLFINx's graph partitioner need not cut a mesh the same way in two runs (KH 32 x 32 on 2
    ranks: three restarts out of three got another partition, their particles' cell indices
    then pointed at other cells and the kinetic energy came out 16 % low). A checkpoint holds
    each rank's owned cells and vertices by logical id (``cell_logical``, ``dof_logical``);
    where any rank's differ from this run's, the particles are sent to the ranks owning their
    cells (their cells, natural coordinates and positions are unchanged: the same logical
    cell) and the vertex arrays (J0, the helicity potential, the step predictor's history)
    are taken by logical vertex. The continued run is then the same computation in another
    summation order (round-off), not bit for bit. A checkpoint without the ids (written
    before they were recorded) is checked instead: each particle's cell and natural
    coordinates must give back its position.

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
    return True, {**arrays, **_vertex_arrays(lm, [arrays])}


def fit(lm, ck: dict):
    """This rank's particle store and arrays from a checkpoint :func:`read` gave
    (collective), fitted to this run's mesh partition and number of ranks.

    Written on as many ranks as this run has, the rank's own group is taken as it is
    (:func:`repartition`: bit for bit where the mesh is partitioned as before). Written on N
    ranks and continued on M != N, each rank holds the groups :func:`groups_of` gave it: their
    particles' cells become logical cells (each group's ``cell_logical``), the particles go
    to the ranks owning those cells (positions, natural coordinates and every carried array
    unchanged), and the vertex arrays (J0, the helicity potential, the step predictor's
    history) are taken by logical vertex from all groups' owned rows (``dof_logical``). The
    snapshots' sampling generator of rank r is group r's (a rank r >= N starts its own, as a
    new run's rank r would). The particles keep their ids (a checkpoint from before the ids
    gets new ones: :func:`_carry_ids`).

    Returns:
        (store, arrays, moved): ``moved`` None where nothing moved, else what differs (for
        the run log: "the mesh is partitioned otherwise ..." or "written on N rank(s)").

    Raises:
        CheckpointError: written on another number of ranks, or another mesh partition,
            before the cells were recorded by logical id.
    """
    from flipfem.particles import store as particles

    comm = lm.comm
    written = int(ck["attrs"]["ranks"])
    has_ids = any(name == "id" for name, _, _ in ck["fields"])
    if written == comm.size:
        store = _store(ck["parts"][0]["particles"])
        moved, arrays = repartition(lm, store, ck["parts"][0]["arrays"])
        _carry_ids(lm, store, has_ids)
        return store, arrays, ("the mesh is partitioned otherwise than when the checkpoint "
                               "was written" if moved else None)
    parts = ck["parts"]
    if not comm.allreduce(all("cell_logical" in p["arrays"] for p in parts), op=MPI.LAND):
        raise CheckpointError(
            f"the checkpoint was written on {written} MPI rank(s) and does not record its cells "
            f"by logical id: restart it on {written} (mpirun -n {written}), not {comm.size}")
    merged = {}
    for name, dtype, shape in ck["fields"]:
        if name == "cell":        # logical ids, as the migration expects them
            rows = [np.asarray(p["arrays"]["cell_logical"], dtype=np.int64)[
                np.asarray(p["particles"]["cell"])] for p in parts]
            dtype = np.int64
        else:
            rows = [np.asarray(p["particles"][name]) for p in parts]
        merged[name] = (np.concatenate(rows) if rows
                        else np.empty((0, *shape), dtype=np.dtype(dtype)))
    store = _store(merged)
    particles._migrate(lm, store, np.zeros(4, dtype=np.int64))
    _carry_ids(lm, store, has_ids)
    arrays = _vertex_arrays(lm, [p["arrays"] for p in parts])
    own = next((p for p in parts if p["group"] == comm.rank), None)
    if own is not None and "snapshot_rng" in own["arrays"]:
        arrays["snapshot_rng"] = own["arrays"]["snapshot_rng"]
    return store, arrays, f"the checkpoint was written on {written} rank(s)"


def _store(arrays: dict):
    """A particle store of named arrays (the core fields, the rest as extras, in order); the
    ids :data:`~flipfem.particles.store.NO_ID` where the checkpoint has none."""
    from flipfem.particles import store as particles

    return particles.ParticleStore(**{k: arrays.get(k) for k in particles.CORE_FIELDS},
                                   extra={k: v for k, v in arrays.items()
                                          if k not in particles.CORE_FIELDS})


def _carry_ids(lm, store, has_ids: bool) -> None:
    """The next free particle id of a restored store (collective): the largest id plus one
    (the run's own counter, in its state, replaces it: :meth:`Simulation.restore`). A
    checkpoint written before the particles had ids gets them now, numbered from 0 in the
    order of the logical cells and, within a cell, of the store."""
    from flipfem.particles import store as particles

    comm = lm.comm
    if comm.allreduce(bool(has_ids), op=MPI.LAND):
        store.next_id = particles.first_free_id(comm, store)
        return
    store.id, store.next_id = particles.number_new(
        comm, np.asarray(lm.cell_logical, dtype=np.int64)[store.cell], 0)


def _vertex_arrays(lm, old: list[dict]) -> dict:
    """The vertex arrays of the checkpoint groups ``old`` (this rank's; each with its
    ``dof_logical``) on this run's partition, by logical vertex (collective): J0 on the local
    (owned, then ghost) vertex rows; the helicity potential (a blocked PETSc array) and the
    step predictor's history on the owned ones; with this partition's ``cell_logical`` and
    ``dof_logical``."""
    comm = lm.comm
    n_owned = lm.Q1.dofmap.index_map.size_local
    out = {}
    for name, new_ids in (("J0", lm.dof_logical),
                          ("helicity_potential", lm.dof_logical[:n_owned]),
                          ("predictor_du", lm.dof_logical[:n_owned])):
        if not comm.allreduce(any(name in a for a in old), op=MPI.LOR):
            continue
        ids, rows = [], []
        for a in old:
            if name in a:
                i = np.asarray(a["dof_logical"], dtype=np.int64)
                v = np.asarray(a[name])
                # J0: local rows, owned first; the potential and the step predictor's
                # history: values per owned vertex
                v = v[: i.size] if name == "J0" else v.reshape(i.size, -1)
                ids.append(i)
                rows.append(v)
        tail = next(t for t in comm.allgather(rows[0].shape[1:] if rows else None)
                    if t is not None)
        k = np.concatenate(ids) if ids else np.empty(0, dtype=np.int64)
        v = np.concatenate(rows) if rows else np.empty((0, *tail))
        got = _by_logical(comm, k, v.reshape(len(k), int(np.prod(tail))), new_ids)
        out[name] = got.reshape((len(new_ids), *tail)) if name == "J0" else got.ravel()
    out["cell_logical"] = np.asarray(lm.cell_logical)
    out["dof_logical"] = np.asarray(lm.dof_logical[:n_owned])
    return out


def _by_logical(comm, old_ids: np.ndarray, values: np.ndarray, new_ids: np.ndarray):
    """values (rows keyed by ``old_ids`` on each rank, shape (len(old_ids), k)) at
    ``new_ids``, through a replicated table of all ranks' rows (collective; a restart's
    one-off cost)."""
    v = np.asarray(values, dtype=np.float64)
    ids = np.concatenate(comm.allgather(np.asarray(old_ids, dtype=np.int64)))
    vals = np.concatenate(comm.allgather(v))
    table = np.full((int(ids.max()) + 1 if ids.size else 0, v.shape[1]), np.nan)
    table[ids] = vals
    return table[np.asarray(new_ids, dtype=np.int64)]
