"""SPMT-PILCO: policies, propagation against Monte Carlo, objective gradient, target selection,
save/load, resuming, TensorBoard tags."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import spmt_rl  # noqa: F401
from spmt_rl.agents.policies import AffinePolicy, PolicyFeatures, RBFPolicy, make_policy
from spmt_rl.agents.propagation import Propagator
from spmt_rl.agents.spmt_pilco import SPMTPILCO
from spmt_rl.data import gp_inputs, transition_dataset
from spmt_rl.envs.cartpole import SPMTCartPoleEnv
from spmt_rl.gp import GPModel

DT = torch.float64
SPEC = SPMTCartPoleEnv().goal_spec
XI = torch.diag(torch.tensor([0.01, 0.0, 0.0, 0.0], dtype=DT))


@pytest.fixture(scope="module")
def cartpole_gp():
    env = SPMTCartPoleEnv()
    rng = np.random.default_rng(0)
    S, A, S1 = [], [], []
    for k in range(3):
        obs, _ = env.reset(seed=k)
        for _ in range(40):
            a = rng.uniform(-1, 1, 1)
            nxt, *_ = env.step(a)
            S.append(obs["observation"])
            A.append(a)
            S1.append(nxt["observation"])
            obs = nxt
    X, Y = transition_dataset(np.array(S), np.array(A), np.array(S1), SPEC)
    gp = GPModel(6, 4)
    gp.fit(X, Y)
    return gp


def targets_state(taus):
    return torch.tensor(SPEC.target_state(np.asarray(taus, dtype=float).reshape(-1, 1)))


def rbf_policy(num_basis=20, seed=0, lengthscale_scale=1.0):
    g = torch.Generator().manual_seed(seed)
    feat = PolicyFeatures(SPEC)
    x0 = 0.1 * torch.randn(200, 4, generator=g, dtype=DT)
    xi = targets_state([-0.5, 0.5])
    samples = feat(x0, xi[torch.randint(0, 2, (200,), generator=g)])
    pol = make_policy("rbf", feat, num_basis=num_basis, centre_samples=samples,
                      generator=g)  # fmt: skip
    with torch.no_grad():
        pol.raw_lengthscale.copy_(pol.lengthscale_constraint.inverse_transform(pol.lengthscale * lengthscale_scale))
    return pol


def test_sat_squash_policy_acts_within_bounds_and_round_trips(tmp_path):
    """``squash="sat"`` (PILCO's gSat) reaches the config, the policy and a saved checkpoint."""
    env = gym.make("SPMTCartPole-v0")
    agent = SPMTPILCO(env, [0.0], policy="affine", horizon=5, squash="sat", progress=False)
    assert agent.policy.squash == "sat"
    with torch.no_grad():
        agent.policy.b.fill_(math.pi / 2)
    u = agent.act(np.zeros(4), np.array([0.0]))
    np.testing.assert_allclose(u, [SPEC.action_bound[0]])
    agent.save(tmp_path / "a.pt")
    assert SPMTPILCO.load(tmp_path / "a.pt", env).policy.squash == "sat"
    with pytest.raises(ValueError, match="squash"):
        SPMTPILCO(env, [0.0], squash="tanh", progress=False)
    with pytest.raises(ValueError, match="policy_restarts"):
        SPMTPILCO(env, [0.0], policy_restarts=-1, progress=False)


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


def monte_carlo(policy, gp, taus, horizon, n=20000, seed=1, start_cov=SPEC.start_cov):
    """Particles through the same policy and GP: each step draws delta ~ N(mean(x, u), var(x, u)) and a target.

    Independent draws per step and particle are the assumption moment matching makes too (the GP's
    uncertainty enters every step as fresh variance); the two then differ only by the Gaussian
    approximation of the state distribution.
    """
    g = torch.Generator().manual_seed(seed)
    xi = targets_state(taus)
    means, sds = [], []
    for b in range(len(taus)):
        chol = torch.linalg.cholesky(torch.tensor(start_cov))
        x = torch.tensor(SPEC.start_mean) + torch.randn(n, 4, generator=g, dtype=DT) @ chol.T
        m, s = [], []
        for _ in range(horizon):
            # Eq. 11 treats the target as independent of the state at every step: a fresh draw per step
            tau = xi[b] + torch.randn(n, 4, generator=g, dtype=DT) @ XI.sqrt()
            with torch.no_grad():
                u = policy.act(x, tau)
            mu, var = gp.predict(gp_inputs(x.numpy(), u.numpy(), SPEC))
            x = x + mu + var.sqrt() * torch.randn(n, 4, generator=g, dtype=DT)
            m.append(x.mean(0))
            s.append(x.std(0))
        means.append(torch.stack(m))
        sds.append(torch.stack(s))
    return torch.stack(means), torch.stack(sds)


@pytest.mark.parametrize("kind, seed", [("affine", 1), ("affine", 2), ("rbf", 0)])
def test_propagation_matches_monte_carlo(cartpole_gp, kind, seed):
    """Documented tolerance: while every state sd stays below 0.7 (asserted: the regime tested),
    |mean difference| < 0.05 MC sd and sd within 10 % over 8 steps.

    Moment matching is exact per transform but replaces the state distribution by a Gaussian at every
    step; once that distribution is wide against the GP's lengthscales (velocity sd of order 1 or more,
    through a GP fitted to 120 random transitions) the two drift apart (0.1-0.9 sd after 8 steps in
    a scan of gains and seeds), a known property of PILCO's approximation rather than of this code.
    """
    g = torch.Generator().manual_seed(seed)
    if kind == "affine":
        policy = AffinePolicy(PolicyFeatures(SPEC), init_scale=0.1, generator=g)
    else:
        policy = rbf_policy(seed=seed, lengthscale_scale=3.0)
        with torch.no_grad():  # a gentle RBF controller: pseudo-targets of order 0.01
            policy.targets.mul_(0.1)
    taus, H, start_cov = [-0.5, 0.5], 8, 0.03**2 * np.eye(4)
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, H)
    with torch.no_grad():
        traj = prop(SPEC.start_mean, start_cov, targets_state(taus))
    mc_mean, mc_sd = monte_carlo(policy, cartpole_gp, taus, H, start_cov=start_cov)
    assert mc_sd.max() < 0.7
    mm_mean = traj.means[:, 1:]
    mm_sd = traj.covs[:, 1:].diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((mm_mean - mc_mean).abs() / mc_sd).max() < 0.05
    ratio = mm_sd / mc_sd
    assert ratio.min() > 0.9 and ratio.max() < 1.1, ratio
    assert traj.cost_means.shape == (2, H) and ((traj.cost_means >= 0) & (traj.cost_means <= 1)).all()


