# The two commands of README.md. Each sets up its own environment on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup lock demo test test-fast lint bench clean postgres

# Re-installs only when pyproject.toml or the lock changes. constraints.txt pins every package to
# the version CI tested, so a fresh machine gets the same environment.
$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $@

## Rewrite the lock from the current environment (after changing the dependencies in pyproject.toml).
lock: setup
	{ echo "# The versions CI tested; the set-up installs with these constraints (make lock rewrites them)."; \
	  $(BIN)/pip freeze --exclude-editable | sed 's/^torch==\([0-9.]*\)+cpu$$/torch==\1/'; } > constraints.txt

setup: $(VENV)/.installed

## The main job on the embedded data: synthetic target-domain rooms (unlabelled in use) and
## labelled test rooms; the shipped model evaluated before, adapted by the Prefect flow `adapt`
## (three learning rates taking turns, the epoch and rate picked by the label-free selection
## score, registered in the MLflow store under .mlc/demo/work), and the champion evaluated after.
## It ends with the champion's layouts of the sixteen rooms and their floor plan (GeoJSON, SVG and glTF).
DEMO := .mlc/demo
demo: setup
	$(BIN)/mlc synth $(DEMO)/data --domain target --rooms 16 --views 6 --height 256 --split training --seed 0 --building
	$(BIN)/mlc synth $(DEMO)/data --domain target --rooms 4 --views 4 --height 256 --split testing --seed 100 --building
	$(BIN)/mlc evaluate $(DEMO)/data --split testing
	$(BIN)/mlc adapt $(DEMO)/data --epochs 4 --lr 5e-5 --lr 1e-4 --lr 3e-4 --workdir $(DEMO)/work
	$(BIN)/mlc evaluate $(DEMO)/data --split testing --checkpoint models:/room-layout@champion --workdir $(DEMO)/work
	$(BIN)/mlc predict $(DEMO)/data --split training --checkpoint models:/room-layout@champion --workdir $(DEMO)/work --out $(DEMO)/plan
	@echo "The floor plan of the adapted rooms: $(DEMO)/plan/floor_plan.svg (and .geojson); in 3D: $(DEMO)/plan/building.glb; layouts: $(DEMO)/plan/layouts/"

## The test suite, the stack on PostgreSQL included (tests marked postgres; the server from Debian's
## packages, installed if missing); the ten slowest tests are listed at the end. Two test files at a
## time (pytest-xdist; a file's module fixtures, such as a running stack, stay in one process): every
## test process runs torch on one thread (tests/conftest.py), so one file at a time left a core idle.
## Measured on a 2-core AMD EPYC (2026-12-25), the tests not marked postgres: 25:00 one at a time, 16:48 two at a time.
test: setup postgres lint
	$(BIN)/python -m pytest -n 2 --dist loadfile --durations=10

## The style: ruff's checks and its formatting (configured in pyproject.toml, lines up to 120).
lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

## PostgreSQL from the Debian packages, for the stack on Postgres (infra/stack.sh, MLC_STACK_DB=postgres).
postgres:
	@ls /usr/lib/postgresql/*/bin/postgres >/dev/null 2>&1 || { \
	  [ "$$(id -u)" = 0 ] || { echo "PostgreSQL is not installed: run sudo apt-get install postgresql" >&2; exit 1; }; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; }

## The fast lane for iteration: every test not marked slow (flows, servers, training runs, benchmarks).
## CI runs everything (make test).
test-fast: setup
	$(BIN)/python -m pytest -m "not slow" -n 2 --dist loadfile --durations=5

## Speed benchmarks; they write their sections into docs/experiments/.
bench: setup
	$(BIN)/python -m benchmarks.pseudo_labels --write

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
