"""The target curriculum (``target_curriculum``): rings of targets from the centre outwards, the targets
each policy search and rollout use, and the objective over the active targets only."""

import numpy as np
import pytest
import torch
from helpers import SPEC

from spmt_rl.agents.targets import target_rings

FIVE = [-1.0, -0.5, 0.0, 0.5, 1.0]


def test_rings_count_outwards_from_the_centre():
    np.testing.assert_array_equal(target_rings(SPEC, np.array(FIVE)[:, None]), [2, 1, 0, 1, 2])
    np.testing.assert_array_equal(target_rings(SPEC, np.array([[0.2], [0.4], [1.0]])), [1, 0, 2])  # mean 0.533


@pytest.mark.parametrize("curriculum, expected", [
    (4, [[2], [2], [1, 2, 3], [1, 2, 3], [0, 1, 2, 3, 4], [0, 1, 2, 3, 4]]),
    (1, [[2], [0, 1, 2, 3, 4]]),
    (0, [[0, 1, 2, 3, 4]]),
])
def test_rings_join_evenly_until_the_curriculum_trial(small_agent, curriculum, expected):
    agent = small_agent(training_targets=FIVE, target_curriculum=curriculum)
    agent.history.append({"kind": "random"})  # random rollouts do not count
    for j, want in enumerate(expected):
        assert agent.active_targets().tolist() == want, f"policy trial {j}"
        agent.history.append({"kind": "policy"})


def test_the_objective_averages_over_the_active_targets(small_agent):
    agent = small_agent(training_targets=FIVE, target_curriculum=4).learn(n_trials=1)  # one random rollout
    agent.model.fit(*agent._dataset())
    with torch.no_grad():
        j, traj = agent.objective()
        j_all, traj_all = agent.objective(targets=agent.target_states)
    assert traj.cost_means.shape[0] == 1 and traj_all.cost_means.shape[0] == 5
    assert j.item() == pytest.approx(traj_all.cost_means[2].sum().item(), rel=1e-12)


def test_a_curriculum_run_rolls_out_at_active_targets_only(small_agent):
    agent = small_agent(training_targets=FIVE, target_curriculum=2, target_selection="round_robin")
    agent.learn(n_trials=4)
    recs = [h for h in agent.history if h["kind"] == "policy"]
    assert [h["active_targets"] for h in recs] == [[2], [1, 2, 3], [0, 1, 2, 3, 4]]
    for h in recs:
        assert h["target_index"] in h["active_targets"]
        assert len(h["predicted_cost_sums"]) == len(h["active_targets"])
    # round robin: trial % (number active), an index into the active list (trials 1, 2, 3)
    assert [h["target_index"] for h in recs] == [2, 3, 3]
