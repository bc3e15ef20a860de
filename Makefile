# One venv, reused; reinstalled when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test browser bench clean help

help:
	@echo "make run    start the whole loopback stack (emulator, controller, REST API; Ctrl-C stops it)"
	@echo "make test   run the test suite (installs Debian's chromium and chromium-driver first if missing and root)"
	@echo "make bench  run the benchmarks (ffva bench)"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/ffva up --twin

test: browser $(STAMP)
	$(PY) -m pytest -q

# tests/test_dashboard.py drives Debian's headless chromium through its chromedriver, at these paths.
# If one is missing: as root with apt-get, install them; else one line saying what to run, and stop.
# (The variables are there to try the check: make browser BROWSER_FILES=/nonexistent APT_GET=/nonexistent)
BROWSER_FILES ?= /usr/bin/chromium /usr/bin/chromedriver
APT_GET ?= apt-get
APT := DEBIAN_FRONTEND=noninteractive $(APT_GET) -o DPkg::Lock::Timeout=600
missing_browser = for f in $(BROWSER_FILES); do [ -x "$$f" ] || printf ' %s' "$$f"; done

browser:
	@missing=$$($(missing_browser)); [ -z "$$missing" ] && exit 0; \
	if [ "$$(id -u)" = 0 ] && command -v $(APT_GET) >/dev/null 2>&1; then \
	  echo "make: missing$$missing; installing chromium chromium-driver"; \
	  $(APT) update && $(APT) install -y chromium chromium-driver; \
	  missing=$$($(missing_browser)); [ -z "$$missing" ] && exit 0; \
	fi; \
	echo "make: missing$$missing (tests/test_dashboard.py needs them); run as root:" \
	  "apt-get update && apt-get install -y chromium chromium-driver" >&2; exit 1

bench: $(STAMP)
	$(VENV)/bin/ffva bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
