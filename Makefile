# The two commands of README.md. Each sets up its own environment on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench clean

# Re-installs only when pyproject.toml changes.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

## The main job on the embedded data: synthetic target-domain rooms (unlabelled in use) and
## labelled test rooms; the shipped model evaluated before, adapted by the Prefect flow `adapt`
## (registered in the MLflow store under .mlc/demo/work), and the champion evaluated after.
DEMO := .mlc/demo
demo: setup
	$(BIN)/mlc synth $(DEMO)/data --domain target --rooms 6 --views 6 --height 256 --split training --seed 0
	$(BIN)/mlc synth $(DEMO)/data --domain target --rooms 4 --views 4 --height 256 --split testing --seed 100
	$(BIN)/mlc evaluate $(DEMO)/data --split testing
	$(BIN)/mlc adapt $(DEMO)/data --epochs 4 --workdir $(DEMO)/work
	$(BIN)/mlc evaluate $(DEMO)/data --split testing --checkpoint models:/room-layout@champion --workdir $(DEMO)/work

## The test suite.
test: setup
	$(BIN)/python -m pytest

## Speed benchmarks; they write their tables into BENCHMARKS.md.
bench: setup
	$(BIN)/python benchmarks/pseudo_labels.py --write

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
