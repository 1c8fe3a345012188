"""docs/api.md, the reference of flipfem's public Python API, generated from the docstrings.

``python -m flipfem.apidoc > docs/api.md`` (``make docs``) writes it, and
``tests/test_api.py`` checks that the file is current and that every public name exists, so
the reference cannot drift from the code. Each entry is an object's own docstring under its
signature; the signatures are read from the source (defaults as written, e.g.
``MPI.COMM_WORLD``, not their reprs, which hold memory addresses), so the file is the same from
one process to the next.

What is public: the ``__all__`` of :mod:`flipfem` and of each subpackage, and the names this
module lists in :data:`SECTIONS`: the scene (:mod:`flipfem.scene`), the driver
(:mod:`flipfem.run.simulation`) and the run folder (:mod:`flipfem.run.io`,
:mod:`flipfem.run.plot`), modules without an ``__all__`` of their own. The other modules of
the lower layers stay importable (the demos and benchmarks use them) but are not the API:
their names may change from one version to the next.

In the top layer of ``tests/test_layers.py`` with :mod:`flipfem.cli`: it imports the run layer
and the scene to read their docstrings.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pprint
import re
import textwrap
from pathlib import Path

#: the example of docs/api.md, run as it is by tests/test_api.py (in a temporary folder)
EXAMPLE = '''\
import flipfem
from flipfem import scene as scn
from flipfem.run import simulation

# a built-in scene made smaller, as `flipfem run default --set KEY=VALUE ...` would
s = scn.load("default", ["mesh.cells=[8, 16]", "particles.per_cell=[2, 2]",
                         "time.end=0.1", "output.snapshot_times=[]"])

# stepped by hand: advance() is one FLIP step, totals() the energies at the current state
sim = simulation.Simulation(s)
while sim.t < s.time.end * (1 - 1e-12):
    figures = sim.advance()          # dt, Newton and Krylov iterations, ...
energy = sim.totals()["total"]
sim.destroy()                        # free the PETSc solvers
print(f"{sim.step} steps to t = {sim.t:.3g}, total energy {energy:.6g}")

# or run into a run folder (diagnostics.csv, fields, particles), then read it back
print(simulation.run(s, folder="runs/api-example", quiet=True))
r = flipfem.read("runs/api-example")
print(r.diagnostics["time"][-1], r.diagnostics["kinetic"][-1], r.summary["status"])
'''

#: (title, the section's text, the public names it documents, an example or None); a class
#: entry documents its public methods and properties too
SECTIONS = (
    ("Building a scene", """\
A scene is a frozen, validated `Scene`. `load` reads a TOML file or a built-in scene (by
name: `builtin_scenes()`) and applies overrides written as on the command line
(`"section.key=value"`, the value in TOML syntax), so `scn.load("default",
["mesh.cells=[48, 96]"])` is `flipfem run default --set mesh.cells=[48,96]`. Every key is
listed in [scenes.md](scenes.md). Bad input raises `SceneError`, whose text is the one line
the command line prints.

`flipfem.scene` has no `loads` or `from_dict`: a scene from a dict is `validate(raw,
where)`, the step `load` takes after reading its file (`where` names the source in error
messages), and from a TOML string `validate(tomllib.loads(text), "<string>")`;
`apply_overrides(raw, overrides)` applies `--set` strings to such a dict first. A relative
`mesh.file` is then looked up from the working folder (`base_dir`, default `.`).""",
     ("flipfem.scene.load", "flipfem.scene.validate", "flipfem.scene.apply_overrides",
      "flipfem.scene.builtin_scenes", "flipfem.scene.resolve", "flipfem.scene.Scene",
      "flipfem.options.SceneError"), None),
    ("Running", """\
