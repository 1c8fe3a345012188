"""docs/extending.md, run: a user's initial condition from a Python file (the page's blast
wave, its files written from the page), from a module and from a plugin's entry point, each
error the page lists, and the warning of output.particles_every without particle output."""

import hashlib
import json
import re
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

import flipfem
from flipfem import cli, scene
from flipfem.options import SceneError
from flipfem.problems import conditions
from flipfem.problems.conditions import user

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "extending.md"
#: a fenced block of the page whose first line names the file it is: "# blast.py: ..."
BLOCK = re.compile(r"```(?:python|toml)\n(# ([\w.]+): [^\n]*\n.*?)```", re.S)
#: the example shortened: 8 x 8 cells, 2 x 2 particles per cell, 4 steps, a checkpoint every 2
SMALL = ["--set", "mesh.cells=[8, 8]", "--set", "particles.per_cell=[2, 2]",
         "--set", "time.max_steps=4", "--set", "output.checkpoint_every=2",
         "--set", "output.snapshots=0"]


def doc_files() -> dict[str, str]:
    """The files the page shows, by name."""
    return {name: text for text, name in BLOCK.findall(DOC.read_text())}


@pytest.fixture(autouse=True)
def registry():
    """The registry and the loader's records as they were before the test."""
    saved = (dict(conditions.INITIAL_CONDITIONS), dict(user.LOADED), dict(user.PLUGINS),
             set(user._PLUGINS_TRIED))
    yield
    for now, before in zip((conditions.INITIAL_CONDITIONS, user.LOADED, user.PLUGINS,
                            user._PLUGINS_TRIED), saved, strict=True):
        now.clear()
        now.update(before)


@pytest.fixture
def example(shared_tmp, comm):
    """The page's blast.py and blast.toml in a folder (the same on every rank)."""
    folder = shared_tmp / "blast"
    if comm.rank == 0:
        folder.mkdir()
        for name, text in doc_files().items():
            (folder / name).write_text(text)
    comm.Barrier()
    return folder


def lattice_internal_energy(n=16, radius=0.15, inside=10.0, outside=0.1, gamma=5.0 / 3.0):
    """The internal energy of the shortened example's particles: n x n per unit box on the
    cell-centred lattice, pressure ``inside`` within ``radius`` of the middle."""
    s = (np.arange(n) + 0.5) / n - 0.5
    r = np.hypot(*np.meshgrid(s, s, indexing="ij"))
    return float(np.where(r < radius, inside, outside).sum() / (gamma - 1.0) / n**2)


def test_the_page_shows_both_files_and_names_the_condition():
    files = doc_files()
    assert sorted(files) == ["blast.py", "blast.toml"]
    raw = tomllib.loads(files["blast.toml"])
    assert raw["initial"]["kind"] == "blast.py:blast"
    assert "register(" not in files["blast.py"]


