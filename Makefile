# Quick start targets. Each (re)creates .venv when pyproject.toml or constraints.txt changes;
# pip installs the ranges of pyproject.toml at the exact versions of constraints.txt.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean system-deps

$(VENV)/.installed: pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=python3 ...'"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	# --no-compile: Python compiles the modules a run imports when it imports them, not all
	# of every package at install (20 s of a fresh install on 2 cores).
	$(BIN)/pip install --no-compile -c constraints.txt -e '.[dev,ray]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/vslam demo

# The suite runs on TEST_JOBS pytest-xdist workers, one test file per worker at a time (the
# files' module-scoped servers, clusters and runs are made once), and lists the slowest tests.
# Three on two cores: the tests spend much of their time waiting on servers, browsers and
# back-end processes.
TEST_JOBS ?= 3
test: $(VENV)/.installed
	$(BIN)/ruff check vslam server tests benchmarks
	$(BIN)/pytest -q -n $(TEST_JOBS) --dist loadfile --durations=15

lint: $(VENV)/.installed
	$(BIN)/ruff check vslam server tests benchmarks
	$(BIN)/ruff format --check vslam server tests benchmarks

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/backend.py

# System packages the tests use beyond Python: Debian's chromium for the viewer's browser tests
# (they skip without it, and fail under VSLAM_REQUIRE_DATA=1). Installs only when missing;
# needs root or sudo. .ci/run runs it before `make test`.
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
system-deps:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then \
		echo "chromium is installed: $$(command -v chromium || command -v chromium-browser)"; \
	else \
		$(SUDO) apt-get update && \
		$(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; \
	fi

clean:
	rm -rf $(VENV) build *.egg-info
