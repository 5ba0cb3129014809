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

# The suite mostly waits on real time (ptys, TCP, Zenoh, child processes): ~95 s of CPU in ~230 s
# on 2 workers. 3 workers on 2 cores: ~160 s with every test passing (shared machine, load ~3);
# 4 starve the in-process 10 Hz loops under load (deadline escalations seen). TEST_WORKERS=0: serial.
# tests/conftest.py orders the long tests first so that no worker ends alone on a slow file.
# --durations: every run (CI's too) lists the slowest tests, where the suite's time goes.
TEST_WORKERS ?= 3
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