def test_check_run_restart_from_the_copy_read_and_plot(example, comm, capsys):
    toml, code = example / "blast.toml", (example / "blast.py").read_bytes()
    assert cli.main(["check", str(toml)]) == 0
    if comm.rank == 0:
        assert f"initial '{example / 'blast.py'}:blast'" in capsys.readouterr().out
    run = example / "R"
    assert cli.main(["run", str(toml), "--quiet", "--out", str(run), *SMALL]) == 0
    comm.Barrier()
    # the run folder keeps the source and names it; versions.json records its hash
    assert (run / "conditions" / "blast.py").read_bytes() == code
    info = json.loads((run / "versions.json").read_text())
    assert info["initial_condition"] == "conditions/blast.py:blast"
    assert info["initial_condition_source"] == "conditions/blast.py"
    assert info["initial_condition_sha256"] == hashlib.sha256(code).hexdigest()
    assert info["initial_condition_origin"] == str((example / "blast.py").resolve())
    effective = tomllib.loads((run / "scene.toml").read_text())["initial"]
    assert effective == {"kind": "conditions/blast.py:blast", "density": 1.0, "pressure": 0.1,
                         "pressure_inside": 10.0, "radius": 0.15}
    first = flipfem.read(run).diagnostics
    assert list(first["step"]) == [0, 1, 2, 3, 4]
    assert first["mass"][0] == pytest.approx(1.0, rel=1e-12)
    assert first["internal"][0] == pytest.approx(lattice_internal_energy(), rel=1e-12)
    assert first["internal"][0] == pytest.approx(276.0 / 256.0, rel=1e-12)
    assert first["kinetic"][0] == 0.0 and first["kinetic"][-1] > 1e-3   # the blast moves
    assert np.all(np.abs(first["total"] / first["total"][0] - 1.0) < 1e-3)

    # the user's file edited to fail: a restart in place loads the run folder's copy
    if comm.rank == 0:
        (example / "blast.py").write_text("raise RuntimeError('edited')\n")
    comm.Barrier()
    assert cli.main(["check", str(toml)]) == 2
    ckpt = run / "checkpoints" / "ckpt_000000002.h5"
    assert cli.main(["run", "--restart", str(ckpt), "--quiet", "--set", "time.max_steps=6"]) == 0
    again = flipfem.read(run).diagnostics
    assert list(again["step"]) == [0, 1, 2, 3, 4, 5, 6]
    for column in ("total", "kinetic", "internal", "time"):
        np.testing.assert_allclose(again[column][:5], first[column], rtol=1e-12, atol=1e-15)

    # the user's file deleted: a restart into a new folder copies the copy on
    if comm.rank == 0:
        (example / "blast.py").unlink()
    comm.Barrier()
    capsys.readouterr()
    assert cli.main(["check", str(toml)]) == 2
    if comm.rank == 0:
        assert "file not found: blast.py" in capsys.readouterr().err
    moved = example / "R2"
    assert cli.main(["run", "--restart", str(run), "--out", str(moved), "--quiet",
                     "--set", "time.max_steps=8"]) == 0
    comm.Barrier()
    assert (moved / "conditions" / "blast.py").read_bytes() == code
    info2 = json.loads((moved / "versions.json").read_text())
    assert info2["initial_condition_sha256"] == info["initial_condition_sha256"]
    assert list(flipfem.read(moved).diagnostics["step"]) == list(range(9))

    # read back and plotted from the effective scene (which loads the copy)
    frames = flipfem.read(run).fields()
    assert frames.times[0] == 0.0 and len(frames.cells[0]["density"]) == 64
    assert np.allclose(frames.cells[0]["density"], 1.0)
    assert scene.load(run / "scene.toml").initial.kind == \
        f"{(run / 'conditions' / 'blast.py').resolve()}:blast"
    if comm.rank == 0:
        assert cli.main(["plot", str(run), "--field", "density", "--out",
                         str(example / "pictures")]) == 0
        assert (example / "pictures" / "snapshots.png").stat().st_size > 10_000


def _error(folder: Path, kind: str) -> str:
    """The one line of loading the page's scene with ``initial.kind = kind``, the folder
    written as the page does."""
    with pytest.raises(SceneError) as e:
        scene.load(folder / "blast.toml", [f"initial.kind={kind}"])
    text = str(e.value)
    assert "\n" not in text
    return text.replace(str(folder), "/home/you/blast").partition(": ")[2]


def test_each_error_is_the_line_the_page_shows(example, comm, capsys):
    page = DOC.read_text()
    code = (example / "blast.py").read_text()
    got = [_error(example, "blast.py:blats"), _error(example, "blast.py:blast_state"),
           _error(example, "mypackage.conditions:blast"), _error(example, "blast.py:")]
    comm.Barrier()
    if comm.rank == 0:
        (example / "blast.py").write_text(code.replace('name="blast"', 'name="uniform"'))
    comm.Barrier()
    got.append(_error(example, "blast.py:blast"))
    comm.Barrier()
    if comm.rank == 0:
        (example / "blast.py").write_text(code.replace("from flipfem.options import Option\n",
                                                       ""))
    comm.Barrier()
    got.append(_error(example, "blast.py:blast"))
    comm.Barrier()
    if comm.rank == 0:
        (example / "blast.py").unlink()
    comm.Barrier()
    got.append(_error(example, "blast.py:blast"))
    for line in got:
        assert line.startswith("initial.kind: ") and f"`{line}`" in page, line
    assert len(set(got)) == 7
    # the command line: exit status 2, the same line on stderr
    capsys.readouterr()
    assert cli.main(["check", str(example / "blast.toml")]) == 2
    if comm.rank == 0:
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "initial.kind: file not found: blast.py" in err


