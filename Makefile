# Two commands for a fresh machine: `make demo` (set up + main job) and `make test`.
# Set-up and the pins' reasons: docs/installation.md.
PYTHON ?= python3
# extra pip arguments for torch (docs/installation.md), e.g.
# TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
TORCH_PIP_ARGS ?=
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1
export RERUN_DISABLE_ANALYTICS := 1

MODELS := gatelord gru lstm elman
CHECKPOINTS := $(foreach t,rrc shepherd,$(foreach m,$(MODELS),checkpoints/$(t)-$(m).pt))
SEEDS := 0 1 2
EPISODES ?= 10
# test processes of `make test` (pytest-xdist); 2 is what CI has
TEST_WORKERS ?= 2
GATELORD := $(VENV)/bin/gatelord

.PHONY: setup demo test test-slow data figures bench clean checkpoints reproduce-planning \
	evaluate-checkpoints seeds paper-checkpoint gap plan-shepherd-checkpoints fetch-data \
	fetch-policy fetch-planning fetch-checkpoints billiard-data billiard-checkpoint \
	billiard-sweeps rrc-sweeps sweep-planning-shepherd archive-planning-cells rl-policies \
	rl-doorkey-5x5 rrc-ensembles sweep-minigrid archive-minigrid-cells

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q torch==2.13.0 $(TORCH_PIP_ARGS)
	$(VENV)/bin/pip install -q -e '.[dev,scale,fast,video,bench]'
	$(PY) -c "from world_models import fused_steps; print('fast-path loops:', fused_steps.backend())"
	touch $(STAMP)

# Main job: plan 20 Shepherd episodes with the bundled GateL0RD checkpoint, log them to Rerun.
demo: $(STAMP)
	$(GATELORD) plan --task shepherd --model checkpoints/shepherd-gatelord.pt --episodes 20 \
		--json results/demo/shepherd-gatelord.json --rerun results/demo/shepherd-gatelord.rrd

data: data/rrc-time/meta.json data/rrc-random/meta.json data/shepherd/meta.json \
	data/shepherd-colored/meta.json

# Fetch Pick&Place (docs/datasets.md): the three full-size sets from the bundled data
# policy, sharded and resumable (rerun after Ctrl-C), on a local Ray with $(FETCH_WORKERS) workers.
FETCH_WORKERS ?= 2
fetch-data: data/fetch-diverse/meta.json data/fetch-grasp/meta.json data/fetch-grasp-later/meta.json

data/fetch-%/meta.json: | $(STAMP)
	$(GATELORD) generate --task fetch --dataset $* --workers $(FETCH_WORKERS) --out data/fetch-$*

# The distilled data policy: guided-iCEM expert episodes + behaviour cloning + DAgger
# (docs/fetch.md). Bundled as checkpoints/fetch-policy.pt.
fetch-policy: | $(STAMP)
	$(GATELORD) fetch-policy --out checkpoints/fetch-policy.pt --seed 0

# The ground-truth planner on 20 unseen episodes at iCEM's Fetch budget (40 x 3, horizon 30).
fetch-planning: | $(STAMP)
	$(GATELORD) plan --task fetch --model oracle --episodes 20 --seed 100 \
		--json results/fetch/oracle-s100.json

# Billiard Ball (docs/billiard.md): the B.2 dataset, the bundled GateL0RD (the seed-0
# base cell of sweeps/billiard.toml; the sweep skips finished cells) and the experiments' sweeps.
billiard-data: data/billiard/meta.json

data/billiard/meta.json: | $(STAMP)
	$(GATELORD) generate --task billiard --out data/billiard

billiard-checkpoint: checkpoints/billiard-gatelord.pt

checkpoints/billiard-gatelord.pt: | data/billiard/meta.json
	$(GATELORD) sweep --config sweeps/billiard.toml --models gatelord --variants base --seeds 0
	cp runs/sweeps/billiard/billiard-gatelord-base-s0/model.pt $@

BILLIARD_SEEDS ?= 0-2
# C.1 and C.3 reuse the `base` cells of sweeps/billiard.toml, C.2 its `lambda1e-2` GateL0RD
# cells (`--reuse`: finished cells with the same settings hash are copied, then skipped); every
# ablation runs when another fails (C.1's Heaviside runs can diverge) and the rule fails at the
# end if any did.
billiard-sweeps: | data/billiard/meta.json
	$(GATELORD) sweep --config sweeps/billiard.toml --seeds $(BILLIARD_SEEDS)
	status=0; \
	$(GATELORD) sweep --config sweeps/c1-gate-type.toml --seeds $(BILLIARD_SEEDS) \
		--reuse runs/sweeps/billiard || status=1; \
	$(GATELORD) sweep --config sweeps/c2-gate-noise.toml --seeds $(BILLIARD_SEEDS) \
		--reuse runs/sweeps/billiard || status=1; \
	$(GATELORD) sweep --config sweeps/c3-no-init.toml --seeds $(BILLIARD_SEEDS) \
		--reuse runs/sweeps/billiard || status=1; \
	exit $$status

