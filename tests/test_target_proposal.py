"""Active target proposal (``target_proposal="worst_predicted"``): the candidate grid, the rule that adds
a target, its record, its TensorBoard output and an exact resume of a run whose targets grew."""

import gymnasium as gym
import numpy as np
import pytest
from helpers import SPEC

from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.targets import proposal_grid


def test_the_grid_spans_the_env_target_range():
    g = proposal_grid(SPEC, 13)
    assert g.shape == (13, 1)
    np.testing.assert_allclose(g[:, 0], np.linspace(-1.5, 1.5, 13), rtol=0, atol=1e-15)


def test_the_grid_keeps_only_targets_the_env_admits():
    """The arm's target box holds goals that are not tower goals; its rule filters them."""
    env = gym.make("SPMTLynxArm-v0")
    spec = env.unwrapped.goal_spec
    g = proposal_grid(spec, 4)
    assert 0 < len(g) <= 4**spec.target_dim
    for t in g:
        spec.check_target(t)
    env.close()


#: one target and room for two more, on a five-point grid
_PROPOSING = dict(training_targets=[0.0], target_proposal="worst_predicted", proposal_candidates=5,
                  max_training_targets=3)
#: no margin and no start condition: every candidate worse than the training targets is added
_FREE = dict(_PROPOSING, proposal_margin=0.0, proposal_start_cost=1.0)


@pytest.fixture(scope="module")
def proposing(small_agent, tmp_path_factory):
    run = tmp_path_factory.mktemp("proposal")
    return small_agent(run, **_FREE).learn(n_trials=4), run


def _first_proposal(agent) -> int:
    """The index in ``agent.history`` of the first trial that added a target."""
    return next(i for i, h in enumerate(agent.history) if h.get("proposed_target") is not None)


def test_a_proposal_adds_the_worst_candidate_off_the_training_targets(proposing):
    agent, _ = proposing
    recs = [h for h in agent.history if h["kind"] == "policy"]
    assert len(recs) == 3
    n = 1
    for h in recs:
        cand = np.array(h["proposal_candidates"])
        sums = np.array(h["proposal_cost_sums"])
        np.testing.assert_allclose(cand[:, 0], [-1.5, -0.75, 0.0, 0.75, 1.5])
        before = agent.training_targets[:n, 0]
        off = np.abs(cand[:, 0][:, None] - before[None]).min(1) >= 0.375
        worst = int(np.flatnonzero(off)[np.argmax(sums[off])])
        train_worst = max(h["predicted_cost_sums"][:n])
        if h["proposed_target"] is not None:
            assert h["proposed_target"] == cand[worst].tolist() and sums[worst] > train_worst
            n += 1
        else:
            assert n == 3 or sums[worst] <= train_worst
        assert n > 1  # the tiny model's first policy fails off its target: something was proposed
        assert h["num_training_targets"] == n and len(h["predicted_cost_sums"]) == n
    assert agent.training_targets.shape == (n, 1) and agent.config.training_targets[0] == [0.0]


def _excess_per_step(agent, h):
    """How much the worst off-target candidate's predicted cost per step exceeded the worst training
    target's in trial record ``h`` (the targets before that trial's proposal)."""
    n = h["num_training_targets"] - (h["proposed_target"] is not None)
    cand, sums = np.array(h["proposal_candidates"])[:, 0], np.array(h["proposal_cost_sums"])
    off = np.abs(cand[:, None] - agent.training_targets[:n, 0][None]).min(1) >= 0.375
    return (sums[off].max() - max(h["predicted_cost_sums"][:n])) / agent.config.horizon


@pytest.mark.parametrize("scale", [0.5, 1.5])
def test_a_candidate_within_the_margin_is_not_added(proposing, small_agent, scale):
    """The run without a margin again, with a margin of half (one and a half times) the excess per step of
    its first proposal: up to that trial the two runs are the same, and there the target is (is not) added."""
    free, _ = proposing
    k = _first_proposal(free)
    excess = _excess_per_step(free, free.history[k])
    assert excess > 0
    agent = small_agent(**dict(_FREE, proposal_margin=scale * excess)).learn(n_trials=k + 1)
    h, h0 = agent.history[k], free.history[k]
    np.testing.assert_array_equal(h["proposal_cost_sums"], h0["proposal_cost_sums"])
    if scale < 1:
        assert h["proposed_target"] == h0["proposed_target"] and agent.training_targets.shape == (2, 1)
    else:
        assert h["proposed_target"] is None and agent.training_targets.shape == (1, 1)


def test_no_target_is_proposed_until_the_training_targets_are_learned(proposing, small_agent):
    """The run without a margin again, with ``proposal_start_cost`` just below its worst training target's
    predicted cost per step at its first proposal: there the target is not added, the scores still recorded."""
    free, _ = proposing
    k = _first_proposal(free)
    h0 = free.history[k]
    worst_train = max(h0["predicted_cost_sums"][: h0["num_training_targets"] - 1]) / free.config.horizon
    agent = small_agent(**dict(_FREE, proposal_start_cost=0.99 * worst_train)).learn(n_trials=k + 1)
    h = agent.history[k]
    np.testing.assert_array_equal(h["proposal_cost_sums"], h0["proposal_cost_sums"])
    assert h["proposed_target"] is None and agent.training_targets.shape == (1, 1)


def test_a_proposal_predicts_the_candidates_with_the_trials_model(proposing):
    """The recorded sums are the agent's own prediction at the candidates: checked at the last trial,
    whose model (fitted at the trial's start) and searched policy are still the agent's."""
    agent, _ = proposing
    h = agent.history[-1]
    pred = agent.predict_trajectory(np.array(h["proposal_candidates"]))
    np.testing.assert_allclose(pred["cost_mean"].sum(-1), h["proposal_cost_sums"], rtol=1e-10)


def test_a_proposal_logs_its_figure_and_scalars(proposing):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, run = proposing
    ea = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0}).Reload()
    assert "targets/predicted_cost_over_range" in ea.Tags()["images"]
    counts = [e.value for e in ea.Scalars("targets/count")]
    assert len(counts) == 3 and counts == sorted(counts) and counts[-1] <= 3
    assert "targets/worst_candidate_cost_sum" in ea.Tags()["scalars"]


def test_a_run_whose_targets_grew_resumes_exactly(small_agent, tmp_path):
    whole = small_agent(tmp_path / "whole", **_FREE).learn(n_trials=4)
    part = small_agent(tmp_path / "part", **_FREE).learn(n_trials=3)
    env = gym.make("SPMTCartPole-v0")
    resumed = SPMTPILCO.load(tmp_path / "part" / "checkpoint.pt", env, progress=False).learn(n_trials=4)
    assert resumed.config.training_targets == whole.config.training_targets
    assert resumed.history[-1]["proposal_cost_sums"] == whole.history[-1]["proposal_cost_sums"]
    for a, b in zip(resumed.rollouts, whole.rollouts, strict=True):
        np.testing.assert_array_equal(a["states"], b["states"])
    del part
