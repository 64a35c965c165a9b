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
        stalled: the search ended because its best loss had stopped improving (``stall_rtol``).
        trace: the best loss after each iteration, from iteration 0 (the starting point) on.
    """

    loss: float
    iterations: int
    evaluations: int
    stopped: str | None
    stalled: bool = False
    trace: tuple[float, ...] = ()


class _Stop(Exception):
    """Raised inside the closure to abort the L-BFGS step."""


class _Stalled(Exception):
    """Raised inside the closure when the best loss has stopped improving."""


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
    stall_rtol: float | None = None,
    stall_iters: int = 10,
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
        stall_rtol: end the search once the best loss after iteration ``k`` is less than a relative
            ``stall_rtol`` below the best loss after iteration ``k - stall_iters`` (checked before the
            first evaluation of each later iteration, so the result is the best point of iteration ``k``);
            None: run until ``max_iter`` or L-BFGS's own tolerances.
        stall_iters: the window of that test, in iterations.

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
    if stall_rtol is not None and not (math.isfinite(stall_rtol) and stall_rtol >= 0):
        raise ValueError(f"stall_rtol must be None or a finite number >= 0, got {stall_rtol!r}")
    if isinstance(stall_iters, bool) or not isinstance(stall_iters, int) or stall_iters < 1:
        raise ValueError(f"stall_iters must be a positive integer, got {stall_iters!r}")
    best_loss, best_state, evaluations = math.inf, [p.detach().clone() for p in params], 0
    best_at: dict[int, float] = {}  # the best loss after each iteration (0: the starting point)

    def iterations() -> int:
        return int(opt.state[params[0]].get("n_iter", 0))

    def closure():
        nonlocal best_loss, best_state, evaluations
        done = iterations() - 1  # the last complete iteration
        if stall_rtol is not None and done >= stall_iters and done in best_at:
            if best_at[done - stall_iters] - best_at[done] < stall_rtol * abs(best_at[done]):
                raise _Stalled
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
        best_at[iterations()] = best_loss
        if on_eval is not None:
            on_eval(iterations(), best_loss)
        return loss

    stopped, stalled = None, False
    try:
        opt.step(closure)
    except _Stalled:
        stalled = True
    except _Stop as e:
        stopped = str(e)
        warnings.warn(f"{name} stopped early: {stopped}; restored the best parameters", RuntimeWarning, stacklevel=2)
    with torch.no_grad():
        for p, v in zip(params, best_state, strict=True):
            p.copy_(v)
    iters = iterations() - 1 if stalled else iterations()  # a stall ends before the next iteration's first point
    return LBFGSResult(loss=best_loss, iterations=iters, evaluations=evaluations, stopped=stopped, stalled=stalled,
                       trace=tuple(best_at[i] for i in sorted(best_at)))
