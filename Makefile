# Two commands for a new user: `make demo` (the main job) and `make test` (the suite).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench models ranker clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sbi-grasp demo --out out/demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# Scripts that read other runs' outputs (a required or positional argument) are listed, not
# run: see their docstrings for the commands.
bench: $(STAMP)
	for f in benchmarks/bench_*.py; do \
	  if grep -q 'nargs="+"\|required=True\|add_argument("[a-z]' $$f; then \
	    echo "$$f: reads other runs' outputs, not run"; \
	  else $(BIN)/python $$f || exit 1; fi; done

# The three shipped models, rebuilt from scratch (hours on 2 cores; see BENCHMARKS.md). Each
# `train` is resumable: rerun `make models` after a kill and it goes on from the last finished
# step. Inputs: VGN's pile/train object set (a named data set, $(VGN)/pile; its `train` split
# leaves out the 38 committed held-out objects, sbi_grasp/assets/splits/pile_heldout.txt) and
# this repository. The two 6-DoF models train in packed and pile scenes alternately (--scenario
# mixed); the 4-DoF top-down model, the paper's model of packed scenes, in packed scenes. The
# 6-DoF run's occupancy network is reused by the other two (the paper trains it once).
VGN ?= ../shared/assets/vgn
MODELS_RUNS ?= runs/models
MODELS_OBJECTS ?= $(VGN)/pile
SHIPPED := sbi_grasp/assets/models
TRAIN_ANY = $(BIN)/sbi-grasp train --preset default --objects $(MODELS_OBJECTS) --workers 2
TRAIN = $(TRAIN_ANY) --scenario mixed
EXPORT = $(BIN)/python -c 'import sys; from inference.models_store import export_run; \
	export_run(sys.argv[1], sys.argv[2], {"trained_with": sys.argv[3]})'

models: $(STAMP)
	$(TRAIN) --rounds 2 --model packed_6dof --run-dir $(MODELS_RUNS)/packed_6dof
	$(EXPORT) $(MODELS_RUNS)/packed_6dof $(SHIPPED)/packed_6dof "make models"
	$(TRAIN) --rounds 1 --model packed_6dof_topdown --run-dir $(MODELS_RUNS)/packed_6dof_topdown \
		--occupancy-from $(MODELS_RUNS)/packed_6dof/occupancy/net.pt
	$(EXPORT) $(MODELS_RUNS)/packed_6dof_topdown $(SHIPPED)/packed_6dof_topdown "make models"
	$(TRAIN_ANY) --scenario packed --rounds 1 --model topdown_4dof \
		--run-dir $(MODELS_RUNS)/topdown_4dof_packed \
		--occupancy-from $(MODELS_RUNS)/packed_6dof/occupancy/net.pt
	$(EXPORT) $(MODELS_RUNS)/topdown_4dof_packed $(SHIPPED)/topdown_4dof "make models"

# The ranking ensemble of packed_6dof's presets (inference/ranker.py, ranker.pt): the candidates
# of the `checked` preset (the MAP's 20 behind the collision check) labelled by the simulator on
# pile/train's training split, packed and pile scenes (about 40 minutes each on one core;
# resumable, one file per round), trained on the first 320 rounds of each and copied beside the
# shipped model; rounds 320-400 are left for benchmarks/bench_ranker.py. Collected behind the
# ranked presets' own stages (`--preset default`, `--preset pile`) it planned worse
# (BENCHMARKS.md, "One planner").
RANKER_RUNS ?= runs/ranker
RANK = $(BIN)/python -m inference.ranker

ranker: $(STAMP)
	$(RANK) collect --objects $(MODELS_OBJECTS) --scenario packed --rounds 0:400 \
		--preset checked --out $(RANKER_RUNS)/data
	$(RANK) collect --objects $(MODELS_OBJECTS) --scenario pile --rounds 0:400 \
		--preset checked --out $(RANKER_RUNS)/data
	$(RANK) train $(RANKER_RUNS)/data --rounds 0:320 --out $(RANKER_RUNS)/ranker.pt
	cp $(RANKER_RUNS)/ranker.pt $(SHIPPED)/packed_6dof/ranker.pt

clean:
	rm -rf $(VENV) out
