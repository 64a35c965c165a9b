"""Target-conditioned policies: input features, action bounds, squashes, constraints."""

import math

import numpy as np
import pytest
import torch
from helpers import DT, SPEC, rbf_policy, targets_state

from spmt_rl.agents.policies import AffinePolicy, PolicyFeatures, RBFPolicy, make_policy


def test_policy_features_are_named_from_the_spec():
    feat = PolicyFeatures(SPEC)
    assert feat.names == ("x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)",
                          "d_x", "d_x_dot", "d_theta_dot", "d_sin(theta)", "d_cos(theta)")  # fmt: skip
    x = torch.tensor([[0.1, 0.2, 0.3, 0.4]], dtype=DT)
    p = feat(x, targets_state([1.0]))
    expected = [
        0.1,
        0.2,
        0.3,
        np.sin(0.4),
        np.cos(0.4),
        0.9,
        -0.2,
        -0.3,
        np.sin(np.pi - 0.4),
        np.cos(np.pi - 0.4),
    ]
    np.testing.assert_allclose(p[0], expected, atol=1e-15)


def test_policies_respect_the_action_bound_and_constraint():
    pol = rbf_policy()
    with torch.no_grad():
        pol.targets.mul_(100)
    u = pol.act(torch.randn(500, 4, dtype=DT), targets_state([0.0]).expand(500, 4))
    assert u.abs().max() <= 1.0
    assert (pol.lengthscale > 0).all() and hasattr(pol, "raw_lengthscale")
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("mlp", PolicyFeatures(SPEC))
    with pytest.raises(ValueError, match="centres"):
        RBFPolicy(PolicyFeatures(SPEC), torch.zeros(5, 3, dtype=DT))


@pytest.mark.parametrize("squash", ["sin", "sat"])
def test_both_squashes_reach_the_bound_at_pi_over_2_and_stay_within_it(squash):
    """``sin`` and PILCO's ``gSat = (9 sin v + sin 3v) / 8`` both equal 1 at ``v = pi / 2``."""
    pol = AffinePolicy(PolicyFeatures(SPEC), squash=squash)
    x, xi = torch.zeros(1, 4, dtype=DT), targets_state([0.0])
    with torch.no_grad():
        pol.b.fill_(math.pi / 2)
        torch.testing.assert_close(pol.act(x, xi), torch.tensor([[SPEC.action_bound[0]]], dtype=DT))
        pol.b.fill_(0.3)
        v = torch.tensor(0.3, dtype=DT)
        expected = torch.sin(v) if squash == "sin" else (9 * torch.sin(v) + torch.sin(3 * v)) / 8
        torch.testing.assert_close(pol.act(x, xi)[0, 0], SPEC.action_bound[0] * expected)
        pol.b.fill_(0.0)
        pol.A.normal_(0.0, 10.0, generator=torch.Generator().manual_seed(0))
        assert pol.act(torch.randn(200, 4, dtype=DT), xi.expand(200, 4)).abs().max() <= SPEC.action_bound[0]
    with pytest.raises(ValueError, match="squash"):
        AffinePolicy(PolicyFeatures(SPEC), squash="tanh")