RRC_SEEDS ?= 0-2
# The RRC presets (docs/results-rrc.md): Tables 2-3, C.4, C.5, D.3, D.4, D.6 and planning.
# `--reuse DIR` copies DIR's finished cells with the same settings hashes before a sweep runs, so
# they are skipped: C.5 and D.3 reuse the GateL0RD cells of Tables 2-3, D.6 all Tables 2-3 cells,
# D.4 the `base` cells of C.4, planning's RRC `base` cells the trainings of Tables 2-3 (only their
# plan stage runs). Every preset runs when another fails and the rule fails at the end if any did.
# Then D.3 against Tables 2-3 (scripts/compare_sweeps.py), the planning tables per task
# (runs/sweeps/planning/tables/rrc, .../shepherd) and the docs tables (scripts/sync_tables.py).
# What the cells cost: the cost tables in docs/results-rrc.md and docs/results-shepherd.md.
rrc-sweeps: | data/rrc-time/meta.json data/rrc-random/meta.json data/shepherd/meta.json \
		data/shepherd-colored/meta.json
	status=0; \
	$(GATELORD) sweep --config sweeps/tables23.toml --seeds $(RRC_SEEDS) || status=1; \
	$(GATELORD) sweep --config sweeps/c4-output-gate.toml --seeds $(RRC_SEEDS) || status=1; \
	for s in c5-penalty d3 d6 planning; do \
		$(GATELORD) sweep --config sweeps/$$s.toml --seeds $(RRC_SEEDS) \
			--reuse runs/sweeps/tables23 || status=1; done; \
	$(GATELORD) sweep --config sweeps/d4.toml --seeds $(RRC_SEEDS) \
		--reuse runs/sweeps/c4-output-gate || status=1; \
	for t in rrc shepherd; do $(GATELORD) -q table runs/sweeps/planning --tasks $$t \
		--out runs/sweeps/planning/tables/$$t > /dev/null || status=1; done; \
	$(PY) scripts/compare_sweeps.py runs/sweeps/tables23 runs/sweeps/d3 \
		--out runs/sweeps/d3/tables/vs-tables23.md || status=1; \
	$(PY) scripts/sync_tables.py; exit $$status

# RRC: single models against ensembles of 3 from disjoint training seeds (docs/results-rrc.md,
# "Ensembles of the preset's GateL0RD recipe"): the planning preset's `base` GateL0RD cells (the Tables
# 2-3 recipe, 3000 epochs) for seeds 0-8 on Ray (about 30 min each, two at a time), then each
# cell alone and the ensembles {0,1,2}, {3,4,5}, {6,7,8} (each aggregation) on the same 100
# fresh episodes, plan seed 600.
RRC_ENS := results/rrc-ens
RRC_CELL = runs/sweeps/planning/rrc-gatelord-base-s$(1)/model.pt
RRC_PLAN := $(GATELORD) -q plan --task rrc --episodes 100 --seed 600
# The bundled RRC ensemble: repetition 0 of that study (seeds 0-2; docs/results-rrc.md).
checkpoints/rrc-gatelord-ens3.pt: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) ensemble --out $@ --sweep runs/sweeps/planning --train --config sweeps/planning.toml \
		--tasks rrc --models gatelord --variants base --seeds 0-2 --set plan_episodes=0 \
		--backend ray --workers 2 --no-tables

rrc-ensembles: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) ensemble --out $(RRC_ENS)/gatelord-base-s0-8.pt --sweep runs/sweeps/planning \
		--train --config sweeps/planning.toml --tasks rrc --models gatelord --variants base \
		--seeds 0-8 --set plan_episodes=0 --backend ray --workers 2 --no-tables
	for s in 0 1 2 3 4 5 6 7 8; do [ -f $(RRC_ENS)/gatelord-s$$s.json ] || $(RRC_PLAN) \
		--model $(call RRC_CELL,$$s) --label gatelord-single \
		--json $(RRC_ENS)/gatelord-s$$s.json || exit 1; done
	for r in 0 1 2; do a=$$((3 * r)); \
		$(GATELORD) ensemble --out $(RRC_ENS)/gatelord-ens3-r$$r.pt $(call RRC_CELL,$$a) \
			$(call RRC_CELL,$$((a + 1))) $(call RRC_CELL,$$((a + 2))) || exit 1; \
		for c in mean pessimistic fixed; do [ -f $(RRC_ENS)/gatelord-ens3-$$c-r$$r.json ] || \
			$(RRC_PLAN) --model $(RRC_ENS)/gatelord-ens3-r$$r.pt --ensemble-cost $$c \
			--json $(RRC_ENS)/gatelord-ens3-$$c-r$$r.json || exit 1; done; done
	$(GATELORD) table $(RRC_ENS)/gatelord-*.json --reference gatelord-single --out $(RRC_ENS)/table

