# Quickstart: `make reproduce` (the paper reproduction, case (i)) and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
ARGS ?=

.PHONY: venv reproduce reproduce-all test lint bench bench-quick clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

venv: $(VENV)/.installed

reproduce: venv
	$(VENV)/bin/pendax reproduce --out results $(ARGS)

reproduce-all: venv
	$(VENV)/bin/pendax reproduce --case all --uncertain --out results $(ARGS)

test: venv
	$(PY) -m ruff check pendax tests benchmarks notebooks
	$(PY) -m pytest $(ARGS)

lint: venv
	$(PY) -m ruff check pendax tests benchmarks notebooks
	$(PY) -m ruff format --check pendax tests benchmarks

bench: venv
	bash benchmarks/setup_baselines.sh $(PY)
	$(PY) -m benchmarks $(ARGS)

bench-quick: venv
	$(PY) -m benchmarks --quick $(ARGS)

clean:
	rm -rf $(VENV) results .pytest_cache