def test_the_condition_parameters_are_validated_by_its_table(example):
    with pytest.raises(SceneError, match=r"initial\.radius: got -1\.0; allowed: a number, "
                       r"0 < value"):
        scene.load(example / "blast.toml", ["initial.radius=-1.0"])
    with pytest.raises(SceneError, match="initial.radiu: unknown parameter of 'blast'"):
        scene.load(example / "blast.toml", ["initial.radiu=0.2"])
    with pytest.raises(SceneError, match="initial.centre: got 3 entries for a 2D mesh"):
        scene.load(example / "blast.toml", ["initial.centre=[0.5, 0.5, 0.5]"])
    s = scene.load(example / "blast.toml", ["initial.radius=0.2"])
    assert dict(s.initial.params) == {"density": 1.0, "pressure": 0.1, "pressure_inside": 10.0,
                                      "radius": 0.2, "centre": None}


def test_a_module_condition_stays_a_module_reference(example, comm, shared_tmp, monkeypatch):
    package = shared_tmp / "pkg"
    if comm.rank == 0:
        (package / "blastpkg").mkdir(parents=True)
        (package / "blastpkg" / "__init__.py").write_text("")
        (package / "blastpkg" / "waves.py").write_text((example / "blast.py").read_text())
    comm.Barrier()
    monkeypatch.syspath_prepend(str(package))
    s = scene.load(example / "blast.toml", ["initial.kind=blastpkg.waves:blast",
                                            "initial.radius=0.25"])
    assert s.initial.kind == "blastpkg.waves:blast"
    assert s.to_dict()["initial"]["kind"] == "blastpkg.waves:blast"
    assert conditions.get(s.initial.kind) is sys.modules["blastpkg.waves"].blast
    record = shared_tmp / f"record{comm.rank}"
    record.mkdir()
    info = user.provenance(s.initial.kind, record)
    code = (package / "blastpkg" / "waves.py").read_bytes()
    assert (record / "conditions" / "waves.py").read_bytes() == code
    assert info["initial_condition_sha256"] == hashlib.sha256(code).hexdigest()
    assert info["initial_condition"] == "blastpkg.waves:blast"


PLUGIN = '''
from flipfem.problems.conditions import InitialCondition, get

ring = InitialCondition(name="test_ring", help="uniform gas", params=get("uniform").params,
                        state=get("uniform").state)


def make_disk():
    return InitialCondition(name="test_disk", help="uniform gas", params=(),
                            state=lambda p, x, ctx: get("uniform").state(
                                {"density": 2.0, "pressure": 1.0, "velocity": None}, x, ctx))


clash = InitialCondition(name="uniform", help="x", params=(), state=get("uniform").state)
not_one = 42
'''
ENTRY_POINTS = """[flipfem.conditions]
test_ring = flipfem_test_plugin:ring
test_disk = flipfem_test_plugin:make_disk
test_missing = flipfem_no_such_plugin:ring
test_clash = flipfem_test_plugin:clash
test_not_one = flipfem_test_plugin:not_one
"""


