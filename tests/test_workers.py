"""The policy-search objective split over worker processes: the same objective, reproducible, failures named."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.workers import ObjectiveWorkers, chunks


def test_chunks_are_contiguous_and_balanced():
    assert chunks(5, 2) == [slice(0, 3), slice(3, 5)]
    assert chunks(5, 3) == [slice(0, 2), slice(2, 4), slice(4, 5)]
    assert chunks(2, 4) == [slice(0, 1), slice(1, 2)]
    assert chunks(1, 2) == [slice(0, 1)]


def _objective_and_grad(fn, params):
    for p in params:
        p.grad = None
    loss = fn()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in params]


@pytest.fixture(scope="module")
def fitted(small_agent):
    """A small agent whose model is fitted, with a perturbed policy (so every parameter has a gradient)."""
    agent = small_agent(training_targets=[-0.5, 0.0, 0.5, 1.0, -1.0])
    agent.rollouts.append(agent._rollout(agent.training_targets[0], random_actions=True))
    agent.model.fit(*agent._dataset())
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in agent.policy.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return agent


@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compiled"])
def test_split_objective_is_the_chunked_sum_bit_for_bit_and_the_objective_to_rounding(fitted, compile):
    """Also with the compiled step: the workers compile the same code for their chunks as this process."""
    agent = fitted
    prop = agent.propagator(compile=compile)
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    targets = agent.target_states
    one, g_one = _objective_and_grad(lambda: agent.objective(prop)[0], params)

    def chunked():  # what the processes compute, added in chunk order, here in one process
        parts = [prop(agent.spec.start_mean, agent.spec.start_cov, targets[s]).cost_means.sum()
                 for s in chunks(len(targets), 2)]
        return (parts[0].detach() + parts[1].detach()) / len(targets), parts

    ref, parts = chunked()
    # the chunks' gradients are added chunk 0 first, as the workers' replies are
    g0 = torch.autograd.grad(parts[0], params)
    g1 = torch.autograd.grad(parts[1], params)
    g_ref = [(x + y) / len(targets) for x, y in zip(g0, g1, strict=True)]
    with ObjectiveWorkers(2, torch.get_num_threads()) as workers:
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, targets)
        split, g_split = _objective_and_grad(lambda: workers.objective(params), params)
        again, g_again = _objective_and_grad(lambda: workers.objective(params), params)
    assert split.item() == ref.item() == again.item()
    for a, b, c in zip(g_split, g_ref, g_again, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(a, c, rtol=0, atol=0)
    # against the one-process objective: equal up to the propagation's sensitivity to rounding
    torch.testing.assert_close(split, one, rtol=1e-8, atol=0)
    for a, b in zip(g_split, g_one, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-8 * b.abs().max().item())


def test_a_worker_error_comes_back_with_its_type_and_the_worker_traceback(fitted):
    agent = fitted
    prop = agent.propagator()
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    with ObjectiveWorkers(2, 1) as workers:
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, agent.target_states)
        with pytest.raises(ValueError) as info:
            workers.objective(params[:-1] if len(params) > 1 else params + params)  # wrong parameter list
        assert "policy-search worker" in "".join(getattr(info.value, "__notes__", []))
        # the worker survives its exception and serves the next evaluation
        loss = workers.objective(params)
        assert torch.isfinite(loss)


def test_a_dead_worker_is_a_clear_error(fitted):
    agent = fitted
    prop = agent.propagator()
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    workers = ObjectiveWorkers(2, 1)
    try:
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, agent.target_states)
        workers._procs[0].kill()
        workers._procs[0].wait()
        with pytest.raises(RuntimeError, match="worker process ended unexpectedly"):
            workers.objective(params)
    finally:
        workers.close()


def test_learn_with_two_workers_is_reproducible_and_resumes_exactly(small_agent, tmp_path):
    """The same seed and settings give the same run, and ``search_workers`` and ``threads`` are saved with it."""
    threads = torch.get_num_threads()
    kw = dict(search_workers=2, threads=threads, training_targets=[-0.5, 0.0, 0.5, 1.0])
    a = small_agent(tmp_path / "a", **kw).learn(n_trials=3)
    stop_after = lambda agent, event, info: not (event == "rollout" and info["trial"] == 1)  # noqa: E731
    small_agent(tmp_path / "b", **kw).learn(n_trials=3, callback=stop_after)
    b = SPMTPILCO.load(tmp_path / "b" / "checkpoint.pt", gym.make("SPMTCartPole-v0"), log_dir=tmp_path / "b",
                       progress=False)  # fmt: skip
    assert b.config.search_workers == 2 and b.config.threads == threads
    b.learn(n_trials=3)
    for r1, r2 in zip(a.rollouts, b.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert a.workers is None  # the workers ended with learn()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_search_workers_and_threads_must_be_positive_integers(small_agent, bad):
    for name in ("search_workers", "threads"):
        with pytest.raises((ValueError, TypeError), match=name):
            small_agent(**{name: bad})


def test_a_failure_in_the_agents_own_chunk_leaves_the_workers_in_step(fitted, monkeypatch):
    """The workers' replies are read even when the local chunk raises, so the next evaluation pairs up."""
    import spmt_rl.agents.workers as W

    agent = fitted
    prop = agent.propagator()
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    with ObjectiveWorkers(2, 1) as workers:
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, agent.target_states)
        good = workers.objective(params).item()
        real = W._chunk_cost

        def fail(*a, **k):
            raise torch.linalg.LinAlgError("local failure")

        monkeypatch.setattr(W, "_chunk_cost", fail)
        with pytest.raises(torch.linalg.LinAlgError):
            workers.objective(params)
        monkeypatch.setattr(W, "_chunk_cost", real)
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, agent.target_states)  # the next search
        assert workers.objective(params).item() == good
