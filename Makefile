# The README's two commands: `make quickstart` (set up, then run the main job) and
# `make test` (set up, then run the tests). Both are idempotent: the virtual environment is
# re-installed only when pyproject.toml or requirements.lock change.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Test-only installs: packages the tests find through entry points (lle_service/plugins.py),
# installed editable into the venv without dependencies (the venv has them already).
TEST_STAMP := $(VENV)/.test-plugins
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

# The example method plugin (docs/extending.md "Add a method"), which tests/test_plugins.py
# trains and reports; the tests' env plugin (tests/plugins/lle_test_envs: FlakyPendulum-v1,
# ProbePendulum-v1 of the fault-tolerance and cluster tests).
$(TEST_STAMP): $(STAMP) examples/inverse_dynamics/pyproject.toml tests/plugins/lle_test_envs/pyproject.toml
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e examples/inverse_dynamics
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e tests/plugins/lle_test_envs
	touch $(TEST_STAMP)

quickstart: setup
	$(BIN)/lle-service sweep tune_configs/quickstart_sweep.yaml

test: setup $(TEST_STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS)

test-fast: setup $(TEST_STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) -m "not integration"

lock: setup
	{ head -3 requirements.lock; $(BIN)/pip freeze --all --exclude-editable | sed 's/+cpu$$//' | grep -v -e '^lle-service' -e '^pip=='; } > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) mlflow.db mlartifacts checkpoints
