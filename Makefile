# The two entry points a newcomer needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv demo test lint typecheck unit bench clean peer-venv

# Creates the virtual environment on first use; torch is pinned to the CPU wheel 2.13.0.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[all,dev]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

unit: $(STAMP)
	$(PY) -m pytest -q

test: lint typecheck unit

demo: $(STAMP)
	$(PY) -m rlselect demo --out runs/demo

bench: $(STAMP)
	$(PY) benchmarks/bench_planner.py
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_train.py

# CommonRoad's reactive planner for benchmarks/bench_commonroad.py, in a venv of its own: it pins
# commonroad-io<2025 and osqp~=0.6.5 (this project needs osqp>=1.0). Both planners' runs are
# judged by the drivability checker in .venv.
peer-venv:
	$(PYTHON) -m venv .venv-peer
	.venv-peer/bin/python -m pip install --quiet "commonroad-reactive-planner==2025.1" \
		casadi qpsolvers daqp filterpy "osqp~=0.6.5"

clean:
	rm -rf $(VENV) .venv-peer runs .mypy_cache .pytest_cache .ruff_cache
