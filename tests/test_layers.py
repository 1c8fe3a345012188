"""The package's layers (docs/architecture.md): every module imports only from its own layer or
the layers below it, and no modules import each other in a circle. Read from the sources with
:mod:`ast` (imports inside functions count too), so nothing is imported to check it."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "flipfem"

#: lowest first; a module belongs to the first entry whose name is its name or a prefix of it
LAYERS = (
    ("base", ("flipfem.compat", "flipfem.options", "flipfem.jit")),
    ("geometry", ("flipfem.geometry",)),
    ("theory", ("flipfem.theory",)),
    ("grid", ("flipfem.grid",)),
    ("particles", ("flipfem.particles",)),
    ("field", ("flipfem.field",)),
    ("problems", ("flipfem.problems",)),
    ("scene", ("flipfem.scene",)),
    ("run", ("flipfem.run",)),
    ("top", ("flipfem.cli", "flipfem.__main__", "flipfem.apidoc", "flipfem")),
)


def layer_of(module: str) -> int:
    for rank, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if module == p or (p != "flipfem" and module.startswith(p + ".")):
                return rank
    raise AssertionError(f"{module}: in no layer of LAYERS")


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The flipfem modules ``path`` imports (``from flipfem.x import y`` is flipfem.x.y when
    that is a module, else flipfem.x)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            for a in node.names:
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base)
    return {m for m in found if m == "flipfem" or m.startswith("flipfem.")}


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports(path, name, known) - {name} for name, path in mods.items()}


def test_every_module_is_in_a_layer():
    for name in modules():
        layer_of(name)


def test_no_import_runs_upward():
    """(The package root ``flipfem`` itself, for its ``__version__``, may be imported from any
    layer: its module-level code imports nothing, see the next test.)"""
    upward = [f"{name} ({LAYERS[layer_of(name)][0]}) imports {dep} ({LAYERS[layer_of(dep)][0]})"
              for name, deps in graph().items() for dep in sorted(deps - {"flipfem"})
              if layer_of(dep) > layer_of(name)]
    assert not upward, "\n".join(upward)


def test_the_package_root_imports_nothing_when_imported():
    body = ast.parse((PACKAGE / "__init__.py").read_text()).body
    assert not [n for n in body if isinstance(n, (ast.Import, ast.ImportFrom))]


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    # a package's __init__ that imports its own submodules is not a circle of modules
    g = {name: {d for d in deps if not name.startswith(d + ".")} for name, deps in graph().items()}
    assert not cycles(g), cycles(g)


@pytest.mark.parametrize("g, expected", [
    ({"a": {"b"}, "b": {"a"}, "c": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
])
def test_the_circle_finder_finds_circles(g, expected):
    assert cycles(g) == expected


def test_the_checks_see_an_upward_import(tmp_path):
    """The checker itself: a geometry module that imports the run layer is reported."""
    p = tmp_path / "bad.py"
    p.write_text("def f():\n    from flipfem.run import simulation\n")
    deps = imports(p, "flipfem.geometry.bad", set(modules()))
    assert deps == {"flipfem.run.simulation"}
    assert layer_of("flipfem.run.simulation") > layer_of("flipfem.geometry.bad")
