# sft3d: `make setup pseudolabels` does everything on a fresh machine; `make check test` runs the checks and the tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
KITTI ?= ../shared/data/semkitti-seq00-0to5
DATASET ?= sim
# the simulated data of each layout, written on first use (`make sim`, `sim-nuscenes`, `sim-pandaset`)
SIM_ROOT_sim := data/sim
SIM_ROOT_nuscenes := data/sim_nuscenes
SIM_ROOT_pandaset := data/sim_pandaset
ROOT ?= $(or $(SIM_ROOT_$(DATASET)),data/sim)
# exports of one dataset per folder (sft3d refuses to mix them)
EXPORT ?= $(if $(filter sim,$(DATASET)),exports/link,exports/link-$(DATASET))
STORE ?= artifacts
JOBS ?= 2

.PHONY: setup test check format docs pseudolabels baselines ground sim sim-dev sim-kitti00 sim-nuscenes sim-pandaset sim-test train test-scores paper-tables bench clean

setup: $(VENV)/.installed $(VENV)/.kernels

# Installs from the repo's own files only; the train extra pins torch==2.13.0 (a CPU wheel here).
# The nuScenes devkit (extra `nuscenes`, for the test that checks sft3d's nuScenes reader against it)
# pins numpy<2: installed without its dependencies so that numpy stays what the rest resolved (its
# import-time dependencies come with the dev extra).
NUSCENES_DEVKIT := $(shell sed -n 's/^nuscenes = \["\(nuscenes-devkit[^"]*\)"\]/\1/p' pyproject.toml)
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster,rerun,train,pandaset]'
	$(BIN)/python -m pip install --quiet --no-deps '$(NUSCENES_DEVKIT)'
	touch $@

# The C++ CPU kernels (sft3d/train/csrc: sparse conv, decoder and loss reductions), compiled for this
# machine into the venv (~1 min), again whenever their source changes (a process only loads the build
# of its own source). Without a compiler setup still succeeds and training runs the pure-PyTorch code
# (`sft3d train` says so).
$(VENV)/.kernels: $(VENV)/.installed sft3d/train/csrc/cpu_kernels.cpp sft3d/train/cpu_kernels.py
	$(BIN)/python -m sft3d.train.cpu_kernels build --optional
	touch $@

.PHONY: kernels
kernels: $(VENV)/.kernels

test: setup
	$(BIN)/python -m pytest -q

# The static checks CI runs: lint (with a complexity limit), format, types, the import contract.
check: setup
	$(BIN)/ruff check sft3d tests benchmarks
	$(BIN)/ruff format --check sft3d tests benchmarks
	$(BIN)/mypy
	@out=$$($(BIN)/lint-imports --no-logo 2>&1) || { echo "$$out"; exit 1; }; echo "import contracts: all kept"

# Fix what the linter and the formatter can fix by themselves.
format: setup
	$(BIN)/ruff check --fix sft3d tests benchmarks
	$(BIN)/ruff format sft3d tests benchmarks

# The parameter reference, docs/guide/parameters.md, generated from the code, and the measurement
# record's index, docs/results/README.md, generated from the records' Parquet metadata and headers
# (tests/test_docs.py checks that the committed files are what the code generates now).
docs: setup
	$(BIN)/sft3d config --markdown > docs/guide/parameters.md.tmp && mv docs/guide/parameters.md.tmp docs/guide/parameters.md
	$(BIN)/python -m sft3d.report.results_index docs/results > $(VENV)/results-index.md.tmp && mv $(VENV)/results-index.md.tmp docs/results/README.md

# The main job: pseudo-labels for the simulated training split (3 × 120 scans, written first if missing), or
# `make pseudolabels DATASET=semantickitti ROOT=/path/to/dataset` (nuscenes, pandaset: the same;
# without ROOT, their simulated layouts, written first if missing).
pseudolabels: setup simulated-root
	$(BIN)/sft3d pseudolabels --dataset $(DATASET) --root $(ROOT) --store $(STORE) -j $(JOBS) --out $(EXPORT)

# The paper's Table I baselines on the same data, as one table (also artifacts/eval/compare.md).
baselines: setup simulated-root
	$(BIN)/sft3d compare --dataset $(DATASET) --root $(ROOT) --store $(STORE) -j $(JOBS)

# ROOT is a simulated layout's default folder and not there yet: write it.
.PHONY: simulated-root
simulated-root:
	@if [ "$(ROOT)" = "data/sim" ] && [ ! -d data/sim/sequences ]; then $(MAKE) --no-print-directory sim; fi
	@if [ "$(ROOT)" = "data/sim_nuscenes" ]; then $(MAKE) --no-print-directory sim-nuscenes; fi
	@if [ "$(ROOT)" = "data/sim_pandaset" ]; then $(MAKE) --no-print-directory sim-pandaset; fi

# Patchwork++ ground on the shared real scans, and what it found.
ground: setup
	$(BIN)/sft3d run ground --root $(KITTI) --store $(STORE) -j $(JOBS)
	$(BIN)/sft3d inspect ground --root $(KITTI) --store $(STORE)

# The declared simulated splits (sft3d/sim/splits.py; git-ignored, each written once): training
# data/sim (seed 0, 3 × 120 scans), development data/sim_dev (seed 100: every choice is made there),
# test data/sim_test (seed 200, 3 × 120 scans: only finished recipes are scored there).
sim: setup
	$(BIN)/sft3d simulate --split training

