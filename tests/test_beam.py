"""The beam of policies (``beam_size``, ``beam_trials``): every member searched under the same model, the best
acting, the beam dropped after its trials, and a resumed run the same bit for bit."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from spmt_rl.agents import SPMTPILCO


def _params(policy):
    return [p.detach().clone() for p in policy.parameters()]


def test_beam_members_start_apart_and_the_best_acts(small_agent):
    agent = small_agent(beam_size=3, beam_trials=2)
    assert len(agent.beam) == 2
    starts = [_params(p) for p in (agent.policy, *agent.beam)]
    assert not torch.equal(starts[0][0], starts[1][0]) and not torch.equal(starts[1][0], starts[2][0])
    agent.learn(n_trials=4)  # a random rollout, two policy trials with the beam, one without
    beam_recs = [h for h in agent.history if "policy_beam_objectives" in h]
    assert [h["trial"] for h in beam_recs] == [1, 2]
    for h in beam_recs:
        obj = h["policy_beam_objectives"]
        assert len(obj) == 3 and h["policy_beam_winner"] == int(np.argmin(obj))
        assert h["policy_objective"] == pytest.approx(min(obj), rel=0, abs=0)
    assert agent.beam == [] and "policy_beam_objectives" not in agent.history[3]
    # the acting policy's objective under the last model is the one the search reported
    J, _ = agent.objective()
    assert float(J.detach()) == pytest.approx(agent.history[3]["policy_objective"], rel=1e-9)


def test_without_a_beam_nothing_changes(small_agent):
    a = small_agent().learn(n_trials=3)
    assert a.beam == [] and all("policy_beam_objectives" not in h for h in a.history)


def test_beam_run_resumes_exactly(small_agent, tmp_path):
    kw = dict(beam_size=2, beam_trials=3)
    full = small_agent(tmp_path / "full", **kw).learn(n_trials=4)
    stop_after = lambda agent, event, info: not (event == "rollout" and info["trial"] == 1)  # noqa: E731
    small_agent(tmp_path / "cut", **kw).learn(n_trials=4, callback=stop_after)
    resumed = SPMTPILCO.load(tmp_path / "cut" / "checkpoint.pt", gym.make("SPMTCartPole-v0"),
                             log_dir=tmp_path / "cut", progress=False)  # fmt: skip
    assert len(resumed.rollouts) == 2 and len(resumed.beam) == 1
    resumed.learn(n_trials=4)
    for r1, r2 in zip(full.rollouts, resumed.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])
    for p1, p2 in zip(_params(full.policy), _params(resumed.policy), strict=True):
        assert torch.equal(p1, p2)


@pytest.mark.parametrize("kw, err, match", [
    (dict(beam_size=2), ValueError, "go together"),
    (dict(beam_trials=2), ValueError, "go together"),
    (dict(beam_size=0, beam_trials=1), ValueError, "beam_size must be a positive integer"),
    (dict(beam_size=2, beam_trials=-1), ValueError, "beam_trials must be a non-negative integer"),
    (dict(beam_size=2, beam_trials=True), TypeError, "beam_trials must be a non-negative integer"),
    (dict(beam_size=2, beam_trials=1, policy="affine"), ValueError, "starts at random, such as the RBF policy"),
])  # fmt: skip
def test_bad_beams_raise(small_agent, kw, err, match):
    with pytest.raises(err, match=match):
        small_agent(**kw)
