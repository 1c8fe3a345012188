"""Run output: the run folder, diagnostics.csv, XDMF grid fields, HDF5 particles, provenance.

A run folder holds

* ``scene.toml``: the effective scene (defaults filled in, ``--set`` overrides applied);
* ``versions.json``: :func:`versions`: the software versions (flipfem, its git commit and
  dirty flag, DOLFINx, basix, FFCx, UFL, PETSc, numpy, numba, h5py, gmsh, Python, MPI), the
  MPI size, date, host name and command line; for an initial condition of a user's file or
  module also ``initial_condition`` (the kind), ``initial_condition_source`` (its copy),
  ``initial_condition_origin`` and ``initial_condition_sha256``;
* ``conditions/``: the source of such a condition (the effective scene names the copy of a
  file's condition: a restart loads that code);
* ``diagnostics.csv``: one row per diagnostics step, leading columns :data:`DIAGNOSTIC_COLUMNS`
  (in that order; columns that do not apply hold 0), extra columns after them;
* ``fields.xdmf`` (+ ``fields.h5``): grid fields, DOLFINx's file (one temporal collection per
  field), readable by ParaView; ``fields_all.xdmf``: the same datasets as one temporal
  collection of every field per time, for readers that take one (meshio's
  ``TimeSeriesReader``; :class:`FieldWriter`);
* ``particles.h5``: particle dumps, one group ``step_<n>`` per dump, one file whatever the
  number of ranks (:func:`write_particles`: each particle's global id, logical cell, rank
  and carried arrays, each with its quantity in code units; the dump's scene time);
* with ``output.snapshots = n > 0``: ``snapshots.npz`` (:class:`Snapshots`: the cell density,
  B and a particle sample at n times, a few MB) and the pictures ``snapshots.png`` and
  ``energy.png`` (:mod:`flipfem.run.plot`; ``flipfem plot RUN_DIR`` redraws them);
* ``run.log``: a time-stamped line per event (start, restart, checkpoint, failure, end);
* ``summary.json``: ``status`` (running, finished, interrupted, failed, disk_full, error),
  ``exit_status``, ``steps``, ``time`` reached, ``wall_seconds``, ``exit_reason`` and the last
  ``checkpoint``;
* ``checkpoints/ckpt_<step>.h5``: :mod:`flipfem.run.checkpoint` (``flipfem run --restart``);
  ``superseded/after_step_<step>/``: the later checkpoints a restart from ``step`` replaced
  (:func:`flipfem.run.checkpoint.supersede`);
* ``.lock``: while a run writes the folder (:class:`FolderLock`);
* ``growth.png`` and ``growth.json`` where the initial condition seeds a mode with a
  linear-theory growth rate.
"""

from __future__ import annotations

import datetime
import errno
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mpi4py import MPI

DIAGNOSTIC_COLUMNS = (
    "step", "time", "dt", "kinetic_x", "kinetic_y", "kinetic_z", "kinetic", "internal",
    "magnetic", "total", "mass", "momentum_x", "momentum_y", "momentum_z", "divb",
    "snes_iterations", "krylov_iterations", "wall_seconds",
)


def default_folder(scene) -> Path:
    """``runs/<scene name>-<YYYYmmdd-HHMMSS>`` (a numeric suffix if it exists)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{scene.name}-{stamp}"
    path, i = base, 1
    while path.exists():
        path, i = Path(f"{base}-{i}"), i + 1
    return path


def make_run_folder(scene, folder: str | None = None, comm: MPI.Comm = MPI.COMM_WORLD,
                    lock: FolderLock | None = None) -> Path:
    """Create the run folder and take its ``lock`` (collective; the name is decided on rank 0).

    The default is ``runs/<scene name>-<YYYYmmdd-HHMMSS>``; an existing default name gets a
    numeric suffix, so earlier runs are never overwritten. An explicit folder may exist but must
    hold no run (:func:`check_output_path`: no lock of a live run, no ``diagnostics.csv``, no
    ``scene.toml``: a run killed as it started leaves one, and its folder is refused rather than
    mixed with a new run). A folder that exists without them (made by hand, or a run killed
    before it wrote its scene) is taken over, and ``lock.notes`` say so for run.log. What it
    made is recorded in the lock (rank 0: ``lock.made``, the topmost folder it created, or
    ``lock.found``, the names in a folder taken over) for :func:`remove_run_folder`.

    Raises:
        FileExistsError: the folder holds a run, is locked, or cannot be made.
        DiskFull: the disk or the quota is full (what was made is removed again).
    """
    path = error = full = None
    notes = []
    if comm.rank == 0:
        name = folder or scene.output.folder
        path = Path(name) if name else default_folder(scene)
        existed = path.is_dir()
        error = (lock_problem(path) or _run_files(path)) if existed else None
        if lock is not None:
            top = path.absolute()
            while not top.parent.exists():
                top = top.parent
            lock.made = None if existed else top
            lock.found = frozenset(q.name for q in path.iterdir()) if existed else frozenset()
        if error is None:
            try:
                path.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                full = disk_full(e, path)
                error = f"cannot make the run folder {path}: {e.strerror or e}"
        if error is None and lock is not None:
            try:
                error = lock.take(path) or _run_files(path)   # again: a run may have started
            except DiskFull as e:
                full = error = e
            if error:
                lock.release()
        if full is not None and lock is not None:
            remove_run_folder(path, lock)
        if error is None and existed:
            others = sorted(p.name for p in path.iterdir() if not p.name.startswith(LOCK))
            notes.append(f"the folder {path} existed without a run in it (no scene.toml or "
                         "diagnostics.csv)" + (f", holding {', '.join(others[:5])}"
                                               + (", ..." if len(others) > 5 else "")
                                               if others else "") + ": taken over")
    path, error, full, notes = comm.bcast(
        (path, error and str(error), full, (lock.notes if lock else []) + notes), root=0)
    if full is not None:
        raise DiskFull(full.filename, full.errno, "; the run did not start and left nothing")
    if error:
        raise FileExistsError(error)
    if lock is not None:
        lock.notes = notes
    return path


def _run_files(path: Path) -> str | None:
    """Why the folder ``path`` already holds a run (its files), or None."""
    if (path / "diagnostics.csv").exists():
        return f"{path} already holds a run (diagnostics.csv); choose another folder"
    if (path / "scene.toml").exists():
        return (f"{path} holds the scene.toml of a run that wrote no diagnostics.csv (killed as "
                "it started?); choose another folder, or remove that one")
    return None


def _git(*args: str) -> str | None:
    """Output of a git command in the source tree of this flipfem, or None (no git, no repo)."""
    import subprocess

    try:
        r = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _version_of(module: str) -> str:
    """``module.__version__``; of a module not loaded yet, read from its source where that
    states it (gmsh's import loads libgmsh: 0.3-0.5 s of a run's start for one string)."""
    if module not in sys.modules:
        found = _stated_version(module)
        if found:
            return found
    try:
        return str(__import__(module).__version__)
    except Exception:  # a missing optional package is recorded, not fatal
        return "not installed"


def _stated_version(module: str) -> str | None:
    """The version a module's source file assigns: ``__version__ = "x"``, or
    ``__version__ = NAME`` with ``NAME = "x"`` (gmsh); None where it does not say so."""
    import importlib.util
    import re

    try:
        spec = importlib.util.find_spec(module)
        origin = spec.origin if spec is not None else None
        if not origin or not origin.endswith(".py"):
            return None
        text = Path(origin).read_text(errors="replace")
    except (ImportError, OSError, ValueError):
        return None
    m = re.search(r"^__version__\s*=\s*(?:[\"']([^\"'\n]+)[\"']|(\w+))\s*$", text, re.M)
    if m and m.group(2):
        m = re.search(rf"^{m.group(2)}\s*=\s*[\"']([^\"'\n]+)[\"']\s*$", text, re.M)
    return m.group(1) if m else None


def versions(comm: MPI.Comm = MPI.COMM_WORLD) -> dict[str, str]:
    """Provenance of a run: the software versions, the source commit, date, host and command.

    ``git_commit`` is the commit of the flipfem source tree that ran and ``git_dirty`` whether
    it had uncommitted changes to tracked files ("unknown" outside a git checkout).
    """
    import platform

    import dolfinx
    import numba
    from petsc4py import PETSc

    import flipfem

    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {
        "flipfem": flipfem.__version__,
        "git_commit": commit or "unknown",
        "git_dirty": "unknown" if status is None else str(bool(status)).lower(),
        "dolfinx": dolfinx.__version__,
        "basix": _version_of("basix"),
        "ffcx": _version_of("ffcx"),
        "ufl": _version_of("ufl"),
        "petsc": ".".join(map(str, PETSc.Sys.getVersion())),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "h5py": _version_of("h5py"),
        "gmsh": _version_of("gmsh"),
        "python": sys.version.split()[0],
        "mpi_size": str(comm.size),
        "mpi": MPI.Get_library_version().rstrip("\x00").splitlines()[0].strip(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "host": platform.node(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
    }


def write_provenance(folder: Path, scene, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Write ``scene.toml`` and ``versions.json`` (rank 0 writes; call on all ranks). The
    source of an initial condition from a user's file or module is copied to
    ``conditions/`` and recorded in ``versions.json`` with its sha256
    (:func:`flipfem.problems.conditions.user.provenance`)."""
    from flipfem.problems.conditions import user

    info = versions(comm)
    full = None
    if comm.rank == 0:
        try:
            info.update(user.provenance(scene.initial.kind, folder))
            write_text_whole(folder / "scene.toml", scene.to_toml())
            write_text_whole(folder / "versions.json", json.dumps(info, indent=2) + "\n")
        except OSError as e:      # each file whole or absent: the caller removes the folder
            full = disk_full(e)
            if full is None:
                raise
    full = comm.bcast(full, root=0)
    if full is not None:
        raise full


