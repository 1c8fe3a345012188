"""flipfem.compat holds every DOLFINx call whose name or signature changed after 0.5.

No other module may use those names directly (a port to a newer DOLFINx is then one file), an
unsupported version stops with one line naming the supported ones, and the helpers give what
the direct DOLFINx 0.5 calls give.
"""

import re
from pathlib import Path

import numpy as np
import pytest

from flipfem import compat

ROOT = Path(__file__).resolve().parent.parent
#: calls and attributes that DOLFINx renamed or re-shaped between 0.5 and 0.10
CHANGED = [r"\bFunctionSpace\(", r"\bVectorFunctionSpace\b", r"\bfunctionspace\(",
           r"(?<!compat\.)\bcreate_mesh\(", r"\bScatterMode\b", r"\bla\.InsertMode\b",
           r"\bIndexMap\(", r"\bVectorElement\b", r"basix\.ufl\.element", r"dofmap\.list\b",
           r"geometry\.dofmap\b", r"topology\.original_cell_index",
           r"(?<!compat\.)\bXDMFFile\b", r"\bla\.vector\(", r"\.vector\b(?!\s*\()"]


def test_no_other_module_uses_the_changed_names():
    hits = []
    for f in sorted((ROOT / "flipfem").rglob("*.py")):
        if f.name == "compat.py":
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if any(re.search(p, code) for p in CHANGED):
                hits.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, "use flipfem.compat instead:\n" + "\n".join(hits)


def test_the_grep_catches_a_direct_call():
    line = "    V = fem.FunctionSpace(msh, ('Lagrange', 1))"
    assert any(re.search(p, line) for p in CHANGED)
    for ok in ("    V = compat.function_space(msh, 'Lagrange', 1)",
               "    m = compat.create_mesh(comm, cells, pts, 'quadrilateral')",
               "    mat.setValuesRCV(r, r, v, addv=PETSc.InsertMode.ADD_VALUES)"):
        assert not any(re.search(p, ok) for p in CHANGED), ok
    assert any(re.search(p, "f.x.scatter_reverse(la.InsertMode.add)") for p in CHANGED)


@pytest.mark.parametrize("version", ["0.4.1", "0.6.0", "0.11.0", "1.0.0", "main"])
def test_unsupported_versions_stop_with_one_line(version):
    with pytest.raises(ImportError) as e:
        compat.check_version(version)
    msg = str(e.value)
    assert "\n" not in msg and "0.5" in msg and "0.10" in msg and version in msg


@pytest.mark.parametrize("version,parsed", [("0.5.2", (0, 5)), ("0.7.3", (0, 7)),
                                            ("0.10.0.post5", (0, 10))])
def test_supported_versions(version, parsed):
    assert compat.check_version(version) == parsed


def test_helpers_match_the_dolfinx_0_5_calls(comm):
    import dolfinx
    from dolfinx import fem, la
    from dolfinx import mesh as dmesh

    if compat.NEW:
        pytest.skip(f"DOLFINx {dolfinx.__version__}: the 0.5 calls are not there to compare")
    assert compat.ADD == la.ScatterMode.add
    msh = dmesh.create_unit_square(comm, 3, 2, dmesh.CellType.quadrilateral)
    V = compat.function_space(msh, "Lagrange", 1)
    W = compat.vector_function_space(msh, "DG", 0, dim=3)
    assert V.dofmap.index_map.size_global == 12 and W.dofmap.index_map_bs == 3
    ref = fem.FunctionSpace(msh, ("Lagrange", 1))
    assert np.array_equal(compat.cell_dofs(V.dofmap, 4), ref.dofmap.list.array.reshape(-1, 4))
    assert compat.geometry_dofs(msh, 4).shape == (msh.topology.index_map(2).size_local, 4)
    n = msh.topology.index_map(2).size_local
    assert compat.original_cell_index(msh)[:n].size == n
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    cells = np.array([[0, 1, 2, 3]], dtype=np.int64)
    if comm.rank:
        X, cells = X[:0], cells[:0]
    m = compat.create_mesh(comm, cells, X, "quadrilateral")
    assert m.topology.index_map(2).size_global == 1
    imap = compat.index_map(comm, 2, np.zeros(0, np.int64), np.zeros(0, np.int32))
    v = compat.vector(imap, 3)
    assert v.array.size == 6
