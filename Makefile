# The README's two commands: `make demo` and `make test`. Each bootstraps its own venv.
# `make test` runs `make check` (ruff lint + format check, mypy) before the suite.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo demo-room check format test test-fast bench fuzz clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip "setuptools>=77" wheel
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/p3dx-rt demo

demo-room: $(STAMP)
	$(BIN)/p3dx-rt demo-room

# ruff covers the whole tree; mypy is strict on p3dx_rt/ and checks drivers/ and services/ in
# their installed names (.ci/typecheck.py says why it needs a tree of links).
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python .ci/typecheck.py

# Apply the fixes ruff can make on its own (imports, pyupgrade) and the formatter.
format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# The suite mostly waits on real time (ptys, TCP, Zenoh, child processes): ~190 s of CPU, so 2 cores
# are not the limit and more workers overlap the waits. Measured on a shared 2-core machine, back
# to back under an external CPU hog: 3 workers 308 s, 4 workers 279 s, 6 workers 188 s but with 2
# timing failures (a starved 10 Hz loop stopping a line, a client crashing at exit), so 4.
# TEST_WORKERS=0: serial. tests/conftest.py deals the long tests to the head of every worker's block.
# --durations: every run (CI's too) lists the slowest tests, where the suite's time goes.
TEST_WORKERS ?= 4
# Each xdist worker collects the whole suite, and pytest's assertion rewriting of ~100 test modules is
# most of that (8 s a worker without a bytecode cache, 2.3 s with one): keep the cache, in the venv,
# even where PYTHONDONTWRITEBYTECODE is set (it leaves no __pycache__ in the tree).
PYTEST := PYTHONDONTWRITEBYTECODE= PYTHONPYCACHEPREFIX=$(abspath $(VENV))/pycache $(BIN)/python -m pytest
test: check
	$(PYTEST) tests -n $(TEST_WORKERS) --dist worksteal --durations=25

# The unit tier (about a minute, no `make check`): tests/conftest.py marks every test that brings up
# processes, sockets, ptys, Zenoh or a running service `integration`; this runs the rest.
test-fast: $(STAMP)
	$(PYTEST) tests -n 2 --dist worksteal -m "not integration and not slow"

bench: $(STAMP)
	$(BIN)/python -m bench

fuzz: $(STAMP)
	$(BIN)/python -m bench.fuzz_parser

clean:
	rm -rf $(VENV) demo-output build *.egg-info
