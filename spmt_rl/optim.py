"""Guarded L-BFGS: the one optimiser loop of the GP fit and the policy search.

``torch.optim.LBFGS`` with a strong-Wolfe line search probes trial points far from the current
iterate. There a kernel matrix may stop being positive definite, or the loss may overflow. The
helper turns each such event into a clean stop. It keeps the best parameters seen, puts them back
when the search ends (normally or early), and reports why it stopped.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

__all__ = ["LBFGSResult", "minimize_lbfgs"]


@dataclass(frozen=True)
class LBFGSResult:
    """Outcome of :func:`minimize_lbfgs`.

    Attributes:
        loss: the best loss seen (``inf`` if no evaluation succeeded); the parameters hold its point.
        iterations: L-BFGS iterations taken.
        evaluations: loss-and-gradient evaluations, line-search trial points included.
        stopped: why the search ended early, or None when L-BFGS ended by itself.
    """

    loss: float
    iterations: int
    evaluations: int
    stopped: str | None


class _Stop(Exception):
    """Raised inside the closure to abort the L-BFGS step."""


def minimize_lbfgs(
    params: Sequence[torch.Tensor],
    loss_fn: Callable[[], torch.Tensor],
    *,
    max_iter: int,
    tolerance_grad: float,
    tolerance_change: float,
    history_size: int = 20,
    catch: tuple[type[BaseException], ...] = (),
    catch_reason: str = "the loss failed",
    name: str = "L-BFGS",
    on_eval: Callable[[int, float], None] | None = None,
) -> LBFGSResult:
    """Minimise ``loss_fn()`` over ``params`` with L-BFGS (strong Wolfe), keeping the best point.

    Args:
        params: the leaf tensors to optimise (``requires_grad``).
        loss_fn: evaluates the scalar loss at the current parameters (with an autograd graph).
        max_iter: L-BFGS iterations.
        tolerance_grad, tolerance_change, history_size: as in ``torch.optim.LBFGS``.
        catch: exception types that mean "this trial point is unusable" (e.g. a failed Cholesky); they
            end the search like a non-finite loss or gradient.
        catch_reason: how such an exception is described in the warning.
        name: what is being optimised, for the warning (e.g. ``"policy search"``).
        on_eval: called after every successful evaluation with the iteration count so far and the
            best loss (for progress display).

    Returns:
        An :class:`LBFGSResult`. An early stop also warns (``RuntimeWarning``).
    """
    params = list(params)
    if not params:
        raise ValueError("minimize_lbfgs needs at least one parameter")
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=int(max_iter), line_search_fn="strong_wolfe",
        tolerance_grad=tolerance_grad, tolerance_change=tolerance_change, history_size=history_size,
    )  # fmt: skip
    best_loss, best_state, evaluations = math.inf, [p.detach().clone() for p in params], 0

    def iterations() -> int:
        return int(opt.state[params[0]].get("n_iter", 0))

    def closure():
        nonlocal best_loss, best_state, evaluations
        opt.zero_grad()
        evaluations += 1
        try:
            loss = loss_fn()
            if not torch.isfinite(loss):
                raise _Stop(f"non-finite loss {loss.item()}")
            loss.backward()
        except catch as e:
            raise _Stop(f"{catch_reason} ({e})") from None
        if not all(torch.isfinite(p.grad).all() for p in params if p.grad is not None):
            raise _Stop("non-finite gradient")
        if loss.item() < best_loss:
            best_loss, best_state = loss.item(), [p.detach().clone() for p in params]
        if on_eval is not None:
            on_eval(iterations(), best_loss)
        return loss

    stopped = None
    try:
        opt.step(closure)
    except _Stop as e:
        stopped = str(e)
        warnings.warn(f"{name} stopped early: {stopped}; restored the best parameters", RuntimeWarning, stacklevel=2)
    with torch.no_grad():
        for p, v in zip(params, best_state, strict=True):
            p.copy_(v)
    return LBFGSResult(loss=best_loss, iterations=iterations(), evaluations=evaluations, stopped=stopped)
