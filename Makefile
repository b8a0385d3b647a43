# Quickstart: `make reproduce` (the paper reproduction, case (i)) and `make test`.
# Needs make and a Python >= 3.12, which is found by itself (python3.14, python3.13, python3.12,
# python3 on PATH that run and are >= 3.12, then pyenv's installed 3.12+, newest first);
# override with `make PYTHON=/path/to/python3.12`.
VENV ?= .venv
PY := $(VENV)/bin/python
ARGS ?=
# pytest-xdist workers for `test` / `test-fast` (one per core; tests are spread one by one,
# except the modules marked `xdist_group`, whose module-scoped solves run once on one worker);
# `make test JOBS=0` runs in one process
JOBS ?= auto
# the suite's compilation cache, kept between runs (tests/conftest.py): a second run loads the
# programs whose code did not change instead of compiling them; `make test SUITE_CACHE=` runs
# with a fresh one, as on a fresh clone (CI)
SUITE_CACHE ?= .cache/suite-xla
PYTEST := $(if $(SUITE_CACHE),PENDAX_SUITE_CACHE=$(abspath $(SUITE_CACHE))) $(PY) -m pytest \
	$(if $(filter 0,$(JOBS)),,-n $(JOBS) --dist loadgroup)
# pip constraints for the venv: the measured-good jax/jaxlib that `make test` (and so CI) runs;
# `make venv CONSTRAINTS=` installs the newest releases pyproject.toml allows instead
CONSTRAINTS ?= constraints.txt

# exits 0 (printing the interpreter's real path) only for a Python >= 3.12 that runs
PY_OK := -c 'import sys; ok = sys.version_info >= (3, 12); ok and print(sys.executable); sys.exit(not ok)'
PYENV_PYTHONS := $$(for r in "$$(pyenv root 2>/dev/null)" "$${PYENV_ROOT:-}" "$$HOME/.pyenv"; do \
	[ -n "$$r" ] && ls -d "$$r"/versions/3.1[2-9]*/bin/python 2>/dev/null; done | sort -rV)
FIND_PYTHON := for c in python3.14 python3.13 python3.12 python3 $(PYENV_PYTHONS); do \
	p=$$(command -v "$$c" 2>/dev/null) && "$$p" $(PY_OK) 2>/dev/null && break; done
# recursive (`?=`): the search runs only when the venv recipe below runs
PYTHON ?= $(shell $(FIND_PYTHON))
NEED_PYTHON := pendax needs Python >= 3.12
HOW_PYTHON := install it (pyenv install 3.12 / apt install python3.12 python3.12-venv / uv python \
	install 3.12) or run make PYTHON=/path/to/python3.12
NO_PYTHON := $(NEED_PYTHON) and none was found (tried python3.14, python3.13, python3.12 and \
	python3 on PATH, and pyenv's versions/3.12+): $(HOW_PYTHON)

# an existing venv whose Python is < 3.12 or no longer runs is rebuilt
VENV_STALE := $(shell [ -e $(VENV) ] && ! $(PY) $(PY_OK) >/dev/null 2>&1 && echo stale)

.PHONY: venv reproduce reproduce-all test test-fast lint docs docs-serve bench bench-quick clean FORCE

$(VENV)/.installed: pyproject.toml $(CONSTRAINTS) $(if $(VENV_STALE),FORCE)
	@if ! $(PY) $(PY_OK) >/dev/null 2>&1; then \
	  if [ -z "$(PYTHON)" ]; then echo "$(NO_PYTHON)" >&2; exit 1; fi; \
	  if ! $(PYTHON) $(PY_OK) >/dev/null 2>&1; then \
	    echo "PYTHON=$(PYTHON) is $$($(PYTHON) --version 2>/dev/null || echo not a working Python):" \
	      "$(NEED_PYTHON); $(HOW_PYTHON)" >&2; exit 1; fi; \
	  if [ -e $(VENV) ]; then \
	    echo "$(VENV) was built with $$($(PY) --version 2>/dev/null || echo a Python that no longer runs)" \
	      "and $(NEED_PYTHON): removing it"; \
	    rm -rf $(VENV); fi; \
	  echo "creating $(VENV) with $(PYTHON) ($$($(PYTHON) --version 2>&1))"; \
	  $(PYTHON) -m venv $(VENV) || { rm -rf $(VENV); echo "'$(PYTHON) -m venv' failed;" \
	    "on Debian/Ubuntu: apt install python3.X-venv" >&2; exit 1; }; fi
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(if $(CONSTRAINTS),-c $(CONSTRAINTS)) -e '.[test,docs]'
	touch $@

FORCE:

venv: $(VENV)/.installed

reproduce: venv
	$(VENV)/bin/pendax reproduce --out results $(ARGS)

reproduce-all: venv
	$(VENV)/bin/pendax reproduce --case all --uncertain --out results $(ARGS)

test: venv
	$(PY) -m ruff check pendax tests benchmarks notebooks
	$(PYTEST) $(ARGS)

# everyday tier: the unit and physics tests, no paper-scale solve or subprocess (CI runs `test`)
test-fast: venv
	$(PY) -m ruff check pendax tests benchmarks notebooks
	$(PYTEST) -m "not slow" $(ARGS)

lint: venv
	$(PY) -m ruff check pendax tests benchmarks notebooks
	$(PY) -m ruff format --check pendax tests benchmarks

# the documentation site in site/ (strict: a warning fails it; the notebooks are executed at
# the suite's small sizes); docs-serve: live preview, the notebooks not executed again
docs: venv
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

docs-serve: venv
	PENDAX_DOCS_EXECUTE=0 NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

bench: venv
	bash benchmarks/setup_baselines.sh $(PY)
	$(PY) -m benchmarks $(ARGS)

bench-quick: venv
	$(PY) -m benchmarks --quick $(ARGS)

clean:
	rm -rf $(VENV) results .pytest_cache site docs/notebooks .cache/mkdocs-jupyter .cache/suite-xla
