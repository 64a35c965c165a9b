"""TensorBoard logging of an SPMT-PILCO run (namespaced tags, one step per trial).

Tags: ``rollout/cost_sum``, ``rollout/predicted_cost_sum`` (and ``.../target_<i>``),
``rollout/target``, ``model/nll``, ``model/lengthscales/<output>/<input>``, ``model/noise/<output>``,
``policy/objective``, ``policy/lbfgs_iterations``, ``time/model_fit_s``, ``time/policy_search_s``,
``time/rollout_s``, ``targets/utility/<i>``, with restarts ``policy/restart_objective/<k>`` (search ``k``,
0 the first), and a figure ``rollout/predicted_vs_incurred`` per trial.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from spmt_rl.data import gp_input_names

if TYPE_CHECKING:  # pragma: no cover
    from .spmt_pilco import SPMTPILCO

__all__ = ["cost_figure", "log_trial"]


def cost_figure(predicted: dict[str, np.ndarray], incurred: np.ndarray, dt: float, title: str = ""):
    """Predicted (mean +- 2 sd) against incurred cost per step; a matplotlib ``Figure``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    mean = predicted["cost_mean"].reshape(-1)
    sd = np.sqrt(np.clip(predicted["cost_var"].reshape(-1), 0, None))
    t = dt * np.arange(1, len(mean) + 1)
    ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, alpha=0.25, label="predicted ±2 sd")
    ax.plot(t, mean, label="predicted mean")
    ax.plot(dt * np.arange(1, len(incurred) + 1), incurred, "k.-", label="incurred")
    ax.set(xlabel="time [s]", ylabel="cost", ylim=(-0.05, 1.05), title=title)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def log_trial(writer, agent: SPMTPILCO, rec: dict[str, Any], predicted: dict[str, np.ndarray] | None) -> None:
    """Write one trial's record to TensorBoard (step = trial index)."""
    step = rec["trial"]
    scalars = {
        "rollout/cost_sum": rec.get("cost_sum"),
        "rollout/target": float(np.asarray(rec["target"]).reshape(-1)[0]),
        "rollout/predicted_cost_sum": rec.get("predicted_cost_sum"),
        "model/nll": rec.get("nll"),
        "policy/objective": rec.get("policy_objective"),
        "policy/lbfgs_iterations": rec.get("policy_iterations"),
        "time/model_fit_s": rec.get("model_fit_s"),
        "time/policy_search_s": rec.get("policy_search_s"),
        "time/rollout_s": rec.get("rollout_s"),
    }
    for tag, value in scalars.items():
        if value is not None:
            writer.add_scalar(tag, float(value), step)
    for k, v in enumerate(rec.get("policy_restart_objectives") or ()):
        writer.add_scalar(f"policy/restart_objective/{k}", float(v), step)
    if rec.get("utilities") is not None:
        for i, u in enumerate(rec["utilities"]):
            writer.add_scalar(f"targets/utility/{i}", float(u), step)
    if agent.model.num_data:
        names = gp_input_names(agent.spec)
        ell, noise = agent.model.lengthscales.numpy(), agent.model.noise_var.numpy()
        for a, out in enumerate(agent.spec.state_names):
            writer.add_scalar(f"model/noise/{out}", float(noise[a]), step)
            for j, inp in enumerate(names):
                writer.add_scalar(f"model/lengthscales/{out}/{inp}", float(ell[a, j]), step)
    if predicted is not None:
        per_target = rec.get("predicted_cost_sums")
        if per_target is not None:
            for i, v in enumerate(per_target):
                writer.add_scalar(f"rollout/predicted_cost_sum/target_{i}", float(v), step)
        fig = cost_figure(
            predicted,
            agent.rollouts[-1]["costs"],
            agent.spec.dt,
            title=f"trial {step}, target {rec['target']}",
        )
        writer.add_figure("rollout/predicted_vs_incurred", fig, step, close=False)
