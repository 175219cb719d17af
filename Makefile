# Quick start: `make demo` and `make test` do all set-up on a fresh Linux machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# The torch build installed first when the venv has none (override: make TORCH_SPEC='torch>=2.2' test).
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.crfstereo-installed

.PHONY: demo warmup test lint format bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/crfstereo demo --output demo-output

# The demo's Numba kernels into Numba's cache, one process per core (a first run compiles them
# one at a time): `crfstereo demo` does this by itself; the tests then load them.
warmup: $(STAMP)
	$(VENV)/bin/crfstereo warmup

test: warmup
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

format: $(STAMP)
	$(VENV)/bin/ruff format src tests benchmarks
	$(VENV)/bin/ruff check --fix src tests benchmarks

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo-output build dist src/*.egg-info .pytest_cache
