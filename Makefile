# flipfem: the two commands a new user needs are `make run` and `make test`.
# Both install everything on first use (`make setup`, idempotent and quick when done).

SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.flipfem-setup
MPIRUN := mpirun --allow-run-as-root --oversubscribe
# Debian's DOLFINx stack; --no-install-recommends keeps it to ~1 GB (see docs/install.md)
APT_PKGS := python3-dolfinx-real python3-dolfinx python3-petsc4py-real python3-mpi4py \
	python3-gmsh python3-meshio python3-h5py python3-h5py-mpi python3-pytest \
	python3-matplotlib openmpi-bin python3-venv python3-pip
SCENE ?= default
PYTEST_ARGS ?=
RUN_ARGS ?=

export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
export OMPI_MCA_rmaps_base_oversubscribe := 1
# more ranks than cores: ranks must yield while they wait, or they spin against each other
export OMPI_MCA_mpi_yield_when_idle := 1
export NUMBA_NUM_THREADS ?= 1

.PHONY: setup warmup run test test-serial test-mpi test-fast bench docs lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt Makefile
	@missing=$$(for p in $(APT_PKGS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null \
		| grep -q "install ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
		echo "flipfem setup: installing Debian packages: $$missing"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q \
			--no-install-recommends $$missing; \
	fi
	@[ -x $(PY) ] || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	@$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"
	@$(PY) -c "import dolfinx, numba, numpy, gmsh, h5py; \
		assert numpy.__version__ == '1.24.2', 'pip replaced Debian numpy: ' + numpy.__version__"
	@echo "flipfem setup: compiling the numba kernels and DOLFINx forms once (about a minute)"
	@$(PY) -m flipfem warmup
	@touch $@
	@echo "flipfem setup: done ($(PY))"

# compile again by hand (e.g. after editing a kernel; a run would do it too, and say so)
warmup: setup
	$(PY) -m flipfem warmup

run: setup
	$(PY) -m flipfem run $(SCENE) $(RUN_ARGS)

# Serial suite, then the tests marked `mpi` on 2 ranks, and on 3 the particle/transfer layer
# (where partitions and migration differ most with the rank count) and the step's exchanges.
# `python -m mpi4py` aborts every rank on an uncaught exception, and `timeout` turns a hang
# into a failure: 1800 s each. The 2-rank run takes about 150 s on an idle machine, but on a
# shared one each rank waits for the other at every exchange while a third job has the core
# (with two other jobs on the two cores it passed 900 s at half way).
MPI3_TESTS := tests/test_mesh.py tests/test_transfer.py tests/test_particles.py tests/test_control.py \
	tests/test_halo.py tests/test_residual.py tests/test_mpi_sync.py tests/test_assembly.py \
	tests/test_checkpoint.py tests/test_particle_ids.py tests/test_step_evaluations.py
test: setup
	$(MAKE) --no-print-directory test-serial test-mpi

test-serial: setup
	$(PY) -m pytest -q --durations=15 $(PYTEST_ARGS)

# For contributors: the serial suite without the tests marked `long` (tests/conftest.py:
# LONG_TESTS, those of a second or more) nor `slow`; about a minute and a half on the 2-core
# machine. CI runs `make test`, which runs them all.
test-fast: setup
	$(PY) -m pytest -q --durations=10 -m "not slow and not long" $(PYTEST_ARGS)

test-mpi: setup
	timeout 1800 $(MPIRUN) -n 2 $(PY) -m mpi4py -m pytest -q -m mpi -p no:cacheprovider $(PYTEST_ARGS)
	timeout 1800 $(MPIRUN) -n 3 $(PY) -m mpi4py -m pytest -q -m mpi -p no:cacheprovider $(PYTEST_ARGS) $(MPI3_TESTS)

bench: setup
	$(PY) benchmarks/bench_transfer.py

# docs/scenes.md from the option tables, docs/api.md from the public API's docstrings
docs: setup
	$(PY) -m flipfem docs > docs/scenes.md
	$(PY) -m flipfem.apidoc > docs/api.md

lint: setup
	$(PY) -m ruff check flipfem tests demos benchmarks

clean:
	rm -rf $(VENV) runs build *.egg-info