`Simulation(scene)` builds the mesh, seeds the particles and sets up the solvers
(collective: every MPI rank calls it); `advance()` makes one FLIP step (P2G, the implicit grid
step, G2P, the move) and returns its figures; `sim.t` and `sim.step` count time and steps,
`sim.scene` is the scene, `sim.store` the particles, `sim.lm` the logical mesh.
`destroy()` frees its PETSc objects. `run(scene, folder)` is what `flipfem run` does: the
whole run with its outputs (diagnostics, fields, particles, checkpoints, pictures) into a run
folder, and a one-paragraph summary as its result. The example, which `tests/test_api.py`
runs as it is:""",
     ("flipfem.run.simulation.Simulation", "flipfem.run.simulation.run",
      "flipfem.run.simulation.preflight", "flipfem.run.simulation.SolverFailure",
      "flipfem.run.simulation.RunInterrupted"), EXAMPLE),
    ("Reading results", """\
`flipfem.read(folder)` reads a run folder back (serially, in any process): the rows of
`diagnostics.csv` as a structured array (`r.diagnostics["kinetic"]`; the leading columns
are `DIAGNOSTIC_COLUMNS`), the field frames, the particle dumps and `summary.json`.
`run_pictures` draws a folder's pictures as `flipfem plot` does.""",
     ("flipfem.read", "flipfem.run.io.RunData", "flipfem.run.io.read_run",
      "flipfem.run.io.read_diagnostics", "flipfem.run.io.DIAGNOSTIC_COLUMNS",
      "flipfem.run.io.load", "flipfem.run.io.Frames", "flipfem.run.plot.run_pictures"), None),
    ("The command", """\
The `flipfem` command of an installed flipfem is `flipfem.main` (pyproject.toml's console
script): a check for the modules that come from Debian, then the command line
(`flipfem.cli`; `flipfem --help`).""",
     ("flipfem.main",), None),
)

#: what an object without a docstring does, shown in its place; tests/test_api.py fails when
#: the object gets a docstring of its own (the note is then to be removed)
NOTES = {
    "flipfem.run.simulation.Simulation.destroy":
        "Free the PETSc objects of the step solver, the transfers and the field diagnostics "
        "(collective). Call it when done with a simulation.",
    "flipfem.scene.Scene.to_dict":
        "The effective scene as nested dicts, section -> key -> value (what "
        ":meth:`to_toml` writes; the box-only mesh keys left out for a gmsh mesh).",
    "flipfem.scene.Scene.name":
        "The scene's name: `[scene] name`, by default the scene file's stem; it names the "
        "run folder `runs/<name>-<time>`.",
    "flipfem.run.io.Frames.dim": "The mesh dimension, 2 or 3.",
    "flipfem.run.io.Frames.ncells": "The logical cell counts, one per direction.",
}

_SECTION = re.compile(r"(Args|Arguments|Attributes|Raises|Returns|Yields|Examples?):")
_ITEM = re.compile(r"(\S[^:]*?):(?:\s+(.*))?")
_ROLE = re.compile(r":(?:func|class|meth|mod|data|attr|exc|obj):`(~?)([^`]+)`")


