"""Constants and plain functions shared by several test modules (the fixtures are in conftest.py)."""

from types import SimpleNamespace

import numpy as np
import torch

from spmt_rl.agents import AgentConfig
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.cartpole import SPMTCartPoleEnv
from spmt_rl.experiments.presets import PRESETS
from spmt_rl.experiments.results import recorded_config

DT = torch.float64
#: the cart-pole's goal spec and the target covariance ``Xi = diag(0.01, 0, 0, 0)`` of the agent tests
SPEC = SPMTCartPoleEnv().goal_spec
XI = torch.diag(torch.tensor([0.01, 0.0, 0.0, 0.0], dtype=DT))


def targets_state(taus) -> torch.Tensor:
    """`(n, 4)` state-space images of cart-pole targets (cart positions)."""
    return torch.tensor(SPEC.target_state(np.asarray(taus, dtype=float).reshape(-1, 1)))


def rbf_policy(num_basis=20, seed=0, lengthscale_scale=1.0):
    """An RBF policy with centres drawn around the start state for targets -0.5 and 0.5."""
    from spmt_rl.agents.policies import PolicyFeatures, make_policy

    g = torch.Generator().manual_seed(seed)
    feat = PolicyFeatures(SPEC)
    x0 = 0.1 * torch.randn(200, 4, generator=g, dtype=DT)
    xi = targets_state([-0.5, 0.5])
    samples = feat(x0, xi[torch.randint(0, 2, (200,), generator=g)])
    pol = make_policy("rbf", feat, num_basis=num_basis, centre_samples=samples, generator=g)
    with torch.no_grad():
        pol.raw_lengthscale.copy_(pol.lengthscale_constraint.inverse_transform(pol.lengthscale * lengthscale_scale))
    return pol


def cartpole_transitions(n_rollouts, seed):
    """``(S, A, S1)`` of ``n_rollouts`` 40-step cart-pole rollouts with uniformly random actions.

    Rollout ``k`` resets with seed ``100 * seed + k``; the actions come from ``default_rng(seed)``.
    """
    env = SPMTCartPoleEnv()
    rng = np.random.default_rng(seed)
    S, A, S1 = [], [], []
    for k in range(n_rollouts):
        obs, _ = env.reset(seed=seed * 100 + k)
        for _ in range(40):
            a = rng.uniform(-1, 1, size=1)
            nxt, *_ = env.step(a)
            S.append(obs["observation"])
            A.append(a)
            S1.append(nxt["observation"])
            obs = nxt
    return np.array(S), np.array(A), np.array(S1)


def cartpole_gp(n_rollouts, seed):
    """A GP dynamics model fitted to the transitions of :func:`cartpole_transitions`."""
    from spmt_rl.data import transition_dataset
    from spmt_rl.gp import GPModel

    X, Y = transition_dataset(*cartpole_transitions(n_rollouts, seed), SPEC)
    gp = GPModel(6, 4)
    gp.fit(X, Y)
    return gp


# ----------------------------------------------------------------------------- experiments
def zero_policy(states, targets):
    """The policy function that always pushes with force 0."""
    return np.zeros((len(states), 1))


def pd_policy(states, targets):
    """A deterministic state- and target-dependent policy function `(B, 4), (B, 1) -> (B, 1)` (not a good
    controller; it exercises both inputs)."""
    x, xdot, thdot, th = states.T
    return np.clip(0.8 * (targets[:, 0] - x) - 0.2 * xdot + 0.3 * np.sin(th) + 0.05 * thdot, -1, 1)[:, None]


class FakeAgent:
    """An agent with one training target whose action is the constant ``value``; records its calls."""

    def __init__(self, target, value):
        self.training_targets = np.array([[target]])
        self.value = value
        self.calls = []

    def act(self, states, targets):
        assert states.ndim == 2 and states.shape[1] == 4 and targets.shape == (len(states), 1)
        self.calls.append(targets.copy())
        return np.full((len(states), 1), self.value)


def results_row(preset, seed, covered, curve, **config):
    """A run's ``results.json`` as the report reads it, at five test targets ``-1.5, -1, 0, 1, 1.5``."""
    tt = [-1.5, -1.0, 0.0, 1.0, 1.5]
    # every setting recorded, as results.json does: the preset's (not a preset: the agent's defaults), 150
    # L-BFGS iterations, then ``config``
    base = PRESETS[preset].agent if preset in PRESETS else AgentConfig([[0.0]])
    recorded = recorded_config(base)
    recorded["policy_iters"] = 150
    return {
        "name": f"{preset}-seed{seed}", "preset": preset, "seed": seed, "config": {**recorded, **config},
        "expected_at_-0.5": 0.2 + seed, "incurred_at_-0.5": 0.1 * seed, "mean_cost_covered": covered,
        "mean_cost_between": covered + 0.01, "max_cost_covered": max(curve[1:4]),
        "generalisation": {"targets": tt, "mean_cost_per_step": curve},
    }  # fmt: skip


class ScriptedPlacer:
    """A hand-written arm controller with an agent's ``act`` and ``config.horizon``: inverse kinematics to an
    aim point 3 mm above the goal, from 3 cm above it for the first three steps, corrected from the fifth
    step on with the integrated tracked error (the servos are miscalibrated). It stacks every block."""

    config = SimpleNamespace(horizon=10)

    def __init__(self):
        self.calls, self.correction = 0, np.zeros(3)

    def act(self, states, targets):
        """``(1, 4)`` action for ``states (1, 3)`` and ``targets (1, 3)``; a new episode every 10 calls."""
        t, x = self.calls % 10, states[0]
        self.calls += 1
        aim = np.asarray(targets[0]) + np.array([0.0, 0.0, 0.003])  # release a few millimetres above the tower
        if t == 0:
            self.correction = np.zeros(3)
        elif t >= 4:
            self.correction = np.clip(self.correction + 0.8 * (aim - x), -0.03, 0.03)
        above = np.array([0.0, 0.0, 0.03 if t < 3 else 0.0])  # come down from above
        return kin.angles_to_action(kin.inverse_kinematics(aim + self.correction + above))[None]