data/rrc-time/meta.json: | $(STAMP)
	$(GATELORD) generate --task rrc --dataset time --out data/rrc-time
data/rrc-random/meta.json: | $(STAMP)
	$(GATELORD) generate --task rrc --dataset random --out data/rrc-random
data/shepherd/meta.json: | $(STAMP)
	$(GATELORD) generate --task shepherd --out data/shepherd
# The released generator plus iCEM-like colored-noise actions in half of the sequences
# (docs/datasets.md): the data the bundled Shepherd checkpoints are trained on.
data/shepherd-colored/meta.json: | $(STAMP)
	$(GATELORD) generate --task shepherd --action-beta 3 --out data/shepherd-colored

# The bundled checkpoints: short schedule, seed 0 (run with `make -j2 checkpoints`).
checkpoints: $(CHECKPOINTS)

checkpoints/rrc-%.pt: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) train --task rrc --model $* --data data/rrc-time --gen-data data/rrc-random \
		--seed 0 --out runs/rrc-$*-s0/model.pt
	cp runs/rrc-$*-s0/model.pt $@

# GateL0RD trained with the paper's RRC schedule (5000 epochs; docs/results.md), bundled as
# checkpoints/rrc-gatelord-paper.pt.
paper-checkpoint: checkpoints/rrc-gatelord-paper.pt

checkpoints/rrc-%-paper.pt: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) train --task rrc --model $* --data data/rrc-time --gen-data data/rrc-random \
		--seed 0 --schedule paper --out runs/rrc-$*-paper-s0/model.pt
	cp runs/rrc-$*-paper-s0/model.pt $@

# Shepherd: the `plan` schedule (2500 epochs, p at p_min from epoch 400; docs/results-shepherd.md)
# on data/shepherd-colored, snapshots for the planning curve (the run behind the bundled
# GateL0RD was made in legs - 1000 epochs, then `--resume --epochs` 2000 and 3000, which continue
# it exactly; its 2500-epoch snapshot has the weights this rule makes on a machine of the same
# CPU type - on another one the last bits differ and the run grows apart).
checkpoints/shepherd-%.pt: | data/shepherd-colored/meta.json
	$(GATELORD) train --task shepherd --model $* --data data/shepherd-colored --seed 0 \
		--schedule plan --snapshots 80,300,600,1000,1500,2000 \
		--out runs/shepherd-$*-colored-plan-s0/model.pt
	cp runs/shepherd-$*-colored-plan-s0/model.pt $@

# Fetch world models (docs/world-models.md): the seed-0 cells of the D.7 sweep (grasp set, short
# schedule: 1000 epochs) and of the D.8 sweep (diverse set, 3 layers, 300 epochs; GateL0RD and
# GRU, the models that plan Fetch). The sweeps are resumable and skip finished cells, so with the
# sweeps already run this only copies.
FETCH_CHECKPOINTS := $(foreach m,$(MODELS),checkpoints/fetch-$(m).pt) \
	checkpoints/fetch-diverse-gatelord.pt checkpoints/fetch-diverse-gru.pt
fetch-checkpoints: $(FETCH_CHECKPOINTS)

checkpoints/fetch-diverse-%.pt: | data/fetch-diverse/meta.json
	$(GATELORD) sweep --config sweeps/fetch-d8.toml --models $* --variants base --seeds 0
	cp runs/sweeps/fetch-d8/fetch-$*-base-s0/model.pt $@

checkpoints/fetch-%.pt: | data/fetch-grasp/meta.json data/fetch-grasp-later/meta.json
	$(GATELORD) sweep --config sweeps/fetch-d7.toml --models $* --seeds 0
	cp runs/sweeps/fetch-d7/fetch-$*-base-s0/model.pt $@

