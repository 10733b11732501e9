# Two entry points, both self-installing on a fresh machine (see README).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install run test bench dev clean-venv

$(STAMP): pyproject.toml requirements.txt scripts/install.sh
	bash scripts/install.sh $(VENV)
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(PY) -m pipelines.run_main --preset default

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) -m benchmarks.sim_throughput --quick
	$(PY) -m benchmarks.operator_success --quick
	$(PY) -m benchmarks.dataset_recording --quick

dev: $(STAMP)
	DAGSTER_HOME=$(CURDIR)/.dagster_home $(VENV)/bin/dagster dev -m pipelines.definitions

clean-venv:
	rm -rf $(VENV)
