"""Predictions that lose precision: reported when a covariance turns indefinite, and when one fails under the
sparse GP, the inducing-point matrix is jittered and the prediction tried again.

The failure itself (a moment-matching Cholesky that breaks on an indefinite propagated covariance) comes
from a kernel matrix singular to machine precision; here it is forced where the agent predicts, so that
every path is exercised: the prediction, the policy search's start, a whole trial and a checkpoint.
"""

import warnings

import numpy as np
import pytest
import torch
from helpers import DT

from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.model_health import FALLBACK_INDUCING_JITTER, check_definite
from spmt_rl.agents.search import optimize_policy


@pytest.fixture
def sparse_agent(small_agent, tmp_path):
    """A small agent after 3 trials with 24 transitions, past its sparse threshold (12 inducing inputs)."""
    agent = small_agent(tmp_path, sparse_threshold=10, num_inducing=12).learn(n_trials=3)
    assert agent.model.is_sparse and agent.model.inducing_jitter == 0.0
    return agent


def _fail_without_jitter(monkeypatch, always=False):
    """Make every propagation raise a LinAlgError while the model has no inducing jitter (or always)."""
    original = SPMTPILCO.propagator
    calls = {"failed": 0}

    def propagator(self, compile=False):
        prop = original(self, compile)
        if not (always or self.model.inducing_jitter == 0):
            return prop

        def broken(*args, **kwargs):
            calls["failed"] += 1
            torch.linalg.cholesky(-torch.eye(2, dtype=DT))

        return broken

    monkeypatch.setattr(SPMTPILCO, "propagator", propagator)
    return calls


def _params(agent):
    return [p.detach().clone() for p in agent.policy.parameters()]


def test_a_failed_prediction_is_repeated_with_the_jitter_and_gives_its_exact_result(sparse_agent, monkeypatch):
    targets = np.array([[-0.5], [0.5]])
    sparse_agent.model.inducing_jitter = FALLBACK_INDUCING_JITTER
    expected = sparse_agent.predict_trajectory(targets)
    sparse_agent.model.inducing_jitter = 0.0
    calls = _fail_without_jitter(monkeypatch)
    with pytest.warns(RuntimeWarning, match="a prediction failed under the sparse GP model"):
        got = sparse_agent.predict_trajectory(targets)
    assert calls["failed"] == 1 and sparse_agent.model.inducing_jitter == FALLBACK_INDUCING_JITTER
    for name, value in expected.items():
        np.testing.assert_array_equal(got[name], value)
    with warnings.catch_warnings():  # the jitter stays: no second warning, no second failure
        warnings.simplefilter("error")
        sparse_agent.predict_trajectory(targets)
    assert calls["failed"] == 1


def test_a_prediction_that_fails_with_the_jitter_too_raises(sparse_agent, monkeypatch):
    _fail_without_jitter(monkeypatch, always=True)
    with pytest.warns(RuntimeWarning, match="singular"), pytest.raises(torch.linalg.LinAlgError):
        sparse_agent.predict_trajectory([0.0])
    with pytest.raises(torch.linalg.LinAlgError):  # already jittered: raised at once
        sparse_agent.predict_trajectory([0.0])


