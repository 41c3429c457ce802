# Quick start targets. Each (re)creates .venv when pyproject.toml or constraints.txt changes;
# pip installs the ranges of pyproject.toml at the exact versions of constraints.txt.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

$(VENV)/.installed: pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=python3 ...'"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -c constraints.txt -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/vslam demo

test: $(VENV)/.installed
	$(BIN)/ruff check vslam server tests benchmarks
	$(BIN)/pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check vslam server tests benchmarks
	$(BIN)/ruff format --check vslam server tests benchmarks

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/backend.py

clean:
	rm -rf $(VENV) build *.egg-info
