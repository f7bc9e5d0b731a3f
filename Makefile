# KalPose — the README's commands. `make test` and `make demo` create the venv if it is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1

.PHONY: install test lint pytest demo bench check-docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy kalpose_env agents train

# Two workers (pytest-xdist); the docs-table regeneration is its own target, check-docs.
pytest: $(STAMP)
	$(BIN)/pytest -n 2 -m 'not docs' --durations=10

test: lint pytest

demo: $(STAMP)
	$(BIN)/kalpose demo --out runs/demo

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py --out runs/bench/bench.json
	$(BIN)/python benchmarks/speed_table.py runs/bench/bench.json --file docs/benchmarks.md

# Reruns the command of every results table in README.md and docs/*.md (slow, ~15 CPU-minutes).
check-docs: $(STAMP)
	$(BIN)/pytest -m docs tests/test_docs_results.py

clean:
	rm -rf runs/demo runs/bench .pytest_cache .mypy_cache .ruff_cache
