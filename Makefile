# Two entry points for a fresh machine: `make demo` and `make test`. Each builds .venv itself.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# Every package the venv holds, at an exact version with its hashes (pip-tools; docs/install.md).
LOCK := requirements.lock
# The installer, and the tool that writes the lock, at exact versions too.
PIP_PIN := pip==26.3.1
PIP_TOOLS_PIN := pip-tools==7.7.0
# The CPU build of torch: pinned here so that CI never pulls a multi-GB CUDA build. It stays
# out of the lock (pip finds the CPU file here by this pin; docs/install.md).
TORCH_PIN := torch==2.13.0

.PHONY: venv demo test test-all lint bench lock clean

venv: $(STAMP)

# A new venv each time, so that it holds the lock and nothing else.
$(STAMP): pyproject.toml Makefile $(LOCK)
	$(PYTHON) -m venv --clear $(VENV)
	$(PY) -m pip install -q $(PIP_PIN)
	$(PY) -m pip install -q --no-deps $(TORCH_PIN)
	$(PY) -m pip install -q --no-deps --require-hashes -r $(LOCK)
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $(STAMP)

# Refresh the lock: the newest versions that pyproject.toml's ranges allow, torch at its pin.
lock:
	$(PYTHON) -m venv --clear .venv-lock
	.venv-lock/bin/python -m pip install -q $(PIP_PIN) $(PIP_TOOLS_PIN)
	echo '$(TORCH_PIN)' > .venv-lock/torch-pin.txt
	CUSTOM_COMPILE_COMMAND="make lock" .venv-lock/bin/pip-compile --quiet --upgrade \
		--generate-hashes --strip-extras --no-emit-index-url --no-emit-find-links \
		--extra dev --extra ray --extra lerobot --build-deps-for editable \
		--unsafe-package torch --constraint .venv-lock/torch-pin.txt \
		--output-file $(LOCK) pyproject.toml
	rm -rf .venv-lock

demo: $(STAMP)
	$(VENV)/bin/drivelog demo --out demo

lint: $(STAMP)
	$(VENV)/bin/ruff check drivelog pipelines cli tests benchmarks
	$(VENV)/bin/ruff format --check drivelog pipelines cli tests benchmarks
	$(VENV)/bin/mypy

# The suite in TEST_WORKERS processes (pytest-xdist), each test file whole in one of them, so
# that a module's fixtures are built once and only test_scale.py ever starts a Ray cluster.
# Torch on one thread in each (and in the processes they start): its spinning threads on
# cores shared with another worker slowed a test of test_features.py over fourfold.
TEST_WORKERS ?= 2
PYTEST := OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test: lint
	$(PYTEST) -m "not slow"

test-all: lint
	$(PYTEST)

# Every benchmark runs and prints its figures, and docs/benchmarks.md is written from them
# (benchmarks/table.py); the target fails if any missed its bar.
BENCH_ROWS = .bench-rows.jsonl
bench: $(STAMP)
	rm -f $(BENCH_ROWS); status=0; for b in benchmarks/bench_*.py; do echo "== $$b"; \
		DRIVELOG_BENCH_ROWS=$(BENCH_ROWS) $(PY) $$b || status=1; done; \
	$(PY) benchmarks/table.py $(BENCH_ROWS) docs/benchmarks.md; rm -f $(BENCH_ROWS); exit $$status

clean:
	rm -rf $(VENV) .venv-lock demo .pytest_cache .mypy_cache .ruff_cache
