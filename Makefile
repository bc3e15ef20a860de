# One venv, reused; reinstalled when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test bench clean help

help:
	@echo "make run    start the whole loopback stack (emulator, controller, REST API; Ctrl-C stops it)"
	@echo "make test   run the test suite"
	@echo "make bench  run the benchmarks (ffva bench)"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/ffva up

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/ffva bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
