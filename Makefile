# sb3-vsimba developer commands. `make install` sets up the whole stack (CPU/CUDA torch pinned first, so pip
# never resolves another torch build), `make test` runs the default test suite, `make demo` trains a small
# pixel agent, `make docs` builds the documentation site.
#
# An active virtualenv or conda env is used as it is. Without one, the commands create `.venv` with the
# system's python3 and use it: a stock Debian/Ubuntu python3 is "externally managed" (PEP 668) and refuses
# `pip install` outside a virtual environment.
ifneq ($(VIRTUAL_ENV)$(CONDA_PREFIX),)
PYTHON ?= python
VENV_STAMP :=
else
VENV ?= .venv
PYTHON := $(VENV)/bin/python
VENV_STAMP := $(VENV)/bin/python
endif
PIP := $(PYTHON) -m pip
export MUJOCO_GL ?= egl

.PHONY: install test test-all lint format demo docs bench

$(VENV)/bin/python:
	python3 -m venv $(VENV) || { rm -rf $(VENV); echo "error: 'python3 -m venv' failed; on Debian/Ubuntu: apt-get install python3-venv" >&2; exit 2; }

install: $(VENV_STAMP)
	$(PIP) install torch==2.13.0
	$(PIP) install -e ".[tests]" torch==2.13.0

test: install
	$(PYTHON) -m pytest -m "not slow" -q --timeout=900

test-all: install
	$(PYTHON) -m pytest -q

lint: $(VENV_STAMP)
	$(PYTHON) -m ruff check sb3_vsimba tests benchmarks examples
	$(PYTHON) -m ruff format --check sb3_vsimba tests benchmarks examples

format: $(VENV_STAMP)
	$(PYTHON) -m ruff check --fix sb3_vsimba tests benchmarks examples
	$(PYTHON) -m ruff format sb3_vsimba tests benchmarks examples

demo: install
	$(PYTHON) -m sb3_vsimba.demo

docs: install
	$(PYTHON) -m sphinx -W --keep-going -b html docs docs/_build/html
