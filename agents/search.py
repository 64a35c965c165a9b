"""The policy search of a trial: one search, its restarts, and the beam, sharing one evaluation path.

* :func:`optimize_policy`: one L-BFGS search of the acting policy's parameters on the objective (Eq. 13,
  :meth:`SPMTPILCO.objective <spmt_rl.agents.SPMTPILCO.objective>`, or its share-out over worker
  processes); every search of the package goes through it.
* :func:`search_policy`: that search, then ``policy_restarts`` more from perturbed copies of the best
  parameters (PILCO's local optima); the best wins.
* :func:`search_beam`: :func:`search_policy` for every member of the beam, the best acting.

Each takes the learner (:class:`~spmt_rl.agents.SPMTPILCO`) whose acting policy it searches, under its
current model, and reports through its callbacks (``search_start``, ``search_step``, ``search_end``).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch

from spmt_rl.optim import minimize_lbfgs

__all__ = ["optimize_policy", "search_beam", "search_policy"]

log = logging.getLogger(__name__)


def optimize_policy(agent, max_iter: int | None = None, label: str = "policy search") -> dict[str, Any]:
    """Minimise the agent's objective over its policy's parameters with L-BFGS (strong Wolfe).

    A non-finite loss or gradient, or a failed factorisation in the prediction (a line-search trial
    point far outside the sensible range), restores the best parameters seen and ends the search
    with a warning (:func:`spmt_rl.optim.minimize_lbfgs`). If that happens at the starting point under
    the sparse GP, the search is repeated once with its inducing-point matrix jittered
    (:meth:`SPMTPILCO.stabilise_model <spmt_rl.agents.SPMTPILCO.stabilise_model>`); ``evaluations`` then
    counts both searches.

    Returns the best ``objective``, the ``iterations`` and ``evaluations`` (line-search points
    included) and ``trace``, the best objective after each iteration, from iteration 0 (the starting
    point; how fast the search converged).
    """
    cfg = agent.config
    prop = agent.propagator(compile=cfg.compile)
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    targets = agent.target_states[agent.active_targets()]
    workers = agent.workers
    if workers is not None:
        workers.setup(prop, agent.spec.start_mean, agent.spec.start_cov, targets)

        def loss_fn():
            return workers.objective(params)
    else:

        def loss_fn():
            return agent.objective(prop, targets)[0]

    max_iter = max_iter or cfg.policy_iters
    agent.emit("search_start", {"max_iter": max_iter, "label": label})

    def on_eval(iteration: int, best: float) -> None:
        agent.emit("search_step", {"iteration": iteration, "max_iter": max_iter, "objective": best})

    res = minimize_lbfgs(
        params, loss_fn, max_iter=max_iter, tolerance_grad=1e-6,
        tolerance_change=1e-9, catch=(torch.linalg.LinAlgError,),
        catch_reason="linear algebra failed in the prediction", name="policy search", on_eval=on_eval,
        stall_rtol=cfg.policy_stall_rtol, stall_iters=cfg.policy_stall_iters,
    )  # fmt: skip
    out = {"objective": res.loss, "iterations": res.iterations, "evaluations": res.evaluations,
           "trace": list(res.trace)}
    agent.emit("search_end", out)
    if not math.isfinite(res.loss) and agent.stabilise_model(f"the starting point of the {label}"):
        retry = optimize_policy(agent, max_iter, label)
        retry["evaluations"] += res.evaluations
        return retry
    return out


def search_policy(agent) -> dict[str, Any]:
    """:func:`optimize_policy`, then ``policy_restarts`` more searches from perturbed copies of the best
    parameters so far (perturbations ``restart_noise * N(0, 1)`` drawn from the agent's generator); keeps
    the best.

    Past the first ``restart_trials`` policy trials the restarts are skipped, their perturbations
    drawn all the same (see :class:`~spmt_rl.agents.AgentConfig`).

    Returns the summed ``iterations`` and ``evaluations``, the best ``objective``, ``search_traces``
    (each search's ``trace``, see :func:`optimize_policy`) and, with restarts, ``restart_objectives``
    (the first search's objective, then each restart's).
    """
    out = optimize_policy(agent)
    out["search_traces"] = [out.pop("trace")]
    cfg = agent.config
    if cfg.policy_restarts <= 0:
        return out
    run = cfg.restart_trials is None or agent.policy_trials_done < cfg.restart_trials
    params = [p for p in agent.policy.parameters() if p.requires_grad]
    best = [p.detach().clone() for p in params]
    objectives = [out["objective"]]
    for k in range(cfg.policy_restarts):
        noise = [cfg.restart_noise * torch.randn(v.shape, generator=agent.generator, dtype=v.dtype, device=v.device)
                 for v in best]
        if not run:
            continue
        _assign(params, [v + e for v, e in zip(best, noise, strict=True)])
        res = optimize_policy(agent, label=f"restart {k + 1}/{cfg.policy_restarts}")
        objectives.append(res["objective"])
        out["search_traces"].append(res["trace"])
        out["iterations"] += res["iterations"]
        out["evaluations"] += res["evaluations"]
        if res["objective"] < out["objective"]:
            out["objective"] = res["objective"]
            best = [p.detach().clone() for p in params]
    _assign(params, best)
    if run:
        out["restart_objectives"] = objectives
    return out


def search_beam(agent) -> dict[str, Any]:
    """:func:`search_policy` for the acting policy and, within ``beam_trials``, for every other member of
    the beam (:attr:`SPMTPILCO.beam <spmt_rl.agents.SPMTPILCO.beam>`); the member with the best objective
    becomes the acting policy. Past ``beam_trials`` the beam is dropped first, leaving the acting policy
    alone.

    PILCO's search is local, and which swing-up it settles in is decided in the first trials; policies
    started apart settle apart, and the model, shared, picks the best.

    Returns :func:`search_policy`'s record of the winner, its ``iterations`` and ``evaluations`` summed
    over the members and, with a beam, ``beam_objectives`` (the acting policy's first, then the
    others') and ``beam_winner`` (the index into that list).
    """
    if agent.policy_trials_done >= agent.config.beam_trials:
        agent.beam = []
    if not agent.beam:
        return search_policy(agent)
    members = [agent.policy, *agent.beam]
    results = []
    for k, member in enumerate(members):
        agent.policy = member
        results.append(search_policy(agent))
        log.info("beam member %d/%d: objective %.4f", k + 1, len(members), results[-1]["objective"])
    objectives = [r["objective"] for r in results]
    best = int(np.argmin(objectives))
    agent.policy, agent.beam = members[best], members[:best] + members[best + 1 :]
    out = dict(results[best])
    out["iterations"] = sum(r["iterations"] for r in results)
    out["evaluations"] = sum(r["evaluations"] for r in results)
    out.update(beam_objectives=objectives, beam_winner=best)
    return out


def _assign(params: list[torch.Tensor], values: list[torch.Tensor]) -> None:
    """Copy ``values`` into the parameters ``params`` (outside autograd)."""
    with torch.no_grad():
        for p, v in zip(params, values, strict=True):
            p.copy_(v)
