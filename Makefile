# The two entry points a newcomer needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test lint typecheck unit bench clean

# Creates the virtual environment on first use; torch is pinned to the CPU wheel 2.13.0.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[all,dev]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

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

clean:
	rm -rf $(VENV) runs .mypy_cache .pytest_cache .ruff_cache