def remove_run_folder(path: Path, lock: FolderLock) -> None:
    """Remove what a run that could not start made (rank 0; after :func:`make_run_folder`
    took ``lock``): the folder it created, up to the topmost folder it had to create, or in a
    folder it took over the entries it added; the lock is released first."""
    import shutil

    lock.release()
    made = getattr(lock, "made", None)
    if made is not None:
        shutil.rmtree(path, ignore_errors=True)
        up = Path(path).absolute().parent      # the parents it made, while empty (another
        while made in (up, *up.parents):       # run may have begun in one of them since)
            try:
                up.rmdir()
            except OSError:
                break
            up = up.parent
        return
    found = getattr(lock, "found", None)
    if found is None or not Path(path).is_dir():
        return
    for q in Path(path).iterdir():
        if q.name not in found:
            if q.is_dir() and not q.is_symlink():
                shutil.rmtree(q, ignore_errors=True)
            else:
                q.unlink(missing_ok=True)


class DiagnosticsWriter:
    """Appends rows to ``diagnostics.csv`` (rank 0 writes; values must already be reduced).

    Every row reaches the operating system when it is written (one ``write`` call), so a
    killed run leaves complete rows; a row the full disk cuts short is cut back off
    (:func:`append_whole`), the first such :class:`DiskFull` is kept in :attr:`failed` (rank 0)
    and no row is written after it (the rows stay consecutive).

    Args:
        path: the CSV file.
        extra: names of extra columns after :data:`DIAGNOSTIC_COLUMNS`.
        append: continue an existing file (a restart; its header must be these columns).
    """

    def __init__(self, path: Path, extra: tuple[str, ...] = (), comm=MPI.COMM_WORLD,
                 append: bool = False):
        self.columns = DIAGNOSTIC_COLUMNS + tuple(c for c in extra if c not in DIAGNOSTIC_COLUMNS)
        self.comm = comm
        self.path = Path(path)
        self._fd = None
        #: the first row (or header) the full disk refused (rank 0), else None
        self.failed: DiskFull | None = None
        if comm.rank == 0:
            flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | (0 if append else os.O_TRUNC)
            try:
                self._fd = os.open(self.path, flags, 0o644)
            except OSError as e:
                self.failed = disk_full(e, self.path)
                if self.failed is None:
                    raise
            if not append:
                self._append(",".join(self.columns) + "\n")

    def _append(self, line: str) -> None:
        if self._fd is None or self.failed is not None:
            return
        try:
            append_whole(self._fd, line.encode(), self.path)
        except DiskFull as e:
            self.failed = e

    def write(self, row: dict) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"diagnostics columns not declared: {sorted(unknown)}")
        if self._fd is not None:
            vals = []
            for c in self.columns:
                v = row.get(c, 0)
                vals.append(str(int(v)) if isinstance(v, int | np.integer) else f"{float(v):.16e}")
            self._append(",".join(vals) + "\n")

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_diagnostics(path: Path) -> dict[str, np.ndarray]:
    """Columns of a diagnostics.csv as arrays (for tests, demos and plots)."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}


class FieldWriter:
    """XDMF time series of DOLFINx functions (collective), and beside it the same frames as
    one temporal collection (:func:`write_xdmf_all`).

    ``fields.xdmf`` is DOLFINx's own file: one temporal collection per function, which
    ParaView's XDMF3 reader opens, but ``meshio.xdmf.TimeSeriesReader`` reads only the last
    collection (one field of six per step). So after every frame rank 0 also writes
    ``fields_all.xdmf`` (:func:`xdmf_all_path`; ``fields_from<step>_all.xdmf`` beside a
    ``fields_from<step>.xdmf``): valid XDMF3 too, a single temporal collection holding every
    field at every time, pointing into the same ``fields.h5`` datasets (no data is copied).
    It is a second file rather than a rewrite of ``fields.xdmf`` because DOLFINx's append
    mode goes on in its own per-function collections: the restart logic (:func:`cut_fields`
    on a rewind, a new ``fields_from<step>`` file where the index cannot be read) keeps
    working on DOLFINx's file as it is, and the collection file is derived from it again
    whenever it changes (each frame, each cut), so it can never disagree with it for long.

    The file is closed after every frame (and opened again in append mode for the next), so
    that ``fields.h5`` is complete and readable up to the last frame whenever the run stops.

    Args:
        append: add frames to an existing file (a restart) instead of writing a new one.
    """

    def __init__(self, path: Path, msh, comm: MPI.Comm = MPI.COMM_WORLD, append: bool = False):
        from flipfem import compat

        self.path, self.comm = Path(path), comm
        self._open = lambda mode: compat.XDMFFile(comm, str(self.path), mode)
        if not append:
            xdmf = self._open("w")
            xdmf.write_mesh(msh)
            xdmf.close()
        if comm.rank == 0:
            write_xdmf_all(self.path)

    def write(self, functions, t: float) -> None:
        # DOLFINx rewrites the whole XML index at every write_function: a kill in that moment
        # leaves it cut short. The index as it was before this frame is kept during the frame,
        # written atomically, as fields.xdmf.bak (the frames it lists are complete in
        # fields.h5); xdmf_index and the readers fall back to it. Once the frame is written
        # the backup goes: only a run killed in a frame leaves one behind
        bak = self.path.with_name(self.path.name + ".bak")
        error = None
        if self.comm.rank == 0 and self.path.exists():
            tmp = bak.with_name(bak.name + ".tmp")
            try:
                tmp.write_bytes(self.path.read_bytes())
                os.replace(tmp, bak)
            except OSError as e:
                tmp.unlink(missing_ok=True)
                error = disk_full(e, bak) or e
        # every rank waits for the backup, and learns when rank 0 could not write it (a full
        # disk): the frame is then begun by no rank
        error = self.comm.bcast(error, root=0)
        if error is not None:
            raise error
        xdmf = self._open("a")
        for f in functions:
            xdmf.write_function(f, t)
        xdmf.close()          # collective; rank 0 has saved the index when it returns
        if self.comm.rank == 0:
            write_xdmf_all(self.path)
            bak.unlink(missing_ok=True)

    def close(self) -> None:
        """Nothing to do: the file is closed after every frame."""


def xdmf_index(path: Path) -> Path:
    """The XDMF file to read: ``path`` itself, or its ``.bak`` copy (the index before the last
    frame, which :class:`FieldWriter` keeps only while it writes a frame) when ``path`` was cut
    short by a kill while DOLFINx rewrote it."""
    path = Path(path)
    try:
        if "</Xdmf>" in path.read_text():
            return path
    except (OSError, UnicodeDecodeError):
        pass
    bak = path.with_name(path.name + ".bak")
    return bak if bak.exists() else path


def xdmf_times(path: Path) -> list[float]:
    """The distinct frame times of an XDMF file, sorted (empty if it is missing or unreadable;
    from its ``.bak`` copy if it was cut short: :func:`xdmf_index`)."""
    import re

    try:
        text = xdmf_index(path).read_text()
    except (OSError, UnicodeDecodeError):
        return []
    return sorted({float(v) for v in re.findall(r'<Time Value="([^"]+)"', text)})


def xdmf_all_path(path: Path) -> Path:
    """The one-collection companion of a DOLFINx XDMF file: ``fields.xdmf`` ->
    ``fields_all.xdmf``, ``fields_from40.xdmf`` -> ``fields_from40_all.xdmf``."""
    path = Path(path)
    return path.with_name(path.stem + "_all" + path.suffix)


def write_xdmf_all(path: Path) -> bool:
    """Write :func:`xdmf_all_path` of the DOLFINx XDMF file ``path`` (of its index,
    :func:`xdmf_index`): the mesh grid, then one temporal collection ``fields`` with one
    uniform grid per time (in time order) that includes the mesh's topology and geometry and
    holds the attributes of every function written at that time, their data items pointing
    into the same HDF5 datasets. Valid XDMF3, for readers that take one collection
    (``meshio.xdmf.TimeSeriesReader``) and for ParaView. Written atomically (a temporary
    name, renamed); rank 0 only. Returns False (nothing written) where ``path`` is missing
    or cannot be parsed."""
    import copy
    import xml.etree.ElementTree as ET

    include = "{http://www.w3.org/2001/XInclude}include"
    ET.register_namespace("xi", "http://www.w3.org/2001/XInclude")
    try:
        root = ET.parse(xdmf_index(path)).getroot()
    except (OSError, ET.ParseError):
        return False
    domain = root.find("Domain")
    if domain is None:
        return False
    out = ET.Element("Xdmf", {"Version": root.get("Version", "3.0")})
    dom = ET.SubElement(out, "Domain")
    frames: dict[str, list] = {}      # time value -> (include, attributes)
    for grid in domain.findall("Grid"):
        if grid.get("GridType") == "Uniform":
            dom.append(copy.deepcopy(grid))
        elif grid.get("CollectionType") == "Temporal":
            for frame in grid.findall("Grid"):
                when = frame.find("Time")
                if when is None:
                    continue
                entry = frames.setdefault(when.get("Value", ""), [frame.find(include), []])
                entry[1] += frame.findall("Attribute")
    series = ET.SubElement(dom, "Grid", {"Name": "fields", "GridType": "Collection",
                                         "CollectionType": "Temporal"})

    def when(value: str) -> float:
        try:
            return float(value)
        except ValueError:
            return float("inf")

    for value in sorted(frames, key=when):
        inc, attributes = frames[value]
        g = ET.SubElement(series, "Grid", {"Name": "fields", "GridType": "Uniform"})
        if inc is not None:
            g.append(copy.deepcopy(inc))
        ET.SubElement(g, "Time", {"Value": value})
        g.extend(copy.deepcopy(a) for a in attributes)
    ET.indent(out)
    target = xdmf_all_path(path)
    tmp = target.with_name(target.name + ".tmp")
    try:
        ET.ElementTree(out).write(tmp, xml_declaration=True, encoding="utf-8")
        os.replace(tmp, target)
    except OSError:      # a full disk: the previous file stays whole, no .tmp is left
        tmp.unlink(missing_ok=True)
        raise
    return True


def truncate_diagnostics(path: Path, step: int) -> int:
    """Keep the header and the rows of steps <= ``step`` of a diagnostics.csv (a restart from
    that step; a last line cut short by a kill is dropped too). Returns the complete rows
    dropped."""
    lines = Path(path).read_text().splitlines(keepends=True)
    head, kept = lines[:1], []
    width = len(head[0].split(",")) if head else 0
    for line in lines[1:]:
        cells = line.rstrip("\n").split(",")
        if not line.endswith("\n") or len(cells) != width:
            break
        if int(cells[0]) > step:
            break
        kept.append(line)
    # cut in place: shortening a file needs no space on the disk (a rewrite might not fit)
    os.truncate(path, len("".join(head + kept).encode()))
    return sum(1 for line in lines[1 + len(kept):] if line.endswith("\n"))


def trim_particles(folder: Path, step: int) -> int:
    """Delete the particle dumps (groups ``step_<n>``) after ``step`` from particles*.h5;
    returns how many dumps (of the first file: one per dump) were deleted."""
    import h5py

    dropped = []
    for path in sorted(Path(folder).glob("particles*.h5")):
        with h5py.File(path, "a") as f:
            late = [name for name in f if name.startswith("step_") and int(name[5:]) > step]
            for name in late:
                del f[name]
        dropped.append(len(late))
    return dropped[0] if dropped else 0


def cut_fields(path: Path, t: float) -> int | None:
    """Cut an XDMF time series (and its HDF5 file) back to the frames at times <= ``t``: a
    restart from time t goes on in the same file. Frames after t, listed in the index or only
    written to the HDF5 file by a run killed in a frame, are deleted (their space is not
    returned: HDF5 files do not shrink); an index cut short by a kill is replaced by its
    ``.bak`` copy (:func:`xdmf_index`), and the backup a kill in a frame left is removed. The
    one-collection companion (:func:`write_xdmf_all`) is written again from the cut index.
    Returns the frames (times) deleted, or None where the file is missing or unreadable (the
    run then starts a new file; this one is left as it is).
    """
    import xml.etree.ElementTree as ET

    import h5py

    path = Path(path)
    index = xdmf_index(path)
    late = t * (1 + 1e-12) + 1e-300

    def after(key: str) -> bool:      # a frame's name in fields.h5 is its time, "." -> "_"
        try:
            return float(key.replace("_", ".")) > late
        except ValueError:
            return False

    ET.register_namespace("xi", "http://www.w3.org/2001/XInclude")
    try:
        tree = ET.parse(index)
        h5 = h5py.File(path.with_suffix(".h5"), "r+")
    except (OSError, ET.ParseError):
        return None
    with h5:      # the index first: a kill between the two leaves frames no index lists
        dropped = set()
        for series in tree.getroot().iter("Grid"):
            if series.get("CollectionType") != "Temporal":
                continue
            for frame in list(series):
                when = frame.find("Time")
                if when is not None and after(when.get("Value", "")):
                    dropped.add(when.get("Value"))
                    series.remove(frame)
        if dropped or index != path:
            tmp = path.with_name(path.name + ".tmp")
            tree.write(tmp, xml_declaration=True, encoding="utf-8")
            os.replace(tmp, path)
        path.with_name(path.name + ".bak").unlink(missing_ok=True)
        write_xdmf_all(path)
        functions = h5.get("Function", {})
        for name in list(functions):
            for key in [k for k in functions[name] if after(k)]:
                del functions[name][key]
    return len(dropped)


def check_output_path(folder: Path | str) -> str | None:
    """Why a run folder cannot be made at ``folder``, or None: a part of the path is a file,
    the nearest existing folder is not writable (probed with a temporary file that is removed
    at once), the folder is locked by another run (:func:`lock_problem`) or already holds a
    run (a diagnostics.csv or a scene.toml)."""
    import tempfile

    p = Path(folder).absolute()
    if p.exists() and not p.is_dir():
        return f"{p} is a file, not a folder"
    if p.is_dir():
        why = lock_problem(p) or _run_files(p)
        if why:
            return why
    q = p
    while not q.exists():
        q = q.parent
    if not q.is_dir():
        return f"{q} is a file, so {p} cannot be made"
    try:
        with tempfile.TemporaryFile(dir=q):
            pass
    except OSError as e:
        return f"{q} is not writable ({e.strerror or e})"
    return None


# -- writing on a disk that may fill ---------------------------------------------------------
#: the errno values of a full disk: no space left (ENOSPC), the user's quota exceeded (EDQUOT)
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class DiskFull(OSError):
    """A write of the run failed because its disk (or the user's quota) is full: ENOSPC or
    EDQUOT from any writer of the run (one line; ``flipfem run`` exits with status 5).

    ``str()`` is ``the disk is full: cannot write PATH (REASON)`` and then ``detail``, where
    the run's end put how it stands (the last checkpoint, how to continue)."""

    def __init__(self, path, code: int = errno.ENOSPC, detail: str = ""):
        super().__init__(code, os.strerror(code), str(path))
        self.detail = detail

    def __reduce__(self):          # pickled between ranks (mpi4py)
        return DiskFull, (self.filename, self.errno, self.detail)

    def __str__(self) -> str:
        what = "disk quota is exceeded" if self.errno == errno.EDQUOT else "disk is full"
        return (f"the {what}: cannot write {self.filename} ({self.strerror})"
                + (f"{self.detail}" if self.detail else ""))


def disk_full(exc: BaseException, path=None, fallback=None) -> DiskFull | None:
    """``exc`` as a :class:`DiskFull` when it, or an exception it was raised from or during
    (but not ``from None``), says that the disk or the quota is full (an OSError with errno
    ENOSPC or EDQUOT, or the message of an HDF5 error: ``errno = 28``), else None. ``path``
    names the file (before the name in the error: HDF5's messages name theirs,
    ``filename = '...'``), ``fallback`` where the error names none."""
    import re

    seen = set()
    e = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, DiskFull):
            return e
        code = e.errno if isinstance(e, OSError) else None
        text = str(e)
        if code not in DISK_FULL_ERRNOS:
            code = next((c for c in DISK_FULL_ERRNOS if f"errno = {c}," in text
                         or os.strerror(c) in text), None)
        if code is not None:
            named = re.search(r"filename = '([^']+)'", text)
            where = (getattr(e, "filename", None) if isinstance(e, OSError) else None) or (
                named[1] if named else None)
            return DiskFull(path or where or fallback or "?", code)
        e = e.__cause__ or (None if e.__suppress_context__ else e.__context__)
    return None


def out_of_space(folder, nbytes: int = 1 << 20) -> int | None:
    """ENOSPC or EDQUOT when ``nbytes`` cannot be allocated in ``folder`` now (probed with an
    unnamed temporary file, removed at once), else None: tells a full disk behind a writer's
    error that names no errno (DOLFINx: ``Failed to close HDF5 dataset``)."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder) as f:
            try:
                os.posix_fallocate(f.fileno(), 0, max(int(nbytes), 1))
            except OSError as e:
                if e.errno in DISK_FULL_ERRNOS:
                    raise
                f.write(b"\0" * max(int(nbytes), 1))     # no fallocate on this file system
                f.flush()
                os.fsync(f.fileno())
    except OSError as e:
        return e.errno if e.errno in DISK_FULL_ERRNOS else None
    return None


def write_whole(path: Path, write) -> None:
    """Write ``path`` whole or not at all: ``write(file)`` fills ``<path>.tmp`` (binary), which
    is flushed to the disk and renamed over ``path``; a failed write removes the temporary
    file and leaves ``path`` as it was (or absent).

    Raises:
        DiskFull: the disk or the quota is full.
        OSError: another failure of the write.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        full = disk_full(e, path)
        if full is not None:
            raise full from None
        raise


def write_text_whole(path: Path, text: str) -> None:
    """:func:`write_whole` of a text (UTF-8)."""
    write_whole(path, lambda f: f.write(text.encode()))


def append_whole(fd: int, data: bytes, path: Path) -> None:
    """Append ``data`` to the open file ``fd`` (of ``path``, opened with ``O_APPEND``) whole or
    not at all: a write cut short is cut back off, so that the file keeps complete lines.

    Raises:
        DiskFull: the disk or the quota is full.
        OSError: another failure of the write.
    """
    start = os.lseek(fd, 0, os.SEEK_END)
    view = memoryview(data)
    try:
        while view:
            view = view[os.write(fd, view):]
    except OSError as e:
        try:
            os.ftruncate(fd, start)
        except OSError:
            pass
        full = disk_full(e, path)
        if full is not None:
            raise full from None
        raise


def remove_temporaries(folder: Path) -> list[str]:
    """Remove the temporary files of the run's writers (``*.tmp`` in the run folder and in
    ``checkpoints/``: a write the disk cut short; the run holds the folder's lock, so they
    are its own) and return their names: what a full disk leaves is complete files only."""
    folder = Path(folder)
    gone = []
    for tmp in [*folder.glob("*.tmp"), *folder.glob("checkpoints/*.tmp")]:
        if tmp.name.startswith(LOCK):
            continue
        try:
            tmp.unlink()
            gone.append(str(tmp.relative_to(folder)))
        except OSError:
            pass
    return gone


def quiet_hdf5() -> None:
    """Turn off the HDF5 error stack that the HDF5 library DOLFINx links (not h5py's, which
    is silent already) prints to stderr when a call fails: a failed write of fields.h5 then
    raises its one-line RuntimeError only (40 lines of HDF5-DIAG otherwise)."""
    import ctypes

    try:
        with open("/proc/self/maps") as f:
            libs = {line.split()[-1] for line in f if "/libhdf5" in line
                    and ".so" in line and "_hl" not in line}
    except OSError:
        return
    for lib in sorted(libs):
        try:
            ctypes.CDLL(lib).H5Eset_auto2(ctypes.c_int64(0), None, None)   # H5E_DEFAULT
        except (OSError, AttributeError):
            pass


def write_summary(folder: Path, summary: dict, comm: MPI.Comm = MPI.COMM_WORLD
                  ) -> DiskFull | None:
    """``summary.json`` (rank 0; written whole to a temporary name and renamed,
    :func:`write_whole`). Returns the :class:`DiskFull` where the disk is full (on rank 0;
    the previous summary.json is left as it was, never cut short), else None."""
    if comm.rank == 0:
        try:
            write_text_whole(Path(folder) / "summary.json", json.dumps(summary, indent=2) + "\n")
        except DiskFull as e:
            return e
    return None


class RunLog:
    """``run.log``: one time-stamped line per event of the run (rank 0; appended, each line
    whole or not at all: :func:`append_whole`).

    A line the full disk refuses is left out and the first such :class:`DiskFull` kept in
    :attr:`failed` (rank 0; the run's next collective check ends the run,
    :mod:`flipfem.run.simulation`); later lines are tried again (the end's line may fit once
    the failed writes' temporary files are removed)."""

    def __init__(self, folder: Path, comm: MPI.Comm = MPI.COMM_WORLD):
        self.path = Path(folder) / "run.log"
        self.rank0 = comm.rank == 0
        #: the first write the full disk refused (rank 0), else None
        self.failed: DiskFull | None = None

    def __call__(self, text: str) -> None:
        if self.rank0:
            stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                try:
                    append_whole(fd, f"{stamp} {text}\n".encode(), self.path)
                finally:
                    os.close(fd)
            except OSError as e:
                full = disk_full(e, self.path)
                if full is None:
                    raise
                self.failed = self.failed or full