def test_propagation_batched_equals_looped(cartpole_gp):
    """Targets as a batch dimension give the per-target results.

    Not bit-identical: the kernel blocks its GEMMs by batch size, and the model-uncertainty term
    ``s^2 - tr(W Q)`` cancels with ``W = (K + n^2 I)^{-1}`` of condition number ~1e7 here, which turns
    rounding-order differences into absolute differences of up to ~2e-6 in the state covariances after
    5 steps (tolerance 1e-5 absolute, 1e-4 relative); a real error would be of order one.
    """
    policy = rbf_policy()
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, 5)
    taus = [-1.0, 0.0, 0.7]
    with torch.no_grad():
        batched = prop(SPEC.start_mean, SPEC.start_cov, targets_state(taus))
        for b, tau in enumerate(taus):
            single = prop(SPEC.start_mean, SPEC.start_cov, targets_state([tau]))
            torch.testing.assert_close(single.means[0], batched.means[b], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(single.covs[0], batched.covs[b], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(single.cost_means[0], batched.cost_means[b], rtol=1e-4, atol=1e-5)


def test_objective_gradient_matches_finite_differences(cartpole_gp):
    """dJ/dtheta by autograd against central differences, for every policy parameter tensor.

    Rounding noise in J must be small against ``h * |dJ|`` for central differences to mean anything.
    The fitted GP's ``W = (K + n^2 I)^{-1}`` has condition number ~1e7, which puts ~1e-7 relative
    noise into J; here the GP's noise variances are raised 100x (condition ~1e5) so that h = 1e-3
    gives differences accurate to ~1e-4. A cost width of 2 m makes the cost sensitive where the
    pendulum hangs. (Autograd through the custom kernel is also checked against plain autograd and by
    gradcheck in the moments tests.)
    """
    from spmt_rl.envs.cartpole import cartpole_spec
    from spmt_rl.moments import gp_factors

    spec = cartpole_spec(cost_width=2.0)
    gp = cartpole_gp
    factors = gp_factors(gp.train_inputs, gp.train_targets, gp.lengthscales, gp.signal_var, 100 * gp.noise_var)
    policy = rbf_policy(num_basis=5)
    with torch.no_grad():
        policy.targets.mul_(10.0)
    prop = Propagator(spec, policy, factors, XI, 6)
    xi = targets_state([-0.5, 0.5])

    def J():
        return prop(spec.start_mean, spec.start_cov, xi).cost_means.sum(-1).mean()

    policy.zero_grad()
    J().backward()
    rng = np.random.default_rng(0)
    for p in policy.parameters():
        for _ in range(3):
            idx = tuple(int(rng.integers(s)) for s in p.shape)
            h = 1e-3
            with torch.no_grad():
                p[idx] += h
                jp = J().item()
                p[idx] -= 2 * h
                jm = J().item()
                p[idx] += h
            fd = (jp - jm) / (2 * h)
            assert p.grad[idx].item() == pytest.approx(fd, rel=2e-3, abs=1e-5)


# ----------------------------------------------------------------------------- the agent
def small_agent(tmp_path=None, **kw):
    env = gym.make("SPMTCartPole-v0")
    cfg = dict(training_targets=[-0.5, 0.0, 0.5], target_cov=XI.numpy(), horizon=8, num_basis=10, policy_iters=2,
               gp_iters=20, seed=0, progress=False)  # fmt: skip
    cfg.update(kw)
    return SPMTPILCO(env, log_dir=tmp_path, **cfg)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    agent = small_agent(run).learn(n_trials=3)
    return agent, run


def test_learn_collects_data_and_history(learned):
    agent, _ = learned
    assert len(agent.rollouts) == 3 and [h["kind"] for h in agent.history] == ["random", "policy", "policy"]
    assert all(r["states"].shape == (8, 4) and r["actions"].shape == (8, 1) for r in agent.rollouts)
    assert all(np.abs(r["actions"]).max() <= 1 for r in agent.rollouts)
    h = agent.history[-1]
    assert len(h["utilities"]) == 3 and len(h["predicted_cost_sums"]) == 3


def test_tensorboard_tags_are_written(learned):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, run = learned
    acc = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ["rollout/cost_sum", "rollout/predicted_cost_sum", "rollout/target", "model/nll",
                "policy/objective", "policy/lbfgs_iterations", "time/model_fit_s", "time/policy_search_s",
                "targets/utility/0", "model/noise/x", "model/lengthscales/x/sin(theta)",
                "rollout/predicted_cost_sum/target_2"]:  # fmt: skip
        assert tag in tags, tag
    assert "rollout/predicted_vs_incurred" in acc.Tags()["images"]
    assert "config/text_summary" in acc.Tags()["tensors"]


def test_restart_objectives_are_logged(learned):
    from spmt_rl.agents.logging import log_trial

    agent, _ = learned

    class Writer:
        def __init__(self):
            self.scalars = {}

        def add_scalar(self, tag, value, step):
            self.scalars[tag] = (value, step)

    w = Writer()
    rec = {**agent.history[-1], "policy_restart_objectives": [3.0, 2.5]}
    log_trial(w, agent, rec, None)
    assert w.scalars["policy/restart_objective/0"] == (3.0, rec["trial"])
    assert w.scalars["policy/restart_objective/1"] == (2.5, rec["trial"])


def test_save_load_round_trip_gives_identical_predictions(learned, tmp_path):
    agent, _ = learned
    agent.save(tmp_path / "agent.pt")
    env = gym.make("SPMTCartPole-v0")
    loaded = SPMTPILCO.load(tmp_path / "agent.pt", env, progress=False)
    obs, _ = env.reset(seed=3, options={"target": 0.3})
    np.testing.assert_array_equal(agent.predict(obs)[0], loaded.predict(obs)[0])
    a, b = agent.predict_trajectory([0.3, -1.0]), loaded.predict_trajectory([0.3, -1.0])
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_interrupted_learn_resumes_exactly(tmp_path):
    full = small_agent(tmp_path / "full").learn(n_trials=3)
    stop_after = lambda agent, event, info: not (event == "rollout" and info["trial"] == 1)  # noqa: E731
    small_agent(tmp_path / "cut").learn(n_trials=3, callback=stop_after)
    resumed = SPMTPILCO.load(tmp_path / "cut" / "checkpoint.pt", gym.make("SPMTCartPole-v0"),
                             log_dir=tmp_path / "cut", progress=False)  # fmt: skip
    assert len(resumed.rollouts) == 2
    resumed.learn(n_trials=3)
    for r1, r2 in zip(full.rollouts, resumed.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])


def test_target_selection_strategies(learned):
    agent, _ = learned
    covs = agent.predict_trajectory(agent.training_targets)["state_cov"]
    u = agent.target_utilities(covs)
    np.testing.assert_allclose(u, np.linalg.det(covs[:, 1:]).sum(-1))
    counts = np.zeros(3)
    for _ in range(3000):
        counts[agent.select_target(0, covs)[0]] += 1
    np.testing.assert_allclose(counts / 3000, u / u.sum(), atol=0.04)
    rr = small_agent(target_selection="round_robin")
    assert [rr.select_target(t)[0] for t in range(4)] == [0, 1, 2, 0]


def test_restarts_keep_the_best_search(learned):
    """``policy_restarts`` perturbs the best parameters, searches again and keeps the lowest objective."""
    agent, _ = learned
    state = {k: v.clone() for k, v in agent.policy.state_dict().items()}
    saved = agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters
    agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters = 2, 0.3, 3
    try:
        out = agent.search_policy()
        objs = out["restart_objectives"]
        assert len(objs) == 3 and out["objective"] == min(objs)
        with torch.no_grad():
            now = agent.objective()[0].item()
        assert now == pytest.approx(out["objective"], rel=1e-9)  # no-grad path: other summation order
        assert out["iterations"] <= 9 and out["evaluations"] >= 3
    finally:
        agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters = saved
        agent.policy.load_state_dict(state)


def test_non_finite_objective_restores_parameters(learned, monkeypatch):
    agent, _ = learned
    before = [p.detach().clone() for p in agent.policy.parameters()]
    calls = {"n": 0}
    original = SPMTPILCO.objective

    def flaky(self, prop=None):
        calls["n"] += 1
        loss, traj = original(self, prop)
        return (loss * float("nan") if calls["n"] > 1 else loss), traj

    monkeypatch.setattr(SPMTPILCO, "objective", flaky)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        agent.optimize_policy(max_iter=3)
    for p, q in zip(agent.policy.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), q)


