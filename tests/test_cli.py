"""The command line: scenes, check, run --help, run (output folder contents)."""

import json
import re

import numpy as np
import pytest

from flipfem import cli
from flipfem.run import io


def test_scenes_lists_builtins(capsys, comm):
    assert cli.main(["scenes"]) == 0
    out = capsys.readouterr().out
    if comm.rank == 0:
        assert "default" in out and "graded_box_3d" in out and "(invalid" not in out


def test_run_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--help"])
    assert e.value.code == 0
    assert "--set" in capsys.readouterr().out


def test_check_ok_and_override(capsys, comm):
    assert cli.main(["check", "default", "--set", "mesh.cells=[16, 8]"]) == 0
    if comm.rank == 0:
        assert "16x8" in capsys.readouterr().out


def test_check_bad_override_is_exit_2(capsys, comm):
    assert cli.main(["check", "default", "--set", "particles.per_cell=[0, 2]"]) == 2
    if comm.rank == 0:
        assert "particles.per_cell" in capsys.readouterr().err


def test_unknown_scene_is_exit_2(capsys):
    assert cli.main(["check", "no-such-scene"]) == 2


@pytest.mark.mpi
def test_run_writes_the_run_folder(shared_tmp, comm, capsys):
    out = shared_tmp / "run"
    rc = cli.main(["run", "default", "--quiet", "--out", str(out), "--set", "mesh.cells=[8, 8]",
                   "--set", "particles.per_cell=[2, 2]", "--set", "time.end=0.2",
                   "--set", "output.fields_every=5"])
    assert rc == 0
    comm.Barrier()
    assert (out / "scene.toml").is_file()
    info = json.loads((out / "versions.json").read_text())
    assert info["mpi_size"] == str(comm.size) and info["dolfinx"].startswith("0.5")
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", info["git_commit"])
    assert info["git_dirty"] in ("true", "false", "unknown")
    for key in ("gmsh", "h5py", "basix", "ffcx", "date", "host", "command"):
        assert info[key] and info[key] != "not installed", key
    assert "\x00" not in info["mpi"] and info["mpi"].startswith("Open MPI")
    d = io.read_diagnostics(out / "diagnostics.csv")
    header = (out / "diagnostics.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[: len(io.DIAGNOSTIC_COLUMNS)]) == io.DIAGNOSTIC_COLUMNS
    # the default scene: MHD KH layer of density 1 in a 0.7066 x 1 box
    assert d["mass"][0] == pytest.approx(0.706611033196, rel=1e-12)
    assert np.all(d["mass"] == d["mass"][0])
    assert d["momentum_z"][0] == 0.0
    assert d["step"][-1] == 10 and d["time"][-1] == pytest.approx(0.2)
    assert np.all(d["magnetic"] > 0) and np.all(d["divb"] < 1e-10)
    assert np.all(np.isfinite(d["mode_amplitude"]))
    assert (out / "growth.png").is_file() and (out / "fields.xdmf").is_file()
    assert (out / "snapshots.png").is_file() and (out / "energy.png").is_file()
    if comm.rank == 0:
        info = json.loads((out / "growth.json").read_text())
        assert info["theory_rate"] > 0 and 0.0 < info["t0"] < info["t1"] <= 0.2 + 1e-12
    # a second run into the same folder is refused, not overwritten
    assert cli.main(["run", "default", "--quiet", "--out", str(out)]) == 2


def test_help_ends_with_examples_and_exit_codes(capsys):
    for argv in ([], ["run"], ["check"], ["plot"], ["warmup"], ["scenes"], ["docs"]):
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "examples:" in out and out.rstrip().endswith(
            "(one line; no temporary file left)"), argv
        assert "\n  5  the disk (or the quota) is full" in out, argv
        assert out.index("examples:") > out.index("--help")


def test_petsc_options_are_split_from_flipfem_arguments():
    ours, petsc = cli.split_petsc_options(
        ["run", "default", "--set", "time.end=1", "-flipfem_step_ksp_type", "cg",
         "-flipfem_step_snes_monitor", "--quiet", "--", "-flipfem_step_ksp_view", "-x", "-1"])
    assert ours == ["run", "default", "--set", "time.end=1", "--quiet"]
    assert petsc == ["-flipfem_step_ksp_type", "cg", "-flipfem_step_snes_monitor",
                     "-flipfem_step_ksp_view", "-x", "-1"]


def test_petsc_option_from_the_command_line_reaches_the_step_ksp(capsys, comm):
    """``-flipfem_step_ksp_type cg`` on the command line is the step's KSP type (the scene's
    default is GMRES), and it is gone again once removed from the database."""
    from petsc4py import PETSc

    from flipfem import scene as scn
    from flipfem.geometry import mesh
    from flipfem.grid import solver

    s = scn.load("default", ["mesh.cells=[4, 8]"])
    lm = mesh.from_scene(s)
    opts = PETSc.Options()
    try:
        # only run takes PETSc options
        assert cli.main(["check", "default", "-flipfem_step_ksp_type", "cg"]) == 2
        if comm.rank == 0:
            assert "only taken by 'run'" in capsys.readouterr().err
        cli.insert_petsc_options(cli.split_petsc_options(
            ["run", "default", "--", "-flipfem_step_ksp_type", "cg"])[1])
        step = solver.LagrangianStep(lm, s)
        assert step.snes.getKSP().getType() == "cg"
        step.destroy()
    finally:
        opts.delValue("-flipfem_step_ksp_type")
    step = solver.LagrangianStep(lm, s)
    assert step.snes.getKSP().getType() == s.solver.ksp_type != "cg"
    step.destroy()

