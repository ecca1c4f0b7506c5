# The two entry points of the README. Both create .venv when missing and install the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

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

# Two workers (fewer on a one-core machine), each taking whole files so a module's fixtures are built once.
# pytest exits 5 when it collects no tests; make treats that like any failure.
test: lint
	$(BIN)/python -m pytest --numprocesses=auto --maxprocesses=2 --dist loadfile $(PYTEST_ARGS)

clean-venv:
	rm -rf $(VENV)
