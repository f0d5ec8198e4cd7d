# cobotguard: `make demo` runs the whole system in sim; `make test` runs the test suite.
# Both set everything up on a fresh machine (Python 3.11 or 3.12, Debian packages as root).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
EXTRAS ?= all

.PHONY: setup demo test test-fast bench bench-quick bench-latency bench-accuracy lint gen-robot clean system-deps device-snapshot

# The virtualenv's own pip installs the pinned installer (uv, pyproject.toml [tool.cobotguard] installer), and uv
# installs the rest: from its cache a fresh virtualenv takes under a minute (pip: ~4, docs/testing.md). Where uv
# cannot be installed or fails, pip does the same install. --compile-bytecode: pip writes the .pyc files at install
# and uv does not; where PYTHONDONTWRITEBYTECODE is set (our machines set it), every process would compile every
# module it imports from source again (measured: 13 s of each full pytest collection).
$(STAMP): pyproject.toml setup.py
	@echo "== setting up $(VENV) with $(PYTHON)"
	$(PYTHON) -m venv $(VENV)
	@nodeps=$$($(PYTHON) docker/requirements.py pyproject.toml $(EXTRAS) --no-deps); \
	if $(BIN)/pip install -q $$($(PYTHON) docker/requirements.py pyproject.toml --installer) && \
	   $(BIN)/uv pip install -q --compile-bytecode --python $(BIN)/python -e '.[$(EXTRAS)]' && \
	   { [ -z "$$nodeps" ] || $(BIN)/uv pip install -q --compile-bytecode --python $(BIN)/python --no-deps $$nodeps; }; then \
	  echo "== installed with uv$${nodeps:+ (without their dependencies, [tool.cobotguard.no-deps]: $$nodeps)}"; \
	else \
	  echo "!! uv failed: installing with pip"; \
	  $(BIN)/pip install -q -e '.[$(EXTRAS)]' && \
	  { [ -z "$$nodeps" ] || $(BIN)/pip install -q --no-deps $$nodeps; } || exit 1; \
	fi
	@touch $(STAMP)

setup: $(STAMP) system-deps

# Debian packages the tests need: headless Chromium for the dashboard browser tests (Debian's, never a
# download by playwright) and, where a Docker engine runs, debootstrap for the local base image (docker-base).
SYSTEM_PKGS = $(if $(shell command -v chromium),,chromium) \
  $(if $(shell docker info >/dev/null 2>&1 && echo y),$(if $(shell command -v debootstrap),,debootstrap),)
