"""Scene files: strict parsing, one-line errors naming the key, defaults, overrides, docs."""

from pathlib import Path

import pytest

from flipfem import cli, scene
from flipfem.options import SceneError

ROOT = Path(__file__).resolve().parent.parent

GOOD = """
[mesh]
kind = "box"
size = [2.0, 1.0]
cells = [8, 4]
periodic = [true, false]

[initial]
kind = "uniform"
density = 1.0
pressure = 0.6
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_scene_is_frozen_and_typed(tmp_path):
    s = scene.load(write(tmp_path, GOOD))
    assert s.dim == 2
    assert s.mesh.cells == (8, 4)
    assert s.mesh.periodic == (True, False)
    assert s.physics.terms == ("hydro",)
    assert s.particles.per_cell == (4, 4)
    assert s.initial.params["pressure"] == 0.6
    assert s.time.cfl == 0.5 and s.time.dt is None
    with pytest.raises(AttributeError):
        s.mesh.cells = (1, 1)
    with pytest.raises(TypeError):
        s.initial.params["density"] = 2.0


def test_effective_scene_round_trips(tmp_path):
    s = scene.load(write(tmp_path, GOOD), ["solver.theta=0.75", "time.dt=0.01"])
    again = scene.load(write(tmp_path, s.to_toml(), "again.toml"))
    assert again.to_dict() == s.to_dict()
    assert again.solver.theta == 0.75 and again.time.dt == 0.01 and again.time.cfl is None


def test_override_applies_and_names_itself(tmp_path):
    p = write(tmp_path, GOOD)
    assert scene.load(p, ["physics.gamma=1.4"]).physics.gamma == 1.4
    assert scene.load(p, ["initial.kind=uniform", "initial.density=3"]).initial.params[
        "density"] == 3.0
    with pytest.raises(SceneError) as e:
        scene.load(p, ["physics.gamma=0.9"])
    assert str(e.value).startswith("--set physics.gamma=0.9: physics.gamma:")


# (text replacement or addition, key the message must name)
BAD = [
    ("[mesh]\nkind = \"box\"\ncells = [8, 4]\ncolour = 3\n", "mesh.colour"),
    ("[meshes]\nkind = \"box\"\n", "meshes"),
    ("[mesh]\ncells = [8, \"4\"]\n", "mesh.cells"),
    ("[mesh]\ncells = 8\n", "mesh.cells"),
    ("[mesh]\ncells = [8, 0]\n", "mesh.cells"),
    ("[mesh]\ncells = [8, 4]\nsize = [1.0, -1.0]\n", "mesh.size"),
    ("[mesh]\ncells = [8, 4]\nperiodic = [true]\n", "mesh.periodic"),
    ("[initial]\nkind = \"uniform\"\ndensity = -1.0\n", "initial.density"),
    ("[initial]\nkind = \"uniform\"\ndensity = 0.0\n", "initial.density"),
    ("[initial]\nkind = \"uniform\"\npressure = 0\n", "initial.pressure"),
    ("[initial]\nkind = \"uniform\"\ntemperature = 1.0\n", "initial.temperature"),
    ("[initial]\nkind = \"no_such_problem\"\n", "initial.kind"),
    ("[time]\ndt = 0.0\n", "time.dt"),
    ("[time]\ndt = -1e-3\n", "time.dt"),
    ("[time]\ndt = 0.1\ncfl = 1.0\n", "time.dt"),
    ("[physics]\ngamma = 1.0\n", "physics.gamma"),
    ("[physics]\ngamma = \"5/3\"\n", "physics.gamma"),
    ("[physics]\nterms = [\"hydro\", \"viscous\"]\n", "physics.terms"),
    ("[physics]\nterms = [\"magnetic\"]\n", "physics.terms"),
    ("[physics]\nterms = [\"hydro\", \"magnetic\", \"resistive\"]\n", "physics.eta"),
    ("[physics]\neta = 1e-3\n", "physics.eta"),
    ("[physics]\nsustain_current = true\n", "physics.sustain_current"),
    ("[physics]\nterms = [\"hydro\", \"gravity\"]\n", "physics.gravity"),
    ("[particles]\nper_cell = [0, 4]\n", "particles.per_cell"),
    ("[particles]\nper_cell = [2, 2, 2]\n", "particles.per_cell"),
    ("[particles]\nseeding = \"random\"\n", "particles.seeding"),
    ("[solver]\ntheta = 0.4\n", "solver.theta"),
    ("[solver]\nflip = 1.5\n", "solver.flip"),
    ("[solver]\ndensity = \"volume\"\n", "solver.density"),
    ("[solver]\ndensity = \"cell\"\n[particles]\nshift = 0.3\n", "particles.shift"),
    ("[particles]\nshift = -0.1\n", "particles.shift"),
    ("[control]\nmin_per_cell = 20\n", "control.target_per_cell"),
    ("[output]\nfields = [\"density\", \"vorticty\"]\n", "output.fields"),
    ("[mesh]\nkind = \"gmsh\"\ndim = 2\nfile = \"no_such_mesh.msh\"\n", "mesh.file",
     "file not found"),
    ("[mesh]\nkind = \"gmsh\"\nfile = \"x.msh\"\n", "mesh.dim"),
    ("[mesh]\nkind = \"gmsh\"\ndim = 2\nfile = \"meshes/bad_triangles.msh\"\n", "mesh.file",
     "triangle"),
    ("[mesh]\nkind = \"gmsh\"\ndim = 3\nfile = \"meshes/curved_channel_16x8.msh\"\n",
     "mesh.file", "2D"),
    ("[mesh]\nkind = \"gmsh\"\ndim = 2\nfile = \"meshes/annulus_sector_8x8.msh\"\n"
     "periodic = [true, false]\n", "mesh.file", "do not match by a translation"),
    ("[mesh]\nkind = \"gmsh\"\ndim = 2\nfile = \"meshes/curved_channel_16x8.msh\"\n"
     "cells = [16, 8]\n", "mesh.cells"),
    ("this is = not toml [", "syntax"),
]


def _sections(text):
    """Header line -> body lines of a TOML text (enough for the simple texts here)."""
    out, current = {}, None
    for line in text.splitlines():
        if line.startswith("["):
            current = out.setdefault(line, [])
        elif current is not None:
            current.append(line)
    return out


def _bad_text(change):
    """GOOD with the sections that ``change`` gives replaced, so each case has one problem.

    A change without any section header is used as the whole file (syntax errors).
    """
    if not change.startswith("["):
        return change
    merged = _sections(GOOD) | _sections(change)
    return "\n".join(head + "\n" + "\n".join(body) for head, body in merged.items())


@pytest.mark.parametrize("case", BAD, ids=[c[1] for c in BAD])
def test_bad_input_exit_2_one_line_naming_key(tmp_path, capsys, case):
    change, key, *words = case
    p = write(tmp_path, _bad_text(change))
    rc = cli.main(["check", str(p)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1, err
    assert str(p) in err and key in err, err
    for w in words:
        assert w in err, err


def test_bad_input_in_a_real_process_has_no_traceback(tmp_path):
    import subprocess
    import sys

    p = write(tmp_path, GOOD.replace("density = 1.0", "density = -2.0"))
    r = subprocess.run([sys.executable, "-m", "flipfem", "check", str(p)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "initial.density" in r.stderr and "0 < value" in r.stderr


def test_every_builtin_scene_is_valid():
    names = scene.builtin_scenes()
    assert "default" in names
    for name in names:
        s = scene.load(name)
        assert s.name == name


def test_docs_scenes_md_is_current():
    doc = (ROOT / "docs" / "scenes.md").read_text()
    assert doc.strip() == scene.options_markdown().strip(), \
        "docs/scenes.md is stale: regenerate with `make docs`"


def test_docs_list_every_key():
    doc = scene.options_markdown()
    for section, options in scene.OPTIONS.items():
        assert f"## [{section}]" in doc
        for o in options:
            assert f"| `{o.key}` |" in doc


def test_override_of_dt_replaces_cfl_and_back(tmp_path):
    p = write(tmp_path, GOOD + "\n[time]\ndt = 0.1\n")
    s = scene.load(p, ["time.cfl=2.0"])
    assert s.time.cfl == 2.0 and s.time.dt is None
    with pytest.raises(SceneError):
        scene.load(p, ["time.cfl=2.0", "time.dt=0.1"])
