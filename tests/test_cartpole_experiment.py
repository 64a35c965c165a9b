"""The cart-pole generalisation experiment (paper section 5.1): vectorised rollouts, policies, numbers, figures."""

import json

import gymnasium as gym
import numpy as np
import pytest

import spmt_rl  # noqa: F401  (registers the environments)
from spmt_rl.cartpole_experiment import (
    PAPER,
    TEST_TARGETS,
    agent_policy,
    aggregate_seeds,
    comparison_figure,
    evaluate_generalisation,
    figure3,
    figure4,
    filmstrip,
    nearest_controller_policy,
    report_table,
    rollout_costs,
    swing_up_times,
    target_masks,
)
from spmt_rl.envs.cartpole import SPMTCartPoleEnv

TARGETS = np.array([-1.0, 0.3, 1.2])
R, H, SEED = 4, 10, 7


def zero_policy(states, targets):
    return np.zeros((len(states), 1))


def pd_policy(states, targets):
    """A deterministic state- and target-dependent policy (not a good controller; exercises the inputs)."""
    x, xdot, thdot, th = states.T
    return np.clip(0.8 * (targets - x) - 0.2 * xdot + 0.3 * np.sin(th) + 0.05 * thdot, -1, 1)[:, None]


def single_env_costs(policy_fn, seed, target, steps, env=None):
    env = env or gym.make("SPMTCartPole-v0")
    obs, _ = env.reset(seed=seed, options={"target": float(target)})
    costs = []
    for _ in range(steps):
        u = policy_fn(obs["observation"][None], np.array([target]))[0]
        obs, reward, *_, info = env.step(u)
        assert reward == -info["cost"]
        costs.append(info["cost"])
    return np.array(costs)


# ----------------------------------------------------------------------------- constants
def test_test_targets_and_paper_numbers():
    assert TEST_TARGETS.shape == (31,)
    assert TEST_TARGETS[0] == -1.5 and TEST_TARGETS[-1] == 1.5 and TEST_TARGETS[15] == 0.0
    np.testing.assert_allclose(np.diff(TEST_TARGETS), 0.1, atol=1e-12)
    assert {-1.0, -0.5, 0.0, 0.5, 1.0} <= set(TEST_TARGETS.tolist())  # the training targets are tested
    assert PAPER == {"exp1": (0.2399, 0.2380), "exp2": (0.2337, 0.2305), "exp3": (0.1598, 0.1419)}


