# The README's two commands: `make quickstart` (set up, then run the main job) and
# `make test` (set up, then run the tests). Both are idempotent: the virtual environment is
# re-installed only when pyproject.toml or requirements.lock change.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pytest-xdist workers for the tests (tests/conftest.py hands them whole modules, the slowest
# first; the multi-node cluster's modules go to one worker). Sized for 2 cores.
TEST_WORKERS ?= 2

.PHONY: setup quickstart test test-fast lock clean

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip==26.3"
	$(BIN)/python -m pip install --quiet -c requirements.lock -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

quickstart: setup
	$(BIN)/lle-service sweep tune_configs/quickstart_sweep.yaml

test: setup
	$(BIN)/python -m pytest -n $(TEST_WORKERS)

test-fast: setup
	$(BIN)/python -m pytest -n $(TEST_WORKERS) -m "not integration"

lock: setup
	{ head -3 requirements.lock; $(BIN)/pip freeze --exclude-editable | sed 's/+cpu$$//' | grep -v '^lle-service'; } > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) mlflow.db mlartifacts checkpoints
