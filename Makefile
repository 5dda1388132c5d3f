# Two commands for a newcomer on a machine with only python3:
#   make run    creates .venv, installs the project, runs the main job
#   make test   creates .venv, installs the project with dev extras, runs the tests
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# Empty: the embedded default, kept (and changed over the API) in the state directory.
CONFIG ?=
# Small matrices only: no BLAS thread pool (its spinning threads steal the other core).
export OPENBLAS_NUM_THREADS ?= 1
# Python's bytecode cache on, whatever the environment says: a stage process (and each test
# that starts one) otherwise compiles numpy, scipy, zenoh's bindings... from source at start.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: run test test-fast lint bench clean vendor-web docs-screenshots docker docker-base docker-up docker-down \
        docker-smoke

$(BIN)/atlas-cueing: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

run: $(BIN)/atlas-cueing
	$(BIN)/atlas-cueing run $(if $(CONFIG),--config $(CONFIG))

# The whole suite: the tests without stage processes on both cores, then the process tests
# one at a time (each starts a pipeline of its own that wants the two cores).
test: $(BIN)/atlas-cueing
	$(BIN)/python -m pytest -q -m "not process" -n 2
	$(BIN)/python -m pytest -q -m process

# Everything but the tests that start stage processes, on both cores.
test-fast: $(BIN)/atlas-cueing
	$(BIN)/python -m pytest -q -m "not process" -n 2

lint: $(BIN)/atlas-cueing
	$(BIN)/ruff check atlas_cueing atlas_cueing_services tests examples tools
	$(BIN)/mypy

bench: $(BIN)/atlas-cueing
	$(BIN)/atlas-cueing bench --json

# The operator console's browser assets, from the npm registry at the versions pinned in
# package.json, into atlas_cueing_services/web/vendor (committed: pip install needs no npm).
vendor-web:
	bash tools/vendor_web.sh

# docs/console-flight.png and docs/console-estop.png: the console during a JSBSim flight and
# an e-stop (needs Debian's chromium).
docs-screenshots: $(BIN)/atlas-cueing
	$(BIN)/python tools/console_screenshots.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# -- Docker (docs/deploy.md) ------------------------------------------------------------------
# `make docker`: the base image (Debian bookworm by mmdebstrap, made once: the rootfs tar is
# kept in DOCKER_CACHE and the image in the engine), then the image, built with no network
# from wheels downloaded here. `make docker-up` / `make docker-down`: the compose stack.
DOCKER_BASE  ?= local/atlas-cueing-base:bookworm
DOCKER_IMAGE ?= local/atlas-cueing:latest
DOCKER_CACHE ?= $(HOME)/.cache/atlas-cueing
COMPOSE      ?= docker-compose
COMPOSE_ARGS ?= -p atlas-cueing -f docker/compose.yaml
CTX          := build/docker
PLATFORMS    := --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64

docker-base:
	@if docker image inspect $(DOCKER_BASE) >/dev/null 2>&1; then echo "docker: base $(DOCKER_BASE) present"; else \
	  mkdir -p $(DOCKER_CACHE); \
	  if [ ! -f $(DOCKER_CACHE)/bookworm-rootfs.tar ] || [ ! -s $(DOCKER_CACHE)/bookworm-rootfs.tar ]; then \
	    rm -rf $(DOCKER_CACHE)/bookworm-rootfs.tar $(DOCKER_CACHE)/bookworm-rootfs.part.tar; \
	    mmdebstrap --variant=minbase --format=tar --include=python3,python3-venv,ca-certificates bookworm \
	      $(DOCKER_CACHE)/bookworm-rootfs.part.tar && mv $(DOCKER_CACHE)/bookworm-rootfs.part.tar $(DOCKER_CACHE)/bookworm-rootfs.tar; \
	  fi; \
	  docker import $(DOCKER_CACHE)/bookworm-rootfs.tar $(DOCKER_BASE); \
	fi

# the dependencies' wheels: downloaded again only when pyproject.toml changes
$(CTX)/wheels/.deps: pyproject.toml $(BIN)/atlas-cueing
	rm -rf $(CTX)/wheels $(CTX)/project && mkdir -p $(CTX)/wheels $(CTX)/project
	$(BIN)/pip wheel -q --no-deps -w $(CTX)/project .
	$(BIN)/pip download -q --only-binary=:all: --python-version 3.11 --implementation cp $(PLATFORMS) \
	  -d $(CTX)/wheels $(CTX)/project/atlas_cueing-*.whl
	touch $@

docker: docker-base $(CTX)/wheels/.deps
	rm -rf $(CTX)/project && mkdir -p $(CTX)/project
	$(BIN)/pip wheel -q --no-deps -w $(CTX)/project .
	cp atlas_cueing/data/default.yaml $(CTX)/platform.yaml
	docker build --network none --build-arg BASE_IMAGE=$(DOCKER_BASE) -t $(DOCKER_IMAGE) -f docker/Dockerfile $(CTX)

docker-up:
	ATLAS_IMAGE=$(DOCKER_IMAGE) $(COMPOSE) $(COMPOSE_ARGS) up -d

docker-down:
	ATLAS_IMAGE=$(DOCKER_IMAGE) $(COMPOSE) $(COMPOSE_ARGS) down

# build, start, check (actuator commands on 127.0.0.1:7447, /healthz), always stop
docker-smoke: $(BIN)/atlas-cueing
	docker/smoke.sh
