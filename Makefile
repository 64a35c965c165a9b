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

# The paper's three cart-pole experiments, SEEDS seeds each, with the presets' search settings
# (150 iterations, one restart per search, with five targets in the first four policy trials only; the run
# names say restart1). Each run trains (resuming from its checkpoint),
# then evaluates by the paper's protocol; an interrupted campaign continues where it stopped. The runs go one
# after another: each five-target run uses two cores itself (its presets split every policy search over two
# one-thread processes).
SEEDS ?= 0 1 2
EXPERIMENTS := $(foreach e,exp1 exp2 exp3,$(foreach s,$(SEEDS),cartpole-$(e)-restart1-seed$(s)))
.PHONY: $(EXPERIMENTS)
experiments: $(EXPERIMENTS)
	$(MAKE) report

$(EXPERIMENTS): install
	$(VENV)/bin/spmt-rl train --preset $(firstword $(subst -restart1-, ,$@)) --seed $(lastword $(subst seed, ,$@)) \
		--no-progress --run-dir runs/$@ >> runs/$@.log 2>&1
	$(VENV)/bin/spmt-rl evaluate runs/$@ --rollouts 100 --generalisation >> runs/$@.log 2>&1
	@echo "$@: runs/$@/results.json, runs/$@/figures/"

# the pooled table beside the paper's numbers and the seed-averaged Figure 3 of every finished run
FINISHED = $(patsubst %/results.json,%,$(wildcard $(addsuffix /results.json,$(addprefix runs/,$(EXPERIMENTS)))))
report: install
	$(if $(FINISHED),$(VENV)/bin/spmt-rl report $(FINISHED) --figure docs/figures/comparison.png,\
		@echo "no evaluated runs yet (runs/cartpole-exp*-restart1-seed*/results.json); see make experiments")

tensorboard: install
	$(VENV)/bin/tensorboard --logdir runs

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
