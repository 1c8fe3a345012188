"""Initial conditions from outside flipfem: a Python file or module that a scene names, and
the installed plugins of the entry-point group :data:`ENTRY_POINT_GROUP`.

A scene names a user's condition by reference, ``initial.kind = "FILE.py:NAME"`` (a path
relative to the scene file's folder, or absolute) or ``"MODULE:NAME"`` (an importable
module); ``NAME`` is an :class:`~flipfem.problems.conditions.base.InitialCondition` defined
at the module level. :func:`load_reference` loads it and registers it under a key of its own
(the file's absolute path and ``NAME``, or the reference of a module), so that the scene
validates its parameters through its option table like those of a built-in condition.

A run folder keeps the source of such a condition, ``RUN_DIR/conditions/<file name>``
(:func:`provenance`, written by :func:`flipfem.run.io.write_provenance` with its sha256 in
``versions.json``), and the effective scene of a file's condition names that copy,
``"conditions/<file name>:NAME"`` (:func:`written_kind`): a restart, ``flipfem.read`` and
``flipfem plot`` of the run folder load the code the run started with. A module's condition
stays a module reference (installed code: a restart imports it again); its source is copied
for the record.

Plugins: every entry point of the group ``flipfem.conditions`` names an ``InitialCondition``
or a callable returning one; :func:`load_plugins` (run when
:mod:`flipfem.problems.conditions` is imported) registers them by name. A plugin that fails
to load is reported in one line on stderr and left out.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from flipfem.problems.conditions.base import INITIAL_CONDITIONS, InitialCondition, register

#: the entry-point group of plugin conditions
ENTRY_POINT_GROUP = "flipfem.conditions"
#: the folder of a run folder that holds the source of the run's user condition
COPY_FOLDER = "conditions"


class ConditionLoadError(ValueError):
    """A user's condition that cannot be loaded; ``str(err)`` is one line."""


@dataclass(frozen=True)
class Loaded:
    """A condition loaded from a file or module.

    Attributes:
        key: its key in the registry (the ``initial.kind`` of the validated scene).
        written: the ``initial.kind`` of the effective scene (a run folder's scene.toml).
        source: the file its code was read from.
        code: the bytes of that file as loaded.
    """

    key: str
    written: str
    source: Path
    code: bytes

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.code).hexdigest()


#: registry key -> the condition loaded from a file or a module
LOADED: dict[str, Loaded] = {}
#: condition name -> ``"name = value"`` of the entry point that registered it
PLUGINS: dict[str, str] = {}
_PLUGINS_TRIED: set[tuple[str, str]] = set()


def is_reference(kind: str) -> bool:
    """Whether ``initial.kind`` names a file's or a module's condition (``X:NAME``)."""
    return ":" in kind


def registered_names() -> list[str]:
    """The names a scene can give as a plain ``initial.kind``: the built-in conditions and
    the plugins (not the references loaded so far)."""
    return sorted(k for k in INITIAL_CONDITIONS if not is_reference(k))


def written_kind(key: str) -> str:
    """The ``initial.kind`` an effective scene writes for the registry key ``key``."""
    loaded = LOADED.get(key)
    return loaded.written if loaded else key


def load_reference(ref: str, folders: Iterable[Path]) -> str:
    """Load and register the condition ``ref`` (``"FILE.py:NAME"`` or ``"MODULE:NAME"``);
    returns its registry key. A relative file is looked for in ``folders``, in order. A file
    is executed again only when its content changed since it was last loaded.

    Raises:
        ConditionLoadError: no such file or module, it fails to execute, it has no ``NAME``,
            ``NAME`` is not an InitialCondition, or its name is that of a registered one.
    """
    target, _, attr = ref.rpartition(":")
    if not target or not attr.isidentifier():
        raise ConditionLoadError(f"got {ref!r}; a condition of a Python file or module is "
                                 "named \"FILE.py:NAME\" or \"MODULE:NAME\"")
    if target.endswith(".py") or "/" in target or "\\" in target:
        path = _find(target, folders)
        code = path.read_bytes()
        key = f"{path}:{attr}"
        old = LOADED.get(key)
        if old is not None and old.code == code and key in INITIAL_CONDITIONS:
            return key
        module = _exec_file(path, code)
        where, written = path.name, f"{COPY_FOLDER}/{path.name}:{attr}"
    else:
        module = _import(target)
        path = Path(getattr(module, "__file__", "") or target)
        code = path.read_bytes() if path.is_file() else b""
        key = written = ref
        where = f"module {target}"
    obj = getattr(module, attr, None)
    if obj is None:
        found = sorted(k for k, v in vars(module).items() if isinstance(v, InitialCondition))
        raise ConditionLoadError(f"{where} has no {attr!r}; " + (
            "its InitialCondition objects: " + ", ".join(found) if found
            else "it defines no InitialCondition"))
    if not isinstance(obj, InitialCondition):
        raise ConditionLoadError(f"{attr!r} in {where} is a {type(obj).__name__}, not an "
                                 "InitialCondition (flipfem.problems.conditions)")
    taken = INITIAL_CONDITIONS.get(obj.name)
    if (taken is not None and taken is not obj) or is_reference(obj.name):
        raise ConditionLoadError(
            f"{attr!r} in {where} is named {obj.name!r}, " + (
                "the name of a registered initial condition (built-in or plugin): "
                "give it another name" if taken is not None else "which holds a ':'"))
    INITIAL_CONDITIONS[key] = obj
    LOADED[key] = Loaded(key=key, written=written, source=path, code=code)
    return key


