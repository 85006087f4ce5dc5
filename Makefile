# sb3-vsimba developer commands. `make install` sets up the whole stack (CPU torch pinned first, so pip never
# resolves a CUDA build), `make test` runs the default test suite, `make demo` trains a small pixel agent.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip
export MUJOCO_GL ?= egl

.PHONY: install test test-all lint format demo bench

install:
	$(PIP) install torch==2.13.0
	$(PIP) install -e ".[tests]" torch==2.13.0

test: install
	$(PYTHON) -m pytest -m "not slow" -q --timeout=900

test-all: install
	$(PYTHON) -m pytest -q

lint:
	ruff check sb3_vsimba tests benchmarks
	ruff format --check sb3_vsimba tests benchmarks

format:
	ruff check --fix sb3_vsimba tests benchmarks
	ruff format sb3_vsimba tests benchmarks

demo: install
	$(PYTHON) -m sb3_vsimba.demo
