"""The policy registry: a policy class of one's own, registered from outside the package, is built, learns,
checkpoints and loads like the package's own; names are checked."""

import gymnasium as gym
import pytest
import torch
from torch import nn

from spmt_rl.agents import POLICY_ALIASES, SPMTPILCO, Policy, register_policy
from spmt_rl.agents.policies import AffinePolicy, policy_class
from spmt_rl.moments import affine_moments

DT = torch.float64


class GainOnly(Policy):
    """``v = K p``: an affine policy without offset, started at random (so a beam of them is allowed)."""

    random_start = True

    def __init__(self, features, *, generator=None, squash="sin", increment=None, device=None):
        super().__init__(features, squash=squash, increment=increment, device=device)
        self.K = nn.Parameter(0.1 * torch.randn(self.output_dim, self.input_dim, generator=generator, dtype=DT))

    def pre_squash(self, p):
        return p @ self.K.T

    def moments_fn(self):
        zero = torch.zeros(self.output_dim, dtype=DT)
        return lambda mean, cov: affine_moments(mean, cov, self.K, zero, solved_cross=True, validate=False)


@pytest.fixture
def registered():
    register_policy("gain-only", GainOnly)
    yield "gain-only"
    POLICY_ALIASES.pop("gain-only", None)


def test_a_policy_registered_from_outside_learns_saves_and_loads(registered, tmp_path):
    env = gym.make("SPMTCartPole-v0")
    kw = dict(horizon=6, num_basis=5, policy_iters=3, gp_iters=10, progress=False, beam_size=2, beam_trials=1)
    agent = SPMTPILCO(env, [-0.5, 0.5], policy=registered, log_dir=tmp_path, **kw)
    assert isinstance(agent.policy, GainOnly) and isinstance(agent.beam[0], GainOnly)
    assert not torch.equal(agent.policy.K, agent.beam[0].K)  # members start apart
    agent.learn(3)
    assert agent.history[-1]["kind"] == "policy" and agent.history[1]["policy_beam_winner"] in (0, 1)
    loaded = SPMTPILCO.load(tmp_path / "checkpoint.pt", env, progress=False)
    assert isinstance(loaded.policy, GainOnly) and torch.equal(loaded.policy.K, agent.policy.K)
    obs, _ = env.reset(seed=0, options={"target": 0.2})
    assert (loaded.predict(obs)[0] == agent.predict(obs)[0]).all()


def test_registration_checks_its_arguments(registered):
    assert policy_class(registered) is GainOnly
    register_policy(registered, GainOnly)  # the same class again: nothing changes
    with pytest.raises(ValueError, match="taken by GainOnly"):
        register_policy(registered, AffinePolicy)
    with pytest.raises(TypeError, match="subclass"):
        register_policy("not-a-policy", dict)
    with pytest.raises(ValueError, match="non-empty string"):
        register_policy("", GainOnly)
    with pytest.raises(ValueError, match=r"unknown policy 'mlp'; choose one of \('rbf', 'affine', 'feedback', "
                                         r"'gain-only'\)"):
        policy_class("mlp")


def test_a_policy_that_starts_alike_refuses_a_beam():
    env = gym.make("SPMTCartPole-v0")
    with pytest.raises(ValueError, match="starts at random"):
        SPMTPILCO(env, [0.0], policy="affine", beam_size=2, beam_trials=1, progress=False)
