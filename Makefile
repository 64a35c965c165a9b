# spmt-rl: two commands. `make train` runs the main experiment; `make test` runs the default test suite.
# (`make install` sets up .venv; both commands run it first when needed.)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed

.PHONY: install test test-slow lint bench train tensorboard clean

install: $(STAMP)

# torch 2.13.0 (the CPU wheel on this machine) goes in first, so no other dependency can pull a CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[dev]'
	touch $(STAMP)

test: install
	$(PY) -m pytest -q

test-slow: install
	$(PY) -m pytest -q -m slow

lint: install
	$(VENV)/bin/ruff check .

bench: install
	$(PY) benchmarks/bench_propagation.py
	$(PY) benchmarks/bench_moments.py

# Experiment 1 of the paper (five targets, Xi = diag(0.1^2, 0, 0, 0)), then 100 test rollouts per
# training target; resumes if interrupted.
RUN ?= runs/cartpole-exp1-seed0
train: install
	$(VENV)/bin/spmt-rl train --preset cartpole-exp1 --run-dir $(RUN)
	$(VENV)/bin/spmt-rl evaluate $(RUN) --rollouts 100
	@echo "checkpoint, TensorBoard logs (per-trial predicted-vs-incurred cost figures): $(RUN)"
	@echo "evaluation: $(RUN)/evaluation.json;  view with: make tensorboard"

tensorboard: install
	$(VENV)/bin/tensorboard --logdir runs

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
