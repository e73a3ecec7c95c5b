# vln-nf-harness: every command a user runs. `make setup && make tables` on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
HARNESS := $(VENV)/bin/harness
SIZE ?= small
SEED ?= 0
SPLIT ?= val_unseen
RUNS ?= runs

.PHONY: setup fixtures tables test check golden clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

setup: $(PY)  ## install the package with its test tools, then build the fixture world
	$(PY) -m pip install -q -e '.[test]'
	$(MAKE) fixtures

fixtures: $(PY)  ## build the embedded fixture world (deterministic for SIZE/SEED)
	$(HARNESS) fixtures build --size $(SIZE) --seed $(SEED)

tables: $(PY)  ## replay the sanity agents on the fixture world and print the paper's tables
	$(HARNESS) replay --agent oracle --split $(SPLIT) --runs-dir $(RUNS)
	$(HARNESS) replay --agent random --split $(SPLIT) --runs-dir $(RUNS)
	$(HARNESS) tables --runs-dir $(RUNS) --split $(SPLIT) --out $(RUNS)/tables

test: $(PY)  ## the test suite CI runs
	$(PY) -m pytest -q

check: $(PY)  ## lint and type-check
	$(VENV)/bin/ruff check harness cache agents fixtures tests
	$(VENV)/bin/mypy harness cache agents fixtures

clean:
	rm -rf $(RUNS) .pytest_cache

golden: $(PY)  ## regenerate fixtures/golden/ (after an intended change of behaviour)
	$(PY) -m fixtures.golden
