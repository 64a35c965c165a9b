"""The cart-pole generalisation experiments of paper section 5.1 (Figures 3 and 4) on ``SPMTCartPole-v0``.

Three ways to swing up and balance the pole over a target cart position ``tau`` are compared:

* Experiment 1: one SPMT policy trained at ``tau_i in {-1, -0.5, 0, 0.5, 1}`` with target noise
  ``Xi = 0.1^2`` on the cart position;
* Experiment 2: the same without target noise (``Xi = 0``);
* Experiment 3: five independently trained single-target controllers; at test time the one whose
  training target is nearest to the test target is applied (:func:`nearest_controller_policy`).

Every policy is tested at the 31 targets :data:`TEST_TARGETS` (-1.5 to 1.5 m in steps of 0.1 m) with
100 rollouts of 4 s each, all at once in one :class:`~spmt_rl.envs.cartpole.SPMTCartPoleVectorEnv`
(:func:`rollout_costs`). :func:`evaluate_generalisation` reduces the incurred costs to the numbers of
Figure 3 (mean cost per step with its 95 % standard error, per test target); :func:`figure3` and
:func:`figure4` draw the figures, :func:`filmstrip` a strip of frames of one rollout, and
:func:`report_table` sets the numbers beside the paper's (:data:`PAPER`), with the seeds of each
experiment pooled by :func:`aggregate_seeds`.

A *policy function* here is ``policy_fn(states (M, 4), targets (M,)) -> actions (M, 1)`` on numpy arrays;
:func:`agent_policy` makes one of an :class:`~spmt_rl.agents.spmt_pilco.SPMTPILCO` agent.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import MISSING, fields
from typing import Any

import numpy as np

__all__ = [
    "PAPER",
    "TEST_TARGETS",
    "agent_policy",
    "aggregate_seeds",
    "comparison_figure",
    "evaluate_generalisation",
    "figure3",
    "figure4",
    "filmstrip",
    "nearest_controller_policy",
    "report_table",
    "rollout_costs",
    "target_masks",
]

log = logging.getLogger(__name__)

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: The 31 test targets of Figure 3: -1.5 to 1.5 m in steps of 0.1 m.
TEST_TARGETS = np.round(np.arange(-1.5, 1.5001, 0.1), 1)

#: Expected and incurred cost per step at ``tau = -0.5`` m from the captions of Figure 4 of the paper.
PAPER = {"exp1": (0.2399, 0.2380), "exp2": (0.2337, 0.2305), "exp3": (0.1598, 0.1419)}

#: Control period of the cart-pole in s (``CartPoleParams.dt``).
DT = 0.1


# ----------------------------------------------------------------------------- policies
def agent_policy(agent) -> PolicyFn:
    """The policy function of one SPMT agent (any object with ``act(states (M, 4), targets (M, 1))``).

    Args:
        agent: e.g. an :class:`~spmt_rl.agents.spmt_pilco.SPMTPILCO`.

    Returns:
        ``policy_fn(states (M, 4), targets (M,)) -> actions (M, 1)``.
    """

    def policy_fn(states: np.ndarray, targets: np.ndarray) -> np.ndarray:
        targets = np.asarray(targets, dtype=np.float64).reshape(len(states), -1)
        return np.asarray(agent.act(np.asarray(states, dtype=np.float64), targets)).reshape(len(states), -1)

    return policy_fn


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
        ``policy_fn(states (M, 4), targets (M,)) -> actions (M, F)``.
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
    return np.abs(tt) <= covered + 1e-9, inside & ~np.isclose(tt[:, None], taus[None]).any(1)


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
        policy_fn: ``(states (M, 4), targets (M,)) -> actions (M, 1)`` with ``M = len(targets) * rollouts``.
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
    per_env_target = np.repeat(targets, R)  # (T * R,)
    obs, _ = venv.reset(seed=int(seed), options={"target": per_env_target})
    costs = np.empty((H, T * R))
    for t in range(H):
        actions = np.asarray(policy_fn(obs["observation"], per_env_target), dtype=np.float64)
        obs, _, terminated, truncated, info = venv.step(actions.reshape(T * R, 1))
        costs[t] = info["cost"]
        if t < H - 1 and (np.any(terminated) or np.any(truncated)):
            raise RuntimeError(f"a sub-environment ended after {t + 1} < {H} steps")
    venv.close()
    return np.ascontiguousarray(costs.T.reshape(T, R, H))


def evaluate_generalisation(
    policy_fn: PolicyFn,
    targets: Sequence[float] | np.ndarray = TEST_TARGETS,
    rollouts: int = 100,
    horizon: int = 40,
    seed: int = 12345,
    last_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The numbers of Figure 3: cost per step of a policy at every test target.

    Args:
        policy_fn: ``(states (M, 4), targets (M,)) -> actions (M, 1)``.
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
    if R > 1:
        se = 1.96 * per_rollout.std(1, ddof=1) / np.sqrt(R)
        curve_se = 1.96 * costs.std(1, ddof=1) / np.sqrt(R)
    else:
        se, curve_se = np.zeros(len(targets)), np.zeros((len(targets), H))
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


# ----------------------------------------------------------------------------- figures
def figure3(
    results: dict[str, Any],
    training_targets,
    target_sd: float | None = None,
    title: str = "",
    bell_height: float = 0.2,
):
    """Figure 3: mean cost per step against the test target, with 95 % error bars.

    Bars at training targets are red, the others grey-blue. With ``target_sd``, a Gaussian
    ``N(tau_i, target_sd^2)`` is drawn over every training target ``tau_i``, scaled to a peak of
    ``bell_height`` (the target distributions of the training, as in the paper).

    Args:
        results: the output of :func:`evaluate_generalisation` (``targets``, ``mean_cost_per_step``,
            ``stderr95``).
        training_targets: `(n,)` or `(n, 1)` training targets.
        target_sd: standard deviation of the target distribution (None: no bell curves).
        title: axes title.
        bell_height: peak height of the bell curves in cost units.

    Returns:
        A matplotlib ``Figure``.
    """
    from matplotlib.figure import Figure

    tau = np.asarray(results["targets"], dtype=np.float64)
    mean = np.asarray(results["mean_cost_per_step"], dtype=np.float64)
    se = np.asarray(results["stderr95"], dtype=np.float64)
    train = np.asarray(training_targets, dtype=np.float64).reshape(-1)
    is_train = np.isclose(tau[:, None], train[None, :], atol=1e-6).any(1)
    width = 0.8 * (np.min(np.diff(np.sort(tau))) if len(tau) > 1 else 0.1)

    fig = Figure(figsize=(7, 3.8), dpi=100)
    ax = fig.subplots()
    colors = np.where(is_train, "tab:red", "lightsteelblue")
    ax.bar(tau, mean, width=width, yerr=se, color=colors, edgecolor="0.3", linewidth=0.5,
           error_kw={"elinewidth": 0.8, "capsize": 2})  # fmt: skip
    if target_sd is not None and target_sd > 0:
        lo, hi = min(tau.min(), train.min()) - 0.1, max(tau.max(), train.max()) + 0.1
        grid = np.linspace(lo, hi, 400)
        for i, ti in enumerate(train):
            bell = bell_height * np.exp(-0.5 * ((grid - ti) / target_sd) ** 2)
            ax.plot(grid, bell, color="tab:red", lw=1.2, alpha=0.8,
                    label=f"N(tau_i, {target_sd:g}^2)" if i == 0 else "_bell", gid="bell")  # fmt: skip
        ax.legend(loc="upper center", fontsize=8)
    ax.set(xlabel="test target cart position tau [m]", ylabel="mean cost per step", title=title, ylim=(0, None))
    fig.tight_layout()
    return fig


def comparison_figure(groups: Sequence[dict[str, Any]], title: str = "", threshold: float = 0.3):
    """Figure 3 with every experiment in one axes: the seed-averaged cost per step against the test target.

    Each experiment (an :func:`aggregate_seeds` entry with ``seed_curves``) is a line through its
    seed-averaged curve with a band from the best to the worst seed at each test target, its training
    targets marked on the line. A dashed line marks ``threshold`` (the paper's "<= ~0.3 over the targets
    covered by training").

    Returns:
        A matplotlib ``Figure``.

    Raises:
        ValueError: no entry has per-seed curves.
    """
    from matplotlib.figure import Figure

    drawn = [g for g in groups if g.get("seed_curves")]
    if not drawn:
        raise ValueError("no experiment has per-target curves (results.json without 'generalisation')")
    fig = Figure(figsize=(7.5, 4.0), dpi=100)
    ax = fig.subplots()
    for g in drawn:
        tau = np.asarray(g["targets"], dtype=np.float64)
        curves = np.asarray(g["seed_curves"], dtype=np.float64)
        mean = curves.mean(0)
        (line,) = ax.plot(tau, mean, marker=".", lw=1.5, label=f"{g['group']} ({g['n']} seed{'s' * (g['n'] > 1)})")
        if g["n"] > 1:
            ax.fill_between(tau, curves.min(0), curves.max(0), color=line.get_color(), alpha=0.2, lw=0)
        train = np.asarray(g.get("training_targets") or [], dtype=np.float64).reshape(-1)
        at = [int(np.argmin(np.abs(tau - t))) for t in train if np.abs(tau - t).min() < 1e-6]
        ax.plot(tau[at], mean[at], ls="none", marker="o", mfc="none", ms=8, color=line.get_color(), gid="train")
    ax.axhline(threshold, color="0.4", ls="--", lw=0.8)
    ax.set(xlabel="test target cart position tau [m]", ylabel="mean cost per step (4 s)", ylim=(0, None),
           title=title or "cost per step at the test targets (circles: training targets; band: seed range)")
    ax.legend(loc="upper center", fontsize=8)
    fig.tight_layout()
    return fig


def figure4(predicted_mean, predicted_var, incurred, dt: float, title: str = ""):
    """Figure 4: predicted expected cost per step (mean +- 1.96 sd) against the incurred cost.

    Args:
        predicted_mean: `(H,)` or `(1, H)` predicted expected cost after each step (``cost_mean``).
        predicted_var: `(H,)` or `(1, H)` its variance (``cost_var``).
        incurred: `(R, H)` incurred costs of ``R`` rollouts; drawn as the mean with a 95 % band across
            the rollouts (``+- 1.96 sd``).
        dt: control period in s.
        title: axes title.

    Returns:
        A matplotlib ``Figure``.
    """
    from matplotlib.figure import Figure

    mean = np.asarray(predicted_mean, dtype=np.float64).reshape(-1)
    sd = np.sqrt(np.clip(np.asarray(predicted_var, dtype=np.float64).reshape(-1), 0, None))
    inc = np.asarray(incurred, dtype=np.float64)
    inc = inc[None, :] if inc.ndim == 1 else inc
    inc_mean = inc.mean(0)
    inc_sd = inc.std(0, ddof=1) if len(inc) > 1 else np.zeros_like(inc_mean)

    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    t = dt * np.arange(1, len(mean) + 1)
    ti = dt * np.arange(1, len(inc_mean) + 1)
    ax.fill_between(t, mean - 1.96 * sd, mean + 1.96 * sd, color="tab:blue", alpha=0.25,
                    label="predicted 95 %")  # fmt: skip
    ax.plot(t, mean, color="tab:blue", label="predicted expected cost")
    ax.fill_between(ti, inc_mean - 1.96 * inc_sd, inc_mean + 1.96 * inc_sd, color="tab:red", alpha=0.2,
                    label=f"incurred 95 % ({len(inc)} rollouts)")  # fmt: skip
    ax.plot(ti, inc_mean, color="tab:red", ls="--", label="incurred cost (mean)")
    ax.set(xlabel="time [s]", ylabel="cost per step", ylim=(-0.05, 1.05), title=title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def filmstrip(agent_or_policy_fn, target: float, seed: int, frames: int = 8, horizon: int | None = None) -> np.ndarray:
    """Frames of one rollout at ``target``, evenly spaced over the rollout and set side by side.

    Args:
        agent_or_policy_fn: an agent (anything with ``act``) or a policy function
            ``(states (M, 4), targets (M,)) -> actions (M, 1)``.
        target: target cart position.
        seed: seed of the env's reset.
        frames: number of frames ``K`` (including the start and the final state).
        horizon: steps (default and at most: the env's time limit, 40).

    Returns:
        `(400, K * 600, 3)` uint8 RGB image.
    """
    import gymnasium as gym

    import spmt_rl  # noqa: F401  (registers the environments)

    policy_fn = agent_policy(agent_or_policy_fn) if hasattr(agent_or_policy_fn, "act") else agent_or_policy_fn
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    env = gym.make("SPMTCartPole-v0", render_mode="rgb_array")
    try:
        limit = env.spec.max_episode_steps or 40
        H = min(int(horizon or limit), limit)  # never past the time limit
        keep = np.round(np.linspace(0, H, frames)).astype(int)
        obs, _ = env.reset(seed=int(seed), options={"target": float(target)})
        shots = {0: env.render()}
        for t in range(1, H + 1):
            u = np.asarray(policy_fn(obs["observation"][None], np.array([float(target)])), dtype=np.float32)
            obs, *_ = env.step(u.reshape(-1))
            if t in keep:
                shots[t] = env.render()
        strip = [shots[i] for i in keep]
    finally:
        env.close()
    return np.concatenate(strip, axis=1).astype(np.uint8)


# ----------------------------------------------------------------------------- report
def _paper_key(name: str) -> str | None:
    n = name.lower()
    n = n[len("cartpole-") :] if n.startswith("cartpole-") else n
    return next((k for k in PAPER if n.startswith(k)), None)


#: The scalar results of one run that :func:`aggregate_seeds` pools over seeds.
POOLED = ("expected_at_-0.5", "incurred_at_-0.5", "mean_cost_covered", "mean_cost_between", "max_cost_covered")


#: Agent settings that name an experiment rather than vary within one (left out of its label).
_SETTINGS_OF_THE_PRESET = ("training_targets", "target_cov", "seed", "horizon", "policy", "extra")


def _group_key(row: dict[str, Any]) -> str:
    """The experiment a run belongs to: its preset plus every agent setting off the defaults (seed excluded).

    Runs of one preset made with different settings (e.g. ``--policy-restarts``) are different experiments.
    """
    from spmt_rl.agents.spmt_pilco import AgentConfig

    name = str(row.get("preset") or row.get("name", ""))
    config = row.get("config") or {}
    defaults = {f.name: f.default for f in fields(AgentConfig) if f.default is not MISSING}
    off = {k: v for k, v in config.items() if k not in _SETTINGS_OF_THE_PRESET and defaults.get(k, None) != v}
    return name + "".join(f" {k}={v}" for k, v in sorted(off.items()))


def aggregate_seeds(rows: Sequence[dict[str, Any]], covered: float = 1.2) -> list[dict[str, Any]]:
    """Pool runs of the same experiment (same preset and agent settings, different seeds).

    Args:
        rows: ``results.json`` dicts (as written by ``spmt-rl evaluate --generalisation``): ``preset``,
            ``config`` (the agent's settings; runs whose settings differ are different experiments),
            ``seed``, the floats of :data:`POOLED` and optionally ``generalisation`` with ``targets``
            `(T,)` and ``mean_cost_per_step`` `(T,)`.
        covered: half-width of the test-target range the paper's claim is about (``|tau| <= covered``).

    Returns:
        One dict per experiment, in first-seen order: ``group``, ``seeds``, ``n``; for each key of
        :data:`POOLED` the ``mean``, ``min`` and ``max`` over seeds (``{key}_mean`` ...; None where a run
        lacks it); and, where every run has the same test targets, ``targets`` `(T,)`, ``seed_curves``
        `(n, T)` (each seed's mean cost per step per test target), ``seed_mean_curve`` `(T,)` (their
        average over seeds), ``training_targets`` (of the first run) and ``max_seed_mean_covered`` (its
        maximum over ``|tau| <= covered``: the number the paper's "<= 0.3 at every covered target" is about).

    Raises:
        ValueError: two runs of one experiment share a seed (a run given twice).
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(_group_key(r), []).append(r)
    out = []
    for key, runs in groups.items():
        seeds = [r.get("seed") for r in runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"experiment {key!r} lists seed(s) more than once: {seeds}")
        agg: dict[str, Any] = {"group": key, "seeds": seeds, "n": len(runs),
                               "training_targets": runs[0].get("training_targets")}
        for k in POOLED:
            vals = [r.get(k) for r in runs]
            ok = all(v is not None for v in vals)
            a = np.asarray(vals, dtype=np.float64) if ok else None
            agg[f"{k}_mean"] = float(a.mean()) if ok else None
            agg[f"{k}_min"] = float(a.min()) if ok else None
            agg[f"{k}_max"] = float(a.max()) if ok else None
        gens = [r.get("generalisation") for r in runs]
        if all(g is not None for g in gens):
            tts = [np.asarray(g["targets"], dtype=np.float64) for g in gens]
            if all(t.shape == tts[0].shape and np.allclose(t, tts[0]) for t in tts):
                curves = np.asarray([g["mean_cost_per_step"] for g in gens], dtype=np.float64)  # (n, T)
                curve = curves.mean(0)
                inside = np.abs(tts[0]) <= covered + 1e-9
                agg["targets"] = tts[0].tolist()
                agg["seed_curves"] = curves.tolist()
                agg["seed_mean_curve"] = curve.tolist()
                agg["max_seed_mean_covered"] = float(curve[inside].max()) if inside.any() else None
        out.append(agg)
    return out


def report_table(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the results, with the paper's Figure 4 numbers (:data:`PAPER`) beside them.

    Args:
        rows: dicts with ``name`` and the floats ``expected_at_-0.5``, ``incurred_at_-0.5``,
            ``mean_cost_covered`` and ``mean_cost_between`` (missing or None: ``-``). A row whose
            ``preset`` (else ``name``) starts with ``exp1``/``exp2``/``exp3`` (optionally after
            ``cartpole-``) gets the paper's values.

    Returns:
        The table, one line per row under a header; then, where rows carry a ``seed``, a second table
        with one line per experiment pooled over its seeds (:func:`aggregate_seeds`): mean and
        ``[min, max]`` over seeds, and the worst covered test target of the seed-averaged curve.
    """

    def fmt(x) -> str:
        return "-" if x is None else f"{float(x):.4f}"

    header = ("name", "expected@-0.5", "paper", "incurred@-0.5", "paper", "covered", "between")
    lines = []
    for r in rows:
        key = _paper_key(str(r.get("preset") or r.get("name", "")))
        pe, pi = PAPER[key] if key else (None, None)
        lines.append((
            str(r.get("name", "")), fmt(r.get("expected_at_-0.5")), fmt(pe), fmt(r.get("incurred_at_-0.5")),
            fmt(pi), fmt(r.get("mean_cost_covered")), fmt(r.get("mean_cost_between")),
        ))  # fmt: skip
    out = [_text_table(header, lines)]
    out.append("paper: Deisenroth & Fox, Fig. 4 captions (expected / incurred cost per step at tau = -0.5 m)")
    seeded = [r for r in rows if r.get("seed") is not None]
    if seeded:
        out += ["", _pooled_table(aggregate_seeds(seeded))]
    return "\n".join(out)


def _text_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """Columns under a header and a rule: the first left-aligned, the others right-aligned."""
    widths = [max(len(h), *(len(line[j]) for line in lines)) if lines else len(h) for j, h in enumerate(header)]

    def join(cells) -> str:
        return "  ".join(
            c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    return "\n".join([join(header), join(["-" * w for w in widths])] + [join(line) for line in lines])


def _pooled_table(groups: Sequence[dict[str, Any]]) -> str:
    def span(g, k) -> str:
        if g[f"{k}_mean"] is None:
            return "-"
        return f"{g[f'{k}_mean']:.4f} [{g[f'{k}_min']:.4f}, {g[f'{k}_max']:.4f}]"

    header = ("experiment", "seeds", "covered", "worst covered target", "between", "incurred@-0.5")
    lines = [
        (g["group"], ",".join(str(s) for s in g["seeds"]), span(g, "mean_cost_covered"),
         "-" if g.get("max_seed_mean_covered") is None else f"{g['max_seed_mean_covered']:.4f}",
         span(g, "mean_cost_between"), span(g, "incurred_at_-0.5"))
        for g in groups
    ]  # fmt: skip
    out = [_text_table(header, lines)]
    out.append(
        "pooled over seeds: mean [min, max]; worst covered target: the largest cost per step over "
        "|tau| <= 1.2 m of the seed-averaged curve (the paper's claim: <= 0.3)"
    )
    return "\n".join(out)