# Score every bundled checkpoint (supplement Tables 2 and 3) and print the Markdown table.
evaluate-checkpoints: $(STAMP) data
	mkdir -p results/eval
	for m in $(MODELS); do \
		$(GATELORD) -q evaluate --model checkpoints/rrc-$$m.pt --data data/rrc-time \
			--gen-data data/rrc-random --json results/eval/rrc-$$m.json --plots results/eval/rrc-$$m; \
		$(GATELORD) -q evaluate --model checkpoints/shepherd-$$m.pt --data data/shepherd \
			--json results/eval/shepherd-$$m.json --plots results/eval/shepherd-$$m; \
	done
	$(PY) scripts/eval_table.py results/eval/rrc-*.json results/eval/shepherd-*.json

# RRC, short schedule, seeds $(SEEDS) for every model (run with `make -j2 seeds`; seed 0 is the
# bundled checkpoint's run): evaluate each and print mean ± std over seeds (docs/results.md).
SEED_RUNS := $(foreach m,$(MODELS),$(foreach s,$(SEEDS),results/eval/seeds/rrc-$(m)-s$(s).json))
seeds: $(SEED_RUNS)
	$(PY) scripts/seed_table.py $(SEED_RUNS)

results/eval/seeds/rrc-%.json: runs/rrc-%/model.pt
	$(GATELORD) -q evaluate --model $< --data data/rrc-time --gen-data data/rrc-random --json $@

runs/rrc-%/model.pt: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) train --task rrc --model $(word 1,$(subst -s, ,$*)) --data data/rrc-time \
		--gen-data data/rrc-random --seed $(word 2,$(subst -s, ,$*)) --out $@

# The generalisation gap (docs/results.md): GateL0RD and GRU with `--schedule gap` (the paper's
# settings, cut at 3000 epochs), then D_random MSE against epochs (run with `make -j2 gap`).
gap: runs/rrc-gatelord-gap-s0/model.pt runs/rrc-gru-gap-s0/model.pt
	$(PY) scripts/plot_gap.py results/gap.png --x epoch gatelord=runs/rrc-gatelord-gap-s0 \
		gru=runs/rrc-gru-gap-s0

runs/rrc-%-gap-s0/model.pt: | data/rrc-time/meta.json data/rrc-random/meta.json
	$(GATELORD) train --task rrc --model $* --data data/rrc-time --gen-data data/rrc-random \
		--seed 0 --schedule gap --out $@

# Plan with every bundled checkpoint, the oracle and random actions on both tasks (3 seeds
# x $(EPISODES) episodes each; RRC also with the paper-schedule GateL0RD) and write
# results/planning/table.{md,csv,png}.
reproduce-planning: $(STAMP)
	mkdir -p results/planning
	for task in rrc shepherd; do for seed in $(SEEDS); do \
		for model in oracle random $(foreach m,$(MODELS),checkpoints/$$task-$(m).pt); do \
			name=$$(basename $$model .pt); \
			$(GATELORD) -q plan --task $$task --model $$model --episodes $(EPISODES) --seed $$seed \
				--json results/planning/$$task-$${name#$$task-}-s$$seed.json || exit 1; \
		done; done; done
	for seed in $(SEEDS); do \
		$(GATELORD) -q plan --task rrc --model checkpoints/rrc-gatelord-paper.pt \
			--label gatelord-paper --episodes $(EPISODES) --seed $$seed \
			--json results/planning/rrc-gatelord-paper-s$$seed.json || exit 1; \
	done
	$(GATELORD) table results/planning/*-s*.json --out results/planning/table --plot

# Plan with each bundled Shepherd checkpoint over 100 unseen episodes (plan seed 100: env seeds
# 100000-100099) and the table with two-sided Fisher p-values against GateL0RD.
SHEPHERD_PLAN_MODELS ?= gatelord gru lstm elman
plan-shepherd-checkpoints: $(STAMP)
	mkdir -p results/shepherd-planning
	for m in $(SHEPHERD_PLAN_MODELS); do \
		$(GATELORD) -q plan --task shepherd --model checkpoints/shepherd-$$m.pt --episodes 100 \
			--seed 100 --json results/shepherd-planning/$$m-s100.json || exit 1; \
	done
	$(GATELORD) table results/shepherd-planning/*-s100.json --reference gatelord \
		--out results/shepherd-planning/table --plot

# The planning preset's Shepherd cells: their trainings outlast a session on a machine that may
# start bare, so the finished cells are kept in git (archive/sweeps/planning, README there).
# `make sweep-planning-shepherd` runs the preset's Shepherd cells reusing the archived ones (all
# 12 are finished: it only writes the tables), saves the finished cells back to the archive and
# writes the Shepherd tables; `make archive-planning-cells` saves them by hand.
CELLS := archive/sweeps/planning
# copy the finished Shepherd cells of runs/sweeps/planning (with their logs) and the sweep record
# into $(CELLS); one shell line, so that `make -n` only prints it
SAVE_CELLS := mkdir -p $(CELLS)/logs && \
	for d in runs/sweeps/planning/shepherd-*/; do [ -f $$d/cell.json ] || continue; \
		n=$$(basename $$d); rm -rf $(CELLS)/$$n && cp -r $$d $(CELLS)/$$n && \
		cp runs/sweeps/planning/logs/$$n.log $(CELLS)/logs/ || exit 1; done && \
	cp runs/sweeps/planning/sweep.json $(CELLS)/
sweep-planning-shepherd: | data/shepherd/meta.json data/shepherd-colored/meta.json
	status=0; $(GATELORD) sweep --config sweeps/planning.toml --variants plan \
		--reuse $(CELLS) || status=1; \
	( $(SAVE_CELLS) ) || status=1; \
	$(GATELORD) -q table runs/sweeps/planning --tasks shepherd \
		--out runs/sweeps/planning/tables/shepherd > /dev/null || status=1; \
	$(PY) scripts/sync_tables.py; exit $$status

archive-planning-cells:
	$(SAVE_CELLS)

test: $(STAMP)
	$(VENV)/bin/pytest -n $(TEST_WORKERS)

test-slow: $(STAMP)
	$(VENV)/bin/pytest -m slow -n $(TEST_WORKERS)

figures: $(STAMP)
	$(PY) scripts/render_envs.py

# Every benchmark in benchmarks/ with its default arguments, one after another on one thread
# (BENCHMARKS.md has what each measures and the numbers; some take several minutes).
BENCHMARKS := $(sort $(wildcard benchmarks/bench_*.py))
bench: $(STAMP)
	for b in $(BENCHMARKS); do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) data runs results