def test_target_masks_cover_1p2_and_the_gaps_between_training_targets():
    covered, between = target_masks(TEST_TARGETS, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert covered.sum() == 25 and TEST_TARGETS[covered].min() == -1.2 and TEST_TARGETS[covered].max() == 1.2
    gaps = [-0.9, -0.8, -0.7, -0.6, -0.4, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.4, 0.6, 0.7, 0.8, 0.9]
    np.testing.assert_allclose(TEST_TARGETS[between], gaps, atol=1e-12)
    _, single = target_masks(TEST_TARGETS, [0.0])  # one training target: nothing lies between
    assert not single.any()


# ----------------------------------------------------------------------------- rollouts
@pytest.mark.parametrize(
    "policy_fn, cost_width",
    [(zero_policy, 0.25), (pd_policy, 0.25), (zero_policy, 2.0), (pd_policy, 2.0)],
)
def test_rollout_costs_equal_single_env_rollouts(policy_fn, cost_width):
    # the default width 0.25 saturates the cost at ~1 while the pole hangs; width 2 keeps it informative
    costs = rollout_costs(policy_fn, TARGETS, R, H, SEED, env_kwargs={"cost_width": cost_width})
    assert costs.shape == (len(TARGETS), R, H)
    assert np.all((costs >= 0) & (costs <= 1))
    env = gym.make("SPMTCartPole-v0", cost_width=cost_width)
    for k in (0, 5, 11):  # sub-env k = i * R + r runs rollout r at TARGETS[i], seeded SEED + k
        i, r = divmod(k, R)
        ref = single_env_costs(policy_fn, SEED + k, TARGETS[i], H, env=env)
        np.testing.assert_allclose(costs[i, r], ref, rtol=0, atol=1e-9)
    if cost_width == 2.0:
        assert np.abs(costs[0, 0] - costs[0, 1]).max() > 1e-4  # different rollouts start differently
        assert np.abs(costs[0, 0] - costs[2, 0]).max() > 1e-2  # and the target matters


def test_rollout_costs_pass_per_env_targets_and_observations():
    seen = []

    def recording(states, targets):
        seen.append((states.copy(), targets.copy()))
        return np.zeros((len(states), 1))

    rollout_costs(recording, TARGETS, R, 3, SEED)
    assert len(seen) == 3
    for states, targets in seen:
        assert states.shape == (len(TARGETS) * R, 4)
        np.testing.assert_array_equal(targets, np.repeat(TARGETS, R))
    env = SPMTCartPoleEnv()
    obs, _ = env.reset(seed=SEED + 6, options={"target": TARGETS[1]})
    np.testing.assert_allclose(seen[0][0][6], obs["observation"], rtol=0, atol=1e-12)


def test_rollout_costs_longer_than_time_limit_do_not_autoreset():
    steps = 45  # the registered limit is 40; the vector env is built with the horizon as its limit
    costs = rollout_costs(pd_policy, [0.5], 1, steps, SEED)
    ref = single_env_costs(pd_policy, SEED, 0.5, steps, env=SPMTCartPoleEnv())
    np.testing.assert_allclose(costs[0, 0], ref, rtol=0, atol=1e-9)


def test_rollout_costs_rejects_bad_targets():
    with pytest.raises(ValueError):
        rollout_costs(zero_policy, [2.0], 1, 2, 0)


# ----------------------------------------------------------------------------- policies
class FakeAgent:
    def __init__(self, target, value):
        self.training_targets = np.array([[target]])
        self.value = value
        self.calls = []

    def act(self, states, targets):
        assert states.ndim == 2 and states.shape[1] == 4 and targets.shape == (len(states), 1)
        self.calls.append(targets.copy())
        return np.full((len(states), 1), self.value)


def test_nearest_controller_policy_routes_rows_to_nearest_agent():
    agents = [FakeAgent(-1.0, 10.0), FakeAgent(0.0, 20.0), FakeAgent(1.0, 30.0)]
    policy_fn = nearest_controller_policy(agents)
    targets = np.array([-1.4, -0.4, 0.6, 0.2, 1.5, -0.6, 0.49])
    u = policy_fn(np.zeros((len(targets), 4)), targets)
    np.testing.assert_array_equal(u[:, 0], [10, 20, 30, 20, 30, 10, 20])
    assert [len(a.calls) for a in agents] == [1, 1, 1]  # one call per agent, rows grouped
    np.testing.assert_array_equal(agents[0].calls[0], [[-1.0], [-1.0]])  # own training target by default
    np.testing.assert_array_equal(agents[2].calls[0], [[1.0], [1.0]])


def test_nearest_controller_policy_with_test_target_input():
    agents = [FakeAgent(-1.0, 1.0), FakeAgent(1.0, 2.0)]
    policy_fn = nearest_controller_policy(agents, use_test_target=True)
    u = policy_fn(np.zeros((3, 4)), np.array([0.7, -0.2, -1.5]))
    np.testing.assert_array_equal(u[:, 0], [2, 1, 1])
    np.testing.assert_array_equal(agents[0].calls[0], [[-0.2], [-1.5]])
    np.testing.assert_array_equal(agents[1].calls[0], [[0.7]])


def test_nearest_controller_policy_needs_single_target_agents():
    bad = FakeAgent(0.0, 1.0)
    bad.training_targets = np.array([[0.0], [0.5]])
    with pytest.raises(ValueError, match="one per agent"):
        nearest_controller_policy([bad])


def test_agent_policy_matches_agent_act():
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    agent = SPMTPILCO(SPMTCartPoleEnv(), [-0.5, 0.5], num_basis=5, progress=False, seed=3)
    rng = np.random.default_rng(0)
    states, targets = rng.normal(size=(6, 4)), rng.uniform(-1.5, 1.5, size=6)
    u = agent_policy(agent)(states, targets)
    assert u.shape == (6, 1)
    np.testing.assert_array_equal(u, agent.act(states, targets[:, None]))
    np.testing.assert_allclose(u[2], agent.act(states[2], targets[2:3]), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- numbers
def test_evaluate_generalisation_equals_direct_computation():
    res = evaluate_generalisation(pd_policy, TARGETS, R, H, SEED, last_steps=4)
    costs = rollout_costs(pd_policy, TARGETS, R, H, SEED)
    per_rollout = costs.mean(2)
    np.testing.assert_allclose(res["targets"], TARGETS)
    np.testing.assert_allclose(res["mean_cost_per_step"], costs.mean((1, 2)), rtol=1e-12)
    np.testing.assert_allclose(res["stderr95"], 1.96 * per_rollout.std(1, ddof=1) / np.sqrt(R), rtol=1e-12)
    np.testing.assert_allclose(res["mean_cost_last_2s"], costs[:, :, -4:].mean((1, 2)), rtol=1e-12)
    np.testing.assert_allclose(res["cost_curve"], costs.mean(1), rtol=1e-12)
    assert (res["rollouts"], res["horizon"], res["seed"], res["last_steps"]) == (R, H, SEED, 4)
    json.dumps(res)  # plain floats and lists
    # default final phase: the last 2 s = 20 steps, clipped to the horizon
    res_default = evaluate_generalisation(pd_policy, TARGETS[:1], 2, 5, SEED)
    assert res_default["last_steps"] == 5
    np.testing.assert_allclose(res_default["mean_cost_last_2s"], res_default["mean_cost_per_step"], rtol=1e-12)


# ----------------------------------------------------------------------------- figures
def test_figure3_bars_colours_and_bells(tmp_path):
    rng = np.random.default_rng(1)
    n = len(TEST_TARGETS)
    results = {
        "targets": TEST_TARGETS.tolist(),
        "mean_cost_per_step": rng.uniform(0.1, 0.9, n).tolist(),
        "stderr95": rng.uniform(0, 0.05, n).tolist(),
    }
    train = [-1.0, -0.5, 0.0, 0.5, 1.0]
    fig = figure3(results, train, target_sd=0.1, title="exp1")
    ax = fig.axes[0]
    bars = ax.patches
    assert len(bars) == n
    np.testing.assert_allclose([b.get_height() for b in bars], results["mean_cost_per_step"])
    red = [b.get_x() + b.get_width() / 2 for b in bars if b.get_facecolor()[0] > 0.8 and b.get_facecolor()[1] < 0.3]
    np.testing.assert_allclose(red, train, atol=1e-9)
    bells = [line for line in ax.lines if line.get_gid() == "bell"]
    assert len(bells) == 5
    np.testing.assert_allclose(max(bells[2].get_ydata()), 0.2, rtol=1e-3)
    assert abs(bells[2].get_xdata()[np.argmax(bells[2].get_ydata())]) < 0.01
    assert ax.get_xlabel() and ax.get_ylabel()
    fig.savefig(tmp_path / "fig3.png")
    assert (tmp_path / "fig3.png").stat().st_size > 1000
    fig_plain = figure3(results, np.array(train)[:, None])
    assert not [line for line in fig_plain.axes[0].lines if line.get_gid() == "bell"]


def test_figure4_lines_and_bands(tmp_path):
    rng = np.random.default_rng(2)
    mean, var = rng.uniform(0.2, 0.8, (1, H)), rng.uniform(0, 0.01, (1, H))
    incurred = rng.uniform(0, 1, (5, H))
    fig = figure4(mean, var, incurred, 0.1, title="tau = -0.5")
    ax = fig.axes[0]
    assert len(ax.lines) == 2 and len(ax.collections) == 2
    np.testing.assert_allclose(ax.lines[0].get_ydata(), mean[0])
    np.testing.assert_allclose(ax.lines[1].get_ydata(), incurred.mean(0))
    np.testing.assert_allclose(ax.lines[1].get_xdata(), 0.1 * np.arange(1, H + 1))
    fig.savefig(tmp_path / "fig4.png")
    assert (tmp_path / "fig4.png").stat().st_size > 1000


def test_filmstrip_shape_and_first_frame():
    img = filmstrip(zero_policy, 0.5, seed=3, frames=3)
    env = SPMTCartPoleEnv(render_mode="rgb_array")
    env.reset(seed=3, options={"target": 0.5})
    first = env.render()
    assert img.dtype == np.uint8 and img.shape == (first.shape[0], 3 * first.shape[1], 3)
    np.testing.assert_array_equal(img[:, : first.shape[1]], first)
    assert not np.array_equal(img[:, -first.shape[1] :], first)  # the pole has swung
    agent_img = filmstrip(FakeAgent(0.0, 0.0), 0.5, seed=3, frames=3)  # an agent works like its policy
    np.testing.assert_array_equal(agent_img, img)


# ----------------------------------------------------------------------------- report
def test_report_table_has_paper_numbers():
    rows = [
        {"name": "exp1-seed0", "expected_at_-0.5": 0.25, "incurred_at_-0.5": 0.2612345,
         "mean_cost_covered": 0.3, "mean_cost_between": 0.35},
        {"name": "cartpole-exp3", "expected_at_-0.5": 0.17, "incurred_at_-0.5": 0.15,
         "mean_cost_covered": 0.4, "mean_cost_between": None},
        {"name": "other", "expected_at_-0.5": 0.5, "incurred_at_-0.5": 0.5,
         "mean_cost_covered": 0.5, "mean_cost_between": 0.5},
    ]  # fmt: skip
    table = report_table(rows)
    lines = table.splitlines()
    exp1 = next(line for line in lines if line.startswith("exp1-seed0"))
    assert "0.2399" in exp1 and "0.2380" in exp1 and "0.2612" in exp1
    exp3 = next(line for line in lines if line.startswith("cartpole-exp3"))
    assert "0.1598" in exp3 and "0.1419" in exp3 and exp3.split()[-1] == "-"
    other = next(line for line in lines if line.startswith("other"))
    assert other.split()[2] == "-" and other.split()[4] == "-"
    assert "0.2337" not in table  # no exp2 row


def _run(preset, seed, covered, curve, **config):
    tt = [-1.5, -1.0, 0.0, 1.0, 1.5]
    return {
        "name": f"{preset}-seed{seed}", "preset": preset, "seed": seed, "config": {"policy_iters": 50, **config},
        "expected_at_-0.5": 0.2 + seed, "incurred_at_-0.5": 0.1 * seed, "mean_cost_covered": covered,
        "mean_cost_between": covered + 0.01, "max_cost_covered": max(curve[1:4]),
        "generalisation": {"targets": tt, "mean_cost_per_step": curve},
    }  # fmt: skip


def test_aggregate_seeds_pools_each_experiment_over_its_seeds():
    rows = [
        _run("cartpole-exp1", 0, 0.30, [0.9, 0.25, 0.35, 0.30, 0.9]),
        _run("cartpole-exp3", 0, 0.50, [0.9, 0.5, 0.5, 0.5, 0.9]),
        _run("cartpole-exp1", 1, 0.20, [0.9, 0.35, 0.25, 0.20, 0.1]),
        _run("cartpole-exp1", 2, 0.40, [0.9, 0.30, 0.30, 0.40, 0.2], policy_restarts=1),  # another experiment
    ]
    groups = aggregate_seeds(rows)
    assert [g["group"] for g in groups] == ["cartpole-exp1", "cartpole-exp3", "cartpole-exp1 policy_restarts=1"]
    g = groups[0]
    assert g["seeds"] == [0, 1] and g["n"] == 2
    assert g["mean_cost_covered_mean"] == pytest.approx(0.25)
    assert (g["mean_cost_covered_min"], g["mean_cost_covered_max"]) == (0.20, 0.30)
    assert g["incurred_at_-0.5_mean"] == pytest.approx(0.05)
    np.testing.assert_allclose(g["seed_mean_curve"], [0.9, 0.30, 0.30, 0.25, 0.5])
    # The claim is about the seed-averaged curve: its worst covered target (|tau| <= 1.2), not the
    # mean of each seed's worst target (0.375 here) and not the uncovered -1.5 / +1.5.
    assert g["max_seed_mean_covered"] == pytest.approx(0.30)
    assert groups[2]["seeds"] == [2] and groups[2]["max_seed_mean_covered"] == pytest.approx(0.40)
    table = report_table(rows)
    pooled = next(line for line in table.splitlines() if line.startswith("cartpole-exp1  "))
    assert "0.2500 [0.2000, 0.3000]" in pooled and pooled.split()[1] == "0,1" and "0.3000" in pooled


def test_aggregate_seeds_rejects_a_run_given_twice_and_tolerates_missing_numbers():
    a = _run("cartpole-exp1", 0, 0.3, [0.9, 0.25, 0.35, 0.30, 0.9])
    with pytest.raises(ValueError, match="more than once"):
        aggregate_seeds([a, dict(a)])
    b = dict(_run("cartpole-exp1", 1, 0.3, [0.9, 0.25, 0.35, 0.30, 0.9]), mean_cost_between=None)
    del b["generalisation"]
    (g,) = aggregate_seeds([a, b])
    assert g["mean_cost_between_mean"] is None and "seed_mean_curve" not in g
    assert g["mean_cost_covered_mean"] == pytest.approx(0.3)


def test_comparison_figure_draws_each_experiment_with_its_seed_range(tmp_path):
    rows = [
        dict(_run("cartpole-exp1", 0, 0.30, [0.9, 0.25, 0.35, 0.30, 0.9]), training_targets=[-1.0, 0.0, 1.0]),
        dict(_run("cartpole-exp1", 1, 0.20, [0.7, 0.35, 0.25, 0.20, 0.1]), training_targets=[-1.0, 0.0, 1.0]),
        dict(_run("cartpole-exp3", 0, 0.50, [0.9, 0.5, 0.5, 0.5, 0.9]), training_targets=[0.0]),
    ]
    fig = comparison_figure(aggregate_seeds(rows))
    ax = fig.axes[0]
    curves = [ln for ln in ax.get_lines() if ln.get_gid() is None and len(ln.get_xdata()) == 5]
    np.testing.assert_allclose(curves[0].get_ydata(), [0.8, 0.30, 0.30, 0.25, 0.5])  # the seed average
    np.testing.assert_allclose(curves[1].get_ydata(), [0.9, 0.5, 0.5, 0.5, 0.9])
    marks = [ln for ln in ax.get_lines() if ln.get_gid() == "train"]
    np.testing.assert_allclose(marks[0].get_xdata(), [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(marks[0].get_ydata(), [0.30, 0.30, 0.25])
    np.testing.assert_allclose(marks[1].get_xdata(), [0.0])
    assert len(ax.collections) == 1  # a seed band only where there are several seeds
    band = ax.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(0.1) and band[:, 1].max() == pytest.approx(0.9)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["cartpole-exp1 (2 seeds)", "cartpole-exp3 (1 seed)"]
    fig.savefig(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no experiment has per-target curves"):
        comparison_figure([{"group": "x", "n": 1}])


def test_swing_up_times_are_the_first_step_below_threshold():
    costs = np.array([[1.0, 0.9, 0.4, 0.6, 0.1], [1.0, 1.0, 1.0, 1.0, 0.7], [0.2, 1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(swing_up_times(costs), [0.3, np.inf, 0.1])
    assert swing_up_times(costs[None]).shape == (1, 3)


def test_cartpole_presets_are_the_papers_experiments_with_one_search_setting():
    """Experiments 1-3 (paper section 5.1): the same five targets and budgets as the paper, Xi only in
    Experiment 1, and one policy-search setting for all three, so that their comparison is fair."""
    from spmt_rl.cli import PRESETS

    e1, e2, e3 = (PRESETS[f"cartpole-exp{k}"] for k in (1, 2, 3))
    for p in (e1, e2, e3):
        assert p.env_id == "SPMTCartPole-v0" and p.policy == "rbf" and p.horizon == 40
        assert sorted(p.training_targets) == [-1.0, -0.5, 0.0, 0.5, 1.0]
        assert p.agent_kwargs == e1.agent_kwargs
    assert e1.target_cov_diag == (0.1**2, 0.0, 0.0, 0.0)
    assert e2.target_cov_diag == e3.target_cov_diag == (0.0, 0.0, 0.0, 0.0)
    assert (e1.trials, e2.trials, e3.trials) == (20, 20, 10)
    assert not e1.independent and not e2.independent and e3.independent
    assert e1.agent_kwargs == {"policy_iters": 150, "policy_restarts": 1}
