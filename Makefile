# The two commands: `make demo` (set up + run the demo) and `make test` (set up + run the tests).
# Everything is installed into .venv from the lock (requirements/lock.txt: every package, pip and
# setuptools included, at one version with its hashes); only Python 3.11 is needed.

PYTHON ?= python3.11
# Where pip finds torch's CPU build (the lock pins torch==2.13.0+cpu, which PyPI does not serve).
# Empty: pip's own configuration (this project's machines have the CPU wheel on local disk).
# An ordinary machine: make test TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
LOCK := requirements/lock.txt
VM_LOCK := requirements/vm-lock.txt
LOCKED := $(VENV)/.locked-stamp
STAMP := $(VENV)/.installed-stamp
INDEX_ARGS := $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))
# pip-compile for Python 3.11 on Linux x86-64: hashes, pip and setuptools pinned too (the venv's
# pip and the build backend of the editable install), the build dependencies of the project
COMPILE := CUSTOM_COMPILE_COMMAND="make lock" $(BIN)/pip-compile --quiet --generate-hashes --allow-unsafe \
	--strip-extras --no-emit-find-links --no-emit-index-url $(INDEX_ARGS)

.PHONY: all venv demo test test-vcan lint lock upgrade clean example-log preview

all: test

# A changed lock makes a new venv: nothing installed by an older lock survives (a lock rewritten
# with the same content, as `make lock` may leave it, keeps the venv)
$(LOCKED): $(LOCK)
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	@if cmp -s $(LOCK) $(VENV)/installed-lock.txt; then touch $(LOCKED); else \
		set -ex; rm -rf $(VENV); $(PYTHON) -m venv $(VENV); \
		$(BIN)/python -m pip install --quiet --require-hashes $(INDEX_ARGS) -r $(LOCK); \
		cp $(LOCK) $(VENV)/installed-lock.txt; touch $(LOCKED); fi

# The project itself, editable, built by the locked setuptools: pip fetches nothing more
$(STAMP): $(LOCKED) pyproject.toml
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check
	@touch $(STAMP)

venv: $(STAMP)

demo: venv
	$(BIN)/lvd demo

# the committed example log (a few seconds of the LVD-NMPC demo with its CAN frames) and the
# README's picture of the Foxglove layout drawn from it
example-log: venv
	$(BIN)/python examples/make_example_log.py

preview: venv
	$(BIN)/python -m replay.log.preview examples/demo-lvd-nmpc -o docs/foxglove/preview.png

# s: the suite takes 6-10 min on two cores; a hang ends here, not at CI's limit
TEST_TIMEOUT ?= 1800
# what [tool.coverage.run] include measures: the safety envelope, by its own tests
COVERED_TESTS := tests/bridge/can/test_safety.py tests/bridge/can/test_safety_stop.py \
	tests/bridge/can/test_safety_property.py
# the supervisor's engage state machine: the supervisor, the gate of the signed operator commands
# and their persisted counters, the control path's liveness (its fault causes), by their own tests
STATE_MACHINE := bridge/daemon/supervisor.py,bridge/daemon/operator_commands.py,bridge/daemon/command_counters.py,bridge/daemon/liveness.py
STATE_MACHINE_TESTS := tests/bridge/daemon/test_supervisor.py tests/bridge/daemon/test_operator_commands.py \
	tests/bridge/daemon/test_command_counters.py tests/bridge/daemon/test_liveness.py

# The safety envelope and the engage state machine are each held to 100% line and branch coverage
# by their own tests; measured apart, because tracing the whole suite slows the real-time tests
# until their starved simulator trips the daemon's input-rate checks
test: venv
	timeout --kill-after=30 $(TEST_TIMEOUT) $(BIN)/python -m pytest \
		|| { rc=$$?; [ $$rc -ne 124 ] || echo "make test: the suite ran past $(TEST_TIMEOUT) s"; exit $$rc; }
	$(BIN)/python -m coverage run -m pytest -q -p no:cacheprovider $(COVERED_TESTS)
	$(BIN)/python -m coverage report --fail-under=100 --show-missing
	$(BIN)/python -m coverage run --include=$(STATE_MACHINE) -m pytest -q -p no:cacheprovider $(STATE_MACHINE_TESTS)
	$(BIN)/python -m coverage report --include=$(STATE_MACHINE) --fail-under=100 --show-missing

test-vcan: venv
	bash tests/vm/run_vcan.sh

lint: venv
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports

# Re-resolve the locks from pyproject.toml and requirements/vm.in, keeping every pin that still fits
lock: venv
	$(COMPILE) --extra dev --build-deps-for editable --build-deps-for wheel --output-file $(LOCK) pyproject.toml
	$(COMPILE) --output-file $(VM_LOCK) requirements/vm.in

# Every package at the newest version pyproject.toml allows, then the whole suite and lint on it
upgrade: venv
	$(COMPILE) --upgrade --extra dev --build-deps-for editable --build-deps-for wheel --output-file $(LOCK) pyproject.toml
	$(COMPILE) --upgrade --output-file $(VM_LOCK) requirements/vm.in
	$(MAKE) test lint

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .coverage
