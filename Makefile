# The two commands: `make demo` (set up + run the demo) and `make test` (set up + run the tests).
# Everything is installed into .venv from this repository's own files; only Python 3.11 is needed.

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: all venv demo test test-vcan lint clean

all: test

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first and pinned: any other spec pulls a multi-GB CUDA build
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

demo: venv
	$(BIN)/lvd demo

# s: the suite takes 6-10 min on two cores; a hang ends here, not at CI's limit
TEST_TIMEOUT ?= 1800

test: venv
	timeout --kill-after=30 $(TEST_TIMEOUT) $(BIN)/python -m coverage run -m pytest \
		|| { rc=$$?; [ $$rc -ne 124 ] || echo "make test: the suite ran past $(TEST_TIMEOUT) s"; exit $$rc; }
	# the safety envelope is held to 100% line coverage
	$(BIN)/python -m coverage report --include=bridge/safety.py --fail-under=100 --show-missing

test-vcan: venv
	bash tests/vm/run_vcan.sh

lint: venv
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .coverage
