"""The goal-conditioned protocol for any env: cost per step and success at training and test targets.

An env with no protocol of its own is tested by this one (:mod:`~spmt_rl.experiments.protocols`). It
needs nothing beyond the env contract (``docs/guide/new-task.md``): a ``GoalEnvSpec``, the target
reset option and ``info["cost"]``.

* **Targets.** The training targets, and ``test_targets`` test targets (default 10) drawn with a seed
  of their own, apart from the rollouts' and from training: the goals the env draws itself, where it
  offers them (an env wrapped by :class:`~spmt_rl.envs.adapter.GymGoalAdapter`: its ``draw_targets``),
  else uniformly from the env's target range (those its ``target_rule`` admits; from a grid over the
  range where the rule admits only a lattice). ``results.json`` lists both sets and says which is which.
* **Per target**: ``rollouts`` rollouts of the agent's horizon, each reset with its own seed drawn from
  the evaluation seed; the mean cost per step (``info["cost"]`` after each step) with its 95 %
  standard error, the mean over the last fifth of the steps, the success rate, and the final
  distance: the env's ``info["distance"]`` after the last step where it reports one (the adapter does:
  the task's own measure where it was given one), else :meth:`~spmt_rl.spec.GoalEnvSpec.distance` of
  the last state (the env's ``info["state"]`` where it reports one): the distance the cost saturates,
  in its units.
* **Success** of a rollout: the env's ``info["is_success"]`` after the last step where it reports one
  (a Gymnasium-Robotics convention); else a cost of at most :data:`SUCCESS_COST` (for the saturating
  cost, within ``1.18`` cost widths of the target) at every step of the last fifth of the episode: the
  target is held, not passed through on the way elsewhere.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from spmt_rl.rollout import PolicyFn, rollout

from .protocols import GENERIC, Protocol, register_protocol
from .results import run_summary, se95, text_table, write_results

__all__ = ["PROTOCOL", "SUCCESS_COST", "agent_policy", "evaluate_generic", "evaluate_targets", "report_generic"]

log = logging.getLogger(__name__)

#: the cost a rollout must stay at or below over its last fifth to succeed (where the env reports no is_success)
SUCCESS_COST = 0.5
#: test targets drawn per run, and test rollouts per target
TEST_TARGETS, ROLLOUTS = 10, 20


def agent_policy(agent) -> PolicyFn:
    """The policy function of an agent (anything with ``act(states (M, D), targets (M, T))``):
    ``policy_fn(states (M, D), targets (M, T)) -> actions (M, F)`` on numpy arrays."""

    def policy_fn(states: np.ndarray, targets: np.ndarray) -> np.ndarray:
        targets = np.asarray(targets, dtype=np.float64).reshape(len(states), -1)
        return np.asarray(agent.act(np.asarray(states, dtype=np.float64), targets)).reshape(len(states), -1)

    return policy_fn


def evaluate_targets(agent, env, targets, rollouts: int = 100, seed: int = 0,
                     success_cost: float = SUCCESS_COST) -> list[dict[str, Any]]:
    """Roll ``agent``'s policy out ``rollouts`` times at each target; one summary per target.

    Args:
        agent: a trained agent (``act``, ``config.horizon``, ``target_offsets``, ``spec``).
        env: the env (a single Gymnasium env).
        targets: `(n, T)` targets (scalars for ``T = 1``).
        rollouts: rollouts per target.
        seed: seeds the rollouts' reset seeds.
        success_cost: see the module docstring.

    Returns:
        Per target: ``target``, ``mean_cost_per_step``, ``stderr95`` (of the per-rollout means; None for one
        rollout), ``mean_cost_last_fifth``, ``success_rate``, ``rollouts`` and ``cost_curve`` (mean cost
        after each step).
    """
    spec = agent.spec
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, spec.target_dim)
    H = agent.config.horizon
    rng = np.random.default_rng(seed)

    policy = agent_policy(agent)
    last = max(1, H // 5)  # the steps of the last fifth of the episode
    out = []
    for tau in targets:
        costs, success, final = [], [], []
        for _ in range(int(rollouts)):
            ep = rollout(env, policy, tau, H, seed=int(rng.integers(2**31 - 1)),
                         target_offsets=getattr(agent, "target_offsets", None))
            c = ep.costs[0]
            if len(c) < H:  # an env that ended the episode early keeps its last cost
                c = np.concatenate([c, np.full(H - len(c), c[-1] if len(c) else np.nan)])
            costs.append(c)
            reported = ep.final_info.get("is_success")
            held = bool(np.all(c[H - last:] <= success_cost))
            success.append(bool(reported) if reported is not None else held)
            reported_distance = ep.final_info.get("distance")
            if reported_distance is None:
                last_state = np.asarray(ep.final_info.get("state", ep.next_states[0, -1]), dtype=np.float64)
                reported_distance = spec.distance(last_state, tau)
            final.append(float(reported_distance))
        costs = np.array(costs)  # (R, H)
        per_rollout = costs.mean(1)
        out.append({
            "target": tau.tolist(), "mean_cost_per_step": float(per_rollout.mean()),
            "stderr95": float(se95(per_rollout)) if len(per_rollout) > 1 else None,
            "mean_cost_last_fifth": float(costs[:, H - last:].mean()), "success_rate": float(np.mean(success)),
            "final_distance": float(np.mean(final)), "rollouts": len(costs), "cost_curve": costs.mean(0).tolist(),
        })  # fmt: skip
        log.info("target %s: mean cost per step %.4f, success %.0f %%", np.round(tau, 4).tolist(),
                 out[-1]["mean_cost_per_step"], 100 * out[-1]["success_rate"])
    return out


def evaluate_generic(run_dir: Path, agents: Sequence, env, preset: str | None, rollouts: int, seed: int,
                     test_targets: int = TEST_TARGETS, test_seed: int | None = None) -> dict[str, Any]:
    """The generic protocol for a run directory (see the module docstring); writes ``results.json`` and
    ``figures/cost_per_target.png`` and returns the results.

    Args:
        run_dir: the run directory.
        agents: the run's agent (one; a run of independent controllers is tested with its first).
        env: the run's env.
        preset: the preset's name, for ``results.json``.
        rollouts: rollouts per target.
        seed: seeds the rollouts.
        test_targets: how many test targets to draw (the env's own goals, where it offers them: see the module
            docstring).
        test_seed: seeds the test targets (default ``seed + 1``: apart from the rollouts' seeds).
    """
    agent = agents[0]
    spec = agent.spec
    test_seed = seed + 1 if test_seed is None else test_seed
    train = agent.training_targets
    draw = getattr(env.unwrapped, "draw_targets", None)
    if callable(draw):
        test = draw(test_targets, test_seed)
        test_from = "the goals the env draws itself, at resets seeded from test_target_seed"
    else:
        test = spec.sample_targets(test_targets, np.random.default_rng(test_seed))
        test_from = "uniform over the env's target range, drawn with test_target_seed"
    at_train = evaluate_targets(agent, env, train, rollouts, seed)
    at_test = evaluate_targets(agent, env, test, rollouts, seed + 2)
    res = run_summary(run_dir, agents, preset)
    res.update({
        "protocol": GENERIC, "eval_seed": seed, "test_target_seed": test_seed,
        "rollouts_per_target": rollouts, "success_cost": SUCCESS_COST,
        "split": {"train": train.tolist(), "test": test.tolist(),
                  "test_from": test_from},
        "train_targets": at_train, "test_targets": at_test,
        "mean_cost_train": float(np.mean([r["mean_cost_per_step"] for r in at_train])),
        "mean_cost_test": float(np.mean([r["mean_cost_per_step"] for r in at_test])),
        "success_rate_train": float(np.mean([r["success_rate"] for r in at_train])),
        "success_rate_test": float(np.mean([r["success_rate"] for r in at_test])),
        "final_distance_train": float(np.mean([r["final_distance"] for r in at_train])),
        "final_distance_test": float(np.mean([r["final_distance"] for r in at_test])),
    })  # fmt: skip
    write_results(run_dir, res, [("cost_per_target", "eval/cost_per_target", _figure(res))],
                  step=len(agent.rollouts))
    log.info("training targets: cost per step %.4f, success %.0f %%; %d test targets: %.4f, %.0f %%, final "
             "distance %.4g", res["mean_cost_train"], 100 * res["success_rate_train"], len(test), res["mean_cost_test"],
             100 * res["success_rate_test"], res["final_distance_test"])
    return res


def _figure(res: dict[str, Any]):
    """Cost per step against the target's first coordinate, training and test targets apart."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), tight_layout=True)
    ax = fig.add_subplot()
    for key, label, marker in (("train_targets", "training targets", "o"), ("test_targets", "test targets", "x")):
        rows = res[key]
        x = [r["target"][0] for r in rows]
        y = [r["mean_cost_per_step"] for r in rows]
        err = [r["stderr95"] or 0.0 for r in rows]
        ax.errorbar(x, y, yerr=err, fmt=marker, capsize=2, label=label)
    ax.set_xlabel("target (first coordinate)")
    ax.set_ylabel("cost per step")
    ax.set_ylim(0, 1)
    ax.set_title(f"{res['name']}: cost per step, {res['rollouts_per_target']} rollouts per target")
    ax.legend()
    return fig


def report_generic(rows: Sequence[dict[str, Any]], figure: Path | None = None) -> str:
    """One line per run: cost per step and success rate at its training targets and at its test targets.

    Raises:
        ValueError: with ``figure`` (the goal-conditioned protocol draws each run's figure in its own
            ``figures/``, and no pooled one).
    """
    if figure is not None:
        raise ValueError("the goal-conditioned protocol draws no pooled figure; each run's figures/ holds its own")
    header = ("run", "seed", "trials", "train cost/step", "train success", "test targets", "test cost/step",
              "test success", "test final distance")
    lines = [(r["name"], str(r["seed"]), str(r["trials"]), f"{r['mean_cost_train']:.4f}",
              f"{100 * r['success_rate_train']:.0f} %", str(len(r["split"]["test"])), f"{r['mean_cost_test']:.4f}",
              f"{100 * r['success_rate_test']:.0f} %",
              f"{r['final_distance_test']:.4g}" if "final_distance_test" in r else "-") for r in rows]
    return text_table(header, lines)


def _evaluate(run_dir: Path, agents: Sequence, env, preset: dict[str, Any], rollouts: int, seed: int,
              test_targets: int = TEST_TARGETS) -> dict[str, Any]:
    return evaluate_generic(run_dir, agents, env, preset.get("name"), rollouts, seed, test_targets=test_targets)


#: the goal-conditioned protocol of every env without one of its own
PROTOCOL = Protocol(GENERIC, _evaluate, rollouts=ROLLOUTS, report=report_generic, evaluate_options=("test_targets",))
register_protocol(None, PROTOCOL)
