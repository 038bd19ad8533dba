# Quick start: `make demo` (pendulum figures + summary) and `make test`.
# Both create a local virtual environment (.venv) on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.install-stamp

.PHONY: demo test bench docs clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/safefilter demo pendulum --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

docs: $(STAMP)
	$(BIN)/mkdocs build --strict

bench: $(STAMP)
	taskset -c 0 $(BIN)/python benchmarks/run.py --out BENCHMARKS.md
	taskset -c 0 $(BIN)/python benchmarks/blending.py >> BENCHMARKS.md

clean:
	rm -rf $(VENV) out site