def _find(name: str, folders: Iterable[Path]) -> Path:
    p = Path(name)
    candidates = [p] if p.is_absolute() else [Path(f) / p for f in folders]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    looked = ", ".join(dict.fromkeys(str(c.parent) for c in candidates))
    raise ConditionLoadError(f"file not found: {name} (looked in {looked})")


def _exec_file(path: Path, code: bytes):
    """The module of a condition's file, executed from ``code`` (its bytes): the same bytes
    are what a run folder keeps (:func:`provenance`)."""
    digest = hashlib.sha256(str(path).encode() + b"\0" + code).hexdigest()[:16]
    name = f"flipfem_user_condition_{digest}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module      # dataclasses and pickling look a module up by name
    try:
        exec(compile(code, str(path), "exec"), module.__dict__)
    except Exception as e:
        del sys.modules[name]
        raise ConditionLoadError(f"{path.name} fails to load: {_one_line(e, str(path))}"
                                 ) from None
    return module


def _import(name: str):
    try:
        return importlib.import_module(name)
    except Exception as e:
        raise ConditionLoadError(f"module {name} cannot be imported: {_one_line(e)}") from None


def _one_line(e: BaseException, filename: str | None = None) -> str:
    """``Type: message`` of an exception on one line, with the line of ``filename`` where it
    was raised."""
    line = getattr(e, "lineno", None) if isinstance(e, SyntaxError) else None
    tb = e.__traceback__
    while tb is not None:
        if filename and tb.tb_frame.f_code.co_filename == filename:
            line = tb.tb_lineno
        tb = tb.tb_next
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" + (f" (line {line})" if line else "")


def provenance(key: str, folder: Path) -> dict[str, str]:
    """Copy the source of the condition ``key`` into ``folder/conditions/`` (a run folder)
    and return the entries of ``versions.json`` that record it: the scene's kind, the copy and
    its sha256 (a plugin: its entry point and distribution). Built-in conditions: {}."""
    loaded = LOADED.get(key)
    if loaded is not None:
        dest = Path(folder) / COPY_FOLDER / loaded.source.name
        dest.parent.mkdir(exist_ok=True)
        dest.write_bytes(loaded.code)
        return {"initial_condition": loaded.written,
                "initial_condition_source": f"{COPY_FOLDER}/{dest.name}",
                "initial_condition_origin": str(loaded.source),
                "initial_condition_sha256": loaded.sha256}
    if key in PLUGINS:
        return {"initial_condition": key, "initial_condition_plugin": PLUGINS[key]}
    return {}


def load_plugins(report=None) -> list[str]:
    """Register the condition of every entry point of :data:`ENTRY_POINT_GROUP` not tried
    before; returns the names registered. An entry point that fails to load, that gives no
    InitialCondition or whose name is taken is left out, with one line to ``report``
    (default: stderr, on MPI rank 0)."""
    report = report or _warn
    names = []
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if (ep.name, ep.value) in _PLUGINS_TRIED:
            continue
        _PLUGINS_TRIED.add((ep.name, ep.value))
        text = f"{ep.name} = {ep.value}"
        try:
            obj = ep.load()
            ic = obj if isinstance(obj, InitialCondition) or not callable(obj) else obj()
            if not isinstance(ic, InitialCondition):
                raise TypeError(f"gives a {type(ic).__name__}, not an InitialCondition")
            if INITIAL_CONDITIONS.get(ic.name) is not ic:
                if ic.name in INITIAL_CONDITIONS or is_reference(ic.name):
                    raise ValueError(f"its name {ic.name!r} is "
                                     + ("taken" if ic.name in INITIAL_CONDITIONS
                                        else "not a plain name (it holds a ':')"))
                register(ic)
        except Exception as e:
            report(f"flipfem: warning: plugin condition {text} (entry points "
                   f"{ENTRY_POINT_GROUP}) not loaded: {_one_line(e)}")
            continue
        dist = getattr(ep, "dist", None)
        PLUGINS[ic.name] = text + (f" ({dist.name} {dist.version})" if dist else "")
        names.append(ic.name)
    return names


def _warn(line: str) -> None:
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is None or mpi.COMM_WORLD.rank == 0:
        print(line, file=sys.stderr, flush=True)
