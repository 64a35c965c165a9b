# spmt-rl: two commands. `make train` runs the main experiment; `make test` runs the default test suite.
# (`make install` sets up .venv; both commands run it first when needed.)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed

.PHONY: install test test-slow lint bench train experiments report tensorboard clean

install: $(STAMP)

# torch 2.13.0 (the CPU wheel on this machine) goes in first, so no other dependency can pull a CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[dev,sweep,robotics]'
	@# the C++ kernel of the GP's moment matching, built once per install (without a compiler: a warning)
	$(PY) -c "from spmt_rl.moments import _kernel; _kernel.extension_available()"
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

# The paper's three cart-pole experiments, SEEDS seeds each, as one sweep (`spmt-rl sweep`): as many jobs at
# once as there are cores, one torch thread each; each job trains its run (resuming from its checkpoint),
# then evaluates it by the paper's protocol, seed by seed (all three experiments of a seed before the next
# seed). Started again, it redoes nothing that finished. Runs in
# $(SWEEP_DIR)/<experiment>-seed<S>; `make report` pools them by configuration.
SEEDS ?= range(10)
SWEEP_DIR ?= runs/sweep-ten
experiments: install
	$(VENV)/bin/spmt-rl sweep -m 'seed=$(SEEDS)' experiment=cartpole-exp1,cartpole-exp2,cartpole-exp3 \
		hydra.sweep.dir=$(SWEEP_DIR)
	$(MAKE) report

# the pooled table beside the paper's numbers and the seed-averaged Figure 3 of every finished run of the sweep
report: install
	$(VENV)/bin/spmt-rl report $(SWEEP_DIR) --figure docs/figures/comparison.png

tensorboard: install
	$(VENV)/bin/tensorboard --logdir runs

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
