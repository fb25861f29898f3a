# Two commands for a fresh machine: `make demo` (set up + main job) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1
export RERUN_DISABLE_ANALYTICS := 1

.PHONY: setup demo test test-slow data figures bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q torch==2.13.0
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP) data

data: $(STAMP)
	$(VENV)/bin/gatelord generate --task rrc --dataset time --out data/rrc-time
	$(VENV)/bin/gatelord generate --task rrc --dataset random --out data/rrc-random
	$(VENV)/bin/gatelord generate --task shepherd --out data/shepherd

test: $(STAMP)
	$(VENV)/bin/pytest

test-slow: $(STAMP)
	$(VENV)/bin/pytest -m slow

figures: $(STAMP)
	$(PY) docs/render_envs.py

bench: $(STAMP)
	$(PY) benchmarks/bench_generate.py

clean:
	rm -rf $(VENV) data runs results
