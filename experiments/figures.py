"""Figures of the cart-pole protocol: Figure 3 (cost per test target), Figure 4 (predicted against
incurred cost) and the experiments compared in one plot."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["comparison_figure", "comparison_figure4", "figure3", "figure4", "figure4_curves"]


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
        results: the output of :func:`~spmt_rl.experiments.cartpole.evaluate_generalisation`
            (``targets``, ``mean_cost_per_step``, ``stderr95``).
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

    Each experiment (an :func:`~spmt_rl.experiments.report.aggregate_seeds` entry with ``seed_curves``)
    is a line through its seed-averaged curve with a band from the best to the worst seed at each test
    target, its training targets marked on the line. A dashed line marks ``threshold`` (the paper's
    "<= ~0.3 over the targets covered by training").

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


def comparison_figure4(groups: Sequence[dict[str, Any]]):
    """Figure 4 over seeds, one panel per experiment: predicted expected cost against incurred cost at -0.5 m.

    Each experiment (an :func:`~spmt_rl.experiments.report.aggregate_seeds` entry with
    ``expected_curves_at_-0.5``) is drawn as the seed average of its runs' predicted expected cost per step
    and of their incurred cost (each the mean of its test rollouts), each with a band from the lowest to the
    highest seed at each step.

    Returns:
        A matplotlib ``Figure``.

    Raises:
        ValueError: no entry has the curves (``results.json`` written before they were recorded: evaluate
            the runs again with ``--generalisation``).
    """
    from matplotlib.figure import Figure

    drawn = [g for g in groups if g.get("expected_curves_at_-0.5")]
    if not drawn:
        raise ValueError("no experiment has Figure 4's curves ('curves_at_-0.5' in results.json): evaluate its "
                         "runs again with --generalisation")
    fig = Figure(figsize=(4.0 * len(drawn), 3.5), dpi=100)
    axes = np.atleast_1d(fig.subplots(1, len(drawn), sharey=True))
    for ax, g in zip(axes, drawn, strict=True):
        for key, color, ls, label in (("expected_curves_at_-0.5", "tab:blue", "-", "predicted expected cost"),
                                      ("incurred_curves_at_-0.5", "tab:red", "--", "incurred cost")):
            curves = np.asarray(g[key], dtype=np.float64)  # (n, H)
            t = g["dt"] * np.arange(1, curves.shape[1] + 1)
            ax.plot(t, curves.mean(0), color=color, ls=ls, label=label)
            if len(curves) > 1:
                ax.fill_between(t, curves.min(0), curves.max(0), color=color, alpha=0.2, lw=0)
        ax.set(xlabel="time [s]", ylim=(-0.05, 1.05), title=f"{g['group']}\n({g['n']} seed{'s' * (g['n'] > 1)})")
        ax.title.set_fontsize(9)
    axes[0].set_ylabel("cost per step at tau = -0.5 m")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle("Figure 4 at tau = -0.5 m: seed average (band: seed range)", fontsize=10)
    fig.tight_layout()
    return fig


def figure4_curves(predicted_mean, predicted_var, incurred, dt: float) -> dict[str, Any]:
    """The numbers behind Figure 4 at one target, as ``results.json`` keeps them (``curves_at_-0.5``).

    Args:
        predicted_mean: `(H,)` predicted expected cost after each step.
        predicted_var: `(H,)` its variance.
        incurred: `(R, H)` incurred costs of ``R`` rollouts.
        dt: control period in s.

    Returns:
        ``expected_cost`` and ``expected_cost_sd`` `(H,)`, ``incurred_cost`` (the mean over the rollouts) and
        ``incurred_cost_sd`` `(H,)` (their sd; 0 for one rollout), ``rollouts`` and ``dt``, as lists and numbers.
    """
    inc = np.asarray(incurred, dtype=np.float64)
    return {
        "expected_cost": np.asarray(predicted_mean, dtype=np.float64).reshape(-1).tolist(),
        "expected_cost_sd": np.sqrt(np.clip(np.asarray(predicted_var, dtype=np.float64).reshape(-1), 0, None)).tolist(),
        "incurred_cost": inc.mean(0).tolist(),
        "incurred_cost_sd": (inc.std(0, ddof=1) if len(inc) > 1 else np.zeros(inc.shape[1])).tolist(),
        "rollouts": len(inc), "dt": float(dt),
    }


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

    inc = np.asarray(incurred, dtype=np.float64)
    curves = figure4_curves(predicted_mean, predicted_var, inc[None, :] if inc.ndim == 1 else inc, dt)
    mean, sd = np.asarray(curves["expected_cost"]), np.asarray(curves["expected_cost_sd"])
    inc_mean, inc_sd = np.asarray(curves["incurred_cost"]), np.asarray(curves["incurred_cost_sd"])

    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    t = dt * np.arange(1, len(mean) + 1)
    ti = dt * np.arange(1, len(inc_mean) + 1)
    ax.fill_between(t, mean - 1.96 * sd, mean + 1.96 * sd, color="tab:blue", alpha=0.25,
                    label="predicted 95 %")  # fmt: skip
    ax.plot(t, mean, color="tab:blue", label="predicted expected cost")
    ax.fill_between(ti, inc_mean - 1.96 * inc_sd, inc_mean + 1.96 * inc_sd, color="tab:red", alpha=0.2,
                    label=f"incurred 95 % ({curves['rollouts']} rollouts)")  # fmt: skip
    ax.plot(ti, inc_mean, color="tab:red", ls="--", label="incurred cost (mean)")
    ax.set(xlabel="time [s]", ylabel="cost per step", ylim=(-0.05, 1.05), title=title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig
