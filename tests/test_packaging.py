"""Packaging: the wheel holds every module, the built-in scenes and the meshes, and declares
only what pip may install; installed into a fresh venv (Debian's Python with its system
site-packages; nothing is downloaded) its ``flipfem`` command lists the scenes and checks the
gmsh scene; the start-up check gives one line and exit status 2 when a module of Debian's
stack is missing. Also: the list of long tests in tests/conftest.py names only tests that
exist."""

import email
import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DEBIAN_PYTHON = Path("/usr/bin/python3")
#: the modules pip must not be asked for (flipfem.main checks them at start-up)
FROM_DEBIAN = ("dolfinx", "petsc4py", "mpi4py", "gmsh", "h5py")
#: the modules the project's venv has from PyPI (make setup) that the fresh venv borrows
FROM_PYPI = ("numba", "llvmlite")

#: a subprocess's import hook that refuses dolfinx and gmsh, as if they were not installed
REFUSE = """
import sys

class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("dolfinx", "gmsh"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Refuse())
"""


def _run(args, timeout=300, env=None, **kw):
    """``args`` in a child process of ``env`` (default: this one's) without PYTHONPATH and
    VIRTUAL_ENV, so that it sees only what its Python installs."""
    env = {k: v for k, v in (os.environ if env is None else env).items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.setdefault("NUMBA_NUM_THREADS", "1")
    return subprocess.run([str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


def _pip(python, *args):
    r = _run([python, "-m", "pip", "--disable-pip-version-check", "--no-input", *args,
              "--no-index"], timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built from a copy of the sources (a build in the work tree writes build/
    and flipfem.egg-info/ there, which builds at the same time would share), with the
    project's venv's setuptools and nothing downloaded."""
    import setuptools

    major = int(setuptools.__version__.split(".")[0])
    assert major >= 77, (f"setuptools {setuptools.__version__}: the build needs >= 77 (PEP 639 "
                         "licence); `make setup` installs it with the test extra")
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for folder in ("flipfem", "meshes"):
        shutil.copytree(ROOT / folder, src / folder, ignore=skip)
    out = tmp_path_factory.mktemp("wheel")
    _pip(sys.executable, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", out, src)
    (whl,) = out.glob("flipfem-*.whl")
    return whl


def _metadata(whl: Path):
    with zipfile.ZipFile(whl) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        return email.message_from_string(z.read(name).decode()), z.namelist()


def test_the_wheel_holds_the_package_scenes_and_meshes(wheel):
    _, names = _metadata(wheel)
    names = set(names)
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "flipfem").rglob("*.py")
               if "__pycache__" not in p.parts}
    assert modules - names == set(), "modules left out (pyproject.toml: packages)"
    scenes = {f"flipfem/problems/scenes/{p.name}"
              for p in (ROOT / "flipfem/problems/scenes").glob("*.toml")}
    assert "flipfem/problems/scenes/curved_channel.toml" in scenes and scenes <= names
    meshes = {f"flipfem/meshes/{p.name}" for p in (ROOT / "meshes").iterdir()
              if p.suffix in (".msh", ".py") or p.name == "README.md"}
    assert "flipfem/meshes/curved_channel_16x8.msh" in meshes and meshes <= names
    assert not [n for n in names if "__pycache__" in n or n.startswith(("meshes/", "tests/"))]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def test_the_wheel_declares_what_pip_may_install(wheel):
    meta, names = _metadata(wheel)
    assert meta["License-Expression"] == "MIT"
    assert "MIT License" in (ROOT / "LICENSE").read_text()
    assert not meta.get_all("Project-URL")      # there is no public one
    runtime = {r.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip()
               for r in meta.get_all("Requires-Dist") if "extra ==" not in r}
    # numpy, scipy and matplotlib too come from Debian: pip must not install PyPI builds
    # over them
    assert runtime == {"numba"}
    assert not runtime & {*FROM_DEBIAN, "numpy", "scipy", "matplotlib"}
    with zipfile.ZipFile(wheel) as z:
        entry = z.read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "flipfem = flipfem:main" in entry


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv of Debian's Python with its system site-packages and the wheel installed
    (no dependencies, no build isolation, no index: nothing is downloaded). numba and llvmlite
    come from PyPI into the project's venv, not from Debian; the fresh venv sees just those
    two through a .pth file and a folder of links to them."""
    if not DEBIAN_PYTHON.exists():
        pytest.skip("no /usr/bin/python3 (Debian's Python) on this machine")
    home = tmp_path_factory.mktemp("venv")
    env = home / "env"
    r = _run([DEBIAN_PYTHON, "-m", "venv", "--system-site-packages", env])
    assert r.returncode == 0, r.stderr
    borrowed = home / "from-pypi"
    borrowed.mkdir()
    for name in FROM_PYPI:
        folder = Path(importlib.util.find_spec(name).submodule_search_locations[0])
        for p in [folder, *folder.parent.glob(f"{name}-*.dist-info")]:
            (borrowed / p.name).symlink_to(p)
    (site,) = (env / "lib").glob("python3*/site-packages")
    (site / "flipfem-test-borrowed.pth").write_text(f"{borrowed}\n")
    _pip(env / "bin" / "python", "install", "--no-deps", "--no-build-isolation", "-q", wheel)
    return env


def test_the_installed_command_lists_and_checks_the_scenes(venv, tmp_path):
    r = _run([venv / "bin" / "python", "-c", "import flipfem; print(flipfem.__file__)"],
             cwd=tmp_path)
    assert r.returncode == 0 and Path(r.stdout.strip()).is_relative_to(venv), r.stdout
    r = _run([venv / "bin" / "flipfem", "scenes"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "curved_channel" in r.stdout and "default" in r.stdout
    assert "(invalid" not in r.stdout, r.stdout
    r = _run([venv / "bin" / "flipfem", "check", "curved_channel"], cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert ": ok (2D gmsh mesh 16x8" in r.stdout, r.stdout
    assert "packages/flipfem/problems/scenes/curved_channel.toml" in r.stdout
    assert not list(tmp_path.iterdir()), "flipfem check wrote into the working folder"
    r = _run([venv / "bin" / "python", "-m", "flipfem.meshes.curved_channel", "--help"],
             cwd=tmp_path)
    assert r.returncode == 0 and "--out" in r.stdout, r.stderr[-2000:]


def test_the_installed_command_stops_on_a_missing_module(venv, tmp_path):
    """The console script itself, with dolfinx and gmsh refused by an import hook."""
    script = venv / "bin" / "flipfem"
    code = REFUSE + f"import runpy; runpy.run_path({str(script)!r}, run_name='__main__')"
    r = _run([venv / "bin" / "python", "-c", code, "scenes"], cwd=tmp_path)
    _assert_missing_line(r, ("dolfinx", "gmsh"))


def test_the_start_up_check_names_the_debian_packages():
    """flipfem.main with dolfinx and gmsh refused by an import hook: one line, exit 2, and
    nothing of the DOLFINx stack imported before it."""
    code = REFUSE + (
        "import flipfem\n"
        "status = flipfem.main(['scenes'])\n"
        "assert not {'mpi4py', 'petsc4py', 'flipfem.cli'} & set(sys.modules), sys.modules\n"
        "sys.exit(status)\n")
    r = _run([sys.executable, "-c", code], cwd=ROOT)
    _assert_missing_line(r, ("dolfinx", "gmsh"))


def _assert_missing_line(r, missing):
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith("flipfem: missing Python module(s) " + ", ".join(missing) + ",")
    assert "apt-get install --no-install-recommends python3-dolfinx python3-dolfinx-real " \
        "python3-gmsh`" in line
    assert "python3-mpi4py" not in line and "--system-site-packages" in line


def test_install_md_shows_the_line_as_it_is():
    import flipfem

    line = flipfem._missing_message({m: flipfem._SYSTEM_MODULES[m] for m in ("dolfinx", "gmsh")})
    assert line in (ROOT / "docs" / "install.md").read_text().splitlines()


def test_the_start_up_check_passes_when_everything_is_there():
    code = "import sys, flipfem; sys.exit(flipfem.main(['--version']))"
    r = _run([sys.executable, "-c", code], cwd=ROOT)
    assert r.returncode == 0 and r.stdout.startswith("flipfem "), r.stdout + r.stderr


def test_the_long_tests_exist():
    """Every entry of tests/conftest.py's LONG_TESTS names collected tests (the files are
    collected without a marker filter, so slow ones count too)."""
    from conftest import LONG_TESTS, is_long

    files = sorted({e.split("::")[0] for e in LONG_TESTS})
    assert all((ROOT / f).is_file() for f in files), [f for f in files if not (ROOT / f).exists()]
    r = _run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "",
              "-p", "no:cacheprovider", *files], cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    ids = [line for line in r.stdout.splitlines() if "::" in line]
    unknown = [e for e in LONG_TESTS if not any(is_long(i, (e,)) for i in ids)]
    assert not unknown, f"LONG_TESTS names tests that do not exist: {unknown}"
    assert is_long("tests/a.py::t[1]", ("tests/a.py::t",))
    assert not is_long("tests/a.py::t2", ("tests/a.py::t",))
