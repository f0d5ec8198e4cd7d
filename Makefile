# cobotguard: `make demo` runs the whole system in sim; `make test` runs the test suite.
# Both set everything up on a fresh machine (Python 3.11 or 3.12, Debian packages as root).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
EXTRAS ?= all

.PHONY: setup demo test test-fast bench lint gen-robot clean system-deps

$(STAMP): pyproject.toml setup.py
	@echo "== setting up $(VENV) with $(PYTHON)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[$(EXTRAS)]'
	@touch $(STAMP)

setup: $(STAMP) system-deps

# Headless Chromium for the dashboard browser tests (Debian's, never a download by playwright).
system-deps:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "== installing Debian chromium"; \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "!! chromium not found and cannot install it: browser tests will skip"; fi; }

demo: setup
	$(BIN)/cobotguard launch

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not docker and not browser"

bench: setup
	$(BIN)/cobotguard bench-latency --launch

lint: setup
	$(BIN)/ruff check shared services tests training bench

gen-robot: setup
	$(BIN)/cobotguard gen-robot

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
