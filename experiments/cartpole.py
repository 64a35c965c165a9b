"""The cart-pole test protocol of paper section 5.1 (Figures 3 and 4) on ``SPMTCartPole-v0``.

Three ways to swing up and balance the pole over a target cart position ``tau`` are compared:

* Experiment 1: one SPMT policy trained at ``tau_i in {-1, -0.5, 0, 0.5, 1}`` with target noise
  ``Xi = 0.1^2`` on the cart position;
* Experiment 2: the same without target noise (``Xi = 0``);
* Experiment 3: five independently trained single-target controllers; at test time the one whose
  training target is nearest to the test target is applied (:func:`nearest_controller_policy`).

Every policy is tested at the 31 targets :data:`TEST_TARGETS` (-1.5 to 1.5 m in steps of 0.1 m) with
100 rollouts of 4 s each, all at once in one :class:`~spmt_rl.envs.cartpole.SPMTCartPoleVectorEnv`
(:func:`rollout_costs`). :func:`evaluate_generalisation` reduces the incurred costs to the numbers of
Figure 3 (mean cost per step with its 95 % standard error, per test target). :func:`evaluate_cartpole`
runs the protocol for a run directory: ``evaluation.json`` at the training targets, and with
``generalisation`` ``results.json`` and the figures (:mod:`spmt_rl.experiments.figures`).

A *policy function* is ``policy_fn(states (M, 4), targets (M, 1)) -> actions (M, 1)`` on numpy arrays
(:data:`spmt_rl.rollout.PolicyFn`); :func:`~spmt_rl.experiments.generic.agent_policy` makes one of an agent.

The protocol is registered for ``SPMTCartPole-v0`` (:mod:`~spmt_rl.experiments.protocols`): ``spmt-rl
evaluate`` and ``spmt-rl report`` use it for every run of that env.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from spmt_rl.rollout import PolicyFn, rollout

from .figures import comparison_figure, comparison_figure4, figure3, figure4, figure4_curves
from .generic import agent_policy
from .protocols import Protocol, register_protocol
from .report import aggregate_seeds, covered_mask, judged_over, report_table
from .results import run_summary, save_figure, se95, write_results

__all__ = [
    "GENERALISATION_ROLLOUTS",
    "PROTOCOL",
    "TEST_TARGETS",
    "agent_policy",
    "covered_mask",
    "evaluate_cartpole",
    "filmstrip",
    "evaluate_generalisation",
    "nearest_controller_policy",
    "rollout_costs",
    "swing_up_times",
    "target_masks",
]

log = logging.getLogger(__name__)

#: The 31 test targets of Figure 3: -1.5 to 1.5 m in steps of 0.1 m.
TEST_TARGETS = np.round(np.arange(-1.5, 1.5001, 0.1), 1)

#: Control period of the cart-pole in s (``CartPoleParams.dt``).
DT = 0.1

#: The unseen target of the filmstrip in ``figures/``.
FILMSTRIP_TARGET = 0.3

#: The protocol's name in ``results.json``.
PROTOCOL_NAME = "cartpole"

#: Test rollouts per test target of the paper's protocol (and per training target, by default).
GENERALISATION_ROLLOUTS = 100


# ----------------------------------------------------------------------------- policies
def nearest_controller_policy(agents: Sequence, use_test_target: bool = False) -> PolicyFn:
    """Experiment 3: apply, per row, the single-target controller whose training target is nearest.

    Each agent must have exactly one training target (``agent.training_targets`` of shape `(1, T)`) and an
    ``act(states (m, 4), targets (m, T)) -> (m, F)`` method. Rows are grouped per agent, so every agent is
    called at most once per call of the policy function. Ties go to the first agent in ``agents``.

    Args:
        agents: the independently trained controllers.
        use_test_target: pass the test target to the chosen controller as its target input. The default
            (False) passes the controller's own training target, as a standard single-target PILCO
            controller has no target input and always balances at the target it was trained for.

    Returns:
        ``policy_fn(states (M, 4), targets (M, 1)) -> actions (M, F)``.
    """
    agents = list(agents)
    if not agents:
        raise ValueError("need at least one agent")
    own = []
    for i, a in enumerate(agents):
        t = np.asarray(a.training_targets, dtype=np.float64)
        t = t.reshape(1, -1) if t.ndim < 2 else t
        if t.shape[0] != 1:
            raise ValueError(f"agent {i} has {t.shape[0]} training targets; Experiment 3 needs one per agent")
        own.append(t[0])
    own = np.stack(own)  # (A, T)

    def policy_fn(states: np.ndarray, targets: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64)
        M = len(states)
        targets = np.asarray(targets, dtype=np.float64).reshape(M, -1)  # (M, T)
        dist2 = ((targets[:, None, :] - own[None, :, :]) ** 2).sum(-1)  # (M, A)
        choice = dist2.argmin(1)
        out = None
        for k in np.unique(choice):
            rows = np.flatnonzero(choice == k)
            tk = targets[rows] if use_test_target else np.broadcast_to(own[k], (len(rows), own.shape[1]))
            u = np.asarray(agents[k].act(states[rows], np.array(tk)), dtype=np.float64).reshape(len(rows), -1)
            if out is None:
                out = np.zeros((M, u.shape[1]))
            out[rows] = u
        return out

    return policy_fn



# ----------------------------------------------------------------------------- rollouts
def target_masks(
    targets: Sequence[float] | np.ndarray, training_targets: Sequence[float] | np.ndarray, covered: float = 1.2
) -> tuple[np.ndarray, np.ndarray]:
    """Which test targets the report's "covered" and "between training targets" figures average over.

    Args:
        targets: `(T,)` test targets.
        training_targets: `(n,)` training targets (cart positions).
        covered: half-width of the covered interval ``[-covered, covered]``.

    Returns:
        ``covered`` `(T,)`: ``|tau| <= covered``; ``between`` `(T,)`: strictly inside the span of the
        training targets and not one of them.
    """
    tt = np.asarray(targets, dtype=np.float64).reshape(-1)
    taus = np.asarray(training_targets, dtype=np.float64).reshape(-1)
    inside = (tt > taus.min()) & (tt < taus.max())
    return covered_mask(tt, covered), inside & ~np.isclose(tt[:, None], taus[None]).any(1)


def rollout_costs(
    policy_fn: PolicyFn,
    targets: Sequence[float] | np.ndarray,
    rollouts: int,
    horizon: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> np.ndarray:
    """Incurred cost after every step of ``rollouts`` rollouts at each target, all in one vector env.

    Sub-environment ``k = i * rollouts + r`` runs rollout ``r`` at ``targets[i]``; it reproduces the single
    ``SPMTCartPole-v0`` reset with ``seed=seed + k`` and ``options={"target": targets[i]}`` (start state
    from the env's own ``N(0, 0.1^2 I)``, observation noise included). The policy sees the (noisy)
    observations; the costs are ``info["cost"]`` (of the true state) after steps ``1..horizon``.
    The env's time limit is set to ``horizon``, so no autoreset happens inside the horizon.

    Args:
        policy_fn: ``(states (M, 4), targets (M, 1)) -> actions (M, 1)`` with ``M = len(targets) * rollouts``.
        targets: `(T,)` target cart positions in ``[-1.5, 1.5]``.
        rollouts: rollouts per target ``R``.
        horizon: steps per rollout ``H``.
        seed: base seed.
        env_kwargs: further arguments of :class:`~spmt_rl.envs.cartpole.SPMTCartPoleVectorEnv`.

    Returns:
        costs: `(T, R, H)`.
    """
    from spmt_rl.envs.cartpole import SPMTCartPoleVectorEnv

    targets = np.asarray(targets, dtype=np.float64).reshape(-1)
    T, R, H = len(targets), int(rollouts), int(horizon)
    if T == 0 or R < 1 or H < 1:
        raise ValueError(f"need at least one target, rollout and step, got {T}, {R}, {H}")
    kwargs = dict(env_kwargs or {})
    kwargs["max_episode_steps"] = H  # truncation at step H at the earliest: autoreset would be step H + 1
    venv = SPMTCartPoleVectorEnv(num_envs=T * R, **kwargs)
    try:
        episodes = rollout(venv, policy_fn, np.repeat(targets, R), H, seed=int(seed))
    finally:
        venv.close()
    return np.ascontiguousarray(episodes.costs.reshape(T, R, H))


def evaluate_generalisation(
    policy_fn: PolicyFn,
    targets: Sequence[float] | np.ndarray,
    rollouts: int,
    horizon: int,
    seed: int,
    last_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The numbers of Figure 3: cost per step of a policy at every test target.

    Args:
        policy_fn: ``(states (M, 4), targets (M, 1)) -> actions (M, 1)``.
        targets: `(T,)` test targets.
        rollouts: rollouts per target ``R`` (at least 2 for a standard error).
        horizon: steps per rollout ``H``.
        seed: base seed of :func:`rollout_costs`.
        last_steps: steps of the final phase (default: the last 2 s, 20 steps; at most ``H``).
        env_kwargs: further arguments of the vector env (as in :func:`rollout_costs`).

    Returns:
        A JSON-serialisable dict: ``targets`` `(T,)`, ``mean_cost_per_step`` `(T,)` (over steps and
        rollouts), ``stderr95`` `(T,)` (``1.96 sd / sqrt(R)`` of the per-rollout mean cost per step),
        ``mean_cost_last_2s`` `(T,)` (over the last ``last_steps`` steps and the rollouts),
        ``cost_curve`` `(T, H)` (mean cost after each step), ``cost_curve_stderr95`` `(T, H)`,
        ``swing_up_s`` `(T,)` (median over rollouts of :func:`swing_up_times`), and
        ``rollouts``, ``horizon``, ``seed``, ``last_steps``, ``dt``.
    """
    targets = np.asarray(targets, dtype=np.float64).reshape(-1)
    costs = rollout_costs(policy_fn, targets, rollouts, horizon, seed, env_kwargs)  # (T, R, H)
    R, H = costs.shape[1:]
    last = min(H, int(round(2.0 / DT)) if last_steps is None else int(last_steps))
    per_rollout = costs.mean(2)  # (T, R)
    se, curve_se = se95(per_rollout, 1), se95(costs, 1)
    out = {
        "targets": [float(t) for t in targets],
        "mean_cost_per_step": per_rollout.mean(1).tolist(),
        "stderr95": se.tolist(),
        "mean_cost_last_2s": costs[:, :, H - last :].mean((1, 2)).tolist(),
        "cost_curve": costs.mean(1).tolist(),
        "cost_curve_stderr95": curve_se.tolist(),
        "swing_up_s": np.median(swing_up_times(costs), 1).tolist(),
        "rollouts": int(R),
        "horizon": int(H),
        "seed": int(seed),
        "last_steps": int(last),
        "dt": DT,
    }
    for tau, m, s in zip(out["targets"], out["mean_cost_per_step"], out["stderr95"], strict=True):
        log.debug("target %+.1f: mean cost per step %.4f ± %.4f", tau, m, s)
    return out


def swing_up_times(costs: np.ndarray, threshold: float = 0.5, dt: float = DT) -> np.ndarray:
    """Time of the first step whose cost is below ``threshold`` (the tip is within ``1.18 a`` of the goal,
    ``a`` the cost width), per rollout; ``inf`` where it never is.

    Args:
        costs: `(..., H)` incurred costs after steps ``1..H``.

    Returns:
        `(...)` times in seconds (step ``t`` ends at ``t * dt``).
    """
    costs = np.asarray(costs)
    below = costs < threshold
    first = np.argmax(below, -1).astype(np.float64) + 1
    return np.where(below.any(-1), first * dt, np.inf)


# ----------------------------------------------------------------------------- a run directory
def evaluate_cartpole(run_dir: Path, agents: Sequence, preset: str | None, rollouts: int, seed: int,
                      generalisation: bool, generalisation_rollouts: int,
                      env_kwargs: dict[str, Any] | None = None, covered: float = 1.2) -> dict[str, Any]:
    """Test a cart-pole run; write ``evaluation.json`` (and with ``generalisation`` ``results.json``, figures).

    Args:
        run_dir: the run directory.
        agents: one SPMT agent, or the independent single-target controllers (Experiment 3).
        preset: the preset's name, for ``results.json``.
        rollouts: rollouts per training target for ``evaluation.json``.
        seed: base seed of the test rollouts.
        generalisation: also run the paper's protocol: ``generalisation_rollouts`` rollouts at each of
            :data:`TEST_TARGETS`, the predicted against incurred cost at ``tau = -0.5`` m, Figures 3
            and 4 and a filmstrip at the unseen :data:`FILMSTRIP_TARGET`.
        env_kwargs: the env's settings (a preset's ``env_kwargs``).
        covered: the judged range (a preset's ``covered``): ``mean_cost_covered`` and ``max_cost_covered``
            are over the test targets with ``|tau| <= covered``; recorded as ``covered`` in ``results.json``.

    Returns:
        The contents of ``evaluation.json``, with ``generalisation`` the contents of ``results.json``.
    """
    run_dir = Path(run_dir)
    independent = len(agents) > 1
    policy = nearest_controller_policy(agents) if independent else agent_policy(agents[0])
    agent = agents[0]
    H = agent.config.horizon
    last = max(1, int(round(2.0 / agent.spec.dt)))  # the last 2 s
    taus = np.concatenate([a.training_targets[:, 0] for a in agents])
    kw = env_kwargs or None
    at = evaluate_generalisation(policy, taus, rollouts, H, seed, last_steps=last, env_kwargs=kw)
    results = {
        f"{tau:+.2f}": {
            "mean_cost_per_step": m, "stderr95": se if rollouts > 1 else None, "mean_cost_per_step_last_2s": tail,
            "swing_up_s": up,
        }
        for tau, m, se, tail, up in zip(taus, at["mean_cost_per_step"], at["stderr95"], at["mean_cost_last_2s"],
                                        at["swing_up_s"], strict=True)
    }  # fmt: skip
    out = {"run_dir": str(run_dir), "rollouts_per_target": rollouts, "seed": seed, "targets": results}
    (run_dir / "evaluation.json").write_text(json.dumps(out, indent=2))
    if not generalisation:
        return out
    R = generalisation_rollouts
    gen = evaluate_generalisation(policy, TEST_TARGETS, R, H, seed, env_kwargs=kw)
    cost = np.asarray(gen["mean_cost_per_step"])
    mask, between = target_masks(gen["targets"], taus, covered=covered)
    near = agents[int(np.argmin(np.abs(taus + 0.5)))] if independent else agent  # Exp. 3: the -0.5 controller
    pred = near.predict_trajectory(-0.5)
    incurred = rollout_costs(policy, [-0.5], R, H, seed + 10**6, kw)[0]  # (R, H)
    xi = np.asarray(agent.config.target_cov)
    res = run_summary(run_dir, agents, preset)
    res.update({
        "protocol": PROTOCOL_NAME,
        "expected_at_-0.5": float(pred["cost_mean"][0].mean()), "incurred_at_-0.5": float(incurred.mean()),
        "curves_at_-0.5": figure4_curves(pred["cost_mean"][0], pred["cost_var"][0], incurred, agent.spec.dt),
        "covered": covered, "mean_cost_covered": float(cost[mask].mean()),
        "mean_cost_between": float(cost[between].mean()), "max_cost_covered": float(cost[mask].max()),
        "generalisation": gen,
    })  # fmt: skip
    f3 = figure3(gen, taus, target_sd=float(np.sqrt(xi[0, 0])) if xi[0, 0] > 0 else None,
                 title=f"{res['name']}\ncost per step at the test targets")
    f4 = figure4(pred["cost_mean"][0], pred["cost_var"][0], incurred, agent.spec.dt,
                 title=f"{res['name']}\npredicted vs incurred cost at tau = -0.5 m")
    strip = filmstrip(policy, FILMSTRIP_TARGET, seed)
    artifacts = [("figure3", "eval/figure3", f3), ("figure4", "eval/figure4", f4),
                 (f"filmstrip_tau{FILMSTRIP_TARGET:+.1f}", "eval/filmstrip", strip)]
    write_results(run_dir, res, artifacts, step=res["trials"])
    log.info("test targets in [-%g, %g]: mean cost per step %.4f (max %.4f); between training targets %.4f; "
             "at -0.5: expected %.4f, incurred %.4f", covered, covered, res["mean_cost_covered"],
             res["max_cost_covered"],
             res["mean_cost_between"], res["expected_at_-0.5"], res["incurred_at_-0.5"])
    out["generalisation"] = res
    return out


def filmstrip(agent_or_policy_fn, target: float, seed: int, frames: int = 8, horizon: int | None = None) -> np.ndarray:
    """Frames of one rollout at ``target``, evenly spaced over the rollout and set side by side.

    Args:
        agent_or_policy_fn: an agent (anything with ``act``) or a policy function
            ``(states (M, 4), targets (M, 1)) -> actions (M, 1)``.
        target: target cart position.
        seed: seed of the env's reset.
        frames: number of frames ``K`` (including the start and the final state).
        horizon: steps (default and at most: the env's time limit).

    Returns:
        `(400, K * 600, 3)` uint8 RGB image.
    """
    from .presets import make_env

    policy_fn = agent_policy(agent_or_policy_fn) if hasattr(agent_or_policy_fn, "act") else agent_or_policy_fn
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    env = make_env("SPMTCartPole-v0", render_mode="rgb_array")
    try:
        limit = env.spec.max_episode_steps
        H = min(int(horizon or limit), limit)  # never past the time limit
        shots = rollout(env, policy_fn, float(target), H, seed=int(seed), render=True).frames
    finally:
        env.close()
    keep = np.round(np.linspace(0, H, frames)).astype(int)
    return np.concatenate([shots[i] for i in keep], axis=1).astype(np.uint8)


def report_cartpole(rows: Sequence[dict[str, Any]], figure: Path | None = None, figure4: Path | None = None,
                    covered: float | None = None) -> str:
    """The table of cart-pole runs' ``results.json`` beside the paper's numbers, pooled by configuration over
    their seeds (:func:`~spmt_rl.experiments.report.report_table`); with ``figure``, the seed-averaged cost
    curves of every experiment in one plot saved there (PNG), with ``figure4``, the paper's Figure 4 over
    seeds. With ``covered`` (m), every run is judged over ``|tau| <= covered`` instead of its preset's range
    (:func:`~spmt_rl.experiments.report.judged_over`)."""
    if covered is not None:
        rows = [judged_over(r, covered) for r in rows]
    for path, draw in ((figure, comparison_figure), (figure4, comparison_figure4)):
        if path is not None:
            save_figure(draw(aggregate_seeds(rows)), path)
    return report_table(rows)


def _evaluate(run_dir: Path, agents: Sequence, env, preset: dict[str, Any], rollouts: int, seed: int,
              generalisation: bool = False, generalisation_rollouts: int | None = None) -> dict[str, Any]:
    return evaluate_cartpole(run_dir, agents, preset.get("name"), rollouts, seed, generalisation,
                             generalisation_rollouts or GENERALISATION_ROLLOUTS, preset.get("env_kwargs") or {},
                             covered=preset.get("covered", 1.2))  # fmt: skip


#: the paper's cart-pole protocol
PROTOCOL = Protocol(PROTOCOL_NAME, _evaluate, rollouts=GENERALISATION_ROLLOUTS, report=report_cartpole,
                    evaluate_options=("generalisation", "generalisation_rollouts"),
                    report_options=("figure4", "covered"))
register_protocol("SPMTCartPole-v0", PROTOCOL)
