# The two commands of the README: `make demo` and `make test`. Both create .venv first and
# install the pinned versions of constraints.txt (the versions the suite last passed with), so a
# fresh machine and CI get exactly those. `make test-latest` runs the suite against the newest
# releases in .venv-latest; `make constraints` then pins what it installed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN = $(VENV)/bin
STAMP = $(VENV)/.relume-installed
LATEST = .venv-latest

.PHONY: demo test test-latest constraints bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/relume demo -o out/demo --overwrite

# pytest exits 5 when it collected no test; make fails on any non-zero exit, so does CI.
test: $(STAMP)
	$(BIN)/python -m pytest -q

test-latest:
	test -x $(LATEST)/bin/python || $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --upgrade pip
	$(LATEST)/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager -e '.[test]'
	$(LATEST)/bin/python -m pytest -q

constraints:
	test -x $(LATEST)/bin/python || { echo "run make test-latest first"; exit 2; }
	{ echo "# The versions the test suite last passed with (make test, make demo and CI install these)."; \
	  echo "# Regenerate with 'make constraints' after 'make test-latest' passes."; \
	  echo "pip==$$($(LATEST)/bin/python -m pip --version | cut -d' ' -f2)"; \
	  $(LATEST)/bin/python -m pip freeze --exclude-editable | grep -v '^relume'; } > constraints.txt

bench: $(STAMP)
	$(BIN)/python benchmarks/synthrti.py

clean:
	rm -rf $(VENV) $(LATEST) out .pytest_cache
