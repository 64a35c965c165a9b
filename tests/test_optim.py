"""The guarded L-BFGS helper shared by the GP fit and the policy search."""

import pytest
import torch

from spmt_rl.optim import minimize_lbfgs

DT = torch.float64


def rosenbrock(x):
    return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2


def test_minimises_and_counts_iterations_and_evaluations():
    x = torch.tensor([-1.2, 1.0], dtype=DT, requires_grad=True)
    seen = []
    res = minimize_lbfgs([x], lambda: rosenbrock(x), max_iter=200, tolerance_grad=1e-10, tolerance_change=1e-14,
                         on_eval=lambda it, best: seen.append((it, best)))  # fmt: skip
    torch.testing.assert_close(x.detach(), torch.ones(2, dtype=DT), atol=1e-6, rtol=0)
    assert res.stopped is None and res.loss < 1e-12 and res.loss == rosenbrock(x).item()
    assert 0 < res.iterations <= 200 and res.evaluations == len(seen) >= res.iterations
    assert [b for _, b in seen] == sorted((b for _, b in seen), reverse=True)  # the best only improves
    assert seen[-1][0] <= res.iterations  # the count so far at each evaluation


@pytest.mark.parametrize("failure, match", [("nan", "non-finite loss"), ("grad", "non-finite gradient"),
                                            ("raise", "the model broke")])  # fmt: skip
def test_a_bad_trial_point_restores_the_best_parameters(failure, match):
    x = torch.tensor([3.0, -2.0], dtype=DT, requires_grad=True)
    calls = {"n": 0, "best": None}

    def loss_fn():
        calls["n"] += 1
        value = (x**2).sum()
        if calls["n"] == 1:
            calls["best"] = (x.detach().clone(), value.item())
        if calls["n"] > 1:  # every point after the first is unusable
            if failure == "nan":
                return value * float("nan")
            if failure == "grad":
                return value + torch.sqrt(x[0] - x[0])  # finite value, infinite gradient
            raise torch.linalg.LinAlgError("the model broke")
        return value

    with pytest.warns(RuntimeWarning, match=f"test search stopped early: .*{match}.*restored the best parameters"):
        res = minimize_lbfgs([x], loss_fn, max_iter=5, tolerance_grad=1e-9, tolerance_change=1e-12,
                             catch=(torch.linalg.LinAlgError,), catch_reason="the model broke", name="test search")
    assert match in res.stopped and res.evaluations == 2 and res.loss == calls["best"][1]
    torch.testing.assert_close(x.detach(), calls["best"][0], atol=0, rtol=0)


def test_uncaught_exceptions_propagate():
    x = torch.zeros(1, dtype=DT, requires_grad=True)

    def loss_fn():
        raise KeyError("a bug, not a bad trial point")

    with pytest.raises(KeyError):
        minimize_lbfgs([x], loss_fn, max_iter=3, tolerance_grad=1e-9, tolerance_change=1e-12)
    with pytest.raises(ValueError, match="at least one parameter"):
        minimize_lbfgs([], loss_fn, max_iter=3, tolerance_grad=1e-9, tolerance_change=1e-12)


def _ill_conditioned(x):
    """A quadratic with condition number 1e4: L-BFGS improves it by ever smaller steps."""
    c = torch.logspace(0, 4, x.shape[0], dtype=DT)
    return 1 + (c * x.square()).sum()


def test_a_stalled_search_ends_at_the_iteration_the_rule_names():
    """With ``stall_rtol`` the search is the plain one up to the first iteration ``k`` whose best loss is less
    than a relative ``stall_rtol`` below that of iteration ``k - stall_iters``, and ends there with that
    iteration's best point."""
    start = torch.linspace(-1, 1, 20, dtype=DT)

    def run(**kw):
        x = start.clone().requires_grad_()
        best_at = {}
        res = minimize_lbfgs([x], lambda: _ill_conditioned(x), max_iter=80, tolerance_grad=1e-12,
                             tolerance_change=1e-15, on_eval=lambda it, b: best_at.__setitem__(it, b),
                             **kw)  # fmt: skip
        return res, x.detach(), [best_at[i] for i in sorted(best_at)]

    plain, _, trace = run()
    assert not plain.stalled and plain.iterations == 80
    rtol, window = 0.1, 5
    k = next(k for k in range(window, len(trace)) if trace[k - window] - trace[k] < rtol * abs(trace[k]))
    assert 10 < k < 70  # the rule fires in the middle of the search
    res, x, seen = run(stall_rtol=rtol, stall_iters=window)
    assert res.stalled and res.stopped is None and res.iterations == k
    assert seen == trace[: k + 1] and res.loss == trace[k] == _ill_conditioned(x).item()
    assert res.evaluations < plain.evaluations
    # rtol 0 never fires on a strictly improving search; bad settings are refused
    assert not run(stall_rtol=0.0)[0].stalled
    for bad in (dict(stall_rtol=-1.0), dict(stall_rtol=float("nan")), dict(stall_iters=0)):
        with pytest.raises(ValueError, match="stall"):
            run(**bad)