def test_a_full_gp_is_left_alone_and_the_error_raised(learned, monkeypatch):
    agent, _ = learned
    assert not agent.model.is_sparse
    _fail_without_jitter(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(torch.linalg.LinAlgError):
            agent.predict_trajectory([0.0])
    assert agent.model.inducing_jitter == 0.0


def test_a_search_that_cannot_evaluate_its_start_is_repeated_with_the_jitter(sparse_agent, monkeypatch):
    start = _params(sparse_agent)
    sparse_agent.model.inducing_jitter = FALLBACK_INDUCING_JITTER
    expected = optimize_policy(sparse_agent, max_iter=2)
    expected_params = _params(sparse_agent)
    with torch.no_grad():
        for p, v in zip(sparse_agent.policy.parameters(), start, strict=True):
            p.copy_(v)
    sparse_agent.model.inducing_jitter = 0.0
    _fail_without_jitter(monkeypatch)
    with pytest.warns(RuntimeWarning) as record:
        got = optimize_policy(sparse_agent, max_iter=2)
    messages = [str(w.message) for w in record]
    assert any("policy search stopped early: linear algebra failed" in m for m in messages)
    assert any(m.startswith("the starting point of the policy search failed under the sparse GP") for m in messages)
    assert got["objective"] == expected["objective"] and got["trace"] == expected["trace"]
    assert got["iterations"] == expected["iterations"]
    assert got["evaluations"] == expected["evaluations"] + 1  # the failed start counts
    for p, q in zip(_params(sparse_agent), expected_params, strict=True):
        assert torch.equal(p, q)


def test_a_trial_goes_on_records_the_jitter_and_the_checkpoint_keeps_it(sparse_agent, monkeypatch):
    agent = sparse_agent
    log_dir = agent.log_dir
    assert all("inducing_jitter" not in rec for rec in agent.history)  # a run that never failed
    _fail_without_jitter(monkeypatch)
    with pytest.warns(RuntimeWarning, match="singular"):
        agent.learn(n_trials=4)
    rec = agent.history[-1]
    assert rec["trial"] == 3 and rec["inducing_jitter"] == FALLBACK_INDUCING_JITTER
    assert np.isfinite(rec["policy_objective"]) and np.isfinite(rec["predicted_cost_sums"]).all()
    monkeypatch.undo()
    loaded = SPMTPILCO.load(log_dir / "checkpoint.pt", agent.env, progress=False)
    assert loaded.model.inducing_jitter == FALLBACK_INDUCING_JITTER
    for a, b in zip(loaded.model.factors(), agent.model.factors(), strict=True):
        assert torch.equal(a, b)


def test_indefinite_predicted_covariances_are_measured_and_reported():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 5, 4, 4))
    psd = A @ A.transpose(0, 1, 3, 2) + 1e-3 * np.eye(4)
    eig = np.linalg.eigvalsh(psd)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = check_definite(psd, trial=7)
        assert got == pytest.approx((eig[..., 0] / eig[..., -1]).min(), rel=1e-12)
        assert check_definite(np.zeros((2, 4, 4)), trial=7) == 0.0  # a deterministic state
        assert check_definite(np.diag([1.0, -1e-10]), trial=7) == pytest.approx(-1e-10)  # round-off: quiet
        # a state held at a fixed point: its covariance vanishes (1e-10 beside 0.9 at an earlier step), and its
        # round-off is measured against 1e-9 of the largest, not against its own 1e-20 (which gave -1e10)
        held = np.stack([np.diag([0.9, 0.5]), np.diag([3e-10, -1e-20]), np.diag([1e-20, -1e-20])])
        assert check_definite(held, trial=7) == pytest.approx(-1e-20 / 0.9e-9)
    bad = psd.copy()
    bad[1, 2] = np.diag([192.0, 1.0, 1.0, -0.0067])  # as seen under a sparse GP with a singular K_mm
    with pytest.warns(RuntimeWarning, match=r"trial 7: a predicted state covariance is indefinite \(smallest "
                                            r"eigenvalue -3\.5e-05 times its largest\)"):
        assert check_definite(bad, trial=7) == pytest.approx(-0.0067 / 192)


def test_every_policy_trial_records_how_definite_its_prediction_is(learned):
    agent, _ = learned
    recs = [r for r in agent.history if r["kind"] == "policy"]
    assert recs and all(r["predicted_cov_min_eig"] > 0 for r in recs)
    assert all("predicted_cov_min_eig" not in r for r in agent.history if r["kind"] == "random")


@pytest.mark.slow  # worker processes; the retry itself is checked in one process above
def test_with_worker_processes_the_repeated_search_is_the_search_under_the_jittered_model(small_agent, tmp_path,
                                                                                          monkeypatch):
    """The retry sends the jittered factors to the workers: the trial is the one a run jittered from the
    start of that trial would have had, bit for bit."""
    from spmt_rl.agents.workers import ObjectiveWorkers

    kw = dict(sparse_threshold=10, num_inducing=12, search_workers=2, training_targets=[-0.5, 0.0, 0.5, 1.0])
    reference = small_agent(tmp_path / "a", **kw).learn(n_trials=3)
    agent = small_agent(tmp_path / "b", **kw).learn(n_trials=3)
    original = ObjectiveWorkers.objective

    def objective(self, params):
        if agent.model.inducing_jitter == 0:
            torch.linalg.cholesky(-torch.eye(2, dtype=DT))
        return original(self, params)

    monkeypatch.setattr(ObjectiveWorkers, "objective", objective)
    with pytest.warns(RuntimeWarning, match="singular"):
        agent.learn(n_trials=4)
    monkeypatch.undo()
    fit = reference.model.fit  # the reference: the same trial with the jitter set right after the model fit

    def fit_then_jitter(*args, **kwargs):
        out = fit(*args, **kwargs)
        reference.model.inducing_jitter = FALLBACK_INDUCING_JITTER
        return out

    monkeypatch.setattr(reference.model, "fit", fit_then_jitter)
    reference.learn(n_trials=4)
    got, want = agent.history[-1], reference.history[-1]
    assert got["inducing_jitter"] == want["inducing_jitter"] == FALLBACK_INDUCING_JITTER
    assert got["policy_objective"] == want["policy_objective"]
    assert got["policy_search_traces"] == want["policy_search_traces"]
    assert got["policy_evaluations"] == want["policy_evaluations"] + 1
    assert got["cost_sum"] == want["cost_sum"]
    for p, q in zip(_params(agent), _params(reference), strict=True):
        assert torch.equal(p, q)
    with torch.no_grad():  # and the jitter matters here: stale factors in the workers would have shown
        jittered = reference.objective()[0].item()
        reference.model.inducing_jitter = 0.0
        assert reference.objective()[0].item() != jittered
