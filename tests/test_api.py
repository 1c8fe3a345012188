"""The public Python API: docs/api.md is what flipfem.apidoc makes of the docstrings now,
every public name (the packages' ``__all__``, the names docs/api.md documents) exists, and the
reference's example runs as it is written."""

import importlib
import importlib.util
import pydoc
from pathlib import Path

import pytest

from flipfem import apidoc

ROOT = Path(__file__).resolve().parent.parent


def test_api_md_is_current():
    current = (ROOT / "docs" / "api.md").read_text()
    assert current == apidoc.markdown(), (
        "docs/api.md is stale: `make docs` (or python -m flipfem.apidoc > docs/api.md)")


@pytest.mark.parametrize("package", sorted(apidoc.public_names()))
def test_every_all_name_exists(package):
    """A name of ``__all__`` is an attribute of its package or one of its submodules."""
    mod = importlib.import_module(package)
    assert isinstance(getattr(mod, "__all__", None), list), f"{package} has no __all__"
    missing = [n for n in mod.__all__ if not hasattr(mod, n)
               and importlib.util.find_spec(f"{package}.{n}") is None]
    assert not missing, f"{package}.__all__ names what it does not have: {missing}"
    assert len(set(mod.__all__)) == len(mod.__all__), f"{package}.__all__ repeats a name"


def test_every_documented_name_exists():
    names = apidoc.documented_names()
    assert "flipfem.run.simulation.Simulation.advance" in names
    for name in names:
        apidoc.resolve(name)     # raises for a name that is gone


def test_notes_only_stand_in_for_missing_docstrings():
    """A note of apidoc.NOTES is shown where an object has no docstring; once it has one,
    the note is to go."""
    for name in apidoc.NOTES:
        obj, _ = apidoc.resolve(name)
        obj = obj.fget if isinstance(obj, property) else obj
        assert not obj.__doc__, f"{name} has a docstring now: remove its note in apidoc.NOTES"


def test_help_lists_the_public_names():
    import flipfem

    text = pydoc.render_doc(flipfem, renderer=pydoc.plaintext)
    for name in ("main(", "read(", "__version__"):
        assert name in text


def test_the_docstring_converter():
    doc = ("Do a thing with ``x``.\n\nArgs:\n    x: the input,\n        on two lines.\n"
           "    y_z: another.\n\nReturns:\n    The result: a number.\n\n"
           "Example::\n\n    [mesh]\n    kind = \"box\"\n\nSee :func:`~flipfem.scene.load`.")
    md = apidoc._markdown(doc)
    assert md[0] == "Do a thing with `x`."
    assert "- `x`: the input, on two lines." in md and "- `y_z`: another." in md
    assert "The result: a number." in md
    i = md.index("```")
    assert md[i + 1:i + 3] == ["[mesh]", 'kind = "box"']
    assert md[-1] == "See `load`."


def test_the_signatures_are_the_source_s():
    import ast

    node = ast.parse("def f(a, b: int = 1, *args, c=None, **kw) -> str: pass").body[0]
    assert apidoc._signature(node) == "(a, b: int = 1, *args, c=None, **kw) -> str"
    assert "comm: MPI.Comm = MPI.COMM_WORLD" in (ROOT / "docs" / "api.md").read_text()


def test_the_example_runs(tmp_path, monkeypatch, capsys, comm):
    """The reference's example, as it is written, in an empty folder."""
    monkeypatch.chdir(comm.bcast(str(tmp_path), root=0))
    exec(compile(apidoc.EXAMPLE, "docs/api.md example", "exec"), {"__name__": "example"})
    out = capsys.readouterr().out
    if comm.rank == 0:
        assert "steps to t = 0.1" in out and "finished" in out