# MiniGrid (docs/rl.md): the bundled DoorKey-8x8 policies, the seed-0 cells of the MiniGrid
# preset's eps1e-8 variant (Adam eps 1e-8: the supplement's 1e-4 did not learn DoorKey-8x8 in 1M
# frames here; 4M frames; the same weights as `gatelord rl train --env MiniGrid-DoorKey-8x8-v0
# --cell CELL --frames 4000000 --seed 0 --adam-eps 1e-8`).
rl-policies: checkpoints/rl/doorkey-8x8-gatelord.pt checkpoints/rl/doorkey-8x8-lstm.pt

checkpoints/rl/doorkey-8x8-%.pt: | $(STAMP)
	$(GATELORD) sweep --config sweeps/minigrid.toml --envs MiniGrid-DoorKey-8x8-v0 --variants eps1e-8 \
		--models $* --seeds 0 --backend local --no-tables
	mkdir -p checkpoints/rl && cp runs/sweeps/minigrid/MiniGrid-DoorKey-8x8-v0-$*-eps1e-8-s0/policy.pt $@

# The MiniGrid preset's cells outlast a session on a machine that may start bare, so they are
# kept in git (archive/sweeps/minigrid, README there): the finished cells' results (cell.json,
# eval.json, the log gzipped; no policy) and the cells in flight as they resume (their last
# checkpoint). `make sweep-minigrid MINIGRID='...'` restores the kept cells in flight, runs the
# sweep over the cells MINIGRID names (sweep options) and keeps the cells again; after stopping
# it with Ctrl-C, run `make archive-minigrid-cells`. `gatelord table archive/sweeps/minigrid`
# reads the kept cells.
RL_CELLS := archive/sweeps/minigrid
sweep-minigrid: | $(STAMP)
	@[ -n "$(MINIGRID)" ] || { echo "name the cells, e.g. make sweep-minigrid MINIGRID='--envs MiniGrid-DoorKey-8x8-v0 --variants eps1e-8 --seeds 5-6' (cells finished in $(RL_CELLS) are trained again: leave them out)"; exit 2; }
	$(PY) scripts/keep_minigrid_cells.py --restore
	status=0; $(GATELORD) sweep --config sweeps/minigrid.toml $(MINIGRID) || status=1; \
	$(PY) scripts/keep_minigrid_cells.py || status=1; exit $$status

archive-minigrid-cells: | $(STAMP)
	$(PY) scripts/keep_minigrid_cells.py

# DoorKey-5x5, 5 seeds per cell through the MiniGrid sweep preset (docs/rl.md, 0.4 core-hours).
rl-doorkey-5x5: | $(STAMP)
	$(GATELORD) sweep --config sweeps/minigrid.toml --envs MiniGrid-DoorKey-5x5-v0 --seeds 0-4 \
		--set frames=200000 --out runs/sweeps/minigrid-dk5