def resolve(name: str):
    """The object ``name`` names (module, then attributes), and the module it is found in."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        candidate = ".".join(parts[:i])
        try:
            obj = module = importlib.import_module(candidate)
        except ModuleNotFoundError as e:
            if not (e.name and (candidate + ".").startswith(e.name + ".")):
                raise       # not the candidate (or a parent) missing: a module it imports
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj, module
    raise ImportError(f"{name}: no such module")


def public_names() -> dict[str, list[str]]:
    """Package -> its ``__all__``, for flipfem and every subpackage of the source tree."""
    root = Path(__file__).resolve().parent
    out = {}
    for init in sorted(root.rglob("__init__.py")):
        parts = init.parent.relative_to(root.parent).parts
        name = ".".join(parts)
        out[name] = list(getattr(importlib.import_module(name), "__all__", None) or [])
    return out


def documented_names() -> list[str]:
    """Every name of :data:`SECTIONS`, with the public members of its classes."""
    out = []
    for _, _, names, _ in SECTIONS:
        for name in names:
            out.append(name)
            obj, _ = resolve(name)
            if inspect.isclass(obj):
                out += [f"{name}.{m}" for m in _members(obj)]
    return out


def markdown() -> str:
    """The text of docs/api.md."""
    out = ["# Python API reference", "",
           "Generated by `python -m flipfem.apidoc` (`make docs`) from the docstrings;",
           "`tests/test_api.py` checks that this file is current. The command line is in the",
           "[README](../README.md), the scene keys in [scenes.md](scenes.md).", "",
           "## Public names", "",
           "The public names of each package are its `__all__`; the modules without one that",
           "belong to the API (the scene, the driver, the run folder) are listed in the",
           "sections below. The other modules stay importable (the demos and benchmarks use",
           "them) but are not the API: their names may change. `flipfem.grid.physics` and",
           "`flipfem.problems.conditions` name the extension points: the physics terms and",
           "the registry of initial conditions (docs/architecture.md, \"Where to add\").", "",
           "| package | `__all__` |", "|---|---|"]
    for package, names in public_names().items():
        shown = ", ".join(f"`{n}`" for n in names) if names else "(none)"
        out.append(f"| `{package}` | {shown} |")
    for title, text, names, example in SECTIONS:
        out += ["", f"## {title}", "", text, ""]
        if example:
            out += ["```python", example.rstrip(), "```", ""]
        for name in names:
            out += _entry(name)
    return "\n".join(out).rstrip() + "\n"


# -- one entry ---------------------------------------------------------------------------------
def _entry(name: str) -> list[str]:
    obj, _ = resolve(name)
    if inspect.isclass(obj):
        out = [f"### class `{name}`", ""]
        init = _function_node(obj, "__init__")
        if init is not None:
            out += _code(f"{obj.__name__}{_signature(init, skip_self=True)}")
        out += _doc(name, obj)
        for member in _members(obj):
            attr = inspect.getattr_static(obj, member)
            kind = "property" if isinstance(attr, property) else "method"
            out += [f"#### {kind} `{obj.__name__}.{member}`", ""]
            if kind == "method":
                out += _code(f"{member}{_signature(_function_node(obj, member), True)}")
            out += _doc(f"{name}.{member}", attr.fget if kind == "property" else attr)
        return out
    if inspect.isfunction(obj):
        node = _function_node(obj)
        return [f"### `{name}`", "", *_code(f"{obj.__name__}{_signature(node)}"),
                *_doc(name, obj)]
    comment = _constant_comment(name)
    prefix = f"{name.rpartition('.')[2]} = "
    value = pprint.pformat(obj, width=96 - len(prefix), compact=True)
    value = value.replace("\n", "\n" + " " * len(prefix))
    return [f"### `{name}`", "", *_code(prefix + value),
            *([_inline(comment), ""] if comment else [])]


def _members(cls) -> list[str]:
    """The public methods and properties ``cls`` defines itself, in source order."""
    node = _class_node(cls)
    out = []
    for item in node.body:
        if isinstance(item, ast.FunctionDef) and not item.name.startswith("_"):
            out.append(item.name)
    return out


def _class_node(cls) -> ast.ClassDef:
    return ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0]


def _function_node(obj, member: str | None = None) -> ast.FunctionDef | None:
    if member is None:
        return ast.parse(textwrap.dedent(inspect.getsource(obj))).body[0]
    for item in _class_node(obj).body:
        if isinstance(item, ast.FunctionDef) and item.name == member:
            return item
    return None


def _signature(node: ast.FunctionDef, skip_self: bool = False) -> str:
    """``(a: int = 1, *, b=2) -> str`` as written in the source; one parameter a line when
    the line would be long."""
    a = node.args

    def one(arg, default):
        text = arg.arg + (f": {ast.unparse(arg.annotation)}" if arg.annotation else "")
        if default is not None:
            text += (" = " if arg.annotation else "=") + ast.unparse(default)
        return text

    positional = a.posonlyargs + a.args
    defaults = [None] * (len(positional) - len(a.defaults)) + list(a.defaults)
    params = [one(p, d) for p, d in zip(positional, defaults, strict=True)]
    if a.posonlyargs:
        params.insert(len(a.posonlyargs), "/")
    if a.vararg:
        params.append("*" + one(a.vararg, None))
    elif a.kwonlyargs:
        params.append("*")
    params += [one(p, d) for p, d in zip(a.kwonlyargs, a.kw_defaults, strict=True)]
    if a.kwarg:
        params.append("**" + one(a.kwarg, None))
    if skip_self and params and params[0] in ("self", "cls"):
        params = params[1:]
    returns = f" -> {ast.unparse(node.returns)}" if node.returns else ""
    line = f"({', '.join(params)}){returns}"
    if len(line) + len(node.name) <= 92 or not params:
        return line
    return "(\n" + "".join(f"    {p},\n" for p in params) + f"){returns}"


def _code(text: str) -> list[str]:
    return ["```python", text, "```", ""]


def _constant_comment(name: str) -> str:
    """The ``#:`` comment above the assignment of module constant ``name``, if any."""
    module, _, attr = name.rpartition(".")
    lines = inspect.getsource(importlib.import_module(module)).splitlines()
    for i, line in enumerate(lines):
        if re.match(rf"{re.escape(attr)}\s*(:[^=]*)?=", line):
            j = i
            while j > 0 and lines[j - 1].startswith("#:"):
                j -= 1
            return " ".join(x[2:].strip() for x in lines[j:i])
    return ""


