# Two commands for a newcomer on a machine with only python3:
#   make run    creates .venv, installs the project, runs the main job
#   make test   creates .venv, installs the project with dev extras, runs the tests
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# Empty: the embedded default, kept (and changed over the API) in the state directory.
CONFIG ?=

.PHONY: run test test-fast lint bench clean vendor-web docs-screenshots

$(BIN)/atlas-cueing: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

run: $(BIN)/atlas-cueing
	$(BIN)/atlas-cueing run $(if $(CONFIG),--config $(CONFIG))

test: $(BIN)/atlas-cueing
	$(BIN)/python -m pytest -q

# Everything but the tests that start stage processes, on both cores (under a minute).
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
