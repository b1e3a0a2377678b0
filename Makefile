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

## The main job on the embedded data. Until the pipeline lands: generate and validate
## synthetic target-domain rooms, evaluate the shipped source-domain model on them, and show
## the 360-MLC math on an analytic room.
demo: setup
	$(BIN)/mlc synth .mlc/demo --domain target --rooms 2 --views 4 --height 256
	$(BIN)/mlc validate .mlc/demo
	$(BIN)/mlc evaluate .mlc/demo --split training
	$(BIN)/mlc demo

## The test suite.
test: setup
	$(BIN)/python -m pytest

## Speed benchmarks; they write their tables into BENCHMARKS.md.
bench: setup
	$(BIN)/python benchmarks/pseudo_labels.py --write

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