sim-dev: setup
	$(BIN)/sft3d simulate --split development

sim-test: setup
	$(BIN)/sft3d simulate --split test

# SemanticKITTI 00's length along its trajectory (4,541 scans, ≈ 9 GB, ≈ 25 min): what benchmarks/scale.py measures
sim-kitti00: setup
	$(BIN)/sft3d simulate --split kitti00

# The other two layouts (git-ignored), once: a nuScenes v1.0-mini of 2 scenes × 200 sweeps (20 Hz,
# 10 s each, as nuScenes' scenes are 20 s), a PandaSet folder of 2 sequences × 80 frames (10 Hz, 8 s, as PandaSet's).
sim-nuscenes: setup
	@if [ ! -d data/sim_nuscenes/v1.0-mini ]; then $(BIN)/sft3d simulate --out data/sim_nuscenes --format nuscenes --n-sequences 2 --scans 200 --seed 0; fi

sim-pandaset: setup
	@if [ ! -d data/sim_pandaset/000 ]; then $(BIN)/sft3d simulate --out data/sim_pandaset --format pandaset --n-sequences 2 --scans 80 --seed 0; fi

# The online model on the training split: pseudo-labels → synth → pretrain → train (tiny) → export,
# then on the development sequence its pseudo-labels and the model's online labels, scored side by side
# (the ratio model / pseudo-labels). Times: docs/results/notes/train_tiny.md.
# Plain `sft3d train --preset tiny`: the default recipe (scene-mode synthetic sequences, chosen on the
# development sequence with 3 seeds: docs/results/dev/synth_mode/synth_mode.md).
train: setup sim sim-dev
	$(BIN)/sft3d train --dataset sim --root data/sim --store $(STORE) -j $(JOBS) --preset tiny
	$(BIN)/sft3d export train --dataset sim --root data/sim --store $(STORE) --out models/tiny --force
	$(BIN)/sft3d pseudolabels --dataset sim --root data/sim_dev --store $(STORE) -j $(JOBS) --out exports/link_dev
	$(MAKE) --no-print-directory scores SCORE_ROOT=data/sim_dev

# models/tiny on SCORE_ROOT beside the pseudo-labels there: with the paper's id rule (a query keeps its
# id), with the default (segments linked scan to scan), and its segments with perfect association.
# The default rule runs last, so `sft3d eval --pred-stage infer` and `export infer` act on it.
SCORE_ROOT ?= data/sim_dev
PAPER_IDS := --set infer.model=models/tiny --set infer.ids=query
.PHONY: scores
scores: setup
	$(BIN)/sft3d infer --dataset sim --root $(SCORE_ROOT) --store $(STORE) $(PAPER_IDS)
	$(BIN)/sft3d eval --dataset sim --root $(SCORE_ROOT) --store $(STORE) --pred-stage infer $(PAPER_IDS) --against link
	$(BIN)/sft3d infer --dataset sim --root $(SCORE_ROOT) --store $(STORE) --model models/tiny
	$(BIN)/sft3d eval --dataset sim --root $(SCORE_ROOT) --store $(STORE) --pred-stage infer --against link
	$(BIN)/sft3d eval --dataset sim --root $(SCORE_ROOT) --store $(STORE) --pred-stage infer --oracle-ids

# The finished model (models/tiny) on the test sequences, beside its pseudo-labels there: for reporting
# a recipe, never for choosing one (choices are scored on the development sequence, `make train`).
test-scores: setup sim-test
	$(BIN)/sft3d pseudolabels --dataset sim --root data/sim_test --store $(STORE) -j $(JOBS) --out exports/link_test
	$(MAKE) --no-print-directory scores SCORE_ROOT=data/sim_test

# The paper's tables (main, components, n_synthetic, fts, dwl, copy_paste, efficiency) and recipe at the tiny
# scale: every variant × seed trained on data/sim, scored on data/sim_test (and the real scans), in the
# store (a rerun resumes). Every run trains make train's steps (train.steps, 300 + 700); BUDGET=MINUTES
# instead sets the steps from a time budget and the store's recorded step times (docs/guide/experiments.md). SEEDS: Tables I, IV and the
# recipe (V–VIII fix 2). `make paper-tables DRY=1` only shows the plan. Tables: docs/results/paper/<experiment>/<experiment>.{md,parquet,…}.
BUDGET ?=
SEEDS ?= 3
paper-tables: setup sim sim-test
	$(BIN)/sft3d experiment all $(if $(BUDGET),--budget $(BUDGET)) --seeds $(SEEDS) --train-root data/sim --test-root data/sim_test \
		--real-root $(KITTI) --store $(STORE) -j $(JOBS) --out docs/results $(if $(DRY),--dry-run) \
		--note "simulated with sft3d simulate --split: data/sim seed 0 (training, 3 × 120 scans), data/sim_test seed 200 (test, 3 × 120 scans)"

bench: setup
	$(BIN)/python benchmarks/ground.py --root $(KITTI)
	$(BIN)/python benchmarks/simulate.py
	$(BIN)/python benchmarks/pseudolabels.py
	$(BIN)/python benchmarks/eval.py
	$(BIN)/python benchmarks/synth.py
	$(BIN)/python benchmarks/train.py

clean:
	rm -rf $(STORE) exports