# -- the run folder's lock ---------------------------------------------------------------------
#: the lock file of a run folder (:class:`FolderLock`)
LOCK = ".lock"
#: an empty lock file older than this (seconds) was left by a process killed as it took it
_EMPTY_LOCK_AGE = 10.0


class FolderBusy(FileExistsError):
    """A run folder is held by another run, or cannot be taken (one line; exit status 2)."""


class FolderLock:
    """The advisory lock of a run folder: ``RUN_DIR/.lock`` while a run writes the folder.

    Two runs writing one folder interleave run.log, corrupt the HDF5 files and diagnostics.csv
    (a restart of a folder whose run still goes on). Rank 0 creates the lock file atomically
    (``O_CREAT | O_EXCL``) with its pid, the start time of that process, the host, the time
    and the command, and every rank gets the verdict (:meth:`acquire` is collective). It is
    released (the file removed, if it is still this run's) at every end of the run; a run
    killed with SIGKILL leaves it behind. A lock of a process no longer running on this host
    (the pid gone, or the pid now another process's: another start time) is stale and taken
    over (noted in :attr:`notes` for run.log); one of another host cannot be judged from here
    and is refused, naming how to remove it by hand. A takeover replaces the stale file
    (``os.replace``) while holding ``.lock.takeover`` (``O_EXCL``), so that two runs taking
    over the same stale lock do not both win. The lock is advisory: it keeps flipfem runs
    apart, nothing else.
    """

    def __init__(self, comm: MPI.Comm = MPI.COMM_WORLD):
        self.comm = comm
        #: the lock file held (rank 0), else None
        self.path: Path | None = None
        #: what taking the lock did that run.log should say (a stale lock taken over, ...)
        self.notes: list[str] = []
        self._text = ""

    def acquire(self, folder: Path) -> None:
        """Take the lock of the existing run folder ``folder`` (collective).

        Raises:
            FolderBusy: another run holds it, or it cannot be judged or written.
            DiskFull: the disk or the quota is full (no lock file is left).
        """
        problem = full = None
        if self.comm.rank == 0:
            try:
                problem = self.take(Path(folder))
            except DiskFull as e:
                full = e
        problem, full, self.notes = self.comm.bcast((problem, full, self.notes), root=0)
        if full is not None:
            raise DiskFull(full.filename, full.errno, f"; nothing was written in {folder}")
        if problem:
            raise FolderBusy(problem)

    def take(self, folder: Path) -> str | None:
        """Rank 0's part of :meth:`acquire`: take the lock; returns why not, or None.

        Raises:
            DiskFull: the disk or the quota is full (no lock file is left)."""
        path = Path(folder) / LOCK
        self._text = json.dumps(_lock_record()) + "\n"
        for _ in range(3):         # the lock may change under us: judged again, then given up
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                pass
            except OSError as e:
                full = disk_full(e, path)
                if full is not None:
                    raise full from None
                return f"cannot make the lock file {path}: {e.strerror or e}"
            else:
                try:
                    append_whole(fd, self._text.encode(), path)
                except OSError as e:     # an empty lock file would hold the folder 10 s
                    path.unlink(missing_ok=True)
                    if isinstance(e, DiskFull):
                        raise
                    return f"cannot write the lock file {path}: {e.strerror or e}"
                finally:
                    os.close(fd)
                self.path = path
                return None
            text, holder, why = _judge_lock(path)
            if why:
                return why
            if holder is None:     # gone in the meantime: try again
                continue
            took = self._take_over(path, text)
            if took is True:
                self.notes.append(
                    f"took over the stale lock {path} of pid {holder['pid']} (since "
                    f"{holder.get('since', '?')}): that process runs no more on this host"
                    if "pid" in holder else f"took over the unreadable lock file {path} (left "
                    "by a process killed as it took the lock)")
                return None
            if took:
                return took
        return f"{path} keeps changing: another run is starting in {folder}; try again"

    def _take_over(self, path: Path, stale: str) -> bool | str | None:
        """Replace the stale lock whose text is ``stale`` by ours: True, None (it changed:
        judge it again) or why not."""
        guard = path.with_name(LOCK + ".takeover")
        try:
            os.close(os.open(guard, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
        except FileExistsError:
            return (f"{path} is being taken over by another run; if none is starting there, "
                    f"remove {guard} by hand")
        except OSError as e:
            return f"cannot take over the stale lock {path}: {e.strerror or e}"
        try:
            if _read_text(path) != stale:
                return None
            write_text_whole(path, self._text)    # via <path>.tmp: no .tmp left on a failure
            self.path = path
            return True
        except DiskFull:
            raise
        except OSError as e:
            return f"cannot take over the stale lock {path}: {e.strerror or e}"
        finally:
            guard.unlink(missing_ok=True)

    def release(self) -> None:
        """Remove the lock file if this run holds it and it is still its own (no collective
        call: safe on any end of a run, on every rank)."""
        if self.path is None:
            return
        path, self.path = self.path, None
        try:
            if _read_text(path) == self._text:
                path.unlink()
        except OSError:   # the folder went away: nothing left to release
            pass


def lock_problem(folder: Path) -> str | None:
    """Why another run holds the lock of ``folder`` (a running process on this host, or any
    lock of another host), or None: no lock, or a stale one that a run may take over. Reads
    only (any rank)."""
    path = Path(folder) / LOCK
    if not path.exists():
        return None
    return _judge_lock(path)[2]


def _lock_record() -> dict:
    import platform

    return {"pid": os.getpid(), "started": _process_start(os.getpid()), "host": platform.node(),
            "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else ""}


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, /proc), None where unknown:
    tells a live owner from another process that got its pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rpartition(")")[2].split()[19]       # field 22; the name may hold spaces


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError):
        return ""


def _judge_lock(path: Path) -> tuple[str | None, dict | None, str | None]:
    """(the lock file's text, its holder, why it may not be taken over): holder None where
    the file is gone; why None where it is stale (its process no longer runs on this host)."""
    import platform
    import time as _time

    text = _read_text(path)
    if text is None:
        return None, None, None
    try:
        holder = json.loads(text)
        pid = int(holder["pid"])
    except (ValueError, KeyError, TypeError):
        try:
            age = _time.time() - path.stat().st_mtime
        except OSError:
            return None, None, None
        if age < _EMPTY_LOCK_AGE:
            return text, {}, f"{path} is being taken by another run; try again"
        return text, {}, None
    host = holder.get("host")
    if host != platform.node():
        return text, holder, (f"{path.parent} is locked by a run on host {host} (pid {pid}, "
                              f"since {holder.get('since', '?')}); if no run there writes it "
                              f"any more, remove {path} by hand")
    if _alive(pid, holder.get("started")):
        return text, holder, (f"{path.parent} is in use by another flipfem run (pid {pid} on "
                              f"this host, since {holder.get('since', '?')}); wait for it to "
                              f"end or stop it (kill -TERM {pid})")
    return text, holder, None


def _alive(pid: int, started: str | None) -> bool:
    """Whether process ``pid`` runs (and is the one that started at ``started``)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:       # another user's process
        pass
    now = _process_start(pid)
    return started is None or now is None or now == started


#: the columns of particles.h5: name -> (quantity, meaning), written as the attributes
#: ``quantity`` and ``meaning`` of each dataset. Values are in the code's units, the scene's
#: own (no conversion; the magnetic field in the units where its energy density is |B|^2 / 2).
#: A carried array not listed here is written with the quantity "unknown".
PARTICLE_COLUMNS = {
    "id": ("none (integer)", "global particle id: given at seeding (logical cell g, lattice "
           "index k: g * particles_per_cell + k), kept through migration between ranks, "
           "particle control and restarts; new particles of particle control take the next "
           "free ids; the same on any number of MPI ranks"),
    "cell": ("none (integer)", "global logical id of the cell holding the particle: the C "
             "order of its cell index (i, j[, k]) on the scene's logical mesh"),
    "rank": ("none (integer)", "the MPI rank that held the particle at the dump"),
    "x": ("length", "position"),
    "xi": ("none", "natural coordinates of the position in its cell, in [0, 1]^d"),
    "mass": ("mass", "mass"),
    "velocity": ("velocity", "velocity"),
    "energy": ("energy per mass", "specific internal energy"),
    "moment": ("magnetic field times volume", "magnetic moment mu = B V"),
    "volume": ("volume (area in 2D)", "particle volume"),
    "tracer": ("mass", "passive colour: the particle's mass for the fluid that started in "
               "the upper half of the box, else 0 (tracer / mass is the colour)"),
}
#: the format of particles.h5 (the root attribute ``version``): 2 since the file holds ids,
#: logical cells and units
PARTICLES_VERSION = 2


def write_particles(path: Path, step: int, t: float, fields: dict[str, np.ndarray],
                    comm: MPI.Comm = MPI.COMM_WORLD, cell_logical: np.ndarray | None = None,
                    collective: bool | None = None) -> Path:
    """Append a particle dump as group ``step_<step>`` of one file, whatever the number of
    ranks (collective).

    The group's attributes are ``time`` (the scene time), ``step``, ``ranks`` (the MPI size)
    and ``particles`` (the count); each dataset holds all ranks' particles in rank order, with
    the attributes ``quantity`` and ``meaning`` (:data:`PARTICLE_COLUMNS`), and a column
    ``rank`` is added. The root attributes are ``format``, ``version`` and ``units``.

    Args:
        fields: name -> array with the local particles along axis 0 (same names on all ranks).
        cell_logical: the logical id of each owned cell (``lm.cell_logical``): the column
            ``cell`` (local indices) is written as global logical cell ids; None: ``cell``
            holds them already.
        collective: write through HDF5's MPI driver (every rank its rows); None: where h5py
            has MPI (or on one rank). Else rank 0 writes, receiving the other ranks' rows one
            rank at a time (its memory: one rank's particles).

    Returns:
        The file written.
    """
    import h5py

    fields = dict(fields)
    n = next(iter(fields.values())).shape[0] if fields else 0
    if cell_logical is not None and "cell" in fields:
        fields["cell"] = np.asarray(cell_logical, dtype=np.int64)[np.asarray(fields["cell"])]
    fields["rank"] = np.full(n, comm.rank, dtype=np.int32)
    lead = [k for k in ("id", "cell", "rank") if k in fields]
    fields = {k: np.ascontiguousarray(fields[k])
              for k in [*lead, *(k for k in fields if k not in lead)]}
    counts = comm.allgather(n)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    total = int(starts[-1])
    if collective is None:
        collective = comm.size == 1 or bool(h5py.get_config().mpi)

    def open_group(**kw):
        f = h5py.File(path, "a", **kw)
        if "format" not in f.attrs:
            f.attrs["format"] = "flipfem-particles"
            f.attrs["units"] = ("code units: the scene's own (no conversion); each dataset's "
                                "attribute quantity says which quantity it is")
        f.attrs["version"] = PARTICLES_VERSION
        g = f.create_group(f"step_{step}")
        g.attrs["time"] = t
        g.attrs["step"] = step
        g.attrs["ranks"] = comm.size
        g.attrs["particles"] = total
        sets = {}
        for name, arr in fields.items():
            ds = g.create_dataset(name, (total, *arr.shape[1:]), dtype=arr.dtype)
            quantity, meaning = PARTICLE_COLUMNS.get(name, ("unknown", f"carried array {name}"))
            ds.attrs["quantity"] = quantity
            ds.attrs["meaning"] = meaning
            sets[name] = ds
        return f, sets

    if collective:
        kw = {"driver": "mpio", "comm": comm} if comm.size > 1 else {}
        f, sets = open_group(**kw)
        with f:
            for name, arr in fields.items():
                sets[name][starts[comm.rank]:starts[comm.rank + 1]] = arr
        return path
    error = None
    if comm.rank == 0:
        f = sets = None
        try:
            f, sets = open_group()
        except (OSError, ValueError) as e:
            error = f"cannot write {path}: {e}"
        for r in range(comm.size):
            for name, arr in fields.items():
                if r:       # received whatever happened: the senders must not hang
                    arr = np.empty((counts[r], *arr.shape[1:]), dtype=arr.dtype)
                    comm.Recv(arr, source=r, tag=77)
                if error is None and counts[r]:
                    try:
                        sets[name][starts[r]:starts[r + 1]] = arr
                    except (OSError, ValueError) as e:
                        error = f"cannot write {path}: {e}"
        if f is not None:
            f.close()
    else:
        for arr in fields.values():
            comm.Send(arr, dest=0, tag=77)
    error = comm.bcast(error, root=0)
    if error:
        raise OSError(error)
    return path


class Progress:
    """One-line progress display: simulated time, steps/s, estimated time left.

    Silent when ``quiet``, when the stream is not a terminal, or on ranks other than 0.
    """

    def __init__(self, end_time: float, quiet: bool = False, stream=None,
                 comm: MPI.Comm = MPI.COMM_WORLD):
        self.stream = stream or sys.stderr
        self.enabled = (not quiet and comm.rank == 0 and hasattr(self.stream, "isatty")
                        and self.stream.isatty() and os.environ.get("TERM") != "dumb")
        self.end = end_time
        self.start = time.perf_counter()
        self._last = 0.0

    def update(self, step: int, t: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        elapsed = now - self.start
        frac = min(max(t / self.end, 0.0), 1.0) if self.end > 0 else 1.0
        left = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        width = 30
        bar = "#" * int(width * frac) + "-" * (width - int(width * frac))
        rate = step / elapsed if elapsed > 0 else 0.0
        self.stream.write(f"\r[{bar}] t={t:.4g}/{self.end:.4g} step {step} "
                          f"{rate:.1f} steps/s, {left:.0f} s left ")
        self.stream.flush()

    def close(self) -> None:
        """End the progress line (once)."""
        if self.enabled:
            self.enabled = False
            self.stream.write("\n")
            self.stream.flush()


class Snapshots:
    """Small records of the state at ``count`` evenly spaced times (t = 0 and the end
    included), for pictures: ``snapshots.npz`` (collective; rank 0 writes).

    Each record holds, in logical cell order (C order of the cell index (i, j[, k])), the cell
    density rho_c = (sum_p m_p W_c(xi_p)) / V_c, shape (N,), the passive colour
    (sum_p tau_p W_c) / (sum_p m_p W_c) of the particles' ``tracer`` tau_p (mass times 1 for
    the fluid that started in the upper half), and in magnetic scenes the
    projected cell field B_c, shape (N, 3); and a sample of at most ``max_particles``
    particles (every particle when there are fewer): positions x_p (n, d) and the carried
    arrays (velocity, energy, mass, moment, volume, tracer, ...) as float32. The file also
    holds the vertex array X, shape (nx+1, ny+1[, nz+1], d), and the periodic flags.

    Args:
        path: the npz file.
        sim: the :class:`flipfem.run.simulation.Simulation`.
        count: number of records (>= 1; one record is taken at the end).
        end: the run's end time.
        times: explicit record times instead (the end is recorded too).
    """

    def __init__(self, path: Path, sim, count: int, end: float, max_particles: int = 200_000,
                 times=()):
        self.path, self.sim = Path(path), sim
        if len(times):
            t = np.asarray(times, float)
            self.times = np.unique(np.append(t[t < end], end))
        else:
            self.times = np.linspace(0.0, end, count) if count > 1 else np.array([end])
        self.end = end
        self.max_particles = max_particles
        self.records: list[dict] = []
        self._next = 0
        self._rng = np.random.default_rng(1234 + sim.comm.rank)
        #: the write of snapshots.npz the full disk refused (rank 0), else None
        self.failed: DiskFull | None = None

    def due(self, t: float) -> bool:
        """Whether the next record's time has been reached at time t."""
        return (self._next < len(self.times)
                and t >= self.times[self._next] - 1e-9 * max(abs(self.end), 1.0))

    def maybe_record(self, final: bool = False) -> None:
        """Record the current state if a record time has been reached (or ``final``)."""
        if not (self.due(self.sim.t) or (final and self._next < len(self.times))):
            return
        while self.due(self.sim.t):
            self._next += 1
        if final:
            self._next = len(self.times)
        self.records.append(self._record())

    def _record(self) -> dict:
        from flipfem.particles import transfer

        sim = self.sim
        lm, st, comm = sim.lm, sim.store, sim.comm
        n = lm.num_owned
        cols = [st.mass] + ([st.extra["tracer"]] if "tracer" in st.extra else [])
        q = transfer.p2g_cell(lm, st, np.column_stack(cols), sim.scene.particles.cell_shape)
        cells = {"density": q[:, 0] / lm.cell_volumes[:n]}
        if "tracer" in st.extra:  # the passive colour: cell tracer mass over cell mass
            cells["tracer"] = q[:, 1] / np.where(q[:, 0] > 0, q[:, 0], 1.0)
        if sim.transfer.magnetic:
            cells["magnetic_field"] = np.asarray(sim.field())     # the step's projection
        ids = comm.gather(lm.cell_logical, root=0)
        vals = {k: comm.gather(v, root=0) for k, v in cells.items()}
        n_global = comm.allreduce(len(st), op=MPI.SUM)
        frac = min(1.0, self.max_particles / max(n_global, 1))
        pick = (self._rng.random(len(st)) < frac) if frac < 1.0 else slice(None)
        parts = {"x": st.x[pick]}
        for k, v in st.arrays().items():
            if k not in ("x", "cell", "xi", "id"):     # float32: no place for ids
                parts[k] = v[pick]
        parts = {k: comm.gather(np.asarray(v, dtype=np.float32), root=0)
                 for k, v in parts.items()}
        if comm.rank != 0:
            return {}
        order = np.concatenate(ids)
        out = {"time": sim.t, "step": sim.step}
        for k, v in vals.items():
            a = np.concatenate(v)
            full = np.empty_like(a)
            full[order] = a
            out[f"cell_{k}"] = full
        for k, v in parts.items():
            out[f"particle_{k}"] = np.concatenate(v)
        return out

    def write(self) -> None:
        """Write ``snapshots.npz`` (rank 0; whole or not at all, :func:`write_whole`): arrays
        ``time`` (m,), ``X``, ``periodic`` and per record r ``r<r>_cell_<name>`` and
        ``r<r>_particle_<name>``. Where the disk is full the file is left as it was and the
        :class:`DiskFull` kept in :attr:`failed`."""
        if self.sim.comm.rank != 0:
            return
        lm = self.sim.lm
        data = {"time": np.array([r["time"] for r in self.records]),
                "step": np.array([r["step"] for r in self.records]),
                "X": lm.X, "periodic": np.asarray(lm.periodic)}
        for i, r in enumerate(self.records):
            for k, v in r.items():
                if k not in ("time", "step"):
                    data[f"r{i}_{k}"] = v
        try:
            write_whole(self.path, lambda f: np.savez_compressed(f, **data))
        except DiskFull as e:
            self.failed = e


# -- reading a run -----------------------------------------------------------------------------
@dataclass
class Frames:
    """A run's recorded states.

    Attributes:
        X: vertex array, shape (nx+1, ny+1[, nz+1], d).
        periodic: per direction.
        times: shape (m,).
        cells: per frame, name -> cell values in logical C order, (N,) or (N, c).
        particles: per frame, name -> per-particle values (possibly empty).
    """

    X: np.ndarray
    periodic: tuple
    times: np.ndarray
    cells: list = field(default_factory=list)
    particles: list = field(default_factory=list)

    @property
    def dim(self) -> int:
        return self.X.shape[-1]

    @property
    def ncells(self) -> tuple:
        return tuple(n - 1 for n in self.X.shape[:-1])

    def pick(self, times=None, count: int | None = None) -> list[int]:
        """Frame indices nearest to ``times``, or ``count`` evenly spread ones (all if None)."""
        m = len(self.times)
        if times:
            return sorted({int(np.argmin(np.abs(self.times - t))) for t in times})
        if count is None or count >= m:
            return list(range(m))
        return sorted({round(i) for i in np.linspace(0, m - 1, count)})


def load(folder: Path, source: str = "auto") -> Frames:
    """The recorded states of a run folder: ``source`` "snapshots" (snapshots.npz), "fields"
    (fields.h5 + particles.h5) or "auto" (snapshots.npz where it exists)."""
    folder = Path(folder)
    if source not in ("auto", "snapshots", "fields"):
        raise ValueError(f"source {source!r}: expected auto, snapshots or fields")
    if source == "fields":
        return _load_fields(folder)
    if (folder / "snapshots.npz").is_file() or source == "snapshots":
        return _load_snapshots(folder / "snapshots.npz")
    if (folder / "fields.h5").is_file() or any(folder.glob("fields_from*.h5")):
        return _load_fields(folder)
    raise FileNotFoundError(f"{folder}: neither snapshots.npz nor fields.h5 (is it a run folder?)")


def _load_snapshots(path: Path) -> Frames:
    z = np.load(path)
    times = z["time"]
    fr = Frames(X=z["X"], periodic=tuple(bool(p) for p in z["periodic"]), times=times)
    for i in range(len(times)):
        pre = f"r{i}_"
        fr.cells.append({k[len(pre) + 5:]: z[k] for k in z.files if k.startswith(pre + "cell_")})
        fr.particles.append({k[len(pre) + 9:]: z[k] for k in z.files
                             if k.startswith(pre + "particle_")})
    return fr


def _cell_centres(X: np.ndarray) -> np.ndarray:
    """Mean of each cell's vertices, logical C order, shape (N, d)."""
    d = X.shape[-1]
    sl = [(slice(0, -1), slice(1, None))] * d
    acc = 0.0
    for corner in np.ndindex(*(2,) * d):
        acc = acc + X[tuple(sl[a][corner[a]] for a in range(d))]
    return (acc / 2**d).reshape(-1, d)


def _load_fields(folder: Path) -> Frames:
    """The field frames of fields.h5 and, after an in-place restart that began a new fields
    file (``fields_from<step>.h5``, where fields.xdmf could not be cut back), of those files
    in order: a later file's frames replace the earlier files' frames after its step's time
    (diagnostics.csv; else its first frame's), the timeline the restart left."""
    from flipfem import scene as scn
    from flipfem.geometry import mesh

    s = scn.load(folder / "scene.toml", check_files=False)
    X = mesh.vertices_from_scene(s)
    later = sorted((int(p.stem[len("fields_from"):]), p)
                   for p in folder.glob("fields_from*.h5")
                   if p.stem[len("fields_from"):].isdigit())
    step_times = {}
    if later and (folder / "diagnostics.csv").is_file():
        d = read_diagnostics(folder / "diagnostics.csv")
        step_times = dict(zip(d["step"].astype(int).tolist(), d["time"].tolist(),
                              strict=True))
    times, frames = np.zeros(0), []
    if not later:
        times, frames = _read_fields_file(folder / "fields.h5", X)
    elif (folder / "fields.h5").is_file():
        try:         # the file the restart could not continue may be unreadable too
            times, frames = _read_fields_file(folder / "fields.h5", X)
        except (OSError, KeyError):
            pass
    for step, path in later:
        t, f = _read_fields_file(path, X)
        begun = step_times.get(step, t[0] if len(t) else np.inf)
        eps = 1e-12 * max(1.0, abs(begun))
        # the earlier frames up to the restart's step (the step's own frame: the new file's
        # where it wrote one)
        keep = times < begun - eps if len(t) and t[0] <= begun + eps else times <= begun + eps
        times = np.concatenate([times[keep], t])
        frames = [fr for fr, k in zip(frames, keep, strict=True) if k] + f
    fr = Frames(X=X, periodic=tuple(s.mesh.periodic), times=times, cells=frames)
    dumps = _particle_dumps(folder)
    for t in times:
        if dumps:
            j = int(np.argmin([abs(tt - t) for tt, _ in dumps]))
            fr.particles.append(dumps[j][1]() if abs(dumps[j][0] - t) <= 1e-9 + 0.01 * abs(t)
                                else {})
        else:
            fr.particles.append({})
    return fr


def _read_fields_file(path: Path, X: np.ndarray) -> tuple[np.ndarray, list]:
    """The times and cell fields (in the logical cell order of the vertices ``X``) of one
    DOLFINx XDMF/HDF5 fields file."""
    import h5py
    from scipy.spatial import cKDTree

    d = X.shape[-1]
    with h5py.File(path, "r") as f:
        geo = f["Mesh/mesh/geometry"][:, :d]
        top = f["Mesh/mesh/topology"][:]
        _, order = cKDTree(geo[top].mean(axis=1)).query(_cell_centres(X))
        names = list(f["Function"])
        keys = sorted(f[f"Function/{names[0]}"], key=lambda k: float(k.replace("_", ".")))
        times = np.array([float(k.replace("_", ".")) for k in keys])
        frames = []
        for k in keys:
            cells = {}
            for n in names:
                if k not in f[f"Function/{n}"]:
                    continue
                v = f[f"Function/{n}/{k}"][:]
                if v.shape[0] == geo.shape[0]:  # vertex values: the cell's mean
                    v = v[top].mean(axis=1)
                v = v[order]
                cells[n] = v[:, 0] if v.shape[1] == 1 else v
            frames.append(cells)
    return times, frames


def _particle_dumps(folder: Path) -> list:
    """(time, loader) of every particle dump: particles.h5, or the per-rank files."""
    import h5py

    files = ([folder / "particles.h5"] if (folder / "particles.h5").is_file()
             else sorted(folder.glob("particles_r*.h5")))
    if not files:
        return []
    with h5py.File(files[0], "r") as f:
        groups = [(float(f[g].attrs["time"]), g) for g in f]

    def loader(g):
        def read():
            out = {}
            for path in files:
                with h5py.File(path, "r") as f:
                    for k in f[g]:
                        out.setdefault(k, []).append(f[g][k][:])
            return {k: np.concatenate(v) for k, v in out.items()
                    if k not in ("cell", "xi", "rank")}
        return read

    return [(t, loader(g)) for t, g in sorted(groups)]


class RunData:
    """A run folder read back (:func:`flipfem.read`; serial, any process).

    Attributes:
        folder: the run folder.
        summary: ``summary.json`` ({} for runs from before it existed).
        diagnostics: ``diagnostics.csv`` as a structured array, one field per column
            (``step`` int64, the others float64), one entry per row: ``d["time"]``,
            ``d[d["step"] > 10]["kinetic"]``.
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        if not (self.folder / "diagnostics.csv").is_file():
            raise FileNotFoundError(f"{self.folder}: no diagnostics.csv (is it a run folder?)")
        s = self.folder / "summary.json"
        self.summary = json.loads(s.read_text()) if s.is_file() else {}
        cols = read_diagnostics(self.folder / "diagnostics.csv")
        self.diagnostics = np.rec.fromarrays(
            [v.astype(np.int64) if k == "step" else v for k, v in cols.items()],
            names=list(cols)).view(np.ndarray)

    def fields(self):
        """The field frames of ``fields.h5``: a :class:`Frames` with ``times``
        (m,) and per frame ``cells[i][name]``, the cell values in logical C order (vertex
        fields averaged to the cells), and the particle dump at that time where there is one."""
        return _load_fields(self.folder)

    def particle_dumps(self) -> list[tuple[int, float]]:
        """(step, time) of every particle dump, in order."""
        import h5py

        files = self._particle_files()
        if not files:
            return []
        with h5py.File(files[0], "r") as f:
            return sorted((int(g[5:]), float(f[g].attrs["time"])) for g in f
                          if g.startswith("step_"))

    def particles(self, step: int | None = None, names=None) -> dict[str, np.ndarray]:
        """The arrays ``names`` (default: all) of the particle dump at ``step`` (default: the
        last), all ranks' particles in rank order: id (int64, the particle's global id, the
        same on any number of ranks), cell (its cell's global logical id), rank (the MPI
        rank that held it), x (n, d), xi, mass, velocity, energy and the extras (moment,
        volume, tracer); :meth:`particle_columns` says what each holds. A dump written
        before particles had ids has no id and rank, and its cell is the rank's local index
        (on several ranks without MPI h5py it is in the files ``particles_r<rank>.h5``,
        read here concatenated)."""
        import h5py

        dumps = self.particle_dumps()
        if not dumps:
            raise FileNotFoundError(f"{self.folder}: no particle dumps")
        step = dumps[-1][0] if step is None else step
        out = {}
        for path in self._particle_files():
            with h5py.File(path, "r") as f:
                if f"step_{step}" not in f:
                    raise KeyError(f"no particle dump at step {step}; dumps: "
                                   + ", ".join(str(s) for s, _ in dumps))
                g = f[f"step_{step}"]
                for k in g if names is None else [k for k in names if k in g]:
                    out.setdefault(k, []).append(g[k][()])
        return {k: np.concatenate(v) for k, v in out.items()}

    def particle_columns(self, step: int | None = None) -> dict[str, dict[str, str]]:
        """What each array of the particle dump at ``step`` (default: the last) holds: name ->
        ``{"quantity": ..., "meaning": ...}`` (the datasets' attributes; the quantity in code
        units, e.g. "length", "velocity", "energy per mass"); {} for a dump written before
        the columns carried them."""
        import h5py

        dumps = self.particle_dumps()
        if not dumps:
            raise FileNotFoundError(f"{self.folder}: no particle dumps")
        step = dumps[-1][0] if step is None else step
        with h5py.File(self._particle_files()[0], "r") as f:
            g = f[f"step_{step}"]
            return {k: {a: str(g[k].attrs[a]) for a in ("quantity", "meaning")}
                    for k in g if "quantity" in g[k].attrs}

    def track(self, ids, name: str = "x") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The array ``name`` of the particles ``ids`` through every particle dump.

        Returns:
            steps (m,), times (m,) and the values, shape (m, len(ids), ...) as float64, NaN
            where a particle is not in a dump (made later by particle control, or removed).

        Raises:
            KeyError: the dumps have no ids (written before particles had them).
        """
        ids = np.asarray(ids, dtype=np.int64).ravel()
        dumps = self.particle_dumps()
        values = []
        for step, _ in dumps:
            p = self.particles(step, ("id", name))
            if "id" not in p:
                raise KeyError(f"{self.folder}: the particle dump at step {step} has no ids "
                               "(written before particles had them)")
            order = np.argsort(p["id"], kind="stable")
            have = p["id"][order]
            at = np.minimum(np.searchsorted(have, ids), max(have.size - 1, 0))
            found = (have[at] == ids) if have.size else np.zeros(ids.size, bool)
            col = np.asarray(p[name], dtype=np.float64)
            v = np.full((ids.size, *col.shape[1:]), np.nan)
            v[found] = col[order[at[found]]]
            values.append(v)
        return (np.array([s for s, _ in dumps], dtype=np.int64),
                np.array([t for _, t in dumps]), np.array(values))

    def _particle_files(self) -> list[Path]:
        one = self.folder / "particles.h5"
        return [one] if one.is_file() else sorted(self.folder.glob("particles_r*.h5"))


def read_run(folder) -> RunData:
    """Read a run folder back: :class:`RunData`."""
    return RunData(folder)
