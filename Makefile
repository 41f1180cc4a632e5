# One command vocabulary: make run | test | test-slow | lint | bench. CI (.ci/run) calls `make lint` and `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
# What `make run` needs (the project's dependencies) apart from the dev/test extras of
# `make test` / `make lint`; each install runs again only when pyproject.toml changes.
RUN_STAMP := $(VENV)/.installed-run
STAMP := $(VENV)/.installed-dev
BENCH_STAMP := $(VENV)/.installed-bench
# npm packages of the independent MCAP reader (tests/node): @mcap/core, fzstd, ajv, ...
NODE_STAMP := tests/node/node_modules/.installed

.PHONY: run test test-slow lint format bench clean

$(PY):
	@echo "make: creating the virtual environment $(VENV) ($(PYTHON) -m venv)"
	$(PYTHON) -m venv $(VENV)

$(RUN_STAMP): pyproject.toml | $(PY)
	@echo "make: installing fapl and what it needs to run into $(VENV) (the first time: about"
	@echo "      2 minutes, most of it torch; again only when pyproject.toml changes) ..."
	$(PY) -m pip install -e .
	@touch $@

# The dev/test extras include everything `make run` needs, so its stamp is touched too.
$(STAMP): pyproject.toml | $(PY)
	@echo "make: installing fapl with the dev/test extras into $(VENV) (the first time: a few minutes) ..."
	$(PY) -m pip install -e '.[dev]'
	@touch $@ $(RUN_STAMP)

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[dev,bench]'
	@touch $@

$(NODE_STAMP): tests/node/package.json tests/node/package-lock.json
	cd tests/node && npm ci --no-audit --no-fund
	@touch $@

# The main job on the embedded defaults: SQLite file + local MCAP store under runs/, then serve.
# More flags of `fapl run` in ARGS, e.g. make run ARGS='--api-port 8001'.
run: $(RUN_STAMP)
	$(VENV)/bin/fapl run --dir runs $(ARGS)

# Debian's Chromium for the browser tests (tests/web), driven by playwright's executable_path.
CHROMIUM ?= /usr/bin/chromium

$(CHROMIUM):
	@echo "installing Debian's chromium for the browser tests (tests/web)"
	apt-get install -y chromium || (apt-get update && apt-get install -y chromium)

# The whole default suite (slow learning tests excluded: see test-slow), on every core the
# machine gives (pytest-xdist; TEST_JOBS=1 runs it in one process). worksteal balances the
# workers as they go; tests marked `long` start first (tests/conftest.py).
TEST_JOBS ?= $(shell nproc 2>/dev/null || echo 1)
test: $(STAMP) $(NODE_STAMP) $(CHROMIUM)
	$(PY) -m pytest -m "not slow" -q -n $(TEST_JOBS) --dist worksteal --durations=25

test-slow: $(STAMP)
	$(PY) -m pytest -m slow -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: $(BENCH_STAMP) $(CHROMIUM)
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache runs
