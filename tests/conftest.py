"""Fixtures shared by the test modules; constants and plain helpers are in helpers.py."""

import gymnasium as gym
import helpers
import pytest
from helpers import XI

import spmt_rl  # noqa: F401  (registers the environments)


@pytest.fixture(scope="session")
def cartpole_gp():
    """A GP dynamics model fitted to 120 random cart-pole transitions (3 rollouts of 40 steps)."""
    return helpers.cartpole_gp(3, 0)


@pytest.fixture(scope="session")
def small_agent():
    """A factory ``small_agent(log_dir=None, **settings)`` of a quick cart-pole agent.

    Defaults: targets -0.5, 0, 0.5, ``Xi`` = :data:`helpers.XI`, horizon 8, 10 basis functions, 2 L-BFGS
    iterations per policy search, 20 per GP fit, seed 0, no progress bars.
    """
    from spmt_rl.agents import SPMTPILCO

    def make(log_dir=None, **kw):
        env = gym.make("SPMTCartPole-v0")
        cfg = dict(training_targets=[-0.5, 0.0, 0.5], target_cov=XI.numpy(), horizon=8, num_basis=10,
                   policy_iters=2, gp_iters=20, seed=0, progress=False)  # fmt: skip
        cfg.update(kw)
        return SPMTPILCO(env, log_dir=log_dir, **cfg)

    return make


@pytest.fixture(scope="session")
def learned(small_agent, tmp_path_factory):
    """``(agent, run_dir)``: a small agent after 3 trials (one random) that logged to ``run_dir``.

    Shared by every test module: a test that changes the agent restores it.
    """
    run = tmp_path_factory.mktemp("run")
    agent = small_agent(run).learn(n_trials=3)
    return agent, run