def _doc(name: str, obj) -> list[str]:
    doc = inspect.getdoc(obj) if obj.__doc__ else None
    if inspect.isclass(obj) and obj.__doc__ is None:
        doc = None
    if not doc:
        note = NOTES.get(name)
        return [_inline(note), ""] if note else ["(no docstring)", ""]
    return [*_markdown(doc), ""]


def _inline(text: str) -> str:
    """reST inline markup as Markdown: ````x```` -> `x`, :func:`~a.b` -> `b`; a ``<``
    outside code escaped (``<builtin:NAME>`` is no link)."""
    text = _ROLE.sub(lambda m: "`" + (m[2].rpartition(".")[2] if m[1] else m[2]) + "`", text)
    parts = text.replace("``", "`").split("`")
    return "`".join(p if i % 2 else p.replace("<", "\\<") for i, p in enumerate(parts))


def _markdown(doc: str) -> list[str]:
    """A Google-style docstring as Markdown: the sections (Args:, Raises:, ...) as bold
    headings with their items as a list, ``::`` blocks as code blocks."""
    lines, out, i = doc.splitlines(), [], 0
    while i < len(lines):
        line = lines[i]
        section = _SECTION.fullmatch(line.strip()) if not line.startswith(" ") else None
        if section:
            i, items = _section_body(lines, i + 1)
            out += [*([""] if out and out[-1] else []), f"**{section[1]}:**", ""]
            if section[1] in ("Returns", "Yields"):
                out.append(_inline(" ".join(t for _, t in items)))
            else:
                out += [f"- `{k}`: {_inline(t)}" if k else f"- {_inline(t)}" for k, t in items]
            out.append("")
            continue
        if line.rstrip().endswith("::"):
            out.append(_inline(line.rstrip()[:-1]))
            i += 1
            block = []
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith(" ")):
                block.append(lines[i])
                i += 1
            out += ["", "```", *textwrap.dedent("\n".join(block)).strip("\n").splitlines(),
                    "```", ""]
            continue
        out.append(_inline(line))
        i += 1
    while out and not out[-1]:
        out.pop()
    return out


def _section_body(lines: list[str], i: int) -> tuple[int, list[tuple[str | None, str]]]:
    """The items of a docstring section from line ``i``: (key or None, text) each, a key at
    the section's indentation and its continuation lines deeper."""
    items: list[tuple[str | None, str]] = []
    indent = None
    while i < len(lines) and (not lines[i].strip() or lines[i].startswith(" ")):
        line = lines[i]
        i += 1
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth <= indent:
            m = _ITEM.fullmatch(line.strip())
            if m and " " not in m[1].strip("`*"):
                items.append((m[1], m[2] or ""))
            else:
                items.append((None, line.strip()))
        elif items:
            key, text = items[-1]
            items[-1] = (key, f"{text} {line.strip()}".strip())
    return i, items


if __name__ == "__main__":
    print(markdown(), end="")
