# Two entry points: `make demo` and `make test`. Both create/reuse .venv and are idempotent.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS := 1
export MKL_NUM_THREADS := 1
export OMP_NUM_THREADS := 1
export MUJOCO_GL ?= egl
export SDL_VIDEODRIVER ?= offscreen

.PHONY: demo test lint typecheck docs unit install clean bench bench-smoke

$(PY):
	$(PYTHON) -m venv $(VENV)

# torch first, pinned to the CPU build, so nothing that depends on torch pulls a CUDA build.
$(STAMP): $(PY) setup.cfg pyproject.toml constraints.txt
	$(PY) -m pip install -q --upgrade pip setuptools wheel
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[test,bench,ray,docs]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m sb3_gps.demo --out runs/demo

lint: $(STAMP)
	$(PY) -m ruff check sb3_gps tests benchmarks

typecheck: $(STAMP)
	$(PY) -m mypy

# The documentation site (docs/, Sphinx + MyST), warnings as errors; the API reference is generated from the docstrings.
docs: $(STAMP)
	$(PY) -m sphinx -W --keep-going -b html docs docs/_build/html

# The unit tests, and every ```python block of README.md and docs/ (Sybil, through the root conftest.py).
unit: $(STAMP)
	$(PY) -m pytest -q tests README.md docs

test: lint typecheck docs unit

# Linearization against raw physics; then one T = 500 plan of each thesis model against full-horizon linearizations.
bench: $(STAMP)
	$(PY) benchmarks/bench_linearize.py
	$(PY) benchmarks/bench_planning.py

# The benchmark CLI's smoke suite (every GPS class + PPO, a few iterations on Swimmer-v5) and its report.
bench-smoke: $(STAMP)
	$(PY) -m sb3_gps.bench run smoke --out runs/bench
	$(PY) -m sb3_gps.bench report runs/bench

clean:
	rm -rf $(VENV) runs build *.egg-info docs/_build docs/api/generated
