# sft3d: `make setup ground` does everything on a fresh machine; `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
KITTI ?= ../shared/data/semkitti-seq00-0to5
DATASET ?= sim
ROOT ?= data/sim
STORE ?= artifacts
JOBS ?= 2

.PHONY: setup test check format pseudolabels baselines ground sim bench clean

setup: $(VENV)/.installed

# Installs from the repo's own files only. torch is not needed until the training stage.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster,rerun]'
	touch $@

test: setup
	$(BIN)/python -m pytest -q

# The static checks CI runs: lint (with a complexity limit), format, types, the import contract.
check: setup
	$(BIN)/ruff check sft3d tests benchmarks
	$(BIN)/ruff format --check sft3d tests benchmarks
	$(BIN)/mypy
	$(BIN)/lint-imports

# Fix what the linter and the formatter can fix by themselves.
format: setup
	$(BIN)/ruff check --fix sft3d tests benchmarks
	$(BIN)/ruff format sft3d tests benchmarks

# The main job: pseudo-labels for the default simulated sequence (written first if missing), or
# `make pseudolabels DATASET=semantickitti ROOT=/path/to/dataset`.
pseudolabels: setup
	@if [ "$(ROOT)" = "data/sim" ] && [ ! -d data/sim/sequences ]; then $(MAKE) --no-print-directory sim; fi
	$(BIN)/sft3d pseudolabels --dataset $(DATASET) --root $(ROOT) --store $(STORE) -j $(JOBS) --out exports/link

# The paper's Table I baselines on the same data, as one table (also artifacts/eval/compare.md).
baselines: setup
	@if [ "$(ROOT)" = "data/sim" ] && [ ! -d data/sim/sequences ]; then $(MAKE) --no-print-directory sim; fi
	$(BIN)/sft3d compare --dataset $(DATASET) --root $(ROOT) --store $(STORE) -j $(JOBS)

# Patchwork++ ground on the shared real scans, and what it found.
ground: setup
	$(BIN)/sft3d run ground --root $(KITTI) --store $(STORE) -j $(JOBS)
	$(BIN)/sft3d inspect ground --root $(KITTI) --store $(STORE)

# A default simulated sequence (git-ignored): 1 sequence of 120 scans.
sim: setup
	$(BIN)/sft3d simulate --out data/sim --n-sequences 1 --scans 120 --seed 0

bench: setup
	$(BIN)/python benchmarks/ground.py --root $(KITTI)
	$(BIN)/python benchmarks/simulate.py
	$(BIN)/python benchmarks/pseudolabels.py
	$(BIN)/python benchmarks/eval.py
	$(BIN)/python benchmarks/synth.py

clean:
	rm -rf $(STORE) exports
