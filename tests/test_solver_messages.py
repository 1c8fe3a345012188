"""What a run says about its solvers: PETSc options it never used (a misspelt
``-flipfem_step_snes_monitr``) in one warning line on stderr and in run.log, and a failed step's
SNES reason by its PETSc name with the scene key that would help."""

import pytest
from petsc4py import PETSc

from flipfem import cli
from flipfem.grid import solver
from flipfem.run import simulation

SMALL = ["--set", "mesh.cells=[8, 8]", "--set", "particles.per_cell=[2, 2]",
         "--set", "time.max_steps=1", "--set", "output.snapshot_times=[]"]


@pytest.fixture
def serial(comm):
    if comm.size > 1:
        pytest.skip("serial: stderr is rank 0's")


@pytest.fixture
def clean_options():
    """The options a test gives through the command line are taken out of PETSc's global
    database afterwards (the CLI leaves them there for the rest of the process)."""
    before = set(PETSc.Options().getAll())
    yield
    opts = PETSc.Options()
    for name in set(opts.getAll()) - before:
        opts.delValue(name)


@pytest.mark.mpi
def test_unused_options_are_those_nothing_read(comm, clean_options):
    opts = PETSc.Options()
    opts.setValue("flipfem_test_never_read", 3)
    opts.setValue("flipfem_test_read", 4)
    given = simulation.petsc_options_given()
    assert {"flipfem_test_never_read", "flipfem_test_read"} <= given
    assert opts.getInt("flipfem_test_read") == 4
    left = simulation.unused_petsc_options(given, comm)
    assert "flipfem_test_never_read" in left and "flipfem_test_read" not in left
    # an option set after the snapshot (a solver's default) is not the user's
    opts.setValue("flipfem_test_default", 5)
    assert "flipfem_test_default" not in simulation.unused_petsc_options(given, comm)
    # one PETSc reads as it finalizes is not reported either
    opts.setValue("log_view_memory", True)
    given = simulation.petsc_options_given()
    assert "log_view_memory" not in simulation.unused_petsc_options(given, comm)


def test_a_misspelt_option_is_named_once_and_a_used_one_is_not(tmp_path, capsys, serial,
                                                                clean_options):
    """The default scene builds the step's Schur preconditioner and the projection, which
    put their own defaults into the database: none of them is reported."""
    out = tmp_path / "run"
    assert cli.main(["run", "default", "--quiet", "--out", str(out), *SMALL,
                     "-flipfem_step_snes_monitr", "-flipfem_step_ksp_rtol", "1e-7",
                     "--", "-flipfem_projection_ksp_typ", "cg"]) == 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("flipfem: warning: PETSc options never used")
    assert err.split(": ")[-1].split() == ["-flipfem_projection_ksp_typ",
                                           "-flipfem_step_snes_monitr"]
    log = (out / "run.log").read_text()
    assert "-flipfem_step_snes_monitr" in log and "ksp_rtol" not in log


def test_a_run_with_only_used_options_says_nothing(tmp_path, capsys, serial, clean_options):
    out = tmp_path / "run"
    assert cli.main(["run", "default", "--quiet", "--out", str(out), *SMALL,
                     "-flipfem_step_ksp_rtol", "1e-7"]) == 0
    assert capsys.readouterr().err == ""
    assert "warning" not in (out / "run.log").read_text()


def test_a_failed_step_is_warned_about_unused_options_too(tmp_path, capsys, serial,
                                                          clean_options):
    out = tmp_path / "run"
    assert cli.main(["run", "kelvin_helmholtz", "--quiet", "--out", str(out), *SMALL,
                     "--set", "solver.snes_max_it=2", "--set", "solver.ksp_max_it=1",
                     "--set", "solver.retries=0", "-flipfem_step_snes_monitr"]) == 3
    warning, failure = capsys.readouterr().err.strip().splitlines()
    assert "never used" in warning and warning.endswith(" -flipfem_step_snes_monitr")
    assert "failed" in failure
    assert "-flipfem_step_snes_monitr" in (out / "run.log").read_text()


def test_reason_names():
    assert solver.reason_name(PETSc.SNES.ConvergedReason, -3) == "DIVERGED_LINEAR_SOLVE"
    assert solver.reason_name(PETSc.SNES.ConvergedReason, -5) == "DIVERGED_MAX_IT"
    assert solver.reason_name(PETSc.SNES.ConvergedReason, 0) == "ITERATING"
    assert solver.reason_name(PETSc.KSP.ConvergedReason, -3) == "DIVERGED_MAX_IT"
    assert solver.reason_name(PETSc.KSP.ConvergedReason, 123) == "UNKNOWN"


@pytest.mark.parametrize("name, over, words", [
    # one Krylov iteration per Newton step: every linear solve fails, and at snes_max_it
    # failures SNES gives up
    ("kelvin_helmholtz", ["solver.snes_max_it=2", "solver.ksp_max_it=1"],
     ["SNES reason -3 DIVERGED_LINEAR_SOLVE", "KSP reason -3 DIVERGED_MAX_IT",
      "solver.ksp_max_it (now 1)", "solver.preconditioner", "time.dt (now 0.02)"]),
    # one Newton iteration against tolerances it cannot reach
    ("kelvin_helmholtz", ["solver.snes_max_it=1", "solver.snes_rtol=1e-15",
                          "solver.snes_atol=1e-300"],
     ["SNES reason -5 DIVERGED_MAX_IT", "solver.snes_max_it (now 1)", "solver.snes_rtol",
      "time.dt (now 0.02)"]),
    # Noh's implosion at a Courant number of 100 (dt 0.6, 0.3): the cells at the centre
    # invert, the residual is NaN
    ("noh", ["time.cfl=100"],
     ["SNES reason -4 DIVERGED_FNORM_NAN: a cell would invert", "lower time.cfl (now 100)"]),
])
def test_a_failed_step_names_the_reason_and_the_key(name, over, words, tmp_path, capsys,
                                                    serial):
    out = tmp_path / "run"
    sets = [a for o in over for a in ("--set", o)]
    assert cli.main(["run", name, "--quiet", "--out", str(out), *SMALL, *sets,
                     "--set", "solver.retries=1"]) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.count("SNES reason") == 2                  # dt and dt/2
    for w in words:
        assert w in err, (w, err)
    assert "solver.retries (now 1)" in err