def test_failed_factorisation_in_search_restores_parameters(learned, monkeypatch):
    """A line-search trial point whose prediction breaks a Cholesky ends the search cleanly (seen on the
    arm: an exploding affine policy), like a non-finite objective."""
    agent, _ = learned
    before = [p.detach().clone() for p in agent.policy.parameters()]
    calls = {"n": 0}
    original = SPMTPILCO.objective

    def breaking(self, prop=None):
        calls["n"] += 1
        if calls["n"] > 1:
            torch.linalg.cholesky(-torch.eye(2, dtype=DT))
        return original(self, prop)

    monkeypatch.setattr(SPMTPILCO, "objective", breaking)
    with pytest.warns(RuntimeWarning, match="linear algebra failed"):
        out = agent.optimize_policy(max_iter=3)
    assert out["evaluations"] == 2
    for p, q in zip(agent.policy.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), q)


@pytest.mark.parametrize(
    "kw, err, match",
    [
        (dict(training_targets=[2.0]), ValueError, r"\[-1.5"),
        (dict(training_targets=[]), ValueError, "empty"),
        (dict(target_cov=np.eye(3)), ValueError, "target_cov"),
        (dict(target_selection="best"), ValueError, "target_selection"),
        (dict(policy="mlp"), ValueError, "unknown policy"),
    ],
)
def test_bad_agent_arguments(kw, err, match):
    with pytest.raises(err, match=match):
        small_agent(**kw)