def test_plugins_of_the_entry_point_group_register_by_name(shared_tmp, comm, monkeypatch,
                                                           capsys):
    site = shared_tmp / "site"
    if comm.rank == 0:
        dist = site / "flipfem_test_plugin-0.1.dist-info"
        dist.mkdir(parents=True)
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: flipfem-test-plugin\n"
                                       "Version: 0.1\n")
        (dist / "entry_points.txt").write_text(ENTRY_POINTS)
        (site / "flipfem_test_plugin.py").write_text(PLUGIN)
    comm.Barrier()
    monkeypatch.syspath_prepend(str(site))
    capsys.readouterr()
    assert user.load_plugins() == ["test_ring", "test_disk"]
    err = capsys.readouterr().err if comm.rank == 0 else ""
    if comm.rank == 0:
        lines = err.splitlines()
        assert len(lines) == 3 and all(t.startswith("flipfem: warning: plugin condition test_")
                                       for t in lines), err
        assert "test_missing = flipfem_no_such_plugin:ring" in lines[0]
        assert "ModuleNotFoundError" in lines[0] and "Traceback" not in err
        assert "its name 'uniform' is taken" in lines[1]
        assert "gives a int, not an InitialCondition" in lines[2]
    assert user.load_plugins() == []          # each entry point is tried once
    assert "test_ring" in user.registered_names()
    toml = shared_tmp / "disk.toml"
    if comm.rank == 0:
        toml.write_text('[mesh]\ncells = [4, 4]\n\n[initial]\nkind = "test_disk"\n')
    comm.Barrier()
    s = scene.load(toml)
    assert s.initial.kind == "test_disk" and s.to_dict()["initial"]["kind"] == "test_disk"
    state = conditions.get("test_disk").state({}, np.zeros((3, 2)), None)
    assert np.all(state["density"] == 2.0)
    assert user.provenance("test_ring", shared_tmp)["initial_condition_plugin"] == \
        "test_ring = flipfem_test_plugin:ring (flipfem-test-plugin 0.1)"


def test_particles_every_without_particles_warns_in_one_line():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene.load("default", ["output.particles=false", "output.particles_every=5"])
        scene.load("default", ["output.particles=true", "output.particles_every=5"])
        scene.load("default", ["output.particles=false"])
        scene.load("default")                    # its output.particles is false
        scene.load("default", ["output.particles=false", "output.particles_every=0"])
    found = [w for w in caught if issubclass(w.category, scene.SceneWarning)]
    assert len(found) == 1
    w = found[0]
    assert str(w.message) == ("output.particles_every: is 5 but output.particles is false: no "
                              "particle dumps are written")
    assert w.filename == "--set output.particles_every=5"
    shown = warnings.formatwarning(w.message, w.category, w.filename, w.lineno, None)
    assert shown.count("\n") == 1


def test_a_run_folders_scenes_find_its_copy_from_below(example, comm, shared_tmp):
    """The scene.toml of a run folder, of a checkpoint in its checkpoints/ and of a
    superseded timeline (superseded/after_step_N/, with its checkpoints/) all name
    conditions/blast.py: each finds the run folder's copy, not a file of the working folder."""
    run = shared_tmp / "folders"
    deep = run / "superseded" / "after_step_2" / "checkpoints"
    if comm.rank == 0:
        deep.mkdir(parents=True)
        (run / "conditions").mkdir()
        (run / "conditions" / "blast.py").write_text((example / "blast.py").read_text())
        (run / "versions.json").write_text("{}\n")
    comm.Barrier()
    raw = tomllib.loads((example / "blast.toml").read_text())
    raw["initial"]["kind"] = "conditions/blast.py:blast"
    copy = (run / "conditions" / "blast.py").resolve()
    for where in (run / "scene.toml", run / "checkpoints" / "ckpt_000000002.h5",
                  deep.parent / "scene.toml", deep / "ckpt_000000004.h5"):
        s = scene.validate(raw, str(where), check_files=False)
        assert s.initial.kind == f"{copy}:blast", where
        assert s.to_dict()["initial"]["kind"] == "conditions/blast.py:blast"
    # outside a run folder only the scene's own folder (and base_dir) is searched
    assert scene.condition_folders(str(example / "blast.toml"), example) == [example]
    with pytest.raises(SceneError, match="file not found: conditions/blast.py"):
        scene.validate(raw, str(example / "blast.toml"), base_dir=example)
