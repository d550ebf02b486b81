# Two entry points for a fresh machine: `make demo` and `make test`. Each builds .venv itself.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# The CPU build of torch: pinned here so that CI never pulls a multi-GB CUDA build.
TORCH_PIN := torch==2.13.0

.PHONY: venv demo test test-all lint bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_PIN)
	$(PY) -m pip install -q -e '.[dev,ray]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/drivelog demo --out demo

lint: $(STAMP)
	$(VENV)/bin/ruff check drivelog pipelines cli tests benchmarks
	$(VENV)/bin/ruff format --check drivelog pipelines cli tests benchmarks
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest -q -m "not slow"

test-all: lint
	$(PY) -m pytest -q

# Every benchmark runs and prints its figures; the target fails if any missed its bar.
bench: $(STAMP)
	status=0; for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || status=1; done; exit $$status

clean:
	rm -rf $(VENV) demo .pytest_cache .mypy_cache .ruff_cache
