# deepc_ros developer commands. `make test` and `make demo` work on a fresh machine:
# they create .venv with the pinned dependencies on first use (idempotent, fast after that).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deps-installed
DEMO_OUT ?= demo_out

# DDS discovery must never leave this machine (docs/design.md section 11).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg
# Small dense problems: one BLAS thread is faster than several fighting for 2 cores.
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: venv test test-fast demo lint bench clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py package.xml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements-dev.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@# setup.cfg puts the executables in lib/deepc_ros (where `ros2 run` looks); link them into
	@# the venv's bin/ too, so `.venv/bin/<name>` works as on any Python install.
	@for exe in $(VENV)/lib/deepc_ros/*; do \
		test -f "$$exe" && ln -sf "$$(realpath $$exe)" $(VENV)/bin/; done; true
	@touch $@

test: venv
	$(PY) -m pytest -n 2 --dist loadfile

test-fast: venv
	$(PY) -m pytest -m "not slow"

demo: venv
	$(VENV)/bin/deepc_demo --out $(DEMO_OUT)

lint: venv
	$(VENV)/bin/ruff check deepc_ros test benchmarks setup.py
	$(VENV)/bin/ruff format --check deepc_ros test benchmarks setup.py

bench: venv
	$(PY) benchmarks/bench_solver.py

clean:
	rm -rf build install log .pytest_cache $(DEMO_OUT)
