# The two entry points of the README. Both create .venv when missing and install the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PYTEST_ARGS ?=
PYTEST_WORKERS ?= 2

.PHONY: serve test lint install clean-venv

# --no-compile: byte-compiling all 21,000 installed modules takes about 110 s of CPU; Python compiles the few it
# imports on first use instead.
$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-compile -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/hgdagger serve

lint: $(STAMP)
	$(BIN)/ruff check hgdagger policy ui tests

# Two pytest workers (PYTEST_WORKERS=0: none, for --pdb), each taking whole files so a module's fixtures are
# built once, and one torch thread per process so they do not fight over the cores (suite 350 s, not 420).
# pytest exits 5 when it collects no tests; make treats that like any failure.
test: lint
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest --numprocesses=$(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

clean-venv:
	rm -rf $(VENV)
