"""A run that degrades says so at its end (flipfem/run/health.py): retried steps, particles
with non-positive energies and drifting totals give a warning line on stderr, in run.log and
in summary.json; ``flipfem run --strict`` turns them into exit status 3."""

import json
from types import SimpleNamespace

import pytest

from flipfem import cli
from flipfem.run import health


def _kh():
    """A scene of the terms that conserve the total energy (what RunHealth reads of it)."""
    return SimpleNamespace(physics=SimpleNamespace(terms=("hydro", "magnetic")),
                           kinematic=SimpleNamespace(enabled=False))


def _steps(h, n, retries=0, nonpositive=0, dt=0.1):
    for k in range(n):
        h.record(k + 1, {"dt": dt, "retries": retries, "nonpositive_energies": nonpositive})


def test_thresholds():
    """Each count warns past its documented threshold and not below it."""
    scene = _kh()
    totals = {"mass": 1.0, "total": 1.0}
    h = health.RunHealth()
    h.start(totals)
    _steps(h, 100)
    _steps(h, 10, retries=1)       # 10 of 110 retried: below RETRY_FRACTION
    assert h.warnings(scene, totals) == []
    _steps(h, 3, retries=2, dt=0.025)
    (line,) = h.warnings(scene, totals)
    assert "13 of 113 steps were retried" in line and "16 retries" in line and "0.025" in line
    h = health.RunHealth()
    h.start(totals)
    _steps(h, 5)
    h.record(6, {"dt": 0.1, "retries": 0, "nonpositive_energies": 8})
    (line,) = h.warnings(scene, totals)
    assert "first step 6" in line and "at most 8" in line
    h = health.RunHealth()
    h.start(totals)
    _steps(h, 5)
    assert h.warnings(scene, {"mass": 1.0 + 1e-11, "total": 1.0 + 0.9e-2}) == []
    lines = h.warnings(scene, {"mass": 1.0 + 1e-9, "total": 1.0 - 2e-2})
    assert len(lines) == 2 and "mass" in lines[0] and "-2.00e-02" in lines[1]


def test_a_projection_above_its_bound_warns():
    """The largest relative div B of the steps' projected fields, and its step."""
    totals = {"mass": 1.0, "total": 1.0}
    h = health.RunHealth()
    h.start(totals)
    for k, divb in enumerate((1e-14, 3e-13, 2.2e-7, 1e-12)):
        h.record(k + 1, {"dt": 0.1, "retries": 0}, divb=divb)
    (line,) = h.warnings(_kh(), totals)
    assert "div B reached 2.20e-07" in line and "step 3" in line
    h = health.RunHealth()
    h.start(totals)
    h.record(1, {"dt": 0.1, "retries": 0}, divb=0.5 * health.DIVB_TOL)
    assert h.warnings(_kh(), totals) == []


def test_the_energy_is_checked_only_where_the_scene_conserves_it():
    """Gravity, resistivity and a prescribed flow change the particles' total energy: no
    energy warning there (the mass is still checked)."""
    h = health.RunHealth()
    h.start({"mass": 1.0, "total": 1.0})
    _steps(h, 5)
    for terms, prescribed in ((("hydro", "gravity"), False),
                              (("hydro", "magnetic", "resistive"), False),
                              (("magnetic",), True)):
        scene = SimpleNamespace(physics=SimpleNamespace(terms=terms),
                                kinematic=SimpleNamespace(enabled=prescribed))
        assert h.warnings(scene, {"mass": 1.0, "total": 0.5}) == []
        assert len(h.warnings(scene, {"mass": 2.0, "total": 0.5})) == 1


def test_counts_survive_a_checkpoint():
    h = health.RunHealth()
    h.start({"mass": 2.0, "total": 3.0})
    _steps(h, 4, retries=1, dt=0.5)
    state = json.loads(json.dumps(h.state()))
    assert health.RunHealth.from_state(state) == h
    assert health.RunHealth.from_state(None) == health.RunHealth()


def test_a_run_retried_at_every_step_warns_and_strict_fails(tmp_path, capsys, comm):
    """The confined eddy on 8 x 8 cells at acoustic CFL 128 (dt = 1.15): nearly every step
    converges only after halving dt (measured 12 of 13 steps, 30 retries). The run finishes
    and its outputs are complete; it warns with one line and, with --strict, exits 3 with
    summary.json saying why (without --strict the same run exits 0: the same warning)."""
    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "r"
    args = ["run", "confined_eddy", "--out", str(out), "--quiet",
            "--set", "mesh.cells=[8, 8]", "--set", "particles.per_cell=[2, 2]",
            "--set", "time.dt=1.15", "--set", "time.end=2.0"]
    code = cli.main([*args, "--strict"])
    err = capsys.readouterr().err
    assert code == 3
    warns = [s for s in err.splitlines() if s.startswith("flipfem: warning:")]
    assert len(warns) == 1 and "steps were retried at a smaller dt" in warns[0]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "finished" and s["time"] == pytest.approx(2.0)
    assert s["exit_status"] == 3 and len(s["warnings"]) == 1
    assert "--strict" in s["exit_reason"]
    assert "warning: " in (out / "run.log").read_text()


def test_a_clean_run_has_no_warnings_under_strict(tmp_path, capsys, comm):
    if comm.size > 1:
        pytest.skip("serial")
    out = tmp_path / "r"
    assert cli.main(["run", "kelvin_helmholtz", "--out", str(out), "--quiet", "--strict",
                     "--set", "mesh.cells=[8, 8]", "--set", "particles.per_cell=[2, 2]",
                     "--set", "time.max_steps=4"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["warnings"] == []
