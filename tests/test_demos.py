"""Every demo runs (CI-shortened) under mpirun -n 2, and the shorter ones serially too with
the same result.

A demo that is not listed here fails the registration test, so none is forgotten.
"""

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import child_env
from mpi4py import MPI

DEMOS = Path(__file__).resolve().parent.parent / "demos"
LISTED = ["demo_rayleigh_taylor.py", "demo_kelvin_helmholtz.py", "demo_field_loop.py",
          "demo_alfven_wave.py", "demo_orszag_tang.py", "demo_mhd_kelvin_helmholtz.py",
          "demo_tearing.py", "demo_differential_rotation.py"]


def test_every_demo_is_listed():
    assert sorted(p.name for p in DEMOS.glob("demo_*.py")) == sorted(LISTED)


def run(demo, out, ranks):
    env = child_env(CI="1", OMPI_MCA_rmaps_base_oversubscribe="1")
    cmd = [sys.executable, "-m", "mpi4py", str(DEMOS / demo), str(out)]
    if ranks > 1:
        cmd = ["mpirun", "-n", str(ranks), *cmd]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return float((out / "result.txt").read_text())


#: the demos that run only under ``mpirun -n 2`` here (each checks its own answer): the
#: longest, whose serial runs took 60 of the suite's 200 s of demos (2026-12-25). The serial
#: path of the same code is the other demos' and the rest of the suite's.
TWO_RANKS_ONLY = ["demo_differential_rotation.py", "demo_tearing.py",
                  "demo_mhd_kelvin_helmholtz.py", "demo_rayleigh_taylor.py"]


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="launches its own processes")
@pytest.mark.parametrize("demo", [d for d in LISTED if d not in TWO_RANKS_ONLY])
def test_demo_serial_and_two_ranks_agree(demo, tmp_path):
    serial = run(demo, tmp_path / "serial", 1)
    parallel = run(demo, tmp_path / "mpi", 2)
    assert (tmp_path / "serial" / "growth.png").stat().st_size > 1000
    assert parallel == pytest.approx(serial, rel=0.005)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="launches its own processes")
@pytest.mark.parametrize("demo", TWO_RANKS_ONLY)
def test_demo_on_two_ranks(demo, tmp_path):
    run(demo, tmp_path / "mpi", 2)
    assert (tmp_path / "mpi" / "growth.png").stat().st_size > 1000
