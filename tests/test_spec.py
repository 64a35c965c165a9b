"""The env spec (``GoalEnvSpec``): field checks, immutability, target and target-covariance checks."""

import pickle

import numpy as np
import pytest

from spmt_rl.envs.cartpole import cartpole_spec
from spmt_rl.spec import GoalEnvSpec


def _spec_kwargs(**over):
    spec = cartpole_spec()
    kw = {f: getattr(spec, f) for f in spec.__dataclass_fields__}
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(angle_names=("phi",)), "angle_names"),
        (dict(state_names=("x", "x", "a", "theta")), "duplicates"),
        (dict(action_bound=[0.0]), "action_bound"),
        (dict(target_embedding=np.zeros((3, 1))), "target_embedding"),
        (dict(cost_weight=-np.eye(6)), "positive semi-definite"),
        (dict(cost_width=0.0), "cost_width"),
        (dict(cost_width=np.inf), "cost_width"),
        (dict(dt=np.inf), "dt"),
        (dict(start_cov=np.full((4, 4), np.nan)), "finite"),
        (dict(target_low=[2.0]), "target_low"),
    ],
)
def test_spec_rejects_bad_fields(over, match):
    with pytest.raises(ValueError, match=match):
        GoalEnvSpec(**_spec_kwargs(**over))


def test_spec_rejects_a_target_rule_that_is_not_callable():
    with pytest.raises(TypeError, match="target_rule"):
        GoalEnvSpec(**_spec_kwargs(target_rule="positive"))


def positive_only(target):
    """A module-level target rule (so the spec stays picklable): cart positions >= 0 only."""
    return None if target[0] >= 0 else f"target {target.tolist()} must be >= 0 here"


def test_check_target_applies_the_env_rule_after_the_box_and_pickles():
    spec = GoalEnvSpec(**_spec_kwargs(target_rule=positive_only))
    np.testing.assert_array_equal(spec.check_target(0.5), [0.5])
    with pytest.raises(ValueError, match="must be >= 0 here"):
        spec.check_target(-0.5)
    with pytest.raises(ValueError, match="admissible range"):  # the box first
        spec.check_target(-2.0)
    copy = pickle.loads(pickle.dumps(spec))
    with pytest.raises(ValueError, match="must be >= 0 here"):
        copy.check_target(-0.5)
    assert cartpole_spec().target_rule is None


@pytest.mark.parametrize("target", ["0.5", True, np.True_, [True], 0.5 + 0j, None, object()])
def test_check_target_rejects_non_numbers_with_a_type_error(target):
    with pytest.raises(TypeError, match="target"):
        cartpole_spec().check_target(target)


def test_spec_is_immutable_and_validates_targets():
    spec = cartpole_spec()
    with pytest.raises(ValueError):
        spec.cost_weight[0, 0] = 2.0  # read-only array
    with pytest.raises(ValueError, match=r"target must be 1 real number \['x_target'\], got shape \(2,\)"):
        spec.check_target([0.0, 1.0])
    with pytest.raises(ValueError, match=r"target must be .*, all finite; target\[0\] is nan"):
        spec.check_target([float("nan")])
    with pytest.raises(ValueError, match=r"all finite; target is inf"):
        spec.check_target(float("inf"))
    np.testing.assert_array_equal(spec.check_target(0.5), [0.5])
    assert spec.index("cos(theta)") == 5
    with pytest.raises(ValueError, match="unknown dimension"):
        spec.index("psi")


@pytest.mark.parametrize(
    "xi, match",
    [
        (np.eye(3), r"\(4, 4\) matrix in state space"),
        (np.zeros(4), r"got shape \(4,\)"),
        ([["a"] * 4] * 4, "matrix of numbers"),
        (np.diag([np.nan, 0.0, 0.0, 0.0]), "finite"),
        (np.diag([np.inf, 0.0, 0.0, 0.0]), "finite"),
        (np.triu(np.ones((4, 4))), "symmetric positive semi-definite"),  # asymmetric
        (np.diag([0.01, -1e-3, 0.0, 0.0]), "symmetric positive semi-definite"),  # negative eigenvalue
        (np.array([[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]), "positive semi-definite"),
    ],
)
def test_check_target_cov_rejects_bad_matrices(xi, match):
    with pytest.raises(ValueError, match=match):
        cartpole_spec().check_target_cov(xi)


def test_check_target_cov_returns_an_exactly_symmetric_float64_matrix():
    spec = cartpole_spec()
    zeros = spec.check_target_cov(None)  # deterministic targets
    assert zeros.dtype == np.float64 and zeros.shape == (4, 4) and not zeros.any()
    xi = np.diag([0.01, 0.02, 0.0, 0.0])
    xi[0, 1], xi[1, 0] = 1e-3, 1e-3 + 1e-12  # symmetric to round-off: accepted, then symmetrised
    out = spec.check_target_cov(xi)
    assert out.dtype == np.float64 and np.array_equal(out, out.T)
    np.testing.assert_array_equal(out, 0.5 * (xi + xi.T))
    np.testing.assert_array_equal(spec.check_target_cov(np.diag([0.01, 0, 0, 0]).tolist()), np.diag([0.01, 0, 0, 0]))
    np.testing.assert_array_equal(spec.check_target_cov(np.zeros((4, 4), dtype=np.float32)), np.zeros((4, 4)))