system-deps:
	@pkgs="$(strip $(SYSTEM_PKGS))"; if [ -n "$$pkgs" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "== installing Debian packages: $$pkgs"; \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$pkgs >/dev/null; \
	  else echo "!! missing $$pkgs and cannot install them: browser / docker tests will skip or fail"; fi; \
	fi

demo: setup
	$(BIN)/cobotguard launch

# Two passes. First every test not marked `serial`, $(TEST_WORKERS) at a time (pytest-xdist), one torch thread
# each: most are single-threaded Python or small tensors, so two workers nearly halve them on 2 cores. Then the
# `serial` ones one at a time: services over the bus in real time, the browser, docker and wall-clock budgets,
# which two at a time would slow each other past their deadlines (measured: docs/testing.md). Both passes run
# whatever the first gives; the slowest tests of each close its report.
# The tests (and the services they start) write their .pyc files even where PYTHONDONTWRITEBYTECODE is set: each
# pytest run collects every test module, and without them pytest rewrites and compiles all of them again, and
# each service compiles the project's modules again (__pycache__ is git- and docker-ignored).
TEST_WORKERS ?= 2
test: test-setup
	$(BIN)/ruff check shared services tests training bench
	@rc=0; unset PYTHONDONTWRITEBYTECODE; \
	echo "== tests, $(TEST_WORKERS) at a time (not serial)"; \
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not serial" --durations=10 || rc=1; \
	if [ -e $(DOCKER_BUILD_RC).pending ]; then echo "== waiting for the docker e2e's images"; fi; \
	n=0; while [ -e $(DOCKER_BUILD_RC).pending ] && [ $$n -lt 900 ]; do sleep 2; n=$$((n + 1)); done; \
	if [ -e $(DOCKER_BUILD_RC) ]; then \
	  if [ "$$(cat $(DOCKER_BUILD_RC))" = 0 ]; then echo "== docker e2e images ready"; \
	  else echo "!! background docker build failed (see $(DOCKER_BUILD_LOG)); the docker e2e builds again"; fi; \
	  rm -f $(DOCKER_BUILD_RC); \
	fi; \
	echo "== tests one at a time (serial)"; \
	$(BIN)/python -m pytest -q -m serial --durations=10 || rc=1; \
	exit $$rc

# `setup`, with the docker e2e's images (tests/test_docker_e2e.py) built in the background, where a Docker engine
# answers: from nothing they take ~6 minutes on a 2-core machine, mostly waiting on downloads and the image
# builder, so they build while the virtualenv installs and the first pass runs (none of its tests needs them);
# `test` waits for them (the `.pending` file) only before the serial pass. The build uses $(PYTHON)'s pip for the
# wheelhouse (the virtualenv's is being replaced meanwhile); where that pip is missing or the build fails, the
# e2e's own `make docker-build` builds them and says why.
DOCKER_BUILD_LOG ?= out/docker-build.log
DOCKER_BUILD_RC ?= out/docker-build.rc
.PHONY: test-setup
test-setup: system-deps
	@rm -f $(DOCKER_BUILD_RC) $(DOCKER_BUILD_RC).pending; \
	if docker info >/dev/null 2>&1 && $(PYTHON) -m pip --version >/dev/null 2>&1; then \
	  mkdir -p $(dir $(DOCKER_BUILD_LOG)) $(dir $(DOCKER_BUILD_RC)); touch $(DOCKER_BUILD_RC).pending; \
	  echo "== building the docker e2e's images meanwhile (log: $(DOCKER_BUILD_LOG))"; \
	  ( $(MAKE) --no-print-directory docker-build HOST_PIP="$(PYTHON) -m pip" >$(DOCKER_BUILD_LOG) 2>&1; \
	    echo $$? >$(DOCKER_BUILD_RC); rm -f $(DOCKER_BUILD_RC).pending ) & \
	fi; \
	$(MAKE) --no-print-directory $(STAMP)

test-fast: setup
	unset PYTHONDONTWRITEBYTECODE; OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not slow and not docker and not browser"

# The benchmark suite (bench/suite.py: Table II headless and live, per-tick timing, scalability) into docs/bench/suite/.
# The full run takes hours on the 2-core CPU (the MPPI rows: 4000 samples, ~0.3 s a tick); bench-quick, minutes.
bench: setup
	$(BIN)/python bench/suite.py

bench-quick: setup
	$(BIN)/python bench/suite.py --quick --out runs/bench-quick

bench-latency: setup
	$(BIN)/cobotguard bench-latency --launch

# Fig. 6 (free-space accuracy on MuJoCo, docs/fig6/) and the Table III protocol's static-arm collision floor.
bench-accuracy: setup
	$(BIN)/python bench/fig6_accuracy.py --rows nominal --out docs/fig6
	$(BIN)/python bench/static_arm.py --mode protective --episodes 512

lint: setup
	$(BIN)/ruff check shared services tests training bench

gen-robot: setup
	$(BIN)/cobotguard gen-robot

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache

# ---- Docker compose deployment (docs/deploy.md). `make docker-up` builds what is missing and starts it.
.PHONY: docker-base docker-wheels docker-build docker-up docker-down docker-e2e
DOCKER_BASE_IMAGE ?= python:3.11-slim-bookworm
# `docker compose` (plugin) where present, else the `docker-compose` tool.
COMPOSE ?= $(shell docker compose version >/dev/null 2>&1 && echo "docker compose" || echo docker-compose)
COMPOSE_PROJECT ?= cobotguard
# Images to build (docker/Dockerfile targets) and the extras their wheels come from; rerun-sdk is left out
# of the images (offline viewing only, ~500 MB). ARM=real: the Indy7 bridge in place of the sim (its image, the
# `real` profile, the sim scaled to 0; docs/real_robot.md).
ARM ?= sim
REAL := $(filter real,$(ARM))
DOCKER_TARGETS ?= core ui $(if $(REAL),bridge)
DOCKER_EXTRAS ?= ui$(if $(REAL),$(comma)bridge)
DOCKER_EXCLUDE ?= rerun-sdk
WHEELS := docker/wheels
# Wheels for the image's Python (3.11, manylinux x86_64), whatever the host's Python is.
WHEEL_TARGET := --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 --abi abi3 --abi none \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux_2_5_x86_64 --platform manylinux1_x86_64 --platform any
HOST_PIP = $(if $(wildcard $(BIN)/pip),$(BIN)/pip,$(PYTHON) -m pip)

# Local base image under the Dockerfile's default BASE_IMAGE name (no registry here); skipped if it exists.
docker-base:
	@docker/make-base.sh $(DOCKER_BASE_IMAGE)

# Host-side wheelhouse: pip on the host trusts the TLS proxy (PIP_CERT); the build then installs offline,
# and neither the wheels nor the CA bundle reach the runtime image.
# One stamp per set of extras: changing DOCKER_EXTRAS fetches what is missing.
comma := ,
space := $() $()
WHEELS_STAMP := $(WHEELS)/.filled$(subst $(space),,$(foreach e,$(subst $(comma), ,$(DOCKER_EXTRAS)),-$(e)))
docker-wheels: $(WHEELS_STAMP)
$(WHEELS_STAMP): pyproject.toml docker/requirements.py
	@echo "== filling $(WHEELS) (pip download)"
	$(PYTHON) docker/requirements.py pyproject.toml $(DOCKER_EXTRAS) --exclude "$(DOCKER_EXCLUDE)" > $(WHEELS)/requirements.txt
	$(HOST_PIP) download -q -d $(WHEELS) $(WHEEL_TARGET) -r $(WHEELS)/requirements.txt "setuptools>=68" wheel
	@nodeps=$$($(PYTHON) docker/requirements.py pyproject.toml $(DOCKER_EXTRAS) --no-deps); [ -z "$$nodeps" ] || \
	  $(HOST_PIP) download -q --no-deps -d $(WHEELS) $(WHEEL_TARGET) $$nodeps
	@touch $@

# Rebuilt when a file that goes into the image changed (or the image is gone): even a fully cached
# `docker build` takes a minute here (the legacy builder re-hashes the 400 MB virtualenv).
DOCKER_SOURCES := $(shell find shared services training -type f -not -name '*.pyc' -not -path '*/__pycache__/*' \
  2>/dev/null) pyproject.toml setup.py README.md docker/Dockerfile docker/install.sh docker/requirements.py
docker-build: docker-base docker-wheels
	@for t in $(DOCKER_TARGETS); do docker image inspect cobotguard:$$t >/dev/null 2>&1 || rm -f docker/.image-$$t; done
	@$(MAKE) --no-print-directory $(DOCKER_TARGETS:%=docker/.image-%)
	@docker image ls cobotguard
docker/.image-%: $(DOCKER_SOURCES) $(WHEELS_STAMP)
	docker build -q -f docker/Dockerfile --target $* --build-arg BASE_IMAGE=$(DOCKER_BASE_IMAGE) -t cobotguard:$* .
	@touch $@

docker-up: docker-build
	$(COMPOSE) -p $(COMPOSE_PROJECT) $(if $(REAL),--profile real) up -d $(if $(REAL),--scale sim=0)
	@docker/wait-healthy.sh $(COMPOSE) -p $(COMPOSE_PROJECT)

docker-down:
	$(COMPOSE) -p $(COMPOSE_PROJECT) down

# Compose up on its own project and port, goal from the host, fault tests (kill ik / router, stop sim).
docker-e2e: $(STAMP) docker-build
	COMPOSE="$(COMPOSE)" $(BIN)/python -m pytest -q -s -m docker tests/test_docker_e2e.py

# The tree a torch-only GPU machine needs for training (docs/gpu_training.md): the working tree's shared/,
# training/, bench/ and models/ (uncommitted edits included), without caches, in the git-ignored .snap/.
device-snapshot:
	rm -rf .snap && mkdir .snap && cp -r shared training bench models .snap/
	find .snap -name __pycache__ -prune -exec rm -rf {} +
	@du -sh .snap