def test_corrupt_checkpoint_raises(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        SPMTPILCO.load(bad, gym.make("SPMTCartPole-v0"))
    torch.save({"format": 99}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format"):
        SPMTPILCO.load(tmp_path / "old.pt", gym.make("SPMTCartPole-v0"))


def test_cli_train_evaluate_and_resume(tmp_path):

    from spmt_rl.cli import main

    run = tmp_path / "run"
    assert main(["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--trials", "2", "--no-progress"]) == 0
    assert (run / "checkpoint.pt").exists() and (run / "preset.json").exists()
    assert main(["evaluate", str(run), "--rollouts", "2"]) == 0
    out = json.loads((run / "evaluation.json").read_text())
    assert set(out["targets"]) == {"-0.50", "+0.50"}
    assert all(0 <= r["mean_cost_per_step"] <= 1 for r in out["targets"].values())
    # the paper's protocol: 31 test targets, figures, results.json, and the report beside the paper
    assert main(["evaluate", str(run), "--rollouts", "2", "--generalisation"]) == 0
    res = json.loads((run / "results.json").read_text())
    assert len(res["generalisation"]["mean_cost_per_step"]) == 31 and res["trials"] == 2
    assert 0 <= res["mean_cost_covered"] <= res["max_cost_covered"] <= 1
    for name in ("figure3.png", "figure4.png", "filmstrip_tau+0.3.png"):
        assert (run / "figures" / name).stat().st_size > 1000
    from spmt_rl.cli import report

    table = report([run], figure=tmp_path / "cmp" / "figure3_all.png")
    assert (tmp_path / "cmp" / "figure3_all.png").stat().st_size > 1000
    assert res["name"] in table and "0.2399" not in table  # a tiny preset has no paper numbers
    # the run is named by its directory and carries the agent's settings, which tell experiments apart
    assert res["name"] == "run" and res["preset"] == "cartpole-tiny" and "seed" not in res["config"]
    cfg = SPMTPILCO.load(run / "checkpoint.pt", gym.make("SPMTCartPole-v0")).config
    assert res["config"]["policy_iters"] == cfg.policy_iters
    assert "cartpole-tiny" in table.split("experiment")[-1]  # the pooled table
    assert main(["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--trials", "3", "--no-progress"]) == 0
    assert len(SPMTPILCO.load(run / "checkpoint.pt", gym.make("SPMTCartPole-v0")).rollouts) == 3


def test_preset_env_kwargs_reach_training_and_evaluation(tmp_path, monkeypatch):
    """A preset's ``env_kwargs`` build the env of training (the agent's cost comes from its spec) and of
    the evaluation."""
    from dataclasses import replace

    from spmt_rl import cli

    monkeypatch.setitem(cli.PRESETS, "tiny-wide", replace(cli.PRESETS["cartpole-tiny"], env_kwargs={"cost_width": 0.5}))
    run = tmp_path / "run"
    agent = cli.train("tiny-wide", run, trials=2, progress=False)
    assert agent.spec.cost_width == 0.5
    assert json.loads((run / "preset.json").read_text())["env_kwargs"] == {"cost_width": 0.5}
    seen = []
    original = cli._make_env
    monkeypatch.setattr(cli, "_make_env", lambda env_id, **kw: seen.append(kw) or original(env_id, **kw))
    cli.evaluate(run, rollouts=2)
    assert seen == [{"cost_width": 0.5}]


def _reference_step(prop: Propagator, m, S, xi):
    """One step as the plain composition of the public contract functions (checked, general joins)."""
    from spmt_rl.moments import (
        cross_cov,
        gp_moments_from_factors,
        join,
        marginal,
        sat_moments,
        sin_moments,
        state_target_joint,
        trig_moments,
    )

    squash = sat_moments if prop.policy.squash == "sat" else sin_moments
    spec, D, F, A = prop.spec, prop.spec.state_dim, prop.spec.action_dim, len(prop.spec.angle_dims)
    ang, plain = list(spec.angle_dims), list(spec.non_angle_dims)
    trig_x = [2 * D + j for j in range(2 * A)]
    trig_d = [2 * D + 2 * A + j for j in range(2 * A)]
    z, Z, _ = state_target_joint(m, S, xi, prop.target_cov, solved_cross=True)
    Mt, Vt, Jt = trig_moments(z, Z, ang + [D + a for a in ang], solved_cross=True)
    z, Z = join(z, Z, Mt, Vt, Jt)
    pidx = plain + trig_x + [D + i for i in plain] + trig_d
    Mv, Vv, Jv = prop.policy.pre_squash_moments(*marginal(z, Z, pidx))
    z, Z = join(z, Z, Mv, Vv, Jv, pidx)
    vidx = list(range(2 * D + 4 * A, 2 * D + 4 * A + F))
    Mu, Vu, Ju = squash(*marginal(z, Z, vidx), list(range(F)), prop.policy.u_max, solved_cross=True)
    z, Z = join(z, Z, Mu, Vu, Ju, vidx)
    gidx = plain + trig_x + [i + F for i in vidx]
    f = prop.factors
    Md, Vd, Jd = gp_moments_from_factors(*marginal(z, Z, gidx), *f, solved_cross=True)
    C = cross_cov(Z, Jd, gidx)[..., :D, :]
    S1 = S + Vd + C + C.mT
    return m + Md, 0.5 * (S1 + S1.mT)


@pytest.mark.parametrize("kind, squash", [("affine", "sin"), ("rbf", "sin"), ("affine", "sat"), ("rbf", "sat")])
def test_fast_step_equals_composition_of_public_transforms(cartpole_gp, kind, squash):
    """The propagator's hand-joined step (unchecked kernels, direct cross-covariances, one trig per step
    shared with the cost) gives what the general contract functions give, values and gradients."""
    from spmt_rl.moments import join, saturating_cost, trig_moments

    g = torch.Generator().manual_seed(3)
    policy = AffinePolicy(PolicyFeatures(SPEC), init_scale=0.3, generator=g) if kind == "affine" else rbf_policy()
    policy.squash = squash
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, 3)
    xi = targets_state([-0.5, 0.2, 0.8])
    m0 = torch.tensor(SPEC.start_mean).expand(3, 4)
    S0 = torch.tensor(SPEC.start_cov).expand(3, 4, 4) + 0.01 * torch.eye(4, dtype=DT)
    centre = prop.cost_centre(xi)
    weight = torch.tensor(SPEC.cost_weight, dtype=DT) / SPEC.cost_width**2

    def ref_cost(m, S):
        am, aS = join(m, S, *trig_moments(m, S, list(SPEC.angle_dims), solved_cross=True))
        return saturating_cost(am, aS, centre, weight)[:2]

    m_f, S_f, ec_f, vc_f = prop.step(m0, S0, xi, centre=centre)
    m_r, S_r = _reference_step(prop, m0, S0, xi)
    ec_r, vc_r = ref_cost(m0, S0)
    for a, b in ((m_f, m_r), (S_f, S_r), (ec_f, ec_r), (vc_f, vc_r)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    # gradients of a scalar of the outputs with respect to the policy parameters
    params = list(policy.parameters())
    lf = m_f.square().sum() + S_f.sum() + ec_f.sum()
    lr = m_r.square().sum() + S_r.sum() + ec_r.sum()
    for gf, gr in zip(torch.autograd.grad(lf, params), torch.autograd.grad(lr, params), strict=True):
        torch.testing.assert_close(gf, gr, rtol=1e-8, atol=1e-12)
    # the whole trajectory's costs: x_1..x_H, the last one from the separate augmentation
    traj = prop(SPEC.start_mean, SPEC.start_cov, xi)
    m, S = torch.tensor(SPEC.start_mean).expand(3, 4), torch.tensor(SPEC.start_cov).expand(3, 4, 4)
    for t in range(3):
        m, S = _reference_step(prop, m, S, xi)
        torch.testing.assert_close(traj.cost_means[:, t], ref_cost(m, S)[0], rtol=1e-9, atol=1e-12)


def test_cli_independent_controllers_nearest_target(tmp_path):
    """Experiment 3's plumbing: one single-target agent per training target in its own sub-run, each
    resumable, tested with the controller of the nearest training target."""
    from spmt_rl.cli import main

    run = tmp_path / "exp3"
    argv = ["train", "--preset", "cartpole-tiny-independent", "--run-dir", str(run), "--no-progress"]
    assert main(argv) == 0
    subs = sorted(p.name for p in run.iterdir() if p.is_dir())
    assert subs == ["target+0.50", "target-0.50"]
    env = gym.make("SPMTCartPole-v0")
    for name, tau in (("target-0.50", -0.5), ("target+0.50", 0.5)):
        a = SPMTPILCO.load(run / name / "checkpoint.pt", env)
        assert a.training_targets.tolist() == [[tau]] and len(a.rollouts) == 2
    assert main(["evaluate", str(run), "--rollouts", "2", "--generalisation"]) == 0
    res = json.loads((run / "results.json").read_text())
    assert res["trials"] == 4 and res["training_targets"] == [-0.5, 0.5]
    assert set(json.loads((run / "evaluation.json").read_text())["targets"]) == {"-0.50", "+0.50"}
